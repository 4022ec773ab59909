"""The simulation's entry points: `simulate(scenario, gains)` runs one scenario;
`simulate_batch` runs a batch of noise keys, initial errors and/or gains against one
ground-truth motion (the ground truth is cast once and shared); `simulate_many` stacks
different scenarios (different motions) and `vmap`s everything; `observe` runs the observer
alone on given rays and ranges (a recording).

Each call casts the ground truth (`jaxscan.scenario`), measures and separates
(`jaxscan.measure`, or `jaxscan.gated` at only the steps that can reach the observer), and
hands the result to a run engine: `jaxscan.engine.run_member` (one member), or for a batch
one of `jaxscan.batch_paths` (`run_member` vmapped; the batch-last thesis observer
`jaxscan.lanes`; `engine.run_gathered` vmapped on gated inputs for the other observers
without a window; both in per-core chunks, `jaxscan.chunks`) or the thesis observer's time
segments (`jaxscan.segmented`, long runs). All return a `SimResult` (`jaxscan.summary`).
docs/architecture.md draws the layers.

The observer's scan visits only the steps whose measurement is identified as the target
(`observer.identify`), so its length is a static bound `max_updates`. Left as `None` it is
found by a first, cheap pass (cast, noise, identification) and rounded up to a multiple of 64,
so a few lengths are compiled; inside a user's `jit`/`grad` it must be given. A run whose
updates exceed it reports `update_overflow` rather than dropping them silently.

The rays of a scenario depend only on its scanner, number of steps and dtype, and are
computed once (`run_setup.cached_rays`).

The names of the modules below (`Scenario`, `GroundTruth`, `measure`, `Summary`,
`SimResult`, ...) are importable from here too, as before the split.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from jaxscan import _executables, batch_paths, engine, segmented
from jaxscan import observer as obs
from jaxscan.measure import identify, measure, measurement_scenario
from jaxscan.run_setup import check_save, eager_rays, static_length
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
    "measurement_scenario",
    "scenario_rays",
    "summary_to_dict",
    "three_faces_rotation",
    "two_faces_rotation",
]


def _prepare_impl(scenario: Scenario, rays=None):
    truth = ground_truth(scenario, rays)
    measured = measure(scenario, truth, scenario.key)
    return truth, measured, identify(scenario, measured)


_prepare = _executables.filter_jit(_prepare_impl)


def prepare(scenario: Scenario) -> tuple[GroundTruth, Float[Array, " n"], Bool[Array, " n"]]:
    """The scenario's ground truth, measured ranges (n,) (m, NaN: no measurement) and the
    target flags c of Algorithm 3 (n,), as `simulate` computes them (jitted)."""
    return _prepare(measurement_scenario(scenario), eager_rays(scenario))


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
    check_save(save, save_every)
    truth, measured, is_target = _prepare(measurement_scenario(scenario), eager_rays(scenario))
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
    check_save(save, save_every)
    is_target = _identify_jit(measurement_scenario(scenario), measured)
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
    max_updates = static_length(max_updates, is_target, "simulate", scenario, gains)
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
    (recursive, ekf) `vmap`ped (`jaxscan.batch_paths`); the same runs as the dense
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
    check_save(save, save_every)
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
    if batch_paths.lanes_applies(scenario, save, gains, keys, initial_errors):
        if scenario.n_steps > segment_steps:
            return segmented.simulate_batch_segmented(
                scenario, gains, keys, initial_errors, batched_gains, segment_steps
            )
        return batch_paths.lanes_path(
            scenario, gains, keys, initial_errors, batched_gains, max_updates
        )
    if batch_paths.gated_applies(scenario, save, gains, keys, initial_errors):
        return batch_paths.gated_vmap_path(
            scenario, gains, keys, initial_errors, batched_gains, max_updates
        )
    return batch_paths.vmap_path(
        scenario, gains, keys, initial_errors, batched_gains, save, save_every, max_updates
    )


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
    check_save(save, save_every)
    if not scenarios:
        raise ValueError("simulate_many: scenarios is empty")
    gains = obs.default_gains(scenarios[0].observer.variant) if gains is None else gains
    scenarios = [resolve_observer(scenario, gains) for scenario in scenarios]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)
    prepared = _prepare_many(stacked)
    max_updates = static_length(max_updates, prepared[2], "simulate_many", stacked, gains)
    return _observe_many(stacked, gains, prepared, max_updates, save, save_every)


_prepare_many = eqx.filter_jit(jax.vmap(_prepare_impl))


@eqx.filter_jit
def _observe_many(stacked, gains, prepared, max_updates, save, save_every):
    def one(scenario, truth, measured, is_target):
        return engine.run_member(
            scenario, gains, truth, measured, is_target, max_updates, save, save_every
        )

    return jax.vmap(one)(stacked, *prepared)
