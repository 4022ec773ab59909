"""Per-face sums (`jaxscan.face_sums`) against the points they sum: transforms, and the
plane and plane-rate fits against the window fit's (`window_fit`, robust's) of the same
points."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxscan import face_sums, recursive, window_fit
from jaxscan.faces import mesh_faces, tangent_basis
from jaxscan.lie import so3_exp
from jaxscan.mesh import cube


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
    powers = jnp.stack([ages**k for k in range(face_sums.FACE_AGE_POWERS)])
    return face_sums.FaceMoments(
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
    moved = face_sums.rigid_transform(_moments(points, ages, membership), rotation, translation)
    expected = _moments((points - translation) @ rotation, ages, membership)
    _assert_tree_close(moved, expected, 1e-10)


def test_time_shift_forgetting_and_twist_transform():
    points, ages, membership, _ = _points(1)
    moments = _moments(points, ages, membership)
    # 0.3 s later, every age is 0.3 s older.
    shifted = face_sums.shift_moments(moments, 0.3)
    _assert_tree_close(shifted, _moments(points, ages - 0.3, membership), 1e-10)
    # An infinite time constant forgets nothing: the plain sums.
    factor = jnp.exp(-0.3 / float("inf"))
    _assert_tree_close(face_sums.decay(moments, factor), moments, 0.0)
    # Forgetting is a weight exp(-age / tau) on every point.
    forgotten = face_sums.decay(shifted, jnp.exp(-0.3 / 2.0))
    weighted = membership * jnp.exp(-0.3 / 2.0)
    _assert_tree_close(forgotten, _moments(points, ages - 0.3, weighted), 1e-10)
    # A twist correction moves a point of age tau by -tau (omega x q + v): every sum the
    # rate fit reads (age^0..age^2) follows, the point sums exactly (they are linear in the
    # points), the scatters to first order (second-order terms of ~1e-8 left); the age^3
    # sums, which would need age^4 ones, are kept only for that.
    omega, velocity = jnp.array([1e-4, 2e-4, -3e-4]), jnp.array([2e-5, -1e-5, 3e-5])
    turned = face_sums.twist_transform(moments, omega, velocity)
    moved = points - ages[:, None] * (jnp.cross(omega, points) + velocity)
    expected = _moments(moved, ages, membership)
    read = face_sums.FACE_AGE_POWERS - 1
    np.testing.assert_allclose(turned.point[:read], expected.point[:read], atol=1e-12)
    np.testing.assert_allclose(turned.scatter[:read], expected.scatter[:read], atol=1e-7)
    assert float(jnp.max(jnp.abs(turned.scatter[:read] - moments.scatter[:read]))) > 1e-6


def test_planes_and_rates_from_the_statistics_equal_robusts_fits():
    points, ages, membership, faces = _points(2, count=300)
    moments = _moments(points, ages, membership)
    planes = face_sums.face_planes(moments, faces.normal, 0.003)
    reference = window_fit.fit_planes(points, membership, faces.normal, 0.003, 0.0)
    for name in ("weight", "centroid", "normal", "spread"):
        np.testing.assert_allclose(getattr(planes, name), getattr(reference, name), atol=1e-12)
    rates = face_sums.face_rates(moments, planes, faces.normal, 0.003, 0.1)
    expected = window_fit.fit_rates(points, ages, reference, faces.normal, 0.003, 0.1)
    for name in ("normal_rate", "offset_rate", "time_variance"):
        np.testing.assert_allclose(getattr(rates, name), getattr(expected, name), atol=1e-12)


def _rate_information_reference(points, ages, membership, planes, faces, flat_length, rate_time):
    """Per face, in float64 NumPy: the information of (normal rate in the tangent basis,
    offset rate from the origin) as the inverse of the rate block of the rate fit's
    covariance (window_fit.fit_rates's features and damping), times the face's weight."""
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
    planes = face_sums.face_planes(moments, faces.normal, 0.003)
    rates = face_sums.face_rates(moments, planes, faces.normal, 0.003, 0.1)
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
        planes = face_sums.face_planes(moments, faces.normal, 0.003)
        rates = face_sums.face_rates(moments, planes, faces.normal, 0.003, 0.1)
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
    planes = face_sums.face_planes(moments, faces.normal, 0.003)
    rates = face_sums.face_rates(moments, planes, faces.normal, 0.003, 0.1)
    scale = planes.weight * rates.time_variance
    isotropic = jax.vmap(jnp.diag)(
        jnp.stack([scale * planes.spread, scale * planes.spread, scale], axis=-1)
    )
    options = recursive.RecursiveOptions()
    weight = planes.weight.at[3].set(0.0)  # a face left out
    diagonal = window_fit.plane_rate_rows(
        eqx.tree_at(lambda r: r.information, rates, None, is_leaf=lambda x: x is None),
        planes,
        faces,
        weight,
        options,
    )
    full = window_fit.plane_rate_rows(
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
    planes = face_sums.face_planes(moments, faces.normal, 0.003)

    def rates_of(moments):
        return face_sums.face_rates(moments, planes, faces.normal, 0.003, 0.1)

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
        return face_sums.face_planes(moments, faces.normal, 0.003)

    planes = planes_of(moments)
    np.testing.assert_array_equal(planes.normal[broken], faces.normal[broken])
    assert float(planes.tilt_angle[broken]) == 0.0
    assert float(planes.spread[broken]) >= 0.0
    assert float(planes.tilt_angle[faces.label != faces.label[broken]].max()) > 0
    gradient = jax.grad(lambda m: jnp.sum(planes_of(m).normal) + jnp.sum(planes_of(m).tilt_angle))(
        moments
    )
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(gradient))
