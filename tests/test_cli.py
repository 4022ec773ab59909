import os
import subprocess
import sys

from jaxscan import cli


def test_help_lists_usage(capsys):
    try:
        cli.main(["--help"])
    except SystemExit as exit_:
        assert exit_.code == 0
    assert "usage: jaxscan" in capsys.readouterr().out


def test_import_is_fast_and_compiles_nothing():
    # jaxscan's own import work is timed apart from its dependencies': importing jax,
    # equinox and jaxlie alone takes 2.5-4 s on a slow 2-core CI machine, which says
    # nothing about jaxscan. What jaxscan adds (module bodies, no tracing, no compiling)
    # is about 0.2 s there.
    code = (
        "import time\n"
        "import numpy, jax, jax.numpy, equinox, jaxlie, optimistix, jaxtyping\n"
        "t = time.perf_counter()\n"
        "import jaxscan\n"
        "print(time.perf_counter() - t)\n"
    )
    env = {**os.environ, "JAX_LOG_COMPILES": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert float(done.stdout) < 1.0
    assert "compil" not in done.stderr.lower()


def _short_config(tmp_path, extra=""):
    # The thesis observer: the command's outputs are the same for every variant, and its
    # program compiles in a few seconds (the default robust one takes 20-45 s).
    path = tmp_path / "short.toml"
    path.write_text(
        "[scanner]\nsweep_time = 0.25\n[run]\nduration = 0.3\n[noise]\nmodel = 'none'\n"
        "[observer]\nvariant = 'thesis'\n" + extra
    )
    return path


def test_simulate_writes_summary_histories_and_figure(tmp_path, capsys):
    import json

    import numpy as np

    out = tmp_path / "run"
    recording = tmp_path / "run.npz"
    code = cli.main(
        [
            "simulate",
            "--config",
            str(_short_config(tmp_path)),
            "--out",
            str(out),
            "--no-progress",
            "--save-recording",
            str(recording),
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "final_orientation_error_deg",
        "final_position_error_m",
        "final_size_error_rel",
        "settling_time_s",
        "steps",
        "wall_time_s",
    ):
        assert key in summary
    assert set(summary["settling_time_s"]) == {"orientation", "position", "size"}
    with np.load(out / "result.npz") as data:
        assert data["orientation_error"].shape == (summary["steps"],)
    assert (out / "errors.png").stat().st_size > 1000
    assert recording.exists()


def test_simulate_bad_config_names_key_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(
        [
            "simulate",
            "--config",
            str(_short_config(tmp_path, "[gains]\nR = -1.0\n")),
            "--out",
            str(out),
        ]
    )
    assert code == 2
    assert "[gains] R = -1.0" in capsys.readouterr().err
    assert not out.exists()


def test_print_config_is_the_full_default(capsys):
    import tomllib

    from jaxscan import config

    assert cli.main(["simulate", "--print-config"]) == 0
    parsed = config.config_from_dict(tomllib.loads(capsys.readouterr().out))
    assert config.config_to_dict(parsed) == config.config_to_dict(config.SimulationConfig())


def test_ctrl_c_of_a_real_simulate_prints_one_line_and_exits_130(tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    jaxscan = os.path.join(os.path.dirname(sys.executable), "jaxscan")
    process = subprocess.Popen(
        [jaxscan, "simulate", "--out", str(out), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(2.0)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "interrupted"
    assert not (out / "summary.json").exists()


def _interrupting(*args, **kwargs):
    import signal

    os.kill(os.getpid(), signal.SIGINT)
    raise AssertionError("not interrupted")


def test_ctrl_c_of_every_subcommand_returns_130(tmp_path, capsys, monkeypatch):
    import signal

    import experiments.sweep
    import tuning.cli
    from jaxscan import calibration

    monkeypatch.setattr(cli, "_simulate", _interrupting)
    monkeypatch.setattr(cli, "_replay", _interrupting)
    monkeypatch.setattr(calibration, "run_fit_noise", _interrupting)
    monkeypatch.setattr(experiments.sweep, "_command", _interrupting)
    monkeypatch.setattr(tuning.cli, "_command", _interrupting)
    before = signal.getsignal(signal.SIGINT)
    argvs = [
        ["simulate"],
        ["replay", "--input", "x.npz"],
        ["fit-noise", "--input", "x.csv"],
        ["sweep", "--config", "x.toml"],
        ["tune"],
    ]
    for argv in argvs:
        assert cli.main(argv) == 130, argv
        assert capsys.readouterr().err == "interrupted\n"
        # The caller's handler is back (it was replaced by the exit-at-once one inside).
        signal.signal(signal.SIGINT, before)


def test_print_config_prints_what_runs_and_runs_the_same(tmp_path, capsys):
    import json
    import tomllib

    from jaxscan import config as config_lib

    base = tmp_path / "base.toml"
    base.write_text(
        "[scanner]\npreset = 'hokuyo_urg04lx'\nn_scans = 128\nsweep_time = 0.05\n"
        "[observer]\nvariant = 'thesis'\n[run]\nduration = 0.06\nsave = 'summary'\n"
    )
    gains = tmp_path / "gains.toml"
    gains.write_text("[gains]\nR = 0.05\ns = 0.004\n")
    given = ["--config", str(base), "--gains", str(gains)]
    assert cli.main(["simulate", *given, "--print-config"]) == 0
    printed = capsys.readouterr().out
    data = tomllib.loads(printed)
    # The file's values, the preset's and the gains file's; every defaulted option stated.
    assert data["scanner"]["n_scans"] == 128 and data["scanner"]["rev_per_s"] == 10.0
    assert data["scanner"]["r_max"] == 4.095 and data["noise"]["model"] == "hokuyo_urg04lx"
    assert data["gains"]["R"] == 0.05 and data["gains"]["s"] == 0.004
    assert data["gains"]["omega"] == 0.0 and data["observer"]["window_size"] == 0
    again = tmp_path / "printed.toml"
    again.write_text(printed)
    assert cli.main(["simulate", "--config", str(again), "--print-config"]) == 0
    assert capsys.readouterr().out == printed  # a fixed point

    runs = []
    for argv, out in ((given, "given"), (["--config", str(again)], "printed")):
        argv = ["simulate", *argv, "--out", str(tmp_path / out), "--no-progress"]
        assert cli.main(argv) == 0
        summary = json.loads((tmp_path / out / "summary.json").read_text())
        summary.pop("wall_time_s")
        runs.append(summary)
    assert runs[0] == runs[1]  # bit for bit: JSON floats are the float64 reprs

    # The robust default: window 1024 and the float32-rounded gains written as 0.02.
    default = config_lib.default_config_toml()
    assert "window_size = 1024" in default and "R = 0.02\n" in default
    assert "0.0199999" not in default
    reloaded = config_lib.config_from_dict(tomllib.loads(default))
    built = config_lib.build(reloaded)[0].observer
    assert (
        built.window_size == config_lib.build(config_lib.SimulationConfig())[0].observer.window_size
    )
