import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import observer as obs
from jaxscan import robust
from jaxscan import simulate as sim

# One static structure serves every simulated test (a robust observer program costs 20-45 s
# to compile, whatever its window): the default scene seen with a fast pan for DURATION, a
# window of WINDOW rays, MAX_UPDATES scan entries, the whole history saved, and the Hokuyo
# noise model as the noise and bias model. Without noise it is the same model with zero
# coefficients, no walk and no drop-outs (the same pytree: measured = true ranges exactly,
# and the bias compensation subtracts exactly 0, i.e. none). The motion (three faces or one),
# the initial error and the gains are traced values. Other programs: the two runs without
# (some of) the silhouette rows (other options), the twist paths (2 s, a 1024-ray window)
# and the gradient.
DURATION = 1.5
WINDOW = 256
MAX_UPDATES = 1536
TWIST_MAX_UPDATES = 2048  # the twist paths' 2 s runs


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def _zero_mean(model):
    """`model` with zero mean and sigma, no walk and no drop-outs: no noise at all."""
    never = jnp.full_like(model.dropout_range, jnp.inf)
    return eqx.tree_at(
        lambda m: (m.a, m.b, m.walk_step, m.dropout_range),
        model,
        (0 * model.a, 0 * model.b, 0 * model.walk_step, never),
    )


def _scenario(
    duration=DURATION, window=WINDOW, noise=False, compensate=True, one_face=False, **error
):
    """The default scene with the robust observer, a fast pan and the given initial error.

    noise: the Hokuyo model without its walk (else no noise); compensate: subtract its mean
    (else a zero-mean bias model: nothing is subtracted); one_face: the cube turned to show one
    face head-on (normal along -x in {F}), as `[scene] faces_visible = 1`."""
    scenario = sim.default_scenario(noise=True, duration=duration, variant="robust")
    scanner = dataclasses.replace(scenario.scanner, sweep_time=0.25)
    config = dataclasses.replace(scenario.observer, window_size=window)
    scenario = dataclasses.replace(scenario, scanner=scanner, observer=config)
    model = scenario.noise
    model = eqx.tree_at(lambda m: m.walk_step, model, 0 * model.walk_step)
    if not noise:
        model = _zero_mean(model)
    bias = model if compensate else _zero_mean(model)
    scenario = eqx.tree_at(lambda s: (s.noise, s.observer.bias_model), scenario, (model, bias))
    if one_face:
        one = scenario.motion.S.at[:3, :3].set(jnp.eye(3))
        scenario = eqx.tree_at(lambda s: s.motion.S, scenario, one)
    # Every field given, as a float64 array (not weakly typed): one signature for every error.
    shapes = {"rotation": (3,), "position": (3,), "size": (), "twist": (6,), "wrench": (6,)}
    error = {
        name: jnp.broadcast_to(jnp.asarray(error.get(name, 0.0), jnp.float64), shape)
        for name, shape in shapes.items()
    }
    return eqx.tree_at(lambda s: s.initial_error, scenario, sim.InitialError(**error))


def _simulate(scenario, gains=None, options=None, max_updates=MAX_UPDATES):
    if options is not None:
        observer = dataclasses.replace(scenario.observer, options=options)
        scenario = dataclasses.replace(scenario, observer=observer)
    result = sim.simulate(scenario, gains, save="full", max_updates=max_updates)
    assert not bool(result.summary.update_overflow)
    return result


def test_exact_initial_estimate_stays_exact_without_noise():
    scenario = _scenario()
    result = _simulate(scenario)
    # The zeroed model is really noise-free, and its compensation subtracts nothing.
    truth, _, _ = sim.prepare(scenario)
    np.testing.assert_array_equal(np.asarray(result.measured), np.asarray(truth.ranges))
    incidence = jnp.array([0.0, 0.4, 1.0])
    ranges = jnp.array([0.45, 0.5, 0.55])
    corrected = obs.compensate_bias(ranges, incidence, scenario.observer.bias_model)
    np.testing.assert_array_equal(np.asarray(corrected), np.asarray(ranges))
    assert result.summary.n_updates > 50
    # The silhouette rows place each edge at the mid-ray between two mirror steps, which is
    # up to half a step (1.5 mm) off the true silhouette: their mean is nearly, not exactly, 0
    # (for the size and, through the rotation columns, the orientation).
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 0.1
    assert abs(float(result.summary.final_size_error)) < 1e-3


def test_exact_initial_estimate_is_a_fixed_point_without_silhouettes():
    # The test above without the silhouette rows (planes only: a program of its own, so a
    # test of its own): the exact estimate is a fixed point to rounding.
    result = _simulate(_scenario(), options=robust.RobustOptions(edges=False))
    assert float(result.summary.final_orientation_error) < 1e-6
    assert abs(float(result.summary.final_size_error)) < 1e-9


def test_zero_gains_is_pure_prediction():
    scenario = _scenario(rotation=[0.1, 0.2, 0.0], size=0.2)
    result = _simulate(scenario, obs.Gains.zeros())
    estimate, size = sim.initial_estimate(scenario)
    expected = obs.propagate(estimate, result.final.step, scenario.scanner.dt)
    np.testing.assert_allclose(result.final.estimate.S, expected.S, atol=1e-12)
    np.testing.assert_allclose(result.final.size, size, atol=1e-15)


def test_converges_from_20_degrees_and_30_percent_without_noise():
    rotation = jnp.deg2rad(20.0) * jnp.array([1.0, 2.0, 3.0]) / jnp.sqrt(14.0)
    result = _simulate(_scenario(rotation=rotation, size=0.3))
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 0.2
    assert abs(float(result.summary.final_size_error)) < 0.005


def test_size_never_drops_below_its_floor():
    gains = obs.Gains(R=5.0, omega=0.0, alpha=0.0, p=5.0, v=0.0, a=0.0, s=50.0)
    result = _simulate(_scenario(size=-0.5), gains)
    floor = robust.RobustOptions().min_size
    assert float(jnp.min(result.history.size)) >= floor
    assert bool(jnp.all(jnp.isfinite(result.history.size)))


def test_bias_compensation_removes_the_one_face_size_bias():
    def final_size_error(compensate):
        scenario = _scenario(noise=True, compensate=compensate, one_face=True, size=0.1)
        gains = obs.Gains(R=0.0, omega=0.0, alpha=0.0, p=0.0, v=0.0, a=0.0, s=0.02)
        return float(_simulate(scenario, gains).summary.final_size_error)

    # Head-on, table 5.1's mean is about -18 mm: the face looks 18 mm nearer, the cube larger.
    assert final_size_error(False) > 0.1
    assert abs(final_size_error(True)) < 0.005


def test_gradient_with_respect_to_gains_is_finite():
    # A program of its own (a gradient): the noise-free scene without any noise or bias model
    # (the least to differentiate), 0.2 s.
    scenario = sim.default_scenario(noise=False, duration=0.2, variant="robust")
    scanner = dataclasses.replace(scenario.scanner, sweep_time=0.25)
    config = dataclasses.replace(scenario.observer, window_size=WINDOW)
    scenario = dataclasses.replace(scenario, scanner=scanner, observer=config)
    rotation = jnp.deg2rad(10.0) * jnp.array([0.0, 0.0, 1.0])
    error = sim.InitialError(rotation=rotation, size=0.1)
    scenario = eqx.tree_at(lambda s: s.initial_error, scenario, error)

    def loss(gains):
        summary = sim.simulate(scenario, gains, save="summary", max_updates=512).summary
        return summary.mean_orientation_error + summary.mean_size_error

    gradient = jax.grad(loss)(robust.default_gains())
    values = np.array(list(gradient.to_dict().values()))
    assert np.all(np.isfinite(values))
    assert gradient.R != 0 and gradient.s != 0


def test_options_and_config_are_validated():
    with pytest.raises(ValueError, match="colour: unknown for variant 'robust'"):
        robust.options_from_dict({"colour": 1})
    with pytest.raises(ValueError, match="min_face_points = 2"):
        robust.options_from_dict({"min_face_points": 2})
    assert robust.options_from_dict({"damping": 0.01}).damping == 0.01
    scenario = sim.default_scenario(noise=False, duration=0.1, variant="robust")
    with pytest.raises(ValueError, match="window_size = 0: variant 'robust' needs"):
        dataclasses.replace(scenario.observer, window_size=0)
    with pytest.raises(ValueError, match="predictions = 'stored'"):
        dataclasses.replace(scenario.observer, predictions="stored")


def test_an_estimate_that_sees_nothing_stays_finite():
    # 0.3 m off: every window ray misses the estimate (no plane, only silhouette rows).
    scenario = _scenario(position=[0.0, 0.3, 0.0], size=0.2)
    gains = obs.Gains(R=0.5, omega=0.1, alpha=0.0, p=0.5, v=0.1, a=0.0, s=0.5)
    result = _simulate(scenario, gains)
    assert bool(jnp.all(jnp.isfinite(result.history.pose)))
    assert bool(jnp.all(jnp.isfinite(result.history.size)))


@pytest.mark.parametrize(
    "twist, gains",
    [
        # 10 deg/s about body z: the omega path; 5 mm/s along body y: the v path.
        ([0.0, 0.0, np.deg2rad(10.0), 0.0, 0.0, 0.0], dict(R=0.02, omega=0.02, p=0.0, v=0.0)),
        ([0.0, 0.0, 0.0, 0.0, 0.005, 0.0], dict(R=0.0, omega=0.0, p=0.02, v=0.02)),
    ],
)
def test_twist_paths_track_a_moving_cube_without_noise(twist, gains):
    twist = jnp.asarray(twist)
    # Rates need the long window (and 2 s): a program of its own, for both paths and both runs.
    scenario = _scenario(duration=2.0, window=1024)
    # The observer starts at rest (InitialError's twist is absolute, zero): it is not told
    # the motion.
    scenario = eqx.tree_at(lambda s: s.motion.T, scenario, twist.astype(scenario.motion.T.dtype))
    full = obs.Gains(**gains, alpha=0.0, a=0.0, s=0.0)
    result = _simulate(scenario, full, max_updates=TWIST_MAX_UPDATES)
    # Silhouette mid-rays are up to half a mirror step off the edge (see above).
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 0.15
    assert float(result.summary.final_position_error) < 5e-4
    tolerance = 0.02 * float(jnp.max(jnp.abs(twist)))
    np.testing.assert_allclose(result.final.estimate.T, twist, atol=tolerance)
    # Without the twist path, the window's lag stays.
    lagging = dataclasses.replace(full, omega=0.0, v=0.0)
    result = _simulate(scenario, lagging, max_updates=TWIST_MAX_UPDATES)
    moved = float(jnp.rad2deg(result.summary.final_orientation_error)) > 0.2
    assert moved or float(result.summary.final_position_error) > 1e-3


def test_silhouettes_observe_the_rotation_about_a_lone_faces_normal():
    # One face head-on (normal along -x in {F}), the estimate turned 8 deg about x: planes
    # cannot see that rotation; the silhouette rows can.
    scenario = _scenario(one_face=True, rotation=jnp.deg2rad(8.0) * jnp.eye(3)[0])
    gains = obs.Gains(R=0.02, omega=0.0, alpha=0.0, p=0.0, v=0.0, a=0.0, s=0.0)
    result = _simulate(scenario, gains)
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 0.5


def test_planes_alone_do_not_observe_the_rotation_about_a_lone_faces_normal():
    # The test above with the silhouette rows left out of the orientation (a program of its
    # own, so a test of its own): the estimate stays about 8 deg off.
    scenario = _scenario(one_face=True, rotation=jnp.deg2rad(8.0) * jnp.eye(3)[0])
    gains = obs.Gains(R=0.02, omega=0.0, alpha=0.0, p=0.0, v=0.0, a=0.0, s=0.0)
    planes_only = robust.RobustOptions(silhouette_orientation=False)
    result = _simulate(scenario, gains, options=planes_only)
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) > 7.0
