"""The goals of the robust-observer and Gauss-Newton issues, measured (a benchmark, not a test).

    python -m experiments.goals [--out DIR] [--quick] [--only ID ...]

Every row runs the same scenario with the thesis observer (its THESIS-NOTES gains), the
default observer ("recursive", its default gains and options on the row's paths), the
robust observer and the Gauss-Newton observer (their default gains on the same update paths,
with the row's per-variant windows and gain overrides), and the EKF baseline where it is
available, and checks the row's goal on the variant the goal is about and on the default
observer (`_with_default_observer`); GOALS.md also sets each default-observer value against
the better of robust and Gauss-Newton (issue 17), and the comparison's moving cases against
issue 17's 0.5 deg / 1 mm (`MOVING_GOAL`). "Noise" is the Hokuyo model of tables 5.1/5.2
with b_01 = 0 (the noise the goals were measured with, without the surface walk); rows marked
"walk" add the surface random walk.

Outputs (atomically): `DIR/goals.json` (every value and verdict), `DIR/GOALS.md` (the table,
linked figures) and `DIR/figures/<row>.png` (error against time for each variant).

Values: "late" is the mean over the last quarter of the run (the floor, not one noisy
sample); settling times are the `jaxscan.simulate` ones (5 % band, inf: never).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jaxscan import _files, recursive
from jaxscan import config as config_lib
from jaxscan import simulate as sim

ROTATION_10_DEG_S = [0.0, 0.0, math.radians(10.0), 0.0, 0.0, 0.0]
POSITION_2CM = [0.02 / math.sqrt(3.0)] * 3

# The gain paths of each row, per variant. Thesis values are THESIS-NOTES's (R 0.005, s 0.003,
# p 0.0005); the others are the variants' defaults on the same paths.
THESIS = {"R": 0.005, "omega": 0.0, "alpha": 0.0, "p": 0.0005, "v": 0.0, "a": 0.0, "s": 0.003}
ROBUST = {"R": 0.02, "omega": 0.0, "alpha": 0.0, "p": 0.02, "v": 0.0, "a": 0.0, "s": 0.02}
GAUSS_NEWTON = {"R": 0.1, "omega": 0.0, "alpha": 0.0, "p": 0.1, "v": 0.0, "a": 0.0, "s": 0.1}
EKF = {"R": 1.0, "omega": 1.0, "alpha": 0.0, "p": 1.0, "v": 1.0, "a": 0.0, "s": 1.0}
# The default observer: its default gains, and its twist paths (off by default) at
# `recursive.TWIST_GAIN` where a row turns them on.
RECURSIVE = {**ROBUST, "omega": recursive.TWIST_GAIN, "v": recursive.TWIST_GAIN}
VARIANT_GAINS = {
    "thesis": THESIS,
    "robust": ROBUST,
    "gauss_newton": GAUSS_NEWTON,
    "ekf": EKF,
    "recursive": RECURSIVE,
}


@dataclass(frozen=True)
class Check:
    """One goal: `metric` of `variant` must be <= `limit` (or >= for `at_least`)."""

    variant: str
    metric: str
    limit: float
    at_least: bool = False
    text: str = ""


@dataclass(frozen=True)
class Row:
    """One scenario of the goal tables."""

    id: str
    issue: int
    description: str
    config: dict[str, Any]
    paths: tuple[str, ...]
    checks: tuple[Check, ...]
    thesis_measured: str = ""
    gain_overrides: dict[str, dict[str, float]] = field(default_factory=dict)
    observer_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    duration: float = 5.0


def _base(faces=3, noise=True, walk=False, motion=None, **error) -> dict[str, Any]:
    initial = {"rotation_deg": 0.0, "position": [0.0, 0.0, 0.0], "size": 0.0}
    initial.update(error)
    return {
        "scene": {"faces_visible": faces},
        "motion": motion or {"kind": "stationary"},
        "noise": {"model": "hokuyo_ubg04lx" if noise else "none", "walk": walk},
        "initial_error": initial,
    }


# Pose and size together: a longer window (2048 rays, about 2.2 s). With 2 faces, size rests
# on the silhouettes, and the cube's left and right edges fall at the same place between two
# beams every revolution (the beam grid repeats), which biases their mid-rays (measured
# without noise: +0.57 % size at 1024 rays); the top and bottom edges are crossed at changing
# heights and unbiased but rare, and 2048 rays hold enough of them (0.16-0.23 % late size on 3
# noise keys, both observers). The 3-face row uses the same window.
POSE_SIZE_WINDOW = {"robust": {"window_size": 2048}, "gauss_newton": {"window_size": 2048}}

ROWS = (
    Row(
        "orientation_3faces_noise",
        8,
        "orientation, 3 faces, noise, from 20 deg",
        _base(rotation_deg=20.0),
        ("R",),
        (Check("robust", "late_orientation_deg", 0.5, text="<= 0.5 deg"),),
        "floor 12.4 deg (2.5 deg with the pi/4 rule off)",
    ),
    Row(
        "size_3faces_noise",
        8,
        "size, 3 faces, noise, from +30 %",
        _base(size=0.3),
        ("s",),
        (Check("robust", "late_size_pct", 0.5, text="<= 0.5 %"),),
        "2.5-4.2 %",
    ),
    Row(
        "size_1face_noise",
        8,
        "size, 1 face head-on, noise, from +30 %",
        _base(faces=1, size=0.3),
        ("s",),
        (Check("robust", "late_size_pct", 0.5, text="<= 0.5 %"),),
        "+14 % (the -18 mm mean bias)",
    ),
    Row(
        "position_1face_noise",
        8,
        "position, 1 face, noise, from 2 cm",
        _base(faces=1, position=POSITION_2CM),
        ("p",),
        (Check("robust", "late_position_mm", 3.0, text="<= 3 mm"),),
        "13.8 mm (bias)",
    ),
    Row(
        "orientation_rotating_no_noise",
        8,
        "orientation, cube rotating 10 deg/s, no noise, from 20 deg",
        _base(noise=False, motion={"kind": "twist", "twist": ROTATION_10_DEG_S}, rotation_deg=20.0),
        ("R", "omega"),
        (Check("robust", "second_half_mean_orientation_deg", 1.0, text="mean <= 1 deg"),),
        "sawtooth 1.8-7.9 deg, mean 4.9 deg",
        gain_overrides={
            "thesis": {"omega": 0.0},
            "robust": {"omega": 0.01},
            "gauss_newton": {"omega": 0.1},
        },
        # A moving target: for Gauss-Newton a short window (about 4 revolutions) keeps the
        # lag small; robust measures the twist from its window's plane rates (full window).
        observer_overrides={"gauss_newton": {"window_size": 128}},
    ),
    Row(
        "orientation_size_strong_gains",
        8,
        "orientation + size with strong gains (20x the defaults), noise, from 20 deg, -30 %",
        _base(rotation_deg=20.0, size=-0.3),
        ("R", "s"),
        (Check("robust", "min_size_mm", 5.0, at_least=True, text="never below the 5 mm floor"),),
        "size driven negative (-101 %)",
        gain_overrides={
            "thesis": {"R": 0.1, "s": 0.06},
            "robust": {"R": 0.4, "s": 0.4},
            "gauss_newton": {"R": 2.0, "s": 2.0},
        },
        duration=3.0,
    ),
    Row(
        "pose_size_3faces_noise",
        9,
        "pose + size, 3 faces, noise, from 20 deg, 2 cm, +30 %",
        _base(rotation_deg=20.0, position=POSITION_2CM, size=0.3),
        ("R", "p", "s"),
        (
            Check("gauss_newton", "late_orientation_deg", 0.3, text="<= 0.3 deg"),
            Check("gauss_newton", "late_position_mm", 1.0, text="<= 1 mm"),
            Check("gauss_newton", "late_size_pct", 0.5, text="<= 0.5 %"),
        ),
        "position diverges (110-140 mm)",
        observer_overrides=POSE_SIZE_WINDOW,
    ),
    Row(
        "pose_size_2faces_noise",
        9,
        "pose + size, 2 faces, noise, from 20 deg, 2 cm, +30 %",
        _base(faces=2, rotation_deg=20.0, position=POSITION_2CM, size=0.3),
        ("R", "p", "s"),
        (
            Check("gauss_newton", "late_orientation_deg", 0.5, text="<= 0.5 deg"),
            Check("gauss_newton", "late_position_mm", 2.0, text="<= 2 mm"),
            Check("gauss_newton", "late_size_pct", 0.5, text="<= 0.5 %"),
        ),
        "position diverges (110-140 mm)",
        observer_overrides=POSE_SIZE_WINDOW,
    ),
    Row(
        "orientation_size_3faces_noise",
        9,
        "orientation + size, 3 faces, noise, from 20 deg, +30 %: settling",
        _base(rotation_deg=20.0, size=0.3),
        ("R", "s"),
        (
            Check("robust", "settling_orientation_s", 2.5, text="settles (<= 2.5 s)"),
            Check("gauss_newton", "settling_orientation_s", 2.5, text="settles (<= 2.5 s)"),
        ),
        "",
    ),
    Row(
        "orientation_size_3faces_walk",
        8,
        "orientation + size, 3 faces, noise with the surface walk, from 20 deg, +30 %",
        _base(walk=True, rotation_deg=20.0, size=0.3),
        ("R", "s"),
        (),
        "(the walk was not in the goals' noise)",
    ),
)


def _with_default_observer(row: Row) -> Row:
    """`row` with a twin of each of its checks on the default observer ("recursive"), at
    its default options and gains (issue 17: every goal row with the defaults; the row
    only picks the paths): one per distinct metric and limit."""
    twins, seen = [], set()
    for check in row.checks:
        if check.variant == "recursive" or (check.metric, check.limit) in seen:
            continue
        seen.add((check.metric, check.limit))
        twins.append(dataclasses.replace(check, variant="recursive"))
    return dataclasses.replace(row, checks=row.checks + tuple(twins))


ROWS = tuple(_with_default_observer(row) for row in ROWS)

# The observers whose per-row settings (windows, gain overrides) the default observer is
# compared with, row by row (issue 17: at least as good as the best of them).
REFERENCE_VARIANTS = ("robust", "gauss_newton")


# Issue 9's comparison: every observer and sweep-wise ICP, 1-3 faces, three motions, noise.
TRANSLATION_5MM_S = [0.0, 0.0, 0.0, 0.0, 0.005, 0.0]
COMPARISON_MOTIONS = {
    "stationary": {"kind": "stationary"},
    "rotating": {"kind": "twist", "twist": ROTATION_10_DEG_S},
    "translating": {"kind": "twist", "twist": TRANSLATION_5MM_S},
}
COMPARISON_DURATION = 3.0
# --quick (CI's smoke run): 3 faces only and 1-s runs. Every observer runs each case twice (the
# first call compiles, the second is timed), and the windowed ones cost 2-2.5 s a simulated
# second: measured on the 2-core machine, cache off, the 15 quick runs took 236 s at 3 s and
# 175 s at 1 s (CI's reproduce --quick 419 -> 360 s).
QUICK_COMPARISON_DURATION = 1.0
# Pose and size through the screw for every observer; the EKF (its constant-velocity model),
# robust (its plane rates, `window_fit.fit_rates`) and recursive (the same rates from its
# statistics, at `recursive.TWIST_GAIN`) also estimate the twist. Gauss-Newton's
# twist parameters were measured unstable with pose and size corrected together (diverged,
# also on the stationary cube), so its twist path is off here, like the thesis's.
COMPARISON_GAINS = {
    "thesis": {"R": 0.005, "p": 0.0005, "s": 0.003, "omega": 0.0, "v": 0.0},
    "robust": {"R": 0.02, "p": 0.02, "s": 0.02, "omega": 0.01, "v": 0.01},
    "gauss_newton": {"R": 0.1, "p": 0.1, "s": 0.1, "omega": 0.0, "v": 0.0},
    "ekf": {"R": 1.0, "p": 1.0, "s": 1.0, "omega": 1.0, "v": 1.0},
    "recursive": {
        "R": 0.02,
        "p": 0.02,
        "s": 0.02,
        "omega": recursive.TWIST_GAIN,
        "v": recursive.TWIST_GAIN,
    },
}


def comparison_config(
    faces: int, motion: str, variant: str, duration: float = COMPARISON_DURATION
) -> config_lib.SimulationConfig:
    """Issue 9's comparison case: noise, from 20 deg, 2 cm, +30 %, the observer not told the
    motion, `duration` s; Gauss-Newton uses a window of 128 rays on moving cases."""
    data = _base(
        faces=faces,
        motion=COMPARISON_MOTIONS[motion],
        rotation_deg=20.0,
        position=POSITION_2CM,
        size=0.3,
    )
    data["observer"] = {"variant": variant}
    if variant == "thesis":
        data["observer"]["bias_compensation"] = False
    if motion != "stationary" and variant == "gauss_newton":
        data["observer"]["window_size"] = 128
    gains = {"alpha": 0.0, "a": 0.0, **COMPARISON_GAINS[variant]}
    data["gains"] = gains
    data["run"] = {"duration": duration, "save": "decimated", "save_every": 64}
    return config_lib.config_from_dict(data)


def _release_compiled() -> None:
    """Drop JAX's compiled programs: every run here compiles its own, and a long run of them
    once failed with "LLVM compilation error: Cannot allocate memory" (memory maps)."""
    import jax

    jax.clear_caches()


def _timed(function):
    """Run twice (the first compiles), return the second result and its wall time."""
    function()
    started = time.perf_counter()
    result = function()
    return result, time.perf_counter() - started


def run_comparison(quick: bool = False) -> list[dict[str, Any]]:
    """Every observer and ICP on 1-3 faces x stationary/rotating/translating, with noise,
    `COMPARISON_DURATION` s (`quick`: 3 faces only, `QUICK_COMPARISON_DURATION` s)."""
    import jax

    records = []
    faces_list = (3,) if quick else (1, 2, 3)
    duration = QUICK_COMPARISON_DURATION if quick else COMPARISON_DURATION
    for faces in faces_list:
        for motion in COMPARISON_MOTIONS:
            for variant in _available_variants():
                config = comparison_config(faces, motion, variant, duration)
                scenario, gains = config_lib.build(config)

                def go(scenario=scenario, gains=gains):
                    result = sim.simulate(scenario, gains, save="summary")
                    return jax.block_until_ready(result)

                result, wall = _timed(go)
                _release_compiled()
                summary = sim.summary_to_dict(result.summary)
                records.append(
                    {
                        "faces": faces,
                        "motion": motion,
                        "method": variant,
                        "duration_s": duration,
                        "final_orientation_deg": summary["final_orientation_error_deg"],
                        "final_position_mm": 1e3 * summary["final_position_error_m"],
                        "final_size_pct": 100 * summary["final_size_error_rel"],
                        "settling_s": summary["settling_time_s"],
                        "runtime_per_simulated_s": wall / duration,
                    }
                )
                print(f"  comparison {records[-1]}", file=sys.stderr, flush=True)
            icp = _icp(faces, motion, duration)
            if icp is not None:
                records.append(icp)
                print(f"  comparison {records[-1]}", file=sys.stderr, flush=True)
    return records


def _icp(faces: int, motion: str, duration: float) -> dict[str, Any] | None:
    """Sweep-wise point-to-plane ICP (Open3D, bias compensated, true size), if installed."""
    from experiments import icp_baseline

    if icp_baseline.open3d_problem() is not None:
        return None

    scenario, _ = config_lib.build(comparison_config(faces, motion, "robust", duration))
    result = icp_baseline.run_icp(scenario, bias_compensation=True)
    return {
        "faces": faces,
        "motion": motion,
        "method": "icp (true size)",
        "duration_s": duration,
        "final_orientation_deg": result["final_orientation_error_deg"],
        "final_position_mm": 1e3 * result["final_position_error_m"],
        "final_size_pct": 0.0,
        "settling_s": {**result["settling_time_s"], "size": None},
        "runtime_per_simulated_s": result["runtime_per_simulated_second_s"],
    }


def comparison_markdown(records: list[dict[str, Any]]) -> list[str]:
    # The runs' duration, as recorded (records written before it was recorded: 3 s).
    durations = sorted({r.get("duration_s", COMPARISON_DURATION) for r in records})
    duration_text = " / ".join(f"{d:g}" for d in durations)
    lines = [
        "## Issue 9: thesis / recursive / robust / Gauss-Newton / EKF / ICP",
        "",
        f"Noise (no walk), {duration_text} s, from 20 deg, 2 cm, +30 %; pose and size "
        "corrected through the screw, the motion unknown to the observers (the EKF, robust and "
        "recursive also estimate the twist); rotating 10 deg/s about the body z axis, "
        "translating 5 mm/s along body y. "
        "ICP registers each pan sweep against the true-size cube (bias subtracted), from the "
        "previous sweep's result. Runtime: wall seconds per simulated second, batch 1, "
        "compiled.",
        "",
        "| faces | motion | method | orientation (deg) | position (mm) | size (%) "
        "| settling o/p/s (s) | runtime (s/s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        settle = "/".join(
            "never" if r["settling_s"].get(q) is None else f"{r['settling_s'][q]:.2f}"
            for q in ("orientation", "position", "size")
        )
        lines.append(
            f"| {r['faces']} | {r['motion']} | {r['method']} | {_fmt(r['final_orientation_deg'])} "
            f"| {_fmt(r['final_position_mm'])} | {_fmt(r['final_size_pct'])} | {settle} "
            f"| {r['runtime_per_simulated_s']:.3g} |"
        )
    return lines + [""]


# Issue 17's goal for the default observer on the moving comparison cases (twist paths on at
# `recursive.TWIST_GAIN`, every other gain and option its default).
MOVING_GOAL = {"final_orientation_deg": 0.5, "final_position_mm": 1.0}


def moving_goal_verdicts(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Issue 17's moving-target goal on the comparison's recursive records (rotating and
    translating, 1-3 faces): orientation <= 0.5 deg and position <= 1 mm, final."""
    verdicts = []
    for r in records:
        if r["method"] != "recursive" or r["motion"] == "stationary":
            continue
        met = all(r[metric] <= limit for metric, limit in MOVING_GOAL.items())
        verdicts.append(
            {
                "faces": r["faces"],
                "motion": r["motion"],
                "orientation_deg": r["final_orientation_deg"],
                "position_mm": r["final_position_mm"],
                "met": bool(met),
            }
        )
    return verdicts


def default_observer_verdicts(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each row's default-observer ("recursive") checks against the best value of
    `REFERENCE_VARIANTS` (their per-row settings) on the same metric: as good or better?"""
    out = []
    for row in rows:
        for verdict in row["verdicts"]:
            if verdict["variant"] != "recursive":
                continue
            pick = max if verdict["at_least"] else min
            references = {
                variant: row["metrics"][variant][verdict["metric"]]
                for variant in REFERENCE_VARIANTS
                if variant in row["metrics"]
            }
            if not references:
                continue
            best_variant = pick(references, key=references.get)
            best = references[best_variant]
            value = verdict["value"]
            as_good = value >= best if verdict["at_least"] else value <= best
            out.append(
                {
                    "row": row["id"],
                    "metric": verdict["metric"],
                    "recursive": value,
                    "best_reference": best,
                    "best_variant": best_variant,
                    "as_good": bool(as_good),
                }
            )
    return out


def _gains(row: Row, variant: str) -> dict[str, float]:
    base = VARIANT_GAINS[variant]
    gains = {name: (base[name] if name in row.paths else 0.0) for name in base}
    gains.update(row.gain_overrides.get(variant, {}))
    return gains


def _config(row: Row, variant: str, duration: float) -> config_lib.SimulationConfig:
    data = copy.deepcopy(row.config)
    data["observer"] = {"variant": variant}
    if variant == "thesis":
        data["observer"]["bias_compensation"] = False
    data["observer"].update(row.observer_overrides.get(variant, {}))
    data["gains"] = _gains(row, variant)
    data["run"] = {"duration": duration, "save": "decimated", "save_every": 64}
    return config_lib.config_from_dict(data)


def _metrics(result: sim.SimResult, start_size: float) -> dict[str, float]:
    history = result.history
    times = np.asarray(history.times)
    orientation = np.rad2deg(np.asarray(history.orientation_error))
    position = 1e3 * np.asarray(history.position_error)
    size = 100 * np.asarray(history.size_error)
    late = times >= 0.75 * times[-1]
    second_half = times >= 0.5 * times[-1]
    summary = result.summary

    def settling(value):
        value = float(value)
        return value if math.isfinite(value) else math.inf

    return {
        "final_orientation_deg": float(np.rad2deg(summary.final_orientation_error)),
        "final_position_mm": 1e3 * float(summary.final_position_error),
        "final_size_pct": 100 * float(summary.final_size_error),
        "late_orientation_deg": float(np.mean(orientation[late])),
        "late_position_mm": float(np.mean(position[late])),
        "late_size_pct": float(np.mean(np.abs(size[late]))),
        "second_half_mean_orientation_deg": float(np.mean(orientation[second_half])),
        "min_size_mm": 1e3 * float(np.min(np.asarray(history.size))),
        "settling_orientation_s": settling(summary.settling_orientation),
        "settling_position_s": settling(summary.settling_position),
        "settling_size_s": settling(summary.settling_size),
    }


def _available_variants() -> list[str]:
    variants = ["thesis", "recursive", "robust", "gauss_newton"]
    try:
        import jaxscan.ekf  # noqa: F401
    except ImportError:
        return variants
    return variants + ["ekf"]


def run_row(row: Row, variants: list[str], duration: float) -> dict[str, Any]:
    """Simulate `row` with each variant; metrics, histories for the figure, wall times."""
    out: dict[str, Any] = {"metrics": {}, "series": {}, "wall_time_s": {}, "gains": {}}
    for variant in variants:
        config = _config(row, variant, duration)
        scenario, gains = config_lib.build(config)
        started = time.perf_counter()
        result = sim.simulate(scenario, gains, save="decimated", save_every=64)
        result.summary.final_size_error.block_until_ready()
        wall = time.perf_counter() - started
        _release_compiled()
        out["metrics"][variant] = _metrics(result, float(scenario.true_size))
        out["wall_time_s"][variant] = wall
        out["gains"][variant] = _gains(row, variant)
        history = result.history
        out["series"][variant] = {
            "time": np.asarray(history.times),
            "orientation_deg": np.rad2deg(np.asarray(history.orientation_error)),
            "position_mm": 1e3 * np.asarray(history.position_error),
            "size_pct": 100 * np.asarray(history.size_error),
        }
        print(
            f"  {row.id} {variant}: "
            + ", ".join(f"{k} {v:.3g}" for k, v in out["metrics"][variant].items())
            + f" ({wall:.1f} s)",
            file=sys.stderr,
            flush=True,
        )
    return out


def _verdicts(row: Row, metrics: dict[str, dict[str, float]]) -> list[dict[str, Any]]:
    verdicts = []
    for check in row.checks:
        if check.variant not in metrics:
            continue  # not run (`run(variants=...)`)
        value = metrics[check.variant].get(check.metric, math.nan)
        ok = value >= check.limit if check.at_least else value <= check.limit
        verdicts.append(
            {
                "variant": check.variant,
                "metric": check.metric,
                "limit": check.limit,
                "at_least": check.at_least,
                "goal": check.text,
                "value": value,
                "met": bool(ok),
            }
        )
    return verdicts


def _figure(path: Path, row: Row, series: dict[str, dict[str, np.ndarray]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("orientation_deg", "orientation error (deg)", "R" in row.paths or "omega" in row.paths)
    ]
    panels += [("position_mm", "position error (mm)", "p" in row.paths)]
    panels += [("size_pct", "size error (%)", "s" in row.paths)]
    panels = [p for p in panels if p[2]]
    figure, axes = plt.subplots(len(panels), 1, figsize=(7, 2.6 * len(panels)), squeeze=False)
    for axis, (key, label, _) in zip(axes[:, 0], panels, strict=True):
        for variant, data in series.items():
            axis.plot(data["time"], data[key], label=variant, linewidth=1)
        axis.set_ylabel(label)
        axis.set_yscale("symlog", linthresh=0.1)
        axis.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title(row.description, fontsize=9)
    figure.tight_layout()
    _files.write_figure(path, figure)
    plt.close(figure)


def _fmt(value: float) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "never"
    return f"{value:.3g}"


def markdown(results: dict[str, Any]) -> str:
    """GOALS.md: one table per issue, then the verdicts."""
    lines = ["# Goals of the default (recursive), robust and Gauss-Newton observers, measured", ""]
    lines.append(
        f"Duration {results['duration_s']} s per run; noise = Hokuyo tables 5.1/5.2 (b_01 = 0) "
        "without the surface walk unless the row says walk. 'late' = mean over the last "
        "quarter of the run. Written by `python -m experiments.goals`."
    )
    lines.append("")
    met = sum(v["met"] for r in results["rows"] for v in r["verdicts"])
    total = sum(len(r["verdicts"]) for r in results["rows"])
    lines.append(f"**{met} of {total} goals met.**")
    lines.append("")
    header = "| case | variant | orientation late (deg) | position late (mm) | size late (%) "
    header += "| settling o/p/s (s) | min size (mm) | wall (s) |"
    for issue in (8, 9):
        lines += [f"## Issue {issue}", "", header, "|---|---|---|---|---|---|---|---|"]
        for row in (r for r in results["rows"] if r["issue"] == issue):
            for variant, m in row["metrics"].items():
                settle = "/".join(
                    _fmt(m[k])
                    for k in ("settling_orientation_s", "settling_position_s", "settling_size_s")
                )
                lines.append(
                    f"| {row['description']} | {variant} | {_fmt(m['late_orientation_deg'])} "
                    f"| {_fmt(m['late_position_mm'])} | {_fmt(m['late_size_pct'])} | {settle} "
                    f"| {_fmt(m['min_size_mm'])} | {row['wall_time_s'][variant]:.1f} |"
                )
        lines.append("")
    lines += ["## Verdicts", "", "| case | thesis (reference) | goal | variant | value | met |"]
    lines.append("|---|---|---|---|---|---|")
    for row in results["rows"]:
        for verdict in row["verdicts"]:
            lines.append(
                f"| {row['id']} | {row['thesis_measured']} | {verdict['goal']} "
                f"| {verdict['variant']} | {_fmt(verdict['value'])} "
                f"| {'yes' if verdict['met'] else '**no**'} |"
            )
    against = default_observer_verdicts(results["rows"])
    if against:
        better = sum(a["as_good"] for a in against)
        lines += [
            "",
            "## The default observer against the best of robust / Gauss-Newton",
            "",
            "Issue 17: the default observer (`recursive`, its default options and gains; the "
            "row picks the paths only) on each goal metric, against the better of robust and "
            "Gauss-Newton with their per-row settings (windows, gain overrides). "
            f"**As good or better on {better} of {len(against)}.**",
            "",
            "| case | metric | recursive | best of robust / Gauss-Newton | as good |",
            "|---|---|---|---|---|",
        ]
        for a in against:
            lines.append(
                f"| {a['row']} | {a['metric']} | {_fmt(a['recursive'])} "
                f"| {_fmt(a['best_reference'])} ({a['best_variant']}) "
                f"| {'yes' if a['as_good'] else '**no**'} |"
            )
    if results.get("comparison"):
        lines += ["", *comparison_markdown(results["comparison"])]
        moving = moving_goal_verdicts(results["comparison"])
        if moving:
            met_moving = sum(m["met"] for m in moving)
            lines += [
                "## Issue 17: moving targets, default observer",
                "",
                "The comparison's recursive runs (twist paths on at `recursive.TWIST_GAIN`, "
                "everything else default), final errors; goal orientation <= 0.5 deg and "
                f"position <= 1 mm. **Met on {met_moving} of {len(moving)}.**",
                "",
                "| faces | motion | orientation (deg) | position (mm) | met |",
                "|---|---|---|---|---|",
            ]
            for m in moving:
                lines.append(
                    f"| {m['faces']} | {m['motion']} | {_fmt(m['orientation_deg'])} "
                    f"| {_fmt(m['position_mm'])} | {'yes' if m['met'] else '**no**'} |"
                )
            lines.append("")
    lines += ["", "## Figures", ""]
    for row in results["rows"]:
        lines.append(f"![{row['id']}](figures/{row['id']}.png)")
    return "\n".join(lines) + "\n"


def run(
    out: Path,
    *,
    quick: bool = False,
    only: list[str] | None = None,
    comparison: bool = True,
    duration: float | None = None,
    variants: list[str] | None = None,
) -> dict[str, Any]:
    """Run every row (or those in `only`), write the outputs, return the results.

    `duration` (s), when given, replaces every row's duration (and the --quick cap): a test
    hook for short smoke runs of every stage; None (the default) runs the rows' own.
    `variants`: the observers to run (default: every available one; a test hook too, each
    variant is its own compiled program)."""
    rows = [row for row in ROWS if not only or row.id in only]
    unknown = set(only or ()) - {row.id for row in ROWS}
    if unknown:
        raise ValueError(f"--only: unknown rows {sorted(unknown)}; allowed {[r.id for r in ROWS]}")
    available = _available_variants()
    if variants is None:
        variants = available
    elif not set(variants) <= set(available):
        raise ValueError(f"variants: {sorted(set(variants) - set(available))} not in {available}")
    started = time.perf_counter()
    results: dict[str, Any] = {"variants": variants, "quick": quick, "rows": []}
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for row in rows:
        if duration is not None:
            row_duration = duration
        else:
            row_duration = min(row.duration, 2.0) if quick else row.duration
        measured = run_row(row, variants, row_duration)
        _figure(out / "figures" / f"{row.id}.png", row, measured["series"])
        results["rows"].append(
            {
                "id": row.id,
                "issue": row.issue,
                "description": row.description,
                "duration_s": row_duration,
                "thesis_measured": row.thesis_measured,
                "metrics": measured["metrics"],
                "gains": measured["gains"],
                "wall_time_s": measured["wall_time_s"],
                "verdicts": _verdicts(row, measured["metrics"]),
            }
        )
    if comparison:
        results["comparison"] = run_comparison(quick)
    if duration is not None:
        results["duration_s"] = f"{duration:g}"
    else:
        results["duration_s"] = "2 (quick)" if quick else "5 (3 for strong gains)"
    results["wall_time_s"] = time.perf_counter() - started
    _files.write_text(out / "goals.json", json.dumps(results, indent=2, default=float))
    _files.write_text(out / "GOALS.md", markdown(results))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.goals", description=__doc__)
    parser.add_argument("--out", default="experiments/results/goals", help="output folder")
    parser.add_argument("--quick", action="store_true", help="2 s runs (a smoke test)")
    parser.add_argument("--only", nargs="*", metavar="ID", help="run only these rows")
    parser.add_argument(
        "--no-comparison", action="store_true", help="skip issue 9's method comparison"
    )
    parser.add_argument(
        "--comparison-only",
        action="store_true",
        help="rerun only the comparison, keeping the rows of an existing DIR/goals.json",
    )
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.comparison_only:
        out = Path(args.out)
        results = json.loads((out / "goals.json").read_text())
        results["comparison"] = run_comparison(args.quick)
        _files.write_text(out / "goals.json", json.dumps(results, indent=2, default=float))
        _files.write_text(out / "GOALS.md", markdown(results))
        print(f"comparison rewritten -> {out}/GOALS.md")
        return 0
    results = run(
        Path(args.out), quick=args.quick, only=args.only, comparison=not args.no_comparison
    )
    met = sum(v["met"] for r in results["rows"] for v in r["verdicts"])
    total = sum(len(r["verdicts"]) for r in results["rows"])
    print(f"{met} of {total} goals met -> {args.out}/GOALS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
