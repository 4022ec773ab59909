"""Variant "recursive" (`jaxscan.recursive`): per-face statistics instead of a window."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import config as config_lib
from jaxscan import observer as obs
from jaxscan import recursive, robust, run_setup
from jaxscan import simulate as sim


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


DURATION = 0.6
"""Simulated seconds of the runs below (one duration: one compiled observer for all)."""


def _scenario(duration=DURATION, noise=False, sweep_time=0.25, twist=None, **error):
    """The default scene with the recursive observer, a fast pan and the given initial error
    (exact when none is given); `twist` moves the target (the observer is not told)."""
    scenario = sim.default_scenario(noise=noise, duration=duration, variant="recursive")
    scanner = dataclasses.replace(scenario.scanner, sweep_time=sweep_time)
    scenario = dataclasses.replace(scenario, scanner=scanner)
    scenario = eqx.tree_at(lambda s: s.initial_error, scenario, sim.InitialError(**error))
    if twist is not None:
        twist = jnp.asarray(twist, scenario.motion.T.dtype)
        scenario = eqx.tree_at(lambda s: s.motion.T, scenario, twist)
    return scenario


def _with_options(scenario, options):
    """`scenario` with the observer's options replaced."""
    return dataclasses.replace(
        scenario, observer=dataclasses.replace(scenario.observer, options=options)
    )


def test_exact_initial_estimate_stays_close_without_noise():
    result = sim.simulate(_scenario(), save="summary")
    assert int(result.summary.n_updates) > 400
    # Silhouette mid-rays are up to half a mirror step off the edge (as in robust); measured
    # 0.016 deg, +0.087 %, 0.07 mm with the chord rows (before the distance rows); 0.143 deg,
    # +0.060 %, 0.063 mm with each row's sigma from its pair's gap across the outline
    # (`RecursiveOptions.edge_sigma_from_gap`; 0.016 deg without: the in-line rows along
    # the outline's shallow edges then weigh more against the planes, exact here).
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 0.2
    assert abs(float(result.summary.final_size_error)) < 2e-3
    assert float(result.summary.final_position_error) < 5e-4
    # Without them (planes only), the exact estimate is a fixed point to rounding.
    planes_only = recursive.RecursiveOptions(edges=False)
    scenario = _scenario()
    scenario = _with_options(scenario, planes_only)
    result = sim.simulate(scenario, save="summary")
    assert float(result.summary.final_orientation_error) < 1e-8
    assert abs(float(result.summary.final_size_error)) < 1e-9


def test_whitened_range_rows_keep_the_exact_estimate_and_converge():
    """`whitened_range_rows` (the walk's generalised least squares, `jaxscan.line_rows`):
    without noise the exact estimate is a fixed point of the rows (no silhouettes: to
    rounding), and the observer converges from 20 deg and +30 %."""
    whitened = recursive.RecursiveOptions(whitened_range_rows=True, edges=False)
    scenario = _scenario()
    scenario = _with_options(scenario, whitened)
    result = sim.simulate(scenario, save="summary")
    assert float(result.summary.final_orientation_error) < 1e-8
    assert abs(float(result.summary.final_size_error)) < 1e-9
    whitened = recursive.RecursiveOptions(whitened_range_rows=True)
    scenario = _scenario(
        duration=TWENTY_DEGREES_DURATION,
        rotation=jnp.deg2rad(20.0) * jnp.array([1.0, 2.0, 3.0]) / np.sqrt(14.0),
        size=0.3,
    )
    scenario = _with_options(scenario, whitened)
    summary = sim.simulate(scenario, save="summary").summary
    assert float(jnp.rad2deg(summary.final_orientation_error)) < 1.0
    assert abs(float(summary.final_size_error)) < 0.01


# 1.2 s: with the distance silhouettes (the default since they replaced the chords) the
# fourth axis was still 1.43 deg off at 0.6 s (0.43 deg with the chords), 0.09 deg at 1.2 s.
TWENTY_DEGREES_DURATION = 1.2


@pytest.fixture(scope="module")
def twenty_degrees():
    """One batch of four noise-free runs from 20 deg about four axes and +-30 % size: the
    scenario, the initial errors (4, ...) and the batch's SimResult (summary)."""
    # The first axis is the one this test always used; the others drawn at random, two of
    # which the variant without `trust_angle`/`trust_length` never recovered from within
    # 0.6 s: 24 and 19 deg.
    axes = np.array(
        [
            [1.0, 2.0, 3.0],
            [-0.368, 0.248, 0.896],
            [0.4, -0.2, 0.9],
            [0.7, 0.7, -0.1],
        ]
    )
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    scenario = _scenario(duration=TWENTY_DEGREES_DURATION)
    dtype = scenario.motion.S.dtype
    errors = sim.InitialError(
        rotation=jnp.asarray(np.deg2rad(20.0) * axes, dtype),
        position=jnp.zeros((4, 3), dtype),
        size=jnp.asarray([0.3, -0.3, 0.3, -0.3], dtype),
        twist=jnp.zeros((4, 6), dtype),
        wrench=jnp.zeros((4, 6), dtype),
    )
    keys = jax.random.split(jax.random.key(0), 4)
    return scenario, errors, sim.simulate_batch(scenario, keys=keys, initial_errors=errors)


def test_converges_from_20_degrees_and_30_percent_without_noise(twenty_degrees):
    summary = twenty_degrees[2].summary
    # Measured at 1.2 s with the default gains and options: 0.06, 0.06, 0.07, 0.09 deg,
    # sizes within 0.25 % (at 0.6 s: 0.05-0.08 and 1.43 deg; with robust's chord rows
    # 0.04-0.43 deg at 0.6 s). 16 other random axes (seed 5), +-30 %: all within 0.16 deg
    # at 1.2 s (the chord rows: 15 within 0.11 deg, one at 17 deg); without the trust region
    # 5 of 8 were 24-45 deg off at 0.6 s.
    orientation = np.rad2deg(np.asarray(summary.final_orientation_error))
    assert np.all(orientation < 1.0), orientation
    assert np.all(np.abs(np.asarray(summary.final_size_error)) < 0.01)


def test_vmap_over_a_batch_equals_single_runs(twenty_degrees):
    # The batch above against a Python loop of single runs (the batch's compiled program is
    # shared with the test above; its runs are nonlinear ones: 20-deg starts, trust region
    # active). Noise keys are vmapped in tests/test_simulate.py's batch tests.
    scenario, errors, batch = twenty_degrees
    for index in range(4):
        error = jax.tree.map(lambda x, index=index: x[index], errors)
        single = sim.simulate(dataclasses.replace(scenario, initial_error=error), save="summary")
        np.testing.assert_allclose(
            batch.final.estimate.S[index], single.final.estimate.S, rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(batch.final.size[index], single.final.size, atol=1e-12)
        np.testing.assert_array_equal(batch.summary.n_updates[index], single.summary.n_updates)


@pytest.mark.parametrize(
    "twist",
    [
        [0.0, 0.0, np.deg2rad(10.0), 0.0, 0.0, 0.0],  # 10 deg/s about body z: omega path
        [0.0, 0.0, 0.0, 0.0, 0.005, 0.0],  # 5 mm/s along body y: v path
    ],
)
def test_twist_paths_track_a_moving_cube_without_noise(twist):
    # The observer starts at rest: it is not told the motion. The twist paths are off by
    # default (noise makes their plane rates wander); on, with omega = v = 0.02, measured at
    # 0.6 s: rotating 0.28 deg, 0.78 mm, omega_z 4 % low; translating 0.57 deg, 1.26 mm, v_y
    # 11 % low.
    gains = dataclasses.replace(recursive.default_gains(), omega=0.02, v=0.02)
    result = sim.simulate(_scenario(twist=twist), gains, save="summary")
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 1.0
    assert float(result.summary.final_position_error) < 2e-3
    moving = int(np.argmax(np.abs(twist)))
    np.testing.assert_allclose(result.final.estimate.T[moving], twist[moving], rtol=0.2)


def test_across_line_silhouettes_find_the_position_along_the_scan_lines_edges():
    """One face seen head-on, noise-free, from 2 cm off (position only): the scan lines run
    parallel to the cube's top and bottom edges, so only the across-line silhouettes (the
    previous revolution's ray at the same mirror step) say where the cube is between them.
    Measured (GOALS.md's position_1face_noise scene without noise), body-frame error at
    0.4 s: (0.1, -0.4, -0.3) mm with them, (0.1, -0.4, 11.5) mm without (still 7.3 mm at
    1.8 s)."""
    data = {
        "scene": {"faces_visible": 1},
        "motion": {"kind": "stationary"},
        "noise": {"model": "none"},
        "initial_error": {"rotation_deg": 0.0, "position": [0.02 / np.sqrt(3.0)] * 3, "size": 0.0},
        "observer": {"variant": "recursive"},
        "gains": {"R": 0.0, "omega": 0.0, "alpha": 0.0, "p": 0.02, "v": 0.0, "a": 0.0, "s": 0.0},
        "run": {"duration": DURATION},
    }
    scenario, gains = config_lib.build(config_lib.config_from_dict(data))
    assert obs.edge_line_step(scenario.observer) == scenario.scanner.n_scans
    result = sim.simulate(scenario, gains, save="summary")
    assert float(result.summary.final_position_error) < 1.5e-3


def test_zero_gains_is_pure_prediction():
    scenario = _scenario(rotation=jnp.array([0.1, 0.2, 0.0]), size=0.2)
    result = sim.simulate(scenario, obs.Gains.zeros(), save="summary")
    estimate, size = sim.initial_estimate(scenario)
    expected = obs.propagate(estimate, result.final.step, scenario.scanner.dt)
    np.testing.assert_allclose(result.final.estimate.S, expected.S, atol=1e-12)
    np.testing.assert_allclose(result.final.size, size, atol=1e-15)


def test_gradient_with_respect_to_gains_is_finite_and_matches_differences():
    scenario = _scenario(duration=0.15, rotation=jnp.deg2rad(5.0) * jnp.eye(3)[2], size=0.1)

    def with_time_constant(time_constant):
        # The forgetting time constant as an array: traced, as the tuner passes it.
        options = recursive.RecursiveOptions(time_constant=jnp.asarray(time_constant))
        config = dataclasses.replace(scenario.observer, options=options)
        return dataclasses.replace(scenario, observer=config)

    # The scan length a plain `simulate` would pick, from the cheap first pass only: the loss's
    # forward program is then compiled once (for the six differences), the gradient once. The
    # first pass of the loss's own scenario (its options set): the forward runs below reuse
    # its compiled ground truth (that of the default options' pytree was a program more).
    max_updates = run_setup.count_updates(sim.prepare(with_time_constant(5.0))[2])

    def loss(gains, time_constant=5.0):
        run = with_time_constant(time_constant)
        summary = sim.simulate(run, gains, save="summary", max_updates=max_updates).summary
        return summary.final_orientation_error + summary.final_size_error**2

    gains = recursive.default_gains()
    value, (gradient, time_gradient) = jax.value_and_grad(loss, argnums=(0, 1))(
        gains, jnp.asarray(5.0)
    )
    # Traced gains keep the twist paths in the program (`RecursiveOptions.twist_paths`
    # None); the concrete default gains leave them out: the same run to rounding.
    np.testing.assert_allclose(float(loss(gains)), float(value), rtol=1e-10)
    values = np.array(list(gradient.to_dict().values()))
    assert np.all(np.isfinite(values))
    # d/d time_constant too (the same forward program: the value is an argument).
    step = 0.05
    numeric = float(loss(gains, 5.0 + step) - loss(gains, 5.0 - step))
    np.testing.assert_allclose(float(time_gradient), numeric / (2 * step), rtol=1e-3)
    assert float(time_gradient) != 0
    assert float(gradient.s) != 0 and float(gradient.p) != 0
    # Every gain on a path matches central differences (measured to 6 digits: R -0.63076,
    # s -0.048831, p 0.00041896). With the silhouette weights' gradient stopped (as the
    # robust variant's reweighted fit does) d/ds and d/dp were 15-23 % off.
    step = 1e-5
    for name in ("R", "s", "p"):
        up = loss(dataclasses.replace(gains, **{name: getattr(gains, name) + step}))
        down = loss(dataclasses.replace(gains, **{name: getattr(gains, name) - step}))
        numeric = float(up - down) / (2 * step)
        np.testing.assert_allclose(float(getattr(gradient, name)), numeric, rtol=1e-3)


def test_block_gains_are_the_per_ray_updates_compounded():
    gains = obs.Gains(R=0.02, omega=0.0, alpha=0.5, p=0.1, v=1.0, a=2.0, s=0.02)
    one = recursive.block_gains(gains, jnp.asarray(1.0))
    sixteen = recursive.block_gains(gains, jnp.asarray(16.0))
    for name, gain in gains.to_dict().items():
        assert float(getattr(one, name)) == pytest.approx(min(gain, 1.0), abs=1e-15)
        expected = 1.0 - (1.0 - min(gain, 1.0)) ** 16
        assert float(getattr(sixteen, name)) == pytest.approx(expected, rel=1e-12, abs=1e-15)
    # Sixteen updates of 0.02 applied to a correction that stays put: what is left of it.
    assert (1.0 - 0.02) ** 16 == pytest.approx(1.0 - float(sixteen.R), rel=1e-12)


def test_trust_region_clips_the_correction_and_keeps_gradients_finite():
    options = recursive.RecursiveOptions(trust_angle=0.2, trust_length=0.02)
    big = jnp.array([0.3, 0.4, 0.0, 0.0, 0.03, 0.0, 0.04])
    clipped = recursive._trusted(big, options)
    np.testing.assert_allclose(clipped[:3], big[:3] * 0.2 / 0.5, rtol=1e-12)
    np.testing.assert_allclose(clipped[3:], big[3:] * 0.02 / 0.05, rtol=1e-12)
    small = jnp.array([0.01, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(recursive._trusted(small, options), small)
    gradient = jax.grad(lambda x: jnp.sum(recursive._trusted(x, options) ** 2))(jnp.zeros(7))
    np.testing.assert_array_equal(gradient, jnp.zeros(7))
    unlimited = recursive.RecursiveOptions(trust_angle=float("inf"), trust_length=float("inf"))
    np.testing.assert_array_equal(recursive._trusted(big, unlimited), big)


@pytest.mark.parametrize("seed", range(4))
def test_run_lengths_continue_over_blocks_like_a_loop(seed):
    rng = np.random.default_rng(seed)
    steps = np.cumsum(rng.integers(1, 3, size=16)) + 40
    active = np.arange(16) < rng.integers(1, 17)
    previous_step, previous_run = (39, 5) if seed % 2 else (30, 2)
    state = recursive.initial_variant_state(_scenario(duration=0.1).observer, jnp.float64)
    state = dataclasses.replace(
        state,
        step=jnp.asarray(previous_step, jnp.int32),
        run_length=jnp.asarray(previous_run, jnp.int32),
    )
    got = np.asarray(recursive._run_lengths(jnp.asarray(steps), jnp.asarray(active), state))
    expected, last, run = [], previous_step, previous_run
    for step, is_active in zip(steps, active, strict=True):
        run = run + 1 if (is_active and step == last + 1) else 0
        expected.append(run)
        last = step
    np.testing.assert_array_equal(got[active], np.asarray(expected)[active])


def test_blocks_of_rays_give_the_per_ray_statistics():
    # Zero gains (the estimate is pure prediction), no misfit forgetting, no walk weighting,
    # no gate and no silhouettes: the sums must not depend on how the rays are grouped.
    options = dict(settle_time=float("inf"), walk_step=0.0, gate_distance=float("inf"))
    finals = {}
    for every in (1, 16):
        scenario = _scenario(duration=0.2, noise=True, rotation=jnp.array([0.0, 0.05, 0.0]))
        config = dataclasses.replace(
            scenario.observer,
            options=recursive.RecursiveOptions(solve_every=every, edges=False, **options),
        )
        scenario = dataclasses.replace(scenario, observer=config)
        result = sim.simulate(scenario, obs.Gains.zeros(), save="summary")
        finals[every] = result.final
    per_ray, blocked = finals[1], finals[16]
    assert int(per_ray.variant_state.step) == int(blocked.variant_state.step)
    assert float(jnp.sum(per_ray.variant_state.faces.weight[0])) > 50
    for a, b in zip(
        jax.tree.leaves(per_ray.variant_state.faces),
        jax.tree.leaves(blocked.variant_state.faces),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(per_ray.estimate.S, blocked.estimate.S, rtol=0, atol=1e-12)


def test_twist_paths_are_decided_from_the_gains():
    scenario = sim.default_scenario(duration=0.1, variant="recursive")
    config = scenario.observer
    assert config.options is None  # the default options leave twist_paths undecided
    defaults = recursive.default_gains()
    moving = dataclasses.replace(defaults, v=recursive.TWIST_GAIN)
    assert obs.resolve_config(config, defaults).options.twist_paths is False
    assert obs.resolve_config(config, moving).options.twist_paths is True
    # Batched gains: on if any member's omega or v is nonzero.
    batched = jax.tree.map(lambda g: jnp.asarray([g, g]), defaults)
    assert obs.resolve_config(config, batched).options.twist_paths is False
    batched = dataclasses.replace(batched, omega=jnp.asarray([0.0, 1e-3]))
    assert obs.resolve_config(config, batched).options.twist_paths is True
    # Traced gains decide nothing (the program keeps the paths).
    seen = []
    jax.jit(lambda g: seen.append(obs.resolve_config(config, g)) or g.R)(defaults)
    assert seen[0] is config
    assert sim.resolve_observer(scenario, defaults).observer.options.twist_paths is False
    # Set explicitly, it stays; off with a nonzero twist gain is refused.
    on = dataclasses.replace(config, options=recursive.RecursiveOptions(twist_paths=True))
    assert obs.resolve_config(on, defaults) is on
    off = dataclasses.replace(config, options=recursive.RecursiveOptions(twist_paths=False))
    with pytest.raises(ValueError, match="Gains.v is nonzero but RecursiveOptions.twist_paths"):
        obs.resolve_config(off, moving)
    with pytest.raises(ValueError, match="silhouette_rates = True needs the twist paths"):
        recursive.RecursiveOptions(twist_paths=False, silhouette_rates=True)
    with pytest.raises(ValueError, match="twist_paths = 1: must be true, false or None"):
        recursive.RecursiveOptions(twist_paths=1)
    assert recursive.options_from_dict({"twist_paths": False}).twist_paths is False
    # The state keeps only what the program reads: age^0 sums without the twist paths.
    state = obs.init_state(*sim.initial_estimate(scenario), obs.resolve_config(config, defaults))
    assert state.variant_state.faces.weight.shape[0] == 1
    assert state.variant_state.edges.weight.shape == (1,)
    state = obs.init_state(*sim.initial_estimate(scenario), config)
    assert state.variant_state.faces.weight.shape[0] == recursive.FACE_AGE_POWERS


def test_options_and_config_are_validated():
    with pytest.raises(ValueError, match="colour: unknown for variant 'recursive'"):
        recursive.options_from_dict({"colour": 1})
    with pytest.raises(ValueError, match=r"time_constant = 0.0: must be in \(0, inf\] s"):
        recursive.options_from_dict({"time_constant": 0.0})
    with pytest.raises(ValueError, match=r"gate_distance = -1.0: must be in \(0, inf\] m"):
        recursive.RecursiveOptions(gate_distance=-1.0)
    with pytest.raises(ValueError, match=r"walk_step = -0.001: must be in \[0, inf\) m"):
        recursive.options_from_dict({"walk_step": -0.001})
    with pytest.raises(ValueError, match=r"edge_gap_floor = -0.0001: must be in \[0, inf\) m"):
        recursive.options_from_dict({"edge_gap_floor": -0.0001})
    assert recursive.options_from_dict({"edge_sigma_from_gap": False}).edge_sigma_from_gap is False
    with pytest.raises(ValueError, match=r"mismatch_time = inf: must be in \[0, inf\) s"):
        recursive.RecursiveOptions(mismatch_time=float("inf"))
    with pytest.raises(ValueError, match=r"settled_angle = 0.0: must be in \(0, inf\] rad"):
        recursive.options_from_dict({"settled_angle": 0.0})
    with pytest.raises(ValueError, match=r"trust_angle = 0.0: must be in \(0, inf\] rad"):
        recursive.options_from_dict({"trust_angle": 0.0})
    with pytest.raises(ValueError, match="solve_every = 0: must be an int >= 1"):
        recursive.options_from_dict({"solve_every": 0})
    with pytest.raises(ValueError, match="min_face_points = 2: must be an int >= 3"):
        recursive.options_from_dict({"min_face_points": 2})
    options = recursive.options_from_dict({"time_constant": float("inf"), "edges": False})
    assert options.time_constant == float("inf") and not options.edges
    scenario = sim.default_scenario(noise=True, duration=0.1, variant="recursive")
    assert scenario.observer.window_size == 0 and scenario.observer.bias_model is not None
    with pytest.raises(ValueError, match="window_size = 256: variant 'recursive' keeps"):
        dataclasses.replace(scenario.observer, window_size=256)
    with pytest.raises(ValueError, match="takes RecursiveOptions or None"):
        dataclasses.replace(scenario.observer, options=robust.RobustOptions())
    # A config file selects the variant and its options.
    config = config_lib.config_from_dict(
        {
            "observer": {"variant": "recursive"},
            "observer_options": {"time_constant": 5.0},
            "run": {"duration": 0.1},
        }
    )
    built, gains = config_lib.build(config)
    assert built.observer.options.time_constant == 5.0
    assert gains.to_dict() == recursive.default_gains().to_dict()
