"""The initial-condition sweep of section 4.2.6: settling time over initial angle x size errors.

`jaxscan sweep --config FILE --out DIR [--resume] [--chunk-size N]` (or
`python -m experiments.sweep ...`) reads a simulation configuration with a `[sweep]` table:

```toml
[sweep]
angles_deg = { start = 5.0, stop = 50.0, num = 16 }    # or an array: [5.0, 10.0, ...]
size_errors = { start = -0.45, stop = 0.45, num = 16 } # relative, or an array
chunk_size = 64                                        # cells a chunk
```

plus the usual sections (`[initial_error] rotation_deg` and `size` are replaced by the grid;
its rotation axis, position, twist and wrench apply to every cell). Every cell shares the
scenario's noise key, so cells differ only in their initial estimate, and the ground truth is
cast once (`simulate.simulate_batch`). The batch is split across all JAX devices
(`jaxscan.batch`) and computed in chunks: `DIR/chunks/chunk_0000.npz`, ... are saved as they
finish and `--resume` skips them. With `--distributed` the same command runs in one process
a host (`jaxscan.batch.initialize_distributed`; the README gives the SLURM and SSH commands):
the processes compute every chunk together, process 0 writes. The grid is then assembled into

- `DIR/sweep.npz`: `angles_deg` (A,), `size_errors` (S,), per quantity q in orientation, size,
  position: `settling_<q>_s` (A,S) (inf: never settles), `final_<q>_error` (deg, relative, m),
  `mean_<q>_error`, `converged_<q>` (A,S) bool (settling time finite); `settling_time_s`
  (A,S) the later of orientation and size (inf unless both settle) and `converged` (both);
  `n_updates`, `update_overflow`; `config_toml` (the configuration, as text).
- `DIR/sweep.png`: settling-time heatmaps, non-converged cells grey with a cross.
- `DIR/sweep.json`: the fractions of converged cells and settling-time statistics.

`--print-config` prints the sweep configuration that would run (`sweep_toml`: every key at
its value, the grid as ranges where they give it exactly) and exits; that file passed back
with `--config` runs the same sweep, and `--resume` accepts either's chunks.

Settling time is `simulate.Summary`'s: the first time after which |error| stays within 5% of
its initial value to the end of the run (the thesis's "time to within 5%").
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from experiments import cases as cases_lib
from jaxscan import config as config_lib

_SWEEP_KEYS = ("angles_deg", "size_errors", "chunk_size")
_QUANTITIES = ("orientation", "size", "position")


@dataclass(frozen=True)
class SweepSpec:
    """The grid of a sweep.

    Arguments:
        angles_deg: (A,) initial orientation errors, deg, in [0, 180].
        size_errors: (S,) initial relative size errors, > -1.
        chunk_size: cells computed and saved together (>= 1).
    """

    angles_deg: tuple[float, ...] = tuple(np.linspace(5.0, 50.0, 16))
    size_errors: tuple[float, ...] = tuple(np.linspace(-0.45, 0.45, 16))
    chunk_size: int = 64

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.angles_deg), len(self.size_errors)


def _values(where: str, value: Any) -> tuple[float, ...]:
    """An array of numbers, or {start, stop, num} (inclusive linspace)."""
    if isinstance(value, dict):
        keys = set(value)
        if keys != {"start", "stop", "num"}:
            raise ValueError(f"{where} = {value!r}: a range needs exactly start, stop, num")
        num = value["num"]
        if not (isinstance(num, int) and not isinstance(num, bool) and num >= 1):
            raise ValueError(f"{where} num = {num!r}: must be an integer >= 1")
        for key in ("start", "stop"):
            if not _number(value[key]):
                raise ValueError(f"{where} {key} = {value[key]!r}: must be a finite number")
        return tuple(float(v) for v in np.linspace(value["start"], value["stop"], num))
    if not isinstance(value, list) or not value or not all(_number(v) for v in value):
        raise ValueError(
            f"{where} = {value!r}: must be a non-empty array of numbers or {{start, stop, num}}"
        )
    return tuple(float(v) for v in value)


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def parse_sweep(table: Any) -> SweepSpec:
    """Validate a `[sweep]` table; errors name the key (`[sweep] angles_deg = ...`)."""
    if not isinstance(table, dict):
        raise ValueError("[sweep]: must be a table")
    for key in table:
        if key not in _SWEEP_KEYS:
            raise ValueError(f"unknown key [sweep] {key}: allowed {', '.join(_SWEEP_KEYS)}")
    default = SweepSpec()
    angles = _values("[sweep] angles_deg", table.get("angles_deg", list(default.angles_deg)))
    sizes = _values("[sweep] size_errors", table.get("size_errors", list(default.size_errors)))
    if not all(0 <= a <= 180 for a in angles):
        raise ValueError(f"[sweep] angles_deg = {list(angles)}: must be in [0, 180]")
    if not all(s > -1 for s in sizes):
        raise ValueError(f"[sweep] size_errors = {list(sizes)}: must be > -1 (relative)")
    chunk = table.get("chunk_size", default.chunk_size)
    if not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ValueError(f"[sweep] chunk_size = {chunk!r}: must be an integer >= 1")
    return SweepSpec(angles, sizes, chunk)


def sweep_from_dict(
    data: dict[str, Any],
) -> tuple[SweepSpec, config_lib.SimulationConfig, dict[str, Any]]:
    """(SweepSpec, SimulationConfig, [experiment] metadata) of a parsed sweep configuration."""
    data = dict(data)
    if "sweep" not in data:
        raise ValueError("no [sweep] table: not a sweep configuration")
    spec = parse_sweep(data.pop("sweep"))
    meta = cases_lib.parse_experiment(data.pop("experiment", {}), "sweep")
    if meta["vary"]:
        raise ValueError("[experiment.vary]: not allowed in a sweep configuration")
    return spec, config_lib.config_from_dict(data), meta


def load_sweep(path: str | Path):
    """`sweep_from_dict` of a TOML file; errors name the file and the key."""
    data = cases_lib.read_toml(path)
    try:
        return sweep_from_dict(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _values_written(values: tuple[float, ...]) -> Any:
    """`values` as a [sweep] axis: {start, stop, num} when that range gives exactly these
    values (3 or more), else the array."""
    if len(values) >= 3:
        spaced = tuple(float(v) for v in np.linspace(values[0], values[-1], len(values)))
        if spaced == values:
            return {"start": values[0], "stop": values[-1], "num": len(values)}
    return list(values)


def sweep_to_dict(
    spec: SweepSpec, config: config_lib.SimulationConfig, meta: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Nested plain dict of a sweep configuration, every key at the value it runs with
    (TOML-writable): [experiment] (name, figure, claims, description), [sweep] (both axes,
    as a range where one gives them exactly, and the chunk size) and the simulation sections
    as `jaxscan.config.config_to_dict` writes them. `sweep_from_dict` of the result gives the
    same grid, metadata, and a configuration with the same `effective_config` and
    `fingerprint` (so `--resume` accepts the chunks of either)."""
    meta = cases_lib.parse_experiment({}, "sweep") if meta is None else meta
    return {
        "experiment": {
            "name": meta["name"],
            "figure": meta["figure"],
            "claims": list(meta["claims"]),
            "description": meta["description"],
        },
        "sweep": {
            "angles_deg": _values_written(spec.angles_deg),
            "size_errors": _values_written(spec.size_errors),
            "chunk_size": spec.chunk_size,
        },
        **config_lib.config_to_dict(config),
    }


def sweep_toml(
    spec: SweepSpec, config: config_lib.SimulationConfig, meta: dict[str, Any] | None = None
) -> str:
    """`sweep_to_dict` as TOML (what `jaxscan sweep --print-config` prints)."""
    return tomli_w.dumps(sweep_to_dict(spec, config, meta))


def initial_errors(spec: SweepSpec, config: config_lib.SimulationConfig):
    """The grid's InitialError, cells in row-major order (angle index * S + size index).

    Each cell: rotation by its angle about `[initial_error] rotation_axis` in {F}, its size
    error, and the configuration's position, twist and wrench errors.
    """
    import jax.numpy as jnp

    from jaxscan.simulate import InitialError

    e = config.initial_error
    dtype = jnp.float64 if config.run.dtype == "float64" else jnp.float32
    axis = np.asarray(e.rotation_axis, float) / np.linalg.norm(e.rotation_axis)
    angles, sizes = np.meshgrid(
        np.deg2rad(spec.angles_deg), np.asarray(spec.size_errors), indexing="ij"
    )
    n = angles.size

    def tile(v):
        return jnp.asarray(np.broadcast_to(np.asarray(v, float), (n, len(v))), dtype)

    return InitialError(
        rotation=jnp.asarray(angles.reshape(-1, 1) * axis, dtype),
        position=tile(e.position),
        size=jnp.asarray(sizes.reshape(-1), dtype),
        twist=tile(e.twist),
        wrench=tile(e.wrench),
    )


def fingerprint(spec: SweepSpec, config: config_lib.SimulationConfig) -> str:
    """A hash of everything that decides the cells' values (the chunk size is checked
    separately by `jaxscan.batch.run_chunks`)."""
    data = {
        "angles_deg": list(spec.angles_deg),
        "size_errors": list(spec.size_errors),
        "config": config_lib.config_to_dict(config),
    }
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _cell_arrays(summary) -> dict[str, np.ndarray]:
    return {
        "settling_orientation_s": np.asarray(summary.settling_orientation, float),
        "settling_size_s": np.asarray(summary.settling_size, float),
        "settling_position_s": np.asarray(summary.settling_position, float),
        "final_orientation_error_deg": np.rad2deg(np.asarray(summary.final_orientation_error)),
        "final_size_error": np.asarray(summary.final_size_error, float),
        "final_position_error_m": np.asarray(summary.final_position_error, float),
        "mean_orientation_error_deg": np.rad2deg(np.asarray(summary.mean_orientation_error)),
        "mean_size_error": np.asarray(summary.mean_size_error, float),
        "mean_position_error_m": np.asarray(summary.mean_position_error, float),
        "n_updates": np.asarray(summary.n_updates),
        "update_overflow": np.asarray(summary.update_overflow),
    }


def run_sweep(
    config: config_lib.SimulationConfig,
    spec: SweepSpec,
    out: str | Path,
    *,
    resume: bool = False,
    chunk_size: int | None = None,
    progress: bool = True,
    mesh=None,
    on_chunk: Callable[[int], None] | None = None,
    config_text: str = "",
) -> dict[str, Any]:
    """Run the sweep, write `out/sweep.npz`, `out/sweep.png`, `out/sweep.json`.

    Arguments:
        config: the simulation configuration (its initial rotation angle and size error are
            replaced by the grid's).
        spec: the grid.
        out: output folder; finished chunks go to `out/chunks/`.
        resume: skip the chunks already in `out/chunks/` (refused if they belong to another
            configuration, grid or chunk size).
        chunk_size: overrides `spec.chunk_size`.
        mesh: device mesh (default: all devices, `jaxscan.batch.device_mesh`).
        on_chunk: called with each chunk's index once it is saved (test hook).
    Returns:
        The grid as a dict of arrays (what sweep.npz holds) plus "stats" (sweep.json) and
        "chunks" (jaxscan.batch.ChunkStats).
    """
    import jax

    from jaxscan import _files, batch

    out = Path(out)
    chunk = spec.chunk_size if chunk_size is None else chunk_size
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk_size = {chunk!r}: must be an int >= 1")
    mesh = batch.device_mesh() if mesh is None else mesh
    # Every chunk is padded to one shape (a multiple of the device count): one compile.
    padded = mesh.size * -(-chunk // mesh.size)
    scenario, gains = config_lib.build(config)
    # A noise-free sweep gets the noise model that adds exactly nothing: same results, and
    # the compile is shared with noisy sweeps of the same shape.
    scenario = batch.with_noise_model(scenario, config.observer.bias_compensation)
    errors = initial_errors(spec, config)
    n_cells = spec.shape[0] * spec.shape[1]
    state = {"max_updates": batch.default_max_updates(scenario.duration)}

    def compute(start: int, stop: int) -> dict[str, np.ndarray]:
        index = np.minimum(np.arange(start, start + padded), stop - 1)
        cells = jax.tree.map(lambda x: x[index], errors)
        result = batch.simulate_initial_errors(
            scenario, gains, cells, max_updates=state["max_updates"], mesh=mesh
        )
        if np.any(result.summary.update_overflow):
            # Every cell shares one noise key, hence one update count: one retry is enough.
            state["max_updates"] = batch.exact_max_updates(result.summary.n_updates)
            result = batch.simulate_initial_errors(
                scenario, gains, cells, max_updates=state["max_updates"], mesh=mesh
            )
        arrays = _cell_arrays(result.summary)
        return {k: v[: stop - start] for k, v in arrays.items()}

    cells, stats = batch.run_chunks(
        compute,
        n_cells,
        chunk,
        out / "chunks",
        fingerprint=fingerprint(spec, config),
        resume=resume,
        progress=progress,
        description="sweep cells",
        on_chunk=on_chunk,
    )
    grid = assemble(spec, cells)
    text = config_text or tomli_w.dumps(config_lib.config_to_dict(config))
    grid["config_toml"] = np.asarray(text)
    summary = sweep_stats(grid)
    if jax.process_index() == 0:
        _files.write_npz(out / "sweep.npz", **grid)
        _files.write_figure(out / "sweep.png", plot_sweep(grid))
        _files.write_json(out / "sweep.json", summary)
    return {**grid, "stats": summary, "chunks": stats}


def assemble(spec: SweepSpec, cells: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The (A,S) grid arrays from the per-cell arrays (row-major), with the converged masks."""
    shape = spec.shape
    grid: dict[str, np.ndarray] = {
        "angles_deg": np.asarray(spec.angles_deg),
        "size_errors": np.asarray(spec.size_errors),
    }
    for name, values in cells.items():
        grid[name] = values.reshape(shape)
    for q in _QUANTITIES:
        grid[f"converged_{q}"] = np.isfinite(grid[f"settling_{q}_s"])
    grid["converged"] = grid["converged_orientation"] & grid["converged_size"]
    both = np.maximum(grid["settling_orientation_s"], grid["settling_size_s"])
    grid["settling_time_s"] = np.where(grid["converged"], both, np.inf)
    return grid


def sweep_stats(grid: dict[str, np.ndarray]) -> dict[str, Any]:
    """Fractions of converged cells and settling-time statistics (JSON-ready)."""

    def times(values):
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            return {"median_s": None, "max_s": None}
        return {"median_s": float(np.median(finite)), "max_s": float(finite.max())}

    return {
        "shape": list(grid["converged"].shape),
        "angles_deg": [float(a) for a in grid["angles_deg"]],
        "size_errors": [float(s) for s in grid["size_errors"]],
        "fraction_converged": {
            "orientation": float(grid["converged_orientation"].mean()),
            "size": float(grid["converged_size"].mean()),
            "both": float(grid["converged"].mean()),
        },
        "settling_orientation": times(grid["settling_orientation_s"]),
        "settling_size": times(grid["settling_size_s"]),
        "settling_both": times(grid["settling_time_s"]),
        "final_orientation_error_deg": {
            "median": float(np.median(grid["final_orientation_error_deg"])),
            "max": float(np.max(grid["final_orientation_error_deg"])),
        },
        "final_abs_size_error_pct": {
            "median": float(np.median(100 * np.abs(grid["final_size_error"]))),
            "max": float(np.max(100 * np.abs(grid["final_size_error"]))),
        },
        "update_overflow": bool(np.any(grid["update_overflow"])),
    }


def plot_sweep(grid: dict[str, np.ndarray], *, title: str | None = None):
    """Heatmaps over the grid: top, the settling times (orientation, size, both), cells that
    never settle grey with a black cross; bottom, the final orientation and size errors.
    Returns the matplotlib Figure."""
    import matplotlib.pyplot as plt

    angles, sizes = grid["angles_deg"], 100 * grid["size_errors"]
    panels = [
        ("orientation", grid["settling_orientation_s"]),
        ("size", grid["settling_size_s"]),
        ("both", grid["settling_time_s"]),
    ]
    finite = np.concatenate([v[np.isfinite(v)].ravel() for _, v in panels] + [np.zeros(1)])
    vmax = max(float(finite.max()), 1e-3)
    figure, axes = plt.subplots(2, 3, figsize=(15, 8.8), layout="constrained")
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.8")
    # Cells on an index grid (the grid need not be evenly spaced), labelled with the values.
    for ax, (label, values) in zip(axes[0], panels, strict=True):
        masked = np.ma.masked_invalid(np.where(np.isfinite(values), values, np.nan))
        image = _heatmap(ax, masked, angles, sizes, cmap, vmin=0.0, vmax=vmax)
        ii, jj = np.nonzero(~np.isfinite(values))
        ax.scatter(jj, ii, marker="x", color="k", s=22, linewidths=0.9)
        never = int((~np.isfinite(values)).sum())
        ax.set_title(f"{label}: time to within 5% ({never}/{values.size} never)")
    figure.colorbar(image, ax=axes[0], label="settling time (s); grey with x: never settles")
    finals = [
        ("final orientation error (deg)", grid["final_orientation_error_deg"], "magma"),
        ("final |size error| (%)", 100 * np.abs(grid["final_size_error"]), "magma"),
    ]
    for ax, (label, values, name) in zip(axes[1], finals, strict=False):
        image = _heatmap(ax, values, angles, sizes, plt.get_cmap(name))
        ax.set_title(label)
        figure.colorbar(image, ax=ax)
    axes[1, 2].axis("off")
    if title:
        figure.suptitle(title)
    return figure


def _heatmap(ax, values, angles, sizes, cmap, **limits):
    image = ax.imshow(
        values, origin="lower", cmap=cmap, aspect="auto", interpolation="nearest", **limits
    )
    _ticks(ax.set_xticks, sizes, "{:+.0f}")
    _ticks(ax.set_yticks, angles, "{:.0f}")
    ax.set_xlabel("initial size error (%)")
    ax.set_ylabel("initial angle error (deg)")
    return image


def _ticks(set_ticks, values: np.ndarray, fmt: str) -> None:
    step = max(1, len(values) // 8)
    index = np.arange(0, len(values), step)
    set_ticks(index, [fmt.format(values[i]) for i in index])


def reduced(spec: SweepSpec, n: int = 4, chunk_size: int = 8) -> SweepSpec:
    """A smaller grid of `n` x `n` values picked evenly from `spec` (for --quick runs)."""

    def pick(values):
        index = np.unique(np.round(np.linspace(0, len(values) - 1, min(n, len(values)))))
        return tuple(values[int(i)] for i in index)

    return SweepSpec(pick(spec.angles_deg), pick(spec.size_errors), chunk_size)


def _command(args: argparse.Namespace) -> int:
    import jax

    if args.distributed and not args.print_config:
        from jaxscan import batch

        # Before any other JAX call (reading a configuration may build arrays). Every host
        # runs this same command; see `jaxscan.batch.initialize_distributed`.
        try:
            batch.initialize_distributed()
        except (ValueError, RuntimeError) as error:
            print(
                f"jaxscan sweep: --distributed: {error} (run it under SLURM or Open MPI, or "
                "set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID)",
                file=sys.stderr,
            )
            return 2
    try:
        spec, config, meta = load_sweep(args.config)
        config_text = Path(args.config).read_text()
        if args.chunk_size is not None:
            if args.chunk_size < 1:
                raise ValueError(f"--chunk-size {args.chunk_size}: must be >= 1")
            spec = dataclasses.replace(spec, chunk_size=args.chunk_size)
    except ValueError as error:
        print(f"jaxscan sweep: {error}", file=sys.stderr)
        return 2
    if args.print_config:
        # What runs: the file with every key left out at its value, --chunk-size applied.
        print(sweep_toml(spec, config, meta), end="")
        return 0
    start = time.perf_counter()
    a, s = spec.shape
    where = f"{jax.device_count()} device(s)"
    if jax.process_count() > 1:
        where += f", process {jax.process_index()} of {jax.process_count()}"
    print(
        f"jaxscan sweep: {a} x {s} cells, {config.run.duration:g} s each, on {where}",
        file=sys.stderr,
    )
    try:
        result = run_sweep(
            config,
            spec,
            args.out,
            resume=args.resume,
            progress=not args.no_progress,
            config_text=config_text,
        )
    except ValueError as error:
        print(f"jaxscan sweep: {error}", file=sys.stderr)
        return 2
    fraction = result["stats"]["fraction_converged"]
    chunks = result["chunks"]
    print(
        f"converged: orientation {fraction['orientation']:.0%}, size {fraction['size']:.0%}, "
        f"both {fraction['both']:.0%}; {len(chunks.computed)} chunk(s) computed, "
        f"{len(chunks.skipped)} resumed (wall {time.perf_counter() - start:.1f} s) -> {args.out}",
        file=sys.stderr,
    )
    return 0


def add_sweep_parser(commands) -> argparse.ArgumentParser:
    """Register `sweep` on an argparse subparsers object (`jaxscan sweep`)."""
    parser = commands.add_parser(
        "sweep",
        help="settling time over a grid of initial angle x size errors (thesis 4.2.6)",
        description=(
            "Run a grid of initial orientation x size errors as one batched computation split "
            "across all JAX devices, in chunks saved to DIR/chunks/ (--resume skips them), and "
            "write DIR/sweep.npz, DIR/sweep.png and DIR/sweep.json. The configuration is a "
            "simulation TOML with a [sweep] table (angles_deg, size_errors, chunk_size); see "
            "experiments/configs/sweep_4_2_6.toml."
        ),
    )
    parser.add_argument("--config", required=True, metavar="FILE.toml", help="sweep config")
    parser.add_argument("--out", default="out/sweep", metavar="DIR", help="output folder")
    parser.add_argument("--resume", action="store_true", help="skip finished chunks in DIR")
    parser.add_argument("--chunk-size", type=int, metavar="N", help="cells a chunk")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective sweep configuration (--config with every key left out at "
        "its value, --chunk-size applied) as TOML, and exit",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="several processes or hosts: join them first (jax.distributed.initialize(); "
        "the coordinator from SLURM/Open MPI or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID); run the same command in every process; with --resume DIR must be "
        "on a filesystem all hosts share",
    )
    parser.set_defaults(func=_command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m experiments.sweep --config FILE --out DIR [--resume] [--chunk-size N]`."""
    parser = argparse.ArgumentParser(prog="python -m experiments.sweep")
    commands = parser.add_subparsers(dest="command")
    add_sweep_parser(commands)
    from jaxscan import _cache, _interrupt

    for command in commands.choices.values():
        _cache.add_option(command)
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    # JAX's persistent compilation cache, as for `jaxscan sweep` (`jaxscan._cache`).
    _cache.setup(args, program=argv is None)

    # Ctrl-C: "interrupted" on stderr and status 130, no traceback (as `jaxscan sweep`).
    return _interrupt.run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
