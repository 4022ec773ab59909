"""`jaxscan tune`: tune the gains, compare on held-out scenarios, write the results.

`run_tune` runs the chosen tuner (`--method`, default `[method] name`), plus random search
and CMA-ES at the same budget unless one of them is the chosen tuner (its result is then
both "tuned" and itself), evaluates the default, tuned, random-search and CMA-ES gains on
the held-out batch with the *exact* simulation, and writes, each atomically:

- `DIR/tuned_gains.toml`: a [gains] table with all seven gains (the frozen ones included),
  loadable by `jaxscan simulate --gains` (`jaxscan.config.gains_from_toml`);
- `DIR/tuning_report.json`: held-out losses (`heldout_loss_default`, `heldout_loss_tuned`,
  `heldout_loss_random_search`, `heldout_loss_cmaes`), training losses, median settling
  times on the held-out batch (`settling_time_s`), the gains, `simulations_used`,
  `best_method` with a sentence saying who won, `wall_time_s`, peak memory;
- `DIR/loss.png`: loss against simulations used, for every tuner.

`--print-config` prints the configuration that would run (`tuning.config.tuning_config_toml`)
and exits; that file passed back with `--config` runs the same tuning.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

from tuning.config import GAIN_NAMES, TuningConfig, load_tuning_config, tuning_config_toml

REPORT_KEYS = (
    "heldout_loss_default",
    "heldout_loss_tuned",
    "heldout_loss_random_search",
    "heldout_loss_cmaes",
    "settling_time_s",
    "simulations_used",
    "wall_time_s",
)
_LABELS = {
    "default": "default gains",
    "tuned": "tuned gains",
    "random_search": "random search",
    "cmaes": "CMA-ES",
}


def _peak_memory_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _median_or_none(values: np.ndarray) -> float | None:
    """Median over scenarios (inf counted as never settling); None when more than half never
    settle."""
    median = float(np.median(values))
    return median if np.isfinite(median) else None


def _settling(summary, index: int) -> dict:
    out = {}
    for name in ("orientation", "position", "size"):
        values = np.asarray(getattr(summary, f"settling_{name}")[index], dtype=np.float64)
        out[name] = _median_or_none(values)
        out[f"{name}_fraction_settled"] = float(np.mean(np.isfinite(values)))
    return out


def _row(tree, index: int):
    """Row `index` of a stacked pytree, keeping a leading axis of 1."""
    import jax

    return jax.tree.map(lambda x: x[index : index + 1], tree)


def _gains_toml(gains: dict[str, float], header: list[str]) -> str:
    import tomli_w

    comments = "".join(f"# {line}\n" for line in header)
    return comments + tomli_w.dumps({"gains": {name: gains[name] for name in GAIN_NAMES}})


def _plot(results: dict, default_loss: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxscan import plotting

    figure, ax = plt.subplots(figsize=(7.5, 4.5), layout="constrained")
    colours = {"gradient": "C0", "random": "C1", "cmaes": "C2"}
    names = {"gradient": "gradient (relaxed loss)", "random": "random search", "cmaes": "CMA-ES"}
    for method, result in results.items():
        colour = colours[method]
        history = result.history
        if method == "gradient":
            steps = [h for h in history if h["kind"] in ("relaxed", "gradient")]
            ax.plot(
                [h["simulations"] for h in steps],
                [h["loss"] for h in steps],
                ".-",
                color=colour,
                lw=0.8,
                ms=3,
                label=names[method],
            )
            exact = [h for h in history if h["kind"] == "exact"]
            ax.plot(
                [h["simulations"] for h in exact],
                [h["loss"] for h in exact],
                "s",
                color=colour,
                mfc="none",
                label="gradient: exact loss at stage ends",
            )
        else:
            best = [h for h in history if h["kind"] == "best"]
            ax.plot(
                [h["simulations"] for h in best],
                [h["loss"] for h in best],
                "-",
                color=colour,
                label=f"{names[method]} (best so far)",
            )
    ax.axhline(default_loss, color="k", lw=0.8, ls="--", label="default gains")
    # Early random draws can be many times worse than the default: keep the scale useful.
    lowest = min(
        [default_loss] + [h["loss"] for r in results.values() for h in r.history if h["loss"] > 0]
    )
    ax.set_ylim(0.9 * lowest, 1.5 * default_loss)
    ax.set_xlabel("simulations of the training batch used (a gradient counts 3)")
    ax.set_ylabel("training loss (normalised time-averaged error)")
    ax.set_title("jaxscan tune: training loss")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    plotting.save_figure(figure, path)


def run_tune(config: TuningConfig, out: str | Path, method: str | None = None, log=None) -> dict:
    """Tune, compare on the held-out batch and write the three files (module doc); returns
    the report."""
    import jax
    import jax.numpy as jnp

    from jaxscan import _files
    from jaxscan.observer import Gains
    from tuning import search
    from tuning.problem import (
        build_problem,
        gains_dict,
        losses_from_summaries,
        population_summaries,
    )

    def say(message: str) -> None:
        if log is not None:
            log(message)

    start = time.perf_counter()
    if method is not None:
        config = config.with_method(method)
    method = config.method.name
    say(
        f"building {config.training.per_motion * len(config.motions)} training and "
        f"{config.heldout.per_motion * len(config.motions)} held-out scenarios "
        f"({config.simulation.run.duration} s each)"
    )
    problem = build_problem(config)
    build_time = time.perf_counter() - start
    parametrisation = problem.parametrisation
    runs = [method] + [m for m in ("random", "cmaes") if m != method]
    results = {}
    for name in runs:
        say(f"running {name} (budget {config.method.budget} simulations)")
        results[name] = search.TUNERS[name](problem, config, log=say)
    chosen = {
        "tuned": results[method],
        "random_search": results["random"],
        "cmaes": results["cmaes"],
    }
    base = config.base_gains()
    gains = {"default": base}
    gains.update(
        {
            key: gains_dict(parametrisation.gains_from_unit(jnp.asarray(r.unit, problem.dtype)))
            for key, r in chosen.items()
        }
    )
    order = ("default", "tuned", "random_search", "cmaes")
    stacked = Gains(
        **{n: jnp.asarray([gains[k][n] for k in order], problem.dtype) for n in GAIN_NAMES}
    )
    say("evaluating on the held-out scenarios (exact simulation)")
    heldout = problem.heldout.with_temperature(None)
    # One set of gains at a time: the shapes of the tuners' own exact evaluations, whose
    # compiled simulation this reuses. The default gains may lie outside the tuned gains'
    # bounds (a zero gain): they are evaluated as they are, not clipped into the box.
    summaries = [
        jax.device_get(population_summaries(_row(stacked, i), heldout)) for i in range(len(order))
    ]
    summary = jax.tree.map(lambda *xs: np.concatenate(xs), *summaries)
    heldout_values = losses_from_summaries(summary, heldout, problem.weights)
    heldout_loss = {key: float(heldout_values[i]) for i, key in enumerate(order)}
    training_batch = problem.training.with_temperature(None)
    default_only = _row(stacked, 0)
    default_training = float(
        losses_from_summaries(
            population_summaries(default_only, training_batch), training_batch, problem.weights
        )[0]
    )
    training_loss = {"default": default_training}
    training_loss.update({k: float(chosen[k].training_loss) for k in order[1:]})
    finite = {k: v if np.isfinite(v) else np.inf for k, v in heldout_loss.items()}
    best = min(order, key=lambda k: finite[k])
    improvement = 1 - heldout_loss["tuned"] / heldout_loss["default"]
    # The baselines that are not the chosen tuner itself.
    rivals = [k for k in ("random_search", "cmaes") if results[method] is not chosen[k]]
    if best == "tuned":
        sentence = (
            f"The tuned gains ({method}) have the lowest held-out loss, "
            f"{heldout_loss['tuned']:.4f}: {100 * improvement:.1f}% below the default gains "
            f"({heldout_loss['default']:.4f})"
        )
        if rivals:
            sentence += " and below " + " and ".join(
                f"{_LABELS[k]} ({heldout_loss[k]:.4f})" for k in rivals
            )
        sentence += " at the same budget."
    else:
        sentence = (
            f"{_LABELS[best]} wins on the held-out scenarios: {heldout_loss[best]:.4f} against "
            f"{heldout_loss['tuned']:.4f} for the tuned gains ({method}) and "
            f"{heldout_loss['default']:.4f} for the default gains."
        )
    wall = time.perf_counter() - start
    n_training = problem.training.size
    report = {
        "method": method,
        "optimiser": config.method.optimiser if method == "gradient" else None,
        "heldout_loss_default": heldout_loss["default"],
        "heldout_loss_tuned": heldout_loss["tuned"],
        "heldout_loss_random_search": heldout_loss["random_search"],
        "heldout_loss_cmaes": heldout_loss["cmaes"],
        "heldout_improvement_over_default": improvement,
        "best_method": best,
        "conclusion": sentence,
        "training_loss": training_loss,
        "settling_time_s": {key: _settling(summary, i) for i, key in enumerate(order)},
        "gains": gains,
        "tuned": list(config.tuned),
        "frozen": list(config.frozen),
        "bounds": {name: list(config.bounds[name]) for name in config.tuned},
        "simulations_used": {
            key: chosen[key].simulations * n_training for key in ("tuned", "random_search", "cmaes")
        },
        "training_batch_simulations_used": {
            key: chosen[key].simulations for key in ("tuned", "random_search", "cmaes")
        },
        "budget_training_batch_simulations": config.method.budget,
        "simulation_unit": (
            "simulations_used counts scenario simulations (training batch size x training-batch "
            "simulations); a gradient evaluation counts as 3 simulations"
        ),
        "temperatures": list(config.method.temperatures),
        "scenarios": {
            "training": n_training,
            "heldout": problem.heldout.size,
            "motions": len(config.motions),
            "duration_s": config.simulation.run.duration,
            "dtype": config.simulation.run.dtype,
            "training_seed": config.training.seed,
            "heldout_seed": config.heldout.seed,
        },
        "loss_weights": {
            "orientation": config.loss.orientation,
            "position": config.loss.position,
            "size": config.loss.size,
        },
        "wall_time_s": wall,
        "wall_time_by_method_s": {r.method: r.wall_time_s for r in results.values()},
        "build_time_s": build_time,
        "peak_memory_mb": _peak_memory_mb(),
        "history": {r.method: r.history for r in results.values()},
        "config": str(config.source) if config.source is not None else None,
    }
    header = [
        f"written by jaxscan tune ({method}); held-out loss {heldout_loss['tuned']:.4f}, "
        f"default gains {heldout_loss['default']:.4f}",
        "load with: jaxscan simulate --gains tuned_gains.toml",
    ]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # Everything is computed before anything is written; each file is renamed into place.
    _files.write_text(out / "tuned_gains.toml", _gains_toml(gains["tuned"], header))
    _plot(results, default_training, out / "loss.png")
    _files.write_json(out / "tuning_report.json", report)
    say(sentence)
    return report


def _command(args: argparse.Namespace) -> int:
    try:
        config = load_tuning_config(args.config)
        if args.method is not None:
            config = config.with_method(args.method)
    except ValueError as error:
        print(f"jaxscan tune: {error}", file=sys.stderr)
        return 2
    if args.print_config:
        # What runs: the file (or the default) with its [simulation] config file merged and
        # --method applied, every key at its value.
        print(tuning_config_toml(config), end="")
        return 0
    report = run_tune(config, args.out, log=lambda m: print(f"jaxscan tune: {m}", file=sys.stderr))
    print(
        f"held-out loss: default {report['heldout_loss_default']:.4f}, tuned "
        f"{report['heldout_loss_tuned']:.4f}, random search "
        f"{report['heldout_loss_random_search']:.4f}, CMA-ES {report['heldout_loss_cmaes']:.4f} "
        f"(wall {report['wall_time_s']:.0f} s) -> {args.out}",
        file=sys.stderr,
    )
    return 0


def add_tune_parser(commands) -> argparse.ArgumentParser:
    """Register `tune` on an argparse subparsers object (`jaxscan tune`)."""
    parser = commands.add_parser(
        "tune",
        help="tune the observer gains by gradient (compared with random search and CMA-ES)",
        description=(
            "Tune the observer's gains over a batch of scenarios (gradient through a smooth "
            "relaxation of the observer by default), compare the default, tuned, random-search "
            "and CMA-ES gains on held-out scenarios with the exact simulation, and write "
            "DIR/tuned_gains.toml, DIR/tuning_report.json and DIR/loss.png. Without --config: "
            "tuning/configs/default.toml (orientation + size, stationary and rotating cube, "
            "Hokuyo noise)."
        ),
    )
    parser.add_argument("--config", metavar="FILE.toml", help="tuning configuration")
    parser.add_argument("--out", default="out/tune", metavar="DIR", help="output folder")
    parser.add_argument(
        "--method",
        choices=("gradient", "cmaes", "random"),
        help="the tuner whose gains are written (default: [method] name of the config)",
    )
    parser.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective tuning configuration (the default or --config, with "
        "--method, every key at its value) as TOML, and exit",
    )
    parser.set_defaults(func=_command)
    return parser


def main(argv=None) -> int:
    """`python -m tuning.cli --config FILE --out DIR [--method M] [--print-config]`."""
    parser = argparse.ArgumentParser(prog="python -m tuning.cli")
    commands = parser.add_subparsers(dest="command")
    add_tune_parser(commands)
    from jaxscan import _cache, _interrupt

    for command in commands.choices.values():
        _cache.add_option(command)
    args = parser.parse_args(["tune", *(sys.argv[1:] if argv is None else argv)])
    # JAX's persistent compilation cache, as for `jaxscan tune` (`jaxscan._cache`).
    _cache.setup(args)

    # Ctrl-C: "interrupted" on stderr and status 130, no traceback (as `jaxscan tune`).
    return _interrupt.run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
