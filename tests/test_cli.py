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
    # program compiles in a few seconds (the default recursive one takes 15-25 s).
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


def _assert_same_tree(a, b):
    """`a` and `b` are the same pytree (static fields included) with bit-identical leaves."""
    import jax
    import numpy as np

    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b, strict=True):
        if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x, y, equal_nan=True)


def test_print_config_prints_what_runs_and_runs_the_same(tmp_path, capsys):
    # Printing needs no run. "Runs the same thing" is checked twice: the printed file builds
    # the same scenario and gains, leaf for leaf (what `jaxscan simulate` runs, with [run]
    # save and save_every), for a preset config and for the default (recursive), without
    # compiling an observer; and one tiny thesis run of `_short_config` (the program of
    # test_simulate_writes_summary_histories_and_figure, compiled once per process) gives a
    # bit-identical summary.
    import dataclasses
    import json
    import tomllib

    from jaxscan import config as config_lib

    def printed(*argv):
        assert cli.main(["simulate", *argv, "--print-config"]) == 0
        return capsys.readouterr().out

    def reload(text, name):
        path = tmp_path / name
        path.write_text(text)
        assert printed("--config", str(path)) == text  # a fixed point
        return path

    base = tmp_path / "base.toml"
    base.write_text(
        "[scanner]\npreset = 'hokuyo_urg04lx'\nn_scans = 128\nsweep_time = 0.05\n"
        "[observer]\nvariant = 'thesis'\n[run]\nduration = 0.06\nsave = 'summary'\n"
    )
    gains = tmp_path / "gains.toml"
    gains.write_text("[gains]\nR = 0.05\ns = 0.004\n")
    given = ["--config", str(base), "--gains", str(gains)]
    text = printed(*given)
    data = tomllib.loads(text)
    # The file's values, the preset's and the gains file's; every defaulted option stated.
    assert data["scanner"]["n_scans"] == 128 and data["scanner"]["rev_per_s"] == 10.0
    assert data["scanner"]["r_max"] == 4.095 and data["noise"]["model"] == "hokuyo_urg04lx"
    assert data["gains"]["R"] == 0.05 and data["gains"]["s"] == 0.004
    assert data["gains"]["omega"] == 0.0 and data["observer"]["window_size"] == 0
    again = config_lib.load_config(reload(text, "printed.toml"))
    merged = config_lib.load_config(base)
    merged = dataclasses.replace(merged, gains=config_lib.gains_from_toml(gains))
    _assert_same_tree(config_lib.build(again), config_lib.build(merged))
    assert (again.run.save, again.run.save_every) == (merged.run.save, merged.run.save_every)

    # The default (recursive): no window, every option of the variant at its value, and the
    # float32-rounded gains written as 0.02.
    default = printed()
    assert default == config_lib.default_config_toml()
    assert 'variant = "recursive"' in default and "window_size = 0" in default
    assert "time_constant = 5.0" in default and "solve_every = 8" in default
    assert "R = 0.02\n" in default
    assert "0.0199999" not in default
    again = config_lib.load_config(reload(default, "default.toml"))
    _assert_same_tree(config_lib.build(again), config_lib.build(config_lib.SimulationConfig()))

    # One run each way, bit for bit (JSON floats are the float64 reprs).
    given = ["--config", str(_short_config(tmp_path)), "--gains", str(gains)]
    runs = []
    for argv, out in (
        (given, "given"),
        (["--config", str(reload(printed(*given), "p.toml"))], "printed"),
    ):
        argv = ["simulate", *argv, "--out", str(tmp_path / out), "--no-progress"]
        assert cli.main(argv) == 0
        summary = json.loads((tmp_path / out / "summary.json").read_text())
        summary.pop("wall_time_s")
        runs.append(summary)
    assert runs[0] == runs[1]


def test_compilation_cache_folder_choice():
    from jaxscan import _cache

    folder = _cache.default_folder
    assert folder({"XDG_CACHE_HOME": "/x"}) == folder({"XDG_CACHE_HOME": "/x", "HOME": "/h"})
    assert str(folder({"XDG_CACHE_HOME": "/x"})) == "/x/jaxscan/jax"
    assert str(folder({"HOME": "/h"})) == "/h/.cache/jaxscan/jax"
    resolve = _cache.resolve
    assert resolve({"HOME": "/h"}) == _cache.CacheChoice("/h/.cache/jaxscan/jax", "default")
    assert resolve({"HOME": "/h"}, disabled=True).folder is None
    jax_dir = {"JAX_COMPILATION_CACHE_DIR": "/j"}
    for off in ("off", "OFF", "0", "false", "no"):
        assert resolve({**jax_dir, "JAXSCAN_COMPILATION_CACHE": off}).folder is None
    # JAX's own variable wins over ours (the test suite sets it for its subprocesses).
    assert resolve({**jax_dir, "JAXSCAN_COMPILATION_CACHE": "/mine"}).folder == "/j"
    assert resolve({"JAXSCAN_COMPILATION_CACHE": "/mine"}).folder == "/mine"
    assert resolve({"JAXSCAN_COMPILATION_CACHE": "rel"}).folder == os.path.abspath("rel")


def test_compilation_cache_is_made_and_filled(tmp_path):
    # A tiny thesis run of `jaxscan simulate` in a subprocess with JAX's cache variables
    # cleared (the test suite sets them) and JAXSCAN_COMPILATION_CACHE pointing at a folder;
    # two runs: the second loads the observer's and the ground truth's programs from the
    # executable store (`jaxscan._executables`) without tracing them.
    from jaxscan import _executables

    path = tmp_path / "tiny.toml"
    path.write_text(
        "[scanner]\nsweep_time = 0.25\n[run]\nduration = 0.1\nsave = 'summary'\n"
        "[noise]\nmodel = 'none'\n[observer]\nvariant = 'thesis'\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "JAXSCAN_"))}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), HOME=str(tmp_path / "home"))
    env["JAXSCAN_COMPILATION_CACHE"] = str(tmp_path / "cache")
    env["JAX_LOG_COMPILES"] = "1"
    jaxscan = os.path.join(os.path.dirname(sys.executable), "jaxscan")

    def run(name):
        out = tmp_path / name
        command = [jaxscan, "simulate", "--config", str(path), "--out", str(out)]
        done = subprocess.run(command, capture_output=True, text=True, env=env)
        assert done.returncode == 0, done.stderr
        summary = (out / "summary.json").read_text().splitlines()
        return done.stderr, [line for line in summary if "wall_time_s" not in line]

    first_log, first = run("first")
    # JAX's cache holds the small programs (every compile is kept, `_cache.MIN_COMPILE_TIME_S`)
    # and the store the large ones, the observer's included: the progress bar (on here) puts
    # no host callback in it.
    assert any(name.endswith("-cache") for name in os.listdir(tmp_path / "cache"))
    assert len(list((tmp_path / "cache" / _executables.FOLDER_NAME).glob("*.bin"))) >= 2
    assert not (tmp_path / "xdg").exists() and not (tmp_path / "home").exists()
    second_log, second = run("second")
    for name in ("run_member", "_prepare_impl"):
        assert f"Finished tracing {name} " in first_log
        assert f"Finished tracing {name} " not in second_log
    assert first == second
    # XLA's line for each program loaded from the cache on CPUs with tuning preferences
    # (`jaxscan._xla_log_filter`) reaches neither run's stderr.
    assert "Target machine feature +prefer-no-" not in first_log + second_log


_JAX_CACHE_SETTINGS = (
    "jax_enable_compilation_cache",
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
)


def _cache_setup_in_process(monkeypatch, environ, disabled=False):
    """`_cache.setup` in this process with only `environ`'s cache variables set; returns
    its choice and the JAX settings it made, and puts JAX's settings back (the session's
    cache object is made at its first compile, so nothing is redirected in between)."""
    import argparse

    import jax

    from jaxscan import _cache

    for name in (_cache.ENV, _cache.JAX_ENV, _cache.MIN_TIME_ENV):
        monkeypatch.delenv(name, raising=False)
    for name, value in environ.items():
        monkeypatch.setenv(name, value)
    saved = {name: getattr(jax.config, name) for name in _JAX_CACHE_SETTINGS}
    try:
        # As JAX reads them at import: its own variables, or nothing.
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", environ.get(_cache.JAX_ENV))
        minimum = float(environ.get(_cache.MIN_TIME_ENV, 1.0))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", minimum)
        choice = _cache.setup(argparse.Namespace(no_compilation_cache=disabled))
        return choice, {name: getattr(jax.config, name) for name in _JAX_CACHE_SETTINGS}
    finally:
        for name, value in saved.items():
            jax.config.update(name, value)


def test_compilation_cache_off_leaves_no_folder(tmp_path, monkeypatch):
    from jaxscan import _cache

    xdg = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    for environ, disabled in ((xdg, True), ({**xdg, "JAXSCAN_COMPILATION_CACHE": "off"}, False)):
        choice, jax_settings = _cache_setup_in_process(monkeypatch, environ, disabled)
        assert choice.folder is None
        assert jax_settings["jax_enable_compilation_cache"] is False
        assert jax_settings["jax_compilation_cache_dir"] is None
        assert not (tmp_path / "xdg").exists()
    # The default: the folder is made, JAX pointed at it, every program kept.
    choice, jax_settings = _cache_setup_in_process(monkeypatch, xdg)
    folder = tmp_path / "xdg" / "jaxscan" / "jax"
    assert choice == _cache.CacheChoice(str(folder), "default") and folder.is_dir()
    assert jax_settings == {
        "jax_enable_compilation_cache": True,
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,
    }


def test_compilation_cache_respects_jax_compilation_cache_dir(tmp_path, monkeypatch):
    from jaxscan import _cache

    environ = {
        "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2.0",
        "JAXSCAN_COMPILATION_CACHE": str(tmp_path / "mine"),
    }
    choice, jax_settings = _cache_setup_in_process(monkeypatch, environ)
    assert choice == _cache.CacheChoice(str(tmp_path / "jax"), "JAX_COMPILATION_CACHE_DIR")
    # What JAX read from its variables stays; ours is not made.
    assert jax_settings == {
        "jax_enable_compilation_cache": True,
        "jax_compilation_cache_dir": str(tmp_path / "jax"),
        "jax_persistent_cache_min_compile_time_secs": 2.0,
    }
    assert not (tmp_path / "mine").exists()
