"""Figures of a simulation: error against time (like figures 4.8-4.21), usable from Python
and notebooks. Matplotlib is imported lazily, so importing jaxscan does not load it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_PLOTTED = 4000
"""The most samples of a history a figure draws: longer histories are drawn at evenly
spaced samples (and the last). A `save="full"` history of a 4-s run has ~146,000 steps:
drawn whole, its replay figures took 12.8 s of a 20-s replay (matplotlib's line paths and
the `legend(loc="best")` search over them); a figure is ~700 pixels wide."""


def plotted(n: int) -> np.ndarray:
    """The indices (<= `MAX_PLOTTED`) of a history of `n` samples that figures draw: every
    k-th, k = ceil(n / MAX_PLOTTED), and the last."""
    stride = max(1, -(-n // MAX_PLOTTED))
    index = np.arange(0, n, stride)
    if n and index[-1] != n - 1:
        index = np.append(index, n - 1)
    return index


def plot_errors(history, *, title: str | None = None, axes=None):
    """Orientation (deg), position (mm) and size (%) error of the estimate against time.

    Arguments:
        history: a `simulate.History` (or a mapping with the same keys, e.g. a loaded
            result.npz) with `times`, `orientation_error` (rad), `position_error` (m) and
            `size_error` (relative); drawn at `MAX_PLOTTED` samples at most (`plotted`).
        axes: three matplotlib Axes to draw on; new ones (a pyplot figure, shown in
            notebooks) when None.
    Returns:
        The matplotlib Figure.
    """
    get = _sampled_getter(history)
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


def _sampled_getter(history):
    """get(key) -> the history's array at the samples a figure draws (`plotted`)."""
    get = history.__getitem__ if isinstance(history, dict) else lambda k: getattr(history, k)
    index = plotted(len(np.asarray(get("times"))))
    return lambda key: np.asarray(get(key))[index]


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


def plot_estimate(history, *, frame_id: str | None = None, title: str | None = None, axes=None):
    """The estimate against time: position (m), roll/pitch/yaw (deg, `replay.roll_pitch_yaw`)
    and size (mm) of the target in {F} (`frame_id`, for the labels), the ground truth dashed
    where the history has one (`true_pose` not NaN).

    Arguments:
        history: a `simulate.History` (or a mapping with its keys: `times`, `pose`, `size`,
            `true_pose`); drawn at `MAX_PLOTTED` samples at most (`plotted`).
        axes: three matplotlib Axes to draw on (`estimate_axes`); new pyplot ones when None.
    Returns:
        The matplotlib Figure.
    """
    from jaxscan.replay import roll_pitch_yaw

    get = _sampled_getter(history)
    times = np.asarray(get("times"))
    pose = np.asarray(get("pose"), dtype=np.float64)
    true_pose = np.asarray(get("true_pose"), dtype=np.float64)
    has_truth = bool(np.all(np.isfinite(true_pose)))
    if axes is None:
        import matplotlib.pyplot as plt

        figure, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True, layout="constrained")
    else:
        figure = axes[0].figure
    frame = f" in {frame_id}" if frame_id else ""

    def angles(poses):
        return np.rad2deg(np.unwrap(roll_pitch_yaw(poses[:, :3, :3]), axis=0))

    colors = ("tab:red", "tab:green", "tab:blue")
    rows = [
        (f"position{frame} (m)", pose[:, :3, 3], true_pose[:, :3, 3], ("x", "y", "z")),
        (f"orientation{frame} (deg)", angles(pose), None, ("roll", "pitch", "yaw")),
    ]
    if has_truth:
        rows[1] = (*rows[1][:2], angles(true_pose), rows[1][3])
    for ax, (label, values, truth, names) in zip(axes[:2], rows, strict=True):
        for i, (name, color) in enumerate(zip(names, colors, strict=True)):
            ax.plot(times, values[:, i], lw=1.2, color=color, label=name)
            if has_truth and truth is not None:
                ax.plot(times, truth[:, i], lw=0.8, ls="--", color=color)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small", ncols=3)
    axes[2].plot(times, 1e3 * np.asarray(get("size")), lw=1.2, color="k")
    axes[2].set_ylabel("size (mm)")
    axes[2].grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    if title:
        axes[0].set_title(title + (" (truth dashed)" if has_truth else ""))
    return figure


def estimate_axes():
    """Three stacked Axes for `plot_estimate` on a figure made without pyplot."""
    return error_axes()


def feature_edges(vertices, triangles, *, cos_tolerance: float = 1e-6) -> np.ndarray:
    """The edges (E, 2) of a triangle mesh between faces that are not coplanar, and boundary
    edges: a cube's 12 edges, not its faces' diagonals (triangles' winding need not agree)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles)
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    adjacent: dict[tuple[int, int], list[int]] = {}
    for t, tri in enumerate(triangles):
        for i in range(3):
            u, v = int(tri[i]), int(tri[(i + 1) % 3])
            adjacent.setdefault((min(u, v), max(u, v)), []).append(t)
    edges = [
        edge
        for edge, faces in adjacent.items()
        if len(faces) == 1
        or any(abs(normals[faces[0]] @ normals[f]) < 1.0 - cos_tolerance for f in faces[1:])
    ]
    return np.array(sorted(edges), dtype=np.int64).reshape(-1, 2)


def plot_last_sweep(
    points,
    pose,
    size: float,
    mesh=None,
    *,
    frame_id: str | None = None,
    truth_pose=None,
    truth_size: float | None = None,
    title: str | None = None,
    axes=None,
):
    """The last sweep's target points with the estimated target drawn in: its mesh's edges
    (`feature_edges`) scaled by `size` at `pose` (4, 4) in {F}; the true target dashed where
    `truth_pose` is given. Three views: 3D, top (x-y) and side (x-z), equal scales.

    Arguments:
        points: (m, 3) target points in {F}, m (`replay.last_sweep_points`).
        mesh: the unit target mesh (default: the unit cube).
        axes: a 3D Axes and two 2D Axes (`sweep_axes`); new pyplot ones when None.
    Returns:
        The matplotlib Figure.
    """
    from jaxscan.mesh import cube

    mesh = cube(1.0) if mesh is None else mesh
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    edges = feature_edges(vertices, np.asarray(mesh.triangles))
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if axes is None:
        import matplotlib.pyplot as plt

        figure = plt.figure(figsize=(12, 4.5), layout="constrained")
        axes = _sweep_axes_on(figure)
    figure = axes[0].figure

    def placed(target_pose, target_size):
        target_pose = np.asarray(target_pose, dtype=np.float64)
        return (target_size * vertices) @ target_pose[:3, :3].T + target_pose[:3, 3]

    drawn = [(placed(pose, size), "tab:red", "-", "estimate")]
    if truth_pose is not None:
        drawn.append((placed(truth_pose, truth_size or size), "k", "--", "truth"))
    frame = f" ({frame_id})" if frame_id else ""
    views = ((0, 1, 2), (0, 1), (0, 2))
    names = "xyz"
    for ax, view in zip(axes, views, strict=True):
        ax.scatter(*(points[:, i] for i in view), s=2, color="tab:blue", label="target points")
        for corners, color, style, label in drawn:
            for k, (u, v) in enumerate(edges):
                ax.plot(
                    *(corners[[u, v], i] for i in view),
                    color=color,
                    ls=style,
                    lw=1.2,
                    label=label if k == 0 else None,
                )
        ax.set_xlabel(f"x{frame} (m)")
        ax.set_ylabel(f"{names[view[1]]}{frame} (m)")
        if len(view) == 3:
            ax.set_zlabel(f"z{frame} (m)")
            ax.tick_params(labelsize="x-small")
    everything = np.concatenate([points] + [corners for corners, *_ in drawn])
    centre = 0.5 * (everything.min(axis=0) + everything.max(axis=0))
    half = 0.55 * float(np.max(everything.max(axis=0) - everything.min(axis=0)))
    for ax, view in zip(axes, views, strict=True):
        limits = [(centre[i] - half, centre[i] + half) for i in view]
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        if len(view) == 3:
            ax.set_zlim(*limits[2])
            ax.set_box_aspect((1, 1, 1))
        else:
            ax.set_aspect("equal", adjustable="box")
            ax.grid(True, alpha=0.3)
    axes[1].legend(loc="best", fontsize="small")
    if title:
        figure.suptitle(title)
    return figure


def _sweep_axes_on(figure):
    # Room between the panels for the 3D view's z label, which constrained layout ignores.
    figure.get_layout_engine().set(w_pad=0.25)
    return [
        figure.add_subplot(1, 3, 1, projection="3d"),
        figure.add_subplot(1, 3, 2),
        figure.add_subplot(1, 3, 3),
    ]


def sweep_axes():
    """A 3D Axes and two 2D Axes for `plot_last_sweep` on a figure made without pyplot."""
    from matplotlib.figure import Figure

    return _sweep_axes_on(Figure(figsize=(12, 4.5), layout="constrained"))
