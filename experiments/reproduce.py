"""Reproduce section 4.2 of the thesis: run every case, decide every claim, write a report.

`python -m experiments.reproduce [--quick] [--out DIR]` runs the cases of
`experiments/configs/*.toml` (figures 4.8-4.22 and the other combinations of section
4.2.1's scheme) and the sweep of 4.2.6, and writes to DIR (default `out/reproduce`):

- `cases/<name>/summary.json` (the run's summary, the error statistics the claims read, the
  case's configuration), `cases/<name>/errors.png` (errors against time, like the thesis's
  figures) and `cases/<name>/history.npz` (the decimated error histories);
- `figures/<file>.png`: the variants of one configuration file overlaid (e.g. figure 4.8 with
  'current' and 'stored' predictions);
- `sweeps/<name>/sweep.npz`, `sweep.png`, `sweep.json` (experiments.sweep);
- `claims.json`: per claim of THESIS-NOTES "Results (4.2)" `holds` (true/false, null when a
  case is missing), the criterion and the numbers that decide it (experiments.claims);
- `REPORT.md`: the claims table, the cases table, the figures.

Cases with one static structure (duration, scanner, observer settings, target mesh) run as
one batch split across all devices (`jaxscan.batch.simulate_cases`); noise-free cases get a
noise model that adds exactly nothing (and, where their observer compensates the bias, the
same zero model as its bias model, `batch.with_noise_model`) so that they batch with the
noisy ones. `--quick` caps
every duration at 4 s (1 s for a case that runs a windowed observer, "robust" or
"gauss_newton") and the sweep at 4 x 4 cells (CI); the verdicts then come from those shorter
runs. Every case and sweep also runs with the default observer of `jaxscan simulate`
("recursive", `default_counterpart`) for REPORT.md's thesis-vs-default table.
"""

from __future__ import annotations

import argparse
import math
import platform
import shutil
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from experiments import cases as cases_lib
from experiments import claims as claims_lib
from experiments import goals as goals_lib
from experiments import sweep as sweep_lib
from jaxscan import config as config_lib
from jaxscan import recursive

QUICK_DURATION = 4.0
QUICK_SWEEP_CELLS = 4
# The windowed observers ("robust", "gauss_newton") re-fit a window of 1024 rays every
# update: about 3 s per simulated second at batch 1 and nothing gained by batching
# (benchmarks/results/variants.md), so with --quick a case of theirs runs 1 s.
QUICK_WINDOWED_DURATION = 1.0
WINDOWED_VARIANTS = ("robust", "gauss_newton")


@dataclass
class CaseRun:
    """What one case produced: the summary dict (`simulate.summary_to_dict`), the decimated
    history (times s; orientation deg, position mm, size %: signed) and the error stats."""

    summary: dict[str, Any]
    history: dict[str, np.ndarray]
    stats: dict[str, dict[str, Any]]


def _log(message: str) -> None:
    print(f"reproduce: {message}", file=sys.stderr, flush=True)


def effective_config(config: config_lib.SimulationConfig, quick: bool):
    """The configuration as run: decimated history, durations capped with --quick."""
    run = config.run
    duration = min(run.duration, quick_duration(config)) if quick else run.duration
    return replace(config, run=replace(run, duration=duration, save="decimated"))


def quick_duration(config: config_lib.SimulationConfig) -> float:
    """The --quick duration cap of a configuration, s (shorter for the windowed observers)."""
    if config.observer.variant in WINDOWED_VARIANTS:
        return QUICK_WINDOWED_DURATION
    return QUICK_DURATION


# The counterparts run the default observer of `jaxscan simulate` (ObserverSection's variant)
# with its default gains on the paths a thesis case uses, and COUNTERPART_TWIST_GAIN on its
# twist paths (off by default: `recursive.default_gains`). The twist paths of "recursive"
# measure the rate from how its face planes move; the pose is only corrected through the
# screw, so a thesis case that turns the orientation (position) "via twist" (R = 0, omega > 0)
# gets the screw path R (p) too: with R = 0 its counterpart never corrects the orientation
# (measured, fig. 4.11's case: 43 deg after 4 s).
COUNTERPART_VARIANT = config_lib.ObserverSection().variant
COUNTERPART_TWIST_GAIN = recursive.TWIST_GAIN


def default_counterpart(config: config_lib.SimulationConfig) -> config_lib.SimulationConfig:
    """The same case (scene, motion, noise, initial error, duration) with the default observer
    (`COUNTERPART_VARIANT`, "recursive"): bias compensation, 'current' predictions, its
    default window (none), its default gains on the paths the thesis case uses (a zero
    thesis gain stays zero, except R and p, which a twist path turns on too: see above) and
    COUNTERPART_TWIST_GAIN on its twist paths omega and v."""
    from jaxscan import observer as obs

    observer = replace(
        config.observer,
        variant=COUNTERPART_VARIANT,
        bias_compensation=True,
        predictions="current",
        window_size=obs.default_window_size(COUNTERPART_VARIANT),
    )
    thesis_gains = config_lib.resolved_gains(config)
    defaults = config_lib.resolved_gains(
        replace(config, observer=observer, gains=config_lib.GainsSection())
    )
    on = {name: value != 0 for name, value in thesis_gains.items()}
    on["R"] = on["R"] or on["omega"]
    on["p"] = on["p"] or on["v"]
    gains = {
        name: (COUNTERPART_TWIST_GAIN if name in ("omega", "v") else defaults[name])
        if on[name]
        else 0.0
        for name in thesis_gains
    }
    return replace(config, observer=observer, gains=config_lib.GainsSection(**gains))


def _structure_key(scenario, save_every: int):
    import jax

    leaves, treedef = jax.tree.flatten(scenario)
    shapes = tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves)
    return treedef, shapes, save_every


def run_cases(
    cases: list[cases_lib.Case], *, quick: bool, mesh=None, transform=None
) -> dict[str, CaseRun]:
    """Run every case, batching those with one static structure; {case name: CaseRun}.
    `transform` (e.g. `default_counterpart`) maps each case's configuration first."""
    import jax

    from jaxscan import batch, simulate

    groups: dict[Any, list] = defaultdict(list)
    for case in cases:
        config = case.config if transform is None else transform(case.config)
        config = effective_config(config, quick)
        scenario, gains = config_lib.build(config)
        scenario = batch.with_noise_model(scenario, config.observer.bias_compensation)
        groups[_structure_key(scenario, config.run.save_every)].append((case, scenario, gains))
    _log(f"{len(cases)} cases in {len(groups)} batch(es) on {jax.device_count()} device(s)")
    runs: dict[str, CaseRun] = {}
    for number, members in enumerate(groups.values(), 1):
        start = time.perf_counter()
        save_every = effective_config(members[0][0].config, quick).run.save_every
        result = batch.simulate_cases(
            [m[1] for m in members],
            [m[2] for m in members],
            save="decimated",
            save_every=save_every,
            mesh=mesh,
        )
        for index, (case, scenario, _) in enumerate(members):
            member = jax.tree.map(lambda x, i=index: x[i], result)
            axis = _rotation_axis(case.config)
            runs[case.name] = _case_run(
                member,
                simulate.summary_to_dict(member.summary),
                np.asarray(scenario.symmetry, float),
                axis,
            )
        names = ", ".join(m[0].name for m in members[:3])
        more = f" and {len(members) - 3} more" if len(members) > 3 else ""
        _log(
            f"batch {number}/{len(groups)}: {len(members)} case(s) ({names}{more}) "
            f"in {time.perf_counter() - start:.1f} s"
        )
    return runs


def _rotation_axis(config: config_lib.SimulationConfig) -> np.ndarray | None:
    """The target's body-frame rotation axis (unit), None when it does not rotate."""
    if config.motion.kind == "stationary":
        return None
    omega = np.asarray(config.motion.twist[:3], float)
    norm = np.linalg.norm(omega)
    return omega / norm if norm > 0 else None


def signed_axis_error(R_est, R_true, symmetry, axis) -> np.ndarray:
    """phi: the orientation error's component along the target's rotation axis, deg.

    Arguments:
        R_est, R_true: (m,3,3) estimated and true orientations of {B} in {F}.
        symmetry: (G,3,3) the target's rotation group (acting in {B}).
        axis: (3,) unit rotation axis of the target in {B} (its body twist's omega).
    Returns:
        (m,) deg: the rotation vector of E = R_true^T R_est g (the g of least angle) dotted
        with `axis`; positive when the estimate is ahead of the rotating target.
    """
    E = np.einsum("mji,mjk,gkl->mgil", R_true, R_est, symmetry)
    cos = np.clip((np.trace(E, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    best = np.argmin(np.arccos(cos), axis=1)
    E = E[np.arange(len(E)), best]
    angle = np.arccos(np.clip((np.trace(E, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))
    skew = 0.5 * np.stack(
        [E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=-1
    )
    sine = np.linalg.norm(skew, axis=-1)
    scale = np.where(sine > 1e-12, angle / np.maximum(sine, 1e-12), 1.0)
    return np.rad2deg((skew * scale[:, None]) @ np.asarray(axis, float))


def _case_run(member, summary: dict[str, Any], symmetry, axis) -> CaseRun:
    history = member.history
    series = {
        "times": np.asarray(history.times, float),
        "orientation_error_deg": np.rad2deg(np.asarray(history.orientation_error, float)),
        "position_error_mm": 1e3 * np.asarray(history.position_error, float),
        "size_error_pct": 100 * np.asarray(history.size_error, float),
    }
    signed = None
    if axis is not None:
        R_est = np.asarray(history.pose, float)[:, :3, :3]
        R_true = np.asarray(history.true_pose, float)[:, :3, :3]
        signed = signed_axis_error(R_est, R_true, symmetry, axis)
        series["signed_axis_error_deg"] = signed
    settling = summary["settling_time_s"]
    finals = {
        "orientation": summary["final_orientation_error_deg"],
        "position": 1e3 * summary["final_position_error_m"],
        "size": 100 * summary["final_size_error_rel"],
    }
    keys = {"orientation": "orientation_error_deg", "position": "position_error_mm"}
    keys["size"] = "size_error_pct"
    stats = {
        q: claims_lib.series_stats(
            series["times"],
            series[keys[q]],
            final=finals[q],
            settling=settling[q],
            signed=signed if q == "orientation" else None,
        )
        for q in keys
    }
    return CaseRun(summary, series, stats)


def _describe(config: config_lib.SimulationConfig) -> dict[str, str]:
    m = config.motion
    if m.kind == "stationary":
        motion = "stationary"
    else:
        twist = np.asarray(m.twist)
        parts = []
        if np.any(twist[:3]):
            parts.append(f"rot {np.linalg.norm(twist[:3]):g} rad/s")
        if np.any(twist[3:]):
            parts.append(f"trans {1e3 * np.linalg.norm(twist[3:]):g} mm/s")
        motion = " + ".join(parts) or "twist 0"
    noise = config.noise.model
    if noise != "none":
        noise = "Hokuyo" + ("" if config.noise.walk else " (no walk)")
    gains = ", ".join(f"{k}={v:g}" for k, v in config_lib.resolved_gains(config).items() if v != 0)
    return {
        "target": config.scene.target,
        "faces": str(config.scene.faces_visible)
        if config.scene.orientation_rotvec_deg is None
        else "-",
        "motion": motion,
        "noise": noise,
        "gains": gains,
        "predictions": config.observer.predictions,
    }


def _figure_title(case: cases_lib.Case) -> str:
    figure = f"fig. {case.figure}: " if case.figure else ""
    return f"{figure}{case.name}"


def write_case(out: Path, case: cases_lib.Case, run: CaseRun, quick: bool) -> Path:
    """cases/<name>/summary.json, errors.png, history.npz; returns the folder."""
    from jaxscan import _files, plotting

    folder = out / "cases" / case.name
    config = effective_config(case.config, quick)
    history = {
        "times": run.history["times"],
        "orientation_error": np.deg2rad(run.history["orientation_error_deg"]),
        "position_error": 1e-3 * run.history["position_error_mm"],
        "size_error": 1e-2 * run.history["size_error_pct"],
    }
    _files.write_npz(folder / "history.npz", **run.history)
    _files.write_figure(
        folder / "errors.png", plotting.plot_errors(history, title=_figure_title(case))
    )
    _files.write_json(
        folder / "summary.json",
        {
            "case": case.name,
            "figure": case.figure,
            "claims": list(case.claims),
            "description": case.description,
            "source": case.source.name,
            **run.summary,
            "stats": run.stats,
            "config": config_lib.config_to_dict(config),
        },
    )
    return folder


def overlay_figures(out: Path, cases: list[cases_lib.Case], runs: dict[str, CaseRun]) -> list:
    """figures/<file>.png: the 2-6 variants of one configuration file on the same axes."""
    import matplotlib.pyplot as plt

    from jaxscan import _files

    by_source: dict[Path, list] = defaultdict(list)
    for case in cases:
        by_source[case.source].append(case)
    written = []
    for source, members in by_source.items():
        if not 2 <= len(members) <= 6:
            continue
        figure, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True, layout="constrained")
        for case in members:
            h = runs[case.name].history
            for ax, key in zip(
                axes, ("orientation_error_deg", "position_error_mm", "size_error_pct"), strict=True
            ):
                ax.plot(h["times"], h[key], lw=1.1, label=case.name)
        for ax, label in zip(
            axes, ("orientation error (deg)", "position error (mm)", "size error (%)"), strict=True
        ):
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            ax.axhline(0.0, color="k", lw=0.5)
        axes[0].legend(fontsize=8)
        axes[-1].set_xlabel("time (s)")
        fig_no = members[0].figure
        axes[0].set_title(f"{'fig. ' + fig_no + ': ' if fig_no else ''}{source.stem}")
        path = out / "figures" / f"{source.stem}.png"
        _files.write_figure(path, figure)
        written.append((source.stem, fig_no, path, [c.name for c in members]))
    return written


def check_symmetry() -> dict[str, Any]:
    """The symmetry groups behind the orientation error: size, closure, vertex maps, and
    orientation_error(R g, R) for every g (claim orientation_error_modulo_symmetry)."""
    import jax.numpy as jnp

    from jaxscan import lie, mesh, metrics

    record: dict[str, Any] = {}
    holds = True
    rotation = lie.so3_exp(jnp.array([0.3, -0.7, 0.4]))
    for name, group, target, expected in (
        ("cube", metrics.cube_rotations(), mesh.cube(1.0), 24),
        ("tetrahedron", metrics.tetrahedron_rotations(), mesh.tetrahedron(1.0), 12),
    ):
        g = np.asarray(group, float)
        flat = np.round(g.reshape(len(g), -1), 9)
        distinct = len({tuple(row) for row in flat})
        proper = bool(np.allclose(np.linalg.det(g), 1.0))
        products = np.round(np.einsum("aij,bjk->abik", g, g).reshape(-1, 9), 9)
        closed = {tuple(r) for r in products} <= {tuple(r) for r in flat}
        vertices = np.asarray(target.vertices, float)
        maps = all(
            np.all(
                np.min(np.linalg.norm((vertices @ m.T)[:, None] - vertices[None], axis=-1), 1)
                < 1e-9
            )
            for m in g
        )
        errors = np.asarray(
            metrics.orientation_error(rotation @ jnp.asarray(g), rotation[None], group)
        )
        ok = distinct == expected and proper and closed and maps and float(errors.max()) < 1e-9
        holds &= ok
        record[name] = {
            "group_size": distinct,
            "expected": expected,
            "proper_rotations": proper,
            "closed": bool(closed),
            "maps_vertices_onto_vertices": bool(maps),
            "max_error_of_symmetric_poses_rad": float(errors.max()),
        }
    record["holds"] = bool(holds)
    worst = max(record[n]["max_error_of_symmetric_poses_rad"] for n in ("cube", "tetrahedron"))
    record["headline"] = (
        f"cube {record['cube']['group_size']}, tetrahedron "
        f"{record['tetrahedron']['group_size']} rotations; largest error of a symmetric pose "
        f"{worst:.1e} rad"
    )
    return record


def run_sweeps(
    out: Path, paths: list[Path], *, quick: bool, mesh=None, transform=None, folder="sweeps"
) -> dict[str, Any]:
    """Every sweep configuration (reduced with --quick); {name: sweep.json stats + paths}.
    `transform` maps each sweep's base configuration first; results go to `out/folder`."""
    records = {}
    for path in paths:
        spec, config, meta = sweep_lib.load_sweep(path)
        if transform is not None:
            config = transform(config)
        if quick:
            spec = sweep_lib.reduced(spec, QUICK_SWEEP_CELLS)
            run = replace(config.run, duration=min(config.run.duration, quick_duration(config)))
            config = replace(config, run=run)
        folder_path = out / folder / meta["name"]
        # The chunks are this report's own intermediate files: a new report starts afresh.
        shutil.rmtree(folder_path / "chunks", ignore_errors=True)
        start = time.perf_counter()
        result = sweep_lib.run_sweep(config, spec, folder_path, progress=False, mesh=mesh)
        a, s = spec.shape
        _log(f"sweep {meta['name']}: {a} x {s} cells in {time.perf_counter() - start:.1f} s")
        records[meta["name"]] = {
            **result["stats"],
            "duration_s": config.run.duration,
            "figure": meta["figure"],
            "png": str((folder_path / "sweep.png").relative_to(out)),
            "npz": str((folder_path / "sweep.npz").relative_to(out)),
        }
    return records


def _fmt(value, spec: str = ".3g") -> str:
    if value is None:
        return "never"
    if isinstance(value, float) and not math.isfinite(value):
        return "never" if value > 0 else "-"
    return format(value, spec)


def _md(text: str) -> str:
    """Text for a Markdown table cell (a bare | would end the cell)."""
    return str(text).replace("|", "\\|")


def _cell(value) -> str:
    return {True: "**yes**", False: "**no**", None: "undecided"}[value]


def report_markdown(
    *,
    quick: bool,
    wall_s: float,
    cases: list[cases_lib.Case],
    runs: dict[str, CaseRun],
    claims: list[dict],
    sweeps: dict[str, Any],
    overlays: list,
    environment: dict[str, Any],
    counterpart_runs: dict[str, CaseRun] | None = None,
    counterpart_sweeps: dict[str, Any] | None = None,
    comparison: list[dict[str, Any]] | None = None,
) -> str:
    """REPORT.md: claims, cases, thesis vs default observer, figures, sweeps (both)."""
    mode = (
        f"--quick: durations capped at {QUICK_DURATION:g} s ({QUICK_WINDOWED_DURATION:g} s "
        f"for the windowed observers), sweep {QUICK_SWEEP_CELLS} x {QUICK_SWEEP_CELLS}; "
        "verdicts come from these shorter runs"
        if quick
        else "full: the durations and grids of the configuration files"
    )
    held = sum(c["holds"] is True for c in claims)
    lines = [
        "# Reproduction of the thesis's section 4.2",
        "",
        f"- mode: {mode}",
        f"- wall time: {wall_s:.0f} s; {environment['devices']}; JAX {environment['jax']}, "
        f"{environment['dtype']}; Python {environment['python']}",
        f"- {len(cases)} cases from `experiments/configs/` "
        f"(every case states the thesis rules: variant 'thesis', the pi/4 rule, size signs "
        f"(+1, -1), its predictions); claims hold: {held} of {len(claims)}",
        "",
        "## Claims (THESIS-NOTES, Results (4.2))",
        "",
        "Criteria on the absolute error |e| of a quantity, e0 its initial value: "
        f"{claims_lib.CONVERGES}; {claims_lib.BOUNDED}; {claims_lib.TRACKS}; "
        f"{claims_lib.REBOUND}; {claims_lib.OVERSHOOT}; {claims_lib.TRAILS}.",
        "",
        "| claim | holds | deciding numbers | criterion |",
        "|---|---|---|---|",
    ]
    for c in claims:
        headline = c["numbers"].get("headline", c["numbers"].get("missing", ""))
        lines.append(
            f"| `{c['id']}`: {_md(c['claim'])} ({c['source']}) | {_cell(c['holds'])} | "
            f"{_md(headline)} | {_md(c['criterion'])} |"
        )
    lines += [
        "",
        "All numbers behind each verdict are in `claims.json`.",
        "",
        "## Cases",
        "",
        "Errors: orientation modulo the target's rotations (deg), position (mm), size "
        "(% of the true size, signed); settling: time after which |e| stays within 5% of "
        "its initial value (never: it does not within the run).",
        "",
        "| case | fig. | target | faces | motion | noise | gains | predictions "
        "| orientation deg (0 -> end) | position mm | size % | settling o / p / s (s) "
        "| updates |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for case in cases:
        run = runs[case.name]
        d = _describe(case.config)
        s, st = run.summary, run.stats
        settling = " / ".join(_fmt(s["settling_time_s"][q], ".2f") for q in st)
        lines.append(
            f"| [{case.name}](cases/{case.name}/errors.png) | {case.figure} | {d['target']} | "
            f"{d['faces']} | {d['motion']} | {d['noise']} | {d['gains']} | {d['predictions']} | "
            f"{_fmt(st['orientation']['initial'])} -> {_fmt(s['final_orientation_error_deg'])} | "
            f"{_fmt(st['position']['initial'])} -> {_fmt(1e3 * s['final_position_error_m'])} | "
            f"{_fmt(100 * s['final_size_error_rel'], '+.3g')} | {settling} | {s['n_updates']} |"
        )
    if counterpart_runs:
        lines += _counterpart_table(cases, runs, counterpart_runs)
    if comparison:
        scope = "3 faces only (--quick)" if quick else "1, 2 and 3 faces"
        icp = any(r["method"].startswith("icp") for r in comparison)
        lines += ["", *goals_lib.comparison_markdown(comparison)]
        lines += [
            "",
            f"Run here: {scope}"
            + ("" if icp else "; ICP left out (Open3D, the `bench` extra, is not installed)")
            + ". `python -m experiments.goals` measures the same table with the issue-8/9 "
            "goal rows.",
        ]
    lines += ["", "## Figures of the thesis", ""]
    for case in sorted((c for c in cases if c.figure), key=lambda c: _figure_order(c.figure)):
        lines += [f"### Fig. {case.figure}: {case.description} (`{case.name}`)", ""]
        lines += [f"![{case.name}](cases/{case.name}/errors.png)", ""]
    if overlays:
        lines += ["## Variants overlaid", ""]
        for stem, fig_no, path, names in overlays:
            label = f"fig. {fig_no}, " if fig_no else ""
            lines += [f"### {stem} ({label}{', '.join(names)})", ""]
            lines += [f"![{stem}](figures/{path.name})", ""]
    labelled = [(name, record, "thesis") for name, record in sweeps.items()]
    labelled += [
        (name, record, COUNTERPART_VARIANT) for name, record in (counterpart_sweeps or {}).items()
    ]
    for name, record, observer in labelled:
        f = record["fraction_converged"]
        a, s = record["shape"]
        lines += [
            f"## Sweep{' ' + record['figure'] if record['figure'] else ''}: `{name}`, "
            f"{observer} observer ({a} x {s} cells, {record['duration_s']:g} s)",
            "",
            f"Converged (settling time finite): orientation {f['orientation']:.0%}, size "
            f"{f['size']:.0%}, both {f['both']:.0%}. Median settling: orientation "
            f"{_fmt(record['settling_orientation']['median_s'], '.2f')} s, size "
            f"{_fmt(record['settling_size']['median_s'], '.2f')} s. Final orientation error "
            f"median {record['final_orientation_error_deg']['median']:.2f} deg, final |size "
            f"error| median {record['final_abs_size_error_pct']['median']:.2f} %.",
            "",
            f"![{name}]({record['png']})",
            "",
        ]
    lines += ["## Notes", "", *[f"- {note}" for note in NOTES], ""]
    return "\n".join(lines) + "\n"


def counterpart_heading() -> str:
    """The heading of REPORT.md's thesis-vs-default table (CI and the tests look for it)."""
    return f"## Thesis vs default ({COUNTERPART_VARIANT}) observer, every case"


def _counterpart_table(cases, runs, counterpart_runs) -> list[str]:
    """The thesis-vs-default table: every case with both observers, final errors, settling."""
    name = COUNTERPART_VARIANT
    lines = [
        "",
        counterpart_heading(),
        "",
        f"The same scenario, initial error, noise and duration with the default observer of "
        f"`jaxscan simulate` (`experiments.reproduce.default_counterpart`: variant '{name}', "
        "bias compensation, its default gains on the paths the thesis case uses, the screw "
        "path where the thesis turns the pose via twist, twist paths at "
        f"{COUNTERPART_TWIST_GAIN:g}). Final errors; settling o / p / s in s.",
        "",
        f"| case | noise | orientation deg thesis / {name} | position mm thesis / {name} "
        f"| size % thesis / {name} | settling thesis | settling {name} |",
        "|---|---|---|---|---|---|---|",
    ]
    for case in cases:
        thesis, other = runs[case.name].summary, counterpart_runs[case.name].summary
        d = _describe(case.config)

        def settle(summary):
            return " / ".join(
                _fmt(summary["settling_time_s"][q], ".2f")
                for q in ("orientation", "position", "size")
            )

        lines.append(
            f"| {case.name} | {d['noise']} | {_fmt(thesis['final_orientation_error_deg'])} / "
            f"{_fmt(other['final_orientation_error_deg'])} | "
            f"{_fmt(1e3 * thesis['final_position_error_m'])} / "
            f"{_fmt(1e3 * other['final_position_error_m'])} | "
            f"{_fmt(100 * thesis['final_size_error_rel'], '+.3g')} / "
            f"{_fmt(100 * other['final_size_error_rel'], '+.3g')} | {settle(thesis)} | "
            f"{settle(other)} |"
        )
    return lines


NOTES = (
    "Gains: R = 0.005 and s = 0.003 (the reference implementation's, THESIS-NOTES), "
    "p = 0.0005 (likewise), omega = 0.002 for the twist path (R = 0 there: 'updated via "
    "twist'; the thesis gives no value). Rotation 0.2 rad/s about the body z axis; the "
    "initial error is 20 deg about (1, 2, 3) in {F}, +30% size, 20 mm along (1, 1, 1).",
    "Orientation cases (and orientation + size): the observer does not know the target's "
    "motion (its twist starts at zero). Size-only cases: only the size is wrong, so the "
    "observer is given the true motion; otherwise an uncorrected pose error would be "
    "measured instead of the size.",
    "Noise: the Hokuyo UBG-04LX model (tables 5.1/5.2, b_01 = 0, drop-outs, the 0.9 mm "
    "surface random walk); `orientation_stationary_noise_nowalk` drops the walk.",
    "Predictions: 'current' (against the current estimate) unless the case says 'stored' "
    "(the draft's); fig. 4.8 is run with both.",
    "Noise-free cases run with a noise model that adds exactly nothing (bit-identical "
    "measurements) so that they share a compile with the noisy ones.",
)


def _figure_order(figure: str):
    return tuple(int(p) if p.isdigit() else 0 for p in figure.split("."))


def _environment() -> dict[str, Any]:
    import jax

    devices = jax.devices()
    return {
        "devices": f"{len(devices)} x {devices[0].device_kind} ({jax.default_backend()})",
        "jax": jax.__version__,
        "dtype": "float64" if jax.config.jax_enable_x64 else "float32",
        "python": platform.python_version(),
    }


def reproduce(
    out: str | Path = "out/reproduce",
    *,
    quick: bool = False,
    config_paths: list[Path] | None = None,
    sweep_config_paths: list[Path] | None = None,
    mesh=None,
    comparison: bool = True,
    counterparts: bool = True,
) -> dict[str, Any]:
    """Run the cases and sweeps, decide the claims, write everything under `out`.

    Arguments:
        out: output folder.
        quick: cap durations at QUICK_DURATION and the sweep at QUICK_SWEEP_CELLS squared.
        config_paths: case files (default: every case file of experiments/configs).
        sweep_config_paths: sweep files (default: the sweep files of experiments/configs).
        mesh: device mesh (default: all devices).
        comparison: also run issue 9's comparison of every observer (`experiments.goals`;
            3 faces with `quick`) and add it to REPORT.md.
        counterparts: also run every case and sweep with the default observer
            (`default_counterpart`) for REPORT.md's thesis-vs-default table. False skips
            them.
    Returns:
        dict with "claims" (the claims.json list), "runs" ({name: CaseRun}), "sweeps".
    """
    import jax

    from jaxscan import _files

    jax.config.update("jax_enable_x64", True)
    start = time.perf_counter()
    out = Path(out)
    cases = cases_lib.load_cases(config_paths, claims_lib.CLAIM_IDS)
    sweep_paths = cases_lib.sweep_paths() if sweep_config_paths is None else sweep_config_paths
    runs = run_cases(cases, quick=quick, mesh=mesh)
    for case in cases:
        write_case(out, case, runs[case.name], quick)
    overlays = overlay_figures(out, cases, runs)
    sweeps = run_sweeps(out, sweep_paths, quick=quick, mesh=mesh)
    counterpart_runs, counterpart_sweeps = None, None
    if counterparts:
        _log(f"the same cases and sweeps with the default observer ({COUNTERPART_VARIANT})")
        counterpart_runs = run_cases(cases, quick=quick, mesh=mesh, transform=default_counterpart)
        counterpart_sweeps = run_sweeps(
            out,
            sweep_paths,
            quick=quick,
            mesh=mesh,
            transform=default_counterpart,
            folder=COUNTERPART_VARIANT,
        )
    records = None
    if comparison:
        _log("issue 9's comparison: every observer (and ICP where Open3D is installed)")
        records = goals_lib.run_comparison(quick=quick)
    sweeps_and_checks = {**sweeps, "symmetry": check_symmetry()}
    case_records = {name: {"summary": r.summary, "stats": r.stats} for name, r in runs.items()}
    claims = claims_lib.evaluate(case_records, sweeps_and_checks)
    wall = time.perf_counter() - start
    environment = _environment()
    _files.write_json(
        out / "claims.json",
        {
            "mode": "quick" if quick else "full",
            "wall_time_s": wall,
            "environment": environment,
            "criteria": {
                "converges": claims_lib.CONVERGES,
                "bounded": claims_lib.BOUNDED,
                "tracks": claims_lib.TRACKS,
                "rebound": claims_lib.REBOUND,
                "overshoot": claims_lib.OVERSHOOT,
                "trails": claims_lib.TRAILS,
            },
            "claims": claims,
        },
    )
    _files.write_text(
        out / "REPORT.md",
        report_markdown(
            quick=quick,
            wall_s=wall,
            cases=cases,
            runs=runs,
            claims=claims,
            sweeps=sweeps,
            overlays=overlays,
            environment=environment,
            counterpart_runs=counterpart_runs,
            counterpart_sweeps=counterpart_sweeps,
            comparison=records,
        ),
    )
    held = sum(c["holds"] is True for c in claims)
    _log(f"{held} of {len(claims)} claims hold; wall {wall:.0f} s -> {out}/REPORT.md")
    return {
        "claims": claims,
        "runs": runs,
        "sweeps": sweeps,
        "counterpart_runs": counterpart_runs,
        "counterpart_sweeps": counterpart_sweeps,
        "comparison": records,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.reproduce",
        description="Run the thesis's section 4.2 cases and sweep; write REPORT.md, claims.json.",
    )
    parser.add_argument("--quick", action="store_true", help="short runs, small sweep (CI)")
    parser.add_argument("--out", default="out/reproduce", metavar="DIR", help="output folder")
    from jaxscan import _cache

    _cache.add_option(parser)
    args = parser.parse_args(argv)
    # JAX's persistent compilation cache, as for `jaxscan` (`jaxscan._cache`).
    _cache.setup(args, program=argv is None)
    try:
        reproduce(args.out, quick=args.quick)
    except ValueError as error:
        print(f"reproduce: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
