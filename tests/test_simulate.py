import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import observer as obs
from jaxscan import simulate as sim


def _scenario(duration, noise=False, sweep_time=0.25, **error):
    """The default scene with a faster pan (short runs see the cube) and the given error."""
    scenario = sim.default_scenario(noise=noise, duration=duration, variant="thesis")
    scanner = dataclasses.replace(scenario.scanner, sweep_time=sweep_time)
    scenario = dataclasses.replace(scenario, scanner=scanner)
    return eqx.tree_at(lambda s: s.initial_error, scenario, sim.InitialError(**error))


def test_ground_truth_sees_the_cube_and_the_room():
    scenario = _scenario(1.0, sweep_time=1.0)
    truth = sim.ground_truth(scenario)
    mesh = np.asarray(truth.mesh)
    ranges = np.asarray(truth.ranges)
    in_view = np.asarray(truth.in_view)
    assert np.all(np.isnan(ranges[~in_view]))
    on_cube = mesh == 0
    # About 35 cube hits per revolution (THESIS-NOTES) while the pan crosses the cube.
    per_revolution = on_cube.sum() / (scenario.n_steps / scenario.scanner.n_scans)
    assert 10 < per_revolution < 60
    # The nearest corner is at 0.5 - 0.05 sqrt(3), the silhouette a little beyond 0.5 m.
    assert np.all((ranges[on_cube] > 0.41) & (ranges[on_cube] < 0.56))
    assert np.all(ranges[mesh == 1] > 1.4)


def test_exact_initial_estimate_without_noise_stays_exact():
    result = sim.simulate(_scenario(0.5), save="decimated", save_every=256)
    history = result.history
    assert np.abs(np.asarray(history.orientation_error)).max() < 1e-6
    assert np.abs(np.asarray(history.position_error)).max() < 1e-9
    assert np.abs(np.asarray(history.size_error)).max() < 1e-9
    assert int(result.summary.n_updates) > 100


def test_orientation_and_size_converge_without_noise():
    axis = jnp.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    scenario = _scenario(2.0, sweep_time=1.0, rotation=jnp.deg2rad(20.0) * axis, size=0.3)
    summary = sim.simulate(scenario, save="summary").summary
    assert np.rad2deg(float(summary.final_orientation_error)) < 1.0
    assert abs(float(summary.final_size_error)) < 0.02
    assert not bool(summary.update_overflow)


def test_summary_only_equals_full_summary():
    scenario = _scenario(0.4, noise=True, rotation=jnp.array([0.2, 0.0, 0.1]), size=0.2)
    full = sim.simulate(scenario, save="full").summary
    summary = sim.simulate(scenario, save="summary").summary
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(summary), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)


def test_history_settling_agrees_with_metrics():
    from jaxscan import metrics

    scenario = _scenario(2.0, size=0.3)
    result = sim.simulate(scenario, obs.Gains(R=0.0), save="full")
    history = result.history
    settle = metrics.settling_time(jnp.abs(history.size_error), history.times)
    # The summary samples at updates only, the history at every step: they agree to one revolution.
    assert np.isfinite(float(settle))
    assert abs(float(settle) - float(result.summary.settling_size)) < 2 * 0.028


def test_batch_equals_one_by_one_and_same_key_same_result():
    scenario = _scenario(0.3, noise=True)
    keys = jax.random.split(jax.random.key(3), 3)
    errors = sim.InitialError(
        rotation=jnp.array([[0.2, 0, 0], [0, 0.3, 0], [0, 0, 0.1]]),
        position=jnp.zeros((3, 3)),
        size=jnp.array([0.1, -0.1, 0.3]),
        twist=jnp.zeros((3, 6)),
        wrench=jnp.zeros((3, 6)),
    )
    batch = sim.simulate_batch(scenario, keys=keys, initial_errors=errors, max_updates=512)
    for i in range(3):
        member = eqx.tree_at(
            lambda s: (s.key, s.initial_error),
            scenario,
            (keys[i], jax.tree.map(lambda x, i=i: x[i], errors)),
        )
        one = sim.simulate(member, save="summary", max_updates=512).summary
        for a, b in zip(jax.tree.leaves(batch.summary), jax.tree.leaves(one), strict=True):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b), rtol=1e-9, atol=1e-12)
    again = sim.simulate_batch(scenario, keys=keys, initial_errors=errors, max_updates=512)
    for a, b in zip(jax.tree.leaves(batch.summary), jax.tree.leaves(again.summary), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_batched_gains_and_many_scenarios():
    scenario = _scenario(0.2, rotation=jnp.array([0.2, 0.0, 0.0]))
    gains = obs.Gains(R=jnp.array([0.0, 0.01]), s=jnp.array([0.0, 0.0]))
    gains = jax.tree.map(lambda x: jnp.broadcast_to(x, (2,)), gains)
    batch = sim.simulate_batch(scenario, gains, batched_gains=True)
    errors = np.asarray(batch.summary.final_orientation_error)
    assert errors[1] < errors[0]
    many = sim.simulate_many([scenario, scenario], gains=obs.Gains(R=0.01, s=0.0))
    np.testing.assert_allclose(many.summary.final_orientation_error, errors[1], rtol=1e-9)


def test_bad_arguments_raise():
    scenario = _scenario(0.05)
    with pytest.raises(ValueError, match="save"):
        sim.simulate(scenario, save="everything")
    with pytest.raises(ValueError, match="save_every"):
        sim.simulate(scenario, save="decimated", save_every=0)
    with pytest.raises(ValueError, match="n_steps"):
        dataclasses.replace(scenario, n_steps=0)
    with pytest.raises(ValueError, match="max_updates"):
        jax.jit(lambda g: sim.simulate(scenario, g, save="summary").summary.n_updates)(obs.Gains())


def test_float32_batch_matches_float64():
    from jaxscan import config as config_lib

    results = {}
    for dtype in ("float32", "float64"):
        config = config_lib.config_from_dict(
            {
                "run": {"duration": 0.5, "dtype": dtype},
                "scanner": {"sweep_time": 0.25},
                "noise": {"model": "none"},
            }
        )
        scenario, gains = config_lib.build(config)
        errors = sim.InitialError(
            rotation=jnp.array([[0.3, 0.0, 0.1], [0.0, -0.2, 0.2]], dtype),
            position=jnp.zeros((2, 3), dtype),
            size=jnp.array([0.3, -0.2], dtype),
            twist=jnp.zeros((2, 6), dtype),
            wrench=jnp.zeros((2, 6), dtype),
        )
        batch = sim.simulate_batch(scenario, gains, initial_errors=errors)
        assert batch.summary.final_orientation_error.dtype == jnp.dtype(dtype)
        results[dtype] = batch.summary
    single, double = results["float32"], results["float64"]
    np.testing.assert_allclose(
        np.rad2deg(single.final_orientation_error),
        np.rad2deg(double.final_orientation_error),
        atol=0.2,
    )
    np.testing.assert_allclose(single.final_size_error, double.final_size_error, atol=5e-3)
    np.testing.assert_array_equal(single.n_updates, double.n_updates)


def test_bias_compensation_removes_the_one_face_size_bias():
    from jaxscan import config as config_lib

    finals = {}
    for compensate in (False, True):
        config = config_lib.config_from_dict(
            {
                "scene": {"faces_visible": 1},
                "noise": {"walk": False},
                "observer": {"variant": "thesis", "bias_compensation": compensate},
                "initial_error": {"rotation_deg": 0.0, "size": 0.3},
                "gains": {"R": 0.0, "s": 0.003},
                "run": {"duration": 4.0},
            }
        )
        scenario, gains = config_lib.build(config)
        finals[compensate] = float(
            sim.simulate(scenario, gains, save="summary").summary.final_size_error
        )
    # Table 5.1's -18 mm head-on bias makes the face look nearer, the cube bigger.
    assert finals[False] > 0.10
    assert abs(finals[True]) < 0.005


def test_batch_last_path_equals_vmap_path(monkeypatch):
    """`simulate_batch` takes the batch-last path (gated noise and separation, `lanes`) for the
    thesis observer; it is the same observer as the batch-first `vmap` path, with batched
    gains and noise on (float64)."""
    scenario = _scenario(0.3, noise=True, rotation=jnp.array([0.2, 0.0, 0.1]), size=0.2)
    keys = jax.random.split(jax.random.key(5), 4)
    gains = jax.tree.map(
        lambda x: jnp.asarray(x) * jnp.array([0.5, 1.0, 2.0, 4.0]), obs.Gains(R=0.005, s=0.003)
    )
    assert sim._lanes_apply(scenario, "summary", gains, keys)
    assert not sim._lanes_apply(scenario, "decimated", gains, keys)
    fast = sim.simulate_batch(scenario, gains, keys=keys, batched_gains=True)
    errors = jax.tree.map(lambda x: jnp.broadcast_to(x, (4,) + x.shape), scenario.initial_error)
    reference = sim._simulate_batch_vmap(scenario, gains, keys, errors, True, "summary", 64, None)
    assert int(np.min(fast.summary.n_updates)) > 50
    for name in reference.summary.__dataclass_fields__:
        a = np.asarray(getattr(fast.summary, name))
        b = np.asarray(getattr(reference.summary, name))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=name)
    # The final observer state too (history slots, step and the estimate).
    for a, b in zip(jax.tree.leaves(fast.final), jax.tree.leaves(reference.final), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    # Split into chunks run from threads (3 chunks of 2, the last padded): each member's
    # result is the unsplit one's.
    monkeypatch.setattr(sim, "_MIN_CHUNK", 1)
    monkeypatch.setattr(sim, "_cpu_count", lambda: 3)
    assert [list(c) for c in sim._lane_chunks(4)] == [[0, 1], [2, 3], [3, 3]]
    split = sim.simulate_batch(scenario, gains, keys=keys, batched_gains=True)
    for a, b in zip(jax.tree.leaves(split), jax.tree.leaves(fast), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    # Inside a user's jit the gated steps cannot be chosen on the host: the vmap path runs.
    calls = []
    monkeypatch.setattr(sim, "_simulate_batch_lanes", lambda *a: calls.append(a))

    def size_error(g):
        result = sim.simulate_batch(scenario, g, keys=keys, batched_gains=True, max_updates=512)
        return result.summary.final_size_error

    traced = jax.jit(size_error)(gains)
    assert not calls
    np.testing.assert_allclose(traced, fast.summary.final_size_error, rtol=1e-9, atol=1e-12)


def test_batch_last_path_float32_and_gradient():
    """float32: the batch-last path and the vmap path agree to float32 rounding on converging
    runs; `lanes.supports` only claims the thesis observer with current predictions; the
    batch-last summary has finite gradients with respect to the gains."""
    from jaxscan import config as config_lib
    from jaxscan import lanes

    config = config_lib.config_from_dict(
        {
            "observer": {"variant": "thesis", "bias_compensation": False},
            "run": {"duration": 0.5, "dtype": "float32"},
            "scanner": {"sweep_time": 0.25},
        }
    )
    scenario, gains = config_lib.build(config)
    keys = jax.random.split(jax.random.key(2), 3)
    errors = sim.InitialError(
        rotation=jnp.array([[0.3, 0.0, 0.1], [0.0, -0.2, 0.2], [0.1, 0.1, 0.0]], jnp.float32),
        position=jnp.zeros((3, 3), jnp.float32),
        size=jnp.array([0.3, -0.2, 0.1], jnp.float32),
        twist=jnp.zeros((3, 6), jnp.float32),
        wrench=jnp.zeros((3, 6), jnp.float32),
    )
    fast = sim.simulate_batch(scenario, gains, keys=keys, initial_errors=errors).summary
    reference = sim._simulate_batch_vmap(
        scenario, gains, keys, errors, False, "summary", 64, None
    ).summary
    assert fast.final_orientation_error.dtype == jnp.float32
    np.testing.assert_array_equal(fast.n_updates, reference.n_updates)
    np.testing.assert_allclose(
        np.rad2deg(fast.final_orientation_error),
        np.rad2deg(reference.final_orientation_error),
        atol=0.05,
    )
    np.testing.assert_allclose(fast.final_size_error, reference.final_size_error, atol=1e-4)
    np.testing.assert_allclose(fast.mean_size_error, reference.mean_size_error, atol=1e-4)

    assert lanes.supports(scenario.observer)
    for change in ({"variant": "robust", "window_size": 64}, {"predictions": "stored"}):
        assert not lanes.supports(dataclasses.replace(scenario.observer, **change))

    truth = sim._ground_truth_jit(scenario, sim._eager_rays(scenario))
    from jaxscan import gated as gated_lib

    gated = gated_lib.gate_steps(scenario, truth)
    measured, flags = sim._measure_gated_batch(scenario, truth, gated, keys)
    max_updates = sim._count_updates(flags)

    def loss(g):
        summary, _ = sim._observe_lanes(
            scenario, g, truth, gated, measured, flags, errors, False, max_updates
        )
        return jnp.sum(summary.mean_size_error + summary.mean_orientation_error)

    grads = jax.grad(loss)(obs.Gains(R=0.005, s=0.003))
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree.leaves(grads))
    assert float(jnp.abs(grads.s)) > 0
