"""ROS bags in and out: `sensor_msgs/LaserScan` + `geometry_msgs/PoseStamped` <-> `Recording`.

Reads and writes ROS 1 `.bag` files and ROS 2 bags (sqlite3 or mcap storage) through the
`rosbags` library, which needs no ROS installation. Frames: {F} inertial (the pose messages'
`header.frame_id`, "world" when written here), {A} sensor (the scan's `header.frame_id`, the
laser frame), {B} target.

Conventions (both directions):

- A `LaserScan` message is one mirror revolution. Reading k (0-based) of a scan was taken at
  `header.stamp + k time_increment` along the ROS angle `a_k = angle_min + k angle_increment`,
  counter-clockwise about z of the laser frame, i.e. the direction (cos a, sin a, 0). jaxscan's
  scan angle psi runs the other way, (cos psi, -sin psi, 0), so **psi = -a**. The ROS laser
  frame is {A}: x forward, z up.
- No return: NaN, +inf, -inf, and values below `range_min` or above `range_max` all read as NaN
  (REP 117 uses all of these; the ROS 1 Hokuyo driver writes NaN for a zero reading and the
  SCIP error codes 1-19 mm as ranges below `range_min`). `read_bag` counts them by reason in
  metadata["no_return"]. jaxscan writes NaN; `write_bag(no_return="inf")` writes REP 117's
  +inf, `no_return="hokuyo"` the Hokuyo driver's NaN and error codes.
- Intensities: read and checked (none, or one per reading), not used (the observer needs the
  ranges only); metadata["intensities"] says whether the scans had them.
- Angles: a scan's `angle_max` must be within 1.5 increments of its last reading's angle
  `angle_min + (n - 1) angle_increment`, and its n readings must fit in one revolution.
- The sensor pose topic carries the pose of the laser frame {A} in {F}; the target pose topic
  the pose of {B} in {F}. ROS quaternions are (x, y, z, w); jaxscan's are (w, x, y, z).

Reading a bag (`read_bag`) builds the recording's mirror grid: every scan becomes n_scans
consecutive steps, its readings first (in view) and then the rest of the revolution (out of
view, NaN), so that steps k and k - n_scans are the same mirror position one revolution apart,
as in the simulation. Poses are interpolated to every step's time (linear position, slerp
orientation).

Writing (`write_bag`) is the inverse: one `LaserScan` per revolution holding only the in-view
steps (cropped to the field of view, as real drivers publish), and one `PoseStamped` per step
for the sensor (and the target, when the recording has its ground truth), so that a recording
survives write -> read within float32 precision (LaserScan fields are float32).

This module reads (`read_bag`) and is the package's bag interface: `write_bag` is
`jaxscan.rosbag_write`'s, re-exported here. The format names, message types and quaternion
math both directions share are in `jaxscan.rosbag_messages`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

import numpy as np

from jaxscan.io import Recording
from jaxscan.rosbag_messages import (
    FORMATS,
    LASER_SCAN,
    NS_PER_S,
    POSE_STAMPED,
    quaternion_to_matrix,
    slerp_between,
)
from jaxscan.rosbag_write import write_bag
from jaxscan.scanner import ScannerConfig

__all__ = ["FORMATS", "LASER_SCAN", "POSE_STAMPED", "read_bag", "write_bag"]

# Rays this close outside the span of the pose stamps still count as inside (stamps are whole
# nanoseconds, so times recomputed from stamp + k time_increment can overshoot by rounding).
_POSE_SPAN_TOLERANCE_S = 1e-6
# Scan fields that must agree between the messages of a topic (relative tolerance).
_CONSISTENT_FIELDS = (
    "angle_min",
    "angle_increment",
    "time_increment",
    "scan_time",
    "range_min",
    "range_max",
)
_CONSISTENCY_RTOL = 1e-6
# A scan's angle_max may lie this many angle increments from its last reading's angle (drivers
# put it at the last reading or one increment beyond).
_ANGLE_MAX_TOLERANCE = 1.5
# The no-return reasons `read_bag` counts (metadata["no_return"]), in the order they are
# tested: a reading is counted under its first reason.
NO_RETURN_REASONS = ("nan", "pos_inf", "neg_inf", "below_range_min", "above_range_max")


class _BagContentError(ValueError):
    """A validation error raised while a bag is open (not to be re-wrapped as 'cannot read')."""


# --------------------------------------------------------------------------- reading


def _scan_fields(msg) -> tuple:
    stamp = msg.header.stamp
    return (
        int(stamp.sec) * NS_PER_S + int(stamp.nanosec),
        float(msg.angle_min),
        float(msg.angle_max),
        float(msg.angle_increment),
        float(msg.time_increment),
        float(msg.scan_time),
        float(msg.range_min),
        float(msg.range_max),
        np.array(msg.ranges, dtype=np.float32),
        str(msg.header.frame_id),
        len(msg.intensities),
    )


def _pose_fields(msg) -> tuple:
    stamp = msg.header.stamp
    p, q = msg.pose.position, msg.pose.orientation
    return (
        int(stamp.sec) * NS_PER_S + int(stamp.nanosec),
        (float(p.x), float(p.y), float(p.z)),
        (float(q.w), float(q.x), float(q.y), float(q.z)),
        str(msg.header.frame_id),
    )


def _bag_kind(path: Path) -> str:
    if path.is_dir():
        return "ros2"
    if path.suffix == ".bag":
        return "ros1"
    if path.suffix in (".db3", ".mcap"):
        return "ros2"
    raise ValueError(
        f"{path}: not a ROS bag: expected a ROS 1 '.bag' file, a ROS 2 bag folder, or a ROS 2 "
        "'.db3'/'.mcap' file"
    )


def _read_topics(
    path: Path, wanted: dict[str, tuple[str, bool]]
) -> tuple[dict[str, list[tuple]], dict[str, str]]:
    """Messages of the wanted topics {topic: (msgtype, required)}, as plain field tuples.

    Returns the messages per topic (bag order) and every topic present with its type.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise FileNotFoundError(f"{path}: no such ROS bag")
    kind = _bag_kind(path)
    extract = {LASER_SCAN: _scan_fields, POSE_STAMPED: _pose_fields}
    # The default type store serves only a bag without message definitions, which a ROS 1
    # bag always has (in its connection records); importing ROS 2's costs ~0.1 s.
    default_types = get_typestore(Stores.ROS2_HUMBLE) if kind == "ros2" else None
    try:
        with AnyReader([path], default_typestore=default_types) as reader:
            present: dict[str, str] = {}
            for connection in reader.connections:
                present.setdefault(connection.topic, connection.msgtype)
            listing = ", ".join(f"{t} ({m})" for t, m in sorted(present.items())) or "none"
            for topic, (msgtype, required) in wanted.items():
                if topic not in present:
                    if required:
                        raise _BagContentError(
                            f"{path}: topic {topic!r} not found; topics present: {listing}"
                            + _candidates(present, msgtype)
                        )
                    continue
                types = {c.msgtype for c in reader.connections if c.topic == topic}
                if types != {msgtype}:
                    raise _BagContentError(
                        f"{path}: topic {topic!r} has type {', '.join(sorted(types))}, "
                        f"expected {msgtype}"
                    )
            connections = [c for c in reader.connections if c.topic in wanted]
            messages: dict[str, list[tuple]] = {t: [] for t in wanted if t in present}
            for connection, _, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                messages[connection.topic].append(extract[connection.msgtype](msg))
    except _BagContentError:
        raise
    except Exception as error:  # noqa: BLE001 - rosbags, sqlite and mcap raise many types
        raise ValueError(
            f"{path}: cannot read ROS bag (corrupt or truncated?): {type(error).__name__}: {error}"
        ) from None
    return messages, present


def _candidates(present: dict[str, str], msgtype: str) -> str:
    """What to say about the topics of `msgtype` when the one asked for is not there."""
    same = sorted(topic for topic, kind in present.items() if kind == msgtype)
    name = "scan_topic (jaxscan replay --scan-topic)"
    if msgtype == POSE_STAMPED:
        name = "sensor_pose_topic (jaxscan replay --sensor-pose-topic)"
    if not same:
        return f"; the bag has no {msgtype} topic"
    return f"; {msgtype} topics: {', '.join(same)} (choose one with {name})"


@dataclasses.dataclass(frozen=True)
class _Scans:
    """The LaserScan messages of a topic as arrays (m messages)."""

    stamps_ns: np.ndarray  # (m,) int
    fields: dict[str, np.ndarray]  # angle_min, ..., range_max: (m,) float64
    ranges: list[np.ndarray]  # m arrays of float32 readings
    frame_id: str
    intensities: bool = False  # the scans carry intensities (one per reading)


def _scan_table(path: Path, topic: str, items: list[tuple]) -> _Scans:
    where = f"{path}: topic {topic!r}"
    if not items:
        raise ValueError(f"{where}: has no messages")
    names = (
        "angle_min",
        "angle_max",
        "angle_increment",
        "time_increment",
        "scan_time",
        "range_min",
        "range_max",
    )
    stamps = np.array([item[0] for item in items], dtype=np.int64)
    fields = {
        name: np.array([item[1 + i] for item in items], dtype=np.float64)
        for i, name in enumerate(names)
    }
    ranges = [item[8] for item in items]
    _check_stamps(where, stamps)
    for name in (
        "angle_min",
        "angle_max",
        "angle_increment",
        "time_increment",
        "scan_time",
        "range_min",
    ):
        bad = ~np.isfinite(fields[name])
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(f"{where}: message {i}: {name} = {fields[name][i]} is not finite")
    if np.isnan(fields["range_max"]).any():
        i = int(np.argmax(np.isnan(fields["range_max"])))
        raise ValueError(f"{where}: message {i}: range_max is NaN")
    for name in _CONSISTENT_FIELDS:
        values = fields[name]
        ref = values[0]
        off = ~np.isclose(values, ref, rtol=_CONSISTENCY_RTOL, atol=0.0) & (values != ref)
        if np.any(off):
            i = int(np.argmax(off))
            raise ValueError(
                f"{where}: message {i}: {name} = {values[i]} differs from message 0's {ref}; "
                "all scans of a recording must share one scanner configuration"
            )
    if fields["angle_increment"][0] == 0:
        raise ValueError(f"{where}: message 0: angle_increment is 0")
    if fields["time_increment"][0] < 0 or fields["scan_time"][0] < 0:
        name = "time_increment" if fields["time_increment"][0] < 0 else "scan_time"
        raise ValueError(f"{where}: message 0: {name} = {fields[name][0]} is negative")
    if fields["range_min"][0] < 0 or not fields["range_max"][0] > fields["range_min"][0]:
        raise ValueError(
            f"{where}: message 0: range_min = {fields['range_min'][0]}, range_max = "
            f"{fields['range_max'][0]}; need 0 <= range_min < range_max"
        )
    count = len(ranges[0])
    if count < 2:
        raise ValueError(f"{where}: message 0: ranges has {count} readings; need at least 2")
    for i, readings in enumerate(ranges):
        short_last = i == len(ranges) - 1 and 1 <= len(readings) < count
        if len(readings) != count and not short_last:
            raise ValueError(
                f"{where}: message {i}: ranges has {len(readings)} readings, message 0 has "
                f"{count}; only the last scan of a recording may be shorter"
            )
        n_intensities = items[i][10]
        if n_intensities not in (0, len(readings)):
            raise ValueError(
                f"{where}: message {i}: intensities has {n_intensities} values for "
                f"{len(readings)} ranges; LaserScan needs none or one per reading"
            )
    _check_angles(where, fields, ranges)
    return _Scans(
        stamps_ns=stamps,
        fields=fields,
        ranges=ranges,
        frame_id=items[0][9],
        intensities=any(item[10] for item in items),
    )


def _check_angles(where: str, fields: dict[str, np.ndarray], ranges: list[np.ndarray]) -> None:
    """angle_max within `_ANGLE_MAX_TOLERANCE` increments of the last reading's angle (for
    every full-length scan), and the readings within one revolution."""
    count = len(ranges[0])
    increment = fields["angle_increment"][0]
    if (count - 1) * abs(increment) > 2.0 * math.pi * (1.0 + 1e-6):
        raise ValueError(
            f"{where}: message 0: {count} readings at angle_increment = {increment:.9g} rad span "
            f"{math.degrees((count - 1) * abs(increment)):.6g} deg, more than one revolution; "
            "inconsistent angles"
        )
    for i, readings in enumerate(ranges):
        if len(readings) != count:
            continue  # the cut-short last scan keeps the full scan's angle_max
        last = fields["angle_min"][i] + (count - 1) * fields["angle_increment"][i]
        off = abs(fields["angle_max"][i] - last)
        # float32 fields: a few ulps of the angles on top of the increments allowed.
        allowed = _ANGLE_MAX_TOLERANCE * abs(increment) + 1e-5 * (1.0 + abs(last))
        if off > allowed:
            raise ValueError(
                f"{where}: message {i}: angle_max = {fields['angle_max'][i]:.9g} rad, but its "
                f"{count} readings end at angle_min + {count - 1} x angle_increment = "
                f"{last:.9g} rad ({off / abs(increment):.3g} increments apart, at most "
                f"{_ANGLE_MAX_TOLERANCE:g} allowed); inconsistent angles"
            )


def _check_stamps(where: str, stamps: np.ndarray) -> None:
    steps = np.diff(stamps)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise ValueError(
            f"{where}: message {i}: header.stamp = {stamps[i] / NS_PER_S:.9f} s is not after "
            f"message {i - 1}'s {stamps[i - 1] / NS_PER_S:.9f} s; stamps must increase strictly"
        )


def _scanner_config(where: str, scans: _Scans) -> tuple[ScannerConfig, float]:
    """The ScannerConfig implied by the scans, and the time between readings in s."""
    f = {name: values[0] for name, values in scans.fields.items()}
    count = len(scans.ranges[0])
    n_scans = max(round(2.0 * math.pi / abs(f["angle_increment"])), count)
    if f["scan_time"] > 0:
        period = f["scan_time"]
    elif f["time_increment"] > 0:
        period = f["time_increment"] * n_scans
    elif scans.stamps_ns.size >= 2:
        period = float(np.median(np.diff(scans.stamps_ns))) / NS_PER_S
    else:
        raise ValueError(
            f"{where}: message 0: time_increment and scan_time are both 0 and there is only "
            "one scan, so the timing of the readings is unknown"
        )
    time_increment = f["time_increment"] if f["time_increment"] > 0 else period / n_scans
    # Half the field of view, put on the mirror grid so that exactly `count` positions are in
    # view (ScannerConfig.in_view_per_rev == count): drivers set angle_max either to the last
    # reading's angle or one increment beyond it, and float32 rounding does the rest.
    grid = math.pi / n_scans
    half_fov = min(
        max(0.5 * abs(f["angle_max"] - f["angle_min"]), (count - 1) * grid), (count - 1e-6) * grid
    )
    try:
        config = ScannerConfig(
            half_fov=half_fov,
            n_scans=n_scans,
            rev_per_s=1.0 / period,
            r_min=f["range_min"],
            r_max=f["range_max"],
            pan_half_angle=0.0,
            sweep_time=1.0,
        )
    except ValueError as error:
        raise ValueError(f"{where}: message 0: {error}") from None
    return config, time_increment


def _scan_steps(where: str, scans: _Scans, config: ScannerConfig, time_increment: float):
    """The step grid: times (s, from the first stamp), psi, in_view, ranges, and gap count."""
    n_scans = config.n_scans
    count = len(scans.ranges[0])
    period = 1.0 / config.rev_per_s
    f = scans.fields
    starts = (scans.stamps_ns - scans.stamps_ns[0]) / NS_PER_S
    times, psi, view, ranges = [], [], [], []
    missing = 0
    counts = dict.fromkeys(NO_RETURN_REASONS, 0)
    for i, readings in enumerate(scans.ranges):
        n_read = len(readings)
        ray_times = starts[i] + np.arange(n_read) * time_increment
        if i + 1 < len(scans.ranges):
            following = starts[i + 1]
            if following <= ray_times[-1]:
                raise ValueError(
                    f"{where}: message {i + 1}: header.stamp is {following - starts[i]:.9g} s "
                    f"after message {i}'s, before that scan's last reading "
                    f"({n_read - 1} x time_increment = {ray_times[-1] - starts[i]:.9g} s)"
                )
            # A gap of several revolutions (dropped messages) keeps the mirror grid: empty
            # revolutions are inserted, in view but without measurements, each taking an
            # equal share of the gap.
            gap = following - starts[i]
            revolutions = max(1, round(gap / period))
            while revolutions > 1 and ray_times[-1] >= starts[i] + gap / revolutions:
                revolutions -= 1
            missing += revolutions - 1
            n_total = revolutions * n_scans
            length = gap / revolutions
            end = starts[i] + length
            fill = np.arange(1, n_scans - n_read + 1) / (n_scans - n_read + 1)
            tail = ray_times[-1] + (end - ray_times[-1]) * fill
            later = end + length * np.arange((revolutions - 1) * n_scans) / n_scans
            rest = np.concatenate([tail, later])
        else:
            n_total = n_scans
            rest = ray_times[-1] + np.arange(1, n_total - n_read + 1) * time_increment
        times.append(np.concatenate([ray_times, rest]))
        j = np.arange(n_total) % n_scans
        psi.append(-(f["angle_min"][i] + j * f["angle_increment"][i]))
        in_view = j < count
        in_view[n_read:n_scans] = False
        view.append(in_view)
        r = readings.astype(np.float64)
        valid = np.isfinite(r) & (r >= f["range_min"][i]) & (r <= f["range_max"][i])
        for reason, count_ in _no_return_reasons(r, f["range_min"][i], f["range_max"][i]):
            counts[reason] += count_
        step_ranges = np.full(n_total, np.nan)
        step_ranges[:n_read] = np.where(valid, r, np.nan)
        ranges.append(step_ranges)
    return (
        np.concatenate(times),
        np.concatenate(psi),
        np.concatenate(view),
        np.concatenate(ranges),
        missing,
        counts,
    )


def _no_return_reasons(readings: np.ndarray, range_min: float, range_max: float):
    """(reason, count) of the readings that are no return, each under its first reason of
    `NO_RETURN_REASONS`."""
    finite = np.isfinite(readings)
    yield "nan", int(np.count_nonzero(np.isnan(readings)))
    yield "pos_inf", int(np.count_nonzero(readings == np.inf))
    yield "neg_inf", int(np.count_nonzero(readings == -np.inf))
    yield "below_range_min", int(np.count_nonzero(finite & (readings < range_min)))
    yield "above_range_max", int(np.count_nonzero(finite & (readings > range_max)))


@dataclasses.dataclass(frozen=True)
class _Poses:
    stamps_ns: np.ndarray  # (m,) int
    position: np.ndarray  # (m, 3) m
    quaternion: np.ndarray  # (m, 4) unit (w, x, y, z)
    frame_id: str = ""  # header.frame_id of the first message


def _pose_table(path: Path, topic: str, items: list[tuple]) -> _Poses:
    where = f"{path}: topic {topic!r}"
    if not items:
        raise ValueError(f"{where}: has no messages")
    stamps = np.array([item[0] for item in items], dtype=np.int64)
    position = np.array([item[1] for item in items], dtype=np.float64)
    quaternion = np.array([item[2] for item in items], dtype=np.float64)
    for name, values in (("pose.position", position), ("pose.orientation", quaternion)):
        bad = ~np.all(np.isfinite(values), axis=-1)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(f"{where}: message {i}: {name} is not finite ({values[i]})")
    norm = np.linalg.norm(quaternion, axis=-1)
    if np.any(norm < 1e-9):
        i = int(np.argmax(norm < 1e-9))
        raise ValueError(f"{where}: message {i}: pose.orientation is the zero quaternion")
    _check_stamps(where, stamps)
    return _Poses(
        stamps_ns=stamps,
        position=position,
        quaternion=quaternion / norm[:, None],
        frame_id=items[0][3],
    )


def _interpolate_poses(
    where: str,
    poses: _Poses,
    origin_ns: int,
    times: np.ndarray,
    in_view: np.ndarray,
    outside: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose at each time: linear position and slerp between the neighbouring stamps.

    Times outside the stamps' span are clamped to the nearest end pose; an in-view step there
    raises unless `outside` is "clamp". A single pose message is a fixed pose for all times.
    """
    n = times.size
    if poses.stamps_ns.size == 1:
        return (
            np.broadcast_to(poses.position, (n, 3)).copy(),
            np.broadcast_to(poses.quaternion, (n, 4)).copy(),
        )
    stamps = (poses.stamps_ns - origin_ns) / NS_PER_S
    tol = _POSE_SPAN_TOLERANCE_S
    beyond = ((times < stamps[0] - tol) | (times > stamps[-1] + tol)) & in_view
    if outside == "raise" and np.any(beyond):
        k = int(np.argmax(beyond))
        raise ValueError(
            f"{where}: step {k} (a reading at t = {times[k]:.9f} s after the first scan) lies "
            f"outside the span of the pose stamps [{stamps[0]:.9f}, {stamps[-1]:.9f}] s; record "
            "poses over the whole scan, or read with pose_outside='clamp'"
        )
    index = np.clip(np.searchsorted(stamps, times, side="right") - 1, 0, stamps.size - 2)
    t0, t1 = stamps[index], stamps[index + 1]
    u = np.clip((times - t0) / (t1 - t0), 0.0, 1.0)
    p0, p1 = poses.position[index], poses.position[index + 1]
    position = p0 + u[:, None] * (p1 - p0)
    quaternion = slerp_between(poses.quaternion, index, u)
    return position, quaternion


def read_bag(
    path: str | Path,
    *,
    scan_topic: str = "/scan",
    sensor_pose_topic: str = "/sensor_pose",
    target_pose_topic: str | None = "/target_pose",
    target_size: float | None = None,
    pose_outside: Literal["raise", "clamp"] = "raise",
) -> Recording:
    """Read a ROS 1 or ROS 2 bag into a `Recording` (conventions in the module docstring).

    Steps: every `LaserScan` on `scan_topic` gives n_scans steps (one mirror revolution): its
    readings (in view) at times stamp + k time_increment and angles psi = -(angle_min +
    k angle_increment), then the rest of the revolution (out of view, NaN), spread evenly up to
    the next scan's stamp. When the next stamp is several revolutions later (dropped
    messages), empty revolutions are inserted (in view, NaN). Times are in s from the first
    scan's stamp (kept as metadata["ros_time_origin_ns"]).

    Scanner configuration, from the first scan (all scans must agree on angle_min,
    angle_increment, time_increment, scan_time, range_min and range_max, and have the same
    number of readings, except that the last may have fewer):
    n_scans = max(round(2 pi / |angle_increment|), readings per scan); half_fov =
    |angle_max - angle_min| / 2, moved onto the mirror grid so that exactly the readings are in
    view; rev_per_s = 1 / scan_time, else 1 / (time_increment n_scans), else from the median
    stamp spacing (a time_increment of 0 is then taken as 1 / (rev_per_s n_scans));
    r_min, r_max = range_min, range_max. The pan of a real recording is unknown: pan_half_angle
    = 0 and sweep_time = 1 s are placeholders; the per-step poses are what counts.

    Poses: the sensor pose (required) and target pose (optional: used when the topic is in
    the bag) are interpolated to every step's time, linearly in position and by slerp in
    orientation, between the neighbouring stamps. A single message is a fixed pose. A reading
    outside the span of the pose stamps (beyond 1 us) raises `ValueError`, unless
    `pose_outside="clamp"`, which holds the first/last pose; steps out of view (the rest of the
    last revolution) are always clamped.

    Args:
        path: a ROS 1 `.bag` file, a ROS 2 bag folder, or a ROS 2 `.db3`/`.mcap` file.
        scan_topic: `sensor_msgs/msg/LaserScan` topic.
        sensor_pose_topic: `geometry_msgs/msg/PoseStamped` topic, pose of {A} in {F}.
        target_pose_topic: `geometry_msgs/msg/PoseStamped` topic, pose of {B} in {F}, or None
            to ignore it.
        target_size: the target's true size in m, if known (LaserScan cannot carry it).
        pose_outside: "raise" or "clamp", see above.

    Returns:
        The validated Recording (float64), with the bag, topics, frames ("laser_frame": the
        scans' header.frame_id, "pose_frame": the sensor poses'), time origin and, as
        "no_return", the messages' readings taken as no return: "readings" (all readings),
        "total" and one count per reason of `NO_RETURN_REASONS` ("nan", "pos_inf",
        "neg_inf", "below_range_min", "above_range_max"), in its metadata.

    Raises:
        FileNotFoundError: no such path.
        ValueError: naming the file, topic, message and field: unreadable/corrupt bag, missing
            topic (with the topics present), wrong message type, non-monotonic stamps, NaN or
            zero poses, inconsistent scans or angles (angle_max off the readings' span, more
            than a revolution of readings), intensities neither empty nor one per reading,
            target and sensor poses in different frames, readings outside the pose span.
    """
    path = Path(path)
    if pose_outside not in ("raise", "clamp"):
        raise ValueError(f"read_bag: pose_outside must be 'raise' or 'clamp', got {pose_outside!r}")
    wanted = {scan_topic: (LASER_SCAN, True), sensor_pose_topic: (POSE_STAMPED, True)}
    if target_pose_topic is not None:
        if target_pose_topic in wanted:
            raise ValueError(f"read_bag: target_pose_topic {target_pose_topic!r} is used twice")
        wanted[target_pose_topic] = (POSE_STAMPED, False)
    if len(wanted) < 2 + (target_pose_topic is not None):
        raise ValueError("read_bag: scan_topic and sensor_pose_topic must differ")
    messages, _ = _read_topics(path, wanted)

    scans = _scan_table(path, scan_topic, messages[scan_topic])
    where = f"{path}: topic {scan_topic!r}"
    config, time_increment = _scanner_config(where, scans)
    times, psi, in_view, ranges, missing, no_return = _scan_steps(
        where, scans, config, time_increment
    )
    origin = int(scans.stamps_ns[0])

    sensor = _pose_table(path, sensor_pose_topic, messages[sensor_pose_topic])
    position, quaternion = _interpolate_poses(
        f"{path}: topic {sensor_pose_topic!r}", sensor, origin, times, in_view, pose_outside
    )
    target_pose = None
    # An optional topic without messages (advertised, never published) counts as absent.
    has_target = target_pose_topic is not None and bool(messages.get(target_pose_topic))
    if has_target:
        target = _pose_table(path, target_pose_topic, messages[target_pose_topic])
        if target.frame_id != sensor.frame_id:
            raise ValueError(
                f"{path}: topic {target_pose_topic!r}: header.frame_id {target.frame_id!r} "
                f"differs from topic {sensor_pose_topic!r}'s {sensor.frame_id!r}; the target's "
                "and the sensor's poses must be in one frame (no tf is read)"
            )
        t_position, t_quaternion = _interpolate_poses(
            f"{path}: topic {target_pose_topic!r}", target, origin, times, in_view, pose_outside
        )
        target_pose = np.zeros((times.size, 4, 4))
        target_pose[:, :3, :3] = quaternion_to_matrix(t_quaternion)
        target_pose[:, :3, 3] = t_position
        target_pose[:, 3, 3] = 1.0

    metadata = {
        "source": "rosbag",
        "bag": str(path),
        "scan_topic": scan_topic,
        "sensor_pose_topic": sensor_pose_topic,
        "target_pose_topic": target_pose_topic if has_target else None,
        "laser_frame": scans.frame_id,
        "pose_frame": sensor.frame_id,
        "ros_time_origin_ns": origin,
        "n_scan_messages": len(scans.ranges),
        "missing_revolutions": missing,
        # Readings of the messages taken as no return, by reason (module docstring).
        "no_return": {
            "readings": int(sum(len(r) for r in scans.ranges)),
            "total": int(sum(no_return.values())),
            **no_return,
        },
        "intensities": scans.intensities,
        "pan": "unknown: scanner.pan_half_angle and sweep_time are placeholders",
    }
    try:
        return Recording(
            scanner=config,
            times=times,
            ranges=ranges,
            scan_angle=psi,
            in_view=in_view,
            sensor_position=position,
            sensor_quaternion=quaternion,
            target_pose=target_pose,
            target_size=target_size,
            metadata=metadata,
        )
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
