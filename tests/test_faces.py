import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import mesh
from jaxscan.faces import mesh_faces, tangent_basis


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
