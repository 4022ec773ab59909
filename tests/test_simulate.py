"""`simulate`: ground truth, the one-scenario run, batches (the batch-last `lanes` path against
the batch-first `vmap` path) and `simulate_many`.

Compiling is most of the cost (5-50 s a program on the 2-core machine; running one is well
under a second), so the tests share one static structure: the thesis observer on the
default scene, DURATION s (one pan loop), the Hokuyo noise model (noise-free runs use it
with zero coefficients, no walk and no drop-outs: the same program, measured = true ranges
exactly), every observer scan MAX_UPDATES long and batches of BATCH with batched gains.
Only traced values (gains, initial errors, keys, the target's pose) differ between tests,
so each program is compiled once. (The chunk-split test runs tests/test_segmented.py's
0.3 s one-piece batch instead, see there.)
"""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import batch_paths, chunks, mesh, run_setup
from jaxscan import config as config_lib
from jaxscan import observer as obs
from jaxscan import simulate as sim

DURATION = 2.0  # 73142 steps, ~1860 updates: the converging runs need ~2 s of them
MAX_UPDATES = 2048
BATCH = 4
# `simulate_batch` runs longer batches (64 scan lines by default) in segments
# (tests/test_segmented.py): these tests run the one-piece batch-last path.
ONE_PIECE = 72 * 1024


@functools.cache
def _base(dtype="float64", faces_visible=3, bias_compensation=False):
    """(Scenario, Gains) of the configuration: the thesis observer, DURATION s."""
    data = {
        "observer": {"variant": "thesis", "bias_compensation": bias_compensation},
        "run": {"duration": DURATION, "dtype": dtype},
        "scene": {"faces_visible": faces_visible},
    }
    return config_lib.build(config_lib.config_from_dict(data))


def _quiet(model):
    """The noise model with zero coefficients, no walk and no drop-outs (same structure)."""
    zero = jnp.zeros_like(model.a)
    return eqx.tree_at(
        lambda m: (m.a, m.b, m.walk_step, m.dropout_range),
        model,
        (zero, zero, jnp.zeros_like(model.walk_step), jnp.full_like(model.dropout_range, jnp.inf)),
    )


def _error(rotation=(0.0, 0.0, 0.0), size=0.0, dtype="float64", batch=None):
    shape = () if batch is None else (batch,)
    rotation = jnp.broadcast_to(jnp.asarray(rotation, dtype), shape + (3,))
    return sim.InitialError(
        rotation=rotation,
        position=jnp.zeros(shape + (3,), dtype),
        size=jnp.broadcast_to(jnp.asarray(size, dtype), shape),
        twist=jnp.zeros(shape + (6,), dtype),
        wrench=jnp.zeros(shape + (6,), dtype),
    )


def _scenario(noise=True, dtype="float64", **error):
    """The shared scenario with the given initial error (`_error`)."""
    scenario, _ = _base(dtype)
    if not noise:
        scenario = dataclasses.replace(scenario, noise=_quiet(scenario.noise))
    return eqx.tree_at(lambda s: s.initial_error, scenario, _error(dtype=dtype, **error))


def _keys(seed=5):
    return jax.random.split(jax.random.key(seed), BATCH)


def _batched(gains, scale=(1.0,) * BATCH):
    """Gains with a leading axis BATCH: `gains` times `scale`."""
    return jax.tree.map(lambda x: jnp.asarray(x) * jnp.asarray(scale, jnp.asarray(x).dtype), gains)


def _assert_trees_close(a, b, rtol, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


# ------------------------------------------------------------------------- one scenario


def test_ground_truth_sees_the_cube_and_the_room():
    scenario = _scenario()
    # `simulate_batch`'s jitted `ground_truth` (the program the batch tests use).
    truth = batch_paths._ground_truth_jit(scenario, run_setup.eager_rays(scenario))
    mesh_index = np.asarray(truth.mesh)
    ranges = np.asarray(truth.ranges)
    in_view = np.asarray(truth.in_view)
    assert np.all(np.isnan(ranges[~in_view]))
    on_cube = mesh_index == 0
    # About 35 cube hits per revolution (THESIS-NOTES) while the pan crosses the cube (26
    # over the whole run, the cube crossed once a sweep).
    per_revolution = on_cube.sum() / (scenario.n_steps / scenario.scanner.n_scans)
    assert 10 < per_revolution < 60
    # The nearest corner is at 0.5 - 0.05 sqrt(3), the silhouette a little beyond 0.5 m.
    assert np.all((ranges[on_cube] > 0.41) & (ranges[on_cube] < 0.56))
    assert np.all(ranges[mesh_index == 1] > 1.4)


def test_measurements_do_not_depend_on_the_observer():
    # Ground truth, noise and separation read only the observer's separation settings:
    # scenarios that differ in the variant, its options or the bias model map to one
    # measurement scenario (one compiled `prepare`), and give the same values.
    scenario = _scenario()
    thesis = eqx.tree_at(
        lambda s: s.observer,
        scenario,
        dataclasses.replace(scenario.observer, variant="thesis", options=None, bias_model=None),
    )
    canonical = [sim.measurement_scenario(s) for s in (scenario, thesis)]
    assert jax.tree.structure(canonical[0]) == jax.tree.structure(canonical[1])
    assert canonical[0].observer.delta_max == scenario.observer.delta_max
    leaves = [jax.tree.leaves(sim.prepare(s)) for s in (scenario, thesis)]
    for a, b in zip(*leaves, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_exact_initial_estimate_without_noise_stays_exact():
    scenario = _scenario(noise=False)
    truth, measured, _ = sim.prepare(scenario)
    np.testing.assert_array_equal(measured, truth.ranges)  # noise-free: the true ranges
    result = sim.simulate(scenario, save="decimated", save_every=256, max_updates=MAX_UPDATES)
    history = result.history
    assert np.abs(np.asarray(history.orientation_error)).max() < 1e-6
    assert np.abs(np.asarray(history.position_error)).max() < 1e-9
    assert np.abs(np.asarray(history.size_error)).max() < 1e-9
    assert int(result.summary.n_updates) > 100


def test_orientation_and_size_converge_without_noise():
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    scenario = _scenario(noise=False, rotation=np.deg2rad(20.0) * axis, size=0.3)
    summary = sim.simulate(scenario, save="summary", max_updates=MAX_UPDATES).summary
    assert np.rad2deg(float(summary.final_orientation_error)) < 1.0
    assert abs(float(summary.final_size_error)) < 0.02
    assert not bool(summary.update_overflow)


def test_summary_only_equals_full_summary():
    scenario = _scenario(rotation=(0.2, 0.0, 0.1), size=0.2)
    full = sim.simulate(scenario, save="full", max_updates=MAX_UPDATES).summary
    summary = sim.simulate(scenario, save="summary", max_updates=MAX_UPDATES).summary
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(summary), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)


def test_history_settling_agrees_with_metrics():
    from jaxscan import metrics

    scenario = _scenario(noise=False, size=0.3)
    result = sim.simulate(scenario, obs.Gains(R=0.0), save="full", max_updates=MAX_UPDATES)
    history = result.history
    settle = metrics.settling_time(jnp.abs(history.size_error), history.times)
    # The summary samples at updates only, the history at every step: they agree to one revolution.
    assert np.isfinite(float(settle))
    assert abs(float(settle) - float(result.summary.settling_size)) < 2 * 0.028


def test_bias_compensation_removes_the_one_face_size_bias():
    finals = {}
    for compensate in (False, True):
        scenario, _ = _base(faces_visible=1, bias_compensation=compensate)
        scenario = eqx.tree_at(
            lambda s: (s.noise.walk_step, s.initial_error),
            scenario,
            (jnp.zeros_like(scenario.noise.walk_step), _error(size=0.3)),
        )
        # 4x the default size gain: the compensated size converges within DURATION.
        gains = obs.Gains(R=0.0, s=0.012)
        summary = sim.simulate(scenario, gains, save="summary", max_updates=MAX_UPDATES).summary
        finals[compensate] = float(summary.final_size_error)
    # Table 5.1's -18 mm head-on bias makes the face look nearer, the cube bigger.
    # Measured (2 s, s = 0.012): 0.191 without, -0.0022 with compensation.
    assert finals[False] > 0.10
    assert abs(finals[True]) < 0.005


def test_bad_arguments_raise():
    scenario = _scenario()
    with pytest.raises(ValueError, match="save"):
        sim.simulate(scenario, save="everything")
    with pytest.raises(ValueError, match="save_every"):
        sim.simulate(scenario, save="decimated", save_every=0)
    with pytest.raises(ValueError, match="n_steps"):
        dataclasses.replace(scenario, n_steps=0)
    with pytest.raises(ValueError, match="max_updates"):
        jax.jit(lambda g: sim.simulate(scenario, g, save="summary").summary.n_updates)(obs.Gains())


# ------------------------------------------------------------------------------ batches


def test_batch_equals_one_by_one_and_same_key_same_result():
    scenario = _scenario()
    keys = jax.random.split(jax.random.key(3), BATCH)
    errors = sim.InitialError(
        rotation=jnp.array([[0.2, 0, 0], [0, 0.3, 0], [0, 0, 0.1], [0.1, 0.1, 0]]),
        position=jnp.zeros((BATCH, 3)),
        size=jnp.array([0.1, -0.1, 0.3, 0.0]),
        twist=jnp.zeros((BATCH, 6)),
        wrench=jnp.zeros((BATCH, 6)),
    )
    gains = _batched(obs.Gains())

    def run():
        return sim.simulate_batch(
            scenario,
            gains,
            keys=keys,
            initial_errors=errors,
            batched_gains=True,
            max_updates=MAX_UPDATES,
            segment_steps=ONE_PIECE,
        )

    batch = run()
    for i in range(BATCH):
        member = eqx.tree_at(
            lambda s: (s.key, s.initial_error),
            scenario,
            (keys[i], jax.tree.map(lambda x, i=i: x[i], errors)),
        )
        one = sim.simulate(member, save="summary", max_updates=MAX_UPDATES).summary
        for a, b in zip(jax.tree.leaves(batch.summary), jax.tree.leaves(one), strict=True):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b), rtol=1e-9, atol=1e-12)
    again = run()
    for a, b in zip(jax.tree.leaves(batch.summary), jax.tree.leaves(again.summary), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_batched_gains_and_many_scenarios():
    scenario = _scenario(noise=False, rotation=(0.2, 0.0, 0.0))
    gains = obs.Gains(R=jnp.array([0.0, 0.01, 0.0, 0.01]), s=jnp.zeros(BATCH))
    gains = jax.tree.map(lambda x: jnp.broadcast_to(x, (BATCH,)), gains)
    batch = sim.simulate_batch(
        scenario, gains, batched_gains=True, max_updates=MAX_UPDATES, segment_steps=ONE_PIECE
    )
    errors = np.asarray(batch.summary.final_orientation_error)
    assert errors[1] < errors[0]
    many = sim.simulate_many(
        [scenario, scenario], gains=obs.Gains(R=0.01, s=0.0), max_updates=MAX_UPDATES
    )
    np.testing.assert_allclose(many.summary.final_orientation_error, errors[1], rtol=1e-9)


def test_batch_last_path_equals_vmap_path(monkeypatch):
    """`simulate_batch` takes the batch-last path (gated noise and separation, `lanes`) for the
    thesis observer; it is the same observer as the batch-first `vmap` path, with batched
    gains and noise on (float64). Inside a user's jit the gated steps cannot be chosen on
    the host: the vmap path runs there, and is the reference."""
    scenario = _scenario(rotation=(0.2, 0.0, 0.1), size=0.2)
    keys = _keys()
    gains = _batched(obs.Gains(R=0.005, s=0.003), (0.5, 1.0, 2.0, 4.0))
    assert batch_paths.lanes_applies(scenario, "summary", gains, keys)
    assert not batch_paths.lanes_applies(scenario, "decimated", gains, keys)
    fast = sim.simulate_batch(
        scenario,
        gains,
        keys=keys,
        batched_gains=True,
        max_updates=MAX_UPDATES,
        segment_steps=ONE_PIECE,
    )
    calls = []
    monkeypatch.setattr(batch_paths, "lanes_path", lambda *a: calls.append(a))

    @jax.jit
    def traced(g):
        result = sim.simulate_batch(
            scenario,
            g,
            keys=keys,
            batched_gains=True,
            max_updates=MAX_UPDATES,
            segment_steps=ONE_PIECE,
        )
        return result.summary, result.final

    summary, final = traced(gains)
    assert not calls
    assert int(np.min(fast.summary.n_updates)) > 300
    assert not np.any(np.asarray(fast.summary.update_overflow))
    for name in summary.__dataclass_fields__:
        a = np.asarray(getattr(fast.summary, name))
        b = np.asarray(getattr(summary, name))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=name)
    # The final observer state too (history slots, step and the estimate).
    _assert_trees_close(fast.final, final, rtol=1e-9, atol=1e-12)


def test_batch_last_path_split_into_chunks(monkeypatch):
    """Split into chunks run from threads (3 chunks of 2, the last padded): each member's
    result is the unsplit one's. On a 0.3 s run with a 0.25 s pan (tests/test_segmented.py's
    one-piece run, the same program): over DURATION's ~1860 updates the programs of 2 and 4
    lanes round apart by ~3e-11 relative (measured), beyond this comparison's 1e-12."""
    scenario = sim.default_scenario(noise=True, duration=0.3, variant="thesis")
    scanner = dataclasses.replace(scenario.scanner, sweep_time=0.25)
    scenario = dataclasses.replace(scenario, scanner=scanner)
    error = sim.InitialError(rotation=jnp.array([0.2, 0.0, 0.1]), size=0.2)
    scenario = eqx.tree_at(lambda s: s.initial_error, scenario, error)
    keys = jax.random.split(jax.random.key(5), 4)
    gains = _batched(obs.Gains(R=0.005, s=0.003), (0.5, 1.0, 2.0, 4.0))

    def run():
        return sim.simulate_batch(scenario, gains, keys=keys, batched_gains=True)

    fast = run()
    assert int(np.min(fast.summary.n_updates)) > 200
    monkeypatch.setattr(chunks, "_MIN_CHUNK", 1)
    monkeypatch.setattr(chunks, "_cpu_count", lambda: 3)
    assert [list(c) for c in chunks.lane_chunks(4)] == [[0, 1], [2, 3], [3, 3]]
    split = run()
    _assert_trees_close(split, fast, rtol=1e-12, atol=1e-15)


def test_gated_path_equals_vmap_path(monkeypatch):
    """Observers without a window that the batch-last path does not implement (the default
    recursive one, ekf, ...) take the gated path: noise and separation at the gated steps
    only, the observer `vmap`ped, chunked over the cores. It runs what the dense `vmap`
    path runs (noise and walk on, float64; split into a chunk of 2 and a padded one here):
    the gated noise is the unbatched dense draw bit for bit, while the dense draw under
    `vmap` moves by an ulp at a few steps, so the runs agree to rounding, not bitwise."""
    scenario = sim.default_scenario(duration=0.3)
    assert scenario.observer.variant == "recursive"
    errors = _error(rotation=(0.3, -0.1, 0.2), size=0.2, batch=3)
    errors = dataclasses.replace(errors, size=jnp.array([0.2, -0.1, 0.0]))
    keys = _keys()[:3]
    assert batch_paths.gated_applies(scenario, "summary", keys, errors)
    assert not batch_paths.gated_applies(scenario, "decimated", keys, errors)
    windowed = sim.default_scenario(duration=0.3, variant="robust")
    assert not batch_paths.gated_applies(windowed, "summary", keys, errors)
    monkeypatch.setattr(chunks, "_MIN_CHUNK", 1)
    monkeypatch.setattr(chunks, "_cpu_count", lambda: 2)
    assert [list(c) for c in chunks.lane_chunks(3)] == [[0, 1], [2, 2]]
    gated = sim.simulate_batch(scenario, keys=keys, initial_errors=errors)
    gains = obs.default_gains("recursive")
    reference = batch_paths.vmap_path(
        sim.resolve_observer(scenario, gains), gains, keys, errors, False, "summary", 64, None
    )
    assert int(np.min(gated.summary.n_updates)) > 100
    np.testing.assert_array_equal(gated.summary.n_updates, reference.summary.n_updates)
    _assert_trees_close(gated.summary, reference.summary, rtol=1e-9, atol=1e-12)
    _assert_trees_close(gated.final, reference.final, rtol=1e-9, atol=1e-12)


def _float32_case():
    scenario, gains = _base("float32")
    errors = sim.InitialError(
        rotation=jnp.array(
            [[0.3, 0.0, 0.1], [0.0, -0.2, 0.2], [0.1, 0.1, 0.0], [-0.1, 0.2, 0.1]], jnp.float32
        ),
        position=jnp.zeros((BATCH, 3), jnp.float32),
        size=jnp.array([0.3, -0.2, 0.1, 0.2], jnp.float32),
        twist=jnp.zeros((BATCH, 6), jnp.float32),
        wrench=jnp.zeros((BATCH, 6), jnp.float32),
    )
    return scenario, errors, _keys(2), _batched(gains)


def test_float32_batch_matches_float64():
    """The same noise-free batch in float32 and float64 (batch-last path): float32 results,
    within float32 rounding of the float64 ones, the same update counts."""
    scenario32, errors32, keys, gains32 = _float32_case()
    scenario32 = dataclasses.replace(scenario32, noise=_quiet(scenario32.noise))
    errors64 = jax.tree.map(lambda x: x.astype(jnp.float64), errors32)
    gains64 = _batched(_base()[1])
    results = {}
    for dtype, scenario, errors, gains in (
        ("float32", scenario32, errors32, gains32),
        ("float64", _scenario(noise=False), errors64, gains64),
    ):
        batch = sim.simulate_batch(
            scenario,
            gains,
            keys=keys,
            initial_errors=errors,
            batched_gains=True,
            max_updates=MAX_UPDATES,
            segment_steps=ONE_PIECE,
        )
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


def test_batch_last_path_float32():
    """float32: the batch-last path and the vmap path agree to float32 rounding on converging
    runs; `lanes.supports` only claims the thesis observer with current predictions."""
    from jaxscan import lanes

    scenario, errors, keys, gains = _float32_case()
    fast = sim.simulate_batch(
        scenario,
        gains,
        keys=keys,
        initial_errors=errors,
        batched_gains=True,
        max_updates=MAX_UPDATES,
        segment_steps=ONE_PIECE,
    ).summary
    reference = batch_paths.vmap_path(
        scenario, gains, keys, errors, True, "summary", 64, MAX_UPDATES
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


def test_batch_last_path_gradient_float32():
    """The batch-last summary (`_observe_lanes` on the gated inputs, float32) has finite
    gradients with respect to the gains, nonzero for the paths in use. A small program (the
    gradient's compilation grows with it): a tetrahedron with no symmetry as the observer's
    target, on the cube's measurements."""
    from jaxscan import gated as gated_lib

    scenario, errors, keys, _ = _float32_case()
    truth = batch_paths._ground_truth_jit(scenario, run_setup.eager_rays(scenario))
    gated = gated_lib.gate_steps(scenario, truth)
    measured, flags = batch_paths._measure_gated_batch(scenario, truth, gated, keys)
    max_updates = run_setup.count_updates(flags)
    target = mesh.tetrahedron(1.0, dtype=jnp.float32)
    observer = dataclasses.replace(scenario.observer, target=target)
    scenario = dataclasses.replace(
        scenario, observer=observer, symmetry=jnp.eye(3, dtype=jnp.float32)[None]
    )

    def loss(g):
        summary, _ = batch_paths._observe_lanes(
            scenario, g, truth, gated, measured, flags, errors, False, max_updates
        )
        return jnp.sum(summary.mean_size_error + summary.mean_orientation_error)

    grads = jax.grad(loss)(obs.Gains(R=0.005, p=0.001, s=0.003, omega=0.001, v=0.001))
    values = np.array([float(getattr(grads, name)) for name in obs.Gains.names()])
    assert np.all(np.isfinite(values)) and np.all(values[[0, 3, 6]] != 0), values


def test_checkpointed_updates_give_the_same_gradient():
    """`observe(..., checkpoint=True)` (each update recomputed in the reverse pass, as the
    tuner runs it) gives the gradient of the plain scan, to rounding."""
    config = config_lib.config_from_dict(
        {
            "scanner": {"pan_half_angle_deg": 3.0},
            "noise": {"model": "none"},
            "observer": {"variant": "thesis", "bias_compensation": False},
            "run": {"duration": 0.1, "dtype": "float64"},
        }
    )
    scenario, _ = config_lib.build(config)
    truth, measured, is_target = sim.prepare(scenario)
    max_updates = run_setup.count_updates(is_target)

    def loss(gains, checkpoint):
        summary = sim.observe(
            scenario,
            gains,
            truth,
            measured,
            save="summary",
            max_updates=max_updates,
            checkpoint=checkpoint,
        ).summary
        return summary.mean_orientation_error + summary.mean_size_error

    gains = obs.Gains(R=0.005, p=0.001, s=0.003, omega=0.001, v=0.001)
    plain, stored = jax.value_and_grad(lambda g: loss(g, False))(gains)
    again, recomputed = jax.value_and_grad(lambda g: loss(g, True))(gains)
    np.testing.assert_allclose(float(again), float(plain), rtol=1e-12)
    for name in obs.Gains.names():
        np.testing.assert_allclose(
            float(getattr(recomputed, name)), float(getattr(stored, name)), rtol=1e-9, atol=1e-15
        )
    assert float(recomputed.s) != 0 and float(recomputed.R) != 0


def test_the_rays_memo_holds_arrays_after_a_traced_call():
    # A `jit` or `grad` of a function that closes over the scenario computes its rays inside
    # the trace; what the memo keeps must be arrays all the same (a tracer kept there leaks
    # into the next simulation of the same scanner).
    scenario = _scenario(noise=False)
    run_setup.cached_rays.cache_clear()
    try:
        dtype = jnp.dtype(scenario.motion.S.dtype)
        traced = jax.jit(lambda x: run_setup.cached_rays(scenario.scanner, 100, dtype)[1] * x)
        traced(2.0)
        jax.grad(lambda x: jnp.sum(run_setup.cached_rays(scenario.scanner, 101, dtype)[1] * x))(2.0)
        for n in (100, 101):
            leaves = jax.tree.leaves(run_setup.cached_rays(scenario.scanner, n, dtype))
            assert not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)
            want = sim.scenario_rays(dataclasses.replace(scenario, n_steps=n))
            for got, expected in zip(leaves, want, strict=True):
                np.testing.assert_array_equal(got, expected)
    finally:
        run_setup.cached_rays.cache_clear()
