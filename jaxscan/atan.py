"""A vectorisable arctangent: XLA's CPU atan2 is a scalar library call, slower than the whole
ray cast it finishes (`jaxscan.raycast`, `jaxscan.lanes` compute incidence angles with it)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["angle", "atan_unit"]

# Cephes' atan (Moshier): rational P(z)/Q(z), z = x^2, on |x| <= 0.66, relative error about
# 1e-16 in float64. Written out because XLA's CPU atan2 is a scalar library call (about 17 ns
# an element here, more than the whole 24-triangle cast); this form vectorises.
_ATAN_P = (
    -8.750608600031904122785e-1,
    -1.615753718733365076637e1,
    -7.500855792314704667340e1,
    -1.228866684490136173410e2,
    -6.485021904942025371773e1,
)
_ATAN_Q = (
    2.485846490142306297962e1,
    1.650270098316988542046e2,
    4.328810604912902668951e2,
    4.853903996359136964868e2,
    1.945506571482613964425e2,
)


def atan_unit(x: Float[Array, "*batch"]) -> Float[Array, "*batch"]:
    """arctan(x) for x in [0, 1], branch-free (vectorisable) and differentiable."""
    big = x > 0.66
    # atan(x) = pi/4 + atan((x - 1) / (x + 1)) brings (0.66, 1] into (-0.21, 0].
    y = jnp.where(big, (x - 1) / (x + 1), x)
    z = y * y
    p = jnp.asarray(_ATAN_P[0], x.dtype)
    for c in _ATAN_P[1:]:
        p = p * z + c
    q = z + _ATAN_Q[0]
    for c in _ATAN_Q[1:]:
        q = q * z + c
    r = y + y * (z * p / q)
    return jnp.where(big, r + np.pi / 4, r)


def angle(sin: Float[Array, "*batch"], cos: Float[Array, "*batch"]) -> Float[Array, "*batch"]:
    """atan2(sin, cos) for sin, cos >= 0 (any common shape), i.e. an angle in [0, pi/2], rad:
    `raycast`'s incidence angle and its batch-last copy in `jaxscan.lanes`."""
    swap = sin > cos
    hi = jnp.where(swap, sin, cos)
    lo = jnp.where(swap, cos, sin)
    # Double where: 0 / 0 (both zero, only for masked rays) must not reach the graph.
    t = atan_unit(lo / jnp.where(hi > 0, hi, 1))
    return jnp.where(swap, np.pi / 2 - t, t)
