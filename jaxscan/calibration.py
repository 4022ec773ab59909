"""Noise calibration (`jaxscan fit-noise`): fit the chapter-5 range-noise model to measurements.

Section 5.1 of the thesis measured a flat target at known distances (0.25-1.75 m in 5 cm
steps) and incidence angles (0, 20, 40, 60, 80 deg), fitted total-degree-4 polynomials in
(r, theta) to the mean and the standard deviation of the range error, and plotted both with
the fitted surfaces (figures 5.2-5.4). This module does the same from a CSV file.

Calibration CSV (comma separated, one header line, one measurement per line):

    range,incidence,measured
    0.25,0.0,0.2317
    ...

- `range`: true distance in m (> 0);
- `incidence`: incidence angle in rad, in [0, pi/2]; or, instead, `incidence_deg` in degrees,
  in [0, 90];
- `measured`: the sensor's reading in m (finite, > 0). Drop-outs (no return) are not data:
  leave those rows out.

Column order is free, names are case-insensitive, other columns are ignored, blank lines and
lines starting with `#` are skipped. Errors name the file, the line and the column.

Outputs of `run_fit_noise` in the output folder (written only once everything is computed):

- `noise_model.toml`: the fitted `NoiseModel` as top-level keys `a`, `b` (5x5 tables, row i is
  the power of r, column j the power of theta; m), `dropout_incidence` (rad),
  `dropout_range` (m), `walk_step` (m), `r_min`, `r_max` (m), i.e. `noise.to_dict`; load it
  with `load_noise_toml` (or `noise.from_dict(tomllib.load(...))`).
- `mean_error.png`, `std_error.png`: binned mean / standard deviation of the error with the
  fitted surface over (r, theta) (3D) and against r per incidence bin (2D), as figs. 5.2-5.4.
- `fit_summary.json`: the summary that `run_fit_noise` returns.
"""

from __future__ import annotations

import csv
import dataclasses
import io as _io
import json
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from jaxtyping import Float

from jaxscan import _files, noise
from jaxscan.noise import NoiseModel

__all__ = [
    "BinnedErrors",
    "bin_errors",
    "load_noise_toml",
    "noise_model_toml",
    "plot_fit",
    "read_calibration_csv",
    "run_fit_noise",
    "write_calibration_csv",
]

_COLUMNS = ("range", "incidence", "measured")


# --------------------------------------------------------------------------- CSV


def _parse_number(where: str, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}, column {column!r}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        hint = " (a drop-out? leave rows without a measurement out)" if column == "measured" else ""
        raise ValueError(f"{where}, column {column!r}: {text.strip()!r} is not finite{hint}")
    return value


def read_calibration_csv(
    path: str | Path,
) -> tuple[Float[np.ndarray, " n"], Float[np.ndarray, " n"], Float[np.ndarray, " n"]]:
    """Read calibration measurements (format in the module docstring).

    Args:
        path: the CSV file.

    Returns:
        r (n,) true ranges in m, theta (n,) incidence angles in rad, measured (n,) readings in
        m; float64.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file, line and column: missing header or column, duplicate
            column, both `incidence` and `incidence_deg`, wrong field count, a value that is not
            a finite number or out of range, no data rows.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not a UTF-8 text file ({error})") from None
    reader = csv.reader(_io.StringIO(text))
    header: list[str] | None = None
    index: dict[str, int] = {}
    degrees = False
    rows: list[tuple[float, float, float]] = []
    for fields in reader:
        line = reader.line_num
        if not fields or all(not f.strip() for f in fields) or fields[0].lstrip().startswith("#"):
            continue
        where = f"{path}:{line}"
        if header is None:
            header = [f.strip().lower() for f in fields]
            index, degrees = _header_columns(where, header)
            continue
        if len(fields) != len(header):
            raise ValueError(f"{where}: has {len(fields)} fields, the header has {len(header)}")
        incidence_name = "incidence_deg" if degrees else "incidence"
        r = _parse_number(where, "range", fields[index["range"]])
        theta = _parse_number(where, incidence_name, fields[index["incidence"]])
        measured = _parse_number(where, "measured", fields[index["measured"]])
        if r <= 0:
            raise ValueError(f"{where}, column 'range': {r} must be > 0 m")
        limit = 90.0 if degrees else math.pi / 2
        if not 0.0 <= theta <= limit:
            unit = "deg" if degrees else "rad"
            raise ValueError(
                f"{where}, column {incidence_name!r}: {theta} is outside [0, {limit:.6g}] {unit}"
            )
        if measured <= 0:
            raise ValueError(f"{where}, column 'measured': {measured} must be > 0 m")
        rows.append((r, math.radians(theta) if degrees else theta, measured))
    if header is None:
        raise ValueError(f"{path}: empty; expected a header line 'range,incidence,measured'")
    if not rows:
        raise ValueError(f"{path}: has a header but no data rows")
    data = np.array(rows, dtype=np.float64)
    return data[:, 0].copy(), data[:, 1].copy(), data[:, 2].copy()


def _header_columns(where: str, header: list[str]) -> tuple[dict[str, int], bool]:
    seen: dict[str, int] = {}
    for i, name in enumerate(header):
        if name in seen:
            raise ValueError(f"{where}: header: column {name!r} appears twice")
        seen[name] = i
    if "incidence" in seen and "incidence_deg" in seen:
        raise ValueError(f"{where}: header: give 'incidence' (rad) or 'incidence_deg', not both")
    degrees = "incidence_deg" in seen
    if degrees:
        seen["incidence"] = seen["incidence_deg"]
    for name in _COLUMNS:
        if name not in seen:
            try:
                [float(v) for v in header if v]
                numeric = True
            except ValueError:
                numeric = False
            hint = " (the header line is missing?)" if numeric else ""
            label = "'incidence' or 'incidence_deg'" if name == "incidence" else repr(name)
            raise ValueError(
                f"{where}: header: missing column {label}; expected columns range, incidence "
                f"(or incidence_deg), measured, got {', '.join(header)}{hint}"
            )
    return {name: seen[name] for name in _COLUMNS}, degrees


def write_calibration_csv(
    path: str | Path,
    r: Float[np.ndarray, " n"],
    theta: Float[np.ndarray, " n"],
    measured: Float[np.ndarray, " n"],
    *,
    degrees: bool = False,
) -> Path:
    """Write calibration measurements as CSV (atomically), readable by `read_calibration_csv`.

    Values are written with Python's shortest round-trip repr, so reading gives them back
    exactly.

    Args:
        path: output file.
        r: (n,) true ranges in m.
        theta: (n,) incidence angles in rad (written in degrees under `incidence_deg` when
            `degrees`).
        measured: (n,) readings in m.
        degrees: write the incidence in degrees.

    Returns:
        The path written.
    """
    columns = [np.asarray(x, dtype=np.float64) for x in (r, theta, measured)]
    if any(c.ndim != 1 for c in columns) or len({c.size for c in columns}) != 1:
        raise ValueError(
            "write_calibration_csv: r, theta and measured must be 1-D of equal length, got "
            f"shapes {[c.shape for c in columns]}"
        )
    if degrees:
        columns[1] = np.degrees(columns[1])
    name = "incidence_deg" if degrees else "incidence"
    lines = [f"range,{name},measured"]
    lines += [f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(*columns, strict=True)]
    return _files.write_text(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------- binning


@dataclasses.dataclass(frozen=True)
class BinnedErrors:
    """Per-bin statistics of the range error, for the bins `noise.fit` uses.

    Attributes (b bins with at least `min_count` samples):
        r: (b,) mean true range of the bin's samples, m.
        theta: (b,) mean incidence, rad.
        mean: (b,) mean error (measured - true), m.
        std: (b,) standard deviation of the error (ddof = 1), m.
        count: (b,) samples per bin.
        theta_bin: (b,) index of the incidence bin (for plotting per angle).
        n_bins: number of bins in the grid (populated or not).
    """

    r: np.ndarray
    theta: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray
    theta_bin: np.ndarray
    n_bins: int


def _bin_index(x: np.ndarray, bins: int | Sequence[float]) -> tuple[np.ndarray, int]:
    # Same rule as noise.fit (documented there): n equal bins over the data's extent, the last
    # one closed; or explicit increasing edges, -1 outside them.
    if isinstance(bins, (int, np.integer)) and not isinstance(bins, bool):
        n = int(bins)
        lo, hi = float(x.min()), float(x.max())
        if hi == lo:
            return np.zeros(x.shape, dtype=np.int64), n
        return np.clip(np.floor((x - lo) / (hi - lo) * n).astype(np.int64), 0, n - 1), n
    edges = np.asarray(bins, dtype=np.float64)
    n = edges.size - 1
    idx = np.searchsorted(edges, x, side="right") - 1
    idx = np.where(x == edges[-1], n - 1, idx)
    return np.where((idx >= 0) & (idx < n), idx, -1), n


def bin_errors(
    r: Float[np.ndarray, " n"],
    theta: Float[np.ndarray, " n"],
    error: Float[np.ndarray, " n"],
    *,
    r_bins: int | Sequence[float] = 31,
    theta_bins: int | Sequence[float] = 5,
    min_count: int = 10,
) -> BinnedErrors:
    """Bin the errors over (r, theta) exactly as `noise.fit` does (the points it fits).

    Args:
        r: (n,) true ranges in m.
        theta: (n,) incidence angles in rad.
        error: (n,) measured minus true range in m.
        r_bins, theta_bins, min_count: as in `noise.fit` (validated there).

    Returns:
        The statistics of the bins with at least `min_count` samples.
    """
    r, theta, error = (np.asarray(x, dtype=np.float64) for x in (r, theta, error))
    ir, nr = _bin_index(r, r_bins)
    it, nt = _bin_index(theta, theta_bins)
    inside = (ir >= 0) & (it >= 0)
    flat = (ir * nt + it)[inside]
    n_bins = nr * nt
    count = np.bincount(flat, minlength=n_bins)
    safe = np.maximum(count, 1).astype(np.float64)
    r_c = np.bincount(flat, r[inside], n_bins) / safe
    t_c = np.bincount(flat, theta[inside], n_bins) / safe
    mu = np.bincount(flat, error[inside], n_bins) / safe
    ss = np.bincount(flat, (error[inside] - mu[flat]) ** 2, n_bins)
    sd = np.sqrt(ss / np.maximum(count - 1, 1))
    used = count >= min_count
    return BinnedErrors(
        r=r_c[used],
        theta=t_c[used],
        mean=mu[used],
        std=sd[used],
        count=count[used],
        theta_bin=(np.arange(n_bins) % nt)[used],
        n_bins=n_bins,
    )


# --------------------------------------------------------------------------- model file


def _polyval(table: np.ndarray, r: np.ndarray, theta: np.ndarray) -> np.ndarray:
    # Host-side float64 eq. 5.2/5.3 (independent of JAX's x64 flag), sum of a_ij r^i theta^j.
    out = np.zeros(np.broadcast_shapes(np.shape(r), np.shape(theta)))
    for i in range(table.shape[0]):
        for j in range(table.shape[1] - i):
            if table[i, j] != 0.0:
                out = out + table[i, j] * r**i * theta**j
    return out


def _surfaces(model: NoiseModel, r: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, ...]:
    a = np.asarray(model.a, dtype=np.float64)
    b = np.asarray(model.b, dtype=np.float64)
    return _polyval(a, r, theta), np.maximum(_polyval(b, r, theta), float(model.sigma_floor))


def noise_model_toml(model: NoiseModel, *, comment: str | None = None) -> str:
    """The model as TOML text (`noise.to_dict` keys at top level), with optional `#` comment."""
    text = tomli_w.dumps(noise.to_dict(model))
    if comment:
        text = "".join(f"# {line}\n" for line in comment.splitlines()) + text
    return text


def load_noise_toml(path: str | Path) -> NoiseModel:
    """Load a noise model written by `run_fit_noise` (or any TOML with `noise.to_dict` keys).

    Args:
        path: the TOML file.

    Returns:
        The validated NoiseModel.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file, for invalid TOML or a bad key/table (see `noise.from_dict`).
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML ({error})") from None
    try:
        return noise.from_dict(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


# --------------------------------------------------------------------------- figures


def plot_fit(model: NoiseModel, bins: BinnedErrors, quantity: str):
    """Figure of the binned mean or standard deviation of the error with the fitted surface.

    Left: the bins' values as points over (r, theta) and the fitted polynomial as a surface
    (fig. 5.2/5.3 with 5.4), left out in the drop-out region. Right: the same against r, one
    colour per incidence bin, with the fitted curve at that bin's mean incidence. Values in
    mm, angles in deg.

    Args:
        model: the fitted model.
        bins: the binned data it was fitted to.
        quantity: "mean" or "std".

    Returns:
        A matplotlib Figure (not attached to pyplot; the caller saves it).
    """
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401 - registers the 3d projection

    if quantity not in ("mean", "std"):
        raise ValueError(f"plot_fit: quantity must be 'mean' or 'std', got {quantity!r}")
    pick = 0 if quantity == "mean" else 1
    values = 1e3 * (bins.mean if quantity == "mean" else bins.std)
    label = "mean error (mm)" if quantity == "mean" else "std of error (mm)"
    figure = Figure(figsize=(12, 5), layout="constrained")
    ax3 = figure.add_subplot(1, 2, 1, projection="3d")
    r_grid = np.linspace(bins.r.min(), bins.r.max(), 40)
    t_grid = np.linspace(bins.theta.min(), bins.theta.max(), 30)
    R, T = np.meshgrid(r_grid, t_grid)
    surface = 1e3 * _surfaces(model, R, T)[pick]
    # No data (and no measurement) in the drop-out region: the polynomial is not drawn there.
    dropout = (T > float(model.dropout_incidence)) & (R > float(model.dropout_range))
    surface = np.where(dropout, np.nan, surface)
    ax3.plot_surface(R, np.degrees(T), surface, cmap="viridis", alpha=0.55, linewidth=0)
    ax3.scatter(bins.r, np.degrees(bins.theta), values, color="k", s=8, depthshade=False)
    ax3.set_xlabel("range r (m)")
    ax3.set_ylabel("incidence (deg)")
    ax3.set_zlabel(label)
    ax3.set_title(f"{label}: bins (points) and fitted polynomial (surface)")
    ax2 = figure.add_subplot(1, 2, 2)
    for k in np.unique(bins.theta_bin):
        sel = bins.theta_bin == k
        theta_k = float(np.mean(bins.theta[sel]))
        order = np.argsort(bins.r[sel])
        line = ax2.plot(bins.r[sel][order], values[sel][order], "o", ms=3)[0]
        r_line = np.linspace(bins.r[sel].min(), bins.r[sel].max(), 60)
        fitted = 1e3 * _surfaces(model, r_line, np.full_like(r_line, theta_k))[pick]
        ax2.plot(
            r_line, fitted, "-", color=line.get_color(), label=f"{math.degrees(theta_k):.0f} deg"
        )
    ax2.set_xlabel("range r (m)")
    ax2.set_ylabel(label)
    ax2.grid(True, alpha=0.3)
    ax2.legend(title="incidence (points: bins, lines: fit)", fontsize=8)
    return figure


def _png_bytes(figure) -> bytes:
    buffer = _io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    return buffer.getvalue()


# --------------------------------------------------------------------------- command


def run_fit_noise(
    input_path: str | Path,
    out_dir: str | Path,
    *,
    r_bins: int | Sequence[float] = 31,
    theta_bins: int | Sequence[float] = 5,
    min_count: int = 10,
    walk_step: float = 0.0,
) -> dict[str, Any]:
    """`jaxscan fit-noise`: fit the chapter-5 noise model to a calibration CSV and save it.

    Reads the CSV (`read_calibration_csv`), fits `noise.fit(r, theta, measured - r)` with the
    given binning (default: chapter 5's grid, 31 ranges x 5 angles), renders the figures and
    only then writes, atomically, `noise_model.toml`, `mean_error.png`, `std_error.png` and
    `fit_summary.json` into `out_dir` (created if needed). Nothing is written when reading or
    fitting fails.

    Args:
        input_path: calibration CSV.
        out_dir: output folder.
        r_bins, theta_bins, min_count: binning, as in `noise.fit`.
        walk_step: the surface random-walk step (m) stored in the model; calibration data
            does not determine it (0: off).

    Returns:
        Summary: input, n_samples, bins_used, bins_total, rms and max residuals (m) of the
        mean and std surfaces at the bins, the data's extent, and the output paths.

    Raises:
        FileNotFoundError, ValueError: from reading (naming file, line, column) or fitting.
    """
    input_path = Path(input_path)
    out_dir = Path(out_dir)
    r, theta, measured = read_calibration_csv(input_path)
    error = measured - r
    try:
        model = noise.fit(
            r,
            theta,
            error,
            r_bins=r_bins,
            theta_bins=theta_bins,
            min_count=min_count,
            walk_step=walk_step,
        )
    except ValueError as err:
        raise ValueError(f"{input_path}: {err}") from None
    bins = bin_errors(r, theta, error, r_bins=r_bins, theta_bins=theta_bins, min_count=min_count)
    fit_mean, fit_std = _surfaces(model, bins.r, bins.theta)
    res_mean = bins.mean - fit_mean
    res_std = bins.std - fit_std
    paths = {
        "noise_model": out_dir / "noise_model.toml",
        "mean_error": out_dir / "mean_error.png",
        "std_error": out_dir / "std_error.png",
        "summary": out_dir / "fit_summary.json",
    }
    summary: dict[str, Any] = {
        "input": str(input_path),
        "n_samples": int(r.size),
        "bins_used": int(bins.r.size),
        "bins_total": int(bins.n_bins),
        "min_count": int(min_count),
        "rms_mean_residual_m": float(np.sqrt(np.mean(res_mean**2))),
        "max_mean_residual_m": float(np.max(np.abs(res_mean))),
        "rms_std_residual_m": float(np.sqrt(np.mean(res_std**2))),
        "max_std_residual_m": float(np.max(np.abs(res_std))),
        "range_m": [float(r.min()), float(r.max())],
        "incidence_rad": [float(theta.min()), float(theta.max())],
        "outputs": {name: str(p) for name, p in paths.items()},
    }
    toml_text = noise_model_toml(
        model,
        comment=(
            f"Range-noise model (thesis eq. 5.1-5.3) fitted by jaxscan fit-noise to {input_path}\n"
            f"{r.size} samples in {bins.r.size} bins; rms residual mean "
            f"{summary['rms_mean_residual_m']:.3g} m, std {summary['rms_std_residual_m']:.3g} m"
        ),
    )
    mean_png = _png_bytes(plot_fit(model, bins, "mean"))
    std_png = _png_bytes(plot_fit(model, bins, "std"))
    summary_text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
    _files.write_text(paths["noise_model"], toml_text)
    _files.write_bytes(paths["mean_error"], mean_png)
    _files.write_bytes(paths["std_error"], std_png)
    _files.write_text(paths["summary"], summary_text)
    return summary
