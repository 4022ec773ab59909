"""What reading and writing ROS bags share (`jaxscan.rosbag`, `jaxscan.rosbag_write`): the
bag formats, the message type names, ROS's nanosecond stamps, and host-side NumPy quaternion
math for the pose messages (jaxscan's quaternions are (w, x, y, z), ROS's (x, y, z, w); these
functions take and return (w, x, y, z)).
"""

from __future__ import annotations

import numpy as np

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap")
LASER_SCAN = "sensor_msgs/msg/LaserScan"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
# Nanoseconds a second: ROS stamps are whole nanoseconds (sec, nanosec).
NS_PER_S = 1_000_000_000


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shorter-arc slerp of unit (w, x, y, z) quaternions (m, 4) at t (m,), as `lie.slerp`.

    Host-side float64 twin of `jaxscan.lie.slerp` (same formula: angle 2 atan2(|q0 - q1|,
    |q0 + q1|), normalised lerp when the chord is below 1e-5), independent of JAX's x64 flag.
    """
    return _along(q0, *_arcs(q0, q1), t)


def slerp_between(quaternions: np.ndarray, index: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`slerp(quaternions[index], quaternions[index + 1], t)`, the same numbers bit for bit:
    the arc of each of the m - 1 neighbouring pairs (m, 4) is computed once, not once for
    each of the n steps that interpolate it (n >> m for a recording's steps between pose
    stamps; index (n,) in [0, m - 2], t (n,))."""
    arcs = _arcs(quaternions[:-1], quaternions[1:])
    return _along(quaternions[:-1][index], *(a[index] for a in arcs), t)


def _arcs(q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per pair (m, 4): q1 on q0's hemisphere, whether the pair is nearly equal (the nlerp
    branch), the angle between them and its sine (1 where nearly equal), each (m, 1) or
    (m, 4)."""
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    chord_sq = np.sum(np.square(q0 - q1), axis=-1, keepdims=True)
    near = chord_sq < 1e-10
    angle = 2.0 * np.arctan2(np.sqrt(chord_sq), np.linalg.norm(q0 + q1, axis=-1, keepdims=True))
    return q1, near, angle, np.where(near, 1.0, np.sin(angle))


def _along(q0, q1, near, angle, sin_angle, t):
    """The point a share t (m,) along each arc of `_arcs`, normalised."""
    t = t[:, None]
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * angle) / sin_angle)
    w1 = np.where(near, t, np.sin(t * angle) / sin_angle)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(m, 3, 3) rotation matrices of unit (w, x, y, z) quaternions (m, 4)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(m, 4) unit (w, x, y, z) quaternions, w >= 0, of rotation matrices (m, 3, 3).

    Shepperd's method: the best conditioned of the four formulas (largest of w^2, x^2, y^2,
    z^2), accurate at every angle.
    """
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R, axis1=-2, axis2=-1)
    diag = np.diagonal(R, axis1=-2, axis2=-1)
    candidates = np.concatenate([trace[:, None], diag], axis=-1)
    best = np.argmax(candidates, axis=-1)
    q = np.empty((R.shape[0], 4))
    for case in range(4):
        m = best == case
        if not np.any(m):
            continue
        r = R[m]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + trace[m])
            q[m] = np.stack(
                [
                    0.25 * s,
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                ],
                -1,
            )
        else:
            i = case - 1
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[:, i, i] - r[:, j, j] - r[:, k, k])
            out = np.empty((r.shape[0], 4))
            out[:, 0] = (r[:, k, j] - r[:, j, k]) / s
            out[:, 1 + i] = 0.25 * s
            out[:, 1 + j] = (r[:, j, i] + r[:, i, j]) / s
            out[:, 1 + k] = (r[:, k, i] + r[:, i, k]) / s
            q[m] = out
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)
