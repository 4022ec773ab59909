import dataclasses

import jax
import numpy as np
import pytest

from jaxscan import cli, io, replay
from jaxscan import simulate as sim
from jaxscan.observer import Gains

# The module fixture below is expensive: the suite runs each module's tests on one
# pytest-xdist worker (`--dist loadscope`), so that it is computed once, not once a worker.

GAINS = Gains(R=0.01, s=0.003, p=0.0003)
# `jaxscan replay --config`: the thesis observer, the gains and the initial estimate of the
# replays below, so that the command runs their compiled program (the default robust one is
# 20-45 s).
THESIS_CONFIG = (
    "[observer]\nvariant = 'thesis'\nbias_compensation = false\n"
    "[gains]\nR = 0.01\nomega = 0.0\nalpha = 0.0\np = 0.0003\nv = 0.0\na = 0.0\n"
    "s = 0.003\n[replay]\ninitial = 'truth'\n"
)


@pytest.fixture(scope="module")
def direct():
    scenario = sim.default_scenario(noise=True, duration=0.4, variant="thesis")
    scenario = dataclasses.replace(
        scenario, scanner=dataclasses.replace(scenario.scanner, sweep_time=0.25)
    )
    result = sim.simulate(scenario, GAINS, save="full")
    truth, measured, _ = sim.prepare(scenario)
    recording = io.recording_from_scanner(
        scenario.scanner,
        np.asarray(measured),
        target_pose=np.asarray(truth.target_pose),
        target_size=0.1,
    )
    return scenario, result, recording


def _replay_as_direct(loaded, scenario):
    """Replay `loaded` with the direct run's observer, gains and initial estimate."""
    return replay.replay(
        loaded,
        GAINS,
        observer=scenario.observer,
        initial="truth",
        initial_error=scenario.initial_error,
    )


def test_replay_of_a_written_recording_equals_the_direct_run(direct, tmp_path):
    scenario, result, recording = direct
    io.write_recording(tmp_path / "run.npz", recording)
    loaded = replay.load(tmp_path / "run.npz")
    replayed = _replay_as_direct(loaded, scenario)
    np.testing.assert_array_equal(replayed.is_target, result.is_target)
    # Bitwise: the same rays, ranges and observer.
    np.testing.assert_array_equal(replayed.history.pose, result.history.pose)
    np.testing.assert_array_equal(replayed.history.size, result.history.size)
    for a, b in zip(
        jax.tree.leaves(replayed.summary), jax.tree.leaves(result.summary), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_auto_initial_estimate_is_near_the_cube(direct):
    # The first sweep's points, with the Hokuyo noise: fitted planes (three faces here), the
    # default observer's bias model subtracted.
    from jaxscan import metrics

    scenario, _, recording = direct
    observer = replay.default_observer()
    pose, size, how = replay.auto_initial_estimate(recording, observer, 0.1)
    assert how == "planes"
    truth = np.asarray(scenario.motion.S)
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.01
    error = metrics.orientation_error(
        jax.numpy.asarray(pose[:3, :3]), jax.numpy.asarray(truth[:3, :3]), scenario.symmetry
    )
    assert np.rad2deg(float(error)) < 10.0
    # A quarter-second sweep: nine scan lines across the cube, so the size is rough.
    assert abs(size / 0.1 - 1.0) < 0.15
    np.testing.assert_array_equal(replay.auto_initial_pose(recording, observer, 0.1), pose)


def test_a_recording_that_does_not_pan_falls_back_to_the_centroid(direct):
    # One revolution repeated: every line the same, no plane to fit.
    scenario, _, recording = direct
    n_scans = recording.scanner.n_scans
    steps = np.arange(recording.n_steps)
    same = steps % n_scans + n_scans * 2
    still = dataclasses.replace(
        recording,
        ranges=recording.ranges[same],
        sensor_quaternion=np.tile(recording.sensor_quaternion[2 * n_scans], (len(steps), 1)),
    )
    pose, size, how = replay.auto_initial_estimate(still, scenario.observer, 0.1)
    assert how == "centroid" and size == 0.1
    np.testing.assert_array_equal(pose[:3, :3], np.eye(3))
    assert np.linalg.norm(pose[:3, 3] - np.asarray(scenario.motion.S[:3, 3])) < 0.1


def test_recording_without_truth_runs_with_nan_errors(direct):
    scenario, _, recording = direct
    bare = dataclasses.replace(recording, target_pose=None, target_size=None)
    # The default save ("full"): the program of the replays above (only traced values differ).
    result = replay.replay(bare, GAINS, observer=scenario.observer)
    assert int(result.summary.n_updates) > 0
    assert np.isnan(float(result.summary.final_orientation_error))
    assert np.all(np.isnan(np.asarray(result.history.orientation_error)))
    with pytest.raises(ValueError, match="initial = 'truth' needs"):
        replay.replay(bare, GAINS, initial="truth")


def test_default_observer_is_the_one_jaxscan_replay_runs():
    from jaxscan import config as config_lib

    observer = replay.default_observer()
    cli_default = config_lib.build(config_lib.SimulationConfig())[0].observer
    assert observer == cli_default and observer.variant == "recursive"
    assert observer.bias_model is not None and observer.window_size == 0


def test_replay_command_writes_outputs(direct, tmp_path):
    _, _, recording = direct
    io.write_recording(tmp_path / "run.npz", recording)
    out = tmp_path / "replayed"
    # --config: the thesis observer, the gains and the initial estimate of the replays above,
    # so that the command runs their compiled program (the default robust one is 20-45 s).
    config = tmp_path / "replay.toml"
    config.write_text(THESIS_CONFIG)
    argv = ["replay", "--input", str(tmp_path / "run.npz"), "--out", str(out)]
    assert cli.main([*argv, "--config", str(config)]) == 0
    for name in ("summary.json", "errors.png", "estimate.png", "last_sweep.png"):
        assert (out / name).exists(), name
    # A .npz recording: no frame ids; its no-returns are its NaN in-view steps.
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == {"world": None, "laser": None, "target": "target"}
    nan = int(np.count_nonzero(np.isnan(recording.ranges) & recording.in_view))
    assert summary["no_return"]["nan"] == summary["no_return"]["total"] == nan
    assert summary["no_return"]["readings"] == int(recording.in_view.sum())
    assert summary["final_estimate"]["frame_id"] is None
    # Where the wall time went: each phase timed on its own; together they are all of the
    # wall time but the few host steps between them (the figures come after it).
    phases = summary["wall_time_by_phase_s"]
    assert set(phases) == {"read", "build", "initial_estimate", "observer", "figures"}
    within = phases["read"] + phases["build"] + phases["initial_estimate"] + phases["observer"]
    assert min(phases.values()) >= 0 and phases["observer"] > 0
    assert within <= summary["wall_time_s"] < within + 0.5
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert cli.main(["replay", "--input", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
    # --moving is the default observer's twist paths: refused for the thesis observer, before
    # anything is written.
    moving_out = tmp_path / "moving"
    argv = ["replay", "--input", str(tmp_path / "run.npz"), "--out", str(moving_out)]
    assert cli.main([*argv, "--config", str(config), "--moving"]) == 2
    assert not moving_out.exists()


def test_moving_turns_on_the_twist_paths_and_keeps_given_values():
    from jaxscan import recursive

    gains = replay.moving_gains(recursive.default_gains(), "recursive")
    assert float(gains.omega) == float(gains.v) == recursive.TWIST_GAIN
    assert (float(gains.R), float(gains.p), float(gains.s)) == (0.02, 0.02, 0.02)
    given = dataclasses.replace(recursive.default_gains(), omega=0.01)
    kept = replay.moving_gains(given, "recursive")
    assert float(kept.omega) == 0.01 and float(kept.v) == recursive.TWIST_GAIN
    with pytest.raises(ValueError, match="variant 'thesis'"):
        replay.moving_gains(GAINS, "thesis")


def test_replay_of_a_ros_bag_is_close_to_the_direct_run(direct, tmp_path):
    from jaxscan import rosbag

    scenario, result, recording = direct
    rosbag.write_bag(tmp_path / "run.bag", recording, format="ros1")
    loaded = replay.load(tmp_path / "run.bag", target_size=0.1)
    replayed = _replay_as_direct(loaded, scenario)
    # A bag holds whole revolutions (the last one padded with no-returns), and LaserScan
    # stores float32 ranges, so the estimates agree to float32 rounding on the common steps.
    n = scenario.n_steps
    assert loaded.n_steps >= n
    np.testing.assert_array_equal(replayed.is_target[:n], result.is_target)
    assert not np.any(replayed.is_target[n:])
    np.testing.assert_allclose(replayed.history.size[:n], result.history.size, atol=1e-5)
    np.testing.assert_allclose(
        np.rad2deg(replayed.summary.final_orientation_error),
        np.rad2deg(result.summary.final_orientation_error),
        atol=0.05,
    )


def _with_dropouts(recording, every=50):
    """The recording with every `every`-th in-view range a no-return (the default scene's
    background returns every ray, so the simulated recording has none)."""
    ranges = np.array(recording.ranges)
    ranges[np.flatnonzero(recording.in_view)[::every]] = np.nan
    return dataclasses.replace(recording, ranges=ranges)


def test_ros1_and_ros2_encodings_give_the_same_estimate(direct, tmp_path):
    # The same scans as a ROS 1 bag with the Hokuyo driver's conventions (NaN for a zero
    # reading, SCIP error codes 1-19 mm below range_min) and as a ROS 2 mcap bag with REP 117's
    # +inf: one recording, so one estimate, counted under different no-return reasons.
    from jaxscan import rosbag

    scenario, _, recording = direct
    recording = _with_dropouts(recording)
    ros1 = rosbag.write_bag(tmp_path / "run.bag", recording, format="ros1", no_return="hokuyo")
    ros2 = rosbag.write_bag(tmp_path / "run", recording, format="ros2-mcap", no_return="inf")
    a = replay.load(ros1, target_size=0.1)
    b = replay.load(ros2, target_size=0.1)
    np.testing.assert_array_equal(a.ranges, b.ranges)
    np.testing.assert_array_equal(a.times, b.times)
    counts_a, counts_b = replay.no_return_counts(a), replay.no_return_counts(b)
    total = counts_a["total"]
    assert total == counts_b["total"] == counts_b["pos_inf"] > 100
    assert counts_a["below_range_min"] > 0 and counts_a["nan"] > 0 and counts_a["pos_inf"] == 0
    assert counts_a["nan"] + counts_a["below_range_min"] == total
    # The auto first estimate and the observer's run (the direct run's, on the bag's steps).
    observer = replay.default_observer()
    pose_a, size_a, _ = replay.auto_initial_estimate(a, observer, 0.1)
    pose_b, size_b, _ = replay.auto_initial_estimate(b, observer, 0.1)
    np.testing.assert_allclose(pose_a, pose_b, rtol=0, atol=1e-12)
    assert size_a == pytest.approx(size_b, rel=1e-12)
    ra, rb = _replay_as_direct(a, scenario), _replay_as_direct(b, scenario)
    np.testing.assert_allclose(ra.history.pose, rb.history.pose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ra.history.size, rb.history.size, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ra.is_target, rb.is_target)


def test_replay_command_reports_the_pose_in_the_bags_frames(direct, tmp_path, capsys):
    import json

    from jaxscan import lie, rosbag

    _, _, recording = direct
    bag = rosbag.write_bag(tmp_path / "run.bag", _with_dropouts(recording), no_return="hokuyo")
    out = tmp_path / "replayed"
    config = tmp_path / "replay.toml"
    config.write_text(THESIS_CONFIG)
    argv = ["replay", "--input", str(bag), "--out", str(out), "--config", str(config)]
    # Without the compilation cache the command runs the program compiled for the replays of
    # the bag above in this process (the executable store would load its own: about 7 s).
    argv += ["--target-size", "0.1", "--no-progress", "--no-compilation-cache"]
    assert cli.main(argv) == 0
    for name in ("summary.json", "result.npz", "errors.png", "estimate.png", "last_sweep.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == {"world": "world", "laser": "laser", "target": "target"}
    final, truth = summary["final_estimate"], summary["final_truth"]
    loaded = replay.load(bag, target_size=0.1)
    assert final["step"] == loaded.n_steps - 1
    assert final["stamp_ns"] == round(final["time_s"] * 1e9)  # the bag's stamps start at 0
    assert truth["size_m"] == 0.1
    assert final["size_m"] == pytest.approx(0.1 * (1 + summary["final_size_error_rel"]))
    distance = np.linalg.norm(np.subtract(final["position_m"], truth["position_m"]))
    assert distance == pytest.approx(summary["final_position_error_m"], rel=1e-6)
    # Quaternion (x, y, z, w) and roll/pitch/yaw (R = Rz Ry Rx) are one rotation.
    for entry in (final, truth, final["in_laser_frame"]):
        x, y, z, w = entry["orientation_xyzw"]
        R = np.asarray(lie.quat_to_matrix(np.array([w, x, y, z])))
        np.testing.assert_allclose(
            R, _rpy_matrix(*np.deg2rad(entry["roll_pitch_yaw_deg"])), atol=1e-9
        )
    # In the laser frame: the same distance from the sensor.
    laser = final["in_laser_frame"]
    assert laser["frame_id"] == "laser"
    sensor = loaded.sensor_position[final["step"]]
    assert np.linalg.norm(laser["position_m"]) == pytest.approx(
        np.linalg.norm(np.subtract(final["position_m"], sensor)), rel=1e-9
    )
    assert summary["initial_estimate"]["method"] == "truth"
    assert summary["no_return"] == {**loaded.metadata["no_return"], "missing_revolutions": 0}
    assert summary["no_return"]["below_range_min"] > 0
    err = capsys.readouterr().err
    assert "no return" in err and "target in world: position (" in err
    assert "errors: orientation" in err


def _rpy_matrix(roll, pitch, yaw):
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_roll_pitch_yaw_inverts_the_fixed_axes_rotation():
    table = [[0.1, -0.4, 2.5], [-3.0, 1.2, -0.2], [0.0, 0.0, 0.0]]
    for angles in table:
        np.testing.assert_allclose(replay.roll_pitch_yaw(_rpy_matrix(*angles)), angles, atol=1e-12)
    # A stack of matrices at once (the figures' history), the same angles.
    stacked = np.stack([_rpy_matrix(*angles) for angles in table])
    np.testing.assert_allclose(replay.roll_pitch_yaw(stacked), table, atol=1e-12)


# The bad bags of `jaxscan replay`: (bag content, extra arguments, what the message names).
def _bad_bag(tmp_path, case):
    from tests import test_rosbag as tb

    path = tmp_path / "bad.bag"
    good = tb.good_scans()
    if case == "truncated":
        tb.write_raw(path, "ros1", scans=good, poses=tb.SPAN)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "no LaserScan topic":
        tb.write_raw(path, "ros1", poses=tb.SPAN)
    elif case == "topic not there":
        tb.write_raw(path, "ros1", scans=good, poses=tb.SPAN)
    elif case == "inconsistent angle_increment":
        good[1]["angle_increment"] = 0.3
        tb.write_raw(path, "ros1", scans=good, poses=tb.SPAN)
    elif case == "angle_max off the readings":
        for fields in good:
            fields["angle_max"] = 3.0
        tb.write_raw(path, "ros1", scans=good, poses=tb.SPAN)
    return path


BAD_BAG_CASES = {
    "truncated": ([], ["bad.bag", "cannot read ROS bag (corrupt or truncated?)"]),
    "no LaserScan topic": ([], ["'/scan' not found", "no sensor_msgs/msg/LaserScan topic"]),
    "topic not there": (
        ["--scan-topic", "/nope"],
        ["'/nope' not found", "sensor_msgs/msg/LaserScan topics: /scan", "--scan-topic"],
    ),
    "inconsistent angle_increment": ([], ["'/scan'", "message 1", "angle_increment = 0.3"]),
    "angle_max off the readings": ([], ["'/scan'", "message 0", "angle_max = 3", "angles"]),
}


@pytest.mark.parametrize("case", BAD_BAG_CASES, ids=list(BAD_BAG_CASES))
def test_replay_command_refuses_a_bad_bag_and_writes_nothing(tmp_path, case, capsys):
    extra, needles = BAD_BAG_CASES[case]
    bag = _bad_bag(tmp_path, case)
    out, kept = tmp_path / "new", tmp_path / "kept"
    kept.mkdir()
    (kept / "summary.json").write_text("{}")
    for target in (out, kept):
        argv = ["replay", "--input", str(bag), "--out", str(target), *extra]
        assert cli.main([*argv, "--no-compilation-cache"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("jaxscan replay: ") and "Traceback" not in err
        for needle in needles:
            assert needle in err, err
    assert not out.exists()
    assert [p.name for p in kept.iterdir()] == ["summary.json"]
    assert (kept / "summary.json").read_text() == "{}"


def test_update_slots_share_programs_between_recordings_of_about_one_length():
    counts = np.arange(1, 40_000, 7)
    slots = np.array([replay.update_slots(int(c)) for c in counts])
    assert np.all(slots >= counts) and np.all(slots >= 64)
    assert np.all(slots <= np.maximum(64, 1.25 * counts + 1))
    # A handful of lengths cover every count of a 4-s Hokuyo bag (the target on 1-5 % of
    # its 146,432 steps): few compilations across bags.
    bag = [replay.update_slots(c) for c in range(1_464, 7_322)]
    assert len(set(bag)) == 11  # 1536, 1792, 2048, 2560, ..., 7168, 8192
