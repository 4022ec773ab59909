"""One member's run: the observer as one `lax.scan` over its update steps (Algorithm 1).

`run_member` is the engine of `simulate.simulate` and `simulate.observe`, and `vmap`ped, of
`simulate.simulate_batch`'s vmap path and `simulate.simulate_many`; `run_gathered`, its
scan on update inputs gathered elsewhere, of `simulate_batch`'s gated vmap path. The scan
visits only the steps whose measurement is identified as the target, so its length is the
static bound `max_updates`; a run whose updates exceed it reports `update_overflow`. The summary is
accumulated in the scan's carry (`jaxscan.summary`), so with `save="summary"` the memory
does not grow with the number of steps; otherwise the states after each update are kept
and the `History` is rebuilt from them.
"""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxscan import observer as obs
from jaxscan.kinematics import RigidState
from jaxscan.scenario import GroundTruth, Scenario, initial_estimate
from jaxscan.summary import (
    History,
    SaveMode,
    SimResult,
    accumulate,
    errors_at_step,
    start_accumulator,
    summarize,
)

__all__ = [
    "gather_updates",
    "history",
    "progress_bar",
    "run_gathered",
    "run_member",
    "update_slots",
]


def run_member(
    scenario: Scenario,
    gains: obs.Gains,
    truth: GroundTruth,
    measured: Float[Array, " n"],
    is_target: Bool[Array, " n"],
    max_updates: int,
    save: SaveMode,
    save_every: int,
    progress: bool = False,
    checkpoint: bool = False,
) -> SimResult:
    """One member's run of the observer on its measured ranges (n,) and target flags (n,):
    the update scan of `max_updates` slots, the summary and, unless `save` is "summary",
    the history (every `save_every`-th step, or every step with "full"). `progress`: report
    the steps reached to the innermost `progress_bar` (host callbacks). `checkpoint`: wrap
    each update in `jax.checkpoint` (for reverse-mode gradients: memory O(carry) an
    update)."""
    config = scenario.observer
    slots = update_slots(config, max_updates)
    update_steps, active, count, inputs = gather_updates(
        truth, measured, is_target, slots, config.n_scans
    )
    padded = None
    if config.window_size > 0:
        padded = obs.window_source(
            update_steps.astype(jnp.int32),
            active,
            truth.origins,
            truth.directions,
            measured,
            is_target,
            truth.in_view,
            config.window_size,
        )
    result = run_gathered(
        scenario,
        gains,
        truth,
        inputs,
        count,
        is_target,
        max_updates,
        save,
        save_every,
        progress=progress,
        checkpoint=checkpoint,
        window=padded,
        returned=jnp.isfinite(measured),
    )
    if save != "full":
        return result
    return dataclasses.replace(
        result,
        measured=measured,
        is_target=is_target,
        update_steps=jnp.where(active, update_steps, -1),
    )


def update_slots(config: obs.ObserverConfig, max_updates: int) -> int:
    """The number of update slots a run of `max_updates` updates gathers: `max_updates`
    rounded up to whole blocks for the variants that take their rays in blocks
    (`observer.update_block`)."""
    block = obs.update_block(config)
    return max_updates if block is None else -(-max_updates // block) * block


def run_gathered(
    scenario: Scenario,
    gains: obs.Gains,
    truth: GroundTruth,
    inputs: obs.UpdateInputs,
    count: Array,
    is_target: Bool[Array, " n"],
    max_updates: int,
    save: SaveMode,
    save_every: int,
    progress: bool = False,
    checkpoint: bool = False,
    window: obs.Window | None = None,
    returned: Bool[Array, " n"] | None = None,
) -> SimResult:
    """`run_member` from the update inputs already gathered: `inputs` (leading axis
    `update_slots(config, max_updates)`, `UpdateInputs.active` marking the real ones, as
    `gather_updates` or `gated.update_inputs` return them), their number `count`, the
    target flags (n,) and which steps returned a range (n,) (read only at the update rays'
    neighbours, for the silhouettes' edge rays, `obs.edge_rays`) and, for the windowed
    variants, `obs.window_source`'s window.
    The result's `measured`, `is_target` and `update_steps` are None (`run_member` fills
    them in for save="full")."""
    config = scenario.observer
    dt = scenario.scanner.dt
    n = scenario.n_steps
    # Variants that take their update rays in blocks get (slots / block, block) of them.
    block = obs.update_block(config)
    slots = update_slots(config, max_updates)
    active = inputs.active
    update_steps = inputs.step
    if obs.uses_edges(config):
        edges = obs.edge_rays(
            update_steps.astype(jnp.int32),
            active,
            truth.origins,
            truth.directions,
            is_target,
            truth.in_view,
            returned,
            obs.edge_line_step(config),
        )
        inputs = dataclasses.replace(inputs, edges=edges)
    n_iterations = slots
    iteration_active = active
    if block is not None:
        n_iterations = slots // block
        inputs = jax.tree.map(lambda x: x.reshape((n_iterations, block) + x.shape[1:]), inputs)
        iteration_active = jnp.any(active.reshape(n_iterations, block), axis=1)
    estimate0, size0 = initial_estimate(scenario)
    state0 = obs.init_state(estimate0, size0, config)
    dtype = estimate0.S.dtype
    errors0 = errors_at_step(scenario, truth, estimate0.S, size0, 0)
    acc0 = start_accumulator(errors0, jnp.zeros((), dtype))
    keep_states = save != "summary"
    window_size = config.window_size
    padded = window
    if window_size > 0 and padded is None:
        raise ValueError("run_gathered: a windowed variant needs its window (obs.window_source)")

    def body(carry, xs):
        update_inputs, index = xs
        state, acc = carry
        if window_size > 0:
            update_inputs = obs.with_window(update_inputs, padded, index, window_size)
        after, before = obs.step_with_estimate(state, update_inputs, config, gains)
        step, active_now = obs.block_step(update_inputs)
        sampled = acc
        sampled = accumulate(
            sampled,
            step * dt,
            errors_at_step(scenario, truth, before.estimate.S, before.size, step),
        )
        sampled = accumulate(
            sampled,
            after.step * dt,
            errors_at_step(scenario, truth, after.estimate.S, after.size, after.step),
        )
        acc = jax.tree.map(lambda new, old: jnp.where(active_now, new, old), sampled, acc)
        if progress:
            jax.lax.cond(
                active_now & (index % max(1, 32 // (block or 1)) == 0),
                lambda: jax.debug.callback(_report_progress, step),
                lambda: None,
            )
        output = (after.estimate, after.size, after.step) if keep_states else None
        return (after, acc), output

    if checkpoint:
        # Gradients keep the carry of each update, not its intermediates (ray casts, the
        # solves): measured on the tuner's 64 scenarios x 2 s, 2.2 instead of 4.8 GB and
        # 2.5-3.2 instead of 4.7-5.5 s a gradient (the recomputation costs less than the
        # stores it saves). Forward values move by rounding (~1e-11 relative, float64).
        body = jax.checkpoint(body, prevent_cse=False)
    (final, acc), outputs = jax.lax.scan(body, (state0, acc0), (inputs, jnp.arange(n_iterations)))
    # The run ends at its last step, n - 1.
    at_end = obs.estimate(final, jnp.maximum(final.step, n - 1), config)
    final_errors = errors_at_step(scenario, truth, at_end.estimate.S, at_end.size, n - 1)
    acc = accumulate(acc, jnp.asarray((n - 1) * dt, dtype), final_errors)
    duration = max(n - 1, 1) * dt
    summary = summarize(acc, final_errors, duration, count, count > max_updates)
    if not keep_states:
        return SimResult(summary, final, None, None, None, None)

    saved = history(
        scenario, truth, state0, outputs, iteration_active, save_every if save != "full" else 1
    )
    return SimResult(summary, final, saved, None, None, None)


def gather_updates(
    truth: GroundTruth,
    measured: Float[Array, " n"],
    is_target: Bool[Array, " n"],
    max_updates: int,
    n_scans: int,
):
    """One member's update slots: the steps of its target flags (max_updates,) in order
    (padding 0), which slots are real (max_updates,), their number, and the observer's
    `UpdateInputs` (leading axis max_updates) gathered at them (`observer.gather_inputs`)."""
    count = jnp.sum(is_target)
    (update_steps,) = jnp.nonzero(is_target, size=max_updates, fill_value=0)
    active = jnp.arange(max_updates) < count
    inputs = obs.gather_inputs(
        update_steps.astype(jnp.int32),
        active,
        truth.origins,
        truth.directions,
        measured,
        is_target,
        truth.in_view,
        n_scans,
    )
    return update_steps, active, count, inputs


def history(scenario, truth, state0, outputs, active, every: int) -> History:
    """Reconstruct the estimate at every `every`-th step from the states after each update
    (`outputs`: the scan's (estimate, size, step) after each of its slots, `active` (K,)
    marking the real updates; `state0` the state before the first)."""
    estimates, sizes, valid_from = outputs
    dt = scenario.scanner.dt
    steps = jnp.arange(0, scenario.n_steps, every, dtype=jnp.int32)
    # Inactive (padding) entries never apply.
    valid_from = jnp.where(active, valid_from, jnp.iinfo(jnp.int32).max)
    latest = jnp.searchsorted(valid_from, steps, side="right") - 1
    has_update = latest >= 0
    slot = jnp.maximum(latest, 0)

    def pick(from_updates, initial):
        chosen = from_updates[slot]
        mask = has_update.reshape(has_update.shape + (1,) * (chosen.ndim - 1))
        return jnp.where(mask, chosen, initial)

    base = RigidState(
        S=pick(estimates.S, state0.estimate.S),
        T=pick(estimates.T, state0.estimate.T),
        W=pick(estimates.W, state0.estimate.W),
    )
    base_step = jnp.where(has_update, valid_from[slot], 0)
    size = pick(sizes, state0.size)
    at_steps = obs.propagate(base, steps - base_step, dt)
    errors = errors_at_step(scenario, truth, at_steps.S, size, steps)
    return History(
        steps=steps,
        times=steps * dt,
        pose=at_steps.S,
        twist=at_steps.T,
        size=size,
        true_pose=truth.target_pose[steps],
        orientation_error=errors.orientation,
        position_error=errors.position,
        size_error=errors.size,
    )


_PROGRESS_BAR: list = []


@contextlib.contextmanager
def progress_bar(n_steps: int):
    """A tqdm progress bar over a run's `n_steps` steps, fed by `run_member(...,
    progress=True)` while the context is open; yields the bar."""
    from tqdm.auto import tqdm

    with tqdm(total=n_steps, unit="step", desc="observer", leave=False) as bar:
        _PROGRESS_BAR.append(bar)
        try:
            yield bar
        finally:
            _PROGRESS_BAR.pop()


def _report_progress(step) -> None:
    """Host side of the progress bar: the observer reached time step `step`."""
    if _PROGRESS_BAR:
        bar = _PROGRESS_BAR[-1]
        bar.update(max(0, int(step) - bar.n))
