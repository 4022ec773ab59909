"""Tests of the range-noise model (thesis 5.1, eq. 5.1-5.4, tables 5.1/5.2)."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxscan import noise

DEG = math.pi / 180.0

# One jitted sampler for the whole file: a compiled call is cheaper than eager dispatch here.
sample = jax.jit(noise.sample, static_argnames="walk")


def zero_noise(**kwargs) -> noise.NoiseModel:
    """A model with mu = sigma = 0, so that sample() returns the true range plus the walk."""
    return noise.NoiseModel(a=np.zeros((5, 5)), b=np.zeros((5, 5)), **kwargs)


def mu_by_hand(r: float, t: float) -> float:
    """Eq. 5.2 with table 5.1, written out term by term."""
    return (
        -0.06529
        + 0.2024 * r
        + 0.2126 * t
        - 0.3074 * r**2
        - 0.1906 * r * t
        - 0.533 * t**2
        + 0.2053 * r**3
        + 0.0228 * r**2 * t
        + 0.4006 * r * t**2
        + 0.4629 * t**3
        - 0.04912 * r**4
        + 0.01455 * r**3 * t
        - 0.0716 * r**2 * t**2
        - 0.1791 * r * t**3
        - 0.1223 * t**4
    )


def sigma_by_hand(r: float, t: float, b01: float = 0.0) -> float:
    """Eq. 5.3 (b_40 for the printed a_40) with table 5.2, written out term by term."""
    return (
        0.001242
        + 0.00352 * r
        + b01 * t
        - 0.005138 * r**2
        + 0.006146 * r * t
        - 0.01128 * t**2
        + 0.004067 * r**3
        - 0.00626 * r**2 * t
        + 0.01021 * r * t**2
        + 0.01162 * t**3
        - 0.001092 * r**4
        + 0.001337 * r**3 * t
        - 0.0005068 * r**2 * t**2
        - 0.007316 * r * t**3
        - 0.002746 * t**4
    )


POINTS = [(0.25, 0.0), (0.5, 0.0), (0.5, 0.5), (1.0, 1.0), (1.75, 80 * DEG), (0.8, 0.3)]


@pytest.mark.parametrize(("r", "t"), POINTS)
def test_mean_and_std_equal_tables_by_hand(r, t):
    model = noise.hokuyo_ubg04lx()
    assert float(noise.mean(model, r, t)) == pytest.approx(mu_by_hand(r, t), abs=1e-14)
    expected = max(sigma_by_hand(r, t), 0.0)
    assert float(noise.std(model, r, t)) == pytest.approx(expected, abs=1e-14)
    printed = noise.hokuyo_ubg04lx(printed_b01=True)
    expected = max(sigma_by_hand(r, t, b01=0.2126), 0.0)
    assert float(noise.std(printed, r, t)) == pytest.approx(expected, abs=1e-14)


def test_thesis_notes_values_at_half_a_metre():
    # THESIS-NOTES: mean -18.3 mm head-on, -4.6 mm at 0.5 rad, +6.9 mm at 1 rad; sigma ~2.2 mm,
    # ~0.1 m with the printed b_01.
    model = noise.hokuyo_ubg04lx()
    mu = noise.mean(model, 0.5, jnp.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(np.asarray(mu), [-0.0183, -0.0046, 0.0069], atol=1e-4)
    assert float(noise.std(model, 0.5, 0.5)) == pytest.approx(0.0022, abs=1e-4)
    assert float(noise.std(noise.hokuyo_ubg04lx(printed_b01=True), 0.5, 0.5)) > 0.1


def test_b01_default_zero_and_printed_option():
    assert float(noise.hokuyo_ubg04lx().b[0, 1]) == 0.0
    assert float(noise.hokuyo_ubg04lx(printed_b01=True).b[0, 1]) == 0.2126
    np.testing.assert_array_equal(
        np.asarray(noise.hokuyo_ubg04lx().a), np.asarray(noise.hokuyo_ubg04lx(printed_b01=True).a)
    )


def test_std_clipped_at_zero_where_polynomial_negative():
    b = np.zeros((5, 5))
    b[0, 0] = 0.002
    b[1, 0] = -0.004  # sigma = 0.002 - 0.004 r: negative beyond r = 0.5 m
    model = noise.NoiseModel(a=np.zeros((5, 5)), b=b)
    r = jnp.array([0.25, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(np.asarray(noise.std(model, r, 0.0)), [0.001, 0.0, 0.0, 0.0])
    # The Hokuyo table itself goes negative at 1.75 m and 80 deg (inside the drop-out region).
    assert sigma_by_hand(1.75, 80 * DEG) < 0
    assert float(noise.std(noise.hokuyo_ubg04lx(), 1.75, 80 * DEG)) == 0.0


@settings(deadline=None, max_examples=50)
@given(
    st.floats(0.0, 6.0, allow_nan=False),
    st.floats(0.0, math.pi / 2, allow_nan=False),
)
def test_mean_std_property_against_hand_sum(r, t):
    model = noise.hokuyo_ubg04lx()
    mu, sd = _mean_std_jit(model, jnp.asarray(r), jnp.asarray(t))
    assert float(mu) == pytest.approx(mu_by_hand(r, t), rel=1e-12, abs=1e-12)
    assert float(sd) == pytest.approx(max(sigma_by_hand(r, t), 0.0), rel=1e-12, abs=1e-12)


_mean_std_jit = jax.jit(lambda m, r, t: (noise.mean(m, r, t), noise.std(m, r, t)))


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_mean_std_broadcast_and_dtype(shape):
    model = noise.hokuyo_ubg04lx()
    r = jnp.full(shape, 0.5, jnp.float32)
    t = jnp.float32(0.3)
    for fn in (noise.mean, noise.std):
        out = fn(model, r, t)
        assert out.shape == shape and out.dtype == jnp.float32
        ref = fn(model, 0.5, 0.3)
        np.testing.assert_allclose(np.asarray(out), float(ref), rtol=1e-5)
    out = noise.mean(model, jnp.ones((4, 1)), jnp.linspace(0, 1, 3))
    assert out.shape == (4, 3) and out.dtype == jnp.float64


def test_sample_mean_and_std_within_four_standard_errors():
    model = noise.hokuyo_ubg04lx()
    points = jnp.array([(0.3, 0.1), (0.5, 0.0), (1.0, 0.7), (1.6, 60 * DEG)])
    n = 100_000
    r = jnp.broadcast_to(points[:, :1], (len(points), n))
    t = jnp.broadcast_to(points[:, 1:], (len(points), n))
    measured = jax.jit(noise.sample, static_argnames="walk")(
        model, jax.random.key(1), r, t, walk=False
    )
    err = np.asarray(measured - r)
    assert np.all(np.isfinite(err))
    mu = np.asarray(noise.mean(model, points[:, 0], points[:, 1]))
    sd = np.asarray(noise.std(model, points[:, 0], points[:, 1]))
    assert np.all(np.abs(err.mean(1) - mu) < 4 * sd / math.sqrt(n))
    # Standard error of the sample standard deviation of a Gaussian: sigma / sqrt(2 (n - 1)).
    assert np.all(np.abs(err.std(1, ddof=1) - sd) < 4 * sd / math.sqrt(2 * (n - 1)))


def test_sample_float32_in_float32_out():
    model = noise.hokuyo_ubg04lx()
    r = jnp.full((2, 64), 0.5, jnp.float32)
    t = jnp.full((2, 64), 0.2, jnp.float32)
    out = sample(model, jax.random.key(0), r, t)
    assert out.dtype == jnp.float32 and out.shape == (2, 64)
    ref = sample(model, jax.random.key(0), r.astype(jnp.float64), t.astype(jnp.float64))
    # float32 and float64 draw different normals; compare only the scale of the noise.
    assert np.all(np.abs(np.asarray(out) - 0.5) < 0.1)
    assert np.all(np.abs(np.asarray(ref) - 0.5) < 0.1)


def test_same_key_same_output_different_key_differs():
    model = noise.hokuyo_ubg04lx()
    r = jnp.full((3, 50), 0.5)
    t = jnp.full((3, 50), 0.4)
    a = sample(model, jax.random.key(7), r, t)
    b = sample(model, jax.random.key(7), r, t)
    c = sample(model, jax.random.key(8), r, t)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(a) != np.asarray(c))
    # Old-style raw keys work too, and the Gaussian part does not depend on `walk`.
    d = sample(model, jax.random.PRNGKey(7), r, t, walk=False)
    e = sample(noise.NoiseModel(a=model.a, b=model.b, walk_step=0.0), jax.random.PRNGKey(7), r, t)
    np.testing.assert_allclose(np.asarray(d), np.asarray(e), rtol=0, atol=1e-15)


def test_sample_under_jit_and_vmap_over_keys():
    model = noise.hokuyo_ubg04lx()
    keys = jax.random.split(jax.random.key(3), 4)
    r = jnp.full((2, 16), 0.5)
    t = jnp.zeros((2, 16))
    batched = jax.jit(jax.vmap(noise.sample, in_axes=(None, 0, None, None)))(model, keys, r, t)
    assert batched.shape == (4, 2, 16)
    for k in range(4):
        np.testing.assert_allclose(
            np.asarray(batched[k]), np.asarray(sample(model, keys[k], r, t)), atol=1e-15
        )


def _walk_of(model, key, shape):
    r = jnp.ones(shape)
    return np.asarray(sample(model, key, r, jnp.zeros(shape)) - r)


def test_walk_increments_are_exact_steps_and_restart_per_line():
    step = 1e-3
    model = zero_noise(walk_step=step)
    walk = _walk_of(model, jax.random.key(0), (200, 64))
    counts = walk / step
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    counts = np.round(counts)
    # Element 0 of each line holds one step (eq. 5.4 sums n = 1..nSteps): the walk restarts.
    assert set(np.unique(counts[:, 0])) == {-1.0, 1.0}
    assert set(np.unique(np.diff(counts, axis=-1))) == {-1.0, 1.0}
    # Equal probability of either sign.
    incr = np.diff(counts, axis=-1, prepend=0.0)
    assert abs(incr.mean()) < 4 / math.sqrt(incr.size)
    # The stand-alone walk gives the same numbers as the walk inside sample().
    _, key_walk = jax.random.split(jax.random.key(0))
    direct = noise.surface_walk(key_walk, (200, 64), step)
    np.testing.assert_allclose(np.asarray(direct), walk, atol=1e-12)


def test_walk_variance_grows_linearly():
    step = 1e-3
    lines, n = 20_000, 48
    walk = np.asarray(noise.surface_walk(jax.random.key(5), (lines, n), step)) / step
    var = walk.var(axis=0)
    k = np.arange(1, n + 1)
    # Var of a sum of k independent +-1 steps is k; sample variance has relative SE sqrt(2/N).
    assert np.all(np.abs(var / k - 1) < 4 * math.sqrt(2 / lines))
    assert abs(np.polyfit(k, var, 1)[0] - 1) < 0.05


def test_default_walk_step_gives_five_millimetre_peaks():
    # 50 mm / 3.1 mm per step ~ 16 steps: the mean extent (max - min) of the walk over windows
    # of 17 consecutive mirror steps should be ~5 mm, as section 5.1 describes.
    model = noise.hokuyo_ubg04lx()
    assert float(model.walk_step) == pytest.approx(0.9e-3)
    walk = np.asarray(noise.surface_walk(jax.random.key(2), (20_000, 17), model.walk_step))
    extent = (walk.max(-1) - walk.min(-1)).mean()
    assert extent == pytest.approx(5e-3, rel=0.05)


def test_scalar_shape_is_a_line_of_one_step():
    model = zero_noise(walk_step=1e-3)
    out = float(sample(model, jax.random.key(0), 1.0, 0.0))
    assert abs(abs(out - 1.0) - 1e-3) < 1e-12


def test_dropouts_exactly_where_the_rule_says():
    model = zero_noise(walk_step=0.0)
    inc = float(model.dropout_incidence)
    assert inc == pytest.approx(75 * DEG)
    r = jnp.array([0.5, 0.8, np.nextafter(0.8, 1.0), 1.0, 3.0])
    t = jnp.array([0.0, 60 * DEG, inc, np.nextafter(inc, 2.0), 80 * DEG, 90 * DEG])
    rr, tt = jnp.meshgrid(r, t, indexing="ij")
    out = np.asarray(sample(model, jax.random.key(0), rr, tt))
    expected_drop = (np.asarray(tt) > inc) & (np.asarray(rr) > 0.8)
    np.testing.assert_array_equal(np.isnan(out), expected_drop)
    np.testing.assert_array_equal(out[~expected_drop], np.asarray(rr)[~expected_drop])
    # Drop-outs off.
    off = zero_noise(walk_step=0.0, dropout_range=math.inf)
    assert not np.any(np.isnan(np.asarray(sample(off, jax.random.key(0), rr, tt))))


def test_out_of_range_measurements_are_nan():
    model = zero_noise(walk_step=0.0)
    r = jnp.array([0.0, 0.019, 0.02, 1.0, 5.6, 5.61, 10.0])
    out = np.asarray(sample(model, jax.random.key(0), r, jnp.zeros_like(r)))
    np.testing.assert_array_equal(np.isnan(out), [True, True, False, False, False, True, True])
    # The test is on the measured value: a true range just inside, pushed out by the bias.
    a = np.zeros((5, 5))
    a[0, 0] = 0.01
    biased = noise.NoiseModel(a=a, b=np.zeros((5, 5)), walk_step=0.0)
    out = np.asarray(sample(biased, jax.random.key(0), jnp.array([5.595, 0.011]), 0.0))
    np.testing.assert_array_equal(np.isnan(out), [True, False])


def test_nan_in_nan_out_with_finite_gradient():
    model = noise.hokuyo_ubg04lx()
    r = jnp.array([[0.5, jnp.nan, 0.6, jnp.inf], [jnp.nan, 0.7, 0.7, 0.7]])
    t = jnp.array([[0.1, 0.1, jnp.nan, 0.1], [jnp.nan, 0.2, 0.2, 0.2]])
    out = np.asarray(sample(model, jax.random.key(0), r, t))
    np.testing.assert_array_equal(
        np.isnan(out), [[False, True, True, True], [True, False, False, False]]
    )

    def loss(r, t):
        m = sample(model, jax.random.key(0), r, t)
        return jnp.sum(jnp.where(jnp.isnan(m), 0.0, m))

    gr, gt = jax.grad(loss, argnums=(0, 1))(r, t)
    assert np.all(np.isfinite(np.asarray(gr))) and np.all(np.isfinite(np.asarray(gt)))
    # d measured / d r = 1 + d mu / d r for a walk-free, noise-free reading of the same key.
    assert float(gr[0, 0]) != 0.0


def _known_model() -> noise.NoiseModel:
    # Table 5.1 and a table-5.2 sigma lifted by 3 mm so it stays positive over the whole grid
    # (the printed sigma goes negative at 1.75 m / 80 deg, where the clip would bias a fit).
    base = noise.hokuyo_ubg04lx()
    b = np.asarray(base.b).copy()
    b[0, 0] += 0.003
    return noise.NoiseModel(a=base.a, b=b)


def _calibration_grid(draws: int):
    r = np.arange(31) * 0.05 + 0.25
    t = np.arange(17) * 5 * DEG
    rr, tt = np.meshgrid(r, t, indexing="ij")
    return np.repeat(rr.ravel(), draws), np.repeat(tt.ravel(), draws)


def test_fit_exact_on_noise_free_data():
    model = _known_model()
    r, t = _calibration_grid(2)
    err = np.asarray(noise.mean(model, r, t))
    fitted = noise.fit(r, t, err, r_bins=31, theta_bins=17, min_count=2)
    np.testing.assert_allclose(np.asarray(fitted.a), np.asarray(model.a), atol=1e-8)
    np.testing.assert_allclose(np.asarray(fitted.b), 0.0, atol=1e-12)
    assert float(fitted.walk_step) == 0.0


def test_fit_recovers_known_model_from_noisy_draws():
    model = _known_model()
    r, t = _calibration_grid(400)
    rng = np.random.default_rng(0)
    mu = np.asarray(noise.mean(model, r, t))
    sd = np.asarray(noise.std(model, r, t))
    assert sd.min() > 5e-4
    err = mu + sd * rng.standard_normal(r.size)
    fitted = noise.fit(r, t, err, r_bins=31, theta_bins=17)
    # The fitted polynomials agree with the truth over the grid to within the largest per-bin
    # standard error of the mean (sigma / sqrt(400) <= 0.35 mm): least squares over 527 bins
    # averages the bin noise down except at the corners, where the polynomial has most leverage.
    se = sd.max() / math.sqrt(400)
    rg, tg = np.meshgrid(np.linspace(0.25, 1.75, 13), np.linspace(0, 80 * DEG, 9), indexing="ij")
    for fn in (noise.mean, noise.std):
        np.testing.assert_allclose(
            np.asarray(fn(fitted, rg, tg)), np.asarray(fn(model, rg, tg)), atol=se
        )
    # The coefficients themselves, relative to the size of each table.
    np.testing.assert_allclose(np.asarray(fitted.a), np.asarray(model.a), atol=2e-3)
    np.testing.assert_allclose(np.asarray(fitted.b), np.asarray(model.b), atol=2e-3)


def test_fit_default_bins_are_chapter_five_grid_and_lower_degree():
    model = _known_model()
    r = np.repeat(np.arange(31) * 0.05 + 0.25, 5 * 20)
    t = np.tile(np.repeat(np.arange(5) * 20 * DEG, 20), 31)
    err = np.asarray(noise.mean(model, r, t))
    fitted = noise.fit(r, t, err)
    np.testing.assert_allclose(np.asarray(fitted.a), np.asarray(model.a), atol=1e-8)
    # A plane fitted to a plane.
    plane = 0.001 + 0.002 * r - 0.003 * t
    fitted = noise.fit(r, t, plane, degree=1)
    expected = np.zeros((5, 5))
    expected[0, 0], expected[1, 0], expected[0, 1] = 0.001, 0.002, -0.003
    np.testing.assert_allclose(np.asarray(fitted.a), expected, atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"a": np.zeros((4, 5))}, r"NoiseModel\.a must have shape \(5, 5\)"),
        ({"b": np.full((5, 5), np.nan)}, r"NoiseModel\.b\[0, 0\] = nan is not finite"),
        ({"a": np.eye(5)}, r"NoiseModel\.a\[3, 3\] = 1.0 must be 0"),
        ({"dropout_incidence": 2.0}, r"NoiseModel\.dropout_incidence = 2.0 .*\[0, pi/2\]"),
        ({"dropout_range": -1.0}, r"NoiseModel\.dropout_range = -1.0 .*\[0, inf\]"),
        ({"walk_step": math.nan}, r"NoiseModel\.walk_step = nan"),
        ({"walk_step": math.inf}, r"NoiseModel\.walk_step = inf"),
        ({"r_min": -0.1}, r"NoiseModel\.r_min = -0.1"),
        ({"r_min": 1.0, "r_max": 1.0}, r"NoiseModel\.r_max = 1.0 .*r_min = 1.0"),
        ({"r_max": jnp.ones(2)}, r"NoiseModel\.r_max must be a scalar"),
    ],
)
def test_bad_model_raises_naming_field(kwargs, match):
    fields = {"a": np.zeros((5, 5)), "b": np.zeros((5, 5))} | kwargs
    with pytest.raises(ValueError, match=match):
        noise.NoiseModel(**fields)


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (([0.5, 0.6], [0.1], [0.0, 0.0]), {}, "equal lengths"),
        (([0.5, np.nan], [0.1, 0.1], [0.0, 0.0]), {}, r"r\[1\] = nan is not finite"),
        (([0.5, 0.6], [0.1, 0.1], [0.0, np.inf]), {}, r"error\[1\] = inf is not finite"),
        (([[0.5]], [0.1], [0.0]), {}, r"fit: r must be 1-D"),
        (([0.5], [0.1], [0.0]), {"degree": 5}, r"degree = 5 .*\[1, 4\]"),
        (([0.5], [0.1], [0.0]), {"degree": 0}, r"degree = 0"),
        (([0.5], [0.1], [0.0]), {"min_count": 1}, r"min_count = 1"),
        (([0.5], [0.1], [0.0]), {"r_bins": 0}, r"r_bins = 0"),
        (([0.5], [0.1], [0.0]), {"theta_bins": [0.2, 0.1]}, r"theta_bins must be"),
        (([0.5] * 20, [0.1] * 20, [0.0] * 20), {}, r"determine only 1 of the 15"),
    ],
)
def test_bad_fit_input_raises_naming_field(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        noise.fit(*args, **kwargs)


def test_dict_round_trip_through_json():
    model = noise.NoiseModel(
        a=noise.hokuyo_ubg04lx().a,
        b=noise.hokuyo_ubg04lx(printed_b01=True).b,
        walk_step=1e-3,
        dropout_range=math.inf,
        r_max=4.0,
    )
    d = noise.to_dict(model)
    assert set(d) == {"a", "b", "dropout_incidence", "dropout_range", "walk_step", "r_min", "r_max"}
    back = noise.from_dict(json.loads(json.dumps(d)))
    for name in d:
        np.testing.assert_array_equal(
            np.asarray(getattr(back, name)), np.asarray(getattr(model, name))
        )
    # Optional keys default.
    minimal = noise.from_dict({"a": d["a"], "b": d["b"]})
    assert float(minimal.walk_step) == pytest.approx(0.9e-3)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"colour": 1.0}, "unknown key 'colour'"),
        ({"a": None}, "key 'a' must be a 5x5 table"),
        ({"b": [[0.0] * 5] * 4}, "key 'b' must be a 5x5 table"),
        ({"b": [[0.0] * 5] * 4 + [["x"] * 5]}, "key 'b' must be a 5x5 table"),
        ({"walk_step": "1 mm"}, "key 'walk_step' must be a number"),
        ({"r_max": True}, "key 'r_max' must be a number"),
        ({"dropout_range": -2.0}, r"dropout_range = -2.0"),
    ],
)
def test_from_dict_validation_names_key(change, match):
    d = noise.to_dict(noise.hokuyo_ubg04lx()) | change
    with pytest.raises(ValueError, match=match):
        noise.from_dict(d)


def test_from_dict_missing_table():
    d = noise.to_dict(noise.hokuyo_ubg04lx())
    del d["b"]
    with pytest.raises(ValueError, match="missing key 'b'"):
        noise.from_dict(d)


def test_surface_walk_restarts_where_asked():
    key = jax.random.key(3)
    step = 0.001
    plain = noise.surface_walk(key, (2, 50), step, dtype=jnp.float64)
    restart = jnp.zeros((2, 50), bool).at[0, 20].set(True).at[1, 35].set(True)
    walk = noise.surface_walk(key, (2, 50), step, dtype=jnp.float64, restart=restart)
    # Before a restart: the plain walk; from it on: the plain walk less its value just before.
    np.testing.assert_array_equal(walk[0, :20], plain[0, :20])
    np.testing.assert_allclose(walk[0, 20:], plain[0, 20:] - plain[0, 19], atol=1e-15)
    np.testing.assert_allclose(walk[1, 35:], plain[1, 35:] - plain[1, 34], atol=1e-15)
    # Each restarted segment starts with one step of +-step.
    np.testing.assert_allclose(jnp.abs(walk[:, 0]), step)
    np.testing.assert_allclose(jnp.abs(walk[0, 20]), step)


def test_simulated_walk_restarts_on_the_target():
    """On the default scene the walk starts afresh where the scan line reaches the cube, so
    the cube's ranges carry a few millimetres of walk, not the ~17 mm it would accumulate
    over the ~340 steps from the start of the field of view."""
    from jaxscan import simulate as sim

    scenario = sim.default_scenario(noise=True, duration=0.3, variant="thesis")
    model = dataclasses.replace(scenario.noise, a=jnp.zeros((5, 5)), b=jnp.zeros((5, 5)))
    scenario = dataclasses.replace(scenario, noise=model)
    truth, measured, _ = sim.prepare(scenario)
    on_cube = np.asarray(truth.mesh == 0)
    walk = np.asarray(measured - truth.ranges)[on_cube]
    assert on_cube.sum() > 50
    assert np.sqrt(np.mean(walk**2)) < 0.008


def test_data_sheet_sigma_models():
    r = np.array([0.1, 0.5, 1.0, 2.0, 4.0])
    theta = np.full_like(r, 0.3)
    urg, utm = noise.hokuyo_urg04lx(), noise.hokuyo_utm30lx()
    # URG-04LX: +-30 mm to 1 m, 3 % of the range beyond; UTM-30LX: +-30 mm.
    np.testing.assert_allclose(noise.std(urg, r, theta), [0.03, 0.03, 0.03, 0.06, 0.12])
    np.testing.assert_allclose(noise.std(utm, r * 5, theta), 0.03)
    for model in (urg, utm):
        np.testing.assert_array_equal(noise.mean(model, r, theta), 0.0)
        assert float(model.walk_step) == 0.0 and math.isinf(float(model.dropout_range))
        back = noise.from_dict(json.loads(json.dumps(noise.to_dict(model))))
        assert noise.to_dict(back) == noise.to_dict(model)
    assert noise.to_dict(urg)["sigma_floor"] == 0.03
    assert "sigma_floor" not in noise.to_dict(noise.hokuyo_ubg04lx())
    assert (float(urg.r_min), float(urg.r_max)) == (0.06, 4.095)
    assert (float(utm.r_min), float(utm.r_max)) == (0.1, 30.0)
    # Samples: the spread is the sigma, the values stay inside [r_min, r_max].
    z = noise.sample(utm, jax.random.key(0), np.full(20000, 5.0), np.zeros(20000), walk=False)
    assert abs(float(jnp.std(z)) - 0.03) < 0.002 and abs(float(jnp.mean(z)) - 5.0) < 0.002
    assert noise.preset("hokuyo_ubg04lx", printed_b01=True).b[0, 1] == noise._PRINTED_B01
    with pytest.raises(ValueError, match="allowed 'hokuyo_ubg04lx', 'hokuyo_urg04lx'"):
        noise.preset("nope")
    with pytest.raises(ValueError, match="sigma_floor"):
        noise.NoiseModel(a=urg.a, b=urg.b, sigma_floor=-1.0)
