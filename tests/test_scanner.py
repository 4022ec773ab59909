"""jaxscan.scanner: mirror timing and angles, field of view, panning pose, config validation."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import kinematics as km
from jaxscan import lie
from jaxscan import scanner as sc

PRESET = sc.hokuyo_ubg04lx()
SMALL = sc.hokuyo_ubg04lx(n_scans=24, rev_per_s=10.0, sweep_time=0.5, n_loops=3)

step_time = jax.jit(sc.step_time, static_argnums=0, static_argnames="dtype")
scan_angle = jax.jit(sc.scan_angle, static_argnums=0, static_argnames="dtype")
in_view = jax.jit(sc.in_view, static_argnums=0, static_argnames="dtype")
direction_sensor = jax.jit(sc.direction_sensor, static_argnums=0, static_argnames="dtype")
direction_world = jax.jit(sc.direction_world, static_argnums=0, static_argnames="dtype")
sensor_pose = jax.jit(sc.sensor_pose, static_argnums=0, static_argnames="dtype")
rays = jax.jit(sc.rays, static_argnums=0, static_argnames="dtype")


def test_preset_values():
    c = PRESET
    assert c.n_scans == 1024
    assert c.half_fov == pytest.approx(math.radians(120))
    assert c.rev_per_s == pytest.approx(1 / 0.028)
    assert (c.r_min, c.r_max) == (0.02, 5.6)
    assert c.pan_half_angle == pytest.approx(math.radians(12))
    assert c.pan_axis == (0.0, 1.0, 0.0) and c.position == (0.0, 0.0, 0.0)
    assert c.dt == pytest.approx(0.028 / 1024)
    assert c.d_theta == pytest.approx(2 * math.pi / 1024)
    assert c.in_view_per_rev == 683
    assert c.steps_per_sweep == round(1.0 / c.dt) == 36571
    assert c.n_steps == 2 * 36571


def test_first_in_view_direction_is_at_minus_theta():
    c = PRESET
    theta = c.half_fov
    k = jnp.array([0, c.n_scans, 5 * c.n_scans])  # first step of three revolutions
    np.testing.assert_allclose(scan_angle(c, k), -theta, atol=1e-15)
    expected = [math.cos(-theta), -math.sin(-theta), 0.0]
    np.testing.assert_allclose(direction_sensor(c, k), np.tile(expected, (3, 1)), atol=1e-15)
    assert np.all(in_view(c, k))


def test_consecutive_steps_are_d_theta_apart():
    c = PRESET
    k = jnp.arange(c.n_scans)
    psi = np.asarray(scan_angle(c, k))
    np.testing.assert_allclose(np.diff(psi), c.d_theta, atol=1e-13)
    d = np.asarray(direction_sensor(c, k))
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(d[:, 2], 0.0)
    cos = np.sum(d[1:] * d[:-1], axis=-1)
    np.testing.assert_allclose(cos, math.cos(c.d_theta), atol=1e-14)
    # psi turns the beam from +y towards -y across the front (x), as (cos psi, -sin psi, 0).
    assert d[0, 1] > 0 and d[c.in_view_per_rev - 1, 1] < 0


def test_in_view_steps_per_revolution():
    c = PRESET
    k = jnp.arange(3 * c.n_scans)
    mask = np.asarray(in_view(c, k)).reshape(3, c.n_scans)
    np.testing.assert_array_equal(mask.sum(axis=1), 683)
    # The in-view steps are the first 683 of each revolution, with psi <= theta.
    np.testing.assert_array_equal(mask[:, :683], True)
    psi = np.asarray(scan_angle(c, k)).reshape(3, c.n_scans)
    np.testing.assert_array_equal(mask, psi <= c.half_fov)


@pytest.mark.parametrize(
    "half_fov, n_scans, expected",
    [
        (math.pi / 2, 4, 3),  # psi = -90, 0, 90 deg: the edge beam counts
        (math.pi, 8, 8),  # full circle: every mirror position
        (math.radians(135), 1080, 811),
        (1e-3, 4, 1),  # only psi = -theta
    ],
)
def test_in_view_edge_cases(half_fov, n_scans, expected):
    c = sc.hokuyo_ubg04lx(half_fov=half_fov, n_scans=n_scans)
    assert c.in_view_per_rev == expected
    assert int(np.sum(sc.in_view(c, jnp.arange(n_scans)))) == expected


def test_times_are_one_mirror_step_apart():
    c = PRESET
    k = jnp.arange(0, 5000)
    t = np.asarray(step_time(c, k))
    assert t[0] == 0.0
    np.testing.assert_allclose(np.diff(t), 1.0 / (c.n_scans * c.rev_per_s), rtol=1e-9)
    # One revolution takes 28 ms.
    np.testing.assert_allclose(step_time(c, jnp.array(c.n_scans)), 0.028, rtol=1e-12)


def pan_angle(quaternion) -> np.ndarray:
    """Signed rotation angle about inertial y of quaternions that rotate about y."""
    rv = np.asarray(lie.quat_to_rotvec(quaternion))
    np.testing.assert_allclose(rv[..., [0, 2]], 0.0, atol=1e-15)
    return rv[..., 1]


@pytest.mark.parametrize("config", [PRESET, SMALL], ids=["preset", "small"])
def test_pan_reaches_plus_minus_phi_at_sweep_ends(config):
    m, phi = config.steps_per_sweep, config.pan_half_angle
    k = jnp.array([0, m - 1, m, 2 * m - 1, 2 * m, 3 * m - 1])
    q = sensor_pose(config, k).quaternion
    np.testing.assert_allclose(pan_angle(q), [-phi, phi, phi, -phi, -phi, phi], atol=1e-14)
    # At the ends the quaternion is exactly (cos(phi/2), 0, -/+sin(phi/2), 0) (THESIS-NOTES).
    np.testing.assert_allclose(q[0], [math.cos(phi / 2), 0.0, -math.sin(phi / 2), 0.0], atol=1e-15)
    np.testing.assert_allclose(q[1], [math.cos(phi / 2), 0.0, math.sin(phi / 2), 0.0], atol=1e-15)
    # Monotone and uniform in angle over the first sweep (slerp: constant angular rate).
    sweep = pan_angle(sensor_pose(config, jnp.arange(m)).quaternion)
    np.testing.assert_allclose(np.diff(sweep), 2 * phi / (m - 1), atol=1e-12)


@pytest.mark.parametrize("config", [PRESET, SMALL], ids=["preset", "small"])
def test_sensor_pose_equals_back_and_forth_table(config):
    axis = jnp.asarray(config.pan_axis)
    phi = jnp.asarray(config.pan_half_angle)
    position = jnp.asarray(config.position)
    first = km.Pose(position=position, quaternion=lie.axis_angle_to_quat(axis, -phi))
    last = km.Pose(position=position, quaternion=lie.axis_angle_to_quat(axis, phi))
    table = km.back_and_forth(km.interpolate(first, last, config.steps_per_sweep), config.n_loops)
    assert table.quaternion.shape == (config.n_steps, 4)
    pose = sensor_pose(config, jnp.arange(config.n_steps))
    # Same arithmetic per step; jit fusion may round differently in the last bit.
    np.testing.assert_allclose(pose.quaternion, table.quaternion, rtol=0, atol=4e-16)
    np.testing.assert_array_equal(pose.position, table.position)


def test_sensor_pose_is_periodic_past_n_steps():
    c = SMALL
    k = jnp.arange(c.n_steps)
    period = 2 * c.steps_per_sweep
    np.testing.assert_allclose(
        sensor_pose(c, k + 7 * period).quaternion, sensor_pose(c, k).quaternion, atol=1e-15
    )


def test_pan_about_another_axis_and_offset_position():
    c = sc.hokuyo_ubg04lx(pan_axis=(0.0, 0.0, 2.0), position=(0.1, -0.2, 0.3))
    pose = sensor_pose(c, jnp.array([0, c.steps_per_sweep]))
    np.testing.assert_allclose(
        lie.quat_to_rotvec(pose.quaternion),
        [[0, 0, -c.pan_half_angle], [0, 0, c.pan_half_angle]],
        atol=1e-15,
    )
    np.testing.assert_array_equal(pose.position, [[0.1, -0.2, 0.3]] * 2)


def test_direction_world_and_rays():
    c = SMALL
    k = jnp.arange(c.n_steps).reshape(6, -1)
    d_world = np.asarray(direction_world(c, k))
    assert d_world.shape == (*k.shape, 3)
    np.testing.assert_allclose(np.linalg.norm(d_world, axis=-1), 1.0, atol=1e-14)
    R = np.asarray(lie.quat_to_matrix(sensor_pose(c, k).quaternion))
    d_sensor = np.asarray(direction_sensor(c, k))
    np.testing.assert_allclose(d_world, np.einsum("...ij,...j->...i", R, d_sensor), atol=1e-14)
    origins, directions, mask = rays(c, k)
    np.testing.assert_array_equal(origins, np.broadcast_to(c.position, (*k.shape, 3)))
    np.testing.assert_allclose(directions, d_world, atol=1e-15)
    np.testing.assert_array_equal(mask, in_view(c, k))
    # Pan about y at angle a: the beam at psi = 0 points along (cos a, 0, -sin a).
    j0 = round(c.half_fov / c.d_theta)
    np.testing.assert_allclose(scan_angle(c, jnp.array(j0)), 0.0, atol=1e-14)
    a = -c.pan_half_angle + 2 * c.pan_half_angle * j0 / (c.steps_per_sweep - 1)
    np.testing.assert_allclose(
        direction_world(c, jnp.array(j0)), [math.cos(a), 0.0, -math.sin(a)], atol=1e-14
    )


def test_dtype_keyword():
    c = SMALL
    k = jnp.arange(40, dtype=jnp.int32)
    for fn in (step_time, scan_angle, direction_sensor, direction_world):
        assert fn(c, k, dtype=jnp.float32).dtype == jnp.float32
        assert fn(c, k).dtype == jnp.float64  # default float (x64 enabled in conftest)
    pose = sensor_pose(c, k, dtype=jnp.float32)
    assert pose.position.dtype == pose.quaternion.dtype == jnp.float32
    origins, directions, _ = rays(c, k, dtype=jnp.float32)
    assert origins.dtype == directions.dtype == jnp.float32
    np.testing.assert_allclose(
        direction_world(c, k, dtype=jnp.float32), direction_world(c, k), atol=1e-6
    )
    with pytest.raises(ValueError, match="step must be an integer"):
        sc.scan_angle(c, jnp.arange(3.0))
    with pytest.raises(ValueError, match="dtype"):
        sc.scan_angle(c, k, dtype=jnp.int32)


def test_config_is_hashable_and_a_static_jit_argument():
    a, b = sc.hokuyo_ubg04lx(), sc.hokuyo_ubg04lx()
    assert a == b and hash(a) == hash(b)
    assert a != SMALL
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.n_scans = 3
    traces = []

    @jax.jit
    def angle(k):
        return sc.scan_angle(a, k)

    f = jax.jit(
        lambda config, k: traces.append(config) or sc.scan_angle(config, k), static_argnums=0
    )
    k = jnp.arange(4)
    np.testing.assert_allclose(f(a, k), angle(k))
    f(b, k)  # equal config: cache hit, no retrace
    assert len(traces) == 1
    np.testing.assert_allclose(f(SMALL, k), -SMALL.half_fov + SMALL.d_theta * np.arange(4))
    assert len(traces) == 2


def test_config_normalises_types():
    c = sc.hokuyo_ubg04lx(n_scans=np.int64(512), pan_axis=[0, 2, 0], r_max=np.float32(4))
    assert type(c.n_scans) is int and c.n_scans == 512
    assert c.pan_axis == (0.0, 2.0, 0.0)
    assert type(c.r_max) is float
    hash(c)


BAD_FIELDS = [
    ("half_fov", 0.0),
    ("half_fov", -1.0),
    ("half_fov", 3.2),
    ("half_fov", float("nan")),
    ("n_scans", 1),
    ("n_scans", 1024.0),
    ("n_scans", True),
    ("rev_per_s", 0.0),
    ("rev_per_s", -5.0),
    ("rev_per_s", float("inf")),
    ("r_min", -0.01),
    ("r_min", float("inf")),
    ("r_max", 0.02),  # equal to r_min
    ("r_max", 0.01),
    ("r_max", "far"),
    ("pan_half_angle", -0.1),
    ("pan_half_angle", math.pi / 2),
    ("pan_axis", (0.0, 0.0, 0.0)),
    ("pan_axis", (0.0, 1.0)),
    ("pan_axis", (0.0, float("nan"), 1.0)),
    ("pan_axis", 1.0),
    ("sweep_time", 0.0),
    ("sweep_time", -1.0),
    ("n_loops", 0),
    ("n_loops", 1.5),
    ("position", (0.0, 0.0)),
    ("position", (float("inf"), 0.0, 0.0)),
]


@pytest.mark.parametrize("field, value", BAD_FIELDS, ids=[f"{f}={v!r}" for f, v in BAD_FIELDS])
def test_bad_config_field_raises(field, value):
    with pytest.raises(ValueError, match=rf"ScannerConfig\.{field} must") as err:
        sc.hokuyo_ubg04lx(**{field: value})
    assert "got" in str(err.value)


def test_unknown_override_raises():
    with pytest.raises(TypeError, match="n_scan"):
        sc.hokuyo_ubg04lx(n_scan=10)


def test_presets_from_the_data_sheets():
    scanner = sc
    ubg, urg, utm = (
        scanner.preset(n) for n in ("hokuyo_ubg04lx", "hokuyo_urg04lx", "hokuyo_utm30lx")
    )
    assert ubg == scanner.hokuyo_ubg04lx()  # the default preset is unchanged
    assert (urg.in_view_per_rev, urg.n_scans, urg.rev_per_s) == (683, 1024, 10.0)
    assert math.isclose(math.degrees(2 * urg.half_fov), 240.0)
    assert (urg.r_min, urg.r_max) == (0.06, 4.095)
    assert (utm.in_view_per_rev, utm.n_scans, utm.rev_per_s) == (1081, 1440, 40.0)
    assert math.isclose(math.degrees(2 * utm.half_fov), 270.0)
    assert (utm.r_min, utm.r_max) == (0.1, 30.0)
    # The thesis's mount for all; overrides apply.
    for c in (urg, utm):
        assert (c.pan_half_angle, c.sweep_time) == (ubg.pan_half_angle, ubg.sweep_time)
    assert scanner.hokuyo_utm30lx(n_scans=720).n_scans == 720
    assert sorted(scanner.PRESETS) == ["hokuyo_ubg04lx", "hokuyo_urg04lx", "hokuyo_utm30lx"]
    with pytest.raises(ValueError, match="allowed 'hokuyo_ubg04lx', 'hokuyo_urg04lx'"):
        scanner.preset("hokuyo_lx")
    with pytest.raises(TypeError, match="unknown fields"):
        scanner.hokuyo_urg04lx(colour=1)
