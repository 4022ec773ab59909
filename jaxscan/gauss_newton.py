"""Variant "gauss_newton": a damped Gauss-Newton (Levenberg-Marquardt) step on pose and size.

Each update takes one damped Gauss-Newton step on the 13 parameters of a correction of the
current estimate, x = (theta, delta, ds, domega, dv): R <- R exp(theta^) (body frame),
p <- p + R delta, s <- s + ds, T <- T + (domega, dv) (the body twist), that reduces a
weighted sum of squares over a sliding window of the most recent target rays
(`ObserverConfig.window_size`, `DEFAULT_WINDOW` = 512 from a config file, about
half a pan sweep of a 0.1 m cube at 0.5 m: one revolution's ~35 target rays do not pin the
pose):

- **range residuals** (measured - predicted) / sigma for every window ray the estimate hits,
  each predicted against the corrected estimate propagated back to the ray's own step with
  its own (corrected) twist, as in `jaxscan.robust` (`window_fit.window_poses`): the rays of
  different times are what make the twist observable, so the window is a sliding-window fit
  of pose, size and twist;
  the measured ranges are bias-compensated when `ObserverConfig.bias_model` is set, and sigma
  is that model's sigma(r, theta) at the
  predicted incidence (floored at `range_sigma_floor`), else `range_sigma`;
- **silhouette residuals**: where the scan line leaves the target between two mirror steps
  (`Window.edge_*`: the mid-ray between the last target ray and the first non-target one),
  the estimate's silhouette should pass through that mid-ray. The residual is the ray's
  chord through the estimated target, t_exit - t_entry over the planes of its faces (a convex
  target; negative when the ray misses), divided by `edge_sigma`. Ranges alone cannot tell a
  larger cube farther away from a smaller one nearer when three faces are seen from one side;
  the silhouette can.

Both residuals are Cauchy-weighted (scale `outlier_scale` in units of sigma) so a point of a
neighbouring face, or a miss-assigned edge, does not dominate. The Jacobians come from
`jax.jacfwd` through the ray cast (`jaxscan.raycast` has exact range derivatives). The step
solves (J^T J + lambda diag(J^T J) + mu I) dx = -J^T r with the columns of frozen parameters
removed: orientation is corrected iff R is nonzero, position iff p, size iff s, the angular
twist iff omega and the linear twist iff v. The gains scale the step:
R <- R exp(R_gain theta), p += p_gain R delta, s += s_gain ds, omega += omega_gain domega,
v += v_gain dv (body frame), and the wrench, which the window does not fit, takes the
thesis's form alpha += alpha_gain theta, a += a_gain delta; a gain of 1 applies the whole
Gauss-Newton step. The size is floored at `ObserverConfig.min_size`, else
`GaussNewtonOptions.min_size`. The twist correction has a prior of sigma
`twist_prior_sigma` (0.01 rad/s and m/s) per update: rays at most a window apart observe the
twist weakly and in strong correlation with the pose, and without the prior the twist fit of a
cube rotating 10 deg/s ran away (36 deg mean error; 1.1 deg with it).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxscan import _options
from jaxscan import noise as noise_lib
from jaxscan import observer as obs
from jaxscan.faces import Faces, chord, mesh_faces
from jaxscan.kinematics import RigidState
from jaxscan.lie import so3_exp
from jaxscan.raycast import raycast
from jaxscan.window_fit import window_poses

DEFAULT_WINDOW = 512
"""Measured on the default scene, 3 faces, Hokuyo noise without the walk, from 20 deg, 2 cm,
+30 %: 512 reaches 0.14 deg / 0.28 mm / -0.05 % in 2 s; 1024 was caught at 21 deg."""


class GaussNewtonOptions(eqx.Module):
    """Options of variant "gauss_newton" (see the module docstring).

    Arguments:
        range_sigma: m, the range residuals' sigma without a noise model.
        range_sigma_floor: m, the least sigma taken from a noise model.
        edge_sigma: m, the silhouette residuals' sigma (chord length units).
        outlier_scale: Cauchy scale of both residuals in sigmas (0: plain least squares).
        damping: Levenberg-Marquardt lambda, relative to the diagonal of J^T J.
        edges: use the silhouette residuals.
        min_size: m; the size floor when `ObserverConfig.min_size` is None.
        twist_prior_sigma: rad/s and m/s, the prior sigma of one update's twist correction.
    """

    range_sigma: float = eqx.field(default=0.002, static=True)
    range_sigma_floor: float = eqx.field(default=0.0005, static=True)
    edge_sigma: float = eqx.field(default=0.004, static=True)
    outlier_scale: float = eqx.field(default=3.0, static=True)
    damping: float = eqx.field(default=1e-3, static=True)
    edges: bool = eqx.field(default=True, static=True)
    min_size: float = eqx.field(default=0.005, static=True)
    twist_prior_sigma: float = eqx.field(default=0.01, static=True)

    def __check_init__(self):
        names = ("range_sigma", "range_sigma_floor", "edge_sigma", "damping", "min_size")
        _options.check_positive(self, names + ("twist_prior_sigma",))
        if not self.outlier_scale >= 0:
            raise ValueError(
                f"GaussNewtonOptions.outlier_scale = {self.outlier_scale!r}: must be >= 0"
            )


def default_gains() -> obs.Gains:
    """Orientation, position and size through the screw, a tenth of the step an update."""
    return obs.Gains(R=0.1, omega=0.0, alpha=0.0, p=0.1, v=0.0, a=0.0, s=0.1)


def options_from_dict(values: dict) -> GaussNewtonOptions:
    """GaussNewtonOptions from an `[observer_options]` table (unknown keys are errors)."""
    allowed = {name: float for name in ("range_sigma", "range_sigma_floor", "edge_sigma")}
    allowed |= {"outlier_scale": float, "damping": float, "edges": bool, "min_size": float}
    allowed |= {"twist_prior_sigma": float}
    return _options.build(GaussNewtonOptions, _options.parse_table(values, allowed, "gauss_newton"))


def check_config(config: obs.ObserverConfig) -> None:
    """Raise ValueError unless `config` can run this variant."""
    if config.options is not None and not isinstance(config.options, GaussNewtonOptions):
        raise ValueError(
            f"ObserverConfig.options = {type(config.options).__name__}: variant "
            "'gauss_newton' takes GaussNewtonOptions or None"
        )
    if config.window_size < 1:
        raise ValueError(
            f"ObserverConfig.window_size = {config.window_size}: variant 'gauss_newton' needs "
            f"a window of recent target rays, >= 1 (e.g. {DEFAULT_WINDOW})"
        )
    if config.predictions != "current":
        raise ValueError(
            f"ObserverConfig.predictions = {config.predictions!r}: variant 'gauss_newton' "
            "predicts against the current estimate only ('current')"
        )


N_PARAMETERS = 13


def _corrected(estimate: RigidState, size, x: Float[Array, "13"]) -> tuple[RigidState, Array]:
    rotation = estimate.S[:3, :3]
    pose = (
        estimate.S.at[:3, :3]
        .set(rotation @ so3_exp(x[:3]))
        .at[:3, 3]
        .set(estimate.S[:3, 3] + rotation @ x[3:6])
    )
    return RigidState(S=pose, T=estimate.T + x[7:13], W=estimate.W), size + x[6]


class Residuals(eqx.Module):
    """Whitened residuals of the window and which of them count."""

    values: Float[Array, " M"]
    present: Bool[Array, " M"]


def residuals(
    x: Float[Array, "13"],
    at_step: obs.ObserverState,
    window: obs.Window,
    config: obs.ObserverConfig,
    faces: Faces,
    options: GaussNewtonOptions,
    present: Bool[Array, " M"] | None = None,
) -> Residuals:
    """The window's range and silhouette residuals at the correction `x` (module doc).

    `present` fixes which residuals count (from x = 0), so that the Jacobian is that of a
    fixed set."""
    estimate, size = _corrected(at_step.estimate, at_step.size, x)
    poses = window_poses(estimate, at_step.step, window.steps, config.dt)
    rotation = poses[:, :3, :3]
    position = poses[:, :3, 3]
    origins = jnp.einsum("wji,wj->wi", rotation, window.origins - position)
    directions = jnp.einsum("wji,wj->wi", rotation, window.directions)
    hits = raycast(origins, directions, size * config.target.vertices, config.target.triangles)
    measured = window.measured
    incidence = jax.lax.stop_gradient(hits.incidence)
    if config.bias_model is not None:
        measured = obs.compensate_bias(measured, incidence, config.bias_model)
        known = jnp.isfinite(measured) & jnp.isfinite(incidence)
        sigma = noise_lib.std(
            config.bias_model,
            jnp.where(known, measured, 0.5),
            jnp.where(known, incidence, 0.0),
        )
        sigma = jnp.maximum(jax.lax.stop_gradient(sigma), options.range_sigma_floor)
    else:
        sigma = jnp.full_like(measured, options.range_sigma)
    range_present = jnp.isfinite(measured) & hits.hit & (window.steps >= 0)
    predicted = jnp.where(range_present, hits.range, 0.0)
    range_residual = jnp.where(
        range_present, jnp.where(range_present, measured, 0.0) - predicted, 0.0
    )
    values = [range_residual / sigma]
    masks = [range_present]
    if options.edges:
        edge_origins = jnp.einsum(
            "wji,wej->wei", rotation, window.edge_origins - position[:, None, :]
        )
        edge_directions = jnp.einsum("wji,wej->wei", rotation, window.edge_directions)
        edge_present = (
            window.edge_present
            & (window.edge_known_at <= at_step.step)
            & (window.steps >= 0)[:, None]
        )
        through = chord(edge_origins, edge_directions, faces, size)
        values.append(jnp.where(edge_present, -through, 0.0).reshape(-1) / options.edge_sigma)
        masks.append(edge_present.reshape(-1))
    values = jnp.concatenate(values)
    mask = jnp.concatenate(masks) if present is None else present
    return Residuals(values=jnp.where(mask, values, 0.0), present=mask)


def gauss_newton_step(
    at_step: obs.ObserverState,
    window: obs.Window,
    config: obs.ObserverConfig,
    gains: obs.Gains,
    options: GaussNewtonOptions,
) -> Float[Array, "13"]:
    """The damped Gauss-Newton correction x = (theta, delta, ds, domega, dv) for the window."""
    dtype = at_step.estimate.S.dtype
    faces = mesh_faces(config.target)
    zero = jnp.zeros(N_PARAMETERS, dtype)
    base = residuals(zero, at_step, window, config, faces, options)
    present = base.present

    def whitened(x):
        return residuals(x, at_step, window, config, faces, options, present).values

    jacobian = jax.jacfwd(whitened)(zero)  # (M, 13)
    values = base.values
    if options.outlier_scale > 0:
        weight = 1.0 / (1.0 + (values / options.outlier_scale) ** 2)
        weight = jax.lax.stop_gradient(jnp.where(present, weight, 0.0))
    else:
        weight = present.astype(dtype)

    def block(gain, width):
        return jnp.broadcast_to(gain != 0, (width,))

    active = jnp.concatenate(
        [
            block(gains.R, 3),
            block(gains.p, 3),
            block(gains.s, 1),
            block(gains.omega, 3),
            block(gains.v, 3),
        ]
    ).astype(dtype)
    jacobian = jacobian * active[None, :]
    normal = jnp.einsum("m,mi,mj->ij", weight, jacobian, jacobian)
    diagonal = jnp.diagonal(normal)
    # A prior on the twist correction (sigma `twist_prior_sigma`): within one window the twist
    # is weakly observed (rays at most a window apart) and strongly correlated with the pose.
    prior = jnp.zeros(N_PARAMETERS, dtype).at[7:].set(1.0 / options.twist_prior_sigma**2)
    normal = normal + jnp.diag(options.damping * diagonal + 1e-9 + (1.0 - active) + prior)
    gradient = jnp.einsum("m,mi,m->i", weight, jacobian, values)
    return -jnp.linalg.solve(normal, gradient) * active


def update(
    previous: obs.ObserverState,
    at_step: obs.ObserverState,
    inputs: obs.UpdateInputs,
    config: obs.ObserverConfig,
    gains: obs.Gains,
) -> obs.ObserverState:
    """X[ii+1] from X[ii] (`at_step`): one gain-scaled Gauss-Newton step (module doc)."""
    del previous
    options = config.options if config.options is not None else GaussNewtonOptions()
    dtype = at_step.estimate.S.dtype
    gains = jax.tree.map(lambda gain: jnp.asarray(gain, dtype), gains)
    step = gauss_newton_step(at_step, inputs.window, config, gains, options)
    theta, delta, size_step = step[:3], step[3:6], step[6]
    twist_step = jnp.concatenate([gains.omega * step[7:10], gains.v * step[10:13]])
    propagated = obs.propagate(at_step.estimate, 1, config.dt)
    rotation = propagated.S[:3, :3]
    pose = (
        propagated.S.at[:3, :3]
        .set(rotation @ so3_exp(gains.R * theta))
        .at[:3, 3]
        .set(propagated.S[:3, 3] + gains.p * (rotation @ delta))
    )
    twist = propagated.T + twist_step
    wrench = propagated.W + jnp.concatenate([gains.alpha * theta, gains.a * delta])
    floor = config.min_size if config.min_size is not None else options.min_size
    new_size = jnp.maximum(at_step.size + gains.s * size_step, floor)
    return eqx.tree_at(
        lambda s: (s.estimate, s.size, s.step),
        at_step,
        (RigidState(S=pose, T=twist, W=wrench), new_size, inputs.step + 1),
    )
