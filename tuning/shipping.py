"""Whether a tuning run's winning gains become the default observer's (issue 18, item 4).

The tuning loss (`tuning.problem`) averages each scenario's errors over a short run (2 s by
default) relative to where they started: it rewards a fast approach. The default gains also
carry the default scene's final accuracy (`jaxscan simulate`'s default: noise with the
surface walk, from 20 deg and +30 %; issue 17's goals: final orientation <= 0.3 deg,
size <= 0.3 %, close to the Cramer-Rao bound), which a short-run loss does not see: a short
forgetting time constant approaches fast and then averages less data. So the winner of the
held-out comparison is shipped only where it also keeps the default scene's final errors:
its medians over the noise keys of the tuning configuration's [shipping] (default 8 keys,
5 s) at most `TOLERANCE` (relative) above the default gains'. `decide` says which, and why,
in the tuning report's `shipped_defaults`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# How much worse (relative) the medians of the default scene's final orientation and size
# errors may get (its duration and noise keys: the tuning configuration's [shipping]).
TOLERANCE = 0.10


def default_scene_errors(
    values: dict[str, float],
    tuned: tuple[str, ...],
    dtype,
    variant: str,
    duration: float,
    seeds: int,
) -> dict[str, Any]:
    """Final errors of `jaxscan simulate`'s default scene (`simulate.default_scenario` of
    `variant`, `duration` s) with the gains and tuned options `values`, over `seeds` noise
    keys: per key and the medians (orientation deg, |size| %)."""
    import jax

    from jaxscan import simulate as sim
    from tuning.problem import tunables_of, with_options

    tunables = tunables_of(values, tuned, dtype)
    scenario = sim.default_scenario(duration=duration, variant=variant)
    scenario = with_options(scenario, tunables.options)
    keys = jax.random.split(jax.random.key(0), seeds)
    summary = sim.simulate_batch(scenario, tunables.gains, keys=keys).summary
    orientation = np.rad2deg(np.asarray(summary.final_orientation_error))
    size = 100 * np.asarray(summary.final_size_error)
    return {
        "final_orientation_deg": orientation.tolist(),
        "final_size_pct": size.tolist(),
        "median_orientation_deg": float(np.median(orientation)),
        "median_abs_size_pct": float(np.median(np.abs(size))),
    }


def decide(
    best: str,
    heldout_default: float,
    heldout_best: float,
    default_scene: dict[str, Any] | None,
    best_scene: dict[str, Any] | None,
    duration: float = 5.0,
) -> dict[str, Any]:
    """The shipping decision: `best` the held-out winner ("default" or a tuner), its and the
    default gains' held-out losses, and both `default_scene_errors` (None for `best_scene`
    when the default gains won; None for both: not checked), `duration` their run's (s).
    Returns {"ship", "reason", "default_scene"}."""
    scene = {"default": default_scene, "best": best_scene, "tolerance": TOLERANCE}
    if default_scene is None:
        reason = "not checked ([shipping] seeds = 0): the defaults stay"
        return {"ship": False, "reason": reason, "default_scene": scene}
    if best == "default" or best_scene is None:
        reason = "no tuner beat the default gains on the held-out scenarios"
        return {"ship": False, "reason": reason, "default_scene": scene}
    worse = []
    for key, label in (("median_orientation_deg", "orientation"), ("median_abs_size_pct", "size")):
        if best_scene[key] > (1 + TOLERANCE) * default_scene[key]:
            worse.append(f"{label} {default_scene[key]:.3g} -> {best_scene[key]:.3g}")
    gain = 100 * (1 - heldout_best / heldout_default)
    if worse:
        reason = (
            f"{best}'s gains cut the held-out loss by {gain:.1f} % but worsen the default "
            f"scene's median final errors by more than {100 * TOLERANCE:.0f} % ("
            + ", ".join(worse)
            + f"; {len(default_scene['final_orientation_deg'])} keys, {duration:g} s): "
            "the defaults stay"
        )
        return {"ship": False, "reason": reason, "default_scene": scene}
    reason = (
        f"{best}'s gains cut the held-out loss by {gain:.1f} % and keep the default scene's "
        f"median final errors (orientation {default_scene['median_orientation_deg']:.3g} -> "
        f"{best_scene['median_orientation_deg']:.3g} deg, size "
        f"{default_scene['median_abs_size_pct']:.3g} -> {best_scene['median_abs_size_pct']:.3g}"
        " %): they are the candidate defaults"
    )
    return {"ship": True, "reason": reason, "default_scene": scene}
