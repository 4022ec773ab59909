"""The windowed least-squares fit (`jaxscan.window_fit`): face planes and plane rates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import window_fit


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def _noisy_plane(key, count, sigma):
    """`count` points on the plane z = 0.05 over a 40 mm square, range noise along z."""
    k1, k2 = jax.random.split(key)
    xy = jax.random.uniform(k1, (count, 2), minval=-0.02, maxval=0.02)
    z = 0.05 + sigma * jax.random.normal(k2, (count,))
    return jnp.concatenate([xy, z[:, None]], axis=1)


def test_fitted_normal_is_exact_without_noise_and_improves_with_points():
    tilted = jnp.array([[0.1, -0.05, 1.0]]) / jnp.linalg.norm(jnp.array([0.1, -0.05, 1.0]))
    true = jnp.array([0.0, 0.0, 1.0])
    # Without noise: exact, even linearised about a normal 6 degrees off.
    points = _noisy_plane(jax.random.key(0), 200, 0.0)
    planes = window_fit.fit_planes(points, jnp.ones((200, 1)), tilted, flat_length=1e-9)
    cosine = float(planes.normal[0] @ true)
    assert 1 - cosine < 1e-4  # one linearised step: second order in the 6 degree offset
    planes = window_fit.fit_planes(points, jnp.ones((200, 1)), true[None], flat_length=1e-9)
    np.testing.assert_allclose(planes.normal[0], true, atol=1e-12)
    # With 2 mm noise: the mean angular error shrinks with the neighbourhood's size.
    errors = []
    for count in (10, 40, 160, 640):
        angles = []
        for trial in range(20):
            points = _noisy_plane(jax.random.key(100 * count + trial), count, 0.002)
            planes = window_fit.fit_planes(points, jnp.ones((count, 1)), true[None], 1e-6)
            angles.append(float(jnp.arccos(jnp.clip(planes.normal[0] @ true, -1, 1))))
        errors.append(np.mean(angles))
    assert all(later < earlier for earlier, later in zip(errors, errors[1:], strict=False))
    # Least squares: the error falls like 1/sqrt(points) (x4 points -> about /2).
    assert errors[-1] < errors[0] / 5


def test_plane_rates_are_exact_for_a_plane_moving_linearly():
    # Points of the plane n(t) . q = d(t) with n(t) = n + t n_dot (n_dot perpendicular to n)
    # and d(t) = d + t d_dot, sampled over a 1 s window: fit_rates recovers n_dot and d_dot.
    key1, key2 = jax.random.split(jax.random.key(3))
    count = 400
    times = -jax.random.uniform(key1, (count,), maxval=1.0)
    xy = jax.random.uniform(key2, (count, 2), minval=-0.03, maxval=0.03)
    normal = jnp.array([0.0, 0.0, 1.0])
    normal_rate = jnp.array([0.002, -0.001, 0.0])
    offset, offset_rate = 0.05, 0.0004
    # z from (n + t n_dot) . (x, y, z) = d + t d_dot; first order in t n_dot.
    z = offset + times * offset_rate - times * (xy @ normal_rate[:2])
    points = jnp.concatenate([xy, z[:, None]], axis=1)
    membership = jnp.ones((count, 1))
    planes = window_fit.fit_planes(points, membership, normal[None], flat_length=1e-9)
    rates = window_fit.fit_rates(points, times, planes, normal[None], 1e-9, rate_time=1e-6)
    # z is first order in the rate: the fitted plane's normal rate matches to its square.
    np.testing.assert_allclose(rates.normal_rate[0], normal_rate, atol=1e-8)
    np.testing.assert_allclose(rates.offset_rate[0], offset_rate, atol=1e-8)
    # The same points stamped within 0.1 ms (a rate 1e4 times larger), with rate_time = 1 s:
    # damped to a tiny fraction of what the data say.
    rates = window_fit.fit_rates(points, 1e-4 * times, planes, normal[None], 1e-3, rate_time=1.0)
    assert float(jnp.max(jnp.abs(rates.normal_rate))) < 1e-3 * 1e4 * 0.002


def test_silhouette_sigma_is_the_pairs_gap_across_the_outline():
    """With the pair's gaps, a distance row's sigma is the gap across the outline (the two
    rays' distances from the mid-ray's outline feature) over sqrt(12), in quadrature with
    the floor, times the run factor: a pair straddling a head-on cube's vertical edge
    sideways (3 mm apart) against one a scan line apart along it (0.2 mm across)."""
    from jaxscan import mesh as mesh_lib
    from jaxscan import recursive
    from jaxscan.faces import mesh_faces

    target = mesh_lib.cube(1.0, dtype=jnp.float64)
    faces = mesh_faces(target)
    size = jnp.asarray(0.1)
    options = recursive.RecursiveOptions()
    floor = 3e-4
    # Mid-rays along +x past the edge y = 0.05 of the face x = -0.05, 0.5 mm outside.
    origins = jnp.array([[-0.5, 0.0505, 0.0], [-0.5, 0.0505, 0.0], [-0.5, 0.0505, 0.0]])
    directions = jnp.tile(jnp.array([1.0, 0.0, 0.0]), (3, 1))
    origin_gaps = jnp.array([[0.0, 0.003, 0.0], [0.0, 0.0002, 0.003], [0.0, 0.003, 0.0]])
    present = jnp.array([True, True, True])
    run = jnp.array([1.0, 1.0, 2.0])
    _, error, weight = window_fit.silhouette_chords(
        origins,
        directions,
        present,
        faces,
        size,
        options,
        target=target,
        sigma_scale=run,
        gaps=(origin_gaps, jnp.zeros_like(origin_gaps)),
        gap_floor=floor,
    )
    np.testing.assert_allclose(error, 0.0005, atol=1e-12)  # the distance outside
    across = np.array([0.003, 0.0002, 0.003])
    sigma = np.sqrt(across**2 / 12 + floor**2) * np.asarray(run)
    expected = 1.0 / (1.0 + (0.0005 / (3 * sigma)) ** 2) / sigma**2
    np.testing.assert_allclose(weight, expected, rtol=1e-10)
    # Without gaps: edge_sigma times the scale.
    _, _, plain = window_fit.silhouette_chords(
        origins, directions, present, faces, size, options, target=target, sigma_scale=run
    )
    sigma = options.edge_sigma * np.asarray(run)
    np.testing.assert_allclose(plain, 1.0 / (1.0 + (0.0005 / (3 * sigma)) ** 2) / sigma**2)
