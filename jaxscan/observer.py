"""The observer family (section 4.1.5, Algorithm 1): estimate, separate, dispatch.

The observer estimates the target's pose S (in {F}), body-frame twist T and wrench W, and its
size s, from the ranges of a scanning rangefinder. Every function here is pure, `jit`- and
`vmap`-able; the caller decides on `jit`.

This module owns what every variant shares: the types (`Gains`, `ObserverConfig`,
`ObserverState`, `Window`, `EdgeRays`, `UpdateInputs`), the motion model (`propagate`,
`estimate`), object separation (`identify`), the update inputs (`gather_inputs`,
`edge_rays`, `window_source`, `with_window`), the range predictions against an estimate
(`predict_ranges`, `predict_hits`), the bias compensation (`compensate_bias`) and the
dispatch by variant name (`VARIANTS`, `variant_module`, `step`). Each variant's update rules
are in its own module: "thesis" (section 4.1.5.3, `jaxscan.thesis`), "robust", "gauss_newton",
"ekf" and "recursive" (`jaxscan.<variant>`).

How Algorithm 1 maps onto these functions:

- `identify` is Algorithm 3. It reads only *measured* ranges, so the flag c of every step is
  known before the observer runs; it is computed once for the whole sequence with an
  associative scan, not inside the observer's loop.
- `gather_inputs` builds, for each step that updates (c true), the four inputs of
  u(ii) = {ii, ii-1, ii-n_scans, ii-1-n_scans} (eq. 4.23): ray origins, directions and measured
  ranges, masked where an index is negative, out of view or not identified as the target.
  They are the `xs` of the observer's `lax.scan` and need no buffer in its carry.
- `step` is one pass of lines 13-18 for an update step ii: propagate the estimate to ii
  (`estimate`), then the variant's `update` gives X[ii+1] (the thesis's, `thesis.update`:
  predict the four ranges, then X[ii+1] = update_state(estimate(X[ii]), ...)). Steps without
  an update only propagate the estimate, and since `estimate` integrates eq. 4.8-4.10 over
  any number of steps in closed form, the scan visits update steps only.
- Predicted ranges are by default recomputed against the *current* estimate X[ii] for all four
  rays (`predictions="current"`). The draft's own variant, predictions made when each ray was
  measured (`predictions="stored"`), keeps a short history of the estimates after the last
  updates in the carry and predicts each ray against the estimate that was current at its
  step. The two behave differently (THESIS-NOTES, "Design guidance").
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxscan import noise as noise_lib
from jaxscan.kinematics import RigidState
from jaxscan.lie import se3_exp, small_matmul
from jaxscan.mesh import Mesh
from jaxscan.noise import NoiseModel
from jaxscan.raycast import is_convex, raycast


def _as_float(x) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


class Gains(eqx.Module):
    """Gain scales of the update paths (section 4.1.5.3); zero disables a path.

    Orientation: `R` through the screw (rad per unit of sin(psi), eq. 4.29), `omega` through
    the twist (rad/s, eq. 4.30), `alpha` through the wrench (rad/s^2, eq. 4.31). Position:
    `p` through the screw, `v` the twist, `a` the wrench (eq. 4.34-4.36), in metres (per
    second, per second squared) per unit of the scaled p_update. Size: `s` (eq. 4.39).
    The defaults correct orientation and size through the screw, the default scenario, with
    the values the reference implementation converged with (THESIS-NOTES).
    """

    R: Float[Array, ""] = eqx.field(default=0.005, converter=_as_float)
    omega: Float[Array, ""] = eqx.field(default=0.0, converter=_as_float)
    alpha: Float[Array, ""] = eqx.field(default=0.0, converter=_as_float)
    p: Float[Array, ""] = eqx.field(default=0.0, converter=_as_float)
    v: Float[Array, ""] = eqx.field(default=0.0, converter=_as_float)
    a: Float[Array, ""] = eqx.field(default=0.0, converter=_as_float)
    s: Float[Array, ""] = eqx.field(default=0.003, converter=_as_float)

    @staticmethod
    def names() -> tuple[str, ...]:
        return ("R", "omega", "alpha", "p", "v", "a", "s")

    @classmethod
    def zeros(cls) -> Gains:
        return cls(**{name: 0.0 for name in cls.names()})

    def to_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.names()}


class ObserverConfig(eqx.Module):
    """Everything the observer needs besides its state, inputs and gains.

    Arguments:
        target: the target mesh at unit size in its body frame {B}; the estimate is the mesh
            scaled by the estimated size s (for `mesh.cube(1.0)`, s is the edge in metres).
        dt: one time step (one mirror position), seconds.
        n_scans: mirror steps per revolution (the n_scans of u(ii), eq. 4.23).
        difference_assumption, range_assumption: Algorithm 3's two rules.
        delta_max: largest range difference (m) between consecutive measurements of one object.
        r_max: largest range (m) of the target under the range assumption.
        predictions: "current" (default) or "stored" (the draft's variant), see module doc.
        history_size: estimates kept for "stored" predictions; must cover the updates within
            n_scans + 2 steps (about 40 for a 0.1 m cube at 0.5 m).
        quarter_pi_rule: the sign switch of eq. 4.27.
        size_signs: the signs applied to eq. 4.37 and eq. 4.38 (see `jaxscan.thesis`).
        variant: the update rules. "thesis" is section 4.1.5.3 with THESIS-NOTES's fixes
            (`jaxscan.thesis`); "robust" (`jaxscan.robust`), "gauss_newton"
            (`jaxscan.gauss_newton`), "ekf" (`jaxscan.ekf`) and "recursive"
            (`jaxscan.recursive`) are the observers beyond the thesis, each in its own module.
        window_size: how many of the most recent target rays (update steps, newest first) each
            update sees in `UpdateInputs.window`; 0: none (the thesis uses u(ii) only).
        options: the variant's own options (`robust.RobustOptions`,
            `gauss_newton.GaussNewtonOptions`, `ekf.EKFOptions`); None: that variant's defaults.
        bias_model: when given, measured ranges are corrected by its mean mu(r, theta) at the
            predicted incidence before the update (`compensate_bias`); None: the thesis.
        min_size: a floor on the estimated size (m); None: none (the thesis, whose size can
            be driven negative by strong gains).
        relaxation_temperature: None (default): the exact update. A number T > 0: the smooth
            relaxation of the thesis update for gradient-based tuning (`thesis.update_state`;
            T rad for the angle switches, T * size metres for the soft silhouette); variant
            "thesis", predictions "current" and a convex target only.
    """

    target: Mesh
    dt: float = eqx.field(static=True)
    n_scans: int = eqx.field(static=True)
    difference_assumption: bool = eqx.field(default=True, static=True)
    range_assumption: bool = eqx.field(default=True, static=True)
    delta_max: float = eqx.field(default=0.1, static=True)
    r_max: float = eqx.field(default=1.0, static=True)
    predictions: Literal["current", "stored"] = eqx.field(default="current", static=True)
    history_size: int = eqx.field(default=64, static=True)
    quarter_pi_rule: bool = eqx.field(default=True, static=True)
    size_signs: tuple[float, float] = eqx.field(default=(1.0, -1.0), static=True)
    variant: Literal["thesis", "robust", "gauss_newton", "ekf", "recursive"] = eqx.field(
        default="thesis", static=True
    )
    bias_model: NoiseModel | None = None
    min_size: float | None = eqx.field(default=None, static=True)
    window_size: int = eqx.field(default=0, static=True)
    options: Any = None
    relaxation_temperature: float | None = eqx.field(default=None, static=True)

    def __check_init__(self):
        if not self.dt > 0:
            raise ValueError(f"ObserverConfig.dt = {self.dt!r}: must be > 0 seconds")
        if not (isinstance(self.n_scans, int) and self.n_scans >= 2):
            raise ValueError(f"ObserverConfig.n_scans = {self.n_scans!r}: must be an int >= 2")
        if not self.delta_max > 0:
            raise ValueError(f"ObserverConfig.delta_max = {self.delta_max!r}: must be > 0 m")
        if not self.r_max > 0:
            raise ValueError(f"ObserverConfig.r_max = {self.r_max!r}: must be > 0 m")
        if not (self.difference_assumption or self.range_assumption):
            raise ValueError(
                "ObserverConfig: at least one of difference_assumption and range_assumption "
                "must be true (Algorithm 3 needs a rule to separate the target)"
            )
        if self.predictions not in ("current", "stored"):
            raise ValueError(
                f"ObserverConfig.predictions = {self.predictions!r}: allowed 'current', 'stored'"
            )
        if not (isinstance(self.history_size, int) and self.history_size >= 1):
            raise ValueError(
                f"ObserverConfig.history_size = {self.history_size!r}: must be an int >= 1"
            )
        if len(self.size_signs) != 2 or any(sign not in (-1.0, 1.0) for sign in self.size_signs):
            raise ValueError(
                f"ObserverConfig.size_signs = {self.size_signs!r}: must be two of +1.0/-1.0"
            )
        if self.min_size is not None and not self.min_size >= 0:
            raise ValueError(f"ObserverConfig.min_size = {self.min_size!r}: must be >= 0 m")
        if self.variant not in VARIANTS:
            raise ValueError(
                f"ObserverConfig.variant = {self.variant!r}: allowed "
                + ", ".join(repr(v) for v in VARIANTS)
            )
        if not (isinstance(self.window_size, int) and 0 <= self.window_size <= 4096):
            raise ValueError(
                f"ObserverConfig.window_size = {self.window_size!r}: must be an int in [0, 4096]"
            )
        if self.variant != "thesis":
            _variant_module(self.variant).check_config(self)
        if self.relaxation_temperature is not None:
            temperature = self.relaxation_temperature
            if not (isinstance(temperature, int | float) and 0 < temperature < float("inf")):
                raise ValueError(
                    f"ObserverConfig.relaxation_temperature = {temperature!r}: must be None or "
                    "a finite number > 0"
                )
            if self.variant != "thesis" or self.predictions != "current":
                raise ValueError(
                    f"ObserverConfig.relaxation_temperature = {temperature!r}: needs variant "
                    f"'thesis' and predictions 'current' (got {self.variant!r}, "
                    f"{self.predictions!r})"
                )
            vertices = self.target.vertices
            if not isinstance(vertices, jax.core.Tracer) and not is_convex(
                vertices, self.target.triangles
            ):
                raise ValueError(
                    f"ObserverConfig.relaxation_temperature = {temperature!r}: needs a convex "
                    f"target mesh ({self.target.name!r} is not)"
                )


VARIANTS = ("thesis", "robust", "gauss_newton", "ekf", "recursive")


def default_gains(variant: str = "thesis") -> Gains:
    """The default gains of a variant: `Gains()` (THESIS-NOTES's R = 0.005, s = 0.003) for
    "thesis", the variant module's `default_gains()` otherwise."""
    if variant == "thesis":
        return Gains()
    return _variant_module(variant).default_gains()


def default_window_size(variant: str = "thesis") -> int:
    """The window of recent target rays a variant uses by default (0 for "thesis")."""
    if variant == "thesis":
        return 0
    return getattr(_variant_module(variant), "DEFAULT_WINDOW", 0)


def resolve_config(config: ObserverConfig, gains: Gains) -> ObserverConfig:
    """The configuration a run with `gains` compiles: a variant may decide options left open
    from the gains (its module's `resolve_config`; e.g. the recursive variant leaves its
    twist paths out of the program where omega and v are 0). Called where a run starts,
    outside any trace (traced gains decide nothing); the same config otherwise."""
    if config.variant == "thesis":
        return config
    resolve = getattr(_variant_module(config.variant), "resolve_config", None)
    return config if resolve is None else resolve(config, gains)


def variant_module(variant: str):
    """The module implementing a variant, e.g. `jaxscan.robust` for "robust", `jaxscan.thesis`
    for "thesis" (imported lazily: the variants import this one)."""
    import importlib

    return importlib.import_module(f"jaxscan.{variant}")


_variant_module = variant_module  # the name this module's own code uses


class ObserverState(eqx.Module):
    """The observer's carry: the estimate, valid at time step `step`.

    Arguments:
        estimate: estimated target state: pose S (4,4) in {F}, body twist T (6,), wrench W (6,).
        size: estimated size (scale of the unit target mesh), metres for the cube's edge.
        step: the time step the estimate refers to, X[step] of Algorithm 1 (int32).
        history_*: for `predictions="stored"` only, the estimates after the most recent
            updates (newest first) and the steps they refer to (-1 for an empty slot).
        covariance: (C, C) the error covariance of variant "ekf" (see `jaxscan.ekf`);
            (0, 0) for the other variants.
        variant_state: a variant's own carry (a pytree its module's
            `initial_variant_state(config, dtype)` builds, e.g. `recursive.RecursiveState`);
            None for variants without one.
    """

    estimate: RigidState
    size: Float[Array, ""]
    step: Int[Array, ""]
    history_pose: Float[Array, "H 4 4"]
    history_twist: Float[Array, "H 6"]
    history_wrench: Float[Array, "H 6"]
    history_size: Float[Array, " H"]
    history_step: Int[Array, " H"]
    covariance: Float[Array, "C C"]
    variant_state: Any = None


class Window(eqx.Module):
    """The most recent target rays (update steps), newest first: what windowed variants fit.

    Arguments:
        steps: (W,) the time step of each ray (int32; -1 where absent).
        origins: (W,3) ray origins in {F}, m.
        directions: (W,3) unit ray directions in {F}.
        measured: (W,) measured ranges, m; NaN where absent (before the first update).
        edge_present: (W,2) whether the scan line leaves the target between this ray and the
            previous (column 0) / next (column 1) mirror step (`window_source`).
        edge_origins, edge_directions: (W,2,3) the mid-rays between them, in {F}.
        edge_known_at: (W,2) the step at which each edge is known (the neighbour's step).
    """

    steps: Int[Array, " W"]
    origins: Float[Array, "W 3"]
    directions: Float[Array, "W 3"]
    measured: Float[Array, " W"]
    edge_present: Bool[Array, "W 2"]
    edge_origins: Float[Array, "W 2 3"]
    edge_directions: Float[Array, "W 2 3"]
    edge_known_at: Int[Array, "W 2"]


class EdgeRays(eqx.Module):
    """The silhouette mid-rays next to update rays (`edge_rays`), leading axes (...).

    Arguments:
        present: (...,E) whether the scan line leaves the target between the update ray and
            the previous (column 0) / next (column 1) mirror step and, with E = 3, the same
            mirror step one revolution earlier (column 2, `edge_rays`'s `line_step`).
        origins, directions: (...,E,3) the mid-rays between them, in {F} (m, unit).
        known_at: (...,E) the step at which each edge is known (the neighbour's step).
        sigma_scale: (...,E) the gap between the pair's rays over the in-line gap (one
            mirror step, 2 pi / n_scans), at least 1: 1 for the in-line edges, times
            `run_scale`. A mid-ray's place on the outline is uniform over the gap, so its
            sigma scales with it.
        run_scale: (...,E) the across-line edges' run factor sqrt(k (k + 1)) (`edge_rays`),
            1 for the in-line edges.
        origin_gaps, direction_gaps: (...,E,3) the neighbour's ray minus the update ray's
            (origin, m; unnormalised direction), in {F}: the pair the mid-ray lies between,
            for a sigma from the gap across the outline (`window_fit.silhouette_chords`).
    """

    present: Bool[Array, "*batch E"]
    origins: Float[Array, "*batch E 3"]
    directions: Float[Array, "*batch E 3"]
    known_at: Int[Array, "*batch E"]
    sigma_scale: Float[Array, "*batch E"]
    run_scale: Float[Array, "*batch E"]
    origin_gaps: Float[Array, "*batch E 3"]
    direction_gaps: Float[Array, "*batch E 3"]


class UpdateInputs(eqx.Module):
    """The inputs of one update step ii: u(ii) = (ii, ii-1, ii-n_scans, ii-1-n_scans).

    Arguments:
        step: ii, the time step of the update (int32).
        active: false for padding entries (the scan has a fixed length), which change nothing.
        origins: (4,3) ray origins in {F}, m (the sensor position at each step of u(ii)).
        directions: (4,3) unit ray directions in {F}.
        measured: (4,) measured ranges, m; NaN where the index is negative, out of view,
            missing or not identified as the target.
        in_view: (4,) whether each index exists and is in the field of view.
        window: the recent target rays (`Window`) when `ObserverConfig.window_size` > 0, set by
            `with_window` inside the observer's scan; None otherwise.
        edges: the silhouette mid-rays next to ray ii (`EdgeRays`, `edge_rays`) for variants
            whose module sets `USES_EDGES` (`uses_edges`); None otherwise.
    """

    step: Int[Array, ""]
    active: Bool[Array, ""]
    origins: Float[Array, "4 3"]
    directions: Float[Array, "4 3"]
    measured: Float[Array, "4"]
    in_view: Bool[Array, "4"]
    window: Window | None = None
    edges: EdgeRays | None = None


def init_state(estimate: RigidState, size, config: ObserverConfig, step=0) -> ObserverState:
    """The observer state holding `estimate` and `size` as X[step]."""
    size = jnp.asarray(size, dtype=estimate.S.dtype)
    step = jnp.asarray(step, dtype=jnp.int32)
    history = config.history_size if config.predictions == "stored" else 1
    empty = jnp.full((history,), -1, dtype=jnp.int32)
    return ObserverState(
        estimate=estimate,
        size=size,
        step=step,
        history_pose=jnp.broadcast_to(estimate.S, (history, 4, 4)),
        history_twist=jnp.broadcast_to(estimate.T, (history, 6)),
        history_wrench=jnp.broadcast_to(estimate.W, (history, 6)),
        history_size=jnp.broadcast_to(size, (history,)),
        history_step=empty.at[0].set(step),
        covariance=(
            _variant_module("ekf").initial_covariance(config, estimate.S.dtype)
            if config.variant == "ekf"
            else jnp.zeros((0, 0), estimate.S.dtype)
        ),
        variant_state=_initial_variant_state(config, estimate.S.dtype),
    )


def _initial_variant_state(config: ObserverConfig, dtype):
    """The variant module's `initial_variant_state(config, dtype)`, or None without one."""
    if config.variant == "thesis":
        return None
    make = getattr(_variant_module(config.variant), "initial_variant_state", None)
    return None if make is None else make(config, dtype)


def uses_edges(config: ObserverConfig) -> bool:
    """Whether the variant reads `UpdateInputs.edges` (its module sets `USES_EDGES`)."""
    if config.variant == "thesis":
        return False
    return bool(getattr(_variant_module(config.variant), "USES_EDGES", False))


def edge_line_step(config: ObserverConfig) -> int:
    """`edge_rays`'s `line_step` for a variant that uses edges: its module's
    `edge_line_step(config)` (the recursive variant's: `config.n_scans`, one revolution, the
    previous scan line at the same mirror step, where its options ask for across-line
    silhouettes), 0 for variants without one."""
    if not uses_edges(config):
        return 0
    line_step = getattr(_variant_module(config.variant), "edge_line_step", None)
    return 0 if line_step is None else int(line_step(config))


def update_block(config: ObserverConfig) -> int | None:
    """Update rays per observer step for variants that take them in blocks (their module's
    `block_size(config)`, e.g. the recursive variant's `solve_every`): the run engine then
    passes `UpdateInputs` with a leading block axis (`block_step`). None: one ray a step."""
    if config.variant == "thesis":
        return None
    block_size = getattr(_variant_module(config.variant), "block_size", None)
    return None if block_size is None else int(block_size(config))


def block_step(inputs: UpdateInputs) -> tuple[Int[Array, ""], Bool[Array, ""]]:
    """The step of an update's (last active) ray and whether it is active: for a block of
    rays (leading axis K, active rays first) its last active ray's step (-1 if none) and
    whether any is active; for one ray its own."""
    if inputs.step.ndim == 0:
        return inputs.step, inputs.active
    last = jnp.max(jnp.where(inputs.active, inputs.step, -1))
    return last.astype(inputs.step.dtype), jnp.any(inputs.active)


def propagate(state: RigidState, n_steps, dt: float) -> RigidState:
    """`n_steps` steps of eq. 4.8-4.10 at once: S <- S exp(dt T), T <- T + dt W, W constant.

    The n-step composition is taken in closed form, S exp(n dt (T + (n-1)/2 dt W)): exact for
    W = 0 and whenever the twists of the steps commute (W parallel to T), and otherwise differing
    from the product of n small exponentials only by Baker-Campbell-Hausdorff terms of order
    (n dt)^3 |T| |W|. This lets the observer jump over the steps without an update.

    Arguments:
        state: RigidState with S (...,4,4), T (...,6), W (...,6).
        n_steps: (...) number of steps, >= 0 (int).
        dt: time step, s.
    """
    n = jnp.asarray(n_steps, dtype=state.S.dtype)[..., None]
    mean_twist = state.T + 0.5 * (n - 1.0) * dt * state.W
    S = small_matmul(state.S, se3_exp(n * dt * mean_twist))
    return RigidState(S=S, T=state.T + n * dt * state.W, W=state.W)


def estimate(state: ObserverState, step, config: ObserverConfig) -> ObserverState:
    """Algorithm 1 line 13 (`estimatestate`) taken to time step `step` >= state.step."""
    propagated = propagate(state.estimate, step - state.step, config.dt)
    return eqx.tree_at(lambda s: (s.estimate, s.step), state, (propagated, jnp.asarray(step)))


def identify(
    measured: Float[Array, "*batch n"],
    *,
    difference_assumption: bool = True,
    range_assumption: bool = True,
    delta_max: float = 0.1,
    r_max: float = 1.0,
) -> Bool[Array, "*batch n"]:
    """Algorithm 3 over a whole sequence of measured ranges: is step i the target?

    c starts false. At each valid (finite) measurement: under the difference assumption c
    toggles when the range differs from the last *valid* range by more than `delta_max`; under
    the range assumption c is forced false when the range exceeds `r_max`. A missing
    measurement (NaN: out of view, miss, drop-out) is never the target and leaves c and the
    last valid range as they were (THESIS-NOTES).

    Each step's rule is a map of {false, true} onto itself (keep, toggle or reset), so c after
    step i is the parity of the toggles since the last reset at or before i (a reset wins over
    a toggle at the same step). That is a cumulative sum, a cumulative max and one gather:
    no loop over steps, and a small program (the equivalent `lax.associative_scan` of the
    maps compiled for ~3 s at every new length n on the 2-core machine).

    Arguments:
        measured: (..., n) measured ranges in time order, m, NaN where missing.
    Returns:
        (..., n) bool: c for each step (false wherever the measurement is missing).
    """
    measured = jnp.asarray(measured)
    valid = jnp.isfinite(measured)
    n = measured.shape[-1]
    index = jnp.arange(n)
    last_valid = jax.lax.cummax(jnp.where(valid, index, -1), axis=measured.ndim - 1)
    previous_index = jnp.concatenate(
        [jnp.full(measured.shape[:-1] + (1,), -1, last_valid.dtype), last_valid[..., :-1]], -1
    )
    has_previous = previous_index >= 0
    previous = jnp.take_along_axis(measured, jnp.maximum(previous_index, 0), axis=-1)
    safe_measured = jnp.where(valid, measured, 0.0)
    safe_previous = jnp.where(has_previous, previous, 0.0)
    toggle = jnp.zeros_like(valid)
    if difference_assumption:
        toggle = valid & has_previous & (jnp.abs(safe_measured - safe_previous) > delta_max)
    reset = jnp.zeros_like(valid)
    if range_assumption:
        reset = valid & (safe_measured > r_max)
    axis = measured.ndim - 1
    # Toggles counted up to each step; at a reset step the count restarts (its toggle, if
    # any, is overridden by the reset).
    counted = jnp.cumsum((toggle & ~reset).astype(jnp.int32), axis=axis)
    last_reset = jax.lax.cummax(jnp.where(reset, index, -1), axis=axis)
    at_reset = jnp.take_along_axis(counted, jnp.maximum(last_reset, 0), axis=-1)
    since_reset = counted - jnp.where(last_reset >= 0, at_reset, 0)
    return (since_reset % 2 == 1) & valid


def gather_inputs(
    update_steps: Int[Array, " K"],
    active: Bool[Array, " K"],
    origins: Float[Array, "n 3"],
    directions: Float[Array, "n 3"],
    measured: Float[Array, " n"],
    is_target: Bool[Array, " n"],
    in_view: Bool[Array, " n"],
    n_scans: int,
) -> UpdateInputs:
    """The inputs of u(ii) for each update step ii (eq. 4.23), gathered outside the scan.

    Arguments:
        update_steps: (K,) the update steps ii (padding entries have `active` false).
        origins, directions: (n,3) per-step rays in {F}.
        measured: (n,) measured ranges, m (NaN where missing).
        is_target: (n,) the flags c of `identify`.
        in_view: (n,) field-of-view mask.
    Returns:
        UpdateInputs with a leading axis K.
    """
    offsets = jnp.array([0, 1, n_scans, n_scans + 1], dtype=update_steps.dtype)
    index = update_steps[:, None] - offsets
    exists = index >= 0
    safe_index = jnp.maximum(index, 0)
    view = exists & in_view[safe_index]
    target = view & is_target[safe_index]
    return UpdateInputs(
        step=update_steps,
        active=active,
        origins=origins[safe_index],
        directions=directions[safe_index],
        measured=jnp.where(target, measured[safe_index], jnp.nan),
        in_view=view,
    )


def edge_flags(
    is_target: Bool[Array, " n"],
    in_view: Bool[Array, " n"],
    returned: Bool[Array, " n"] | None,
    offset: int,
    steps: Int[Array, " K"] | None = None,
) -> Bool[Array, " K"]:
    """Per step k of `steps` (K,; None: every step, K = n): whether the scan crosses the
    target's silhouette between k and k + `offset`: k is a step (in [0, n)) on the target and
    k + offset a step in view, returned a range (`returned`; None: every step counts as
    returned) and not the target."""
    n = is_target.shape[0]
    steps = jnp.arange(n) if steps is None else steps
    neighbour = steps + offset
    safe = jnp.clip(neighbour, 0, n - 1)
    exists = (steps >= 0) & (steps < n) & (neighbour >= 0) & (neighbour < n)
    flags = exists & is_target[jnp.clip(steps, 0, n - 1)] & in_view[safe] & ~is_target[safe]
    if returned is not None:
        flags = flags & returned[safe]
    return flags


def edge_run_place(flags: Bool[Array, " n"]) -> Int[Array, " n"]:
    """Per step k (n,): its 1-based place in the run of consecutive flagged steps that ends
    at k, 1 where k is not flagged. Reads steps up to k only (`jax.lax.cummax`)."""
    steps = jnp.arange(flags.shape[0])
    previous = jnp.concatenate([jnp.zeros(1, bool), flags[:-1]])
    last_start = jax.lax.cummax(jnp.where(flags & ~previous, steps, -1))
    return jnp.where(flags, steps - last_start + 1, 1).astype(jnp.int32)


def _run_factor(place: Float[Array, "*n"]) -> Float[Array, "*n"]:
    """sqrt(k (k + 1)) of the k-th edge of a run (`edge_run_place`): the sigma factor that
    gives it the weight 1 / (k (k + 1)), a run's weights summing to at most 1 (data, not
    differentiated)."""
    return jax.lax.stop_gradient(jnp.sqrt(place * (place + 1.0)))


def edge_rays(
    update_steps: Int[Array, " K"],
    active: Bool[Array, " K"],
    origins: Float[Array, "n 3"],
    directions: Float[Array, "n 3"],
    is_target: Bool[Array, " n"],
    in_view: Bool[Array, " n"],
    returned: Bool[Array, " n"] | None = None,
    line_step: int = 0,
) -> EdgeRays:
    """The *edge rays* of each update ray ii (axis K; update rays are on the target): the
    mid-rays between ii and its neighbours ii-1 and ii+1 where that neighbour is in view,
    returned a range (`returned`, (n,): a finite measurement; None: every step counts as
    returned) and is not the target (the scan line crosses the target's silhouette between
    them, `edge_flags`). The edge after ii becomes known at step ii+1 (`EdgeRays.known_at`).

    `line_step` > 0 (the scanner's n_scans) adds a third, *across-line* edge: the mid-ray
    between ii and ii - line_step, the same mirror step one revolution earlier, on the
    previous scan line of the pan (known at once: it is in the past). The scan lines run
    along the scan plane, so the in-line edges only find the parts of the outline that the
    lines cross; an outline parallel to the lines (a head-on cube's top and bottom edges
    under a horizontal scan plane) is crossed only between lines. 0 (default): two edges.
    With it, `EdgeRays.run_scale` also counts the in-line edges' runs across revolutions (the
    same pair of mirror steps an edge revolution after revolution: one error, below).

    A neighbour without a return is no evidence of a silhouette: a face seen near edge-on
    returns nothing (drop-outs at grazing incidence), so the target may go on past it.
    Counted as a crossing, such neighbours put the silhouette on the visible face's edge and
    shrank the cube: measured on independently written bags (benchmarks/bench_replay.py),
    one face seen, the side faces grazing, noise-free: size -5.6 %, 4.1 mm with them,
    -0.002 %, 0.07 mm without (the cost: no silhouettes against a background out of
    range)."""
    if not (isinstance(line_step, int) and line_step >= 0):
        raise ValueError(f"edge_rays: line_step = {line_step!r}: must be an int >= 0")
    n = origins.shape[0]
    index = jnp.clip(update_steps, 0, n - 1)

    def edge(offset):
        neighbour = update_steps + offset
        safe = jnp.clip(neighbour, 0, n - 1)
        present = active & edge_flags(is_target, in_view, returned, offset, update_steps)
        mid_direction = directions[index] + directions[safe]
        mid_direction = mid_direction / jnp.linalg.norm(mid_direction, axis=-1, keepdims=True)
        gaps = jax.lax.stop_gradient(
            (origins[safe] - origins[index], directions[safe] - directions[index])
        )
        return present, 0.5 * (origins[index] + origins[safe]), mid_direction, neighbour, gaps

    found = [edge(-1), edge(1)] + ([edge(-line_step)] if line_step > 0 else [])
    scales = [jnp.ones(update_steps.shape, directions.dtype)] * 2
    run_scales = list(scales)
    if line_step > 0:
        # Across the revolutions: with a still target and an outline edge across the scan
        # lines, the same pair of mirror steps straddles it revolution after revolution
        # (the beam grid is fixed), and its mid-ray's place in the gap is one error: the
        # k-th revolution of a run in which the pair is an edge weighs 1 / (k (k + 1)), as
        # the across-line runs below.
        run_scales = []
        revolutions = -(-n // line_step)
        for offset in (-1, 1):
            flags = edge_flags(is_target, in_view, returned, offset)
            flags = jnp.concatenate([flags, jnp.zeros(revolutions * line_step - n, bool)])
            by_revolution = flags.reshape(revolutions, line_step)
            place = jax.vmap(edge_run_place, in_axes=1, out_axes=1)(by_revolution)
            place = place.reshape(-1)[:n][index].astype(directions.dtype)
            run_scales.append(_run_factor(place))
    if line_step > 0:
        # Chord |d_ii - d_prev| over the mirror step's chord 2 sin(pi / n_scans): the gap's
        # angle over one step's (data, not differentiated).
        previous = directions[jnp.clip(update_steps - line_step, 0, n - 1)]
        chord = jnp.linalg.norm(directions[index] - previous, axis=-1)
        step_chord = 2.0 * math.sin(math.pi / line_step)
        # Along a scan line, the rays next to an outline nearly parallel to the lines share
        # one crossing (the line's offset from the outline), so their errors are one error:
        # the k-th edge of a run of consecutive ones weighs 1 / (k (k + 1)), a run's weights
        # summing to at most 1 whatever its length, from the steps so far.
        # The run needs every step's flag (all n), the presence only the update rays'.
        across = edge_flags(is_target, in_view, returned, -line_step)
        place = edge_run_place(across)[index].astype(directions.dtype)
        run_scale = _run_factor(place)
        scales.append(jax.lax.stop_gradient(jnp.maximum(1.0, chord / step_chord)) * run_scale)
        run_scales.append(run_scale)
    return EdgeRays(
        present=jnp.stack([e[0] for e in found], axis=1),
        origins=jnp.stack([e[1] for e in found], axis=1),
        directions=jnp.stack([e[2] for e in found], axis=1),
        known_at=jnp.stack([e[3] for e in found], axis=1).astype(jnp.int32),
        sigma_scale=jnp.stack(scales, axis=1),
        run_scale=jnp.stack(run_scales, axis=1),
        origin_gaps=jnp.stack([e[4][0] for e in found], axis=1),
        direction_gaps=jnp.stack([e[4][1] for e in found], axis=1),
    )


def window_source(
    update_steps: Int[Array, " K"],
    active: Bool[Array, " K"],
    origins: Float[Array, "n 3"],
    directions: Float[Array, "n 3"],
    measured: Float[Array, " n"],
    is_target: Bool[Array, " n"],
    in_view: Bool[Array, " n"],
    window_size: int,
) -> Window:
    """The rays of every update step of a run (axis K), with `window_size` absent entries in
    front so that `with_window` can slice the window of any update.

    Each entry also carries its two edge rays (`edge_rays`): the edge after ii becomes
    known at step ii+1 (`Window.edge_known_at`).
    """
    n = origins.shape[0]
    dtype = origins.dtype
    index = jnp.clip(update_steps, 0, n - 1)
    edges = edge_rays(
        update_steps, active, origins, directions, is_target, in_view, jnp.isfinite(measured)
    )
    pad = window_size

    def padded(values, fill):
        block = jnp.full((pad,) + values.shape[1:], fill, values.dtype)
        return jnp.concatenate([block, values], axis=0)

    return Window(
        steps=padded(jnp.where(active, update_steps, -1).astype(jnp.int32), -1),
        origins=padded(origins[index], 0.0),
        directions=padded(directions[index], 0.0),
        measured=padded(jnp.where(active, measured[index], jnp.nan).astype(dtype), jnp.nan),
        edge_present=padded(edges.present, False),
        edge_origins=padded(edges.origins, 0.0),
        edge_directions=padded(edges.directions, 0.0),
        edge_known_at=padded(edges.known_at, -1),
    )


def with_window(inputs: UpdateInputs, padded: Window, index, window_size: int) -> UpdateInputs:
    """`inputs` of update `index` with its window: update rays index, index-1, ...,
    index-window_size+1 of `padded` (from `window_source`), newest first."""

    def recent(values):
        block = jax.lax.dynamic_slice_in_dim(values, index + 1, window_size, axis=0)
        return jnp.flip(block, axis=0)

    window = jax.tree.map(recent, padded)
    return dataclasses.replace(inputs, window=window)


def predict_ranges(
    pose: Float[Array, "4 4"],
    size: Float[Array, ""],
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    target: Mesh,
) -> Float[Array, "*rays"]:
    """Ranges of rays to the target mesh scaled by `size` and placed at `pose` (NaN: miss).

    `pose`/`size` may carry the rays' leading axes (one estimate per ray).
    """
    return predict_hits(pose, size, origins, directions, target)[0]


def predict_hits(
    pose: Float[Array, "4 4"],
    size: Float[Array, ""],
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    target: Mesh,
) -> tuple[Float[Array, "*rays"], Float[Array, "*rays"]]:
    """`predict_ranges` and the predicted incidence angles (rad; NaN: miss)."""
    rotation = pose[..., :3, :3]
    position = pose[..., :3, 3]
    # Rays into {B}: ranges and incidence are invariant under the rigid transform.
    origins_body = jnp.einsum("...ji,...j->...i", rotation, origins - position)
    directions_body = jnp.einsum("...ji,...j->...i", rotation, directions)
    size = jnp.broadcast_to(size, origins.shape[:-1])

    def cast_one(origin, direction, scale):
        hits = raycast(origin, direction, scale * target.vertices, target.triangles)
        return hits.range, hits.incidence

    ranges, incidence = jax.vmap(cast_one)(
        origins_body.reshape(-1, 3), directions_body.reshape(-1, 3), size.reshape(-1)
    )
    shape = origins.shape[:-1]
    return ranges.reshape(shape), incidence.reshape(shape)


def compensate_bias(
    measured: Float[Array, "*rays"], incidence: Float[Array, "*rays"], model: NoiseModel
) -> Float[Array, "*rays"]:
    """The range r whose mean measurement r + mu(r, theta) (eq. 5.1/5.2) is the measured one.

    theta is the *predicted* incidence of the same ray (the measurement carries none); where
    the prediction misses (theta NaN) the range is left as measured, since mu depends
    strongly on theta (-18 mm head-on, +7 mm at 1 rad for table 5.1 at 0.5 m).

    mu is a function of the true range, which the measurement is not: `measured - mu(measured)`
    is off by about -mu' mu (table 5.1 head-on at 0.5 m: mu = -18.4 mm, dmu/dr = 0.024, so
    0.45 mm too long; 0.5 mm at 75 deg), a bias of every plane the observers fit. So r is
    solved by fixed-point iteration r <- measured - mu(r) from r = measured: it contracts by
    |dmu/dr| (0.02-0.2 for table 5.1 over 0.3-1 m), and `_BIAS_ITERATIONS` steps leave
    < 1e-3 mm there (0-75 deg; the first step alone is the value before 2026-12-25).
    Differentiable (a few polynomial evaluations). Measured against that first step, the
    default (recursive) observer, medians of 4 noise keys: GOALS.md's 1-face size row
    0.379 -> 0.084 % (every key better), 1-face position 0.83 -> 0.77 mm, 2-face pose-size row
    0.192 / 0.398 / 0.621 -> 0.211 deg / 0.375 mm / 0.617 %; the 3-face pose-size row's
    orientation 0.069 -> 0.102 deg (every key worse; position 0.100 -> 0.083 mm, size 0.036
    -> 0.057 %); the default scene (walk on, 16 keys) median final 0.246 -> 0.266 deg
    (paired differences centred on +0.01), size -0.06 -> -0.08 %, runs above 1 deg after
    2 s 3 -> 2; bench_replay's 20 bags (their writer applies mu at the true range) medians
    0.339 -> 0.339 deg, 0.29 -> 0.32 mm, 0.15 -> 0.17 %, the nearest one-face bag (case11,
    0.39 m) 0.12 -> 0.52 mm. On that bag's own ranges (the writer's rays, noise redrawn) the
    compensated ranges' mean error on the cube is 0.61 mm with the first step alone and
    0.06 mm (standard error 0.03) with the iteration (case03: 0.27 / 0.03 mm): the ranges are
    now right, and the 3-face and replay results say another bias of about that size remains
    in the observer, which the naive step used to offset.
    """
    known = jnp.isfinite(measured) & jnp.isfinite(incidence)
    safe_measured = jnp.where(known, measured, 0.0)
    safe_incidence = jnp.where(known, incidence, 0.0)
    corrected = safe_measured
    for _ in range(_BIAS_ITERATIONS):
        corrected = safe_measured - noise_lib.mean(model, corrected, safe_incidence)
    return jnp.where(known, corrected, measured)


_BIAS_ITERATIONS = 4
"""Fixed-point steps of `compensate_bias` (each multiplies the error by |dmu/dr|)."""


def step(
    state: ObserverState, inputs: UpdateInputs, config: ObserverConfig, gains: Gains
) -> ObserverState:
    """One update step ii of Algorithm 1 (lines 13-18): X[ii+1] from X[state.step].

    Propagates the estimate to ii and applies the variant's `update` (`variant_module`; the
    thesis's, `thesis.update`, predicts the four ranges of u(ii) and applies
    `thesis.update_state` to the estimate propagated one more step). An inactive (padding)
    input returns `state`.
    """
    return step_with_estimate(state, inputs, config, gains)[0]


def step_with_estimate(
    state: ObserverState, inputs: UpdateInputs, config: ObserverConfig, gains: Gains
) -> tuple[ObserverState, ObserverState]:
    """`step`, also returning the estimate X[ii] it predicted with (before the update)."""
    step, active = block_step(inputs)
    at_step = estimate(state, step, config)
    new_state = _variant_module(config.variant).update(state, at_step, inputs, config, gains)
    new_state = jax.tree.map(lambda new, old: jnp.where(active, new, old), new_state, state)
    return new_state, at_step
