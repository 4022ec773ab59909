"""Variant "robust": the thesis observer's structure with updates that survive sensor noise.

The thesis (eq. 4.25-4.39) takes a plane normal from three points of u(ii), a few millimetres
apart, and compares ranges of four rays. Under the Hokuyo noise (sigma ~ 2 mm, a -18 mm
head-on bias) such normals are mostly noise (THESIS-NOTES, "Measured on a reference
implementation"). This variant keeps the thesis's shape (one correction per update step,
through the screw, twist and wrench, scaled by the same gains R, omega, alpha, p, v, a, s) and
changes what the corrections are computed from. The fit's math is shared with the recursive
variant and lives in `jaxscan.window_fit` (its module docstring has the rows and weights);
this module runs it on a window every update:

- **A window of measured points.** Each update sees the `window_size` most recent target
  rays (`UpdateInputs.window`, newest first; set `ObserverConfig.window_size`;
  `DEFAULT_WINDOW` = 1024 from a config file: about 30 revolutions of a 0.1 m cube at
  0.5 m). Each ray is put into the estimated body frame {B} at *its own* time step: the
  estimate propagated back with its own twist (`observer.propagate` with a negative step
  count), so a moving target's points line up as well as its estimated motion allows
  (`window_fit.window_points`).
- **Bias compensation.** With `ObserverConfig.bias_model` set, measured ranges are corrected
  by the model's mean mu(r, theta) at the predicted incidence (`observer.compensate_bias`).
- **Faces from the prediction.** Each ray is assigned to the face (`faces.mesh_faces`: the
  coplanar triangles) that the estimate's ray cast hits; rays the estimate misses are left
  out.
- **Least-squares normals** (`window_fit.fit_planes`): per face, a plane fitted to its
  points about the predicted normal, then refitted with Cauchy weights (`outlier_scale`)
  that discount a neighbouring face's points; the fitted normal's error shrinks like
  1/sqrt(points).
- **One least squares for the pose and size** (`window_fit.pose_rows`,
  `window_fit.silhouette_rows`, `window_fit.solve_pose`): rows of the faces' normals, their
  plane offsets and the silhouettes, each weighted by its information, solved for a
  body-frame rotation, translation and size step (theta, dp, ds) and applied by the gains
  (`window_fit.correct`). The silhouettes separate position along the common diagonal of
  three faces from size, and observe a lone face's lateral position and the rotation about
  its normal (`silhouette_orientation`; issue 9's comparison, one face, noise, from 20 deg,
  2 cm, +30 %: final orientation 2.41 deg before they entered the rotation, 0.21 deg with
  them).
- **Twist from plane rates** (`window_fit.twist_error`): how the fitted planes (and
  silhouettes) still move across the window, whose rays were put into {B} with the
  estimated twist, is that twist's error: omega += omega_gain omega_e, v += v_gain v_e. The
  thesis's twist paths integrate the pose correction instead (omega += gain theta), which
  with a window that lags its target was measured fragile (issue 8: 1.07-1.7 deg on a cube
  rotating at 10 deg/s, some runs diverging); measuring the rate makes the twist path a
  plain first-order loop. The twist correction is gated by the update's own misfit
  (`window_fit.fit_gate`: `twist_gate_angle`, `twist_gate_length`).
- **A size floor**: s >= `ObserverConfig.min_size` if set, else `RobustOptions.min_size`.

Gains are fractions of the least-squares correction applied per update: 1 applies all of it;
about 926 updates per second on the default scene, so 0.02 is a time constant of ~50 ms.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxscan import _options, window_fit
from jaxscan import observer as obs
from jaxscan.faces import mesh_faces


class RobustOptions(window_fit.FitOptions):
    """Options of variant "robust" (see the module docstring): `window_fit.FitOptions`,
    with their defaults."""


DEFAULT_WINDOW = 1024
"""About 30 revolutions of a 0.1 m cube at 0.5 m (measured: 0.16 deg / -0.03 % at 5 s with
Hokuyo noise without the walk, against 0.24 deg with 512 and 0.97 deg with 256)."""


def default_gains() -> obs.Gains:
    """Orientation and size through the screw, 2% of the least-squares correction an update."""
    return obs.Gains(R=0.02, omega=0.0, alpha=0.0, p=0.0, v=0.0, a=0.0, s=0.02)


def options_from_dict(values: dict) -> RobustOptions:
    """RobustOptions from an `[observer_options]` table (unknown keys are errors)."""
    return _options.build(RobustOptions, _options.parse_table(values, OPTION_TYPES, "robust"))


OPTION_TYPES = window_fit.OPTION_TYPES
"""The `[observer_options]` keys of RobustOptions and their types."""


def check_config(config: obs.ObserverConfig) -> None:
    """Raise ValueError unless `config` can run this variant."""
    if config.options is not None and not isinstance(config.options, RobustOptions):
        raise ValueError(
            f"ObserverConfig.options = {type(config.options).__name__}: variant 'robust' "
            "takes RobustOptions or None"
        )
    if config.window_size < 1:
        raise ValueError(
            f"ObserverConfig.window_size = {config.window_size}: variant 'robust' needs a "
            f"window of recent target rays, >= 1 (e.g. {DEFAULT_WINDOW})"
        )
    if config.predictions != "current":
        raise ValueError(
            f"ObserverConfig.predictions = {config.predictions!r}: variant 'robust' predicts "
            "against the current estimate only ('current')"
        )


def _gains_like(gains: obs.Gains, dtype) -> obs.Gains:
    return jax.tree.map(lambda gain: jnp.asarray(gain, dtype), gains)


def update(
    previous: obs.ObserverState,
    at_step: obs.ObserverState,
    inputs: obs.UpdateInputs,
    config: obs.ObserverConfig,
    gains: obs.Gains,
) -> obs.ObserverState:
    """X[ii+1] from X[ii] (`at_step`) with the window's face planes (module docstring)."""
    del previous
    options = config.options if config.options is not None else RobustOptions()
    dtype = at_step.estimate.S.dtype
    gains = _gains_like(gains, dtype)
    faces = mesh_faces(config.target)
    seen = window_fit.window_points(at_step, inputs.window, config, faces)
    n_slots = faces.label.shape[0]
    membership = (seen.face[:, None] == jnp.arange(n_slots)[None, :]) & seen.present[:, None]
    planes = window_fit.fit_planes(
        seen.points,
        membership.astype(dtype),
        faces.normal,
        options.flat_length,
        options.outlier_scale,
    )
    count = jnp.sum(membership, axis=0)
    used = count >= options.min_face_points
    weight = jnp.where(used, planes.weight, 0.0)
    system, rhs = window_fit.pose_rows(at_step, planes, faces, weight, config, options)
    active = window_fit.active_unknowns(gains, dtype)
    edges = None
    if options.edges:
        edge_jacobian, edge_error, edge_weight, edge_times = window_fit.silhouette_rows(
            at_step, inputs.window, seen, faces, options, config.dt, config.target
        )
        if not options.silhouette_orientation:
            edge_jacobian = edge_jacobian.at[:, :3].set(0.0)
        edge_jacobian = edge_jacobian * active[None, :]
        system = system + jnp.einsum("e,ei,ej->ij", edge_weight, edge_jacobian, edge_jacobian)
        rhs = rhs + jnp.einsum("e,ei,e->i", edge_weight, edge_jacobian, edge_error)
        edges = (edge_jacobian, edge_error, edge_weight, edge_times)
    solution = window_fit.solve_pose(system, rhs, active, planes, weight, options)

    # Twist: the rate at which the fitted planes (and silhouettes) still move across the
    # window, whose rays were put into {B} with the estimated motion, is the twist's error.
    twist_error = window_fit.twist_error(
        at_step, inputs.window, seen, planes, faces, weight, config, options, edges, solution
    )
    new_state, _, _ = window_fit.correct(
        at_step, inputs.step, solution, twist_error, config, options, gains
    )
    return new_state
