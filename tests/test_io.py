"""Tests of the recording format (`jaxscan.io`): round trips, rays, and bad input."""

import json
import math
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import io, lie, scanner

CONFIG = scanner.hokuyo_ubg04lx(n_scans=32, rev_per_s=10.0, half_fov=2.2, sweep_time=0.25)
N = 150


def simulated(dtype=np.float64, *, truth: bool = True, seed: int = 0) -> io.Recording:
    """A recording of the simulated scanner: NaN out of view and at a few drop-outs."""
    rng = np.random.default_rng(seed)
    steps = np.arange(N)
    view = np.asarray(scanner.in_view(CONFIG, steps))
    ranges = np.where(view, rng.uniform(0.2, 3.0, N), np.nan).astype(dtype)
    ranges[[3, 40, 41]] = np.nan
    target_pose = None
    if truth:
        rotvec = np.outer(steps * 0.01, [0.1, 0.2, 0.3])
        position = np.outer(steps * 1e-3, [1.0, 0.0, 0.0]) + [0.5, 0.0, 0.0]
        target_pose = np.asarray(lie.make_pose(lie.so3_exp(rotvec), position), dtype=dtype)
    return io.recording_from_scanner(
        CONFIG,
        ranges,
        target_pose=target_pose,
        target_size=0.1 if truth else None,
        metadata={"source": "test", "seed": seed, "nested": {"gains": (1.0, 2.5)}},
    )


def bits(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x).tobytes()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("truth", [True, False])
def test_round_trip_is_bitwise(tmp_path, dtype, truth):
    recording = simulated(dtype, truth=truth)
    path = io.write_recording(tmp_path / "run.npz", recording)
    back = io.read_recording(path)
    assert back.scanner == recording.scanner
    for name in (
        "times",
        "ranges",
        "scan_angle",
        "in_view",
        "sensor_position",
        "sensor_quaternion",
    ):
        a, b = getattr(recording, name), getattr(back, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert bits(a) == bits(b), name
    if truth:
        assert back.target_pose.dtype == np.dtype(dtype)
        assert bits(back.target_pose) == bits(recording.target_pose)
        assert back.target_size == 0.1
    else:
        assert back.target_pose is None and back.target_size is None
    assert back.metadata == {"source": "test", "seed": 0, "nested": {"gains": [1.0, 2.5]}}
    assert back.metadata == recording.metadata


def test_header_is_standard_json_with_inf_r_max(tmp_path):
    config = scanner.hokuyo_ubg04lx(n_scans=8, rev_per_s=5.0, half_fov=1.0, r_max=math.inf)
    recording = io.recording_from_scanner(config, np.full(8, np.nan))
    path = io.write_recording(tmp_path / "inf.npz", recording)
    with np.load(path, allow_pickle=False) as archive:
        header = json.loads(str(archive["header"]), parse_constant=pytest.fail)
    assert header["format"] == "jaxscan-recording" and header["version"] == 1
    assert header["scanner"]["r_max"] == "inf"
    assert header["arrays"] == list(io._REQUIRED)
    assert io.read_recording(path).scanner == config


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_recording_rays_match_the_scanner_bitwise(dtype):
    n = 100
    recording = io.recording_from_scanner(CONFIG, np.full(n, np.nan, dtype=dtype))
    origins, directions, view = io.recording_rays(recording)
    o, d, v = scanner.rays(CONFIG, jnp.arange(n, dtype=jnp.int32), dtype=dtype)
    assert directions.dtype == dtype
    assert bits(np.asarray(origins)) == bits(np.asarray(o))
    assert bits(np.asarray(directions)) == bits(np.asarray(d))
    assert np.array_equal(view, v)


def test_recording_rays_direction_convention():
    # psi = 0 looks along x of {A}; psi = pi/2 along -y; then the sensor rotation applies.
    q = np.asarray(lie.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), jnp.pi / 2))
    recording = io.Recording(
        scanner=CONFIG,
        times=np.array([0.0, 1.0]),
        ranges=np.array([1.0, np.nan]),
        scan_angle=np.array([0.0, np.pi / 2]),
        in_view=np.array([True, True]),
        sensor_position=np.array([[1.0, 2.0, 3.0]] * 2),
        sensor_quaternion=np.stack([q, q]),
    )
    origins, directions, _ = io.recording_rays(recording)
    np.testing.assert_allclose(origins, [[1, 2, 3]] * 2)
    np.testing.assert_allclose(directions, [[0, 1, 0], [1, 0, 0]], atol=1e-15)


def test_recording_is_read_only():
    recording = simulated()
    with pytest.raises(ValueError):
        recording.ranges[0] = 1.0
    with pytest.raises(AttributeError):
        recording.times = np.zeros(3)


# --------------------------------------------------------------------------- bad input


def entries(recording: io.Recording) -> dict:
    """The .npz entries write_recording would produce, as a mutable dict."""
    header = io._header(recording)
    out = {name: np.array(getattr(recording, name)) for name in header["arrays"]}
    out["header"] = header
    return out


def save(path, items: dict) -> str:
    items = dict(items)
    header = items.pop("header", None)
    if header is not None:
        items["header"] = np.array(header if isinstance(header, str) else json.dumps(header))
    np.savez(path, **items)
    return str(path)


def case_missing(name):
    def edit(e):
        del e[name]

    return edit


def case_header(**changes):
    def edit(e):
        e["header"].update(changes)

    return edit


def set_item(name, index, value):
    def edit(e):
        e[name][index] = value

    return edit


def replace(name, value):
    def edit(e):
        e[name] = value

    return edit


def non_monotonic(e):
    e["times"][10] = e["times"][9]


def non_unit(e):
    e["sensor_quaternion"][7] *= 1.01


def bad_rotation(e):
    e["target_pose"][4, 0, 1] += 0.1


BAD = {
    "missing times": (case_missing("times"), "times"),
    "missing ranges": (case_missing("ranges"), "ranges"),
    "missing scan_angle": (case_missing("scan_angle"), "scan_angle"),
    "missing in_view": (case_missing("in_view"), "in_view"),
    "missing sensor_position": (case_missing("sensor_position"), "sensor_position"),
    "missing sensor_quaternion": (case_missing("sensor_quaternion"), "sensor_quaternion"),
    "missing target_pose": (case_missing("target_pose"), "target_pose"),
    "missing header": (case_missing("header"), "header"),
    "short ranges": (lambda e: e.update(ranges=e["ranges"][:-1]), "ranges"),
    "short sensor_position": (
        lambda e: e.update(sensor_position=e["sensor_position"][:-2]),
        "sensor_position",
    ),
    "short target_pose": (lambda e: e.update(target_pose=e["target_pose"][1:]), "target_pose"),
    "n_steps": (case_header(n_steps=N + 1), "n_steps"),
    "non-monotonic times": (non_monotonic, "times"),
    "NaN time": (set_item("times", 5, np.nan), "times"),
    "NaN sensor_position": (set_item("sensor_position", (12, 1), np.nan), "sensor_position"),
    "NaN sensor_quaternion": (set_item("sensor_quaternion", (3, 0), np.nan), "sensor_quaternion"),
    "non-unit quaternion": (non_unit, "sensor_quaternion"),
    "NaN target_pose": (set_item("target_pose", (2, 0, 3), np.nan), "target_pose"),
    "not a rotation": (bad_rotation, "target_pose"),
    "bad last row": (set_item("target_pose", (2, 3, 0), 1.0), "target_pose"),
    "inf range": (set_item("ranges", 0, np.inf), "ranges"),
    "negative range": (set_item("ranges", 0, -1.0), "ranges"),
    "measured out of view": (set_item("ranges", 30, 1.0), "ranges"),
    "in_view not bool": (lambda e: e.update(in_view=e["in_view"].astype(float)), "in_view"),
    "NaN scan_angle": (set_item("scan_angle", 1, np.nan), "scan_angle"),
    "version": (case_header(version=2), "version"),
    "format": (case_header(format="something-else"), "format"),
    "scanner field": (lambda e: e["header"]["scanner"].update(n_scans=1), "n_scans"),
    "unknown scanner field": (lambda e: e["header"]["scanner"].update(colour=1), "scanner"),
    "units": (lambda e: e["header"]["units"].update(ranges="mm"), "units.ranges"),
    "unlisted array": (replace("extra", np.zeros(3)), "extra"),
    "unknown listed array": (case_header(arrays=[*io._REQUIRED, "colour"]), "arrays"),
    "target_size": (case_header(target_size=-1.0), "target_size"),
    "metadata": (case_header(metadata=[1, 2]), "metadata"),
    "header not JSON": (replace("header", "{not json"), "header"),
}


def test_rotation_checks_match_batched_linear_algebra(rng):
    # The target poses' rotation check, elementwise over the poses: max |R R^T - I| and det
    # as NumPy's batched matmul and LAPACK's det give them (rotations, a scaled one, a
    # reflection, random matrices).
    R = np.array(lie.quat_to_matrix(rng.normal(size=(300, 4))), dtype=np.float64)
    R[5] *= 1.01
    R[7, 0] *= -1.0
    R[10:20] = rng.normal(size=(10, 3, 3))
    expected = np.max(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)), axis=(-1, -2))
    np.testing.assert_allclose(io._orthonormality_error(R), expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(io._determinant(R), np.linalg.det(R), rtol=1e-12, atol=1e-14)
    assert np.sum(io._determinant(R[:10]) < 0) == 1


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_file_raises_naming_file_and_field(tmp_path, case):
    edit, field = BAD[case]
    items = entries(simulated())
    edit(items)
    path = save(tmp_path / "bad.npz", items)
    with pytest.raises(ValueError) as info:
        io.read_recording(path)
    message = str(info.value)
    assert str(path) in message, message
    assert field in message, message


@pytest.mark.parametrize("fraction", [0.5, 0.9, 0.02])
def test_truncated_file_raises_naming_the_file(tmp_path, fraction):
    path = io.write_recording(tmp_path / "run.npz", simulated())
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(ValueError, match=str(cut)):
        io.read_recording(cut)


def test_corrupt_member_raises_naming_the_file(tmp_path):
    path = io.write_recording(tmp_path / "run.npz", simulated())
    data = bytearray(path.read_bytes())
    # Flip bytes in the middle of the compressed data of the first members.
    for k in range(200, 260):
        data[k] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=str(bad)):
        io.read_recording(bad)


def test_not_an_archive_and_missing_file(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(ValueError, match=str(text)):
        io.read_recording(text)
    with pytest.raises(FileNotFoundError):
        io.read_recording(tmp_path / "nothing.npz")


def test_pickled_entries_are_refused(tmp_path):
    items = entries(simulated())
    items["times"] = np.array([object()] * N, dtype=object)
    path = tmp_path / "pickle.npz"
    save(path, items)
    with pytest.raises(ValueError, match=str(path)):
        io.read_recording(path)
    assert zipfile.is_zipfile(path)


def test_construction_validates_and_names_the_field():
    good = simulated()
    with pytest.raises(ValueError, match="Recording.metadata"):
        io.Recording(**{**vars(good), "metadata": {"x": object()}})
    with pytest.raises(ValueError, match="Recording.scanner"):
        io.Recording(**{**vars(good), "scanner": {"n_scans": 32}})
    with pytest.raises(ValueError, match="Recording.times"):
        io.Recording(**{**vars(good), "times": good.times[::-1]})


def test_failed_write_leaves_no_file(tmp_path):
    with pytest.raises(ValueError):
        io.write_recording(tmp_path / "x.npz", "not a recording")
    assert list(tmp_path.iterdir()) == []
