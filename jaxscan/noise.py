"""Range-noise model of a scanning rangefinder (thesis 4.1.4.2 and 5.1, eq. 4.21, 5.1-5.4).

A measured range is the true range plus a Gaussian error whose mean and standard deviation
are total-degree-4 polynomials in the true range r (m) and the incidence angle theta (rad),
plus a random walk along each scan line (the "surface noise" of eq. 5.4):

    measured = r + mu(r, theta) + sigma(r, theta) * N(0, 1) + walk        (5.1)
    mu       = sum_{i + j <= 4} a_ij r^i theta^j                           (5.2)
    sigma    = max(sigma_floor, sum_{i + j <= 4} b_ij r^i theta^j)         (5.3)
    walk_k   = walk_step * sum_{n = 1}^{k} s_n,  s_n = +-1 equiprobable    (5.4)

A measurement is missing (NaN) when the ray missed (NaN range), when the drop-out rule fires
(theta > dropout_incidence and r > dropout_range), or when the measured value lies outside
the sensor's interval [r_min, r_max].

`hokuyo_ubg04lx()` is the chapter-5 calibration of the Hokuyo UBG-04LX-F01; `fit()` repeats
that calibration on new data. `hokuyo_urg04lx()` and `hokuyo_utm30lx()` are not calibrations:
they are constant/linear sigma models read off the data sheets' accuracy figures (no bias,
no surface walk, no drop-out rule); `PRESETS` maps each scanner preset name to its model.
`sigma_floor` (default 0, the thesis's clip of eq. 5.3 at 0) is what lets a data-sheet
figure such as "+-30 mm, or 3 % of the range beyond 1 m" be written as max(0.03, 0.03 r).
This module imports nothing from the project (floor 1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

__all__ = [
    "NoiseModel",
    "fit",
    "float_dtype",
    "from_dict",
    "PRESETS",
    "hokuyo_ubg04lx",
    "hokuyo_urg04lx",
    "hokuyo_utm30lx",
    "mean",
    "preset",
    "sample",
    "std",
    "surface_walk",
    "to_dict",
    "valid",
]

# Highest total degree i + j of the two polynomials; the tables are (DEGREE+1, DEGREE+1).
DEGREE = 4
_SIZE = DEGREE + 1

# Defaults of the drop-out rule (5.1: "if angle > 75 deg and range > 0.8 m ... NaN") and of the
# Hokuyo UBG-04LX-F01's measurement interval (datasheet: 0.02-5.6 m).
_DROPOUT_INCIDENCE = 75.0 * math.pi / 180.0
_DROPOUT_RANGE = 0.8
_R_MIN = 0.02
_R_MAX = 5.6
# Random-walk step of eq. 5.4; the derivation is in NoiseModel's docstring.
_WALK_STEP = 0.9e-3

# Tables 5.1 and 5.2 as printed (row i: power of r, column j: power of theta). Plain Python
# data, so that importing the module builds no array.
_TABLE_5_1 = (
    (-0.06529, 0.2126, -0.533, 0.4629, -0.1223),
    (0.2024, -0.1906, 0.4006, -0.1791, 0.0),
    (-0.3074, 0.0228, -0.0716, 0.0, 0.0),
    (0.2053, 0.01455, 0.0, 0.0, 0.0),
    (-0.04912, 0.0, 0.0, 0.0, 0.0),
)
_TABLE_5_2 = (
    (0.001242, 0.2126, -0.01128, 0.01162, -0.002746),
    (0.00352, 0.006146, 0.01021, -0.007316, 0.0),
    (-0.005138, -0.00626, -0.0005068, 0.0, 0.0),
    (0.004067, 0.001337, 0.0, 0.0, 0.0),
    (-0.001092, 0.0, 0.0, 0.0, 0.0),
)
_PRINTED_B01 = 0.2126

_SCALAR_FIELDS = ("dropout_incidence", "dropout_range", "walk_step", "r_min", "r_max")
# Scalars that `to_dict` writes only when they differ from 0, so that the files of the
# polynomial (chapter-5) models keep their keys.
_OPTIONAL_FIELDS = ("sigma_floor",)
_DICT_KEYS = ("a", "b", *_SCALAR_FIELDS, *_OPTIONAL_FIELDS)


def _as_float_array(x: Any) -> Array:
    # Integers (e.g. walk_step=0) become the default float type; floats keep their dtype and
    # weak type, so a model built from Python floats does not promote float32 inputs.
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(float)
    return x


def _is_concrete(x: Any) -> bool:
    # Inside jit/vmap a model may be rebuilt from tracers; values can then not be checked.
    return not isinstance(x, jax.core.Tracer)


class NoiseModel(eqx.Module):
    """Parameters of the range-noise model (eq. 5.1-5.4); a pytree, so it can be traced or batched.

    Attributes:
        a: (5, 5) mean coefficients, `a[i, j]` multiplies r^i theta^j (eq. 5.2). r in metres,
            theta in radians, result in metres. Entries with i + j > 4 must be zero.
        b: (5, 5) standard-deviation coefficients, same indexing and units (eq. 5.3).
        dropout_incidence: rad, in [0, pi/2]. Together with `dropout_range`: a ray with
            incidence > dropout_incidence **and** true range > dropout_range returns no
            measurement (NaN). Default 75 deg (section 5.1).
        dropout_range: m, in [0, inf]. Default 0.8 m (section 5.1). `inf` disables drop-outs.
        walk_step: m, in [0, inf). The step `a` of the surface random walk (eq. 5.4); 0 turns
            the walk off. Default 0.9 mm, chosen as follows. Section 5.1 describes the surface
            noise as "peaks ~5 mm deep and ~50 mm wide" on the 0.1 m cube seen at 0.5 m, where
            consecutive mirror steps (2 pi / 1024 rad) land ~3.1 mm apart on the surface. A
            50 mm peak therefore spans n = 50 / 3.1 ~ 16 steps, and its depth is the extent
            (max - min) of the walk over such a window. For a +-a walk of 16 steps the expected
            extent is 5.48 a (exact enumeration or Monte Carlo; the Brownian limit
            sqrt(8 n / pi) a = 6.4 a overestimates it for so few steps), so a = 5 mm / 5.48
            = 0.91 mm, rounded to 0.9 mm. Its spread after k steps is a sqrt(k): about 16 mm
            over a 1 m surface (320 steps), which is the "too large over long surfaces" the
            draft reports. `tests/test_noise.py` checks the 5 mm extent.
        r_min: m, in [0, inf). Measured values below it are returned as NaN. Default 0.02 m.
        r_max: m, in (r_min, inf]. Measured values above it are returned as NaN. Default 5.6 m.
        sigma_floor: m, in [0, inf): the least standard deviation, sigma = max(sigma_floor,
            polynomial) (eq. 5.3 clips at 0, the default). Used by the data-sheet models.

    Raises:
        ValueError: naming the field, its value and the allowed range, for a wrong table shape,
            non-finite coefficients, a non-zero coefficient with i + j > 4, or a scalar out of
            its range (values are checked when they are concrete, i.e. outside `jit`).
    """

    a: Float[Array, "5 5"] = eqx.field(converter=_as_float_array)
    b: Float[Array, "5 5"] = eqx.field(converter=_as_float_array)
    dropout_incidence: Float[Array, ""] = eqx.field(
        default=_DROPOUT_INCIDENCE, converter=_as_float_array
    )
    dropout_range: Float[Array, ""] = eqx.field(default=_DROPOUT_RANGE, converter=_as_float_array)
    walk_step: Float[Array, ""] = eqx.field(default=_WALK_STEP, converter=_as_float_array)
    r_min: Float[Array, ""] = eqx.field(default=_R_MIN, converter=_as_float_array)
    r_max: Float[Array, ""] = eqx.field(default=_R_MAX, converter=_as_float_array)
    sigma_floor: Float[Array, ""] = eqx.field(default=0.0, converter=_as_float_array)

    def __check_init__(self) -> None:
        for name in ("a", "b"):
            table = getattr(self, name)
            if table.shape != (_SIZE, _SIZE):
                raise ValueError(
                    f"NoiseModel.{name} must have shape ({_SIZE}, {_SIZE}), got {table.shape}"
                )
            if not _is_concrete(table):
                continue
            values = np.asarray(table)
            if not np.all(np.isfinite(values)):
                i, j = np.argwhere(~np.isfinite(values))[0]
                raise ValueError(
                    f"NoiseModel.{name}[{i}, {j}] = {values[i, j]} is not finite; "
                    "coefficients must be finite"
                )
            i_idx, j_idx = np.indices(values.shape)
            bad = (i_idx + j_idx > DEGREE) & (values != 0.0)
            if np.any(bad):
                i, j = np.argwhere(bad)[0]
                raise ValueError(
                    f"NoiseModel.{name}[{i}, {j}] = {values[i, j]} must be 0: only terms "
                    f"r^i theta^j with i + j <= {DEGREE} are allowed"
                )
        for name in (*_SCALAR_FIELDS, *_OPTIONAL_FIELDS):
            value = getattr(self, name)
            if value.shape != ():
                raise ValueError(f"NoiseModel.{name} must be a scalar, got shape {value.shape}")
        concrete = [getattr(self, name) for name in _SCALAR_FIELDS]
        if not all(_is_concrete(v) for v in concrete):
            return
        inc, drange, step, r_min, r_max = (float(v) for v in concrete)
        _check_range("NoiseModel.dropout_incidence", inc, 0.0, math.pi / 2, "[0, pi/2] rad")
        _check_range("NoiseModel.dropout_range", drange, 0.0, math.inf, "[0, inf] m")
        _check_range("NoiseModel.walk_step", step, 0.0, math.inf, "[0, inf) m", finite=True)
        _check_range("NoiseModel.r_min", r_min, 0.0, math.inf, "[0, inf) m", finite=True)
        if not (r_max > r_min):
            raise ValueError(
                f"NoiseModel.r_max = {r_max} is outside the allowed range (r_min, inf] m "
                f"with r_min = {r_min}"
            )
        if _is_concrete(self.sigma_floor):
            floor = float(self.sigma_floor)
            _check_range("NoiseModel.sigma_floor", floor, 0.0, math.inf, "[0, inf) m", finite=True)


def _check_range(
    name: str, value: float, lo: float, hi: float, allowed: str, *, finite: bool = False
) -> None:
    ok = lo <= value <= hi and not (finite and not math.isfinite(value))
    if not ok:
        raise ValueError(f"{name} = {value} is outside the allowed range {allowed}")


def hokuyo_ubg04lx(*, printed_b01: bool = False) -> NoiseModel:
    """The chapter-5 noise model of the Hokuyo UBG-04LX-F01 (tables 5.1 and 5.2).

    The tables are used as printed with one exception: table 5.2's b_01 = 0.2126 repeats the
    digits of a_01 and would give sigma ~ 0.1 m at theta = 0.5 rad, against ~2-3 mm from every
    other term and the sensor's +-30 mm specification, so by default b_01 = 0 (THESIS-NOTES).
    Eq. 5.3 also prints `a_40 r^4` in the sigma polynomial; b_40 is meant and used.

    Args:
        printed_b01: restore the printed b_01 = 0.2126.

    Returns:
        A `NoiseModel` with the default drop-out rule (75 deg, 0.8 m), walk step (0.9 mm) and
        measurement interval (0.02-5.6 m).
    """
    b = np.array(_TABLE_5_2, dtype=np.float64)
    if not printed_b01:
        b[0, 1] = 0.0
    return NoiseModel(a=np.array(_TABLE_5_1, dtype=np.float64), b=b)


def _datasheet_model(*, sigma: float, sigma_per_m: float, r_min: float, r_max: float) -> NoiseModel:
    """Zero-mean model with sigma(r) = max(sigma, sigma_per_m r) m, no walk, no drop-outs."""
    b = np.zeros((_SIZE, _SIZE))
    b[1, 0] = sigma_per_m
    return NoiseModel(
        a=np.zeros((_SIZE, _SIZE)),
        b=b,
        sigma_floor=sigma,
        walk_step=0.0,
        dropout_range=math.inf,
        r_min=r_min,
        r_max=r_max,
    )


def hokuyo_urg04lx() -> NoiseModel:
    """A data-sheet sigma model of the Hokuyo URG-04LX (not a calibration).

    The data sheet gives the accuracy as +-30 mm from 60 to 1000 mm and 3 % of the range
    beyond (to 4095 mm). Taken as one standard deviation of a zero-mean Gaussian error,
    sigma(r) = max(0.03 m, 0.03 r): constant 30 mm to 1 m, then linear (b_10 = 0.03,
    `sigma_floor` = 0.03 m). No mean bias, no surface walk, no drop-out rule (the data sheet
    states none); measured values outside 0.06-4.095 m are missing.

    Returns:
        The `NoiseModel`.
    """
    return _datasheet_model(sigma=0.03, sigma_per_m=0.03, r_min=0.06, r_max=4.095)


def hokuyo_utm30lx() -> NoiseModel:
    """A data-sheet sigma model of the Hokuyo UTM-30LX (not a calibration).

    The data sheet gives the accuracy as +-30 mm from 0.1 to 10 m (+-50 mm from 10 to 30 m,
    not modelled). Taken as one standard deviation of a zero-mean Gaussian error: a constant
    sigma = 0.03 m at every range (b_00 = 0.03). No mean bias, no surface walk, no drop-out
    rule; measured values outside 0.1-30 m are missing.

    Returns:
        The `NoiseModel`.
    """
    return _datasheet_model(sigma=0.03, sigma_per_m=0.0, r_min=0.1, r_max=30.0)


# Scanner preset name (`jaxscan.scanner.PRESETS`) -> its noise model.
PRESETS = {
    "hokuyo_ubg04lx": hokuyo_ubg04lx,
    "hokuyo_urg04lx": hokuyo_urg04lx,
    "hokuyo_utm30lx": hokuyo_utm30lx,
}


def preset(name: str, **kwargs: Any) -> NoiseModel:
    """The noise model of scanner preset `name` (`PRESETS`); kwargs go to its function
    (`printed_b01` for "hokuyo_ubg04lx" only).

    Raises:
        ValueError: for an unknown name, listing the allowed ones.
    """
    if name not in PRESETS:
        raise ValueError(f"noise preset {name!r}: allowed " + ", ".join(repr(n) for n in PRESETS))
    return PRESETS[name](**kwargs)


def float_dtype(*xs: ArrayLike) -> jnp.dtype:
    """The dtype the noise of `xs` is computed in: their result type, or the default float
    type where that is not a floating type (integer ranges). Shared with `jaxscan.gated`,
    which must draw in the same dtype to reproduce `sample` bit for bit."""
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return dtype


def _polyval2(c: Float[Array, "5 5"], r: Float[Array, "*b"], theta: Float[Array, "*b"]) -> Array:
    # Nested Horner scheme over the 15 terms with i + j <= 4: an unrolled static loop of
    # element-wise multiply-adds that XLA fuses into one kernel over the samples.
    out = None
    for i in reversed(range(_SIZE)):
        q = c[i, DEGREE - i]
        for j in reversed(range(DEGREE - i)):
            q = q * theta + c[i, j]
        out = q if out is None else out * r + q
    return jnp.broadcast_to(out, jnp.broadcast_shapes(jnp.shape(r), jnp.shape(theta)))


def mean(
    model: NoiseModel, r: Float[ArrayLike, "*#batch"], theta: Float[ArrayLike, "*#batch"]
) -> Float[Array, "*batch"]:
    """Mean range error mu(r, theta) of eq. 5.2.

    Args:
        model: the noise model.
        r: true range in m, any shape broadcasting with `theta`.
        theta: incidence angle in rad.

    Returns:
        mu in m, broadcast shape, dtype of the inputs (float32 stays float32).
    """
    dtype = float_dtype(r, theta)
    r = jnp.asarray(r, dtype)
    theta = jnp.asarray(theta, dtype)
    return _polyval2(model.a.astype(dtype), r, theta)


def std(
    model: NoiseModel, r: Float[ArrayLike, "*#batch"], theta: Float[ArrayLike, "*#batch"]
) -> Float[Array, "*batch"]:
    """Standard deviation sigma(r, theta) of the range error, eq. 5.3 (with b_40 for a_40).

    The polynomial can go negative off the range it was fitted on; it is clipped at
    `model.sigma_floor` (0 unless set).

    Args:
        model: the noise model.
        r: true range in m, any shape broadcasting with `theta`.
        theta: incidence angle in rad.

    Returns:
        sigma >= 0 in m, broadcast shape, dtype of the inputs.
    """
    dtype = float_dtype(r, theta)
    r = jnp.asarray(r, dtype)
    theta = jnp.asarray(theta, dtype)
    floor = model.sigma_floor.astype(dtype)
    return jnp.maximum(_polyval2(model.b.astype(dtype), r, theta), floor)


def surface_walk(
    key: PRNGKeyArray,
    shape: Sequence[int],
    step: Float[ArrayLike, ""],
    *,
    dtype: Any = None,
    restart: Bool[ArrayLike, "*lines steps"] | None = None,
) -> Float[Array, "*lines steps"]:
    """The surface random walk of eq. 5.4, accumulated along the last axis.

    Eq. 5.4 prints -1 + 2 floor(R), which is always -1; the intended step is -1 + 2 round(R),
    i.e. +-step with equal probability. Element k (0-based) of a line holds the sum of the
    first k + 1 steps, as eq. 5.4 sums n = 1 .. nSteps: the walk restarts at every slice along
    the leading axes (one scan line / revolution each).

    Args:
        key: `jax.random` key.
        shape: output shape; leading axes are independent lines, the last axis is the
            consecutive mirror steps of one line. A scalar shape `()` is a line of one step.
        step: the step `a` in m.
        dtype: floating dtype of the result (default: the default float type).
        restart: optional bool array of `shape`: the walk also restarts at these elements
            (their value is their own step alone), e.g. where the scan line reaches a new
            surface. None: only at the start of each line.

    Returns:
        The walk in m, of `shape`. Its values are exact integer multiples of `step` times
        rounding, because the signs are summed as integers before scaling.
    """
    shape = tuple(shape)
    dtype = jnp.result_type(float) if dtype is None else dtype
    line_shape = shape if shape else (1,)
    # int32 partial sums are exact (a line of < 2^31 steps), so every increment is exactly one
    # step before the single multiplication by `step`.
    signs = jax.random.rademacher(key, line_shape, dtype=jnp.int32)
    counts = jnp.cumsum(signs, axis=-1)
    if restart is not None:
        restart = jnp.broadcast_to(jnp.asarray(restart, bool).reshape(line_shape), line_shape)
        index = jnp.arange(line_shape[-1], dtype=jnp.int32)
        # Segmented sum: subtract the partial sum just before the latest restart.
        latest = jax.lax.cummax(jnp.where(restart, index, 0), axis=len(line_shape) - 1)
        before = jnp.take_along_axis(counts - signs, latest, axis=-1)
        counts = counts - before
    walk = counts.astype(dtype) * jnp.asarray(step, dtype)
    return walk.reshape(shape)


def sample(
    model: NoiseModel,
    key: PRNGKeyArray,
    ranges: Float[ArrayLike, "*#lines #steps"],
    incidence: Float[ArrayLike, "*#lines #steps"],
    *,
    walk: bool = True,
    restart: Bool[ArrayLike, "*lines steps"] | None = None,
) -> Float[Array, "*lines steps"]:
    """Noisy range measurements from true ranges (eq. 4.21, 5.1-5.4).

    measured = r + mu(r, theta) + sigma(r, theta) z + walk, z ~ N(0, 1) independent per
    element, and `walk` the surface random walk of `surface_walk` with `model.walk_step`.

    Shape convention: leading axes are independent scan lines (e.g. revolutions, scenarios),
    the last axis is the consecutive mirror steps of one line; the walk accumulates along the
    last axis and restarts at the start of every line. A whole run of `n_rev` revolutions of
    `n_scans` steps is passed as (..., n_rev, n_scans). The walk advances at every step,
    including steps without a measurement: it models the sensor's line, not one surface.

    Args:
        model: the noise model.
        key: `jax.random` key; the same key gives the same output. The Gaussian and the walk
            draw from two sub-keys, so `walk=False` gives the same Gaussian part.
        ranges: true ranges in m; NaN marks a miss. Broadcasts with `incidence`.
        incidence: incidence angles in rad, in [0, pi/2].
        walk: add the surface random walk.
        restart: where the walk restarts besides each line's start (see `surface_walk`);
            `jaxscan.simulate` restarts it where the scan line reaches a new surface.

    Returns:
        Measured ranges in m, broadcast shape, dtype of the inputs (float32 or float64). NaN
        where the input range or incidence is NaN/inf, where the drop-out rule holds
        (incidence > dropout_incidence and true range > dropout_range), and where the measured
        value is outside [r_min, r_max]. Gradients with respect to the inputs are finite
        everywhere (NaN inputs are replaced before the polynomials are evaluated).
    """
    dtype = float_dtype(ranges, incidence)
    r, theta = jnp.broadcast_arrays(jnp.asarray(ranges, dtype), jnp.asarray(incidence, dtype))
    finite = jnp.isfinite(r) & jnp.isfinite(theta)
    # Double-where: evaluate the polynomials on harmless values where the input is missing, so
    # no NaN reaches a gradient through the masked branch.
    r_safe = jnp.where(finite, r, 1.0)
    theta_safe = jnp.where(finite, theta, 0.0)
    key_normal, key_walk = jax.random.split(key)
    z = jax.random.normal(key_normal, r.shape, dtype)
    measured = r_safe + mean(model, r_safe, theta_safe) + std(model, r_safe, theta_safe) * z
    if walk:
        if restart is not None:
            restart = jnp.broadcast_to(jnp.asarray(restart, bool), r.shape)
        measured = measured + surface_walk(
            key_walk, r.shape, model.walk_step, dtype=dtype, restart=restart
        )
    return jnp.where(valid(model, finite, r_safe, theta_safe, measured), measured, jnp.nan)


def valid(
    model: NoiseModel,
    finite: Bool[Array, "*b"],
    r: Float[Array, "*b"],
    theta: Float[Array, "*b"],
    measured: Float[Array, "*b"],
) -> Bool[Array, "*b"]:
    """Whether a sampled range is kept (`sample`): a finite true range, outside the drop-out
    region (incidence theta > dropout_incidence, rad, and true range r > dropout_range, m)
    and a measured value (m) in [r_min, r_max]. Arrays broadcast together; compared in
    `measured`'s dtype. Shared with `jaxscan.gated`, which applies the same rule."""
    dtype = measured.dtype
    dropout = (theta > model.dropout_incidence.astype(dtype)) & (
        r > model.dropout_range.astype(dtype)
    )
    in_interval = (measured >= model.r_min.astype(dtype)) & (measured <= model.r_max.astype(dtype))
    return finite & ~dropout & in_interval


def _as_1d(name: str, x: ArrayLike) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"fit: {name} must be 1-D, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"fit: {name}[{k}] = {arr[k]} is not finite; all values must be finite")
    return arr


def _bin_index(name: str, x: np.ndarray, bins: int | Sequence[float]) -> tuple[np.ndarray, int]:
    # Returns each sample's bin (-1: outside explicit edges) and the number of bins.
    if isinstance(bins, (int, np.integer)) and not isinstance(bins, bool):
        n = int(bins)
        if n < 1:
            raise ValueError(f"fit: {name} = {n} is outside the allowed range [1, inf)")
        lo, hi = float(x.min()), float(x.max())
        if hi == lo:
            return np.zeros(x.shape, dtype=np.int64), n
        idx = np.floor((x - lo) / (hi - lo) * n).astype(np.int64)
        return np.clip(idx, 0, n - 1), n
    edges = np.asarray(bins, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or not np.all(np.diff(edges) > 0):
        raise ValueError(
            f"fit: {name} must be a bin count >= 1 or >= 2 strictly increasing edges, got {bins!r}"
        )
    n = edges.size - 1
    idx = np.searchsorted(edges, x, side="right") - 1
    idx = np.where(x == edges[-1], n - 1, idx)  # the last bin includes its right edge
    return np.where((idx >= 0) & (idx < n), idx, -1), n


def fit(
    r: Float[ArrayLike, " n"],
    theta: Float[ArrayLike, " n"],
    error: Float[ArrayLike, " n"],
    *,
    degree: int = DEGREE,
    r_bins: int | Sequence[float] = 31,
    theta_bins: int | Sequence[float] = 5,
    min_count: int = 10,
    walk_step: float = 0.0,
    dropout_incidence: float = _DROPOUT_INCIDENCE,
    dropout_range: float = _DROPOUT_RANGE,
    r_min: float = _R_MIN,
    r_max: float = _R_MAX,
) -> NoiseModel:
    """Fit the mean and standard-deviation polynomials to calibration data, as chapter 5 did.

    The measurements are binned over (r, theta); each bin with at least `min_count` samples
    gives one data point: the centroid (mean r, mean theta) of its samples, the mean of their
    errors and their standard deviation (ddof = 1). Both polynomials of total degree
    `degree` (terms r^i theta^j, i + j <= degree) are then fitted to these points by
    unweighted linear least squares (`numpy.linalg.lstsq`), on the host in float64.

    The default bins are chapter 5's grid: 0.25-1.75 m in 5 cm steps (31 distances) and 0, 20,
    40, 60, 80 deg (5 angles). An integer bin count n spreads n equal bins over the data's
    extent, which puts each of n equally spaced calibration positions in a bin of its own.
    With continuous data the spread of the mean within a bin inflates that bin's standard
    deviation; use finer bins then.

    Args:
        r: (n,) true ranges in m.
        theta: (n,) incidence angles in rad.
        error: (n,) measured minus true range in m. Drop-outs must be removed beforehand.
        degree: total degree of both polynomials, 1..4.
        r_bins: number of equal-width range bins, or their increasing edges in m.
        theta_bins: number of equal-width incidence bins, or their increasing edges in rad.
            Samples outside explicit edges are ignored.
        min_count: bins with fewer samples are ignored (>= 2).
        walk_step, dropout_incidence, dropout_range, r_min, r_max: copied into the returned
            model (the fit says nothing about them); see `NoiseModel`. The walk is off (0) by
            default, since a walk fitted nowhere should not be added silently.

    Returns:
        A `NoiseModel` with the fitted `a` and `b` (zero beyond `degree`).

    Raises:
        ValueError: naming the argument, for non-1-D, unequal-length or non-finite inputs, a
            degree outside 1..4, bad bins or `min_count`, or when the populated bins cannot
            determine every coefficient.
    """
    r_arr = _as_1d("r", r)
    theta_arr = _as_1d("theta", theta)
    err_arr = _as_1d("error", error)
    if not (r_arr.size == theta_arr.size == err_arr.size):
        raise ValueError(
            "fit: r, theta and error must have equal lengths, got "
            f"{r_arr.size}, {theta_arr.size} and {err_arr.size}"
        )
    if r_arr.size == 0:
        raise ValueError("fit: r, theta and error are empty; at least one sample is needed")
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)):
        raise ValueError(f"fit: degree = {degree!r} must be an integer in [1, {DEGREE}]")
    if not 1 <= degree <= DEGREE:
        raise ValueError(f"fit: degree = {degree} is outside the allowed range [1, {DEGREE}]")
    if isinstance(min_count, bool) or not isinstance(min_count, (int, np.integer)):
        raise ValueError(f"fit: min_count = {min_count!r} must be an integer >= 2")
    if min_count < 2:
        raise ValueError(f"fit: min_count = {min_count} is outside the allowed range [2, inf)")

    ir, nr = _bin_index("r_bins", r_arr, r_bins)
    it, nt = _bin_index("theta_bins", theta_arr, theta_bins)
    inside = (ir >= 0) & (it >= 0)
    flat = (ir * nt + it)[inside]
    r_in, t_in, e_in = r_arr[inside], theta_arr[inside], err_arr[inside]
    n_bins = nr * nt
    count = np.bincount(flat, minlength=n_bins).astype(np.float64)
    used = count >= min_count
    safe = np.where(count > 0, count, 1.0)
    r_c = np.bincount(flat, r_in, n_bins) / safe
    t_c = np.bincount(flat, t_in, n_bins) / safe
    mu = np.bincount(flat, e_in, n_bins) / safe
    # Two-pass variance: subtracting each bin's mean first avoids cancellation.
    ss = np.bincount(flat, (e_in - mu[flat]) ** 2, n_bins)
    sd = np.sqrt(ss / np.where(count > 1, count - 1, 1.0))

    terms = [(i, j) for i in range(degree + 1) for j in range(degree + 1 - i)]
    n_used = int(used.sum())
    design = np.stack([r_c[used] ** i * t_c[used] ** j for i, j in terms], axis=-1)
    rank = np.linalg.matrix_rank(design) if n_used else 0
    if rank < len(terms):
        raise ValueError(
            f"fit: {n_used} bins with >= min_count = {min_count} samples determine only "
            f"{rank} of the {len(terms)} coefficients of degree {degree}; use more distinct "
            "(r, theta) positions, other r_bins/theta_bins, a smaller min_count or degree"
        )
    coef_mu = np.linalg.lstsq(design, mu[used], rcond=None)[0]
    coef_sd = np.linalg.lstsq(design, sd[used], rcond=None)[0]
    a = np.zeros((_SIZE, _SIZE))
    b = np.zeros((_SIZE, _SIZE))
    for (i, j), ca, cb in zip(terms, coef_mu, coef_sd, strict=True):
        a[i, j] = ca
        b[i, j] = cb
    return NoiseModel(
        a=a,
        b=b,
        dropout_incidence=dropout_incidence,
        dropout_range=dropout_range,
        walk_step=walk_step,
        r_min=r_min,
        r_max=r_max,
    )


def to_dict(model: NoiseModel) -> dict[str, Any]:
    """The model as plain Python data (nested lists and floats), e.g. for a TOML file.

    Args:
        model: a concrete (not traced) noise model.

    Returns:
        `{"a": 5x5 list, "b": 5x5 list, "dropout_incidence": rad, "dropout_range": m,
        "walk_step": m, "r_min": m, "r_max": m}` and "sigma_floor": m when it is not 0;
        `from_dict` inverts it exactly.
    """
    out: dict[str, Any] = {
        "a": np.asarray(model.a, dtype=np.float64).tolist(),
        "b": np.asarray(model.b, dtype=np.float64).tolist(),
    }
    for name in _SCALAR_FIELDS:
        out[name] = float(getattr(model, name))
    for name in _OPTIONAL_FIELDS:
        if float(getattr(model, name)) != 0.0:
            out[name] = float(getattr(model, name))
    return out


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def from_dict(d: Mapping[str, Any]) -> NoiseModel:
    """Build a `NoiseModel` from plain data as written by `to_dict` (or read from TOML).

    Args:
        d: mapping with the required keys "a" and "b" (5x5 nested lists of numbers, row i is
            the power of r) and the optional keys "dropout_incidence" (rad), "dropout_range"
            (m), "walk_step" (m), "r_min" (m), "r_max" (m), "sigma_floor" (m); missing
            optional keys take the
            `NoiseModel` defaults.

    Returns:
        The validated model.

    Raises:
        ValueError: naming the key, for an unknown or missing key, a table that is not 5x5
            numbers, a scalar that is not a number, or a value out of range.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"noise model: expected a mapping of keys to values, got {type(d)}")
    unknown = sorted(set(d) - set(_DICT_KEYS))
    if unknown:
        raise ValueError(
            f"noise model: unknown key {unknown[0]!r}; allowed keys are {', '.join(_DICT_KEYS)}"
        )
    kwargs: dict[str, Any] = {}
    for name in ("a", "b"):
        if name not in d:
            raise ValueError(f"noise model: missing key {name!r} ({_SIZE}x{_SIZE} table)")
        table = d[name]
        rows_ok = isinstance(table, Sequence) and len(table) == _SIZE
        rows_ok = rows_ok and all(
            isinstance(row, Sequence) and len(row) == _SIZE and all(_is_number(v) for v in row)
            for row in table
        )
        if not rows_ok:
            raise ValueError(
                f"noise model: key {name!r} must be a {_SIZE}x{_SIZE} table (list of {_SIZE} "
                f"lists of {_SIZE} numbers), got {table!r}"
            )
        kwargs[name] = np.asarray(table, dtype=np.float64)
    for name in (*_SCALAR_FIELDS, *_OPTIONAL_FIELDS):
        if name in d:
            if not _is_number(d[name]):
                raise ValueError(f"noise model: key {name!r} must be a number, got {d[name]!r}")
            kwargs[name] = float(d[name])
    return NoiseModel(**kwargs)
