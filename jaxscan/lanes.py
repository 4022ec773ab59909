"""The thesis observer's batch run with the batch axis last ("lanes").

`simulate.simulate_batch` runs a batch of scenarios (noise keys, initial errors, gains) by
`jax.vmap` of the observer's scan: every op then works on (B, 4, 12, 3)-like arrays whose
minor axes are 3 to 12 wide, which XLA:CPU vectorises badly. `observe_summary` runs the same
observer on the same gathered inputs with the batch axis last: every small axis (xyz, the
3x3 entries, the 12 triangles of the target, the 24 cube symmetries, the 4 rays of u(ii)
outside the ray cast) is unrolled in Python into separate (B,) arrays, and the ray cast runs
on (4, B) arrays, so each op is an elementwise op over the lanes that XLA fuses and
vectorises. It returns the `simulate.Summary` that `simulate._observe_batch(...,
save="summary")` returns: the same formulas, evaluated in the same order (see
`observe_summary` for what can still differ).

Layout of the scan over the K update slots:

- carry: the estimate as (B,) rows (9 rotation entries row-major, 3 position, 6 twist, 6
  wrench), size (B,), step (B,) int32; the accumulator `simulate._Accumulator` with (B,)
  leaves (the vmap path's own `_accumulate` updates it);
- xs: the (B, K) `UpdateInputs` transposed once to (K, ..., B); the true pose is read in the
  body from a (12, n) table at each lane's step.

What XLA:CPU needs to make this fast (measured; see `_store`): a value read by several
outputs is stored once (`_store`: XLA:CPU has no multi-output fusion and otherwise
recomputes it in every consumer), the stored arrays stay separate (a fusion whose root
stacks rows, or packs a complex number, is not vectorised), and the scan's input slices
are stored before use (a dynamic slice fused into the ray cast stopped its vectorisation).
Reductions over the 24 symmetries are unrolled chains (a reduction holding another in its
operand was re-evaluated per element).

Only the thesis observer is implemented (`supports`): variant "thesis", predictions
"current", no window, the exact update (no relaxation temperature); bias compensation
(at the predicted incidence), the pi/4 rule on or off, any size signs and a size floor are
supported. With a concrete target mesh and symmetry group (a scenario closed over by the
jitted function), the vertex coordinates and the group's coefficients are baked in as
constants and the terms that are exactly zero (the cube's axis-aligned edges, the signed
permutations) are dropped at trace time; traced ones (a scenario passed through
`eqx.filter_jit`) run the same arithmetic with every term kept.

Differentiable with respect to the gains (reverse mode: `jax.grad`, `jax.vjp`; the stores
are `custom_vjp`, so forward mode is not available).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jaxscan import lie, metrics, simulate
from jaxscan import observer as obs
from jaxscan import raycast as raycast_lib
from jaxscan.kinematics import RigidState

__all__ = [
    "batch_inputs",
    "finish",
    "initial_carry",
    "observe",
    "observe_summary",
    "run_updates",
    "supports",
]


def supports(config: obs.ObserverConfig) -> bool:
    """Whether `observe_summary` implements this observer configuration."""
    return (
        config.variant == "thesis"
        and config.predictions == "current"
        and config.window_size == 0
        and config.relaxation_temperature is None
    )


# --------------------------------------------------------------------------- zero-aware terms
# A term is a JAX array (any shape broadcasting with the lanes), a NumPy scalar constant, or
# the Python float 0.0, which stands for an exact zero known at trace time. x * 0 and x + 0
# equal x * 0 = 0 and x for the finite values used here, so dropping such terms changes no
# result (at most the sign of a zero, which no test below reads).
_Z = 0.0


def _zero(x) -> bool:
    return type(x) is float and x == 0.0


def _add(a, b):
    if _zero(a):
        return b
    if _zero(b):
        return a
    return a + b


def _sub(a, b):
    if _zero(b):
        return a
    if _zero(a):
        return -b
    return a - b


def _mul(a, b):
    if _zero(a) or _zero(b):
        return _Z
    return a * b


def _dot3(a, b):
    """a . b in the order (a0 b0 + a1 b1) + a2 b2."""
    return _add(_add(_mul(a[0], b[0]), _mul(a[1], b[1])), _mul(a[2], b[2]))


def _cross(a, b):
    """jnp.cross's formula: (a1 b2 - a2 b1, a2 b0 - a0 b2, a0 b1 - a1 b0)."""
    return (
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    )


def _dense(x, like):
    """A term as an array of `like`'s shape and dtype."""
    return jnp.broadcast_to(jnp.asarray(x, like.dtype), like.shape)


def _loop_store(arrays):
    """`arrays` passed through a `while_loop` that never runs (see `_store`)."""
    probe = arrays[0].reshape(-1)[0]
    never = probe > jnp.inf

    def changed(x):
        return ~x if x.dtype == jnp.bool_ else x + jnp.ones((), x.dtype)

    def body(carry):
        return (jnp.zeros_like(carry[0]), *(changed(x) for x in carry[1:]))

    out = jax.lax.while_loop(lambda carry: carry[0], body, (never, *arrays))
    return tuple(out[1:])


@jax.custom_vjp
def _store(*arrays):
    """`arrays`, each computed by its own fusion and stored (identity, differentiable).

    XLA:CPU has no multi-output fusion: it fuses a cheap producer into every consumer, so a
    value read by many outputs (the corner selection of the update, the errors read by the
    accumulator, ...) is computed once per output, and compiled as many times. Passed
    through a loop that never runs (`raycast._materialised`: the condition x > inf is false
    for every value but depends on the data), each array is computed once and stored.
    Arrays are stored side by side rather than stacked: a fusion whose root concatenates
    rows (or packs a complex number) is not vectorised by XLA:CPU. The cotangents are
    stored the same way in the backward pass (without, its compilation took minutes).
    """
    return _loop_store(arrays)


def _store_fwd(*arrays):
    return _loop_store(arrays), None


def _store_bwd(_, cotangents):
    floats = [i for i, c in enumerate(cotangents) if jnp.issubdtype(c.dtype, jnp.inexact)]
    if not floats:
        return tuple(cotangents)
    stored = _loop_store(tuple(cotangents[i] for i in floats))
    out = list(cotangents)
    for i, c in zip(floats, stored, strict=True):
        out[i] = c
    return tuple(out)


_store.defvjp(_store_fwd, _store_bwd)


@jax.custom_vjp
def _store_cotangents(*arrays):
    """Identity; in the backward pass the cotangents of `arrays` are stored (`_store`)."""
    return arrays


def _store_cotangents_fwd(*arrays):
    return arrays, None


_store_cotangents.defvjp(_store_cotangents_fwd, _store_bwd)


def _split(flat, sizes):
    out, start = [], 0
    for size in sizes:
        out.append(tuple(flat[start : start + size]))
        start += size
    return tuple(out)


def _store_state(rotation, position, twist, wrench):
    """A propagated estimate, stored: the ray cast, the update and the errors read it."""
    return _split(_store(*rotation, *position, *twist, *wrench), (9, 3, 6, 6))


# --------------------------------------------------------------------------- Lie groups


def _so3_exp(w):
    """`lie.so3_exp` (jaxlie's quaternion exp, normalise, `as_matrix`) for 3 components;
    the 9 entries of the rotation, row-major."""
    wx, wy, wz = w
    dtype = wx.dtype
    theta_sq = wx * wx + wy * wy + wz * wz
    theta_pow_4 = theta_sq * theta_sq
    use_taylor = theta_sq < (1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-5)  # jaxlie
    safe_theta = jnp.sqrt(jnp.where(use_taylor, jnp.ones_like(theta_sq), theta_sq))
    safe_half_theta = 0.5 * safe_theta
    real = jnp.where(
        use_taylor, 1.0 - theta_sq / 8.0 + theta_pow_4 / 384.0, jnp.cos(safe_half_theta)
    )
    imaginary = jnp.where(
        use_taylor,
        0.5 - theta_sq / 48.0 + theta_pow_4 / 3840.0,
        jnp.sin(safe_half_theta) / safe_theta,
    )
    q = (real, imaginary * wx, imaginary * wy, imaginary * wz)
    # lie.quat_normalize: q / |q|.
    norm = jnp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    q = tuple(c / norm for c in q)
    # jaxlie SO3.as_matrix.
    norm_sq = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    factor = jnp.sqrt(2.0 / norm_sq)
    q = tuple(c * factor for c in q)

    def o(i, j):
        return q[i] * q[j]

    return (
        1.0 - o(2, 2) - o(3, 3),
        o(1, 2) - o(3, 0),
        o(1, 3) + o(2, 0),
        o(1, 2) + o(3, 0),
        1.0 - o(1, 1) - o(3, 3),
        o(2, 3) - o(1, 0),
        o(1, 3) - o(2, 0),
        o(2, 3) + o(1, 0),
        1.0 - o(1, 1) - o(2, 2),
    )


def _se3_exp(xi):
    """`lie.se3_exp` of 6 components: (rotation entries (9), translation (3))."""
    omega, v = xi[:3], xi[3:]
    x, y, z = omega
    hat = ((_Z, -z, y), (z, _Z, -x), (-y, x, _Z))
    theta_sq = x * x + y * y + z * z
    b, c, _ = lie._se3_coefficients(theta_sq)
    wv = tuple(_dot3(row, v) for row in hat)
    wwv = tuple(_dot3(row, wv) for row in hat)
    p = tuple(_add(_add(v[i], b * wv[i]), c * wwv[i]) for i in range(3))
    return _so3_exp(omega), p


def _matmul3(a, b):
    """Row-major 3x3 product a @ b (9 entries each)."""
    return tuple(
        _dot3((a[3 * i], a[3 * i + 1], a[3 * i + 2]), (b[j], b[3 + j], b[6 + j]))
        for i in range(3)
        for j in range(3)
    )


def _rotate(rotation, vector):
    return tuple(
        _dot3((rotation[3 * i], rotation[3 * i + 1], rotation[3 * i + 2]), vector) for i in range(3)
    )


def _rotate_transposed(rotation, vector):
    return tuple(_dot3((rotation[i], rotation[3 + i], rotation[6 + i]), vector) for i in range(3))


def _propagate(rotation, position, twist, wrench, n, dt):
    """`observer.propagate` by n (float, broadcasting) steps: S exp(n dt (T + (n-1)/2 dt W))."""
    mean_twist = tuple(t + 0.5 * (n - 1.0) * dt * w for t, w in zip(twist, wrench, strict=True))
    step_rotation, step_position = _se3_exp(tuple(n * dt * m for m in mean_twist))
    new_rotation = _matmul3(rotation, step_rotation)
    new_position = tuple(
        r + p for r, p in zip(_rotate(rotation, step_position), position, strict=True)
    )
    new_twist = tuple(t + n * dt * w for t, w in zip(twist, wrench, strict=True))
    return new_rotation, new_position, new_twist, wrench


# --------------------------------------------------------------------------- ray cast


class _Target:
    """The observer's target mesh, its triangles' corners at unit size as terms."""

    def __init__(self, mesh):
        vertices, triangles = mesh.vertices, mesh.triangles
        self.dtype = vertices.dtype
        self.n_triangles = int(triangles.shape[0])
        concrete = not isinstance(vertices, jax.core.Tracer) and not isinstance(
            triangles, jax.core.Tracer
        )
        self.box_half = None
        if concrete:
            v = np.asarray(vertices)
            t = np.asarray(triangles)
            corners = v[t]  # (T, 3, 3)
            self.box_half = _box_half_extents(v, t)

            def term(x):
                return _Z if x == 0 else np.asarray(x, v.dtype)[()]

            self.corners = [
                [[term(corners[i, c, k]) for k in range(3)] for c in range(3)]
                for i in range(self.n_triangles)
            ]
            # Equal coordinates give an exactly zero edge component whatever the size.
            self.same = [
                [[bool(corners[i, c, k] == corners[i, 0, k]) for k in range(3)] for c in range(3)]
                for i in range(self.n_triangles)
            ]
        else:
            corners = vertices[triangles.astype(jnp.int32)]
            self.corners = [
                [[corners[i, c, k] for k in range(3)] for c in range(3)]
                for i in range(self.n_triangles)
            ]
            self.same = [[[False] * 3 for _ in range(3)] for _ in range(self.n_triangles)]

    def frames(self, size):
        """Per triangle (v0, e1, e2, n_len, n_hat) of the mesh scaled by `size` (B,), as
        `raycast._triangle_frames` computes them from `size * vertices`."""
        out = []
        for i in range(self.n_triangles):
            scaled = [[_mul(size, c) for c in corner] for corner in self.corners[i]]
            v0 = tuple(scaled[0])
            e1 = tuple(
                _Z if self.same[i][1][k] else _sub(scaled[1][k], scaled[0][k]) for k in range(3)
            )
            e2 = tuple(
                _Z if self.same[i][2][k] else _sub(scaled[2][k], scaled[0][k]) for k in range(3)
            )
            n = _cross(e1, e2)
            n_sq = _dot3(n, n)
            if _zero(n_sq):
                n_len, n_hat = _Z, (_Z, _Z, _Z)
            else:
                nonzero = n_sq > 0
                n_len = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, n_sq, 1)), 0)
                denominator = jnp.where(nonzero, n_len, 1)
                n_hat = tuple(_Z if _zero(c) else c / denominator for c in n)
            out.append((v0, e1, e2, n_len, n_hat))
        return out


def _cast(ray, frames, eps, min_range, with_incidence: bool):
    """`raycast.raycast` of rays given as unit-direction components (ox, oy, oz, dx, dy, dz),
    each (4, B), against the triangles `frames`: range (NaN on a miss) and, when asked, the
    incidence angle (NaN on a miss). Nearest hit, ties to the lowest triangle index, the
    division-free tests of `raycast._test` in the same order."""
    ox, oy, oz, dx, dy, dz = ray
    d = (dx, dy, dz)
    dtype = ox.dtype
    shape = jnp.broadcast_shapes(*(jnp.shape(c) for c in ray))
    best_num = jnp.ones(shape, dtype)
    best_den = jnp.zeros(shape, dtype)
    best_idx = jnp.full(shape, -1, jnp.int32)
    min_range = jnp.asarray(min_range, dtype)
    for t, (v0, e1, e2, n_len, _) in enumerate(frames):
        if _zero(n_len):  # a degenerate triangle: |delta| > 0 never holds
            continue
        threshold = eps * n_len
        a = (_sub(ox, v0[0]), _sub(oy, v0[1]), _sub(oz, v0[2]))
        p = _cross(d, e2)
        det = _dense(_dot3(e1, p), ox)
        u_num = _dense(_dot3(a, p), ox)
        q = _cross(a, e1)
        v_num = _dense(_dot3(d, q), ox)
        s_num = _dense(_dot3(e2, q), ox)
        neg = det < 0
        ad = jnp.abs(det)
        u_num = jnp.where(neg, -u_num, u_num)
        v_num = jnp.where(neg, -v_num, v_num)
        s_num = jnp.where(neg, -s_num, s_num)
        ok = (
            (ad > threshold)
            & (u_num >= 0)
            & (v_num >= 0)
            & (u_num + v_num <= ad)
            & (s_num > min_range * ad)
            & (s_num * best_den < best_num * ad)
        )
        best_num = jnp.where(ok, s_num, best_num)
        best_den = jnp.where(ok, ad, best_den)
        best_idx = jnp.where(ok, jnp.int32(t), best_idx)
    hit = best_idx >= 0
    # Double where: a miss divides by 1 (its 1 / 0 would give a NaN cotangent).
    s = best_num / jnp.where(hit, best_den, 1)
    nan = jnp.asarray(jnp.nan, dtype)
    ranges = jnp.where(hit, s, nan)
    if not with_incidence:
        # Stored: the kernel runs once, not once per consumer.
        return _store(ranges)[0], None
    # `raycast._finish`: the incidence at the selected triangle's normal.
    normal = []
    for k in range(3):
        component = _dense(frames[0][4][k], ox)
        for t in range(1, len(frames)):
            component = jnp.where(best_idx == t, frames[t][4][k], component)
        normal.append(component)
    nx, ny, nz = normal
    cos = dx * nx + dy * ny + dz * nz
    cx, cy, cz = dy * nz - dz * ny, dz * nx - dx * nz, dx * ny - dy * nx
    sin_sq = cx * cx + cy * cy + cz * cz
    sin = jnp.where(sin_sq > 0, jnp.sqrt(jnp.where(sin_sq > 0, sin_sq, 1)), 0)
    incidence = raycast_lib._angle(sin, jnp.abs(cos))
    return _store(ranges, jnp.where(hit, incidence, nan))


# The box's slab test instead of its 12 triangle tests (`_cast_box`); False for the
# triangle tests (tests compare the two).
_BOX_SLAB = True


def _box_half_extents(vertices: np.ndarray, triangles: np.ndarray):
    """(hx, hy, hz) at unit size if the mesh is `mesh.box`'s (the cube's 8 points scaled
    per axis, its 12 triangles), else None."""
    from jaxscan.mesh import CUBE_POINTS, CUBE_TRIANGLES

    if vertices.shape != (8, 3) or not np.array_equal(triangles, np.asarray(CUBE_TRIANGLES)):
        return None
    half = np.abs(vertices).max(axis=0)
    if not (np.all(half > 0) and np.array_equal(vertices, np.asarray(CUBE_POINTS) * half)):
        return None
    return tuple(half[k] for k in range(3))


def _cast_box(ray, half, size, eps, min_range, with_incidence: bool):
    """`_cast` for a box target (`_Target.box_half`): the slab test in the box's frame, 3
    divisions a ray instead of 12 triangle tests (the observer's ray cast was about 40% of
    its update). The same hits as the triangle tests of `raycast._test` up to rounding: a
    face is hit only where |d . n| > eps (the parallel test), hits at s <= min_range are
    skipped (from inside the box the far face is hit, as the two-sided triangles are), a
    box of size 0 is missed (degenerate triangles); only a ray within rounding of a face's
    diagonal or an edge can differ (the triangle tests may miss both triangles there).
    ray: (ox, oy, oz, dx, dy, dz), unit directions, each (4, B); half: (3,) half extents at
    unit size; size: (B,). Returns (range, incidence or None), NaN on a miss."""
    ox, oy, oz, dx, dy, dz = ray
    origin, direction = (ox, oy, oz), (dx, dy, dz)
    dtype = ox.dtype
    scale = jnp.abs(size)
    inf = jnp.asarray(jnp.inf, dtype)
    near, far, inside = [], [], []
    for k in range(3):
        h = scale * half[k]
        usable = jnp.abs(direction[k]) > eps
        # Double where: a parallel axis divides by 1 (its 1 / 0 would give a NaN cotangent).
        inverse = 1 / jnp.where(usable, direction[k], 1)
        t_a = (-h - origin[k]) * inverse
        t_b = (h - origin[k]) * inverse
        near.append(jnp.where(usable, jnp.minimum(t_a, t_b), -inf))
        far.append(jnp.where(usable, jnp.maximum(t_a, t_b), inf))
        # Parallel to the slab: inside it or never in the box.
        inside.append(usable | (jnp.abs(origin[k]) < h))
    enter = jnp.maximum(jnp.maximum(near[0], near[1]), near[2])
    leave = jnp.minimum(jnp.minimum(far[0], far[1]), far[2])
    through = inside[0] & inside[1] & inside[2] & (enter <= leave) & (size != 0)
    min_range = jnp.asarray(min_range, dtype)
    from_outside = through & (enter > min_range)
    from_inside = through & ~(enter > min_range) & (leave > min_range)
    nan = jnp.asarray(jnp.nan, dtype)
    ranges = jnp.where(from_outside, enter, jnp.where(from_inside, leave, nan))
    if not with_incidence:
        return _store(ranges)[0], None
    # The face's axis: the last slab entered (from outside) or the first one left.
    axis_enter = jnp.where(
        near[2] >= jnp.maximum(near[0], near[1]), 2, jnp.where(near[1] >= near[0], 1, 0)
    )
    axis_leave = jnp.where(
        far[2] <= jnp.minimum(far[0], far[1]), 2, jnp.where(far[1] <= far[0], 1, 0)
    )
    axis = jnp.where(from_outside, axis_enter, axis_leave)
    squares = (dx * dx, dy * dy, dz * dz)
    cos = jnp.where(axis == 0, dx, jnp.where(axis == 1, dy, dz))
    sin_sq = jnp.where(
        axis == 0,
        squares[1] + squares[2],
        jnp.where(axis == 1, squares[0] + squares[2], squares[0] + squares[1]),
    )
    sin = jnp.where(sin_sq > 0, jnp.sqrt(jnp.where(sin_sq > 0, sin_sq, 1)), 0)
    incidence = raycast_lib._angle(sin, jnp.abs(cos))
    return _store(ranges, jnp.where(from_outside | from_inside, incidence, nan))


def _body_rays(rotation, position, origins, directions):
    """The 4 rays of every lane moved into {B} of the estimate (`observer.predict_hits`),
    directions normalised (`raycast._unit_rays`): (ox, oy, oz, dx, dy, dz), each (4, B).
    origins, directions: (4, 3, B)."""
    relative = tuple(origins[:, k] - position[k] for k in range(3))
    origins_body = _rotate_transposed(rotation, relative)
    directions_body = _rotate_transposed(rotation, tuple(directions[:, k] for k in range(3)))
    # raycast._unit_rays.
    dx, dy, dz = directions_body
    d_sq = dx * dx + dy * dy + dz * dz
    d_inv = jnp.where(d_sq > 0, jax.lax.rsqrt(jnp.where(d_sq > 0, d_sq, 1)), 0)
    return (*origins_body, dx * d_inv, dy * d_inv, dz * d_inv)


# --------------------------------------------------------------------------- update


def _safe_norm3(x):
    """`observer._safe_norm` of a 3-vector of arrays."""
    squared = _dot3(x, x)
    positive = squared > obs._EPS**2
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def _safe_normalize3(x):
    norm = _safe_norm3(x)
    positive = norm > 0
    factor = jnp.where(positive, 1.0 / jnp.where(positive, norm, 1.0), 0.0)
    return tuple(c * factor for c in x)


def _safe_mean(values, present):
    """`observer._safe_mean` over a list of (B,) values (or 3-tuples of them)."""
    weights = [
        m.astype(values[0][0].dtype if isinstance(values[0], tuple) else values[0].dtype)
        for m in present
    ]
    count = weights[0]
    for w in weights[1:]:
        count = count + w
    count = jnp.maximum(count, 1.0)
    if isinstance(values[0], tuple):
        sums = []
        for k in range(3):
            total = jnp.where(weights[0] > 0, values[0][k], 0.0)
            for w, value in zip(weights[1:], values[1:], strict=True):
                total = total + jnp.where(w > 0, value[k], 0.0)
            sums.append(total / count)
        return tuple(sums)
    total = jnp.where(weights[0] > 0, values[0], 0.0)
    for w, value in zip(weights[1:], values[1:], strict=True):
        total = total + jnp.where(w > 0, value, 0.0)
    return total / count


# The first three present rays of u(ii) (order ii, ii-1, ii-n, ii-1-n) are one of four
# triples; with fewer than three present the normal is not used (r_update is masked).
_TRIPLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))


def _plane_cross(points, present):
    """The cross product (p2 - p1) x (p3 - p1) of `observer._plane_normal` (before the
    normalisation), p1, p2, p3 the first three present points: the cross product of each
    triple, selected by the presence pattern (the selection is exact)."""

    def cross(a, b, c):
        return _cross(
            tuple(x - y for x, y in zip(points[b], points[a], strict=True)),
            tuple(x - y for x, y in zip(points[c], points[a], strict=True)),
        )

    p0, p1, p2, p3 = present
    chosen = cross(*_TRIPLES[0])
    for triple, selected in zip(
        _TRIPLES[1:],
        (p0 & p1 & ~p2 & p3, p0 & ~p1 & p2 & p3, ~p0 & p1 & p2 & p3),
        strict=True,
    ):
        candidate = cross(*triple)
        chosen = tuple(jnp.where(selected, x, y) for x, y in zip(candidate, chosen, strict=True))
    return chosen


def _update_vectors(size, origins, directions, measured_in, in_view, predicted, config):
    """The update vectors (r_update (3), p_update (3), s_update) of `observer.update`
    (the exact rule) for the lanes; origins, directions (4, 3, B), measured_in, in_view,
    predicted (4, B)."""
    dtype = size.dtype
    o = [tuple(origins[i, k] for k in range(3)) for i in range(4)]
    d = [tuple(directions[i, k] for k in range(3)) for i in range(4)]
    measured_present = [jnp.isfinite(measured_in[i]) for i in range(4)]
    predicted_present = [jnp.isfinite(predicted[i]) for i in range(4)]
    measured = [jnp.where(measured_present[i], measured_in[i], 0.0) for i in range(4)]
    prediction = [jnp.where(predicted_present[i], predicted[i], 0.0) for i in range(4)]
    measured_points = [tuple(o[i][k] + d[i][k] * measured[i] for k in range(3)) for i in range(4)]
    predicted_points = [
        tuple(o[i][k] + d[i][k] * prediction[i] for k in range(3)) for i in range(4)
    ]

    def count(present):
        total = present[0].astype(jnp.int32)
        for p in present[1:]:
            total = total + p.astype(jnp.int32)
        return total

    n_measured = count(measured_present)
    n_predicted = count(predicted_present)

    # Orientation, eq. 4.25-4.28.
    # The planes feed every update vector: stored once (`_store`).
    crosses = _store(
        *_plane_cross(predicted_points, predicted_present),
        *_plane_cross(measured_points, measured_present),
    )
    normal_predicted = _safe_normalize3(crosses[:3])
    normal_measured = _safe_normalize3(crosses[3:])
    cosine = _dot3(normal_predicted, normal_measured)
    normal_measured = tuple(jnp.where(cosine < 0, -c, c) for c in normal_measured)
    axis = _cross(normal_predicted, normal_measured)
    psi = jnp.arctan2(_safe_norm3(axis), jnp.abs(cosine))
    if config.quarter_pi_rule:
        sign = jnp.where(psi <= jnp.pi / 4, 1.0, -1.0).astype(dtype)
        axis = tuple(sign * c for c in axis)
    orientation_ok = (n_measured >= 3) & (n_predicted >= 3)
    r_update = tuple(jnp.where(orientation_ok, c, 0.0) for c in axis)

    # Position, eq. 4.32-4.33.
    mean_measured_point = _safe_mean(measured_points, measured_present)
    mean_predicted_point = _safe_mean(predicted_points, predicted_present)
    mean_range = _safe_mean(measured + prediction, measured_present + predicted_present)
    sensor = o[0]
    p1 = tuple(sensor[k] + mean_range * d[0][k] for k in range(3))
    p2 = tuple(sensor[k] + mean_range * d[1][k] for k in range(3))
    p3 = tuple(sensor[k] + mean_range * d[3][k] for k in range(3))

    def difference(a, b):
        return tuple(x - y for x, y in zip(a, b, strict=True))

    spacing = (
        _safe_norm3(difference(p1, sensor)),
        _safe_norm3(difference(p2, p1)),
        _safe_norm3(difference(p3, p2)),
    )
    scale = []
    for value in spacing:
        nonzero = value > 1e-9
        scale.append(jnp.where(nonzero, 1.0 / jnp.where(nonzero, value, 1.0), 0.0))
    position_ok = (n_measured >= 1) & (n_predicted >= 1) & in_view[0] & in_view[1] & in_view[3]
    p_update = tuple(
        jnp.where(position_ok, scale[k] * (mean_measured_point[k] - mean_predicted_point[k]), 0.0)
        for k in range(3)
    )

    # Size, eq. 4.37-4.39.
    same_pattern = measured_present[0] == predicted_present[0]
    for i in range(1, 4):
        same_pattern = same_pattern & (measured_present[i] == predicted_present[i])
    mean_measured_range = _safe_mean(measured, measured_present)
    mean_predicted_range = _safe_mean(prediction, predicted_present)
    sign_37, sign_38 = config.size_signs
    size_update = jnp.where(
        same_pattern,
        sign_38 * (mean_measured_range - mean_predicted_range),
        sign_37 * _dot3(p_update, d[0]),
    )
    size_ok = (n_measured >= 1) & (n_predicted >= 1)
    size_update = jnp.where(size_ok, size_update, 0.0)

    r_update, p_update, size_update = _split(_store(*r_update, *p_update, size_update), (3, 3, 1))
    return r_update, p_update, size_update[0]


def _correct(
    rotation, position, twist, wrench, size, r_update, p_update, size_update, config, gains
):
    """`observer._correct` for the lanes."""
    new_rotation = _matmul3(_so3_exp(tuple(gains.R * c for c in r_update)), rotation)
    new_position = tuple(p + gains.p * u for p, u in zip(position, p_update, strict=True))
    r_body = _rotate_transposed(rotation, r_update)
    p_body = _rotate_transposed(rotation, p_update)
    new_twist = tuple(
        t + u
        for t, u in zip(
            twist,
            (*(gains.omega * c for c in r_body), *(gains.v * c for c in p_body)),
            strict=True,
        )
    )
    new_wrench = tuple(
        w + u
        for w, u in zip(
            wrench,
            (*(gains.alpha * c for c in r_body), *(gains.a * c for c in p_body)),
            strict=True,
        )
    )
    new_size = size + gains.s * size_update
    if config.min_size is not None:
        new_size = jnp.maximum(new_size, config.min_size)
    return new_rotation, new_position, new_twist, new_wrench, new_size


# --------------------------------------------------------------------------- errors


def _combine(coefficients, values):
    """sum_k c_k values_k for concrete c, in order, exact zeros dropped, +-1 as signs."""
    total = _Z
    for c, value in zip(coefficients, values, strict=True):
        if c == 0:
            continue
        if c == 1:
            total = _add(total, value)
        elif c == -1:
            total = _sub(total, value)
        else:
            total = _add(total, np.asarray(c, coefficients.dtype)[()] * value)
    return _dense(total, values[0])


def _group_best(terms):
    """cos and squared 2 sin of each group element g (from its trace and vee terms), the
    largest cos and, among the elements that reach it, the smallest squared sine."""
    G = len(terms) // 4
    cos = [0.5 * (terms[g] - 1.0) for g in range(G)]
    squared = [
        terms[G + g] * terms[G + g]
        + terms[2 * G + g] * terms[2 * G + g]
        + terms[3 * G + g] * terms[3 * G + g]
        for g in range(G)
    ]
    # Unrolled max / min over the group: a reduction whose operand holds another
    # reduction (the max inside the min's mask) is re-evaluated per element by XLA:CPU.
    best_cos = cos[0]
    for value in cos[1:]:
        best_cos = jnp.maximum(best_cos, value)
    # min over g of 0.5 sqrt(sq_g) is 0.5 sqrt(min sq_g) (sqrt is monotonic).
    best_sq = jnp.where(cos[0] == best_cos, squared[0], jnp.inf)
    for value, sq in zip(cos[1:], squared[1:], strict=True):
        best_sq = jnp.minimum(best_sq, jnp.where(value == best_cos, sq, jnp.inf))
    return cos, squared, best_cos, best_sq


def _half_sqrt(squared):
    positive = squared > 0
    return 0.5 * jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


@jax.custom_jvp
def _group_angle(*terms):
    """`metrics.orientation_error` from the (trace, vee_x, vee_y, vee_z) terms of each group
    element (4G arrays, in that order by kind): atan2 of the nearest element's sine and
    cosine."""
    _, _, best_cos, best_sq = _group_best(terms)
    return jnp.arctan2(_half_sqrt(best_sq), best_cos)


@_group_angle.defjvp
def _group_angle_jvp(primals, tangents):
    # The derivative of the nearest element's angle (the min / max chains pass the
    # gradient to it), written without the chains: differentiating through them
    # made the backward pass of the observer take minutes to compile.
    terms, dterms = primals, tangents
    G = len(terms) // 4
    cos, squared, best_cos, best_sq = _group_best(terms)
    best_cos, best_sq = _store(best_cos, best_sq)
    angle = jnp.arctan2(_half_sqrt(best_sq), best_cos)
    # The nearest element (the first to reach both) and the derivative of the angle with
    # respect to its terms, stored: the tangent reads them for every term.
    index = jnp.full(best_cos.shape, -1.0, best_cos.dtype)
    for g in reversed(range(G)):
        reached = (cos[g] == best_cos) & (squared[g] == best_sq)
        index = jnp.where(reached, jnp.asarray(g, best_cos.dtype), index)
    chosen = [index == g for g in range(G)]

    def pick(values):
        # A flat sum (exactly one term is nonzero), not a chain of selects: its transpose
        # is one select per element.
        total = jnp.where(chosen[0], values[0], 0.0)
        for c, v in zip(chosen[1:], values[1:], strict=True):
            total = total + jnp.where(c, v, 0.0)
        return total

    v = [pick(terms[k * G : (k + 1) * G]) for k in (1, 2, 3)]
    # angle = atan2(sin, cos), cos = (trace - 1) / 2, sin = |v| / 2.
    sin = _half_sqrt(best_sq)
    radius = best_cos * best_cos + sin * sin
    nonzero = radius > 0
    inverse = jnp.where(nonzero, 1 / jnp.where(nonzero, radius, 1), 0)
    positive = sin > 0
    along = jnp.where(positive, best_cos * inverse / jnp.where(positive, 4 * sin, 1), 0)
    index, *coefficients = _store(index, -0.5 * sin * inverse, *(along * c for c in v))
    chosen = [index == g for g in range(G)]
    dangle = coefficients[0] * pick(dterms[:G])
    for k in (1, 2, 3):
        dangle = dangle + coefficients[k] * pick(dterms[k * G : (k + 1) * G])
    return angle, dangle


class _Metric:
    """`simulate._errors` for the lanes: orientation modulo the symmetry group (one
    (4G, 9) @ (9, B) product, `metrics._symmetry_coefficients`), position, relative size."""

    def __init__(self, scenario, dtype):
        symmetry = scenario.symmetry
        self.n_group = int(symmetry.shape[0])
        self.concrete = not isinstance(symmetry, jax.core.Tracer)
        if self.concrete:
            with jax.ensure_compile_time_eval():
                group = jnp.asarray(np.asarray(symmetry), dtype=dtype)
                coefficients = np.asarray(metrics._symmetry_coefficients(group))
        else:
            coefficients = metrics._symmetry_coefficients(jnp.asarray(symmetry, dtype=dtype))
        self.coefficients = coefficients.reshape(9, -1).T  # (4G, 9)
        self.true_size = scenario.true_size

    def __call__(self, rotation, position, size, truth):
        """rotation (9), position (3): terms of (B,) arrays; truth (12, B): the true
        rotation entries row-major, then the position."""
        true_rotation = [truth[k] for k in range(9)]
        rel = _matmul3(
            tuple(true_rotation[3 * j + i] for i in range(3) for j in range(3)), rotation
        )
        # Its cotangent is stored in the backward pass (else recomputed into every
        # consumer: minutes of compilation).
        rel = _store_cotangents(*rel)
        if self.concrete:
            # Each term is a signed sum of a few entries of rel (a signed permutation
            # group): unrolled, zero coefficients dropped. (XLA rewrites a product with a
            # constant matrix into elementwise code that recomputes rel for every term.)
            terms = [_combine(row, rel) for row in self.coefficients]
        else:
            matrix = jnp.matmul(self.coefficients, jnp.stack(rel))  # (4G, B)
            terms = [matrix[k] for k in range(matrix.shape[0])]
        orientation = _group_angle(*terms)
        difference = [position[k] - truth[9 + k] for k in range(3)]
        squared = difference[0] * difference[0] + difference[1] * difference[1]
        squared = squared + difference[2] * difference[2]
        positive = squared > 0
        distance = jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)
        return orientation, distance, metrics.size_error(size, self.true_size)


# --------------------------------------------------------------------------- the run


def batch_inputs(
    scenario: simulate.Scenario,
    truth: simulate.GroundTruth,
    measured,
    is_target,
    max_updates: int,
) -> tuple[obs.UpdateInputs, Int[Array, " B"]]:
    """The (B, K) `UpdateInputs` and the (B,) update counts of a batch of measured ranges
    and target flags (B, n), exactly as `simulate._observe` gathers them per member."""

    def one(member_measured, member_is_target):
        count = jnp.sum(member_is_target)
        (update_steps,) = jnp.nonzero(member_is_target, size=max_updates, fill_value=0)
        active = jnp.arange(max_updates) < count
        inputs = obs.gather_inputs(
            update_steps.astype(jnp.int32),
            active,
            truth.origins,
            truth.directions,
            member_measured,
            member_is_target,
            truth.in_view,
            scenario.observer.n_scans,
        )
        return inputs, count

    return jax.vmap(one)(measured, is_target)


def observe_summary(
    scenario: simulate.Scenario,
    gains: obs.Gains,
    truth: simulate.GroundTruth,
    inputs: obs.UpdateInputs,
    count,
    initial_errors: simulate.InitialError,
    *,
    batched_gains: bool = False,
) -> simulate.Summary:
    """The summary of `observe` (the same arguments); see there."""
    summary, _ = observe(
        scenario, gains, truth, inputs, count, initial_errors, batched_gains=batched_gains
    )
    return summary


def observe(
    scenario: simulate.Scenario,
    gains: obs.Gains,
    truth: simulate.GroundTruth,
    inputs: obs.UpdateInputs,
    count,
    initial_errors: simulate.InitialError,
    *,
    batched_gains: bool = False,
) -> tuple[simulate.Summary, obs.ObserverState]:
    """The summary and final state of the thesis observer for a batch of B members,
    batch-last.

    Arguments:
        scenario: the common Scenario (its observer config must pass `supports`).
        gains: `observer.Gains` of scalars, or of (B,) leaves with `batched_gains`.
        truth: the shared `simulate.GroundTruth`.
        inputs: `observer.UpdateInputs` with leading axes (B, K) (`batch_inputs`, or
            `jax.vmap` of `observer.gather_inputs`), window None.
        count: (B,) the number of active updates of each member.
        initial_errors: `simulate.InitialError` with leading axis B.
    Returns:
        (`simulate.Summary`, `observer.ObserverState`) with leading axis B: what
        `simulate._observe_batch(..., save="summary")` returns for the same members as
        `SimResult.summary` and `SimResult.final` (the state after the last update, at
        its own step). The formulas and their order of
        evaluation are those of the vmap path, but XLA rounds the two programs differently
        in the last bit (sums it evaluates as dots or reductions there, fused
        multiply-adds). In float64 that stays at rounding level (1 s runs of 1024 members:
        final errors within 4e-13 deg and 2e-14 relative size). In float32 most members
        agree to ~1e-4 deg, but a trajectory that is sensitive to rounding can end up
        apart (a few members in a thousand, up to degrees): the vmap path differs from
        itself by as much between batch sizes (B = 1 against B = 1024) for such members.

    Pure and jit-able (`max_updates` = K and B are the static shapes of `inputs`), and
    differentiable with respect to the gains in reverse mode.
    """
    # Checked first: an unsupported configuration is refused before any work.
    _check_supported(scenario.observer, inputs)
    carry = initial_carry(scenario, truth.target_pose[0], initial_errors)
    table = _pose_table(truth.target_pose)
    carry = run_updates(scenario, gains, carry, inputs, table, 0, batched_gains=batched_gains)
    max_updates = inputs.step.shape[1]
    return finish(
        scenario,
        carry,
        initial_errors,
        truth.target_pose[scenario.n_steps - 1],
        count,
        count > max_updates,
    )


def _check_supported(config: obs.ObserverConfig, inputs: obs.UpdateInputs) -> None:
    if not supports(config):
        raise ValueError(
            "lanes.observe_summary supports variant 'thesis', predictions 'current', "
            "window_size 0 and no relaxation_temperature; got variant "
            f"{config.variant!r}, predictions {config.predictions!r}, window_size "
            f"{config.window_size!r}, relaxation_temperature {config.relaxation_temperature!r}"
        )
    if inputs.window is not None:
        raise ValueError("lanes.observe_summary: inputs.window must be None")


def _pose_table(poses: Float[Array, "m 4 4"]) -> Float[Array, "12 m"]:
    """True poses (m, 4, 4) as the (12, m) table the scan body reads: the rotation entries
    row-major, then the position."""
    m = poses.shape[0]
    return jnp.concatenate([poses[:, :3, :3].reshape(m, 9), poses[:, :3, 3]], axis=1).T


def _initial(scenario, error, true_pose0):
    """One member's initial estimate, size and errors (the vmap path's own functions)."""
    member = _with_initial_error(scenario, error)
    estimate0, size0 = simulate.initial_estimate(member)
    size0 = jnp.asarray(size0, dtype=estimate0.S.dtype)
    errors0 = simulate._errors_at(scenario, true_pose0, estimate0.S, size0)
    return estimate0, size0, errors0


def initial_carry(scenario: simulate.Scenario, true_pose0: Float[Array, "4 4"], initial_errors):
    """The scan's carry before the first update, for a batch of B members.

    Arguments:
        scenario: the common Scenario.
        true_pose0: (4, 4) the target's true pose at step 0.
        initial_errors: `simulate.InitialError` with leading axis B.
    Returns:
        (state, accumulator): the estimate as (B,) rows (9 rotation entries row-major, 3
        position, 6 twist, 6 wrench), size (B,) and step (B,) int32; the accumulator
        `simulate._Accumulator` with (B,) leaves.
    """
    estimate0, size0, errors0 = jax.vmap(lambda e: _initial(scenario, e, true_pose0))(
        initial_errors
    )
    batch = size0.shape[0]
    dtype = estimate0.S.dtype
    S0 = estimate0.S
    state0 = (
        tuple(S0[:, i, j] for i in range(3) for j in range(3)),
        tuple(S0[:, i, 3] for i in range(3)),
        tuple(estimate0.T[:, k] for k in range(6)),
        tuple(estimate0.W[:, k] for k in range(6)),
        size0,
        jnp.zeros((batch,), jnp.int32),
    )
    zeros = jax.tree.map(jnp.zeros_like, errors0)
    acc0 = simulate._Accumulator(
        time=jnp.zeros((batch,), dtype),
        errors=errors0,
        band=jax.tree.map(lambda e: 0.05 * jnp.abs(e), errors0),
        integral=zeros,
        settled_since=zeros,
        outside=jax.tree.map(lambda e: jnp.zeros(e.shape, bool), errors0),
    )
    return state0, acc0


def run_updates(
    scenario: simulate.Scenario,
    gains: obs.Gains,
    carry,
    inputs: obs.UpdateInputs,
    pose_table: Float[Array, "12 m"],
    table_first_step,
    *,
    batched_gains: bool = False,
):
    """The update scan over K slots of (B, K) `inputs`, from `carry` (`initial_carry`, or
    the carry a previous call returned: a run can be cut into time segments).

    Arguments:
        pose_table: (12, m) the true poses (`_pose_table`) at global steps
            table_first_step ... table_first_step + m - 1; an update at step ii reads the
            entries at min(ii, n - 1) and min(ii + 1, n - 1), which must lie in the table.
        table_first_step: int32 scalar (may be traced).
    Returns:
        the carry after the last active slot.
    """
    config = scenario.observer
    _check_supported(config, inputs)
    dt = scenario.scanner.dt
    n = scenario.n_steps
    state0, acc0 = carry
    batch = state0[4].shape[0]
    dtype = state0[4].dtype
    gains = jax.tree.map(lambda gain: jnp.asarray(gain, dtype), gains)
    if batched_gains:
        gains = jax.tree.map(lambda gain: jnp.reshape(gain, (batch,)), gains)

    # Batch-last inputs, transposed once.
    xs = (
        inputs.step.T,
        inputs.active.T,
        jnp.transpose(inputs.origins, (1, 2, 3, 0)),
        jnp.transpose(inputs.directions, (1, 2, 3, 0)),
        jnp.transpose(inputs.measured, (1, 2, 0)),
        jnp.transpose(inputs.in_view, (1, 2, 0)),
    )
    table = pose_table
    last_entry = table.shape[1] - 1

    def true_pose(step):
        return table[:, jnp.clip(jnp.clip(step, 0, n - 1) - table_first_step, 0, last_entry)]

    target = _Target(config.target)
    eps, min_range = raycast_lib._resolve_tolerances(dtype, None, None)
    metric = _Metric(scenario, dtype)
    bias_model = config.bias_model

    def body(carry, x):
        state, acc = carry
        rotation, position, twist, wrench, size, step = state
        # Stored: a slice of the scan's inputs (a dynamic slice) fused into a computation
        # stops XLA:CPU from vectorising it (the ray cast ran 2x slower).
        u_step, active, origins, directions, measured, in_view = _store(*x)
        # obs.estimate: X[ii] from X[state.step].
        gap = (u_step - step).astype(dtype)
        rotation1, position1, twist1, wrench1 = _store_state(
            *_propagate(rotation, position, twist, wrench, gap, dt)
        )
        # obs.predict_hits against X[ii].
        ray = _body_rays(rotation1, position1, origins, directions)
        if target.box_half is not None and _BOX_SLAB:
            predicted, incidence = _cast_box(
                ray, target.box_half, size, eps, min_range, bias_model is not None
            )
        else:
            predicted, incidence = _cast(
                ray, target.frames(size), eps, min_range, bias_model is not None
            )
        if bias_model is not None:
            measured = obs.compensate_bias(measured, incidence, bias_model)
        rotation2, position2, twist2, wrench2 = _store_state(
            *_propagate(rotation1, position1, twist1, wrench1, jnp.asarray(1, dtype), dt)
        )
        vectors = _update_vectors(size, origins, directions, measured, in_view, predicted, config)
        new = _correct(rotation2, position2, twist2, wrench2, size, *vectors, config, gains)
        new_state = jax.tree.map(lambda a, b: jnp.where(active, a, b), (*new, u_step + 1), state)
        before = metric(rotation1, position1, size, true_pose(u_step))
        after = metric(new_state[0], new_state[1], new_state[4], true_pose(new_state[5]))
        # Stored once: the accumulator reads each error several times.
        samples = _store(*before, *after)
        sampled = simulate._accumulate(acc, u_step * dt, _errors(samples[:3]))
        sampled = simulate._accumulate(sampled, new_state[5] * dt, _errors(samples[3:]))
        acc = jax.tree.map(lambda a, b: jnp.where(active, a, b), sampled, acc)
        return (new_state, acc), None

    (state, acc), _ = jax.lax.scan(jax.checkpoint(body), (state0, acc0), xs)
    return state, acc


def finish(
    scenario: simulate.Scenario,
    carry,
    initial_errors,
    final_true_pose: Float[Array, "4 4"],
    count,
    overflow,
) -> tuple[simulate.Summary, obs.ObserverState]:
    """The summary and final state of a run from the carry after its last update.

    Arguments:
        carry: `run_updates`' carry after the run's last update.
        initial_errors: the `simulate.InitialError` (leading axis B) the run started from.
        final_true_pose: (4, 4) the target's true pose at the last step, n - 1.
        count: (B,) the number of updates; overflow: (B,) whether some were dropped.
    """
    config = scenario.observer
    dt = scenario.scanner.dt
    n = scenario.n_steps
    state, acc = carry
    rotation, position, twist, wrench, size, step = state
    batch = size.shape[0]
    dtype = size.dtype
    # The run ends at its last step, n - 1 (the vmap path's own functions, per member).
    S = lie.make_pose(
        jnp.stack(rotation, axis=-1).reshape(batch, 3, 3), jnp.stack(position, axis=-1)
    )
    final_state = RigidState(S=S, T=jnp.stack(twist, axis=-1), W=jnp.stack(wrench, axis=-1))

    def at_end(state, size, step):
        end = obs.propagate(state, jnp.maximum(step, n - 1) - step, dt)
        return simulate._errors_at(scenario, final_true_pose, end.S, size)

    final_errors = jax.vmap(at_end)(final_state, size, step)
    acc = simulate._accumulate(acc, jnp.asarray((n - 1) * dt, dtype), final_errors)
    duration = max(n - 1, 1) * dt

    # The final ObserverState as the vmap path's: with predictions "current" the history
    # slots keep the initial estimate (`observer.init_state`).
    def final_of(error, estimate, size, step):
        member = _with_initial_error(scenario, error)
        estimate0, size0 = simulate.initial_estimate(member)
        size0 = jnp.asarray(size0, dtype=dtype)
        state = obs.init_state(estimate0, size0, config)
        return eqx.tree_at(lambda s: (s.estimate, s.size, s.step), state, (estimate, size, step))

    final = jax.vmap(final_of)(initial_errors, final_state, size, step)
    summary = simulate.Summary(
        final_orientation_error=final_errors.orientation,
        final_position_error=final_errors.position,
        final_size_error=final_errors.size,
        mean_orientation_error=acc.integral.orientation / duration,
        mean_position_error=acc.integral.position / duration,
        mean_size_error=acc.integral.size / duration,
        settling_orientation=jnp.where(
            acc.outside.orientation, jnp.inf, acc.settled_since.orientation
        ),
        settling_position=jnp.where(acc.outside.position, jnp.inf, acc.settled_since.position),
        settling_size=jnp.where(acc.outside.size, jnp.inf, acc.settled_since.size),
        n_updates=count,
        update_overflow=overflow,
    )
    return summary, final


def _errors(rows):
    orientation, position, size = rows
    return simulate._Errors(orientation=orientation, position=position, size=size)


def _with_initial_error(scenario, error):
    return eqx.tree_at(lambda s: s.initial_error, scenario, error)
