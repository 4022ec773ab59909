"""SO(3) and SE(3) for jaxscan: hat/vee, exponential and logarithm maps, quaternions, poses.

Conventions (thesis ch. 2 and THESIS-NOTES):

- Quaternions are (w, x, y, z), scalar first, and represent rotations; every function that
  takes one normalises it first, so any nonzero 4-vector is accepted.
- Twists are ordered xi = (omega, v): angular part first, then linear (eq. 2.26).
- Rotation vectors (scaled axis, eq. 2.18) returned by logarithms have angle in [0, pi].
- Poses are 4x4 homogeneous matrices [[R, p], [0, 1]] (eq. 2.25); `transform_points` is the
  left action R x + p (eq. 2.30).

Every function broadcasts over leading batch axes, works under `jit`/`vmap`, keeps the floating
dtype it is given (integer inputs become the default float) and is finite and differentiable
at angle 0 and near pi: small-angle branches use the double-`where` (the unused branch sees a
safe argument, so no NaN reaches a gradient).

`jaxlie` is used where its conventions and dtype behaviour match ours (`jaxlie.SO3`'s
quaternion exp and matrix conversions, which are also wxyz). Our own code is used where they do
not: `jaxlie.SE3` orders its tangent (v, omega) and, like `SO3.apply`, builds float64
constants when x64 is enabled, silently promoting float32 inputs; `SO3.log` snaps angles
within 1e-10 of pi to pi; jaxlie has no slerp; and its group operations need wrapper objects.
"""

import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "axis_angle_to_quat",
    "hat",
    "make_pose",
    "matrix_to_quat",
    "pose_inverse",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "quat_rotate",
    "quat_to_matrix",
    "quat_to_rotvec",
    "rotvec_to_quat",
    "se3_coefficients",
    "se3_exp",
    "se3_hat",
    "se3_log",
    "se3_vee",
    "slerp",
    "small_matmul",
    "so3_exp",
    "so3_log",
    "transform_points",
    "vee",
]

# Below this squared angle the SE(3) Jacobian coefficients use their Taylor series (to theta^6,
# truncation < 1e-15 relative); above it the closed forms lose at most ~1e-13 (float64) to
# cancellation. One threshold serves float32 and float64.
_SE3_TAYLOR_THETA_SQ = 1e-2


def _as_float(x: ArrayLike, name: str, last: tuple[int, ...]) -> Array:
    """Return `x` as a floating array whose trailing shape is `last`, or raise ValueError."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.ndim < len(last) or tuple(x.shape[x.ndim - len(last) :]) != last:
        want = "(..., " + ", ".join(str(n) for n in last) + ")"
        raise ValueError(f"{name} must have shape {want}, got shape {tuple(x.shape)}")
    return x


def _tiny(dtype) -> float:
    """Squared-magnitude threshold under which a small-angle branch is taken (as jaxlie)."""
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-5


def _matvec(m: Array, v: Array) -> Array:
    # Products and a sum, not jnp.matmul: XLA:CPU runs a batched matmul of tiny matrices as
    # one small dot per batch element (see `small_matmul`).
    return jnp.sum(m * v[..., None, :], axis=-1)


def small_matmul(a: Float[Array, "*batch n k"], b: Float[Array, "*batch k m"]) -> Array:
    """a @ b (batch axes broadcast) for tiny matrices (poses, rotations), as broadcast
    products and a sum over k.

    XLA:CPU lowers a batched matmul of 4 x 4 matrices to one small dot per batch element:
    1024 of them took 0.226 ms against 0.022 ms this way (float64, 2-core x86-64 CPU,
    December 2026); the robust observer's update, which composes 1024 window poses, went from
    4.2 to 3.7 ms with the same results to the bit.
    """
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


# --------------------------------------------------------------------------- hat / vee


def hat(omega: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Skew-symmetric matrix of a 3-vector, so that hat(a) @ b = a x b (eq. 2.13).

    Args:
        omega: (..., 3) vector, e.g. an angular velocity in rad/s.

    Returns:
        (..., 3, 3) element of so(3).
    """
    w = _as_float(omega, "omega", (3,))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def vee(Omega: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Inverse of `hat`: the 3-vector of a skew-symmetric matrix (eq. 2.6).

    The antisymmetric part (Omega - Omega^T)/2 is read, which is the least-squares projection
    onto so(3) when `Omega` is not exactly skew.

    Args:
        Omega: (..., 3, 3) matrix.

    Returns:
        (..., 3) vector with hat(vee(Omega)) = Omega for skew Omega.
    """
    m = _as_float(Omega, "Omega", (3, 3))
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        -1,
    )


def se3_hat(xi: Float[ArrayLike, "*batch 6"]) -> Float[Array, "*batch 4 4"]:
    """4x4 se(3) matrix [[hat(omega), v], [0, 0]] of a twist xi = (omega, v) (eq. 2.26).

    Args:
        xi: (..., 6) twist, omega (rad/s or rad) first, then v (m/s or m).

    Returns:
        (..., 4, 4) element of se(3).
    """
    xi = _as_float(xi, "xi", (6,))
    top = jnp.concatenate([hat(xi[..., :3]), xi[..., 3:, None]], axis=-1)
    return jnp.concatenate([top, jnp.zeros_like(top[..., :1, :])], axis=-2)


def se3_vee(X: Float[ArrayLike, "*batch 4 4"]) -> Float[Array, "*batch 6"]:
    """Inverse of `se3_hat`: the twist (omega, v) of a 4x4 se(3) matrix.

    Args:
        X: (..., 4, 4) matrix; its rotational block is projected onto so(3) as in `vee` and its
            last row is ignored.

    Returns:
        (..., 6) twist (omega, v).
    """
    X = _as_float(X, "X", (4, 4))
    return jnp.concatenate([vee(X[..., :3, :3]), X[..., :3, 3]], axis=-1)


# --------------------------------------------------------------------------- quaternions


def quat_normalize(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Scale a quaternion (w, x, y, z) to unit norm.

    Args:
        q: (..., 4) nonzero quaternion, scalar first (a zero quaternion gives NaN).

    Returns:
        (..., 4) unit quaternion, same sign as `q`.
    """
    q = _as_float(q, "q", (4,))
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(
    q1: Float[ArrayLike, "*batch 4"], q2: Float[ArrayLike, "*batch 4"]
) -> Float[Array, "*batch 4"]:
    """Hamilton product q1 q2: rotate by q2, then by q1 (eq. 2.23).

    Args:
        q1: (..., 4) quaternion (w, x, y, z), normalised on input.
        q2: (..., 4) quaternion (w, x, y, z), normalised on input; broadcasts with `q1`.

    Returns:
        (..., 4) unit quaternion, the same rotation as quat_to_matrix(q1) @ quat_to_matrix(q2).
    """
    q1 = quat_normalize(_as_float(q1, "q1", (4,)))
    q2 = quat_normalize(_as_float(q2, "q2", (4,)))
    w1, v1 = q1[..., :1], q1[..., 1:]
    w2, v2 = q2[..., :1], q2[..., 1:]
    w = w1 * w2 - jnp.sum(v1 * v2, axis=-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + jnp.cross(v1, v2)
    return jnp.concatenate([w, v], axis=-1)


def quat_conjugate(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Conjugate (w, -x, -y, -z) of a unit quaternion: the inverse rotation (eq. 2.22).

    Args:
        q: (..., 4) quaternion (w, x, y, z), normalised on input.

    Returns:
        (..., 4) unit quaternion.
    """
    q = quat_normalize(q)
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_rotate(
    q: Float[ArrayLike, "*batch 4"], points: Float[ArrayLike, "*batch 3"]
) -> Float[Array, "*batch 3"]:
    """Rotate points by a quaternion, q (0, p) q^-1 (eq. 2.24).

    Evaluated as p + w t + v x t with t = 2 v x p, which equals eq. 2.24 for a unit quaternion
    and needs no 4-vector embedding.

    Args:
        q: (..., 4) quaternion (w, x, y, z), normalised on input.
        points: (..., 3) points or directions; broadcasts with `q`'s batch axes.

    Returns:
        (..., 3) rotated points (broadcast batch shape).
    """
    q = quat_normalize(_as_float(q, "q", (4,)))
    p = _as_float(points, "points", (3,))
    w, v = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(v, p)
    return p + w * t + jnp.cross(v, t)


def quat_to_matrix(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix of a quaternion (jaxlie.SO3.as_matrix).

    Args:
        q: (..., 4) quaternion (w, x, y, z), normalised on input.

    Returns:
        (..., 3, 3) rotation matrix R with R p = quat_rotate(q, p).
    """
    q = quat_normalize(_as_float(q, "q", (4,)))
    return jaxlie.SO3(wxyz=q).as_matrix()


def matrix_to_quat(R: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """Quaternion (w, x, y, z) of a rotation matrix, with w >= 0 (jaxlie.SO3.from_matrix).

    jaxlie picks the best-conditioned of four formulas (largest diagonal), so the result is
    accurate and differentiable at every angle, including pi.

    Args:
        R: (..., 3, 3) rotation matrix (assumed orthonormal with det +1; not re-orthonormalised).

    Returns:
        (..., 4) unit quaternion with w >= 0 (at w = 0 the sign is that of jaxlie's formula).
    """
    R = _as_float(R, "R", (3, 3))
    q = quat_normalize(jaxlie.SO3.from_matrix(R).wxyz)
    return jnp.where(q[..., :1] < 0, -q, q)


def axis_angle_to_quat(
    axis: Float[ArrayLike, "*batch 3"], angle: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch 4"]:
    """Quaternion (cos(angle/2), sin(angle/2) axis) of a rotation about an axis (eq. 2.20).

    Args:
        axis: (..., 3) nonzero rotation axis, normalised on input.
        angle: (...) rotation angle in rad (right-hand rule); broadcasts with `axis`.

    Returns:
        (..., 4) unit quaternion (w, x, y, z).
    """
    axis = _as_float(axis, "axis", (3,))
    angle = _as_float(angle, "angle", ())
    unit = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * angle[..., None]
    vec = jnp.sin(half) * unit
    w = jnp.broadcast_to(jnp.cos(half), (*vec.shape[:-1], 1))
    return jnp.concatenate([w, vec], axis=-1)


def rotvec_to_quat(rotvec: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Quaternion (w, x, y, z) of a rotation vector (jaxlie.SO3.exp, Taylor branch near 0).

    Args:
        rotvec: (..., 3) rotation vector, angle |rotvec| in rad about rotvec/|rotvec| (eq. 2.18).

    Returns:
        (..., 4) unit quaternion (w >= 0 when the angle is at most pi).
    """
    return jaxlie.SO3.exp(_as_float(rotvec, "rotvec", (3,))).wxyz


def quat_to_rotvec(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """Rotation vector of a quaternion, angle 2 atan2(|v|, w) in [0, pi].

    The quaternion is normalised and flipped to w >= 0 first. Own code rather than
    jaxlie.SO3.log, which snaps the angle to exactly pi when |w| < 1e-10 (an error of up to
    1e-10 rad); atan2 needs no such branch and stays well conditioned near pi, where the
    matrix-trace formula does not. Below |v|^2 ~ 1e-10 (float32: 1e-5) the factor
    angle/|v| uses its Taylor series 2/w - 2|v|^2/(3 w^3) (double-`where`).

    Args:
        q: (..., 4) quaternion (w, x, y, z), normalised on input.

    Returns:
        (..., 3) rotation vector in rad.
    """
    q = quat_normalize(_as_float(q, "q", (4,)))
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    norm_sq = jnp.sum(jnp.square(v), axis=-1)
    small = norm_sq < _tiny(norm_sq.dtype)
    norm = jnp.sqrt(jnp.where(small, jnp.ones_like(norm_sq), norm_sq))
    # In the small branch w = sqrt(1 - |v|^2) > 0.99, so 1/w is safe.
    w_safe = jnp.where(small, w, jnp.ones_like(w))
    factor = jnp.where(
        small,
        2.0 / w_safe - 2.0 / 3.0 * norm_sq / w_safe**3,
        2.0 * jnp.arctan2(norm, w) / norm,
    )
    return factor[..., None] * v


def slerp(
    q0: Float[ArrayLike, "*batch 4"],
    q1: Float[ArrayLike, "*batch 4"],
    t: Float[ArrayLike, "*batch"],
) -> Float[Array, "*batch 4"]:
    """Spherical linear interpolation from q0 (t = 0) to q1 (t = 1) along the shorter arc.

    Eq. 4.2-4.3 as printed interpolate between q1 and q_k directly, which for q1.q_k < 0 takes
    the long way round (more than pi of rotation); here q1 is negated first in that case, so
    the result is the rotation exp(t log(q0^-1 q1)) applied after q0, as robotics libraries
    (and scipy's Slerp) do. The angle is computed as 2 atan2(|q0 - q1|, |q0 + q1|), accurate
    for all angles, and when q0 ~ q1 (|q0 - q1|^2 below ~1e-10 in float64, 1e-5 in float32)
    normalised linear interpolation is used instead (double-`where`, so gradients stay finite
    at q0 = q1).

    Args:
        q0: (..., 4) start quaternion (w, x, y, z), normalised on input.
        q1: (..., 4) end quaternion (w, x, y, z), normalised on input.
        t: (...) normalised time, nominally in [0, 1]; broadcasts with the quaternions.

    Returns:
        (..., 4) unit quaternion.
    """
    q0 = quat_normalize(_as_float(q0, "q0", (4,)))
    q1 = quat_normalize(_as_float(q1, "q1", (4,)))
    t = _as_float(t, "t", ())[..., None]
    q1 = jnp.where(jnp.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    chord_sq = jnp.sum(jnp.square(q0 - q1), axis=-1, keepdims=True)
    near = chord_sq < _tiny(chord_sq.dtype)
    chord = jnp.sqrt(jnp.where(near, jnp.ones_like(chord_sq), chord_sq))
    span = jnp.linalg.norm(q0 + q1, axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(chord, span)
    sin_angle = jnp.sin(angle)
    w0 = jnp.where(near, 1.0 - t, jnp.sin((1.0 - t) * angle) / sin_angle)
    w1 = jnp.where(near, t, jnp.sin(t * angle) / sin_angle)
    return quat_normalize(w0 * q0 + w1 * q1)


# --------------------------------------------------------------------------- SO(3)


def so3_exp(omega: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Exponential map so(3) -> SO(3): rotation matrix of a rotation vector (eq. 2.14, 2.19).

    Computed through the quaternion (jaxlie), whose Taylor branch makes it differentiable at 0.

    Args:
        omega: (..., 3) rotation vector in rad.

    Returns:
        (..., 3, 3) rotation matrix exp(hat(omega)).
    """
    return quat_to_matrix(rotvec_to_quat(omega))


def so3_log(R: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Logarithm map SO(3) -> so(3): rotation vector of a rotation matrix (eq. 2.15).

    Goes through `matrix_to_quat` and `quat_to_rotvec` rather than the trace formula
    acos((tr R - 1)/2), whose derivative is infinite at 0 and pi.

    Args:
        R: (..., 3, 3) rotation matrix.

    Returns:
        (..., 3) rotation vector, angle in [0, pi]; at exactly pi the sign of the axis is one
        of the two equivalent choices.
    """
    return quat_to_rotvec(matrix_to_quat(R))


# --------------------------------------------------------------------------- SE(3)


def se3_coefficients(theta_sq: Array) -> tuple[Array, Array, Array]:
    """(B, C, D) of V = I + B W + C W^2 and V^-1 = I - W/2 + D W^2, W = hat(omega).

    B = (1 - cos t)/t^2, C = (t - sin t)/t^3, D = (1 - (t/2) cot(t/2))/t^2 with t = |omega|;
    Taylor series below `_SE3_TAYLOR_THETA_SQ` with the double-`where`. D is used only for
    t <= pi (the output of `so3_log`), where cot(t/2) is finite. `theta_sq`: (...) squared
    rotation angles, rad^2; each coefficient has its shape. Shared with `jaxscan.lanes`.
    """
    small = theta_sq < _SE3_TAYLOR_THETA_SQ
    ts = jnp.where(small, jnp.ones_like(theta_sq), theta_sq)
    t = jnp.sqrt(ts)
    half = 0.5 * t
    # 2 sin^2(t/2) instead of 1 - cos t: no cancellation, even in float32.
    b_exact = 0.5 * jnp.square(jnp.sin(half) / half)
    c_exact = (t - jnp.sin(t)) / (ts * t)
    d_exact = (1.0 - half * jnp.cos(half) / jnp.sin(half)) / ts
    x, x2, x3 = theta_sq, theta_sq * theta_sq, theta_sq * theta_sq * theta_sq
    b_taylor = 1.0 / 2.0 - x / 24.0 + x2 / 720.0 - x3 / 40320.0
    c_taylor = 1.0 / 6.0 - x / 120.0 + x2 / 5040.0 - x3 / 362880.0
    d_taylor = 1.0 / 12.0 + x / 720.0 + x2 / 30240.0 + x3 / 1209600.0
    return (
        jnp.where(small, b_taylor, b_exact),
        jnp.where(small, c_taylor, c_exact),
        jnp.where(small, d_taylor, d_exact),
    )


def se3_exp(xi: Float[ArrayLike, "*batch 6"]) -> Float[Array, "*batch 4 4"]:
    """Exponential map se(3) -> SE(3) of a twist xi = (omega, v) (eq. 2.27).

    exp(se3_hat(xi)) = [[exp(hat(omega)), V v], [0, 1]] with the left Jacobian
    V = I + (1 - cos t)/t^2 W + (t - sin t)/t^3 W^2, W = hat(omega), t = |omega| (closed form,
    not a truncated series; Taylor coefficients only for t^2 < 1e-2).

    Args:
        xi: (..., 6) twist (omega in rad, v in m), e.g. dt times a body-frame velocity.

    Returns:
        (..., 4, 4) homogeneous transform.
    """
    xi = _as_float(xi, "xi", (6,))
    omega, v = xi[..., :3], xi[..., 3:]
    W = hat(omega)
    b, c, _ = se3_coefficients(jnp.sum(jnp.square(omega), axis=-1))
    Wv = _matvec(W, v)
    p = v + b[..., None] * Wv + c[..., None] * _matvec(W, Wv)
    return make_pose(so3_exp(omega), p)


def se3_log(X: Float[ArrayLike, "*batch 4 4"]) -> Float[Array, "*batch 6"]:
    """Logarithm map SE(3) -> se(3): the twist (omega, v) with se3_exp(xi) = X (eq. 2.28).

    omega = so3_log(R) (angle in [0, pi]) and v = V^-1 p with
    V^-1 = I - W/2 + (1 - (t/2) cot(t/2))/t^2 W^2.

    Args:
        X: (..., 4, 4) homogeneous transform (last row ignored).

    Returns:
        (..., 6) twist (omega in rad, v in m).
    """
    X = _as_float(X, "X", (4, 4))
    omega = so3_log(X[..., :3, :3])
    p = X[..., :3, 3]
    W = hat(omega)
    _, _, d = se3_coefficients(jnp.sum(jnp.square(omega), axis=-1))
    Wp = _matvec(W, p)
    v = p - 0.5 * Wp + d[..., None] * _matvec(W, Wp)
    return jnp.concatenate([omega, v], axis=-1)


# --------------------------------------------------------------------------- poses


def make_pose(
    R: Float[ArrayLike, "*batch 3 3"], p: Float[ArrayLike, "*batch 3"]
) -> Float[Array, "*batch 4 4"]:
    """Homogeneous transform [[R, p], [0, 1]] (eq. 2.25, 2.31).

    Args:
        R: (..., 3, 3) rotation matrix, e.g. the orientation of {A} in {F}.
        p: (..., 3) translation in m, e.g. the origin of {A} in {F}; broadcasts with `R`.

    Returns:
        (..., 4, 4) pose.
    """
    R = _as_float(R, "R", (3, 3))
    p = _as_float(p, "p", (3,))
    dtype = jnp.result_type(R, p)
    batch = jnp.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    top = jnp.concatenate(
        [
            jnp.broadcast_to(R, (*batch, 3, 3)).astype(dtype),
            jnp.broadcast_to(p, (*batch, 3))[..., None].astype(dtype),
        ],
        axis=-1,
    )
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=dtype), (*batch, 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pose_inverse(X: Float[ArrayLike, "*batch 4 4"]) -> Float[Array, "*batch 4 4"]:
    """Inverse [[R^T, -R^T p], [0, 1]] of a pose (eq. 2.37), using R^-1 = R^T (eq. 2.17).

    Args:
        X: (..., 4, 4) pose, e.g. of {A} in {F}.

    Returns:
        (..., 4, 4) inverse pose, e.g. of {F} in {A}.
    """
    X = _as_float(X, "X", (4, 4))
    Rt = jnp.swapaxes(X[..., :3, :3], -1, -2)
    return make_pose(Rt, -_matvec(Rt, X[..., :3, 3]))


def transform_points(
    X: Float[ArrayLike, "*batch 4 4"], points: Float[ArrayLike, "*batch 3"]
) -> Float[Array, "*batch 3"]:
    """Apply a pose to points, R x + p (eq. 2.30, 2.34).

    Args:
        X: (..., 4, 4) pose, e.g. of {B} in {F}.
        points: (..., 3) points in the pose's child frame (e.g. {B}), m; broadcasts with `X`.

    Returns:
        (..., 3) the points in the parent frame (e.g. {F}).
    """
    X = _as_float(X, "X", (4, 4))
    x = _as_float(points, "points", (3,))
    return _matvec(X[..., :3, :3], x) + X[..., :3, 3]
