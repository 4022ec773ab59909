"""Recordings of a scanning rangefinder on disk: the `.npz` recording format, version 1.

A recording holds n time steps, one per mirror position (ray), in time order: the scanner's
configuration, each step's time, measured range, scan angle and field-of-view flag, the sensor
pose at each step, and optionally the ground truth (the target's pose at each step and its
size). Simulated runs and ROS bags (`jaxscan.rosbag`) are both converted to it, and the
observer can be replayed on it. Frames: {F} inertial, {A} sensor, {B} target.

File format (version 1)
-----------------------
One `.npz` file (a zip archive of `.npy` arrays as written by `numpy.savez_compressed`),
readable with `numpy.load(path, allow_pickle=False)`. Entries, n >= 1 the number of steps:

    entry              shape    dtype           unit  meaning
    header             ()       unicode string  -     JSON object, below
    times              (n,)     float32/float64 s     time of step k, strictly increasing
    ranges             (n,)     float32/float64 m     measured range along the beam; NaN = no
                                                      measurement (no return, drop-out, outside
                                                      [r_min, r_max], out of view); finite
                                                      values are >= 0; never +-inf
    scan_angle         (n,)     float32/float64 rad   mirror angle psi about z of {A}: the
                                                      beam direction in {A} is
                                                      (cos psi, -sin psi, 0)
    in_view            (n,)     bool            1     beam inside the field of view;
                                                      `ranges` is NaN wherever it is False
    sensor_position    (n, 3)   float32/float64 m     origin of {A} in {F} at times[k]
    sensor_quaternion  (n, 4)   float32/float64 1     orientation of {A} in {F} (rotation
                                                      {F}<-{A}), (w, x, y, z), unit norm
                                                      (within 1e-5)
    target_pose        (n, 4, 4) float32/float64 m    optional ground truth: pose of {B} in
                                                      {F}, [[R, p], [0, 0, 0, 1]] at times[k],
                                                      R orthonormal (within 1e-5), det R > 0

No other entries are allowed. Every value except the NaNs of `ranges` must be finite.
Floating arrays keep the dtype they were written with (a float32 simulation reads back bit
for bit as float32).

The header is a JSON object (standard JSON: no NaN or Infinity tokens) with the keys

    "format":      "jaxscan-recording"
    "version":     1
    "n_steps":     n
    "scanner":     the `jaxscan.scanner.ScannerConfig` fields (half_fov, n_scans, rev_per_s,
                   r_min, r_max, pan_half_angle, sweep_time, pan_axis, n_loops, position;
                   units as in ScannerConfig); an unbounded r_max is the string "inf";
                   with that replaced by float("inf"), `ScannerConfig(**scanner)` rebuilds it
    "arrays":      names of the array entries present (the required ones, plus
                   "target_pose" when the ground-truth pose is there)
    "target_size": the target's size in m (the scale of its unit mesh), or null if unknown
    "units":       {entry: unit} for the arrays present, as in the table above ("1": no
                   unit); optional, checked when present
    "metadata":    free JSON object (source, simulation settings, ...)

The scan angle of a step is stored rather than derived from the scanner, so recordings of
sensors whose angles do not fall on the simulated mirror grid keep their true directions. The
scanner configuration is what the observer needs (n_scans for its update set, r_min/r_max);
for real recordings its pan fields are placeholders (see `jaxscan.rosbag.read_bag`).

Reading validates everything above and raises `ValueError` naming the file and the offending
field; writing is atomic (a temporary file renamed into place).
"""

from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxscan import _files
from jaxscan import scanner as scanner_lib
from jaxscan.scanner import ScannerConfig

__all__ = [
    "FORMAT",
    "VERSION",
    "Recording",
    "read_recording",
    "recording_from_scanner",
    "recording_rays",
    "write_recording",
]

FORMAT = "jaxscan-recording"
VERSION = 1

UNITS = {
    "times": "s",
    "ranges": "m",
    "scan_angle": "rad",
    "in_view": "1",
    "sensor_position": "m",
    "sensor_quaternion": "1",
    "target_pose": "m",
}
_REQUIRED = ("times", "ranges", "scan_angle", "in_view", "sensor_position", "sensor_quaternion")
_OPTIONAL = ("target_pose",)
_HEADER_KEYS = ("format", "version", "n_steps", "scanner", "arrays", "target_size", "metadata")

# Unit norm of quaternions and orthonormality of rotation blocks: loose enough for float32.
_UNIT_TOLERANCE = 1e-5


def _float_array(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except Exception as error:  # noqa: BLE001 - any conversion failure is a bad field
        raise ValueError(f"Recording.{name}: not an array ({error})") from None
    if arr.dtype not in (np.float32, np.float64):
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"Recording.{name}: must be a real array, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
    return arr


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, copy=True)
    arr.setflags(write=False)
    return arr


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        if arr.ndim >= 1 and arr.shape[1:] == shape[1:]:
            raise ValueError(
                f"Recording.{name}: has {arr.shape[0]} steps, but times has {shape[0]} "
                f"(shape {arr.shape}, expected {shape})"
            )
        raise ValueError(f"Recording.{name}: must have shape {shape}, got {arr.shape}")


def _first_bad(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _check_finite(name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if np.any(bad):
        index = _first_bad(bad)
        raise ValueError(f"Recording.{name}: {name}{list(index)} = {arr[index]} is not finite")


def _scanner_to_json(config: ScannerConfig) -> dict[str, Any]:
    fields = dataclasses.asdict(config)
    for key, value in fields.items():
        if isinstance(value, tuple):
            fields[key] = list(value)
    if math.isinf(fields["r_max"]):
        fields["r_max"] = "inf"
    return fields


def _scanner_from_json(fields: Any) -> ScannerConfig:
    if not isinstance(fields, Mapping):
        raise ValueError(f"must be a JSON object of ScannerConfig fields, got {fields!r}")
    fields = dict(fields)
    if fields.get("r_max") == "inf":
        fields["r_max"] = math.inf
    known = {f.name for f in dataclasses.fields(ScannerConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"unknown ScannerConfig field {unknown[0]!r}; allowed: {sorted(known)}")
    try:
        return ScannerConfig(**fields)
    except TypeError as error:
        raise ValueError(str(error)) from None


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Recording:
    """A recorded or simulated run: n steps (one per mirror position / ray) in time order.

    Validated on construction (ValueError naming the field); arrays are stored as read-only
    numpy copies, float32/float64 arrays keep their dtype (other real dtypes become float64).
    See the module docstring for the on-disk format.

    Attributes:
        scanner: the rangefinder's configuration (n_scans, r_min, r_max, ... ).
        times: (n,) step times in s, strictly increasing.
        ranges: (n,) measured ranges in m; NaN = no measurement (finite values >= 0, no inf;
            NaN wherever `in_view` is False).
        scan_angle: (n,) mirror angle psi in rad about z of {A}; beam direction in {A} is
            (cos psi, -sin psi, 0).
        in_view: (n,) bool, the beam is inside the field of view.
        sensor_position: (n, 3) origin of {A} in {F} in m at each step's time.
        sensor_quaternion: (n, 4) orientation {F}<-{A} as (w, x, y, z), unit within 1e-5.
        target_pose: optional (n, 4, 4) ground-truth pose of {B} in {F}, [[R, p], [0, 1]].
        target_size: optional ground-truth target size in m (> 0).
        metadata: free JSON-serialisable dict (normalised through JSON, so it equals what
            `read_recording` returns).
    """

    scanner: ScannerConfig
    times: Float[np.ndarray, " n"]
    ranges: Float[np.ndarray, " n"]
    scan_angle: Float[np.ndarray, " n"]
    in_view: Bool[np.ndarray, " n"]
    sensor_position: Float[np.ndarray, "n 3"]
    sensor_quaternion: Float[np.ndarray, "n 4"]
    target_pose: Float[np.ndarray, "n 4 4"] | None = None
    target_size: float | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.scanner, ScannerConfig):
            raise ValueError(
                f"Recording.scanner: must be a ScannerConfig, got {type(self.scanner).__name__}"
            )
        times = _float_array("times", self.times)
        if times.ndim != 1 or times.size == 0:
            raise ValueError(
                f"Recording.times: must have shape (n,) with n >= 1, got {times.shape}"
            )
        n = times.size
        _check_finite("times", times)
        steps = np.diff(times)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0)) + 1
            raise ValueError(
                f"Recording.times: must be strictly increasing, but times[{k}] = {times[k]} "
                f"<= times[{k - 1}] = {times[k - 1]}"
            )
        put("times", _frozen(times))

        in_view = np.asarray(self.in_view)
        if in_view.dtype != np.bool_:
            if not np.issubdtype(in_view.dtype, np.integer) or not np.all(
                (in_view == 0) | (in_view == 1)
            ):
                raise ValueError(f"Recording.in_view: must be a bool array, got {in_view.dtype}")
            in_view = in_view.astype(np.bool_)
        _check_shape("in_view", in_view, (n,))
        put("in_view", _frozen(in_view))

        ranges = _float_array("ranges", self.ranges)
        _check_shape("ranges", ranges, (n,))
        if np.any(np.isinf(ranges)):
            k = int(np.argmax(np.isinf(ranges)))
            raise ValueError(
                f"Recording.ranges: ranges[{k}] = {ranges[k]}; no measurement is NaN, never inf"
            )
        if np.any(ranges < 0):
            k = int(np.argmax(ranges < 0))
            raise ValueError(f"Recording.ranges: ranges[{k}] = {ranges[k]} is negative")
        measured_out_of_view = ~in_view & ~np.isnan(ranges)
        if np.any(measured_out_of_view):
            k = int(np.argmax(measured_out_of_view))
            raise ValueError(
                f"Recording.ranges: ranges[{k}] = {ranges[k]} but in_view[{k}] is False; "
                "steps outside the field of view have no measurement (NaN)"
            )
        put("ranges", _frozen(ranges))

        scan_angle = _float_array("scan_angle", self.scan_angle)
        _check_shape("scan_angle", scan_angle, (n,))
        _check_finite("scan_angle", scan_angle)
        put("scan_angle", _frozen(scan_angle))

        position = _float_array("sensor_position", self.sensor_position)
        _check_shape("sensor_position", position, (n, 3))
        _check_finite("sensor_position", position)
        put("sensor_position", _frozen(position))

        quaternion = _float_array("sensor_quaternion", self.sensor_quaternion)
        _check_shape("sensor_quaternion", quaternion, (n, 4))
        _check_finite("sensor_quaternion", quaternion)
        norm_error = np.abs(np.linalg.norm(quaternion.astype(np.float64), axis=-1) - 1.0)
        if np.any(norm_error > _UNIT_TOLERANCE):
            k = int(np.argmax(norm_error > _UNIT_TOLERANCE))
            raise ValueError(
                f"Recording.sensor_quaternion: sensor_quaternion[{k}] = {quaternion[k]} is not "
                f"a unit quaternion (|q| - 1 = {norm_error[k]:.3g}, tolerance {_UNIT_TOLERANCE})"
            )
        put("sensor_quaternion", _frozen(quaternion))

        if self.target_pose is not None:
            put("target_pose", _frozen(_check_target_pose(self.target_pose, n)))
        if self.target_size is not None:
            size = self.target_size
            if isinstance(size, bool) or not isinstance(size, (int, float, np.number)):
                raise ValueError(f"Recording.target_size: must be a number in m, got {size!r}")
            size = float(size)
            if not (math.isfinite(size) and size > 0):
                raise ValueError(f"Recording.target_size: must be finite and > 0 m, got {size}")
            put("target_size", size)

        if not isinstance(self.metadata, Mapping):
            raise ValueError(f"Recording.metadata: must be a dict, got {type(self.metadata)}")
        try:
            text = json.dumps(dict(self.metadata), allow_nan=False)
        except (TypeError, ValueError) as error:
            raise ValueError(f"Recording.metadata: must be JSON-serialisable ({error})") from None
        put("metadata", json.loads(text))

    @property
    def n_steps(self) -> int:
        """Number of steps n."""
        return int(self.times.size)

    @property
    def has_truth(self) -> bool:
        """Whether the ground-truth target pose is present."""
        return self.target_pose is not None


def _orthonormality_error(R: np.ndarray) -> np.ndarray:
    """max |R R^T - I| of each of the (n, 3, 3) matrices, from the rows' dot products:
    elementwise over n, which is ~10x faster than a batched `@` of 3x3 matrices (0.1 s for
    a 4-s recording's 146,432 poses)."""
    rows = [R[:, i, :] for i in range(3)]
    error = np.zeros(R.shape[0])
    for i in range(3):
        for j in range(i, 3):
            dot = sum(rows[i][:, k] * rows[j][:, k] for k in range(3))
            error = np.maximum(error, np.abs(dot - (1.0 if i == j else 0.0)))
    return error


def _determinant(R: np.ndarray) -> np.ndarray:
    """det of each of the (n, 3, 3) matrices: the rows' triple product r0 . (r1 x r2)."""
    return np.einsum("ni,ni->n", R[:, 0, :], np.cross(R[:, 1, :], R[:, 2, :]))


def _check_target_pose(value: Any, n: int) -> np.ndarray:
    pose = _float_array("target_pose", value)
    _check_shape("target_pose", pose, (n, 4, 4))
    _check_finite("target_pose", pose)
    p64 = pose.astype(np.float64)
    row_error = np.max(np.abs(p64[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])), axis=-1)
    if np.any(row_error > 1e-6):
        k = int(np.argmax(row_error > 1e-6))
        raise ValueError(
            f"Recording.target_pose: target_pose[{k}] has last row {pose[k, 3]}, "
            "expected [0, 0, 0, 1]"
        )
    R = p64[:, :3, :3]
    ortho_error = _orthonormality_error(R)
    bad = (ortho_error > _UNIT_TOLERANCE) | (_determinant(R) <= 0)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(
            f"Recording.target_pose: target_pose[{k}][:3, :3] is not a rotation matrix "
            f"(max |R R^T - I| = {ortho_error[k]:.3g}, det = {np.linalg.det(R[k]):.6g})"
        )
    return pose


# --------------------------------------------------------------------------- writing


def _header(recording: Recording) -> dict[str, Any]:
    arrays = list(_REQUIRED) + [name for name in _OPTIONAL if getattr(recording, name) is not None]
    return {
        "format": FORMAT,
        "version": VERSION,
        "n_steps": recording.n_steps,
        "scanner": _scanner_to_json(recording.scanner),
        "arrays": arrays,
        "target_size": recording.target_size,
        "units": {name: UNITS[name] for name in arrays},
        "metadata": recording.metadata,
    }


def write_recording(path: str | Path, recording: Recording) -> Path:
    """Write a recording as a version-1 `.npz` file, atomically (see the module docstring).

    Args:
        path: output file; written exactly there (no suffix is added), parents created.
        recording: the validated recording.

    Returns:
        The path written.
    """
    if not isinstance(recording, Recording):
        raise ValueError(f"write_recording: expected a Recording, got {type(recording).__name__}")
    header = _header(recording)
    arrays = {name: getattr(recording, name) for name in header["arrays"]}
    text = json.dumps(header, allow_nan=False)
    return _files.write_npz(path, header=np.array(text), **arrays)


# --------------------------------------------------------------------------- reading


def _load_entries(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {name: archive[name] for name in archive.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as error:
        raise ValueError(
            f"{path}: not a readable jaxscan recording (.npz archive): "
            f"{type(error).__name__}: {error}"
        ) from None
    except Exception as error:  # noqa: BLE001 - zlib and friends raise their own types
        raise ValueError(
            f"{path}: corrupt jaxscan recording (.npz archive): {type(error).__name__}: {error}"
        ) from None


def _parse_header(path: Path, entries: Mapping[str, np.ndarray]) -> dict[str, Any]:
    if "header" not in entries:
        raise ValueError(f"{path}: missing entry 'header' (not a jaxscan recording?)")
    raw = entries["header"]
    if raw.shape != () or raw.dtype.kind != "U":
        raise ValueError(
            f"{path}: header: must be a 0-d unicode string, got {raw.dtype} {raw.shape}"
        )
    try:
        header = json.loads(str(raw))
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: header: not valid JSON ({error})") from None
    if not isinstance(header, dict):
        raise ValueError(f"{path}: header: must be a JSON object, got {type(header).__name__}")
    if header.get("format") != FORMAT:
        raise ValueError(
            f"{path}: header.format: expected {FORMAT!r}, got {header.get('format')!r}"
        )
    version = header.get("version")
    if version != VERSION:
        raise ValueError(
            f"{path}: header.version: unsupported version {version!r} (this jaxscan reads "
            f"version {VERSION})"
        )
    missing = [key for key in _HEADER_KEYS if key not in header]
    if missing:
        raise ValueError(f"{path}: header.{missing[0]}: missing")
    return header


def _check_entries(path: Path, header: Mapping[str, Any], entries: Mapping[str, Any]) -> None:
    arrays = header["arrays"]
    if not isinstance(arrays, list) or not all(isinstance(a, str) for a in arrays):
        raise ValueError(f"{path}: header.arrays: must be a list of entry names, got {arrays!r}")
    unknown = sorted(set(arrays) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ValueError(f"{path}: header.arrays: unknown entry {unknown[0]!r}")
    for name in _REQUIRED:
        if name not in arrays:
            raise ValueError(f"{path}: header.arrays: required entry {name!r} not listed")
    for name in arrays:
        if name not in entries:
            raise ValueError(f"{path}: {name}: missing array (listed in header.arrays)")
    extra = sorted(set(entries) - set(arrays) - {"header"})
    if extra:
        raise ValueError(f"{path}: {extra[0]}: array not listed in header.arrays")
    units = header.get("units")
    if units is not None:
        if not isinstance(units, Mapping):
            raise ValueError(f"{path}: header.units: must be a JSON object, got {units!r}")
        for name, unit in units.items():
            if name in UNITS and unit != UNITS[name]:
                raise ValueError(
                    f"{path}: header.units.{name}: expected {UNITS[name]!r}, got {unit!r}"
                )
    n = header["n_steps"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{path}: header.n_steps: must be an integer >= 1, got {n!r}")
    times = entries["times"]
    if times.shape != (n,):
        raise ValueError(f"{path}: times: has shape {times.shape}, but header.n_steps is {n}")


def read_recording(path: str | Path) -> Recording:
    """Read and validate a version-1 recording written by `write_recording`.

    Args:
        path: the `.npz` file.

    Returns:
        The Recording, arrays bit-identical to those written.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: naming the file and the field, for a truncated or corrupt archive, a
            missing or unlisted array, a bad header (format, version, scanner fields), arrays of
            mismatched lengths, non-monotonic times, NaN or non-unit poses, inf ranges, ...
    """
    path = Path(path)
    entries = _load_entries(path)
    header = _parse_header(path, entries)
    _check_entries(path, header, entries)
    try:
        config = _scanner_from_json(header["scanner"])
    except ValueError as error:
        raise ValueError(f"{path}: header.scanner: {error}") from None
    metadata = header["metadata"]
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: header.metadata: must be a JSON object, got {metadata!r}")
    try:
        return Recording(
            scanner=config,
            target_size=header["target_size"],
            metadata=metadata,
            **{name: entries[name] for name in header["arrays"]},
        )
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


# --------------------------------------------------------------------------- helpers


def recording_rays(
    recording: Recording, *, dtype: Any = None
) -> tuple[Float[Array, "n 3"], Float[Array, "n 3"], Bool[Array, " n"]]:
    """Beam origins, directions and field-of-view mask of every step, in {F}.

    direction = R(q) (cos psi, -sin psi, 0) with q the step's sensor quaternion, evaluated by
    the program `jaxscan.scanner.rays` uses (`scanner.beam_directions`), so a recording made
    by `recording_from_scanner` gives bit-identical rays in the same dtype.

    Args:
        recording: the recording.
        dtype: floating dtype of the outputs; None: the promoted dtype of the recording's
            `scan_angle` and sensor pose arrays.

    Returns:
        origins (n, 3) in m, unit directions (n, 3), in_view (n,) bool; all in {F}.
    """
    if dtype is None:
        dtype = np.result_type(
            recording.scan_angle, recording.sensor_position, recording.sensor_quaternion
        )
    psi = jnp.asarray(recording.scan_angle, dtype=dtype)
    quaternion = jnp.asarray(recording.sensor_quaternion, dtype=dtype)
    origins = jnp.asarray(recording.sensor_position, dtype=dtype)
    directions = scanner_lib.beam_directions(quaternion, psi)
    return origins, directions, jnp.asarray(recording.in_view)


def recording_from_scanner(
    config: ScannerConfig,
    ranges: Float[ArrayLike, " n"],
    *,
    target_pose: Float[ArrayLike, "n 4 4"] | None = None,
    target_size: float | None = None,
    metadata: Mapping[str, Any] | None = None,
    dtype: Any = None,
) -> Recording:
    """A recording of steps 0..n-1 of the simulated scanner (`jaxscan.scanner`) with given ranges.

    Times, scan angles, field-of-view flags and sensor poses come from `scanner.step_time`,
    `scan_angle`, `in_view` and `sensor_pose` in `dtype`, so `recording_rays` reproduces
    `scanner.rays` bit for bit.

    Args:
        config: the scanner.
        ranges: (n,) measured ranges in m, NaN = no measurement (NaN out of view).
        target_pose: optional (n, 4, 4) true pose of {B} in {F} per step.
        target_size: optional true target size in m.
        metadata: free JSON-serialisable dict.
        dtype: floating dtype of times, angles and poses; None: that of `ranges` if floating,
            else the default JAX float.

    Returns:
        The validated Recording.
    """
    ranges_np = np.asarray(ranges)
    if ranges_np.ndim != 1:
        raise ValueError(f"recording_from_scanner: ranges must be 1-D, got {ranges_np.shape}")
    if dtype is None:
        dtype = ranges_np.dtype if ranges_np.dtype in (np.float32, np.float64) else None
    steps = jnp.arange(ranges_np.size, dtype=jnp.int32)
    pose = scanner_lib.sensor_pose(config, steps, dtype=dtype)
    return Recording(
        scanner=config,
        times=np.asarray(scanner_lib.step_time(config, steps, dtype=dtype)),
        ranges=ranges_np,
        scan_angle=np.asarray(scanner_lib.scan_angle(config, steps, dtype=dtype)),
        in_view=np.asarray(scanner_lib.in_view(config, steps)),
        sensor_position=np.asarray(pose.position),
        sensor_quaternion=np.asarray(pose.quaternion),
        target_pose=None if target_pose is None else np.asarray(target_pose),
        target_size=target_size,
        metadata={} if metadata is None else dict(metadata),
    )
