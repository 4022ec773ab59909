"""Triangle meshes and scenes: the rigid objects of thesis section 4.1.3.2.

A `Mesh` is an ordered set of points and an ordered set of triangles (three vertex indices a
row, 0-based; eq. 4.19 prints them 1-based). A `Scene` is a tuple of labelled meshes whose
first entry is the *target* (the object the observer estimates), given in its body frame {B},
and whose other entries are the *background*, given in the inertial frame {F}.

Conventions (also in `docs/conventions.md`):

- Lengths in metres. Poses are 4x4 homogeneous matrices ``[[R, p], [0, 0, 0, 1]]`` mapping
  body coordinates to the parent frame, ``x_F = R x_B + p``; this module does not depend on
  any quaternion convention.
- Triangle winding is *not* consistent (eq. 4.19 mixes both orientations), so nothing here
  or in `jaxscan.raycast` relies on it: incidence angles are folded into [0, pi/2].
- Validation (indices in range, finite vertices, no degenerate triangles) runs host-side in
  NumPy when a mesh is built from concrete arrays and is skipped for traced arrays, so every
  constructor also works inside `jit`/`vmap`/`grad` (e.g. a cube whose size is being
  estimated).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = [
    "CUBE_POINTS",
    "CUBE_TRIANGLES",
    "TETRAHEDRON_POINTS",
    "TETRAHEDRON_TRIANGLES",
    "Mesh",
    "Scene",
    "box",
    "concatenate",
    "cube",
    "edge_neighbours",
    "is_convex",
    "load",
    "scale",
    "tetrahedron",
    "thesis_scene",
    "transform",
    "validate",
]

# Eq. 4.18 without the factor s/2: the columns of ^B P, in the draft's order (point k is
# column k). Python tuples rather than arrays so that importing builds no array.
CUBE_POINTS: tuple[tuple[int, int, int], ...] = (
    (-1, -1, -1),
    (-1, -1, 1),
    (-1, 1, -1),
    (-1, 1, 1),
    (1, -1, -1),
    (1, -1, 1),
    (1, 1, -1),
    (1, 1, 1),
)
# Eq. 4.19 converted to 0-based indices, rows in the draft's order.
CUBE_TRIANGLES: tuple[tuple[int, int, int], ...] = (
    (0, 1, 2),
    (1, 3, 2),
    (3, 2, 6),
    (3, 7, 6),
    (4, 5, 6),
    (7, 5, 6),
    (1, 5, 4),
    (1, 0, 4),
    (1, 5, 7),
    (1, 3, 7),
    (0, 4, 6),
    (0, 2, 6),
)
# A regular tetrahedron inscribed in the cube [-1, 1]^3 (alternate corners), so that its 12
# rotational symmetries are the identity, +-120 deg about the four (+-1, +-1, +-1) axes and
# 180 deg about x, y and z. Scaled by edge / sqrt(8) its edge is `edge`.
TETRAHEDRON_POINTS: tuple[tuple[int, int, int], ...] = (
    (1, 1, 1),
    (1, -1, -1),
    (-1, 1, -1),
    (-1, -1, 1),
)
TETRAHEDRON_TRIANGLES: tuple[tuple[int, int, int], ...] = (
    (0, 1, 2),
    (0, 3, 1),
    (0, 2, 3),
    (1, 3, 2),
)


def _is_concrete(*xs: object) -> bool:
    """True when no argument is a JAX tracer (values can be inspected on the host)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _float_dtype(x: ArrayLike, dtype: jnp.dtype | None) -> jnp.dtype:
    """The dtype a constructor builds in: `dtype`, else `x`'s float dtype, else JAX's default."""
    if dtype is not None:
        out = jnp.dtype(dtype)
    else:
        x_dtype = jnp.result_type(x if isinstance(x, jax.Array) else np.asarray(x))
        out = x_dtype if jnp.issubdtype(x_dtype, jnp.floating) else jnp.result_type(float)
    if not jnp.issubdtype(out, jnp.floating):
        raise ValueError(f"mesh dtype must be a floating dtype, got {out}")
    return out


def _check_positive(value: ArrayLike, what: str, shape: tuple[int, ...]) -> None:
    """Host-side check that a concrete size is finite, > 0 and of the expected shape."""
    got = tuple(value.shape) if isinstance(value, jax.Array) else np.shape(value)
    if got != shape:
        raise ValueError(f"{what} must have shape {shape}, got {got}")
    if not _is_concrete(value):
        return
    arr = np.asarray(value, dtype=np.float64)
    if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
        raise ValueError(f"{what} must be finite and > 0, got {arr.tolist()}")


class Mesh(eqx.Module):
    """A triangle mesh: points and the vertex indices of each triangle (eq. 4.18-4.19).

    Attributes:
        vertices: (V, 3) float, metres, in the mesh's own frame ({B} for a target, {F} for
            background). Its dtype is the dtype of every ray cast against it.
        triangles: (T, 3) int32, 0-based vertex indices; winding need not be consistent.
        name: label used in error messages and scene look-ups (static).

    Construction checks shapes and dtypes always, and values (indices in range, finite
    vertices, no degenerate triangles) when the arrays are concrete; see `validate`.
    """

    vertices: Float[Array, "V 3"]
    triangles: Int[Array, "T 3"]
    name: str = eqx.field(default="mesh", static=True)

    def __init__(self, vertices: ArrayLike, triangles: ArrayLike, name: str = "mesh"):
        self.name = str(name)
        if isinstance(vertices, jax.Array):
            verts = vertices
        else:
            verts_np = np.asarray(vertices)
            if not jnp.issubdtype(verts_np.dtype, jnp.floating):
                verts_np = verts_np.astype(jnp.result_type(float))
            verts = jnp.asarray(verts_np)
        if not jnp.issubdtype(verts.dtype, jnp.floating):
            verts = verts.astype(jnp.result_type(float))
        if not isinstance(triangles, jax.Array):
            triangles = np.asarray(triangles)
        tris_dtype = triangles.dtype
        if not jnp.issubdtype(tris_dtype, jnp.integer):
            raise ValueError(
                f"mesh {self.name!r}: triangles must be integer vertex indices, got dtype "
                f"{tris_dtype}"
            )
        self.vertices = verts
        self.triangles = jnp.asarray(triangles).astype(jnp.int32)

    def __check_init__(self):
        _check_shapes(self)
        if _is_concrete(self.vertices, self.triangles):
            _check_values(self)

    @property
    def n_vertices(self) -> int:
        """Number of points V."""
        return self.vertices.shape[-2]

    @property
    def n_triangles(self) -> int:
        """Number of triangles T."""
        return self.triangles.shape[-2]


def _check_shapes(mesh: Mesh) -> None:
    v, t = mesh.vertices, mesh.triangles
    if v.ndim != 2 or v.shape[-1] != 3:
        raise ValueError(f"mesh {mesh.name!r}: vertices must have shape (V, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[-1] != 3:
        raise ValueError(f"mesh {mesh.name!r}: triangles must have shape (T, 3), got {t.shape}")
    if v.shape[0] < 3 or t.shape[0] < 1:
        raise ValueError(
            f"mesh {mesh.name!r}: needs at least 3 vertices and 1 triangle, got "
            f"{v.shape[0]} vertices and {t.shape[0]} triangles"
        )
    if not jnp.issubdtype(v.dtype, jnp.floating):
        raise ValueError(f"mesh {mesh.name!r}: vertices must be floating, got {v.dtype}")
    if t.dtype != jnp.int32:
        raise ValueError(f"mesh {mesh.name!r}: triangles must be int32, got {t.dtype}")


def _check_values(mesh: Mesh) -> None:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    t = np.asarray(mesh.triangles)
    bad = ~np.all(np.isfinite(v), axis=-1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"mesh {mesh.name!r}: vertices must be finite; vertex {k} is {v[k].tolist()} "
            f"({int(bad.sum())} non-finite vertices)"
        )
    n = v.shape[0]
    out = (t < 0) | (t >= n)
    if out.any():
        k = int(np.flatnonzero(out.any(axis=-1))[0])
        raise ValueError(
            f"mesh {mesh.name!r}: triangle {k} has vertex indices {t[k].tolist()}; allowed "
            f"range is [0, {n - 1}]"
        )
    # Degenerate means sin(angle between the edges) below a few ulps: scale-free, so tiny
    # meshes are fine while repeated or collinear vertices (|delta| = 0 for every ray) are not.
    e1 = v[t[:, 1]] - v[t[:, 0]]
    e2 = v[t[:, 2]] - v[t[:, 0]]
    cross = np.linalg.norm(np.cross(e1, e2), axis=-1)
    lengths = np.linalg.norm(e1, axis=-1) * np.linalg.norm(e2, axis=-1)
    tol = 8 * np.finfo(np.dtype(mesh.vertices.dtype)).eps
    degenerate = ~(cross > tol * lengths) | (lengths == 0)
    if degenerate.any():
        k = int(np.flatnonzero(degenerate)[0])
        raise ValueError(
            f"mesh {mesh.name!r}: triangle {k} (vertices {t[k].tolist()}) has zero area; "
            f"triangles must have three distinct, non-collinear vertices "
            f"({int(degenerate.sum())} degenerate)"
        )


def validate(mesh: Mesh) -> Mesh:
    """Check a mesh on the host and return it unchanged.

    Checks: vertices (V, 3) floating and finite; triangles (T, 3) int32 with indices in
    [0, V - 1]; no zero-area triangle (repeated or collinear vertices, judged by the sine of
    the angle between its edges against the dtype's epsilon).

    Arguments:
        mesh: the mesh to check; its arrays must be concrete (not traced).

    Returns:
        `mesh`.

    Raises:
        ValueError: naming the mesh, the offending triangle or vertex and the allowed range.
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"expected a Mesh, got {type(mesh).__name__}")
    _check_shapes(mesh)
    if not _is_concrete(mesh.vertices, mesh.triangles):
        raise ValueError(f"mesh {mesh.name!r}: validate needs concrete arrays, got tracers")
    _check_values(mesh)
    return mesh


def _unit_mesh(
    points: tuple[tuple[int, int, int], ...],
    triangles: tuple[tuple[int, int, int], ...],
    half_extents: Float[Array, "3"],
    name: str,
) -> Mesh:
    return Mesh(
        jnp.asarray(points, dtype=half_extents.dtype) * half_extents,
        np.asarray(triangles, dtype=np.int32),
        name=name,
    )


def _unit_mesh_of_concrete(
    points: tuple[tuple[int, int, int], ...],
    triangles: tuple[tuple[int, int, int], ...],
    extents: ArrayLike,
    dtype: jnp.dtype,
    name: str,
) -> Mesh:
    """`_unit_mesh` of concrete edge lengths, computed on the host: the same numbers (halving
    and multiplying by +-1 are exact in any float dtype; the one rounding, of the edge
    lengths to `dtype`, comes first either way) without the eager JAX operations, which cost
    a compiled program each in a new process (0.1-0.17 s for a cube)."""
    half = np.asarray(np.asarray(extents), dtype=dtype) / 2
    vertices = np.asarray(points, dtype=dtype) * half
    return Mesh(
        jnp.asarray(vertices, dtype=dtype), np.asarray(triangles, dtype=np.int32), name=name
    )


def cube(size: ArrayLike, *, name: str = "cube", dtype: jnp.dtype | None = None) -> Mesh:
    """The thesis cube: 8 points (eq. 4.18) and 12 triangles (eq. 4.19, 0-based), centred.

    Arguments:
        size: edge length s, metres, > 0 (scalar; may be traced, e.g. an estimated size).
        name: mesh label.
        dtype: float dtype of the vertices; default `size`'s float dtype or JAX's default.

    Returns:
        Mesh with vertices (s/2) * CUBE_POINTS in {B} and triangles CUBE_TRIANGLES.
    """
    _check_positive(size, f"cube {name!r} size", ())
    dtype = _float_dtype(size, dtype)
    if _is_concrete(size):
        return _unit_mesh_of_concrete(
            CUBE_POINTS, CUBE_TRIANGLES, np.broadcast_to(size, 3), dtype, name
        )
    half = jnp.asarray(size, dtype) / 2
    return _unit_mesh(CUBE_POINTS, CUBE_TRIANGLES, jnp.broadcast_to(half, (3,)), name)


def box(extents: ArrayLike, *, name: str = "box", dtype: jnp.dtype | None = None) -> Mesh:
    """An axis-aligned box centred at the origin, with the cube's points and triangles.

    Arguments:
        extents: (3,) edge lengths along x, y, z, metres, each > 0.
        name: mesh label.
        dtype: float dtype of the vertices; default `extents`' float dtype or JAX's default.

    Returns:
        Mesh with vertices (extents/2) * CUBE_POINTS (eq. 4.18 scaled per axis) and triangles
        CUBE_TRIANGLES (eq. 4.19).
    """
    _check_positive(extents, f"box {name!r} extents", (3,))
    dtype = _float_dtype(extents, dtype)
    if _is_concrete(extents):
        return _unit_mesh_of_concrete(CUBE_POINTS, CUBE_TRIANGLES, extents, dtype, name)
    half = jnp.asarray(extents, dtype) / 2
    return _unit_mesh(CUBE_POINTS, CUBE_TRIANGLES, half, name)


def tetrahedron(
    edge: ArrayLike, *, name: str = "tetrahedron", dtype: jnp.dtype | None = None
) -> Mesh:
    """A regular tetrahedron (fig. 4.22's second target) centred at its centroid.

    Vertices are (edge / sqrt(8)) * (1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1): the
    alternate corners of a cube of edge edge/sqrt(2). This orientation fixes its 12 rotational
    symmetries (identity, +-120 deg about the (+-1, +-1, +-1) axes, 180 deg about x, y, z),
    which the symmetry-aware orientation error uses.

    Arguments:
        edge: edge length, metres, > 0.
        name: mesh label.
        dtype: float dtype of the vertices; default `edge`'s float dtype or JAX's default.

    Returns:
        Mesh with 4 vertices and 4 triangles.
    """
    _check_positive(edge, f"tetrahedron {name!r} edge", ())
    dt = _float_dtype(edge, dtype)
    half = jnp.asarray(edge, dt) / jnp.sqrt(jnp.asarray(8.0, dt))
    return _unit_mesh(TETRAHEDRON_POINTS, TETRAHEDRON_TRIANGLES, jnp.broadcast_to(half, (3,)), name)


def transform(mesh: Mesh, pose: Float[ArrayLike, "4 4"]) -> Mesh:
    """The mesh moved by a rigid pose: x' = R x + p for every vertex.

    Arguments:
        mesh: the mesh, in its own frame (e.g. {B}).
        pose: (4, 4) homogeneous matrix [[R, p], [0, 0, 0, 1]], e.g. ^F S_B; only its top 3x4
            block is used (an affine R works too, but ray-cast distances are then those of the
            deformed mesh).

    Returns:
        Mesh with the same triangles and name, vertices in the pose's parent frame (e.g. {F}),
        in the mesh's dtype.
    """
    pose = jnp.asarray(pose, mesh.vertices.dtype)
    if pose.shape != (4, 4):
        raise ValueError(f"mesh {mesh.name!r}: pose must have shape (4, 4), got {pose.shape}")
    vertices = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
    return Mesh(vertices, mesh.triangles, name=mesh.name)


def scale(mesh: Mesh, factor: ArrayLike) -> Mesh:
    """The mesh scaled about its frame's origin.

    Arguments:
        mesh: the mesh.
        factor: scalar or (3,) per-axis factor, > 0 (may be traced).

    Returns:
        Mesh with vertices * factor, same triangles and name.
    """
    shape = tuple(factor.shape) if isinstance(factor, jax.Array) else np.shape(factor)
    if shape not in ((), (3,)):
        raise ValueError(f"mesh {mesh.name!r}: scale factor must be scalar or (3,), got {shape}")
    _check_positive(factor, f"mesh {mesh.name!r} scale factor", shape)
    return Mesh(
        mesh.vertices * jnp.asarray(factor, mesh.vertices.dtype), mesh.triangles, name=mesh.name
    )


def concatenate(meshes: Sequence[Mesh], *, name: str = "concatenated") -> Mesh:
    """One mesh holding the triangles of several, in order (triangle indices offset).

    Arguments:
        meshes: non-empty sequence of meshes in the same frame and dtype family.
        name: label of the result.

    Returns:
        Mesh whose triangles are those of meshes[0], then meshes[1], ...; vertices in the
        promoted dtype of the inputs.
    """
    meshes = tuple(meshes)
    if not meshes:
        raise ValueError("concatenate needs at least one mesh, got none")
    offsets = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
    dtype = jnp.result_type(*(m.vertices.dtype for m in meshes))
    vertices = jnp.concatenate([m.vertices.astype(dtype) for m in meshes], axis=0)
    triangles = jnp.concatenate(
        [m.triangles + int(off) for m, off in zip(meshes, offsets, strict=True)], axis=0
    )
    return Mesh(vertices, triangles, name=name)


def load(path: str | os.PathLike, *, name: str | None = None) -> Mesh:
    """Read a triangle mesh from an STL, OBJ or PLY file through trimesh.

    Arguments:
        path: file to read; the format is taken from its extension.
        name: mesh label; default the file's stem.

    Returns:
        Mesh with float vertices (metres as stored in the file; JAX's default float dtype)
        and int32 triangles, validated.

    Raises:
        ValueError: naming the file when it cannot be read, holds no triangles, or fails
            validation. FileNotFoundError when it does not exist.
    """
    import trimesh  # imported here so that `import jaxscan` stays light

    path = os.fspath(path)
    label = name if name is not None else os.path.splitext(os.path.basename(path))[0]
    if not os.path.exists(path):
        raise FileNotFoundError(f"mesh file {path!r} does not exist")
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".stl", ".obj", ".ply"):
        raise ValueError(f"mesh file {path!r}: unsupported extension {ext!r}; use .stl, .obj, .ply")
    try:
        # process=False keeps the file's vertex and face order (no merging or reordering).
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise ValueError(f"mesh file {path!r} could not be read: {err}") from err
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))))
    if faces.ndim != 2 or faces.shape[0] == 0 or faces.shape[1] != 3:
        raise ValueError(f"mesh file {path!r} holds no triangles (faces shape {faces.shape})")
    try:
        return Mesh(vertices, faces.astype(np.int32), name=label)
    except ValueError as err:
        raise ValueError(f"mesh file {path!r}: {err}") from err


class Scene(eqx.Module):
    """Labelled meshes: index 0 the target in {B}, the others the background in {F}.

    Attributes:
        meshes: (target, *background); at least the target.
        target_pose: (4, 4) default pose ^F S_B of the target used by `cast_scene` when none
            is given (a rigid homogeneous matrix).
    """

    meshes: tuple[Mesh, ...]
    target_pose: Float[Array, "4 4"]

    def __init__(self, meshes: Sequence[Mesh], target_pose: ArrayLike | None = None):
        self.meshes = tuple(meshes)
        if not self.meshes:
            raise ValueError("scene needs at least a target mesh, got no meshes")
        dtype = self.meshes[0].vertices.dtype
        self.target_pose = (
            jnp.eye(4, dtype=dtype) if target_pose is None else jnp.asarray(target_pose, dtype)
        )

    def __check_init__(self):
        for k, m in enumerate(self.meshes):
            if not isinstance(m, Mesh):
                raise ValueError(f"scene mesh {k} must be a Mesh, got {type(m).__name__}")
        if self.target_pose.shape[-2:] != (4, 4):
            raise ValueError(
                f"scene target_pose must have shape (4, 4), got {self.target_pose.shape}"
            )

    @property
    def target(self) -> Mesh:
        """The target mesh (index 0), in its body frame {B}."""
        return self.meshes[0]

    @property
    def background(self) -> tuple[Mesh, ...]:
        """The background meshes (indices 1...), in {F}."""
        return self.meshes[1:]

    @property
    def names(self) -> tuple[str, ...]:
        """Mesh names in index order (the `mesh` index of `SceneHits`)."""
        return tuple(m.name for m in self.meshes)

    def index(self, name: str) -> int:
        """Index of the first mesh called `name` (ValueError when there is none)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"scene has no mesh named {name!r}; names are {self.names}") from None


def thesis_scene(
    cube_size: float = 0.1,
    cube_position: Sequence[float] = (0.5, 0.0, 0.0),
    room_extents: Sequence[float] = (4.0, 4.0, 3.0),
    *,
    target: str = "cube",
    tetrahedron_edge: float | None = None,
    dtype: jnp.dtype | None = None,
) -> Scene:
    """The scene of section 4.1.3.2: a target in front of the sensor inside a room box.

    Arguments:
        cube_size: edge of the cube target, metres.
        cube_position: (3,) target position in {F}, metres; the default target pose is this
            translation with the target axis-aligned.
        room_extents: (3,) edges of the background box centred at the sensor origin
            (default walls at x = +-2, y = +-2, z = +-1.5 m).
        target: "cube" (eq. 4.18-4.19) or "tetrahedron" (fig. 4.22).
        tetrahedron_edge: edge of the tetrahedron target; default cube_size * sqrt(2), the
            tetrahedron whose vertices are alternate corners of the cube.
        dtype: float dtype of all vertices; default JAX's default float.

    Returns:
        Scene(meshes=(target, room), target_pose=translation to cube_position).
    """
    if target == "cube":
        tgt = cube(cube_size, name="cube", dtype=dtype)
    elif target == "tetrahedron":
        edge = float(cube_size) * np.sqrt(2.0) if tetrahedron_edge is None else tetrahedron_edge
        tgt = tetrahedron(edge, name="tetrahedron", dtype=dtype)
    else:
        raise ValueError(f"thesis_scene target must be 'cube' or 'tetrahedron', got {target!r}")
    room = box(jnp.asarray(room_extents, tgt.vertices.dtype), name="room")
    position = np.asarray(cube_position, dtype=np.float64)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise ValueError(f"thesis_scene cube_position must be 3 finite values, got {position}")
    pose = np.eye(4)
    pose[:3, 3] = position
    return Scene((tgt, room), target_pose=jnp.asarray(pose, tgt.vertices.dtype))


def edge_neighbours(triangles: Int[Array, "T 3"]) -> tuple[Int[Array, "T 3"], Bool[Array, "T 3"]]:
    """For edge k of each triangle (the edge opposite its vertex k) of (T, 3) vertex indices,
    the other triangle that shares it (T, 3) (any index where none does) and whether one
    does (T, 3). `raycast.soft_hits` walks silhouettes with it."""
    first = triangles[:, jnp.array([1, 0, 0])]
    second = triangles[:, jnp.array([2, 2, 1])]
    low, high = jnp.minimum(first, second), jnp.maximum(first, second)
    n = triangles.shape[0]
    same = (low[:, :, None, None] == low[None, None]) & (high[:, :, None, None] == high[None, None])
    other = jnp.arange(n)[:, None, None, None] != jnp.arange(n)[None, None, :, None]
    match = (same & other).reshape(n, 3, n * 3)
    return jnp.argmax(match, axis=-1) // 3, jnp.any(match, axis=-1)


def is_convex(vertices: Float[ArrayLike, "V 3"], triangles: Int[ArrayLike, "T 3"]) -> bool:
    """Whether every triangle's plane has all vertices on one side (a convex mesh), to a
    tolerance of 1e-9 of the mesh's extent. Host-side (concrete arrays)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    extent = float(np.max(np.ptp(v, axis=0))) if v.size else 0.0
    normals = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    lengths = np.linalg.norm(normals, axis=1)
    keep = lengths > 0
    normals = normals[keep] / lengths[keep, None]
    side = np.einsum("tk,vk->tv", normals, v) - np.sum(normals * v[t[keep, 0]], axis=1)[:, None]
    tol = 1e-9 * max(extent, 1e-300)
    return bool(np.all((side <= tol).all(axis=1) | (side >= -tol).all(axis=1)))
