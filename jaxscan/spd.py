"""Small symmetric positive definite solves, unrolled into elementwise operations.

The observer variants solve many tiny systems (2x2 to 7x7) inside their scan loops. XLA:CPU
runs `jnp.linalg.solve` as LAPACK calls with copies around them, each a separate step of
the loop; a Cholesky factorisation written out entry by entry fuses with its neighbours
instead. Used by `jaxscan.recursive` (its pose, twist, plane and rate solves).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def solve_spd(
    matrix: Float[Array, "*batch n n"], vector: Float[Array, "*batch n"]
) -> Float[Array, "*batch n"]:
    """matrix^-1 vector for small symmetric positive definite matrices: a Cholesky
    factorisation unrolled into elementwise operations on the batch.

    XLA:CPU runs `jnp.linalg.solve` as LAPACK calls with copies around them, each a
    separate step of the observer's loop; these operations fuse with their neighbours.
    A matrix that is not positive definite gives NaN or inf (`solve_spd_checked` instead
    says which ones are not).
    """
    return _cholesky_solve(matrix, vector, guard=False)[0]


def solve_spd_checked(
    matrix: Float[Array, "*batch n n"], vector: Float[Array, "*batch n"]
) -> tuple[Float[Array, "*batch n"], Bool[Array, "*batch"]]:
    """`solve_spd` and, per matrix, whether every pivot of its factorisation was positive
    (the matrix positive definite to rounding). Where one was not, the solution is finite
    but meaningless (the pivot is replaced by 1) and so is its gradient: mask it with the
    flag (the double-`where` pattern). Where every pivot is positive the solution is
    `solve_spd`'s, bit for bit."""
    return _cholesky_solve(matrix, vector, guard=True)


def _cholesky_solve(matrix, vector, guard: bool):
    n = matrix.shape[-1]
    a = [[matrix[..., i, j] for j in range(n)] for i in range(n)]
    lower = [[None] * n for _ in range(n)]
    inverse = [None] * n
    positive = jnp.ones(matrix.shape[:-2], dtype=bool)
    for j in range(n):
        diagonal = a[j][j] - sum((lower[j][k] ** 2 for k in range(j)), 0.0)
        if guard:
            pivot_positive = diagonal > 0
            positive = positive & pivot_positive
            diagonal = jnp.where(pivot_positive, diagonal, 1.0)
        inverse[j] = jax.lax.rsqrt(diagonal)
        lower[j][j] = diagonal * inverse[j]
        for i in range(j + 1, n):
            off = a[i][j] - sum((lower[i][k] * lower[j][k] for k in range(j)), 0.0)
            lower[i][j] = off * inverse[j]
    forward = [None] * n
    for i in range(n):
        forward[i] = vector[..., i] - sum((lower[i][k] * forward[k] for k in range(i)), 0.0)
        forward[i] = forward[i] * inverse[i]
    solution = [None] * n
    for i in reversed(range(n)):
        rest = sum((lower[k][i] * solution[k] for k in range(i + 1, n)), 0.0)
        solution[i] = (forward[i] - rest) * inverse[i]
    return jnp.stack(solution, axis=-1), positive
