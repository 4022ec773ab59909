"""What is simulated: the `Scenario` (scanner, target, background, motion, noise model,
initial error, observer configuration) and its ground truth.

`ground_truth` casts every step's ray against the true scene (Algorithm 1 lines 6-10);
`true_poses` is the target's true pose at given steps (the motion propagated);
`initial_estimate` is the observer's start (the truth perturbed by `InitialError`).
Measurements (`jaxscan.measure`, `jaxscan.gated`), the observer and the run engines
(`jaxscan.simulate`) build on these; this module imports none of them but the observer's
configuration and motion model (`jaxscan.observer`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from jaxscan import metrics
from jaxscan import noise as noise_lib
from jaxscan import observer as obs
from jaxscan import scanner as scanner_lib
from jaxscan.kinematics import RigidState
from jaxscan.lie import make_pose, so3_exp
from jaxscan.mesh import Mesh, Scene, cube
from jaxscan.raycast import cast_scene

__all__ = [
    "GroundTruth",
    "InitialError",
    "Scenario",
    "default_scenario",
    "ground_truth",
    "initial_estimate",
    "scenario_rays",
    "three_faces_rotation",
    "true_poses",
    "two_faces_rotation",
]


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
    variant: str = "recursive",
) -> Scenario:
    """The built-in default: a stationary 0.1 m cube at 0.5 m, three faces visible, Hokuyo
    UBG-04LX scanner (pan +-12 deg about y, 1 s a sweep) and noise, the estimate 20 deg and
    +30% off, corrected through the screw with the variant's default gains
    (`observer.default_gains(variant)`: orientation, position and size for "recursive").

    `variant` picks the observer: "recursive" (the default of `jaxscan simulate`: per-face
    statistics, no window, `jaxscan.recursive`, the noise model's bias subtracted) or
    "thesis" (section 4.1.5.3, no window, no compensation); "robust" and "gauss_newton"
    (with their default windows) and "ekf" likewise with their defaults."""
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


def true_poses(scenario: Scenario, steps: Int[Array, " m"]) -> Float[Array, "m 4 4"]:
    """The target's true pose in {F} (m, 4, 4) at time steps `steps` (m,) int32 (any step,
    also outside [0, n): the motion extrapolated), by the observer's motion model."""
    return obs.propagate(scenario.motion, steps, scenario.scanner.dt).S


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
    true_pose = true_poses(scenario, steps)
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
