"""jaxscan.batch: device sharding (2 forced CPU devices against 1), the zero noise model,
chunked resumable runs."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from jaxscan import batch
from jaxscan import config as config_lib
from jaxscan import simulate as sim

ROOT = Path(__file__).resolve().parents[1]

# The thesis observer: sharded runs are compared with single-device ones, integers exactly
# and floats to float64 rounding (a device's batch has another shape, which the vectorised
# code rounds differently).
TINY = {
    "scanner": {"sweep_time": 0.25},
    "noise": {"model": "none"},
    "observer": {"variant": "thesis", "bias_compensation": False},
    "run": {"duration": 0.3},
}


def test_zero_noise_model_measures_exactly_the_true_ranges():
    scenario, _ = config_lib.build(config_lib.config_from_dict(TINY))
    zero = batch.with_noise_model(scenario)
    assert scenario.noise is None and zero.noise is not None
    _, m1, c1 = sim.prepare(scenario)
    _, m2, c2 = sim.prepare(zero)
    np.testing.assert_array_equal(np.asarray(m1), np.asarray(m2))
    np.testing.assert_array_equal(np.asarray(c1), np.asarray(c2))
    noisy, _ = config_lib.build(config_lib.config_from_dict({**TINY, "noise": {}}))
    assert batch.with_noise_model(noisy) is noisy


def test_zero_bias_model_compensates_nothing_and_shares_the_noisy_structure():
    """A noise-free configuration with bias compensation (the default observer's) gets the
    zero model as its observer's bias model too: compensation leaves every range as
    measured, bit for bit (NaN and missed predictions included), and the scenario has the
    noisy configuration's pytree structure (one compile for both in reproduce and sweeps)."""
    import jax
    import jax.numpy as jnp

    from jaxscan import observer as obs

    data = {"noise": {"model": "none"}, "observer": {"variant": "recursive"}, "run": TINY["run"]}
    config = config_lib.config_from_dict(data)
    assert config.observer.bias_compensation
    scenario, _ = config_lib.build(config)
    assert scenario.observer.bias_model is None
    zero = batch.with_noise_model(scenario, config.observer.bias_compensation)
    for a, b in zip(
        jax.tree.leaves(zero.observer.bias_model), jax.tree.leaves(zero.noise), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert batch.with_noise_model(scenario).observer.bias_model is None
    noisy, _ = config_lib.build(config_lib.config_from_dict({**data, "noise": {}}))
    assert noisy.observer.bias_model is not None

    def structure(s):
        leaves, treedef = jax.tree.flatten(s)
        return treedef, [(np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves]

    assert structure(zero) == structure(noisy)
    rng = np.random.default_rng(0)
    measured = rng.uniform(0.05, 4.0, 1000)
    incidence = rng.uniform(0.0, np.pi / 2, 1000)
    measured[::7], incidence[::11] = np.nan, np.nan
    compensated = obs.compensate_bias(
        jnp.asarray(measured), jnp.asarray(incidence), zero.observer.bias_model
    )
    np.testing.assert_array_equal(np.asarray(compensated), measured)
    # gauss_newton weighs its rows by the model's sigma: it keeps no bias model.
    windowed = dataclasses.replace(
        scenario,
        observer=dataclasses.replace(
            scenario.observer, variant="gauss_newton", options=None, window_size=64
        ),
    )
    assert batch.with_noise_model(windowed, True).observer.bias_model is None


_TWO_DEVICES = textwrap.dedent(
    """
    import json, os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_enable_x64", True)
    from experiments import sweep
    assert jax.device_count() == 2, jax.devices()
    spec, config, _ = sweep.sweep_from_dict(json.loads(sys.argv[1]))
    sweep.run_sweep(config, spec, sys.argv[2], progress=False)
    """
)


def test_two_devices_give_the_single_device_grid(tmp_path):
    # 3 x 2 = 6 cells in chunks of 3: each chunk is padded to 4 for 2 devices. The
    # single-device grid is computed here (one device, chunks of 2: tests/test_sweep.py's
    # sweep, whose compiled program this shares); a cell does not depend on its chunk.
    from experiments import sweep

    data = {
        **TINY,
        "noise": {"model": "hokuyo_ubg04lx"},
        "sweep": {"angles_deg": [10.0, 25.0, 40.0], "size_errors": [-0.2, 0.3], "chunk_size": 3},
    }
    spec, config, _ = sweep.sweep_from_dict(data)
    one = sweep.run_sweep(config, spec, tmp_path / "one", chunk_size=2, progress=False)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    result = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES, json.dumps(data), str(tmp_path / "two")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=240,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    two = np.load(tmp_path / "two" / "sweep.npz")
    compared = []
    for name, a in one.items():
        if not isinstance(a, np.ndarray) or a.dtype == object or a.dtype.kind == "U":
            continue
        b = two[name]
        assert a.shape == b.shape, name
        if a.dtype.kind == "f":
            # Each device runs a batch of another shape, which XLA:CPU vectorises
            # differently: floats agree to rounding (1e-14 relative measured), not bits.
            np.testing.assert_allclose(b, a, rtol=1e-11, atol=1e-13, err_msg=name)
        else:
            np.testing.assert_array_equal(b, a, err_msg=name)
        compared.append(name)
    assert "settling_orientation_s" in compared and "n_updates" in compared
    assert one["settling_orientation_s"].shape == (3, 2)
    assert int(one["n_updates"].min()) > 0


def _compute(calls):
    def compute(start, stop):
        calls.append((start, stop))
        items = np.arange(start, stop)
        return {"square": items.astype(float) ** 2, "pair": np.stack([items, -items], 1)}

    return compute


class Interrupted(Exception):
    pass


def test_run_chunks_resumes_without_recomputing(tmp_path):
    calls = []
    reference, stats = batch.run_chunks(_compute(calls), 10, 4, tmp_path / "a", progress=False)
    assert calls == [(0, 4), (4, 8), (8, 10)] and stats.computed == (0, 1, 2)
    np.testing.assert_array_equal(reference["square"], np.arange(10.0) ** 2)
    assert reference["pair"].shape == (10, 2)

    def stop_after_first(index):
        if index == 0:
            raise Interrupted

    calls.clear()
    with pytest.raises(Interrupted):
        batch.run_chunks(
            _compute(calls), 10, 4, tmp_path / "b", progress=False, on_chunk=stop_after_first
        )
    first = batch.chunk_path(tmp_path / "b", 0)
    assert first.exists() and not batch.chunk_path(tmp_path / "b", 1).exists()
    written = first.stat().st_mtime_ns
    calls.clear()
    resumed, stats = batch.run_chunks(_compute(calls), 10, 4, tmp_path / "b", resume=True)
    assert calls == [(4, 8), (8, 10)]
    assert stats.skipped == (0,) and stats.computed == (1, 2)
    assert first.stat().st_mtime_ns == written
    for name in reference:
        np.testing.assert_array_equal(resumed[name], reference[name])


def test_run_chunks_refuses_foreign_or_unasked_chunks(tmp_path):
    batch.run_chunks(_compute([]), 6, 3, tmp_path, fingerprint="abc", progress=False)
    with pytest.raises(ValueError, match="already holds 2 finished chunk"):
        batch.run_chunks(_compute([]), 6, 3, tmp_path, fingerprint="abc", progress=False)
    with pytest.raises(ValueError, match="fingerprint"):
        batch.run_chunks(_compute([]), 6, 3, tmp_path, fingerprint="xyz", resume=True)
    with pytest.raises(ValueError, match="chunk_size"):
        batch.run_chunks(_compute([]), 6, 2, tmp_path, fingerprint="abc", resume=True)
    calls = []
    done, stats = batch.run_chunks(
        _compute(calls), 6, 3, tmp_path, fingerprint="abc", resume=True, progress=False
    )
    assert calls == [] and stats.skipped == (0, 1)
    np.testing.assert_array_equal(done["square"], np.arange(6.0) ** 2)


def test_run_chunks_checks_what_compute_returns(tmp_path):
    with pytest.raises(ValueError, match="leading axis must be 3"):
        batch.run_chunks(lambda a, b: {"x": np.zeros(2)}, 3, 3, tmp_path, progress=False)
    with pytest.raises(ValueError, match="chunk_size"):
        batch.run_chunks(lambda a, b: {}, 3, 0, tmp_path, progress=False)


def test_max_updates_helpers():
    assert batch.default_max_updates(1.0) % 64 == 0
    assert batch.default_max_updates(1.0) >= 1000
    assert batch.exact_max_updates(np.array([3, 130])) == 192
    assert batch.exact_max_updates(0) == 64
