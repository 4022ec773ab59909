"""jaxscan._xla_log_filter: XLA's cache-load lines for tuning preferences are dropped from
file descriptor 2, everything else arrives, also when the process leaves by `os._exit`, a
crash, or through a child process. Each case runs in a fresh interpreter (the filter
re-points this process's stderr)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

GATHER = (
    "E1225 04:47:55.910360   12249 cpu_aot_loader.cc:195] Loading XLA:CPU AOT result. "
    "Target machine feature +prefer-no-gather is not  supported on the host machine. "
    "Compile machine features: [+64bit,+avx2,+prefer-no-gather] ... SIGILL."
)
SCATTER = GATHER.replace("gather", "scatter")
# A real ISA difference (a cache copied from another machine): kept.
ISA = GATHER.replace("+prefer-no-gather is", "+avx512f is")
FILTER_SOURCE = str(Path(__file__).parents[1] / "jaxscan" / "_xla_log_filter.py")
OTHER_ERROR = "E1225 04:47:56.000001   12249 pjrt.cc:12] something else went wrong"


def _run(body, environ=None):
    script = textwrap.dedent(
        """
        import importlib.util, os, subprocess, sys
        # The module alone (importing the package imports jax: seconds).
        spec = importlib.util.spec_from_file_location("_xla_log_filter", %r)
        _xla_log_filter = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(_xla_log_filter)
        installed = _xla_log_filter.install()
        again = _xla_log_filter.install()
        print(installed, again, flush=True)
        def native(text):  # what C++ code does: a write to file descriptor 2
            os.write(2, text.encode())
        """
    ) % FILTER_SOURCE + textwrap.dedent(body)
    env = {**os.environ, **(environ or {})}
    done = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        env=env,
        timeout=60,
        input=f"{GATHER}\n{SCATTER}\n{ISA}\n{OTHER_ERROR}\n".encode(),
    )
    # Decoded here, not by text=True: that would turn a progress bar's "\r" into "\n".
    done.stdout, done.stderr = done.stdout.decode(), done.stderr.decode()
    return done


def test_drops_only_the_tuning_lines_and_keeps_order_at_normal_exit():
    done = _run(
        """
        lines = sys.stdin.read().splitlines()
        native("before\\n")
        native(lines[0] + "\\n" + lines[1] + "\\n")
        print("python line", file=sys.stderr)
        native(lines[2] + "\\n")
        native(lines[3] + "\\n")
        native("\\rprogress 50%")  # a partial line is passed on, not held
        native("\\rprogress 100%\\n")
        native("E12")  # the start of a log line, finished by the next write
        native("34 00:00:00.0 1 other.cc:1] kept\\n")
        native("no newline at the end")
        """
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == "True False\n"
    assert GATHER not in done.stderr and SCATTER not in done.stderr
    # Python's own writes go straight to stderr, native ones through the filter: each
    # stream keeps its order.
    assert "python line\n" in done.stderr
    assert done.stderr.replace("python line\n", "", 1) == (
        f"before\n{ISA}\n{OTHER_ERROR}\n\rprogress 50%\rprogress 100%\n"
        "E1234 00:00:00.0 1 other.cc:1] kept\nno newline at the end"
    )


def test_nothing_is_lost_when_the_process_leaves_by_os_exit_or_a_crash():
    for ending, status in (("os._exit(3)", 3), ("os.abort()", -6)):
        done = _run(
            f"""
            lines = sys.stdin.read().splitlines()
            native(lines[0] + "\\n" + "last words\\n")
            sys.stderr.write("interrupted\\n")
            {ending}
            """
        )
        assert done.returncode == status, done.stderr
        assert GATHER not in done.stderr
        assert "last words\n" in done.stderr and "interrupted\n" in done.stderr


def test_child_processes_output_is_filtered_too():
    done = _run(
        """
        lines = sys.stdin.read().splitlines()
        child = "import os; os.write(2, %r.encode())" % (lines[0] + "\\nfrom the child\\n")
        subprocess.run([sys.executable, "-c", child], check=True)
        """
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr == "from the child\n"


def test_environment_variable_turns_it_off():
    done = _run(
        """
        lines = sys.stdin.read().splitlines()
        native(lines[0] + "\\n")
        """,
        environ={"JAXSCAN_XLA_LOG": "all"},
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == "False False\n"
    assert done.stderr == GATHER + "\n"
