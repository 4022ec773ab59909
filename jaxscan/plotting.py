"""Figures of a simulation: error against time (like figures 4.8-4.21), usable from Python
and notebooks. Matplotlib is imported lazily, so importing jaxscan does not load it."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_errors(history, *, title: str | None = None, axes=None):
    """Orientation (deg), position (mm) and size (%) error of the estimate against time.

    Arguments:
        history: a `simulate.History` (or a mapping with the same keys, e.g. a loaded
            result.npz) with `times`, `orientation_error` (rad), `position_error` (m) and
            `size_error` (relative).
        axes: three matplotlib Axes to draw on; new ones (a pyplot figure, shown in
            notebooks) when None.
    Returns:
        The matplotlib Figure.
    """
    get = history.__getitem__ if isinstance(history, dict) else lambda k: getattr(history, k)
    times = np.asarray(get("times"))
    series = [
        ("orientation error (deg)", np.rad2deg(np.asarray(get("orientation_error")))),
        ("position error (mm)", 1e3 * np.asarray(get("position_error"))),
        ("size error (%)", 100 * np.asarray(get("size_error"))),
    ]
    if axes is None:
        import matplotlib.pyplot as plt

        figure, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True, layout="constrained")
    else:
        figure = axes[0].figure
    for ax, (label, values) in zip(axes, series, strict=True):
        ax.plot(times, values, lw=1.2)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="k", lw=0.5)
    axes[-1].set_xlabel("time (s)")
    if title:
        axes[0].set_title(title)
    return figure


def error_axes():
    """Three stacked Axes for `plot_errors` on a figure made without pyplot (for files: no
    GUI backend, nothing to close, and about 0.4 s less to import than pyplot)."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 7), layout="constrained")
    return figure.subplots(3, 1, sharex=True)


def save_figure(figure, path: str | Path) -> Path:
    """Write a figure atomically (temporary file, then renamed) and close it."""
    from jaxscan._files import write_figure

    return write_figure(path, figure)
