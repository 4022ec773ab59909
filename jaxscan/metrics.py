"""Error metrics of an estimate against the truth (thesis 4.2; THESIS-NOTES "Results").

Orientation error modulo the target's rotational symmetries (24 for the cube, 12 for the
regular tetrahedron), position error, relative size error, and the settling time used in
4.2.6 ("time to within 5 %"). Rotations are 3x3 matrices handled with `jax.numpy` directly;
this module imports nothing from the project.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = [
    "cube_rotations",
    "orientation_error",
    "position_error",
    "rotation_angle",
    "settled_mask",
    "settling_time",
    "size_error",
    "symmetry_coefficients",
    "tetrahedron_rotations",
    "within_band",
]


def _group_dtype(dtype: Any) -> Any:
    return jnp.result_type(float) if dtype is None else dtype


def cube_rotations(dtype: Any = None) -> Float[Array, "24 3 3"]:
    """The rotation group of the cube: the 24 signed permutation matrices with det +1.

    Args:
        dtype: floating dtype of the result (default: the default float type).

    Returns:
        (24, 3, 3) rotation matrices, the identity first, in a fixed order.
    """
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return jnp.asarray(np.stack(mats), dtype=_group_dtype(dtype))


def tetrahedron_rotations(dtype: Any = None) -> Float[Array, "12 3 3"]:
    """The rotation group of the regular tetrahedron with vertices (1,1,1), (1,-1,-1),
    (-1,1,-1), (-1,-1,1) (times any scale, centred at the origin).

    The 12 elements: the identity; +-120 deg about each of the four vertex axes; 180 deg
    about x, y and z (the axes through opposite edge midpoints).

    Args:
        dtype: floating dtype of the result (default: the default float type).

    Returns:
        (12, 3, 3) rotation matrices, the identity first, in a fixed order.
    """
    # The cyclic permutation (x, y, z) -> (y, z, x) is +120 deg about (1, 1, 1); conjugating it
    # with diag(v) moves its axis to the vertex v (diag(v) maps (1, 1, 1) to v, det diag(v)^2 = 1).
    cyc = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    vertices = ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))
    mats = [np.eye(3)]
    for v in vertices:
        d = np.diag(np.asarray(v, dtype=np.float64))
        mats += [d @ cyc @ d, d @ cyc.T @ d]
    mats += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    return jnp.asarray(np.stack(mats), dtype=_group_dtype(dtype))


def _safe_norm(x: Float[Array, "*b n"]) -> Float[Array, "*b"]:
    # Double-where: sqrt's derivative is infinite at 0, so the zero case never reaches it and
    # the gradient there is 0 (a valid subgradient of the norm) instead of NaN.
    sq = jnp.sum(x * x, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def rotation_angle(R: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch"]:
    """Rotation angle of rotation matrices, in rad in [0, pi].

    angle = atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2): the sine and cosine of the angle
    together, so the result is accurate near 0 and near pi alike (arccos of the trace alone
    loses half the digits near 0), and with a safe norm the gradient is finite everywhere,
    including at R = I.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (...) angles in rad, dtype of `R`.
    """
    R = jnp.asarray(R)
    vee = jnp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * _safe_norm(vee)
    cos = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)
    return jnp.arctan2(sin, cos)


def orientation_error(
    R_est: Float[ArrayLike, "*#batch 3 3"],
    R_true: Float[ArrayLike, "*#batch 3 3"],
    symmetry: Float[ArrayLike, "G 3 3"] | None = None,
) -> Float[Array, "*batch"]:
    """Angle between estimated and true orientation, modulo the body's rotational symmetries.

    A body with symmetry group G looks the same in orientation R and R g for every g in G
    (g acts in the body frame {B}), so the error is min_g angle(R_true^T R_est g).

    Args:
        R_est: (..., 3, 3) estimated orientation of {B} in {F}.
        R_true: (..., 3, 3) true orientation of {B} in {F}; broadcasts with `R_est`.
        symmetry: (G, 3, 3) the body's rotation group, e.g. `cube_rotations()` or
            `tetrahedron_rotations()`; None for no symmetry (the plain angle).

    Returns:
        (...) error in rad, in [0, pi] (at most ~62.8 deg for the cube). Differentiable: the
        minimum passes the gradient of the nearest group element; finite at zero error.
    """
    R_est = jnp.asarray(R_est)
    R_true = jnp.asarray(R_true)
    rel = jnp.swapaxes(R_true, -1, -2) @ R_est
    if symmetry is None:
        return rotation_angle(rel)
    group = jnp.asarray(symmetry, dtype=rel.dtype)
    if group.ndim != 3 or group.shape[-2:] != (3, 3):
        raise ValueError(
            f"orientation_error: symmetry must have shape (G, 3, 3), got {group.shape}"
        )
    # For each g, trace(rel g) and vee(rel g - (rel g)^T) are linear in rel's 9 entries: one
    # (..., 9) @ (9, 4G) product gives all of them. The angle decreases with the trace
    # (cos = (tr - 1) / 2, sin >= 0), so the nearest element is the one of largest trace
    # (among exact ties the smallest sine), and a single atan2 gives its angle: XLA's atan2
    # is a scalar library call, 24 of them cost more than the rest of the metric.
    coefficients = symmetry_coefficients(group)
    terms = rel.reshape(*rel.shape[:-2], 9) @ coefficients.reshape(9, -1)
    terms = terms.reshape(*rel.shape[:-2], 4, group.shape[0])
    trace, vx, vy, vz = (terms[..., k, :] for k in range(4))
    sin = 0.5 * _safe_norm(jnp.stack([vx, vy, vz], axis=-1))
    cos = 0.5 * (trace - 1.0)
    best_cos = jnp.max(cos, axis=-1)
    best_sin = jnp.min(jnp.where(cos == best_cos[..., None], sin, jnp.inf), axis=-1)
    return jnp.arctan2(best_sin, best_cos)


def symmetry_coefficients(group: Float[Array, "G 3 3"]) -> Float[Array, "3 3 4 G"]:
    """C (3, 3, 4, G) with sum_ij rel_ij C[i, j, :, g] = (trace, vee_x, vee_y, vee_z) of
    (rel g - (rel g)^T) (the vee without the factor 1/2): (rel g)_ab = sum_k rel_ak g_kb,
    for a (G, 3, 3) symmetry group. `orientation_error` reduces over it; `jaxscan.lanes`
    unrolls the same coefficients batch-last."""
    eye = jnp.eye(3, dtype=group.dtype)
    # d(rel g)_ab / d rel_ij = delta_ai g_jb: (i, j, a, b, G).
    d = eye[:, None, :, None, None] * jnp.moveaxis(group, 0, -1)[None, :, None, :, :]
    trace = d[:, :, 0, 0] + d[:, :, 1, 1] + d[:, :, 2, 2]
    vee_x = d[:, :, 2, 1] - d[:, :, 1, 2]
    vee_y = d[:, :, 0, 2] - d[:, :, 2, 0]
    vee_z = d[:, :, 1, 0] - d[:, :, 0, 1]
    return jnp.stack([trace, vee_x, vee_y, vee_z], axis=2)


def position_error(
    p_est: Float[ArrayLike, "*#batch 3"], p_true: Float[ArrayLike, "*#batch 3"]
) -> Float[Array, "*batch"]:
    """Euclidean distance between estimated and true position.

    Args:
        p_est: (..., 3) estimated position in m (any frame, the same as `p_true`).
        p_true: (..., 3) true position in m; broadcasts with `p_est`.

    Returns:
        (...) distance in m. The gradient at zero error is 0, not NaN (safe norm).
    """
    return _safe_norm(jnp.asarray(p_est) - jnp.asarray(p_true))


def size_error(
    s_est: Float[ArrayLike, "*#batch"], s_true: Float[ArrayLike, "*#batch"]
) -> Float[Array, "*batch"]:
    """Relative, signed size error (s_est - s_true) / s_true.

    Positive when the estimate is too large: +0.3 is the thesis's "30 % too large". Take
    `jnp.abs` of it for a magnitude (e.g. before `settling_time`, which uses |error| anyway).

    Args:
        s_est: estimated size (edge length) in m.
        s_true: true size in m, non-zero; broadcasts with `s_est`.

    Returns:
        Dimensionless relative error, broadcast shape.
    """
    s_est = jnp.asarray(s_est)
    s_true = jnp.asarray(s_true)
    return (s_est - s_true) / s_true


def _check_fraction(fraction: Any) -> None:
    if isinstance(fraction, jax.core.Tracer):
        return
    value = float(fraction)
    if not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"settling_time: fraction = {value} is outside the allowed range (0, inf)")


def within_band(
    errors: Float[ArrayLike, "*batch n"], *, fraction: float = 0.05
) -> Bool[Array, "*batch n"]:
    """Whether each sample is within `fraction` of the series' initial error magnitude.

    |errors[..., k]| <= fraction * |errors[..., 0]|. NaN samples count as inside: a missing
    value (e.g. no update, no measurement) does not break the band.

    Args:
        errors: (..., n) error series along the last axis (any unit).
        fraction: band half-width relative to |errors[..., 0]|, > 0.

    Returns:
        (..., n) boolean mask.
    """
    _check_fraction(fraction)
    errors = jnp.asarray(errors)
    if errors.ndim < 1 or errors.shape[-1] < 1:
        raise ValueError(f"within_band: errors must have shape (..., n >= 1), got {errors.shape}")
    mag = jnp.abs(errors)
    band = fraction * mag[..., :1]
    return ~(mag > band)  # NaN compares False, so NaN samples land inside


def settled_mask(
    errors: Float[ArrayLike, "*batch n"], *, fraction: float = 0.05
) -> Bool[Array, "*batch n"]:
    """True from the settling index on: the sample and every later one are within the band.

    Args:
        errors: (..., n) error series along the last axis.
        fraction: band half-width relative to |errors[..., 0]|, > 0.

    Returns:
        (..., n) boolean mask, False before the last sample outside the band and at it.
    """
    return jnp.arange(jnp.shape(errors)[-1]) >= _settling_index(errors, fraction)[..., None]


def _settling_index(errors: ArrayLike, fraction: float) -> Array:
    inside = within_band(errors, fraction=fraction)
    n = inside.shape[-1]
    # One past the last sample outside the band; 0 if none is; n if the last one is outside.
    last_outside = jnp.max(jnp.where(inside, -1, jnp.arange(n)), axis=-1)
    return last_outside + 1


def settling_time(
    errors: Float[ArrayLike, "*batch n"],
    times: Float[ArrayLike, "*#batch n"],
    *,
    fraction: float = 0.05,
) -> Float[Array, "*batch"]:
    """First time after which |error| stays within `fraction` of its initial value |error[0]|.

    The settling time is times[k*], k* the first index with |errors[j]| <= fraction *
    |errors[0]| for every j >= k*. Decisions: NaN samples are ignored (they neither break nor
    make the band), so trailing NaNs do not prevent settling; a NaN initial error leaves the
    band undefined and gives NaN; an initial error of exactly 0 gives a zero band that only
    exact zeros meet. The result is +inf when the last sample is outside the band (never
    settles). Piecewise constant in the errors: its gradient is zero.

    Args:
        errors: (..., n) error series along the last axis (e.g. orientation error in rad;
            the sign does not matter).
        times: (n,) or broadcastable (..., n) sample times in s, increasing.
        fraction: band half-width relative to |errors[..., 0]|, > 0; 0.05 is 4.2.6's 5 %.

    Returns:
        (...) settling time in the unit of `times`, dtype of `times` (floating); +inf if it
        never settles, NaN if errors[..., 0] is NaN.
    """
    errors = jnp.asarray(errors)
    times = jnp.asarray(times)
    if not jnp.issubdtype(times.dtype, jnp.floating):
        times = times.astype(float)
    if errors.ndim < 1 or times.ndim < 1 or times.shape[-1] != errors.shape[-1]:
        raise ValueError(
            f"settling_time: errors (..., n) and times (n,) must share the last axis, got "
            f"shapes {errors.shape} and {times.shape}"
        )
    n = errors.shape[-1]
    shape = jnp.broadcast_shapes(times.shape, errors.shape)
    k = jnp.broadcast_to(_settling_index(errors, fraction), shape[:-1])
    t = jnp.take_along_axis(
        jnp.broadcast_to(times, shape), jnp.minimum(k, n - 1)[..., None], axis=-1
    )[..., 0]
    undefined = jnp.broadcast_to(jnp.isnan(errors[..., 0]), shape[:-1])
    return jnp.where(undefined, jnp.nan, jnp.where(k < n, t, jnp.inf))
