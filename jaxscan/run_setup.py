"""What every run entry point settles before a run engine (`jaxscan.simulate`,
`jaxscan.batch_paths`): the save mode's check, whether a call is traced, the scenario's
rays (computed once outside any trace), and the observer scan's static length."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool

from jaxscan import scanner as scanner_lib
from jaxscan.scenario import Scenario

__all__ = [
    "cached_rays",
    "check_save",
    "count_updates",
    "eager_rays",
    "is_traced",
    "static_length",
]


def count_updates(is_target: Bool[Array, "... n"]) -> int:
    """The observer scan's length for target flags (..., n): the most updates of any
    member, rounded up to a multiple of 64 (at least 64), so that a few lengths compile."""
    count = int(jnp.max(jnp.sum(is_target, axis=-1)))
    return max(64, 64 * (-(-count // 64)))


def check_save(save: str, save_every: int) -> None:
    """`save` and `save_every` of a run entry point, or a ValueError naming them."""
    if save not in ("full", "decimated", "summary"):
        raise ValueError(f"save = {save!r}: allowed 'full', 'decimated', 'summary'")
    if not (isinstance(save_every, int) and save_every >= 1):
        raise ValueError(f"save_every = {save_every!r}: must be an int >= 1")


def is_traced(*trees) -> bool:
    """Whether any leaf of `trees` is a tracer (the call is inside a jit, grad or vmap)."""
    leaves = jax.tree.leaves(trees)
    return any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def eager_rays(scenario: Scenario):
    """The rays computed outside any jit (None while tracing: computed inside then).

    They depend only on the (static, hashable) scanner, the number of steps and the dtype, so
    they are computed once and cached (`cached_rays`): op by op they cost about as much as
    the whole observer of a 1 s run at batch 1. The cached arrays are immutable and the same
    bits `scenario_rays` gives.
    """
    if is_traced(scenario):
        return None
    return cached_rays(scenario.scanner, scenario.n_steps, jnp.dtype(scenario.motion.S.dtype))


@functools.lru_cache(maxsize=8)
def cached_rays(scanner: scanner_lib.ScannerConfig, n_steps: int, dtype):
    """`scenario_rays` of any scenario with this scanner, n_steps and dtype (memoised).

    Evaluated now whatever transformation is being traced around the call (a `grad` or `jit`
    of a function that closes over the scenario): the memo must hold arrays, never tracers.
    """
    with jax.ensure_compile_time_eval():
        steps = jnp.arange(n_steps, dtype=jnp.int32)
        return scanner_lib.rays(scanner, steps, dtype=dtype)


def static_length(max_updates, is_target, name: str, *trees) -> int:
    """The observer scan's length: given, or counted from the flags (outside any trace)."""
    if max_updates is not None:
        if not (isinstance(max_updates, int) and max_updates >= 1):
            raise ValueError(f"{name}: max_updates = {max_updates!r}: must be an int >= 1")
        return max_updates
    if is_traced(*trees):
        raise ValueError(
            f"{name}: max_updates must be given when called under jit/grad/vmap "
            "(it is the static length of the observer's scan)"
        )
    return count_updates(is_target)
