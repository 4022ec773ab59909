"""Batch summaries in time segments: memory that does not grow with the number of steps.

`simulate.simulate_batch(..., save="summary")` on the batch-last path (`jaxscan.lanes`,
`jaxscan.gated`) casts the ground truth of every step at once, and the gated noise, flags and
update inputs of the whole run: peak memory grows by about 0.6 kB a step (710 MB at 1e4
steps, 884 MB at 3e5, batch 64, float32). `simulate_batch_segmented` runs the same pipeline
on windows of whole scan lines, one after the other, and carries only what the next window
needs:

- the observer's carry (estimate, size, step and the summary accumulator, `lanes.run_updates`);
- Algorithm 3's state after the segment's last entry (`gated.identify_gated_from`), reset
  when a certainly-far step follows that entry (`GatedSteps.far_after`);
- the flags c of the segment's last two scan lines, dense (B, 2 n_scans), which u(ii) of the
  next segment's first updates reads at steps ii - 1, ii - n_scans and ii - 1 - n_scans.

Window s covers the global steps [a - 2 n_scans, a + L) with a = s L and L a whole number of
scan lines: its first two lines (the lookback) are recast, regated and remeasured (the noise
is drawn per global step, `gated.measure_gated(first_step=...)`, and the surface walk
restarts on every scan line, so they get the same values), but their flags are the carried
ones and none of their steps is an update. Steps outside [0, n) are out of view.

What differs from the one-piece run: the rays are computed inside `jit` (the one-piece path
computes them op by op, once, outside `jit`), which can round differently in the last bit.
In float64 the summaries agree to rounding level (tests/test_segmented.py). Peak memory,
summary only, batch 64, float32 (benchmarks/results/simulate.md, 2026-12-17): 667 MB at 1e4
steps (one piece), 632 MB at 1e5, 632 MB at 1e6.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import PRNGKeyArray

from jaxscan import gated as gated_lib
from jaxscan import lanes
from jaxscan import observer as obs
from jaxscan.chunks import join_chunks, lane_chunks, run_chunks, split_chunks
from jaxscan.scenario import InitialError, Scenario, ground_truth, true_poses
from jaxscan.summary import SimResult

__all__ = [
    "DEFAULT_SEGMENT_LINES",
    "check_segment_steps",
    "segment_plan",
    "simulate_batch_segmented",
]

# Scan lines a segment holds at most by default (65536 steps, 1.8 s, for the Hokuyo preset):
# the 1-s benchmark runs in one piece (16-line segments made it 1.4-2x slower: each
# segment recasts two lines, gates on the host and makes its own calls), and a window's
# arrays (about 0.6 kB a step at batch 64) stay near 40 MB.
DEFAULT_SEGMENT_LINES = 64

# A segment's updates run as calls of one update scan of this many slots, as many as its
# most updated member needs: one compiled observer for every segment whatever its number of
# updates (which varies from segment to segment as the pan sweeps the target), and fewer
# than this many idle slots a segment.
_SLOTS = 64

# The gated entries of every window are padded to the longest so far, rounded up to this
# (a multiple of `gated.PAD_MULTIPLE` and of `_SLOTS`), so that windows share compiled
# programs.
_GATED_MULTIPLE = 512


def check_segment_steps(scenario: Scenario, segment_steps) -> int:
    """The segment length in steps: `segment_steps` validated, or the default (None)."""
    n_scans = scenario.scanner.n_scans
    if segment_steps is None:
        return DEFAULT_SEGMENT_LINES * n_scans
    if not (
        isinstance(segment_steps, int)
        and not isinstance(segment_steps, bool)
        and segment_steps >= 2 * n_scans
        and segment_steps % n_scans == 0
    ):
        raise ValueError(
            f"segment_steps = {segment_steps!r}: must be an int, a multiple of the scanner's "
            f"n_scans = {n_scans} (whole scan lines) and at least 2 n_scans = {2 * n_scans}"
        )
    return segment_steps


def segment_plan(n_steps: int, n_scans: int, segment_steps: int) -> tuple[int, int]:
    """(number of segments S, steps per segment L): S = ceil(n / segment_steps) equal
    segments of whole scan lines (the last one's steps beyond n are out of view), L >= 2
    n_scans so that the lookback lies in the previous segment."""
    segments = -(-n_steps // segment_steps)
    lines = -(-n_steps // (segments * n_scans))
    return segments, max(2, lines) * n_scans


def simulate_batch_segmented(
    scenario: Scenario,
    gains: obs.Gains,
    keys: PRNGKeyArray,
    initial_errors: InitialError,
    batched_gains: bool,
    segment_steps: int,
) -> SimResult:
    """`simulate.simulate_batch(..., save="summary")` of the thesis observer, segment by
    segment (arguments as there; every batched argument has leading axis B).

    Arguments:
        segment_steps: the longest segment, steps (a multiple of n_scans, >= 2 n_scans).
    Returns:
        SimResult with the Summary and the final state (leading axis B), no history.
    """
    n = scenario.n_steps
    n_scans = scenario.scanner.n_scans
    segments, length = segment_plan(n, n_scans, segment_steps)
    lookback = 2 * n_scans
    window = length + lookback
    window_scenario = dataclasses.replace(scenario, n_steps=window)
    batch = keys.shape[0]
    chunks = lane_chunks(batch)
    constants = lanes.constants(scenario)
    motion_pose0 = _true_pose_jit(scenario, jnp.zeros((1,), jnp.int32))[0]
    # Each chunk's keys, initial errors and (batched) gains, gathered once.
    parts = split_chunks((keys, initial_errors, gains if batched_gains else None), chunks)
    carries = run_chunks(
        lambda _, part: _initial_jit(scenario, motion_pose0, part[1]), chunks, parts
    )
    dtype = scenario.motion.S.dtype
    identify_states = [gated_lib.identify_state((len(chunk),), dtype) for chunk in chunks]
    tails = [jnp.zeros((len(chunk), lookback), bool) for chunk in chunks]
    counts = [jnp.zeros((len(chunk),), jnp.int32) for chunk in chunks]
    gated_size = _GATED_MULTIPLE

    run = _Run(scenario, window_scenario, constants, gains, batched_gains)
    for segment in range(segments):
        first = jnp.asarray(segment * length - lookback, jnp.int32)
        truth = _window_truth_jit(scenario, first, window)
        gated = gated_lib.gate_steps(window_scenario, truth)
        gated_size = max(gated_size, -(-gated.steps.shape[0] // _GATED_MULTIPLE) * _GATED_MULTIPLE)
        gated = _pad_gated(gated, gated_size)
        measured = run_chunks(
            functools.partial(_measure_chunk, run, truth, gated, first),
            chunks,
            parts,
            identify_states,
            tails,
        )
        most = max(int(jnp.max(jnp.sum(part[2], axis=-1))) for part in measured)
        calls = -(-most // _SLOTS)
        observed = run_chunks(
            functools.partial(_observe_chunk, run, truth, gated, first, calls),
            chunks,
            parts,
            measured,
            carries,
        )
        carries = [carry for carry, _ in observed]
        counts = [total + count for total, (_, count) in zip(counts, observed, strict=True)]
        identify_states = [part[3] for part in measured]
        tails = [part[4] for part in measured]

    final_pose = _true_pose_jit(scenario, jnp.full((1,), n - 1, jnp.int32))[0]
    results = run_chunks(
        lambda _, part, carry, count: _finish_jit(scenario, carry, part[1], final_pose, count),
        chunks,
        parts,
        carries,
        counts,
    )
    summary, final = join_chunks(results, batch)
    return SimResult(summary, final, None, None, None, None)


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every segment of one `simulate_batch_segmented` call shares."""

    scenario: Scenario
    window_scenario: Scenario  # n_steps: the window's length
    constants: tuple  # `lanes.constants(scenario)`
    gains: obs.Gains  # unbatched, or the whole batch's (each chunk's are in its part)
    batched_gains: bool


def _measure_chunk(run: _Run, truth, gated, first, _, part, state, tail):
    """One chunk of members (`part`: its keys, initial errors, gains): measured ranges,
    flags, update entries, Algorithm 3's state and the last lines' flags of the window
    (`_measure_segment_jit`)."""
    lookback = 2 * run.scenario.scanner.n_scans
    return _measure_segment_jit(
        run.window_scenario, truth, gated, part[0], first, state, tail, lookback
    )


def _observe_chunk(run: _Run, truth, gated, first, calls, _, part, measured, carry):
    """One chunk of members (`part`: its keys, initial errors, gains): the observer's
    carry after the window's updates, run as `calls` calls of `_SLOTS` slots, and their
    number (B,)."""
    scenario, constants, batched_gains = run.scenario, run.constants, run.batched_gains
    values, flags, is_update, _, _ = measured
    gains = part[2] if batched_gains else run.gains
    positions, count, table = _segment_positions_jit(scenario, truth, is_update, first)
    for call in range(calls):
        offset = jnp.asarray(call * _SLOTS, jnp.int32)
        carry = _observe_slots_jit(
            scenario,
            constants,
            gains,
            truth,
            gated,
            values,
            flags,
            positions,
            count,
            table,
            first,
            carry,
            offset,
            batched_gains,
        )
    return carry, count


def _pad_gated(gated: gated_lib.GatedSteps, size: int) -> gated_lib.GatedSteps:
    """`gated` padded to K = size entries (padding as `gate_steps` pads), so that windows
    share compiled programs."""
    pad = size - gated.steps.shape[0]
    if pad == 0:
        return gated
    return dataclasses.replace(
        gated,
        steps=jnp.concatenate([gated.steps, jnp.full((pad,), gated.n_steps, jnp.int32)]),
        segment_start=jnp.concatenate([gated.segment_start, jnp.ones((pad,), bool)]),
        reset_before=jnp.concatenate([gated.reset_before, jnp.zeros((pad,), bool)]),
    )


@eqx.filter_jit
def _true_pose_jit(scenario, steps):
    return true_poses(scenario, steps)


@eqx.filter_jit
def _initial_jit(scenario, true_pose0, initial_errors):
    return lanes.initial_carry(scenario, true_pose0, initial_errors)


@eqx.filter_jit
def _window_truth_jit(scenario, first_step, window: int):
    return ground_truth(scenario, steps=first_step + jnp.arange(window, dtype=jnp.int32))


@eqx.filter_jit
def _measure_segment_jit(window_scenario, truth, gated, keys, first_step, state, tail, lookback):
    """Measured ranges (B, K), flags (B, K), update entries (B, K), Algorithm 3's state
    after the window and the flags of its last `lookback` steps (B, lookback)."""
    measured = jax.vmap(
        lambda key: gated_lib.measure_gated(window_scenario, truth, gated, key, first_step)
    )(keys)
    local = gated.steps
    in_lookback = local < lookback
    # The lookback's entries were the previous segment's: no-ops for Algorithm 3 here.
    core_flags, state = gated_lib.identify_gated_from(
        window_scenario.observer,
        gated.reset_before & ~in_lookback,
        jnp.where(in_lookback, jnp.nan, measured),
        state,
    )
    reset = gated.far_after
    c, last, known, far = state
    state = (c & ~reset, last, known | reset, far | reset)
    carried = tail[:, jnp.clip(local, 0, lookback - 1)]
    flags = jnp.where(in_lookback, carried, core_flags)
    window = gated.n_steps
    tail_index = jnp.where(local >= window - lookback, local - (window - lookback), lookback)
    new_tail = jnp.zeros_like(tail).at[:, tail_index].set(flags, mode="drop")
    return measured, flags, core_flags, state, new_tail


@eqx.filter_jit
def _segment_positions_jit(scenario, truth, is_update, first_step):
    """The gated positions (B, K) of each member's updates in the window (in order), their
    number (B,) and the true-pose table (12, window + 1) from the window's first step."""
    max_updates = is_update.shape[-1]
    positions, count = jax.vmap(lambda u: gated_lib.update_positions(u, max_updates))(is_update)
    n = scenario.n_steps
    window = truth.ranges.shape[0]
    steps = jnp.clip(first_step + jnp.arange(window + 1, dtype=jnp.int32), 0, n - 1)
    table = lanes.pose_table(true_poses(scenario, steps))
    return positions, count, table


@eqx.filter_jit
def _observe_slots_jit(
    scenario,
    constants,
    gains,
    truth,
    gated,
    measured,
    flags,
    positions,
    count,
    table,
    first_step,
    carry,
    offset,
    batched_gains: bool,
):
    """The carry after each member's updates offset ... offset + _SLOTS - 1 of the window
    (the inputs of just these slots are gathered here)."""
    scenario = lanes.with_constants(scenario, constants)
    slot_positions = jax.lax.dynamic_slice_in_dim(positions, offset, _SLOTS, axis=1)
    active = offset + jnp.arange(_SLOTS, dtype=jnp.int32) < count[:, None]
    inputs = jax.vmap(
        lambda m, f, p, a: gated_lib.update_inputs_at(
            scenario, truth, gated, m, f, p, a, first_step=first_step
        )
    )(measured, flags, slot_positions, active)
    return lanes.run_updates(
        scenario, gains, carry, inputs, table, first_step, batched_gains=batched_gains
    )


@eqx.filter_jit
def _finish_jit(scenario, carry, initial_errors, final_pose, count):
    # Every segment's updates run (no slot limit): none is dropped.
    overflow = jnp.zeros_like(count, dtype=bool)
    return lanes.finish(scenario, carry, initial_errors, final_pose, count, overflow)
