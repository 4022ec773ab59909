"""Variant "recursive" against issue 17's goals (a benchmark, not a test).

    .venv/bin/python benchmarks/bench_recursive.py [--quick]

Measures, float64, batch 1, `simulate.simulate(..., save="summary")`:
- speed: seconds per simulated second of the default scene (noise on), first call and the
  best/median of 5 warm calls, the thesis observer timed in the same process, interleaved
  (the 2-core machine is shared: compare the ratio);
- the default scene (`default_scenario(variant="recursive")`: walk on, from 20 deg and
  +30 %), 8 noise seeds, 5 s: final orientation and size errors, and the largest orientation
  error after 2 s;
- moving targets (issue 9's comparison cases: 1-3 faces, noise, from 20 deg, 2 cm, +30 %,
  rotating 10 deg/s or translating 5 mm/s, the observer not told the motion), 3 s, default
  options and gains, with the twist paths off (the default) and at `recursive.TWIST_GAIN`
  (what a case that turns them on runs), 4 noise keys each (`simulate_batch`);
- against the Cramer-Rao bound (issue 17's "close to what the data permit"): the default
  scene without the walk, from 20 deg and +30 %, two sets of 8 noise keys, 5 s and 20 s:
  rms of the final orientation and size errors over each set, next to the bound
  (`BOUND_5S`, range rows only, orientation and size jointly, position known; falling as
  1 / sqrt(T)). The goal: rms at 5 s <= 1.5x the bound, and lower at 20 s.

Writes benchmarks/results/recursive.json (`--only PART` re-measures that part and keeps
the others from the committed file).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def _timed_calls(scenarios: dict, repeats: int) -> dict:
    import jax

    from jaxscan import simulate as sim

    times = {name: [] for name in scenarios}
    for name, scenario in scenarios.items():
        started = time.perf_counter()
        jax.block_until_ready(sim.simulate(scenario, save="summary"))
        times[name].append(time.perf_counter() - started)
    for _ in range(repeats):
        for name, scenario in scenarios.items():
            started = time.perf_counter()
            jax.block_until_ready(sim.simulate(scenario, save="summary"))
            times[name].append(time.perf_counter() - started)
    return times


def speed(duration: float = 1.0, repeats: int = 5) -> dict:
    from jaxscan import simulate as sim

    scenarios = {
        variant: sim.default_scenario(duration=duration, variant=variant)
        for variant in ("thesis", "recursive")
    }
    rows = {}
    for name, calls in _timed_calls(scenarios, repeats).items():
        warm = sorted(calls[1:])
        rows[name] = {
            "first_call_s": calls[0],
            "best_s_per_simulated_s": warm[0] / duration,
            "median_s_per_simulated_s": warm[len(warm) // 2] / duration,
        }
    return rows


def default_scene(seeds: int = 8, duration: float = 5.0) -> list[dict]:
    import numpy as np

    from jaxscan import simulate as sim

    rows = []
    for seed in range(seeds):
        scenario = sim.default_scenario(duration=duration, variant="recursive", key=seed)
        result = sim.simulate(scenario, save="decimated", save_every=64)
        history = result.history
        late = np.asarray(history.times) >= 2.0
        errors = np.asarray(history.orientation_error)[late]
        rows.append(
            {
                "seed": seed,
                "final_orientation_deg": float(np.rad2deg(result.summary.final_orientation_error)),
                "final_size_pct": 100 * float(result.summary.final_size_error),
                "max_orientation_after_2s_deg": float(np.rad2deg(errors.max())),
            }
        )
        print(rows[-1], flush=True)
    return rows


def moving(duration: float = 3.0, faces_list=(1, 2, 3), seeds: int = 4) -> list[dict]:
    import dataclasses

    import jax
    import numpy as np

    from experiments import goals
    from jaxscan import config as config_lib
    from jaxscan import recursive
    from jaxscan import simulate as sim

    rows = []
    for faces in faces_list:
        for motion in ("stationary", "rotating", "translating"):
            data = goals._base(
                faces=faces,
                motion=goals.COMPARISON_MOTIONS[motion],
                rotation_deg=20.0,
                position=goals.POSITION_2CM,
                size=0.3,
            )
            data["observer"] = {"variant": "recursive"}
            data["run"] = {"duration": duration}
            scenario, gains = config_lib.build(config_lib.config_from_dict(data))
            keys = jax.random.split(jax.random.key(0), seeds)
            for twist in (0.0, recursive.TWIST_GAIN):
                twisted = dataclasses.replace(gains, omega=twist, v=twist)
                summary = sim.simulate_batch(scenario, twisted, keys=keys).summary
                rows.append(
                    {
                        "faces": faces,
                        "motion": motion,
                        "twist_gain": twist,
                        "final_orientation_deg": np.rad2deg(
                            np.asarray(summary.final_orientation_error)
                        ).tolist(),
                        "final_position_mm": (
                            1e3 * np.asarray(summary.final_position_error)
                        ).tolist(),
                        "final_size_pct": (100 * np.asarray(summary.final_size_error)).tolist(),
                    }
                )
                print(rows[-1], flush=True)
    return rows


# The Cramer-Rao bound of the default scene at 5 s (issue 17): orientation (deg), size (%).
BOUND_5S = {"orientation_deg": 0.081, "size_pct": 0.039}


def bound(durations=(5.0, 20.0), key_sets=(11, 23), seeds: int = 8) -> list[dict]:
    import dataclasses

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxscan import simulate as sim

    rows = []
    for duration in durations:
        scenario = sim.default_scenario(duration=duration, variant="recursive")
        no_walk = eqx.tree_at(
            lambda model: model.walk_step,
            scenario.noise,
            jnp.zeros_like(scenario.noise.walk_step),
        )
        scenario = dataclasses.replace(scenario, noise=no_walk)
        factor = np.sqrt(5.0 / duration)
        for key_set in key_sets:
            keys = jax.random.split(jax.random.key(key_set), seeds)
            summary = sim.simulate_batch(scenario, keys=keys).summary
            orientation = np.rad2deg(np.asarray(summary.final_orientation_error))
            size = 100 * np.asarray(summary.final_size_error)
            rows.append(
                {
                    "duration_s": duration,
                    "key_set": key_set,
                    "rms_orientation_deg": float(np.sqrt(np.mean(orientation**2))),
                    "rms_size_pct": float(np.sqrt(np.mean(size**2))),
                    "bound_orientation_deg": float(BOUND_5S["orientation_deg"] * factor),
                    "bound_size_pct": float(BOUND_5S["size_pct"] * factor),
                    "final_orientation_deg": orientation.tolist(),
                    "final_size_pct": size.tolist(),
                }
            )
            print(rows[-1], flush=True)
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 seeds, 3 faces only")
    parser.add_argument("--only", choices=("speed", "default", "moving", "bound"), action="append")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import json

    from jaxscan import _files

    parts = args.only or ["speed", "default", "moving", "bound"]
    path = HERE / "results" / "recursive.json"
    results = json.loads(path.read_text()) if args.only and path.exists() else {}
    results["machine"] = "2-core shared CPU, float64, batch 1 (bound, moving: batches)"
    if "speed" in parts:
        results["speed"] = speed()
        print(results["speed"], flush=True)
    if "default" in parts:
        results["default_scene_walk"] = default_scene(seeds=2 if args.quick else 8)
    if "moving" in parts:
        results["moving"] = moving(faces_list=(3,) if args.quick else (1, 2, 3))
    if "bound" in parts:
        results["bound_no_walk"] = bound(key_sets=(11,) if args.quick else (11, 23))
    _files.write_json(path, results)


if __name__ == "__main__":
    main()
