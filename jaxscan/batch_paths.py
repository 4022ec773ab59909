"""The ways `simulate.simulate_batch` runs a batch against one ground truth.

- `vmap_path`: every observer, any `save`, inside a user's `jit`/`grad`: `measure` and
  `identify` of every member, then `engine.run_member` vmapped over the batch.
- `lanes_path` (`lanes_applies`): summaries of the thesis observer outside any trace: noise
  and separation only at the gated steps (`jaxscan.gated`), the observer with the batch
  axis last (`jaxscan.lanes`), in per-core chunks (`jaxscan.chunks`).
- `gated_vmap_path` (`gated_applies`): summaries of the other observers without a window
  (recursive, ekf) outside any trace: the same gated noise and separation, each member's
  update inputs from the gated values, `engine.run_gathered` vmapped, in per-core chunks.

`simulate.simulate_batch` checks its arguments, resolves the observer and picks one of
these (or `jaxscan.segmented` for long thesis runs). docs/architecture.md draws them.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxscan import _executables, engine, lanes
from jaxscan import gated as gated_lib
from jaxscan.chunks import join_chunks, lane_chunks, run_chunks, split_chunks
from jaxscan.measure import identify, measure, measurement_scenario
from jaxscan.run_setup import eager_rays, is_traced, static_length
from jaxscan.scenario import Scenario, ground_truth
from jaxscan.summary import SimResult

__all__ = ["gated_applies", "gated_vmap_path", "lanes_applies", "lanes_path", "vmap_path"]


def vmap_path(
    scenario, gains, keys, initial_errors, batched_gains, save, save_every, max_updates
) -> SimResult:
    """`simulate_batch` as `vmap` of the one-scenario functions (every case)."""
    truth, measured, is_target = _prepare_batch(
        measurement_scenario(scenario), keys, eager_rays(scenario)
    )
    max_updates = static_length(
        max_updates, is_target, "simulate_batch", scenario, gains, keys, initial_errors
    )
    return _observe_batch(
        scenario,
        gains,
        truth,
        measured,
        is_target,
        keys,
        initial_errors,
        batched_gains,
        max_updates,
        save,
        save_every,
    )


def gated_applies(scenario: Scenario, save: str, *trees) -> bool:
    """Whether `simulate_batch` takes the gated `vmap` path (`gated_vmap_path`):
    summaries of an observer without a window (every variant but robust and gauss_newton),
    outside any trace."""
    windowed = scenario.observer.window_size > 0
    return save == "summary" and not windowed and not is_traced(scenario, *trees)


def gated_vmap_path(scenario, gains, keys, initial_errors, batched_gains, max_updates) -> SimResult:
    """`simulate_batch` with summaries only, noise and separation at the gated steps only
    (`jaxscan.gated`: bit-identical there to `measure` and `identify`, and a step off the
    gated set is never the target), the observer `vmap`ped over the members
    (`engine.run_gathered` of `gated.update_inputs`). The same runs as
    `vmap_path` without its (B, n) noise draw and separation, which at batch
    1024 of the default scene cost as much as the recursive observer itself. Chunked
    over the CPU cores and run from threads as `lanes_path` is (XLA:CPU runs
    the observer's scan one kernel after another, on one core)."""

    def observe(truth, gated, measured, flags, member_keys, member_errors, member_gains, slots):
        return _observe_gated_batch(
            scenario,
            member_gains,
            truth,
            gated,
            measured,
            flags,
            member_keys,
            member_errors,
            batched_gains,
            slots,
        )

    results, batch = _gated_chunks(
        scenario, gains, keys, initial_errors, batched_gains, max_updates, observe
    )
    return join_chunks(results, batch)


@_executables.filter_jit
def _observe_gated_batch(
    scenario,
    gains,
    truth,
    gated,
    measured,
    is_target,
    keys,
    initial_errors,
    batched_gains: bool,
    max_updates,
):
    slots = engine.update_slots(scenario.observer, max_updates)

    def one(member_measured, member_is_target, key, initial_error, gain):
        member = eqx.tree_at(lambda s: (s.key, s.initial_error), scenario, (key, initial_error))
        inputs, count = gated_lib.update_inputs(
            member, truth, gated, member_measured, member_is_target, slots
        )
        flags = gated_lib.dense_flags(gated, member_is_target)
        returned = gated_lib.dense_returned(gated, member_measured)
        return engine.run_gathered(
            member, gain, truth, inputs, count, flags, max_updates, "summary", 1, returned=returned
        )

    in_axes = (0, 0, 0, 0, 0 if batched_gains else None)
    return jax.vmap(one, in_axes=in_axes)(measured, is_target, keys, initial_errors, gains)


def lanes_applies(scenario: Scenario, save: str, *trees) -> bool:
    """Whether `simulate_batch` takes the batch-last path (`jaxscan.lanes`, `jaxscan.gated`):
    summaries of an observer configuration `lanes` implements, outside any trace (the gated
    steps are chosen on the host from the concrete ground truth)."""
    return (
        save == "summary" and lanes.supports(scenario.observer) and not is_traced(scenario, *trees)
    )


def lanes_path(scenario, gains, keys, initial_errors, batched_gains, max_updates) -> SimResult:
    """`simulate_batch` with summaries only, batch-last: the ground truth once; noise and
    separation only at the steps that can reach the observer (`gated`), bit-identical there
    to `measure` and `identify`; the observer with the batch axis last (`lanes`). The same
    observer as `vmap_path` (tests/test_simulate.py compares them).

    A large batch is split into equal chunks, one a CPU core, run from threads: XLA:CPU
    runs the observer's scan body (about 200 small kernels an update) one kernel after
    another. On the 2-core machine, the observer alone at batch 1024, two chunks of 512
    from two threads took 0.38 s (median of 6) against 0.40 s for one call of 1024 and
    0.41 s for one call holding both chunks' scans (1.47x in an earlier, loaded
    measurement). The members are independent lanes, so a member's result does not
    depend on the chunking (`jaxscan.chunks`, tests/test_simulate.py).
    """

    def observe(truth, gated, measured, flags, member_keys, member_errors, member_gains, slots):
        return _observe_lanes(
            scenario,
            member_gains,
            truth,
            gated,
            measured,
            flags,
            member_errors,
            batched_gains,
            slots,
        )

    results, batch = _gated_chunks(
        scenario, gains, keys, initial_errors, batched_gains, max_updates, observe
    )
    summary, final = join_chunks(results, batch)
    return SimResult(summary, final, None, None, None, None)


def _gated_chunks(scenario, gains, keys, initial_errors, batched_gains, max_updates, observe):
    """What the gated batch paths share: the ground truth once, the gated steps, the batch
    split into per-core chunks (`chunks.lane_chunks`), each chunk's gated noise and flags,
    the scan length, then observe(truth, gated, measured, flags, keys, initial_errors,
    gains, max_updates) of each chunk from threads. Returns (the chunks' results, B)."""
    # The measurements' programs see only the observer's separation settings: shared by
    # every observer variant and option on the same scene.
    measuring = measurement_scenario(scenario)
    truth = _ground_truth_jit(measuring, eager_rays(scenario))
    gated = gated_lib.gate_steps(measuring, truth)
    batch = keys.shape[0]
    chunks = lane_chunks(batch)
    parts = split_chunks((keys, initial_errors, gains if batched_gains else None), chunks)

    def measure_chunk(_, part):
        return _measure_gated_batch(measuring, truth, gated, part[0])

    measured_chunks = run_chunks(measure_chunk, chunks, parts)
    is_target = jnp.concatenate([flags for _, flags in measured_chunks])[:batch]
    max_updates = static_length(
        max_updates, is_target, "simulate_batch", scenario, gains, keys, initial_errors
    )

    def observe_chunk(_, part, measured_flags):
        member_keys, member_errors, member_gains = part
        measured, flags = measured_flags
        member_gains = gains if member_gains is None else member_gains
        return observe(
            truth, gated, measured, flags, member_keys, member_errors, member_gains, max_updates
        )

    return run_chunks(observe_chunk, chunks, parts, measured_chunks), batch


_ground_truth_jit = _executables.filter_jit(ground_truth)


@_executables.filter_jit
def _measure_gated_batch(scenario, truth, gated, keys):
    def one(key):
        measured = gated_lib.measure_gated(scenario, truth, gated, key)
        return measured, gated_lib.identify_gated(scenario, gated, measured)

    return jax.vmap(one)(keys)


def _observe_lanes(
    scenario, gains, truth, gated, measured, is_target, initial_errors, batched_gains, max_updates
):
    """`lanes.observe` of the gathered inputs, with the observer's target mesh and the
    symmetry group as compile-time constants (the observer alone on the benchmark batch
    of 1024 ran 1.3x faster than with them traced, A/B in one process on a loaded machine).
    A scenario with other values compiles anew; equal values hit the cache."""
    return _observe_lanes_jit(
        scenario,
        lanes.constants(scenario),
        gains,
        truth,
        gated,
        measured,
        is_target,
        initial_errors,
        batched_gains,
        max_updates,
    )


@_executables.filter_jit
def _observe_lanes_jit(
    scenario,
    constants,
    gains,
    truth,
    gated,
    measured,
    is_target,
    initial_errors,
    batched_gains,
    max_updates,
):
    scenario = lanes.with_constants(scenario, constants)
    inputs, count = jax.vmap(
        lambda m, t: gated_lib.update_inputs(scenario, truth, gated, m, t, max_updates)
    )(measured, is_target)
    return lanes.observe(
        scenario, gains, truth, inputs, count, initial_errors, batched_gains=batched_gains
    )


@_executables.filter_jit
def _prepare_batch(scenario, keys, rays=None):
    truth = ground_truth(scenario, rays)

    def one(key):
        measured = measure(scenario, truth, key)
        return measured, identify(scenario, measured)

    return (truth, *jax.vmap(one)(keys))


@_executables.filter_jit
def _observe_batch(
    scenario,
    gains,
    truth,
    measured,
    is_target,
    keys,
    initial_errors,
    batched_gains: bool,
    max_updates,
    save,
    save_every,
):
    def one(member_measured, member_is_target, key, initial_error, gain):
        member = eqx.tree_at(lambda s: (s.key, s.initial_error), scenario, (key, initial_error))
        return engine.run_member(
            member, gain, truth, member_measured, member_is_target, max_updates, save, save_every
        )

    in_axes = (0, 0, 0, 0, 0 if batched_gains else None)
    return jax.vmap(one, in_axes=in_axes)(measured, is_target, keys, initial_errors, gains)
