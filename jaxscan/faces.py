"""Planar faces of a triangle mesh: which triangles share a plane, with outward normals.

The robust and Gauss-Newton observers fit one plane per face of the target (a cube has 6
faces of 2 triangles each), so they need each triangle's face label. The labels are computed
with array operations from the vertices (no Python loop, no concrete values needed), so they
work on a mesh that is a `jit` argument.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxscan.mesh import Mesh


class Faces(eqx.Module):
    """The planes of a mesh at unit size, in the mesh's frame {B}.

    Attributes:
        label: (T,) for each triangle, the lowest index of a triangle in the same plane
            (triangles with label t form face t; labels are triangle indices, so a mesh
            has at most T faces).
        normal: (T, 3) unit outward normal of each triangle's face (pointing away from the
            mesh's vertex centroid).
        offset: (T,) the face's plane n . x = offset at unit size, m (scales with the size).
    """

    label: Int[Array, " T"]
    normal: Float[Array, "T 3"]
    offset: Float[Array, " T"]


def mesh_faces(mesh: Mesh, *, tolerance: float = 1e-6) -> Faces:
    """Group the triangles of `mesh` into planar faces.

    Two triangles are in one face when their outward unit normals agree to `tolerance` and
    their planes' offsets agree to `tolerance` times the mesh's extent. The normal is made
    outward with respect to the vertex centroid, which is right for convex meshes (the
    targets of the thesis); a triangle whose plane contains the centroid keeps its winding's
    normal.

    Arguments:
        mesh: the target at unit size.
    Returns:
        Faces with one entry per triangle.
    """
    vertices = mesh.vertices
    corners = vertices[mesh.triangles]  # (T, 3, 3)
    cross = jnp.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = jnp.linalg.norm(cross, axis=-1, keepdims=True)
    normal = cross / jnp.where(length > 0, length, 1.0)
    centroid = jnp.mean(vertices, axis=0)
    side = jnp.sum(normal * (corners[:, 0] - centroid), axis=-1)
    normal = jnp.where((side < 0)[:, None], -normal, normal)
    offset = jnp.sum(normal * corners[:, 0], axis=-1)
    extent = jnp.max(jnp.linalg.norm(vertices - centroid, axis=-1))
    same_normal = jnp.all(jnp.abs(normal[:, None, :] - normal[None, :, :]) <= tolerance, axis=-1)
    same_offset = jnp.abs(offset[:, None] - offset[None, :]) <= tolerance * extent
    same = same_normal & same_offset
    label = jnp.argmax(same, axis=1).astype(jnp.int32)
    return Faces(label=label, normal=normal, offset=offset)


def tangent_basis(normal: Float[Array, "*batch 3"]) -> Float[Array, "*batch 2 3"]:
    """Two unit vectors orthogonal to each unit `normal` and to each other."""
    # The coordinate axis least aligned with the normal gives a well-conditioned cross product.
    axis_index = jnp.argmin(jnp.abs(normal), axis=-1)
    axis = jnp.eye(3, dtype=normal.dtype)[axis_index]
    first = jnp.cross(normal, axis)
    first = first / jnp.linalg.norm(first, axis=-1, keepdims=True)
    second = jnp.cross(normal, first)
    return jnp.stack([first, second], axis=-2)


def chord(
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    faces: Faces,
    size: Float[Array, ""],
) -> Float[Array, "*rays"]:
    """Signed chord t_exit - t_entry of rays through the convex target (in {B}), m.

    The target is the intersection of the half-spaces n_f . x <= size h_f of its faces; the
    chord is positive when a ray passes through it and negative when it misses (by how much
    the entry and exit parameters are apart). A ray parallel to a face and outside it gets
    minus its distance from that face's plane.
    """
    along = jnp.einsum("...k,tk->...t", directions, faces.normal)
    height = size * faces.offset - jnp.einsum("...k,tk->...t", origins, faces.normal)
    parallel = jnp.abs(along) < 1e-9
    t = height / jnp.where(parallel, 1.0, along)
    large = jnp.asarray(1e3, origins.dtype)
    entry = jnp.max(jnp.where(~parallel & (along < 0), t, -large), axis=-1)
    exit_ = jnp.min(jnp.where(~parallel & (along > 0), t, large), axis=-1)
    # A ray parallel to a face and outside its half-space never enters: minus its distance.
    outside = parallel & (height < 0)
    distance = jnp.min(jnp.where(outside, height, 0.0), axis=-1)
    return jnp.where(jnp.any(outside, axis=-1), distance, exit_ - entry)


def silhouette_distance(
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    target: Mesh,
    size: Float[Array, ""],
) -> Float[Array, "*rays"]:
    """Signed distance of each ray's line from the outline of the convex `target` (in {B},
    at unit size) scaled by `size` > 0, as seen along the ray, m: positive where the ray
    passes outside (by how far), negative inside (how deep).

    In the plane normal to the ray the outline is the target's projection Q, and the signed
    distance of a point o from a convex Q is max over unit u (normal to the ray) of
    u . o - h(u), h the support function (size x max over vertices of u . v). The maximiser
    is the outward normal of Q's nearest edge, the projection of one of the mesh's edges, so
    u runs over the unit e x d of each triangle's edges e, both signs (exact inside Q and
    where the nearest feature of Q is an edge), and over the unit vectors from each
    vertex's projection to o (exact where the nearest feature is a corner).

    Unlike `chord`, this is a distance whatever the faces' angles: near a face seen almost
    edge-on the chord jumps from about the target's depth inside to a few millimetres
    outside within a fraction of a millimetre.

    It is `feature_distance` of the maximiser `outline_feature` picks: the same value, and
    the same derivative where the maximiser does not change (a max's derivative is its
    active term's), at a fraction of the cost of differentiating through every candidate.
    """
    feature = outline_feature(origins, directions, target, size)
    return feature_distance(origins, directions, *feature, size)


def outline_feature(
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    target: Mesh,
    size: Float[Array, ""],
) -> tuple[
    Float[Array, "*rays 3"], Float[Array, "*rays 3"], Float[Array, "*rays 3"], Bool[Array, "*rays"]
]:
    """The feature of the outline nearest each ray (`silhouette_distance`): the mesh edge
    direction e (signed so that u = e x d points out of the outline there; zero for a
    corner), the unit-size vertex w whose projection u points away from for a corner, the
    unit-size vertex v that attains the support h(u), and whether the feature is a corner.
    No gradient (indices)."""
    origins, directions, size = jax.lax.stop_gradient((origins, directions, size))
    corners = target.vertices[target.triangles]  # (T, 3, 3)
    edges = (jnp.roll(corners, -1, axis=1) - corners).reshape(-1, 3)  # (3T, 3)
    unit = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    normals = jnp.cross(edges, unit[..., None, :])  # (*rays, 3T, 3)
    squared = jnp.sum(normals * normals, axis=-1)
    usable = squared > (1e-9 * jnp.max(jnp.linalg.norm(edges, axis=-1))) ** 2
    normals = normals / jnp.sqrt(jnp.where(usable, squared, 1.0))[..., None]
    reach = jnp.einsum("...ek,vk->...ev", normals, target.vertices)  # (*rays, 3T, V)
    along = jnp.einsum("...ek,...k->...e", normals, origins)
    # Both signs of u from one reach: u's support is its max, -u's minus its min.
    outward = along - size * jnp.max(reach, axis=-1)
    inward = size * jnp.min(reach, axis=-1) - along
    flip = inward > outward
    edge_values = jnp.where(usable, jnp.maximum(outward, inward), -jnp.inf)
    # Outside, beyond a corner of Q, the maximiser points from that corner (a vertex's
    # projection) to o.
    towards, apart = _towards_corners(origins, unit, target.vertices, size)
    corner_reach = jnp.einsum("...wk,vk->...wv", towards, target.vertices)
    corner_along = jnp.einsum("...wk,...k->...w", towards, origins)
    corner_values = jnp.where(apart, corner_along - size * jnp.max(corner_reach, axis=-1), -jnp.inf)
    best_edge = jnp.argmax(edge_values, axis=-1)
    best_corner = jnp.argmax(corner_values, axis=-1)
    corner = jnp.max(corner_values, axis=-1) > jnp.max(edge_values, axis=-1)
    best_flip = jnp.take_along_axis(flip, best_edge[..., None], axis=-1)[..., 0]
    sign = jnp.where(best_flip, -1.0, 1.0)
    edge = jnp.where(corner[..., None], 0.0, sign[..., None] * edges[best_edge])
    best_reach = (
        sign[..., None] * jnp.take_along_axis(reach, best_edge[..., None, None], axis=-2)[..., 0, :]
    )
    best_corner_reach = jnp.take_along_axis(corner_reach, best_corner[..., None, None], axis=-2)[
        ..., 0, :
    ]
    support = jnp.where(
        corner, jnp.argmax(best_corner_reach, axis=-1), jnp.argmax(best_reach, axis=-1)
    )
    return edge, target.vertices[best_corner], target.vertices[support], corner


def feature_distance(
    origins: Float[Array, "*rays 3"],
    directions: Float[Array, "*rays 3"],
    edge: Float[Array, "*rays 3"],
    source: Float[Array, "*rays 3"],
    vertex: Float[Array, "*rays 3"],
    corner: Bool[Array, "*rays"],
    size: Float[Array, ""],
) -> Float[Array, "*rays"]:
    """u . o - size u . v for the outline feature of `outline_feature`: u the unit e x d of
    an edge, or (`corner`) the unit vector from the projection of vertex `source` to o, m."""
    unit = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    edge_normal = jnp.cross(edge, unit)
    towards, _ = _towards_corners(origins, unit, source[..., None, :], size)
    normal = jnp.where(corner[..., None], towards[..., 0, :], edge_normal)
    # Double where: a degenerate normal (an edge along the ray) has a finite gradient.
    squared = jnp.sum(normal * normal, axis=-1)
    usable = squared > 1e-24
    normal = normal / jnp.sqrt(jnp.where(usable, squared, 1.0))[..., None]
    return jnp.sum(normal * (origins - size * vertex), axis=-1)


def _towards_corners(origins, unit, vertices, size):
    """Unit vectors, normal to each ray, from each vertex's projection to the ray, and
    whether they are defined (the ray does not pass through the vertex)."""
    offsets = origins[..., None, :] - size * vertices  # (*rays, V, 3)
    lateral = (
        offsets
        - jnp.sum(offsets * unit[..., None, :], axis=-1, keepdims=True) * (unit[..., None, :])
    )
    spread = jnp.sum(lateral * lateral, axis=-1)
    apart = spread > 1e-24
    return lateral / jnp.sqrt(jnp.where(apart, spread, 1.0))[..., None], apart
