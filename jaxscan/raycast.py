"""Möller–Trumbore ray casting against triangle meshes: thesis section 4.1.4.1, Algorithm 2.

`raycast` intersects rays with one triangle set; `cast_scene` with a `jaxscan.mesh.Scene`
(target placed by a pose, background fixed in {F}).

Algorithm 2 as corrected in THESIS-NOTES: a triangle is parallel to the ray when
|delta| <= eps (line 18, delta the determinant of eq. 4.20); the barycentric test is inclusive
(alpha >= 0, beta >= 0, alpha + beta <= 1; line 26 reads "not y and ..."); a hit needs s > eps
(no self-hit of a ray starting on a surface); the nearest hit wins and ties go to the lowest
triangle index (lines 32-35 with m for t). Decisions taken where the draft is silent:

- Directions need not be unit: they are normalised inside, so `range` is the metric distance
  from the origin to the hit (metres), whatever |d|. A zero direction is a miss.
- The two tests use two tolerances because their units differ: the parallel test is
  scale-free, |delta| <= eps * |e1 x e2| (i.e. |cos| of the angle between ray and triangle
  normal <= eps, so small triangles are not rejected wholesale), and the self-hit test is
  s > min_range in metres. Defaults depend on the dtype (`default_tolerances`).
- Incidence is atan2(|d x n|, |d . n|) in [0, pi/2], i.e. min(theta, pi - theta) of line 38,
  because winding is inconsistent; the returned unit normal is oriented towards the ray's
  origin (n . d < 0).

Implementation (measured on the 2-core benchmark machine; see benchmarks/bench_raycast.py):

- The nearest triangle is found by a kernel that never divides: with sgn = sign(delta) the
  tests alpha >= 0, beta >= 0, alpha + beta <= 1, s > min_range compare sgn * numerator
  with |delta|, and the running minimum keeps s as the fraction (numerator, |delta|),
  compared by cross-multiplication (an exact tie keeps the earlier, lower index). XLA does
  not duplicate a divide into several consumers, so divisions in the loop were stored as
  one array per triangle: 4x slower.
- Rays are (*batch) component arrays and the triangle data scalars, so each test is a few
  dozen fused, vectorised elementwise operations: no (N, T, 3) arrays, no reductions over
  size-3 axes (slow, and the pattern jaxlib 0.10.2 miscompiles), no gathers. Up to
  `_UNROLL_MAX` triangles are unrolled into one loop over the rays; larger meshes run a
  `lax.scan` over unrolled chunks of `_CHUNK`.
- The kernel has exactly one output, s + i * index packed as a complex number, stored by
  `_materialised`: XLA:CPU duplicates a cheap producer into every consumer fusion, and a
  kernel with several outputs, or one read by several consumers, ran once per output or
  consumer (up to 100x slower, 10 s compiles).
- Everything else is cheap elementwise work on (s, index): range, point, normal (one gather
  from the (T, 3) normals) and incidence (a vectorisable atan, `atan.angle`: XLA's atan2 is
  a scalar library call that cost more than the whole cast).
- A batch of rays is cast as (blocks, `_RAY_BLOCK`) rows (`_in_blocks`): the whole blocks
  of the flattened rays, then the last `_RAY_BLOCK` rays as one more block of which only
  the rays not yet cast are kept, and the two parts joined. XLA:CPU splits a fusion's
  outer dimension over its threads; when that length is not a multiple of the number of
  parts (2 here, so any odd count) every element is bounds-checked and LLVM emits scalar
  code: float32 36,571 rays took 10x as long as 36,572 (the dumped kernel had no vector
  instructions). Rows of 64 vectorise at any count and thread count. The tail block
  repeats real rays, so nothing is padded: an earlier layout padded the last block with
  copies of the last ray, and the stored (`_barrier`) pad and the cut cost 0.3-0.9 ms
  (float32, 36,571 rays 0.69x and 99,681 rays 0.64x the rays/s of the next multiple of
  64; split: 0.98x and 0.87x, measured in one process). Each ray is computed on its own,
  so a ray's results do not depend on how many rays are cast with it: bit for bit those
  of an unblocked cast that vectorises (tested); the scalar code of the old odd counts
  rounded a few float32 results 1 ulp differently (its rsqrt and divisions).

Gradients: the index is piecewise constant, so the exact derivative of the range is that
of s for the selected triangle. `_selected_range` returns the kernel's s forward and, only
when differentiated, recomputes s from the gathered triangle (Algorithm 2 lines 14-24) for
its tangent. Misses use triangle 0 and a unit determinant in that branch ("double where"),
so their cotangents are zero rather than NaN although the primal range is NaN. Point,
normal and incidence are differentiable through s, the rays and the vertices.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxscan.atan import angle
from jaxscan.mesh import Mesh, Scene, concatenate, edge_neighbours
from jaxscan.mesh import is_convex as is_convex  # re-exported: observer imports it here

__all__ = [
    "Hits",
    "SceneHits",
    "SoftHits",
    "cast_scene",
    "default_tolerances",
    "raycast",
    "smooth_step",
    "soft_hits",
]

# Triangle count up to which the kernel is fully unrolled; larger meshes are scanned over in
# chunks of _CHUNK. Compile time grows by about 35 ms a triangle unrolled (1 s at 24).
_UNROLL_MAX = 32
_CHUNK = 16
# Rays a row of the (blocks, _RAY_BLOCK) layout every cast runs in (`_in_blocks`). XLA:CPU splits a
# loop fusion's outer dimension over its threads ("outer_dimension_partitions", 2 on the
# 2-core machine); when that dimension is not a multiple of the partition count, every
# element is bounds-checked and LLVM emits scalar code (measured: 36,571 rays 10x slower
# than 36,572; the kernel and the fusions after it alike). With the rays as rows of
# _RAY_BLOCK only the rows are split, and the inner loop over a row vectorises for any ray
# count and any thread count.
_RAY_BLOCK = 64


class Hits(eqx.Module):
    """Nearest intersection of each ray with a triangle set.

    Attributes (``*batch`` is the broadcast batch shape of the rays):
        range: (*batch) metric distance from origin to hit, metres; NaN on a miss.
        triangle: (*batch) int32 index of the triangle hit; -1 on a miss.
        incidence: (*batch) angle between ray and surface normal, rad in [0, pi/2]; NaN on a
            miss.
        point: (*batch, 3) hit point, in the frame of the rays; NaN on a miss.
        normal: (*batch, 3) unit normal of the triangle hit, oriented towards the origin; NaN
            on a miss.
        hit: (*batch) bool, True where the ray hit a triangle.
    """

    range: Float[Array, "*batch"]
    triangle: Int[Array, "*batch"]
    incidence: Float[Array, "*batch"]
    point: Float[Array, "*batch 3"]
    normal: Float[Array, "*batch 3"]
    hit: Bool[Array, "*batch"]


class SceneHits(eqx.Module):
    """Nearest intersection of each ray with a scene: `Hits` plus the mesh hit.

    Attributes (``*batch`` is the broadcast batch shape of rays and target pose):
        range, incidence, hit: as in `Hits`.
        triangle: (*batch) int32 index of the triangle *within its mesh*; -1 on a miss.
        mesh: (*batch) int32 index into `scene.meshes` (0 the target); -1 on a miss.
        point: (*batch, 3) hit point in {F}; NaN on a miss.
        normal: (*batch, 3) unit normal in {F}, oriented towards the origin; NaN on a miss.
    """

    range: Float[Array, "*batch"]
    triangle: Int[Array, "*batch"]
    incidence: Float[Array, "*batch"]
    point: Float[Array, "*batch 3"]
    normal: Float[Array, "*batch 3"]
    hit: Bool[Array, "*batch"]
    mesh: Int[Array, "*batch"]


def default_tolerances(dtype: jnp.dtype) -> tuple[float, float]:
    """Default (eps, min_range) of `raycast` for a float dtype.

    eps (dimensionless, the parallel test |delta| <= eps |e1 x e2|) is 16 ulps: float32
    1.9e-6, float64 3.6e-15. min_range (metres, the self-hit test s > min_range) is 1e-5 m in
    float32, about 40x the rounding of coordinates a few metres from the origin, and 1e-9 m
    in float64; both are far below a rangefinder's minimum range (0.02 m for the Hokuyo).
    """
    dtype = jnp.dtype(dtype)
    eps = 16 * float(jnp.finfo(dtype).eps)
    min_range = 1e-5 if dtype.itemsize <= 4 else 1e-9
    return eps, min_range


def _triangle_frames(vertices, triangles):
    """Per-triangle V1, E1 = V2 - V1, E2 = V3 - V1, unit normal (each (T, 3)), |E1 x E2| (T,).

    Algorithm 2 lines 8-12. Written per component (no reductions over the size-3 axis).
    """
    v0 = vertices[triangles[:, 0]]
    e1 = vertices[triangles[:, 1]] - v0
    e2 = vertices[triangles[:, 2]] - v0
    n = jnp.cross(e1, e2)
    n_sq = n[:, 0] * n[:, 0] + n[:, 1] * n[:, 1] + n[:, 2] * n[:, 2]
    # Double where: degenerate (traced) triangles get |n| = 0 and a zero normal, no NaN.
    nonzero = n_sq > 0
    n_len = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, n_sq, 1)), 0)
    n_hat = n / jnp.where(nonzero, n_len, 1)[:, None]
    return v0, e1, e2, n_hat, n_len


def _test(ray, tri, t, best_num, best_den, best_idx, index):
    """One Möller–Trumbore test (Algorithm 2 lines 14-27) folded into the running minimum.

    ray: (ox, oy, oz, dx, dy, dz) component arrays (d unit). tri: (v0, e1, e2, threshold,
    min_range) with v0, e1, e2 tuples of 3 (T,) arrays, threshold (T,) = eps |e1 x e2|.
    Division-free: with sgn = sign(delta) every test compares sgn * numerator with |delta|,
    and the running minimum keeps s as the fraction best_num / best_den.
    """
    ox, oy, oz, dx, dy, dz = ray
    v0, e1, e2, threshold, min_range = tri
    v0x, v0y, v0z = (c[t] for c in v0)
    e1x, e1y, e1z = (c[t] for c in e1)
    e2x, e2y, e2z = (c[t] for c in e2)
    ax, ay, az = ox - v0x, oy - v0y, oz - v0z  # A = o - V1 (line 14)
    px = dy * e2z - dz * e2y  # B = d x E2 (line 16)
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz  # delta (line 17)
    u_num = ax * px + ay * py + az * pz  # alpha * delta (line 21)
    qx = ay * e1z - az * e1y  # Q = A x E1 (line 22)
    qy = az * e1x - ax * e1z
    qz = ax * e1y - ay * e1x
    v_num = dx * qx + dy * qy + dz * qz  # beta * delta (line 23)
    s_num = e2x * qx + e2y * qy + e2z * qz  # s * delta (line 24)
    neg = det < 0
    ad = jnp.abs(det)
    u_num = jnp.where(neg, -u_num, u_num)
    v_num = jnp.where(neg, -v_num, v_num)
    s_num = jnp.where(neg, -s_num, s_num)
    ok = (
        (ad > threshold[t])  # not parallel (line 18: |delta| <= eps rejects)
        & (u_num >= 0)
        & (v_num >= 0)
        & (u_num + v_num <= ad)  # inclusive barycentric bounds (line 26)
        & (s_num > min_range * ad)  # s > min_range (line 27, no self-hit)
        # s < best as fractions with positive denominators; strict, so an exact tie keeps
        # the lower index (tested earlier).
        & (s_num * best_den < best_num * ad)
    )
    return (
        jnp.where(ok, s_num, best_num),
        jnp.where(ok, ad, best_den),
        jnp.where(ok, index, best_idx),
    )


def _pack(best_num, best_den, best_idx):
    """(s, index) as one complex array: the kernel must have a single output (module doc)."""
    dtype = best_num.dtype
    return jax.lax.complex(best_num / best_den, best_idx.astype(dtype))


def _nearest(groups, batch_shape):
    """Nearest hit of each ray: complex array s + i * index (index -1 and s = inf: none).

    groups: sequence of (ray, tri) as in `_test`, each triangle set tested with its own
    rays (`cast_scene`: the target with rays in {B}, the background with rays in {F}; the
    distances are comparable as both directions are unit). Indices count through the
    groups in order, so ties go to the earlier group. Triangle counts are static: up to
    `_UNROLL_MAX` in all, the tests are unrolled into one fused loop over the rays; else
    each group is cast on its own (a `lax.scan` over chunks of `_CHUNK` triangles, carrying
    only the packed (s, index), when it is large) and the results are merged.
    """
    dtype = groups[0][0][0].dtype
    # best = 1 / 0 = +inf: the first valid hit always wins the comparison in `_test`.
    none = (
        jnp.ones(batch_shape, dtype),
        jnp.zeros(batch_shape, dtype),
        jnp.full(batch_shape, -1, jnp.int32),
    )
    sizes = [tri[3].shape[-1] for _, tri in groups]
    offsets = np.cumsum([0] + sizes[:-1]).tolist()
    if sum(sizes) <= _UNROLL_MAX:
        state = none
        for (ray, tri), offset, size in zip(groups, offsets, sizes, strict=True):
            for t in range(size):
                state = _test(ray, tri, t, *state, jnp.int32(offset + t))
        return _materialised(_pack(*state))

    packed = None
    for (ray, tri), offset, size in zip(groups, offsets, sizes, strict=True):
        if size <= _UNROLL_MAX:
            state = none
            for t in range(size):
                state = _test(ray, tri, t, *state, jnp.int32(offset + t))
            new = _materialised(_pack(*state))
        else:
            new = _nearest_chunked(ray, tri, offset, none)
        # Strict: an exact tie keeps the earlier group (lower index).
        packed = new if packed is None else jnp.where(jnp.real(new) < jnp.real(packed), new, packed)
    return packed


def _nearest_chunked(ray, tri, offset, none):
    """`_nearest` for one large triangle set: a scan over chunks of `_CHUNK` triangles."""
    v0, e1, e2, threshold, min_range = tri
    n_tri = threshold.shape[-1]
    # Pad with empty triangles (zero edges, threshold 0: |delta| = 0 is never > 0).
    n_chunks = -(-n_tri // _CHUNK)
    pad = n_chunks * _CHUNK - n_tri

    def chunked(c):
        return jnp.pad(c, (0, pad)).reshape(n_chunks, _CHUNK)

    xs = (
        tuple(chunked(c) for c in v0),
        tuple(chunked(c) for c in e1),
        tuple(chunked(c) for c in e2),
        chunked(threshold),
        offset + jnp.arange(n_chunks, dtype=jnp.int32) * _CHUNK,
    )

    def body(packed, x):
        cv0, ce1, ce2, cthr, base = x
        chunk = (cv0, ce1, ce2, cthr, min_range)
        state = none
        for j in range(_CHUNK):
            state = _test(ray, chunk, j, *state, base + j)
        # The chunk's best against the carried best as divided ranges (the same operations
        # for every chunk, so duplicated triangles tie exactly); strict: earlier chunk wins.
        new = _pack(*state)
        better = jnp.real(new) < jnp.real(packed)
        return jnp.where(better, new, packed), None

    packed, _ = jax.lax.scan(body, _pack(*none), xs)
    return _materialised(packed)


def _materialised(x: Array) -> Array:
    """x, passed through a `while_loop` that never runs, so that XLA must store it.

    XLA:CPU duplicates cheap producers into every consumer fusion, and neither
    `optimization_barrier` (expanded before fusion) nor an expensive root op stops it: the
    division-free kernel then ran once per consumer of its result (measured 5-100x slower
    and 10 s compiles for `cast_scene`). A loop boundary cannot be fused across. The loop
    runs while x[0] > +inf, which is false for every value (NaN included) but depends on
    x's runtime value, so the compiler can neither fold it nor drop the loop. Correctness
    never depends on this: the body cannot run; were the loop ever folded away, only the
    speed would suffer. The body must not be an identity (that would be elided).
    """
    if x.size == 0:
        return x
    probe = x.reshape(-1)[0]
    probe = jnp.imag(probe) if jnp.iscomplexobj(probe) else probe
    never = probe > jnp.inf

    def body(c):
        return jnp.zeros_like(c[0]), c[1] + jnp.ones((), c[1].dtype)

    _, out = jax.lax.while_loop(lambda c: c[0], body, (never, x))
    return out


@jax.custom_jvp
def _barrier(x: Array) -> Array:
    """Identity that XLA cannot fuse across (see `_materialised`); differentiable."""
    return _materialised(x)


@_barrier.defjvp
def _barrier_jvp(primals, tangents):
    return _barrier(primals[0]), tangents[0]


def _recompute_s(ray, v0, e1, e2, hit):
    """Differentiable s (Algorithm 2 line 24) of the selected triangle; 0 on a miss.

    ray: (ox, oy, oz, dx, dy, dz); v0, e1, e2: (*batch, 3) gathered triangle data.
    """
    ox, oy, oz, dx, dy, dz = ray
    v0x, v0y, v0z = (v0[..., k] for k in range(3))
    e1x, e1y, e1z = (e1[..., k] for k in range(3))
    e2x, e2y, e2z = (e2[..., k] for k in range(3))
    ax, ay, az = ox - v0x, oy - v0y, oz - v0z
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    qx = ay * e1z - az * e1y
    qy = az * e1x - ax * e1z
    qz = ax * e1y - ay * e1x
    s_num = e2x * qx + e2y * qy + e2z * qz
    # Double where: a hit has |delta| > 0; a miss divides by 1 so no inf enters the graph.
    return jnp.where(hit, s_num / jnp.where(hit, det, 1), 0)


def _select_ray(rays, index, offsets):
    """Per ray, the components of the group's ray that `index` belongs to."""
    out = rays[0]
    for ray, first in zip(rays[1:], offsets[1:], strict=True):
        out = tuple(jnp.where(index >= first, r, c) for r, c in zip(ray, out, strict=True))
    return out


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _selected_range(s_fast, rays, frames3, index, offsets):
    """s of the nearest hit: the kernel's value forward, exact derivative backward.

    The kernel (not differentiable: its output is selected by comparisons) gives s; the
    tangent comes from re-deriving s from the selected triangle, whose index is piecewise
    constant, so it is the exact derivative wherever the hit triangle does not change.
    rays: one ray tuple a group; frames3: (V1, E1, E2) of all groups' triangles, (T, 3)
    each; offsets: first triangle index of each group (static).
    """
    return s_fast


@_selected_range.defjvp
def _selected_range_jvp(offsets, primals, tangents):
    s_fast, rays, frames3, index = primals
    _, d_rays, d_frames3, _ = tangents
    hit = index >= 0
    safe = jnp.where(hit, index, 0)

    def s_of(rays, frames3):
        v0, e1, e2 = (jnp.take(f, safe, axis=0) for f in frames3)
        return _recompute_s(_select_ray(rays, index, offsets), v0, e1, e2, hit)

    _, ds = jax.jvp(s_of, (rays, frames3), (d_rays, d_frames3))
    return s_fast, jnp.where(hit, ds, 0)


def _check_rays(origins, directions, what):
    for label, x in (("origins", origins), ("directions", directions)):
        if x.ndim < 1 or x.shape[-1] != 3:
            raise ValueError(f"{what} {label} must have shape (..., 3), got {x.shape}")
    try:
        return jnp.broadcast_shapes(origins.shape[:-1], directions.shape[:-1])
    except ValueError:
        raise ValueError(
            f"{what} origins {origins.shape} and directions {directions.shape} do not "
            f"broadcast together"
        ) from None


def _check_mesh_arrays(vertices, triangles, what):
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise ValueError(f"{what} vertices must have shape (V, 3), got {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[-1] != 3 or triangles.shape[0] < 1:
        raise ValueError(f"{what} triangles must have shape (T, 3), T >= 1, got {triangles.shape}")
    if not jnp.issubdtype(triangles.dtype, jnp.integer):
        raise ValueError(f"{what} triangles must be integer indices, got dtype {triangles.dtype}")
    # Host-side value checks only for concrete arrays; traced meshes were checked when built.
    if not isinstance(triangles, jax.core.Tracer):
        t = np.asarray(triangles)
        n = vertices.shape[0]
        if t.size and (t.min() < 0 or t.max() >= n):
            raise ValueError(
                f"{what} triangle indices must lie in [0, {n - 1}], got range "
                f"[{int(t.min())}, {int(t.max())}]"
            )
    if not isinstance(vertices, jax.core.Tracer):
        if not np.all(np.isfinite(np.asarray(vertices))):
            raise ValueError(f"{what} vertices must be finite, got NaN or inf")


def _resolve_tolerances(dtype, eps, min_range):
    d_eps, d_min = default_tolerances(dtype)
    eps = d_eps if eps is None else eps
    min_range = d_min if min_range is None else min_range
    for label, value in (("eps", eps), ("min_range", min_range)):
        if not isinstance(value, jax.core.Tracer):
            v = float(np.asarray(value))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"raycast {label} must be finite and >= 0, got {v}")
    return eps, min_range


def _unit_rays(o, d, batch_shape):
    """Rays as components (ox, oy, oz, dx, dy, dz) with d normalised, and d_unit (..., 3).

    Component arrays: elementwise arithmetic on (*batch) arrays vectorises, reductions over
    a size-3 axis do not (and are what jaxlib 0.10.2 miscompiles). A zero d stays zero.
    """
    d = jnp.broadcast_to(d, batch_shape + (3,))
    d_sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    d_inv = jnp.where(d_sq > 0, jax.lax.rsqrt(jnp.where(d_sq > 0, d_sq, 1)), 0)
    d_unit = d * d_inv[..., None]  # also kept as (..., 3): the outputs use that layout
    ox, oy, oz = (jnp.broadcast_to(o[..., k], batch_shape) for k in range(3))
    return (ox, oy, oz, *(d_unit[..., k] for k in range(3))), d_unit


def _cast_selected(groups, eps, min_range, batch_shape):
    """Kernel + differentiable range for triangle sets each cast with its own rays.

    groups: sequence of (ray, vertices, triangles). Returns (s, index, n_hat, offsets): s
    (*batch) range of the nearest hit (0 on a miss), differentiable in rays and vertices;
    index (*batch) int32 into the groups' triangles in order, -1 on a miss; n_hat (T, 3)
    unit normals of all triangles (each in its group's frame); offsets, the first index of
    each group.
    """
    dtype = groups[0][0][0].dtype
    frames = [_triangle_frames(v, f.astype(jnp.int32)) for _, v, f in groups]
    components = lambda x: tuple(x[..., k] for k in range(3))  # noqa: E731
    kernel_groups = []
    for (ray, _, _), (v0, e1, e2, _, n_len) in zip(groups, frames, strict=True):
        # The selection is piecewise constant: the kernel sees no tangents at all.
        sv0, se1, se2, sn_len = jax.lax.stop_gradient((v0, e1, e2, n_len))
        tri = (
            components(sv0),
            components(se1),
            components(se2),
            eps * sn_len,
            jnp.asarray(min_range, dtype),
        )
        kernel_groups.append((jax.lax.stop_gradient(ray), tri))
    packed = _nearest(kernel_groups, batch_shape)
    index = jnp.imag(packed).astype(jnp.int32)
    s_fast = jnp.where(index >= 0, jnp.real(packed), 0)
    offsets = tuple(np.cumsum([0] + [f.shape[0] for _, _, f in groups[:-1]]).tolist())
    frames3 = tuple(jnp.concatenate([fr[k] for fr in frames]) for k in range(3))
    rays = tuple(ray for ray, _, _ in groups)
    s = _selected_range(s_fast, rays, frames3, index, offsets)
    n_hat = jnp.concatenate([fr[3] for fr in frames])
    return s, index, n_hat, offsets


def _finish(o, d_unit, s, index, n_sel):
    """The `Hits` fields from the range s, index and unit normal n_sel (..., 3) of the hit."""
    dtype = s.dtype
    hit = index >= 0
    nan = jnp.asarray(jnp.nan, dtype)
    # The normal is gathered (or rotated) once (`_barrier`: else once per consumer).
    n_sel = _barrier(n_sel)
    nx, ny, nz = (n_sel[..., k] for k in range(3))
    dx, dy, dz = (d_unit[..., k] for k in range(3))
    cos = dx * nx + dy * ny + dz * nz
    cx, cy, cz = dy * nz - dz * ny, dz * nx - dx * nz, dx * ny - dy * nx
    sin_sq = cx * cx + cy * cy + cz * cz
    sin = jnp.where(sin_sq > 0, jnp.sqrt(jnp.where(sin_sq > 0, sin_sq, 1)), 0)
    incidence = angle(sin, jnp.abs(cos))  # line 37-38: min(theta, pi - theta)
    flip = jnp.where(cos > 0, -1, 1).astype(dtype)  # face the ray's origin
    hit3 = hit[..., None]
    return dict(
        range=jnp.where(hit, s, nan),
        incidence=jnp.where(hit, incidence, nan),
        point=jnp.where(hit3, jnp.broadcast_to(o, d_unit.shape) + s[..., None] * d_unit, nan),
        normal=jnp.where(hit3, n_sel * flip[..., None], nan),
        hit=hit,
    )


def _blocked(batch_shape) -> bool:
    """Whether rays of this batch shape are cast as (blocks, `_RAY_BLOCK`) rows
    (`_in_blocks`): from `_RAY_BLOCK` rays on (never a single ray, as the observers cast
    one ray a call under `vmap`)."""
    n = math.prod(batch_shape)
    return _RAY_BLOCK > 1 and n >= _RAY_BLOCK


def _in_blocks(cast_rows, per_ray, trailing, batch_shape):
    """cast_rows(*arrays, rows_shape) on (blocks, `_RAY_BLOCK`) rows of the rays, as a tree of
    (*batch_shape, ...) leaves.

    per_ray: arrays broadcast to (*batch_shape, *trailing[i]). The rays are flattened in
    order; the whole blocks are cast as one (n // _RAY_BLOCK, _RAY_BLOCK) batch and, when
    rays remain, the last `_RAY_BLOCK` rays as one more (1, _RAY_BLOCK) block of which the
    remaining rays are kept (the others were cast in the first part and are dropped, so
    they receive zero cotangents). No padding: every ray cast is a real one, and the slices
    fuse into the kernel (a fused pad would bounds-check every element, module docstring).
    """
    n = math.prod(batch_shape)
    whole = n // _RAY_BLOCK
    flat = [
        jnp.broadcast_to(x, batch_shape + tr).reshape((n,) + tr)
        for x, tr in zip(per_ray, trailing, strict=True)
    ]

    def rows(start, count):
        return [
            x[start : start + count * _RAY_BLOCK].reshape((count, _RAY_BLOCK) + x.shape[1:])
            for x in flat
        ]

    def joined(tree):
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)

    parts = [joined(cast_rows(*rows(0, whole), (whole, _RAY_BLOCK)))]
    remaining = n - whole * _RAY_BLOCK
    if remaining:
        tail = joined(cast_rows(*rows(n - _RAY_BLOCK, 1), (1, _RAY_BLOCK)))
        parts.append(jax.tree.map(lambda x: x[_RAY_BLOCK - remaining :], tail))
        out = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)
    else:
        out = parts[0]
    return jax.tree.map(lambda x: x.reshape(batch_shape + x.shape[1:]), out)


def _cast(o, d, vertices, triangles, eps, min_range, what):
    """`raycast` on arrays already converted to one float dtype (float32 or float64).

    Any batch shape is cast as (blocks, `_RAY_BLOCK`) rows (`_in_blocks`) and the result
    brought back: each ray's answer is computed on its own, so it is bit for bit that of
    an unblocked cast that vectorises, and so are its derivatives.
    """
    batch_shape = _check_rays(o, d, what)
    _check_mesh_arrays(vertices, triangles, what)
    eps, min_range = _resolve_tolerances(o.dtype, eps, min_range)

    def cast_rows(o, d, rays_shape):
        ray, d_unit = _unit_rays(o, d, rays_shape)
        groups = [(ray, vertices, triangles)]
        s, index, n_hat, _ = _cast_selected(groups, eps, min_range, rays_shape)
        n_sel = jnp.take(n_hat, jnp.where(index >= 0, index, 0), axis=0)
        return Hits(triangle=index, **_finish(o, d_unit, s, index, n_sel))

    if _blocked(batch_shape):
        return _in_blocks(cast_rows, (o, d), ((3,), (3,)), batch_shape)
    return cast_rows(o, d, batch_shape)


def _float_inputs(what, *xs):
    dtype = jnp.result_type(*xs)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    if dtype not in (jnp.float32, jnp.float64):
        raise ValueError(f"{what} works in float32 or float64, got inputs of dtype {dtype}")
    return dtype, tuple(jnp.asarray(x, dtype) for x in xs)


def raycast(
    origins: Float[ArrayLike, "*batch 3"],
    directions: Float[ArrayLike, "*batch 3"],
    vertices: Float[ArrayLike, "V 3"],
    triangles: Int[ArrayLike, "T 3"],
    *,
    eps: float | None = None,
    min_range: float | None = None,
) -> Hits:
    """Nearest hit of each ray with a triangle set: Möller–Trumbore, Algorithm 2.

    Arguments:
        origins: (*batch, 3) ray origins, metres, in the frame of `vertices`.
        directions: (*batch, 3) ray directions in the same frame, any non-zero length (they
            are normalised; a zero direction is a miss). Broadcasts with `origins`.
        vertices: (V, 3) mesh points, metres.
        triangles: (T, 3) integer vertex indices (0-based, any winding).
        eps: parallel tolerance, dimensionless: a triangle with |delta| <= eps |e1 x e2| is
            skipped (Algorithm 2 line 18). Default `default_tolerances(dtype)[0]`.
        min_range: hits need s > min_range, metres (line 27; no self-hits). Default
            `default_tolerances(dtype)[1]`.

    Returns:
        `Hits` of shape `*batch` in the promoted float dtype of the inputs (float32 stays
        float32). The nearest hit wins; ties go to the lowest triangle index. `range` is
        differentiable with respect to origins, directions and vertices, with finite
        gradients for hits and misses.

    Works under `jit`, `vmap` (any leading batch dimensions) and `grad`. Python-side checks:
    shapes always, index range and finite vertices when the mesh arrays are concrete.
    """
    if isinstance(vertices, Mesh):
        raise ValueError("raycast takes vertices and triangles arrays; pass mesh.vertices")
    dtype, (o, d, v) = _float_inputs("raycast", origins, directions, vertices)
    if not isinstance(triangles, jax.Array):
        triangles = np.asarray(triangles)
    return _cast(o, d, v, triangles, eps, min_range, "raycast")


def cast_scene(
    scene: Scene,
    origins: Float[ArrayLike, "*batch 3"],
    directions: Float[ArrayLike, "*batch 3"],
    target_pose: Float[ArrayLike, "*batch 4 4"] | None = None,
    *,
    eps: float | None = None,
    min_range: float | None = None,
) -> SceneHits:
    """Nearest hit of each ray with a scene: the posed target and the fixed background.

    The target is cast in its body frame: the rays are moved into {B} with the inverse pose
    (o_B = R^T (o - p), d_B = R^T d), which leaves distances and angles unchanged, so a pose
    per ray or per step needs no per-step vertex arrays. The background meshes are one
    concatenated triangle set in {F}; both are tested in the same kernel (24 triangles for
    the thesis scene), the target's triangles first.

    Arguments:
        scene: `Scene`; meshes[0] the target in {B}, the rest in {F}.
        origins: (*batch, 3) ray origins in {F}, metres.
        directions: (*batch, 3) ray directions in {F} (normalised inside).
        target_pose: (*batch, 4, 4) rigid pose ^F S_B of the target, broadcasting with the
            rays' batch shape; default `scene.target_pose`. Must be rigid (R orthonormal):
            its inverse is taken as [R^T, -R^T p].
        eps, min_range: as in `raycast`.

    Returns:
        `SceneHits`; point and normal in {F}; `triangle` indexes the triangles of the mesh
        given by `mesh`. Nearest hit over all meshes; ties go to the lower mesh index (the
        target wins a tie with the background).
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"cast_scene needs a Scene, got {type(scene).__name__}")
    pose = scene.target_pose if target_pose is None else target_pose
    dtype, (o, d, pose) = _float_inputs("cast_scene", origins, directions, pose)
    if pose.ndim < 2 or pose.shape[-2:] != (4, 4):
        raise ValueError(f"cast_scene target_pose must have shape (..., 4, 4), got {pose.shape}")
    batch_shape = _check_rays(o, d, "cast_scene")
    try:
        batch_shape = jnp.broadcast_shapes(batch_shape, pose.shape[:-2])
    except ValueError:
        raise ValueError(
            f"cast_scene target_pose {pose.shape} does not broadcast with the rays' batch "
            f"shape {batch_shape}"
        ) from None
    eps, min_range = _resolve_tolerances(dtype, eps, min_range)
    target = scene.target
    label = f"cast_scene (mesh {target.name!r})"
    _check_mesh_arrays(target.vertices, target.triangles, label)
    background = None
    if scene.background:
        # All background meshes as one triangle set in {F}, cast in the same kernel.
        background = concatenate(scene.background, name="background")
        _check_mesh_arrays(background.vertices, background.triangles, "cast_scene (background)")

    def cast_rows(o, d, pose, rays_shape):
        o = jnp.broadcast_to(o, rays_shape + (3,))
        d = jnp.broadcast_to(d, rays_shape + (3,))
        rot = pose[..., :3, :3]
        pos = pose[..., :3, 3]
        ray, d_unit = _unit_rays(o, d, rays_shape)
        ox, oy, oz, dx, dy, dz = ray

        # The target in {B}: rays moved by the inverse pose, o_B = R^T (o - p), d_B = R^T d,
        # written per component (R entries broadcast per ray when the pose is batched) so that
        # XLA folds them into the kernel instead of storing (..., 3) arrays; |d_B| = |d| = 1.
        def rot_t(x, y, z):
            return tuple(
                rot[..., 0, k] * x + rot[..., 1, k] * y + rot[..., 2, k] * z for k in range(3)
            )

        ray_b = (
            *rot_t(ox - pos[..., 0], oy - pos[..., 1], oz - pos[..., 2]),
            *rot_t(dx, dy, dz),
        )
        ray_b = tuple(jnp.broadcast_to(c, rays_shape) for c in ray_b)
        groups = [(ray_b, target.vertices.astype(dtype), target.triangles)]
        if background is not None:
            groups.append((ray, background.vertices.astype(dtype), background.triangles))
        s, index, n_hat, _ = _cast_selected(groups, eps, min_range, rays_shape)
        hit = index >= 0
        n_target = target.n_triangles
        on_target = hit & (index < n_target)
        n_sel = jnp.take(n_hat, jnp.where(hit, index, 0), axis=0)
        # The target's normals are in {B}: back to {F} with R n_B.
        n_rot = jnp.stack(
            [sum(rot[..., k, j] * n_sel[..., j] for j in range(3)) for k in range(3)], axis=-1
        )
        n_sel = jnp.where(on_target[..., None], n_rot, n_sel)
        # Mesh of each triangle index (static offsets): 0 the target, then the background's.
        firsts = np.cumsum([0] + [m.n_triangles for m in scene.meshes[:-1]])
        mesh_id = jnp.where(hit, 0, -1).astype(jnp.int32)
        for k, first in enumerate(firsts[1:], start=1):
            mesh_id = jnp.where(index >= int(first), k, mesh_id)
        local = index - jnp.asarray(firsts, jnp.int32)[jnp.maximum(mesh_id, 0)]
        fields = _finish(o, d_unit, s, index, n_sel)
        return SceneHits(triangle=jnp.where(hit, local, -1), mesh=mesh_id, **fields)

    # Cast as (blocks, _RAY_BLOCK) rows, as in `_cast`; one pose for all rays stays one.
    if not _blocked(batch_shape):
        return cast_rows(o, d, pose, batch_shape)
    if math.prod(pose.shape[:-2]) == 1:
        single = pose.reshape(4, 4)
        return _in_blocks(
            lambda o, d, shape: cast_rows(o, d, single, shape), (o, d), ((3,), (3,)), batch_shape
        )
    return _in_blocks(cast_rows, (o, d, pose), ((3,), (3,), (4, 4)), batch_shape)


class SoftHits(eqx.Module):
    """A smooth stand-in for the hit/miss of rays against a convex triangle mesh.

    Attributes (``*batch`` is the broadcast batch shape of the rays):
        presence: (*batch) soft hit weight in [0, 1]: `smooth_step(D / length_scale)`, D
            the signed distance from the ray to the silhouette (positive inside): 1 from
            length_scale inside, 0 from length_scale outside, 1/2 on it.
        distance: (*batch) that signed distance D, metres, in the plane normal to the ray.
        near_range: (*batch) metres along the ray to the planes of the front-facing
            triangles nearest to being hit (a softmax over their in-plane margins): a
            smooth extension of the range past the silhouette, equal to the range at the
            silhouette; 0 where the ray crosses no front-facing triangle's plane.
    """

    presence: Float[Array, "*batch"]
    distance: Float[Array, "*batch"]
    near_range: Float[Array, "*batch"]


def soft_hits(
    origins: Float[ArrayLike, "*batch 3"],
    directions: Float[ArrayLike, "*batch 3"],
    vertices: Float[ArrayLike, "V 3"],
    triangles: Int[ArrayLike, "T 3"],
    length_scale: Float[ArrayLike, ""],
    *,
    eps: float | None = None,
    min_range: float | None = None,
) -> SoftHits:
    """Soft presence of rays against a convex mesh: a smooth step of the signed distance
    from the ray to the mesh's silhouette, from the barycentric margins of the triangles.

    Seen along a ray of direction d, a triangle is front-facing when its outward normal
    (taken away from the vertex mean, which is outward for a convex mesh) is against d. The
    silhouette edges are the edges between a front- and a back-facing triangle (or on the
    boundary of an open mesh); projected along d they bound the silhouette, a convex polygon.
    For a front-facing triangle, the signed distance, in the plane normal to d, from the ray
    to the line of its edge k is b_k h_k: b_k the barycentric coordinate of the vertex
    opposite the edge (Algorithm 2's alpha, beta, 1 - alpha - beta) and h_k the triangle's
    projected height onto it; it is computed as sign(delta) (b_k delta) / |d x edge_k|
    (Möller–Trumbore numerators, no division by delta), positive on the triangle's side.
    Then

        D = min over silhouette edges of b_k h_k,    presence = smooth_step(D / length_scale).

    D > 0 exactly where the ray's line meets the mesh (the polygon is the intersection of its
    edges' half-planes), so presence is the hit indicator except within length_scale of the
    silhouette, and tends to it as length_scale -> 0.
    Interior edges (a cube face's diagonal, an edge between two visible faces) never count,
    so presence is 1 across them. D is continuous when a face turns away (edge-on, the old
    and new silhouette edges project onto one line). Outside the silhouette near one of its
    corners |D| is the larger violation of the two edge lines, not the distance to the
    corner. The target must be in front of the origins (the ray's line is tested).

    `near_range` averages the crossing distances s_t of the front-facing triangles (s_t >
    min_range) with softmax(m_t / length_scale) weights, m_t the signed distance *in the
    triangle's plane* from the crossing point to its nearest edge line: a face seen edge-on
    crosses at infinity with weight 0, so near_range is continuous too, and equals the range
    at the silhouette.

    Arguments:
        origins, directions: (*batch, 3) rays (directions normalised inside), metres.
        vertices: (V, 3), triangles: (T, 3) as in `raycast`.
        length_scale: > 0, metres: the width of the soft silhouette.
        eps, min_range: as in `raycast`.

    Returns:
        `SoftHits` of shape `*batch`; differentiable in rays, vertices and length_scale with
        finite gradients (double `where` on every masked division).
    """
    dtype, (o, d, v, scale) = _float_inputs(
        "soft_hits", origins, directions, vertices, length_scale
    )
    if not isinstance(triangles, jax.Array):
        triangles = np.asarray(triangles)
    batch_shape = _check_rays(o, d, "soft_hits")
    _check_mesh_arrays(v, triangles, "soft_hits")
    eps, min_range = _resolve_tolerances(dtype, eps, min_range)
    triangles = jnp.asarray(triangles).astype(jnp.int32)
    neighbour, shared = edge_neighbours(triangles)
    ray, _ = _unit_rays(o, d, batch_shape)
    # (*batch, 1) ray components against (T,) triangle components: (*batch, T) arrays.
    ox, oy, oz, dx, dy, dz = (c[..., None] for c in ray)
    v0, e1, e2, n_hat, n_len = _triangle_frames(v, triangles)
    # +1 where e1 x e2 points away from the vertex mean (outwards for a convex mesh).
    centre = jnp.mean(v, axis=0)
    outward = jnp.where(jnp.sum(n_hat * (v0 - centre), axis=-1) >= 0, 1.0, -1.0).astype(dtype)
    v0x, v0y, v0z = (v0[:, k] for k in range(3))
    e1x, e1y, e1z = (e1[:, k] for k in range(3))
    e2x, e2y, e2z = (e2[:, k] for k in range(3))
    ax, ay, az = ox - v0x, oy - v0y, oz - v0z
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    # delta = -d . (e1 x e2): the triangle faces the ray where delta * outward > 0.
    det = e1x * px + e1y * py + e1z * pz
    qx = ay * e1z - az * e1y
    qy = az * e1x - ax * e1z
    qz = ax * e1y - ay * e1x
    u_num = ax * px + ay * py + az * pz  # alpha delta (barycentric of V2)
    w_num = dx * qx + dy * qy + dz * qz  # beta delta (barycentric of V3)
    s_num = e2x * qx + e2y * qy + e2z * qz  # s delta
    # Barycentric numerators of V1, V2, V3 and the edges opposite them (V3-V2, V3-V1, V2-V1).
    numerators = (det - u_num - w_num, u_num, w_num)
    edges = ((e2x - e1x, e2y - e1y, e2z - e1z), (e2x, e2y, e2z), (e1x, e1y, e1z))
    front = det * outward > 0
    sign = jnp.where(det < 0, -1.0, 1.0).astype(dtype)

    def safe_length(x, y, z):
        squared = x * x + y * y + z * z
        positive = squared > 0
        return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1)), 0)

    # Signed distances to the edge lines in the plane normal to the ray: (*batch, T, 3).
    projected = []
    for numerator, (x, y, z) in zip(numerators, edges, strict=True):
        across = safe_length(dy * z - dz * y, dz * x - dx * z, dx * y - dy * x)
        ok = across > 0
        projected.append(jnp.where(ok, sign * numerator / jnp.where(ok, across, 1), 0))
    projected = jnp.stack(projected, axis=-1)
    front_neighbour = jnp.take(front, neighbour.reshape(-1), axis=-1).reshape(front.shape + (3,))
    silhouette = front[..., None] & (~shared | ~front_neighbour)
    any_edge = jnp.any(silhouette, axis=(-2, -1))
    nearest = jnp.min(jnp.where(silhouette, projected, jnp.inf), axis=(-2, -1))
    # No silhouette edge (a degenerate mesh): a miss.
    distance = jnp.where(any_edge, jnp.where(any_edge, nearest, 0), -jnp.inf)
    safe_scale = jnp.where(scale > 0, scale, 1)
    presence = jnp.where(any_edge, smooth_step(jnp.where(any_edge, nearest, 0) / safe_scale), 0)

    # near_range: in-plane margins of the front triangles crossed in front of the origins.
    valid = front & (jnp.abs(det) > eps * n_len)
    inverse = jnp.where(valid, 1 / jnp.where(valid, det, 1), 0)
    s = s_num * inverse
    valid = valid & (s > min_range)
    in_plane = []
    for numerator, edge in zip(numerators, edges, strict=True):
        length = safe_length(*edge)
        height = jnp.where(length > 0, n_len / jnp.where(length > 0, length, 1), 0)
        in_plane.append(numerator * inverse * height)
    margin = jnp.minimum(jnp.minimum(in_plane[0], in_plane[1]), in_plane[2])
    z = jnp.where(valid, margin, 0) / safe_scale
    top = jnp.max(jnp.where(valid, z, -jnp.inf), axis=-1, keepdims=True)
    top = jnp.where(jnp.isfinite(top), top, 0)
    weights = jnp.where(valid, jnp.exp(jnp.where(valid, z - top, 0)), 0)
    total = jnp.sum(weights, axis=-1)
    near = jnp.sum(weights * jnp.where(valid, s, 0), axis=-1)
    near_range = jnp.where(total > 0, near / jnp.where(total > 0, total, 1), 0)
    return SoftHits(presence=presence, distance=distance, near_range=near_range)


def smooth_step(x: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """0 for x <= -1, 1 for x >= 1 and the C2 polynomial 6t^5 - 15t^4 + 10t^3 of
    t = (x + 1) / 2 between (1/2 at 0): a smooth, compactly supported step."""
    t = jnp.clip((jnp.asarray(x) + 1) / 2, 0, 1)
    return t * t * t * (t * (6 * t - 15) + 10)
