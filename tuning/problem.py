"""The tuning problem: scenario batches, the loss, and the log-space parametrisation.

Scenarios. A batch is a set of groups, one per case (a motion and a number of visible
faces, `cases`); a group's scenarios share the ground truth (cast once) and differ in noise
key and initial error. Measured ranges and the target flags of Algorithm 3 depend only on the
truth and the key, never on the gains, so they are computed once when the batch is built;
each loss evaluation runs only the observer (`jaxscan.simulate.observe`), `vmap`ped over the
members and, where the cases differ in their motion only (`Batch.stacked`), over the groups:
one compiled program whatever the number of cases.

Loss. For scenario i with Summary time-averaged errors (orientation e_o in rad, position e_p
in m, relative size e_s) and initial errors E_o, E_p, E_s:

    L = sum_i (w_o e_o/N_o + w_p e_p/N_p + w_s e_s/N_s) / (n (w_o + w_p + w_s)),

with N = max(E, floor): each error is relative to where it started, so L = 1 is an
observer that does not reduce the errors on average and L = 0 one that removes them at once.

Parametrisation. Each tuned gain g lives in a log-uniform box [low, high]:
log g = log low + (log high - log low) u, u in [0, 1]. The gradient tuner works on
theta = logit(u), unconstrained (so every optimiser stays inside the box and the gains stay
positive); random search and CMA-ES sample u directly. Frozen gains keep their values.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from jaxscan import config as config_lib
from jaxscan import metrics
from jaxscan import simulate as sim
from jaxscan.lie import so3_exp
from jaxscan.observer import Gains
from tuning.config import GAIN_NAMES, OPTION_NAMES, Draws, TuningConfig


class Group(eqx.Module):
    """Scenarios of one case (a motion and a number of visible faces): shared ground truth,
    B noise keys and initial errors.

    Arguments:
        scenario: the case's scenario (its key and initial error are replaced per member).
        truth: the shared ground truth (n steps).
        measured: (B, n) measured ranges, m (NaN: no measurement).
        keys: (B,) noise keys.
        initial_errors: `InitialError` with leading axis B.
        normaliser: (B, 3) the loss's normalisers: orientation (rad), position (m), size.
        motion: the motion's label (`tuning.config.motion_label`).
        faces_visible: the scene's visible faces.
    """

    scenario: sim.Scenario
    truth: sim.GroundTruth
    measured: Float[Array, "B n"]
    keys: PRNGKeyArray
    initial_errors: sim.InitialError
    normaliser: Float[Array, "B 3"]
    motion: str = eqx.field(static=True, default="")
    faces_visible: int = eqx.field(static=True, default=3)

    @property
    def label(self) -> str:
        return f"{self.motion}, {self.faces_visible} face{'s' if self.faces_visible > 1 else ''}"


def _relaxed(group: Group, temperature: float | None) -> Group:
    observer = dataclasses.replace(group.scenario.observer, relaxation_temperature=temperature)
    return eqx.tree_at(lambda g: g.scenario.observer, group, observer)


class Batch(eqx.Module):
    """The groups of a training or held-out batch, and the static scan length of the
    observer (`max_updates`, the most updates of any of its scenarios rounded up to 64).

    `stacked`: where every group has as many scenarios and the groups' scenarios differ in
    their motion only (the visible faces are the target's initial pose), the groups'
    arrays along a leading group axis (G, B, ...; the scenario of the first group with the
    motions stacked, (G, ...)): the simulation then runs as one program `vmap`ped over
    groups and members, instead of one copy of the observer per group (whose compilation
    grows with the number of groups). None otherwise.
    """

    groups: tuple[Group, ...]
    max_updates: int = eqx.field(static=True)
    stacked: Group | None = None

    @property
    def size(self) -> int:
        return sum(int(group.measured.shape[0]) for group in self.groups)

    def with_temperature(self, temperature: float | None) -> Batch:
        """The batch with the observer's relaxation temperature set (None: exact)."""
        stacked = None if self.stacked is None else _relaxed(self.stacked, temperature)
        return Batch(
            groups=tuple(_relaxed(g, temperature) for g in self.groups),
            max_updates=self.max_updates,
            stacked=stacked,
        )


class Tunables(eqx.Module):
    """What one loss evaluation runs with: the gains, and the tuned observer options.

    Arguments:
        gains: the seven gains.
        options: {name: scalar} for the tuned ones of `tuning.config.OPTION_NAMES` (e.g. the
            recursive observer's time_constant, s), set into every scenario's observer
            options; empty: the scenarios' own.
    """

    gains: Gains
    options: dict[str, Float[Array, ""]] = eqx.field(default_factory=dict)


class Parametrisation(eqx.Module):
    """The tuned gains and options as a point of the log-uniform box (see the module doc).

    Arguments:
        tuned: names of the tuned gains and options (static; `PARAMETER_NAMES` order).
        log_low, log_high: (k,) log of the bounds.
        fixed: (7,) the value of every gain (those of the tuned ones are overwritten).
    """

    tuned: tuple[str, ...] = eqx.field(static=True)
    log_low: Float[Array, " k"]
    log_high: Float[Array, " k"]
    fixed: Float[Array, "7"]

    def _values(self, unit: Float[Array, " k"]) -> Float[Array, " k"]:
        unit = jnp.clip(unit, 0.0, 1.0)
        values = jnp.exp(self.log_low + (self.log_high - self.log_low) * unit)
        return values.astype(self.fixed.dtype)

    def gains_from_unit(self, unit: Float[Array, " k"]) -> Gains:
        """Gains at u in [0, 1]^k (clipped into it); tuned options are left out."""
        values = self._values(unit)
        tuned = [(i, name) for i, name in enumerate(self.tuned) if name in GAIN_NAMES]
        full = self.fixed
        if tuned:
            index = jnp.asarray([GAIN_NAMES.index(name) for _, name in tuned])
            full = full.at[index].set(values[jnp.asarray([i for i, _ in tuned])])
        return Gains(**{name: full[i] for i, name in enumerate(GAIN_NAMES)})

    def tunables_from_unit(self, unit: Float[Array, " k"]) -> Tunables:
        """The gains and the tuned options at u in [0, 1]^k (clipped into it)."""
        values = self._values(unit)
        options = {name: values[i] for i, name in enumerate(self.tuned) if name in OPTION_NAMES}
        return Tunables(gains=self.gains_from_unit(unit), options=options)

    def gains(self, theta: Float[Array, " k"]) -> Gains:
        """Gains at the unconstrained theta (u = sigmoid(theta))."""
        return self.gains_from_unit(jax.nn.sigmoid(theta))

    def tunables(self, theta: Float[Array, " k"]) -> Tunables:
        """Gains and tuned options at the unconstrained theta (u = sigmoid(theta))."""
        return self.tunables_from_unit(jax.nn.sigmoid(theta))

    def unit_of(self, values: dict[str, float]) -> np.ndarray:
        """u of the tuned gains' values (clipped into [0, 1])."""
        log_low, log_high = np.asarray(self.log_low), np.asarray(self.log_high)
        logs = np.log([values[name] for name in self.tuned])
        return np.clip((logs - log_low) / (log_high - log_low), 0.0, 1.0)

    def theta_of(self, values: dict[str, float], margin: float = 0.02) -> np.ndarray:
        """theta of the values, with u kept `margin` inside the box (logit is infinite on
        its faces; a gain starting on its lower bound starts just above it)."""
        return logit(np.clip(self.unit_of(values), margin, 1 - margin))


def logit(unit) -> np.ndarray:
    """theta = log(u / (1 - u)), the inverse of the sigmoid that maps theta to u (host side,
    float64)."""
    unit = np.asarray(unit, np.float64)
    return np.log(unit) - np.log1p(-unit)


def gains_dict(gains: Gains | Tunables) -> dict[str, float]:
    """{name: value} of the gains (and of the tuned options, for `Tunables`)."""
    if isinstance(gains, Tunables):
        options = {name: float(value) for name, value in gains.options.items()}
        return gains_dict(gains.gains) | options
    return {name: float(getattr(gains, name)) for name in GAIN_NAMES}


def tunables_of(values: dict[str, float], tuned: tuple[str, ...], dtype, batch: int | None = None):
    """`Tunables` of a {name: value} dict (every gain; the options named in `tuned`), each a
    scalar, or (batch,) with `batch` given (host side)."""

    def array(value):
        value = jnp.asarray(value, dtype)
        return value if batch is None else jnp.broadcast_to(value, (batch,))

    return Tunables(
        gains=Gains(**{name: array(values[name]) for name in GAIN_NAMES}),
        options={name: array(values[name]) for name in tuned if name in OPTION_NAMES},
    )


def with_options(scenario: sim.Scenario, options: dict) -> sim.Scenario:
    """`scenario` with the tuned observer options set (none: unchanged)."""
    if not options:
        return scenario
    from jaxscan import observer as obs

    config = scenario.observer
    current = config.options
    if current is None:
        current = obs.variant_module(config.variant).options_from_dict({})
    names = list(options)
    current = eqx.tree_at(
        lambda o: [getattr(o, name) for name in names], current, [options[n] for n in names]
    )
    return eqx.tree_at(lambda s: s.observer.options, scenario, current, is_leaf=lambda x: x is None)


class Problem(eqx.Module):
    """Everything the tuners need: both batches, the parametrisation and the loss weights.

    Arguments:
        training, heldout: the batches.
        parametrisation: the log-space box of the tuned gains.
        weights: (3,) loss weights of orientation, position, size (summing to 1).
    """

    training: Batch
    heldout: Batch
    parametrisation: Parametrisation
    weights: Float[Array, "3"]

    @property
    def dtype(self):
        return self.parametrisation.fixed.dtype


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    vectors = rng.normal(size=(n, 3))
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def draw_initial_errors(draws: Draws, n: int, rng: np.random.Generator):
    """n initial errors: rotation angle, |size| and |position| uniform in their ranges, random
    rotation axis and position direction. Returns numpy arrays: rotation vectors (n,3) rad,
    position offsets (n,3) m, relative size errors (n,)."""
    angle = np.deg2rad(rng.uniform(*draws.rotation_deg, size=n))
    rotation = angle[:, None] * _unit_vectors(rng, n)
    size = rng.uniform(*draws.size, size=n)
    if draws.size_sign == "random":
        size = size * rng.choice([-1.0, 1.0], size=n)
    elif draws.size_sign == "negative":
        size = -size
    position = rng.uniform(*draws.position_m, size=n)[:, None] * _unit_vectors(rng, n)
    return rotation, position, size


def _scan_length(counts: list[int]) -> int:
    most = max(counts) if counts else 1
    return max(64, 64 * (-(-most // 64)))


def cases(config: TuningConfig, heldout: bool = False):
    """The (motion, faces visible) cases of the training batch, or of the held-out batch
    (the training cases, then those of `config.extra_heldout_motions`): motions in order,
    each with every `config.faces_visible`."""
    motions = config.motions + (config.extra_heldout_motions if heldout else ())
    return [(motion, faces) for motion in motions for faces in config.cases_faces()]


def _stack(groups: list[Group]) -> Group | None:
    """The groups along a leading axis (`Batch.stacked`), or None where they do not stack."""
    first = groups[0]
    for group in groups[1:]:
        if group.measured.shape != first.measured.shape:
            return None
        same_motion = eqx.tree_at(lambda s: s.motion, group.scenario, first.scenario.motion)
        if not eqx.tree_equal(same_motion, first.scenario):
            return None
    arrays = jax.tree.map(
        lambda *xs: jnp.stack(xs),
        *[
            (g.scenario.motion, g.truth, g.measured, g.keys, g.initial_errors, g.normaliser)
            for g in groups
        ],
    )
    motion, truth, measured, keys, initial_errors, normaliser = arrays
    return Group(
        scenario=eqx.tree_at(lambda s: s.motion, first.scenario, motion),
        truth=truth,
        measured=measured,
        keys=keys,
        initial_errors=initial_errors,
        normaliser=normaliser,
        motion="stacked",
        faces_visible=0,
    )


def build_batch(
    config: TuningConfig,
    draws: Draws,
    max_updates: int | None = None,
    heldout: bool = False,
) -> Batch:
    """Draw a batch (keys from `draws.seed`, initial errors from a numpy generator with the
    same seed) of `cases(config, heldout)` and prepare its ground truth and measured ranges.
    `max_updates`: the observer's scan length if at least the batch's own (a common length
    lets batches share compiled functions)."""
    from tuning.config import motion_label

    rng = np.random.default_rng(draws.seed)
    root = jax.random.key(draws.seed)
    floors = config.loss
    groups, counts = [], []
    for motion_index, (motion, faces) in enumerate(cases(config, heldout)):
        simulation = dataclasses.replace(
            config.simulation,
            motion=motion,
            scene=dataclasses.replace(config.simulation.scene, faces_visible=faces),
        )
        scenario, _ = config_lib.build(simulation)
        dtype = scenario.motion.S.dtype
        n = draws.per_motion
        rotation, position, size = draw_initial_errors(draws, n, rng)
        keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(
            jnp.arange(motion_index * n, (motion_index + 1) * n)
        )
        base = scenario.initial_error
        initial_errors = sim.InitialError(
            rotation=jnp.asarray(rotation, dtype),
            position=jnp.asarray(position, dtype),
            size=jnp.asarray(size, dtype),
            twist=jnp.broadcast_to(base.twist.astype(dtype), (n, 6)),
            wrench=jnp.broadcast_to(base.wrench.astype(dtype), (n, 6)),
        )
        measured, truth = [], None
        for member in range(n):
            one = eqx.tree_at(
                lambda s: (s.key, s.initial_error),
                scenario,
                (keys[member], jax.tree.map(lambda x, m=member: x[m], initial_errors)),
            )
            member_truth, member_measured, is_target = sim.prepare(one)
            truth = member_truth if truth is None else truth
            measured.append(member_measured)
            counts.append(int(jnp.sum(is_target)))
        true_rotation = scenario.motion.S[:3, :3]
        orientation0 = metrics.orientation_error(
            jax.vmap(so3_exp)(initial_errors.rotation) @ true_rotation,
            true_rotation,
            scenario.symmetry,
        )
        normaliser = jnp.stack(
            [
                jnp.maximum(orientation0, math.radians(floors.floor_orientation_deg)),
                jnp.maximum(
                    jnp.linalg.norm(initial_errors.position, axis=1), floors.floor_position_m
                ),
                jnp.maximum(jnp.abs(initial_errors.size), floors.floor_size),
            ],
            axis=1,
        ).astype(dtype)
        groups.append(
            Group(
                scenario=scenario,
                truth=truth,
                measured=jnp.stack(measured),
                keys=keys,
                initial_errors=initial_errors,
                normaliser=normaliser,
                motion=motion_label(motion),
                faces_visible=faces,
            )
        )
    length = _scan_length(counts)
    return Batch(
        groups=tuple(groups), max_updates=max(length, max_updates or 0), stacked=_stack(groups)
    )


def build_problem(config: TuningConfig) -> Problem:
    """Both batches, the parametrisation of the tuned gains and the loss weights."""
    training = build_batch(config, config.training)
    heldout = build_batch(config, config.heldout, training.max_updates, heldout=True)
    if heldout.max_updates > training.max_updates:
        training = Batch(
            groups=training.groups, max_updates=heldout.max_updates, stacked=training.stacked
        )
    dtype = training.groups[0].measured.dtype
    base = config.base_gains()
    parametrisation = Parametrisation(
        tuned=config.tuned,
        log_low=jnp.log(jnp.asarray([config.bounds[n][0] for n in config.tuned], dtype)),
        log_high=jnp.log(jnp.asarray([config.bounds[n][1] for n in config.tuned], dtype)),
        fixed=jnp.asarray([base[name] for name in GAIN_NAMES], dtype),
    )
    loss = config.loss
    weights = jnp.asarray([loss.orientation, loss.position, loss.size], dtype)
    return Problem(
        training=training,
        heldout=heldout,
        parametrisation=parametrisation,
        weights=weights / jnp.sum(weights),
    )


def summaries(gains: Gains | Tunables, batch: Batch, checkpoint: bool = False) -> sim.Summary:
    """The observer's Summary of every scenario of the batch (leading axis: the batch, the
    groups in order) with `gains` (and the tuned options of a `Tunables`). Exact or relaxed
    as the batch's observers say. `checkpoint`: for gradients, each update recomputed in the
    reverse pass (`jaxscan.simulate.observe`)."""
    options = gains.options if isinstance(gains, Tunables) else {}
    gains = gains.gains if isinstance(gains, Tunables) else gains
    if batch.stacked is not None:
        stacked = batch.stacked

        def group_summaries(motion, truth, measured, keys, initial_errors):
            def one(measured, key, initial_error):
                member = eqx.tree_at(
                    lambda s: (s.key, s.initial_error, s.motion),
                    stacked.scenario,
                    (key, initial_error, motion),
                )
                member = with_options(member, options)
                result = sim.observe(
                    member,
                    gains,
                    truth,
                    measured,
                    save="summary",
                    max_updates=batch.max_updates,
                    checkpoint=checkpoint,
                )
                return result.summary

            return jax.vmap(one)(measured, keys, initial_errors)

        out = jax.vmap(group_summaries)(
            stacked.scenario.motion,
            stacked.truth,
            stacked.measured,
            stacked.keys,
            stacked.initial_errors,
        )
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)
    out = []
    for group in batch.groups:

        def one(measured, key, initial_error, group=group):
            member = eqx.tree_at(
                lambda s: (s.key, s.initial_error), group.scenario, (key, initial_error)
            )
            member = with_options(member, options)
            result = sim.observe(
                member,
                gains,
                group.truth,
                measured,
                save="summary",
                max_updates=batch.max_updates,
                checkpoint=checkpoint,
            )
            return result.summary

        out.append(jax.vmap(one)(group.measured, group.keys, group.initial_errors))
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *out)


def normalised_errors(summary: sim.Summary, batch: Batch) -> Float[Array, "N 3"]:
    """(N, 3) time-averaged orientation, position and size errors over their normalisers."""
    errors = jnp.stack(
        [summary.mean_orientation_error, summary.mean_position_error, summary.mean_size_error],
        axis=1,
    )
    normaliser = jnp.concatenate([group.normaliser for group in batch.groups])
    return errors / normaliser


def loss(
    gains: Gains | Tunables, batch: Batch, weights: Float[Array, "3"], checkpoint: bool = False
) -> Float[Array, ""]:
    """The loss of the module doc (weights summing to 1) over the batch."""
    return jnp.mean(normalised_errors(summaries(gains, batch, checkpoint), batch) @ weights)


def _scenario_losses(summary: sim.Summary, batch: Batch, weights) -> np.ndarray:
    """(..., N) each scenario's weighted normalised error (host side; `normalised_errors`
    in NumPy, for summaries of any leading shape)."""
    errors = np.stack(
        [
            np.asarray(summary.mean_orientation_error),
            np.asarray(summary.mean_position_error),
            np.asarray(summary.mean_size_error),
        ],
        axis=-1,
    )
    normaliser = np.concatenate([np.asarray(group.normaliser) for group in batch.groups])
    return (errors / normaliser) @ np.asarray(weights)


def losses_from_summaries(summary: sim.Summary, batch: Batch, weights) -> np.ndarray:
    """(P,) losses from stacked Summaries (P, N) of the batch (host side)."""
    return np.mean(_scenario_losses(summary, batch, weights), axis=-1)


def losses_by_group(summary: sim.Summary, batch: Batch, weights) -> dict[str, dict[str, float]]:
    """The loss of each motion (over its groups' scenarios) and of each group (case) from
    one set of gains' Summary (N,) of the batch (host side): {"motion": {label: loss},
    "case": {label: loss}}."""
    each = _scenario_losses(summary, batch, weights)
    by_motion: dict[str, list[float]] = {}
    by_case: dict[str, float] = {}
    first = 0
    for group in batch.groups:
        n = int(group.measured.shape[0])
        values = each[first : first + n]
        first += n
        by_case[group.label] = float(np.mean(values))
        by_motion.setdefault(group.motion, []).extend(values.tolist())
    return {
        "motion": {label: float(np.mean(v)) for label, v in by_motion.items()},
        "case": by_case,
    }


@eqx.filter_jit
def population_summaries(gains: Gains | Tunables, batch: Batch) -> sim.Summary:
    """Summaries (P, N) for P stacked Gains or Tunables (leading axis P on every field)."""
    return jax.vmap(lambda g: summaries(g, batch))(gains)
