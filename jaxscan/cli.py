"""The `jaxscan` command line: parses arguments, calls down, and is never imported from below.

Every subcommand turns on JAX's persistent compilation cache first (`jaxscan._cache`: the
folder `$XDG_CACHE_HOME/jaxscan/jax` or `~/.cache/jaxscan/jax`; `JAXSCAN_COMPILATION_CACHE=DIR`
moves it, `=off` or `--no-compilation-cache` turns it off, `JAX_COMPILATION_CACHE_DIR` is
respected; every program is kept) and, in its subfolder `jaxscan-executables`, the store of
the large programs' executables under keys that need no tracing (`jaxscan._executables`:
simulate's ground truth, noise and separation, the observer's scan, the batch paths).
Measured (2-core machine, fresh cache folder, six runs each, A/B in one session): the second
run of a 0.2-s default simulation took 8.5-9.4 s (median 8.9) with JAX's cache alone (e05c585:
tracing and lowering the observer and the ground truth, about 3 s, and 89 small programs
under the cache's old 0.5-s minimum, 2.4 s) and 3.9-4.4 s (median 4.2) with the store and
every program cached; 2.4-2.9 s of it (median 2.6) before the observer starts, about 1.8 of
them importing jax and jaxscan; peak memory 583 -> 448 MB; the first run 16.0 -> 14.8 s.
`simulate`'s step bar is a host callback inside the observer's program, which neither cache
can keep, so with the cache on the bar counts seconds instead.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def _simulate(args: argparse.Namespace) -> int:
    from jaxscan import config as config_lib

    try:
        config = (
            config_lib.load_config(args.config) if args.config else config_lib.SimulationConfig()
        )
        if args.gains:
            import dataclasses

            # --gains replaces the [gains] table of the configuration.
            config = dataclasses.replace(config, gains=config_lib.gains_from_toml(args.gains))
    except ValueError as error:
        print(f"jaxscan simulate: {error}", file=sys.stderr)
        return 2
    if args.print_config:
        # What runs: defaults, --config and --gains merged, every option at its value.
        print(config_lib.config_toml(config), end="")
        return 0
    out = Path(args.out)

    import numpy as np

    from jaxscan import simulate

    start = time.perf_counter()
    scenario, gains = config_lib.build(config)
    print(
        f"jaxscan simulate: {scenario.n_steps} steps ({scenario.duration:.2f} s simulated), "
        f"save={config.run.save}",
        file=sys.stderr,
    )
    # The step-by-step bar is a host callback inside the observer's program, and JAX does
    # not write programs with host callbacks to its persistent cache; with the cache on
    # (the default) the bar counts seconds instead, so that the next run loads the program.
    cached = getattr(args, "compilation_cache", None) is not None
    with _elapsed_bar("simulate", enabled=cached and not args.no_progress):
        result = simulate.simulate(
            scenario,
            gains,
            save=config.run.save,
            save_every=config.run.save_every,
            progress=not (cached or args.no_progress),
        )
        result.summary.final_size_error.block_until_ready()
    wall = time.perf_counter() - start
    summary = simulate.summary_to_dict(result.summary)
    summary["steps"] = scenario.n_steps
    summary["wall_time_s"] = wall
    recording = None
    if args.save_recording:
        from jaxscan import io

        truth, measured, _ = simulate.prepare(scenario)
        recording = io.recording_from_scanner(
            scenario.scanner,
            np.asarray(measured),
            target_pose=np.asarray(truth.target_pose),
            target_size=float(scenario.true_size),
            metadata={"source": "jaxscan simulate", "config": config_lib.config_to_dict(config)},
        )
        io.write_recording(args.save_recording, recording)
    # Everything is computed before anything is written; each file is renamed into place.
    _write_run(out, result, summary, f"jaxscan simulate ({scenario.n_steps} steps)")
    print(
        f"orientation {summary['final_orientation_error_deg']:.3f} deg, "
        f"position {1e3 * summary['final_position_error_m']:.3f} mm, "
        f"size {100 * summary['final_size_error_rel']:+.3f} % "
        f"(wall {wall:.1f} s) -> {out}",
        file=sys.stderr,
    )
    return 0


@contextlib.contextmanager
def _elapsed_bar(label: str, enabled: bool, interval_s: float = 0.5):
    """A progress bar of elapsed seconds while the block runs (no step count: nothing in the
    compiled program reports to the host); nothing when not `enabled`."""
    if not enabled:
        yield
        return
    import threading

    from tqdm.auto import tqdm

    done = threading.Event()
    with tqdm(desc=label, bar_format="{desc}: {elapsed}", leave=False) as bar:

        def tick():
            while not done.wait(interval_s):
                bar.refresh()

        thread = threading.Thread(target=tick, daemon=True)
        thread.start()
        try:
            yield
        finally:
            done.set()
            thread.join()


def _write_run(out: Path, result, summary: dict, title: str, figures: dict | None = None) -> None:
    """summary.json, result.npz (histories), errors.png and `figures` ({file name: Figure}),
    each written atomically; the figures are rendered before the folder is made."""
    import numpy as np

    from jaxscan import _files, plotting

    arrays, figure = {}, None
    if result.history is not None:
        history = result.history
        names = ("steps", "times", "pose", "twist", "size", "true_pose")
        names += ("orientation_error", "position_error", "size_error")
        arrays = {name: np.asarray(getattr(history, name)) for name in names}
        if result.measured is not None:
            arrays["measured"] = np.asarray(result.measured)
            arrays["is_target"] = np.asarray(result.is_target)
        figure = plotting.plot_errors(history, title=title, axes=plotting.error_axes())
    figures = {**({} if figure is None else {"errors.png": figure}), **(figures or {})}
    rendered = {name: _files.figure_bytes(f) for name, f in figures.items()}
    out.mkdir(parents=True, exist_ok=True)
    if arrays:
        _files.write_npz(out / "result.npz", **arrays)
    for name, data in rendered.items():
        _files.write_bytes(out / name, data)
    _files.write_json(out / "summary.json", summary)


def _replay(args: argparse.Namespace) -> int:
    from jaxscan import config as config_lib

    out = Path(args.out)
    try:
        config = (
            config_lib.load_config(args.config) if args.config else config_lib.SimulationConfig()
        )
        from jaxscan import replay

        bag_options = {}
        if Path(args.input).suffix != ".npz":
            bag_options = dict(
                scan_topic=args.scan_topic,
                sensor_pose_topic=args.sensor_pose_topic,
                target_pose_topic=None if args.target_pose_topic == "" else args.target_pose_topic,
                target_size=args.target_size,
            )
        start = time.perf_counter()
        recording = replay.load(args.input, **bag_options)
    except (ValueError, FileNotFoundError) as error:
        print(f"jaxscan replay: {error}", file=sys.stderr)
        return 2
    from jaxscan import simulate

    no_return = replay.no_return_counts(recording)
    print(
        f"jaxscan replay: {args.input}: {recording.n_steps} steps "
        f"({recording.times[-1] - recording.times[0]:.2f} s), {no_return['readings']} readings, "
        f"{no_return['total']} no return, ground truth: "
        f"{'yes' if recording.has_truth else 'no'} ({time.perf_counter() - start:.1f} s)",
        file=sys.stderr,
    )
    read_s = time.perf_counter() - start
    # The observer's parts only: the simulated scene of `build` is not needed.
    parts = config_lib.build_observer(config)
    gains = parts.gains
    build_s = time.perf_counter() - start - read_s
    if args.moving:
        try:
            gains = replay.moving_gains(gains, parts.observer.variant)
        except ValueError as error:
            print(f"jaxscan replay: {error}", file=sys.stderr)
            return 2
    info: dict = {}
    # Progress as in `simulate`: the step bar is a host callback inside the observer's
    # program, which JAX's persistent cache does not keep; with the cache on, seconds.
    cached = getattr(args, "compilation_cache", None) is not None
    replay_started = time.perf_counter()
    try:
        with _elapsed_bar("replay", enabled=cached and not args.no_progress):
            result = replay.replay(
                recording,
                gains,
                observer=parts.observer,
                target=parts.target,
                symmetry=parts.symmetry,
                nominal_size=config.scene.true_size,
                initial=config.replay.initial,
                initial_error=parts.initial_error,
                save=config.run.save,
                save_every=config.run.save_every,
                progress=not (cached or args.no_progress),
                info=info,
            )
            jax_ready(result)
    except ValueError as error:
        print(f"jaxscan replay: {error}", file=sys.stderr)
        return 2
    replay_s = time.perf_counter() - replay_started
    summary = simulate.summary_to_dict(result.summary)
    summary["steps"] = recording.n_steps
    summary["wall_time_s"] = time.perf_counter() - start
    summary["ground_truth"] = recording.has_truth
    report = replay.final_report(recording, result, info)
    summary.update(report)
    figures_started = time.perf_counter()
    figures = _replay_figures(recording, result, report, parts, Path(args.input).name)
    # Where the wall time went, each phase timed on its own (wall_time_s holds the first
    # four and a few host steps between them; the figures come after it, before the files
    # are written).
    initial_s = info.get("initial_estimate_s", 0.0)
    summary["wall_time_by_phase_s"] = {
        "read": read_s,
        "build": build_s,
        "initial_estimate": initial_s,
        "observer": replay_s - initial_s,
        "figures": time.perf_counter() - figures_started,
    }
    # Everything is computed before anything is written; each file is renamed into place.
    _write_run(out, result, summary, f"jaxscan replay {Path(args.input).name}", figures)
    final = report["final_estimate"]
    where = final["frame_id"] or "{F}"
    position = ", ".join(f"{v:.4f}" for v in final["position_m"])
    rpy = ", ".join(f"{v:.2f}" for v in final["roll_pitch_yaw_deg"])
    line = f"target in {where}: position ({position}) m, rpy ({rpy}) deg, "
    line += f"size {1e3 * final['size_m']:.2f} mm"
    if recording.has_truth:
        line += (
            f"; errors: orientation {summary['final_orientation_error_deg']:.3f} deg, "
            f"position {1e3 * summary['final_position_error_m']:.3f} mm, "
            f"size {100 * summary['final_size_error_rel']:+.3f} %"
        )
    print(f"{line} (wall {summary['wall_time_s']:.1f} s) -> {out}", file=sys.stderr)
    return 0


def _replay_figures(recording, result, report: dict, parts, name: str) -> dict:
    """replay's own figures {file name: Figure}: estimate.png (the estimate against time) and
    last_sweep.png (the last sweep's target points with the estimated target drawn in)."""
    import numpy as np

    from jaxscan import plotting, replay

    figures = {}
    frame = report["frames"]["world"]
    if result.history is not None:
        figures["estimate.png"] = plotting.plot_estimate(
            result.history,
            frame_id=frame,
            title=f"jaxscan replay {name}: estimate",
            axes=plotting.estimate_axes(),
        )
    final, truth = report["final_estimate"], report["final_truth"]
    points = replay.last_sweep_points(recording, result, parts.observer)
    pose = np.eye(4)
    pose[:3, :3] = _matrix_of_xyzw(final["orientation_xyzw"])
    pose[:3, 3] = final["position_m"]
    truth_pose = None
    if truth is not None:
        truth_pose = np.asarray(recording.target_pose[final["step"]])
    figures["last_sweep.png"] = plotting.plot_last_sweep(
        points,
        pose,
        final["size_m"],
        parts.target,
        frame_id=frame,
        truth_pose=truth_pose,
        truth_size=None if truth is None else truth["size_m"],
        title=f"jaxscan replay {name}: last sweep's {len(points)} target points, estimate at "
        f"t = {final['time_s']:.2f} s",
        axes=plotting.sweep_axes(),
    )
    return figures


def _matrix_of_xyzw(q):
    import numpy as np

    from jaxscan.lie import quat_to_matrix

    x, y, z, w = q
    return np.asarray(quat_to_matrix(np.array([w, x, y, z])))


def jax_ready(tree) -> None:
    import jax

    jax.block_until_ready(tree)


def _fit_noise(args: argparse.Namespace) -> int:
    from jaxscan import calibration

    try:
        summary = calibration.run_fit_noise(args.input, args.out, walk_step=args.walk_step)
    except (ValueError, FileNotFoundError) as error:
        print(f"jaxscan fit-noise: {error}", file=sys.stderr)
        return 2
    print(
        f"fitted {summary['n_samples']} samples in {summary['bins_used']} bins -> {args.out}",
        file=sys.stderr,
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with one subparser per subcommand."""
    from jaxscan import __version__

    parser = argparse.ArgumentParser(
        prog="jaxscan",
        description=(
            "Differentiable simulator of a scanning laser rangefinder and of observers that "
            "estimate a rigid target's pose and size from its ranges."
        ),
    )
    parser.add_argument("--version", action="version", version=f"jaxscan {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    simulate = commands.add_parser(
        "simulate",
        help="run one scenario (the built-in default without --config)",
        description=(
            "Simulate one scenario and write DIR/summary.json, DIR/result.npz (histories) and "
            "DIR/errors.png. Without --config: stationary 0.1 m cube at 0.5 m, three faces "
            "visible, Hokuyo UBG-04LX noise, orientation and size corrected through the screw."
        ),
    )
    simulate.add_argument("--config", metavar="FILE.toml", help="TOML configuration")
    simulate.add_argument("--gains", metavar="FILE.toml", help="TOML file with a [gains] table")
    simulate.add_argument("--out", metavar="DIR", default="out/simulate", help="output folder")
    simulate.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective configuration (defaults, --config and --gains merged) as "
        "TOML, and exit",
    )
    simulate.add_argument("--no-progress", action="store_true", help="no progress bar")
    simulate.add_argument(
        "--save-recording",
        metavar="FILE.npz",
        help="also write the simulated run as a recording (jaxscan.io format)",
    )
    simulate.set_defaults(func=_simulate)

    replay = commands.add_parser(
        "replay",
        help="run the observer on a recording (.npz) or a ROS bag",
        description=(
            "Run the observer on a recorded run and write the same outputs as simulate "
            "(errors against the recording's ground truth where it has one), the final pose "
            "and size in the bag's frames and the no-return counts in summary.json, and the "
            "figures estimate.png (the estimate against time) and last_sweep.png (the last "
            "sweep's target points with the estimated target). A bag that cannot be used is "
            "refused (exit status 2) before anything is written. The config's [observer], "
            "[gains], [scene] (target, nominal size) and [replay] sections apply."
        ),
    )
    replay.add_argument("--input", required=True, metavar="FILE")
    replay.add_argument("--config", metavar="FILE.toml")
    replay.add_argument("--out", default="out/replay", metavar="DIR")
    replay.add_argument(
        "--scan-topic", default="/scan", help="ROS bags: the sensor_msgs/LaserScan topic"
    )
    replay.add_argument(
        "--sensor-pose-topic",
        default="/sensor_pose",
        help="ROS bags: the geometry_msgs/PoseStamped topic of the laser frame's pose",
    )
    replay.add_argument(
        "--target-pose-topic",
        default="/target_pose",
        help="ROS bags: the PoseStamped topic of the target's true pose, used when present "
        "('' to ignore it)",
    )
    replay.add_argument(
        "--target-size",
        type=float,
        metavar="M",
        help="ROS bags: the target's true size (m), for the size error",
    )
    replay.add_argument(
        "--moving",
        action="store_true",
        help="the target moves: estimate its twist too (the recursive observer's twist paths "
        "omega and v at recursive.TWIST_GAIN where the config leaves them 0; off by default: "
        "on a still target they cost accuracy)",
    )
    replay.add_argument("--no-progress", action="store_true", help="no progress bar")
    replay.set_defaults(func=_replay)

    fit_noise = commands.add_parser(
        "fit-noise",
        help="fit the chapter-5 range-noise model to calibration measurements",
        description=(
            "Read a CSV with columns range, incidence (or incidence_deg) and measured; fit the "
            "mean and standard-deviation polynomials; write DIR/noise_model.toml and the "
            "figures mean_error.png and std_error.png."
        ),
    )
    fit_noise.add_argument("--input", required=True, metavar="calibration.csv")
    fit_noise.add_argument("--out", default="out/fit-noise", metavar="DIR")
    fit_noise.add_argument(
        "--walk-step", type=float, default=0.0, help="surface random-walk step to store (m)"
    )
    fit_noise.set_defaults(func=_fit_noise)

    from experiments.sweep import add_sweep_parser
    from jaxscan import _cache
    from tuning.cli import add_tune_parser

    add_sweep_parser(commands)
    add_tune_parser(commands)
    for command in commands.choices.values():
        _cache.add_option(command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `jaxscan` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from jaxscan import _cache, _executables, _interrupt

    # JAX's persistent compilation cache, before anything compiles (`jaxscan._cache`).
    args.compilation_cache = _cache.setup(args, program=argv is None).folder
    # Beside it, the executables of the large programs under keys that need no tracing
    # (`jaxscan._executables`); off with the cache.
    store = None
    if args.compilation_cache is not None:
        store = Path(args.compilation_cache) / _executables.FOLDER_NAME

    # Ctrl-C: "interrupted" on stderr and status 130, no traceback (`jaxscan._interrupt`).
    with _executables.enabled(store):
        return _interrupt.run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
