import json

import jax
import pytest

from experiments import goals


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def test_rows_are_well_formed():
    ids = [row.id for row in goals.ROWS]
    assert len(ids) == len(set(ids))
    for row in goals.ROWS:
        for variant in ("thesis", "robust", "gauss_newton"):
            config = goals._config(row, variant, 1.0)
            assert config.observer.variant == variant
            # Only the row's paths (and its overrides) are corrected.
            gains = goals._gains(row, variant)
            overridden = set(row.gain_overrides.get(variant, {}))
            assert {k for k, v in gains.items() if v} <= set(row.paths) | overridden
        assert config_has_bias_off_for_thesis(row)


def config_has_bias_off_for_thesis(row):
    return goals._config(row, "thesis", 1.0).observer.bias_compensation is False


def test_one_row_runs_and_writes_the_table(tmp_path):
    # Every stage (each variant's run, metrics, verdict, figure, goals.json, GOALS.md) on a
    # 0.5 s run (the cube is in the beam from about 0.26 s): compiling dominates, not the run,
    # so only the reference and the variant the verdict reads run (gauss_newton and ekf, 20-40
    # s of compiling each, run in their own modules' tests).
    results = goals.run(
        tmp_path,
        quick=True,
        only=["size_3faces_noise"],
        comparison=False,
        duration=0.5,
        variants=["thesis", "robust"],
    )
    (row,) = results["rows"]
    assert row["duration_s"] == 0.5
    assert set(row["metrics"]) == {"thesis", "robust"}
    assert results["variants"] == ["thesis", "robust"]
    (verdict,) = row["verdicts"]
    assert verdict["variant"] == "robust" and isinstance(verdict["met"], bool)
    saved = json.loads((tmp_path / "goals.json").read_text())
    assert saved["rows"][0]["id"] == "size_3faces_noise"
    text = (tmp_path / "GOALS.md").read_text()
    assert "size, 3 faces" in text and "## Verdicts" in text
    assert (tmp_path / "figures" / "size_3faces_noise.png").stat().st_size > 0
    with pytest.raises(ValueError, match="unknown rows"):
        goals.run(tmp_path, only=["nope"], comparison=False)
    with pytest.raises(ValueError, match=r"variants: \['kalman'\] not in"):
        goals.run(tmp_path, only=["size_3faces_noise"], comparison=False, variants=["kalman"])


def test_comparison_runs_for_its_duration_and_the_table_says_it():
    assert goals.comparison_config(3, "rotating", "recursive").run.duration == 3.0
    quick = goals.comparison_config(3, "rotating", "robust", goals.QUICK_COMPARISON_DURATION)
    assert quick.run.duration == goals.QUICK_COMPARISON_DURATION == 1.0
    record = {
        "faces": 3,
        "motion": "rotating",
        "method": "robust",
        "final_orientation_deg": 1.0,
        "final_position_mm": 2.0,
        "final_size_pct": 0.5,
        "settling_s": {"orientation": 0.5, "position": None, "size": 0.7},
        "runtime_per_simulated_s": 2.0,
    }
    # Records written before the duration was recorded ran COMPARISON_DURATION (3 s).
    assert "Noise (no walk), 3 s," in "\n".join(goals.comparison_markdown([record]))
    text = "\n".join(goals.comparison_markdown([{**record, "duration_s": 1.0}]))
    assert "Noise (no walk), 1 s," in text
    assert "| 3 | rotating | robust | 1 | 2 | 0.5 | 0.50/never/0.70 | 2 |" in text


def test_every_goal_row_also_checks_the_default_observer():
    for row in goals.ROWS:
        twins = {(c.metric, c.limit) for c in row.checks if c.variant == "recursive"}
        others = {(c.metric, c.limit) for c in row.checks if c.variant != "recursive"}
        assert twins == others


def test_default_observer_against_the_best_reference_and_the_moving_goal():
    def verdict(variant, value):
        return {
            "variant": variant,
            "metric": "late_orientation_deg",
            "limit": 0.5,
            "at_least": False,
            "goal": "<= 0.5 deg",
            "value": value,
            "met": value <= 0.5,
        }

    metrics = {"robust": 0.2, "gauss_newton": 0.1, "recursive": 0.15, "thesis": 0.01}
    row = {
        "id": "r",
        "verdicts": [verdict("robust", 0.2), verdict("recursive", 0.15)],
        "metrics": {k: {"late_orientation_deg": v} for k, v in metrics.items()},
    }
    # The best of robust and Gauss-Newton (0.1), not the thesis's value.
    (against,) = goals.default_observer_verdicts([row])
    assert against["best_variant"] == "gauss_newton" and against["as_good"] is False
    row["metrics"]["gauss_newton"]["late_orientation_deg"] = 0.3
    (against,) = goals.default_observer_verdicts([row])
    assert against["best_variant"] == "robust" and against["as_good"] is True

    def record(faces, motion, orientation, position, method="recursive"):
        return {
            "faces": faces,
            "motion": motion,
            "method": method,
            "final_orientation_deg": orientation,
            "final_position_mm": position,
        }

    records = [
        record(3, "rotating", 0.4, 0.9),
        record(3, "stationary", 9.0, 9.0),  # not a moving case
        record(2, "translating", 0.4, 1.1),
        record(1, "rotating", 0.1, 0.1, method="robust"),  # not the default observer
    ]
    moving = goals.moving_goal_verdicts(records)
    assert [(m["faces"], m["motion"], m["met"]) for m in moving] == [
        (3, "rotating", True),
        (2, "translating", False),
    ]
