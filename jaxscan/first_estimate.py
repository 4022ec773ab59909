"""A global first estimate of the target's pose and size from the points of one pan sweep:
what `jaxscan replay` starts the observer from (`initial = "auto"`).

A convex target shows at most three faces to a scanner (a cube: one, two or three), and each
visible face is seen whole. So, on the target points of the first sweep, in {F}:

1. **Planes.** RANSAC finds the plane with the most points within `threshold` (default 5 % of
   the nominal size), least squares refits it on the points within three robust standard
   deviations of it (the range noise's, 1-2 thresholds, set once), a plane within 20 deg of
   one found before is the same face (its points join), and the search goes on among the
   points left, for up to three planes of at least `min_fraction` of the points; a plane whose
   points are less than a fifth of the nominal size across (one scan line, a face seen
   edge-on) is set aside. Each normal is turned to face the sensor: a visible face's outward
   normal does.
2. **Orientation.** The fitted normals are matched to the mesh's faces (`faces.mesh_faces`):
   over every ordered tuple of distinct faces, the rotation that best maps the faces' normals
   onto the fitted ones (Kabsch) and its misfit; the best tuple wins. With one plane the
   rotation about its normal comes from the points' minimum-area rectangle, matched to the
   face polygon's, or, for a rectangular face whose points' scan lines are given and where the
   two disagree by over 3 deg, from the lines' end points (they trace the face's sides, which
   the pan never cuts; the rectangle follows such a cut). For a symmetric target (the cube)
   the tuples give the same rotation modulo the symmetry group, which is all the observer
   needs.
3. **Size.** Along an axis of a face's rectangle that crosses the edge it shares with another
   fitted face, the distance from that edge (the two planes' intersection: near it the two
   faces' points mix, within the inlier distance of both planes) to the face's far end (its
   points' 99 % quantile, widened as below), over the face polygon's extent at unit size;
   the largest of these. Without a shared edge (one face), along each face's rectangle axes,
   the extent of its points over the polygon's extent at unit size, the smaller of two
   estimates: from the points' 1 % and 99 % quantiles, widened as for an even spread (a stray
   point moves it little), and from their variance less the range noise's share (noise along
   the rays, its size read off the scatter across the plane); the largest over the faces and
   axes (a face cut by the field of view only shrinks). Measured with the shared edges
   (before: from the points' extents alone):
   the tests' 60 noise-free sweeps -1.7..+0.9 % (-1.0..+1.8 %); the default scene with the
   Hokuyo noise and walk, bias compensated as replay does, 8 keys: +2.4..+5.8 %
   (+3.0..+10.0 %); benchmarks/bench_replay.py's 20 still bags: -6.8..+1.6 % (-6.8..+19.6 %;
   the +19.6 % was a face whose points near its shared edge included 109 of the
   neighbour's).
4. **Position.** Least squares of the plane equations n . c = d - s h (h: the face's offset at
   unit size) and, with a smaller weight, the points' midpoints along those of the faces'
   rectangle axes that no fitted face's normal gives. Where the pan cuts a face short (the
   target is taller than the pan reaches; `at_pan_end` marks the points of the scan lines at
   the pan's ends), the midpoint along an axis with the cut at one end is half the size from
   the other end. Measured (before: every axis's midpoint, no cut, the size of the points'
   extents alone): the tests' 60 noise-free sweeps, median 0.73 / 1.02 / 1.67 mm for 1 / 2 /
   3 faces -> 0.38 / 0.47 / 0.39 mm; bench_replay's 20 still bags, median 2.4 -> 1.3 mm, the
   worst 10.9 -> 4.5 mm, within 1 cm 18 -> 20 of 20 (case12: 3 of the cube's 8 corners
   swept, 10.7 -> 1.3 mm); the noise-free default scanner with a cube at 0.45 m and 8-12 deg
   elevation (cut by the 12-deg pan), 1-3 faces, 9 poses: 0.3-31 mm -> 0.3-2.9 mm; the
   default scene with noise and walk, 8 keys: median 2.8 -> 2.2 mm (1.9 with every axis's
   midpoint kept: on this one scene the midpoints average noise the plane offsets keep, on
   the noise-free sweeps and the bags they add bias).

Everything is NumPy on the host: it runs once, before the observer, on a few thousand points.
Where fewer than `min_points` points or no plane is found (a scanner that does not pan sees
one line per revolution), `fit` raises `FitError` and replay falls back to the centroid guess.
"""

from __future__ import annotations

import dataclasses
import itertools

import equinox as eqx
import numpy as np

from jaxscan.faces import mesh_faces
from jaxscan.mesh import Mesh

__all__ = ["FirstEstimate", "FitError", "at_pan_ends", "fit", "pan_angle", "sweep_window"]


class FitError(ValueError):
    """The points do not determine a first estimate (too few, or no plane among them)."""


@dataclasses.dataclass(frozen=True)
class FirstEstimate:
    """The fitted pose and size.

    Attributes:
        pose: (4, 4) {F}<-{B}, the target's centre and orientation (one of the symmetric ones).
        size: the target's size, m (its scale at unit mesh size).
        n_planes: how many faces were fitted (1-3).
        n_points: the target points used (the finite ones of those given).
        normals: (n_planes, 3) the fitted faces' outward unit normals in {F}.
        members: for each fitted face, the indices of its points among those given.
    """

    pose: np.ndarray
    size: float
    n_planes: int
    n_points: int
    normals: np.ndarray
    members: tuple[np.ndarray, ...]

    @property
    def inliers(self) -> tuple[int, ...]:
        """How many points each fitted face has."""
        return tuple(len(m) for m in self.members)


def sweep_window(
    quaternions: np.ndarray, first: int, *, pan: np.ndarray | None = None
) -> slice | None:
    """Steps from `first` until the sensor has panned over its whole range (both ends of the
    recording's pan seen since `first`): one sweep, up to one and a half; None when the
    sensor does not turn (its scan lines all lie in one plane: no face can be fitted).

    The pan is read from the per-step sensor orientations (w, x, y, z) (n, 4), so it needs no
    scanner configuration (a ROS bag's pan is unknown). A pan whose ends are not both seen
    after `first` gives everything from `first`. `pan`: `pan_angle(quaternions)` if the
    caller has it (it is the costly part: ~30 ms for a 4-s recording's 146,432 steps).
    """
    signed = pan_angle(quaternions) if pan is None else pan
    if signed is None:
        return None
    low, high = signed.min(), signed.max()
    tolerance = _PAN_END * (high - low)
    after = signed[first:]
    low_seen = np.flatnonzero(after <= low + tolerance)
    high_seen = np.flatnonzero(after >= high - tolerance)
    if low_seen.size == 0 or high_seen.size == 0:
        return slice(first, len(signed))
    return slice(first, first + max(low_seen[0], high_seen[0]) + 1)


_PAN_END = 0.02
"""A step is at an end of the pan within this share of the pan's range."""


def at_pan_ends(quaternions: np.ndarray, *, pan: np.ndarray | None = None) -> np.ndarray | None:
    """(n,) bool: the steps whose sensor orientation (w, x, y, z) (n, 4) is at either end of
    the pan (within 2 % of its range), where a target taller than the pan reaches is cut off;
    None when the sensor does not turn. `pan`: `pan_angle(quaternions)`, as in `sweep_window`."""
    signed = pan_angle(quaternions) if pan is None else pan
    if signed is None:
        return None
    low, high = signed.min(), signed.max()
    tolerance = _PAN_END * (high - low)
    return (signed <= low + tolerance) | (signed >= high - tolerance)


def pan_angle(quaternions: np.ndarray) -> np.ndarray | None:
    """(n,) the rotation from the first orientation about the pan's axis (the principal
    direction of the rotation vectors), rad; None when the sensor does not turn."""
    q = np.asarray(quaternions, dtype=np.float64)
    rotvec = _rotvec(_quat_multiply(_quat_conjugate(q[0]), q))
    if not np.any(np.linalg.norm(rotvec, axis=-1) > 1e-6):
        return None
    _, _, vt = np.linalg.svd(rotvec - rotvec.mean(axis=0), full_matrices=False)
    return rotvec @ vt[0]


def fit(
    points: np.ndarray,
    sensor: np.ndarray,
    mesh: Mesh,
    nominal_size: float,
    *,
    lines: np.ndarray | None = None,
    at_pan_end: np.ndarray | None = None,
    threshold: float | None = None,
    min_points: int = 30,
    min_fraction: float = 0.05,
    iterations: int = 256,
    seed: int = 0,
) -> FirstEstimate:
    """The first estimate from target points (N, 3) in {F}, m, seen from `sensor` (3,) in {F}.

    Arguments:
        points: the target points of one sweep.
        sensor: where the scanner is (the points' mean ray origin).
        mesh: the target at unit size (convex).
        nominal_size: the expected size, m: scales the default `threshold`.
        lines: (N,) the scan line (revolution) of each point, the points in step order: a
            face seen alone takes its rotation about its normal from the lines' end points.
        at_pan_end: (N,) bool, whether each point's scan line is at an end of the pan
            (`at_pan_ends`): where a face's such points lie at one end of one of its axes,
            the pan cut it there, and its position along that axis comes from its other end.
        threshold: RANSAC inlier distance, m (default 5 % of `nominal_size`).
        min_points, min_fraction: a plane needs this many points and this share of them.
        iterations: RANSAC samples a plane; seed: its random generator's seed.
    Returns:
        FirstEstimate.
    Raises:
        FitError: fewer than `min_points` points, or no plane found.
    """
    points = np.asarray(points, dtype=np.float64)
    sensor = np.asarray(sensor, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"first_estimate.fit: points must be (N, 3), got {points.shape}")
    finite_mask = np.all(np.isfinite(points), axis=1)
    finite = np.flatnonzero(finite_mask)
    points = points[finite]
    if lines is not None:
        lines = np.asarray(lines)
        if lines.shape != (len(finite_mask),):
            raise ValueError(
                f"first_estimate.fit: lines must be ({len(finite_mask)},), got {lines.shape}"
            )
        lines = lines[finite]
    if at_pan_end is None:
        at_pan_end = np.zeros(len(finite_mask), bool)
    at_pan_end = np.asarray(at_pan_end, bool)
    if at_pan_end.shape != (len(finite_mask),):
        raise ValueError(
            f"first_estimate.fit: at_pan_end must be ({len(finite_mask)},), got {at_pan_end.shape}"
        )
    at_pan_end = at_pan_end[finite]
    if len(points) < min_points:
        raise FitError(f"first estimate: {len(points)} target points, need >= {min_points}")
    if not (nominal_size > 0):
        raise ValueError(f"first_estimate.fit: nominal_size = {nominal_size!r}: must be > 0")
    threshold = 0.05 * nominal_size if threshold is None else float(threshold)
    rng = np.random.default_rng(seed)
    least = max(min_points, min_fraction * len(points))
    # A face is at least a fifth of the size across (a scan line or a grazing sliver is not).
    planes = _planes(points, threshold, least, iterations, rng, 0.2 * nominal_size)
    if not planes:
        raise FitError("first estimate: no plane among the target points")
    normals = []
    for normal, offset, members in planes:
        # A visible face's outward normal points towards the sensor.
        if normal @ (sensor - points[members].mean(axis=0)) < 0:
            normal, offset = -normal, -offset
        normals.append((normal, offset, members))
    faces = _mesh_faces(mesh)
    rotation, matched = _orientation(points, normals, faces, lines)
    size = _size(points, sensor, normals, matched, rotation, faces)
    centre = _position(points, normals, matched, rotation, faces, size, at_pan_end)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = centre
    return FirstEstimate(
        pose=pose,
        size=float(size),
        n_planes=len(planes),
        n_points=len(points),
        normals=np.stack([n for n, _, _ in normals]),
        members=tuple(finite[m] for _, _, m in normals),
    )


@dataclasses.dataclass(frozen=True)
class _Face:
    normal: np.ndarray  # (3,) outward, body frame
    offset: float  # n . x = offset at unit size
    axes: np.ndarray  # (2, 3) the polygon's minimum-area rectangle axes, body frame
    extent: np.ndarray  # (2,) the polygon's extent along the axes at unit size
    middle: np.ndarray  # (2,) the polygon's midpoint along the axes at unit size
    rectangular: bool  # the polygon fills its rectangle (its edges meet at right angles)


# One compiled program: op by op, `mesh_faces` cost ~0.4 s of lowering in every new process.
_mesh_faces_jit = eqx.filter_jit(mesh_faces)


def _mesh_faces(mesh: Mesh) -> list[_Face]:
    faces = _mesh_faces_jit(mesh)
    labels = np.asarray(faces.label)
    normals = np.asarray(faces.normal, dtype=np.float64)
    offsets = np.asarray(faces.offset, dtype=np.float64)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles)
    out = []
    for label in np.unique(labels):
        normal = normals[label]
        corners = vertices[triangles[labels == label]].reshape(-1, 3)
        basis = _tangent_basis(normal)
        flat = corners @ basis.T
        angle = _min_area_angle(flat)
        axes2 = _rotation_2d(angle)
        axes = axes2 @ basis
        along = corners @ axes.T
        extent = along.max(axis=0) - along.min(axis=0)
        triangle_corners = corners.reshape(-1, 3, 3)
        area = 0.5 * np.sum(
            np.linalg.norm(
                np.cross(
                    triangle_corners[:, 1] - triangle_corners[:, 0],
                    triangle_corners[:, 2] - triangle_corners[:, 0],
                ),
                axis=1,
            )
        )
        out.append(
            _Face(
                normal=normal,
                offset=float(offsets[label]),
                axes=axes,
                extent=extent,
                middle=0.5 * (along.max(axis=0) + along.min(axis=0)),
                rectangular=bool(abs(area - np.prod(extent)) <= 0.01 * np.prod(extent)),
            )
        )
    return out


def _narrow(points, normal, min_width) -> bool:
    """Whether the points span less than `min_width` across their longest in-plane direction."""
    flat = (points - points.mean(axis=0)) @ _tangent_basis(normal).T
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    low, high = _span(flat @ vt[1])
    return high - low < min_width


def _planes(points, threshold, min_points, iterations, rng, min_width):
    remaining = np.arange(len(points))
    planes = []
    for _ in range(6):
        if len(planes) == 3:
            break
        if len(remaining) < min_points:
            break
        candidates = points[remaining]
        samples = rng.integers(0, len(candidates), size=(iterations, 3))
        a, b, c = (candidates[samples[:, i]] for i in range(3))
        normal = np.cross(b - a, c - a)
        length = np.linalg.norm(normal, axis=1)
        good = length > 1e-12
        if not np.any(good):
            break
        normal = normal[good] / length[good, None]
        offset = np.sum(normal * a[good], axis=1)
        distance = np.abs(candidates @ normal.T - offset)
        counts = np.sum(distance < threshold, axis=0)
        best = int(np.argmax(counts))
        members = np.flatnonzero(distance[:, best] < threshold)
        limit = threshold
        for step in range(3):
            if len(members) < 3:
                break
            normal_fit, offset_fit = _least_squares_plane(candidates[members])
            residual = candidates @ normal_fit - offset_fit
            if step == 1:
                # The range noise decides how far from its plane a face's points lie: three
                # robust standard deviations of the members' residuals, 1-2 thresholds, set
                # once (again, it would grow on the next face's points along the edges).
                spread = 1.4826 * np.median(np.abs(residual[members]))
                limit = np.clip(3.0 * spread, threshold, 2.0 * threshold)
            members = np.flatnonzero(np.abs(residual) < limit)
        if len(members) < min_points:
            break
        normal_fit, offset_fit = _least_squares_plane(candidates[members])
        if _narrow(candidates[members], normal_fit, min_width):
            # The points of one scan line, or a sliver: no face's plane; set them aside.
            remaining = np.delete(remaining, members)
            continue
        same = [k for k, (n, _, _) in enumerate(planes) if abs(n @ normal_fit) > _PARALLEL]
        if same:
            # A face found again (its noisier points): its points join the first finding.
            k = same[0]
            joined = np.sort(np.concatenate([planes[k][2], remaining[members]]))
            planes[k] = (*_least_squares_plane(points[joined]), joined)
        else:
            planes.append((normal_fit, offset_fit, remaining[members]))
        remaining = np.delete(remaining, members)
    return planes


# Two fitted planes within 20 deg are one face (a convex target's faces are further apart:
# a cube's by 90 deg, a tetrahedron's by 109).
_PARALLEL = np.cos(np.deg2rad(20.0))


def _least_squares_plane(points):
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return normal, float(normal @ centroid)


def _orientation(points, normals, faces, lines=None):
    """The rotation {F}<-{B} and, per fitted plane, the index of its mesh face."""
    fitted = np.stack([n for n, _, _ in normals])
    best = None
    for matched in itertools.permutations(range(len(faces)), len(fitted)):
        body = np.stack([faces[j].normal for j in matched])
        if len(fitted) >= 2:
            rotation = _kabsch(body, fitted)
        else:
            members = normals[0][2]
            face_lines = None if lines is None else lines[members]
            rotation = _one_face_rotation(points[members], fitted[0], faces[matched[0]], face_lines)
        misfit = float(np.sum((body @ rotation.T - fitted) ** 2))
        if len(fitted) == 1:
            # Between faces, one plane says only how well the polygon's rectangle fits.
            misfit += _rectangle_misfit(points[normals[0][2]], rotation, faces[matched[0]])
        if best is None or misfit < best[0] - 1e-12:
            best = (misfit, rotation, matched)
    return best[1], best[2]


def _kabsch(body, world):
    """The rotation R minimising sum |R b_i - w_i|^2 (rows b_i, w_i)."""
    u, _, vt = np.linalg.svd(world.T @ body)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _one_face_rotation(points, normal, face, lines=None):
    """The rotation taking the face's normal to `normal` and its rectangle axes to the points'
    (from the scan lines' end points where they are known and the face is a rectangle, else
    from the points' minimum-area rectangle)."""
    basis = _tangent_basis(normal)
    flat = (points - points.mean(axis=0)) @ basis.T
    angle = _min_area_angle(flat)
    if lines is not None and face.rectangular:
        edges = _edge_angle(flat, lines)
        # The rectangle is the finer where the face is seen whole (measured on noise-free
        # sweeps: 0.0-0.2 deg against 0.1-1.1 deg); where they disagree the pan has cut the
        # face and the rectangle follows the cut (15-35 deg off at 0.22 m).
        if edges is not None and _angle_apart(edges, angle) > np.deg2rad(3.0):
            angle = edges
    world_axes = _rotation_2d(angle) @ basis
    body = np.stack([face.normal, face.axes[0], face.axes[1]])
    world = np.stack([normal, world_axes[0], world_axes[1]])
    # The rectangle's longer side to the longer side (a square: any).
    along = (points - points.mean(axis=0)) @ world_axes.T
    spans = along.max(axis=0) - along.min(axis=0)
    if (spans[0] >= spans[1]) != (face.extent[0] >= face.extent[1]):
        world = np.stack([normal, world_axes[1], -world_axes[0]])
    return _kabsch(body, world)


def _angle_apart(a: float, b: float) -> float:
    """How far apart two directions modulo 90 deg are, rad."""
    d = np.mod(a - b, np.pi / 2)
    return float(min(d, np.pi / 2 - d))


def _edge_angle(flat: np.ndarray, lines: np.ndarray) -> float | None:
    """The direction in [0, pi/2) of a rectangular face's edges from the end points of its scan
    lines (2-D points (N, 2) in step order, their scan line (N,)), None with fewer than four
    usable lines.

    A scan line enters and leaves the face through its sides, so the first and the last point
    of each line trace the face's boundary, lines apart; the pan, which cuts a face short where
    the cube is taller than the sweep, ends whole lines and never moves these points (the
    minimum-area rectangle follows such a cut). The steps between consecutive lines' end
    points, weighted by length, vote for the edges' direction modulo 90 deg (4 phi averaged on
    the circle: a corner between two edges votes for both)."""
    labels, first = np.unique(lines, return_index=True)
    last = len(lines) - 1 - np.unique(lines[::-1], return_index=True)[1]
    counts = last - first + 1
    keep = counts >= 3
    if np.count_nonzero(keep) < 4:
        return None
    labels, first, last = labels[keep], first[keep], last[keep]
    adjacent = np.diff(labels) == 1
    votes = []
    for ends in (flat[first], flat[last]):
        step = np.diff(ends, axis=0)[adjacent]
        votes.append(step)
    step = np.concatenate(votes)
    length = np.linalg.norm(step, axis=1)
    if step.shape[0] < 4 or not np.any(length > 0):
        return None
    phi = np.arctan2(step[:, 1], step[:, 0])
    mean = np.sum(length * np.exp(4j * phi))
    return float(np.mod(np.angle(mean) / 4.0, np.pi / 2))


def _rectangle_misfit(points, rotation, face):
    axes = face.axes @ rotation.T
    along = (points - points.mean(axis=0)) @ axes.T
    spans = along.max(axis=0) - along.min(axis=0)
    ratio = spans / max(np.max(spans), 1e-12)
    return float(np.sum((ratio - face.extent / np.max(face.extent)) ** 2))


# The share of a face's points beyond each end of its span that `_span` ignores.
_TAIL = 0.01


def _span(values: np.ndarray) -> tuple[float, float]:
    """The ends of the points' extent along one axis, from their `_TAIL` and 1 - `_TAIL`
    quantiles, widened as for points spread evenly (the quantile range of an even spread is
    1 - 2 `_TAIL` of its extent): range noise and a stray point that passed the plane test move
    quantiles little and the extremes a lot."""
    low, high = np.quantile(values, [_TAIL, 1.0 - _TAIL])
    widen = _TAIL / (1.0 - 2.0 * _TAIL) * (high - low)
    return float(low - widen), float(high + widen)


def _spans(along: np.ndarray) -> np.ndarray:
    """(lower, upper) ends of the points' runs along each axis (columns of `along`), (2, k)."""
    return np.asarray([_span(along[:, k]) for k in range(along.shape[1])]).T


def _size(points, sensor, normals, matched, rotation, faces):
    world = [rotation @ faces[j].normal for j in matched]
    # Each fitted face's plane offset n . x (its points' mean along its matched normal).
    offsets = [
        float(n @ points[m].mean(axis=0)) for n, (_, _, m) in zip(world, normals, strict=True)
    ]
    anchored, free = [], []
    for i, ((_, _, members), j) in enumerate(zip(normals, matched, strict=True)):
        face = points[members]
        axes = faces[j].axes @ rotation.T
        along = face @ axes.T
        low, high = _spans(along)
        quantile = high - low
        # Range noise moves a point along its ray: across the face by e (d . a), off it by
        # e (d . n), so the off-plane scatter gives the noise's share of the in-plane variance;
        # the rest is the even spread's L^2 / 12.
        rays = face - sensor
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        centred = face - face.mean(axis=0)
        off_plane = np.var(centred @ world[i]) / max(np.mean((rays @ world[i]) ** 2), 1e-6)
        noise = off_plane * np.mean((rays @ axes.T) ** 2, axis=0)
        spread = np.sqrt(np.maximum(12.0 * (np.var(centred @ axes.T, axis=0) - noise), 0.0))
        # Each alone overshoots where the other does not (noise-free sweeps: the variance;
        # noisy ones: the quantiles), so the smaller of the two.
        plain = np.minimum(spread, quantile) / faces[j].extent
        for k in range(2):
            # An axis across the edge shared with another fitted face: that end is the other
            # plane (a fit of all its points), not this face's last points, which near the
            # edge mix with the other face's (within the inlier distance of both planes).
            # With the other plane n . x = d, n = c_n n_i + c_a a_k + c_b a_l: the edge runs
            # along a_l where c_b = 0, at a_k . x = (d - c_n d_i) / c_a, and this face lies on
            # the side where n . x < d (a convex target).
            edge = None
            for o in range(len(normals)):
                c_a, c_b = world[o] @ axes[k], world[o] @ axes[1 - k]
                if o != i and abs(c_b) < 0.02 and abs(c_a) > 0.3:
                    edge = (offsets[o] - (world[o] @ world[i]) * offsets[i]) / c_a
                    far = low[k] if c_a > 0 else high[k]
            if edge is None:
                free.append(plain[k])
            else:
                anchored.append(abs(edge - far) / faces[j].extent[k])
    # The largest over the faces and axes: a face cut by the field of view only shrinks (their
    # median came out 3-7 % small on the tests' noise-free sweeps). Extents from a shared edge
    # where there are any (module docstring: measured).
    return max(anchored) if anchored else max(free)


_CUT_POINTS = 3
"""A face is cut by the pan's reach only where at least this many of its points are at an
end of the pan."""

_CUT_MARGIN = 0.05
"""An end of a face's extent along an axis is the pan's cut where most of its points within
this share of the extent from that end are at an end of the pan."""


def _mostly(flags: np.ndarray) -> bool:
    """More than half of `flags` are set (False for none)."""
    return flags.size > 0 and 2 * int(np.count_nonzero(flags)) > flags.size


def _position(points, normals, matched, rotation, faces, size, at_pan_end):
    rows, values, weights = [], [], []
    for (_, _, members), j in zip(normals, matched, strict=True):
        face = faces[j]
        world_normal = rotation @ face.normal
        # The face's plane, with the matched (orthogonalised) normal, through its points.
        rows.append(world_normal)
        values.append(float(world_normal @ points[members].mean(axis=0)) - size * face.offset)
        weights.append(1.0)
        axes = face.axes @ rotation.T
        along = points[members] @ axes.T
        low, high = _spans(along)
        middle = 0.5 * (low + high)
        cut = at_pan_end[members]
        for k in range(2):
            # An axis along another fitted face's normal is that face's plane equation's
            # already (an exact fit of all its points); the midpoint adds only its bias.
            if any(abs((rotation @ faces[o].normal) @ axes[k]) > 0.9 for o in matched):
                continue
            # A face the pan cuts ends at the scan line of the pan's end: where most points
            # at one end of this axis are on such lines, that end is the cut, and the face's
            # midpoint is half its size from the other end. Where both ends are, the
            # midpoint is all there is.
            if cut.sum() >= _CUT_POINTS:
                half = 0.5 * size * face.extent[k]
                margin = _CUT_MARGIN * (high[k] - low[k])
                low_cut = _mostly(cut[along[:, k] <= low[k] + margin])
                high_cut = _mostly(cut[along[:, k] >= high[k] - margin])
                if low_cut and not high_cut:
                    middle[k] = high[k] - half
                elif high_cut and not low_cut:
                    middle[k] = low[k] + half
            rows.append(axes[k])
            values.append(middle[k] - size * face.middle[k])
            weights.append(0.3)
    w = np.sqrt(np.asarray(weights))
    solution, *_ = np.linalg.lstsq(np.stack(rows) * w[:, None], np.asarray(values) * w, rcond=None)
    return solution


def _tangent_basis(normal):
    axis = np.eye(3)[int(np.argmin(np.abs(normal)))]
    first = np.cross(normal, axis)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(normal, first)])


def _rotation_2d(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, s], [-s, c]])


def _min_area_angle(flat):
    """The angle in [0, pi/2) of the minimum-area rectangle of 2-D points (N, 2)."""

    def areas(angles):
        c, s = np.cos(angles), np.sin(angles)
        u = flat @ np.stack([c, s])
        v = flat @ np.stack([-s, c])
        return (u.max(axis=0) - u.min(axis=0)) * (v.max(axis=0) - v.min(axis=0))

    coarse = np.linspace(0.0, np.pi / 2, 180, endpoint=False)
    angle = coarse[int(np.argmin(areas(coarse)))]
    fine = angle + np.linspace(-np.pi / 360, np.pi / 360, 41)
    return float(np.mod(fine[int(np.argmin(areas(fine)))], np.pi / 2))


def _quat_conjugate(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _quat_multiply(p, q):
    w1, x1, y1, z1 = np.moveaxis(np.broadcast_to(p, np.shape(q)), -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def _rotvec(q):
    q = np.where(q[..., :1] < 0, -q, q)
    vector = q[..., 1:]
    norm = np.linalg.norm(vector, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(norm, q[..., :1])
    return np.where(norm > 1e-15, vector / np.where(norm > 0, norm, 1.0) * angle, 2.0 * vector)
