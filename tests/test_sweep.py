"""experiments.sweep: the [sweep] table, cells equal to single simulate runs, interrupted and
resumed chunked runs, the command line."""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from jaxscan import batch
from jaxscan import config as config_lib
from jaxscan import simulate as sim

# The module fixture below is expensive: the suite runs each module's tests on one
# pytest-xdist worker (`--dist loadscope`), so that it is computed once, not once a worker.

DATA = {
    "sweep": {"angles_deg": [10.0, 25.0, 40.0], "size_errors": [-0.2, 0.3], "chunk_size": 2},
    "scanner": {"sweep_time": 0.25},
    "noise": {"model": "hokuyo_ubg04lx"},
    # The thesis observer (this test's observer when it was written, before "robust" became
    # the default): the sweep machinery is the same for every variant, and a robust program
    # costs 20-45 s to compile against ~5 s. tests/test_batch.py's reference sweep is this
    # one (the same compiled program).
    "observer": {"variant": "thesis", "bias_compensation": False},
    "run": {"duration": 0.3, "save": "summary"},
}
QUANTITIES = ("orientation", "size", "position")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    spec, config, _ = sweep.sweep_from_dict(DATA)
    out = tmp_path_factory.mktemp("reference")
    return spec, config, sweep.run_sweep(config, spec, out, progress=False), out


def test_sweep_table_parses_lists_and_ranges():
    spec = sweep.parse_sweep({"angles_deg": {"start": 0, "stop": 30, "num": 4}})
    assert spec.angles_deg == (0.0, 10.0, 20.0, 30.0)
    assert spec.shape == (4, 16) and spec.chunk_size == 64
    assert sweep.SweepSpec().shape == (16, 16)
    small = sweep.reduced(sweep.SweepSpec(), 4)
    assert small.shape == (4, 4) and small.angles_deg[0] == 5.0 and small.angles_deg[-1] == 50.0


@pytest.mark.parametrize(
    "table, message",
    [
        ({"angles": [1.0]}, r"unknown key \[sweep\] angles"),
        ({"angles_deg": []}, r"\[sweep\] angles_deg = \[\]"),
        ({"angles_deg": [200.0]}, r"\[sweep\] angles_deg .* \[0, 180\]"),
        ({"angles_deg": {"start": 0, "stop": 1}}, r"\[sweep\] angles_deg .* start, stop, num"),
        ({"size_errors": [-1.5]}, r"\[sweep\] size_errors .* > -1"),
        ({"size_errors": ["big"]}, r"\[sweep\] size_errors"),
        ({"chunk_size": 0}, r"\[sweep\] chunk_size = 0"),
    ],
)
def test_bad_sweep_tables_name_the_key(table, message):
    with pytest.raises(ValueError, match=message):
        sweep.parse_sweep(table)


def test_bad_sweep_file_names_file_and_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[sweep]\nchunk_size = 4\n[run]\nduration = -1.0\n")
    with pytest.raises(ValueError, match=r"bad.toml: \[run\] duration"):
        sweep.load_sweep(path)


def test_grid_order_and_initial_errors():
    spec, config, _ = sweep.sweep_from_dict(DATA)
    errors = sweep.initial_errors(spec, config)
    angles = np.rad2deg(np.linalg.norm(np.asarray(errors.rotation), axis=1))
    np.testing.assert_allclose(angles, [10, 10, 25, 25, 40, 40])
    np.testing.assert_allclose(np.asarray(errors.size), [-0.2, 0.3] * 3)


def test_cells_equal_single_simulate_runs(reference):
    spec, config, grid, _ = reference
    scenario, gains = config_lib.build(config)
    assert grid["settling_orientation_s"].shape == (3, 2)
    assert grid["converged"].dtype == bool and grid["settling_time_s"].shape == (3, 2)
    axis = np.asarray(config.initial_error.rotation_axis) / np.linalg.norm(
        config.initial_error.rotation_axis
    )
    for i, j in [(0, 1), (2, 0), (1, 1)]:
        error = sim.InitialError(
            rotation=jnp.deg2rad(spec.angles_deg[i]) * axis, size=spec.size_errors[j]
        )
        cell = eqx_replace(scenario, error)
        summary = jax.tree.map(np.asarray, sim.simulate(cell, gains, save="summary").summary)
        for q in QUANTITIES:
            np.testing.assert_allclose(
                grid[f"settling_{q}_s"][i, j], getattr(summary, f"settling_{q}"), rtol=1e-12
            )
        np.testing.assert_allclose(
            grid["final_orientation_error_deg"][i, j],
            np.rad2deg(summary.final_orientation_error),
            rtol=1e-10,
            atol=1e-12,
        )
        np.testing.assert_allclose(
            grid["final_size_error"][i, j], summary.final_size_error, rtol=1e-10, atol=1e-14
        )
        assert grid["n_updates"][i, j] == summary.n_updates


def eqx_replace(scenario, error):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.initial_error, scenario, error)


def test_outputs_mark_non_converged_cells(reference):
    _, _, grid, out = reference
    saved = np.load(out / "sweep.npz")
    for name in ("angles_deg", "size_errors", "settling_time_s", "converged", "config_toml"):
        assert name in saved.files
    never = ~saved["converged"]
    assert np.all(np.isinf(saved["settling_time_s"][never]))
    assert np.array_equal(saved["converged"], grid["converged"])
    assert (out / "sweep.png").stat().st_size > 10_000
    assert (out / "sweep.json").exists()


class Interrupted(Exception):
    pass


def test_interrupted_sweep_resumes_to_the_same_grid(reference, tmp_path):
    spec, config, grid, _ = reference

    def stop_after_first(index):
        if index == 0:
            raise Interrupted

    with pytest.raises(Interrupted):
        sweep.run_sweep(config, spec, tmp_path, progress=False, on_chunk=stop_after_first)
    first = batch.chunk_path(tmp_path / "chunks", 0)
    assert first.exists() and not batch.chunk_path(tmp_path / "chunks", 1).exists()
    assert not (tmp_path / "sweep.npz").exists()
    written = first.stat().st_mtime_ns
    with pytest.raises(ValueError, match="--resume"):
        sweep.run_sweep(config, spec, tmp_path, progress=False)
    resumed = sweep.run_sweep(config, spec, tmp_path, progress=False, resume=True)
    assert resumed["chunks"].skipped == (0,) and resumed["chunks"].computed == (1, 2)
    assert first.stat().st_mtime_ns == written
    for name, value in grid.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(resumed[name], value, err_msg=name)
    other = sweep.parse_sweep({**DATA["sweep"], "angles_deg": [11.0, 25.0, 40.0]})
    with pytest.raises(ValueError, match="fingerprint"):
        sweep.run_sweep(config, other, tmp_path, progress=False, resume=True)


def test_command_line(reference, tmp_path, capsys):
    import tomli_w

    path = tmp_path / "sweep.toml"
    path.write_text(tomli_w.dumps(DATA))
    parser = argparse.ArgumentParser(prog="jaxscan")
    sweep.add_sweep_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sweep", "--config", str(path), "--out", str(tmp_path / "o")])
    assert args.func(args) == 0
    assert (tmp_path / "o" / "sweep.npz").exists()
    assert sweep.main(["--config", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert sweep.main(["--config", str(path), "--out", str(tmp_path / "o"), "--resume"]) == 0
    assert sweep.main(["--config", str(tmp_path / "missing.toml")]) == 2
    saved = np.load(tmp_path / "o" / "sweep.npz")
    np.testing.assert_array_equal(saved["settling_time_s"], reference[2]["settling_time_s"])


def test_print_config_prints_what_runs_and_runs_the_same(reference, tmp_path, capsys):
    import tomllib

    import tomli_w

    spec, config, grid, _ = reference
    path = tmp_path / "sweep.toml"
    path.write_text(tomli_w.dumps(DATA))
    assert sweep.main(["--config", str(path), "--print-config", "--chunk-size", "3"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["sweep"]["chunk_size"] == 3
    assert sweep.main(["--config", str(path), "--print-config"]) == 0
    printed = capsys.readouterr().out
    values = tomllib.loads(printed)
    # The grid (a range where one gives it exactly), the file's values, every default stated.
    assert values["sweep"] == {
        "angles_deg": {"start": 10.0, "stop": 40.0, "num": 3},
        "size_errors": [-0.2, 0.3],
        "chunk_size": 2,
    }
    assert values["experiment"] == {"name": "sweep", "figure": "", "claims": [], "description": ""}
    assert values["scanner"]["sweep_time"] == 0.25 and values["scanner"]["n_scans"] == 1024
    assert values["observer"]["variant"] == "thesis" and values["observer"]["window_size"] == 0
    zero = dict.fromkeys(("omega", "alpha", "p", "v", "a"), 0.0)
    assert values["gains"] == {"R": 0.005, "s": 0.003, **zero}  # the thesis defaults
    assert values["run"]["duration"] == 0.3 and values["run"]["dtype"] == "float64"

    again = tmp_path / "printed.toml"
    again.write_text(printed)
    assert sweep.main(["--config", str(again), "--print-config"]) == 0
    assert capsys.readouterr().out == printed  # a fixed point
    spec_again, config_again, meta_again = sweep.load_sweep(again)
    assert spec_again == spec and meta_again == sweep.sweep_from_dict(DATA)[2]
    assert config_again == config_lib.effective_config(config)
    # --resume accepts either file's chunks.
    assert sweep.fingerprint(spec_again, config_again) == sweep.fingerprint(spec, config)

    # The printed file runs the same sweep, bit for bit (the reference's compiled program).
    out = tmp_path / "printed"
    assert sweep.main(["--config", str(again), "--out", str(out), "--no-progress"]) == 0
    saved = np.load(out / "sweep.npz")
    for name, value in grid.items():
        if isinstance(value, np.ndarray) and name != "config_toml":
            np.testing.assert_array_equal(saved[name], value, err_msg=name)
