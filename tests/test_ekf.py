"""The EKF baseline observer (`jaxscan.ekf`, variant "ekf").

One scenario structure (the default scene with a noise model, 2 s) serves every simulated
test: the noise-free case is the same model with zero coefficients, so `prepare` and the
observer scan compile once each.
"""

import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxscan import config as config_lib
from jaxscan import ekf, metrics
from jaxscan import observer as obs
from jaxscan import simulate as sim
from jaxscan.kinematics import RigidState
from jaxscan.lie import make_pose, se3_exp, so3_exp

DURATION = 2.0
MAX_UPDATES = 2048
ALL_GAINS = obs.Gains(R=1.0, omega=1.0, alpha=0.0, p=1.0, v=1.0, a=0.0, s=1.0)


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def _scenario(noise: bool) -> sim.Scenario:
    """The default 3-face scene with the EKF; without noise, the Hokuyo model zeroed (same
    pytree, hence the same compiled functions). The options are given (the defaults, which
    `None` stands for) so that every test's configuration has the pytree of those that set
    options: one compiled `_step` and `_run_updates` for all."""
    scenario = sim.default_scenario(noise=True, duration=DURATION, variant="ekf")
    scenario = eqx.tree_at(
        lambda s: s.observer,
        scenario,
        _with_options(scenario.observer, ekf.EKFOptions()),
    )
    if not noise:
        model = scenario.noise
        zero = eqx.tree_at(
            lambda m: (m.a, m.b, m.walk_step),
            model,
            (model.a * 0, model.b * 0, model.walk_step * 0),
        )
        scenario = eqx.tree_at(lambda s: (s.noise, s.observer.bias_model), scenario, (zero, zero))
    return scenario


def _prepared(noise: bool):
    """Scenario, ground truth, measured ranges and the padded update inputs."""
    jax.config.update("jax_enable_x64", True)
    scenario = _scenario(noise)
    truth, measured, is_target = sim.prepare(scenario)
    steps = np.nonzero(np.asarray(is_target))[0]
    assert len(steps) <= MAX_UPDATES
    padded = np.zeros(MAX_UPDATES, np.int32)
    padded[: len(steps)] = steps
    inputs = obs.gather_inputs(
        jnp.asarray(padded),
        jnp.arange(MAX_UPDATES) < len(steps),
        truth.origins,
        truth.directions,
        measured,
        is_target,
        truth.in_view,
        scenario.observer.n_scans,
    )
    return scenario, truth, measured, inputs


@pytest.fixture(scope="module")
def noisy():
    return _prepared(True)


@pytest.fixture(scope="module")
def noise_free():
    return _prepared(False)


def _initial_state(scenario, config=None):
    estimate, size = sim.initial_estimate(scenario)
    return obs.init_state(estimate, size, scenario.observer if config is None else config)


@eqx.filter_jit
def _run_updates(state, inputs, config, gains):
    """The observer's scan over `inputs`, returning the final state and every covariance."""

    def body(carry, update_inputs):
        new = _step(carry, update_inputs, config, gains)
        return new, new.covariance

    return jax.lax.scan(body, state, inputs)


def _with_options(config, options):
    return eqx.tree_at(lambda c: c.options, config, options, is_leaf=lambda x: x is None)


_step = eqx.filter_jit(obs.step)
_propagate = jax.jit(obs.propagate, static_argnums=2)


def _take(inputs, index):
    return jax.tree.map(lambda x: x[index], inputs)


# --------------------------------------------------------------------------- process model


def _skew(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _numpy_process_model(twist, tau, options):
    """F from the matrix exponential of the linear error dynamics d(xi, dT)/dt =
    [[-ad_T, I], [0, 0]] (xi, dT), the size constant; Q the zero-twist closed form."""
    ad = np.zeros((6, 6))
    ad[:3, :3] = _skew(twist[:3])
    ad[3:, :3] = _skew(twist[3:])
    ad[3:, 3:] = _skew(twist[:3])
    A = np.zeros((12, 12))
    A[:6, :6] = -ad
    A[:6, 6:] = np.eye(6)
    F = np.eye(13)
    F[:12, :12] = scipy.linalg.expm(A * tau)
    q_twist = np.repeat([options["angular"], options["linear"]], 3)
    q_pose = np.repeat([options["orientation"], options["position"]], 3)
    Q = np.zeros((13, 13))
    Q[:6, :6] = np.diag(q_twist * tau**3 / 3 + q_pose * tau)
    Q[:6, 6:12] = Q[6:12, :6] = np.diag(q_twist * tau**2 / 2)
    Q[6:12, 6:12] = np.diag(q_twist * tau)
    Q[12, 12] = options["size"] * tau
    return F, Q


def _inputs_at(step, origin, direction, measured):
    return obs.UpdateInputs(
        step=jnp.asarray(step, jnp.int32),
        active=jnp.asarray(True),
        origins=jnp.broadcast_to(jnp.asarray(origin, float), (4, 3)),
        directions=jnp.broadcast_to(jnp.asarray(direction, float), (4, 3)),
        measured=jnp.full((4,), measured, float),
        in_view=jnp.ones(4, bool),
    )


def _moving_state(config, rng):
    twist = jnp.array([0.3, -0.2, 0.5, 0.05, 0.02, -0.03])
    estimate = RigidState(
        S=make_pose(so3_exp(jnp.array([0.1, 0.2, -0.3])), jnp.array([0.5, 0.01, -0.02])),
        T=twist,
        W=jnp.zeros(6),
    )
    state = obs.init_state(estimate, 0.1, config, step=100)
    root = rng.normal(size=(13, 13)) * 1e-2
    covariance = jnp.asarray(root @ root.T + 1e-6 * np.eye(13))
    return eqx.tree_at(lambda s: s.covariance, state, covariance)


def test_without_measurements_covariance_follows_the_process_model(rng):
    options = ekf.EKFOptions(
        angular_acceleration_psd=2e-3,
        linear_acceleration_psd=3e-5,
        size_psd=1e-8,
        orientation_psd=1e-6,
        position_psd=1e-7,
    )
    scenario = _scenario(True)
    config = _with_options(scenario.observer, options)
    state = _moving_state(config, rng)
    numbers = {"angular": 2e-3, "linear": 3e-5, "size": 1e-8, "orientation": 1e-6, "position": 1e-7}
    expected = np.asarray(state.covariance)
    twist = np.asarray(state.estimate.T)
    for step in (600, 20000):
        # No measurement (NaN): only the prediction.
        gap = step + 1 - int(state.step)
        new = _step(state, _inputs_at(step, (0, 0, 0), (1, 0, 0), np.nan), config, ALL_GAINS)
        F, Q = _numpy_process_model(twist, gap * config.dt, numbers)
        expected = F @ expected @ F.T + Q
        np.testing.assert_allclose(np.asarray(new.covariance), expected, rtol=1e-10, atol=1e-16)
        moved = _propagate(state.estimate, gap, config.dt)
        np.testing.assert_allclose(np.asarray(new.estimate.S), np.asarray(moved.S), atol=1e-14)
        assert int(new.step) == step + 1
        state = new


def test_nan_measurement_and_missed_prediction_are_skipped(noise_free):
    scenario, truth, _, inputs = noise_free
    config = scenario.observer
    state = _initial_state(scenario)
    ray = _take(inputs, 3)
    hit = _step(state, ray, config, ALL_GAINS)
    gap = int(ray.step) + 1 - int(state.step)
    F, Q = ekf.process_model(state.estimate.T, gap * config.dt, ekf.EKFOptions())
    predicted = F @ state.covariance @ F.T + Q
    predicted_mean = _propagate(state.estimate, gap, config.dt)
    # The real measurement does update (the ray hits the estimate).
    assert np.abs(np.asarray(hit.covariance) - np.asarray(predicted)).max() > 1e-5
    assert float(hit.size) != float(state.size)
    missing = eqx.tree_at(lambda u: u.measured, ray, jnp.full(4, jnp.nan))
    away = eqx.tree_at(lambda u: u.directions, ray, -ray.directions)
    for skipped_inputs in (missing, away):
        skipped = _step(state, skipped_inputs, config, ALL_GAINS)
        np.testing.assert_allclose(np.asarray(skipped.covariance), predicted, rtol=1e-13)
        np.testing.assert_array_equal(np.asarray(skipped.estimate.S), predicted_mean.S)
        np.testing.assert_array_equal(np.asarray(skipped.estimate.T), predicted_mean.T)
        assert float(skipped.size) == float(state.size)
        assert int(skipped.step) == int(ray.step) + 1


@eqx.filter_jit
def _jacobians(pose, size, origin, direction, config, h):
    """H of `ekf.measurement` and central differences of the range over the 13 errors."""
    predicted, _, H = ekf.measurement(pose, size, origin, direction, config)

    def ranges(delta):
        moved = pose @ se3_exp(delta[:6])
        return obs.predict_ranges(moved, size + delta[12], origin, direction, config.target)

    steps = h * jnp.eye(13)
    central = (jax.vmap(ranges)(steps) - jax.vmap(ranges)(-steps)) / (2 * h)
    return predicted, H, central


def test_measurement_jacobian_matches_central_differences(noise_free):
    scenario, _, _, inputs = noise_free
    config = scenario.observer
    state = _initial_state(scenario)
    checked = 0
    for index in range(0, 400, 20):
        origin, direction = inputs.origins[index, 0], inputs.directions[index, 0]
        predicted, H, central = _jacobians(
            state.estimate.S, state.size, origin, direction, config, 1e-6
        )
        if not np.isfinite(float(predicted)):
            continue
        np.testing.assert_allclose(np.asarray(H), np.asarray(central), atol=1e-7)
        np.testing.assert_array_equal(np.asarray(H)[6:12], 0.0)
        assert np.abs(np.asarray(H)[[0, 1, 2, 3, 4, 5, 12]]).max() > 0.1
        checked += 1
    assert checked >= 5


# --------------------------------------------------------------------------- long runs


def test_covariance_stays_symmetric_positive_definite_over_a_noisy_run(noisy):
    scenario, _, _, inputs = noisy
    for gains in (ekf.default_gains(), ALL_GAINS):
        final, covariances = _run_updates(
            _initial_state(scenario), inputs, scenario.observer, gains
        )
        covariances = np.asarray(covariances)[np.asarray(inputs.active)]
        assert len(covariances) > 1500 and int(final.step) > 0.9 * scenario.n_steps
        scale = np.abs(covariances).max(axis=(1, 2))
        asymmetry = np.abs(covariances - np.swapaxes(covariances, 1, 2)).max(axis=(1, 2))
        assert np.all(asymmetry <= 1e-9 * scale)
        assert np.linalg.eigvalsh(covariances).min() > 0


def test_noise_free_three_faces_converges_and_noisy_run_stays_close(noise_free, noisy):
    for (scenario, *_), limits in (
        (noise_free, (1.0, 0.02)),
        (noisy, (3.0, 0.03)),
    ):
        result = sim.simulate(scenario, save="summary", max_updates=MAX_UPDATES)
        summary = result.summary
        assert not bool(summary.update_overflow)
        assert np.rad2deg(float(summary.final_orientation_error)) < limits[0]
        assert abs(float(summary.final_size_error)) < limits[1]
        assert float(summary.settling_size) < DURATION
    # The zeroed model is really noise-free.
    _, truth, measured, _ = noise_free
    np.testing.assert_array_equal(np.asarray(measured), np.asarray(truth.ranges))


def test_zero_gains_freeze_their_blocks(noise_free):
    scenario, _, _, inputs = noise_free
    state = _initial_state(scenario)
    # The first 200 updates; the rest made padding (which changes nothing), so that the run
    # is the full-length program of the covariance test.
    short = eqx.tree_at(lambda u: u.active, inputs, inputs.active & (jnp.arange(MAX_UPDATES) < 200))
    size_only = obs.Gains(R=0.0, omega=0.0, alpha=0.0, p=0.0, v=0.0, a=0.0, s=0.5)
    final, _ = _run_updates(state, short, scenario.observer, size_only)
    assert int(final.step) == int(inputs.step[199]) + 1  # the padding did not advance it
    np.testing.assert_allclose(
        np.asarray(final.estimate.S), np.asarray(state.estimate.S), atol=1e-12
    )
    np.testing.assert_array_equal(np.asarray(final.estimate.T), 0.0)
    assert abs(float(final.size) - float(state.size)) > 0.01


def test_gradient_through_a_short_run_is_finite(noise_free):
    scenario, _, _, inputs = noise_free
    short = jax.tree.map(lambda x: x[:96], inputs)
    true_rotation = scenario.motion.S[:3, :3]

    def loss(options, size_error):
        config = _with_options(scenario.observer, options)
        moved = eqx.tree_at(lambda s: s.initial_error.size, scenario, size_error)
        final, _ = _run_updates(_initial_state(moved, config), short, config, ALL_GAINS)
        angle = metrics.orientation_error(
            final.estimate.S[:3, :3], true_rotation, scenario.symmetry
        )
        return angle + jnp.square(metrics.size_error(final.size, scenario.true_size))

    options = ekf.EKFOptions()
    grads = jax.grad(loss, argnums=(0, 1))(options, jnp.asarray(0.3))
    leaves = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves)
    assert any(np.any(np.asarray(leaf) != 0) for leaf in leaves)


# --------------------------------------------------------------------------- options


def test_options_errors_name_the_key():
    with pytest.raises(ValueError, match=r"'colour'.*allowed.*range_sigma"):
        ekf.options_from_dict({"colour": 1.0})
    with pytest.raises(ValueError, match=r"range_sigma = -0.001"):
        ekf.options_from_dict({"range_sigma": -0.001})
    with pytest.raises(ValueError, match=r"initial_orientation_sigma_deg = 'big'"):
        ekf.options_from_dict({"initial_orientation_sigma_deg": "big"})
    with pytest.raises(ValueError, match=r"noise_model = 'laser'"):
        ekf.options_from_dict({"noise_model": "laser"})
    with pytest.raises(ValueError, match=r"EKFOptions.size_psd"):
        ekf.EKFOptions(size_psd=-1.0)
    scenario = _scenario(False)
    with pytest.raises(ValueError, match=r"options"):
        obs.ObserverConfig(
            target=scenario.observer.target,
            dt=scenario.observer.dt,
            n_scans=scenario.observer.n_scans,
            variant="ekf",
            options="fast",
        )
    options = ekf.options_from_dict(
        {"initial_orientation_sigma_deg": 10, "noise_model": "hokuyo_ubg04lx", "gate_sigmas": 0}
    )
    assert np.isclose(float(options.initial_orientation_sigma), np.deg2rad(10))
    assert options.noise_model is not None and float(options.gate_sigmas) == 0.0


def test_config_toml_with_ekf_builds():
    text = """
    [observer]
    variant = "ekf"

    [observer_options]
    range_sigma = 0.004
    initial_orientation_sigma_deg = 10.0
    noise_model = "hokuyo_ubg04lx"

    [run]
    duration = 0.1
    """
    config = config_lib.config_from_dict(tomllib.loads(text))
    scenario, gains = config_lib.build(config)
    options = scenario.observer.options
    assert isinstance(options, ekf.EKFOptions) and scenario.observer.variant == "ekf"
    assert float(options.range_sigma) == 0.004
    state = _initial_state(scenario)
    assert state.covariance.shape == (13, 13)
    np.testing.assert_allclose(np.diag(state.covariance)[:3], np.deg2rad(10.0) ** 2)
    assert set(ekf.estimated_mask(gains).tolist()) == {True, False}
    with pytest.raises(ValueError, match=r"\[observer_options\].*'colour'"):
        config_lib.config_from_dict(
            {"observer": {"variant": "ekf"}, "observer_options": {"colour": 1.0}}
        )
