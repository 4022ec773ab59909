"""The batch-last observer's building blocks (`jaxscan.lanes`): zero-aware arithmetic on
terms, stores that make XLA:CPU compute a value once, and the rigid-body formulas of
`jaxscan.lie` and `observer.propagate` unrolled over components.

A vector is a tuple of terms (3 for a point, 9 for a row-major rotation); each term is a
(B,)-like array over the lanes, so every op is an elementwise op XLA fuses and vectorises.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxscan import lie

__all__ = [
    "ZERO",
    "add",
    "cross",
    "dense",
    "dot3",
    "is_zero",
    "matmul3",
    "mul",
    "propagate",
    "rotate",
    "rotate_transposed",
    "se3_exp",
    "so3_exp",
    "split",
    "store",
    "store_cotangents",
    "store_state",
]


# A term is a JAX array (any shape broadcasting with the lanes), a NumPy scalar constant, or
# the Python float 0.0, which stands for an exact zero known at trace time. x * 0 and x + 0
# equal x * 0 = 0 and x for the finite values used here, so dropping such terms changes no
# result (at most the sign of a zero, which no test below reads).
ZERO = 0.0


def is_zero(x) -> bool:
    """Whether `x` is the exact zero `ZERO` (known at trace time)."""
    return type(x) is float and x == 0.0


def add(a, b):
    """a + b, a `ZERO` term dropped."""
    if is_zero(a):
        return b
    if is_zero(b):
        return a
    return a + b


def sub(a, b):
    """a - b, a `ZERO` term dropped."""
    if is_zero(b):
        return a
    if is_zero(a):
        return -b
    return a - b


def mul(a, b):
    """a * b, `ZERO` if either is."""
    if is_zero(a) or is_zero(b):
        return ZERO
    return a * b


def dot3(a, b):
    """a . b in the order (a0 b0 + a1 b1) + a2 b2."""
    return add(add(mul(a[0], b[0]), mul(a[1], b[1])), mul(a[2], b[2]))


def cross(a, b):
    """jnp.cross's formula: (a1 b2 - a2 b1, a2 b0 - a0 b2, a0 b1 - a1 b0)."""
    return (
        sub(mul(a[1], b[2]), mul(a[2], b[1])),
        sub(mul(a[2], b[0]), mul(a[0], b[2])),
        sub(mul(a[0], b[1]), mul(a[1], b[0])),
    )


def dense(x, like):
    """A term as an array of `like`'s shape and dtype."""
    return jnp.broadcast_to(jnp.asarray(x, like.dtype), like.shape)


def _loop_store(arrays):
    """`arrays` passed through a `while_loop` that never runs (see `store`)."""
    probe = arrays[0].reshape(-1)[0]
    never = probe > jnp.inf

    def changed(x):
        return ~x if x.dtype == jnp.bool_ else x + jnp.ones((), x.dtype)

    def body(carry):
        return (jnp.zeros_like(carry[0]), *(changed(x) for x in carry[1:]))

    out = jax.lax.while_loop(lambda carry: carry[0], body, (never, *arrays))
    return tuple(out[1:])


@jax.custom_vjp
def store(*arrays):
    """`arrays`, each computed by its own fusion and stored (identity, differentiable).

    XLA:CPU has no multi-output fusion: it fuses a cheap producer into every consumer, so a
    value read by many outputs (the corner selection of the update, the errors read by the
    accumulator, ...) is computed once per output, and compiled as many times. Passed
    through a loop that never runs (`raycast._materialised`: the condition x > inf is false
    for every value but depends on the data), each array is computed once and stored.
    Arrays are stored side by side rather than stacked: a fusion whose root concatenates
    rows (or packs a complex number) is not vectorised by XLA:CPU. The cotangents are
    stored the same way in the backward pass (without, its compilation took minutes).
    """
    return _loop_store(arrays)


def _store_fwd(*arrays):
    return _loop_store(arrays), None


def _store_bwd(_, cotangents):
    floats = [i for i, c in enumerate(cotangents) if jnp.issubdtype(c.dtype, jnp.inexact)]
    if not floats:
        return tuple(cotangents)
    stored = _loop_store(tuple(cotangents[i] for i in floats))
    out = list(cotangents)
    for i, c in zip(floats, stored, strict=True):
        out[i] = c
    return tuple(out)


store.defvjp(_store_fwd, _store_bwd)


@jax.custom_vjp
def store_cotangents(*arrays):
    """Identity; in the backward pass the cotangents of `arrays` are stored (`store`)."""
    return arrays


def _store_cotangents_fwd(*arrays):
    return arrays, None


store_cotangents.defvjp(_store_cotangents_fwd, _store_bwd)


def split(flat, sizes):
    """`flat` cut into consecutive tuples of the given sizes."""
    out, start = [], 0
    for size in sizes:
        out.append(tuple(flat[start : start + size]))
        start += size
    return tuple(out)


def store_state(rotation, position, twist, wrench):
    """A propagated estimate, stored: the ray cast, the update and the errors read it."""
    return split(store(*rotation, *position, *twist, *wrench), (9, 3, 6, 6))


# --------------------------------------------------------------------------- Lie groups


def so3_exp(w):
    """`lie.so3_exp` (jaxlie's quaternion exp, normalise, `as_matrix`) for 3 components;
    the 9 entries of the rotation, row-major."""
    wx, wy, wz = w
    dtype = wx.dtype
    theta_sq = wx * wx + wy * wy + wz * wz
    theta_pow_4 = theta_sq * theta_sq
    use_taylor = theta_sq < (1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-5)  # jaxlie
    safe_theta = jnp.sqrt(jnp.where(use_taylor, jnp.ones_like(theta_sq), theta_sq))
    safe_half_theta = 0.5 * safe_theta
    real = jnp.where(
        use_taylor, 1.0 - theta_sq / 8.0 + theta_pow_4 / 384.0, jnp.cos(safe_half_theta)
    )
    imaginary = jnp.where(
        use_taylor,
        0.5 - theta_sq / 48.0 + theta_pow_4 / 3840.0,
        jnp.sin(safe_half_theta) / safe_theta,
    )
    q = (real, imaginary * wx, imaginary * wy, imaginary * wz)
    # lie.quat_normalize: q / |q|.
    norm = jnp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    q = tuple(c / norm for c in q)
    # jaxlie SO3.as_matrix.
    norm_sq = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    factor = jnp.sqrt(2.0 / norm_sq)
    q = tuple(c * factor for c in q)

    def o(i, j):
        return q[i] * q[j]

    return (
        1.0 - o(2, 2) - o(3, 3),
        o(1, 2) - o(3, 0),
        o(1, 3) + o(2, 0),
        o(1, 2) + o(3, 0),
        1.0 - o(1, 1) - o(3, 3),
        o(2, 3) - o(1, 0),
        o(1, 3) - o(2, 0),
        o(2, 3) + o(1, 0),
        1.0 - o(1, 1) - o(2, 2),
    )


def se3_exp(xi):
    """`lie.se3_exp` of 6 components: (rotation entries (9), translation (3))."""
    omega, v = xi[:3], xi[3:]
    x, y, z = omega
    hat = ((ZERO, -z, y), (z, ZERO, -x), (-y, x, ZERO))
    theta_sq = x * x + y * y + z * z
    b, c, _ = lie.se3_coefficients(theta_sq)
    wv = tuple(dot3(row, v) for row in hat)
    wwv = tuple(dot3(row, wv) for row in hat)
    p = tuple(add(add(v[i], b * wv[i]), c * wwv[i]) for i in range(3))
    return so3_exp(omega), p


def matmul3(a, b):
    """Row-major 3x3 product a @ b (9 entries each)."""
    return tuple(
        dot3((a[3 * i], a[3 * i + 1], a[3 * i + 2]), (b[j], b[3 + j], b[6 + j]))
        for i in range(3)
        for j in range(3)
    )


def rotate(rotation, vector):
    """R v of a row-major rotation (9 terms) and a 3-vector."""
    return tuple(
        dot3((rotation[3 * i], rotation[3 * i + 1], rotation[3 * i + 2]), vector) for i in range(3)
    )


def rotate_transposed(rotation, vector):
    """R^T v of a row-major rotation (9 terms) and a 3-vector."""
    return tuple(dot3((rotation[i], rotation[3 + i], rotation[6 + i]), vector) for i in range(3))


def propagate(rotation, position, twist, wrench, n, dt):
    """`observer.propagate` by n (float, broadcasting) steps: S exp(n dt (T + (n-1)/2 dt W))."""
    mean_twist = tuple(t + 0.5 * (n - 1.0) * dt * w for t, w in zip(twist, wrench, strict=True))
    step_rotation, step_position = se3_exp(tuple(n * dt * m for m in mean_twist))
    new_rotation = matmul3(rotation, step_rotation)
    new_position = tuple(
        r + p for r, p in zip(rotate(rotation, step_position), position, strict=True)
    )
    new_twist = tuple(t + n * dt * w for t, w in zip(twist, wrench, strict=True))
    return new_rotation, new_position, new_twist, wrench
