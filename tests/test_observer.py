import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import observer_reference as reference
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxscan import observer as obs
from jaxscan import simulate as sim
from jaxscan.kinematics import RigidState
from jaxscan.lie import se3_exp


def test_identify_difference_assumption_toggles():
    measured = jnp.array([2.0, 2.01, 0.5, 0.51, 0.52, 2.0, 2.0])
    flags = obs.identify(measured, range_assumption=False)
    assert flags.tolist() == [False, False, True, True, True, False, False]


def test_identify_range_assumption_forces_background():
    measured = jnp.array([0.5, 0.5, 1.5, 0.6])
    flags = obs.identify(measured, difference_assumption=False, r_max=1.0)
    # The range rule only resets c: it never sets it (Algorithm 3).
    assert flags.tolist() == [False, False, False, False]
    both = obs.identify(jnp.array([2.0, 0.5, 0.52, 1.5, 0.5]), r_max=1.0)
    assert both.tolist() == [False, True, True, False, True]


def test_identify_nan_is_never_target_and_difference_skips_it():
    measured = jnp.array([2.0, 0.5, jnp.nan, 0.52, jnp.nan, jnp.nan, 2.0])
    flags = obs.identify(measured)
    assert flags.tolist() == [False, True, False, True, False, False, False]


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans(), st.booleans())
def test_identify_matches_sequential_reference(seed, difference, range_rule):
    if not (difference or range_rule):
        difference = True
    rng = np.random.default_rng(seed)
    measured = rng.choice([0.5, 0.55, 2.0, 2.05, 1.2, np.nan], size=64)
    measured = measured + rng.normal(0, 0.01, 64)
    expected = reference.identify(measured, difference, range_rule, 0.1, 1.0)
    got = _identify_jit(jnp.asarray(measured), difference, range_rule)
    np.testing.assert_array_equal(np.asarray(got), expected)


@jax.jit
def _identify_batch(measured):
    return obs.identify(measured)


def _identify_jit(measured, difference, range_rule):
    return jax.jit(obs.identify, static_argnames=("difference_assumption", "range_assumption"))(
        measured, difference_assumption=difference, range_assumption=range_rule
    )


def test_identify_batches_over_leading_axes():
    rng = np.random.default_rng(1)
    measured = rng.choice([0.5, 2.0, np.nan], size=(3, 2, 40))
    got = np.asarray(_identify_batch(jnp.asarray(measured)))
    for index in np.ndindex(3, 2):
        np.testing.assert_array_equal(got[index], reference.identify(measured[index]))


def test_config_validation_names_field():
    from jaxscan.mesh import cube

    with pytest.raises(ValueError, match="delta_max"):
        obs.ObserverConfig(target=cube(1.0), dt=1e-3, n_scans=16, delta_max=-1.0)
    with pytest.raises(ValueError, match="predictions"):
        obs.ObserverConfig(target=cube(1.0), dt=1e-3, n_scans=16, predictions="future")
    with pytest.raises(ValueError, match="n_scans"):
        obs.ObserverConfig(target=cube(1.0), dt=1e-3, n_scans=1)


def test_propagate_matches_stepwise_exponentials():
    rng = np.random.default_rng(2)
    state = RigidState(
        S=se3_exp(jnp.asarray(rng.normal(size=6))),
        T=jnp.asarray(rng.normal(size=6)),
        W=jnp.zeros(6),
    )
    dt = 1e-3
    expected = state.S
    for _ in range(25):
        expected = expected @ se3_exp(dt * state.T)
    np.testing.assert_allclose(obs.propagate(state, 25, dt).S, expected, atol=1e-12)
    # With a wrench parallel to the twist all steps commute: still exact.
    parallel = RigidState(S=state.S, T=state.T, W=0.3 * state.T)
    S, T = parallel.S, parallel.T
    for _ in range(25):
        S, T = S @ se3_exp(dt * T), T + dt * parallel.W
    np.testing.assert_allclose(obs.propagate(parallel, 25, dt).S, S, atol=1e-12)
    np.testing.assert_allclose(obs.propagate(parallel, 25, dt).T, T, atol=1e-12)


def _short_scenario(duration=0.25, noise=False, predictions="current", **error):
    scenario = sim.default_scenario(noise=noise, duration=duration, variant="thesis")
    # A fast pan crosses the cube several times in a short run.
    scanner = dataclasses.replace(scenario.scanner, sweep_time=0.1)
    scenario = dataclasses.replace(scenario, scanner=scanner)
    config = dataclasses.replace(scenario.observer, predictions=predictions)
    scenario = eqx.tree_at(lambda s: s.observer, scenario, config)
    if error:
        initial = sim.InitialError(**error)
        scenario = eqx.tree_at(lambda s: s.initial_error, scenario, initial)
    return scenario


GAINS = {"R": 0.02, "omega": 0.05, "alpha": 0.0, "p": 0.0005, "v": 0.0, "a": 0.0, "s": 0.01}


@pytest.mark.parametrize("predictions", ["current", "stored"])
def test_observer_matches_numpy_reference(predictions):
    scenario = _short_scenario(
        predictions=predictions,
        rotation=jnp.deg2rad(10.0) * jnp.array([0.6, 0.0, 0.8]),
        position=jnp.array([0.0, 0.004, -0.003]),
        size=0.2,
    )
    gains = obs.Gains(**GAINS)
    result = sim.simulate(scenario, gains, save="full", save_every=1)
    truth, _, _ = sim.prepare(scenario)  # simulate's own (jitted) ground truth
    estimate0, size0 = sim.initial_estimate(scenario)
    poses, sizes, flags = reference.run(
        np.asarray(truth.origins),
        np.asarray(truth.directions),
        np.asarray(truth.in_view),
        np.asarray(result.measured),
        np.asarray(estimate0.S),
        np.asarray(estimate0.T),
        np.asarray(estimate0.W),
        float(size0),
        np.asarray(scenario.observer.target.vertices),
        np.asarray(scenario.observer.target.triangles),
        GAINS,
        dt=scenario.scanner.dt,
        n_scans=scenario.scanner.n_scans,
        predictions=predictions,
    )
    np.testing.assert_array_equal(np.asarray(result.is_target), flags)
    assert int(result.summary.n_updates) == flags.sum() > 100
    history = result.history
    np.testing.assert_allclose(history.pose, poses[: scenario.n_steps], atol=1e-9)
    np.testing.assert_allclose(history.size, sizes[: scenario.n_steps], atol=1e-10)
    # The estimate moved: the comparison is not between two copies of the initial state.
    assert np.abs(poses[-1] - poses[0]).max() > 1e-3


def test_zero_gains_is_pure_prediction():
    # The reference test's static structure (its "current" program): every step saved.
    twist = jnp.array([0.1, -0.2, 0.3, 0.01, 0.0, -0.02])
    scenario = _short_scenario(rotation=jnp.array([0.1, 0.0, 0.0]), size=0.1, twist=twist)
    result = sim.simulate(scenario, obs.Gains.zeros(), save="full", save_every=1)
    estimate0, size0 = sim.initial_estimate(scenario)
    expected = obs.propagate(estimate0, result.history.steps, scenario.scanner.dt).S
    np.testing.assert_allclose(result.history.pose, expected, atol=1e-12)
    np.testing.assert_allclose(result.history.size, size0)
    assert int(result.summary.n_updates) > 0


# The scan's static length for the 0.1 s gradient run (no overflow is checked below).
GRADIENT_MAX_UPDATES = 128  # measured 85 updates


def test_gradient_with_respect_to_gains_is_finite():
    scenario = _short_scenario(duration=0.1, noise=True, rotation=jnp.array([0.2, 0.1, 0.0]))

    def loss(gains):
        summary = sim.simulate(
            scenario, gains, save="summary", max_updates=GRADIENT_MAX_UPDATES
        ).summary
        return summary.mean_orientation_error + summary.mean_size_error, summary

    grads, summary = jax.grad(loss, has_aux=True)(obs.Gains(**GAINS))
    assert not bool(summary.update_overflow) and int(summary.n_updates) > 0
    values = np.array([getattr(grads, name) for name in obs.Gains.names()])
    assert np.all(np.isfinite(values))
    assert np.abs(values[[0, 6]]).min() > 0  # R and s do change the loss


def test_compensate_bias_subtracts_the_model_mean_at_the_predicted_incidence():
    from jaxscan import noise

    model = noise.hokuyo_ubg04lx()
    measured = jnp.array([0.48, 0.5, jnp.nan, 0.52])
    incidence = jnp.array([0.0, 0.5, 0.3, jnp.nan])
    corrected = obs.compensate_bias(measured, incidence, model)
    # The range whose mean measurement r + mu(r, theta) is the measured one: scipy's root of
    # it (not measured - mu(measured), which is 0.45 mm off at 0.5 m head-on).
    from scipy.optimize import brentq

    for i in range(2):

        def mean_measurement(r, i=i):
            return float(r + noise.mean(model, jnp.asarray(r), incidence[i])) - float(measured[i])

        expected = brentq(mean_measurement, 0.3, 0.7, xtol=1e-12)
        np.testing.assert_allclose(float(corrected[i]), expected, rtol=0, atol=1e-7)
    naive = float(measured[0] - noise.mean(model, measured[0], incidence[0]))
    assert 3e-4 < naive - float(corrected[0]) < 6e-4
    assert np.isnan(corrected[2])
    assert corrected[3] == measured[3]  # no predicted incidence: left as measured
    # Table 5.1 at 0.5 m head-on is about -18 mm: the correction lengthens the range.
    assert 0.01 < float(corrected[0] - measured[0]) < 0.03
    grad = jax.grad(lambda m: jnp.nansum(obs.compensate_bias(m, incidence, model)))(measured)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_min_size_floors_the_size_under_any_gains():
    scenario = _short_scenario(duration=0.3, noise=True, size=0.3)
    floor = 0.05
    config = dataclasses.replace(scenario.observer, min_size=floor)
    scenario = eqx.tree_at(lambda s: s.observer, scenario, config)
    for gain in (0.3, 3.0, 30.0):
        result = sim.simulate(scenario, obs.Gains(R=0.0, s=gain), save="decimated", save_every=7)
        assert float(np.min(np.asarray(result.history.size))) >= floor
    with pytest.raises(ValueError, match="min_size"):
        dataclasses.replace(scenario.observer, min_size=-1.0)


def test_edge_rays_need_a_neighbour_that_returned_a_range():
    """A silhouette crossing between an update ray and a neighbour that is in view, not the
    target, and returned a range; a neighbour without a return (a face near edge-on
    returns nothing) gives no edge ray."""
    n = 6
    origins = jnp.zeros((n, 3))
    angles = jnp.linspace(-0.1, 0.1, n)
    directions = jnp.stack([jnp.cos(angles), jnp.sin(angles), jnp.zeros(n)], axis=-1)
    is_target = jnp.array([False, False, True, True, False, False])
    in_view = jnp.ones(n, bool)
    returned = jnp.array([True, False, True, True, True, True])  # step 1: no return
    steps, active = jnp.array([2, 3], jnp.int32), jnp.array([True, True])
    every = obs.edge_rays(steps, active, origins, directions, is_target, in_view)
    np.testing.assert_array_equal(every.present, [[True, False], [False, True]])
    edges = obs.edge_rays(steps, active, origins, directions, is_target, in_view, returned)
    np.testing.assert_array_equal(edges.present, [[False, False], [False, True]])
    # The mid-ray between steps 3 and 4, known at step 4.
    expected = (directions[3] + directions[4]) / jnp.linalg.norm(directions[3] + directions[4])
    np.testing.assert_allclose(edges.directions[1, 1], expected, atol=1e-15)
    assert int(edges.known_at[1, 1]) == 4


def test_across_line_edges_pair_each_ray_with_the_previous_revolution():
    """`line_step` adds the mid-ray between ii and ii - line_step (the previous scan line at
    the same mirror step) where that ray is in view, returned and is not the target; its
    sigma scale is the rays' gap over one mirror step's, times sqrt(k (k + 1)) for the k-th
    edge of a run of consecutive ones (checked against a loop)."""
    n_scans, revolutions = 8, 4
    n = n_scans * revolutions
    steps_all = np.arange(n)
    azimuth = 2 * np.pi * (steps_all % n_scans) / n_scans
    elevation = 0.05 * (steps_all // n_scans)  # a pan of 0.05 rad a revolution
    directions = np.stack(
        [
            np.cos(azimuth) * np.cos(elevation),
            np.sin(azimuth) * np.cos(elevation),
            np.sin(elevation),
        ],
        axis=-1,
    )
    rng = np.random.default_rng(0)
    is_target = rng.random(n) < 0.5
    in_view = rng.random(n) < 0.9
    returned = rng.random(n) < 0.9
    # Mirror steps 2 and 3 on the target, 1 and 4 off it, every revolution: runs of in-line
    # edges across the revolutions.
    mirror = steps_all % n_scans
    is_target[(mirror == 2) | (mirror == 3)] = True
    is_target[(mirror == 1) | (mirror == 4)] = False
    in_view[(mirror >= 1) & (mirror <= 4)] = True
    returned[(mirror >= 1) & (mirror <= 4)] = True
    origins = rng.normal(size=(n, 3)) * 0.01
    steps = np.arange(n, dtype=np.int32)
    active = is_target.copy()
    arrays = [steps, active, origins, directions, is_target, in_view, returned]
    arrays = [jnp.asarray(a) for a in arrays]
    edges = obs.edge_rays(*arrays, line_step=n_scans)
    assert edges.present.shape == (n, 3)
    two = obs.edge_rays(*arrays)
    np.testing.assert_array_equal(edges.present[:, :2], two.present)
    np.testing.assert_array_equal(edges.sigma_scale[:, :2], 1.0)
    across = np.zeros(n, bool)
    for k in range(n_scans, n):
        j = k - n_scans
        across[k] = is_target[k] and in_view[j] and returned[j] and not is_target[j]
    np.testing.assert_array_equal(edges.present[:, 2], across & active)
    np.testing.assert_array_equal(edges.known_at[:, 2], steps - n_scans)
    place = np.ones(n)
    for k in range(1, n):
        if across[k] and across[k - 1]:
            place[k] = place[k - 1] + 1
    gap = np.linalg.norm(directions - directions[np.clip(steps - n_scans, 0, None)], axis=-1)
    expected = np.maximum(1.0, gap / (2 * np.sin(np.pi / n_scans))) * np.sqrt(place * (place + 1))
    scale = np.asarray(edges.sigma_scale[:, 2])
    np.testing.assert_allclose(scale[across], expected[across], rtol=1e-12)
    mid = directions + directions[np.clip(steps - n_scans, 0, None)]
    mid /= np.linalg.norm(mid, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(edges.directions[:, 2])[across], mid[across], atol=1e-12)
    # run_scale: the across-line column's run factor alone; the in-line columns' runs count
    # revolutions in which the same pair of mirror steps is an edge (a loop over steps).
    run = np.asarray(edges.run_scale)
    np.testing.assert_allclose(run[across, 2], np.sqrt(place * (place + 1))[across], rtol=1e-12)
    for column, offset in enumerate((-1, 1)):
        flag = np.zeros(n, bool)
        for k in range(n):
            j = k + offset
            if 0 <= j < n:
                flag[k] = is_target[k] and in_view[j] and returned[j] and not is_target[j]
        revolution_place = np.ones(n)
        for k in range(n_scans, n):
            if flag[k] and flag[k - n_scans]:
                revolution_place[k] = revolution_place[k - n_scans] + 1
        assert revolution_place.max() >= 2  # the case has such runs
        expected_run = np.sqrt(revolution_place * (revolution_place + 1))
        np.testing.assert_allclose(run[flag, column], expected_run[flag], rtol=1e-12)
        neighbour = np.clip(steps + offset, 0, n - 1)
        np.testing.assert_allclose(edges.origin_gaps[:, column], origins[neighbour] - origins)
        np.testing.assert_allclose(
            edges.direction_gaps[:, column], directions[neighbour] - directions
        )
    previous = np.clip(steps - n_scans, 0, None)
    np.testing.assert_allclose(edges.direction_gaps[:, 2], directions[previous] - directions)
    np.testing.assert_array_equal(two.run_scale, 1.0)
    with pytest.raises(ValueError, match="line_step"):
        obs.edge_rays(*arrays, line_step=-1)
