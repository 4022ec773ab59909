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
    measured = jnp.asarray(recording.ranges)
    flags = np.asarray(
        obs.identify(
            measured,
            difference_assumption=observer.difference_assumption,
            range_assumption=observer.range_assumption,
            delta_max=observer.delta_max,
            r_max=observer.r_max,
        )
    )
    if not flags.any():
        raise ValueError(
            "replay: no measurement of the recording is identified as the target; give the "
            "initial estimate in the config ([replay] initial = 'truth') or check [observer]"
        )
    ranges = np.asarray(recording.ranges)
    first = int(np.argmax(flags))
    window = first_estimate.sweep_window(np.asarray(recording.sensor_quaternion), first)
    if window is not None:
        chosen = np.zeros_like(flags)
        chosen[window] = flags[window]
        try:
            lines = np.flatnonzero(chosen) // recording.scanner.n_scans
            fitted = _fit_first_sweep(
                origins[chosen], directions[chosen], ranges[chosen], lines, observer, nominal_size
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


def _fit_first_sweep(origins, directions, ranges, lines, observer, nominal_size):
    """`first_estimate.fit` of the rays' points; with the observer's `bias_model`, fitted again
    on ranges less the model's mean bias at each point's incidence on its fitted face (the
    observer subtracts it too; table 5.1's bias, -18 mm head-on at 0.5 m, would otherwise
    move the first estimate along the rays by about as much)."""
    sensor = origins.mean(axis=0)
    fitted = first_estimate.fit(
        origins + directions * ranges[:, None], sensor, observer.target, nominal_size, lines=lines
    )
    if observer.bias_model is None:
        return fitted
    incidence = np.full(len(ranges), np.nan)
    for normal, members in zip(fitted.normals, fitted.members, strict=True):
        incidence[members] = np.arccos(np.clip(np.abs(directions[members] @ normal), 0.0, 1.0))
    corrected = np.asarray(
        obs.compensate_bias(jnp.asarray(ranges), jnp.asarray(incidence), observer.bias_model)
    )
    return first_estimate.fit(
        origins + directions * corrected[:, None],
        sensor,
        observer.target,
        nominal_size,
        lines=lines,
    )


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

    observer = config_lib.build(config_lib.SimulationConfig())[0].observer
    return dataclasses.replace(observer, target=cube(1.0) if target is None else target)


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
    elif initial == "auto":
        start, size, _ = auto_initial_estimate(recording, observer, nominal_size)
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
        incidence=jnp.full((n,), jnp.nan, dtype),
        mesh=jnp.full((n,), -1, jnp.int32),
        target_pose=true_pose,
    )
    return sim.observe(scenario, gains, truth, measured, save=save, save_every=save_every)
