"""Variant "recursive" (`jaxscan.recursive`): per-face statistics instead of a window."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import config as config_lib
from jaxscan import observer as obs
from jaxscan import recursive, robust
from jaxscan import simulate as sim
from jaxscan.faces import mesh_faces, tangent_basis
from jaxscan.lie import so3_exp
from jaxscan.mesh import cube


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


def _points(seed, count=200):
    """Random body-frame points with ages (s, <= 0), face slots and weights."""
    faces = mesh_faces(cube(0.1))
    keys = jax.random.split(jax.random.key(seed), 4)
    points = 0.05 * jax.random.normal(keys[0], (count, 3))
    ages = -jax.random.uniform(keys[1], (count,))
    slot = faces.label[jax.random.randint(keys[2], (count,), 0, 12)]
    weights = jax.random.uniform(keys[3], (count,))
    membership = (slot[:, None] == jnp.arange(12)[None, :]) * weights[:, None]
    return points, ages, membership, faces


def _moments(points, ages, membership):
    """FaceMoments recomputed from the points (the reference)."""
    powers = jnp.stack([ages**k for k in range(recursive.FACE_AGE_POWERS)])
    return recursive.FaceMoments(
        weight=jnp.einsum("kw,wt->kt", powers, membership),
        point=jnp.einsum("kw,wt,wi->kti", powers, membership, points),
        scatter=jnp.einsum("kw,wt,wi,wj->ktij", powers, membership, points, points),
    )


def _assert_tree_close(a, b, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=atol)


def test_rigid_transform_of_the_statistics_equals_recomputing_them():
    points, ages, membership, _ = _points(0)
    rotation = so3_exp(jnp.array([0.4, -0.3, 0.7]))
    translation = jnp.array([0.01, -0.02, 0.03])
    moved = recursive.rigid_transform(_moments(points, ages, membership), rotation, translation)
    expected = _moments((points - translation) @ rotation, ages, membership)
    _assert_tree_close(moved, expected, 1e-10)


def test_time_shift_forgetting_and_twist_transform():
    points, ages, membership, _ = _points(1)
    moments = _moments(points, ages, membership)
    # 0.3 s later, every age is 0.3 s older.
    shifted = recursive.shift_moments(moments, 0.3)
    _assert_tree_close(shifted, _moments(points, ages - 0.3, membership), 1e-10)
    # An infinite time constant forgets nothing: the plain sums.
    factor = jnp.exp(-0.3 / float("inf"))
    _assert_tree_close(recursive.decay(moments, factor), moments, 0.0)
    # Forgetting is a weight exp(-age / tau) on every point.
    forgotten = recursive.decay(shifted, jnp.exp(-0.3 / 2.0))
    weighted = membership * jnp.exp(-0.3 / 2.0)
    _assert_tree_close(forgotten, _moments(points, ages - 0.3, weighted), 1e-10)
    # A twist correction moves a point of age tau by -tau (omega x q + v): every sum the
    # rate fit reads (age^0..age^2) follows, the point sums exactly (they are linear in the
    # points), the scatters to first order (second-order terms of ~1e-8 left); the age^3
    # sums, which would need age^4 ones, are kept only for that.
    omega, velocity = jnp.array([1e-4, 2e-4, -3e-4]), jnp.array([2e-5, -1e-5, 3e-5])
    turned = recursive.twist_transform(moments, omega, velocity)
    moved = points - ages[:, None] * (jnp.cross(omega, points) + velocity)
    expected = _moments(moved, ages, membership)
    read = recursive.FACE_AGE_POWERS - 1
    np.testing.assert_allclose(turned.point[:read], expected.point[:read], atol=1e-12)
    np.testing.assert_allclose(turned.scatter[:read], expected.scatter[:read], atol=1e-7)
    assert float(jnp.max(jnp.abs(turned.scatter[:read] - moments.scatter[:read]))) > 1e-6


def test_planes_and_rates_from_the_statistics_equal_robusts_fits():
    points, ages, membership, faces = _points(2, count=300)
    moments = _moments(points, ages, membership)
    planes = recursive.face_planes(moments, faces.normal, 0.003)
    reference = robust.fit_planes(points, membership, faces.normal, 0.003, 0.0)
    for name in ("weight", "centroid", "normal", "spread"):
        np.testing.assert_allclose(getattr(planes, name), getattr(reference, name), atol=1e-12)
    rates = recursive.face_rates(moments, planes, faces.normal, 0.003, 0.1)
    expected = robust.fit_rates(points, ages, reference, faces.normal, 0.003, 0.1)
    for name in ("normal_rate", "offset_rate", "time_variance"):
        np.testing.assert_allclose(getattr(rates, name), getattr(expected, name), atol=1e-12)


def _rate_information_reference(points, ages, membership, planes, faces, flat_length, rate_time):
    """Per face, in float64 NumPy: the information of (normal rate in the tangent basis,
    offset rate from the origin) as the inverse of the rate block of the rate fit's
    covariance (robust.fit_rates's features and damping), times the face's weight."""
    basis = np.asarray(tangent_basis(faces.normal))
    points, ages, membership = (np.asarray(a, np.float64) for a in (points, ages, membership))
    damping = np.diag([flat_length**2] * 2 + [flat_length**2 * rate_time**2] * 2)
    damping = np.pad(damping, (0, 2))
    damping[4, 4], damping[5, 5] = 1e-9, rate_time**2
    result = []
    for t in range(membership.shape[1]):
        weights = membership[:, t]
        total = weights.sum()
        if total == 0:  # an empty face: no information
            result.append(np.zeros((3, 3)))
            continue
        tau = ages - (weights @ ages) / total
        deviation = points - np.asarray(planes.centroid[t])
        tangent = deviation @ basis[t].T
        features = np.concatenate(
            [tangent, tau[:, None] * tangent, -np.ones((len(tau), 1)), -tau[:, None]], axis=1
        )
        system = (features.T * weights) @ features / total + damping
        covariance = np.linalg.inv(system)[np.ix_([2, 3, 5], [2, 3, 5])] / total
        # offset rate from the origin = d1 + rho . centroid (rho in the tangent basis).
        to_origin = np.eye(3)
        to_origin[2, :2] = basis[t] @ np.asarray(planes.centroid[t])
        result.append(np.linalg.inv(to_origin @ covariance @ to_origin.T))
    return np.stack(result)


def test_rate_information_is_the_inverse_of_the_rate_covariance():
    points, ages, membership, faces = _points(6, count=400)
    moments = _moments(points, ages, membership)
    planes = recursive.face_planes(moments, faces.normal, 0.003)
    rates = recursive.face_rates(moments, planes, faces.normal, 0.003, 0.1)
    expected = _rate_information_reference(points, ages, membership, planes, faces, 0.003, 0.1)
    np.testing.assert_allclose(rates.information, expected, rtol=1e-7)


def test_rate_information_sees_a_pan_confound_tilt_and_offset_rate():
    # One pan sweep: the scan lines cross the face in order, so a point's age goes with its
    # place along the face, and a tilt about the face's other axis reads as an offset rate.
    faces = mesh_faces(cube(0.1))
    basis = tangent_basis(faces.normal)
    face = 0
    keys = jax.random.split(jax.random.key(7), 2)
    along = jax.random.uniform(keys[0], (400,), minval=-0.04, maxval=0.04)
    across = jax.random.uniform(keys[1], (400,), minval=-0.04, maxval=0.04)
    points = 0.05 * faces.normal[face] + along[:, None] * basis[face, 0]
    points = points + across[:, None] * basis[face, 1]
    membership = jnp.zeros((400, 12)).at[:, face].set(1.0)
    swept = along / 0.08 - 0.5  # ages -1 .. 0 s, with the place along the face
    mixed = jax.random.uniform(jax.random.key(8), (400,)) - 1.0  # ages -1 .. 0 s, any place
    information = {}
    for name, ages in (("swept", swept), ("mixed", mixed)):
        moments = _moments(points, ages, membership)
        planes = recursive.face_planes(moments, faces.normal, 0.003)
        rates = recursive.face_rates(moments, planes, faces.normal, 0.003, 0.1)
        information[name] = (rates.information[face, 2, 2], rates.time_variance[face])
    # Mixed ages: the offset rate is told by the age spread alone (weight x (time variance +
    # the rate damping rate_time^2)).
    np.testing.assert_allclose(
        information["mixed"][0], 400 * (information["mixed"][1] + 0.1**2), rtol=0.02
    )
    # Swept: the same time spread tells the offset rate over 20 times less than that (beyond
    # the damping's prior; measured 0.55 against 32.6).
    told = information["swept"][0] - 400 * 0.1**2
    assert 0 < told < 0.05 * 400 * information["swept"][1]


def test_rate_rows_from_isotropic_information_equal_the_diagonal_rows():
    # With each face's information diag(w v s, w v s, w v) (weight w, time variance v,
    # spread s: no correlations), the rows are robust's diagonal ones.
    points, ages, membership, faces = _points(9, count=300)
    moments = _moments(points, ages, membership)
    planes = recursive.face_planes(moments, faces.normal, 0.003)
    rates = recursive.face_rates(moments, planes, faces.normal, 0.003, 0.1)
    scale = planes.weight * rates.time_variance
    isotropic = jax.vmap(jnp.diag)(
        jnp.stack([scale * planes.spread, scale * planes.spread, scale], axis=-1)
    )
    options = recursive.RecursiveOptions()
    weight = planes.weight.at[3].set(0.0)  # a face left out
    diagonal = robust.plane_rate_rows(
        eqx.tree_at(lambda r: r.information, rates, None, is_leaf=lambda x: x is None),
        planes,
        faces,
        weight,
        options,
    )
    full = robust.plane_rate_rows(
        eqx.tree_at(lambda r: r.information, rates, isotropic), planes, faces, weight, options
    )
    for a, b in zip(full, diagonal, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.abs(b).max()))


def test_a_face_whose_age_moments_are_inconsistent_measures_no_rate():
    # After twist corrections the age^2 sums are first-order only (`twist_transform`), and a
    # face's rate system can stop being positive definite: measured in tuning runs, its
    # solve was NaN and so was every gain's gradient. Such a face measures no rate.
    points, ages, membership, faces = _points(2, count=300)
    moments = _moments(points, ages, membership)
    broken = 0
    # The age^2 weight far below (sum w tau)^2 / sum w: a negative time variance.
    moments = eqx.tree_at(lambda m: m.weight, moments, moments.weight.at[2, broken].set(-1.0))
    planes = recursive.face_planes(moments, faces.normal, 0.003)

    def rates_of(moments):
        return recursive.face_rates(moments, planes, faces.normal, 0.003, 0.1)

    rates = rates_of(moments)
    assert float(jnp.abs(rates.normal_rate[broken]).max()) == 0.0
    assert float(rates.offset_rate[broken]) == 0.0
    assert float(rates.time_variance[broken]) == 0.0
    other = faces.label[faces.label != faces.label[broken]][0]
    assert float(rates.time_variance[other]) > 0
    gradient = jax.grad(
        lambda m: jnp.sum(rates_of(m).offset_rate) + jnp.sum(rates_of(m).normal_rate)
    )(moments)
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(gradient))


def test_a_face_whose_scatter_is_indefinite_keeps_its_predicted_normal():
    # The same first-order drift of the age^0 scatter (measured in tuning runs): the tangent
    # covariance turns indefinite; the face keeps its predicted normal, gradients stay finite.
    points, ages, membership, faces = _points(3, count=300)
    moments = _moments(points, ages, membership)
    broken = 0
    tangent = tangent_basis(faces.normal)[broken, 0]
    dent = -(moments.weight[0, broken] * 0.01) * jnp.outer(tangent, tangent)
    moments = eqx.tree_at(lambda m: m.scatter, moments, moments.scatter.at[0, broken].add(dent))

    def planes_of(moments):
        return recursive.face_planes(moments, faces.normal, 0.003)

    planes = planes_of(moments)
    np.testing.assert_array_equal(planes.normal[broken], faces.normal[broken])
    assert float(planes.tilt_angle[broken]) == 0.0
    assert float(planes.spread[broken]) >= 0.0
    assert float(planes.tilt_angle[faces.label != faces.label[broken]].max()) > 0
    gradient = jax.grad(lambda m: jnp.sum(planes_of(m).normal) + jnp.sum(planes_of(m).tilt_angle))(
        moments
    )
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(gradient))


def test_exact_initial_estimate_stays_close_without_noise():
    result = sim.simulate(_scenario(), save="summary")
    assert int(result.summary.n_updates) > 400
    # Silhouette mid-rays are up to half a mirror step off the edge (as in robust); measured
    # 0.016 deg, +0.087 %, 0.07 mm.
    assert float(jnp.rad2deg(result.summary.final_orientation_error)) < 0.1
    assert abs(float(result.summary.final_size_error)) < 2e-3
    assert float(result.summary.final_position_error) < 5e-4
    # Without them (planes only), the exact estimate is a fixed point to rounding.
    planes_only = recursive.RecursiveOptions(edges=False)
    scenario = _scenario()
    scenario = dataclasses.replace(
        scenario, observer=dataclasses.replace(scenario.observer, options=planes_only)
    )
    result = sim.simulate(scenario, save="summary")
    assert float(result.summary.final_orientation_error) < 1e-8
    assert abs(float(result.summary.final_size_error)) < 1e-9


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
    scenario = _scenario()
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


@pytest.mark.xdist_group("recursive_twenty_degrees")  # one fixture computation
def test_converges_from_20_degrees_and_30_percent_without_noise(twenty_degrees):
    summary = twenty_degrees[2].summary
    # Measured at 0.6 s with the default gains and options: 0.16, 0.07, 0.04, 0.43 deg,
    # sizes +0.28, -0.05, +0.09, +0.76 %. (16 random axes, +-30 %: all within 2.9 deg at
    # 0.6 s; without the trust region 5 of 8 were 24-45 deg off.)
    orientation = np.rad2deg(np.asarray(summary.final_orientation_error))
    assert np.all(orientation < 1.0), orientation
    assert np.all(np.abs(np.asarray(summary.final_size_error)) < 0.01)


@pytest.mark.xdist_group("recursive_twenty_degrees")  # one fixture computation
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


def test_zero_gains_is_pure_prediction():
    scenario = _scenario(rotation=jnp.array([0.1, 0.2, 0.0]), size=0.2)
    result = sim.simulate(scenario, obs.Gains.zeros(), save="summary")
    estimate, size = sim.initial_estimate(scenario)
    expected = obs.propagate(estimate, result.final.step, scenario.scanner.dt)
    np.testing.assert_allclose(result.final.estimate.S, expected.S, atol=1e-12)
    np.testing.assert_allclose(result.final.size, size, atol=1e-15)


def test_gradient_with_respect_to_gains_is_finite_and_matches_differences():
    scenario = _scenario(duration=0.15, rotation=jnp.deg2rad(5.0) * jnp.eye(3)[2], size=0.1)
    # The scan length a plain `simulate` would pick, from the cheap first pass only: the loss's
    # forward program is then compiled once (for the six differences), the gradient once.
    max_updates = sim._count_updates(sim.prepare(scenario)[2])

    def loss(gains):
        summary = sim.simulate(scenario, gains, save="summary", max_updates=max_updates).summary
        return summary.final_orientation_error + summary.final_size_error**2

    gains = recursive.default_gains()
    gradient = jax.grad(loss)(gains)
    values = np.array(list(gradient.to_dict().values()))
    assert np.all(np.isfinite(values))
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


def test_options_and_config_are_validated():
    with pytest.raises(ValueError, match="colour: unknown for variant 'recursive'"):
        recursive.options_from_dict({"colour": 1})
    with pytest.raises(ValueError, match=r"time_constant = 0.0: must be in \(0, inf\] s"):
        recursive.options_from_dict({"time_constant": 0.0})
    with pytest.raises(ValueError, match=r"gate_distance = -1.0: must be in \(0, inf\] m"):
        recursive.RecursiveOptions(gate_distance=-1.0)
    with pytest.raises(ValueError, match=r"walk_step = -0.001: must be in \[0, inf\) m"):
        recursive.options_from_dict({"walk_step": -0.001})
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
