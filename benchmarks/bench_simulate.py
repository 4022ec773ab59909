"""Simulation throughput in scenario-steps per second (issue 4's benchmark).

scenario-steps/s = simulated time steps x scenarios / wall-clock seconds, timed as a user runs
`simulate_batch`: ground-truth cast, noise, separation and observer all included, compile time
reported apart (first call minus the best steady-state call). Batches of 1, 64 and 1024
scenarios (different initial errors and noise keys, one ground-truth motion, Hokuyo noise on),
1 s of simulated time, float32 and float64, summary-only saving, each row in `PROCESSES`
fresh processes (best and median call); and, in the same run, the
thesis-style NumPy per-step loop (`tests/observer_reference.py`) and, as the baseline of the
batch-last path, `simulate_batch`'s batch-first `vmap` path. Rows of 3 s (109714 steps) at
batch 64 and 1024 take the time-segmented path (`jaxscan.segmented`). Peak memory of
summary-only runs of 1e4, 1e5 and 1e6 steps is measured in fresh subprocesses.

    .venv/bin/python benchmarks/bench_simulate.py [--quick]

writes benchmarks/results/simulate.json and benchmarks/results/simulate.md.

    .venv/bin/python benchmarks/bench_simulate.py --variants [--quick]

measures every observer variant instead (issue 17): the default scene
(`simulate.default_scenario(variant=...)`, noise and walk on, float64, 1 s) as
`simulate_batch` runs it at batch 1, 64 and 1024 (random initial errors and noise keys, as
above), each (variant, batch) in a fresh process: first call, best and median of the
steady calls, seconds per simulated second per scenario, scenario-steps/s and the process's
peak resident memory; robust and gauss_newton, which cost about 2 s per scenario-second,
only at batch 1 and 64. Writes benchmarks/results/variants.json and variants.md, which name
the default variant (`simulate.default_scenario`'s).

    .venv/bin/python benchmarks/bench_simulate.py --variants --only thesis,recursive

re-measures those variants' rows only and keeps the others from the committed file; every
row says when it was measured (the `measured` column), so rows of different runs are never
mistaken for one run's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# Fresh processes each 1-s row is measured in (`merge_processes`).
PROCESSES = 3
sys.path.insert(0, str(HERE.parent / "tests"))


def _scenario(duration: float, dtype: str):
    import jax.numpy as jnp

    from jaxscan import config as config_lib

    # The thesis observer, which the NumPy per-step loop reproduces (the default config's
    # variant is now "robust").
    config = config_lib.config_from_dict(
        {
            "observer": {"variant": "thesis", "bias_compensation": False},
            "run": {"duration": duration, "dtype": dtype},
        }
    )
    scenario, gains = config_lib.build(config)
    assert scenario.motion.S.dtype == jnp.dtype(dtype)
    return scenario, gains


def _batch_inputs(scenario, batch: int):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxscan.simulate import InitialError

    rng = np.random.default_rng(batch)
    dtype = scenario.motion.S.dtype
    axes = rng.normal(size=(batch, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.deg2rad(rng.uniform(5, 25, size=(batch, 1)))
    errors = InitialError(
        rotation=jnp.asarray(axes * angles, dtype),
        position=jnp.zeros((batch, 3), dtype),
        size=jnp.asarray(rng.uniform(-0.3, 0.3, size=batch), dtype),
        twist=jnp.zeros((batch, 6), dtype),
        wrench=jnp.zeros((batch, 6), dtype),
    )
    keys = jax.random.split(jax.random.key(batch), batch)
    return keys, errors


def _timed_calls(run, repeats: int):
    """run() once (compile and run: its result and wall time, s), then `repeats` more times
    (their wall times, s)."""
    start = time.perf_counter()
    first = run()
    first_time = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return first, first_time, times


def measure_jax(batch: int, dtype: str, duration: float, repeats: int, path: str = "auto") -> dict:
    """One row: `simulate_batch` as a user calls it (path "auto": the batch-last path for
    this configuration), or the `vmap` path it replaced (path "vmap"), as the baseline."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    from jaxscan import batch_paths
    from jaxscan import simulate as sim

    scenario, gains = _scenario(duration, dtype)
    keys, errors = _batch_inputs(scenario, batch)

    def run():
        if path == "vmap":
            result = batch_paths.vmap_path(
                scenario, gains, keys, errors, False, "summary", 64, None
            )
        else:
            result = sim.simulate_batch(scenario, gains, keys=keys, initial_errors=errors)
        return jax.block_until_ready(result)

    first, first_time, times = _timed_calls(run, repeats)
    best = min(times)
    steps = scenario.n_steps * batch
    return {
        "path": path,
        "batch": batch,
        "dtype": dtype,
        "steps": scenario.n_steps,
        "updates_mean": float(first.summary.n_updates.mean()),
        "first_call_s": first_time,
        "compile_s": max(first_time - best, 0.0),
        "best_s": best,
        "scenario_steps_per_s": steps / best,
        "times_s": times,
    }


VARIANTS = ("thesis", "recursive", "ekf", "robust", "gauss_newton")
SLOW_VARIANTS = ("robust", "gauss_newton")


def measure_variant(variant: str, batch: int, duration: float, repeats: int) -> dict:
    """One (variant, batch) row of `--variants` (run in a fresh process: the peak resident
    memory is this measurement's)."""
    import resource

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxscan import simulate as sim

    scenario = sim.default_scenario(duration=duration, variant=variant)
    keys, errors = _batch_inputs(scenario, batch)

    def run():
        if batch == 1:
            result = sim.simulate(scenario, save="summary")
        else:
            result = sim.simulate_batch(scenario, keys=keys, initial_errors=errors)
        return jax.block_until_ready(result)

    _, first, times = _timed_calls(run, repeats)
    best = min(times)
    median = sorted(times)[len(times) // 2]
    seconds = duration * batch
    return {
        "variant": variant,
        "batch": batch,
        "steps": scenario.n_steps,
        "duration_s": duration,
        "first_call_s": first,
        "best_s": best,
        "median_s": median,
        "best_s_per_scenario_second": best / seconds,
        "median_s_per_scenario_second": median / seconds,
        "scenario_steps_per_s": scenario.n_steps * batch / best,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "times_s": times,
    }


def variants_main(quick: bool, only: tuple[str, ...] = ()) -> None:
    """`--variants`: every observer variant at batch 1, 64 and 1024 (module docstring);
    `only`: just these variants, the other rows kept from the committed results file."""
    from jaxscan import _files
    from jaxscan import simulate as sim

    unknown = [name for name in only if name not in VARIANTS]
    if unknown:
        raise SystemExit(
            f"--only {','.join(unknown)}: not a variant; allowed {', '.join(VARIANTS)}"
        )
    duration = 0.25 if quick else 1.0
    batches = (1, 64) if quick else (1, 64, 1024)
    load_at_start = os.getloadavg()[0]
    now = time.strftime("%Y-%m-%d %H:%M")
    kept = {}
    if only:
        previous = json.loads((HERE / "results" / "variants.json").read_text())
        for row in previous["rows"]:
            row.setdefault("measured", previous["date"])
            kept[(row["variant"], row["batch"])] = row
    rows = []
    for variant in VARIANTS:
        for batch in batches:
            if variant in SLOW_VARIANTS and batch > 64:
                continue
            if only and variant not in only:
                if (variant, batch) in kept:
                    rows.append(kept[(variant, batch)])
                continue
            repeats = 1 if (variant in SLOW_VARIANTS and batch > 1) else 3
            row = _in_subprocess("measure_variant", variant, batch, duration, repeats)
            row["measured"] = now
            rows.append(row)
            print(json.dumps(row), flush=True)
    import inspect

    default = inspect.signature(sim.default_scenario).parameters["variant"].default
    only_text = f" --only {','.join(only)}" if only else ""
    results = {
        "date": now,
        "only": list(only),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average_at_start": load_at_start,
        "default_variant": default,
        "quick": quick,
        "rows": rows,
    }
    lines = [
        "# Every observer variant: default scene, float64, 1 s, noise and walk on",
        "",
        f"Generated by `benchmarks/bench_simulate.py --variants{only_text}` on {results['date']} "
        f"({results['machine']}, load average {load_at_start:.1f} at the start). The default "
        f"variant (`simulate.default_scenario`) is **{default}**. Batch 1 is `simulate`, "
        "larger batches `simulate_batch` (random initial errors and noise keys); each row in a "
        "fresh process (peak RSS is that process's). s/scenario-s: wall seconds per "
        "simulated second per scenario (best steady call). `measured`: when the row was "
        "measured (`--only` re-measures some variants and keeps the other rows; compare "
        "rows of one time only: the machine's speed moves by 10-50 % between runs).",
        "",
        "| variant | batch | first call (s) | best (s) | median (s) | s/scenario-s | "
        "scenario-steps/s | peak RSS (MB) | measured |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['batch']} | {r['first_call_s']:.1f} | {r['best_s']:.3f} | "
            f"{r['median_s']:.3f} | {r['best_s_per_scenario_second']:.4f} | "
            f"{r['scenario_steps_per_s']:.3g} | {r['peak_rss_mb']:.0f} | "
            f"{r.get('measured', results['date'])} |"
        )
    if not quick:
        out = HERE / "results"
        _files.write_json(out / "variants.json", results)
        _files.write_text(out / "variants.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


def merge_processes(rows: list[dict]) -> dict:
    """One row from the same measurement run in several fresh processes: the best call of
    all (the rate), the median call and each process's best. On the 2-core machine a
    process's steady calls agree within a few percent, but the level moves by up to 1.5x
    from process to process and over tens of seconds (host load), so one process's best
    is not a stable figure."""
    import numpy as np

    times = [t for row in rows for t in row["times_s"]]
    steps = rows[0]["steps"] * rows[0]["batch"]
    merged = dict(rows[0])
    merged.update(
        processes=len(rows),
        times_s=times,
        best_s=min(times),
        median_s=float(np.median(times)),
        scenario_steps_per_s=steps / min(times),
        median_scenario_steps_per_s=steps / float(np.median(times)),
        process_best_s=[row["best_s"] for row in rows],
        compile_s=float(np.median([row["compile_s"] for row in rows])),
    )
    return merged


def measure_numpy(duration: float, max_steps: int) -> dict:
    """The thesis-style loop: one Python iteration per time step (float64)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import observer_reference

    from jaxscan import simulate as sim

    scenario, gains = _scenario(duration, "float64")
    truth, measured, _ = sim._prepare(scenario)
    estimate0, size0 = sim.initial_estimate(scenario)
    n = min(max_steps, scenario.n_steps)
    # Start where the cube is in view, so the loop does its updates.
    first = int(np.argmax(np.asarray(truth.mesh) == 0))
    window = slice(max(first - 2 * scenario.scanner.n_scans, 0), None)
    origins = np.asarray(truth.origins)[window][:n]
    start = time.perf_counter()
    observer_reference.run(
        origins,
        np.asarray(truth.directions)[window][:n],
        np.asarray(truth.in_view)[window][:n],
        np.asarray(measured)[window][:n],
        np.asarray(estimate0.S),
        np.asarray(estimate0.T),
        np.asarray(estimate0.W),
        float(size0),
        np.asarray(scenario.observer.target.vertices),
        np.asarray(scenario.observer.target.triangles),
        gains.to_dict(),
        dt=scenario.scanner.dt,
        n_scans=scenario.scanner.n_scans,
    )
    elapsed = time.perf_counter() - start
    return {"steps": n, "seconds": elapsed, "scenario_steps_per_s": n / elapsed}


def peak_memory(steps: int, batch: int) -> float:
    """Peak resident memory (MB) of a fresh process running one summary-only batch."""
    code = f"""
import resource, sys
sys.path.insert(0, {str(HERE)!r})
import bench_simulate as b
import jax
from jaxscan.simulate import simulate_batch
scenario, gains = b._scenario({steps} * 0.028 / 1024, "float32")
keys, errors = b._batch_inputs(scenario, {batch})
jax.block_until_ready(simulate_batch(scenario, gains, keys=keys, initial_errors=errors))
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    return float(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batches, short runs")
    parser.add_argument("--variants", action="store_true", help="every observer variant")
    parser.add_argument(
        "--only",
        default="",
        help="with --variants: comma-separated variants to re-measure (the others' rows kept)",
    )
    args = parser.parse_args()
    if args.variants:
        only = tuple(name for name in args.only.split(",") if name)
        variants_main(args.quick, only)
        return
    duration = 0.25 if args.quick else 1.0
    batches = (1, 64) if args.quick else (1, 64, 1024)
    repeats = 2 if args.quick else 3
    processes = 1 if args.quick else PROCESSES

    load_at_start = os.getloadavg()[0]
    rows = []
    for dtype in ("float32", "float64"):
        for batch in batches:
            # One subprocess per dtype would isolate x64; the flag is set before any array.
            row = merge_processes(
                [
                    _in_subprocess("measure_jax", batch, dtype, duration, repeats)
                    for _ in range(processes)
                ]
            )
            rows.append(row)
            print(json.dumps(row), flush=True)
    # Longer runs take the segmented path (`jaxscan.segmented`, constant memory).
    long_rows = []
    if not args.quick:
        for batch in (64, 1024):
            row = _in_subprocess("measure_jax", batch, "float32", 3.0, 2)
            long_rows.append(row)
            print(json.dumps(row), flush=True)
    # The vmap path (batch axis first, noise and separation at every step), same run.
    baseline = {}
    for batch in batches:
        row = _in_subprocess("measure_jax", batch, "float32", duration, repeats, "vmap")
        baseline[batch] = row
        print(json.dumps(row), flush=True)
    numpy_row = _in_subprocess("measure_numpy", duration, 2000 if args.quick else 8000)
    print(json.dumps(numpy_row), flush=True)
    memory = {
        str(steps): peak_memory(steps, 64)
        for steps in ((10_000, 100_000, 1_000_000) if not args.quick else (10_000, 100_000))
    }
    print(json.dumps({"peak_memory_mb_batch64": memory}), flush=True)

    import jax

    results = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "jax": jax.__version__,
        "quick": args.quick,
        "load_average_at_start": load_at_start,
        "jax_rows": rows,
        "long_rows": long_rows,
        "vmap_path_rows": list(baseline.values()),
        "numpy_loop": numpy_row,
        "peak_memory_mb_batch64_summary": memory,
    }
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    from jaxscan import _files

    # Atomic (temporary file, then rename): an interrupted run leaves the last results whole.
    _files.write_json(out / "simulate.json", results)
    text = markdown(results, repeats)
    _files.write_text(out / "simulate.md", text)
    print(text)


def markdown(results: dict, repeats: int) -> str:
    """The committed table (benchmarks/results/simulate.md) of a run's results."""
    rows = results["jax_rows"]
    long_rows = results.get("long_rows", [])
    baseline = {row["batch"]: row for row in results["vmap_path_rows"]}
    numpy_row = results["numpy_loop"]
    memory = results["peak_memory_mb_batch64_summary"]
    lines = [
        "# Simulation throughput (scenario-steps per second)",
        "",
        f"{results['date']}, {results['machine']}, jax {results['jax']}"
        + (" (--quick)" if results["quick"] else "")
        + f", load average {results['load_average_at_start']:.1f} at the start"
        + ". `simulate_batch`, summary only, Hokuyo noise, default scene. scenario-steps/s: "
        f"the best of {repeats} calls after the first in each of "
        f"{max(row.get('processes', 1) for row in rows)} fresh processes (the rows of 1 s; "
        "one process for the others); median: the median of those calls (the level moves "
        "by up to 1.5x from process to process on this machine). NumPy: the thesis-style "
        "per-step loop "
        f"({numpy_row['steps']} steps). vmap path: `simulate_batch`'s batch-first `vmap` "
        "of the one-scenario functions (noise and separation at every step), the path it "
        "takes for configurations the batch-last path does not implement.",
        "",
        "| path | dtype | batch | steps | scenario-steps/s | median | x NumPy loop "
        "| x vmap path | compile (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows + long_rows + list(baseline.values()):
        ratio = row["scenario_steps_per_s"] / numpy_row["scenario_steps_per_s"]
        versus = "-"
        same = baseline.get(row["batch"])
        if (
            row["path"] != "vmap"
            and row["dtype"] == "float32"
            and same is not None
            and same["steps"] == row["steps"]
        ):
            versus = f"{row['scenario_steps_per_s'] / same['scenario_steps_per_s']:.1f}"
        path = "vmap" if row["path"] == "vmap" else "simulate_batch"
        median = row.get("median_scenario_steps_per_s")
        lines.append(
            f"| {path} | {row['dtype']} | {row['batch']} | {row['steps']} | "
            f"{row['scenario_steps_per_s']:.3g} | "
            f"{'-' if median is None else f'{median:.3g}'} | {ratio:.0f} | {versus} | "
            f"{row['compile_s']:.1f} |"
        )
    lines += [
        f"| numpy loop | float64 | 1 | {numpy_row['steps']} | "
        f"{numpy_row['scenario_steps_per_s']:.3g} | - | 1 | - | - |",
        "",
        "Peak resident memory, summary only, batch 64, float32: "
        + ", ".join(f"{k} steps: {v:.0f} MB" for k, v in memory.items()),
        "",
        "Runs longer than `segmented.DEFAULT_SEGMENT_LINES` scan lines (65536 steps for the "
        "Hokuyo preset) run in time segments (`jaxscan.segmented`): the rows of "
        f"{long_rows[0]['steps'] if long_rows else 'more'} steps, and the memory runs of "
        "1e5 and 1e6 steps (flat between them).",
        "",
    ]
    return "\n".join(lines)


def _in_subprocess(name: str, *args) -> dict:
    """Run one measurement in a fresh interpreter (clean x64 flag and compile caches)."""
    code = (
        f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import bench_simulate as b; "
        f"print(json.dumps(b.{name}(*{args!r})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
