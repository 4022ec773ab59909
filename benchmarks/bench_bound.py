"""The Cramér-Rao bound of the default scene, with and without the surface random walk.

Issue 17 sets the default observer's goals against "what the data permit": the bound of the
default scene (range rows only, the noise model's sigma, bias known, orientation and size
jointly, position known) was given as 0.081 deg / 0.039 % at 5 s *without* the walk, and the
default `jaxscan simulate` runs *with* it (eq. 5.4: a +-0.9 mm random walk along each scan
line, restarting where the line reaches a new surface). This script computes both, from the
true rays of `jaxscan.simulate.default_scenario` and a float64 NumPy model written here (not
the observer's code):

- each target ray's range is r = (s/2 - n . o_B) / (n . d_B) to the plane of the face it hits
  (n the face's unit normal in {B}, o_B, d_B the ray in {B}, s the size), so for a body-frame
  rotation R exp(theta^) and a size s + ds: dr/dtheta = (q x n) / (n . d_B) with q the hit in
  {B}, and dr/ds = 1 / (2 n . d_B) (hits move on their face; a ray that would change face is a
  measure-zero set);
- the errors of one run of consecutive target rays of one scan line (the walk's segment) have
  the covariance diag(sigma_k^2) + a^2 (min(i, j) + 1) (element k of a segment holds k + 1
  walk steps, `jaxscan.noise.surface_walk`); runs are independent, and so are the white parts;
- the Fisher information is the sum over runs of J^T C^-1 J (J: (L, 4) for theta and ds), the
  bound its inverse: rms orientation error sqrt(trace of the theta block) (rad -> deg) and rms
  size error sqrt(var ds) / s.

Rays the noise model drops (incidence above 75 deg beyond 0.8 m, `noise.valid`) are left out.

The covariance model is checked against the simulator's own noise (`jaxscan.measure.measure`,
`--draws` noise keys at 5 s, the model's mean subtracted as "bias known"): the linear
estimator that weighs with the exact covariance (generalised least squares at the truth, an
oracle: the true faces and Jacobians) should reach the bound, and the one that weighs each ray
alone by 1 / (sigma^2 + k a^2), k its steps into the target (the recursive observer's walk
weighting, `RecursiveOptions.walk_step`), shows what ignoring the walk's correlation costs.
Writes benchmarks/results/bound.json and bound.md.

    python benchmarks/bench_bound.py [--durations 1 2 5] [--draws 32]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from jaxscan import measure as measure_lib  # noqa: E402
from jaxscan import noise as noise_lib  # noqa: E402
from jaxscan import scenario as scenario_lib  # noqa: E402
from jaxscan import simulate as sim  # noqa: E402

HERE = Path(__file__).resolve().parent
# Issue 17's figure for the default scene at 5 s without the walk: orientation (deg), size (%).
ISSUE_BOUND_5S = {"orientation_deg": 0.081, "size_pct": 0.039}


def target_rows(duration: float):
    """Per target ray of the default scene: (step, Jacobian row (4,), sigma (m)); and the
    noise model's walk step (m)."""
    scenario = sim.default_scenario(duration=duration, variant="recursive", key=0)
    truth = scenario_lib.ground_truth(scenario)
    model = scenario.noise
    ranges = np.asarray(truth.ranges)
    incidence = np.asarray(truth.incidence)
    on_target = (np.asarray(truth.mesh) == 0) & np.isfinite(ranges) & np.asarray(truth.in_view)
    kept = np.asarray(
        noise_lib.valid(model, on_target, ranges, incidence, np.where(on_target, ranges, 0.0))
    )
    steps = np.flatnonzero(kept)
    pose = np.asarray(truth.target_pose)[steps]
    rotation, position = pose[:, :3, :3], pose[:, :3, 3]
    origins = np.asarray(truth.origins)[steps]
    directions = np.asarray(truth.directions)[steps]
    o_body = np.einsum("nji,nj->ni", rotation, origins - position)
    d_body = np.einsum("nji,nj->ni", rotation, directions)
    hit = o_body + ranges[steps, None] * d_body
    size = float(scenario.true_size)
    # The face hit: the axis where |q| reaches s/2 (the cube's faces are x, y, z = +-s/2).
    axis = np.argmax(np.abs(hit), axis=1)
    normal = np.zeros_like(hit)
    normal[np.arange(len(steps)), axis] = np.sign(hit[np.arange(len(steps)), axis])
    assert np.allclose(np.abs(hit[np.arange(len(steps)), axis]), size / 2, atol=1e-9)
    along = np.sum(normal * d_body, axis=1)  # n . d_B < 0: the ray enters through the face
    d_theta = np.cross(hit, normal) / along[:, None]
    d_size = 1.0 / (2.0 * along)
    rows = np.concatenate([d_theta, d_size[:, None]], axis=1)
    sigma = np.asarray(noise_lib.std(model, ranges[steps], incidence[steps]))
    return steps, rows, sigma, float(model.walk_step), size, scenario.scanner.n_scans


def fisher(steps, rows, sigma, walk_step, n_scans) -> np.ndarray:
    """Sum over the walk's segments (runs of consecutive target steps within one scan line)
    of J^T C^-1 J."""
    information = np.zeros((4, 4))
    for segment in _segments(steps, n_scans):
        jacobian = rows[segment]
        k = np.arange(len(segment))
        covariance = np.diag(sigma[segment] ** 2)
        if walk_step > 0:
            covariance = covariance + walk_step**2 * (np.minimum.outer(k, k) + 1.0)
        information += jacobian.T @ np.linalg.solve(covariance, jacobian)
    return information


def _segments(steps, n_scans) -> list[np.ndarray]:
    breaks = np.flatnonzero((np.diff(steps) != 1) | (np.diff(steps // n_scans) != 0)) + 1
    return np.split(np.arange(len(steps)), breaks)


def draws(count: int, duration: float = 5.0) -> dict:
    """rms errors of the two oracle linear estimators over `count` noise keys (module
    docstring): "exact" (whitened by each segment's covariance) and "per ray" (diagonal
    weights 1 / (sigma^2 + k a^2))."""
    steps, rows, sigma, walk_step, size, n_scans = target_rows(duration)
    scenario = sim.default_scenario(duration=duration, variant="recursive", key=0)
    truth = scenario_lib.ground_truth(scenario)
    ranges = np.asarray(truth.ranges)[steps]
    mean = np.asarray(noise_lib.mean(scenario.noise, ranges, np.asarray(truth.incidence)[steps]))
    segments = _segments(steps, n_scans)
    whiten = {"exact": [], "per_ray": []}
    for segment in segments:
        k = np.arange(len(segment))
        covariance = np.diag(sigma[segment] ** 2) + walk_step**2 * (np.minimum.outer(k, k) + 1)
        whiten["exact"].append(np.linalg.inv(np.linalg.cholesky(covariance)))
        whiten["per_ray"].append(np.diag(1 / np.sqrt(sigma[segment] ** 2 + k * walk_step**2)))
    measure = jax.jit(lambda truth, key: measure_lib.measure(scenario, truth, key))
    errors = {name: [] for name in whiten}
    for draw in range(count):
        measured = np.asarray(measure(truth, jax.random.key(1000 + draw)))[steps]
        residual = np.where(np.isfinite(measured), measured - mean - ranges, 0.0)
        for name, maps in whiten.items():
            normal, right = np.zeros((4, 4)), np.zeros(4)
            for segment, whitening in zip(segments, maps, strict=True):
                jacobian, value = whitening @ rows[segment], whitening @ residual[segment]
                normal += jacobian.T @ jacobian
                right += jacobian.T @ value
            solution = np.linalg.solve(normal, right)
            errors[name].append((math.degrees(np.linalg.norm(solution[:3])), solution[3] / size))
    out = {"duration_s": duration, "draws": count}
    for name, values in errors.items():
        values = np.asarray(values)
        out[name] = {
            "orientation_rms_deg": float(np.sqrt(np.mean(values[:, 0] ** 2))),
            "size_rms_pct": float(100 * np.sqrt(np.mean(values[:, 1] ** 2))),
            "orientation_above_0_3_deg": float(np.mean(values[:, 0] > 0.3)),
        }
    return out


def bound(duration: float) -> dict:
    steps, rows, sigma, walk_step, size, n_scans = target_rows(duration)
    out = {"duration_s": duration, "target_rays": int(len(steps))}
    for name, step in (("no_walk", 0.0), ("walk", walk_step)):
        covariance = np.linalg.inv(fisher(steps, rows, sigma, step, n_scans))
        out[name] = {
            "walk_step_m": step,
            "orientation_deg": math.degrees(math.sqrt(np.trace(covariance[:3, :3]))),
            "size_pct": 100 * math.sqrt(covariance[3, 3]) / size,
        }
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[1.0, 2.0, 5.0])
    parser.add_argument("--draws", type=int, default=32, help="noise keys of the check at 5 s")
    parser.add_argument("--results", default=str(HERE / "results"))
    args = parser.parse_args(argv)
    start = time.time()
    results = [bound(d) for d in args.durations]
    check = draws(args.draws) if args.draws > 0 else None
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
    ).stdout.strip()
    report = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "git_commit": commit,
        "machine": f"{platform.machine()}, float64 NumPy",
        "issue_bound_5s_no_walk": ISSUE_BOUND_5S,
        "bounds": results,
        "check_against_the_simulators_noise": check,
        "wall_s": round(time.time() - start, 1),
    }
    folder = Path(args.results)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bound.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = [
        "# Cramér-Rao bound of the default scene (issue 17)",
        "",
        f"{report['date']}, git {commit}, `benchmarks/bench_bound.py` ({report['wall_s']} s). "
        "Range rows only, the noise model's sigma, bias known, orientation and size jointly, "
        "position known; rms errors an unbiased estimator cannot beat. The walk: eq. 5.4's "
        "+-0.9 mm random walk along each scan line's run on the target, as `jaxscan.measure` "
        "draws it (module docstring).",
        "",
        "| duration (s) | target rays | no walk: orient. (deg) | no walk: size (%) "
        "| walk: orient. (deg) | walk: size (%) | walk / no walk (orient., size) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in results:
        a, b = row["no_walk"], row["walk"]
        lines.append(
            f"| {row['duration_s']:g} | {row['target_rays']} | {a['orientation_deg']:.3f} | "
            f"{a['size_pct']:.3f} | {b['orientation_deg']:.3f} | {b['size_pct']:.3f} | "
            f"{b['orientation_deg'] / a['orientation_deg']:.2f}, "
            f"{b['size_pct'] / a['size_pct']:.2f} |"
        )
    lines += [
        "",
        f"Issue 17's figure without the walk at 5 s: {ISSUE_BOUND_5S['orientation_deg']} deg / "
        f"{ISSUE_BOUND_5S['size_pct']} %.",
        "",
    ]
    if check is not None:
        lines += [
            f"Check against the simulator's noise (`jaxscan.measure`, walk on, "
            f"{check['draws']} noise keys, {check['duration_s']:g} s; oracle linear estimators "
            "at the truth, module docstring):",
            "",
            "| weights | orient. rms (deg) | size rms (%) | draws above 0.3 deg |",
            "|---|---|---|---|",
        ]
        for name, text in (("exact", "the segments' covariance"), ("per_ray", "per ray")):
            row = check[name]
            lines.append(
                f"| {text} | {row['orientation_rms_deg']:.3f} | {row['size_rms_pct']:.3f} | "
                f"{row['orientation_above_0_3_deg']:.2f} |"
            )
        lines.append("")
    (folder / "bound.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
