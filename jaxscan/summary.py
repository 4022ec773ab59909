"""What a run returns: the `Summary` of its errors, the `History` of the estimate at saved
steps and the `SimResult` holding them, and the accumulator that builds the summary.

Errors are sampled at every update, just before (X[ii] against the truth at ii) and just
after it (X[ii+1] against the truth at ii+1), and at the end of the run; in between the
estimate only follows its own motion. `accumulate` adds one sample to an `Accumulator`
(final errors, trapezoid time integrals, settling), which a run engine carries through its
update scan, so a summary costs no memory per step. Every engine (`jaxscan.engine`'s scan,
`jaxscan.lanes` batch-last, `jaxscan.segmented`) uses these same functions, so their
summaries are the same formulas.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxscan import metrics
from jaxscan import observer as obs
from jaxscan.scenario import GroundTruth, Scenario

__all__ = [
    "Accumulator",
    "Errors",
    "History",
    "SaveMode",
    "SimResult",
    "Summary",
    "accumulate",
    "errors_at",
    "errors_at_step",
    "start_accumulator",
    "summarize",
    "summary_to_dict",
]

# What a run keeps: "full" (every step's history, measured ranges, flags), "decimated"
# (history every `save_every` steps) or "summary" (only the `Summary`).
SaveMode = Literal["full", "decimated", "summary"]


class Summary(eqx.Module):
    """Summary metrics of one run (sampled at every update and at the end).

    Errors: orientation modulo the target's symmetry (rad), position (m), relative size
    (signed, (s_est - s_true)/s_true). `mean_*` are time averages of the absolute errors
    (trapezoids between samples). `settling_*` is the first time after which the absolute
    error stays within 5% of its initial value (inf: it never does).
    """

    final_orientation_error: Float[Array, ""]
    final_position_error: Float[Array, ""]
    final_size_error: Float[Array, ""]
    mean_orientation_error: Float[Array, ""]
    mean_position_error: Float[Array, ""]
    mean_size_error: Float[Array, ""]
    settling_orientation: Float[Array, ""]
    settling_position: Float[Array, ""]
    settling_size: Float[Array, ""]
    n_updates: Int[Array, ""]
    update_overflow: Bool[Array, ""]


class History(eqx.Module):
    """The estimate and its errors at saved steps.

    Arguments (m saved steps):
        steps: (m,) step indices; times: (m,) s.
        pose: (m,4,4) estimated pose in {F}; twist: (m,6); size: (m,).
        true_pose: (m,4,4).
        orientation_error (rad), position_error (m), size_error (relative): (m,).
    """

    steps: Int[Array, " m"]
    times: Float[Array, " m"]
    pose: Float[Array, "m 4 4"]
    twist: Float[Array, "m 6"]
    size: Float[Array, " m"]
    true_pose: Float[Array, "m 4 4"]
    orientation_error: Float[Array, " m"]
    position_error: Float[Array, " m"]
    size_error: Float[Array, " m"]


class SimResult(eqx.Module):
    """What `simulate` returns.

    Arguments:
        summary: the Summary (always).
        final: the observer's final state.
        history: per-step (or decimated) History, or None with save="summary".
        measured: (n,) measured ranges, and `is_target` (n,) the flags c (save="full" only).
        update_steps: (K,) the update steps (padding -1) (save="full" only).
    """

    summary: Summary
    final: obs.ObserverState
    history: History | None
    measured: Float[Array, " n"] | None
    is_target: Bool[Array, " n"] | None
    update_steps: Int[Array, " K"] | None


class Errors(eqx.Module):
    """The estimate's errors at one sample (each leaf of any common shape, e.g. (B,)).

    Arguments:
        orientation: orientation error modulo the target's symmetry, rad.
        position: position error, m.
        size: signed relative size error, (s_est - s_true) / s_true.
    """

    orientation: Array
    position: Array
    size: Array


class Accumulator(eqx.Module):
    """The summary's running state, carried through an update scan (`accumulate`).

    Arguments (leaves of any common shape, e.g. () for one member, (B,) batch-last):
        time: the last sample's time, s.
        errors: the last sample's (signed) errors.
        band: 5% of the absolute initial errors, the settling band.
        integral: trapezoid integrals of the absolute errors up to `time` (rad s, m s, s).
        settled_since: the start of the current run of samples inside the band, s.
        outside: whether the last sample was outside the band.
    """

    time: Array
    errors: Errors
    band: Errors
    integral: Errors
    settled_since: Errors
    outside: Errors


def errors_at_step(scenario: Scenario, truth: GroundTruth, pose, size, step) -> Errors:
    """The errors of an estimated pose (..., 4, 4) and size against the truth at time step
    `step` (clipped to [0, n))."""
    true_pose = truth.target_pose[jnp.clip(step, 0, scenario.n_steps - 1)]
    return errors_at(scenario, true_pose, pose, size)


def errors_at(scenario: Scenario, true_pose, pose, size) -> Errors:
    """The errors of an estimated pose (..., 4, 4) and size (...) against a true pose
    (..., 4, 4): orientation modulo `scenario.symmetry` (rad), position (m), size relative
    to `scenario.true_size`."""
    return Errors(
        orientation=metrics.orientation_error(
            pose[..., :3, :3], true_pose[..., :3, :3], scenario.symmetry
        ),
        position=metrics.position_error(pose[..., :3, 3], true_pose[..., :3, 3]),
        size=metrics.size_error(size, scenario.true_size),
    )


def start_accumulator(errors0: Errors, time0: Array) -> Accumulator:
    """The accumulator before any update: the initial errors `errors0` sampled at `time0`
    (zeros of the leaves' shape, s), their 5% band, nothing integrated, inside the band."""
    zeros = jax.tree.map(jnp.zeros_like, errors0)
    return Accumulator(
        time=time0,
        errors=errors0,
        band=jax.tree.map(lambda e: 0.05 * jnp.abs(e), errors0),
        integral=zeros,
        settled_since=zeros,
        outside=jax.tree.map(lambda e: jnp.zeros(e.shape, bool), errors0),
    )


def accumulate(acc: Accumulator, time, errors: Errors) -> Accumulator:
    """Add one error sample `errors` at `time` >= acc.time (s, the leaves' shape)."""
    absolute = jax.tree.map(jnp.abs, errors)
    span = time - acc.time
    integral = jax.tree.map(
        lambda total, old, new: total + 0.5 * span * (jnp.abs(old) + new),
        acc.integral,
        acc.errors,
        absolute,
    )
    outside = jax.tree.map(lambda value, band: value > band, absolute, acc.band)
    # A sample inside the band after one outside it starts a new settled interval.
    settled_since = jax.tree.map(
        lambda since, was_out, now_out: jnp.where(was_out & ~now_out, time, since),
        acc.settled_since,
        acc.outside,
        outside,
    )
    return Accumulator(
        time=time,
        errors=errors,
        band=acc.band,
        integral=integral,
        settled_since=settled_since,
        outside=outside,
    )


def summarize(acc: Accumulator, final_errors: Errors, duration, n_updates, overflow) -> Summary:
    """The `Summary` of a run from its accumulator after the final sample.

    Arguments:
        acc: the accumulator after the run's last sample (`accumulate`).
        final_errors: the errors at the run's last step.
        duration: the run's length, s (a Python float: max(n - 1, 1) dt).
        n_updates: the number of updates; overflow: whether some were dropped.
    """
    return Summary(
        final_orientation_error=final_errors.orientation,
        final_position_error=final_errors.position,
        final_size_error=final_errors.size,
        mean_orientation_error=acc.integral.orientation / duration,
        mean_position_error=acc.integral.position / duration,
        mean_size_error=acc.integral.size / duration,
        settling_orientation=jnp.where(
            acc.outside.orientation, jnp.inf, acc.settled_since.orientation
        ),
        settling_position=jnp.where(acc.outside.position, jnp.inf, acc.settled_since.position),
        settling_size=jnp.where(acc.outside.size, jnp.inf, acc.settled_since.size),
        n_updates=n_updates,
        update_overflow=overflow,
    )


def summary_to_dict(summary: Summary) -> dict[str, float | int | bool]:
    """The summary as plain numbers with units in the key names (for summary.json)."""
    values = jax.tree.map(np.asarray, summary)
    return {
        "final_orientation_error_deg": float(np.rad2deg(values.final_orientation_error)),
        "final_position_error_m": float(values.final_position_error),
        "final_size_error_rel": float(values.final_size_error),
        "mean_orientation_error_deg": float(np.rad2deg(values.mean_orientation_error)),
        "mean_position_error_m": float(values.mean_position_error),
        "mean_size_error_rel": float(values.mean_size_error),
        # null: the error never settles within the run.
        "settling_time_s": {
            "orientation": _finite_or_none(values.settling_orientation),
            "position": _finite_or_none(values.settling_position),
            "size": _finite_or_none(values.settling_size),
        },
        "n_updates": int(values.n_updates),
        "update_overflow": bool(values.update_overflow),
    }


def _finite_or_none(value) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None
