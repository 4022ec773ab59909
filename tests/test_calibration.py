"""Tests of the noise calibration (`jaxscan.calibration`, `jaxscan fit-noise`)."""

import json
import math
import tomllib

import jax
import numpy as np
import pytest

from jaxscan import calibration, noise

DEG = math.pi / 180.0
DRAWS = 200


@pytest.fixture(scope="module")
def synthetic():
    """Chapter 5's grid, 0.25-1.75 m x 0-80 deg, drawn from the default model without walk.

    The drop-out rule (r > 0.8 m and theta > 75 deg) leaves 19 of the 155 positions empty.
    """
    model = noise.hokuyo_ubg04lx()
    r_grid = 0.25 + 0.05 * np.arange(31)
    t_grid = DEG * np.array([0.0, 20.0, 40.0, 60.0, 80.0])
    R, T = np.meshgrid(r_grid, t_grid, indexing="ij")
    r = np.repeat(R.ravel(), DRAWS)
    theta = np.repeat(T.ravel(), DRAWS)
    measured = np.asarray(noise.sample(model, jax.random.key(7), r, theta, walk=False))
    keep = np.isfinite(measured)
    positions = (R > 0.8) & (T > 75 * DEG)
    assert (~keep).sum() == positions.sum() * DRAWS
    return model, r[keep], theta[keep], measured[keep], (R[~positions], T[~positions])


def test_fit_noise_recovers_the_default_model(tmp_path, synthetic):
    model, r, theta, measured, (R, T) = synthetic
    csv_path = calibration.write_calibration_csv(tmp_path / "cal.csv", r, theta, measured)
    out = tmp_path / "out"
    summary = calibration.run_fit_noise(csv_path, out)

    assert summary["n_samples"] == r.size == 136 * DRAWS
    assert summary["bins_used"] == 136 and summary["bins_total"] == 155
    assert summary["rms_mean_residual_m"] < 0.3e-3
    assert summary["rms_std_residual_m"] < 0.2e-3
    assert sorted(p.name for p in out.iterdir()) == [
        "fit_summary.json",
        "mean_error.png",
        "noise_model.toml",
        "std_error.png",
    ]
    assert json.loads((out / "fit_summary.json").read_text()) == summary

    fitted = calibration.load_noise_toml(out / "noise_model.toml")
    # The coefficients are ill-conditioned; the surfaces over the sampled region are not.
    # Per position the mean of 200 draws is known to sigma/sqrt(200) ~ 0.2 mm and the std to
    # ~5 %; the fit of 15 coefficients to 136 positions averages that down.
    mu_err = np.asarray(noise.mean(fitted, R, T) - noise.mean(model, R, T))
    sd_err = np.asarray(noise.std(fitted, R, T) - noise.std(model, R, T))
    assert np.max(np.abs(mu_err)) < 0.4e-3, np.max(np.abs(mu_err))
    assert np.sqrt(np.mean(mu_err**2)) < 0.15e-3
    assert np.max(np.abs(sd_err)) < 0.3e-3, np.max(np.abs(sd_err))
    assert np.sqrt(np.mean(sd_err**2)) < 0.1e-3
    # The mean surface's range over the data (-31 .. +26 mm) dwarfs the error.
    assert np.ptp(np.asarray(noise.mean(model, R, T))) > 50e-3

    # The file holds exactly what noise.fit returns, and the rest of the model's fields.
    direct = noise.fit(r, theta, measured - r)
    assert noise.to_dict(fitted) == noise.to_dict(direct)
    assert float(fitted.walk_step) == 0.0
    assert float(fitted.dropout_range) == float(model.dropout_range)
    assert noise.to_dict(
        noise.from_dict(tomllib.loads((out / "noise_model.toml").read_text()))
    ) == noise.to_dict(direct)

    for name in ("mean_error.png", "std_error.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_bins_are_the_points_noise_fit_uses(synthetic):
    _, r, theta, measured, _ = synthetic
    error = measured - r
    bins = calibration.bin_errors(r, theta, error)
    model = noise.fit(r, theta, error)
    terms = [(i, j) for i in range(5) for j in range(5 - i)]
    design = np.stack([bins.r**i * bins.theta**j for i, j in terms], axis=-1)
    a = np.linalg.lstsq(design, bins.mean, rcond=None)[0]
    b = np.linalg.lstsq(design, bins.std, rcond=None)[0]
    for (i, j), ca, cb in zip(terms, a, b, strict=True):
        assert ca == pytest.approx(float(model.a[i, j]), rel=1e-9, abs=1e-12)
        assert cb == pytest.approx(float(model.b[i, j]), rel=1e-9, abs=1e-12)
    assert np.all(bins.count == DRAWS)
    # Explicit edges work too and drop samples outside them.
    edges = calibration.bin_errors(r, theta, error, r_bins=[0.2, 1.0], theta_bins=[0.0, 0.1])
    assert edges.n_bins == 1 and edges.count[0] == np.sum((r <= 1.0) & (theta <= 0.1))


def test_csv_round_trip_and_degrees(tmp_path, rng):
    r = rng.uniform(0.2, 2.0, 50)
    theta = rng.uniform(0, math.pi / 2, 50)
    measured = r + rng.normal(0, 1e-3, 50)
    path = calibration.write_calibration_csv(tmp_path / "c.csv", r, theta, measured)
    back = calibration.read_calibration_csv(path)
    for a, b in zip((r, theta, measured), back, strict=True):
        assert np.array_equal(a, b)
    path = calibration.write_calibration_csv(tmp_path / "d.csv", r, theta, measured, degrees=True)
    assert path.read_text().startswith("range,incidence_deg,measured\n")
    np.testing.assert_allclose(calibration.read_calibration_csv(path)[1], theta, rtol=1e-15)


def test_csv_layout_is_flexible(tmp_path):
    path = tmp_path / "free.csv"
    path.write_text(
        "# calibration of 2024-05-01\n"
        " Measured , trial, RANGE, incidence_deg\n"
        "\n"
        "0.51,1,0.5,20\n"
        "# a comment between rows\n"
        "0.99,2,1.0,40\n"
    )
    r, theta, measured = calibration.read_calibration_csv(path)
    np.testing.assert_array_equal(r, [0.5, 1.0])
    np.testing.assert_allclose(theta, [20 * DEG, 40 * DEG])
    np.testing.assert_array_equal(measured, [0.51, 0.99])


BAD_CSV = {
    "missing column": ("range,incidence\n0.5,0.1\n", 1, "'measured'"),
    "non-number": ("range,incidence,measured\n0.5,0.1,0.49\n0.6,abc,0.61\n", 3, "'incidence'"),
    "NaN": ("range,incidence,measured\n0.5,0.1,nan\n", 2, "'measured'"),
    "empty field": ("range,incidence,measured\n0.5,0.1,0.5\n0.5,,0.5\n", 3, "'incidence'"),
    "inf": ("range,incidence_deg,measured\n0.5,inf,0.5\n", 2, "'incidence_deg'"),
    "field count": ("range,incidence,measured\n0.5,0.1\n", 2, "2 fields"),
    "no header": ("0.5,0.1,0.49\n", 1, "header line is missing"),
    "both angles": ("range,incidence,incidence_deg,measured\n", 1, "not both"),
    "duplicate": ("range,range,incidence,measured\n", 1, "appears twice"),
    "angle range": ("range,incidence_deg,measured\n0.5,95,0.5\n", 2, "'incidence_deg'"),
    "radians range": ("range,incidence,measured\n0.5,2.0,0.5\n", 2, "'incidence'"),
    "negative range": ("range,incidence,measured\n-0.5,0.1,0.5\n", 2, "'range'"),
    "zero measured": ("range,incidence,measured\n0.5,0.1,0\n", 2, "'measured'"),
}


@pytest.mark.parametrize("case", BAD_CSV, ids=list(BAD_CSV))
def test_bad_csv_names_line_and_column_and_writes_nothing(tmp_path, case):
    text, line, needle = BAD_CSV[case]
    path = tmp_path / "bad.csv"
    path.write_text(text)
    out = tmp_path / "out"
    with pytest.raises(ValueError) as info:
        calibration.run_fit_noise(path, out)
    message = str(info.value)
    assert f"{path}:{line}" in message, message
    assert needle in message, message
    assert not out.exists()


def test_empty_files_and_failed_fit_write_nothing(tmp_path):
    out = tmp_path / "out"
    empty = tmp_path / "empty.csv"
    empty.write_text("\n# nothing\n")
    with pytest.raises(ValueError, match="empty"):
        calibration.run_fit_noise(empty, out)
    header_only = tmp_path / "header.csv"
    header_only.write_text("range,incidence,measured\n")
    with pytest.raises(ValueError, match="no data rows"):
        calibration.run_fit_noise(header_only, out)
    # Two positions cannot determine 15 coefficients: noise.fit refuses, nothing is written.
    r = np.repeat([0.5, 1.0], 20)
    few = calibration.write_calibration_csv(tmp_path / "few.csv", r, 0 * r, r + 1e-3)
    with pytest.raises(ValueError, match="few.csv: fit:"):
        calibration.run_fit_noise(few, out)
    assert not out.exists()
    with pytest.raises(FileNotFoundError):
        calibration.run_fit_noise(tmp_path / "none.csv", out)


def test_load_noise_toml_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [1, 2\n")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        calibration.load_noise_toml(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(calibration.noise_model_toml(noise.hokuyo_ubg04lx()) + "colour = 1\n")
    with pytest.raises(ValueError, match="wrong.toml: noise model: unknown key 'colour'"):
        calibration.load_noise_toml(wrong)
    good = tmp_path / "good.toml"
    good.write_text(calibration.noise_model_toml(noise.hokuyo_ubg04lx(), comment="two\nlines"))
    assert good.read_text().startswith("# two\n# lines\n")
    loaded = calibration.load_noise_toml(good)
    assert noise.to_dict(loaded) == noise.to_dict(noise.hokuyo_ubg04lx())
