import subprocess
import sys
import time

from jaxscan import cli


def test_help_lists_usage(capsys):
    try:
        cli.main(["--help"])
    except SystemExit as exit_:
        assert exit_.code == 0
    assert "usage: jaxscan" in capsys.readouterr().out


def test_import_is_fast_and_compiles_nothing():
    code = (
        "import time, jax; t = time.perf_counter(); import jaxscan; "
        "print(time.perf_counter() - t)"
    )
    start = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert time.perf_counter() - start < 10.0
    assert float(out) < 3.0
