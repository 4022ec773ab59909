import dataclasses

import jax
import numpy as np
import pytest

from jaxscan import cli, io, replay
from jaxscan import simulate as sim
from jaxscan.observer import Gains

# The module fixture below is expensive: all of this module's tests run on one
# pytest-xdist worker (`--dist loadgroup`), so that it is computed once, not once a worker.
pytestmark = pytest.mark.xdist_group("replay")

GAINS = Gains(R=0.01, s=0.003, p=0.0003)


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
    config.write_text(
        "[observer]\nvariant = 'thesis'\nbias_compensation = false\n"
        "[gains]\nR = 0.01\nomega = 0.0\nalpha = 0.0\np = 0.0003\nv = 0.0\na = 0.0\n"
        "s = 0.003\n[replay]\ninitial = 'truth'\n"
    )
    argv = ["replay", "--input", str(tmp_path / "run.npz"), "--out", str(out)]
    assert cli.main([*argv, "--config", str(config)]) == 0
    assert (out / "summary.json").exists() and (out / "errors.png").exists()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert cli.main(["replay", "--input", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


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
