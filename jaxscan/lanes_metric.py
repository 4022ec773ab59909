"""The batch-last observer's errors (`jaxscan.lanes`): orientation modulo the target's
symmetry group, position and size, as `summary.errors_at` computes them, with the batch
axis last and the group unrolled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxscan import metrics
from jaxscan.lanes_terms import ZERO, add, dense, matmul3, store, store_cotangents, sub

__all__ = ["Metric"]


def _combine(coefficients, values):
    """sum_k c_k values_k for concrete c, in order, exact zeros dropped, +-1 as signs."""
    total = ZERO
    for c, value in zip(coefficients, values, strict=True):
        if c == 0:
            continue
        if c == 1:
            total = add(total, value)
        elif c == -1:
            total = sub(total, value)
        else:
            total = add(total, np.asarray(c, coefficients.dtype)[()] * value)
    return dense(total, values[0])


def _group_best(terms):
    """cos and squared 2 sin of each group element g (from its trace and vee terms), the
    largest cos and, among the elements that reach it, the smallest squared sine."""
    G = len(terms) // 4
    cos = [0.5 * (terms[g] - 1.0) for g in range(G)]
    squared = [
        terms[G + g] * terms[G + g]
        + terms[2 * G + g] * terms[2 * G + g]
        + terms[3 * G + g] * terms[3 * G + g]
        for g in range(G)
    ]
    # Unrolled max / min over the group: a reduction whose operand holds another
    # reduction (the max inside the min's mask) is re-evaluated per element by XLA:CPU.
    best_cos = cos[0]
    for value in cos[1:]:
        best_cos = jnp.maximum(best_cos, value)
    # min over g of 0.5 sqrt(sq_g) is 0.5 sqrt(min sq_g) (sqrt is monotonic).
    best_sq = jnp.where(cos[0] == best_cos, squared[0], jnp.inf)
    for value, sq in zip(cos[1:], squared[1:], strict=True):
        best_sq = jnp.minimum(best_sq, jnp.where(value == best_cos, sq, jnp.inf))
    return cos, squared, best_cos, best_sq


def _half_sqrt(squared):
    positive = squared > 0
    return 0.5 * jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


@jax.custom_jvp
def _group_angle(*terms):
    """`metrics.orientation_error` from the (trace, vee_x, vee_y, vee_z) terms of each group
    element (4G arrays, in that order by kind): atan2 of the nearest element's sine and
    cosine."""
    _, _, best_cos, best_sq = _group_best(terms)
    return jnp.arctan2(_half_sqrt(best_sq), best_cos)


@_group_angle.defjvp
def _group_angle_jvp(primals, tangents):
    # The derivative of the nearest element's angle (the min / max chains pass the
    # gradient to it), written without the chains: differentiating through them
    # made the backward pass of the observer take minutes to compile.
    terms, dterms = primals, tangents
    G = len(terms) // 4
    cos, squared, best_cos, best_sq = _group_best(terms)
    best_cos, best_sq = store(best_cos, best_sq)
    angle = jnp.arctan2(_half_sqrt(best_sq), best_cos)
    # The nearest element (the first to reach both) and the derivative of the angle with
    # respect to its terms, stored: the tangent reads them for every term.
    index = jnp.full(best_cos.shape, -1.0, best_cos.dtype)
    for g in reversed(range(G)):
        reached = (cos[g] == best_cos) & (squared[g] == best_sq)
        index = jnp.where(reached, jnp.asarray(g, best_cos.dtype), index)
    chosen = [index == g for g in range(G)]

    def pick(values):
        # A flat sum (exactly one term is nonzero), not a chain of selects: its transpose
        # is one select per element.
        total = jnp.where(chosen[0], values[0], 0.0)
        for c, v in zip(chosen[1:], values[1:], strict=True):
            total = total + jnp.where(c, v, 0.0)
        return total

    v = [pick(terms[k * G : (k + 1) * G]) for k in (1, 2, 3)]
    # angle = atan2(sin, cos), cos = (trace - 1) / 2, sin = |v| / 2.
    sin = _half_sqrt(best_sq)
    radius = best_cos * best_cos + sin * sin
    nonzero = radius > 0
    inverse = jnp.where(nonzero, 1 / jnp.where(nonzero, radius, 1), 0)
    positive = sin > 0
    along = jnp.where(positive, best_cos * inverse / jnp.where(positive, 4 * sin, 1), 0)
    index, *coefficients = store(index, -0.5 * sin * inverse, *(along * c for c in v))
    chosen = [index == g for g in range(G)]
    dangle = coefficients[0] * pick(dterms[:G])
    for k in (1, 2, 3):
        dangle = dangle + coefficients[k] * pick(dterms[k * G : (k + 1) * G])
    return angle, dangle


class Metric:
    """`summary.errors_at` for the lanes: orientation modulo the symmetry group (one
    (4G, 9) @ (9, B) product, `metrics.symmetry_coefficients`), position, relative size."""

    def __init__(self, scenario, dtype):
        symmetry = scenario.symmetry
        self.n_group = int(symmetry.shape[0])
        self.concrete = not isinstance(symmetry, jax.core.Tracer)
        if self.concrete:
            with jax.ensure_compile_time_eval():
                group = jnp.asarray(np.asarray(symmetry), dtype=dtype)
                coefficients = np.asarray(metrics.symmetry_coefficients(group))
        else:
            coefficients = metrics.symmetry_coefficients(jnp.asarray(symmetry, dtype=dtype))
        self.coefficients = coefficients.reshape(9, -1).T  # (4G, 9)
        self.true_size = scenario.true_size

    def __call__(self, rotation, position, size, truth):
        """rotation (9), position (3): terms of (B,) arrays; truth (12, B): the true
        rotation entries row-major, then the position."""
        true_rotation = [truth[k] for k in range(9)]
        rel = matmul3(tuple(true_rotation[3 * j + i] for i in range(3) for j in range(3)), rotation)
        # Its cotangent is stored in the backward pass (else recomputed into every
        # consumer: minutes of compilation).
        rel = store_cotangents(*rel)
        if self.concrete:
            # Each term is a signed sum of a few entries of rel (a signed permutation
            # group): unrolled, zero coefficients dropped. (XLA rewrites a product with a
            # constant matrix into elementwise code that recomputes rel for every term.)
            terms = [_combine(row, rel) for row in self.coefficients]
        else:
            matrix = jnp.matmul(self.coefficients, jnp.stack(rel))  # (4G, B)
            terms = [matrix[k] for k in range(matrix.shape[0])]
        orientation = _group_angle(*terms)
        difference = [position[k] - truth[9 + k] for k in range(3)]
        squared = difference[0] * difference[0] + difference[1] * difference[1]
        squared = squared + difference[2] * difference[2]
        positive = squared > 0
        distance = jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)
        return orientation, distance, metrics.size_error(size, self.true_size)
