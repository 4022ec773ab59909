"""The thesis observer (section 4.1.5, Algorithm 1): estimate, separate, update.

The observer estimates the target's pose S (in {F}), body-frame twist T and wrench W, and its
size s, from the ranges of a scanning rangefinder. Every function here is pure, `jit`- and
`vmap`-able; the caller decides on `jit`.

How Algorithm 1 maps onto these functions:

- `identify` is Algorithm 3. It reads only *measured* ranges, so the flag c of every step is
  known before the observer runs; it is computed once for the whole sequence with an
  associative scan, not inside the observer's loop.
- `gather_inputs` builds, for each step that updates (c true), the four inputs of
  u(ii) = {ii, ii-1, ii-n_scans, ii-1-n_scans} (eq. 4.23): ray origins, directions and measured
  ranges, masked where an index is negative, out of view or not identified as the target.
  They are the `xs` of the observer's `lax.scan` and need no buffer in its carry.
- `step` is one pass of lines 13-18 for an update step ii: propagate the estimate to ii
  (`estimate`), predict the four ranges, then X[ii+1] = update(estimate(X[ii]), ...).
  Steps without an update only propagate the estimate, and since `estimate` integrates
  eq. 4.8-4.10 over any number of steps in closed form, the scan visits update steps only.
- Predicted ranges are by default recomputed against the *current* estimate X[ii] for all four
  rays (`predictions="current"`). The draft's own variant, predictions made when each ray was
  measured (`predictions="stored"`), keeps a short history of the estimates after the last
  updates in the carry and predicts each ray against the estimate that was current at its
  step. The two behave differently (THESIS-NOTES, "Design guidance").

Update rules (variant "thesis"), with the decisions of THESIS-NOTES:

- Orientation (eq. 4.24-4.31): the first three present indices of u(ii) (in the order ii,
  ii-1, ii-n, ii-1-n) give three points per set; their plane normals are unit and unsigned
  (psi is folded into [0, pi/2]); r_update = sign(pi/4 - psi) (n_pred x n_meas) in {F}, of
  magnitude sin(psi). Screw: R <- exp(R_gain r_update^) R (the gain scales the rotation vector).
  Twist/wrench: omega/alpha += gain * R^T r_update (rotated into {B}).
- Position (eq. 4.32-4.36), as printed: p_update = diag(1/|p1-p0|, 1/|p2-p1|, 1/|p3-p2|)
  (mean measured point - mean predicted point), with p0 the sensor position and
  p_i = p0 + mu_r d. A zero scale distance (the pan turnaround, where eq. 4.4 repeats the end
  pose) gives a zero scale for that axis instead of a division by zero. Screw: p += p_gain
  p_update; twist/wrench: v/a += gain * R^T p_update (body frame, like omega and alpha).
- Size (eq. 4.37-4.39): different patterns of present indices: s_update = sign_37 *
  p_update . d(ii); the same pattern: s_update = sign_38 * (mean measured range - mean
  predicted range). As printed both signs are +1, and a positive s_gain then grows the cube
  when the surface is measured farther than predicted, the wrong direction. Default
  `size_signs=(+1, -1)`: eq. 4.37 as printed, eq. 4.38 flipped, the combination the reference
  implementation found to converge (THESIS-NOTES).

Gradients: every division and normalisation of a possibly missing quantity uses the
double-`where` pattern, so `jax.grad` of a loss with respect to `Gains` is finite.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxscan import noise as noise_lib
from jaxscan.kinematics import RigidState
from jaxscan.lie import se3_exp, small_matmul, so3_exp
from jaxscan.mesh import Mesh
from jaxscan.noise import NoiseModel
from jaxscan.raycast import is_convex, raycast, soft_hits

# Norms at or below this count as zero (`_safe_norm`); public for the batch-last copy of
# the update (`jaxscan.lanes`), which must use the same threshold.
EPS = 1e-12
_EPS = EPS  # the name this module's own code uses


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
        size_signs: the signs applied to eq. 4.37 and eq. 4.38 (see module doc).
        variant: the update rules. "thesis" is section 4.1.5.3 with the fixes above (this
            module); "robust" (`jaxscan.robust`), "gauss_newton" (`jaxscan.gauss_newton`),
            "ekf" (`jaxscan.ekf`) and "recursive" (`jaxscan.recursive`) are the observers
            beyond the thesis, each in its own module.
        window_size: how many of the most recent target rays (update steps, newest first) each
            update sees in `UpdateInputs.window`; 0: none (the thesis uses u(ii) only).
        options: the variant's own options (`robust.RobustOptions`,
            `gauss_newton.GaussNewtonOptions`, `ekf.EKFOptions`); None: that variant's defaults.
        bias_model: when given, measured ranges are corrected by its mean mu(r, theta) at the
            predicted incidence before the update (`compensate_bias`); None: the thesis.
        min_size: a floor on the estimated size (m); None: none (the thesis, whose size can
            be driven negative by strong gains).
        relaxation_temperature: None (default): the exact update. A number T > 0: the smooth
            relaxation of the thesis update for gradient-based tuning (`update`; T rad for
            the angle switches, T * size metres for the soft silhouette); variant "thesis",
            predictions "current" and a convex target only.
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
    """The module implementing a non-thesis variant, e.g. `jaxscan.robust` for "robust"
    (imported lazily: the variants import this one)."""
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
        present: (...,2) whether the scan line leaves the target between the update ray and
            the previous (column 0) / next (column 1) mirror step.
        origins, directions: (...,2,3) the mid-rays between them, in {F} (m, unit).
        known_at: (...,2) the step at which each edge is known (the neighbour's step).
    """

    present: Bool[Array, "*batch 2"]
    origins: Float[Array, "*batch 2 3"]
    directions: Float[Array, "*batch 2 3"]
    known_at: Int[Array, "*batch 2"]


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


def edge_rays(
    update_steps: Int[Array, " K"],
    active: Bool[Array, " K"],
    origins: Float[Array, "n 3"],
    directions: Float[Array, "n 3"],
    is_target: Bool[Array, " n"],
    in_view: Bool[Array, " n"],
) -> EdgeRays:
    """The *edge rays* of each update ray ii (axis K): the mid-rays between ii and its
    neighbours ii-1 and ii+1 where that neighbour is in view and not the target (the scan
    line crosses the target's silhouette between them). The edge after ii becomes known at
    step ii+1 (`EdgeRays.known_at`)."""
    n = origins.shape[0]
    index = jnp.clip(update_steps, 0, n - 1)

    def edge(offset):
        neighbour = update_steps + offset
        exists = (neighbour >= 0) & (neighbour < n)
        safe = jnp.clip(neighbour, 0, n - 1)
        present = active & exists & in_view[safe] & ~is_target[safe]
        mid_direction = directions[index] + directions[safe]
        mid_direction = mid_direction / jnp.linalg.norm(mid_direction, axis=-1, keepdims=True)
        return present, 0.5 * (origins[index] + origins[safe]), mid_direction, neighbour

    before, after = edge(-1), edge(1)
    return EdgeRays(
        present=jnp.stack([before[0], after[0]], axis=1),
        origins=jnp.stack([before[1], after[1]], axis=1),
        directions=jnp.stack([before[2], after[2]], axis=1),
        known_at=jnp.stack([before[3], after[3]], axis=1).astype(jnp.int32),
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
    edges = edge_rays(update_steps, active, origins, directions, is_target, in_view)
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


def _safe_norm(x: Array, axis: int = -1) -> Array:
    squared = jnp.sum(x * x, axis=axis)
    positive = squared > _EPS**2
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def _safe_normalize(x: Array) -> Array:
    norm = _safe_norm(x)
    positive = norm > 0
    return x * jnp.where(positive, 1.0 / jnp.where(positive, norm, 1.0), 0.0)[..., None]


def _safe_mean(values: Array, mask: Array, axis: int = 0) -> Array:
    """Mean of `values` over `mask` along `axis` (0 where the mask is empty)."""
    weights = mask.astype(values.dtype)
    if values.ndim > mask.ndim:
        weights = weights[..., None]
    count = jnp.sum(weights, axis=axis)
    safe = jnp.where(weights > 0, values, 0.0)
    return jnp.sum(safe, axis=axis) / jnp.maximum(count, 1.0)


def _first_three(points: Float[Array, "4 3"], present: Bool[Array, "4"]) -> Float[Array, "3 3"]:
    """The first three present points of u(ii) in the order ii, ii-1, ii-n, ii-1-n."""
    rank = jnp.cumsum(present) - 1
    select = present[None, :] & (rank[None, :] == jnp.arange(3)[:, None])
    safe_points = jnp.where(present[:, None], points, 0.0)
    return select.astype(points.dtype) @ safe_points


def _plane_normal(points: Float[Array, "4 3"], present: Bool[Array, "4"]) -> Float[Array, "3"]:
    """Unit normal of the plane through the first three present points (eq. 4.25)."""
    p1, p2, p3 = _first_three(points, present)
    return _safe_normalize(jnp.cross(p2 - p1, p3 - p1))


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


def predict_soft_hits(
    pose: Float[Array, "4 4"],
    size: Float[Array, ""],
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    target: Mesh,
    temperature: float,
):
    """`raycast.SoftHits` (presence in [0, 1], signed distance to the silhouette and smooth
    near range, each (*rays)) of rays against the convex target mesh scaled by `size` at
    `pose` (one estimate for all rays): the soft band reaches temperature * |size| metres
    either side of the silhouette. Used by the relaxed `update`."""
    rotation = pose[:3, :3]
    position = pose[:3, 3]
    origins_body = (origins - position) @ rotation
    directions_body = directions @ rotation
    return soft_hits(
        origins_body,
        directions_body,
        size * target.vertices,
        target.triangles,
        temperature * jnp.abs(size),
    )


def update(
    propagated: RigidState,
    size: Float[Array, ""],
    inputs: UpdateInputs,
    predicted: Float[Array, "4"],
    config: ObserverConfig,
    gains: Gains,
) -> tuple[RigidState, Float[Array, ""]]:
    """Algorithm 1 line 18 (`updatestate`): correct the propagated estimate X[ii+1].

    Arguments:
        propagated: the estimate after `estimate`, X[ii+1] before correction.
        size: its size.
        inputs: the u(ii) inputs (measured ranges NaN where not the target).
        predicted: (4,) predicted ranges for the four rays, NaN where the estimate is missed.
    Returns:
        The corrected (RigidState, size).

    With `config.relaxation_temperature` set, the smooth relaxation `_update_relaxed` runs
    instead (for gradient-based tuning); None (the default) is the exact rule below.
    """
    if config.relaxation_temperature is not None:
        return _update_relaxed(propagated, size, inputs, predicted, config, gains)
    # Gains follow the estimate's precision (a float64 gain must not promote a float32 carry).
    gains = jax.tree.map(lambda gain: jnp.asarray(gain, propagated.S.dtype), gains)
    measured_present = jnp.isfinite(inputs.measured)
    predicted_present = jnp.isfinite(predicted)
    measured = jnp.where(measured_present, inputs.measured, 0.0)
    prediction = jnp.where(predicted_present, predicted, 0.0)
    measured_points = inputs.origins + inputs.directions * measured[:, None]
    predicted_points = inputs.origins + inputs.directions * prediction[:, None]
    n_measured = jnp.sum(measured_present)
    n_predicted = jnp.sum(predicted_present)
    dtype = propagated.S.dtype

    # Orientation, eq. 4.25-4.28.
    normal_predicted = _plane_normal(predicted_points, predicted_present)
    normal_measured = _plane_normal(measured_points, measured_present)
    cosine = jnp.dot(normal_predicted, normal_measured)
    # Normals are unsigned: fold psi into [0, pi/2].
    normal_measured = jnp.where(cosine < 0, -normal_measured, normal_measured)
    axis = jnp.cross(normal_predicted, normal_measured)
    psi = jnp.arctan2(_safe_norm(axis), jnp.abs(cosine))
    if config.quarter_pi_rule:
        axis = jnp.where(psi <= jnp.pi / 4, 1.0, -1.0).astype(dtype) * axis
    orientation_ok = (n_measured >= 3) & (n_predicted >= 3)
    r_update = jnp.where(orientation_ok, axis, 0.0)

    # Position, eq. 4.32-4.33.
    mean_measured_point = _safe_mean(measured_points, measured_present)
    mean_predicted_point = _safe_mean(predicted_points, predicted_present)
    all_ranges = jnp.concatenate([measured, prediction])
    all_present = jnp.concatenate([measured_present, predicted_present])
    mean_range = _safe_mean(all_ranges, all_present)
    sensor = inputs.origins[0]
    p0 = sensor
    p1 = sensor + mean_range * inputs.directions[0]
    p2 = sensor + mean_range * inputs.directions[1]
    p3 = sensor + mean_range * inputs.directions[3]
    spacing = jnp.stack([_safe_norm(p1 - p0), _safe_norm(p2 - p1), _safe_norm(p3 - p2)])
    # A zero spacing (pan turnaround) scales that axis by 0 instead of dividing by zero.
    nonzero = spacing > 1e-9
    scale = jnp.where(nonzero, 1.0 / jnp.where(nonzero, spacing, 1.0), 0.0)
    position_ok = (
        (n_measured >= 1)
        & (n_predicted >= 1)
        & inputs.in_view[0]
        & inputs.in_view[1]
        & inputs.in_view[3]
    )
    p_update = jnp.where(position_ok, scale * (mean_measured_point - mean_predicted_point), 0.0)

    # Size, eq. 4.37-4.39.
    same_pattern = jnp.all(measured_present == predicted_present)
    mean_measured_range = _safe_mean(measured, measured_present)
    mean_predicted_range = _safe_mean(prediction, predicted_present)
    sign_37, sign_38 = config.size_signs
    size_update = jnp.where(
        same_pattern,
        sign_38 * (mean_measured_range - mean_predicted_range),
        sign_37 * jnp.dot(p_update, inputs.directions[0]),
    )
    size_ok = (n_measured >= 1) & (n_predicted >= 1)
    size_update = jnp.where(size_ok, size_update, 0.0)
    return _correct(propagated, size, r_update, p_update, size_update, config, gains)


def _correct(propagated, size, r_update, p_update, size_update, config, gains):
    """Apply the update vectors of `update` with the gains (eq. 4.29-4.31, 4.34-4.36, 4.39)."""
    rotation = propagated.S[:3, :3]
    position = propagated.S[:3, 3]
    new_rotation = so3_exp(gains.R * r_update) @ rotation
    new_position = position + gains.p * p_update
    pose = propagated.S.at[:3, :3].set(new_rotation).at[:3, 3].set(new_position)
    r_body = rotation.T @ r_update
    p_body = rotation.T @ p_update
    twist = propagated.T + jnp.concatenate([gains.omega * r_body, gains.v * p_body])
    wrench = propagated.W + jnp.concatenate([gains.alpha * r_body, gains.a * p_body])
    new_size = size + gains.s * size_update
    if config.min_size is not None:
        new_size = jnp.maximum(new_size, config.min_size)
    return RigidState(S=pose, T=twist, W=wrench), new_size


# The 16 presence patterns of the four predicted rays of u(ii) (row b: ray i present where
# bit 3 - i of b is set), and which of the four triples (0,1,2), (0,1,3), (0,2,3), (1,2,3)
# gives each pattern's plane (the first three present), -1 for fewer than three.
_PATTERNS = tuple(tuple(bool((b >> (3 - i)) & 1) for i in range(4)) for b in range(16))
_TRIPLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))
_PATTERN_TRIPLE = tuple(
    _TRIPLES.index(tuple(i for i in range(4) if pattern[i])[:3]) if sum(pattern) >= 3 else -1
    for pattern in _PATTERNS
)


def _update_relaxed(
    propagated: RigidState,
    size: Float[Array, ""],
    inputs: UpdateInputs,
    predicted: Float[Array, "4"],
    config: ObserverConfig,
    gains: Gains,
) -> tuple[RigidState, Float[Array, ""]]:
    """The smooth relaxation of `update` at temperature T = `config.relaxation_temperature`.

    The exact rule has zero or undefined gradients wherever a discrete choice depends on the
    estimate (hence on the gains). The relaxation replaces each by a smooth stand-in that
    tends to it as T -> 0:

    - Hit/miss of the four predicted rays: each ray's soft presence w_i in [0, 1]
      (`predict_soft_hits`: a smooth step of the ray's signed distance to the estimate's
      silhouette, from the triangles' barycentric margins, over a band of T * size metres
      on either side; exactly 0 or 1 outside the band). A missed ray's predicted range is
      the smooth `near_range` past the silhouette; a hit keeps its exact range `predicted`.
    - Everything that depends on which predicted rays are present (the first three giving
      the plane, the counts gating each rule, the means, the size rule's same-pattern
      switch between eq. 4.38 and 4.37) is averaged over the 16 presence patterns, each
      ray present independently with probability w_i: r_update, p_update and s_update are
      the expectations of the exact rule's under that distribution. Measured presence is
      data and stays exact.
    - The fold of the unsigned normals, sign(cos psi), becomes tanh(cos psi / T), and the
      pi/4 switch of eq. 4.27, sign(pi/4 - psi), becomes tanh((pi/4 - psi) / T) (T rad).

    Left exact: the nearest-triangle choice of a hit (the range is continuous across it),
    and object separation (Algorithm 3 reads measured ranges only, which the gains do not
    change). With T = None (the default) `update` runs the exact rule, bit for bit.

    `step_with_estimate` predicts against X[ii] and passes X[ii+1] = X[ii] propagated one
    step; the soft presence is computed against X[ii], recovered (to rounding) by undoing
    that step, S_ii = S exp(-dt (T - dt W)). The body is wrapped in `jax.checkpoint`: its
    (16-pattern) intermediates are recomputed in the backward pass instead of being stored
    for every update of the scan.
    """
    gains = jax.tree.map(lambda gain: jnp.asarray(gain, propagated.S.dtype), gains)
    temperature = config.relaxation_temperature

    @jax.checkpoint
    def vectors(propagated, size, inputs, predicted):
        dtype = propagated.S.dtype
        dt = config.dt
        pose = propagated.S @ se3_exp(-dt * (propagated.T - dt * propagated.W))
        soft = predict_soft_hits(
            pose, size, inputs.origins, inputs.directions, config.target, temperature
        )
        hit = jnp.isfinite(predicted)
        ranges = jnp.where(hit, jnp.where(hit, predicted, 0.0), soft.near_range)
        presence = soft.presence
        patterns = jnp.asarray(_PATTERNS)
        pattern_float = patterns.astype(dtype)
        probability = jnp.prod(jnp.where(patterns, presence, 1 - presence), axis=1)
        count = jnp.sum(pattern_float, axis=1)
        safe_count = jnp.maximum(count, 1.0)

        measured_present = jnp.isfinite(inputs.measured)
        measured = jnp.where(measured_present, inputs.measured, 0.0)
        measured_points = inputs.origins + inputs.directions * measured[:, None]
        predicted_points = inputs.origins + inputs.directions * ranges[:, None]
        n_measured = jnp.sum(measured_present)

        # Orientation: the predicted plane of each triple against the measured plane.
        corners = predicted_points[jnp.asarray(_TRIPLES)]
        normals = _safe_normalize(
            jnp.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        )
        normal_measured = _plane_normal(measured_points, measured_present)
        cosine = normals @ normal_measured
        cross = jnp.cross(normals, normal_measured)
        sine = _safe_norm(cross)
        # Double where: a missing plane (zero normal) gives atan2(0, 0), whose gradient is NaN.
        degenerate = (sine == 0) & (cosine == 0)
        psi = jnp.arctan2(sine, jnp.where(degenerate, 1.0, jnp.abs(cosine)))
        axis = jnp.tanh(cosine / temperature)[:, None] * cross
        if config.quarter_pi_rule:
            axis = jnp.tanh((jnp.pi / 4 - psi) / temperature)[:, None] * axis
        triple = jnp.asarray(_PATTERN_TRIPLE)
        triple_probability = jnp.stack(
            [jnp.sum(jnp.where(triple == t, probability, 0.0)) for t in range(len(_TRIPLES))]
        )
        r_update = jnp.where(n_measured >= 3, triple_probability @ axis, 0.0)

        # Position, per pattern b.
        mean_measured_point = _safe_mean(measured_points, measured_present)
        mean_predicted_point = (pattern_float @ predicted_points) / safe_count[:, None]
        mean_range = (jnp.sum(measured) + pattern_float @ ranges) / jnp.maximum(
            n_measured + count, 1.0
        )
        sensor = inputs.origins[0]
        p1 = sensor + mean_range[:, None] * inputs.directions[0]
        p2 = sensor + mean_range[:, None] * inputs.directions[1]
        p3 = sensor + mean_range[:, None] * inputs.directions[3]
        spacing = jnp.stack([_safe_norm(p1 - sensor), _safe_norm(p2 - p1), _safe_norm(p3 - p2)], 1)
        nonzero = spacing > 1e-9
        scale = jnp.where(nonzero, 1.0 / jnp.where(nonzero, spacing, 1.0), 0.0)
        view = inputs.in_view[0] & inputs.in_view[1] & inputs.in_view[3]
        position_ok = (n_measured >= 1) & (count >= 1) & view
        p_updates = jnp.where(
            position_ok[:, None], scale * (mean_measured_point - mean_predicted_point), 0.0
        )

        # Size, per pattern b.
        same_pattern = jnp.all(patterns == measured_present[None, :], axis=1)
        mean_measured_range = _safe_mean(measured, measured_present)
        mean_predicted_range = (pattern_float @ ranges) / safe_count
        sign_37, sign_38 = config.size_signs
        size_updates = jnp.where(
            same_pattern,
            sign_38 * (mean_measured_range - mean_predicted_range),
            sign_37 * (p_updates @ inputs.directions[0]),
        )
        size_updates = jnp.where((n_measured >= 1) & (count >= 1), size_updates, 0.0)
        return r_update, probability @ p_updates, probability @ size_updates

    r_update, p_update, size_update = vectors(propagated, size, inputs, predicted)
    return _correct(propagated, size, r_update, p_update, size_update, config, gains)


def compensate_bias(
    measured: Float[Array, "*rays"], incidence: Float[Array, "*rays"], model: NoiseModel
) -> Float[Array, "*rays"]:
    """Measured ranges less the noise model's mean bias mu(r, theta) (eq. 5.2).

    theta is the *predicted* incidence of the same ray (the measurement carries none); where
    the prediction misses (theta NaN) the range is left as measured, since mu depends
    strongly on theta (-18 mm head-on, +7 mm at 1 rad for table 5.1 at 0.5 m).
    """
    known = jnp.isfinite(measured) & jnp.isfinite(incidence)
    bias = noise_lib.mean(model, jnp.where(known, measured, 0.0), jnp.where(known, incidence, 0.0))
    return jnp.where(known, measured - bias, measured)


def _estimates_at(state: ObserverState, steps: Int[Array, "4"], config: ObserverConfig):
    """Pose and size of the estimate that was current at each of `steps` ("stored" mode)."""
    known = (state.history_step >= 0)[None, :] & (state.history_step[None, :] <= steps[:, None])
    # Newest entry not after the step; the oldest entry if the history is too short.
    newest = jnp.argmax(known, axis=1)
    oldest = jnp.sum(state.history_step >= 0) - 1
    slot = jnp.where(jnp.any(known, axis=1), newest, oldest)
    entry = RigidState(
        S=state.history_pose[slot], T=state.history_twist[slot], W=state.history_wrench[slot]
    )
    gap = jnp.maximum(steps - state.history_step[slot], 0)
    return propagate(entry, gap, config.dt).S, state.history_size[slot]


def step(
    state: ObserverState, inputs: UpdateInputs, config: ObserverConfig, gains: Gains
) -> ObserverState:
    """One update step ii of Algorithm 1 (lines 13-18): X[ii+1] from X[state.step].

    Propagates the estimate to ii, predicts the four ranges of u(ii), and applies `update` to
    the estimate propagated one more step. An inactive (padding) input returns `state`.
    """
    return step_with_estimate(state, inputs, config, gains)[0]


def step_with_estimate(
    state: ObserverState, inputs: UpdateInputs, config: ObserverConfig, gains: Gains
) -> tuple[ObserverState, ObserverState]:
    """`step`, also returning the estimate X[ii] it predicted with (before the update)."""
    step, active = block_step(inputs)
    at_step = estimate(state, step, config)
    if config.variant != "thesis":
        new_state = _variant_module(config.variant).update(state, at_step, inputs, config, gains)
        new_state = jax.tree.map(lambda new, old: jnp.where(active, new, old), new_state, state)
        return new_state, at_step
    if config.predictions == "current":
        predicted, incidence = predict_hits(
            at_step.estimate.S, at_step.size, inputs.origins, inputs.directions, config.target
        )
    else:
        u_steps = inputs.step - jnp.array([0, 1, config.n_scans, config.n_scans + 1])
        poses, sizes = _estimates_at(at_step, u_steps, config)
        predicted, incidence = predict_hits(
            poses, sizes, inputs.origins, inputs.directions, config.target
        )
    if config.bias_model is not None:
        inputs = eqx.tree_at(
            lambda i: i.measured,
            inputs,
            compensate_bias(inputs.measured, incidence, config.bias_model),
        )
    propagated = propagate(at_step.estimate, 1, config.dt)
    corrected, new_size = update(propagated, at_step.size, inputs, predicted, config, gains)
    new_step = inputs.step + 1
    new_state = eqx.tree_at(
        lambda s: (s.estimate, s.size, s.step), at_step, (corrected, new_size, new_step)
    )
    if config.predictions == "stored":
        new_state = eqx.tree_at(
            lambda s: (
                s.history_pose,
                s.history_twist,
                s.history_wrench,
                s.history_size,
                s.history_step,
            ),
            new_state,
            (
                _push(state.history_pose, corrected.S),
                _push(state.history_twist, corrected.T),
                _push(state.history_wrench, corrected.W),
                _push(state.history_size, new_size),
                _push(state.history_step, new_step),
            ),
        )
    new_state = jax.tree.map(lambda new, old: jnp.where(inputs.active, new, old), new_state, state)
    return new_state, at_step


def _push(history: Array, newest: Array) -> Array:
    return jnp.concatenate([newest[None].astype(history.dtype), history[:-1]], axis=0)
