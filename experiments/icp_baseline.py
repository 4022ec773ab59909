"""The ICP baseline: what a robotics user would run instead of an observer.

Per pan sweep (`sweep_time / dt` steps, see `sweep_groups` for the end), the target's measured
points p = o + r d in {F} (rays flagged as the target by Algorithm 3, `simulate.prepare`) are
registered by point-to-plane ICP (Open3D `registration_icp` with
`TransformationEstimationPointToPlane`) against the known target mesh at its *true* size:
points sampled uniformly over the mesh faces (about `model_spacing` apart) with their face
normals, in {B}. ICP finds T with T p ~ model point, i.e. T = S^-1 ({F} -> {B}), so the pose
estimate is S = T^-1. The first sweep starts from the scenario's initial estimate
(`simulate.initial_estimate`, its size unused), every later one from the previous result.

`bias_compensation=True` subtracts the noise model's mean mu(r, theta) from each measured
range before the points are formed, theta being the incidence of the same ray predicted from
the current ICP pose, as `observer.compensate_bias` does for the observers (rays the
prediction misses are left as measured); with `bias_passes` = 2 (default) each sweep is
registered twice, the second time with the incidence predicted from the first result.

Per sweep the result holds the time of the sweep's last step, the pose, and the errors against
the ground truth at that step with `jaxscan.metrics` (orientation modulo the target's rotation
group, e.g. the cube's 24, and position). Final errors are the last sweep's; settling times use
`metrics.settling_time` (the first time after which |error| stays within 5 % of its initial
value) over the series initial estimate, sweep 1, 2, ... (an initial error of exactly 0, e.g.
the default scene's position, gives a zero band: null unless the error returns to 0). The
runtime per simulated second counts the method's work in the steady state (model sampling,
compensation, ICP), not the simulation of the ranges, the evaluation or compilation.

Run `python -m experiments.icp_baseline [--duration 5] [--faces 1 2 3]` for a JSON summary of
the default scenario with raw and bias-compensated ranges. Open3D is the optional `bench`
extra (`pip install jaxscan[bench]`); it is imported only when ICP runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxscan import metrics
from jaxscan import observer as obs
from jaxscan import simulate as sim
from jaxscan.lie import make_pose

__all__ = [
    "faces_scenario",
    "open3d_problem",
    "run_icp",
    "sample_surface",
    "sweep_groups",
    "sweep_points",
]


def open3d_problem() -> str | None:
    """Why Open3D cannot be used here, or None when it imports.

    Not only "not installed": its wheel links system libraries (libusb-1.0 for its sensor
    support) and, where one is missing, `import open3d` raises OSError, not ImportError."""
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as error:  # pragma: no cover - depends on the environment
        return f"{type(error).__name__}: {error}"
    return None


def _open3d():
    problem = open3d_problem()
    if problem is not None:  # pragma: no cover - depends on the environment
        raise ImportError(
            "experiments.icp_baseline needs Open3D: install the optional extra "
            f"`pip install 'jaxscan[bench]'` (open3d >= 0.18); importing it gave {problem}"
        )
    import open3d

    return open3d


def sweep_groups(
    is_target: np.ndarray, measured: np.ndarray, steps_per_sweep: int
) -> list[tuple[int, np.ndarray]]:
    """The target rays of each pan sweep.

    Arguments:
        is_target: (n,) bool, the flags c of Algorithm 3.
        measured: (n,) measured ranges, m (NaN: none).
        steps_per_sweep: L, the steps of one sweep (>= 1).
    Returns:
        For each sweep k (steps k L .. min((k+1) L, n) - 1): (its last step, the indices of
        its steps flagged as the target with a finite range). A trailing remainder shorter
        than L/2 (a run of whole sweeps rounded to steps) joins the sweep before it.
    """
    is_target = np.asarray(is_target, bool)
    measured = np.asarray(measured)
    if is_target.shape != measured.shape or is_target.ndim != 1:
        raise ValueError(
            f"sweep_groups: is_target {is_target.shape} and measured {measured.shape} must be "
            "equal 1-d shapes"
        )
    if not (isinstance(steps_per_sweep, int | np.integer) and steps_per_sweep >= 1):
        raise ValueError(f"sweep_groups: steps_per_sweep = {steps_per_sweep!r}: must be >= 1")
    n = len(is_target)
    usable = is_target & np.isfinite(measured)
    starts = list(range(0, n, steps_per_sweep))
    if len(starts) > 1 and n - starts[-1] < steps_per_sweep / 2:
        starts.pop()
    stops = [*starts[1:], n]
    return [
        (stop - 1, start + np.nonzero(usable[start:stop])[0])
        for start, stop in zip(starts, stops, strict=True)
    ]


def sweep_points(
    origins: np.ndarray, directions: np.ndarray, ranges: np.ndarray, indices: np.ndarray
) -> np.ndarray:
    """Points o + r d (m, in {F}) of the rays `indices`; (k, 3)."""
    o = np.asarray(origins, np.float64)[indices]
    d = np.asarray(directions, np.float64)[indices]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return o + np.asarray(ranges, np.float64)[indices, None] * d


def sample_surface(
    vertices: np.ndarray, triangles: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Points on a mesh's faces about `spacing` apart (m) and their unit face normals.

    Each triangle gets a regular barycentric grid of m(m+1)/2 points, m = ceil(edge/spacing)
    + 1 for its longest edge, so a coarse mesh is sampled as densely as a fine one and the
    sampling is deterministic.

    Returns:
        points (N, 3) and normals (N, 3) in the mesh's frame.
    """
    vertices = np.asarray(vertices, np.float64)
    triangles = np.asarray(triangles)
    if not spacing > 0:
        raise ValueError(f"sample_surface: spacing = {spacing!r}: must be > 0 m")
    points, normals = [], []
    for a, b, c in vertices[triangles]:
        edge = max(np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c))
        m = int(math.ceil(edge / spacing)) + 1
        i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        keep = i + j <= m - 1
        u = (i[keep] + 1 / 3) / (m + 0.0)
        v = (j[keep] + 1 / 3) / (m + 0.0)
        points.append(a + u[:, None] * (b - a) + v[:, None] * (c - a))
        normal = np.cross(b - a, c - a)
        normals.append(np.broadcast_to(normal / np.linalg.norm(normal), (keep.sum(), 3)))
    return np.concatenate(points), np.concatenate(normals)


@eqx.filter_jit
def _compensate(pose, origins, directions, measured, target, model):
    """Measured ranges less mu(r, theta), theta predicted for each ray in {F} on `target` (at
    its true size) placed at `pose`; rays it misses are left as measured."""
    incidence = obs.predict_hits(pose, jnp.ones((), pose.dtype), origins, directions, target)[1]
    return obs.compensate_bias(measured, incidence, model)


def run_icp(
    scenario: sim.Scenario,
    *,
    bias_compensation: bool = False,
    max_iterations: int = 50,
    distance: float = 0.02,
    model_spacing: float = 2e-3,
    bias_passes: int = 2,
) -> dict[str, Any]:
    """Point-to-plane ICP of each sweep's target points against the true-size mesh.

    Arguments:
        scenario: the simulated experiment (its measured ranges come from `simulate.prepare`).
        bias_compensation: subtract the noise model's mean at the incidence predicted from
            the current ICP pose (needs `scenario.noise`).
        max_iterations: ICP iterations a sweep.
        distance: ICP's largest correspondence distance, m.
        model_spacing: spacing of the points sampled on the model's faces, m.
        bias_passes: with `bias_compensation`, ICP runs this many times a sweep, each pass
            predicting the incidence from the pose the previous one found (the first from the
            pose the sweep starts from). Measured on the default scene (3 faces, 20 deg off,
            Hokuyo noise without the walk): the first sweep ends 2.4 deg / 7.1 mm off with
            one pass, 0.76 deg / 1.2 mm with two.
    Returns:
        A JSON-ready dict: "sweeps" (per sweep: index, time_s, n_points, pose (4x4 list, {B}
        in {F}), orientation_error_deg, position_error_m, fitness, inlier_rmse_m),
        "final_orientation_error_deg", "final_position_error_m", "settling_time_s"
        {"orientation", "position"} (null: never), "runtime_per_simulated_second_s",
        "duration_s", "bias_compensation", "n_sweeps".
    """
    if bias_compensation and scenario.noise is None:
        raise ValueError("run_icp: bias_compensation needs a scenario noise model (noise is None)")
    if not (isinstance(max_iterations, int) and max_iterations >= 1):
        raise ValueError(f"run_icp: max_iterations = {max_iterations!r}: must be an int >= 1")
    if not distance > 0:
        raise ValueError(f"run_icp: distance = {distance!r}: must be > 0 m")
    if not (isinstance(bias_passes, int) and bias_passes >= 1):
        raise ValueError(f"run_icp: bias_passes = {bias_passes!r}: must be an int >= 1")
    o3d = _open3d()
    truth, measured, is_target = sim.prepare(scenario)
    origins = np.asarray(truth.origins, np.float64)
    directions = np.asarray(truth.directions, np.float64)
    measured = np.asarray(measured, np.float64)
    true_poses = np.asarray(truth.target_pose, np.float64)
    symmetry = np.asarray(scenario.symmetry, np.float64)
    dt = scenario.scanner.dt
    steps_per_sweep = max(1, int(round(scenario.scanner.sweep_time / dt)))
    groups = sweep_groups(np.asarray(is_target), measured, steps_per_sweep)

    # Only the method's own work is timed (model, compensation, ICP), not the evaluation.
    initial, _ = sim.initial_estimate(scenario)
    pose = np.asarray(initial.S, np.float64)
    started = time.perf_counter()
    true_size = float(scenario.true_size)
    vertices = np.asarray(scenario.target.vertices, np.float64) * true_size
    model_points, model_normals = sample_surface(
        vertices, np.asarray(scenario.target.triangles), model_spacing
    )
    model = o3d.geometry.PointCloud()
    model.points = o3d.utility.Vector3dVector(model_points)
    model.normals = o3d.utility.Vector3dVector(model_normals)
    target_mesh = eqx.tree_at(
        lambda m: m.vertices, scenario.target, jnp.asarray(vertices, scenario.motion.S.dtype)
    )
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=max_iterations)
    work = time.perf_counter() - started

    def errors(estimate: np.ndarray, step: int) -> tuple[float, float]:
        true = true_poses[step]
        angle = metrics.orientation_error(estimate[:3, :3], true[:3, :3], symmetry)
        position = metrics.position_error(estimate[:3, 3], true[:3, 3])
        return float(angle), float(position)

    series = [errors(pose, 0)]
    times = [0.0]
    sweeps = []

    def compensated(rays: np.ndarray, pose: np.ndarray) -> np.ndarray:
        # Padded to a multiple of 1024 rays, so one compilation serves every sweep.
        padded = np.resize(rays, 1024 * max(1, -(-len(rays) // 1024)))
        dtype = scenario.motion.S.dtype
        corrected = _compensate(
            jnp.asarray(pose, dtype),
            jnp.asarray(origins[padded], dtype),
            jnp.asarray(directions[padded], dtype),
            jnp.asarray(measured[padded], dtype),
            target_mesh,
            scenario.noise,
        )
        ranges = measured.copy()
        ranges[rays] = np.asarray(corrected)[: len(rays)]
        return ranges

    if bias_compensation and groups:
        # Compiled before the timed work: the runtime is the steady state's.
        compensated(groups[0][1], pose)

    passes = bias_passes if bias_compensation else 1
    for index, (last_step, rays) in enumerate(groups):
        fitness = rmse = float("nan")
        if len(rays) >= 6:
            started = time.perf_counter()
            for _ in range(passes):
                ranges = compensated(rays, pose) if bias_compensation else measured
                source = o3d.geometry.PointCloud()
                source.points = o3d.utility.Vector3dVector(
                    sweep_points(origins, directions, ranges, rays)
                )
                result = o3d.pipelines.registration.registration_icp(
                    source, model, distance, np.linalg.inv(pose), estimation, criteria
                )
                pose = np.linalg.inv(np.asarray(result.transformation))
            fitness, rmse = float(result.fitness), float(result.inlier_rmse)
            work += time.perf_counter() - started
        angle, position = errors(pose, last_step)
        series.append((angle, position))
        times.append(last_step * dt)
        sweeps.append(
            {
                "index": index,
                "time_s": last_step * dt,
                "n_points": int(len(rays)),
                "pose": pose.tolist(),
                "orientation_error_deg": math.degrees(angle),
                "position_error_m": position,
                "fitness": fitness,
                "inlier_rmse_m": rmse,
            }
        )
    values = np.asarray(series)
    settling = metrics.settling_time(jnp.asarray(values.T), jnp.asarray(times))
    duration = scenario.n_steps * dt
    return {
        "sweeps": sweeps,
        "n_sweeps": len(sweeps),
        "duration_s": duration,
        "bias_compensation": bool(bias_compensation),
        "final_orientation_error_deg": math.degrees(values[-1, 0]),
        "final_position_error_m": float(values[-1, 1]),
        "settling_time_s": {
            name: (float(t) if np.isfinite(float(t)) else None)
            for name, t in zip(("orientation", "position"), np.asarray(settling), strict=True)
        },
        "runtime_per_simulated_second_s": work / duration,
    }


def faces_scenario(faces: int, **kwargs) -> sim.Scenario:
    """`simulate.default_scenario(**kwargs)` with the cube turned to show 1, 2 or 3 faces."""
    rotation = {
        1: jnp.eye(3),
        2: sim.two_faces_rotation(),
        3: sim.three_faces_rotation(),
    }
    if faces not in rotation:
        raise ValueError(f"faces = {faces!r}: allowed 1, 2, 3")
    scenario = sim.default_scenario(**kwargs)
    pose = make_pose(rotation[faces], scenario.motion.S[:3, 3]).astype(scenario.motion.S.dtype)
    return eqx.tree_at(lambda s: s.motion.S, scenario, pose)


def _summary(result: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in result.items() if key != "sweeps"} | {
        "sweep_errors_deg_m": [
            [round(s["orientation_error_deg"], 4), round(s["position_error_m"], 6)]
            for s in result["sweeps"]
        ]
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds")
    parser.add_argument("--faces", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--no-noise", action="store_true", help="ground-truth ranges")
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--distance", type=float, default=0.02, help="m")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    out: dict[str, Any] = {}
    for faces in args.faces:
        scenario = faces_scenario(faces, noise=not args.no_noise, duration=args.duration)
        for compensate in (False, True) if not args.no_noise else (False,):
            result = run_icp(
                scenario,
                bias_compensation=compensate,
                max_iterations=args.max_iterations,
                distance=args.distance,
            )
            out[f"{faces}_faces_{'compensated' if compensate else 'raw'}"] = _summary(result)
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
