"""Range rows whitened along each scan line: the generalised least squares of the surface walk.

The surface random walk (eq. 5.4, `noise.surface_walk`) adds to every range of a scan line's
run on the target a level that moves by +-a a mirror step, from a^2 of variance where the line
reaches the target; so the rays of one line are correlated, across the cube's edges too (the
walk restarts only where the line reaches another mesh). Weighing each ray alone, by
1 / (sigma^2 + k a^2) (`RecursiveOptions.walk_step`), gives up most of what the lines hold:
measured by `benchmarks/bench_bound.py` on the simulator's own noise (default scene, 5 s,
oracle linear estimators at the truth, 32 keys), 0.289 deg / 0.293 % rms against 0.180 deg /
0.181 % with each line's covariance diag(sigma^2) + a^2 (min(i, j) + 1).

This module keeps that generalised least squares in a constant-size carry. Each target ray i
(a body-frame point q on face f, normal n, offset h at unit size, direction d) is a range
row: its range residual at a correction is (q . (Rc n) - (Rc n) . tc - size' h) / (n . d)
with the correction T <- T (Rc, tc), size -> size'. That residual is linear in the 13-vector

    z = (vec(q n^T), n, h) / (n . d)       against  c = (vec Rc, -Rc^T tc, -size'),

whatever the face (one vector space for every face of any mesh). Along a line the walk is a
random walk plus white noise of sigma^2, so a scalar Kalman filter of the walk level, run on
the rows' z themselves (its gains do not depend on the data), turns each row into its
innovation nu = z - m (m the filtered prediction from the line's earlier rows) of variance
S = P + sigma^2, independent of every other: sum nu nu^T / S is the information of the
line's rows under its full covariance (tests/test_line_rows.py checks it against the dense
covariance's inverse). The carry is that 13 x 13 sum (`LineRows.information`, forgotten as
the face sums are) and the filter of the line in progress (its prediction m, variance P and
last step). A correction moves every stored point by q -> Rc^T (q - tc), which maps z
linearly (vec(q n^T) -> Rc^T (vec(q n^T) - tc n^T / (n . d))), so the sum and the filter
follow exactly (`transform`). The normal equations of the correction (theta, dp, ds) come
from the sum at the current estimate (`pose_system`), linearised in theta only.

The filter restarts (m = 0, P = a^2 (1 + k), k earlier rays of the run not taken) at the
first row of each scan line; within a line a gap of g steps (rays gated out, drop-outs, the
background between two runs) adds g a^2: where the walk did restart, that only overstates
the variance, never understates it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxscan.lie import hat

__all__ = [
    "ROW_SIZE",
    "LineRows",
    "add_rows",
    "decay",
    "empty",
    "line_filter",
    "pose_system",
    "range_rows",
    "transform",
]

ROW_SIZE = 13
"""Length of a range row's vector z: vec(q n^T) (9), n (3), h (1), over n . d."""

# Rays nearer than this to grazing (|n . d|, the cosine of the incidence) are taken at it:
# the drop-out rule leaves none beyond 75 deg (0.26).
_MIN_COSINE = 0.2


class LineRows(eqx.Module):
    """The whitened range rows' sums and the filter of the scan line in progress.

    Attributes:
        information: (13, 13) sum of weight nu nu^T / S over the rows so far (1/m^2).
        mean: (13,) the filter's prediction m of the next row of the line in progress.
        variance: the filter's variance P of the walk level (m^2), after the latest row.
        step: the step of the latest row (int32; -1 before the first).
    """

    information: Float[Array, "13 13"]
    mean: Float[Array, "13"]
    variance: Float[Array, ""]
    step: Int[Array, ""]


def empty(dtype) -> LineRows:
    """No rows yet."""
    return LineRows(
        information=jnp.zeros((ROW_SIZE, ROW_SIZE), dtype),
        mean=jnp.zeros((ROW_SIZE,), dtype),
        variance=jnp.zeros((), dtype),
        step=jnp.asarray(-1, jnp.int32),
    )


def range_rows(
    predicted: Float[Array, "K 3"],
    difference: Float[Array, " K"],
    directions: Float[Array, "K 3"],
    normal: Float[Array, "K 3"],
    offset: Float[Array, " K"],
) -> Float[Array, "K 13"]:
    """The rows z (K, 13) of rays along unit `directions` (body frame) that hit the planes
    `normal` . x = size `offset` (unit normals, offsets at unit size) of the estimate at
    `predicted` (m) and measured `difference` (m) farther.

    z = (vec(p n^T) / (n . d) + e vec(n n^T), n / (n . d), h / (n . d)) for the predicted
    point p and difference e: the same residual z . c0 = e as the measured point's
    q = p + e d would give (n . q - size h) / (n . d), but its derivative in theta (its
    inner products with the rotation generators, which vanish on n n^T) is the range's,
    (p x n) / (n . d), at the predicted point. With the measured point instead, every row's
    theta derivative would carry its own noise e (d x n) / (n . d); whitened along a line,
    where e holds the walk's level (several mm), that leaked into the solution: measured
    (default scene, 5 s, 16 keys, oracle at the truth) 0.57 deg rms against 0.17 deg."""
    cosine = jnp.sum(normal * directions, axis=-1)
    cosine = jnp.where(
        cosine < 0, jnp.minimum(cosine, -_MIN_COSINE), jnp.maximum(cosine, _MIN_COSINE)
    )
    count = predicted.shape[0]
    along = (predicted[:, :, None] * normal[:, None, :]).reshape(count, 9) / cosine[:, None]
    across = (normal[:, :, None] * normal[:, None, :]).reshape(count, 9) * difference[:, None]
    rest = jnp.concatenate([normal, offset[:, None]], axis=1) / cosine[:, None]
    return jnp.concatenate([along + across, rest], axis=1)


def _compose(first, second):
    """Möbius maps P -> (a P + b) / (c P + d) as (a, b, c, d), `second` after `first`,
    normalised (their scale is free)."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    a = a2 * a1 + b2 * c1
    b = a2 * b1 + b2 * d1
    c = c2 * a1 + d2 * c1
    d = c2 * b1 + d2 * d1
    scale = jnp.abs(a) + jnp.abs(b) + jnp.abs(c) + jnp.abs(d)
    return a / scale, b / scale, c / scale, d / scale


def _affine(first, second):
    """Affine maps m -> alpha m + beta as (alpha, beta), `second` after `first`."""
    alpha1, beta1 = first
    alpha2, beta2 = second
    return alpha2 * alpha1, alpha2[..., None] * beta1 + beta2


def line_filter(
    carried: tuple,
    rows: Float[Array, "K 13"],
    steps: Int[Array, " K"],
    taken: Bool[Array, " K"],
    skipped: Int[Array, " K"],
    n_scans: int,
    walk_variance: Float[Array, ""],
    sigma2: float,
):
    """The filter, carried (mean (D,), variance, step) in, run over the block's rows (K, D)
    where `taken`: each row's innovation (K, D) and its variance (K,), and the filter after
    the block (mean, variance, step)."""
    carried_mean, carried_variance, carried_step = carried
    dtype = rows.dtype
    # The latest taken step before each row (the carried one before the block's first).
    latest = jax.lax.cummax(jnp.where(taken, steps, -1))
    before = jnp.maximum(jnp.concatenate([carried_step[None], latest[:-1]]), carried_step)
    same_line = (before >= 0) & (before // n_scans == steps // n_scans)
    gap = jnp.where(same_line, steps - before, 0).astype(dtype)
    prior = walk_variance * (1.0 + skipped.astype(dtype))
    # The variance before each row: P -> P + g a^2 within a line, a^2 (1 + k) at its start;
    # after the row, P -> P sigma^2 / (P + sigma^2). As Möbius maps of the previous P:
    # predict (1, g a^2, 0, 1) or (0, prior, 0, 1), then update (sigma^2, 0, 1, sigma^2).
    one = jnp.ones_like(gap)
    zero = jnp.zeros_like(gap)
    predict = (
        jnp.where(same_line, one, zero),
        jnp.where(same_line, gap * walk_variance, prior),
        zero,
        one,
    )
    update = (sigma2 * one, zero, one, sigma2 * one)
    step_map = _compose(predict, update)
    identity = (one, zero, zero, one)
    step_map = tuple(jnp.where(taken, m, i) for m, i in zip(step_map, identity, strict=True))
    # Inclusive composition of the maps up to each row, applied to the carried variance.
    composed = jax.lax.associative_scan(_compose, step_map)
    a, b, c, d = composed
    after = (a * carried_variance + b) / (c * carried_variance + d)
    before_variance = jnp.concatenate([carried_variance[None], after[:-1]])
    # The predicted variance and mean of each taken row, from the state after the previous
    # taken row (an untaken row leaves the state as it is).
    predicted = jnp.where(same_line, before_variance + gap * walk_variance, prior)
    innovation_variance = predicted + sigma2
    gain = predicted / innovation_variance
    # The mean: m -> (same_line ? m : 0) -> m + gain (z - m), an affine map per taken row.
    keep = jnp.where(same_line, one, zero)
    alpha = jnp.where(taken, keep * (1.0 - gain), one)
    beta = jnp.where(taken[:, None], gain[:, None] * rows, 0.0)
    alpha_up, beta_up = jax.lax.associative_scan(_affine, (alpha, beta))
    mean_after = alpha_up[:, None] * carried_mean[None] + beta_up
    mean_before = jnp.concatenate([carried_mean[None], mean_after[:-1]])
    innovation = rows - keep[:, None] * mean_before
    any_taken = jnp.any(taken)
    after_block = (
        jnp.where(any_taken, mean_after[-1], carried_mean),
        jnp.where(any_taken, after[-1], carried_variance),
        jnp.where(any_taken, latest[-1], carried_step).astype(jnp.int32),
    )
    return innovation, innovation_variance, after_block


def _base(size: Float[Array, ""]) -> Float[Array, "13"]:
    """c0: a row's inner product with it is its residual at the estimate (size `size`)."""
    dtype = size.dtype
    return jnp.concatenate([jnp.eye(3, dtype=dtype).reshape(9), jnp.zeros(3, dtype), -size[None]])


def add_rows(
    state: LineRows,
    predicted: Float[Array, "K 3"],
    difference: Float[Array, " K"],
    directions: Float[Array, "K 3"],
    normal: Float[Array, "K 3"],
    offset: Float[Array, " K"],
    size: Float[Array, ""],
    steps: Int[Array, " K"],
    taken: Bool[Array, " K"],
    weight: Float[Array, " K"],
    skipped: Int[Array, " K"],
    n_scans: int,
    walk_variance: Float[Array, ""],
    sigma2: float,
    gate_sigmas: float = float("inf"),
) -> tuple[LineRows, Bool[Array, " K"]]:
    """`state` after the block's rays (K, in step order) where `taken`: body-frame rays
    along `directions` that the estimate (size `size`) predicts at `predicted` on its faces
    `normal`, `offset` (`range_rows`) and that were measured `difference` (m) farther;
    each weighted by `weight` (forgetting) in the sum. `skipped` (K,): the run's rays before
    each that were not taken (for the prior of a line's first row); `walk_variance` a^2
    (m^2), `sigma2` the white noise's variance (m^2). With `gate_sigmas` finite, a ray
    whose innovation exceeds gate_sigmas sqrt(S) is not taken. Returns the new state and
    the rays taken. Vectorised over the block (associative scans).

    A row's residual splits as the filter's prediction of the walk from the line's earlier
    rows plus the innovation e; the row is built at the predicted point moved by that
    prediction, with only e left as its difference (`range_rows`): its theta derivative
    then holds no part of its own noise (the prediction is of the past rows only), and the
    part that does not move with the body frame is e, of about sigma, not the walk's level."""
    model = (skipped, n_scans, walk_variance, sigma2)
    base = _base(size)
    carried_residual = (state.mean @ base[:, None], state.variance, state.step)

    def walk_prediction(taken):
        innovation, variance, _ = line_filter(
            carried_residual, difference[:, None], steps, taken, *model
        )
        return difference - innovation[:, 0], innovation[:, 0], variance

    walk, innovation, variance = walk_prediction(taken)
    if gate_sigmas != float("inf"):
        taken = taken & (innovation**2 <= gate_sigmas**2 * variance)
        walk, _, _ = walk_prediction(taken)
    walk = jnp.where(taken, walk, 0.0)
    rows = range_rows(
        predicted + walk[:, None] * directions, difference - walk, directions, normal, offset
    )
    carried = (state.mean, state.variance, state.step)
    innovation, innovation_variance, after_block = line_filter(carried, rows, steps, taken, *model)
    scaled = jnp.where(taken, weight / innovation_variance, 0.0)
    information = state.information + jnp.einsum("k,ki,kj->ij", scaled, innovation, innovation)
    mean, variance, step = after_block
    return LineRows(information=information, mean=mean, variance=variance, step=step), taken


def _row_map(rotation: Float[Array, "3 3"], translation: Float[Array, "3"]):
    """The (13, 13) map of rows z under q -> rotation^T (q - translation)."""
    dtype = rotation.dtype
    # vec(q n^T) (row-major, q index first) -> rotation^T (q n^T - translation n^T).
    turn = jnp.kron(rotation.T, jnp.eye(3, dtype=dtype))  # (9, 9)
    shift = -jnp.kron(rotation.T @ translation[:, None], jnp.eye(3, dtype=dtype))  # (9, 3)
    top = jnp.concatenate([turn, shift, jnp.zeros((9, 1), dtype)], axis=1)
    rest = jnp.concatenate([jnp.zeros((4, 9), dtype), jnp.eye(4, dtype=dtype)], axis=1)
    return jnp.concatenate([top, rest], axis=0)


def transform(
    state: LineRows, rotation: Float[Array, "3 3"], translation: Float[Array, "3"]
) -> LineRows:
    """The rows' sums and filter after a correction T <- T (rotation, translation): every
    stored point q -> rotation^T (q - translation), exactly."""
    mapping = _row_map(rotation, translation)
    return LineRows(
        information=mapping @ state.information @ mapping.T,
        mean=mapping @ state.mean,
        variance=state.variance,
        step=state.step,
    )


def decay(state: LineRows, factor: Float[Array, ""]) -> LineRows:
    """The sum forgotten by `factor` (the line's filter is not: it describes the walk)."""
    return eqx.tree_at(lambda s: s.information, state, state.information * factor)


def pose_system(
    information: Float[Array, "13 13"], size: Float[Array, ""]
) -> tuple[Float[Array, "7 7"], Float[Array, "7"]]:
    """The normal equations (7, 7), (7,) of the correction (theta, dp, ds) (rad, m in {B},
    m) from the rows' sum, at the estimate of the rows' frame (Rc = I + [theta]x to first
    order), in the units of `window_fit.pose_rows`."""
    dtype = information.dtype
    eye = jnp.eye(3, dtype=dtype)
    # c(theta, dp, ds) = c0 + jacobian (theta, dp, ds): vec(I + [theta]x), -dp, -(size + ds),
    # with [theta]x = sum_k theta_k hat(e_k) (the generators of rotations about the axes).
    generators = hat(eye)  # (3, 3, 3): hat(e_k) for k = 0, 1, 2
    jacobian = jnp.zeros((ROW_SIZE, 7), dtype)
    jacobian = jacobian.at[:9, :3].set(generators.reshape(3, 9).T)
    jacobian = jacobian.at[9:12, 3:6].set(-eye)
    jacobian = jacobian.at[12, 6].set(-1.0)
    base = _base(size)
    system = jacobian.T @ information @ jacobian
    rhs = -(jacobian.T @ (information @ base))
    return system, rhs
