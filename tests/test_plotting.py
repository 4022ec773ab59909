"""Tests of the figures (`jaxscan.plotting`), drawn without pyplot as the command line does."""

import numpy as np

from jaxscan import plotting
from jaxscan.lie import make_pose, so3_exp
from jaxscan.mesh import cube


def test_feature_edges_of_the_cube_are_its_twelve_edges():
    mesh = cube(1.0)
    edges = plotting.feature_edges(mesh.vertices, mesh.triangles)
    assert edges.shape == (12, 2)
    vertices = np.asarray(mesh.vertices)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=-1)
    np.testing.assert_allclose(lengths, 1.0)  # no face diagonal (sqrt 2)


def test_last_sweep_figure_draws_points_and_both_cubes(tmp_path):
    pose = np.asarray(make_pose(so3_exp(np.array([0.2, -0.3, 0.5])), np.array([0.5, 0.1, 0.0])))
    rng = np.random.default_rng(0)
    points = pose[:3, 3] + rng.uniform(-0.05, 0.05, (200, 3))
    axes = plotting.sweep_axes()
    figure = plotting.plot_last_sweep(
        points, pose, 0.1, frame_id="world", truth_pose=pose, truth_size=0.1, axes=axes, title="t"
    )
    assert figure is axes[0].figure
    # 12 edges of the estimate and 12 of the truth in each of the three views.
    assert all(len(ax.get_lines()) == 24 for ax in axes)
    assert axes[1].get_xlabel() == "x (world) (m)" and axes[2].get_ylabel() == "z (world) (m)"
    path = plotting.save_figure(figure, tmp_path / "last_sweep.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_estimate_figure_without_truth(tmp_path):
    times = np.linspace(0.0, 1.0, 20)
    rotations = np.asarray(so3_exp(np.outer(times, [0.0, 0.0, 3.0])))  # yaw 0 -> 172 deg
    pose = np.asarray(make_pose(rotations, np.outer(times, [0.1, 0.0, 0.0])))
    history = {
        "times": times,
        "pose": pose,
        "size": np.full(20, 0.1),
        "true_pose": np.full((20, 4, 4), np.nan),
    }
    axes = plotting.estimate_axes()
    figure = plotting.plot_estimate(history, frame_id="map", axes=axes, title="t")
    assert [len(ax.get_lines()) for ax in axes] == [3, 3, 1]  # no dashed truth
    yaw = axes[1].get_lines()[2].get_ydata()
    np.testing.assert_allclose(yaw, np.rad2deg(3.0 * times), atol=1e-9)
    assert axes[0].get_ylabel() == "position in map (m)"
    plotting.save_figure(figure, tmp_path / "estimate.png")
    assert (tmp_path / "estimate.png").stat().st_size > 0


def test_long_histories_are_drawn_at_evenly_spaced_samples_and_the_last():
    assert list(plotting.plotted(5)) == [0, 1, 2, 3, 4]
    n = 146_432  # a save="full" history of a 4-s replay
    index = plotting.plotted(n)
    assert len(index) <= plotting.MAX_PLOTTED + 1 and index[0] == 0 and index[-1] == n - 1
    assert len(set(np.diff(index[:-1]))) == 1
    history = {
        "times": np.linspace(0.0, 4.0, n),
        "orientation_error": np.zeros(n),
        "position_error": np.zeros(n),
        "size_error": np.linspace(0.3, 0.0, n),
    }
    figure = plotting.plot_errors(history, axes=plotting.error_axes())
    line = figure.axes[2].get_lines()[0]
    assert len(line.get_xdata()) == len(index)
    np.testing.assert_allclose(line.get_ydata()[[0, -1]], [30.0, 0.0])
