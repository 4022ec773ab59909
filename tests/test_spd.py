"""Small symmetric positive definite solves (`jaxscan.spd`) against NumPy."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxscan import spd

# float64: tests/conftest.py turns jax_enable_x64 on for the whole suite.


def test_solve_spd_matches_numpy():
    key = jax.random.key(4)
    factor = jax.random.normal(key, (5, 7, 7))
    matrix = factor @ jnp.swapaxes(factor, -1, -2) + 0.1 * jnp.eye(7)
    vector = jnp.arange(35.0).reshape(5, 7)
    expected = np.linalg.solve(np.asarray(matrix), np.asarray(vector)[..., None])[..., 0]
    np.testing.assert_allclose(spd.solve_spd(matrix, vector), expected, rtol=1e-9)


def test_checked_solve_flags_matrices_that_are_not_positive_definite():
    key = jax.random.key(5)
    factor = jax.random.normal(key, (4, 6, 6))
    matrix = factor @ jnp.swapaxes(factor, -1, -2) + 0.1 * jnp.eye(6)
    # The third matrix indefinite (one negative eigenvalue), the others positive definite.
    matrix = matrix.at[2].set(matrix[2] - (jnp.linalg.eigvalsh(matrix[2])[0] + 1.0) * jnp.eye(6))
    vector = jnp.arange(24.0).reshape(4, 6)
    solution, positive = spd.solve_spd_checked(matrix, vector)
    np.testing.assert_array_equal(positive, [True, True, False, True])
    # Bit for bit the unchecked solve where every pivot is positive; finite elsewhere.
    unchecked = spd.solve_spd(matrix, vector)
    np.testing.assert_array_equal(solution[positive], unchecked[positive])
    assert bool(jnp.all(jnp.isfinite(solution)))
    assert not bool(jnp.all(jnp.isfinite(unchecked[2])))
