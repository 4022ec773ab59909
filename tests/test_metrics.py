"""Tests of the error metrics: symmetry groups, rotation angle, orientation/position/size
errors and the settling time (thesis 4.2, 4.2.6)."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxscan import metrics

CUBE_VERTICES = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
TETRA_VERTICES = np.array([(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)], dtype=float)
GROUPS = {
    "cube": (metrics.cube_rotations, 24, CUBE_VERTICES),
    "tetrahedron": (metrics.tetrahedron_rotations, 12, TETRA_VERTICES),
}


def _as_set(points: np.ndarray) -> set:
    return {tuple(np.round(p, 9)) for p in points}


@pytest.mark.parametrize("name", GROUPS)
def test_group_is_a_rotation_group_preserving_vertices(name):
    make, order, vertices = GROUPS[name]
    group = np.asarray(make())
    assert group.shape == (order, 3, 3)
    np.testing.assert_allclose(group[0], np.eye(3))
    np.testing.assert_allclose(
        group @ np.swapaxes(group, -1, -2), np.broadcast_to(np.eye(3), group.shape), atol=1e-15
    )
    np.testing.assert_allclose(np.linalg.det(group), 1.0)
    assert len(_as_set(group.reshape(order, 9))) == order
    # Closed under composition.
    products = _as_set((group[:, None] @ group[None]).reshape(-1, 9))
    assert products == _as_set(group.reshape(order, 9))
    # Each element maps the vertex set onto itself (any scale).
    for g in group:
        assert _as_set(2.5 * vertices @ g.T) == _as_set(2.5 * vertices)


def test_tetrahedron_group_elements():
    group = np.asarray(metrics.tetrahedron_rotations())
    angles = np.degrees(Rotation.from_matrix(group).magnitude())
    np.testing.assert_allclose(np.sort(angles), [0] + [120] * 8 + [180] * 3, atol=1e-9)
    axes = Rotation.from_matrix(group[angles > 170]).as_rotvec() / math.pi
    assert _as_set(np.abs(axes)) == _as_set(np.eye(3))
    # A subgroup of the cube's group.
    assert _as_set(group.reshape(12, 9)) <= _as_set(
        np.asarray(metrics.cube_rotations()).reshape(24, 9)
    )


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_group_dtype(dtype):
    assert metrics.cube_rotations(dtype).dtype == dtype
    assert metrics.tetrahedron_rotations(dtype).dtype == dtype


def test_rotation_angle_matches_scipy():
    rotations = Rotation.random(500, random_state=1)
    # Add the hard cases: tiny angles and angles close to pi.
    axes = Rotation.random(6, random_state=2).as_rotvec()
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    special = np.array([0.0, 1e-9, 1e-5, math.pi - 1e-5, math.pi - 1e-9, math.pi])
    extra = Rotation.from_rotvec(axes * special[:, None])
    mats = np.concatenate([rotations.as_matrix(), extra.as_matrix()])
    expected = np.concatenate([rotations.magnitude(), special])
    got = np.asarray(metrics.rotation_angle(jnp.asarray(mats)))
    np.testing.assert_allclose(got, expected, atol=1e-12)
    assert np.all((got >= 0) & (got <= math.pi))
    f32 = metrics.rotation_angle(jnp.asarray(mats, jnp.float32))
    assert f32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(f32), expected, atol=2e-3)


def _hat(w):
    zero = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [
            jnp.stack([zero, -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], zero, -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], zero], -1),
        ],
        -2,
    )


def _exp(w):
    """Rodrigues' formula; only used away from w = 0 (the tests at zero differentiate R)."""
    theta = jnp.linalg.norm(w)
    K = _hat(w / theta)
    return jnp.eye(3) + jnp.sin(theta) * K + (1 - jnp.cos(theta)) * K @ K


def test_rotation_angle_gradient_is_unit_axis_and_finite_at_identity():
    w = jnp.array([0.3, -0.2, 0.5])
    g = jax.grad(lambda w: metrics.rotation_angle(_exp(w)))(w)
    np.testing.assert_allclose(np.asarray(g), np.asarray(w / jnp.linalg.norm(w)), atol=1e-10)
    grad_matrix = jax.jit(jax.grad(metrics.rotation_angle))
    for R in (jnp.eye(3), jnp.diag(jnp.array([1.0, -1.0, -1.0]))):
        g = grad_matrix(R)
        assert np.all(np.isfinite(np.asarray(g)))


@pytest.fixture
def random_rotations():
    return jnp.asarray(Rotation.random(8, random_state=3).as_matrix())


@pytest.mark.parametrize("name", GROUPS)
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_symmetric_rotations_have_zero_error(name, dtype, random_rotations):
    make, order, _ = GROUPS[name]
    group = make(dtype)
    R_true = random_rotations.astype(dtype)[:, None]  # (8, 1, 3, 3)
    R_est = R_true @ group  # (8, G, 3, 3): every symmetric copy of every true pose
    err = _orientation_error_jit(R_est, R_true, group)
    assert err.shape == (8, order) and err.dtype == dtype
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    assert float(jnp.max(err)) < tol
    # Without the group only the identity element gives zero.
    plain = np.asarray(metrics.orientation_error(R_est, R_true, None))
    assert np.all(plain[:, 0] < tol) and np.all(plain[:, 1:] > 1.0)


_orientation_error_jit = jax.jit(metrics.orientation_error)


def test_plain_error_without_group_equals_angle(random_rotations):
    R_est = jnp.asarray(Rotation.random(8, random_state=4).as_matrix())
    got = metrics.orientation_error(R_est, random_rotations, None)
    expected = (
        Rotation.from_matrix(np.asarray(random_rotations)).inv()
        * Rotation.from_matrix(np.asarray(R_est))
    ).magnitude()
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-12)


@pytest.mark.parametrize("name", GROUPS)
def test_known_twenty_degree_error(name, random_rotations):
    make, _, _ = GROUPS[name]
    axis = np.array([0.36, -0.48, 0.8])
    delta = jnp.asarray(Rotation.from_rotvec(np.radians(20) * axis).as_matrix())
    group = make()
    # The 20 deg error survives the symmetry (it is < 45 deg), whichever symmetric copy the
    # estimate happens to be and whether it is applied in {F} or {B}.
    for R_est in (random_rotations @ delta @ group[5], delta @ random_rotations @ group[7]):
        err = np.degrees(np.asarray(metrics.orientation_error(R_est, random_rotations, group)))
        np.testing.assert_allclose(err, 20.0, atol=1e-9)


def test_cube_error_is_at_most_mackenzie_bound():
    R = jnp.asarray(Rotation.random(2000, random_state=5).as_matrix())
    err = np.degrees(np.asarray(metrics.orientation_error(R, jnp.eye(3), metrics.cube_rotations())))
    assert err.max() < 62.8 + 1e-6


@pytest.mark.parametrize("name", [None, *GROUPS])
def test_orientation_error_gradient_finite_at_zero_error(name, random_rotations):
    group = None if name is None else GROUPS[name][0]()
    R_true = random_rotations[0]
    bases = [R_true] if group is None else [R_true, R_true @ group[3]]
    grad_R = jax.jit(jax.grad(lambda R: metrics.orientation_error(R, R_true, group)))
    grad_w = jax.jit(jax.grad(lambda w, R: metrics.orientation_error(R @ _exp(w), R_true, group)))
    w = jnp.array([0.05, 0.1, -0.02])
    for R_base in bases:
        # At zero error (R_est equal to the truth or to a symmetric copy of it).
        assert float(metrics.orientation_error(R_base, R_true, group)) < 1e-7
        assert np.all(np.isfinite(np.asarray(grad_R(R_base))))
        # Away from zero the gradient is the unit axis of the error.
        np.testing.assert_allclose(
            np.asarray(grad_w(w, R_base)), np.asarray(w / jnp.linalg.norm(w)), atol=1e-9
        )


def test_orientation_error_bad_group_shape():
    with pytest.raises(ValueError, match=r"symmetry must have shape \(G, 3, 3\)"):
        metrics.orientation_error(jnp.eye(3), jnp.eye(3), jnp.eye(3))


def test_position_error_and_gradient_at_zero():
    p_true = jnp.array([0.5, 0.0, 0.0])
    p_est = jnp.array([[0.5, 0.03, -0.04], [0.5, 0.0, 0.0]])
    np.testing.assert_allclose(np.asarray(metrics.position_error(p_est, p_true)), [0.05, 0.0])
    g = jax.grad(lambda p: metrics.position_error(p, p_true))(p_true)
    np.testing.assert_array_equal(np.asarray(g), 0.0)
    g = jax.grad(lambda p: metrics.position_error(p, p_true))(p_est[0])
    np.testing.assert_allclose(np.asarray(g), [0.0, 0.6, -0.8])
    assert (
        metrics.position_error(p_est.astype(jnp.float32), p_true.astype(jnp.float32)).dtype
        == jnp.float32
    )


def test_size_error_relative_and_signed():
    np.testing.assert_allclose(
        np.asarray(metrics.size_error(jnp.array([0.13, 0.07, 0.1]), 0.1)),
        [0.3, -0.3, 0.0],
        atol=1e-15,
    )


TIMES = jnp.arange(8) * 0.5  # 0, 0.5, ..., 3.5 s


@pytest.mark.parametrize(
    ("series", "expected"),
    [
        # Monotone decay: the first sample at or below 5 % of the initial value is index 5.
        ([1.0, 0.5, 0.2, 0.1, 0.06, 0.05, 0.01, 0.0], 2.5),
        # Overshoot: the sign does not matter, and re-leaving the band resets the clock.
        ([-0.2, 0.1, -0.006, 0.02, 0.004, -0.001, 0.0, 0.0], 2.0),
        ([1.0, 0.01, 0.02, 0.2, 0.01, 0.0, 0.0, 0.0], 2.0),
        # Never settles: the last sample is outside.
        ([1.0, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.5], math.inf),
        ([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], math.inf),
        # Settles only at the last sample.
        ([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0], 3.5),
        # NaN samples are ignored: they neither break the band nor prevent settling.
        ([1.0, 0.5, math.nan, 0.01, math.nan, 0.02, math.nan, math.nan], 1.0),
        # Undefined initial error.
        ([math.nan, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], math.nan),
        # Zero initial error: already there, as long as it stays exactly zero.
        ([0.0] * 8, 0.0),
        ([0.0, 0.0, 1e-9, 0.0, 0.0, 0.0, 0.0, 0.0], 1.5),
    ],
)
def test_settling_time_hand_made(series, expected):
    got = float(metrics.settling_time(jnp.array(series), TIMES))
    if math.isnan(expected):
        assert math.isnan(got)
    else:
        assert got == expected


def test_settling_time_immediate_with_wide_band_and_other_fraction():
    series = jnp.array([1.0, 0.9, 0.5, 0.3, 0.2, 0.15, 0.12, 0.1])
    assert float(metrics.settling_time(series, TIMES, fraction=1.0)) == 0.0
    assert float(metrics.settling_time(series, TIMES, fraction=0.2)) == 2.0


def test_settling_time_batches_jit_and_vmap():
    decay = jnp.exp(-jnp.arange(8.0))  # within 5 % from exp(-3) on: index 3 -> 1.5 s
    never = jnp.ones(8)
    batch = jnp.stack([jnp.stack([decay, never, -decay]), jnp.stack([never, decay, 2 * decay])])
    expected = np.array([[1.5, np.inf, 1.5], [np.inf, 1.5, 1.5]])
    got = jax.jit(metrics.settling_time, static_argnames="fraction")(batch, TIMES)
    assert got.shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(got), expected)
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(metrics.settling_time, in_axes=(0, None))(batch, TIMES)), expected
    )
    # Per-series times broadcast too, and the dtype follows the times.
    got = metrics.settling_time(batch, jnp.broadcast_to(TIMES, (3, 8)).astype(jnp.float32))
    assert got.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(got), expected)
    mask = metrics.settled_mask(batch)
    assert mask.shape == (2, 3, 8)
    np.testing.assert_array_equal(np.asarray(mask[0, 0]), np.arange(8) >= 3)
    assert not np.any(np.asarray(mask[0, 1]))
    np.testing.assert_array_equal(
        np.asarray(metrics.within_band(decay)), np.exp(-np.arange(8.0)) <= 0.05
    )


def _settling_reference(errors, times, fraction):
    band = fraction * abs(errors[0])
    if math.isnan(band):
        return math.nan
    outside = [k for k, e in enumerate(errors) if not math.isnan(e) and abs(e) > band]
    k = outside[-1] + 1 if outside else 0
    return times[k] if k < len(errors) else math.inf


# No subnormals: XLA on CPU flushes them to zero, so 2e-309 after an initial error of 0 is
# "inside a zero band" there and outside it in Python (a hypothesis find, not a decision).
@settings(deadline=None, max_examples=60)
@given(
    st.lists(
        st.one_of(st.floats(-2.0, 2.0, allow_nan=False, allow_subnormal=False), st.just(math.nan)),
        min_size=8,
        max_size=8,
    ),
    st.sampled_from([0.05, 0.3, 1.0]),
)
def test_settling_time_against_python_reference(errors, fraction):
    got = float(_settling_jit(jnp.array(errors), TIMES, fraction=fraction))
    expected = _settling_reference(errors, [float(t) for t in TIMES], fraction)
    assert got == expected or (math.isnan(got) and math.isnan(expected))


_settling_jit = jax.jit(metrics.settling_time)


def test_settling_time_validation():
    with pytest.raises(ValueError, match=r"fraction = 0.0 is outside the allowed range"):
        metrics.settling_time(jnp.ones(4), jnp.arange(4.0), fraction=0.0)
    with pytest.raises(ValueError, match=r"share the last axis"):
        metrics.settling_time(jnp.ones(4), jnp.arange(5.0))
