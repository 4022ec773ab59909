"""`jaxscan tune`: tune the gains, compare on held-out scenarios, write the results.

`run_tune` runs the chosen tuner (`--method`, default `[method] name`) and its peers at the
same budget (`PEERS`: gradient, random search, CMA-ES, Optuna TPE; each `--seeds N` times),
evaluates the default gains and every run's gains on the held-out batch with the *exact*
simulation, and writes, each atomically:

- `DIR/tuned_gains.toml`: a [gains] table with all seven gains (the frozen ones included),
  loadable by `jaxscan simulate --gains` (`jaxscan.config.gains_from_toml`), and where
  observer options were tuned (`tuning.config.OPTION_NAMES`, e.g. `time_constant`) an
  [observer_options] table with them (`--gains` reads the gains only; put the options in the
  `--config` file's [observer_options]): the chosen tuner's run with the lowest training
  loss;
- `DIR/tuning_report.json`: held-out losses (`heldout_loss_default`, `heldout_loss_tuned`,
  each peer's median `heldout_loss_random_search`, `heldout_loss_cmaes`, `heldout_loss_tpe`;
  `heldout_loss_median`, `heldout_loss_range` and `heldout_loss_by_seed` of every tuner;
  `heldout_loss_by_motion` and `heldout_loss_by_case` of the default and tuned gains, the
  held-out-only motions named in `unseen_motions`), training losses, median settling times
  on the held-out batch (`settling_time_s`), the gains, `simulations_used`, `best_method`
  (decided on the medians) with a sentence saying who won, `shipped_defaults` (whether the
  winner's gains would become the defaults: only if they also keep `jaxscan simulate`'s
  default scene's final errors, `tuning.shipping`), `wall_time_s`, peak memory;
- `DIR/loss.png`: loss against simulations used, for every tuner (its first seed).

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

from tuning.config import (
    GAIN_NAMES,
    TuningConfig,
    load_tuning_config,
    motion_label,
    tuning_config_toml,
)

REPORT_KEYS = (
    "heldout_loss_default",
    "heldout_loss_tuned",
    "heldout_loss_random_search",
    "heldout_loss_cmaes",
    "heldout_loss_tpe",
    "heldout_loss_median",
    "heldout_loss_range",
    "heldout_loss_by_motion",
    "settling_time_s",
    "simulations_used",
    "wall_time_s",
)
# The tuners every run compares at the same budget (the chosen one among them or beside).
PEERS = ("gradient", "random", "cmaes", "tpe")
_KEYS = {"gradient": "gradient", "random": "random_search", "cmaes": "cmaes", "tpe": "tpe"}
_NAMES = {
    "default": "the default gains",
    "gradient": "gradient",
    "random": "random search",
    "cmaes": "CMA-ES",
    "tpe": "Optuna TPE",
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

    from tuning.config import OPTION_NAMES

    comments = "".join(f"# {line}\n" for line in header)
    tables = {"gains": {name: gains[name] for name in GAIN_NAMES}}
    options = {name: gains[name] for name in OPTION_NAMES if name in gains}
    if options:
        tables["observer_options"] = options
    return comments + tomli_w.dumps(tables)


def _plot(results: dict, default_loss: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxscan import plotting

    figure, ax = plt.subplots(figsize=(7.5, 4.5), layout="constrained")
    colours = {"gradient": "C0", "random": "C1", "cmaes": "C2", "tpe": "C3"}
    names = {
        "gradient": "gradient",
        "random": "random search",
        "cmaes": "CMA-ES",
        "tpe": "Optuna TPE",
    }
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


def run_tune(
    config: TuningConfig,
    out: str | Path,
    method: str | None = None,
    log=None,
    seeds: int = 1,
) -> dict:
    """Tune, compare on the held-out batch and write the three files (module doc); returns
    the report. `seeds`: every tuner runs this many times (`[method] seed` + 0 ..
    seeds - 1); held-out losses are medians over the seeds, `best_method` is decided on
    the medians, and the tuned gains written are the chosen tuner's run with the lowest
    *training* loss (the held-out batch never selects)."""
    import jax
    import jax.numpy as jnp

    from jaxscan import _files
    from tuning import search, shipping
    from tuning.problem import (
        build_problem,
        gains_dict,
        losses_by_group,
        losses_from_summaries,
        population_summaries,
        tunables_of,
    )

    def say(message: str) -> None:
        if log is not None:
            log(message)

    if not (isinstance(seeds, int) and seeds >= 1):
        raise ValueError(f"--seeds = {seeds!r}: must be an int >= 1")
    start = time.perf_counter()
    if method is not None:
        config = config.with_method(method)
    method = config.method.name
    faces = len(config.cases_faces())
    n_training = config.training.per_motion * len(config.motions) * faces
    n_heldout = (
        config.heldout.per_motion
        * (len(config.motions) + len(config.extra_heldout_motions))
        * faces
    )
    say(
        f"building {n_training} training and {n_heldout} held-out scenarios "
        f"({config.simulation.run.duration} s each)"
    )
    problem = build_problem(config)
    build_time = time.perf_counter() - start
    parametrisation = problem.parametrisation
    runs = [method] + [m for m in PEERS if m != method]
    results: dict[str, list] = {}
    for name in runs:
        results[name] = []
        for index in range(seeds):
            seed = config.method.seed + index
            say(f"running {name} (seed {seed}, budget {config.method.budget} simulations)")
            results[name].append(search.TUNERS[name](problem, config, log=say, seed=seed))
    base = config.base_parameters()

    def gains_of(result) -> dict[str, float]:
        unit = jnp.asarray(result.unit, problem.dtype)
        return gains_dict(parametrisation.tunables_from_unit(unit))

    say("evaluating on the held-out scenarios (exact simulation)")
    heldout = problem.heldout.with_temperature(None)

    def evaluate(gains: dict[str, float]):
        # One set of gains at a time: the default gains may lie outside the tuned gains'
        # bounds (a zero gain): they are evaluated as they are, not clipped into the box.
        one = tunables_of(gains, config.tuned, problem.dtype, batch=1)
        summary = jax.device_get(population_summaries(one, heldout))
        value = float(losses_from_summaries(summary, heldout, problem.weights)[0])
        per_group = losses_by_group(_row_of(summary, 0), heldout, problem.weights)
        return value, summary, per_group

    default_value, default_summary, default_groups = evaluate(base)
    evaluations = {
        name: [evaluate(gains_of(result)) for result in runs_of]
        for name, runs_of in results.items()
    }
    medians = {name: float(np.median([e[0] for e in evs])) for name, evs in evaluations.items()}
    # The chosen tuner's gains: its run with the lowest training loss.
    chosen_index = int(np.argmin([r.training_loss for r in results[method]]))
    chosen = results[method][chosen_index]
    tuned_value, tuned_summary, tuned_groups = evaluations[method][chosen_index]
    heldout_loss = {"default": default_value, "tuned": tuned_value}
    for name in PEERS:
        heldout_loss[_KEYS[name]] = medians[name]
    finite = {k: v if np.isfinite(v) else np.inf for k, v in medians.items()}
    best_tuner = min(runs, key=lambda k: finite[k])
    best = "default" if default_value <= finite[best_tuner] else best_tuner
    improvement = 1 - medians[method] / default_value
    rivals = [m for m in runs if m != method]
    seeds_text = f" (median of {seeds} seeds)" if seeds > 1 else ""
    if best == method:
        sentence = (
            f"The {_NAMES[method]} tuner has the lowest held-out loss{seeds_text}, "
            f"{medians[method]:.4f}: {100 * improvement:.1f}% below the default gains "
            f"({default_value:.4f}) and below "
            + " and ".join(f"{_NAMES[k]} ({medians[k]:.4f})" for k in rivals)
            + " at the same budget."
        )
    elif best == "default":
        sentence = (
            f"No tuner beats the default gains on the held-out scenarios: default "
            f"{default_value:.4f}, "
            + ", ".join(f"{_NAMES[k]} {medians[k]:.4f}" for k in runs)
            + f"{seeds_text}."
        )
    else:
        sentence = (
            f"{_NAMES[best]} wins on the held-out scenarios{seeds_text}: {medians[best]:.4f} "
            f"against {medians[method]:.4f} for the {_NAMES[method]} tuner and "
            f"{default_value:.4f} for the default gains."
        )
    say("checking the gradient at the tuned gains against central differences")
    check = search.gradient_check(problem, config, results["gradient"][0].unit)
    training_batch = problem.training.with_temperature(None)
    default_only = tunables_of(base, config.tuned, problem.dtype, batch=1)
    default_training = float(
        losses_from_summaries(
            population_summaries(default_only, training_batch), training_batch, problem.weights
        )[0]
    )
    n_training = problem.training.size
    gains = {"default": base, "tuned": gains_of(chosen)}
    for name in PEERS:
        runs_of = results[name]
        gains[_KEYS[name]] = gains_of(runs_of[int(np.argmin([r.training_loss for r in runs_of]))])
    # Issue 18's shipped defaults: the held-out winner only if it keeps the default scene's
    # final accuracy (`tuning.shipping`).
    check_scene = config.shipping

    def scene_errors(values):
        return shipping.default_scene_errors(
            values,
            config.tuned,
            problem.dtype,
            config.simulation.observer.variant,
            check_scene.duration,
            check_scene.seeds,
        )

    default_scene = best_scene = None
    if check_scene.seeds > 0:
        say(
            f"checking the winner on jaxscan simulate's default scene "
            f"({check_scene.duration:g} s, {check_scene.seeds} noise keys)"
        )
        default_scene = scene_errors(base)
        if best != "default":
            best_scene = scene_errors(gains[_KEYS[best]])
    best_loss = default_value if best == "default" else medians[best]
    shipped = shipping.decide(
        best, default_value, best_loss, default_scene, best_scene, check_scene.duration
    )
    say(shipped["reason"])
    wall = time.perf_counter() - start
    report = {
        "method": method,
        "optimiser": config.method.optimiser if method == "gradient" else None,
        "seeds": seeds,
        "heldout_loss_default": default_value,
        "heldout_loss_tuned": tuned_value,
        "heldout_loss_random_search": heldout_loss["random_search"],
        "heldout_loss_cmaes": heldout_loss["cmaes"],
        "heldout_loss_tpe": heldout_loss["tpe"],
        "heldout_loss_median": {"default": default_value, **medians},
        "heldout_loss_range": {
            name: [float(min(e[0] for e in evs)), float(max(e[0] for e in evs))]
            for name, evs in evaluations.items()
        },
        "heldout_loss_by_seed": {
            name: [float(e[0]) for e in evs] for name, evs in evaluations.items()
        },
        "heldout_loss_by_motion": {
            "default": default_groups["motion"],
            "tuned": tuned_groups["motion"],
        },
        "heldout_loss_by_case": {
            "default": default_groups["case"],
            "tuned": tuned_groups["case"],
        },
        "unseen_motions": [motion_label(m) for m in config.extra_heldout_motions],
        "gradient_check": {
            "point": "the gradient tuner's result (its first seed)",
            "coordinates": "theta = logit(u), u the gain's place in its log-uniform box",
            "gains": check,
            "within_5_percent": [
                c["gain"]
                for c in check
                if not c["flat"]
                and any(e is not None and e <= 0.05 for e in c["relative_error"].values())
            ],
        },
        "heldout_improvement_over_default": improvement,
        "best_method": best,
        "conclusion": sentence,
        "shipped_defaults": shipped,
        "training_loss": {
            "default": default_training,
            "tuned": float(chosen.training_loss),
            **{
                name: [float(r.training_loss) for r in runs_of] for name, runs_of in results.items()
            },
        },
        "settling_time_s": {
            "default": _settling(default_summary, 0),
            "tuned": _settling(tuned_summary, 0),
        },
        "gains": gains,
        "tuned": list(config.tuned),
        "frozen": list(config.frozen),
        "bounds": {name: list(config.bounds[name]) for name in config.tuned},
        "simulations_used": {
            name: [r.simulations * n_training for r in runs_of] for name, runs_of in results.items()
        },
        "training_batch_simulations_used": {
            name: [r.simulations for r in runs_of] for name, runs_of in results.items()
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
            "motions": [motion_label(m) for m in config.motions],
            "faces_visible": list(config.cases_faces()),
            "duration_s": config.simulation.run.duration,
            "dtype": config.simulation.run.dtype,
            "variant": config.simulation.observer.variant,
            "training_seed": config.training.seed,
            "heldout_seed": config.heldout.seed,
        },
        "loss_weights": {
            "orientation": config.loss.orientation,
            "position": config.loss.position,
            "size": config.loss.size,
        },
        "wall_time_s": wall,
        "wall_time_by_method_s": {
            name: [r.wall_time_s for r in runs_of] for name, runs_of in results.items()
        },
        "build_time_s": build_time,
        "peak_memory_mb": _peak_memory_mb(),
        "history": {name: runs_of[0].history for name, runs_of in results.items()},
        "config": str(config.source) if config.source is not None else None,
    }
    header = [
        f"written by jaxscan tune ({method}); held-out loss {tuned_value:.4f}, "
        f"default gains {default_value:.4f}",
        "load with: jaxscan simulate --gains tuned_gains.toml",
    ]
    if config.tuned_options:
        header[-1] += " (the gains; [observer_options] goes into a --config file)"
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # Everything is computed before anything is written; each file is renamed into place.
    _files.write_text(out / "tuned_gains.toml", _gains_toml(gains["tuned"], header))
    _plot(
        {name: runs_of[0] for name, runs_of in results.items()}, default_training, out / "loss.png"
    )
    _files.write_json(out / "tuning_report.json", report)
    say(sentence)
    return report


def _row_of(tree, index: int):
    """Row `index` of a stacked pytree (host arrays), without the leading axis."""
    import jax

    return jax.tree.map(lambda x: x[index], tree)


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
    if args.seeds < 1:
        print(f"jaxscan tune: --seeds = {args.seeds}: must be >= 1", file=sys.stderr)
        return 2
    report = run_tune(
        config,
        args.out,
        log=lambda m: print(f"jaxscan tune: {m}", file=sys.stderr),
        seeds=args.seeds,
    )
    medians = report["heldout_loss_median"]
    print(
        f"held-out loss: default {medians['default']:.4f}, tuned "
        f"{report['heldout_loss_tuned']:.4f}; medians gradient {medians['gradient']:.4f}, "
        f"random search {medians['random']:.4f}, CMA-ES {medians['cmaes']:.4f}, "
        f"Optuna TPE {medians['tpe']:.4f} (wall {report['wall_time_s']:.0f} s) -> {args.out}",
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
        "--seeds",
        type=int,
        default=1,
        metavar="N",
        help="run every tuner N times (seeds [method] seed .. + N - 1); the report gives the "
        "median and range of each tuner's held-out loss and decides best_method on medians",
    )
    parser.add_argument(
        "--method",
        choices=("gradient", "cmaes", "random", "tpe"),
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
    _cache.setup(args, program=argv is None)

    # Ctrl-C: "interrupted" on stderr and status 130, no traceback (as `jaxscan tune`).
    return _interrupt.run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
