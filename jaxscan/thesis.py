"""Variant "thesis" of the observer: the update rules of section 4.1.5.3 (Algorithm 1 lines
14-18), with the decisions of THESIS-NOTES.

`update` is the variant's step (`observer.step_with_estimate` dispatches here, like every
variant): predict the four ranges of u(ii) against the estimate X[ii] (`observer.predict_hits`;
with `predictions="stored"` against the estimates that were current at each ray's step, kept
in the state's history), correct the measured ranges by the bias model if one is given
(`observer.compensate_bias`), and apply `update_state` (Algorithm 1 line 18, `updatestate`) to
the estimate propagated one more step. `update_state`'s rules:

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

With `ObserverConfig.relaxation_temperature` set, `update_state` runs the smooth relaxation of
these rules for gradient-based tuning; the exact and relaxed rules share one body
(`_rule_vectors`). `jaxscan.lanes` is the same exact update with the batch axis last.

Gradients: every division and normalisation of a possibly missing quantity uses the
double-`where` pattern, so `jax.grad` of a loss with respect to `Gains` is finite.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxscan.kinematics import RigidState
from jaxscan.lie import se3_exp, so3_exp
from jaxscan.mesh import Mesh
from jaxscan.observer import (
    Gains,
    ObserverConfig,
    ObserverState,
    UpdateInputs,
    compensate_bias,
    predict_hits,
    propagate,
)
from jaxscan.raycast import soft_hits

# Norms at or below this count as zero (`_safe_norm`); public for the batch-last copy of
# the update (`jaxscan.lanes`), which must use the same threshold.
EPS = 1e-12
_EPS = EPS  # the name this module's own code uses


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
    either side of the silhouette. Used by the relaxed `update_state`."""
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


def update_state(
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

    The exact rule (`config.relaxation_temperature` None, the default) and its smooth
    relaxation for gradient-based tuning (a temperature T set) run one body,
    `_rule_vectors`, the rules for one presence pattern of the predicted rays:

    - Exact: the pattern is which predicted rays hit; the fold of the unsigned normals and
      the pi/4 switch are exact signs.
    - Relaxed: the exact rule has zero or undefined gradients wherever a discrete choice
      depends on the estimate (hence on the gains), and each gets a smooth stand-in that
      tends to it as T -> 0. Hit/miss of the four predicted rays becomes each ray's soft
      presence w_i in [0, 1] (`predict_soft_hits`: a smooth step of the ray's signed
      distance to the estimate's silhouette, from the triangles' barycentric margins, over
      a band of T * size metres on either side; exactly 0 or 1 outside the band); a missed
      ray's predicted range is the smooth `near_range` past the silhouette, a hit keeps its
      exact range. Everything that depends on which predicted rays are present (the first
      three giving the plane, the counts gating each rule, the means, the size rule's
      same-pattern switch between eq. 4.38 and 4.37) is averaged over the 16 presence
      patterns, each ray present independently with probability w_i: the update vectors
      are the expectations of `_rule_vectors` under that distribution. The fold of the
      unsigned normals, sign(cos psi), and the pi/4 switch of eq. 4.27, sign(pi/4 - psi),
      become tanh(x / T) (T rad). Measured presence is data and stays exact, and so do the
      nearest-triangle choice of a hit (the range is continuous across it) and object
      separation (Algorithm 3 reads measured ranges only, which the gains do not change).

    `update` predicts against X[ii] and passes X[ii+1] = X[ii] propagated one step; the
    relaxation's soft presence is computed against X[ii], recovered (to rounding) by undoing
    that step, S_ii = S exp(-dt (T - dt W)). Its body is wrapped in `jax.checkpoint`: its
    (16-pattern) intermediates are recomputed in the backward pass instead of being stored
    for every update of the scan.
    """
    # Gains follow the estimate's precision (a float64 gain must not promote a float32 carry).
    gains = jax.tree.map(lambda gain: jnp.asarray(gain, propagated.S.dtype), gains)
    if config.relaxation_temperature is None:
        present = jnp.isfinite(predicted)
        vectors = _rule_vectors(inputs, predicted, present, config, None)
    else:
        vectors = _relaxed_vectors(propagated, size, inputs, predicted, config)
    return _correct(propagated, size, *vectors, config, gains)


def _sign(x: Array, temperature: float | None) -> Array:
    """The rules' sign switch: exactly +1 where x >= 0 and -1 below (temperature None), or
    its relaxation tanh(x / temperature)."""
    if temperature is None:
        return jnp.where(x >= 0, 1.0, -1.0).astype(x.dtype)
    return jnp.tanh(x / temperature)


def _rule_vectors(
    inputs: UpdateInputs,
    predicted: Float[Array, "4"],
    predicted_present: Bool[Array, "4"],
    config: ObserverConfig,
    temperature: float | None,
) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, ""]]:
    """The update vectors (r_update (3), p_update (3), s_update ()) of the thesis's rules
    (module docstring) for one presence pattern of the four predicted rays: `predicted`
    (4,) their ranges (read only where `predicted_present`). The measured ranges are
    `inputs.measured`, NaN where not the target. `temperature` None is the exact rule; a
    temperature T relaxes its two sign switches, the fold of the unsigned normals,
    sign(cos psi), and eq. 4.27's sign(pi/4 - psi), to tanh(x / T) (`update_state`)."""
    measured_present = jnp.isfinite(inputs.measured)
    measured = jnp.where(measured_present, inputs.measured, 0.0)
    prediction = jnp.where(predicted_present, predicted, 0.0)
    measured_points = inputs.origins + inputs.directions * measured[:, None]
    predicted_points = inputs.origins + inputs.directions * prediction[:, None]
    n_measured = jnp.sum(measured_present)
    n_predicted = jnp.sum(predicted_present)

    # Orientation, eq. 4.25-4.28.
    normal_predicted = _plane_normal(predicted_points, predicted_present)
    normal_measured = _plane_normal(measured_points, measured_present)
    cosine = jnp.dot(normal_predicted, normal_measured)
    # Normals are unsigned: fold psi into [0, pi/2].
    normal_measured = jnp.where(cosine < 0, -normal_measured, normal_measured)
    axis = jnp.cross(normal_predicted, normal_measured)
    sine = _safe_norm(axis)
    # Double where: a missing plane (zero normal) gives atan2(0, 0), whose gradient is NaN.
    degenerate = (sine == 0) & (cosine == 0)
    psi = jnp.arctan2(sine, jnp.where(degenerate, 1.0, jnp.abs(cosine)))
    if temperature is not None:
        # The fold's sign(cos psi) as tanh(cos psi / T): the folded axis is already
        # sign(cos psi) (n_pred x n_meas), so its magnitude is what remains.
        axis = jnp.abs(jnp.tanh(cosine / temperature)) * axis
    if config.quarter_pi_rule:
        axis = _sign(jnp.pi / 4 - psi, temperature) * axis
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
    return r_update, p_update, size_update


def _correct(propagated, size, r_update, p_update, size_update, config, gains):
    """Apply the update vectors of `update_state` with the gains (eq. 4.29-4.31, 4.34-4.36,
    4.39)."""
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
# bit 3 - i of b is set).
_PATTERNS = tuple(tuple(bool((b >> (3 - i)) & 1) for i in range(4)) for b in range(16))


def _relaxed_vectors(
    propagated: RigidState,
    size: Float[Array, ""],
    inputs: UpdateInputs,
    predicted: Float[Array, "4"],
    config: ObserverConfig,
) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, ""]]:
    """The relaxed rule's update vectors at temperature T = `config.relaxation_temperature`
    (`update_state`): `_rule_vectors` of each of the 16 presence patterns, weighted by the
    pattern's probability under the soft presence."""
    temperature = config.relaxation_temperature

    @jax.checkpoint
    def vectors(propagated, size, inputs, predicted):
        dt = config.dt
        pose = propagated.S @ se3_exp(-dt * (propagated.T - dt * propagated.W))
        soft = predict_soft_hits(
            pose, size, inputs.origins, inputs.directions, config.target, temperature
        )
        hit = jnp.isfinite(predicted)
        ranges = jnp.where(hit, jnp.where(hit, predicted, 0.0), soft.near_range)
        patterns = jnp.asarray(_PATTERNS)
        probability = jnp.prod(jnp.where(patterns, soft.presence, 1 - soft.presence), axis=1)
        per_pattern = jax.vmap(
            lambda pattern: _rule_vectors(inputs, ranges, pattern, config, temperature)
        )(patterns)
        return tuple(jnp.tensordot(probability, vector, axes=1) for vector in per_pattern)

    return vectors(propagated, size, inputs, predicted)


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


def update(
    state: ObserverState,
    at_step: ObserverState,
    inputs: UpdateInputs,
    config: ObserverConfig,
    gains: Gains,
) -> ObserverState:
    """X[ii+1] from X[ii] (`at_step`, the previous estimate `state` propagated to ii) by the
    thesis's rules (module docstring); the caller (`observer.step_with_estimate`) keeps
    `state` where the input is inactive."""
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
    corrected, new_size = update_state(propagated, at_step.size, inputs, predicted, config, gains)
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
    return new_state


def _push(history: Array, newest: Array) -> Array:
    return jnp.concatenate([newest[None].astype(history.dtype), history[:-1]], axis=0)
