"""The beam grid's silhouette error: size over sub-beam placements of a still cube.

A still target under a scanner with fixed mirror steps falls between the same two beams,
revolution after revolution: where an outline edge runs across the scan lines (a vertical
edge under a horizontal scan plane), every in-line silhouette mid-ray there repeats one error,
up to half a beam spacing, which the pan hardly dithers. With two faces seen, the size rests on
the silhouettes, so the size an observer settles on depends on where the cube sits between two
beams. This script measures that: GOALS.md's 2-face pose + size row (a cube of 0.1 m at 0.5 m,
turned to show two faces; `experiments.goals`), without noise and from the exact estimate (so
only the data's quantisation moves it), the cube moved sideways by `--offsets` mm (the beam
spacing there is 3.1 mm), 3 s; per variant, the mean of the late size error (last quarter)
for each placement, and the mean and largest |.| over the placements:

- recursive (default options: each silhouette row's sigma from its pair's gap across the
  outline, `RecursiveOptions.edge_sigma_from_gap`),
- recursive with `edge_sigma_from_gap = false` (the fixed `edge_sigma`, every revolution's
  in-line rows at full weight: the default before 2026-12-25),
- robust with the row's settings (window 2048, chord rows).

Writes benchmarks/results/silhouette_grid.json and .md.

    python benchmarks/bench_silhouette_grid.py [--offsets 0 0.4 ...] [--duration 3]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from experiments import goals  # noqa: E402
from jaxscan import config as config_lib  # noqa: E402
from jaxscan import simulate as sim  # noqa: E402

ROW = "pose_size_2faces_noise"
VARIANTS = {
    "recursive": ("recursive", {}),
    "recursive, fixed edge sigma": ("recursive", {"edge_sigma_from_gap": False}),
    "robust": ("robust", {}),
}
RESULTS = Path(__file__).resolve().parent / "results"


def late_size_pct(variant: str, options: dict, offset_mm: float, duration: float) -> float:
    """The row's run without noise from the exact estimate, the cube moved by offset_mm
    along the world y axis (sideways to the view); the mean size error of the last quarter."""
    row = next(r for r in goals.ROWS if r.id == ROW)
    data = config_lib.config_to_dict(goals._config(row, variant, duration))
    data["noise"]["model"] = "none"
    data["initial_error"] = {"rotation_deg": 0.0, "position": [0.0, 0.0, 0.0], "size": 0.0}
    position = list(data["scene"]["position"])
    position[1] += 1e-3 * offset_mm
    data["scene"]["position"] = position
    if options:
        data.setdefault("observer_options", {}).update(options)
    scenario, gains = config_lib.build(config_lib.config_from_dict(data))
    result = sim.simulate(scenario, gains, save="decimated", save_every=64)
    times = np.asarray(result.history.times)
    late = times >= 0.75 * times[-1]
    return float(np.mean(100.0 * np.asarray(result.history.size_error)[late]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--offsets", type=float, nargs="+", default=[0.0, 0.4, 0.8, 1.2, 1.6, 2.0, 2.4, 2.8]
    )
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()
    start = time.perf_counter()
    rows = {}
    for name, (variant, options) in VARIANTS.items():
        sizes = [late_size_pct(variant, options, o, args.duration) for o in args.offsets]
        magnitude = np.abs(sizes)
        rows[name] = {
            "late_size_pct": sizes,
            "mean_abs_pct": float(np.mean(magnitude)),
            "max_abs_pct": float(np.max(magnitude)),
        }
        print(
            f"{name:28s} " + " ".join(f"{s:+.3f}" for s in sizes),
            f"| mean |.| {np.mean(magnitude):.3f} %, max {np.max(magnitude):.3f} %",
            flush=True,
        )
    baseline = rows["recursive, fixed edge sigma"]["mean_abs_pct"]
    for row in rows.values():
        row["mean_abs_over_fixed_edge_sigma"] = row["mean_abs_pct"] / baseline
    results = {
        "row": ROW,
        "offsets_mm": args.offsets,
        "duration_s": args.duration,
        "variants": rows,
        "wall_s": time.perf_counter() - start,
        "measured": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average": os.getloadavg()[0],
    }
    args.results.mkdir(parents=True, exist_ok=True)
    lines = [
        "# The beam grid's silhouette error (benchmarks/bench_silhouette_grid.py)",
        "",
        f"GOALS.md's 2-face pose + size row without noise, from the exact estimate, "
        f"{args.duration:g} s; the cube moved sideways by the offsets (mm; a beam spacing "
        f"is 3.1 mm there). Late size error (mean of the last quarter), %. Measured "
        f"{results['measured']}.",
        "",
        "| variant | " + " | ".join(f"{o:g} mm" for o in args.offsets) + " | mean abs | max abs "
        "| mean abs / fixed sigma |",
        "|---" * (len(args.offsets) + 4) + "|",
    ]
    for name, row in rows.items():
        lines.append(
            f"| {name} | "
            + " | ".join(f"{s:+.3f}" for s in row["late_size_pct"])
            + f" | {row['mean_abs_pct']:.3f} | {row['max_abs_pct']:.3f} | "
            + f"{row['mean_abs_over_fixed_edge_sigma']:.2f} |"
        )
    for suffix, text in (
        ("json", json.dumps(results, indent=2) + "\n"),
        ("md", "\n".join(lines) + "\n"),
    ):
        path = args.results / f"silhouette_grid.{suffix}"
        temporary = path.with_suffix(f".{suffix}.tmp")
        temporary.write_text(text)
        temporary.replace(path)
    print(f"wrote {args.results}/silhouette_grid.json and .md ({results['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
