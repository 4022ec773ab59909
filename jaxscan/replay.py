"""Run the observer on a recording (a `jaxscan.io` file or a ROS bag): `jaxscan replay`.

The recording's measured ranges and rays replace the simulated ones; everything after that is
the simulation's observer (`engine.run_member`), so a simulated run written with
`jaxscan simulate --save-recording` and replayed gives the same estimates as the direct run.
Errors are reported against the recording's ground truth where it has one (NaN otherwise).

The initial estimate is, by default ("auto"), fitted to the target points of the first pan
sweep (`jaxscan.first_estimate`: the visible faces' planes give the orientation modulo the
target's symmetry, the planes and the faces' extents the position and the size); where they
do not determine it (a scanner that does not pan), the centroid of the first revolution's
target points pushed back along the mean ray by half the nominal size, axis-aligned, at the
nominal size. With `initial="truth"` it is the recording's first true pose and size
perturbed by an `InitialError`, as in a simulation.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxscan import first_estimate, metrics
from jaxscan import observer as obs
from jaxscan import simulate as sim
from jaxscan.io import Recording, read_recording, recording_rays
from jaxscan.kinematics import RigidState
from jaxscan.lie import make_pose
from jaxscan.mesh import Mesh, cube


def load(path: str | Path, **bag_options) -> Recording:
    """A recording from a `.npz` recording file or a ROS bag (`.bag`, `.mcap`, `.db3` or a
    ROS 2 bag folder); `bag_options` go to `jaxscan.rosbag.read_bag`."""
    path = Path(path)
    if path.suffix == ".npz":
        return read_recording(path)
    from jaxscan.rosbag import read_bag

    return read_bag(path, **bag_options)


def auto_initial_estimate(
    recording: Recording, observer: obs.ObserverConfig, nominal_size: float
) -> tuple[np.ndarray, float, str]:
    """The default initial estimate: pose (4, 4), size (m) and how it was made.

    `first_estimate.fit` on the target points of the first sweep ("planes"); where they do
    not determine it (too few points, no plane: a scanner that does not pan), the centroid of
    the first revolution's target points pushed back along their mean ray by half the nominal
    size, axis-aligned, at the nominal size ("centroid")."""
    origins, directions, in_view = (np.asarray(a) for a in recording_rays(recording))
    flags = np.asarray(_identify(jnp.asarray(recording.ranges), observer))
    if not flags.any():
        raise ValueError(
            "replay: no measurement of the recording is identified as the target; give the "
            "initial estimate in the config ([replay] initial = 'truth') or check [observer]"
        )
    ranges = np.asarray(recording.ranges)
    first = int(np.argmax(flags))
    quaternions = np.asarray(recording.sensor_quaternion)
    pan = first_estimate.pan_angle(quaternions)
    window = first_estimate.sweep_window(quaternions, first, pan=pan)
    if window is not None:
        chosen = np.zeros_like(flags)
        chosen[window] = flags[window]
        try:
            lines = np.flatnonzero(chosen) // recording.scanner.n_scans
            at_pan_end = first_estimate.at_pan_ends(quaternions, pan=pan)[chosen]
            fitted = _fit_first_sweep(
                origins[chosen],
                directions[chosen],
                ranges[chosen],
                lines,
                at_pan_end,
                observer,
                nominal_size,
            )
            return fitted.pose, fitted.size, "planes"
        except first_estimate.FitError:
            pass
    n_scans = recording.scanner.n_scans
    revolution = np.arange(recording.n_steps) // n_scans
    chosen = flags & (revolution == revolution[first])
    points = origins[chosen] + directions[chosen] * ranges[chosen, None]
    mean_ray = directions[chosen].mean(axis=0)
    mean_ray /= np.linalg.norm(mean_ray)
    centre = points.mean(axis=0) + 0.5 * nominal_size * mean_ray
    return np.asarray(make_pose(np.eye(3), centre)), float(nominal_size), "centroid"


def _identify(measured, observer: obs.ObserverConfig):
    """`observer.identify` of a recording's ranges with the observer's thresholds, as one
    compiled program (op by op, its few dozen small programs cost ~1 s of lowering in
    every new process, which JAX's persistent compilation cache does not save)."""
    return _identify_jit(
        measured,
        observer.difference_assumption,
        observer.range_assumption,
        observer.delta_max,
        observer.r_max,
    )


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _identify_jit(measured, difference_assumption, range_assumption, delta_max, r_max):
    return obs.identify(
        measured,
        difference_assumption=difference_assumption,
        range_assumption=range_assumption,
        delta_max=delta_max,
        r_max=r_max,
    )


# `observer.compensate_bias` as one compiled program (see `_identify`).
_compensate_bias = jax.jit(obs.compensate_bias)


def _fit_first_sweep(origins, directions, ranges, lines, at_pan_end, observer, nominal_size):
    """`first_estimate.fit` of the rays' points; with the observer's `bias_model`, fitted again
    on ranges less the model's mean bias at each point's incidence on its fitted face (the
    observer subtracts it too; table 5.1's bias, -18 mm head-on at 0.5 m, would otherwise
    move the first estimate along the rays by about as much)."""
    sensor = origins.mean(axis=0)

    def fit(ranges):
        points = origins + directions * ranges[:, None]
        return first_estimate.fit(
            points, sensor, observer.target, nominal_size, lines=lines, at_pan_end=at_pan_end
        )

    fitted = fit(ranges)
    if observer.bias_model is None:
        return fitted
    incidence = np.full(len(ranges), np.nan)
    for normal, members in zip(fitted.normals, fitted.members, strict=True):
        incidence[members] = np.arccos(np.clip(np.abs(directions[members] @ normal), 0.0, 1.0))
    corrected = np.asarray(
        _compensate_bias(jnp.asarray(ranges), jnp.asarray(incidence), observer.bias_model)
    )
    return fit(corrected)


def auto_initial_pose(
    recording: Recording, observer: obs.ObserverConfig, nominal_size: float
) -> np.ndarray:
    """The pose (4, 4) of `auto_initial_estimate`."""
    return auto_initial_estimate(recording, observer, nominal_size)[0]


def default_observer(target: Mesh | None = None) -> obs.ObserverConfig:
    """The observer `jaxscan replay` runs without a config (`config.SimulationConfig()`'s,
    the default of `jaxscan simulate`: variant "recursive", the Hokuyo UBG-04LX noise
    model's bias subtracted) on `target` (default: the unit cube)."""
    import dataclasses

    from jaxscan import config as config_lib

    observer = config_lib.build_observer(config_lib.SimulationConfig()).observer
    return dataclasses.replace(observer, target=cube(1.0) if target is None else target)


def moving_gains(gains: obs.Gains, variant: str) -> obs.Gains:
    """`gains` for a target that moves (`jaxscan replay --moving`): the twist paths omega and
    v on at `recursive.TWIST_GAIN` where they are 0 (a value the config gives is kept). Only
    for variant "recursive", the default observer; the twist paths are off by default because
    on a still target they cost accuracy (`jaxscan.recursive`'s docstring)."""
    import dataclasses

    from jaxscan import recursive

    if variant != "recursive":
        raise ValueError(
            f"--moving: variant {variant!r} has no default twist gain; set [gains] omega and v"
        )
    return dataclasses.replace(
        gains,
        omega=gains.omega if float(gains.omega) > 0 else recursive.TWIST_GAIN,
        v=gains.v if float(gains.v) > 0 else recursive.TWIST_GAIN,
    )


def replay(
    recording: Recording,
    gains: obs.Gains | None = None,
    *,
    observer: obs.ObserverConfig | None = None,
    target: Mesh | None = None,
    symmetry=None,
    nominal_size: float = 0.1,
    initial: Literal["auto", "truth"] = "auto",
    initial_error: sim.InitialError | None = None,
    save: sim.SaveMode = "full",
    save_every: int = 64,
    progress: bool = False,
    info: dict | None = None,
) -> sim.SimResult:
    """Run the observer on `recording`; returns a SimResult like `simulate`'s.

    Arguments:
        recording: the recording (see `jaxscan.io`).
        gains: observer gains (default: the observer variant's, `observer.default_gains`).
        observer: the observer's configuration; its dt and n_scans are replaced by the
            recording's scanner's (default: what `jaxscan replay` runs without a config, the
            default observer of `jaxscan simulate`: variant "recursive" on a unit cube, the
            Hokuyo noise model's bias subtracted, `config.SimulationConfig()`).
        target, symmetry: the unit target mesh and its rotation group (default: the cube).
        nominal_size: the size the default initial estimate expects, m (its plane fit's scale;
            the fallback's size), and the size error's reference when the recording has no
            target size.
        initial: "auto" (fitted to the first sweep's target points, module docstring) or
            "truth" (the recording's first true pose and size perturbed by `initial_error`).
        progress: a tqdm bar over the steps while the observer runs (`simulate.observe`'s:
            a host callback in the program, which JAX's persistent cache does not keep).
        info: a dict to fill with the initial estimate: "initial_method" ("planes",
            "centroid" or "truth"), "initial_pose" (4, 4), "initial_size" (m) and, with
            initial = "auto", "initial_estimate_s" (its wall time, s).
    """
    scanner = recording.scanner
    target = cube(1.0) if target is None else target
    symmetry = metrics.cube_rotations() if symmetry is None else symmetry
    import dataclasses

    observer = default_observer(target) if observer is None else observer
    observer = dataclasses.replace(observer, dt=scanner.dt, n_scans=scanner.n_scans)
    if gains is None:
        gains = obs.default_gains(observer.variant)
    dtype = recording.ranges.dtype
    origins, directions, in_view = recording_rays(recording)
    n = recording.n_steps
    if recording.has_truth:
        true_pose = jnp.asarray(recording.target_pose, dtype)
    else:
        true_pose = jnp.full((n, 4, 4), jnp.nan, dtype)
    true_size = recording.target_size if recording.target_size is not None else nominal_size
    if initial == "truth":
        if not recording.has_truth:
            raise ValueError("replay: initial = 'truth' needs a recording with a target_pose")
        start = np.asarray(recording.target_pose[0])
        error = sim.InitialError() if initial_error is None else initial_error
        method, size = "truth", None
    elif initial == "auto":
        started = time.perf_counter()
        start, size, method = auto_initial_estimate(recording, observer, nominal_size)
        if info is not None:
            info["initial_estimate_s"] = time.perf_counter() - started
        error = sim.InitialError(size=size / true_size - 1.0)
    else:
        raise ValueError(f"replay: initial = {initial!r}: allowed 'auto', 'truth'")
    zeros = jnp.zeros(6, dtype)
    scenario = sim.Scenario(
        scanner=scanner,
        target=target,
        background=(),
        motion=RigidState(S=jnp.asarray(start, dtype), T=zeros, W=zeros),
        true_size=jnp.asarray(true_size, dtype),
        noise=None,
        initial_error=jax.tree.map(lambda x: jnp.asarray(x, dtype), error),
        key=jax.random.key(0),
        n_steps=n,
        observer=observer,
        symmetry=jnp.asarray(symmetry, dtype),
    )
    measured = jnp.asarray(recording.ranges)
    truth = sim.GroundTruth(
        origins=origins,
        directions=directions,
        in_view=in_view,
        ranges=measured,
        # Host constants: an eager `jnp.full` compiles a program in every new process.
        incidence=jnp.asarray(np.full((n,), np.nan, dtype)),
        mesh=jnp.asarray(np.full((n,), -1, np.int32)),
        target_pose=true_pose,
    )
    if info is not None:
        info.update(initial_method=method, initial_pose=np.asarray(start), initial_size=size)
    count = int(np.sum(np.asarray(_identify(measured, observer))))
    return sim.observe(
        scenario,
        gains,
        truth,
        measured,
        save=save,
        save_every=save_every,
        max_updates=update_slots(count),
        progress=progress,
    )


def update_slots(count: int) -> int:
    """The observer scan's length for a recording with `count` target steps: `count` rounded
    up to the next of 2^k x (1, 1.25, 1.5, 1.75) (at least 64), so that recordings of about
    the same length share one compiled program (with `simulate`'s rounding to 64, nearly
    every new bag compiled the observer anew, ~10 s; the padding slots cost at most a
    quarter more of the observer's run, ~0.2 s for 4 s of data)."""
    if count <= 64:
        return 64
    octave = 2 ** int(np.floor(np.log2(count)))
    step = octave // 4
    return int(-(-count // step) * step)


# --------------------------------------------------------------------------- what a user sees


def no_return_counts(recording: Recording) -> dict[str, int]:
    """The readings the recording's reader took as no return, by reason (summary.json's
    "no_return"): "readings" (all readings of the scans), "total" (no returns), "nan",
    "pos_inf", "neg_inf", "below_range_min", "above_range_max" (`jaxscan.rosbag`'s reasons,
    each reading under its first), and "missing_revolutions" (revolutions of dropped scans
    inserted without readings, not counted above).

    A ROS bag's counts are `read_bag`'s (metadata["no_return"]); a `.npz` recording stores
    no-returns as NaN only, so its counts are the NaN in-view steps ("nan")."""
    from jaxscan.rosbag import NO_RETURN_REASONS

    counts = recording.metadata.get("no_return")
    if isinstance(counts, dict):
        out = {key: int(counts.get(key, 0)) for key in ("readings", "total", *NO_RETURN_REASONS)}
    else:
        view = np.asarray(recording.in_view)
        nan = int(np.count_nonzero(np.isnan(recording.ranges) & view))
        out = dict.fromkeys(("readings", "total", *NO_RETURN_REASONS), 0)
        out.update(readings=int(np.count_nonzero(view)), total=nan, nan=nan)
    out["missing_revolutions"] = int(recording.metadata.get("missing_revolutions", 0) or 0)
    return out


def roll_pitch_yaw(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in rad (..., 3) of rotation matrices (..., 3, 3), R = Rz(yaw)
    Ry(pitch) Rx(roll) (fixed axes x, y, z: tf2's `Matrix3x3::getRPY`, `tf_echo`'s RPY)."""
    R = np.asarray(R, dtype=np.float64)
    return np.stack(
        [
            np.arctan2(R[..., 2, 1], R[..., 2, 2]),
            np.arctan2(-R[..., 2, 0], np.hypot(R[..., 2, 1], R[..., 2, 2])),
            np.arctan2(R[..., 1, 0], R[..., 0, 0]),
        ],
        axis=-1,
    )


def pose_entry(pose: np.ndarray, frame_id: str | None) -> dict:
    """A pose (4, 4) as a ROS user reads it: position (m), quaternion (x, y, z, w), roll,
    pitch, yaw (deg, `roll_pitch_yaw`), and the frame it is in."""
    from jaxscan.rosbag_messages import matrix_to_quaternion

    pose = np.asarray(pose, dtype=np.float64)
    w, x, y, z = matrix_to_quaternion(pose[None, :3, :3])[0]
    return {
        "frame_id": frame_id,
        "position_m": [float(v) for v in pose[:3, 3]],
        "orientation_xyzw": [float(x), float(y), float(z), float(w)],
        "roll_pitch_yaw_deg": [float(v) for v in np.rad2deg(roll_pitch_yaw(pose[:3, :3]))],
    }


def final_report(recording: Recording, result: sim.SimResult, info: dict | None = None) -> dict:
    """summary.json's description of the estimate, for a ROS user (see README):

    "frames": "world" (the poses' frame: a bag's sensor pose header.frame_id; null for a
    `.npz` recording, whose frame is its {F}), "laser" (the scans' header.frame_id), "target"
    (the estimated body, {B}: the target mesh's frame); "final_estimate": the step, time (s
    from the first scan; "stamp_ns" the ROS time where known), the pose of {B} in "world" and,
    as "in_laser_frame", in the laser frame at that step, and "size_m" (the scale of the unit
    mesh: the cube's edge); "final_truth": the same of the ground truth (null without it),
    "size_m" null when the recording has no target size; "initial_estimate": how it was made
    and its pose and size; "no_return": `no_return_counts`."""
    from jaxscan.lie import quat_to_matrix

    meta = recording.metadata
    world, laser = meta.get("pose_frame"), meta.get("laser_frame")
    if result.history is not None:
        step = int(np.asarray(result.history.steps)[-1])
        pose = np.asarray(result.history.pose)[-1]
        size = float(np.asarray(result.history.size)[-1])
    else:
        step = int(np.asarray(result.final.step))
        pose = np.asarray(result.final.estimate.S)
        size = float(np.asarray(result.final.size))
    step = min(max(step, 0), recording.n_steps - 1)
    sensor = np.eye(4)
    sensor[:3, :3] = np.asarray(quat_to_matrix(np.asarray(recording.sensor_quaternion[step])))
    sensor[:3, 3] = recording.sensor_position[step]
    to_laser = np.linalg.inv(sensor)
    time_s = float(recording.times[step])
    origin = meta.get("ros_time_origin_ns")

    def describe(target_pose, target_size):
        entry = pose_entry(target_pose, world)
        entry["in_laser_frame"] = pose_entry(to_laser @ target_pose, laser)
        entry["size_m"] = target_size
        return entry

    estimate = {"step": step, "time_s": time_s}
    if isinstance(origin, int) and not isinstance(origin, bool):
        estimate["stamp_ns"] = origin + round(time_s * 1e9)
    estimate.update(describe(pose, size))
    truth = None
    if recording.has_truth:
        truth = describe(np.asarray(recording.target_pose[step]), recording.target_size)
    initial = None
    if info:
        initial = {"method": info.get("initial_method")}
        initial.update(pose_entry(info["initial_pose"], world))
        initial["size_m"] = None if info.get("initial_size") is None else info["initial_size"]
    return {
        "frames": {"world": world, "laser": laser, "target": "target"},
        "final_estimate": estimate,
        "final_truth": truth,
        "initial_estimate": initial,
        "no_return": no_return_counts(recording),
    }


def last_sweep_points(
    recording: Recording, result: sim.SimResult, observer: obs.ObserverConfig | None = None
) -> np.ndarray:
    """The target points (m, 3) in {F} of the last pan sweep (a revolution's where the
    sensor does not pan): measured ranges along the recording's rays at the steps the run
    took as the target (`result.is_target`; with save other than "full", `observer.identify`
    of the ranges with `observer`'s thresholds, the default observer's when None)."""
    origins, directions, _ = (np.asarray(a) for a in recording_rays(recording))
    ranges = np.asarray(recording.ranges)
    if result.is_target is not None:
        flags = np.asarray(result.is_target)
    else:
        observer = default_observer() if observer is None else observer
        flags = np.asarray(_identify(jnp.asarray(ranges), observer))
    flags = flags & np.isfinite(ranges)
    n = recording.n_steps
    backwards = first_estimate.sweep_window(np.asarray(recording.sensor_quaternion)[::-1], 0)
    if backwards is None:
        n_scans = recording.scanner.n_scans
        start = (n - 1) // n_scans * n_scans
    else:
        start = n - backwards.stop
    chosen = np.zeros(n, bool)
    chosen[start:] = flags[start:]
    return origins[chosen] + directions[chosen] * ranges[chosen, None]
