"""jaxscan.mesh: the thesis cube (eq. 4.18-4.19), box, tetrahedron, transforms, files, scenes."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxscan import mesh

# Eq. 4.18 and 4.19 exactly as printed (columns of ^B P without s/2; 1-based triangles).
EQ_4_18 = np.array(
    [
        [-1, -1, -1, -1, 1, 1, 1, 1],
        [-1, -1, 1, 1, -1, -1, 1, 1],
        [-1, 1, -1, 1, -1, 1, -1, 1],
    ]
)
EQ_4_19 = np.array(
    [
        [1, 2, 3],
        [2, 4, 3],
        [4, 3, 7],
        [4, 8, 7],
        [5, 6, 7],
        [8, 6, 7],
        [2, 6, 5],
        [2, 1, 5],
        [2, 6, 8],
        [2, 4, 8],
        [1, 5, 7],
        [1, 3, 7],
    ]
)


def edges_of(triangles):
    """Undirected edges of a triangle list with their multiplicity."""
    count = {}
    for tri in np.asarray(triangles):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            e = tuple(sorted((int(tri[a]), int(tri[b]))))
            count[e] = count.get(e, 0) + 1
    return count


def areas(m):
    v = np.asarray(m.vertices, np.float64)
    t = np.asarray(m.triangles)
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


@pytest.mark.parametrize("size", [0.1, 1.0, 2.5])
def test_cube_is_eq_4_18_and_4_19(size):
    c = mesh.cube(size)
    np.testing.assert_array_equal(np.asarray(c.vertices), size / 2 * EQ_4_18.T)
    np.testing.assert_array_equal(np.asarray(c.triangles), EQ_4_19 - 1)
    assert c.triangles.dtype == jnp.int32
    assert c.name == "cube"
    # Closed surface: every edge in exactly two triangles; 12 triangles of area s^2 / 2.
    assert set(edges_of(c.triangles).values()) == {2}
    np.testing.assert_allclose(areas(c), size**2 / 2, rtol=1e-12)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_concrete_and_traced_sizes_build_the_same_vertices(dtype, rng):
    # A concrete size is built on the host (no eager JAX operations, `_unit_mesh_of_concrete`),
    # a traced one with jnp: the same numbers to the bit, in the same dtype.
    for size in rng.uniform(1e-3, 10.0, size=20):
        concrete = mesh.cube(size, dtype=dtype).vertices
        traced = jax.jit(lambda s: mesh.cube(s, dtype=dtype).vertices)(jnp.asarray(size, dtype))
        assert concrete.dtype == traced.dtype == dtype
        np.testing.assert_array_equal(np.asarray(concrete), np.asarray(traced))
        extents = rng.uniform(1e-3, 10.0, size=3)
        concrete = mesh.box(extents, dtype=dtype).vertices
        traced = jax.jit(lambda e: mesh.box(e, dtype=dtype).vertices)(jnp.asarray(extents, dtype))
        np.testing.assert_array_equal(np.asarray(concrete), np.asarray(traced))


def test_box_scales_the_cube_per_axis():
    b = mesh.box((4.0, 4.0, 3.0), name="room")
    v = np.asarray(b.vertices)
    np.testing.assert_array_equal(v, np.array([2.0, 2.0, 1.5]) * EQ_4_18.T)
    np.testing.assert_array_equal(np.asarray(b.triangles), EQ_4_19 - 1)
    np.testing.assert_allclose(areas(b).sum(), 2 * (16 + 12 + 12))
    assert b.name == "room"


@pytest.mark.parametrize("edge", [0.1, 1.0])
def test_tetrahedron_is_regular_and_centred(edge):
    t = mesh.tetrahedron(edge)
    v = np.asarray(t.vertices)
    assert v.shape == (4, 3) and t.triangles.shape == (4, 3)
    np.testing.assert_allclose(v.mean(axis=0), 0, atol=1e-15)
    for a, b in itertools.combinations(range(4), 2):
        np.testing.assert_allclose(np.linalg.norm(v[a] - v[b]), edge, rtol=1e-12)
    np.testing.assert_allclose(v[0], edge / np.sqrt(8) * np.ones(3))
    assert set(edges_of(t.triangles).values()) == {2}
    np.testing.assert_allclose(areas(t), np.sqrt(3) / 4 * edge**2, rtol=1e-12)


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_tetrahedron_orientation_has_the_documented_symmetries():
    v = np.asarray(mesh.tetrahedron(1.0).vertices)
    rotations = [np.eye(3)]
    for sx, sy in itertools.product((1, -1), repeat=2):
        for angle in (2 * np.pi / 3, -2 * np.pi / 3):
            rotations.append(_rotation((sx, sy, sx * sy), angle))
    rotations += [_rotation(e, np.pi) for e in np.eye(3)]
    assert len(rotations) == 12
    key = {tuple(np.round(p, 9)) for p in v}
    for r in rotations:
        assert {tuple(np.round(r @ p, 9)) for p in v} == key
    # ... and a 90 degree turn is not one of them (the cube's extra symmetries).
    assert {tuple(np.round(_rotation((0, 0, 1), np.pi / 2) @ p, 9)) for p in v} != key


def test_dtype_follows_the_size():
    assert mesh.cube(jnp.float32(0.1)).vertices.dtype == jnp.float32
    assert mesh.cube(0.1).vertices.dtype == jnp.float64  # conftest enables x64
    assert mesh.box(np.ones(3, np.float32)).vertices.dtype == jnp.float32
    assert mesh.tetrahedron(1.0, dtype=jnp.float32).vertices.dtype == jnp.float32


def test_constructors_trace_under_jit_and_grad():
    f = jax.jit(lambda s: jnp.sum(mesh.cube(s).vertices ** 2))
    np.testing.assert_allclose(f(0.2), 8 * 3 * 0.1**2)
    np.testing.assert_allclose(jax.grad(f)(0.2), 8 * 3 * 0.2 / 2)
    sizes = jnp.array([0.1, 0.2, 0.3])
    stacked = jax.vmap(lambda s: mesh.tetrahedron(s).vertices)(sizes)
    assert stacked.shape == (3, 4, 3)


def test_transform_and_scale():
    c = mesh.cube(1.0, name="c")
    pose = np.eye(4)
    pose[:3, :3] = _rotation((0, 0, 1), np.pi / 2)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    moved = mesh.transform(c, pose)
    expected = np.asarray(c.vertices) @ pose[:3, :3].T + pose[:3, 3]
    np.testing.assert_allclose(np.asarray(moved.vertices), expected, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(moved.triangles), np.asarray(c.triangles))
    assert moved.name == "c"
    s = mesh.scale(c, (1.0, 2.0, 3.0))
    np.testing.assert_allclose(np.asarray(s.vertices), np.asarray(c.vertices) * [1, 2, 3])
    with pytest.raises(ValueError, match="pose must have shape"):
        mesh.transform(c, np.eye(3))
    with pytest.raises(ValueError, match="scale factor"):
        mesh.scale(c, -1.0)


def test_concatenate_offsets_indices():
    a, b = mesh.cube(1.0), mesh.tetrahedron(1.0)
    both = mesh.concatenate([a, b], name="both")
    assert both.vertices.shape == (12, 3) and both.triangles.shape == (16, 3)
    np.testing.assert_array_equal(np.asarray(both.triangles[12:]), np.asarray(b.triangles) + 8)


@pytest.mark.parametrize("ext", ["stl", "obj", "ply"])
def test_load_round_trip(tmp_path, ext):
    c = mesh.transform(mesh.cube(0.3), np.diag([1.0, 1.0, 1.0, 1.0]))
    path = tmp_path / f"part.{ext}"
    trimesh.Trimesh(np.asarray(c.vertices), np.asarray(c.triangles), process=False).export(path)
    loaded = mesh.load(path)
    assert loaded.name == "part"
    assert loaded.triangles.shape == (12, 3)
    # STL stores each triangle's corners separately: compare triangle corner coordinates.
    corners = np.asarray(loaded.vertices)[np.asarray(loaded.triangles)]
    expected = np.asarray(c.vertices)[np.asarray(c.triangles)]
    np.testing.assert_allclose(corners, expected, atol=1e-6)
    assert mesh.load(path, name="other").name == "other"


def test_load_errors_name_the_file(tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid x\nfacet normal garbage\n\x00\x01")
    with pytest.raises(ValueError, match="broken.stl"):
        mesh.load(bad)
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        mesh.load(tmp_path / "missing.obj")
    other = tmp_path / "mesh.xyz"
    other.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="mesh.xyz"):
        mesh.load(other)


@pytest.mark.parametrize(
    "vertices, triangles, message",
    [
        (np.eye(3), [[0, 1, 3]], r"triangle 0 has vertex indices \[0, 1, 3\]; allowed range"),
        (np.eye(3), [[0, 1, -1]], "allowed range is"),
        ([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0]], [[0, 1, 2]], "vertices must be finite"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], "zero area"),
        (np.eye(3), [[0, 1, 1]], "zero area"),
        (np.eye(3)[:, :2], [[0, 1, 2]], r"vertices must have shape \(V, 3\)"),
        (np.eye(3), [0, 1, 2], r"triangles must have shape \(T, 3\)"),
        (np.eye(3), [[0.0, 1.0, 2.0]], "integer vertex indices"),
    ],
)
def test_validation_errors_name_the_mesh(vertices, triangles, message):
    with pytest.raises(ValueError, match=message) as info:
        mesh.Mesh(vertices, triangles, name="widget")
    assert "'widget'" in str(info.value)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: mesh.cube(-1.0), "size must be finite and > 0, got -1.0"),
        (lambda: mesh.cube(0.0), "size must be finite and > 0"),
        (lambda: mesh.box((1.0, -2.0, 1.0)), "extents must be finite and > 0"),
        (lambda: mesh.box((1.0, 2.0)), r"must have shape \(3,\)"),
        (lambda: mesh.tetrahedron(np.nan), "edge must be finite and > 0"),
        (lambda: mesh.cube(np.ones(2)), r"must have shape \(\)"),
    ],
)
def test_bad_sizes_raise(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_validate_accepts_good_meshes_and_rejects_tracers():
    c = mesh.cube(1.0)
    assert mesh.validate(c) is c

    def traced(v):
        return mesh.validate(mesh.Mesh(v, c.triangles, name="t"))

    with pytest.raises(ValueError, match="concrete"):
        jax.jit(traced)(c.vertices)


def test_thesis_scene():
    scene = mesh.thesis_scene()
    assert scene.names == ("cube", "room")
    assert scene.target.name == "cube" and len(scene.background) == 1
    np.testing.assert_allclose(np.asarray(scene.target.vertices).max(axis=0), 0.05)
    room = np.asarray(scene.background[0].vertices)
    np.testing.assert_allclose(room.max(axis=0), [2.0, 2.0, 1.5])
    np.testing.assert_allclose(room.min(axis=0), [-2.0, -2.0, -1.5])
    expected = np.eye(4)
    expected[:3, 3] = (0.5, 0.0, 0.0)
    np.testing.assert_allclose(np.asarray(scene.target_pose), expected)
    assert scene.index("room") == 1
    with pytest.raises(ValueError, match="no mesh named"):
        scene.index("sofa")

    tet = mesh.thesis_scene(target="tetrahedron")
    assert tet.names == ("tetrahedron", "room")
    # The default tetrahedron has its corners on the corners of the 0.1 m cube.
    np.testing.assert_allclose(np.abs(np.asarray(tet.target.vertices)), 0.05, rtol=1e-12)
    assert mesh.thesis_scene(dtype=jnp.float32).target_pose.dtype == jnp.float32
    with pytest.raises(ValueError, match="'cube' or 'tetrahedron'"):
        mesh.thesis_scene(target="sphere")
    with pytest.raises(ValueError, match="at least a target"):
        mesh.Scene(())
