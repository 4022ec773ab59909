"""Tests of ROS bag reading and writing (`jaxscan.rosbag`) in the three storage formats."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import io, lie, rosbag, rosbag_messages, rosbag_write, scanner

FORMATS = rosbag.FORMATS
NS = 1_000_000_000

CONFIG = scanner.hokuyo_ubg04lx(
    n_scans=32, rev_per_s=10.0, half_fov=2.2, sweep_time=0.25, r_max=3.0
)
N = 150  # 4 revolutions and a cut-short fifth (22 of its 23 in-view steps)


def bag_path(tmp_path, fmt, name="run"):
    return tmp_path / (f"{name}.bag" if fmt == "ros1" else name)


def simulated(dtype=np.float64) -> io.Recording:
    rng = np.random.default_rng(1)
    steps = np.arange(N)
    view = np.asarray(scanner.in_view(CONFIG, steps))
    ranges = np.where(view, rng.uniform(0.2, 2.9, N), np.nan).astype(dtype)
    ranges[[3, 40, 41]] = np.nan
    rotvec = np.outer(steps * 0.01, [0.1, 0.2, 0.3])
    position = np.outer(steps * 1e-3, [1.0, 0.0, 0.0]) + [0.5, 0.0, 0.0]
    target_pose = np.asarray(lie.make_pose(lie.so3_exp(rotvec), position), dtype=dtype)
    return io.recording_from_scanner(CONFIG, ranges, target_pose=target_pose, target_size=0.1)


def same_rotation(q0, q1, atol):
    # q and -q are the same rotation.
    dots = np.abs(np.sum(np.asarray(q0) * np.asarray(q1), axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=atol)


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip(tmp_path, fmt):
    recording = simulated()
    path = rosbag.write_bag(bag_path(tmp_path, fmt), recording, format=fmt)
    back = rosbag.read_bag(path, target_size=0.1)

    # The read grid is whole revolutions: the cut-short last one is completed out of view.
    assert back.n_steps == 5 * CONFIG.n_scans
    extra = slice(N, None)
    assert not back.in_view[extra].any() and np.isnan(back.ranges[extra]).all()
    c0, c1 = recording.scanner, back.scanner
    assert c1.n_scans == c0.n_scans and c1.in_view_per_rev == c0.in_view_per_rev
    for name in ("half_fov", "rev_per_s", "r_min", "r_max"):
        assert math.isclose(getattr(c1, name), getattr(c0, name), rel_tol=1e-6), name

    head = slice(0, N)
    np.testing.assert_allclose(back.times[head], recording.times, rtol=0, atol=2e-9)
    np.testing.assert_allclose(back.scan_angle[head], recording.scan_angle, rtol=0, atol=1e-6)
    assert np.array_equal(back.in_view[head], recording.in_view)
    assert np.array_equal(np.isnan(back.ranges[head]), np.isnan(recording.ranges))
    np.testing.assert_allclose(back.ranges[head], recording.ranges, rtol=1e-7)
    np.testing.assert_allclose(back.sensor_position[head], recording.sensor_position, atol=1e-12)
    same_rotation(back.sensor_quaternion[head], recording.sensor_quaternion, atol=1e-12)
    np.testing.assert_allclose(back.target_pose[head], recording.target_pose, atol=1e-8)
    assert back.target_size == 0.1
    assert back.metadata["scan_topic"] == "/scan"
    assert back.metadata["target_pose_topic"] == "/target_pose"
    assert back.metadata["missing_revolutions"] == 0

    # Rays agree too, and a second write -> read changes nothing beyond float32 rounding.
    o0, d0, _ = io.recording_rays(recording)
    o1, d1, _ = io.recording_rays(back)
    np.testing.assert_allclose(d1[head], d0, atol=1e-6)
    again = rosbag.read_bag(
        rosbag.write_bag(bag_path(tmp_path, fmt, "again"), back, format=fmt), target_size=0.1
    )
    np.testing.assert_allclose(again.times, back.times, rtol=0, atol=2e-9)
    np.testing.assert_allclose(again.ranges, back.ranges, rtol=1e-7)
    assert again.scanner == back.scanner


def test_round_trip_full_circle_scanner(tmp_path):
    # Every mirror position in view: one LaserScan per revolution still.
    config = scanner.hokuyo_ubg04lx(n_scans=24, rev_per_s=5.0, half_fov=math.pi)
    assert config.in_view_per_rev == 24
    ranges = np.random.default_rng(2).uniform(0.1, 5.0, 60)
    recording = io.recording_from_scanner(config, ranges)
    back = rosbag.read_bag(rosbag.write_bag(tmp_path / "full.bag", recording))
    assert back.scanner.n_scans == 24 and back.scanner.in_view_per_rev == 24
    assert back.metadata["n_scan_messages"] == 3 and back.n_steps == 72
    np.testing.assert_allclose(back.ranges[:60], ranges, rtol=1e-7)
    # time_increment is float32: 1/120 s is off by 5e-8 relative, 1e-8 s after 24 readings.
    np.testing.assert_allclose(back.times[:60], recording.times, rtol=0, atol=3e-8)


def test_round_trip_float32_and_stamp_origin(tmp_path):
    recording = simulated(np.float32)
    bag = rosbag.write_bag(tmp_path / "f32.bag", recording)
    back = rosbag.read_bag(bag, target_pose_topic=None)
    assert back.target_pose is None and back.target_size is None
    np.testing.assert_allclose(back.times[:N], recording.times, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.ranges[:N], recording.ranges, rtol=1e-7)

    # A recording read from a bag keeps the bag's time origin: written back, the stamps are
    # the original ones.
    shifted = io.Recording(**{**vars(back), "metadata": {"ros_time_origin_ns": 1_700_000_000 * NS}})
    bag2 = rosbag.write_bag(tmp_path / "shifted.bag", shifted)
    back2 = rosbag.read_bag(bag2)
    assert back2.metadata["ros_time_origin_ns"] == 1_700_000_000 * NS
    np.testing.assert_allclose(back2.times, back.times, rtol=0, atol=2e-9)


# --------------------------------------------------------------------------- hand-made bags


def scan(stamp_ns, ranges, **fields):
    out = dict(
        stamp_ns=stamp_ns,
        angle_min=-1.0,
        angle_increment=0.25,
        time_increment=1e-3,
        scan_time=0.04,
        range_min=0.05,
        range_max=4.0,
        ranges=np.asarray(ranges, dtype=np.float32),
    )
    out.update(fields)
    out.setdefault("angle_max", out["angle_min"] + (len(ranges) - 1) * out["angle_increment"])
    return out


def pose(stamp_ns, position=(0.0, 0.0, 0.0), quaternion=(1.0, 0.0, 0.0, 0.0)):
    return (stamp_ns, position, quaternion)


def write_raw(path, fmt, *, scans=(), poses=None):
    """A bag from message fields; bag timestamps follow list order, header stamps as given.

    scans: LaserScan fields (a list for "/scan", or {topic: list}); poses: {topic: list} of
    `pose` tuples, a fourth item the header.frame_id (default "world").
    """
    poses = poses or {}
    scans = scans if isinstance(scans, dict) else {"/scan": scans}
    with rosbag_write._atomic_bag(path, fmt) as writer:
        clock = 1
        for topic, items in scans.items():
            for fields in items:
                msg = rosbag_write._laser_scan_msg(
                    writer.typestore, writer.ros1, frame_id="laser", seq=clock, **fields
                )
                writer.write(topic, clock, msg)
                clock += 1
        for topic, items in poses.items():
            for stamp_ns, position, quaternion, *frame in items:
                msg = rosbag_write._pose_msg(
                    writer.typestore,
                    writer.ros1,
                    stamp_ns=stamp_ns,
                    frame_id=frame[0] if frame else "world",
                    seq=clock,
                    position=position,
                    quaternion_wxyz=quaternion,
                )
                writer.write(topic, clock, msg)
                clock += 1
    return path


SPAN = {"/sensor_pose": [pose(0), pose(NS)]}
T0 = 100_000_000  # 0.1 s


@pytest.mark.parametrize("fmt", FORMATS)
def test_no_return_conventions_angles_and_timing(tmp_path, fmt):
    ranges = [1.0, np.inf, np.nan, -np.inf, 0.01, 4.5, 0.05, 4.0, 2.5]
    path = write_raw(bag_path(tmp_path, fmt), fmt, scans=[scan(T0, ranges)], poses=SPAN)
    rec = rosbag.read_bag(path)
    k = np.arange(len(ranges))
    expected = np.array([1.0, np.nan, np.nan, np.nan, np.nan, np.nan, 0.05, 4.0, 2.5])
    readings = slice(0, len(ranges))
    np.testing.assert_array_equal(np.isnan(rec.ranges[readings]), np.isnan(expected))
    np.testing.assert_allclose(
        rec.ranges[readings], expected.astype(np.float32).astype(np.float64), rtol=0
    )
    # ROS angles are counter-clockwise: psi = -(angle_min + k angle_increment).
    np.testing.assert_allclose(rec.scan_angle[readings], -(-1.0 + 0.25 * k), atol=1e-7)
    np.testing.assert_allclose(
        rec.times[readings], k * np.float64(np.float32(1e-3)), rtol=0, atol=1e-12
    )
    assert rec.metadata["ros_time_origin_ns"] == T0
    # Each no-return counted under its reason (range_min 0.05, range_max 4.0: both included).
    assert rec.metadata["no_return"] == {
        "readings": 9,
        "total": 5,
        "nan": 1,
        "pos_inf": 1,
        "neg_inf": 1,
        "below_range_min": 1,
        "above_range_max": 1,
    }
    assert rec.metadata["laser_frame"] == "laser" and rec.metadata["pose_frame"] == "world"
    assert rec.metadata["intensities"] is False
    config = rec.scanner
    assert config.n_scans == round(2 * math.pi / 0.25) == 25
    assert config.in_view_per_rev == len(ranges)
    assert math.isclose(config.rev_per_s, 1 / 0.04, rel_tol=1e-6)
    assert math.isclose(config.r_min, 0.05, rel_tol=1e-7)
    assert config.pan_half_angle == 0.0
    assert rec.n_steps == 25 and not rec.in_view[len(ranges) :].any()
    # Sensor at the identity pose: ray k points at ROS angle a = angle_min + k inc.
    _, directions, _ = io.recording_rays(rec)
    a = -1.0 + 0.25 * k
    np.testing.assert_allclose(
        directions[readings], np.stack([np.cos(a), np.sin(a), 0 * a], -1), atol=1e-6
    )


def rot_z(angle):
    return np.asarray(lie.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), angle))


def test_poses_are_interpolated_by_slerp(tmp_path):
    # Three stamps: rotations about z by 0 and 90 deg, then about x; rays every 50 ms.
    q0, q1 = rot_z(0.0), rot_z(math.pi / 2)
    q2 = np.asarray(lie.quat_multiply(q1, lie.axis_angle_to_quat(jnp.array([1.0, 0, 0]), 1.0)))
    p0, p1, p2 = np.zeros(3), np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, -1.0])
    stamps = [T0, T0 + NS, T0 + 2 * NS]
    items = [pose(s, p, q) for s, p, q in zip(stamps, (p0, p1, p2), (q0, q1, q2), strict=True)]
    ranges = np.ones(36)
    fields = dict(time_increment=0.05, scan_time=1.8, angle_increment=2 * math.pi / 36)
    path = write_raw(
        tmp_path / "interp.bag",
        "ros1",
        scans=[scan(T0, ranges, **fields)],
        poses={"/sensor_pose": items, "/target_pose": items},
    )
    rec = rosbag.read_bag(path, pose_outside="clamp")
    t = rec.times[:36]
    first = t <= 1.0
    u = t[first]
    np.testing.assert_allclose(rec.sensor_position[:36][first], np.outer(u, p1), atol=1e-9)
    same_rotation(
        rec.sensor_quaternion[:36][first], np.stack([rot_z(a) for a in u * math.pi / 2]), atol=1e-6
    )
    later = ~first
    u2 = t[later] - 1.0
    np.testing.assert_allclose(
        rec.sensor_position[:36][later], p1 + np.outer(u2, p2 - p1), atol=1e-9
    )
    expected = np.asarray(lie.slerp(q1, q2, jnp.asarray(u2)))
    same_rotation(rec.sensor_quaternion[:36][later], expected, atol=1e-9)
    # The target's pose is interpolated the same way and stored as a matrix.
    R = np.asarray(lie.quat_to_matrix(rec.sensor_quaternion))
    np.testing.assert_allclose(rec.target_pose[:, :3, :3], R, atol=1e-9)
    np.testing.assert_allclose(rec.target_pose[:, :3, 3], rec.sensor_position, atol=1e-12)


def test_numpy_slerp_and_matrix_helpers_match_lie(rng):
    q0 = rng.normal(size=(200, 4))
    q1 = rng.normal(size=(200, 4))
    q1[:5] = q0[:5] + 1e-9  # nearly equal: the nlerp branch
    q0 /= np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 /= np.linalg.norm(q1, axis=-1, keepdims=True)
    t = rng.uniform(size=200)
    np.testing.assert_allclose(rosbag_messages.slerp(q0, q1, t), lie.slerp(q0, q1, t), atol=1e-12)
    R = np.asarray(lie.quat_to_matrix(q0))
    np.testing.assert_allclose(rosbag_messages.quaternion_to_matrix(q0), R, atol=1e-12)
    same_rotation(rosbag_messages.matrix_to_quaternion(R), q0, atol=1e-12)
    assert np.all(rosbag_messages.matrix_to_quaternion(R)[:, 0] >= 0)


def test_slerp_between_neighbours_is_slerp_bit_for_bit(rng):
    # What the reader interpolates the poses with (the arc of each pair of neighbouring
    # stamps computed once): the numbers of `slerp` of the gathered pairs, to the bit,
    # through the nlerp branch (equal neighbours) and the sign flip (opposite hemispheres).
    quaternions = rng.normal(size=(50, 4))
    quaternions[7] = quaternions[6]
    quaternions[12] = -quaternions[11] + 1e-9
    quaternions /= np.linalg.norm(quaternions, axis=-1, keepdims=True)
    index = np.sort(rng.integers(0, 49, size=5000))
    index[:3] = [6, 11, 48]
    t = rng.uniform(size=5000)
    t[:2] = [0.0, 1.0]
    gathered = rosbag_messages.slerp(quaternions[index], quaternions[index + 1], t)
    np.testing.assert_array_equal(rosbag_messages.slerp_between(quaternions, index, t), gathered)


def test_single_pose_is_fixed_and_time_increment_zero(tmp_path):
    q = rot_z(0.3)
    path = write_raw(
        tmp_path / "fixed.bag",
        "ros1",
        scans=[scan(T0 + i * 40_000_000, np.ones(9), time_increment=0.0) for i in range(3)],
        poses={"/sensor_pose": [pose(0, (1.0, 2.0, 3.0), q)]},
    )
    rec = rosbag.read_bag(path)
    assert rec.n_steps == 3 * 25
    np.testing.assert_allclose(rec.sensor_position, np.tile([1.0, 2.0, 3.0], (75, 1)))
    same_rotation(rec.sensor_quaternion, np.tile(q, (75, 1)), atol=1e-12)
    # time_increment 0: the readings are spread over scan_time / n_scans each.
    np.testing.assert_allclose(np.diff(rec.times[:9]), np.float32(0.04) / 25, rtol=1e-6)


def test_dropped_scans_keep_the_mirror_grid(tmp_path):
    period = 40_000_000
    stamps = [T0, T0 + period, T0 + 3 * period]  # the third revolution is missing
    path = write_raw(
        tmp_path / "gap.bag",
        "ros1",
        scans=[scan(s, np.full(9, 2.0)) for s in stamps],
        poses=SPAN,
    )
    rec = rosbag.read_bag(path)
    assert rec.metadata["missing_revolutions"] == 1
    assert rec.n_steps == 4 * 25
    starts = rec.times[::25]
    np.testing.assert_allclose(starts, [0.0, 0.04, 0.08, 0.12], atol=1e-9)
    gap = slice(50, 75)
    assert np.isnan(rec.ranges[gap]).all() and rec.in_view[gap][:9].all()


# --------------------------------------------------------------------------- bad input


def good_scans(n=3):
    return [scan(T0 + i * 40_000_000, np.full(9, 2.0)) for i in range(n)]


def test_missing_topic_names_it_and_lists_the_topics(tmp_path):
    path = write_raw(tmp_path / "a.bag", "ros1", scans=good_scans(), poses=SPAN)
    with pytest.raises(ValueError) as info:
        rosbag.read_bag(path, scan_topic="/laser")
    message = str(info.value)
    assert str(path) in message and "'/laser'" in message
    assert "/scan (sensor_msgs/msg/LaserScan)" in message
    assert "/sensor_pose (geometry_msgs/msg/PoseStamped)" in message
    path = write_raw(tmp_path / "b.bag", "ros1", scans=good_scans())
    with pytest.raises(ValueError, match="'/sensor_pose' not found"):
        rosbag.read_bag(path)


def test_wrong_message_type(tmp_path):
    scans = {"/scan": good_scans(), "/scan2": good_scans()}
    path = write_raw(tmp_path / "a.bag", "ros1", scans=scans, poses=SPAN)
    with pytest.raises(ValueError, match=r"'/scan2' has type sensor_msgs/msg/LaserScan, expect"):
        rosbag.read_bag(path, sensor_pose_topic="/scan2")
    with pytest.raises(ValueError, match=r"'/sensor_pose' has type .*PoseStamped, expected .*Scan"):
        rosbag.read_bag(path, scan_topic="/sensor_pose", sensor_pose_topic="/scan")
    with pytest.raises(ValueError, match=r"'/scan2' has type .*LaserScan, expected .*PoseStamped"):
        rosbag.read_bag(path, target_pose_topic="/scan2")


@pytest.mark.parametrize("fmt", FORMATS)
def test_corrupt_and_truncated_bags(tmp_path, fmt):
    good = write_raw(bag_path(tmp_path, fmt), fmt, scans=good_scans(), poses=SPAN)
    files = [good] if fmt == "ros1" else [p for p in good.iterdir() if p.suffix != ".yaml"]
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cannot read ROS bag") as info:
        rosbag.read_bag(good)
    assert str(good) in str(info.value)
    files[0].write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ValueError, match="cannot read ROS bag"):
        rosbag.read_bag(good)


def test_not_a_bag_and_missing_path(tmp_path):
    text = tmp_path / "scan.txt"
    text.write_text("hello")
    with pytest.raises(ValueError, match="not a ROS bag"):
        rosbag.read_bag(text)
    with pytest.raises(FileNotFoundError):
        rosbag.read_bag(tmp_path / "none.bag")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="cannot read ROS bag"):
        rosbag.read_bag(empty)


def bad_scans_stamp():
    scans = good_scans()
    scans[2]["stamp_ns"] = scans[1]["stamp_ns"]
    return scans


def inconsistent_increment():
    scans = good_scans()
    scans[1]["angle_increment"] = 0.3
    return scans


def short_middle_scan():
    scans = good_scans()
    scans[1]["ranges"] = scans[1]["ranges"][:5]
    return scans


def overlapping_scans():
    return [scan(T0 + i * 5_000_000, np.full(9, 2.0)) for i in range(3)]  # 9 ms of readings


BAD_BAGS = {
    "scan stamps": (
        dict(scans=bad_scans_stamp(), poses=SPAN),
        ["'/scan'", "message 2", "header.stamp"],
    ),
    "pose stamps": (
        dict(scans=good_scans(), poses={"/sensor_pose": [pose(0), pose(NS), pose(NS // 2)]}),
        ["'/sensor_pose'", "message 2", "header.stamp"],
    ),
    "NaN position": (
        dict(scans=good_scans(), poses={"/sensor_pose": [pose(0), pose(NS, (np.nan, 0, 0))]}),
        ["'/sensor_pose'", "message 1", "pose.position"],
    ),
    "NaN orientation": (
        dict(scans=good_scans(), poses={"/sensor_pose": [pose(0, quaternion=(np.nan, 0, 0, 1))]}),
        ["'/sensor_pose'", "message 0", "pose.orientation"],
    ),
    "zero quaternion": (
        dict(scans=good_scans(), poses={"/sensor_pose": [pose(0, quaternion=(0, 0, 0, 0))]}),
        ["'/sensor_pose'", "message 0", "zero quaternion"],
    ),
    "NaN target pose": (
        dict(
            scans=good_scans(),
            poses={**SPAN, "/target_pose": [pose(0), pose(NS, (0, np.inf, 0))]},
        ),
        ["'/target_pose'", "message 1", "pose.position"],
    ),
    "outside pose span": (
        dict(scans=good_scans(), poses={"/sensor_pose": [pose(0), pose(T0 + 50_000_000)]}),
        ["'/sensor_pose'", "outside the span", "pose_outside='clamp'"],
    ),
    "inconsistent scans": (
        dict(scans=inconsistent_increment(), poses=SPAN),
        ["'/scan'", "message 1", "angle_increment"],
    ),
    "short middle scan": (
        dict(scans=short_middle_scan(), poses=SPAN),
        ["'/scan'", "message 1", "ranges", "5 readings"],
    ),
    "overlapping scans": (
        dict(scans=overlapping_scans(), poses=SPAN),
        ["'/scan'", "message 1", "header.stamp", "last reading"],
    ),
    "NaN angle": (
        dict(scans=[scan(T0, np.ones(9), angle_min=np.nan, angle_max=1.0)], poses=SPAN),
        ["'/scan'", "message 0", "angle_min"],
    ),
    "no timing": (
        dict(scans=[scan(T0, np.ones(9), time_increment=0.0, scan_time=0.0)], poses=SPAN),
        ["'/scan'", "time_increment"],
    ),
    "range limits": (
        dict(scans=[scan(T0, np.ones(9), range_min=5.0, range_max=4.0)], poses=SPAN),
        ["'/scan'", "range_min"],
    ),
    "one reading": (
        dict(scans=[scan(T0, np.ones(1))], poses=SPAN),
        ["'/scan'", "ranges", "at least 2"],
    ),
    "angle_max off the readings": (
        dict(scans=[scan(T0, np.ones(9), angle_max=-1.0 + 12 * 0.25)], poses=SPAN),
        ["'/scan'", "message 0", "angle_max = 2", "angle_min + 8 x angle_increment", "angles"],
    ),
    "angle_max backwards": (
        dict(scans=[scan(T0, np.ones(9), angle_max=-3.0)], poses=SPAN),
        ["'/scan'", "message 0", "angle_max = -3", "inconsistent angles"],
    ),
    "more than a revolution": (
        dict(scans=[scan(T0, np.ones(9), angle_increment=1.0)], poses=SPAN),
        ["'/scan'", "message 0", "9 readings", "more than one revolution"],
    ),
    "intensities": (
        dict(scans=[scan(T0, np.ones(9), intensities=np.ones(8))], poses=SPAN),
        ["'/scan'", "message 0", "intensities has 8 values for 9 ranges"],
    ),
    "target pose frame": (
        dict(
            scans=good_scans(),
            poses={**SPAN, "/target_pose": [(0, (0, 0, 0), (1, 0, 0, 0), "map")]},
        ),
        ["'/target_pose'", "'map'", "'/sensor_pose'", "'world'", "one frame"],
    ),
}


@pytest.mark.parametrize("case", BAD_BAGS, ids=list(BAD_BAGS))
def test_bad_bag_content_raises_naming_file_topic_and_field(tmp_path, case):
    content, needles = BAD_BAGS[case]
    path = write_raw(tmp_path / "bad.bag", "ros1", **content)
    with pytest.raises(ValueError) as info:
        rosbag.read_bag(path)
    message = str(info.value)
    assert str(path) in message, message
    for needle in needles:
        assert needle in message, message


def test_clamp_holds_the_end_poses(tmp_path):
    path = write_raw(
        tmp_path / "clamp.bag",
        "ros1",
        scans=good_scans(),
        poses={"/sensor_pose": [pose(0), pose(T0 + 50_000_000, (1.0, 0.0, 0.0))]},
    )
    rec = rosbag.read_bag(path, pose_outside="clamp")
    late = rec.times > 0.05 + 1e-6
    np.testing.assert_allclose(rec.sensor_position[late], np.tile([1.0, 0, 0], (late.sum(), 1)))


def test_write_errors_leave_nothing(tmp_path, monkeypatch):
    recording = simulated()
    with pytest.raises(ValueError, match="format"):
        rosbag.write_bag(tmp_path / "x.bag", recording, format="ros3")
    with pytest.raises(ValueError, match="'.bag'"):
        rosbag.write_bag(tmp_path / "x.db", recording, format="ros1")
    # Irregular in-view runs cannot be LaserScans.
    view = recording.in_view.copy()
    view[5] = False
    ranges = np.where(view, recording.ranges, np.nan)
    irregular = io.Recording(**{**vars(recording), "in_view": view, "ranges": ranges})
    with pytest.raises(ValueError, match="recording.in_view"):
        rosbag.write_bag(tmp_path / "x.bag", irregular)
    psi = recording.scan_angle.copy()
    psi[7] += 0.01
    with pytest.raises(ValueError, match="recording.scan_angle: step 7"):
        rosbag.write_bag(tmp_path / "x.bag", io.Recording(**{**vars(recording), "scan_angle": psi}))
    # A failure in the middle of writing leaves neither a bag nor the scratch folder.
    calls = {"n": 0}
    original = rosbag_write._pose_msg

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 40:
            raise RuntimeError("disk full")
        return original(*args, **kwargs)

    monkeypatch.setattr(rosbag_write, "_pose_msg", failing)
    for fmt in FORMATS:
        calls["n"] = 0
        with pytest.raises(RuntimeError, match="disk full"):
            rosbag.write_bag(bag_path(tmp_path, fmt), recording, format=fmt)
    assert list(tmp_path.iterdir()) == []


def test_write_replaces_an_existing_bag(tmp_path):
    recording = simulated()
    for fmt in ("ros1", "ros2-mcap"):
        path = bag_path(tmp_path, fmt)
        write_raw(path, fmt, scans=good_scans(), poses=SPAN)
        rosbag.write_bag(path, recording, format=fmt)
        assert rosbag.read_bag(path).n_steps == 5 * CONFIG.n_scans
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "run.bag"]


def test_intensities_are_read_and_do_not_change_the_recording(tmp_path):
    # One intensity per reading (as a UTM-30LX driver publishes them) or none: same ranges,
    # times and angles; only metadata["intensities"] differs.
    ranges = [1.0, 2.0, np.nan, 3.0, np.inf, 1.5, 0.01, 2.5, 3.5]
    plain = write_raw(tmp_path / "plain.bag", "ros1", scans=[scan(T0, ranges)], poses=SPAN)
    bright = write_raw(
        tmp_path / "bright.bag",
        "ros1",
        scans=[scan(T0, ranges, intensities=np.arange(9.0) * 100)],
        poses=SPAN,
    )
    a, b = rosbag.read_bag(plain), rosbag.read_bag(bright)
    assert a.metadata["intensities"] is False and b.metadata["intensities"] is True
    for name in ("times", "ranges", "scan_angle", "in_view", "sensor_position"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.metadata["no_return"] == b.metadata["no_return"]


def _raw_ranges(path):
    messages, _ = rosbag._read_topics(path, {"/scan": (rosbag.LASER_SCAN, True)})
    return np.concatenate([item[8] for item in messages["/scan"]])


@pytest.mark.parametrize("fmt", FORMATS)
def test_no_return_encodings_read_back_the_same(tmp_path, fmt):
    # write_bag's no_return: NaN, REP 117's +inf, the Hokuyo driver's NaN and SCIP error codes
    # below range_min (r_min 20 mm): the same recording when read, counted by reason.
    recording = simulated()
    missing = int(np.count_nonzero(np.isnan(recording.ranges) & recording.in_view))
    assert missing == 3
    backs, raws = {}, {}
    for encoding in ("nan", "inf", "hokuyo"):
        path = bag_path(tmp_path, fmt, encoding)
        rosbag.write_bag(path, recording, format=fmt, no_return=encoding)
        raws[encoding] = _raw_ranges(path)
        backs[encoding] = rosbag.read_bag(path, target_size=0.1)
    nan_written = np.isnan(raws["nan"])
    assert np.count_nonzero(nan_written) == missing
    assert np.all(raws["inf"][nan_written] == np.inf) and not np.isnan(raws["inf"]).any()
    # The j-th no-return gets the code j mod 20 mm; the code 0 is NaN.
    np.testing.assert_array_equal(raws["hokuyo"][nan_written], np.float32([np.nan, 1e-3, 2e-3]))
    for back in backs.values():
        for name in ("times", "ranges", "scan_angle", "in_view", "target_pose"):
            np.testing.assert_array_equal(getattr(back, name), getattr(backs["nan"], name))
        counts = back.metadata["no_return"]
        assert counts["readings"] == int(recording.in_view.sum()) and counts["total"] == missing
    assert backs["nan"].metadata["no_return"]["nan"] == 3
    assert backs["inf"].metadata["no_return"]["pos_inf"] == 3
    hokuyo = backs["hokuyo"].metadata["no_return"]
    assert hokuyo["nan"] == 1 and hokuyo["below_range_min"] == 2


def test_hokuyo_encoding_needs_room_below_range_min(tmp_path):
    recording = simulated()
    low = io.Recording(
        **{**vars(recording), "scanner": scanner.hokuyo_urg04lx(r_min=0.01, n_scans=32)}
    )
    with pytest.raises(ValueError, match="no_return='hokuyo'.*r_min"):
        rosbag.write_bag(tmp_path / "x.bag", low, no_return="hokuyo")
    with pytest.raises(ValueError, match="no_return must be"):
        rosbag.write_bag(tmp_path / "x.bag", recording, no_return="zero")
    assert list(tmp_path.iterdir()) == []


def test_range_limits_and_time_increment_are_the_scans(tmp_path):
    # range_min/range_max bound what is a return (inclusive) and become r_min/r_max;
    # time_increment spaces the readings, and their poses are interpolated at those times.
    ranges = [0.29, 0.3, 1.0, 2.0, 2.01]
    fields = dict(range_min=0.3, range_max=2.0, time_increment=0.01, angle_increment=0.1)
    moving = {"/sensor_pose": [pose(0), pose(NS, (1.0, 0.0, 0.0))]}
    path = write_raw(tmp_path / "r.bag", "ros1", scans=[scan(T0, ranges, **fields)], poses=moving)
    rec = rosbag.read_bag(path)
    f32 = np.float32(ranges).astype(np.float64)
    np.testing.assert_array_equal(rec.ranges[:5], [np.nan, f32[1], f32[2], f32[3], np.nan])
    assert rec.metadata["no_return"]["below_range_min"] == 1
    assert rec.metadata["no_return"]["above_range_max"] == 1
    assert math.isclose(rec.scanner.r_min, 0.3, rel_tol=1e-7)
    assert math.isclose(rec.scanner.r_max, 2.0, rel_tol=1e-7)
    t = np.arange(5) * np.float64(np.float32(0.01))
    np.testing.assert_allclose(rec.times[:5], t, rtol=0, atol=1e-12)
    # The sensor moves 1 m/s along x from stamp 0: at reading k it is at 0.1 + k 0.01 m.
    np.testing.assert_allclose(rec.sensor_position[:5, 0], 0.1 + t, atol=1e-9)
