"""experiments: every case configuration parses and states the thesis rules, bad
configurations name the key, the claims' criteria, and (in CI, after `reproduce --quick`) every
output of a real reproduce run."""

import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

from experiments import cases as cases_lib
from experiments import claims as claims_lib
from experiments import reproduce, sweep
from jaxscan import config as config_lib

CONFIGS = sorted(cases_lib.CONFIG_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_config_parses_validates_and_states_the_thesis_rules(path):
    data = tomllib.loads(path.read_text())
    if cases_lib.is_sweep(data):
        spec, config, meta = sweep.load_sweep(path)
        assert spec.shape == (16, 16)
        configs = [config]
    else:
        found = cases_lib.cases_from_dict(data, path, claims_lib.CLAIM_IDS)
        assert found
        configs = [c.config for c in found]
    observer = data["observer"]
    for key in ("variant", "predictions", "quarter_pi_rule", "size_signs"):
        assert key in observer, f"{path.name}: [observer] {key} is not stated"
    for config in configs:
        assert config.observer.variant == "thesis" and config.observer.quarter_pi_rule
        assert config.observer.size_signs == (1.0, -1.0)


def test_cases_are_unique_and_cover_every_claim():
    cases = cases_lib.load_cases(None, claims_lib.CLAIM_IDS)
    names = {c.name for c in cases}
    assert len(names) == len(cases) > 40
    assert {"orientation_stationary_current", "orientation_stationary_stored"} <= names
    figures = {c.figure for c in cases}
    assert {f"4.{n}" for n in range(8, 23)} <= figures
    # Synthetic numbers for every case: each claim finds the cases it reads.
    stats = {"initial": 20.0, "final": 0.1, "settling_s": 1.0, "peak": 20.0, "late_max": 1.0}
    stats |= {"late_mean": 0.5, "late_median": 0.5, "late_variation_per_s": 1.0}
    stats |= {"rebound": 0.5, "overshoot": 0.5, "late_signed_mean": -2.0}
    records = {n: {"stats": {q: dict(stats) for q in claims_lib.QUANTITIES}} for n in names}
    sweep_record = {"shape": [2, 2], "fraction_converged": {"orientation": 1.0, "size": 1.0}}
    sweep_record["fraction_converged"]["both"] = 1.0
    sweep_record |= {"settling_orientation": {"median_s": 1.0}, "settling_size": {"median_s": 1}}
    sweeps = {"sweep_4_2_6": sweep_record, "symmetry": {"holds": True, "headline": "groups"}}
    decided = claims_lib.evaluate(records, sweeps)
    assert [c["id"] for c in decided] == list(claims_lib.CLAIM_IDS)
    assert all(c["holds"] is not None for c in decided), decided
    for claim in decided:
        assert claim["criterion"] and claim["claim"] and claim["numbers"]["headline"]


def test_a_missing_case_leaves_its_claim_undecided():
    decided = {c["id"]: c for c in claims_lib.evaluate({}, {})}
    assert decided["size_converges"]["holds"] is None
    assert "was not run" in decided["size_converges"]["numbers"]["missing"]


BASE = {"observer": {"variant": "thesis"}, "run": {"duration": 1.0}}


@pytest.mark.parametrize(
    "data, message",
    [
        ({"experiment": {"colour": "red"}}, r"unknown key \[experiment\] colour"),
        ({"experiment": {"claims": ["flies"]}}, r"\[experiment\] claims: unknown claim 'flies'"),
        ({"experiment": {"claims": "size"}}, r"\[experiment\] claims = 'size'"),
        ({"experiment": {"figure": 4.8}}, r"\[experiment\] figure = 4.8"),
        ({"experiment": {"name": "a b"}}, r"\[experiment\] name = 'a b'"),
        ({"experiment": {"vary": {"x": {}}}}, r"\[experiment.vary.x\]"),
        (
            {"experiment": {"vary": {"m": {"fast": {"motion": {"spin": 1.0}}}}}},
            r"\[experiment.vary.m.fast\] unknown key \[motion\] spin",
        ),
        ({"sceen": {}}, r"unknown section \[sceen\]"),
        ({"gains": {"R": -1.0}}, r"\[gains\] R = -1.0"),
    ],
)
def test_bad_case_configs_name_the_key(tmp_path, data, message):
    path = tmp_path / "bad.toml"
    with pytest.raises(ValueError, match=r"bad.toml: .*" + message):
        cases_lib.cases_from_dict({**BASE, **data}, path, claims_lib.CLAIM_IDS)


def test_load_cases_refuses_duplicate_names(tmp_path):
    for name in ("a.toml", "b.toml"):
        (tmp_path / name).write_text('[experiment]\nname = "same"\n')
    with pytest.raises(ValueError, match="case name 'same' is already used"):
        cases_lib.load_cases(sorted(tmp_path.glob("*.toml")))


def test_vary_expands_the_cartesian_product(tmp_path):
    data = {
        "experiment": {
            "name": "v",
            "vary": {
                "faces": {
                    "1f": {"scene": {"faces_visible": 1}},
                    "2f": {"scene": {"faces_visible": 2}},
                },
                "noise": {"none": {"noise": {"model": "none"}}, "n": {"noise": {"walk": False}}},
            },
        },
    }
    found = cases_lib.cases_from_dict(data, tmp_path / "v.toml")
    assert [c.name for c in found] == ["v_1f_none", "v_1f_n", "v_2f_none", "v_2f_n"]
    assert found[1].config.scene.faces_visible == 1 and not found[1].config.noise.walk
    assert found[2].config.noise.model == "none"


def test_criteria_on_synthetic_series():
    t = np.linspace(0.0, 4.0, 401)
    decay = 20 * np.exp(-3 * t)
    s = claims_lib.series_stats(t, decay, final=decay[-1], settling=1.0)
    assert claims_lib.converges(s) and claims_lib.tracks(s) and s["rebound"] == 0.0
    assert not claims_lib.converges({**s, "settling_s": None})
    wobble = 20 * np.exp(-t) + 3 * np.abs(np.sin(3 * t))
    w = claims_lib.series_stats(t, wobble, final=wobble[-1], settling=None)
    assert not claims_lib.converges(w) and claims_lib.bounded(w) and w["rebound"] > 1.0
    diverge = 20 + 5 * t
    assert not claims_lib.bounded(claims_lib.series_stats(t, diverge, final=40.0, settling=None))
    # Signed error along the rotation axis: starts ahead, falls behind, then overshoots.
    phi = 5 * np.cos(2 * t) - 1.0
    sig = claims_lib.series_stats(t, np.abs(phi), final=abs(phi[-1]), settling=None, signed=phi)
    assert sig["overshoot"] == pytest.approx(4.0, abs=0.01)
    lagging = claims_lib.series_stats(t, 3 + 0 * t, final=3.0, settling=None, signed=-3 + 0 * t)
    assert lagging["overshoot"] == 0.0 and claims_lib.trails({**lagging, "initial": 20.0})


def test_signed_axis_error_is_positive_ahead_of_the_rotation():
    from jaxscan import lie, metrics

    axis = np.array([0.0, 0.0, 1.0])
    truth = np.asarray(lie.so3_exp(np.array([0.3, 0.2, 0.1])))
    ahead = truth @ np.asarray(lie.so3_exp(np.deg2rad(7.0) * axis))
    behind = truth @ np.asarray(lie.so3_exp(np.deg2rad(-4.0) * axis))
    group = np.asarray(metrics.cube_rotations())
    # A symmetric pose of the estimate is the same estimate.
    R_est = np.stack([ahead, behind, ahead @ group[5]])
    phi = reproduce.signed_axis_error(R_est, np.stack([truth] * 3), group, axis)
    np.testing.assert_allclose(phi, [7.0, -4.0, 7.0], atol=1e-9)


REPORT_DIR_VARIABLE = "JAXSCAN_REPORT_DIR"


@pytest.mark.skipif(
    not os.environ.get(REPORT_DIR_VARIABLE),
    reason=f"checks a `reproduce --quick` output folder named by {REPORT_DIR_VARIABLE} "
    "(CI's step after reproduce --quick; see README)",
)
def test_reproduce_quick_output_is_complete():
    """Every output of a real `python -m experiments.reproduce --quick` run, every stage
    (each case's run, metrics, claims, figures, histories, the default observer's
    counterparts' table).

    A run takes 10-15 minutes on the 2-core machine, so it is a CI step, not a unit test: CI
    runs reproduce, then this test on its folder (`JAXSCAN_REPORT_DIR=DIR pytest -n 0
    tests/test_experiments.py -k reproduce_quick_output`). Its 0.3-s two-case smoke version
    was 72 s of the unit tests and checked a subset of this."""
    out = Path(os.environ[REPORT_DIR_VARIABLE])
    report = (out / "REPORT.md").read_text()
    assert "| claim | holds |" in report and "orientation_stationary_current" in report
    table = [line for line in report.splitlines() if line.startswith("| `")]
    assert len(table) == len(claims_lib.CLAIMS)
    assert all(line.replace("\\|", "").count("|") == 5 for line in table), table
    claims = json.loads((out / "claims.json").read_text())
    assert claims["mode"] == "quick"
    by_id = {c["id"]: c for c in claims["claims"]}
    assert set(by_id) == set(claims_lib.CLAIM_IDS)
    assert all(c["holds"] in (True, False) for c in claims["claims"]), claims["claims"]
    assert by_id["orientation_error_modulo_symmetry"]["holds"] is True
    cases = cases_lib.load_cases(None, claims_lib.CLAIM_IDS)
    for case in cases:
        folder = out / "cases" / case.name
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["n_updates"] > 0 and "stats" in summary, case.name
        assert (folder / "errors.png").stat().st_size > 10_000, case.name
        with np.load(folder / "history.npz") as history:
            assert {"times"} <= set(history.files), case.name
    # The thesis-vs-default table: one row per case, both observers' columns.
    section = report.split(reproduce.counterpart_heading(), 1)[1]
    rows = [line for line in section.split("\n## ", 1)[0].splitlines() if line.startswith("| ")]
    rows = [line for line in rows if "case |" not in line]
    assert len(rows) == len(cases) and all(line.count("|") == 8 for line in rows), rows


def test_default_counterparts_keep_the_case_and_switch_the_observer():
    """Every case's counterpart runs `jaxscan simulate`'s default observer on the same case;
    a path the thesis case leaves off stays off, except that a twist path turns the screw
    path on with it (the recursive observer corrects the pose through the screw only)."""
    assert reproduce.COUNTERPART_VARIANT == config_lib.ObserverSection().variant == "recursive"
    defaults = config_lib.resolved_gains(
        config_lib.config_from_dict({"observer": {"variant": "recursive"}})
    )
    for case in cases_lib.load_cases(None, claims_lib.CLAIM_IDS):
        other = reproduce.default_counterpart(case.config)
        assert other.observer.variant == "recursive"
        assert other.observer.bias_compensation
        assert other.scene == case.config.scene
        assert other.initial_error == case.config.initial_error
        assert other.motion == case.config.motion and other.run == case.config.run
        thesis, gains = config_lib.resolved_gains(case.config), config_lib.resolved_gains(other)
        for name in ("alpha", "a", "s"):
            assert gains[name] == (defaults[name] if thesis[name] else 0.0), name
        for screw, twist in (("R", "omega"), ("p", "v")):
            expected = reproduce.COUNTERPART_TWIST_GAIN if thesis[twist] else 0.0
            assert gains[twist] == expected, (case.name, twist)
            on = thesis[screw] != 0 or thesis[twist] != 0
            assert gains[screw] == (defaults[screw] if on else 0.0), (case.name, screw)
        config_lib.build(other)  # a valid configuration of the variant
