"""jaxscan.kinematics: integration (eq. 4.8-4.10) in closed form, interpolation, pan loops."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation, Slerp

from jaxscan import kinematics as km
from jaxscan import lie

DT = 0.01

integrate = jax.jit(km.integrate, static_argnames="n_steps")
trajectory = jax.jit(km.trajectory, static_argnames="n_steps")
interpolate = jax.jit(km.interpolate, static_argnames="n")
se3_exp = jax.jit(lie.se3_exp)


def random_state(rng, batch=(), wrench=True) -> km.RigidState:
    n = int(np.prod(batch, dtype=int))
    R = Rotation.random(n, random_state=rng.integers(1 << 30)).as_matrix()
    S = np.asarray(lie.make_pose(R, rng.normal(size=(n, 3)))).reshape(*batch, 4, 4)
    T = rng.normal(size=(*batch, 6))
    W = rng.normal(size=(*batch, 6)) if wrench else np.zeros((*batch, 6))
    return km.RigidState(S=jnp.asarray(S), T=jnp.asarray(T), W=jnp.asarray(W))


def test_constant_twist_matches_closed_form(rng):
    state = random_state(rng, (4,), wrench=False)
    n = 50
    out = integrate(state, DT, n_steps=n)
    ref = np.einsum("bij,bjk->bik", state.S, se3_exp(n * DT * np.asarray(state.T)))
    np.testing.assert_allclose(out.S, ref, atol=1e-12)
    np.testing.assert_allclose(out.T, state.T, atol=0)
    np.testing.assert_allclose(out.W, 0.0, atol=0)


def test_wrench_makes_twist_linear_and_pose_uses_start_twist(rng):
    state = random_state(rng, (3,))
    n = 5
    out = integrate(state, DT, n_steps=n)
    np.testing.assert_allclose(out.T, state.T + n * DT * np.asarray(state.W), atol=1e-14)
    np.testing.assert_allclose(out.W, state.W)
    # Eq. 4.8: each step's exponential uses the twist at the start of that step.
    for b in range(3):
        S = np.asarray(state.S[b])
        for k in range(n):
            T_k = np.asarray(state.T[b] + k * DT * state.W[b])
            S = S @ scipy.linalg.expm(np.asarray(lie.se3_hat(DT * T_k)))
        np.testing.assert_allclose(out.S[b], S, atol=1e-12)


def test_trajectory_starts_at_initial_state_and_matches_integrate(rng):
    state = random_state(rng, (2,))
    n = 12
    traj = trajectory(state, DT, n_steps=n)
    assert traj.S.shape == (n, 2, 4, 4) and traj.T.shape == (n, 2, 6) and traj.W.shape == (n, 2, 6)
    np.testing.assert_array_equal(traj.S[0], state.S)
    np.testing.assert_array_equal(traj.T[0], state.T)
    last = integrate(state, DT, n_steps=n - 1)
    np.testing.assert_allclose(traj.S[-1], last.S, atol=1e-13)
    np.testing.assert_allclose(traj.T[-1], last.T, atol=1e-13)
    t = np.arange(n)[:, None, None] * DT
    np.testing.assert_allclose(traj.T, state.T + t * np.asarray(state.W), atol=1e-13)


def test_integrate_zero_steps_is_identity(rng):
    state = random_state(rng)
    out = km.integrate(state, DT, 0)
    np.testing.assert_array_equal(out.S, state.S)


def test_step_poses_stay_in_se3(rng):
    state = random_state(rng, (5,))
    out = integrate(state, DT, n_steps=50)
    R = np.asarray(out.S[..., :3, :3])
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(out.S[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], (5, 4)))


def test_vmap_and_jit_over_a_batch_of_states(rng):
    state = random_state(rng, (6,))
    batched = integrate(state, DT, n_steps=20)
    one = functools.partial(km.integrate, dt=DT, n_steps=20)
    vmapped = jax.jit(jax.vmap(one))(state)
    np.testing.assert_allclose(vmapped.S, batched.S, atol=1e-13)
    np.testing.assert_allclose(vmapped.T, batched.T, atol=1e-13)
    # A batch of time steps, one per state.
    dts = np.linspace(0.001, 0.02, 6)
    per_dt = jax.jit(jax.vmap(lambda s, dt: km.integrate(s, dt, 20)))(state, dts)
    np.testing.assert_allclose(per_dt.S, integrate(state, dts, n_steps=20).S, atol=1e-13)


def test_float32_state_stays_float32(rng):
    state = random_state(rng, (2,))
    state32 = jax.tree.map(lambda x: x.astype(jnp.float32), state)
    out = integrate(state32, DT, n_steps=10)
    assert out.S.dtype == out.T.dtype == out.W.dtype == jnp.float32
    np.testing.assert_allclose(out.S, integrate(state, DT, n_steps=10).S, atol=1e-5)
    traj = jax.eval_shape(functools.partial(km.trajectory, dt=DT, n_steps=4), state32)
    assert traj.S.dtype == jnp.float32


def test_rigid_state_validates_shapes():
    with pytest.raises(ValueError, match="T must have shape"):
        km.RigidState(S=jnp.eye(4), T=jnp.zeros(3), W=jnp.zeros(6))
    with pytest.raises(ValueError, match="S must have shape"):
        km.RigidState(S=jnp.eye(3), T=jnp.zeros(6), W=jnp.zeros(6))
    with pytest.raises(ValueError, match="n_steps"):
        km.trajectory(km.RigidState(S=jnp.eye(4), T=jnp.zeros(6), W=jnp.zeros(6)), DT, 0)


# ----------------------------------------------------------------- poses


def random_pose(rng, batch=()) -> km.Pose:
    q = rng.normal(size=(*batch, 4))
    return km.Pose(position=jnp.asarray(rng.normal(size=(*batch, 3))), quaternion=jnp.asarray(q))


def test_pose_matrix_round_trip(rng):
    pose = random_pose(rng, (7,))
    X = pose.matrix()
    back = km.Pose.from_matrix(X)
    np.testing.assert_allclose(back.position, pose.position)
    np.testing.assert_allclose(back.matrix(), X, atol=1e-14)
    assert np.all(np.asarray(back.quaternion[:, 0]) >= 0)


def test_interpolate_endpoints_midpoint_and_positions(rng):
    pose0, pose1 = random_pose(rng), random_pose(rng)
    n = 9
    out = interpolate(pose0, pose1, n=n)
    assert out.position.shape == (n, 3) and out.quaternion.shape == (n, 4)
    t = np.arange(n) / (n - 1)
    p0, p1 = np.asarray(pose0.position), np.asarray(pose1.position)
    np.testing.assert_allclose(out.position, p0 + (p1 - p0) * t[:, None], atol=1e-15)
    np.testing.assert_allclose(out.position[0], p0)
    np.testing.assert_allclose(out.position[-1], p1, atol=1e-15)
    keys = Rotation.from_quat(np.stack([pose0.quaternion, pose1.quaternion]), scalar_first=True)
    ref = Slerp([0.0, 1.0], keys)(t).as_matrix()
    np.testing.assert_allclose(lie.quat_to_matrix(out.quaternion), ref, atol=1e-13)
    mid = Slerp([0.0, 1.0], keys)([0.5]).as_matrix()[0]
    np.testing.assert_allclose(lie.quat_to_matrix(out.quaternion[n // 2]), mid, atol=1e-13)


def test_interpolate_batched_endpoints(rng):
    pose0, pose1 = random_pose(rng, (2, 3)), random_pose(rng, (3,))
    out = km.interpolate(pose0, pose1, 4)
    assert out.position.shape == (4, 2, 3, 3) and out.quaternion.shape == (4, 2, 3, 4)
    np.testing.assert_allclose(out.position[-1], np.broadcast_to(pose1.position, (2, 3, 3)))


def test_interpolate_validates_n(rng):
    pose = random_pose(rng)
    for bad in (1, 0, 2.5):
        with pytest.raises(ValueError, match="n must be"):
            km.interpolate(pose, pose, bad)


def test_back_and_forth_ordering_and_length(rng):
    k, n_loops = 4, 3
    poses = km.Pose(
        position=jnp.arange(k, dtype=float)[:, None] * jnp.ones(3),
        quaternion=jnp.asarray(rng.normal(size=(k, 4))),
    )
    out = km.back_and_forth(poses, n_loops)
    assert out.position.shape == (2 * k * n_loops, 3)
    assert out.quaternion.shape == (2 * k * n_loops, 4)
    order = [0, 1, 2, 3, 3, 2, 1, 0] * n_loops  # eq. 4.4: the end pose is repeated
    np.testing.assert_array_equal(out.position[:, 0], order)
    np.testing.assert_array_equal(out.quaternion, np.asarray(poses.quaternion)[order])
    with pytest.raises(ValueError, match="n_loops"):
        km.back_and_forth(poses, 0)


def test_back_and_forth_keeps_extra_batch_axes(rng):
    poses = random_pose(rng, (3, 2))
    out = km.back_and_forth(poses, 2)
    assert out.position.shape == (12, 2, 3) and out.quaternion.shape == (12, 2, 4)
    np.testing.assert_array_equal(out.quaternion[5], poses.quaternion[0])
