"""The whitened range rows (`jaxscan.line_rows`) against a dense float64 NumPy reference of
the walk's covariance, and the rows' transform and normal equations against closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxscan import line_rows
from jaxscan.lie import so3_exp

WALK_VARIANCE = 0.8e-6
SIGMA2 = 1e-4
N_SCANS = 50
BLOCK = 8


def _line_steps(rng):
    """Steps of 4 scan lines' runs on a target, with rays left out (drop-outs), padded to
    blocks; and whether each is a ray."""
    steps = []
    for line in range(4):
        start = line * N_SCANS + rng.integers(5, 15)
        run = start + np.arange(rng.integers(10, 25))
        steps += list(run[rng.random(run.size) > 0.2])
    steps = np.asarray(steps)
    pad = (-steps.size) % BLOCK
    taken = np.r_[np.ones(steps.size, bool), np.zeros(pad, bool)]
    return np.r_[steps, steps[-1] + 1 + np.arange(pad)], taken


def _covariance(steps):
    """The walk plus white noise of one line's rays at `steps`: a^2 from the first ray, a^2
    more each step, sigma^2 on the diagonal (the model `line_filter` whitens)."""
    walk = WALK_VARIANCE * (1 + np.minimum.outer(steps, steps) - steps[0])
    return SIGMA2 * np.eye(steps.size) + walk


def _dense_information(rows, steps, taken):
    """sum over lines of Z^T C^-1 Z (float64 NumPy)."""
    information = 0.0
    lines = steps // N_SCANS
    for line in np.unique(lines[taken]):
        index = np.flatnonzero(taken & (lines == line))
        information = information + rows[index].T @ np.linalg.solve(
            _covariance(steps[index]), rows[index]
        )
    return information


def test_filter_whitens_each_line_exactly():
    """The filter's innovations, carried across blocks, give the information of every
    line's rows under its full covariance (restart at each line, gaps within it)."""
    rng = np.random.default_rng(1)
    steps, taken = _line_steps(rng)
    rows = rng.normal(size=(steps.size, 5))
    carried = (jnp.zeros(5), jnp.zeros(()), jnp.asarray(-1, jnp.int32))
    information = np.zeros((5, 5))
    for start in range(0, steps.size, BLOCK):
        block = slice(start, start + BLOCK)
        innovation, variance, carried = line_rows.line_filter(
            carried,
            jnp.asarray(rows[block]),
            jnp.asarray(steps[block], jnp.int32),
            jnp.asarray(taken[block]),
            jnp.zeros(BLOCK, jnp.int32),
            N_SCANS,
            WALK_VARIANCE,
            SIGMA2,
        )
        innovation, variance = np.asarray(innovation), np.asarray(variance)
        kept = taken[block]
        information += (innovation[kept] / variance[kept, None]).T @ innovation[kept]
    reference = _dense_information(rows, steps, taken)
    np.testing.assert_allclose(
        information, reference, rtol=1e-9, atol=1e-12 * np.abs(reference).max()
    )


def _rays(rng, count):
    """Body-frame rays on a unit cube's +x, +y, -x and +z faces at size 0.1 from (0.5, 0.3,
    0.4) (the algebra does not care that -x is hidden): predicted points on the faces,
    directions, normals, offsets."""
    size = 0.1
    face = rng.integers(0, 4, count)
    axis = np.array([0, 1, 0, 2])[face]
    sign = np.array([1.0, 1.0, -1.0, 1.0])[face]
    points = rng.uniform(-0.5, 0.5, (count, 3)) * size
    points[np.arange(count), axis] = 0.5 * size * sign
    normal = np.zeros((count, 3))
    normal[np.arange(count), axis] = sign
    origin = np.array([0.5, 0.3, 0.4])
    directions = points - origin
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return points, directions, normal, np.full(count, 0.5), size


def _add_block(state, rays, difference, steps, taken, **options):
    """`line_rows.add_rows` of one block of `rays` (`_rays`' first four, and the size) with
    unit weights and no rays skipped before a line's first."""
    points, directions, normal, offset, size = rays
    count = steps.shape[0]
    return line_rows.add_rows(
        state,
        jnp.asarray(points),
        jnp.asarray(difference),
        jnp.asarray(directions),
        jnp.asarray(normal),
        jnp.asarray(offset),
        jnp.asarray(size),
        jnp.asarray(steps, jnp.int32),
        jnp.asarray(taken),
        jnp.ones(count),
        jnp.zeros(count, jnp.int32),
        N_SCANS,
        WALK_VARIANCE,
        SIGMA2,
        **options,
    )


def test_residual_information_is_the_dense_gls_of_the_ranges():
    """c0^T M c0 (the rows' information at the estimate) is r^T C^-1 r of the measured
    differences r, whatever the rows' split into prediction and innovation."""
    rng = np.random.default_rng(2)
    steps, taken = _line_steps(rng)
    points, directions, normal, offset, size = _rays(rng, steps.size)
    difference = rng.normal(0.0, 0.01, steps.size)
    state = line_rows.empty(jnp.float64)
    for start in range(0, steps.size, BLOCK):
        block = slice(start, start + BLOCK)
        rays = (points[block], directions[block], normal[block], offset[block], size)
        state, used = _add_block(state, rays, difference[block], steps[block], taken[block])
        np.testing.assert_array_equal(np.asarray(used), taken[block])
    base = np.r_[np.eye(3).reshape(9), np.zeros(3), -size]
    value = base @ np.asarray(state.information) @ base
    reference = _dense_information(difference[:, None], steps, taken)[0, 0]
    np.testing.assert_allclose(value, reference, rtol=1e-9)


def test_gate_leaves_out_an_outlier():
    rng = np.random.default_rng(3)
    steps = np.arange(10, 10 + BLOCK)
    points, directions, normal, offset, size = _rays(rng, BLOCK)
    difference = rng.normal(0.0, 0.002, BLOCK)
    difference[5] = 0.2
    rays = (points, directions, normal, offset, size)
    _, used = _add_block(
        line_rows.empty(jnp.float64), rays, difference, steps, np.ones(BLOCK, bool), gate_sigmas=4.0
    )
    np.testing.assert_array_equal(np.asarray(used), np.arange(BLOCK) != 5)


def test_pose_system_recovers_a_small_correction():
    """Noise-free rays of a cube displaced by a small (theta, t, ds) from the estimate: the
    normal equations' solution is that correction to first order."""
    rng = np.random.default_rng(4)
    theta = np.array([0.002, -0.004, 0.003])
    translation = np.array([0.001, -0.0005, 0.0015])
    growth = 0.001
    rotation = np.asarray(so3_exp(jnp.asarray(theta)))
    _, directions, normal, offset, size = _rays(rng, 600)
    # The true cube: planes (R n) . (q - t) = (size + ds) h; the estimate's: n . q = size h.
    origin = np.array([0.5, 0.3, 0.4])
    true_normal = normal @ rotation.T
    true_range = (
        (size + growth) * offset - true_normal @ origin + np.sum(true_normal * translation, axis=1)
    ) / np.sum(true_normal * directions, axis=1)
    predicted_range = (size * offset - normal @ origin) / np.sum(normal * directions, axis=1)
    predicted = origin + predicted_range[:, None] * directions
    rows = line_rows.range_rows(
        jnp.asarray(predicted),
        jnp.asarray(true_range - predicted_range),
        jnp.asarray(directions),
        jnp.asarray(normal),
        jnp.asarray(offset),
    )
    system, rhs = line_rows.pose_system(rows.T @ rows, jnp.asarray(size))
    solution = np.linalg.solve(np.asarray(system), np.asarray(rhs))
    # First order: the error is second order in the correction (here ~2 %).
    np.testing.assert_allclose(solution[:3], theta, rtol=0.05)
    np.testing.assert_allclose(solution[3:6], translation, rtol=0.05)
    np.testing.assert_allclose(solution[6], growth, rtol=0.05)


@settings(max_examples=20, deadline=None)
@given(
    st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3),
)
def test_transform_is_the_rows_of_the_moved_points(rotation_vector, translation):
    """A correction's map of the rows equals the rows of the points moved by it (zero
    difference: the rows of points on the faces)."""
    rng = np.random.default_rng(5)
    points, directions, normal, offset, _ = _rays(rng, 6)
    rotation = so3_exp(jnp.asarray(rotation_vector, jnp.float64))
    translation = jnp.asarray(translation, jnp.float64)
    zero = jnp.zeros(6)
    rows = line_rows.range_rows(
        jnp.asarray(points), zero, jnp.asarray(directions), jnp.asarray(normal), jnp.asarray(offset)
    )
    state = line_rows.LineRows(
        information=rows.T @ rows,
        mean=rows[0],
        variance=jnp.asarray(1e-6),
        step=jnp.asarray(3, jnp.int32),
    )
    moved = (jnp.asarray(points) - translation) @ rotation
    moved_rows = line_rows.range_rows(
        moved, zero, jnp.asarray(directions), jnp.asarray(normal), jnp.asarray(offset)
    )
    transformed = line_rows.transform(state, rotation, translation)
    np.testing.assert_allclose(transformed.information, moved_rows.T @ moved_rows, atol=1e-9)
    np.testing.assert_allclose(transformed.mean, moved_rows[0], atol=1e-12)


def test_add_rows_is_jit_and_vmap_compatible():
    rng = np.random.default_rng(6)
    points, directions, normal, offset, size = _rays(rng, BLOCK)

    def one(difference):
        rays = (points, directions, normal, offset, size)
        steps = np.arange(BLOCK)
        state, _ = _add_block(
            line_rows.empty(jnp.float64), rays, difference, steps, np.ones(BLOCK, bool)
        )
        return state.information

    differences = jnp.asarray(rng.normal(0.0, 0.002, (3, BLOCK)))
    batched = jax.jit(jax.vmap(one))(differences)
    for k in range(3):
        np.testing.assert_allclose(batched[k], one(differences[k]), rtol=1e-12, atol=1e-18)
