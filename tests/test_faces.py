import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import mesh
from jaxscan.faces import mesh_faces, silhouette_distance, tangent_basis


def test_cube_has_six_outward_faces_of_two_triangles():
    faces = mesh_faces(mesh.cube(1.0))
    labels = np.asarray(faces.label)
    representatives = np.unique(labels)
    assert len(representatives) == 6
    assert all(np.sum(labels == r) == 2 for r in representatives)
    # Outward unit normals along the axes, planes at half the edge.
    normals = np.asarray(faces.normal)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(normals).max(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(faces.offset, 0.5, atol=1e-12)
    for r in representatives:
        np.testing.assert_allclose(normals[labels == r], normals[r][None].repeat(2, 0))


def test_tetrahedron_has_four_faces():
    faces = mesh_faces(mesh.tetrahedron(1.0))
    assert len(np.unique(np.asarray(faces.label))) == 4
    vertices = np.asarray(mesh.tetrahedron(1.0).vertices)
    centroid = vertices.mean(0)
    # Outward: every vertex lies on or behind every face plane.
    for normal, offset in zip(np.asarray(faces.normal), np.asarray(faces.offset), strict=True):
        assert np.all(vertices @ normal <= offset + 1e-9)
        assert centroid @ normal < offset


def test_faces_work_under_jit():
    cube = mesh.cube(1.0)
    labels = jax.jit(lambda m: mesh_faces(m).label)(cube)
    np.testing.assert_array_equal(labels, mesh_faces(cube).label)


@pytest.mark.parametrize("normal", [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.3, -0.5, 0.8)])
def test_tangent_basis_is_orthonormal(normal):
    n = jnp.asarray(normal) / jnp.linalg.norm(jnp.asarray(normal))
    frame = np.concatenate([np.asarray(tangent_basis(n)), np.asarray(n)[None]], axis=0)
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-6)


def _outline_distance(points, corners):
    """Signed distance (outside +) of 2D points from the convex hull of 2D corners, by its
    edges (scipy's hull, segment distances): the reference for `silhouette_distance`."""
    from matplotlib.path import Path
    from scipy.spatial import ConvexHull

    polygon = corners[ConvexHull(corners).vertices]
    ends = np.roll(polygon, -1, axis=0)
    along = np.clip(
        np.einsum("pek,ek->pe", points[:, None] - polygon, ends - polygon)
        / np.sum((ends - polygon) ** 2, axis=1),
        0.0,
        1.0,
    )
    nearest = polygon + along[..., None] * (ends - polygon)
    distance = np.min(np.linalg.norm(points[:, None] - nearest, axis=-1), axis=1)
    return np.where(Path(polygon).contains_points(points), -distance, distance)


@pytest.mark.parametrize("target", ["cube", "tetrahedron"])
def test_silhouette_distance_is_the_distance_from_the_projected_outline(target):
    unit = mesh.cube(1.0) if target == "cube" else mesh.tetrahedron(1.0)
    size = 0.1
    rng = np.random.default_rng(4)
    distance = jax.jit(silhouette_distance)
    for _ in range(4):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        first = np.cross(direction, rng.normal(size=3))
        first /= np.linalg.norm(first)
        second = np.cross(direction, first)
        lateral = rng.uniform(-0.12, 0.12, size=(300, 2))
        # Rays from 1 m before the target, unnormalised directions: the distance is lateral.
        origins = lateral[:, :1] * first + lateral[:, 1:] * second - direction
        directions = np.tile(3.0 * direction, (300, 1))
        vertices = np.asarray(unit.vertices) * size
        corners = np.stack([vertices @ first, vertices @ second], axis=1)
        expected = _outline_distance(lateral, corners)
        got = distance(jnp.asarray(origins), jnp.asarray(directions), unit, jnp.asarray(size))
        np.testing.assert_allclose(np.asarray(got), expected, atol=1e-12)
    # A ray along one of the cube's edges (no outline normal from that edge) stays finite,
    # and so does the gradient.
    if target == "cube":
        edge_on = (jnp.asarray([[0.05, 0.05, -1.0]]), jnp.asarray([[0.0, 0.0, 1.0]]))
        np.testing.assert_allclose(distance(*edge_on, unit, jnp.asarray(size)), [0.0], atol=1e-15)
        gradient = jax.grad(lambda o, s: jnp.sum(silhouette_distance(o, edge_on[1], unit, s)))(
            edge_on[0], jnp.asarray(size)
        )
        assert np.all(np.isfinite(np.asarray(gradient)))


def test_silhouette_distance_derivative_is_its_nearest_features():
    """The rows' Jacobian differentiates `feature_distance` of the feature `outline_feature`
    picks: it matches central differences of `silhouette_distance` (off the switches)."""
    from jaxscan.faces import feature_distance, outline_feature

    unit = mesh.cube(1.0)
    size = jnp.asarray(0.1)
    rng = np.random.default_rng(7)
    origins = jnp.asarray(rng.uniform(-0.08, 0.08, size=(64, 3)) - np.array([1.0, 0.0, 0.0]))
    directions = jnp.asarray(np.array([1.0, 0.2, -0.1]) + rng.normal(scale=0.1, size=(64, 3)))
    feature = outline_feature(origins, directions, unit, size)

    def rows(x):
        return feature_distance(origins + x[:3], directions, *feature, size + x[3])

    jacobian = np.asarray(jax.jacfwd(rows)(jnp.zeros(4)))
    step = 1e-7
    for k in range(4):
        shift = np.zeros(4)
        shift[k] = step

        def full(x):
            return np.asarray(silhouette_distance(origins + x[:3], directions, unit, size + x[3]))

        central = (full(shift) - full(-shift)) / (2 * step)
        np.testing.assert_allclose(jacobian[:, k], central, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(
        rows(jnp.zeros(4)), silhouette_distance(origins, directions, unit, size)
    )
