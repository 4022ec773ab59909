"""Rigid-body motion: screw/twist/wrench integration and interpolated pose trajectories.

Thesis sections 2.1.5-2.1.6 (state and ODEs) and 4.1.1 (interpolation, eq. 4.1-4.7, and
numerical integration, eq. 4.8-4.10). Frames: a body frame {X} (the sensor {A} or the target
{B}) moving in the inertial frame {F}. Quaternions are (w, x, y, z), scalar first.
"""

import operator

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxscan import lie

__all__ = ["Pose", "RigidState", "back_and_forth", "integrate", "interpolate", "step", "trajectory"]


def _check_trailing(value, name: str, last: tuple[int, ...]) -> None:
    shape = getattr(value, "shape", None)
    if shape is None:
        return
    if len(shape) < len(last) or tuple(shape[len(shape) - len(last) :]) != last:
        want = "(..., " + ", ".join(str(n) for n in last) + ")"
        raise ValueError(f"{name} must have shape {want}, got shape {tuple(shape)}")


def _check_count(value, name: str, minimum: int) -> int:
    try:
        n = operator.index(value)
    except TypeError:
        raise ValueError(
            f"{name} must be a (static) Python int >= {minimum}, got {value!r}"
        ) from None
    if isinstance(value, bool) or n < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return n


class RigidState(eqx.Module):
    """Kinematic state of a rigid body {X}: screw, twist and wrench (eq. 2.38-2.40).

    The state evolves as dS/dt = S se3_hat(T) and dT/dt = W (eq. 2.41-2.42); W is held
    constant (eq. 4.10). All fields share the leading batch axes.

    Attributes:
        S: (..., 4, 4) screw, the pose of {X} in {F} (rotation {F}<-{X} and origin of {X} in m).
        T: (..., 6) twist, body-frame velocity (omega in rad/s, v in m/s), in {X}.
        W: (..., 6) wrench, body-frame acceleration (alpha in rad/s^2, a in m/s^2), in {X}.
    """

    S: Float[Array, "*batch 4 4"]
    T: Float[Array, "*batch 6"]
    W: Float[Array, "*batch 6"]

    def __check_init__(self):
        _check_trailing(self.S, "S", (4, 4))
        _check_trailing(self.T, "T", (6,))
        _check_trailing(self.W, "W", (6,))


def step(state: RigidState, dt: float | Float[Array, "*batch"]) -> RigidState:
    """Advance a rigid-body state by one time step (eq. 4.8-4.10).

    S <- S se3_exp(dt T) with the exact exponential and the twist at the start of the step
    (eq. 4.8), T <- T + dt W (eq. 4.9), W unchanged (eq. 4.10). For W = 0 this is exact; for
    W != 0 it is the thesis's first-order scheme (the pose lags the exact constant-acceleration
    motion by O(dt) over a fixed time).

    Args:
        state: RigidState with batch axes (...).
        dt: time step in s, a scalar or broadcasting with the batch axes.

    Returns:
        RigidState at t + dt.
    """
    dt = jnp.asarray(dt, dtype=jnp.result_type(state.T))[..., None]
    S = jnp.matmul(state.S, lie.se3_exp(dt * state.T))
    return RigidState(S=S, T=state.T + dt * state.W, W=jnp.broadcast_to(state.W, state.T.shape))


def integrate(state: RigidState, dt: float | Float[Array, "*batch"], n_steps: int) -> RigidState:
    """State after `n_steps` applications of `step` (a `lax.scan`).

    Args:
        state: initial RigidState.
        dt: time step in s.
        n_steps: number of steps, a static Python int >= 0 (under `jit`, mark it static).

    Returns:
        RigidState at time n_steps * dt.
    """
    n_steps = _check_count(n_steps, "n_steps", 0)
    final, _ = jax.lax.scan(lambda s, _: (step(s, dt), None), state, None, length=n_steps)
    return final


def trajectory(state: RigidState, dt: float | Float[Array, "*batch"], n_steps: int) -> RigidState:
    """States at times k dt, k = 0..n_steps-1, stacked on a new leading axis.

    Args:
        state: initial RigidState with batch axes (...).
        dt: time step in s.
        n_steps: number of states, a static Python int >= 1.

    Returns:
        RigidState with fields of shape (n_steps, ...); element 0 is `state` itself.
    """
    n_steps = _check_count(n_steps, "n_steps", 1)

    def body(s, _):
        return step(s, dt), s

    # The last step's result is discarded: emitting the state *before* each step keeps
    # element 0 bit-identical to the input without a concatenate.
    _, states = jax.lax.scan(body, state, None, length=n_steps)
    return states


class Pose(eqx.Module):
    """Pose of a frame in {F} as position and orientation quaternion (section 4.1.1.1).

    Attributes:
        position: (..., 3) origin of the frame in {F}, m.
        quaternion: (..., 4) orientation (w, x, y, z), rotation {F}<-frame; normalised by every
            consumer (`matrix`, `lie` functions), stored as given.
    """

    position: Float[Array, "*batch 3"]
    quaternion: Float[Array, "*batch 4"]

    def __check_init__(self):
        _check_trailing(self.position, "position", (3,))
        _check_trailing(self.quaternion, "quaternion", (4,))

    def matrix(self) -> Float[Array, "*batch 4 4"]:
        """The (..., 4, 4) homogeneous transform [[R(q), p], [0, 1]] (quaternion normalised)."""
        return lie.make_pose(lie.quat_to_matrix(self.quaternion), self.position)

    @classmethod
    def from_matrix(cls, X: Float[Array, "*batch 4 4"]) -> "Pose":
        """Pose of a (..., 4, 4) homogeneous transform; the quaternion has w >= 0."""
        X = jnp.asarray(X)
        _check_trailing(X, "X", (4, 4))
        return cls(position=X[..., :3, 3], quaternion=lie.matrix_to_quat(X[..., :3, :3]))


def interpolate(pose0: Pose, pose1: Pose, n: int) -> Pose:
    """`n` poses from `pose0` to `pose1` at normalised times t_k = k/(n-1) (eq. 4.1-4.3).

    Position is linear in t (eq. 4.1); orientation is `lie.slerp` (eq. 4.2-4.3), which takes
    the shorter arc where eq. 4.2 as printed would not. Both endpoints are included.

    Args:
        pose0: start Pose, batch axes (...).
        pose1: end Pose, batch axes broadcasting with `pose0`'s.
        n: number of poses, a static Python int >= 2.

    Returns:
        Pose with fields of shape (n, ..., 3) and (n, ..., 4).
    """
    n = _check_count(n, "n", 2)
    p0, p1 = jnp.asarray(pose0.position), jnp.asarray(pose1.position)
    q0, q1 = jnp.asarray(pose0.quaternion), jnp.asarray(pose1.quaternion)
    dtype = jnp.result_type(p0, p1, q0, q1, float)
    t = jnp.arange(n, dtype=dtype) / (n - 1)
    batch_ndim = max(p0.ndim - 1, p1.ndim - 1, q0.ndim - 1, q1.ndim - 1)
    t = t.reshape((n,) + (1,) * batch_ndim)
    position = p0 + (p1 - p0) * t[..., None]
    quaternion = lie.slerp(q0, q1, t)
    return Pose(position=position, quaternion=quaternion)


def back_and_forth(poses: Pose, n_loops: int) -> Pose:
    """Pan a pose sequence forward then back, `n_loops` times (eq. 4.4-4.7).

    The loop is p_1..p_k followed by p_k..p_1, so each end pose appears twice in a row as
    eq. 4.4-4.5 print it; eq. 4.6-4.7 repeat the loop n_loops times (the draft's "k times" is
    a slip, see THESIS-NOTES).

    Args:
        poses: Pose with leading axis k (any further batch axes are carried along).
        n_loops: number of forward-and-back loops, a static Python int >= 1.

    Returns:
        Pose with leading axis 2 k n_loops.
    """
    n_loops = _check_count(n_loops, "n_loops", 1)

    def loop(x):
        x = jnp.asarray(x)
        once = jnp.concatenate([x, jnp.flip(x, axis=0)], axis=0)
        return jnp.tile(once, (n_loops,) + (1,) * (x.ndim - 1))

    return Pose(position=loop(poses.position), quaternion=loop(poses.quaternion))
