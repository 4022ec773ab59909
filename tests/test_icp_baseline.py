"""The ICP baseline (experiments.icp_baseline): sweep grouping, model sampling, registration."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import icp_baseline as icp
from jaxscan import mesh


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def test_sweep_groups_partition_the_target_rays():
    n, length = 23, 5
    is_target = np.zeros(n, bool)
    is_target[[0, 3, 4, 5, 9, 12, 21, 22]] = True
    measured = np.full(n, 0.5)
    measured[[4, 7]] = np.nan  # a flagged NaN is dropped, an unflagged one changes nothing
    groups = icp.sweep_groups(is_target, measured, length)
    # 23 = 4 sweeps of 5 + 3 steps (>= 2.5: a sweep of its own).
    assert [last for last, _ in groups] == [4, 9, 14, 19, 22]
    assert [rays.tolist() for _, rays in groups] == [[0, 3], [5, 9], [12], [], [21, 22]]
    # A remainder shorter than half a sweep joins the one before.
    groups = icp.sweep_groups(is_target[:21], measured[:21], length)
    assert [last for last, _ in groups] == [4, 9, 14, 20]
    assert groups[-1][1].tolist() == []
    with pytest.raises(ValueError, match="steps_per_sweep"):
        icp.sweep_groups(is_target, measured, 0)


def test_sweep_points_and_surface_samples():
    origins = np.zeros((4, 3))
    directions = np.array([[2.0, 0, 0], [0, 1, 0], [0, 0, 3], [1, 1, 0]])
    ranges = np.array([0.5, 0.25, 1.0, np.sqrt(2)])
    points = icp.sweep_points(origins + 1.0, directions, ranges, np.array([0, 2, 3]))
    np.testing.assert_allclose(points, [[1.5, 1, 1], [1, 1, 2], [2, 2, 1]])
    cube = mesh.cube(0.1)
    samples, normals = icp.sample_surface(cube.vertices, cube.triangles, 0.005)
    # On the surface: one coordinate at +-0.05, the others inside; normals unit, along it.
    on_face = np.isclose(np.abs(samples), 0.05, atol=1e-12)
    assert np.all(on_face.sum(axis=1) >= 1) and np.all(np.abs(samples) <= 0.05 + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    axis = np.argmax(np.abs(normals), axis=1)
    assert np.all(on_face[np.arange(len(samples)), axis])
    # Dense: every point of a face lies within ~spacing of a sample.
    probe = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 2))
    face = np.column_stack([probe, np.full(200, 0.05)])
    nearest = np.min(np.linalg.norm(face[:, None] - samples[None], axis=-1), axis=1)
    assert nearest.max() < 0.005


def test_noise_free_three_faces_recovers_the_pose():
    problem = icp.open3d_problem()
    if problem is not None:
        pytest.skip(f"Open3D cannot be imported: {problem}")
    scenario = icp.faces_scenario(3, noise=False, duration=1.0)
    # A fast pan: four sweeps in 1 s.
    scanner = dataclasses.replace(scenario.scanner, sweep_time=0.25)
    scenario = dataclasses.replace(scenario, scanner=scanner)
    error = eqx.tree_at(
        lambda e: (e.rotation, e.position),
        scenario.initial_error,
        (jnp.deg2rad(jnp.array([2.0, -1.5, 1.0])), jnp.array([0.004, -0.003, 0.002])),
    )
    scenario = eqx.tree_at(lambda s: s.initial_error, scenario, error)
    result = icp.run_icp(scenario)
    assert result["n_sweeps"] == 4
    assert all(sweep["n_points"] > 100 for sweep in result["sweeps"])
    assert result["final_orientation_error_deg"] < 0.5
    assert result["final_position_error_m"] < 0.002
    assert result["settling_time_s"]["position"] is not None
    assert result["runtime_per_simulated_second_s"] > 0
    with pytest.raises(ValueError, match="noise model"):
        icp.run_icp(scenario, bias_compensation=True)
