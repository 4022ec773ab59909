"""Writing ROS bags: `Recording` -> `sensor_msgs/LaserScan` + `geometry_msgs/PoseStamped`.

Writing (`write_bag`) is the inverse of reading (`jaxscan.rosbag.read_bag`): one `LaserScan`
per revolution holding only the in-view steps (cropped to the field of view, as real drivers
publish), and one `PoseStamped` per step for the sensor (and the target, when the recording
has its ground truth), so that a recording survives write -> read within float32 precision
(LaserScan fields are float32).

The conventions (frames, angles, no returns, quaternion order) are those of `jaxscan.rosbag`,
whose `read_bag` reads what is written here and which re-exports `write_bag`. The message
builders (`_laser_scan_msg`, `_pose_msg`) and the atomic bag writer (`_atomic_bag`) are here
too.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import numpy as np

from jaxscan.io import Recording
from jaxscan.rosbag_messages import (
    FORMATS,
    LASER_SCAN,
    NS_PER_S,
    POSE_STAMPED,
    matrix_to_quaternion,
)

__all__ = ["write_bag"]

# write_bag: a revolution's in-view steps must be evenly spaced in angle (rad) and time
# (fraction of the time increment) to be one LaserScan.
_WRITE_ANGLE_TOLERANCE = 1e-6
_WRITE_TIME_TOLERANCE = 0.05
# ROS 2 bag metadata version written (8: the oldest rosbags writes, readable by more tools).
_ROS2_VERSION = 8


# --------------------------------------------------------------------------- messages


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header_msg(typestore, ros1: bool, stamp_ns: int, frame_id: str, seq: int):
    types = typestore.types
    stamp = types["builtin_interfaces/msg/Time"](
        sec=int(stamp_ns // NS_PER_S), nanosec=int(stamp_ns % NS_PER_S)
    )
    extra = {"seq": int(seq)} if ros1 else {}
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **extra)


def _laser_scan_msg(
    typestore,
    ros1: bool,
    *,
    stamp_ns: int,
    frame_id: str,
    seq: int,
    angle_min: float,
    angle_max: float,
    angle_increment: float,
    time_increment: float,
    scan_time: float,
    range_min: float,
    range_max: float,
    ranges: Sequence[float],
    intensities: Sequence[float] = (),
):
    """A `sensor_msgs/msg/LaserScan` message object of `typestore` (ROS 1 or ROS 2 store)."""
    return typestore.types[LASER_SCAN](
        header=_header_msg(typestore, ros1, stamp_ns, frame_id, seq),
        angle_min=float(angle_min),
        angle_max=float(angle_max),
        angle_increment=float(angle_increment),
        time_increment=float(time_increment),
        scan_time=float(scan_time),
        range_min=float(range_min),
        range_max=float(range_max),
        ranges=np.asarray(ranges, dtype=np.float32),
        intensities=np.asarray(intensities, dtype=np.float32),
    )


def _pose_msg(
    typestore,
    ros1: bool,
    *,
    stamp_ns: int,
    frame_id: str,
    seq: int,
    position: Sequence[float],
    quaternion_wxyz: Sequence[float],
):
    """A `geometry_msgs/msg/PoseStamped` message; the quaternion is given (w, x, y, z)."""
    types = typestore.types
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](*(float(v) for v in position)),
        orientation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )
    return types[POSE_STAMPED](
        header=_header_msg(typestore, ros1, stamp_ns, frame_id, seq), pose=pose
    )


class _Writer:
    """Thin wrapper over the rosbags writers: connections by topic, messages as objects."""

    def __init__(self, path: Path, format: str):
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        self.ros1 = format == "ros1"
        self.typestore = _typestore(self.ros1)
        if self.ros1:
            self._writer = Writer1(path)
        else:
            plugin = StoragePlugin.SQLITE3 if format == "ros2-sqlite3" else StoragePlugin.MCAP
            self._writer = Writer2(path, version=_ROS2_VERSION, storage_plugin=plugin)
        self._connections: dict[str, Any] = {}
        self._seq: dict[str, int] = {}

    def __enter__(self) -> _Writer:
        self._writer.open()
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    def next_seq(self, topic: str) -> int:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return seq

    def write(self, topic: str, stamp_ns: int, msg) -> None:
        msgtype = msg.__msgtype__
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self.typestore
            )
        if self.ros1:
            data = self.typestore.serialize_ros1(msg, msgtype)
        else:
            data = self.typestore.serialize_cdr(msg, msgtype)
        self._writer.write(self._connections[topic], int(stamp_ns), data)


@contextmanager
def _atomic_bag(path: Path, format: str) -> Iterator[_Writer]:
    """Write a bag beside `path` in a temporary folder and rename it into place on success.

    A ROS 1 bag is a file (replaced atomically); a ROS 2 bag is a folder, renamed into place
    (an existing folder is first moved aside, then removed).
    """
    path = Path(path)
    if format == "ros1" and path.is_dir():
        raise ValueError(f"{path}: is a folder; a ROS 1 bag is a file")
    if format != "ros1" and path.exists() and not path.is_dir():
        raise ValueError(f"{path}: is a file; a ROS 2 bag is a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        staged = scratch / path.name
        with _Writer(staged, format) as writer:
            yield writer
        if format == "ros1":
            os.replace(staged, path)
        else:
            if path.exists():
                os.rename(path, scratch / ".previous")
            os.rename(staged, path)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# --------------------------------------------------------------------------- writing


@dataclasses.dataclass(frozen=True)
class _ScanPlan:
    starts: list[int]  # first step of each scan
    counts: list[int]  # readings of each scan
    angle_increment: float  # ROS angle step (rad), -(dpsi)
    time_increment: float  # s


def _scan_plan(recording: Recording) -> _ScanPlan:
    """Group the in-view steps into scans, one per revolution, and check they are regular.

    Revolution r is steps r n_scans .. (r + 1) n_scans - 1 (the recording starts at a
    revolution, as simulated and read-from-bag recordings do); its in-view steps must be
    contiguous. Revolutions without any in-view step get no message.
    """
    view = recording.in_view
    n_scans = recording.scanner.n_scans
    if not np.any(view):
        raise ValueError("recording.in_view: no step is in view, so there is no scan to write")
    starts, counts = [], []
    for first in range(0, view.size, n_scans):
        steps = first + np.flatnonzero(view[first : first + n_scans])
        if steps.size == 0:
            continue
        if steps[-1] - steps[0] + 1 != steps.size:
            gap = int(steps[np.argmax(np.diff(steps) > 1)]) + 1
            raise ValueError(
                f"recording.in_view: the revolution starting at step {first} has out-of-view "
                f"step {gap} between in-view steps; a LaserScan needs one contiguous run "
                "per revolution (does the recording start at a revolution?)"
            )
        starts.append(int(steps[0]))
        counts.append(int(steps.size))
    full = counts[0]
    for i, c in enumerate(counts):
        if c != full and not (i == len(counts) - 1 and c < full):
            raise ValueError(
                f"recording.in_view: the revolution with its first in-view step at {starts[i]} "
                f"has {c} in-view steps, the first has {full}; every revolution must have the "
                "same in-view steps (only the last may be cut short)"
            )
    if full < 2:
        raise ValueError(
            f"recording.in_view: the first revolution has {full} in-view step(s); a LaserScan "
            "needs at least 2"
        )
    psi = recording.scan_angle.astype(np.float64)
    times = recording.times.astype(np.float64)
    s0 = starts[0]
    increment = -(psi[s0 + full - 1] - psi[s0]) / (full - 1)
    dt = (times[s0 + full - 1] - times[s0]) / (full - 1)
    time_tol = _WRITE_TIME_TOLERANCE * dt + 8 * np.finfo(recording.times.dtype).eps * np.max(
        np.abs(times)
    )
    for s, c in zip(starts, counts, strict=True):
        k = np.arange(c)
        angle_error = np.abs(-psi[s : s + c] - (-psi[s] + k * increment))
        if np.max(angle_error) > _WRITE_ANGLE_TOLERANCE:
            bad = s + int(np.argmax(angle_error))
            raise ValueError(
                f"recording.scan_angle: step {bad} is {angle_error.max():.3g} rad off the even "
                f"spacing of its revolution (from step {s}); a LaserScan needs evenly spaced "
                "angles"
            )
        time_error = np.abs(times[s : s + c] - (times[s] + k * dt))
        if np.max(time_error) > time_tol:
            bad = s + int(np.argmax(time_error))
            raise ValueError(
                f"recording.times: step {bad} is {time_error.max():.3g} s off the even spacing "
                f"of its revolution (from step {s}); a LaserScan needs evenly spaced readings"
            )
    return _ScanPlan(starts=starts, counts=counts, angle_increment=increment, time_increment=dt)


def _stamps_ns(recording: Recording) -> np.ndarray:
    origin = recording.metadata.get("ros_time_origin_ns", 0)
    if isinstance(origin, bool) or not isinstance(origin, int):
        origin = 0
    stamps = origin + np.round(recording.times.astype(np.float64) * NS_PER_S).astype(np.int64)
    if stamps[0] < 0:
        raise ValueError(
            f"recording.times: times[0] = {recording.times[0]} s gives a negative ROS stamp"
        )
    if stamps[-1] >= 2**31 * NS_PER_S:
        raise ValueError("recording.times: stamps beyond 2^31 s do not fit a ROS stamp")
    steps = np.diff(stamps)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0)) + 1
        raise ValueError(
            f"recording.times: steps {k - 1} and {k} are less than 1 ns apart; ROS stamps are "
            "whole nanoseconds"
        )
    return stamps


# The Hokuyo SCIP error codes are the distances 1-19 mm (0: no echo, a zero reading).
_HOKUYO_ERROR_CODES = 20


def _encode_no_returns(recording: Recording, no_return: str) -> np.ndarray:
    """The ranges to write, the no-returns (NaN) encoded as `write_bag`'s `no_return`."""
    ranges = np.array(recording.ranges, dtype=np.float64)
    missing = np.isnan(ranges) & recording.in_view
    if no_return == "nan":
        return ranges
    if no_return == "inf":
        ranges[missing] = np.inf
        return ranges
    if no_return == "hokuyo":
        top = (_HOKUYO_ERROR_CODES - 1) * 1e-3
        if not recording.scanner.r_min > top:
            raise ValueError(
                f"write_bag: no_return='hokuyo' writes error codes up to {top * 1e3:.0f} mm "
                f"below range_min, but the scanner's r_min is {recording.scanner.r_min} m"
            )
        codes = np.arange(np.count_nonzero(missing)) % _HOKUYO_ERROR_CODES
        ranges[missing] = np.where(codes == 0, np.nan, codes * 1e-3)
        return ranges
    raise ValueError(f"write_bag: no_return must be 'nan', 'inf' or 'hokuyo', got {no_return!r}")


def write_bag(
    path: str | Path,
    recording: Recording,
    *,
    format: Literal["ros1", "ros2-sqlite3", "ros2-mcap"] = "ros1",
    scan_topic: str = "/scan",
    sensor_pose_topic: str = "/sensor_pose",
    target_pose_topic: str = "/target_pose",
    laser_frame: str = "laser",
    world_frame: str = "world",
    no_return: Literal["nan", "inf", "hokuyo"] = "nan",
) -> Path:
    """Write a recording as a ROS bag: LaserScan per revolution, PoseStamped per step.

    Scans: the in-view steps of each revolution (n_scans steps from step 0) are one LaserScan
    (out-of-view steps are cropped),
    stamped with its first step's time, angle_min = -psi of that step, angle_increment =
    -(psi step), time_increment = the steps' spacing, scan_time = 1 / rev_per_s, range_min/max
    = the scanner's r_min/r_max, angle_max = angle_min +- 2 half_fov (the far edge of the field
    of view, within one increment of the last reading's angle). NaN ranges are written as NaN;
    finite ranges outside [r_min, r_max] read back as NaN. Every revolution must have the same
    number of in-view steps (the last may be cut short) at evenly spaced angles and times.

    Poses: one PoseStamped per step on `sensor_pose_topic` (pose of {A} in {F}) and, when the
    recording has a ground-truth target pose, on `target_pose_topic`. Stamps are the step
    times in whole nanoseconds, offset by metadata["ros_time_origin_ns"] when present (so a
    bag read by `read_bag` is written back with its original stamps). Target size, metadata
    and the scanner's pan fields are not stored (no standard message carries them).

    The bag is written beside `path` and renamed into place, so a failure leaves no partial
    bag. An existing bag at `path` is replaced.

    Args:
        path: output: a ROS 1 `.bag` file, or a ROS 2 bag folder.
        recording: the recording.
        format: "ros1", "ros2-sqlite3" or "ros2-mcap".
        scan_topic, sensor_pose_topic, target_pose_topic: topic names.
        laser_frame: frame_id of the scans ({A}).
        world_frame: frame_id of the poses ({F}).
        no_return: how the recording's no-returns (NaN ranges) are written: "nan"; "inf"
            (+inf, REP 117's ROS 2 convention); "hokuyo" (the ROS 1 Hokuyo driver's: the j-th
            no-return of the recording, in step order, becomes the SCIP error code j mod 20 in
            mm, a range below `range_min`, where the code 0, a zero reading, is NaN; needs
            r_min > 19 mm). All read back as NaN.

    Returns:
        The path written.
    """
    path = Path(path)
    if format not in FORMATS:
        raise ValueError(f"write_bag: format must be one of {FORMATS}, got {format!r}")
    if format == "ros1" and path.suffix != ".bag":
        raise ValueError(f"{path}: a ROS 1 bag must have the suffix '.bag'")
    if not isinstance(recording, Recording):
        raise ValueError(f"write_bag: expected a Recording, got {type(recording).__name__}")
    topics = [scan_topic, sensor_pose_topic] + (
        [target_pose_topic] if recording.target_pose is not None else []
    )
    if len(set(topics)) != len(topics):
        raise ValueError(f"write_bag: topic names must differ, got {topics}")
    plan = _scan_plan(recording)
    stamps = _stamps_ns(recording)
    config = recording.scanner
    ranges = _encode_no_returns(recording, no_return)
    sign = 1.0 if plan.angle_increment > 0 else -1.0
    psi = recording.scan_angle.astype(np.float64)

    events: list[tuple[int, int, int, str, Callable]] = []

    def scan_event(i: int, start: int, count: int):
        def build(writer: _Writer):
            angle_min = -psi[start]
            return _laser_scan_msg(
                writer.typestore,
                writer.ros1,
                stamp_ns=int(stamps[start]),
                frame_id=laser_frame,
                seq=writer.next_seq(scan_topic),
                angle_min=angle_min,
                angle_max=angle_min + sign * 2.0 * config.half_fov,
                angle_increment=plan.angle_increment,
                time_increment=plan.time_increment,
                scan_time=1.0 / config.rev_per_s,
                range_min=config.r_min,
                range_max=config.r_max,
                ranges=ranges[start : start + count],
            )

        return (int(stamps[start]), 2, i, scan_topic, build)

    def pose_event(topic: str, order: int, k: int, position, quaternion):
        def build(writer: _Writer):
            return _pose_msg(
                writer.typestore,
                writer.ros1,
                stamp_ns=int(stamps[k]),
                frame_id=world_frame,
                seq=writer.next_seq(topic),
                position=position,
                quaternion_wxyz=quaternion,
            )

        return (int(stamps[k]), order, k, topic, build)

    for i, (start, count) in enumerate(zip(plan.starts, plan.counts, strict=True)):
        events.append(scan_event(i, start, count))
    sensor_q = recording.sensor_quaternion.astype(np.float64)
    sensor_q = sensor_q / np.linalg.norm(sensor_q, axis=-1, keepdims=True)
    for k in range(recording.n_steps):
        events.append(
            pose_event(sensor_pose_topic, 0, k, recording.sensor_position[k], sensor_q[k])
        )
    if recording.target_pose is not None:
        target_q = matrix_to_quaternion(recording.target_pose[:, :3, :3])
        target_p = recording.target_pose[:, :3, 3].astype(np.float64)
        for k in range(recording.n_steps):
            events.append(pose_event(target_pose_topic, 1, k, target_p[k], target_q[k]))
    events.sort(key=lambda event: event[:3])

    with _atomic_bag(path, format) as writer:
        for stamp, _, _, topic, build in events:
            writer.write(topic, stamp, build(writer))
    return path
