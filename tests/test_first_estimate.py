"""`jaxscan.first_estimate`: the global first estimate from one sweep of target points."""

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxscan import first_estimate, metrics
from jaxscan import simulate as sim
from jaxscan.lie import make_pose, so3_exp
from jaxscan.mesh import cube, tetrahedron
from jaxscan.scenario import three_faces_rotation, two_faces_rotation

SYMMETRY = np.asarray(metrics.cube_rotations())
BASE = {1: np.eye(3), 2: np.asarray(two_faces_rotation()), 3: np.asarray(three_faces_rotation())}


def orientation_error_deg(estimate, truth, symmetry=SYMMETRY) -> float:
    """The smallest angle between the rotations, modulo the target's symmetry group."""
    relative = np.einsum("ji,jk,gkl->gil", truth, estimate, symmetry)
    cosine = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine.max(), -1.0, 1.0))))


@pytest.fixture(scope="module")
def base_scenario():
    # The default scanner (pan +-12 deg about y, a sweep a second), no noise, 1.2 s.
    return sim.default_scenario(noise=False, duration=1.2)


def sweep_points(scenario, rotation, position, size=0.1, pan_ends=False):
    """The target points of the first sweep of a noise-free run with the cube at a pose, the
    sensor, the points' scan lines and, with `pan_ends`, whether each is at an end of the
    pan (`first_estimate.at_pan_ends`)."""
    motion = dataclasses.replace(
        scenario.motion, S=make_pose(jnp.asarray(rotation), jnp.asarray(position))
    )
    scenario = dataclasses.replace(scenario, motion=motion, true_size=jnp.asarray(size))
    truth, measured, is_target = sim.prepare(scenario)
    origins, directions = np.asarray(truth.origins), np.asarray(truth.directions)
    flags = np.asarray(is_target)
    first = int(np.argmax(flags))
    from jaxscan import scanner as scanner_lib

    steps = jnp.arange(scenario.n_steps, dtype=jnp.int32)
    quaternions = np.asarray(scanner_lib.sensor_pose(scenario.scanner, steps).quaternion)
    window = first_estimate.sweep_window(quaternions, first)
    chosen = np.zeros_like(flags)
    chosen[window] = flags[window]
    points = origins[chosen] + directions[chosen] * np.asarray(measured)[chosen, None]
    lines = np.flatnonzero(chosen) // scenario.scanner.n_scans
    if pan_ends:
        at_pan_end = first_estimate.at_pan_ends(quaternions)[chosen]
        return points, origins[chosen].mean(axis=0), lines, at_pan_end
    return points, origins[chosen].mean(axis=0), lines


def random_poses(faces: int, count: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        axis = rng.normal(size=3)
        tilt = np.deg2rad(rng.uniform(0.0, 8.0)) * axis / np.linalg.norm(axis)
        rotation = np.asarray(so3_exp(jnp.asarray(tilt))) @ BASE[faces]
        distance = rng.uniform(0.4, 0.7)
        azimuth = np.deg2rad(rng.uniform(-20.0, 20.0))
        elevation = np.deg2rad(rng.uniform(-2.0, 2.0))
        position = distance * np.array(
            [
                np.cos(elevation) * np.cos(azimuth),
                np.cos(elevation) * np.sin(azimuth),
                np.sin(elevation),
            ]
        )
        yield rotation, position


@pytest.mark.parametrize("faces", [1, 2, 3])
def test_noise_free_sweeps_give_the_pose_within_2_deg_and_5_mm(base_scenario, faces):
    errors = []
    for rotation, position in random_poses(faces, 20, seed=faces):
        points, sensor, lines = sweep_points(base_scenario, rotation, position)
        estimate = first_estimate.fit(points, sensor, cube(1.0), 0.1, lines=lines)
        errors.append(
            (
                orientation_error_deg(estimate.pose[:3, :3], rotation),
                1e3 * np.linalg.norm(estimate.pose[:3, 3] - position),
                100 * (estimate.size / 0.1 - 1.0),
            )
        )
    errors = np.asarray(errors)
    assert errors[:, 0].max() <= 2.0, errors
    assert errors[:, 1].max() <= 5.0, errors
    assert np.abs(errors[:, 2]).max() <= 5.0, errors


def test_the_size_is_measured_not_assumed(base_scenario):
    # A 0.14 m cube with a nominal size of 0.1 m: the fit finds the size from the extents.
    points, sensor, _ = sweep_points(base_scenario, BASE[3], [0.55, 0.02, 0.0], size=0.14)
    estimate = first_estimate.fit(points, sensor, cube(1.0), 0.1)
    assert abs(estimate.size / 0.14 - 1.0) < 0.05
    assert np.linalg.norm(estimate.pose[:3, 3] - [0.55, 0.02, 0.0]) < 5e-3


def test_planes_and_outliers_on_synthetic_points(rng):
    # The visible faces of a cube sampled on a grid, 2 mm of range noise, 5 % stray points: the
    # planes, the orientation modulo symmetry, the centre, the size.
    rotation = np.asarray(so3_exp(jnp.asarray([0.1, -0.2, 0.7])))
    centre = np.array([0.6, -0.1, 0.05])
    size = 0.1
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 30), np.linspace(-0.5, 0.5, 30)), -1)
    grid = grid.reshape(-1, 2)
    sensor = np.zeros(3)
    body = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            # Visible: the sensor in front of the face's own plane.
            world_normal = rotation @ normal
            if world_normal @ (sensor - centre - 0.5 * size * world_normal) <= 0:
                continue
            others = [k for k in range(3) if k != axis]
            face = np.zeros((len(grid), 3))
            face[:, axis] = 0.5 * sign
            face[:, others] = grid
            body.append(face)
    body = np.concatenate(body)
    points = centre + size * body @ rotation.T
    # Range noise: along the rays.
    rays = points - sensor
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    points = points + rays * rng.normal(scale=0.002, size=(len(points), 1))
    # Stray points (mixed pixels, background taken for the target) lie off the faces' planes.
    outliers = centre + rng.uniform(-0.1, 0.1, size=(len(points) // 10, 3))
    inside = np.abs((outliers - centre) @ rotation) < 0.5 * size + 0.01
    outliers = outliers[~np.all(inside, axis=1)][: len(points) // 20]
    points = np.concatenate([points, outliers])
    estimate = first_estimate.fit(points, sensor, cube(1.0), 0.1)
    assert estimate.n_planes == len(body) // len(grid)
    assert orientation_error_deg(estimate.pose[:3, :3], rotation) < 1.0
    assert np.linalg.norm(estimate.pose[:3, 3] - centre) < 5e-3
    assert abs(estimate.size / size - 1.0) < 0.06


def test_a_tetrahedron_face_matches_its_mesh_face(rng):
    # Points on two faces of a tetrahedron: the rotation maps the mesh's normals onto them.
    mesh = tetrahedron(1.0)
    faces = first_estimate._mesh_faces(mesh)
    rotation = np.asarray(so3_exp(jnp.asarray([0.3, 0.2, -0.4])))
    centre = np.array([0.5, 0.0, 0.0])
    vertices = np.asarray(mesh.vertices)
    triangles = np.asarray(mesh.triangles)
    points, visible = [], []
    for triangle in triangles:
        a, b, c = vertices[triangle]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal)
        if normal @ (a - vertices.mean(axis=0)) < 0:
            normal = -normal
        world = centre + 0.1 * vertices[triangle] @ rotation.T
        if (rotation @ normal) @ (np.zeros(3) - world.mean(axis=0)) <= 0:
            continue
        visible.append(rotation @ normal)
        u, v = rng.uniform(size=(2, 400))
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        points.append(
            world[0] + u[:, None] * (world[1] - world[0]) + v[:, None] * (world[2] - world[0])
        )
    points = np.concatenate(points)
    estimate = first_estimate.fit(points, np.zeros(3), mesh, 0.1)
    # Every visible face's normal is one of the estimated mesh's face normals.
    estimated_normals = np.stack([f.normal for f in faces]) @ estimate.pose[:3, :3].T
    assert estimate.n_planes == len(visible)
    for normal in visible:
        assert np.min(np.linalg.norm(estimated_normals - normal, axis=1)) < 0.02
    assert np.linalg.norm(estimate.pose[:3, 3] - centre) < 0.01


def test_one_face_cut_by_the_pan_takes_its_angle_from_the_scan_lines(base_scenario):
    # A face-on cube turned 25 deg about its normal, close enough (0.22 m) that the +-12 deg
    # pan cuts its top and bottom: the scan lines' end points still trace its sides, where
    # the points' minimum-area rectangle follows the cut.
    rotation = np.asarray(so3_exp(jnp.asarray([np.deg2rad(25.0), 0.0, 0.0])))
    points, sensor, lines = sweep_points(base_scenario, rotation, [0.22, 0.0, 0.01])
    with_lines = first_estimate.fit(points, sensor, cube(1.0), 0.1, lines=lines)
    without = first_estimate.fit(points, sensor, cube(1.0), 0.1)
    assert with_lines.n_planes == 1
    assert orientation_error_deg(with_lines.pose[:3, :3], rotation) < 2.0
    assert orientation_error_deg(without.pose[:3, :3], rotation) > 5.0
    with pytest.raises(ValueError, match="lines must be"):
        first_estimate.fit(points, sensor, cube(1.0), 0.1, lines=lines[:-1])


def test_too_few_points_or_no_plane_is_a_fit_error(rng):
    with pytest.raises(first_estimate.FitError, match="need >= 30"):
        first_estimate.fit(rng.normal(size=(10, 3)), np.zeros(3), cube(1.0), 0.1)
    with pytest.raises(first_estimate.FitError, match="no plane"):
        first_estimate.fit(rng.normal(size=(500, 3)), np.zeros(3), cube(1.0), 0.1)
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        first_estimate.fit(np.zeros((40, 2)), np.zeros(3), cube(1.0), 0.1)


def test_the_sweep_window_covers_both_ends_of_the_pan(base_scenario):
    from jaxscan import scanner as scanner_lib

    scanner = base_scenario.scanner
    steps = jnp.arange(3 * scanner.steps_per_sweep, dtype=jnp.int32)
    quaternions = np.asarray(scanner_lib.sensor_pose(scanner, steps).quaternion)
    # From the start (one end), one sweep; from mid-sweep, up to the far end and back.
    window = first_estimate.sweep_window(quaternions, 0)
    assert (
        abs((window.stop - window.start) - scanner.steps_per_sweep)
        <= 0.03 * scanner.steps_per_sweep
    )
    middle = scanner.steps_per_sweep // 2
    window = first_estimate.sweep_window(quaternions, middle)
    assert 1.4 < (window.stop - window.start) / scanner.steps_per_sweep < 1.6
    # The pan angle computed once by the caller (as replay does) gives the same window.
    pan = first_estimate.pan_angle(quaternions)
    assert first_estimate.sweep_window(quaternions, middle, pan=pan) == window
    np.testing.assert_array_equal(
        first_estimate.at_pan_ends(quaternions, pan=pan), first_estimate.at_pan_ends(quaternions)
    )
    # No pan: no window (one plane of scan lines).
    still = np.tile([1.0, 0.0, 0.0, 0.0], (100, 1))
    assert first_estimate.sweep_window(still, 7) is None


def test_faces_sharing_an_edge_take_their_size_from_it():
    # The first sweep of benchmarks/bench_replay.py's case01 (written by that script's own
    # ray caster and noise, not jaxscan's; bias compensated as replay fits it): a 0.1 m cube
    # 0.66 m away, two faces fitted. The larger face's points near the shared edge include
    # ~100 of the neighbour's, some of them centimetres off along grazing rays: its extent
    # across the edge from its points alone was 0.12 m (size +19.6 %, centre 10.9 mm off);
    # from the other plane to its far end it is within 2 %.
    data = np.load(Path(__file__).parent / "data" / "first_sweep_case01.npz")
    estimate = first_estimate.fit(
        data["points"], data["sensor"], cube(1.0), 0.1, lines=data["lines"]
    )
    truth = data["true_pose"]
    assert estimate.n_planes == 2
    assert abs(estimate.size / float(data["true_size"]) - 1.0) < 0.02
    assert np.linalg.norm(estimate.pose[:3, 3] - truth[:3, 3]) < 0.005
    assert orientation_error_deg(estimate.pose[:3, :3], truth[:3, :3]) < 2.0


@pytest.mark.parametrize("faces", [1, 2, 3])
def test_a_face_the_pan_cuts_short_is_placed_from_its_other_end(base_scenario, faces):
    # The default pan (+-12 deg) reaches 9.6 cm above the axis at 0.45 m; a 0.1 m cube whose
    # centre is 10 deg up there is cut: its faces' midpoints lie below their centres. Without
    # the pan's ends the centre came out 6-22 mm off; from the uncut ends 0.5-1.6 mm.
    elevation = np.deg2rad(10.0)
    position = 0.45 * np.array([np.cos(elevation), 0.0, np.sin(elevation)])
    points, sensor, lines, at_pan_end = sweep_points(
        base_scenario, BASE[faces], position, pan_ends=True
    )
    assert at_pan_end.sum() >= 30  # the cut scan lines
    cut = first_estimate.fit(points, sensor, cube(1.0), 0.1, lines=lines, at_pan_end=at_pan_end)
    plain = first_estimate.fit(points, sensor, cube(1.0), 0.1, lines=lines)
    assert np.linalg.norm(cut.pose[:3, 3] - position) < 0.003
    assert np.linalg.norm(plain.pose[:3, 3] - position) > 0.005
    assert orientation_error_deg(cut.pose[:3, :3], BASE[faces]) < 2.0
    assert abs(cut.size / 0.1 - 1.0) < 0.02


def test_pan_ends_are_the_steps_at_the_pans_extremes(base_scenario):
    from jaxscan import scanner as scanner_lib

    steps = jnp.arange(base_scenario.n_steps, dtype=jnp.int32)
    pose = scanner_lib.sensor_pose(base_scenario.scanner, steps)
    ends = first_estimate.at_pan_ends(np.asarray(pose.quaternion))
    # The pan angle of each step, independently: the rotation about the pan axis (y) that
    # scipy reads off the quaternions (scipy's order is x, y, z, w).
    w, x, y, z = np.asarray(pose.quaternion, dtype=np.float64).T
    rotations = Rotation.from_quat(np.stack([x, y, z, w], axis=1)).as_matrix()
    angle = np.arctan2(rotations[:, 0, 2], rotations[:, 0, 0])
    span = angle.max() - angle.min()
    near = (angle <= angle.min() + 0.02 * span) | (angle >= angle.max() - 0.02 * span)
    np.testing.assert_array_equal(ends, near)
    assert 0.0 < ends.mean() < 0.2
    assert first_estimate.at_pan_ends(np.tile([1.0, 0.0, 0.0, 0.0], (10, 1))) is None
