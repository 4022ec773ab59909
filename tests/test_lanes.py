"""`lanes.observe_summary` (batch-last) against the vmap path, `batch_paths._observe_batch`.

Both observers run on the same gathered inputs, built as `simulate.simulate_batch` builds
them. Compiling is most of the cost (5-20 s a program on the 2-core machine), so the cases
share programs: one ground-truth cast (the benchmark scene, 1 s, float64; the float32 case
casts its arrays), and one observer program for the three float64 cases of the base
configuration, where `lanes` runs under `eqx.filter_jit` with the scenario traced (its
traced-mesh path); the float32 case and the observer-options case close over their
scenario (the mesh baked in as constants, the path `observe_summary` takes when jitted
with a concrete scenario). The gradient with respect to the gains is tested through
`batch_paths._observe_lanes`, on a tetrahedron target, in tests/test_simulate.py.
"""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import batch_paths, lanes, mesh, run_setup
from jaxscan import config as config_lib
from jaxscan import observer as obs
from jaxscan import simulate as sim

ERROR_FIELDS = (
    "final_orientation_error",
    "final_position_error",
    "final_size_error",
    "mean_orientation_error",
    "mean_position_error",
    "mean_size_error",
)
SETTLING_FIELDS = ("settling_orientation", "settling_position", "settling_size")
BATCH = 8
MAX_UPDATES = 1024  # 1 s of the benchmark scan: ~931 updates a member
TWIST = (0.1, -0.2, 0.5, 0.01, 0.0, -0.02)  # the rotating target's body twist


def _scenario(dtype="float64", **sections):
    """The benchmark scenario (benchmarks/bench_simulate.py, 1 s): thesis observer, no bias
    compensation, Hokuyo noise; `sections` override the configuration."""
    data = {
        "observer": {"variant": "thesis", "bias_compensation": False},
        "run": {"duration": 1.0, "dtype": dtype},
    }
    for name, values in sections.items():
        data[name] = {**data.get(name, {}), **values}
    return config_lib.build(config_lib.config_from_dict(data))


def _initial_errors(dtype, seed, batch=BATCH):
    """Random rotation axes, 5-25 deg, and size errors in +-30 % (the benchmark's batch)."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(batch, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.deg2rad(rng.uniform(5, 25, size=(batch, 1)))
    return sim.InitialError(
        rotation=jnp.asarray(axes * angles, dtype),
        position=jnp.zeros((batch, 3), dtype),
        size=jnp.asarray(rng.uniform(-0.3, 0.3, size=batch), dtype),
        twist=jnp.zeros((batch, 6), dtype),
        wrench=jnp.zeros((batch, 6), dtype),
    )


@functools.cache
def _prepared(motion: str):
    """(truth, measured, is_target, keys) of the float64 scene: the benchmark's noisy
    measurements ("noisy"), or noise-free ones of the stationary ("still") or the
    rotating ("turning") target, all from one compiled cast: noise-free is the noise model
    with zero coefficients, zero walk and no drop-outs (measured = true ranges exactly)."""
    kind, twist = ("twist", TWIST) if motion == "turning" else ("stationary", (0.0,) * 6)
    scenario, _ = _scenario(motion={"kind": kind, "twist": twist})
    if motion != "noisy":
        model = scenario.noise
        zero = jnp.zeros_like(model.a)
        model = eqx.tree_at(
            lambda m: (m.a, m.b, m.walk_step, m.dropout_range),
            model,
            (
                zero,
                zero,
                jnp.zeros_like(model.walk_step),
                jnp.full_like(model.dropout_range, jnp.inf),
            ),
        )
        scenario = dataclasses.replace(scenario, noise=model)
    keys = jax.random.split(jax.random.key(11), BATCH)
    truth, measured, is_target = batch_paths._prepare_batch(
        scenario, keys, run_setup.eager_rays(scenario)
    )
    if motion != "noisy":
        np.testing.assert_array_equal(measured, jnp.broadcast_to(truth.ranges, measured.shape))
    assert int(jnp.max(jnp.sum(is_target, axis=1))) <= MAX_UPDATES
    return truth, measured, is_target, keys


@functools.partial(jax.jit, static_argnums=0)
def _gather_jit(n_scans, truth, measured, is_target):
    def one(member_measured, member_is_target):
        count = jnp.sum(member_is_target)
        (update_steps,) = jnp.nonzero(member_is_target, size=MAX_UPDATES, fill_value=0)
        active = jnp.arange(MAX_UPDATES) < count
        inputs = obs.gather_inputs(
            update_steps.astype(jnp.int32),
            active,
            truth.origins,
            truth.directions,
            member_measured,
            member_is_target,
            truth.in_view,
            n_scans,
        )
        return inputs, count

    return jax.vmap(one)(measured, is_target)


def _gather(scenario, truth, measured, is_target):
    """The (B, K) inputs and (B,) counts exactly as `engine.run_member` gathers them."""
    return _gather_jit(scenario.observer.n_scans, truth, measured, is_target)


def _reference(scenario, gains, prepared, errors, batched_gains):
    truth, measured, is_target, keys = prepared
    # The observers do not read the noise model: dropped, so that all cases share a program.
    scenario = dataclasses.replace(scenario, noise=None)
    return batch_paths._observe_batch(
        scenario,
        gains,
        truth,
        measured,
        is_target,
        keys,
        errors,
        batched_gains,
        MAX_UPDATES,
        "summary",
        64,
    ).summary


_traced = eqx.filter_jit(lanes.observe_summary)


def _check(reference, out, *, rtol, atol):
    """Errors to the tolerances, settling times and update counts equal. Returns the
    largest absolute difference of each error field."""
    differences = {}
    for name in ERROR_FIELDS:
        a = np.asarray(getattr(reference, name))
        b = np.asarray(getattr(out, name))
        assert b.dtype == a.dtype and b.shape == a.shape == (BATCH,)
        np.testing.assert_allclose(b, a, rtol=rtol, atol=atol.get(name, 0.0), err_msg=name)
        differences[name] = float(np.max(np.abs(a.astype(float) - b)))
    for name in SETTLING_FIELDS:
        np.testing.assert_array_equal(getattr(out, name), getattr(reference, name), err_msg=name)
    np.testing.assert_array_equal(out.n_updates, reference.n_updates)
    np.testing.assert_array_equal(out.update_overflow, reference.update_overflow)
    return differences


EXACT = dict.fromkeys(ERROR_FIELDS, 1e-15)  # float64: rtol 1e-9, atol only for zeros


def _batched(gains):
    return jax.tree.map(lambda g: jnp.broadcast_to(jnp.asarray(g, jnp.float64), (BATCH,)), gains)


def test_supports_only_the_thesis_observer():
    scenario, _ = _scenario()
    config = scenario.observer
    assert lanes.supports(config)
    assert lanes.supports(dataclasses.replace(config, quarter_pi_rule=False, min_size=0.05))
    robust, _ = _scenario(observer={"variant": "robust"})
    assert not lanes.supports(robust.observer)
    assert not lanes.supports(dataclasses.replace(config, predictions="stored"))
    assert not lanes.supports(dataclasses.replace(config, window_size=4))
    assert not lanes.supports(dataclasses.replace(config, relaxation_temperature=0.01))
    with pytest.raises(ValueError, match="supports variant 'thesis'"):
        lanes.observe_summary(robust, obs.Gains(), None, None, None, None)


def test_float64_benchmark_batch_equals_the_vmap_path():
    scenario, gains = _scenario()
    prepared = _prepared("noisy")
    errors = _initial_errors(jnp.float64, seed=1)
    # Batched gains: the defaults for half the members, stronger ones for the others.
    gains = _batched(gains)
    gains = dataclasses.replace(gains, R=gains.R.at[4:].set(0.01), s=gains.s.at[4:].set(0.005))
    reference = _reference(scenario, gains, prepared, errors, True)
    inputs, count = _gather(scenario, *prepared[:3])
    out = _traced(scenario, gains, prepared[0], inputs, count, errors, batched_gains=True)
    _check(reference, out, rtol=1e-9, atol=EXACT)
    assert np.all(np.asarray(out.n_updates) > 900)
    # `lanes.batch_inputs` gathers the same inputs.
    mine = jax.jit(lanes.batch_inputs, static_argnums=4)(scenario, *prepared[:3], MAX_UPDATES)
    for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves((inputs, count)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_float64_converging_and_rotating_targets():
    scenario, _ = _scenario()
    # Noise-free, stationary, 20 deg / +30 % off about different axes: the observer converges.
    axes = np.random.default_rng(5).normal(size=(BATCH, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    errors = sim.InitialError(
        rotation=jnp.asarray(np.deg2rad(20.0) * axes),
        position=jnp.zeros((BATCH, 3)),
        size=jnp.full((BATCH,), 0.3, jnp.float64),  # not weakly typed: the same program
        twist=jnp.zeros((BATCH, 6)),
        wrench=jnp.zeros((BATCH, 6)),
    )
    gains = _batched(obs.Gains(R=0.01, s=0.005))
    prepared = _prepared("still")
    inputs, count = _gather(scenario, *prepared[:3])
    out = _traced(scenario, gains, prepared[0], inputs, count, errors, batched_gains=True)
    _check(_reference(scenario, gains, prepared, errors, True), out, rtol=1e-9, atol=EXACT)
    final = np.rad2deg(np.asarray(out.final_orientation_error))
    assert np.all(final < 1.0), final
    assert np.all(np.isfinite(np.asarray(out.settling_orientation)))

    # A target turning at a constant twist; the estimates start with part of its motion
    # and every update path (screw, twist, wrench) is on, with different gains per member.
    rotating, _ = _scenario(motion={"kind": "twist", "twist": TWIST})
    rng = np.random.default_rng(3)
    errors = sim.InitialError(
        rotation=jnp.asarray(rng.normal(scale=0.2, size=(BATCH, 3))),
        position=jnp.asarray(rng.normal(scale=0.005, size=(BATCH, 3))),
        size=jnp.asarray(rng.uniform(-0.2, 0.2, size=BATCH)),
        twist=jnp.asarray(np.asarray(TWIST) * rng.uniform(0.5, 1.0, size=(BATCH, 1))),
        wrench=jnp.asarray(rng.normal(scale=0.01, size=(BATCH, 6))),
    )
    gains = obs.Gains(
        **{
            name: jnp.asarray(rng.uniform(0, high, size=BATCH))
            for name, high in dict(
                R=0.01, omega=0.2, alpha=0.2, p=0.002, v=0.005, a=0.01, s=0.005
            ).items()
        }
    )
    prepared = _prepared("turning")
    inputs, count = _gather(rotating, *prepared[:3])
    out = _traced(rotating, gains, prepared[0], inputs, count, errors, batched_gains=True)
    _check(_reference(rotating, gains, prepared, errors, True), out, rtol=1e-9, atol=EXACT)
    assert np.all(np.asarray(out.final_position_error) > 1e-4)  # the position paths moved


def _as_float32(tree):
    return jax.tree.map(
        lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )


def test_float32_benchmark_batch_matches_the_vmap_path():
    scenario, gains = _scenario("float32")
    truth, measured, is_target, keys = _prepared("noisy")
    prepared = (_as_float32(truth), measured.astype(jnp.float32), is_target, keys)
    errors = _initial_errors(jnp.float32, seed=2)
    reference = _reference(scenario, gains, prepared, errors, False)
    inputs, count = _gather(scenario, *prepared[:3])
    run = jax.jit(functools.partial(lanes.observe_summary, scenario))
    out = run(gains, prepared[0], inputs, count, errors)
    assert out.final_orientation_error.dtype == jnp.float32
    # The two paths evaluate the same formulas but XLA rounds them differently (sums in
    # another order, fused multiply-adds): float32 differences of an ulp or so (eps
    # 1.2e-7) in each of the ~930 updates, which the observer carries forward. Measured:
    # 6e-7 rad (4e-5 deg), 0 m (no position gain), 6e-6 in the relative size (its ulp at
    # 0.1 m is 1e-7 m, and the size gain integrates ~930 differences of a few ulps). The
    # bounds, 0.05 deg, 1e-5 m and 2e-5, leave a margin for another CPU's rounding; a
    # changed formula or decision moves a member by orders of magnitude more.
    _check(
        reference,
        out,
        rtol=0.0,
        atol={
            "final_orientation_error": np.deg2rad(0.05),
            "mean_orientation_error": np.deg2rad(0.05),
            "final_position_error": 1e-5,
            "mean_position_error": 1e-5,
            "final_size_error": 2e-5,
            "mean_size_error": 2e-5,
        },
    )


def test_observer_options():
    """Bias compensation (at the predicted incidence), no pi/4 rule, both size signs +1 and a
    size floor, all in one program."""
    scenario, gains = _scenario(
        observer={
            "bias_compensation": True,
            "quarter_pi_rule": False,
            "size_signs": (1.0, 1.0),
            "min_size": 0.09,
        }
    )
    assert scenario.observer.bias_model is not None and lanes.supports(scenario.observer)
    prepared = _prepared("noisy")
    errors = _initial_errors(jnp.float64, seed=4)
    gains = dataclasses.replace(gains, p=jnp.asarray(0.001), s=jnp.asarray(0.01))
    inputs, count = _gather(scenario, *prepared[:3])
    run = jax.jit(functools.partial(lanes.observe_summary, scenario))
    out = run(gains, prepared[0], inputs, count, errors)
    _check(_reference(scenario, gains, prepared, errors, False), out, rtol=1e-9, atol=EXACT)


def test_box_slab_cast_equals_the_triangle_tests():
    """`_cast_box` (the slab test the observer uses for a box target) against the triangle
    tests `_cast` on the cube's 12 triangles: random rays from outside and inside, negative
    and zero sizes; the same hits, ranges to rounding, the same incidence, and the same
    gradient with respect to the size (float64)."""
    rng = np.random.default_rng(0)
    batch = 2048
    target = lanes._Target(mesh.cube(1.0, dtype=jnp.float64))
    assert target.box_half == (0.5, 0.5, 0.5)
    assert lanes._Target(mesh.tetrahedron(1.0, dtype=jnp.float64)).box_half is None
    origins = rng.normal(size=(3, 4, batch)) * 0.2
    directions = rng.normal(size=(3, 4, batch))
    directions /= np.linalg.norm(directions, axis=0)
    directions[:, 0, :8] = [[1.0], [0.0], [0.0]]  # parallel to two slabs
    size = jnp.asarray(rng.uniform(-0.2, 0.3, batch)).at[:5].set(0.0)
    ray = tuple(jnp.asarray(x) for x in (*origins, *directions))
    eps, min_range = 3.6e-15, 1e-9

    def box(s):
        return lanes._cast_box(ray, target.box_half, s, eps, min_range, True)

    def triangles(s):
        return lanes._cast(ray, target.frames(s), eps, min_range, True)

    (r_box, i_box), (r_tri, i_tri) = box(size), triangles(size)
    np.testing.assert_array_equal(np.isfinite(r_box), np.isfinite(r_tri))
    inside = np.all(np.abs(origins) < np.abs(np.asarray(size)) / 2, axis=0)
    assert np.sum(np.isfinite(r_box)) > 500 and np.sum(inside & np.isfinite(r_box)) > 100
    assert not np.isfinite(np.asarray(r_box)[:, :5]).any()  # size 0
    np.testing.assert_allclose(r_box, r_tri, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(i_box, i_tri, rtol=1e-14, atol=1e-15)
    grad_box = jax.grad(lambda s: jnp.nansum(box(s)[0]))(size)
    grad_tri = jax.grad(lambda s: jnp.nansum(triangles(s)[0]))(size)
    assert np.isfinite(np.asarray(grad_box)).all()
    np.testing.assert_allclose(grad_box, grad_tri, rtol=1e-12, atol=1e-14)
