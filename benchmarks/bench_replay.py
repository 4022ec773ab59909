"""`jaxscan replay` on ROS bags that jaxscan did not write (issue 21, "Replay that finds the
target"): accuracy of the default replay, its wall time, and ROS 1 / ROS 2 agreement.

The bags are made here, independently of jaxscan (NumPy, SciPy and the `rosbags` library
only; jaxscan is the system under test and is run only through its command line):

- Scanner: a Hokuyo UBG-04LX-like rangefinder (the numbers of jaxscan's `hokuyo_ubg04lx`
  preset / the data sheet: 1024 mirror steps a revolution, 240 deg written per LaserScan,
  683 readings, 28 ms a revolution, 0.02-5.6 m, ranges in whole millimetres as SCIP reports
  them). Reading k of a scan is taken at header.stamp + k time_increment along the ROS angle
  angle_min + k angle_increment (counter-clockwise about z of the laser frame).
- Mount: a nodding rig. The laser frame sits 4 cm above a tilt axis 0.45 m above the floor;
  the axis is the laser's own y axis (in the scan plane), the rig is yawed 20 deg in the
  world, and the tilt is a sinusoid of +-10 deg with a 2 s period (one 1-s sweep each way)
  and a random phase. `/sensor_pose` (geometry_msgs/PoseStamped, frame "map") carries the
  laser frame's pose at 500 Hz; every reading's ray is cast from the pose at its own time.
- Scene: a 0.1 m cube (edge) floating in a 4 m x 4 m x 2.5 m room (floor, walls, ceiling),
  ray cast in float64 (slab test on the oriented box; exit point of the room's box).
  `/target_pose` (PoseStamped, frame "map") carries the cube's centre pose at 100 Hz.
- Noise (thesis section 5.1): measured = r + N(mu(r, theta), sigma(r, theta)) with mu and
  sigma the 4th-degree polynomials of tables 5.1/5.2 (r in m, theta the incidence in rad;
  b_01 = 0, since the printed 0.2126 repeats a_01 and gives sigma ~ 0.1 m; r clamped to
  [0.2, 1.75] m and theta to [0, 80] deg before evaluating, sigma >= 0), then rounded to
  1 mm. No return: incidence above 80 deg, incidence above 75 deg beyond 0.8 m (the
  thesis's rule), and 0.5 % random drop-outs. The surface random walk (eq. 5.4) is not
  modelled.
- Encodings: ROS 1 (.bag, ROS 1 Noetic message definitions): a no return is NaN (a zero
  reading) or, for about half of them, a SCIP error code 1-19 mm written as that range
  (below range_min). ROS 2 (mcap storage, bag version 9, Jazzy definitions): +inf (REP 117).
  Same readings otherwise.

Cases: cube centre 0.3-1 m from the laser, azimuth within +-60 deg of the rig's forward
axis and elevation within 0.9 of what the +-10 deg nod reaches at that azimuth (the scan
plane must sweep over the cube's centre; beyond +-60 deg the nod covers less than +-5 deg),
orientation uniformly random (`Rotation.random`); besides these, cubes turned on purpose to
show 1 face (a face normal within 8 deg of the direction to the laser) or 2 faces (an edge
towards the laser, the third face edge-on within 5 deg). Each case is labelled by the faces
whose outward normal is within 80 deg of the direction to the laser ("faces") and by the
faces the rays actually hit at least 20 times ("faces hit"), and by the cube's corners the
tilting scan plane passes over ("corners swept"; a +-10 deg nod cannot sweep a whole 0.1 m
cube near 0.3 m). Full run: 8 random, 3 one-face and 3 two-face placements as drawn, then
2 + 2 + 2 redrawn until all 8 corners are swept; still targets, 4 s each; plus two moving
cases (10 deg/s rotation; 5 mm/s translation, both fully swept) replayed with `--moving`.

Each bag is replayed as a user would (`jaxscan replay --input BAG --out DIR --target-size
0.1 --no-progress`: default observer, persistent compilation cache on, the default
`--target-pose-topic /target_pose` gives summary.json its ground truth; --no-progress only
silences the bar): the ROS 1 bag twice (two --out folders: the second run's wall time is
the one after compilation) and the ROS 2 bag once. Errors are computed here from
summary.json's final_estimate / initial_estimate against this script's own truth:
orientation modulo the cube's 24 rotations (deg), centre position (mm), edge (%); the
summary's own final errors are reported beside them. Wall times: the whole process (start
to exit, imports, figures and files included) and summary.json's wall_time_s (what the CLI
prints as "wall": reading the bag to the end of the observer).

    .venv/bin/python benchmarks/bench_replay.py [--quick] [--work DIR]

--quick: 3 cases (one of each kind), no moving cases. Writes benchmarks/results/replay.json
and benchmarks/results/replay.md; the bags and replay outputs stay in --work (default: a new
folder under /tmp, printed), so that any replay can be rerun by hand.

    .venv/bin/python benchmarks/bench_replay.py --bags case09,case19 [--noise-free] --work DIR

only writes those cases' bags (the same bytes as the full run's; `all` for every case) and
stops; --noise-free writes them with the exact ranges instead (no bias, sigma, quantisation
or drop-outs), to tell the observer's errors from the noise's (replay those with
`[observer] bias_compensation = false`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
JAXSCAN = REPO / ".venv" / "bin" / "jaxscan"

# ----------------------------------------------------------------------------- scanner
N_STEPS_PER_REV = 1024  # mirror steps a revolution
FOV = math.radians(240.0)
N_READINGS = int(math.floor(FOV / (2 * math.pi / N_STEPS_PER_REV) + 1e-9)) + 1  # 683
SCAN_TIME = 0.028  # s a revolution (35.7 rev/s)
RANGE_MIN, RANGE_MAX = 0.02, 5.6  # m
DURATION = 4.0  # s of scans per case
SENSOR_POSE_RATE = 500.0  # Hz
TARGET_POSE_RATE = 100.0  # Hz
BAG_START_NS = 1_700_000_000_123_456_789  # ROS time of the first scan
# Mount: nodding about the laser's y axis.
PIVOT = np.array([0.0, 0.0, 0.45])  # tilt axis position in the world (m)
LASER_ABOVE_AXIS = np.array([0.0, 0.0, 0.04])  # laser origin in the tilting frame (m)
RIG_YAW = math.radians(20.0)
NOD_AMPLITUDE = math.radians(10.0)
NOD_PERIOD = 2.0  # s
# Room: an axis-aligned box in the world (m).
ROOM_LOW = np.array([-0.8, -2.0, 0.0])
ROOM_HIGH = np.array([3.2, 2.0, 2.5])

# ----------------------------------------------------------------------------- target
EDGE = 0.1  # m
FACES_ANGLE = math.radians(80.0)  # a face counts as facing the laser within this angle
MIN_FACE_HITS = 20

# ----------------------------------------------------------------------------- noise
# Thesis tables 5.1 (mean, a_ij) and 5.2 (sigma, b_ij): row i = power of r (m), column j =
# power of the incidence theta (rad); both in m. b_01 printed 0.2126 (a_01's digits): 0 here.
A = np.array(
    [
        [-0.06529, 0.2126, -0.533, 0.4629, -0.1223],
        [0.2024, -0.1906, 0.4006, -0.1791, 0.0],
        [-0.3074, 0.0228, -0.0716, 0.0, 0.0],
        [0.2053, 0.01455, 0.0, 0.0, 0.0],
        [-0.04912, 0.0, 0.0, 0.0, 0.0],
    ]
)
B = np.array(
    [
        [0.001242, 0.0, -0.01128, 0.01162, -0.002746],
        [0.00352, 0.006146, 0.01021, -0.007316, 0.0],
        [-0.005138, -0.00626, -0.0005068, 0.0, 0.0],
        [0.004067, 0.001337, 0.0, 0.0, 0.0],
        [-0.001092, 0.0, 0.0, 0.0, 0.0],
    ]
)
POLY_RANGE = (0.2, 1.75)  # m, r clamped to this before evaluating the polynomials
POLY_MAX_INCIDENCE = math.radians(80.0)
NO_RETURN_INCIDENCE = math.radians(80.0)
FAR_GRAZING = (math.radians(75.0), 0.8)  # thesis: theta > 75 deg and r > 0.8 m -> no return
DROP_OUT = 0.005
ERROR_CODE_SHARE = 0.5  # ROS 1: share of the no-returns written as SCIP error codes

# ----------------------------------------------------------------------------- goals
GOAL_ORIENTATION_DEG = 1.0
GOAL_POSITION_MM = 2.0
GOAL_SIZE_PCT = 1.0
GOAL_INITIAL_ORIENTATION_DEG = 10.0
GOAL_INITIAL_POSITION_MM = 10.0
GOAL_WALL_S = 2.0


# ============================================================================= geometry


def rot_y(angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations about y by `angle` (n,) rad."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((*np.shape(angle), 3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1] = c, s, 1.0
    R[..., 2, 0], R[..., 2, 2] = -s, c
    return R


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def nod_angle(t: np.ndarray, phase: float) -> np.ndarray:
    return NOD_AMPLITUDE * np.sin(2 * math.pi * t / NOD_PERIOD + phase)


def laser_pose(t: np.ndarray, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """Laser frame in the world at times t (n,) s: rotations (n, 3, 3), origins (n, 3)."""
    R = rot_z(RIG_YAW)[None] @ rot_y(nod_angle(t, phase))
    return R, PIVOT + R @ LASER_ABOVE_AXIS


def laser_rest_pose() -> tuple[np.ndarray, np.ndarray]:
    """The laser frame at zero tilt (where the cases are placed from): rotation, origin."""
    R0 = rot_z(RIG_YAW)
    return R0, PIVOT + R0 @ LASER_ABOVE_AXIS


def cube_rotations() -> np.ndarray:
    """The cube's 24 rotations: signed permutation matrices with det +1."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    assert len(out) == 24
    return np.array(out)


SYMMETRY = cube_rotations()


def orientation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Smallest rotation angle (deg) between R_est and R_true modulo the cube's symmetry."""
    relative = R_true.T @ R_est @ SYMMETRY  # (24, 3, 3)
    cos = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos.max(), -1.0, 1.0))))


def cast_box(origins, directions, R, centre, half):
    """Slab test of rays (n, 3) against the box (rotation R, centre, half edge): distance
    (n,) (inf: miss), outward unit normal (n, 3) in the world, face index 0..5 (-1: miss)."""
    o = (origins - centre) @ R  # into the box frame: R^T (o - c)
    d = directions @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    parallel = d == 0.0
    inside_slab = np.abs(o) <= half
    lo = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
    t_near = lo.max(axis=1)
    t_far = hi.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 1e-9)
    axis = lo.argmax(axis=1)
    n = len(origins)
    sign = -np.sign(d[np.arange(n), axis])
    normal_body = np.zeros((n, 3))
    normal_body[np.arange(n), axis] = sign
    normal = normal_body @ R.T
    face = np.where(hit, 2 * axis + (sign < 0), -1)
    return np.where(hit, t_near, np.inf), normal, face


def cast_room(origins, directions):
    """Exit distance (n,) of rays from inside the room's box and the wall's normal (n, 3)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(
            directions > 0,
            (ROOM_HIGH - origins) / directions,
            np.where(directions < 0, (ROOM_LOW - origins) / directions, np.inf),
        )
    axis = t.argmin(axis=1)
    n = len(origins)
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = -np.sign(directions[np.arange(n), axis])
    return t[np.arange(n), axis], normal


def polynomial(coefficients: np.ndarray, r: np.ndarray, theta: np.ndarray) -> np.ndarray:
    powers_r = np.stack([r**i for i in range(5)], -1)
    powers_t = np.stack([theta**j for j in range(5)], -1)
    return np.einsum("ni,ij,nj->n", powers_r, coefficients, powers_t)


def noisy_ranges(r: np.ndarray, incidence: np.ndarray, rng) -> np.ndarray:
    """Measured ranges (m, whole mm; NaN: no return) of true ranges r at incidences (rad)."""
    rc = np.clip(r, *POLY_RANGE)
    tc = np.clip(incidence, 0.0, POLY_MAX_INCIDENCE)
    mu = polynomial(A, rc, tc)
    sigma = np.maximum(polynomial(B, rc, tc), 0.0)
    measured = r + mu + sigma * rng.standard_normal(r.shape)
    measured = np.round(measured * 1000.0) / 1000.0
    lost = (
        ~np.isfinite(r)
        | (incidence > NO_RETURN_INCIDENCE)
        | ((incidence > FAR_GRAZING[0]) & (r > FAR_GRAZING[1]))
        | (rng.random(r.shape) < DROP_OUT)
        | (measured < RANGE_MIN)
        | (measured > RANGE_MAX)
    )
    return np.where(lost, np.nan, measured)


# ============================================================================= cases


@dataclass
class Case:
    name: str
    kind: str  # "random", "one_face", "two_face", or "moving_rotation"/"moving_translation"
    seed: int
    distance: float  # m, cube centre from the laser at rest
    azimuth_deg: float
    elevation_deg: float
    nod_phase: float
    centre: list  # (3,) world, at t = 0
    quaternion_xyzw: list  # orientation at t = 0
    omega: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # rad/s, world
    velocity: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # m/s, world
    moving: bool = False
    swept_group: bool = False  # drawn until the whole cube is swept (`place`)

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cube rotation (n, 3, 3) and centre (n, 3) at times t (n,) s from the first scan."""
        R0 = Rotation.from_quat(self.quaternion_xyzw)
        spin = Rotation.from_rotvec(np.outer(t, self.omega))
        R = (spin * R0).as_matrix()
        centre = np.asarray(self.centre) + np.outer(t, self.velocity)
        return R, centre


def _toward_laser(centre: np.ndarray) -> np.ndarray:
    _, origin = laser_rest_pose()
    u = origin - centre
    return u / np.linalg.norm(u)


def _align(a: np.ndarray, b: np.ndarray) -> Rotation:
    """A rotation taking unit vector a to unit vector b."""
    rotation, _ = Rotation.align_vectors(b[None], a[None])
    return rotation


def place(name: str, kind: str, seed: int, swept: bool = False) -> Case:
    """A case of `kind` drawn with `seed`; `swept`: redrawn until the nod sweeps the whole
    cube (`vertices_swept` 8)."""
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        case = _draw(name, kind, seed, rng)
        case.swept_group = swept
        if not swept or vertices_swept(case) == 8:
            return case
    raise RuntimeError(f"{name}: no fully swept placement found")


def _draw(name: str, kind: str, seed: int, rng) -> Case:
    R_rest, origin = laser_rest_pose()
    distance = rng.uniform(0.3, 1.0)
    azimuth = rng.uniform(-math.radians(60), math.radians(60))
    reach = math.asin(math.cos(azimuth) * math.sin(NOD_AMPLITUDE))
    elevation = rng.uniform(-0.9 * reach, 0.9 * reach)
    direction = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    centre = origin + distance * (R_rest @ direction)
    u = _toward_laser(centre)
    if kind == "one_face":
        # Body +x within 8 deg of u, then a random spin about u.
        tilt_axis = np.cross(u, rng.normal(size=3))
        tilt_axis /= np.linalg.norm(tilt_axis)
        tilt = Rotation.from_rotvec(tilt_axis * math.radians(rng.uniform(0, 8)))
        spin = Rotation.from_rotvec(u * rng.uniform(0, 2 * math.pi))
        rotation = spin * tilt * _align(np.array([1.0, 0.0, 0.0]), u)
    elif kind == "two_face":
        # The edge between faces +x and +y towards u (faces at beta and 90 - beta), the +z
        # face edge-on within 5 deg, then a random spin about u.
        beta = math.radians(rng.uniform(30, 60))
        edge = np.array([math.cos(beta), math.sin(beta), 0.0])
        base = _align(edge, u)
        tilt_axis = np.cross(u, rng.normal(size=3))
        tilt_axis /= np.linalg.norm(tilt_axis)
        tilt = Rotation.from_rotvec(tilt_axis * math.radians(rng.uniform(0, 5)))
        spin = Rotation.from_rotvec(u * rng.uniform(0, 2 * math.pi))
        rotation = spin * tilt * base
    else:
        rotation = Rotation.random(random_state=rng)
    case = Case(
        name=name,
        kind=kind,
        seed=seed,
        distance=float(distance),
        azimuth_deg=math.degrees(azimuth),
        elevation_deg=math.degrees(elevation),
        nod_phase=float(rng.uniform(0, 2 * math.pi)),
        centre=[float(v) for v in centre],
        quaternion_xyzw=[float(v) for v in rotation.as_quat()],
    )
    if kind == "moving_rotation":
        axis = rng.normal(size=3)
        case.omega = list(axis / np.linalg.norm(axis) * math.radians(10.0))
        case.moving = True
    elif kind == "moving_translation":
        axis = rng.normal(size=3)
        case.velocity = list(axis / np.linalg.norm(axis) * 0.005)
        case.moving = True
    return case


def faces_facing(case: Case) -> int:
    """Faces whose outward normal lies within FACES_ANGLE of the direction to the laser."""
    R, centre = case.pose(np.zeros(1))
    u = _toward_laser(centre[0])
    normals = np.concatenate([R[0].T, -R[0].T])  # rows: the six outward normals
    return int(np.count_nonzero(normals @ u > math.cos(FACES_ANGLE)))


def vertices_swept(case: Case) -> int:
    """How many of the cube's 8 corners (at t = 0) the tilting scan plane passes over during
    the nod (8: the whole cube is swept; fewer: the nod covers only part of it)."""
    R, centre = case.pose(np.zeros(1))
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=3))) * EDGE / 2
    corners = corners @ R[0].T + centre[0]
    tilt = np.linspace(-NOD_AMPLITUDE, NOD_AMPLITUDE, 2001)
    frames = rot_z(RIG_YAW)[None] @ rot_y(tilt)
    origins = PIVOT + frames @ LASER_ABOVE_AXIS
    # Signed distance of each corner from the scan plane (normal: the laser's z) at each tilt.
    side = np.einsum("tk,vtk->vt", frames[:, :, 2], corners[:, None, :] - origins[None])
    return int(np.count_nonzero((side.min(axis=1) <= 0) & (side.max(axis=1) >= 0)))


# ============================================================================= scans


def simulate(case: Case, noise: bool = True) -> dict:
    """The case's scans: stamps (m,) ns, measured ranges (m, N_READINGS) (NaN: no return),
    scan message constants, poses, and what the cube got. noise=False: the exact ranges (no
    bias, sigma, quantisation or drop-outs; no return only above 80 deg incidence)."""
    rng = np.random.default_rng(1000 + case.seed)
    angle_increment = np.float32(2 * math.pi / N_STEPS_PER_REV)
    angle_min = np.float32(-0.5 * (N_READINGS - 1) * float(angle_increment))
    time_increment = np.float32(SCAN_TIME / N_STEPS_PER_REV)
    n_revs = int(math.floor(DURATION / SCAN_TIME)) + 1
    stamps_ns = BAG_START_NS + np.round(np.arange(n_revs) * SCAN_TIME * 1e9).astype(np.int64)
    k = np.arange(N_READINGS)
    times = ((stamps_ns - BAG_START_NS)[:, None] / 1e9 + k[None, :] * float(time_increment)).ravel()
    angles = np.tile(float(angle_min) + k * float(angle_increment), n_revs)
    local = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1)
    R_laser, origins = laser_pose(times, case.nod_phase)
    directions = np.einsum("nij,nj->ni", R_laser, local)
    t_room, n_room = cast_room(origins, directions)
    R_cube, c_cube = case.pose(times)
    if case.moving:
        t_cube = np.full(len(times), np.inf)
        n_cube = np.zeros((len(times), 3))
        face = np.full(len(times), -1)
        # Per revolution (the cube moves by < 0.3 mm and 0.3 deg within one).
        for i in range(n_revs):
            s = slice(i * N_READINGS, (i + 1) * N_READINGS)
            mid = i * N_READINGS + N_READINGS // 2
            t_cube[s], n_cube[s], face[s] = cast_box(
                origins[s], directions[s], R_cube[mid], c_cube[mid], EDGE / 2
            )
    else:
        t_cube, n_cube, face = cast_box(origins, directions, R_cube[0], c_cube[0], EDGE / 2)
    on_cube = t_cube < t_room
    r_true = np.where(on_cube, t_cube, t_room)
    normal = np.where(on_cube[:, None], n_cube, n_room)
    incidence = np.arccos(np.clip(np.abs(np.sum(directions * normal, axis=1)), 0.0, 1.0))
    if noise:
        measured = noisy_ranges(r_true, incidence, rng)
    else:
        measured = np.where(incidence > NO_RETURN_INCIDENCE, np.nan, r_true)
    cube_valid = on_cube & np.isfinite(measured)
    hits = np.bincount(face[cube_valid], minlength=6)
    revolution = np.arange(len(times)) // N_READINGS
    return {
        "stamps_ns": stamps_ns,
        "ranges": measured.reshape(n_revs, N_READINGS),
        "angle_min": angle_min,
        "angle_increment": angle_increment,
        "time_increment": time_increment,
        "cube_readings": int(np.count_nonzero(cube_valid)),
        "cube_lines": int(np.unique(revolution[cube_valid]).size),
        "faces_hit": int(np.count_nonzero(hits >= MIN_FACE_HITS)),
        "face_hits": hits.tolist(),
        "no_returns": int(np.count_nonzero(np.isnan(measured))),
        "cube_max_range": float(r_true[on_cube].max()) if on_cube.any() else float("nan"),
    }


# ============================================================================= bags


def _pose_streams(case: Case, scans: dict):
    """(topic, stamp_ns, position, quaternion_xyzw) of both pose topics, covering the scans
    with 20 ms to spare either side."""
    end = (scans["stamps_ns"][-1] - BAG_START_NS) / 1e9 + SCAN_TIME
    streams = []
    for topic, rate in (("/sensor_pose", SENSOR_POSE_RATE), ("/target_pose", TARGET_POSE_RATE)):
        t = np.arange(-0.02, end + 0.02 + 0.5 / rate, 1.0 / rate)
        if topic == "/sensor_pose":
            R, p = laser_pose(t, case.nod_phase)
        else:
            R, p = case.pose(t)
        q = Rotation.from_matrix(R).as_quat()
        stamps = BAG_START_NS + np.round(t * 1e9).astype(np.int64)
        streams.append((topic, stamps, p, q))
    return streams


def encode(ranges: np.ndarray, ros1: bool, rng) -> np.ndarray:
    """No returns (NaN) as a ROS 1 Hokuyo driver writes them (NaN for a zero reading, SCIP
    error codes 1-19 mm as ranges below range_min) or as REP 117's +inf (ROS 2)."""
    out = ranges.astype(np.float32).copy()
    missing = np.isnan(ranges)
    if ros1:
        codes = rng.integers(1, 20, size=ranges.shape) * 1e-3
        coded = missing & (rng.random(ranges.shape) < ERROR_CODE_SHARE)
        out[coded] = codes[coded]
    else:
        out[missing] = np.inf
    return out


def write_bag(path: Path, case: Case, scans: dict, ros1: bool) -> dict:
    """Write the case as a ROS 1 .bag or a ROS 2 mcap bag folder; returns what was encoded."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    T = store.types
    rng = np.random.default_rng(2000 + case.seed)
    ranges = encode(scans["ranges"], ros1, rng)
    seq = {"/scan": 0, "/sensor_pose": 0, "/target_pose": 0}

    def header(topic: str, stamp_ns: int, frame: str):
        stamp = T["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
        )
        extra = {"seq": seq[topic]} if ros1 else {}
        seq[topic] += 1
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **extra)

    events = []  # (receive time ns, order, topic, msgtype, builder)
    n_read = N_READINGS
    angle_max = float(scans["angle_min"]) + (n_read - 1) * float(scans["angle_increment"])
    for i, stamp in enumerate(scans["stamps_ns"]):
        received = int(stamp + round((n_read * float(scans["time_increment"]) + 2e-3) * 1e9))

        def scan(i=i, stamp=int(stamp)):
            return T["sensor_msgs/msg/LaserScan"](
                header=header("/scan", stamp, "laser"),
                angle_min=float(scans["angle_min"]),
                angle_max=angle_max,
                angle_increment=float(scans["angle_increment"]),
                time_increment=float(scans["time_increment"]),
                scan_time=SCAN_TIME,
                range_min=RANGE_MIN,
                range_max=RANGE_MAX,
                ranges=ranges[i],
                intensities=np.zeros(0, np.float32),
            )

        events.append((received, 2, i, "/scan", "sensor_msgs/msg/LaserScan", scan))
    for topic, stamps, positions, quaternions in _pose_streams(case, scans):
        order = 0 if topic == "/sensor_pose" else 1
        for j, stamp in enumerate(stamps):

            def pose(topic=topic, stamp=int(stamp), p=positions[j], q=quaternions[j]):
                return T["geometry_msgs/msg/PoseStamped"](
                    header=header(topic, stamp, "map"),
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](
                            x=float(p[0]), y=float(p[1]), z=float(p[2])
                        ),
                        orientation=T["geometry_msgs/msg/Quaternion"](
                            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                        ),
                    ),
                )

            received = int(stamp) + 1_000_000  # 1 ms transport latency
            events.append((received, order, j, topic, "geometry_msgs/msg/PoseStamped", pose))
    events.sort(key=lambda e: e[:3])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    connections = {}
    with writer:
        for received, _, _, topic, msgtype, build in events:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            msg = build()
            data = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            writer.write(connections[topic], received, data)
    finite = np.isfinite(ranges)
    return {
        "nan": int(np.count_nonzero(np.isnan(ranges))),
        "pos_inf": int(np.count_nonzero(ranges == np.inf)),
        "below_range_min": int(np.count_nonzero(finite & (ranges < RANGE_MIN))),
    }


# ============================================================================= replay


def replay(bag: Path, out: Path, moving: bool) -> dict:
    """One `jaxscan replay` process: its wall time, what it printed, and summary.json."""
    command = [
        str(JAXSCAN),
        "replay",
        "--input",
        str(bag),
        "--out",
        str(out),
        "--target-size",
        str(EDGE),
        "--no-progress",
    ] + (["--moving"] if moving else [])
    load = os.getloadavg()[0]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - start
    row = {
        "command": " ".join(command),
        "returncode": done.returncode,
        "process_wall_s": wall,
        "load_average_before": load,
        "stderr_tail": done.stderr.strip().splitlines()[-4:],
    }
    if done.returncode == 0:
        row["summary"] = json.loads((out / "summary.json").read_text())
    return row


def estimate_errors(entry: dict, case: Case, t: float) -> dict:
    """An estimate of summary.json (final_estimate or initial_estimate) against the truth
    at time t (s from the first scan)."""
    R_true, c_true = case.pose(np.array([t]))
    R_est = Rotation.from_quat(entry["orientation_xyzw"]).as_matrix()
    return {
        "orientation_deg": orientation_error_deg(R_est, R_true[0]),
        "position_mm": 1e3 * float(np.linalg.norm(np.asarray(entry["position_m"]) - c_true[0])),
        "size_pct": 100.0 * (entry["size_m"] / EDGE - 1.0) if entry.get("size_m") else None,
    }


def estimate_difference(a: dict, b: dict) -> dict:
    """Max differences of two final estimates (ROS 1 vs ROS 2)."""
    Ra = Rotation.from_quat(a["orientation_xyzw"])
    Rb = Rotation.from_quat(b["orientation_xyzw"])
    return {
        "position_m": float(np.max(np.abs(np.subtract(a["position_m"], b["position_m"])))),
        "orientation_rad": float((Ra.inv() * Rb).magnitude()),
        "quaternion_max_abs": float(
            np.max(np.abs(np.subtract(a["orientation_xyzw"], b["orientation_xyzw"])))
        ),
        "size_m": abs(a["size_m"] - b["size_m"]),
    }


def run_case(case: Case, work: Path) -> dict:
    scans = simulate(case)
    row = {
        "case": asdict(case),
        "faces": faces_facing(case),
        "vertices_swept": vertices_swept(case),
    }
    row.update({k: v for k, v in scans.items() if not isinstance(v, np.ndarray | np.floating)})
    ros1_bag = work / f"{case.name}.bag"
    ros2_bag = work / f"{case.name}_ros2"
    start = time.perf_counter()
    row["encoded_ros1"] = write_bag(ros1_bag, case, scans, ros1=True)
    row["encoded_ros2"] = write_bag(ros2_bag, case, scans, ros1=False)
    row["bag_write_s"] = time.perf_counter() - start
    runs = {
        "ros1_a": replay(ros1_bag, work / f"{case.name}_out_ros1_a", case.moving),
        "ros1_b": replay(ros1_bag, work / f"{case.name}_out_ros1_b", case.moving),
        "ros2_a": replay(ros2_bag, work / f"{case.name}_out_ros2_a", case.moving),
    }
    row["runs"] = runs
    ok = all(r["returncode"] == 0 for r in runs.values())
    row["ok"] = ok
    if not ok:
        return row
    summary = runs["ros1_b"]["summary"]
    final = summary["final_estimate"]
    row["final"] = estimate_errors(final, case, final["time_s"])
    row["final_summary"] = {
        "orientation_deg": summary["final_orientation_error_deg"],
        "position_mm": 1e3 * summary["final_position_error_m"],
        "size_pct": 100.0 * summary["final_size_error_rel"],
    }
    initial = summary["initial_estimate"]
    row["initial_method"] = initial["method"]
    row["initial"] = estimate_errors(initial, case, 0.0)
    row["no_return_ros1"] = runs["ros1_b"]["summary"]["no_return"]
    row["no_return_ros2"] = runs["ros2_a"]["summary"]["no_return"]
    row["ros1_vs_ros2"] = estimate_difference(final, runs["ros2_a"]["summary"]["final_estimate"])
    row["ros1_a_vs_b"] = estimate_difference(final, runs["ros1_a"]["summary"]["final_estimate"])
    return row


# ============================================================================= report


def _median(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(values)) if values else float("nan")


def _git_commit() -> str:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "jaxscan"],
            capture_output=True,
            text=True,
            cwd=REPO,
        ).stdout.strip()
        return commit + (" (jaxscan/ has uncommitted edits)" if dirty else "")
    except OSError:
        return "unknown"


def _final_ok(r: dict) -> bool:
    f = r["final"]
    return (
        f["orientation_deg"] <= GOAL_ORIENTATION_DEG
        and f["position_mm"] <= GOAL_POSITION_MM
        and abs(f["size_pct"]) <= GOAL_SIZE_PCT
    )


def _initial_ok(r: dict) -> bool:
    i = r["initial"]
    return (
        i["orientation_deg"] <= GOAL_INITIAL_ORIENTATION_DEG
        and i["position_mm"] <= GOAL_INITIAL_POSITION_MM
    )


def _goals(rows: list[dict]) -> dict:
    """How many of the rows meet each goal of issue 21 ("k/n")."""
    good = [r for r in rows if r.get("ok")]

    def share(test):
        return f"{sum(1 for r in good if test(r))}/{len(good)}"

    return {
        "final orientation <= 1 deg": share(
            lambda r: r["final"]["orientation_deg"] <= GOAL_ORIENTATION_DEG
        ),
        "final position <= 2 mm": share(lambda r: r["final"]["position_mm"] <= GOAL_POSITION_MM),
        "final |size| <= 1 %": share(lambda r: abs(r["final"]["size_pct"]) <= GOAL_SIZE_PCT),
        "all three final goals": share(_final_ok),
        "first estimate <= 10 deg": share(
            lambda r: r["initial"]["orientation_deg"] <= GOAL_INITIAL_ORIENTATION_DEG
        ),
        "first estimate <= 1 cm": share(
            lambda r: r["initial"]["position_mm"] <= GOAL_INITIAL_POSITION_MM
        ),
        "2nd run, summary wall <= 2 s": share(
            lambda r: r["runs"]["ros1_b"]["summary"]["wall_time_s"] <= GOAL_WALL_S
        ),
        "2nd run, process wall <= 2 s": share(
            lambda r: r["runs"]["ros1_b"]["process_wall_s"] <= GOAL_WALL_S
        ),
        "ROS 1 == ROS 2 (bitwise)": share(
            lambda r: (
                r["ros1_vs_ros2"]["position_m"] == 0.0
                and r["ros1_vs_ros2"]["quaternion_max_abs"] == 0.0
                and r["ros1_vs_ros2"]["size_m"] == 0.0
            )
        ),
    }


def _medians(rows: list[dict]) -> dict:
    good = [r for r in rows if r.get("ok")]
    runs = [r["runs"] for r in good]
    return {
        "cases": len(good),
        "final_orientation_deg": _median([r["final"]["orientation_deg"] for r in good]),
        "final_position_mm": _median([r["final"]["position_mm"] for r in good]),
        "final_abs_size_pct": _median([abs(r["final"]["size_pct"]) for r in good]),
        "initial_orientation_deg": _median([r["initial"]["orientation_deg"] for r in good]),
        "initial_position_mm": _median([r["initial"]["position_mm"] for r in good]),
        "process_wall_first_s": _median([x["ros1_a"]["process_wall_s"] for x in runs]),
        "process_wall_second_s": _median([x["ros1_b"]["process_wall_s"] for x in runs]),
        "summary_wall_first_s": _median([x["ros1_a"]["summary"]["wall_time_s"] for x in runs]),
        "summary_wall_second_s": _median([x["ros1_b"]["summary"]["wall_time_s"] for x in runs]),
    }


def _groups(rows: list[dict]) -> dict[str, list[dict]]:
    """The still rows by what the bag shows: all, by faces facing the laser, by sweep."""
    groups = {"all still": rows}
    for faces in (1, 2, 3):
        groups[f"{faces} face(s)"] = [r for r in rows if r["faces"] == faces]
    groups["whole cube swept (8/8 corners)"] = [r for r in rows if r["vertices_swept"] == 8]
    groups["partly swept (< 8 corners)"] = [r for r in rows if r["vertices_swept"] < 8]
    return {name: group for name, group in groups.items() if group}


def _table(rows: list[dict]) -> list[str]:
    lines = [
        "| case | kind | faces (hit) | corners swept | dist (m) | az, el (deg) | cube readings "
        "(lines) | orient. (deg) | pos. (mm) | size (%) | summary.json: orient., pos., size | "
        "first: method, orient. (deg), pos. (mm), size (%) | wall 1st / 2nd, process (s) | "
        "wall 1st / 2nd, summary (s) | updates | ROS 1 vs 2: pos. (m), angle (rad), size (m) |",
        "|---" * 16 + "|",
    ]
    for r in rows:
        c = r["case"]
        head = (
            f"| {c['name']} | {c['kind']}{' (swept)' if c['swept_group'] else ''} | "
            f"{r['faces']} ({r['faces_hit']}) | {r['vertices_swept']}/8 | "
            f"{c['distance']:.3f} | {c['azimuth_deg']:+.1f}, {c['elevation_deg']:+.1f} | "
            f"{r['cube_readings']} ({r['cube_lines']}) |"
        )
        if not r.get("ok"):
            codes = {k: v["returncode"] for k, v in r["runs"].items()}
            lines.append(head + f" failed: return codes {codes} |" + " |" * 8)
            continue
        f, s, i = r["final"], r["final_summary"], r["initial"]
        runs = r["runs"]
        d = r["ros1_vs_ros2"]
        lines.append(
            head + f" {f['orientation_deg']:.3f} | {f['position_mm']:.2f} | {f['size_pct']:+.2f} |"
            f" {s['orientation_deg']:.3f}, {s['position_mm']:.2f}, {s['size_pct']:+.2f} |"
            f" {r['initial_method']}, {i['orientation_deg']:.2f}, {i['position_mm']:.1f}, "
            f"{i['size_pct']:+.1f} |"
            f" {runs['ros1_a']['process_wall_s']:.1f} / {runs['ros1_b']['process_wall_s']:.1f} |"
            f" {runs['ros1_a']['summary']['wall_time_s']:.2f} / "
            f"{runs['ros1_b']['summary']['wall_time_s']:.2f} |"
            f" {runs['ros1_b']['summary']['n_updates']} |"
            f" {d['position_m']:.1e}, {d['orientation_rad']:.1e}, {d['size_m']:.1e} |"
        )
    return lines


def _summary_table(groups: dict) -> list[str]:
    lines = [
        "| cases | n | final orient. (deg) | final pos. (mm) | final abs size (%) | "
        "first orient. (deg) | first pos. (mm) | all final goals | first-estimate goals | "
        "wall 2nd, summary (s) | wall 2nd, process (s) |",
        "|---" * 11 + "|",
    ]
    for name, group in groups.items():
        m = _medians(group)
        good = [r for r in group if r.get("ok")]
        lines.append(
            f"| {name} | {m['cases']} | {m['final_orientation_deg']:.3f} | "
            f"{m['final_position_mm']:.2f} | {m['final_abs_size_pct']:.2f} | "
            f"{m['initial_orientation_deg']:.2f} | {m['initial_position_mm']:.1f} | "
            f"{sum(map(_final_ok, good))}/{len(good)} | "
            f"{sum(map(_initial_ok, good))}/{len(good)} | "
            f"{m['summary_wall_second_s']:.2f} | {m['process_wall_second_s']:.1f} |"
        )
    return lines


def write_results(results: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "replay.json").write_text(json.dumps(results, indent=1) + "\n")
    still = [r for r in results["rows"] if not r["case"]["moving"]]
    moving = [r for r in results["rows"] if r["case"]["moving"]]
    g = results["goals_still"]
    runs = [run for r in results["rows"] for run in r["runs"].values()]
    loads = [run["load_average_before"] for run in runs]
    good = [r for r in results["rows"] if r.get("ok")]
    compiled = [
        r["case"]["name"]
        for r in good
        if r["runs"]["ros1_a"]["summary"]["wall_time_s"]
        > 2 * r["runs"]["ros1_b"]["summary"]["wall_time_s"]
    ]
    lines = [
        "# `jaxscan replay` on independently written ROS bags (issue 21)",
        "",
        f"{results['date']}, {results['machine']}, git {results['git_commit']}, jax "
        f"{results['jax']}, rosbags {results['rosbags']}; load average "
        f"{results['load_average_at_start']:.1f} at the start, "
        f"{results['load_average_at_end']:.1f} at the end. Generated by "
        f"`benchmarks/bench_replay.py{' --quick' if results['quick'] else ''}` "
        f"in {results['total_s'] / 60:.1f} min. Load average (1 min) before each replay: "
        f"{min(loads):.1f}-{max(loads):.1f} (the machine was shared; wall times include that).",
        "",
        "Bags (module docstring): UBG-04LX-like scanner (683 readings a scan, 28 ms a "
        "revolution) nodding +-10 deg (2 s period) about its y axis, a 0.1 m cube in a "
        "4 m x 4 m room, noise of thesis tables 5.1/5.2 (b_01 = 0), 1 mm quantisation, 0.5 % "
        "drop-outs, no return above 80 deg incidence; 4 s each; ROS 1 (NaN and SCIP error "
        "codes) and ROS 2 mcap (+inf). Replayed with `jaxscan replay --input BAG --out DIR "
        "--target-size 0.1 --no-progress` (defaults otherwise). Errors: computed here against "
        "this script's truth (orientation modulo the cube's 24 rotations), of the second "
        "ROS 1 run; 'summary.json' is its own final error. faces: normals within 80 deg of "
        "the direction to the laser (hit: faces with >= 20 valid readings). corners swept: "
        "corners of the cube the tilting scan plane passes over. kind '(swept)': drawn until "
        "all 8 are. first: summary.json initial_estimate against the truth. Wall: 'process' "
        "= the whole `jaxscan replay` process, 'summary' = summary.json wall_time_s (bag "
        "reading + observer; what the CLI prints as wall); 1st and 2nd = two runs on the same "
        "bag, persistent compilation cache on. updates: summary.json n_updates.",
        "",
        "## Still targets",
        "",
        *_table(still),
        "",
        "Medians and goals met (final <= 1 deg, 2 mm, 1 %; first <= 10 deg, 1 cm):",
        "",
        *_summary_table(_groups(still)),
        "",
        "Goals over all still cases: " + "; ".join(f"{k}: {v}" for k, v in g.items()) + ".",
        "",
    ]
    if moving:
        lines += [
            "## Moving targets (`--moving`; errors against the truth at the final step's time)",
            "",
            *_table(moving),
            "",
        ]
    lines += [
        f"First runs that compiled (summary wall > 2x the second run's): {len(compiled)} of "
        f"{len(good)} ({', '.join(compiled)}); the others found their programs in the cache. "
        "The observer's scan length is the bag's update count rounded up to 2^k x (1, 1.25, "
        "1.5, 1.75) (`jaxscan.replay.update_slots`), so a bag whose count falls in a new "
        "length compiles it; programs shaped by other per-bag counts (e.g. the first "
        "estimate's bias compensation on the first sweep's points) may compile too.",
        "",
        f"First replay of the benchmark: process {results['first_replay_process_s']:.1f} s "
        f"(JAX cache folder at the start: {results['first_replay_note']}).",
        "",
    ]
    (out / "replay.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3 cases, no moving ones")
    parser.add_argument("--work", help="folder for the bags and replay outputs (default /tmp)")
    parser.add_argument("--results", default=str(HERE / "results"), help="where replay.json/.md go")
    parser.add_argument(
        "--bags",
        metavar="CASES",
        help="only write the bags of these cases of the full run (e.g. case09,case19, or "
        "all) into --work; no replay, no results",
    )
    parser.add_argument(
        "--noise-free",
        action="store_true",
        help="with --bags: exact ranges (no bias, sigma, quantisation or drop-outs), to tell "
        "the observer's errors from the noise's",
    )
    args = parser.parse_args()
    if args.noise_free and not args.bags:
        parser.error("--noise-free needs --bags (the benchmark itself is always noisy)")
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_replay_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"bags and outputs in {work}", flush=True)
    # (kind, count, swept): random placements as drawn, cubes turned to show 1 or 2 faces,
    # and placements redrawn until the whole cube is swept.
    if args.quick and not args.bags:
        plan = [("one_face", 1, False), ("two_face", 1, False), ("random", 1, False)]
    else:
        plan = [
            ("random", 8, False),
            ("one_face", 3, False),
            ("two_face", 3, False),
            ("one_face", 2, True),
            ("two_face", 2, True),
            ("random", 2, True),
            ("moving_rotation", 1, True),
            ("moving_translation", 1, True),
        ]
    cases = []
    seed = 0
    for kind, count, swept in plan:
        for _ in range(count):
            seed += 1
            cases.append(place(f"case{seed:02d}", kind, seed, swept))
    if args.bags:
        wanted = [c.name for c in cases] if args.bags == "all" else args.bags.split(",")
        unknown = sorted(set(wanted) - {c.name for c in cases})
        if unknown:
            parser.error(f"--bags: no case {', '.join(unknown)} (case01..case{seed:02d})")
        suffix = "_noise_free" if args.noise_free else ""
        for case in cases:
            if case.name in wanted:
                scans = simulate(case, noise=not args.noise_free)
                for ros1, path in (
                    (True, f"{case.name}{suffix}.bag"),
                    (False, f"{case.name}{suffix}_ros2"),
                ):
                    write_bag(work / path, case, scans, ros1=ros1)
                print(
                    f"{work / case.name}{suffix}.bag, {work / case.name}{suffix}_ros2: "
                    f"{case.kind}, {case.distance:.3f} m, truth {json.dumps(asdict(case))}"
                )
        return
    import importlib.metadata

    started = time.perf_counter()
    load_at_start = os.getloadavg()[0]
    commit = _git_commit()
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "jaxscan" / "jax"
    note = f"{cache} {'exists' if cache.exists() else 'absent'}"
    rows = []
    for case in cases:
        row = run_case(case, work)
        rows.append(row)
        brief = {
            "case": case.name,
            "kind": case.kind,
            "faces": row["faces"],
            "swept": row["vertices_swept"],
            "ok": row["ok"],
            **{k: row.get(k) for k in ("final", "initial", "ros1_vs_ros2")},
            "walls": [round(r["process_wall_s"], 2) for r in row["runs"].values()],
        }
        print(json.dumps(brief), flush=True)
    still = [r for r in rows if not r["case"]["moving"]]
    results = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "git_commit": commit,
        "git_commit_at_end": _git_commit(),
        "jax": importlib.metadata.version("jax"),
        "rosbags": importlib.metadata.version("rosbags"),
        "quick": args.quick,
        "load_average_at_start": load_at_start,
        "load_average_at_end": os.getloadavg()[0],
        "work": str(work),
        "first_replay_note": note,
        "first_replay_process_s": rows[0]["runs"]["ros1_a"]["process_wall_s"],
        "total_s": time.perf_counter() - started,
        "medians_still": {name: _medians(g) for name, g in _groups(still).items()},
        "goals_still": _goals(still),
        "rows": rows,
    }
    write_results(results, Path(args.results))
    print(f"wrote {args.results}/replay.json and replay.md", flush=True)


if __name__ == "__main__":
    sys.exit(main())
