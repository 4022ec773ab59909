"""The thesis observer's batch run with the batch axis last ("lanes").

`simulate.simulate_batch` runs a batch of scenarios (noise keys, initial errors, gains) by
`jax.vmap` of the observer's scan: every op then works on (B, 4, 12, 3)-like arrays whose
minor axes are 3 to 12 wide, which XLA:CPU vectorises badly. `observe_summary` runs the same
observer on the same gathered inputs with the batch axis last: every small axis (xyz, the
3x3 entries, the 12 triangles of the target, the 24 cube symmetries, the 4 rays of u(ii)
outside the ray cast) is unrolled in Python into separate (B,) arrays, and the ray cast runs
on (4, B) arrays, so each op is an elementwise op over the lanes that XLA fuses and
vectorises. It returns the `Summary` that the vmap path (`engine.run_member` vmapped,
save="summary") returns: the same formulas, evaluated in the same order (see
`observe_summary` for what can still differ).

Layout of the scan over the K update slots:

- carry: the estimate as (B,) rows (9 rotation entries row-major, 3 position, 6 twist, 6
  wrench), size (B,), step (B,) int32; the accumulator `summary.Accumulator` with (B,)
  leaves (the vmap path's own `summary.accumulate` updates it);
- xs: the (B, K) `UpdateInputs` transposed once to (K, ..., B); the true pose is read in the
  body from a (12, n) table at each lane's step.

What XLA:CPU needs to make this fast (measured; see `store`): a value read by several
outputs is stored once (`store`: XLA:CPU has no multi-output fusion and otherwise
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

from jaxscan import atan, lie, thesis
from jaxscan import observer as obs
from jaxscan import raycast as raycast_lib
from jaxscan.engine import gather_updates
from jaxscan.kinematics import RigidState
from jaxscan.lanes_metric import Metric
from jaxscan.lanes_terms import (
    ZERO,
    cross,
    dense,
    dot3,
    is_zero,
    matmul3,
    mul,
    propagate,
    rotate_transposed,
    so3_exp,
    split,
    store,
    store_state,
    sub,
)
from jaxscan.scenario import GroundTruth, InitialError, Scenario, initial_estimate
from jaxscan.summary import (
    Errors,
    Summary,
    accumulate,
    errors_at,
    start_accumulator,
    summarize,
)

__all__ = [
    "Constant",
    "batch_inputs",
    "constants",
    "finish",
    "initial_carry",
    "observe",
    "observe_summary",
    "pose_table",
    "run_updates",
    "supports",
    "with_constants",
]


def supports(config: obs.ObserverConfig) -> bool:
    """Whether `observe_summary` implements this observer configuration."""
    return (
        config.variant == "thesis"
        and config.predictions == "current"
        and config.window_size == 0
        and config.relaxation_temperature is None
    )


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
                return ZERO if x == 0 else np.asarray(x, v.dtype)[()]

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
            scaled = [[mul(size, c) for c in corner] for corner in self.corners[i]]
            v0 = tuple(scaled[0])
            e1 = tuple(
                ZERO if self.same[i][1][k] else sub(scaled[1][k], scaled[0][k]) for k in range(3)
            )
            e2 = tuple(
                ZERO if self.same[i][2][k] else sub(scaled[2][k], scaled[0][k]) for k in range(3)
            )
            n = cross(e1, e2)
            n_sq = dot3(n, n)
            if is_zero(n_sq):
                n_len, n_hat = ZERO, (ZERO, ZERO, ZERO)
            else:
                nonzero = n_sq > 0
                n_len = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, n_sq, 1)), 0)
                denominator = jnp.where(nonzero, n_len, 1)
                n_hat = tuple(ZERO if is_zero(c) else c / denominator for c in n)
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
        if is_zero(n_len):  # a degenerate triangle: |delta| > 0 never holds
            continue
        threshold = eps * n_len
        a = (sub(ox, v0[0]), sub(oy, v0[1]), sub(oz, v0[2]))
        p = cross(d, e2)
        det = dense(dot3(e1, p), ox)
        u_num = dense(dot3(a, p), ox)
        q = cross(a, e1)
        v_num = dense(dot3(d, q), ox)
        s_num = dense(dot3(e2, q), ox)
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
        return store(ranges)[0], None
    # `raycast._finish`: the incidence at the selected triangle's normal.
    normal = []
    for k in range(3):
        component = dense(frames[0][4][k], ox)
        for t in range(1, len(frames)):
            component = jnp.where(best_idx == t, frames[t][4][k], component)
        normal.append(component)
    nx, ny, nz = normal
    cos = dx * nx + dy * ny + dz * nz
    cx, cy, cz = dy * nz - dz * ny, dz * nx - dx * nz, dx * ny - dy * nx
    sin_sq = cx * cx + cy * cy + cz * cz
    sin = jnp.where(sin_sq > 0, jnp.sqrt(jnp.where(sin_sq > 0, sin_sq, 1)), 0)
    incidence = atan.angle(sin, jnp.abs(cos))
    return store(ranges, jnp.where(hit, incidence, nan))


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
        return store(ranges)[0], None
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
    incidence = atan.angle(sin, jnp.abs(cos))
    return store(ranges, jnp.where(from_outside | from_inside, incidence, nan))


def _body_rays(rotation, position, origins, directions):
    """The 4 rays of every lane moved into {B} of the estimate (`observer.predict_hits`),
    directions normalised (`raycast._unit_rays`): (ox, oy, oz, dx, dy, dz), each (4, B).
    origins, directions: (4, 3, B)."""
    relative = tuple(origins[:, k] - position[k] for k in range(3))
    origins_body = rotate_transposed(rotation, relative)
    directions_body = rotate_transposed(rotation, tuple(directions[:, k] for k in range(3)))
    # raycast._unit_rays.
    dx, dy, dz = directions_body
    d_sq = dx * dx + dy * dy + dz * dz
    d_inv = jnp.where(d_sq > 0, jax.lax.rsqrt(jnp.where(d_sq > 0, d_sq, 1)), 0)
    return (*origins_body, dx * d_inv, dy * d_inv, dz * d_inv)


# --------------------------------------------------------------------------- update


def _safe_norm3(x):
    """`thesis._safe_norm` of a 3-vector of arrays."""
    squared = dot3(x, x)
    positive = squared > thesis.EPS**2
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def _safe_normalize3(x):
    norm = _safe_norm3(x)
    positive = norm > 0
    factor = jnp.where(positive, 1.0 / jnp.where(positive, norm, 1.0), 0.0)
    return tuple(c * factor for c in x)


def _safe_mean(values, present):
    """`thesis._safe_mean` over a list of (B,) values (or 3-tuples of them)."""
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
    """The cross product (p2 - p1) x (p3 - p1) of `thesis._plane_normal` (before the
    normalisation), p1, p2, p3 the first three present points: the cross product of each
    triple, selected by the presence pattern (the selection is exact)."""

    def triple_cross(a, b, c):
        return cross(
            tuple(x - y for x, y in zip(points[b], points[a], strict=True)),
            tuple(x - y for x, y in zip(points[c], points[a], strict=True)),
        )

    p0, p1, p2, p3 = present
    chosen = triple_cross(*_TRIPLES[0])
    for triple, selected in zip(
        _TRIPLES[1:],
        (p0 & p1 & ~p2 & p3, p0 & ~p1 & p2 & p3, ~p0 & p1 & p2 & p3),
        strict=True,
    ):
        candidate = triple_cross(*triple)
        chosen = tuple(jnp.where(selected, x, y) for x, y in zip(candidate, chosen, strict=True))
    return chosen


def _update_vectors(size, origins, directions, measured_in, in_view, predicted, config):
    """The update vectors (r_update (3), p_update (3), s_update) of `thesis.update_state`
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
    # The planes feed every update vector: stored once (`store`).
    crosses = store(
        *_plane_cross(predicted_points, predicted_present),
        *_plane_cross(measured_points, measured_present),
    )
    normal_predicted = _safe_normalize3(crosses[:3])
    normal_measured = _safe_normalize3(crosses[3:])
    cosine = dot3(normal_predicted, normal_measured)
    normal_measured = tuple(jnp.where(cosine < 0, -c, c) for c in normal_measured)
    axis = cross(normal_predicted, normal_measured)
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
        sign_37 * dot3(p_update, d[0]),
    )
    size_ok = (n_measured >= 1) & (n_predicted >= 1)
    size_update = jnp.where(size_ok, size_update, 0.0)

    r_update, p_update, size_update = split(store(*r_update, *p_update, size_update), (3, 3, 1))
    return r_update, p_update, size_update[0]


def _correct(
    rotation, position, twist, wrench, size, r_update, p_update, size_update, config, gains
):
    """`thesis._correct` for the lanes."""
    new_rotation = matmul3(so3_exp(tuple(gains.R * c for c in r_update)), rotation)
    new_position = tuple(p + gains.p * u for p, u in zip(position, p_update, strict=True))
    r_body = rotate_transposed(rotation, r_update)
    p_body = rotate_transposed(rotation, p_update)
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


# --------------------------------------------------------------------------- constants


class Constant:
    """A concrete array passed to `jit` as a static argument, hashed and compared by value,
    so that the traced function sees a constant: this module bakes a concrete target mesh and
    symmetry group into its code (zero terms dropped), which a traced one cannot be."""

    def __init__(self, array):
        self.array = np.asarray(array)
        self._key = (self.array.dtype.str, self.array.shape, self.array.tobytes())

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, Constant) and self._key == other._key


def constants(scenario):
    """The observer's target mesh (vertices (V, 3), triangles (T, 3)) and the symmetry group
    (G, 3, 3) of `scenario`, concrete arrays, as `Constant`s: pass them to a jitted function
    as a static argument and put them back with `with_constants` inside it."""
    target = scenario.observer.target
    return tuple(Constant(x) for x in (target.vertices, target.triangles, scenario.symmetry))


def with_constants(scenario, constants):
    """The scenario with the observer's target mesh and symmetry group replaced by the
    concrete arrays of `constants` (`Constant`s: static arguments of the caller's jit)."""
    return eqx.tree_at(
        lambda s: (s.observer.target.vertices, s.observer.target.triangles, s.symmetry),
        scenario,
        tuple(constant.array for constant in constants),
    )


# --------------------------------------------------------------------------- the run


def batch_inputs(
    scenario: Scenario,
    truth: GroundTruth,
    measured,
    is_target,
    max_updates: int,
) -> tuple[obs.UpdateInputs, Int[Array, " B"]]:
    """The (B, K) `UpdateInputs` and the (B,) update counts of a batch of measured ranges
    and target flags (B, n), as `engine.run_member` gathers them per member
    (`engine.gather_updates`)."""

    def one(member_measured, member_is_target):
        _, _, count, inputs = gather_updates(
            truth, member_measured, member_is_target, max_updates, scenario.observer.n_scans
        )
        return inputs, count

    return jax.vmap(one)(measured, is_target)


def observe_summary(
    scenario: Scenario,
    gains: obs.Gains,
    truth: GroundTruth,
    inputs: obs.UpdateInputs,
    count,
    initial_errors: InitialError,
    *,
    batched_gains: bool = False,
) -> Summary:
    """The summary of `observe` (the same arguments); see there."""
    summary, _ = observe(
        scenario, gains, truth, inputs, count, initial_errors, batched_gains=batched_gains
    )
    return summary


def observe(
    scenario: Scenario,
    gains: obs.Gains,
    truth: GroundTruth,
    inputs: obs.UpdateInputs,
    count,
    initial_errors: InitialError,
    *,
    batched_gains: bool = False,
) -> tuple[Summary, obs.ObserverState]:
    """The summary and final state of the thesis observer for a batch of B members,
    batch-last.

    Arguments:
        scenario: the common Scenario (its observer config must pass `supports`).
        gains: `observer.Gains` of scalars, or of (B,) leaves with `batched_gains`.
        truth: the shared `GroundTruth`.
        inputs: `observer.UpdateInputs` with leading axes (B, K) (`batch_inputs`, or
            `jax.vmap` of `observer.gather_inputs`), window None.
        count: (B,) the number of active updates of each member.
        initial_errors: `InitialError` with leading axis B.
    Returns:
        (`Summary`, `observer.ObserverState`) with leading axis B: what
        the vmap path (`engine.run_member`, save="summary") returns for the same members as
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
    table = pose_table(truth.target_pose)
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


def pose_table(poses: Float[Array, "m 4 4"]) -> Float[Array, "12 m"]:
    """True poses (m, 4, 4) as the (12, m) table `run_updates` reads: the rotation entries
    row-major, then the position (m)."""
    m = poses.shape[0]
    return jnp.concatenate([poses[:, :3, :3].reshape(m, 9), poses[:, :3, 3]], axis=1).T


def _initial(scenario, error, true_pose0):
    """One member's initial estimate, size and errors (the vmap path's own functions)."""
    member = _with_initial_error(scenario, error)
    estimate0, size0 = initial_estimate(member)
    size0 = jnp.asarray(size0, dtype=estimate0.S.dtype)
    errors0 = errors_at(scenario, true_pose0, estimate0.S, size0)
    return estimate0, size0, errors0


def initial_carry(scenario: Scenario, true_pose0: Float[Array, "4 4"], initial_errors):
    """The scan's carry before the first update, for a batch of B members.

    Arguments:
        scenario: the common Scenario.
        true_pose0: (4, 4) the target's true pose at step 0.
        initial_errors: `InitialError` with leading axis B.
    Returns:
        (state, accumulator): the estimate as (B,) rows (9 rotation entries row-major, 3
        position, 6 twist, 6 wrench), size (B,) and step (B,) int32; the accumulator
        `summary.Accumulator` with (B,) leaves.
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
    acc0 = start_accumulator(errors0, jnp.zeros((batch,), dtype))
    return state0, acc0


def run_updates(
    scenario: Scenario,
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
        pose_table: (12, m) the true poses (`pose_table`) at global steps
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
    eps, min_range = raycast_lib.default_tolerances(dtype)
    metric = Metric(scenario, dtype)
    bias_model = config.bias_model

    def body(carry, x):
        state, acc = carry
        rotation, position, twist, wrench, size, step = state
        # Stored: a slice of the scan's inputs (a dynamic slice) fused into a computation
        # stops XLA:CPU from vectorising it (the ray cast ran 2x slower).
        u_step, active, origins, directions, measured, in_view = store(*x)
        # obs.estimate: X[ii] from X[state.step].
        gap = (u_step - step).astype(dtype)
        rotation1, position1, twist1, wrench1 = store_state(
            *propagate(rotation, position, twist, wrench, gap, dt)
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
        rotation2, position2, twist2, wrench2 = store_state(
            *propagate(rotation1, position1, twist1, wrench1, jnp.asarray(1, dtype), dt)
        )
        vectors = _update_vectors(size, origins, directions, measured, in_view, predicted, config)
        new = _correct(rotation2, position2, twist2, wrench2, size, *vectors, config, gains)
        new_state = jax.tree.map(lambda a, b: jnp.where(active, a, b), (*new, u_step + 1), state)
        before = metric(rotation1, position1, size, true_pose(u_step))
        after = metric(new_state[0], new_state[1], new_state[4], true_pose(new_state[5]))
        # Stored once: the accumulator reads each error several times.
        samples = store(*before, *after)
        sampled = accumulate(acc, u_step * dt, _errors(samples[:3]))
        sampled = accumulate(sampled, new_state[5] * dt, _errors(samples[3:]))
        acc = jax.tree.map(lambda a, b: jnp.where(active, a, b), sampled, acc)
        return (new_state, acc), None

    (state, acc), _ = jax.lax.scan(jax.checkpoint(body), (state0, acc0), xs)
    return state, acc


def finish(
    scenario: Scenario,
    carry,
    initial_errors,
    final_true_pose: Float[Array, "4 4"],
    count,
    overflow,
) -> tuple[Summary, obs.ObserverState]:
    """The summary and final state of a run from the carry after its last update.

    Arguments:
        carry: `run_updates`' carry after the run's last update.
        initial_errors: the `InitialError` (leading axis B) the run started from.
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
        return errors_at(scenario, final_true_pose, end.S, size)

    final_errors = jax.vmap(at_end)(final_state, size, step)
    acc = accumulate(acc, jnp.asarray((n - 1) * dt, dtype), final_errors)
    duration = max(n - 1, 1) * dt

    # The final ObserverState as the vmap path's: with predictions "current" the history
    # slots keep the initial estimate (`observer.init_state`).
    def final_of(error, estimate, size, step):
        member = _with_initial_error(scenario, error)
        estimate0, size0 = initial_estimate(member)
        size0 = jnp.asarray(size0, dtype=dtype)
        state = obs.init_state(estimate0, size0, config)
        return eqx.tree_at(lambda s: (s.estimate, s.size, s.step), state, (estimate, size, step))

    final = jax.vmap(final_of)(initial_errors, final_state, size, step)
    return summarize(acc, final_errors, duration, count, overflow), final


def _errors(rows):
    orientation, position, size = rows
    return Errors(orientation=orientation, position=position, size=size)


def _with_initial_error(scenario, error):
    return eqx.tree_at(lambda s: s.initial_error, scenario, error)
