"""The windowed least-squares fit the observer variants share: face planes, rows, solves.

One update of the robust variant (`jaxscan.robust`), in pieces: the window's rays in the
estimated body frame {B}, one plane per face fitted to their points, how those planes move
across the window, and from them one least squares for the pose and size and one for the
twist, the misfit gate and the correction by the gains. The recursive variant
(`jaxscan.recursive`) reads the same planes and plane rates from per-face sums
(`jaxscan.face_sums`, which return `FacePlanes` and `FaceRates`) and solves the same least
squares (`pose_rows`, `silhouette_chords`, `solve_pose`, `plane_rate_rows`, `solve_twist`,
`fit_gate`, `correct`); the Gauss-Newton variant (`jaxscan.gauss_newton`) takes its window's
poses from `window_poses`. Options: `FitOptions` (`robust.RobustOptions` and
`recursive.RecursiveOptions` extend it). The variants import this module, not each other.

- **The window in {B}.** Each ray is put into the estimated body frame at *its own* time
  step: the estimate propagated back with its own twist (`window_poses`:
  `observer.propagate` with a negative step count), so a moving target's points line up as
  well as its estimated motion allows. Each ray is assigned to the face (`faces.mesh_faces`:
  the coplanar triangles) that the estimate's ray cast hits; rays the estimate misses are
  left out (`window_points`).
- **Least-squares normals** (`fit_planes`). Per face, the measured plane is fitted to its
  points by least squares: the normal is the predicted face normal n tilted by delta in its
  tangent plane, minimising sum ((n + delta) . (q - c))^2 about the centroid c, with a
  damping of `flat_length`^2 so a direction along which the points do not spread (a single
  scan line) does not tilt the normal. A second, reweighted pass (Cauchy weights of scale
  `outlier_scale`) discounts points that belong to a neighbouring face (near edges, with the
  estimate off). The fitted normal's error shrinks like 1/sqrt(points).
- **One least squares for the pose and size** (`pose_rows`, `silhouette_rows`,
  `solve_pose`). The correction (theta, dp, ds) (a body-frame rotation, a body-frame
  translation, a size step; 7 unknowns, frozen ones (zero gains) left out,
  `active_unknowns`) minimises three kinds of rows, each weighted by its information:
  - *normals*: the rotation theta should turn each predicted normal n_f into its fitted one
    m_f, (I - n_f n_f^T) theta = n_f x m_f, weighted by the face's point count x tangent
    spread / `range_sigma`^2. The pi/4 rule of eq. 4.27 (`ObserverConfig.quarter_pi_rule`)
    applies per face: a fitted normal more than 45 deg from its predicted one flips that
    face's row. With least-squares normals this only fires for large errors, where it turns
    the estimate towards the nearest symmetric equivalent, as the thesis intends; with noise
    it no longer fires at the true pose (the thesis's 3-point normals did, 18% of updates),
    so it is kept on.
  - *plane offsets* (the measurement model): a face's plane at size s is n_f . x = s h_f in
    {B}; moving the target by dp and growing it by ds moves the measured plane offset by
    e_f = n_f . dp + h_f ds (h_f = d offset / d s, the derivative of the range model with
    respect to size per unit of n_f . d; replaces the case-dependent signs of eq.
    4.37/4.38), weighted by point count / `range_sigma`^2.
  - *silhouettes* (`silhouette_chords`): where the scan line leaves the target between two
    mirror steps (`Window.edge_*`), the estimate's silhouette should pass through the
    mid-ray, i.e. that ray's chord through the estimated target (`faces.chord`) should be 0;
    Jacobian with respect to (theta, dp, ds) exact (`jax.jacfwd` of the chord, 12 planes, no
    ray cast), weighted by 1 / `edge_sigma`^2 with Cauchy weights of 3 `edge_sigma`. With
    three faces seen from one side, position along their common diagonal and size are not
    separable from planes alone (a larger cube moved away fits the same planes); with one
    face its lateral position and the rotation about its normal are not observed by planes
    at all: the silhouettes separate and observe them (`silhouette_orientation`).
  R <- R exp(R_gain theta^) (the body-frame form of eq. 4.29), alpha += alpha_gain theta,
  p += p_gain R dp, a += a_gain dp, s += s_gain ds (`correct`). The damping (`damping`,
  relative, with a floor of `min_face_points` points) keeps unobserved directions at 0 and
  makes an update without points a small step.
- **Twist from plane rates** (`twist_error`). The window's rays were put into {B} with the
  estimated twist, so if that twist is off by (omega_e, v_e) (body frame), each face's
  fitted plane still moves across the window: its normal turns at omega_e x n and its
  offset from the {B} origin changes at n . v_e (first order). `fit_rates` fits every face's
  plane as a linear function of time (tilt, tilt rate, offset, offset rate; the rates damped
  below `rate_time` of time spread), and (omega_e, v_e) solve the same kind of least squares
  as the pose (`plane_rate_rows`, `solve_twist`; silhouettes add their rows to v_e):
  omega += omega_gain omega_e, v += v_gain v_e. While the estimate does not yet fit its
  window (faces sliding into place after a large initial error) plane rates measure that,
  not the target's motion, so the twist correction is gated by the update's own misfit
  (`fit_gate`: `twist_gate_angle`, `twist_gate_length`).
- **A size floor**: s >= `ObserverConfig.min_size` if set, else `FitOptions.min_size`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxscan import _options
from jaxscan import observer as obs
from jaxscan.faces import (
    Faces,
    chord,
    feature_distance,
    outline_feature,
    tangent_basis,
)
from jaxscan.kinematics import RigidState
from jaxscan.lie import hat, so3_exp
from jaxscan.mesh import Mesh
from jaxscan.raycast import Hits, raycast


class FitOptions(eqx.Module):
    """Options of the windowed fit, shared by robust and recursive (see the module
    docstring; `robust.RobustOptions`, `recursive.RecursiveOptions`).

    Arguments:
        min_face_points: points a face needs before its plane is used.
        flat_length: m; point spread below which a direction does not tilt a fitted normal.
        outlier_scale: m; Cauchy scale of the reweighted plane fit (0: one unweighted pass).
        damping: relative damping of the orientation and position/size least squares.
        min_size: m; the size floor when `ObserverConfig.min_size` is None.
        edges: add the silhouette rows to the position/size least squares.
        range_sigma: m, the sigma of one measured point along its face's normal.
        edge_sigma: m, the sigma of a silhouette chord (see `faces.chord`).
        rate_time: s; the window's time spread below which a face's tilt and offset rates
            (the twist paths' measurement) are damped towards 0.
        twist_gate_angle, twist_gate_length: rad, m; the twist paths act only once the
            estimate fits its window: their correction is scaled by
            exp(-(|theta| / angle)^2 - (|dp|^2 + ds^2) / length^2), theta, dp, ds the
            update's full orientation, position and size corrections. Before that, plane
            rates measure faces still sliding into place, not the target's motion.
        silhouette_orientation: let the silhouette rows correct the orientation too (they
            see the rotation about a lone face's normal, which planes cannot).
        silhouette_distance: measure a silhouette mid-ray by its signed distance from the
            estimate's outline (`faces.silhouette_distance`) instead of its chord through
            the estimate (`faces.chord`).
    """

    min_face_points: int = eqx.field(default=6, static=True)
    flat_length: float = eqx.field(default=0.003, static=True)
    outlier_scale: float = eqx.field(default=0.005, static=True)
    damping: float = eqx.field(default=1e-3, static=True)
    min_size: float = eqx.field(default=0.005, static=True)
    edges: bool = eqx.field(default=True, static=True)
    range_sigma: float = eqx.field(default=0.002, static=True)
    edge_sigma: float = eqx.field(default=0.004, static=True)
    rate_time: float = eqx.field(default=0.1, static=True)
    twist_gate_angle: float = eqx.field(default=0.02, static=True)
    twist_gate_length: float = eqx.field(default=0.002, static=True)
    silhouette_orientation: bool = eqx.field(default=True, static=True)
    silhouette_distance: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        if not (isinstance(self.min_face_points, int) and self.min_face_points >= 3):
            raise ValueError(
                f"{type(self).__name__}.min_face_points = {self.min_face_points!r}: must be an "
                "int >= 3"
            )
        _options.check_positive(
            self,
            (
                "flat_length",
                "damping",
                "min_size",
                "range_sigma",
                "edge_sigma",
                "rate_time",
                "twist_gate_angle",
                "twist_gate_length",
            ),
        )
        if not self.outlier_scale >= 0:
            raise ValueError(
                f"{type(self).__name__}.outlier_scale = {self.outlier_scale!r}: must be >= 0 m"
            )


OPTION_TYPES = {"min_face_points": int, "flat_length": float, "outlier_scale": float}
OPTION_TYPES |= {"damping": float, "min_size": float, "edges": bool}
OPTION_TYPES |= {"range_sigma": float, "edge_sigma": float, "rate_time": float}
OPTION_TYPES |= {"twist_gate_angle": float, "twist_gate_length": float}
OPTION_TYPES |= {"silhouette_orientation": bool, "silhouette_distance": bool}
"""The `[observer_options]` keys of FitOptions and their types."""


class WindowPoints(eqx.Module):
    """The window's rays seen from the estimate: body-frame points and their faces.

    Attributes:
        points: (W,3) measured points in {B} of the estimate at each ray's step, m (0 where
            absent).
        present: (W,) the ray is measured, predicted to hit, and not padding.
        face: (W,) the face label (`Faces.label`) of the predicted hit (0 where absent).
        hits: the prediction's `Hits` in {B}, (W,).
        origins, directions: (W,3) the rays in {B}.
        measured: (W,) the measured ranges used (bias-compensated if asked), m.
        rotation, position: (W,3,3), (W,3) the estimated pose at each ray's step.
    """

    points: Float[Array, "W 3"]
    present: Bool[Array, " W"]
    face: Int[Array, " W"]
    hits: Hits
    origins: Float[Array, "W 3"]
    directions: Float[Array, "W 3"]
    measured: Float[Array, " W"]
    rotation: Float[Array, "W 3 3"]
    position: Float[Array, "W 3"]


def window_poses(
    estimate: RigidState, now: Int[Array, ""], steps: Int[Array, " W"], dt: float
) -> Float[Array, "W 4 4"]:
    """The estimated pose at each of `steps`, propagated from `now` with its own motion."""
    count = steps.shape[0]
    broadcast = jax.tree.map(lambda x: jnp.broadcast_to(x, (count,) + x.shape), estimate)
    return obs.propagate(broadcast, steps - now, dt).S


def window_points(
    at_step: obs.ObserverState, window: obs.Window, config: obs.ObserverConfig, faces: Faces
) -> WindowPoints:
    """Put the window's rays into {B} at their own steps, predict, and measure points."""
    poses = window_poses(at_step.estimate, at_step.step, window.steps, config.dt)
    rotation = poses[:, :3, :3]
    position = poses[:, :3, 3]
    origins = jnp.einsum("wji,wj->wi", rotation, window.origins - position)
    directions = jnp.einsum("wji,wj->wi", rotation, window.directions)
    hits = raycast(
        origins, directions, at_step.size * config.target.vertices, config.target.triangles
    )
    measured = window.measured
    if config.bias_model is not None:
        measured = obs.compensate_bias(measured, hits.incidence, config.bias_model)
    present = jnp.isfinite(measured) & hits.hit & (window.steps >= 0)
    safe = jnp.where(present, measured, 0.0)
    points = origins + safe[:, None] * directions
    face = faces.label[jnp.maximum(hits.triangle, 0)]
    return WindowPoints(
        points=jnp.where(present[:, None], points, 0.0),
        present=present,
        face=jnp.where(present, face, 0),
        hits=hits,
        origins=origins,
        directions=directions,
        measured=measured,
        rotation=rotation,
        position=position,
    )


class FacePlanes(eqx.Module):
    """Least-squares planes of the measured points of each face (one entry per triangle
    slot; only face representatives, `Faces.label[t] == t`, can have points).

    Attributes:
        weight: (T,) sum of the points' weights (the point count for unit weights).
        centroid: (T,3) weighted centroid of the face's points in {B}, m.
        normal: (T,3) fitted unit normal, the predicted face normal tilted.
        tilt_angle: (T,) angle between fitted and predicted normal, rad.
        point_weight: (W,T) the weight of each point in each face's final pass (membership
            times the Cauchy weights).
        spread: (T,) the points' mean squared distance from the centroid per tangent
            direction, m^2 (what a normal's information grows with).
    """

    weight: Float[Array, " T"]
    centroid: Float[Array, "T 3"]
    normal: Float[Array, "T 3"]
    tilt_angle: Float[Array, " T"]
    point_weight: Float[Array, "W T"]
    spread: Float[Array, " T"]


def fit_planes(
    points: Float[Array, "W 3"],
    membership: Float[Array, "W T"],
    face_normals: Float[Array, "T 3"],
    flat_length: float,
    outlier_scale: float = 0.0,
) -> FacePlanes:
    """Fit one plane per face to the points with `membership` weights (see module doc).

    Arguments:
        points: (W,3) points, m.
        membership: (W,T) weight of point w in face t (0/1 for a hard assignment).
        face_normals: (T,3) predicted unit normals (the linearisation point of the fit).
        flat_length: m, the damping length of the tilt.
        outlier_scale: m, Cauchy scale of a second, reweighted pass (0: none).
    """
    basis = tangent_basis(face_normals)  # (T, 2, 3)
    dtype = points.dtype
    eye2 = jnp.eye(2, dtype=dtype)

    def solve(weights):
        total = jnp.sum(weights, axis=0)
        safe_total = jnp.maximum(total, 1e-12)
        centroid = jnp.einsum("wt,wk->tk", weights, points) / safe_total[:, None]
        deviation = points[:, None, :] - centroid[None, :, :]  # (W, T, 3)
        along_normal = jnp.einsum("wtk,tk->wt", deviation, face_normals)
        along_tangent = jnp.einsum("wtk,tjk->wtj", deviation, basis)
        spread = jnp.einsum("wt,wti,wtj->tij", weights, along_tangent, along_tangent)
        coupling = jnp.einsum("wt,wti,wt->ti", weights, along_tangent, along_normal)
        spread = spread / safe_total[:, None, None]
        tangent_variance = 0.5 * (spread[:, 0, 0] + spread[:, 1, 1])
        spread = spread + flat_length**2 * eye2
        coupling = coupling / safe_total[:, None]
        delta = -jnp.linalg.solve(spread, coupling[..., None])[..., 0]  # (T, 2)
        tilted = face_normals + jnp.einsum("ti,tik->tk", delta, basis)
        normal = tilted / jnp.linalg.norm(tilted, axis=-1, keepdims=True)
        tilt = jnp.arctan(jnp.sqrt(jnp.sum(delta * delta, axis=-1)))
        residual = jnp.einsum("wtk,tk->wt", deviation, normal)
        planes = FacePlanes(
            weight=total,
            centroid=centroid,
            normal=normal,
            tilt_angle=tilt,
            point_weight=weights,
            spread=tangent_variance,
        )
        return planes, residual

    planes, residual = solve(membership)
    if outlier_scale > 0:
        cauchy = 1.0 / (1.0 + (residual / outlier_scale) ** 2)
        planes, _ = solve(membership * jax.lax.stop_gradient(cauchy))
    return planes


class FaceRates(eqx.Module):
    """How each face's fitted plane moves across the window (the twist paths' measurement).

    Attributes:
        normal_rate: (T,3) d(normal)/dt in {B}, 1/s, perpendicular to the predicted normal.
        offset_rate: (T,) d(offset from the {B} origin)/dt, m/s.
        time_variance: (T,) the weighted variance of the points' times, s^2.
        information: optional (T,3,3): per face, the information (times the range variance)
            of (the normal rate in the face's `tangent_basis`, the offset rate), with the
            fit's tilt and offset marginalised out; None: `plane_rate_rows` weighs each face
            by its weight, time variance and spread, as if those were uncorrelated.
    """

    normal_rate: Float[Array, "T 3"]
    offset_rate: Float[Array, " T"]
    time_variance: Float[Array, " T"]
    information: Float[Array, "T 3 3"] | None = None


def rate_damping(flat_length: float, rate_time: float, dtype) -> Float[Array, "6"]:
    """The diagonal damping of the plane-rate fit's six unknowns (tilt (2), normal rate (2),
    offset, offset rate; `fit_rates`, `face_sums.face_rates`): tilts by `flat_length`^2,
    rates by that times `rate_time`^2, the offset barely, the offset rate by `rate_time`^2."""
    tilt_damping = flat_length**2
    return jnp.asarray(
        [
            tilt_damping,
            tilt_damping,
            tilt_damping * rate_time**2,
            tilt_damping * rate_time**2,
            1e-9,
            rate_time**2,
        ],
        dtype,
    )


def fit_rates(
    points: Float[Array, "W 3"],
    times: Float[Array, " W"],
    planes: FacePlanes,
    face_normals: Float[Array, "T 3"],
    flat_length: float,
    rate_time: float,
) -> FaceRates:
    """Fit each face's plane as a linear function of time over the window.

    Per face, with q' = q - c (the plane fit's centroid) and tau = t - (the points' mean
    time), the plane (n + delta + tau rho) . q' = d0 + tau d1 (delta, rho in the tangent
    plane of the predicted normal n) is fitted in least squares with the plane fit's point
    weights: six unknowns, the tilts damped by `flat_length`^2 (as in `fit_planes`), the
    tilt rates by `flat_length`^2 `rate_time`^2 and the offset rate by `rate_time`^2, so a
    window with less time spread than `rate_time` measures no rate.
    The rates come back about the {B} origin: the offset n . x of the moving plane
    changes at d1 + rho . c.

    Arguments:
        points: (W,3) points in {B} at their own steps, m.
        times: (W,) each point's time relative to the update, s (<= 0).
        planes: `fit_planes`'s result (centroids and point weights).
        face_normals: (T,3) predicted unit normals.
        flat_length: m; rate_time: s (see above).
    """
    basis = tangent_basis(face_normals)  # (T, 2, 3)
    dtype = points.dtype
    weights = planes.point_weight
    total = jnp.maximum(jnp.sum(weights, axis=0), 1e-12)
    mean_time = jnp.einsum("wt,w->t", weights, times) / total
    tau = times[:, None] - mean_time[None, :]  # (W, T)
    deviation = points[:, None, :] - planes.centroid[None, :, :]  # (W, T, 3)
    tangent = jnp.einsum("wtk,tjk->wtj", deviation, basis)  # (W, T, 2)
    ones = jnp.ones_like(tau)
    features = jnp.concatenate(
        [tangent, tau[..., None] * tangent, -ones[..., None], -tau[..., None]], axis=-1
    )  # (W, T, 6)
    target = -jnp.einsum("wtk,tk->wt", deviation, face_normals)
    system = jnp.einsum("wt,wti,wtj->tij", weights, features, features) / total[:, None, None]
    rhs = jnp.einsum("wt,wti,wt->ti", weights, features, target) / total[:, None]
    damping = rate_damping(flat_length, rate_time, dtype)
    solution = jnp.linalg.solve(system + jnp.diag(damping), rhs[..., None])[..., 0]
    normal_rate = jnp.einsum("ti,tik->tk", solution[:, 2:4], basis)
    offset_rate = solution[:, 5] + jnp.einsum("tk,tk->t", normal_rate, planes.centroid)
    time_variance = jnp.einsum("wt,wt->t", weights, tau * tau) / total
    return FaceRates(normal_rate=normal_rate, offset_rate=offset_rate, time_variance=time_variance)


def silhouette_rows(
    at_step: obs.ObserverState,
    window: obs.Window,
    seen: WindowPoints,
    faces: Faces,
    options: FitOptions,
    dt: float,
    target: Mesh | None = None,
):
    """Rows of the pose/size least squares from the window's silhouette mid-rays: the chord
    of each through the estimate should be 0 (`faces.chord`). Jacobian (E,7) with respect to
    (theta, dp in {B}, ds) (theta: a body-frame rotation, to first order), residual -chord,
    Cauchy weights of scale 3 edge sigmas; and each row's time relative to the update, s."""
    origins = jnp.einsum(
        "wji,wej->wei", seen.rotation, window.edge_origins - seen.position[:, None]
    )
    directions = jnp.einsum("wji,wej->wei", seen.rotation, window.edge_directions)
    present = (
        window.edge_present & (window.edge_known_at <= at_step.step) & (window.steps >= 0)[:, None]
    ).reshape(-1)
    origins = origins.reshape(-1, 3)
    directions = directions.reshape(-1, 3)
    times = jnp.repeat(window.steps - at_step.step, 2).astype(origins.dtype) * dt
    jacobian, error, weight = silhouette_chords(
        origins, directions, present, faces, at_step.size, options, target=target
    )
    return jacobian, error, weight, times


def silhouette_chords(
    origins: Float[Array, "E 3"],
    directions: Float[Array, "E 3"],
    present: Bool[Array, " E"],
    faces: Faces,
    size: Float[Array, ""],
    options: FitOptions,
    weight_gradient: bool = False,
    target: Mesh | None = None,
    sigma_scale: Float[Array, " E"] | None = None,
    gaps: tuple[Float[Array, "E 3"], Float[Array, "E 3"]] | None = None,
    gap_floor: float = 0.0,
) -> tuple[Float[Array, "E 7"], Float[Array, " E"], Float[Array, " E"]]:
    """Silhouette rows of mid-rays in {B} (m, unit): Jacobian (E,7) of their chords through
    the estimate of `size` with respect to (theta, dp, ds), residual -chord (m), and weight
    (Cauchy of scale 3 edge sigmas over edge_sigma^2, 1/m^2); all 0 where not `present`.
    `weight_gradient`: differentiate through the Cauchy weight too (False: the weight is a
    constant of the reweighted fit, as in the robust variant's window fit; the recursive variant
    weighs each row once and wants the exact derivative of its run). With
    `options.silhouette_distance` the rows measure the mid-ray's signed distance from the
    outline of `target` (the unit mesh, required then) instead of its chord.
    `sigma_scale` (E,), >= 1: each row's edge sigma is edge_sigma times it (None: 1;
    `observer.EdgeRays.sigma_scale`).
    `gaps` (with `options.silhouette_distance`): each mid-ray's pair, as (origin, direction)
    of the neighbour's ray minus the other's, in {B} (`observer.EdgeRays.origin_gaps`,
    `direction_gaps`). The mid-ray's place on the outline is uniform over the pair's gap
    *across the outline* (the difference of the two rays' distances from the outline feature
    nearest the mid-ray), so its sigma is that gap over sqrt(12), in quadrature with
    `gap_floor` (m), times `sigma_scale` (then the run factor only); `edge_sigma` is used
    only where that is zero (a zero gap with a zero floor).
    A pair one revolution apart next to an outline edge across the scan lines (a vertical
    edge under a horizontal scan plane) differs only by the pan's drift there: its mid-ray
    pins the edge where the fixed beam grid's in-line mid-rays, the same every revolution,
    leave it anywhere in one mirror step."""
    if options.silhouette_distance and target is None:
        raise ValueError("silhouette_chords: silhouette_distance needs the target mesh")

    if options.silhouette_distance:
        # The outline's feature nearest each mid-ray, picked once; the rows differentiate
        # its distance only (the same derivative, `faces.silhouette_distance`).
        feature = outline_feature(origins, directions, target, size)

    def chords(x):
        # Rotating the target by theta and moving it by dp is turning and moving the rays the
        # other way in its frame: exp(-theta^) (o - dp), to first order.
        moved = origins - x[3:6]
        turned = moved - jnp.cross(x[:3], moved)
        turned_directions = directions - jnp.cross(x[:3], directions)
        if options.silhouette_distance:
            return -feature_distance(turned, turned_directions, *feature, size + x[6])
        return chord(turned, turned_directions, faces, size + x[6])

    zero = jnp.zeros(7, origins.dtype)
    values = chords(zero)
    jacobian = jax.jacfwd(chords)(zero)  # (E, 7)
    error = jnp.where(present, -values, 0.0)
    if gaps is not None and options.silhouette_distance:
        origin_gaps, direction_gaps = gaps
        ends = [
            feature_distance(
                origins + sign * origin_gaps, directions + sign * direction_gaps, *feature, size
            )
            for sign in (-0.5, 0.5)
        ]
        across = ends[1] - ends[0]
        variance = across * across / 12.0 + gap_floor**2
        # Double where: a zero gap with a zero floor (or an absent row) has a finite gradient.
        usable = present & (variance > 0)
        sigma = jnp.where(usable, jnp.sqrt(jnp.where(usable, variance, 1.0)), options.edge_sigma)
        if sigma_scale is not None:
            sigma = sigma * sigma_scale
    else:
        sigma = options.edge_sigma if sigma_scale is None else options.edge_sigma * sigma_scale
    cauchy = 1.0 / (1.0 + (error / (3.0 * sigma)) ** 2)
    if not weight_gradient:
        cauchy = jax.lax.stop_gradient(cauchy)
    weight = jnp.where(present, cauchy, 0.0) / sigma**2
    return jnp.where(present[:, None], jacobian, 0.0), error, weight


def twist_error(
    at_step: obs.ObserverState,
    window: obs.Window,
    seen: WindowPoints,
    planes: FacePlanes,
    faces: Faces,
    weight: Float[Array, " T"],
    config: obs.ObserverConfig,
    options: FitOptions,
    edges,
    solution: Float[Array, "7"],
) -> Float[Array, "6"]:
    """The body-frame twist error (omega, v) from the faces' plane rates, in least squares.

    A face's normal turns at omega x n and its offset from the {B} origin changes at n . v
    when the estimated twist is off by (omega, v) (first order): rows (I - n n^T) omega =
    n x n_dot and n . v = offset_dot, weighted by their information (points x time variance
    (x tangent spread for the normal) / sigma^2) (`plane_rate_rows`). A silhouette row's
    residual after the update's correction `solution` grows like tau J_p v with its time tau
    from the rows' mean time (J_p: its position columns). Damped with a floor of
    `min_face_points` points (`solve_twist`).
    """
    dtype = seen.points.dtype
    times = (window.steps - at_step.step).astype(dtype) * config.dt
    rates = fit_rates(
        seen.points, times, planes, faces.normal, options.flat_length, options.rate_time
    )
    system, rhs = plane_rate_rows(rates, planes, faces, weight, options)
    if edges is not None:
        jacobian, error, edge_weight, edge_times = edges
        residual = error - jacobian @ solution
        mean_time = jnp.sum(edge_weight * edge_times) / jnp.maximum(jnp.sum(edge_weight), 1e-12)
        tau = edge_times - mean_time
        # Silhouettes inform v only: their rotation rates were measured to make the
        # orientation noisier (1 face translating at 5 mm/s: 1.9 deg against 1.2 deg).
        rate_jacobian = tau[:, None] * jacobian[:, :6]
        rate_jacobian = rate_jacobian.at[:, :3].set(0.0)
        system = system + jnp.einsum("e,ei,ej->ij", edge_weight, rate_jacobian, rate_jacobian)
        rhs = rhs + jnp.einsum("e,ei,e->i", edge_weight, rate_jacobian, residual)
    return solve_twist(system, rhs, planes, weight, options)


def plane_rate_rows(
    rates: FaceRates,
    planes: FacePlanes,
    faces: Faces,
    weight: Float[Array, " T"],
    options: FitOptions,
) -> tuple[Float[Array, "6 6"], Float[Array, "6"]]:
    """The normal equations (6,6), (6,) in the twist error (omega, v) (body frame, rad/s,
    m/s) of the faces' plane rates (`twist_error`), face weights `weight` (T,)."""
    dtype = rates.normal_rate.dtype
    sigma2 = options.range_sigma**2
    if rates.information is not None:
        return _plane_rate_rows_information(rates, faces, weight, sigma2)
    eye3 = jnp.eye(3, dtype=dtype)
    outer = faces.normal[:, :, None] * faces.normal[:, None, :]
    normal_weight = weight * rates.time_variance * planes.spread / sigma2
    offset_weight = weight * rates.time_variance / sigma2
    system = jnp.zeros((6, 6), dtype)
    system = system.at[:3, :3].set(jnp.einsum("t,tij->ij", normal_weight, eye3 - outer))
    system = system.at[3:, 3:].set(jnp.einsum("t,tij->ij", offset_weight, outer))
    rhs = jnp.concatenate(
        [
            jnp.einsum("t,tk->k", normal_weight, jnp.cross(faces.normal, rates.normal_rate)),
            jnp.einsum("t,tk,t->k", offset_weight, faces.normal, rates.offset_rate),
        ]
    )
    return system, rhs


def _plane_rate_rows_information(rates: FaceRates, faces: Faces, weight, sigma2):
    """`plane_rate_rows` with each face's rate information matrix: rows H (3,6) per face,
    the tangent normal rate -B (omega x n)... = -B [n]x omega and the offset rate n . v."""
    dtype = rates.normal_rate.dtype
    basis = tangent_basis(faces.normal)  # (T, 2, 3)
    used = (weight > 0).astype(dtype)
    rows = jnp.zeros((faces.normal.shape[0], 3, 6), dtype)
    rows = rows.at[:, :2, :3].set(-jnp.einsum("tai,tij->taj", basis, hat(faces.normal)))
    rows = rows.at[:, 2, 3:].set(faces.normal)
    measured = jnp.concatenate(
        [jnp.einsum("tai,ti->ta", basis, rates.normal_rate), rates.offset_rate[:, None]], axis=-1
    )
    information = rates.information * (used / sigma2)[:, None, None]
    weighted_rows = jnp.einsum("tab,tbj->taj", information, rows)
    system = jnp.einsum("tai,taj->ij", rows, weighted_rows)
    rhs = jnp.einsum("taj,ta->j", weighted_rows, measured)
    return system, rhs


def solve_twist(
    system: Float[Array, "6 6"],
    rhs: Float[Array, "6"],
    planes: FacePlanes,
    weight: Float[Array, " T"],
    options: FitOptions,
    solve=jnp.linalg.solve,
) -> Float[Array, "6"]:
    """The twist error (omega, v) of the normal equations, damped with a floor of
    `min_face_points` points (rotation in units of the faces' mean spread); `solve(A, b)`
    solves the (symmetric positive definite) system."""
    dtype = system.dtype
    sigma2 = options.range_sigma**2
    total = jnp.sum(weight)
    mean_spread = jnp.sum(weight * planes.spread) / jnp.maximum(total, 1e-12)
    mean_spread = jnp.maximum(mean_spread, options.flat_length**2)
    damping = options.damping * (total + options.min_face_points) * options.rate_time**2 / sigma2
    scales = jnp.concatenate([jnp.full(3, mean_spread, dtype), jnp.ones(3, dtype)])
    return solve(system + jnp.diag(damping * scales), rhs)


def pose_rows(
    at_step: obs.ObserverState,
    planes: FacePlanes,
    faces: Faces,
    weight: Float[Array, " T"],
    config: obs.ObserverConfig,
    options: FitOptions,
) -> tuple[Float[Array, "7 7"], Float[Array, "7"]]:
    """The normal equations (7,7), (7,) in the correction (theta, dp, ds) (rad, m in {B},
    m) of the faces' fitted planes (normals and offsets, module docstring), face weights
    `weight` (T,) (0 for a face not used)."""
    dtype = at_step.estimate.S.dtype
    eye3 = jnp.eye(3, dtype=dtype)
    # Orientation rows: sum_f a_f (I - n n^T) theta = sum_f a_f n x m, a_f the information of
    # face f's normal (points x tangent spread / sigma^2).
    correction = jnp.cross(faces.normal, planes.normal)
    if config.quarter_pi_rule:
        correction = jnp.where((planes.tilt_angle <= jnp.pi / 4)[:, None], correction, -correction)
    projector = eye3 - faces.normal[:, :, None] * faces.normal[:, None, :]
    sigma2 = options.range_sigma**2
    normal_weight = weight * planes.spread / sigma2

    # Position and size rows: e_f = n_f . dp + h_f ds.
    offset_error = jnp.einsum("tk,tk->t", faces.normal, planes.centroid)
    offset_error = offset_error - at_step.size * faces.offset
    offset_jacobian = jnp.concatenate([faces.normal, faces.offset[:, None]], axis=1)  # (T, 4)
    offset_weight = weight / sigma2
    system = jnp.zeros((7, 7), dtype)
    system = system.at[:3, :3].set(jnp.einsum("t,tij->ij", normal_weight, projector))
    system = system.at[3:, 3:].set(
        jnp.einsum("t,ti,tj->ij", offset_weight, offset_jacobian, offset_jacobian)
    )
    rhs = jnp.concatenate(
        [
            jnp.einsum("t,tk->k", normal_weight, correction),
            jnp.einsum("t,ti,t->i", offset_weight, offset_jacobian, offset_error),
        ]
    )
    return system, rhs


def active_unknowns(gains: obs.Gains, dtype) -> Float[Array, "7"]:
    """1 for each of (theta, dp, ds) some nonzero gain applies, 0 for the frozen ones."""
    turns = (gains.R != 0) | (gains.alpha != 0) | (gains.omega != 0)
    moves = (gains.p != 0) | (gains.v != 0) | (gains.a != 0)
    grows = gains.s != 0
    return jnp.stack([turns] * 3 + [moves] * 3 + [grows]).astype(dtype)


def solve_pose(
    system: Float[Array, "7 7"],
    rhs: Float[Array, "7"],
    active: Float[Array, "7"],
    planes: FacePlanes,
    weight: Float[Array, " T"],
    options: FitOptions,
    solve=jnp.linalg.solve,
) -> Float[Array, "7"]:
    """The correction (theta, dp, ds) of the normal equations, frozen unknowns (`active` 0)
    left out, damped with a floor of `min_face_points` points so that an update without
    (enough) points is a small step, not a division by a vanishing matrix; for the rotation
    in units of the faces' mean spread (at least `flat_length`^2). 0 where not finite.
    `solve(A, b)` solves the (symmetric positive definite) system."""
    dtype = system.dtype
    total = jnp.sum(weight)
    floor_weight = total + options.min_face_points
    mean_spread = jnp.sum(weight * planes.spread) / jnp.maximum(total, 1e-12)
    mean_spread = jnp.maximum(mean_spread, options.flat_length**2)
    system = system * active[:, None] * active[None, :]
    rhs = rhs * active
    damping = options.damping * floor_weight / options.range_sigma**2
    scales = jnp.concatenate([jnp.full(3, mean_spread, dtype), jnp.ones(4, dtype)])
    system = system + jnp.diag(damping * scales * active + (1.0 - active) + 1e-12)
    solution = solve(system, rhs)
    # A non-finite correction (degenerate geometry) leaves the estimate to its prediction.
    finite = jnp.all(jnp.isfinite(solution))
    return jnp.where(finite, solution, 0.0)


def fit_gate(solution: Float[Array, "7"], options: FitOptions) -> Float[Array, ""]:
    """exp(-(|theta| / angle)^2 - (|dp|^2 + ds^2) / length^2) of the full correction
    (`twist_gate_angle`, `twist_gate_length`): 1 when the estimate fits its data, -> 0 while
    it is far off."""
    misfit = jnp.sum(solution[:3] ** 2) / options.twist_gate_angle**2
    misfit = misfit + jnp.sum(solution[3:] ** 2) / options.twist_gate_length**2
    return jnp.exp(-misfit)


def correct(
    at_step: obs.ObserverState,
    step: Int[Array, ""],
    solution: Float[Array, "7"],
    twist_error: Float[Array, "6"],
    config: obs.ObserverConfig,
    options: FitOptions,
    gains: obs.Gains,
) -> tuple[obs.ObserverState, Float[Array, "7"], Float[Array, "6"]]:
    """X[step+1]: `at_step` propagated one step, corrected by the gains' fractions of the
    pose/size correction `solution` (theta, dp, ds) and of the twist error (omega, v), the
    latter gated by the update's misfit (`twist_gate_angle`, `twist_gate_length`); the size
    floored. Also returns what was applied: (R theta, p dp, s ds after the floor) (7,) and
    (omega omega_e, v v_e) (6,), in {B}."""
    theta = solution[:3]
    position_body = solution[3:6]
    size_step = solution[6]
    twist_error = jnp.where(jnp.all(jnp.isfinite(twist_error)), twist_error, 0.0)
    twist_error = fit_gate(solution, options) * twist_error

    propagated = obs.propagate(at_step.estimate, 1, config.dt)
    rotation = propagated.S[:3, :3]
    position = propagated.S[:3, 3]
    new_rotation = rotation @ so3_exp(gains.R * theta)
    new_position = position + gains.p * (rotation @ position_body)
    pose = propagated.S.at[:3, :3].set(new_rotation).at[:3, 3].set(new_position)
    twist_step = jnp.concatenate([gains.omega * twist_error[:3], gains.v * twist_error[3:]])
    twist = propagated.T + twist_step
    wrench = propagated.W + jnp.concatenate([gains.alpha * theta, gains.a * position_body])
    floor = config.min_size if config.min_size is not None else options.min_size
    new_size = jnp.maximum(at_step.size + gains.s * size_step, floor)
    applied = jnp.concatenate(
        [gains.R * theta, gains.p * position_body, (new_size - at_step.size)[None]]
    )
    new_state = eqx.tree_at(
        lambda s: (s.estimate, s.size, s.step),
        at_step,
        (RigidState(S=pose, T=twist, W=wrench), new_size, step + 1),
    )
    return new_state, applied, twist_step
