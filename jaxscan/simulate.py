"""The simulation's entry points: `simulate(scenario, gains)` runs one scenario;
`simulate_batch` runs a batch of noise keys, initial errors and/or gains against one
ground-truth motion (the ground truth is cast once and shared); `simulate_many` stacks
different scenarios (different motions) and `vmap`s everything; `observe` runs the observer
alone on given rays and ranges (a recording).

Each call casts the ground truth (`jaxscan.scenario`), measures and separates
(`jaxscan.measure`, or `jaxscan.gated` at only the steps that can reach the observer), and
hands the result to a run engine: `jaxscan.engine.run_member` (one member, `vmap`ped for a
batch; `engine.run_gathered` on gated inputs for batch summaries of the other observers
without a window), the batch-last observer `jaxscan.lanes` (batch summaries of the thesis observer,
outside any trace, split into per-core chunks, `jaxscan.chunks`) or its time segments
(`jaxscan.segmented`, long runs). All return a `SimResult` (`jaxscan.summary`).
docs/architecture.md draws the layers.

The observer's scan visits only the steps whose measurement is identified as the target
(`observer.identify`), so its length is a static bound `max_updates`. Left as `None` it is
found by a first, cheap pass (cast, noise, identification) and rounded up to a multiple of 64,
so a few lengths are compiled; inside a user's `jit`/`grad` it must be given. A run whose
updates exceed it reports `update_overflow` rather than dropping them silently.

The rays of a scenario depend only on its scanner, number of steps and dtype, and are
computed once (`_cached_rays`).

The names of the modules below (`Scenario`, `GroundTruth`, `measure`, `Summary`,
`SimResult`, ...) are importable from here too, as before the split.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from jaxscan import _executables, engine, lanes, segmented
from jaxscan import gated as gated_lib
from jaxscan import observer as obs
from jaxscan import scanner as scanner_lib
from jaxscan.chunks import join_chunks, lane_chunks, run_chunks, split_chunks
from jaxscan.measure import identify, measure
from jaxscan.scenario import (
    GroundTruth,
    InitialError,
    Scenario,
    default_scenario,
    ground_truth,
    initial_estimate,
    scenario_rays,
    three_faces_rotation,
    two_faces_rotation,
)
from jaxscan.summary import History, SaveMode, SimResult, Summary, summary_to_dict

__all__ = [
    # Defined here.
    "observe",
    "prepare",
    "resolve_observer",
    "simulate",
    "simulate_batch",
    "simulate_many",
    # Re-exported from the modules that own them.
    "GroundTruth",
    "History",
    "InitialError",
    "SaveMode",
    "Scenario",
    "SimResult",
    "Summary",
    "default_scenario",
    "ground_truth",
    "identify",
    "initial_estimate",
    "measure",
    "scenario_rays",
    "summary_to_dict",
    "three_faces_rotation",
    "two_faces_rotation",
]


def _count_updates(is_target: Bool[Array, "... n"]) -> int:
    count = int(jnp.max(jnp.sum(is_target, axis=-1)))
    return max(64, 64 * (-(-count // 64)))


def _check_save(save: str, save_every: int) -> None:
    if save not in ("full", "decimated", "summary"):
        raise ValueError(f"save = {save!r}: allowed 'full', 'decimated', 'summary'")
    if not (isinstance(save_every, int) and save_every >= 1):
        raise ValueError(f"save_every = {save_every!r}: must be an int >= 1")


def _is_traced(*trees) -> bool:
    leaves = jax.tree.leaves(trees)
    return any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def _prepare_impl(scenario: Scenario, rays=None):
    truth = ground_truth(scenario, rays)
    measured = measure(scenario, truth, scenario.key)
    return truth, measured, identify(scenario, measured)


_prepare = _executables.filter_jit(_prepare_impl)


def prepare(scenario: Scenario) -> tuple[GroundTruth, Float[Array, " n"], Bool[Array, " n"]]:
    """The scenario's ground truth, measured ranges (n,) (m, NaN: no measurement) and the
    target flags c of Algorithm 3 (n,), as `simulate` computes them (jitted)."""
    return _prepare(scenario, _eager_rays(scenario))


def _eager_rays(scenario: Scenario):
    """The rays computed outside any jit (None while tracing: computed inside then).

    They depend only on the (static, hashable) scanner, the number of steps and the dtype, so
    they are computed once and cached (`_cached_rays`): op by op they cost about as much as
    the whole observer of a 1 s run at batch 1. The cached arrays are immutable and the same
    bits `scenario_rays` gives.
    """
    if _is_traced(scenario):
        return None
    return _cached_rays(scenario.scanner, scenario.n_steps, jnp.dtype(scenario.motion.S.dtype))


@functools.lru_cache(maxsize=8)
def _cached_rays(scanner: scanner_lib.ScannerConfig, n_steps: int, dtype):
    """`scenario_rays` of any scenario with this scanner, n_steps and dtype (memoised).

    Evaluated now whatever transformation is being traced around the call (a `grad` or `jit`
    of a function that closes over the scenario): the memo must hold arrays, never tracers.
    """
    with jax.ensure_compile_time_eval():
        steps = jnp.arange(n_steps, dtype=jnp.int32)
        return scanner_lib.rays(scanner, steps, dtype=dtype)


def _static_length(max_updates, is_target, name: str, *trees) -> int:
    """The observer scan's length: given, or counted from the flags (outside any trace)."""
    if max_updates is not None:
        if not (isinstance(max_updates, int) and max_updates >= 1):
            raise ValueError(f"{name}: max_updates = {max_updates!r}: must be an int >= 1")
        return max_updates
    if _is_traced(*trees):
        raise ValueError(
            f"{name}: max_updates must be given when called under jit/grad/vmap "
            "(it is the static length of the observer's scan)"
        )
    return _count_updates(is_target)


def resolve_observer(scenario: Scenario, gains: obs.Gains) -> Scenario:
    """`scenario` with its observer configuration as a run with `gains` compiles it
    (`observer.resolve_config`: e.g. the recursive observer's twist paths left out where
    omega = v = 0); the run engines call this where a run starts."""
    config = obs.resolve_config(scenario.observer, gains)
    if config is scenario.observer:
        return scenario
    return eqx.tree_at(lambda s: s.observer, scenario, config)


def simulate(
    scenario: Scenario,
    gains: obs.Gains | None = None,
    *,
    save: SaveMode = "full",
    save_every: int = 64,
    max_updates: int | None = None,
    progress: bool = False,
    checkpoint: bool = False,
) -> SimResult:
    """Simulate one scenario: cast, noise, separation, observer.

    Arguments:
        scenario: the Scenario.
        gains: observer gains (default `Gains()`).
        save: "full" (per-step history, measured ranges, flags), "decimated" (history every
            `save_every` steps) or "summary" (only `Summary`; the observer's memory does not
            grow with the number of steps).
        max_updates: static length of the observer's scan; None counts the updates first
            (not possible inside a user's `jit`/`grad`: give it there).
        progress: show a tqdm progress bar over the simulated steps (host callbacks).
        checkpoint: for gradients (`engine.run_member`): the reverse pass recomputes each
            update instead of storing its intermediates.
    Returns:
        SimResult.
    """
    _check_save(save, save_every)
    truth, measured, is_target = _prepare(scenario, _eager_rays(scenario))
    return _run(
        scenario,
        gains,
        truth,
        measured,
        is_target,
        save,
        save_every,
        max_updates,
        progress,
        checkpoint,
    )


def observe(
    scenario: Scenario,
    gains: obs.Gains | None,
    truth: GroundTruth,
    measured: Float[Array, " n"],
    *,
    save: SaveMode = "full",
    save_every: int = 64,
    max_updates: int | None = None,
    progress: bool = False,
    checkpoint: bool = False,
) -> SimResult:
    """The observer alone on given rays and measured ranges (e.g. a recording, see
    `jaxscan.replay`): separation, then the update scan; arguments as in `simulate`."""
    _check_save(save, save_every)
    is_target = _identify_jit(scenario, measured)
    return _run(
        scenario,
        gains,
        truth,
        measured,
        is_target,
        save,
        save_every,
        max_updates,
        progress,
        checkpoint,
    )


_identify_jit = _executables.filter_jit(identify)


def _run(
    scenario,
    gains,
    truth,
    measured,
    is_target,
    save,
    save_every,
    max_updates,
    progress,
    checkpoint=False,
):
    gains = obs.default_gains(scenario.observer.variant) if gains is None else gains
    scenario = resolve_observer(scenario, gains)
    max_updates = _static_length(max_updates, is_target, "simulate", scenario, gains)
    arguments = (scenario, gains, truth, measured, is_target, max_updates, save, save_every)
    if not progress:
        return _observe_jit(*arguments, False, checkpoint)
    with engine.progress_bar(scenario.n_steps) as bar:
        result = _observe_jit(*arguments, True, checkpoint)
        jax.block_until_ready(result)
        bar.update(bar.total - bar.n)
    return result


_observe_jit = _executables.filter_jit(engine.run_member)


def simulate_batch(
    scenario: Scenario,
    gains: obs.Gains | None = None,
    *,
    keys: PRNGKeyArray | None = None,
    initial_errors: InitialError | None = None,
    batched_gains: bool = False,
    save: SaveMode = "summary",
    save_every: int = 64,
    max_updates: int | None = None,
    segment_steps: int | None = None,
) -> SimResult:
    """Run a batch of noise keys, initial errors and/or gains against one ground truth.

    The ground-truth cast is done once and shared; noise, separation and the observer are
    `vmap`ped over the batch. Every batched argument has the same leading axis B. Summaries
    outside any trace draw the noise and run the separation only at the steps that can
    reach the observer (`jaxscan.gated`) and run the batch in chunks, one a CPU core: the
    thesis observer batch-last (`jaxscan.lanes`), the other observers without a window
    (recursive, ekf) `vmap`ped (`_simulate_batch_gated`); the same runs as the dense
    `vmap` path to rounding (tests/test_simulate.py).

    Arguments:
        scenario: the common Scenario (its `key`/`initial_error` are used where not batched).
        keys: (B,) PRNG keys of the noise.
        initial_errors: InitialError with leading axis B on each field.
        batched_gains: whether `gains` carries a leading axis B.
        segment_steps: summaries on the batch-last path (the thesis observer, outside any
            trace) of runs longer than this are computed in time segments of at most this
            many steps (whole scan lines, >= 2 of them; None: `segmented.DEFAULT_SEGMENT_LINES`
            lines), so that memory does not grow with the number of steps
            (`jaxscan.segmented`). `max_updates` then does not apply: each segment's update
            scan is as long as its most updated member needs.
    Returns:
        SimResult with a leading axis B.
    """
    _check_save(save, save_every)
    segment_steps = segmented.check_segment_steps(scenario, segment_steps)
    gains = obs.default_gains(scenario.observer.variant) if gains is None else gains
    scenario = resolve_observer(scenario, gains)
    sizes = []
    if keys is not None:
        sizes.append(jnp.shape(jax.random.key_data(keys))[0])
    if initial_errors is not None:
        sizes.append(initial_errors.rotation.shape[0])
    if batched_gains:
        sizes.append(jnp.shape(gains.R)[0])
    if not sizes:
        raise ValueError("simulate_batch: give at least one of keys, initial_errors, gains")
    if len(set(sizes)) != 1:
        raise ValueError(f"simulate_batch: batched arguments differ in batch size: {sizes}")
    batch = sizes[0]
    if keys is None:
        keys = jnp.broadcast_to(scenario.key, (batch,))
    if initial_errors is None:
        initial_errors = jax.tree.map(
            lambda x: jnp.broadcast_to(x, (batch,) + x.shape), scenario.initial_error
        )
    if _lanes_apply(scenario, save, gains, keys, initial_errors):
        if scenario.n_steps > segment_steps:
            return segmented.simulate_batch_segmented(
                scenario, gains, keys, initial_errors, batched_gains, segment_steps
            )
        return _simulate_batch_lanes(
            scenario, gains, keys, initial_errors, batched_gains, max_updates
        )
    if _gated_apply(scenario, save, gains, keys, initial_errors):
        return _simulate_batch_gated(
            scenario, gains, keys, initial_errors, batched_gains, max_updates
        )
    return _simulate_batch_vmap(
        scenario, gains, keys, initial_errors, batched_gains, save, save_every, max_updates
    )


def _simulate_batch_vmap(
    scenario, gains, keys, initial_errors, batched_gains, save, save_every, max_updates
) -> SimResult:
    """`simulate_batch` as `vmap` of the one-scenario functions (every case)."""
    truth, measured, is_target = _prepare_batch(scenario, keys, _eager_rays(scenario))
    max_updates = _static_length(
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


def _gated_apply(scenario: Scenario, save: str, *trees) -> bool:
    """Whether `simulate_batch` takes the gated `vmap` path (`_simulate_batch_gated`):
    summaries of an observer without a window (every variant but robust and gauss_newton),
    outside any trace."""
    windowed = scenario.observer.window_size > 0
    return save == "summary" and not windowed and not _is_traced(scenario, *trees)


def _simulate_batch_gated(
    scenario, gains, keys, initial_errors, batched_gains, max_updates
) -> SimResult:
    """`simulate_batch` with summaries only, noise and separation at the gated steps only
    (`jaxscan.gated`: bit-identical there to `measure` and `identify`, and a step off the
    gated set is never the target), the observer `vmap`ped over the members
    (`engine.run_gathered` of `gated.update_inputs`). The same runs as
    `_simulate_batch_vmap` without its (B, n) noise draw and separation, which at batch
    1024 of the default scene cost as much as the recursive observer itself. Chunked
    over the CPU cores and run from threads as `_simulate_batch_lanes` is (XLA:CPU runs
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


def _lanes_apply(scenario: Scenario, save: str, *trees) -> bool:
    """Whether `simulate_batch` takes the batch-last path (`jaxscan.lanes`, `jaxscan.gated`):
    summaries of an observer configuration `lanes` implements, outside any trace (the gated
    steps are chosen on the host from the concrete ground truth)."""
    return (
        save == "summary" and lanes.supports(scenario.observer) and not _is_traced(scenario, *trees)
    )


def _simulate_batch_lanes(
    scenario, gains, keys, initial_errors, batched_gains, max_updates
) -> SimResult:
    """`simulate_batch` with summaries only, batch-last: the ground truth once; noise and
    separation only at the steps that can reach the observer (`gated`), bit-identical there
    to `measure` and `identify`; the observer with the batch axis last (`lanes`). The same
    observer as `_simulate_batch_vmap` (tests/test_simulate.py compares them).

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
    truth = _ground_truth_jit(scenario, _eager_rays(scenario))
    gated = gated_lib.gate_steps(scenario, truth)
    batch = keys.shape[0]
    chunks = lane_chunks(batch)
    parts = split_chunks((keys, initial_errors, gains if batched_gains else None), chunks)

    def measure_chunk(_, part):
        return _measure_gated_batch(scenario, truth, gated, part[0])

    measured_chunks = run_chunks(measure_chunk, chunks, parts)
    is_target = jnp.concatenate([flags for _, flags in measured_chunks])[:batch]
    max_updates = _static_length(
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


def simulate_many(
    scenarios: list[Scenario],
    gains: obs.Gains | None = None,
    *,
    save: SaveMode = "summary",
    save_every: int = 64,
    max_updates: int | None = None,
) -> SimResult:
    """Run different scenarios (motions, sizes, keys, ...) with the same static structure
    (scanner, n_steps, meshes' shapes, observer settings) as one `vmap`; leading axis = len."""
    _check_save(save, save_every)
    if not scenarios:
        raise ValueError("simulate_many: scenarios is empty")
    gains = obs.default_gains(scenarios[0].observer.variant) if gains is None else gains
    scenarios = [resolve_observer(scenario, gains) for scenario in scenarios]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)
    prepared = _prepare_many(stacked)
    max_updates = _static_length(max_updates, prepared[2], "simulate_many", stacked, gains)
    return _observe_many(stacked, gains, prepared, max_updates, save, save_every)


_prepare_many = eqx.filter_jit(jax.vmap(_prepare_impl))


@eqx.filter_jit
def _observe_many(stacked, gains, prepared, max_updates, save, save_every):
    def one(scenario, truth, measured, is_target):
        return engine.run_member(
            scenario, gains, truth, measured, is_target, max_updates, save, save_every
        )

    return jax.vmap(one)(stacked, *prepared)
