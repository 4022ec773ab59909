"""Per-face sums of body-frame points, and the plane and plane-rate fits read from them.

The statistics that variant "recursive" (`jaxscan.recursive`) keeps instead of a window of
rays: for each face slot T of the target mesh, forgetting-weighted sums of its points'
weights, positions and scatters by power k of their age tau (`FaceMoments`), and of the
silhouette rows' information pairs (`EdgeMoments`). What moves them: time (`shift_moments`,
`decay`), a pose correction (`rigid_transform`, exact) and a twist correction
(`twist_transform`, first order). What reads them: `face_planes` and `face_rates`, which
equal `window_fit.fit_planes` / `window_fit.fit_rates` of the same points
(tests/test_face_sums.py), and `face_rates`' marginal information of each face's plane
rates. Shapes: n age powers, T face slots; lengths in m, ages in s.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxscan import window_fit
from jaxscan.faces import tangent_basis
from jaxscan.lie import hat, small_matmul
from jaxscan.spd import solve_spd, solve_spd_checked


def quadratic(basis_a, matrix, basis_b):
    """basis_a matrix basis_b^T over the batch axes (small matrices, fusible)."""
    return small_matmul(small_matmul(basis_a, matrix), jnp.swapaxes(basis_b, -1, -2))


def matvec(matrix, vector):
    """matrix @ vector over the batch axes (small, fusible)."""
    return jnp.sum(matrix * vector[..., None, :], axis=-1)


FACE_AGE_POWERS = 4
"""Age powers k = 0 .. 3 of the face sums: the rate fit reads k <= 2; k = 3 keeps the k = 2
sums exact to first order under a twist correction (`twist_transform`). Without the twist
paths (`recursive.RecursiveOptions.twist_paths`) the sums keep k = 0 only."""


class FaceMoments(eqx.Module):
    """Forgetting-weighted sums over each face's body-frame points, by power k = 0 .. n-1
    of the points' age tau (s, <= 0, relative to the latest update); n = `FACE_AGE_POWERS`.

    Attributes:
        weight: (n,T) sum w tau^k.
        point: (n,T,3) sum w tau^k q, m.
        scatter: (n,T,3,3) sum w tau^k q q^T, m^2.
    """

    weight: Float[Array, "n T"]
    point: Float[Array, "n T 3"]
    scatter: Float[Array, "n T 3 3"]


class EdgeMoments(eqx.Module):
    """Forgetting-weighted sums over the silhouette rows (J (7,), residual r, weight w), by
    power k = 0 .. n-1 of their age tau (s); n = 3, or 1 without the twist paths (whose
    transform and silhouette rates read k = 1, 2).

    Attributes:
        weight: (n,) sum w tau^k.
        information: (n,7,7) sum w tau^k J J^T.
        vector: (n,7) sum w tau^k J r.
    """

    weight: Float[Array, " 3"]
    information: Float[Array, "3 7 7"]
    vector: Float[Array, "3 7"]


def shift_moments(moments, elapsed: Float[Array, ""]):
    """Age moments (leading axis n: k = 0 .. n-1) re-referenced `elapsed` seconds later:
    tau -> tau - elapsed, so sum tau'^k x = binomial sums of the old moments."""

    def one(x):
        e = -jnp.asarray(elapsed, x.dtype)
        shifted = [
            sum(math.comb(k, j) * e ** (k - j) * x[j] for j in range(k + 1))
            for k in range(x.shape[0])
        ]
        return jnp.stack(shifted)

    return jax.tree.map(one, moments)


def decay(moments, factor: Float[Array, ""]):
    """Every sum times `factor` (the forgetting over the elapsed time)."""
    return jax.tree.map(lambda x: x * jnp.asarray(factor, x.dtype), moments)


def rigid_transform(
    moments: FaceMoments, rotation: Float[Array, "3 3"], translation: Float[Array, "3"]
) -> FaceMoments:
    """The sums of the points q' = rotation^T (q - translation) (a correction T <- T C with
    C = (rotation, translation) seen from the corrected frame), exactly."""
    weight, point, scatter = moments.weight, moments.point, moments.scatter
    moved = point - weight[..., None] * translation  # sum w tau^k (q - t)
    outer = point[..., :, None] * translation[None, None, None, :]
    centred = (
        scatter
        - outer
        - jnp.swapaxes(outer, -1, -2)
        + weight[..., None, None] * jnp.outer(translation, translation)
    )
    return FaceMoments(
        weight=weight,
        point=matvec(rotation.T, moved),
        scatter=quadratic(rotation.T, centred, rotation.T),
    )


def twist_transform(
    moments: FaceMoments, omega: Float[Array, "3"], velocity: Float[Array, "3"]
) -> FaceMoments:
    """The sums after a twist correction (omega, velocity) (body frame, rad/s, m/s): a point
    of age tau moves to q - tau (omega x q + velocity), to first order in the correction; the
    highest age moments are left unchanged (they would need the next ones; why the sums keep
    one power more than the rate fit reads: `jaxscan.recursive`'s docstring)."""
    weight, point, scatter = moments.weight, moments.point, moments.scatter
    a = -omega
    b = -velocity
    cross = hat(a)
    last = weight.shape[0] - 1
    later_point = point[1:]  # k + 1 for k = 0 .. last - 1
    new_point = point[:last] + matvec(cross, later_point) + weight[1:, :, None] * b
    turned = small_matmul(cross, scatter[1:])
    moved = later_point[..., :, None] * b[None, None, None, :]
    new_scatter = (
        scatter[:last] + turned + jnp.swapaxes(turned, -1, -2) + moved + jnp.swapaxes(moved, -1, -2)
    )
    return FaceMoments(
        weight=weight,
        point=jnp.concatenate([new_point, point[last:]]),
        scatter=jnp.concatenate([new_scatter, scatter[last:]]),
    )


def _centred(moments: FaceMoments, about_time: Float[Array, " T"], centroid):
    """Moments of tau - about_time (per face) of the deviations q - centroid: (3,T) weights,
    (3,T,3) deviation sums, (3,T,3,3) deviation scatters."""

    def shift(x):
        e = about_time.reshape(about_time.shape + (1,) * (x.ndim - 2))
        return jnp.stack([x[0], x[1] - e * x[0], x[2] - 2.0 * e * x[1] + e * e * x[0]])

    weight, point, scatter = shift(moments.weight), shift(moments.point), shift(moments.scatter)
    deviation = point - weight[..., None] * centroid
    outer = point[..., :, None] * centroid[None, :, None, :]
    deviation_scatter = (
        scatter
        - outer
        - jnp.swapaxes(outer, -1, -2)
        + weight[..., None, None] * (centroid[:, :, None] * centroid[:, None, :])
    )
    return weight, deviation, deviation_scatter


def face_planes(
    moments: FaceMoments, face_normals: Float[Array, "T 3"], flat_length: float
) -> window_fit.FacePlanes:
    """`window_fit.fit_planes` (one unweighted pass) from the sums: each face's plane through
    its centroid, the predicted normal tilted in its tangent plane (damped by
    `flat_length`^2). `point_weight` is (0,T): there are no points."""
    dtype = moments.weight.dtype
    total = moments.weight[0]
    safe_total = jnp.maximum(total, 1e-12)
    centroid = moments.point[0] / safe_total[:, None]
    covariance = moments.scatter[0] / safe_total[:, None, None]
    covariance = covariance - centroid[:, :, None] * centroid[:, None, :]
    basis = tangent_basis(face_normals)  # (T, 2, 3)
    spread = quadratic(basis, covariance, basis)
    coupling = matvec(basis, matvec(covariance, face_normals))
    tangent_variance = jnp.maximum(0.5 * (spread[:, 0, 0] + spread[:, 1, 1]), 0.0)
    spread = spread + flat_length**2 * jnp.eye(2, dtype=dtype)
    delta, positive = solve_spd_checked(spread, coupling)  # (T, 2)
    # As in `face_rates`: `twist_transform` moves the scatter to first order only, and after
    # twist corrections a face's tangent scatter can turn indefinite (measured: pivots down
    # to -3e-6 m^2 in tuning runs, NaN gradients). Such a face keeps its predicted normal.
    delta = jnp.where(positive[:, None], -delta, 0.0)
    tilted = face_normals + jnp.sum(delta[:, :, None] * basis, axis=1)
    normal = tilted / jnp.linalg.norm(tilted, axis=-1, keepdims=True)
    squared_tilt = jnp.sum(delta * delta, axis=-1)
    # sqrt's gradient at 0 is infinite: the double where.
    safe_tilt = jnp.where(squared_tilt > 0, squared_tilt, 1.0)
    tilt = jnp.where(squared_tilt > 0, jnp.arctan(jnp.sqrt(safe_tilt)), 0.0)
    return window_fit.FacePlanes(
        weight=total,
        centroid=centroid,
        normal=normal,
        tilt_angle=tilt,
        point_weight=jnp.zeros((0, total.shape[0]), dtype),
        spread=tangent_variance,
    )


def face_rates(
    moments: FaceMoments,
    planes: window_fit.FacePlanes,
    face_normals: Float[Array, "T 3"],
    flat_length: float,
    rate_time: float,
) -> window_fit.FaceRates:
    """`window_fit.fit_rates` from the sums: per face, the plane (n + delta + tau rho) . q' =
    d0 + tau d1 about the centroid and the points' mean age, the same six unknowns and
    damping."""
    dtype = moments.weight.dtype
    total = jnp.maximum(moments.weight[0], 1e-12)
    mean_time = moments.weight[1] / total
    weight, deviation, scatter = _centred(moments, mean_time, planes.centroid)
    basis = tangent_basis(face_normals)  # (T, 2, 3)
    # Features (B d, tau B d, -1, -tau), target -n . d (window_fit.fit_rates).
    tangent_scatter = quadratic(basis, scatter, basis)  # (3,T,2,2)
    tangent_sum = matvec(basis, deviation)  # (3,T,2)
    normal_scatter = matvec(basis, matvec(scatter, face_normals))  # (3,T,2)
    normal_sum = jnp.sum(deviation * face_normals, axis=-1)  # (3,T)
    top = jnp.concatenate(
        [
            jnp.concatenate([tangent_scatter[0], tangent_scatter[1]], axis=-1),
            jnp.concatenate([tangent_scatter[1], tangent_scatter[2]], axis=-1),
        ],
        axis=-2,
    )  # (T,4,4)
    cross = -jnp.stack(
        [
            jnp.concatenate([tangent_sum[0], tangent_sum[1]], axis=-1),
            jnp.concatenate([tangent_sum[1], tangent_sum[2]], axis=-1),
        ],
        axis=-1,
    )  # (T,4,2)
    corner = jnp.stack(
        [jnp.stack([weight[0], weight[1]], -1), jnp.stack([weight[1], weight[2]], -1)], -2
    )  # (T,2,2)
    system = jnp.concatenate(
        [
            jnp.concatenate([top, cross], axis=-1),
            jnp.concatenate([jnp.swapaxes(cross, -1, -2), corner], axis=-1),
        ],
        axis=-2,
    )  # (T,6,6)
    rhs = jnp.concatenate(
        [-normal_scatter[0], -normal_scatter[1], normal_sum[0][:, None], normal_sum[1][:, None]],
        axis=-1,
    )  # (T,6)
    system = system / total[:, None, None]
    rhs = rhs / total[:, None]
    damping = window_fit.rate_damping(flat_length, rate_time, dtype)
    damped = system + jnp.diag(damping)
    solution, positive = solve_spd_checked(damped, rhs)
    # The sums of a face are a Gram matrix of its points' features, positive definite with
    # the damping, but `twist_transform` moves their age moments to first order only (the
    # highest ones stay): after twist corrections a face's system can lose definiteness, and
    # its solve would be NaN (and NaN the gains' gradient). Such a face measures no rate.
    time_variance = weight[2] / total
    measured = positive & (time_variance > 0)
    normal_rate = jnp.sum(solution[:, 2:4, None] * basis, axis=1)
    offset_rate = solution[:, 5] + jnp.sum(normal_rate * planes.centroid, axis=-1)
    information = _rate_information(damped, total, basis, planes.centroid)
    information = jnp.where(measured[:, None, None], information, 0.0)
    return window_fit.FaceRates(
        normal_rate=jnp.where(measured[:, None], normal_rate, 0.0),
        offset_rate=jnp.where(measured, offset_rate, 0.0),
        time_variance=jnp.where(measured, time_variance, 0.0),
        information=information,
    )


def _rate_information(damped, total, basis, centroid):
    """Per face (T,3,3): the information (times sigma^2) of (the normal rate in `basis`, the
    offset rate from the origin), from the rate fit's normalised system `damped` (T,6,6;
    unknowns tilt (2), normal rate (2), offset (1), offset rate about the centroid (1)) with
    the tilt and offset marginalised out (Schur complement): within one pan sweep a point's
    age and its place on the face go together, so a tilt reads as an offset rate, and the
    marginal information says how much of the rate the data really tell."""
    rates = jnp.asarray([2, 3, 5])
    nuisance = jnp.asarray([0, 1, 4])
    a_rr = damped[:, rates][:, :, rates]
    a_rn = damped[:, rates][:, :, nuisance]
    a_nn = damped[:, nuisance][:, :, nuisance]
    columns = [solve_spd(a_nn, jnp.swapaxes(a_rn, -1, -2)[..., j]) for j in range(3)]
    schur = a_rr - small_matmul(a_rn, jnp.stack(columns, axis=-1))
    schur = 0.5 * (schur + jnp.swapaxes(schur, -1, -2)) * total[:, None, None]
    # offset rate from the origin = d1 + (B^T rho) . centroid: (rho, d1) -> (rho, that).
    lever = matvec(basis, centroid)  # (T, 2)
    dtype = damped.dtype
    inverse_map = jnp.broadcast_to(jnp.eye(3, dtype=dtype), schur.shape)
    inverse_map = inverse_map.at[:, 2, :2].set(-lever)
    return quadratic(jnp.swapaxes(inverse_map, -1, -2), schur, jnp.swapaxes(inverse_map, -1, -2))
