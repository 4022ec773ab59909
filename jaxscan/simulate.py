"""Scenarios and the simulation: ground-truth rays for all steps at once, noise, then the
observer as one `lax.scan` over the update steps (Algorithm 1).

`simulate(scenario, gains)` runs one scenario; `simulate_batch` runs a batch of noise keys,
initial errors and/or gains against one ground-truth motion with `vmap` (the ground truth is
cast once and shared); `simulate_many` stacks different scenarios (different motions) and
`vmap`s everything.

The observer's scan visits only the steps whose measurement is identified as the target
(`observer.identify`), so its length is a static bound `max_updates`. Left as `None` it is
found by a first, cheap pass (cast, noise, identification) and rounded up to a multiple of 64,
so a few lengths are compiled; inside a user's `jit`/`grad` it must be given. A run whose
updates exceed it reports `update_overflow` rather than dropping them silently.

Errors are sampled at every update, just before (X[ii] against the truth at ii) and just after
it (X[ii+1] against the truth at ii+1), and at the end of the run: in between the estimate only
follows its own motion. The summary (final errors, time averages, settling times) is
accumulated in the scan's carry from these samples, so with `save="summary"` the observer's
memory does not grow with the number of steps.

The rays of a scenario depend only on its scanner, number of steps and dtype, and are
computed once (`_cached_rays`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from jaxscan import metrics
from jaxscan import noise as noise_lib
from jaxscan import observer as obs
from jaxscan import scanner as scanner_lib
from jaxscan.kinematics import RigidState
from jaxscan.lie import make_pose, so3_exp
from jaxscan.mesh import Mesh, Scene, cube
from jaxscan.raycast import cast_scene

SaveMode = Literal["full", "decimated", "summary"]


class InitialError(eqx.Module):
    """How the observer's initial estimate differs from the true initial state.

    Arguments:
        rotation: (3,) rotation vector in {F}, rad: R_est = exp(rotation^) R_true.
        position: (3,) m, p_est = p_true + position.
        size: relative size error, s_est = s_true (1 + size).
        twist: (6,) the estimate's initial body twist (omega, v), *absolute*: by default zero,
            the observer does not know the target's motion.
        wrench: (6,) the estimate's initial body wrench, absolute (default zero).
    """

    rotation: Float[Array, "3"] = eqx.field(default=(0.0, 0.0, 0.0), converter=jnp.asarray)
    position: Float[Array, "3"] = eqx.field(default=(0.0, 0.0, 0.0), converter=jnp.asarray)
    size: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    twist: Float[Array, "6"] = eqx.field(default=(0.0,) * 6, converter=jnp.asarray)
    wrench: Float[Array, "6"] = eqx.field(default=(0.0,) * 6, converter=jnp.asarray)


class Scenario(eqx.Module):
    """One simulated experiment.

    Arguments:
        scanner: the rangefinder and its pan (static).
        target: the true target mesh at unit size in {B}; the truth is it scaled by `true_size`.
        background: meshes in {F} (the enclosing room, ...).
        motion: the target's initial true state (S in {F}, body twist T, body wrench W):
            stationary (T = W = 0), constant twist (W = 0) or constant wrench.
        true_size: the target's size (scale of `target`), m.
        noise: the range-noise model, or None for ground-truth ranges.
        initial_error: the observer's initial estimate relative to the truth.
        key: PRNG key of the noise.
        n_steps: number of time steps (mirror positions) simulated (static).
        observer: the observer's configuration (its own target model, separation, ...).
        symmetry: (G,3,3) rotation group of the target for the orientation error.
    """

    scanner: scanner_lib.ScannerConfig = eqx.field(static=True)
    target: Mesh
    background: tuple[Mesh, ...]
    motion: RigidState
    true_size: Float[Array, ""]
    noise: noise_lib.NoiseModel | None
    initial_error: InitialError
    key: PRNGKeyArray
    n_steps: int = eqx.field(static=True)
    observer: obs.ObserverConfig
    symmetry: Float[Array, "G 3 3"]

    def __check_init__(self):
        if not (isinstance(self.n_steps, int) and self.n_steps >= 1):
            raise ValueError(f"Scenario.n_steps = {self.n_steps!r}: must be an int >= 1")
        if not math.isclose(self.observer.dt, self.scanner.dt, rel_tol=1e-12):
            raise ValueError(
                f"Scenario.observer.dt = {self.observer.dt!r} differs from scanner.dt = "
                f"{self.scanner.dt!r}: they must be equal"
            )
        if self.observer.n_scans != self.scanner.n_scans:
            raise ValueError(
                f"Scenario.observer.n_scans = {self.observer.n_scans!r} differs from "
                f"scanner.n_scans = {self.scanner.n_scans!r}: they must be equal"
            )

    @property
    def duration(self) -> float:
        """Simulated time, s."""
        return self.n_steps * self.scanner.dt


def default_scenario(
    *,
    noise: bool = True,
    duration: float = 5.0,
    rotation_error_deg: float = 20.0,
    size_error: float = 0.3,
    key: int = 0,
    variant: str = "robust",
) -> Scenario:
    """The built-in default: a stationary 0.1 m cube at 0.5 m, three faces visible, Hokuyo
    UBG-04LX scanner (pan +-12 deg about y, 1 s a sweep) and noise, the estimate 20 deg and
    +30% off, corrected in orientation and size through the screw (`default_gains(variant)`).

    `variant` picks the observer: "robust" (the default of `jaxscan simulate`, with its
    default window and the noise model's bias subtracted) or "thesis" (section 4.1.5.3, no
    window, no compensation); "gauss_newton", "ekf" and "recursive" (no window: it keeps
    per-face statistics, `jaxscan.recursive`) likewise with their defaults."""
    from jaxscan.mesh import thesis_scene

    scanner = scanner_lib.hokuyo_ubg04lx()
    scene = thesis_scene()
    noise_model = noise_lib.hokuyo_ubg04lx() if noise else None
    return Scenario(
        scanner=scanner,
        target=cube(1.0),
        background=tuple(scene.background),
        motion=RigidState(
            S=make_pose(three_faces_rotation(), jnp.array([0.5, 0.0, 0.0])),
            T=jnp.zeros(6),
            W=jnp.zeros(6),
        ),
        true_size=jnp.asarray(0.1),
        noise=noise_model,
        initial_error=InitialError(
            rotation=jnp.deg2rad(rotation_error_deg) * _unit((1.0, 2.0, 3.0)),
            size=size_error,
        ),
        key=jax.random.key(key),
        n_steps=int(round(duration / scanner.dt)),
        observer=obs.ObserverConfig(
            target=cube(1.0),
            dt=scanner.dt,
            n_scans=scanner.n_scans,
            variant=variant,
            window_size=obs.default_window_size(variant),
            bias_model=None if variant == "thesis" else noise_model,
        ),
        symmetry=metrics.cube_rotations(),
    )


def _unit(vector) -> Array:
    vector = jnp.asarray(vector, dtype=float)
    return vector / jnp.linalg.norm(vector)


def three_faces_rotation() -> Float[Array, "3 3"]:
    """A cube orientation showing three faces to a sensor on the -x side: the body diagonal
    (1,1,1) turned towards -x (35.26 deg about y then 45 deg about z)."""
    return so3_exp(jnp.array([0.0, 0.0, jnp.pi / 4])) @ so3_exp(
        jnp.array([0.0, -math.atan(1 / math.sqrt(2)), 0.0])
    )


def two_faces_rotation() -> Float[Array, "3 3"]:
    """A cube orientation showing two faces to a sensor on the -x side (45 deg about z)."""
    return so3_exp(jnp.array([0.0, 0.0, jnp.pi / 4]))


class GroundTruth(eqx.Module):
    """Per-step rays and true ranges, shared by every noise key and initial error.

    Arguments (n = n_steps):
        origins, directions: (n,3) rays in {F}.
        in_view: (n,) field-of-view mask.
        ranges: (n,) true ranges, m (NaN: out of view, miss or outside [r_min, r_max]).
        incidence: (n,) incidence angle, rad (NaN where no range).
        mesh: (n,) index of the mesh hit (0 the target, -1 none).
        target_pose: (n,4,4) the target's true pose in {F} at each step (NaN where unknown,
            e.g. a recording without ground truth).
    """

    origins: Float[Array, "n 3"]
    directions: Float[Array, "n 3"]
    in_view: Bool[Array, " n"]
    ranges: Float[Array, " n"]
    incidence: Float[Array, " n"]
    mesh: Int[Array, " n"]
    target_pose: Float[Array, "n 4 4"]


def scenario_rays(scenario: Scenario):
    """Every step's ray: origins (n,3) and unit directions (n,3) in {F}, in-view mask (n,)."""
    steps = jnp.arange(scenario.n_steps, dtype=jnp.int32)
    return scanner_lib.rays(scenario.scanner, steps, dtype=scenario.motion.S.dtype)


def ground_truth(scenario: Scenario, rays=None, steps=None) -> GroundTruth:
    """Cast every step's ray against the true scene (Algorithm 1 lines 6-10).

    `rays` (from `scenario_rays`) may be given: `simulate` computes them outside its `jit`,
    op by op, exactly as `jaxscan.io.recording_rays` rebuilds them from a recording, so that a
    replayed recording sees the same rays to the bit.

    `steps` (m,) int32 global steps, instead of all n (with `rays` None): the truth of a
    window of the run (`jaxscan.segmented`); steps outside [0, n) are out of view (no
    range), their pose is the motion's, extrapolated.
    """
    config = scenario.scanner
    if steps is None:
        steps = jnp.arange(scenario.n_steps, dtype=jnp.int32)
        origins, directions, in_view = scenario_rays(scenario) if rays is None else rays
    else:
        if rays is not None:
            raise ValueError("ground_truth: give rays or steps, not both")
        steps = jnp.asarray(steps, jnp.int32)
        origins, directions, in_view = scanner_lib.rays(
            config, steps, dtype=scenario.motion.S.dtype
        )
        in_view = in_view & (steps >= 0) & (steps < scenario.n_steps)
    true_pose = obs.propagate(scenario.motion, steps, config.dt).S
    target = Mesh(
        vertices=scenario.true_size * scenario.target.vertices,
        triangles=scenario.target.triangles,
        name=scenario.target.name,
    )
    hits = cast_scene(
        Scene(meshes=(target, *scenario.background)), origins, directions, target_pose=true_pose
    )
    valid = in_view & hits.hit & (hits.range >= config.r_min) & (hits.range <= config.r_max)
    return GroundTruth(
        origins=origins,
        directions=directions,
        in_view=in_view,
        ranges=jnp.where(valid, hits.range, jnp.nan),
        incidence=jnp.where(valid, hits.incidence, jnp.nan),
        mesh=jnp.where(valid, hits.mesh, -1),
        target_pose=true_pose,
    )


def measure(scenario: Scenario, truth: GroundTruth, key: PRNGKeyArray) -> Float[Array, " n"]:
    """Measured ranges (Algorithm 1 line 11, `addnoise`): NaN where there is no measurement.

    The surface random walk of the noise model runs along each revolution's scan line and
    restarts wherever the line reaches a new surface (the mesh hit changes, a miss included):
    the draft fits it to "small objects like the cube" and notes it "can get too large" over
    1 m surfaces, which a walk accumulated from the start of the field of view would already
    be on the cube (about 17 mm after the ~340 steps before it; docs/conventions.md).
    """
    if scenario.noise is None:
        return truth.ranges
    n_scans = scenario.scanner.n_scans
    n = scenario.n_steps
    n_lines = -(-n // n_scans)
    pad = n_lines * n_scans - n

    def lines(x):
        return jnp.pad(x, (0, pad), constant_values=jnp.nan).reshape(n_lines, n_scans)

    mesh_lines = jnp.pad(truth.mesh, (0, pad), constant_values=-1).reshape(n_lines, n_scans)
    new_surface = jnp.concatenate(
        [jnp.ones((n_lines, 1), bool), mesh_lines[:, 1:] != mesh_lines[:, :-1]], axis=1
    )
    measured = noise_lib.sample(
        scenario.noise,
        key,
        lines(truth.ranges),
        lines(truth.incidence),
        restart=new_surface,
    )
    measured = measured.reshape(-1)[:n]
    config = scenario.scanner
    inside = (measured >= config.r_min) & (measured <= config.r_max)
    return jnp.where(inside, measured, jnp.nan)


def identify(scenario: Scenario, measured: Float[Array, " n"]) -> Bool[Array, " n"]:
    """Algorithm 3 with the scenario's observer settings."""
    config = scenario.observer
    return obs.identify(
        measured,
        difference_assumption=config.difference_assumption,
        range_assumption=config.range_assumption,
        delta_max=config.delta_max,
        r_max=config.r_max,
    )


def initial_estimate(scenario: Scenario) -> tuple[RigidState, Float[Array, ""]]:
    """The observer's initial estimate: the true initial state perturbed by initial_error."""
    error = scenario.initial_error
    dtype = scenario.motion.S.dtype
    truth = scenario.motion.S
    rotation = so3_exp(error.rotation.astype(dtype)) @ truth[:3, :3]
    position = truth[:3, 3] + error.position.astype(dtype)
    state = RigidState(
        S=make_pose(rotation, position),
        T=error.twist.astype(dtype),
        W=error.wrench.astype(dtype),
    )
    return state, scenario.true_size * (1 + error.size.astype(dtype))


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


class _Errors(eqx.Module):
    orientation: Array
    position: Array
    size: Array


class _Accumulator(eqx.Module):
    time: Array
    errors: _Errors
    band: _Errors
    integral: _Errors
    settled_since: _Errors
    outside: _Errors


def _errors(scenario: Scenario, truth: GroundTruth, pose, size, step) -> _Errors:
    true_pose = truth.target_pose[jnp.clip(step, 0, scenario.n_steps - 1)]
    return _errors_at(scenario, true_pose, pose, size)


def _errors_at(scenario: Scenario, true_pose, pose, size) -> _Errors:
    """The errors of an estimated pose (..., 4, 4) and size against a true pose (..., 4, 4)."""
    return _Errors(
        orientation=metrics.orientation_error(
            pose[..., :3, :3], true_pose[..., :3, :3], scenario.symmetry
        ),
        position=metrics.position_error(pose[..., :3, 3], true_pose[..., :3, 3]),
        size=metrics.size_error(size, scenario.true_size),
    )


def _accumulate(acc: _Accumulator, time, errors: _Errors) -> _Accumulator:
    """Add one error sample at `time` >= acc.time."""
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
    return _Accumulator(
        time=time,
        errors=errors,
        band=acc.band,
        integral=integral,
        settled_since=settled_since,
        outside=outside,
    )


def _count_updates(is_target: Bool[Array, "... n"]) -> int:
    count = int(jnp.max(jnp.sum(is_target, axis=-1)))
    return max(64, 64 * (-(-count // 64)))


def _observe(
    scenario: Scenario,
    gains: obs.Gains,
    truth: GroundTruth,
    measured: Float[Array, " n"],
    is_target: Bool[Array, " n"],
    max_updates: int,
    save: SaveMode,
    save_every: int,
    progress: bool = False,
) -> SimResult:
    config = scenario.observer
    dt = scenario.scanner.dt
    n = scenario.n_steps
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
        config.n_scans,
    )
    if obs.uses_edges(config):
        edges = obs.edge_rays(
            update_steps.astype(jnp.int32),
            active,
            truth.origins,
            truth.directions,
            is_target,
            truth.in_view,
        )
        inputs = dataclasses.replace(inputs, edges=edges)
    estimate0, size0 = initial_estimate(scenario)
    state0 = obs.init_state(estimate0, size0, config)
    dtype = estimate0.S.dtype
    errors0 = _errors(scenario, truth, estimate0.S, size0, 0)
    zeros = jax.tree.map(jnp.zeros_like, errors0)
    acc0 = _Accumulator(
        time=jnp.zeros((), dtype),
        errors=errors0,
        band=jax.tree.map(lambda e: 0.05 * jnp.abs(e), errors0),
        integral=zeros,
        settled_since=zeros,
        outside=jax.tree.map(lambda e: jnp.zeros(e.shape, bool), errors0),
    )
    keep_states = save != "summary"
    window_size = config.window_size
    padded = None
    if window_size > 0:
        padded = obs.window_source(
            update_steps.astype(jnp.int32),
            active,
            truth.origins,
            truth.directions,
            measured,
            is_target,
            truth.in_view,
            window_size,
        )

    def body(carry, xs):
        update_inputs, index = xs
        state, acc = carry
        if window_size > 0:
            update_inputs = obs.with_window(update_inputs, padded, index, window_size)
        after, before = obs.step_with_estimate(state, update_inputs, config, gains)
        sampled = acc
        sampled = _accumulate(
            sampled,
            update_inputs.step * dt,
            _errors(scenario, truth, before.estimate.S, before.size, update_inputs.step),
        )
        sampled = _accumulate(
            sampled,
            after.step * dt,
            _errors(scenario, truth, after.estimate.S, after.size, after.step),
        )
        acc = jax.tree.map(lambda new, old: jnp.where(update_inputs.active, new, old), sampled, acc)
        if progress:
            jax.lax.cond(
                update_inputs.active & (index % 32 == 0),
                lambda: jax.debug.callback(_report_progress, update_inputs.step),
                lambda: None,
            )
        output = (after.estimate, after.size, after.step) if keep_states else None
        return (after, acc), output

    (final, acc), outputs = jax.lax.scan(body, (state0, acc0), (inputs, jnp.arange(max_updates)))
    # The run ends at its last step, n - 1.
    at_end = obs.estimate(final, jnp.maximum(final.step, n - 1), config)
    final_errors = _errors(scenario, truth, at_end.estimate.S, at_end.size, n - 1)
    acc = _accumulate(acc, jnp.asarray((n - 1) * dt, dtype), final_errors)
    duration = max(n - 1, 1) * dt
    summary = Summary(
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
        n_updates=count,
        update_overflow=count > max_updates,
    )
    if not keep_states:
        return SimResult(summary, final, None, None, None, None)

    history = _history(
        scenario, truth, state0, outputs, active, save_every if save != "full" else 1
    )
    full = save == "full"
    return SimResult(
        summary=summary,
        final=final,
        history=history,
        measured=measured if full else None,
        is_target=is_target if full else None,
        update_steps=jnp.where(active, update_steps, -1) if full else None,
    )


def _history(scenario, truth, state0, outputs, active, every: int) -> History:
    """Reconstruct the estimate at every `every`-th step from the states after each update."""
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
    errors = _errors(scenario, truth, at_steps.S, size, steps)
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


def _report_progress(step) -> None:
    """Host side of the progress bar: the observer reached time step `step`."""
    if _PROGRESS_BAR:
        bar = _PROGRESS_BAR[-1]
        bar.update(max(0, int(step) - bar.n))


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


_prepare = eqx.filter_jit(_prepare_impl)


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
    """`scenario_rays` of any scenario with this scanner, n_steps and dtype (memoised)."""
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


def simulate(
    scenario: Scenario,
    gains: obs.Gains | None = None,
    *,
    save: SaveMode = "full",
    save_every: int = 64,
    max_updates: int | None = None,
    progress: bool = False,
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
    Returns:
        SimResult.
    """
    _check_save(save, save_every)
    truth, measured, is_target = _prepare(scenario, _eager_rays(scenario))
    return _run(
        scenario, gains, truth, measured, is_target, save, save_every, max_updates, progress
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
) -> SimResult:
    """The observer alone on given rays and measured ranges (e.g. a recording, see
    `jaxscan.replay`): separation, then the update scan; arguments as in `simulate`."""
    _check_save(save, save_every)
    is_target = _identify_jit(scenario, measured)
    return _run(
        scenario, gains, truth, measured, is_target, save, save_every, max_updates, progress
    )


_identify_jit = eqx.filter_jit(identify)


def _run(scenario, gains, truth, measured, is_target, save, save_every, max_updates, progress):
    gains = obs.default_gains(scenario.observer.variant) if gains is None else gains
    max_updates = _static_length(max_updates, is_target, "simulate", scenario, gains)
    arguments = (scenario, gains, truth, measured, is_target, max_updates, save, save_every)
    if not progress:
        return _observe_jit(*arguments, False)
    from tqdm.auto import tqdm

    with tqdm(total=scenario.n_steps, unit="step", desc="observer", leave=False) as bar:
        _PROGRESS_BAR.append(bar)
        try:
            result = _observe_jit(*arguments, True)
            jax.block_until_ready(result)
            bar.update(bar.total - bar.n)
        finally:
            _PROGRESS_BAR.pop()
    return result


_observe_jit = eqx.filter_jit(_observe)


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
    `vmap`ped over the batch. Every batched argument has the same leading axis B.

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
    from jaxscan import segmented

    segment_steps = segmented.check_segment_steps(scenario, segment_steps)
    gains = obs.default_gains(scenario.observer.variant) if gains is None else gains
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


def _lanes_apply(scenario: Scenario, save: str, *trees) -> bool:
    """Whether `simulate_batch` takes the batch-last path (`jaxscan.lanes`, `jaxscan.gated`):
    summaries of an observer configuration `lanes` implements, outside any trace (the gated
    steps are chosen on the host from the concrete ground truth)."""
    from jaxscan import lanes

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
    depend on the chunking (tests/test_simulate.py).
    """
    from jaxscan import gated as gated_lib

    truth = _ground_truth_jit(scenario, _eager_rays(scenario))
    gated = gated_lib.gate_steps(scenario, truth)
    batch = keys.shape[0]
    chunks = _lane_chunks(batch)
    parts = _split_chunks((keys, initial_errors, gains if batched_gains else None), chunks)

    def measure_chunk(_, part):
        return _measure_gated_batch(scenario, truth, gated, part[0])

    measured_chunks = _run_chunks(measure_chunk, chunks, parts)
    is_target = jnp.concatenate([flags for _, flags in measured_chunks])[:batch]
    max_updates = _static_length(
        max_updates, is_target, "simulate_batch", scenario, gains, keys, initial_errors
    )

    def observe_chunk(_, part, measured_flags):
        _, member_errors, member_gains = part
        measured, flags = measured_flags
        return _observe_lanes(
            scenario,
            gains if member_gains is None else member_gains,
            truth,
            gated,
            measured,
            flags,
            member_errors,
            batched_gains,
            max_updates,
        )

    results = _run_chunks(observe_chunk, chunks, parts, measured_chunks)
    summary, final = _join_chunks(results, batch)
    return SimResult(summary, final, None, None, None, None)


# Members a chunk holds at least before `_simulate_batch_lanes` splits a batch. Splitting
# was measured at 256 and 1024 members (faster); below 128 it is not tried: a call's fixed
# cost an update (its ~200 kernel launches) is the same for 1 lane as for 64.
_MIN_CHUNK = 64


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _lane_chunks(batch: int) -> list[np.ndarray]:
    """Member indices of each chunk: as many equal chunks as CPU cores (at least
    `_MIN_CHUNK` members each, one chunk on an accelerator), the last padded by repeating
    the last member so that every chunk has one shape (one compilation)."""
    workers = 1
    if jax.default_backend() == "cpu":
        workers = max(1, min(_cpu_count(), batch // _MIN_CHUNK))
    size = -(-batch // workers)
    index = np.minimum(np.arange(workers * size), batch - 1)
    return [index[k * size : (k + 1) * size] for k in range(workers)]


def _split_chunks(tree, chunks: list[np.ndarray]) -> list:
    """`tree`'s members (leading axis) at each chunk's indices (`_lane_chunks`), as one
    jitted gather: indexing op by op cost 1.5 ms a chunk for the keys and 6.5 ms for an
    `InitialError`, on the calling thread (batch 1024, measured). None leaves stay None."""
    if len(chunks) == 1 and np.array_equal(chunks[0], np.arange(len(chunks[0]))):
        return [tree]
    return _split_jit(tree, jnp.asarray(np.stack(chunks)))


@jax.jit
def _split_jit(tree, index):
    return [jax.tree.map(functools.partial(_rows, row=row), tree) for row in index]


def _rows(x, row):
    return x[row]


def _join_chunks(parts: list, batch: int):
    """The chunks' results (leading axis: their members) concatenated and cut to the
    first `batch` members (the padding repeats the last one), as one jitted call."""
    if len(parts) == 1 and jax.tree.leaves(parts[0])[0].shape[0] == batch:
        return parts[0]
    return _join_jit(parts, batch)


@functools.partial(jax.jit, static_argnums=1)
def _join_jit(parts, batch: int):
    return jax.tree.map(lambda *leaves: jnp.concatenate(leaves)[:batch], *parts)


def _run_chunks(fn, chunks, *per_chunk):
    """fn(chunk, *per_chunk[k]) for every chunk: in threads when there are several (a
    call releases the GIL while XLA runs it), results in chunk order."""
    args = [(chunk, *(values[k] for values in per_chunk)) for k, chunk in enumerate(chunks)]
    if len(chunks) == 1:
        return [jax.block_until_ready(fn(*args[0]))]
    with concurrent.futures.ThreadPoolExecutor(len(chunks)) as pool:
        futures = [pool.submit(lambda a: jax.block_until_ready(fn(*a)), a) for a in args]
        return [future.result() for future in futures]


_ground_truth_jit = eqx.filter_jit(ground_truth)


@eqx.filter_jit
def _measure_gated_batch(scenario, truth, gated, keys):
    from jaxscan import gated as gated_lib

    def one(key):
        measured = gated_lib.measure_gated(scenario, truth, gated, key)
        return measured, gated_lib.identify_gated(scenario, gated, measured)

    return jax.vmap(one)(keys)


def _gated_inputs(scenario, truth, gated, measured, is_target, max_updates: int):
    """`observer.gather_inputs` of one member from its gated measured ranges and flags (K,)
    (`gated.measure_gated`, `identify_gated`), without the (n,) arrays: a step off the gated
    set is never the target. Returns (UpdateInputs with leading axis max_updates, count)."""
    positions, count = _update_positions(is_target, max_updates)
    active = jnp.arange(max_updates) < count
    return _gated_inputs_at(scenario, truth, gated, measured, is_target, positions, active), count


def _update_positions(is_update, max_updates: int):
    """The gated positions (max_updates,) of the update entries, in order (padding 0), and
    their number."""
    (positions,) = jnp.nonzero(is_update, size=max_updates, fill_value=0)
    return positions, jnp.sum(is_update)


def _gated_inputs_at(scenario, truth, gated, measured, is_target, positions, active, first_step=0):
    """The UpdateInputs (m,) of one member's updates at gated `positions` (m,), `active`
    (m,) marking the real ones (`_gated_inputs`).

    For a window of the run (`jaxscan.segmented`): `truth` and `gated` are the window's,
    whose local step 0 is the global step `first_step`; `UpdateInputs.step` holds global
    steps."""
    update_steps = jnp.where(active, gated.steps[positions], 0).astype(jnp.int32)
    n_scans = scenario.observer.n_scans
    index = update_steps[:, None] - jnp.array([0, 1, n_scans, n_scans + 1], jnp.int32)
    safe_index = jnp.maximum(index, 0)
    view = (index >= 0) & truth.in_view[safe_index]
    position = gated.position[safe_index]
    safe_position = jnp.maximum(position, 0)
    target = view & (position >= 0) & is_target[safe_position]
    return obs.UpdateInputs(
        step=jnp.where(active, update_steps + first_step, 0).astype(jnp.int32),
        active=active,
        origins=truth.origins[safe_index],
        directions=truth.directions[safe_index],
        measured=jnp.where(target, measured[safe_position], jnp.nan),
        in_view=view,
    )


class _Constant:
    """A concrete array passed to `jit` as a static argument, hashed and compared by value,
    so that the traced function sees a constant: `lanes` bakes a concrete target mesh and
    symmetry group into its code (zero terms dropped), which a traced one cannot be."""

    def __init__(self, array):
        self.array = np.asarray(array)
        self._key = (self.array.dtype.str, self.array.shape, self.array.tobytes())

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Constant) and self._key == other._key


def _observe_lanes(
    scenario, gains, truth, gated, measured, is_target, initial_errors, batched_gains, max_updates
):
    """`lanes.observe` of the gathered inputs, with the observer's target mesh and the
    symmetry group as compile-time constants (the observer alone on the benchmark batch
    of 1024 ran 1.3x faster than with them traced, A/B in one process on a loaded machine).
    A scenario with other values compiles anew; equal values hit the cache."""
    return _observe_lanes_jit(
        scenario,
        _constants(scenario),
        gains,
        truth,
        gated,
        measured,
        is_target,
        initial_errors,
        batched_gains,
        max_updates,
    )


@eqx.filter_jit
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
    from jaxscan import lanes

    scenario = _with_constants(scenario, constants)
    inputs, count = jax.vmap(lambda m, t: _gated_inputs(scenario, truth, gated, m, t, max_updates))(
        measured, is_target
    )
    return lanes.observe(
        scenario, gains, truth, inputs, count, initial_errors, batched_gains=batched_gains
    )


def _constants(scenario):
    """The observer's target mesh and the symmetry group as `_Constant`s (`_with_constants`)."""
    target = scenario.observer.target
    return tuple(_Constant(x) for x in (target.vertices, target.triangles, scenario.symmetry))


def _with_constants(scenario, constants):
    """The scenario with the observer's target mesh and symmetry group replaced by the
    concrete arrays of `constants` (`_Constant`s: static arguments of the caller's jit)."""
    return eqx.tree_at(
        lambda s: (s.observer.target.vertices, s.observer.target.triangles, s.symmetry),
        scenario,
        tuple(constant.array for constant in constants),
    )


@eqx.filter_jit
def _prepare_batch(scenario, keys, rays=None):
    truth = ground_truth(scenario, rays)

    def one(key):
        measured = measure(scenario, truth, key)
        return measured, identify(scenario, measured)

    return (truth, *jax.vmap(one)(keys))


@eqx.filter_jit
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
        return _observe(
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
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *scenarios)
    prepared = _prepare_many(stacked)
    max_updates = _static_length(max_updates, prepared[2], "simulate_many", stacked, gains)
    return _observe_many(stacked, gains, prepared, max_updates, save, save_every)


_prepare_many = eqx.filter_jit(jax.vmap(_prepare_impl))


@eqx.filter_jit
def _observe_many(stacked, gains, prepared, max_updates, save, save_every):
    def one(scenario, truth, measured, is_target):
        return _observe(scenario, gains, truth, measured, is_target, max_updates, save, save_every)

    return jax.vmap(one)(stacked, *prepared)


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
