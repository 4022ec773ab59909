"""Scanning laser rangefinder: configuration, mirror timing, beam directions, panning pose.

Thesis section 4.1.2 with the decisions of THESIS-NOTES ("Sensor (4.1.2)"). Frames: {F}
inertial, {A} sensor. The mirror turns the beam about the z axis of {A}; one time step
dtau = 1/(n_scans Omega) is one mirror position. At global step k (k = 0, 1, ...) the
revolution is k // n_scans and the mirror position j = k mod n_scans, with scan angle
psi = -theta + j dtheta, dtheta = 2 pi / n_scans, and beam direction (cos psi, -sin psi, 0)
in {A}; a measurement exists only while psi <= theta. The sensor body pans back and forth
between rotations of -phi and +phi about an inertial axis (y by default) with slerp
(eq. 4.2-4.7, 4.12-4.14).

Every per-step function takes the config first (static under `jit`: the config is a frozen,
hashable dataclass), an integer step array `step` (...,), and a keyword `dtype` (None: the
default JAX float) for its floating outputs.
"""

import dataclasses
import functools
import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxscan import kinematics, lie

__all__ = [
    "ScannerConfig",
    "beam_directions",
    "direction_sensor",
    "direction_world",
    "PRESETS",
    "hokuyo_ubg04lx",
    "hokuyo_urg04lx",
    "hokuyo_utm30lx",
    "in_view",
    "preset",
    "rays",
    "scan_angle",
    "sensor_pose",
    "step_time",
]

# A mirror position whose angle lies within this many steps of the field-of-view edge counts
# as inside: float64 rounding of theta n_scans / pi must not drop the edge beam when 2 theta
# is an exact multiple of dtheta (e.g. theta = pi/2, n_scans = 4).
_EDGE_TOLERANCE_STEPS = 1e-9


def _real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"ScannerConfig.{name} must be a real number, got {value!r}")
    return float(value)


def _integer(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"ScannerConfig.{name} must be an int >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"ScannerConfig.{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _vector3(name: str, value: Any) -> tuple[float, float, float]:
    try:
        items = tuple(value)
    except TypeError:
        items = ()
    if len(items) != 3 or not all(
        isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) for v in items
    ):
        raise ValueError(
            f"ScannerConfig.{name} must be a 3-tuple of finite real numbers, got {value!r}"
        )
    return tuple(float(v) for v in items)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScannerConfig:
    """Scanning and panning parameters of a 2D laser rangefinder (section 4.1.2).

    Frozen and hashable, so it can be a static argument of `jax.jit`; fields are validated and
    normalised to Python floats/ints/tuples on construction (ValueError naming the field).

    Attributes:
        half_fov: theta, half the field of view in rad, in (0, pi]; beams from -theta to theta.
        n_scans: mirror positions (time steps) per revolution, int >= 2.
        rev_per_s: Omega, mirror revolutions per second in Hz, > 0.
        r_min: shortest measurable range in m, >= 0.
        r_max: longest measurable range in m, in (r_min, inf].
        pan_half_angle: phi, the pan amplitude in rad, in [0, pi/2): the sensor pans from a
            rotation of -phi to +phi about `pan_axis`.
        pan_axis: pan axis in {F}, nonzero 3-tuple (normalised on use); default inertial y.
        sweep_time: duration of one pan from -phi to +phi in s, > 0.
        n_loops: number of back-and-forth pan loops of the default simulation, int >= 1.
        position: sensor origin in {F} in m, fixed (eq. 4.12 with an offset allowed).
    """

    half_fov: float
    n_scans: int
    rev_per_s: float
    r_min: float
    r_max: float
    pan_half_angle: float
    sweep_time: float
    pan_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    n_loops: int = 1
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        half_fov = _real("half_fov", self.half_fov)
        if not 0.0 < half_fov <= math.pi:
            raise ValueError(f"ScannerConfig.half_fov must be in (0, pi] rad, got {half_fov!r}")
        put("half_fov", half_fov)
        put("n_scans", _integer("n_scans", self.n_scans, 2))
        rev_per_s = _real("rev_per_s", self.rev_per_s)
        if not 0.0 < rev_per_s < math.inf:
            raise ValueError(
                f"ScannerConfig.rev_per_s must be finite and > 0 Hz, got {rev_per_s!r}"
            )
        put("rev_per_s", rev_per_s)
        r_min = _real("r_min", self.r_min)
        if not 0.0 <= r_min < math.inf:
            raise ValueError(f"ScannerConfig.r_min must be finite and >= 0 m, got {r_min!r}")
        put("r_min", r_min)
        r_max = _real("r_max", self.r_max)
        if not r_max > r_min:
            raise ValueError(
                f"ScannerConfig.r_max must be in (r_min, inf] = ({r_min!r}, inf] m, got {r_max!r}"
            )
        put("r_max", r_max)
        phi = _real("pan_half_angle", self.pan_half_angle)
        if not 0.0 <= phi < 0.5 * math.pi:
            raise ValueError(f"ScannerConfig.pan_half_angle must be in [0, pi/2) rad, got {phi!r}")
        put("pan_half_angle", phi)
        axis = _vector3("pan_axis", self.pan_axis)
        if math.hypot(*axis) == 0.0:
            raise ValueError(f"ScannerConfig.pan_axis must be nonzero, got {self.pan_axis!r}")
        put("pan_axis", axis)
        sweep_time = _real("sweep_time", self.sweep_time)
        if not 0.0 < sweep_time < math.inf:
            raise ValueError(
                f"ScannerConfig.sweep_time must be finite and > 0 s, got {sweep_time!r}"
            )
        put("sweep_time", sweep_time)
        put("n_loops", _integer("n_loops", self.n_loops, 1))
        put("position", _vector3("position", self.position))

    @property
    def dt(self) -> float:
        """Time step dtau = 1/(n_scans Omega) in s: one mirror position (section 4.1.2.2)."""
        return 1.0 / (self.n_scans * self.rev_per_s)

    @property
    def d_theta(self) -> float:
        """Angular step dtheta = 2 pi / n_scans in rad between consecutive mirror positions."""
        return 2.0 * math.pi / self.n_scans

    @property
    def steps_per_sweep(self) -> int:
        """Poses per pan from -phi to +phi: round(sweep_time / dt), at least 2."""
        return max(2, round(self.sweep_time / self.dt))

    @property
    def n_steps(self) -> int:
        """Default simulation length 2 steps_per_sweep n_loops (eq. 4.4-4.7)."""
        return 2 * self.steps_per_sweep * self.n_loops

    @property
    def in_view_per_rev(self) -> int:
        """Number of mirror positions j in 0..n_scans-1 with psi_j = -theta + j dtheta <= theta.

        That is floor(theta n_scans / pi) + 1 (capped at n_scans), evaluated in float64 with a
        1e-9-step tolerance so that a beam exactly on the edge counts as in view.
        """
        last = math.floor(self.half_fov * self.n_scans / math.pi + _EDGE_TOLERANCE_STEPS)
        return min(self.n_scans, last + 1)


# The thesis's panning mount, shared by every preset: pan +-12 deg about inertial y, 1 s a
# sweep, one back-and-forth loop, sensor at the origin of {F}.
_MOUNT = {
    "pan_half_angle": math.radians(12.0),
    "pan_axis": (0.0, 1.0, 0.0),
    "sweep_time": 1.0,
    "n_loops": 1,
    "position": (0.0, 0.0, 0.0),
}

# Each preset's sensor fields from its data sheet (the mount is `_MOUNT`).
_SENSORS = {
    # UBG-04LX-F01: 1024 steps a revolution, 240 deg, 28 ms a revolution, 0.02-5.6 m.
    "hokuyo_ubg04lx": {
        "half_fov": math.radians(120.0),
        "n_scans": 1024,
        "rev_per_s": 1.0 / 0.028,
        "r_min": 0.02,
        "r_max": 5.6,
    },
    # URG-04LX: 0.36 deg steps (1024 a revolution), 240 deg, 100 ms a scan, 0.06-4.095 m.
    "hokuyo_urg04lx": {
        "half_fov": math.radians(120.0),
        "n_scans": 1024,
        "rev_per_s": 10.0,
        "r_min": 0.06,
        "r_max": 4.095,
    },
    # UTM-30LX: 0.25 deg steps (1440 a revolution), 270 deg, 25 ms a scan, 0.1-30 m.
    "hokuyo_utm30lx": {
        "half_fov": math.radians(135.0),
        "n_scans": 1440,
        "rev_per_s": 40.0,
        "r_min": 0.1,
        "r_max": 30.0,
    },
}


def preset(name: str, **overrides: Any) -> ScannerConfig:
    """The ScannerConfig of preset `name` (a key of `PRESETS`) with field overrides.

    Args:
        name: "hokuyo_ubg04lx", "hokuyo_urg04lx" or "hokuyo_utm30lx".
        **overrides: any ScannerConfig field, replacing the preset value.

    Returns:
        The validated ScannerConfig.

    Raises:
        ValueError: for an unknown name, listing the allowed presets.
        TypeError: for an unknown field, listing the allowed fields.
    """
    if name not in _SENSORS:
        raise ValueError(
            f"scanner preset {name!r}: allowed " + ", ".join(repr(n) for n in _SENSORS)
        )
    fields = {**_SENSORS[name], **_MOUNT}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise TypeError(f"{name} got unknown fields {unknown}; allowed: {sorted(fields)}")
    fields.update(overrides)
    return ScannerConfig(**fields)


def hokuyo_ubg04lx(**overrides: Any) -> ScannerConfig:
    """Preset for the Hokuyo UBG-04LX-F01 on the thesis's panning mount (THESIS-NOTES).

    1024 mirror steps per revolution, 240 deg field of view (half_fov = 120 deg), 28 ms per
    revolution (rev_per_s = 1/0.028 Hz), ranges 0.02-5.6 m; pan +-12 deg about inertial y
    with 1 s per sweep and one back-and-forth loop, sensor at the origin of {F}. This gives
    683 in-view steps per revolution and 36571 steps per sweep.

    Args:
        **overrides: any ScannerConfig field, replacing the preset value.

    Returns:
        The validated ScannerConfig.
    """
    return preset("hokuyo_ubg04lx", **overrides)


def hokuyo_urg04lx(**overrides: Any) -> ScannerConfig:
    """Preset for the Hokuyo URG-04LX (data sheet) on the thesis's panning mount.

    0.36 deg angular resolution, i.e. 1024 mirror steps per revolution, over a 240 deg field
    of view (half_fov = 120 deg): 683 beams a scan; 100 ms a scan (rev_per_s = 10 Hz);
    ranges 0.06-4.095 m. Mount as `hokuyo_ubg04lx` (pan +-12 deg about y, 1 s a sweep): 10240
    steps per sweep. Noise: `jaxscan.noise.hokuyo_urg04lx` (a data-sheet sigma).

    Args:
        **overrides: any ScannerConfig field, replacing the preset value.

    Returns:
        The validated ScannerConfig.
    """
    return preset("hokuyo_urg04lx", **overrides)


def hokuyo_utm30lx(**overrides: Any) -> ScannerConfig:
    """Preset for the Hokuyo UTM-30LX (data sheet) on the thesis's panning mount.

    0.25 deg angular resolution, i.e. 1440 mirror steps per revolution, over a 270 deg field
    of view (half_fov = 135 deg): 1081 beams a scan; 25 ms a scan (rev_per_s = 40 Hz);
    ranges 0.1-30 m. Mount as `hokuyo_ubg04lx`: 57600 steps per sweep. Noise:
    `jaxscan.noise.hokuyo_utm30lx` (a data-sheet sigma).

    Args:
        **overrides: any ScannerConfig field, replacing the preset value.

    Returns:
        The validated ScannerConfig.
    """
    return preset("hokuyo_utm30lx", **overrides)


# Preset name -> its function (the names of `[scanner] preset` and `jaxscan.noise.PRESETS`).
PRESETS = {
    "hokuyo_ubg04lx": hokuyo_ubg04lx,
    "hokuyo_urg04lx": hokuyo_urg04lx,
    "hokuyo_utm30lx": hokuyo_utm30lx,
}


def _steps(step: ArrayLike) -> Array:
    k = jnp.asarray(step)
    if not jnp.issubdtype(k.dtype, jnp.integer):
        raise ValueError(f"step must be an integer array of step indices, got dtype {k.dtype}")
    return k


def _float_dtype(dtype: Any) -> jnp.dtype:
    dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype must be a floating dtype, got {dtype}")
    return dtype


def step_time(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> Float[Array, "*batch"]:
    """Time k dtau in s of global step k (section 4.1.2.2).

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: floating output dtype (None: the default JAX float).

    Returns:
        (...) times in s.
    """
    k = _steps(step)
    return k.astype(_float_dtype(dtype)) * config.dt


def scan_angle(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> Float[Array, "*batch"]:
    """Mirror scan angle psi = -theta + (k mod n_scans) dtheta in rad about z of {A} (eq. 4.15).

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: floating output dtype (None: the default JAX float).

    Returns:
        (...) angles in [-theta, 2 pi - theta) rad.
    """
    return _scan_angle(config, step, _float_dtype(dtype))


# The per-step functions that `rays` and a recording (`jaxscan.io`) share run as one compiled
# program each, also when called op by op: the same program gives the same bits on both
# sides, and one program costs a few ms where their dozens of eager operations cost about
# 0.5 s of a command's start (measured: a 0.2-s `jaxscan simulate`, warm caches).
@functools.partial(jax.jit, static_argnums=(0, 2))
def _scan_angle(config: ScannerConfig, step, dtype) -> Array:
    j = jnp.mod(_steps(step), config.n_scans)
    return j.astype(dtype) * config.d_theta - config.half_fov


def in_view(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> Bool[Array, "*batch"]:
    """Whether step k's beam is inside the field of view, psi <= theta (eq. 4.15).

    Compared as the integer (k mod n_scans) < in_view_per_rev, so the answer does not depend
    on the floating dtype (see `ScannerConfig.in_view_per_rev` for the edge rule).

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: accepted for the same signature as the other per-step functions; unused, the
            mask is bool.

    Returns:
        (...) bool mask.
    """
    return _in_view(config, step)


@functools.partial(jax.jit, static_argnums=0)
def _in_view(config: ScannerConfig, step) -> Array:
    return jnp.mod(_steps(step), config.n_scans) < config.in_view_per_rev


def direction_sensor(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> Float[Array, "*batch 3"]:
    """Unit beam direction (cos psi, -sin psi, 0) in {A} at step k (eq. 4.15).

    Eq. 4.15 returns the zero vector outside the field of view; here every step gets its unit
    vector and the caller masks with `in_view`, which keeps gradients and normalisations
    downstream free of 0/0.

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: floating output dtype (None: the default JAX float).

    Returns:
        (..., 3) unit vectors in {A}.
    """
    psi = scan_angle(config, step, dtype=dtype)
    return jnp.stack([jnp.cos(psi), -jnp.sin(psi), jnp.zeros_like(psi)], axis=-1)


def _pan_quaternions(config: ScannerConfig, dtype) -> tuple[Array, Array]:
    axis = jnp.asarray(config.pan_axis, dtype=dtype)
    phi = jnp.asarray(config.pan_half_angle, dtype=dtype)
    return lie.axis_angle_to_quat(axis, -phi), lie.axis_angle_to_quat(axis, phi)


def sensor_pose(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> kinematics.Pose:
    """Pose of {A} in {F} at step k: fixed position, panning orientation (eq. 4.2-4.7, 4.12-4.14).

    The orientation is slerp(q_1, q_k, t) with q_1, q_k rotations by -phi and +phi about
    `pan_axis` (for the y axis q = (cos(phi/2), 0, -/+ sin(phi/2), 0), THESIS-NOTES) and
    t = i/(m-1), m = steps_per_sweep, where i runs 0..m-1 forward then m-1..0 back (each end
    pose held for two steps as eq. 4.4 prints it); the pattern has period 2m and continues
    past n_steps. Computed in closed form per step, it equals
    back_and_forth(interpolate(pose_1, pose_k, m), n_loops) for k < n_steps.

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: floating output dtype (None: the default JAX float).

    Returns:
        Pose with position (..., 3) in m and quaternion (..., 4) (w, x, y, z), {F}<-{A}.
    """
    return _sensor_pose(config, step, _float_dtype(dtype))


@functools.partial(jax.jit, static_argnums=(0, 2))
def _sensor_pose(config: ScannerConfig, step, dtype) -> kinematics.Pose:
    k = _steps(step)
    m = config.steps_per_sweep
    j = jnp.mod(k, 2 * m)
    i = jnp.where(j < m, j, 2 * m - 1 - j)
    t = i.astype(dtype) / (m - 1)
    q_first, q_last = _pan_quaternions(config, dtype)
    quaternion = lie.slerp(q_first, q_last, t)
    position = jnp.broadcast_to(jnp.asarray(config.position, dtype=dtype), (*k.shape, 3))
    return kinematics.Pose(position=position, quaternion=quaternion)


def direction_world(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> Float[Array, "*batch 3"]:
    """Unit beam direction in {F} at step k: the sensor orientation applied to it (eq. 4.17).

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: floating output dtype (None: the default JAX float).

    Returns:
        (..., 3) unit vectors in {F} (defined for every step; mask with `in_view`).
    """
    pose = sensor_pose(config, step, dtype=dtype)
    return lie.quat_rotate(pose.quaternion, direction_sensor(config, step, dtype=dtype))


def rays(
    config: ScannerConfig, step: Int[ArrayLike, "*batch"], *, dtype: Any = None
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3"], Bool[Array, "*batch"]]:
    """Beam origins, directions and field-of-view mask in {F} at steps k.

    Args:
        config: scanner configuration.
        step: (...) integer global step indices k.
        dtype: floating output dtype (None: the default JAX float).

    Returns:
        origins (..., 3) in m in {F}, unit directions (..., 3) in {F}, in_view (...) bool.
    """
    pose = sensor_pose(config, step, dtype=dtype)
    directions = beam_directions(pose.quaternion, scan_angle(config, step, dtype=dtype))
    return pose.position, directions, in_view(config, step)


@jax.jit
def beam_directions(
    quaternion: Float[ArrayLike, "*batch 4"], scan_angle: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch 3"]:
    """Unit beam directions R(q) (cos psi, -sin psi, 0) in {F} from the sensor orientations
    q (..., 4) (w, x, y, z) and the mirror angles psi (...) in rad (eq. 4.15, 4.17).

    One compiled program, shared by `rays` and `jaxscan.io.recording_rays`, so that a
    recording of the simulated scanner gives its rays bit for bit.
    """
    psi = jnp.asarray(scan_angle)
    direction = jnp.stack([jnp.cos(psi), -jnp.sin(psi), jnp.zeros_like(psi)], axis=-1)
    return lie.quat_rotate(jnp.asarray(quaternion), direction)
