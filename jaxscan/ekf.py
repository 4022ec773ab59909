"""Variant "ekf" of the observer: an error-state extended Kalman filter, the baseline.

A robotics user's answer to the thesis's problem: a constant-velocity EKF on SE(3) x se(3) x R
that fuses one range at a time. It runs inside the same scan as the thesis observer
(`observer.step_with_estimate` dispatches here), sees the same inputs and is scored by the
same metrics, so the two can be compared experiment by experiment.

State and frames
----------------
The mean is the observer's estimate: pose S = (R, p) of {B} in {F}, body twist T = (omega, v)
(rad/s, m/s, in {B}), size s (m, the scale of the unit target mesh). The wrench W is kept as it
is (a known input of the mean's motion, never estimated). The error state is 13-dimensional,
in this order:

    delta = (dtheta (3, rad), drho (3, m), domega (3, rad/s), dv (3, m/s), ds (1, m))

with the *right* (body-frame) perturbation of SE(3) and additive twist and size:

    S_true = S exp((dtheta, drho)^),   T_true = T + (domega, dv),   s_true = s + ds.

So dtheta is a rotation about axes of {B} and drho a displacement in {B} (to first order
p_true = p + R drho). `covariance` of the `ObserverState` is the 13 x 13 covariance P of delta.

Process model (constant velocity over a gap)
--------------------------------------------
Between updates the twist is a random walk, dT/dt = w with w white of spectral density
Q_T = diag(q_alpha I3, q_a I3) (rad^2/s^3, m^2/s^3); the pose has a small white velocity noise
of density Q_S = diag(q_theta I3, q_rho I3) (rad^2/s, m^2/s) and the size a random walk of
density q_s (m^2/s). With dS/dt = S T^, the right error obeys

    dxi/dt = -ad_T xi + dT,   ad_T = [[omega^, 0], [v^, omega^]],   xi = (dtheta, drho),

which for a constant twist integrates in closed form over a gap of n steps, tau = n dt:

    F = [[Ad(exp(-tau T)), tau J_l(-tau T), 0],
         [0,               I6,              0],
         [0,               0,               1]],   Ad((R, p)) = [[R, 0], [p^ R, R]],

J_l the left Jacobian of SE(3) (sum of ad^k/(k+1)!, Barfoot's closed form with J and Q blocks).
T is the gap's mean twist T + (n-1)/2 dt W, the one `observer.propagate` moves the mean with.
Process noise, in closed form for the zero-twist model:

    Q = [[Q_T tau^3/3 + Q_S tau, Q_T tau^2/2, 0],
         [Q_T tau^2/2,           Q_T tau,     0],
         [0,                     0,           q_s tau]].

P <- F P F^T + Q over the gap from the previous state to ii + 1, and the mean to ii + 1 with
`observer.propagate`.

Measurement update
------------------
Each update step ii fuses the newest target ray only, index 0 of u(ii) (each target ray is
used once): z = r_measured, h(delta) = range of the ray to the mesh scaled by s + ds at
S exp(xi^) (`observer.predict_hits`), H = dh/ddelta at 0 by forward-mode differentiation
through the ray cast (the twist columns are zero). sigma = `noise.std(noise_model, r, theta)`
at the predicted range and incidence (or the constant `range_sigma` without a model), floored
at `sigma_floor`. With `ObserverConfig.bias_model` set, the measured range is first corrected
by its mean bias at the predicted incidence (`observer.compensate_bias`). Then

    R_z = sigma^2 + kappa H P H^T,  S_z = H P H^T + R_z,  K = P H^T / S_z,  delta = K (z - h(0)),
    P <- (I - K H) P (I - K H)^T + R_z K K^T   (Joseph form, then symmetrised),

kappa (`linearisation_inflation`, default 30) stands for the linearisation error of a range
whose prediction is itself uncertain: the range is only piecewise smooth in the pose (face
edges, rays switching faces), and with a 20 deg error H is a poor guide beyond a few degrees.
The term damps the first updates and vanishes against sigma^2 as P shrinks. Measured on the
default scene (3 faces, 20 deg / +30 %, no noise, 3 s, no gate): kappa = 0 diverges (58 deg
after ten updates, then the rays miss the estimate); kappa = 3, 10, 30 reach 0.008, 0.001,
0.011 deg; kappa = 50 (with a gate of 4) stalled at 26 deg.

S <- S exp(delta_xi^) (rotation re-orthonormalised), T <- T + delta_T, s <- max(s + ds, floor)
with floor `ObserverConfig.min_size` when positive, else 1e-4 m. The update is skipped (mean
and covariance are the prediction) when the measured range is NaN, the prediction misses
(NaN), or, with `gate_sigmas` > 0 (default 6), the innovation exceeds gate_sigmas sqrt(S_z).

The defaults (kappa, gate) = (30, 6) come from a grid over kappa in 10..50 and gates 0, 4, 5,
6, on 2 and 3 faces, 16 initial errors (10-30 deg, -30..+30 %) without noise (3 s) and 12 keys
of Hokuyo noise (5 s): (30, 6) was the one pair without a failure (> 1 deg without noise,
> 2 deg with it); median 0.44-0.59 deg with noise. Smaller kappa lets 2-face runs lock onto a
wrong orientation (kappa = 10: 33-41 deg in four of six keys); a tight gate (4) keeps a filter
that went wrong from the rays that would bring it back; no gate lets edge rays and the noise
walk through (3 faces with noise: median 0.65 deg).

Gains
-----
The EKF computes its own gains; only which `Gains` are zero matters, so that the thesis's
experiments ("size only", "orientation through the screw") mean the same thing here. A block
is estimated iff one of its gains is non-zero: orientation iff R, omega or alpha; position
iff p, v or a; twist iff omega, v, alpha or a; size iff s. A frozen block is *known*: its rows
of the Kalman gain and its columns of H are zero, and F and Q are cut between frozen and
estimated blocks, so the estimated blocks are filtered exactly as in a filter without the
frozen ones (zeroing only the gain rows would make them Schmidt "consider" states, whose
never-shrinking uncertainty would, for example, leave the size unobservable behind a frozen,
uncertain position when three faces are visible). The frozen blocks' own variances keep being
propagated by F and Q but are never used.

Approximations
--------------
- F linearises about the gap's mean twist; with W != 0 the twist changes over the gap, and
  `observer.propagate` itself is exact only when the steps' twists commute.
- Q is the closed form for a zero twist: it neglects the rotation of the error frame within a
  gap (relative error of order |omega| tau).
- The ray of step ii is predicted against the estimate at ii + 1 (one mirror step, 27 us for
  the Hokuyo preset, later): a range error of |v| dt.
- The covariance is not transported to the tangent space of the corrected mean (the reset
  Jacobian, I + O(|delta|)).
- Measurement errors are taken as white: the noise model's surface walk is correlated along a
  scan line, which `range_sigma`/`sigma_floor` absorb only on average.
- `predictions`, `window_size`, `quarter_pi_rule` and `size_signs` of ObserverConfig are not
  used by this variant.

Everything is pure and `jit`/`vmap`/`grad`-able; the options' numbers are pytree leaves, so a
loss can be differentiated with respect to them.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxscan import noise as noise_lib
from jaxscan import observer as obs
from jaxscan.kinematics import RigidState
from jaxscan.lie import hat, se3_exp
from jaxscan.noise import NoiseModel

__all__ = [
    "STATE_DIM",
    "EKFOptions",
    "check_config",
    "default_gains",
    "estimated_mask",
    "initial_covariance",
    "measurement",
    "options_from_dict",
    "process_model",
    "update",
]

STATE_DIM = 13
# Size floor (m) when ObserverConfig.min_size is not set: keeps the size positive.
_SIZE_FLOOR = 1e-4
# Below this squared angle the SE(3) Jacobian coefficients use Taylor series (truncation
# < 1e-16 relative); above it the closed forms lose at most ~1e-12 to cancellation in float64.
_TAYLOR_THETA_SQ = 1e-2


def _as_float(x) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


# Field -> (TOML key, lower bound, whether the bound is strict, unit, factor TOML -> field).
_FIELDS: dict[str, tuple[str, float, bool, str, float]] = {
    "angular_acceleration_psd": ("angular_acceleration_psd", 0.0, False, "rad^2/s^3", 1.0),
    "linear_acceleration_psd": ("linear_acceleration_psd", 0.0, False, "m^2/s^3", 1.0),
    "size_psd": ("size_psd", 0.0, False, "m^2/s", 1.0),
    "orientation_psd": ("orientation_psd", 0.0, False, "rad^2/s", 1.0),
    "position_psd": ("position_psd", 0.0, False, "m^2/s", 1.0),
    "initial_orientation_sigma": (
        "initial_orientation_sigma_deg",
        0.0,
        True,
        "deg",
        math.pi / 180.0,
    ),
    "initial_position_sigma": ("initial_position_sigma", 0.0, True, "m", 1.0),
    "initial_angular_velocity_sigma": ("initial_angular_velocity_sigma", 0.0, True, "rad/s", 1.0),
    "initial_linear_velocity_sigma": ("initial_linear_velocity_sigma", 0.0, True, "m/s", 1.0),
    "initial_size_sigma": ("initial_size_sigma", 0.0, True, "m", 1.0),
    "range_sigma": ("range_sigma", 0.0, True, "m", 1.0),
    "sigma_floor": ("sigma_floor", 0.0, True, "m", 1.0),
    "linearisation_inflation": ("linearisation_inflation", 0.0, False, "dimensionless", 1.0),
    "gate_sigmas": ("gate_sigmas", 0.0, False, "standard deviations, 0: no gate", 1.0),
}
_NOISE_MODELS = ("none", "hokuyo_ubg04lx")


class EKFOptions(eqx.Module):
    """Options of the EKF variant; defaults suit the default scene (0.1 m cube at 0.5 m,
    Hokuyo noise sigma ~2.2 mm, initial errors up to 20 deg / 2 cm / +30 %).

    Arguments (all scalars; TOML keys are the same names, except
    `initial_orientation_sigma_deg` in degrees):
        angular_acceleration_psd: q_alpha, spectral density of the angular-velocity random
            walk, rad^2/s^3, >= 0.
        linear_acceleration_psd: q_a, of the linear-velocity random walk, m^2/s^3, >= 0.
        size_psd: q_s, of the size random walk, m^2/s, >= 0.
        orientation_psd: q_theta, white pose noise on the orientation, rad^2/s, >= 0.
        position_psd: q_rho, white pose noise on the position, m^2/s, >= 0.
        initial_orientation_sigma: rad per axis (of {B}), > 0 (default 20 deg).
        initial_position_sigma: m per axis, > 0.
        initial_angular_velocity_sigma: rad/s per axis, > 0.
        initial_linear_velocity_sigma: m/s per axis, > 0.
        initial_size_sigma: m, > 0 (default 30 % of the 0.1 m cube).
        range_sigma: measurement sigma without a noise model, m, > 0.
        sigma_floor: lower bound of the measurement sigma, m, > 0.
        linearisation_inflation: kappa >= 0, the measurement variance gets kappa H P H^T
            added (module docstring); 0: the plain EKF. Default 30.
        gate_sigmas: innovation gate in standard deviations of the innovation (an update with
            |z - h| > gate_sigmas sqrt(S_z) is skipped); 0 disables the gate. Default 6.
        noise_model: when given, the measurement sigma is its sigma(r, theta) at the
            predicted range and incidence (floored); None: `range_sigma`. TOML: "none" or
            "hokuyo_ubg04lx".
    """

    angular_acceleration_psd: Float[Array, ""] = eqx.field(default=1e-4, converter=_as_float)
    linear_acceleration_psd: Float[Array, ""] = eqx.field(default=1e-6, converter=_as_float)
    size_psd: Float[Array, ""] = eqx.field(default=1e-10, converter=_as_float)
    orientation_psd: Float[Array, ""] = eqx.field(default=1e-8, converter=_as_float)
    position_psd: Float[Array, ""] = eqx.field(default=1e-10, converter=_as_float)
    initial_orientation_sigma: Float[Array, ""] = eqx.field(
        default=math.radians(20.0), converter=_as_float
    )
    initial_position_sigma: Float[Array, ""] = eqx.field(default=0.02, converter=_as_float)
    initial_angular_velocity_sigma: Float[Array, ""] = eqx.field(default=0.05, converter=_as_float)
    initial_linear_velocity_sigma: Float[Array, ""] = eqx.field(default=0.01, converter=_as_float)
    initial_size_sigma: Float[Array, ""] = eqx.field(default=0.03, converter=_as_float)
    range_sigma: Float[Array, ""] = eqx.field(default=0.0025, converter=_as_float)
    sigma_floor: Float[Array, ""] = eqx.field(default=0.001, converter=_as_float)
    linearisation_inflation: Float[Array, ""] = eqx.field(default=30.0, converter=_as_float)
    gate_sigmas: Float[Array, ""] = eqx.field(default=6.0, converter=_as_float)
    noise_model: NoiseModel | None = None

    def __check_init__(self):
        for name, (_, bound, strict, unit, _) in _FIELDS.items():
            value = getattr(self, name)
            if jnp.shape(value) != ():
                raise ValueError(f"EKFOptions.{name} must be a scalar, got shape {value.shape}")
            if not _is_concrete(value):
                continue
            number = float(value)
            ok = math.isfinite(number) and (number > bound if strict else number >= bound)
            if not ok:
                relation = ">" if strict else ">="
                raise ValueError(
                    f"EKFOptions.{name} = {number!r}: must be finite and {relation} {bound} "
                    f"({unit if name != 'initial_orientation_sigma' else 'rad'})"
                )
        if self.noise_model is not None and not isinstance(self.noise_model, NoiseModel):
            raise ValueError(
                f"EKFOptions.noise_model = {self.noise_model!r}: must be a noise.NoiseModel or None"
            )


def options_from_dict(values: dict) -> EKFOptions:
    """EKFOptions from a TOML table (`[observer_options]` of a configuration file).

    Keys are the EKFOptions field names, with `initial_orientation_sigma_deg` (degrees) for
    the orientation sigma and `noise_model` a string ("none" or "hokuyo_ubg04lx").

    Raises:
        ValueError naming an unknown key (and listing the allowed ones), or a key whose value
        is not a number in its allowed range.
    """
    by_key = {key: name for name, (key, *_) in _FIELDS.items()}
    allowed = [*by_key, "noise_model"]
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key == "noise_model":
            if value not in _NOISE_MODELS:
                raise ValueError(
                    f"noise_model = {value!r}: allowed " + ", ".join(repr(m) for m in _NOISE_MODELS)
                )
            kwargs["noise_model"] = None if value == "none" else noise_lib.hokuyo_ubg04lx()
            continue
        if key not in by_key:
            raise ValueError(
                f"unknown key {key!r} for variant 'ekf': allowed " + ", ".join(allowed)
            )
        name = by_key[key]
        _, bound, strict, unit, factor = _FIELDS[name]
        relation = ">" if strict else ">="
        number = value if isinstance(value, int | float) and not isinstance(value, bool) else None
        if (
            number is None
            or not math.isfinite(number)
            or not (number > bound if strict else number >= bound)
        ):
            raise ValueError(
                f"{key} = {value!r}: must be a finite number {relation} {bound} ({unit})"
            )
        kwargs[name] = float(number) * factor
    return EKFOptions(**kwargs)


def default_gains() -> obs.Gains:
    """Orientation and size estimated, position and twist frozen (the thesis's default
    experiment); the EKF uses only which gains are zero, so the magnitudes are 1."""
    return obs.Gains(R=1.0, omega=0.0, alpha=0.0, p=0.0, v=0.0, a=0.0, s=1.0)


def check_config(config: obs.ObserverConfig) -> None:
    """Raise ValueError unless `config.options` is None or an EKFOptions."""
    if config.options is not None and not isinstance(config.options, EKFOptions):
        raise ValueError(
            f"ObserverConfig.options = {config.options!r}: variant 'ekf' takes an "
            "ekf.EKFOptions or None (the defaults)"
        )


def _options(config: obs.ObserverConfig) -> EKFOptions:
    return EKFOptions() if config.options is None else config.options


def initial_covariance(config: obs.ObserverConfig, dtype) -> Float[Array, "13 13"]:
    """The initial 13 x 13 error covariance (diagonal) from the options' initial sigmas.

    Order: orientation (3, rad, body axes), position (3, m, body axes), angular velocity
    (3, rad/s), linear velocity (3, m/s), size (1, m); see the module docstring.
    """
    o = _options(config)
    sigmas = [
        (o.initial_orientation_sigma, 3),
        (o.initial_position_sigma, 3),
        (o.initial_angular_velocity_sigma, 3),
        (o.initial_linear_velocity_sigma, 3),
        (o.initial_size_sigma, 1),
    ]
    diagonal = jnp.concatenate(
        [jnp.full((n,), jnp.square(jnp.asarray(sigma, dtype)), dtype) for sigma, n in sigmas]
    )
    return jnp.diag(diagonal)


def _so3_coefficients(theta_sq: Array) -> tuple[Array, Array]:
    """(b, c) with b = (1 - cos t)/t^2, c = (t - sin t)/t^3 (Taylor below the threshold)."""
    small = theta_sq < _TAYLOR_THETA_SQ
    ts = jnp.where(small, 1.0, theta_sq)
    t = jnp.sqrt(ts)
    half = 0.5 * t
    b = 0.5 * jnp.square(jnp.sin(half) / half)
    c = (t - jnp.sin(t)) / (ts * t)
    x, x2, x3 = theta_sq, theta_sq**2, theta_sq**3
    b_taylor = 1 / 2 - x / 24 + x2 / 720 - x3 / 40320
    c_taylor = 1 / 6 - x / 120 + x2 / 5040 - x3 / 362880
    return jnp.where(small, b_taylor, b), jnp.where(small, c_taylor, c)


def _se3_q_coefficients(theta_sq: Array) -> tuple[Array, Array]:
    """(c2, c3) of Barfoot's Q block, (t^2 + 2 cos t - 2)/(2 t^4) and
    (2 t - 3 sin t + t cos t)/(2 t^5) (Taylor series below the threshold)."""
    small = theta_sq < _TAYLOR_THETA_SQ
    ts = jnp.where(small, 1.0, theta_sq)
    t = jnp.sqrt(ts)
    c2 = (ts + 2 * jnp.cos(t) - 2) / (2 * ts * ts)
    c3 = (2 * t - 3 * jnp.sin(t) + t * jnp.cos(t)) / (2 * ts * ts * t)
    x, x2, x3 = theta_sq, theta_sq**2, theta_sq**3
    c2_taylor = 1 / 24 - x / 720 + x2 / 40320 - x3 / 3628800
    c3_taylor = 1 / 120 - x / 2520 + x2 / 120960 - x3 / 9979200
    return jnp.where(small, c2_taylor, c2), jnp.where(small, c3_taylor, c3)


def se3_left_jacobian(xi: Float[Array, "6"]) -> Float[Array, "6 6"]:
    """Left Jacobian J_l(xi) = sum_k ad_xi^k / (k+1)! of SE(3), xi = (omega, v).

    Closed form (Barfoot and Furgale 2014) in this (omega, v) order: [[J, 0], [Q, J]] with
    J = I + b W + c W^2 the SO(3) left Jacobian, W = omega^.
    """
    phi, rho = xi[:3], xi[3:]
    theta_sq = jnp.sum(phi * phi)
    b, c = _so3_coefficients(theta_sq)
    c2, c3 = _se3_q_coefficients(theta_sq)
    P, Rh = hat(phi), hat(rho)
    eye = jnp.eye(3, dtype=xi.dtype)
    J = eye + b * P + c * P @ P
    PR, RP, PRP = P @ Rh, Rh @ P, P @ Rh @ P
    Q = 0.5 * Rh + c * (PR + RP + PRP) + c2 * (P @ PR + RP @ P - 3 * PRP) + c3 * (PRP @ P + P @ PRP)
    zero = jnp.zeros((3, 3), xi.dtype)
    return jnp.block([[J, zero], [Q, J]])


def adjoint(pose: Float[Array, "4 4"]) -> Float[Array, "6 6"]:
    """Ad(S) = [[R, 0], [p^ R, R]] acting on twists (omega, v)."""
    R, p = pose[:3, :3], pose[:3, 3]
    zero = jnp.zeros((3, 3), pose.dtype)
    return jnp.block([[R, zero], [hat(p) @ R, R]])


def process_model(
    twist: Float[Array, "6"], duration: Float[Array, ""], options: EKFOptions
) -> tuple[Float[Array, "13 13"], Float[Array, "13 13"]]:
    """F and Q of the constant-velocity model over a gap (module docstring).

    Arguments:
        twist: (6,) the body twist (omega rad/s, v m/s) the mean moves with over the gap.
        duration: the gap tau, s (>= 0).
        options: the process-noise densities.
    Returns:
        (F, Q), each (13, 13), in the error order of `initial_covariance`.
    """
    dtype = twist.dtype
    tau = jnp.asarray(duration, dtype)
    x = tau * twist
    F = jnp.eye(STATE_DIM, dtype=dtype)
    F = F.at[:6, :6].set(adjoint(se3_exp(-x)))
    F = F.at[:6, 6:12].set(tau * se3_left_jacobian(-x))
    q_twist = jnp.concatenate(
        [
            jnp.full((3,), options.angular_acceleration_psd, dtype),
            jnp.full((3,), options.linear_acceleration_psd, dtype),
        ]
    )
    q_pose = jnp.concatenate(
        [
            jnp.full((3,), options.orientation_psd, dtype),
            jnp.full((3,), options.position_psd, dtype),
        ]
    )
    Q = jnp.zeros((STATE_DIM, STATE_DIM), dtype)
    Q = Q.at[:6, :6].set(jnp.diag(q_twist * tau**3 / 3 + q_pose * tau))
    Q = Q.at[:6, 6:12].set(jnp.diag(q_twist * tau**2 / 2))
    Q = Q.at[6:12, :6].set(jnp.diag(q_twist * tau**2 / 2))
    Q = Q.at[6:12, 6:12].set(jnp.diag(q_twist * tau))
    Q = Q.at[12, 12].set(jnp.asarray(options.size_psd, dtype) * tau)
    return F, Q


def estimated_mask(gains: obs.Gains) -> Bool[Array, "13"]:
    """Which error-state components are estimated: a block is frozen when all its gains are
    zero (orientation: R, omega, alpha; position: p, v, a; twist: omega, v, alpha, a;
    size: s)."""
    nonzero = {name: jnp.asarray(getattr(gains, name)) != 0 for name in obs.Gains.names()}
    orientation = nonzero["R"] | nonzero["omega"] | nonzero["alpha"]
    position = nonzero["p"] | nonzero["v"] | nonzero["a"]
    twist = nonzero["omega"] | nonzero["v"] | nonzero["alpha"] | nonzero["a"]
    size = nonzero["s"]
    return jnp.concatenate(
        [
            jnp.broadcast_to(orientation, (3,)),
            jnp.broadcast_to(position, (3,)),
            jnp.broadcast_to(twist, (6,)),
            jnp.broadcast_to(size, (1,)),
        ]
    )


def measurement(
    pose: Float[Array, "4 4"],
    size: Float[Array, ""],
    origin: Float[Array, "3"],
    direction: Float[Array, "3"],
    config: obs.ObserverConfig,
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, "13"]]:
    """Predicted range h (m), incidence (rad) and H = dh/ddelta (13,) of one ray in {F}.

    h(delta) is the range to the target mesh scaled by size + ds at pose exp(xi^); H is its
    forward-mode derivative at delta = 0 through the ray cast (twist columns zero). A miss
    gives NaN range and incidence (H is then finite but meaningless).
    """
    dtype = pose.dtype

    def predicted(delta):
        moved = pose @ se3_exp(delta[:6])
        ranges, incidence = obs.predict_hits(
            moved, size + delta[6], origin, direction, config.target
        )
        return ranges, (ranges, incidence)

    jacobian, (ranges, incidence) = jax.jacfwd(predicted, has_aux=True)(jnp.zeros(7, dtype))
    H = jnp.concatenate([jacobian[:6], jnp.zeros(6, dtype), jacobian[6:]])
    return ranges, incidence, H


def _symmetrise(P: Array) -> Array:
    return 0.5 * (P + P.T)


def _orthonormalise(R: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """One Newton step of the polar decomposition: removes rounding drift of a rotation."""
    return 0.5 * R @ (3.0 * jnp.eye(3, dtype=R.dtype) - R.T @ R)


def update(
    previous: obs.ObserverState,
    at_step: obs.ObserverState,
    inputs: obs.UpdateInputs,
    config: obs.ObserverConfig,
    gains: obs.Gains,
) -> obs.ObserverState:
    """One EKF step: X[ii+1] from X[previous.step] and the newest target ray of u(ii).

    Arguments:
        previous: the carry, valid at step `previous.step` (mean and covariance).
        at_step: `previous` with its mean propagated to ii = inputs.step (not used beyond its
            unchanged fields: the mean is propagated here to ii + 1 in one closed form).
        inputs: u(ii); only ray 0 (step ii itself) is used.
        config: the observer configuration (`options`: EKFOptions or None for defaults).
        gains: only which gains are zero matters (`estimated_mask`).
    Returns:
        The state at step ii + 1: prediction over the gap, then the scalar update (skipped
        for a NaN measurement, a missed prediction or a gated innovation).
    """
    dtype = previous.estimate.S.dtype
    # The options follow the estimate's precision (float64 options must not promote float32).
    options = jax.tree.map(
        lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, _options(config)
    )
    new_step = jnp.asarray(inputs.step + 1, previous.step.dtype)
    n = (new_step - previous.step).astype(dtype)
    dt = config.dt
    prior = obs.propagate(previous.estimate, new_step - previous.step, dt)
    mean_twist = previous.estimate.T + 0.5 * (n - 1.0) * dt * previous.estimate.W
    F, Q = process_model(mean_twist, n * dt, options)
    mask = estimated_mask(gains)
    coupled = mask[:, None] == mask[None, :]
    F = jnp.where(coupled, F, 0.0)
    Q = jnp.where(coupled, Q, 0.0)
    P = _symmetrise(F @ previous.covariance.astype(dtype) @ F.T + Q)

    origin, direction = inputs.origins[0], inputs.directions[0]
    measured = inputs.measured[0]
    predicted, incidence, H = measurement(prior.S, previous.size, origin, direction, config)
    if config.bias_model is not None:
        measured = obs.compensate_bias(measured, incidence, config.bias_model)
    valid = jnp.isfinite(measured) & jnp.isfinite(predicted)
    safe_range = jnp.where(valid, predicted, 1.0)
    safe_incidence = jnp.where(valid, incidence, 0.0)
    if options.noise_model is None:
        sigma = jnp.asarray(options.range_sigma, dtype)
    else:
        sigma = noise_lib.std(options.noise_model, safe_range, safe_incidence)
    sigma = jnp.maximum(sigma, jnp.asarray(options.sigma_floor, dtype))
    variance = sigma * sigma
    H = jnp.where(mask & valid, H, 0.0)
    innovation = jnp.where(valid, measured - safe_range, 0.0)
    PH = P @ H
    predicted_variance = H @ PH
    variance = variance + options.linearisation_inflation * predicted_variance
    innovation_variance = predicted_variance + variance
    K = jnp.where(mask, PH / innovation_variance, 0.0)
    gate = jnp.asarray(options.gate_sigmas, dtype)
    accepted = valid & (
        (gate <= 0) | (innovation * innovation <= gate * gate * innovation_variance)
    )
    delta = K * innovation
    A = jnp.eye(STATE_DIM, dtype=dtype) - jnp.outer(K, H)
    P_updated = _symmetrise(A @ P @ A.T + variance * jnp.outer(K, K))

    pose = prior.S @ se3_exp(delta[:6])
    pose = pose.at[:3, :3].set(_orthonormalise(pose[:3, :3]))
    floor = config.min_size if config.min_size is not None and config.min_size > 0 else _SIZE_FLOOR
    size = jnp.maximum(previous.size + delta[12], jnp.asarray(floor, dtype))
    corrected = RigidState(S=pose, T=prior.T + delta[6:12], W=prior.W)

    def pick(new, old):
        return jnp.where(accepted, new, old)

    estimate = jax.tree.map(pick, corrected, prior)
    return eqx.tree_at(
        lambda s: (s.estimate, s.size, s.step, s.covariance),
        at_step,
        (estimate, pick(size, previous.size), new_step, pick(P_updated, P)),
    )
