"""Tuning of the observer gains (tuning/, `jaxscan tune`) and the relaxation it relies on
(`ObserverConfig.relaxation_temperature`, `raycast.soft_hits`).

The scenarios are tiny (0.2 s, noise-free, a 3-degree pan so the cube is in every scan
line) and every test uses the same static structure, so the compiled simulations are shared.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxscan import config as config_lib
from jaxscan import observer as obs
from jaxscan import recursive, thesis
from jaxscan import simulate as sim
from jaxscan.lie import make_pose, so3_exp
from jaxscan.mesh import Mesh, cube
from jaxscan.raycast import raycast, smooth_step, soft_hits
from tuning import search
from tuning.cli import PEERS, REPORT_KEYS
from tuning.config import load_tuning_config, tuning_config_from_dict
from tuning.problem import build_problem, loss

# The module fixture below is expensive: the suite runs each module's tests on one
# pytest-xdist worker (`--dist loadscope`), so that it is computed once, not once a worker.

TINY = {
    "simulation": {
        "scanner": {"pan_half_angle_deg": 3.0},
        "noise": {"model": "none"},
        "observer": {"variant": "thesis", "bias_compensation": False},
        "gains": {"R": 0.005, "omega": 0.0, "alpha": 0.0, "p": 0.0, "v": 0.0, "a": 0.0, "s": 0.003},
        "run": {"duration": 0.2, "dtype": "float64"},
    },
    "scenarios": {
        "motions": [{"kind": "stationary"}],
        "per_motion": 2,
        "rotation_deg": [5.0, 10.0],
        "size": [0.2, 0.3],
        "seed": 0,
    },
    "heldout": {"per_motion": 2, "seed": 1},
    # Size only (R frozen at its default): a one-dimensional problem with a clear optimum.
    "gains": {"tune": ["s"], "bounds": {"s": [1e-4, 0.05]}},
    "loss": {"orientation": 0.0, "position": 0.0, "size": 1.0},
    "method": {"temperatures": [0.01], "budget": 24, "population": 8},
    # The winner's check on the default scene, short (the default: 5 s, 8 keys).
    "shipping": {"duration": 0.3, "seeds": 2},
}


@pytest.fixture(scope="module")
def problem():
    return build_problem(tuning_config_from_dict(copy.deepcopy(TINY)))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """One `jaxscan tune --seeds 2` run on the tiny configuration (shared by the tests
    below)."""
    from jaxscan.cli import main

    folder = tmp_path_factory.mktemp("tune")
    path = folder / "tiny.toml"
    path.write_text(tomli_w.dumps(TINY))
    out = folder / "out"
    assert main(["tune", "--config", str(path), "--out", str(out), "--seeds", "2"]) == 0
    return out, json.loads((out / "tuning_report.json").read_text())


def _all_gains_loss(problem, batch):
    """The loss as a function of the log of all seven gains (every path, not only s)."""

    def value(log_gains):
        gains = obs.Gains(**{n: jnp.exp(log_gains[i]) for i, n in enumerate(obs.Gains.names())})
        return loss(gains, batch, jnp.asarray([1.0, 0.5, 1.0]) / 2.5)

    return value


def test_relaxed_loss_gradient_matches_central_differences(problem):
    batch = problem.training.with_temperature(0.03)
    value_and_grad = eqx.filter_jit(jax.value_and_grad(_all_gains_loss(problem, batch)))
    rng = np.random.default_rng(3)
    centre = np.log([0.005, 0.01, 0.01, 1e-4, 1e-4, 1e-4, 0.01])
    log_gains = jnp.asarray(centre + rng.normal(0.0, 0.5, 7))
    _, gradient = value_and_grad(log_gains)
    h = 1e-4
    central = []
    for i in range(7):
        step = jnp.zeros(7).at[i].set(h)
        plus, _ = value_and_grad(log_gains + step)
        minus, _ = value_and_grad(log_gains - step)
        central.append((plus - minus) / (2 * h))
    central = np.asarray(central)
    gradient = np.asarray(gradient)
    assert np.all(np.isfinite(gradient))
    assert np.abs(gradient).max() > 1e-3
    np.testing.assert_allclose(gradient, central, rtol=1e-4, atol=1e-6 * np.abs(gradient).max())


def test_relaxed_loss_tends_to_exact_loss(problem):
    exact = search.exact_losses(problem, [[0.6]])[0]
    # A relaxed evaluation of the same point, through the same parametrisation.
    gains = problem.parametrisation.gains_from_unit(jnp.asarray([0.6]))
    relaxed = eqx.filter_jit(lambda g, b: loss(g, b, problem.weights))
    near = float(relaxed(gains, problem.training.with_temperature(1e-6)))
    assert abs(near - exact) < 1e-8 * abs(exact)


def _update_cases(n: int, seed: int = 0):
    """n random single updates: four rays from near the origin towards a 0.1 m cube at
    0.5 m, measured against the true cube and predicted against a perturbed estimate."""
    rng = np.random.default_rng(seed)
    target = cube(1.0)
    true_pose = make_pose(so3_exp(jnp.asarray([0.3, -0.5, 0.7])), jnp.asarray([0.5, 0.0, 0.0]))
    rotations, offsets, cases = [], [], []
    for _ in range(n):
        rotations.append(rng.normal(0, 0.1, 3))
        offsets.append(rng.normal(0, 0.005, 3))
        centre = rng.normal(0, 0.06, 2)
        angles = centre + rng.normal(0, 0.01, (4, 2))
        directions = np.stack([np.ones(4), angles[:, 0], angles[:, 1]], axis=1)
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        cases.append(directions)
    # The n estimates at once (a jnp.stack of n poses compiles for ~10 s).
    poses = jax.vmap(lambda w, t: make_pose(so3_exp(w) @ true_pose[:3, :3], true_pose[:3, 3] + t))(
        jnp.asarray(np.stack(rotations)), jnp.asarray(np.stack(offsets))
    )
    directions = jnp.asarray(np.stack(cases))
    origins = jnp.zeros_like(directions)
    # Measured: the true cube, s = 0.1.
    body = jnp.einsum("ji,nrj->nri", true_pose[:3, :3], origins - true_pose[:3, 3])
    body_d = jnp.einsum("ji,nrj->nri", true_pose[:3, :3], directions)
    measured = raycast(body, body_d, 0.1 * target.vertices, target.triangles).range
    return poses, origins, directions, measured


@pytest.mark.parametrize("seed", [0])
def test_relaxed_update_tends_to_exact_update(seed):
    poses, origins, directions, measured = _update_cases(256, seed)
    target = cube(1.0)
    size = jnp.asarray(0.12)
    dt = 1e-4
    gains = obs.Gains(R=0.05, omega=0.1, alpha=0.1, p=0.01, v=0.01, a=0.01, s=0.05)

    def run(temperature):
        config = obs.ObserverConfig(
            target=target, dt=dt, n_scans=16, relaxation_temperature=temperature
        )

        def one(pose, origin, direction, measured_ranges):
            state = obs.RigidState(S=pose, T=jnp.zeros(6), W=jnp.zeros(6))
            predicted = obs.predict_ranges(pose, size, origin, direction, target)
            inputs = obs.UpdateInputs(
                step=jnp.asarray(5, jnp.int32),
                active=jnp.asarray(True),
                origins=origin,
                directions=direction,
                measured=measured_ranges,
                in_view=jnp.ones(4, bool),
            )
            new, new_size = thesis.update_state(
                obs.propagate(state, 1, dt), size, inputs, predicted, config, gains
            )
            return jnp.concatenate([new.S.reshape(-1), new.T, new.W, new_size[None]])

        return np.asarray(jax.jit(jax.vmap(one))(poses, origins, directions, measured))

    exact = run(None)
    errors = []
    for temperature in (1e-2, 1e-6):
        errors.append(np.abs(run(temperature) - exact).max(axis=1))
    means = [e.mean() for e in errors]
    assert all(a > b for a, b in zip(means, means[1:], strict=False)), means
    # At T = 1e-6 only cases within ~1e-6 of a switch may still differ.
    assert np.mean(errors[-1] > 1e-9) < 0.02


def test_soft_hits_presence_and_range():
    target = cube(1.0)
    cast = jax.jit(lambda o, d: raycast(o, d, target.vertices, target.triangles))
    soft = jax.jit(lambda o, d, scale: soft_hits(o, d, target.vertices, target.triangles, scale))
    # Head-on (one face): presence 1 from a length scale inside the silhouette, 0 from one
    # outside, 1/2 on it; near_range is the range where the ray hits.
    y = np.linspace(-0.8, 0.8, 33)
    origins = jnp.asarray(np.stack([np.full_like(y, -2.0), y, np.full_like(y, 0.1)], 1))
    direction = jnp.broadcast_to(jnp.asarray([1.0, 0.0, 0.0]), origins.shape)
    hits = cast(origins, direction)
    result = soft(origins, direction, 0.05)
    presence = np.asarray(result.presence)
    inside = np.abs(y) < 0.45
    np.testing.assert_array_equal(presence[inside], 1.0)
    np.testing.assert_array_equal(presence[np.abs(y) > 0.55], 0.0)
    np.testing.assert_allclose(presence[np.isclose(np.abs(y), 0.5)], 0.5)
    np.testing.assert_allclose(
        np.asarray(result.near_range)[inside], np.asarray(hits.range)[inside]
    )
    # An oblique view (three faces, so edges between visible faces cross the silhouette):
    # the hit indicator as the scale goes to 0, and a finite gradient.
    rng = np.random.default_rng(0)
    o = jnp.asarray(np.column_stack([np.full(400, -2.0), rng.uniform(-1, 1, (400, 2))]))
    d = jnp.broadcast_to(jnp.asarray([1.0, 0.35, 0.25]), o.shape)
    hit = np.asarray(cast(o, d).hit)
    np.testing.assert_array_equal(np.asarray(soft(o, d, 1e-9).presence), hit.astype(float))
    grad = jax.jit(jax.grad(lambda x: soft(o + x, d, 0.05).presence.sum()))
    assert np.all(np.isfinite(np.asarray(grad(jnp.zeros(3)))))
    np.testing.assert_allclose(
        np.asarray(smooth_step(jnp.asarray([-2.0, -1, 0, 1, 2]))), [0, 0, 0.5, 1, 1]
    )


def test_relaxation_temperature_validation():
    target = cube(1.0)
    with pytest.raises(ValueError, match="relaxation_temperature"):
        obs.ObserverConfig(target=target, dt=1e-3, n_scans=16, relaxation_temperature=0.0)
    with pytest.raises(ValueError, match="relaxation_temperature.*predictions"):
        obs.ObserverConfig(
            target=target, dt=1e-3, n_scans=16, relaxation_temperature=0.1, predictions="stored"
        )
    dent = Mesh(
        vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.2, -1.0]],
        triangles=[[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3], [0, 1, 4]],
        name="dent",
    )
    with pytest.raises(ValueError, match="convex"):
        obs.ObserverConfig(target=dent, dt=1e-3, n_scans=16, relaxation_temperature=0.1)


def test_tuning_finds_the_best_size_gain(problem, tuned):
    _, report = tuned
    # The exact loss on a log grid of s over the bounds (batches of `population`, the shape
    # the tuners' own evaluations use).
    grid = np.linspace(0.0, 1.0, 24)
    values = np.concatenate(
        [search.exact_losses(problem, grid[i : i + 8, None]) for i in range(0, 24, 8)]
    )
    best = int(np.argmin(values))
    assert 0 < best < len(grid) - 1, "the optimum must be inside the bounds"
    s_best = float(np.exp(np.log(1e-4) + grid[best] * np.log(0.05 / 1e-4)))
    s_tuned = report["gains"]["tuned"]["s"]
    spacing = np.log(0.05 / 1e-4) / (len(grid) - 1)
    assert abs(np.log(s_tuned / s_best)) < 1.5 * spacing
    assert report["training_loss"]["tuned"] <= 1.02 * values[best]
    assert report["training_loss"]["tuned"] < 0.5 * report["training_loss"]["default"]
    # Every peer gets near the optimum too at the same budget (24 simulations).
    for peer in ("random_search", "cmaes", "tpe"):
        s_peer = report["gains"][peer]["s"]
        assert abs(np.log(s_peer / s_best)) < 3 * spacing, (peer, s_peer, s_best)


def test_tune_cli_writes_outputs_and_report(tuned):
    out, report = tuned
    for name in ("tuned_gains.toml", "tuning_report.json", "loss.png"):
        assert (out / name).stat().st_size > 0
    for key in REPORT_KEYS:
        assert key in report
    assert set(report["settling_time_s"]) == {"default", "tuned"}
    assert report["best_method"] in {"default", *PEERS}
    assert report["conclusion"]
    assert set(report["heldout_loss_median"]) == {"default", *PEERS}
    # Equal budgets: every tuner spends at most the budget; the population tuners all of it.
    budget = report["budget_training_batch_simulations"]
    used = report["training_batch_simulations_used"]
    assert set(used) == set(PEERS)
    assert all(max(runs) <= budget for runs in used.values())
    assert used["random"] == used["tpe"] == [budget] * 2
    assert used["cmaes"] == [budget // 8 * 8] * 2
    # A gradient counts as three simulations (the history is the first seed's).
    steps = [h for h in report["history"]["gradient"] if h["kind"] == "relaxed"]
    exact = [h for h in report["history"]["gradient"] if h["kind"] == "exact"]
    assert used["gradient"][0] == 3 * len(steps) + len(exact)
    # --seeds 2: every tuner twice; medians and ranges of the runs, best_method on medians.
    assert report["seeds"] == 2
    by_seed, medians = report["heldout_loss_by_seed"], report["heldout_loss_median"]
    for name in PEERS:
        assert len(by_seed[name]) == 2
        assert medians[name] == pytest.approx(np.median(by_seed[name]))
        assert report["heldout_loss_range"][name] == [min(by_seed[name]), max(by_seed[name])]
    assert report["best_method"] == min(medians, key=medians.get)
    # The gradient at the tuned point against central differences of the exact loss.
    check = report["gradient_check"]["gains"]
    assert [c["gain"] for c in check] == ["s"]
    assert np.isfinite(check[0]["gradient"])
    assert all(np.isfinite(v) for v in check[0]["central_difference"].values())
    # The shipping decision: the default scene checked with the default gains (and the
    # winner's, where a tuner won), a reason either way.
    shipped = report["shipped_defaults"]
    scene = shipped["default_scene"]
    assert len(scene["default"]["final_orientation_deg"]) == 2
    assert (scene["best"] is None) == (report["best_method"] == "default")
    assert isinstance(shipped["ship"], bool) and shipped["reason"]
    # The held-out loss by motion: the one motion of the tiny configuration.
    assert set(report["heldout_loss_by_motion"]["tuned"]) == {"stationary"}
    np.testing.assert_allclose(
        report["heldout_loss_by_motion"]["tuned"]["stationary"], report["heldout_loss_tuned"]
    )


def test_frozen_gains_stay_unchanged(tuned):
    _, report = tuned
    default, result = report["gains"]["default"], report["gains"]["tuned"]
    for name in ("R", "omega", "alpha", "p", "v", "a"):
        assert result[name] == default[name]
        for peer in ("cmaes", "random_search", "tpe"):
            assert report["gains"][peer][name] == default[name]
    assert result["s"] != default["s"]


def test_tuned_gains_toml_round_trips_into_simulate(tuned, problem):
    out, report = tuned
    section = config_lib.gains_from_toml(out / "tuned_gains.toml")
    config = tuning_config_from_dict(copy.deepcopy(TINY))
    scenario, gains = config_lib.build(dataclasses.replace(config.simulation, gains=section))
    assert gains.to_dict() == report["gains"]["tuned"]
    # The loaded gains reproduce the tuned training loss through `simulate`.
    group = problem.training.groups[0]
    errors = []
    for i in range(int(group.measured.shape[0])):
        member = eqx.tree_at(
            lambda s: (s.key, s.initial_error),
            scenario,
            (group.keys[i], jax.tree.map(lambda x, i=i: x[i], group.initial_errors)),
        )
        summary = sim.simulate(member, gains, save="summary").summary
        errors.append(float(summary.mean_size_error) / float(group.normaliser[i, 2]))
    np.testing.assert_allclose(np.mean(errors), report["training_loss"]["tuned"], rtol=1e-9)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["gains"].update(bounds={}), r"\[gains\] bounds\.s"),
        (lambda d: d["gains"].update(bounds={"s": [0.1, 0.01]}), r"\[gains\] bounds\.s"),
        (lambda d: d["gains"].update(tune=["s", "x"]), r"\[gains\] tune"),
        (lambda d: d["gains"].update(frozen=["s"]), r"\[gains\] tune"),
        (lambda d: d["method"].update(budgett=3), r"unknown key \[method\] budgett"),
        (lambda d: d["method"].update(budget=4), r"\[method\] budget"),
        (lambda d: d["method"].update(temperatures=[0.01, 0.1]), r"\[method\] temperatures"),
        (lambda d: d["method"].update(name="simplex"), r"\[method\] name"),
        (lambda d: d["shipping"].update(seeds=-1), r"\[shipping\] seeds = -1: must be an int"),
        (lambda d: d["shipping"].update(duration=0), r"\[shipping\] duration = 0: must be > 0"),
        (lambda d: d["heldout"].update(seed=0), r"\[heldout\] seed"),
        (lambda d: d["scenarios"].update(size=[0.3, 0.1]), r"\[scenarios\] size"),
        (
            lambda d: d["scenarios"].update(motions=[{"kind": "spin"}]),
            r"motions\[0\].*\[motion\] kind",
        ),
        (
            lambda d: d["simulation"]["run"].update(duration=-1.0),
            r"\[simulation\] \[run\] duration",
        ),
        (
            lambda d: d["simulation"]["observer"].update(variant="robust"),
            r"\[simulation.observer\] variant",
        ),
        (lambda d: d.update(extra={}), r"unknown section \[extra\]"),
        (lambda d: d["scenarios"].update(faces_visible=[0]), r"\[scenarios\] faces_visible"),
        (lambda d: d["scenarios"].update(faces_visible=[]), r"\[scenarios\] faces_visible"),
        (
            lambda d: d["heldout"].update(extra_motions=[{"kind": "spin"}]),
            r"\[heldout\] extra_motions\[0\].*\[motion\] kind",
        ),
    ],
)
def test_bad_tuning_config_names_the_key(change, message):
    data = copy.deepcopy(TINY)
    change(data)
    with pytest.raises(ValueError, match=message):
        tuning_config_from_dict(data)


def test_time_constant_is_tuned_as_the_recursive_observers_option():
    """`time_constant` in [gains] tune: the recursive observer's forgetting, traced through
    the scenarios' options (`tuning.problem.Tunables`): the same summaries as the option
    set in [observer_options] (a static value, compiled in), and a value that matters."""
    from tuning.problem import build_batch, summaries, tunables_of

    data = copy.deepcopy(TINY)
    data["simulation"]["observer"] = {"variant": "recursive"}
    data["method"]["temperatures"] = []
    data["gains"] = {
        "tune": ["s", "time_constant"],
        "bounds": {"s": [1e-3, 0.1], "time_constant": [0.05, 50.0]},
    }
    config = tuning_config_from_dict(data)
    assert config.tuned == ("s", "time_constant") and config.tuned_options == ("time_constant",)
    assert config.base_parameters()["time_constant"] == 5.0
    assert config.initial["time_constant"] == 5.0
    batch = build_batch(config, config.training)
    run = eqx.filter_jit(summaries)  # one program for every traced value
    values = config.base_gains() | {"time_constant": 0.05}
    traced = run(tunables_of(values, config.tuned, jnp.float64), batch)
    # The same value as a static option (what an [observer_options] table builds).
    assert batch.stacked is not None  # the groups run as one program (`Batch.stacked`)
    static = eqx.tree_at(
        lambda b: b.stacked.scenario.observer.options,
        batch,
        recursive.RecursiveOptions(time_constant=0.05),
        is_leaf=lambda x: x is None,
    )
    expected = summaries(obs.Gains(**config.base_gains()), static)
    for a, b in zip(jax.tree.leaves(traced), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-13)
    default = run(tunables_of(values | {"time_constant": 5.0}, config.tuned, jnp.float64), batch)
    assert not np.allclose(traced.mean_size_error, default.mean_size_error, rtol=1e-6)
    # The tuned file carries it as an observer option.
    from tuning.cli import _gains_toml

    written = tomllib.loads(_gains_toml(values, ["header"]))
    assert written["observer_options"] == {"time_constant": 0.05}
    # Only the recursive observer has it.
    data["simulation"]["observer"] = {"variant": "thesis"}
    with pytest.raises(ValueError, match="'time_constant' is an option of the recursive"):
        tuning_config_from_dict(data)


def test_tune_cli_rejects_bad_config(tmp_path, capsys):
    from jaxscan.cli import main

    data = copy.deepcopy(TINY)
    data["loss"]["size"] = -1.0
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    assert main(["tune", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "[loss] size" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_default_tuning_config_is_valid():
    from tuning.config import motion_label
    from tuning.problem import cases

    config = load_tuning_config()
    assert config.tuned == obs.Gains.names() + ("time_constant",)
    # The default observer of `jaxscan simulate`, its default gains the baseline.
    assert config.simulation.observer == config_lib.SimulationConfig().observer
    assert config.simulation.observer.variant == "recursive"
    assert config.base_gains() == obs.default_gains("recursive").to_dict()
    assert config.method.temperatures == ()
    # Still, rotating, translating and screwing, each with 1-3 faces; one more motion held out.
    labels = [motion_label(m) for m in config.motions]
    assert labels == [
        "stationary",
        "rotating 10 deg/s about z",
        "translating 5 mm/s along y",
        "rotating 10 deg/s about z + translating 5 mm/s along y",
    ]
    assert [motion_label(m) for m in config.extra_heldout_motions] == ["rotating 15 deg/s about x"]
    assert len(cases(config)) == 12 and len(cases(config, heldout=True)) == 15
    assert config.training.per_motion * len(cases(config)) == 48
    assert config.heldout.seed != config.training.seed
    assert config.training.position_m == (0.01, 0.03)
    assert config.simulation.noise.walk


def test_print_config_prints_what_runs_and_reloads_the_same(tmp_path, capsys):
    import tomllib

    from jaxscan.cli import main
    from tuning.config import tuning_config_toml

    # A [simulation] config file (relative to the tuning file), the gains left out (the
    # thesis defaults), held-out ranges left out (copied from [scenarios]), --method given.
    (tmp_path / "base.toml").write_text(
        "[observer]\nvariant = 'thesis'\nbias_compensation = false\n[run]\nduration = 0.2\n"
    )
    data = copy.deepcopy(TINY)
    data["simulation"] = {"config": "base.toml", "noise": {"model": "none"}}
    path = tmp_path / "tune.toml"
    path.write_text(tomli_w.dumps(data))
    given = ["tune", "--config", str(path), "--method", "cmaes"]
    assert main([*given, "--print-config"]) == 0
    printed = capsys.readouterr().out
    values = tomllib.loads(printed)
    assert "config" not in values["simulation"]
    assert values["simulation"]["run"]["duration"] == 0.2
    assert values["simulation"]["observer"]["bias_compensation"] is False
    assert values["simulation"]["noise"]["model"] == "none"
    assert values["simulation"]["scanner"]["n_scans"] == 1024  # the preset's, stated
    assert values["simulation"]["gains"] == {**TINY["simulation"]["gains"]}
    assert values["method"]["name"] == "cmaes" and values["method"]["learning_rate"] == 0.1
    assert values["heldout"]["rotation_deg"] == [5.0, 10.0] and values["heldout"]["seed"] == 1
    assert values["gains"]["frozen"] == ["R", "omega", "alpha", "p", "v", "a"]
    assert values["gains"]["initial"] == {"s": 0.003}
    assert values["loss"]["floor_size"] == 0.01

    again = tmp_path / "elsewhere" / "printed.toml"
    again.parent.mkdir()
    again.write_text(printed)
    assert main(["tune", "--config", str(again), "--print-config"]) == 0
    assert capsys.readouterr().out == printed  # a fixed point
    original = load_tuning_config(path).with_method("cmaes")
    reloaded = load_tuning_config(again)
    effective = config_lib.effective_config(original.simulation)
    assert dataclasses.replace(reloaded, source=None) == dataclasses.replace(
        original, simulation=effective, source=None
    )

    # Read with float64 off (as `jaxscan tune` parses), the defaulted gains and initial
    # values are the written ones, not their float32 roundings (0.0030000000260770321).
    with jax.enable_x64(False):
        parsed = load_tuning_config(path)
        base = parsed.base_gains()
    assert parsed.initial == {"s": 0.003} and base["R"] == 0.005 and base["s"] == 0.003
    assert tuning_config_toml(parsed.with_method("cmaes")) == printed


def test_motion_labels_name_the_motion():
    from tuning.config import motion_label

    def label(**motion):
        return motion_label(config_lib.config_from_dict({"motion": motion}).motion)

    assert label(kind="stationary") == "stationary"
    assert label(kind="twist", twist=[0, 0, 0, 0, 0, 0]) == "stationary"
    assert label(kind="twist", twist=[0.2617993877991494, 0, 0, 0, 0, 0]) == (
        "rotating 15 deg/s about x"
    )
    assert label(kind="twist", twist=[0, 0, 0, 0, 0.005, 0]) == "translating 5 mm/s along y"
    assert label(kind="twist", twist=[0.1, 0.1, 0, 0, 0, 0]).startswith(
        "rotating 8.1 deg/s about [0.71, 0.71, 0.00]"
    )


def test_groups_run_stacked_as_one_program_like_one_program_each():
    """Cases that differ in their motion only (here 2 motions x 2 visible-face counts) run
    as one `vmap` over groups and members (`Batch.stacked`): the same summaries as the loop
    over groups, and the losses by motion and case are the means of their scenarios'."""
    from tuning.problem import Batch, build_batch, losses_by_group, summaries

    data = copy.deepcopy(TINY)
    data["scenarios"]["motions"] = [
        {"kind": "stationary"},
        {"kind": "twist", "twist": [0.0, 0.0, 0.2, 0.0, 0.0, 0.0]},
    ]
    data["scenarios"]["faces_visible"] = [2, 3]
    data["scenarios"]["per_motion"] = 1
    config = tuning_config_from_dict(data)
    batch = build_batch(config, config.training)
    assert batch.stacked is not None and batch.stacked.measured.shape[:2] == (4, 1)
    assert [g.label for g in batch.groups] == [
        "stationary, 2 faces",
        "stationary, 3 faces",
        "rotating 11.5 deg/s about z, 2 faces",
        "rotating 11.5 deg/s about z, 3 faces",
    ]
    looped = Batch(groups=batch.groups, max_updates=batch.max_updates, stacked=None)
    gains = obs.Gains(R=0.005, s=0.003)
    stacked_summary = eqx.filter_jit(summaries)(gains, batch)
    # The loop over groups run eagerly: each group's `vmap` of `simulate.observe` runs its own
    # jitted observer program, the groups' programs the same one (they differ in traced values
    # only), compiled once. (Under one `jit` the loop inlined the four groups' observers into
    # one program that compiled 4x longer: 17 s of this test's 34 s alone.)
    looped_summary = summaries(gains, looped)
    for a, b in zip(jax.tree.leaves(stacked_summary), jax.tree.leaves(looped_summary), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)
    weights = np.asarray([1.0, 0.0, 1.0]) / 2
    by_group = losses_by_group(stacked_summary, batch, weights)
    each = [
        float(
            (
                float(stacked_summary.mean_orientation_error[i]) / float(g.normaliser[0, 0])
                + float(stacked_summary.mean_size_error[i]) / float(g.normaliser[0, 2])
            )
            / 2
        )
        for i, g in enumerate(batch.groups)
    ]
    assert by_group["case"] == pytest.approx(
        dict(zip([g.label for g in batch.groups], each, strict=True))
    )
    assert by_group["motion"] == pytest.approx(
        {"stationary": np.mean(each[:2]), "rotating 11.5 deg/s about z": np.mean(each[2:])}
    )


@settings(max_examples=60, deadline=None)
@given(
    tuned=st.lists(
        st.sampled_from(obs.Gains.names() + ("time_constant",)), min_size=1, max_size=8, unique=True
    ),
    low_exponent=st.floats(-6.0, -1.0),
    decades=st.floats(0.5, 4.0),
    place=st.floats(0.0, 1.0),
)
def test_log_space_parametrisation_round_trips(tuned, low_exponent, decades, place):
    """u <-> gains <-> theta: a gain (or the time constant) inside its bounds comes back from
    its u and its theta (float64); the frozen gains keep their values; theta = logit(u)
    inverts the sigmoid."""
    from tuning.config import GAIN_NAMES, PARAMETER_NAMES
    from tuning.problem import Parametrisation, gains_dict, logit

    tuned = [name for name in PARAMETER_NAMES if name in tuned]  # the configuration's order

    low, high = 10.0**low_exponent, 10.0 ** (low_exponent + decades)
    fixed = np.arange(1.0, 8.0) * 1e-3
    parametrisation = Parametrisation(
        tuned=tuple(tuned),
        log_low=jnp.full(len(tuned), np.log(low)),
        log_high=jnp.full(len(tuned), np.log(high)),
        fixed=jnp.asarray(fixed),
    )
    # Values spread over the box: the i-th tuned gain at (place + i / 7) mod 1 of its decades.
    unit = (place + np.arange(len(tuned)) / 7.0) % 1.0
    values = {name: float(low * (high / low) ** u) for name, u in zip(tuned, unit, strict=True)}
    np.testing.assert_allclose(parametrisation.unit_of(values), unit, atol=1e-12)
    back = gains_dict(parametrisation.tunables_from_unit(jnp.asarray(unit)))
    for name in GAIN_NAMES:
        expected = values[name] if name in tuned else fixed[GAIN_NAMES.index(name)]
        np.testing.assert_allclose(back[name], expected, rtol=1e-12)
    assert ("time_constant" in back) == ("time_constant" in tuned)
    if "time_constant" in tuned:
        np.testing.assert_allclose(back["time_constant"], values["time_constant"], rtol=1e-12)
    inside = np.clip(unit, 0.02, 0.98)
    theta = parametrisation.theta_of(values)
    np.testing.assert_allclose(theta, logit(inside), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.nn.sigmoid(jnp.asarray(theta))), inside, atol=1e-12)
    through_theta = gains_dict(parametrisation.tunables(jnp.asarray(theta)))
    for name in tuned:
        expected = low * (high / low) ** inside[tuned.index(name)]
        np.testing.assert_allclose(through_theta[name], expected, rtol=1e-10)


def test_adam_steps_share_the_gradient_program_and_descend(problem):
    """`optimiser = "adam"` (optimistix.OptaxMinimiser) runs eagerly around the same compiled
    loss-and-gradient program as BFGS (`search.value_and_gradient`): within the budget, it
    ends below the start's exact loss."""
    data = copy.deepcopy(TINY)
    data["method"].update(optimiser="adam", learning_rate=0.3)
    config = tuning_config_from_dict(data)
    result = search.tune_gradient(problem, config, log=lambda message: None)
    start = result.history[0]
    assert start["kind"] == "exact" and result.simulations <= config.method.budget
    assert result.training_loss < 0.5 * start["loss"]
    steps = [h for h in result.history if h["kind"] == "relaxed"]
    assert len(steps) >= 3 and all(np.isfinite(h["loss"]) for h in steps)
    # The program is public: gradient_check and users call it directly.
    theta = jnp.asarray(problem.parametrisation.theta_of({"s": 0.003}))
    batch = problem.training.with_temperature(0.01)
    value, gradient = search.value_and_gradient(
        theta, batch, problem.parametrisation, problem.weights
    )
    assert np.isfinite(float(value)) and gradient.shape == (1,)


def test_shipping_decision_keeps_the_default_scenes_accuracy():
    from tuning import shipping

    def scene(orientation, size):
        return {
            "final_orientation_deg": [orientation] * 8,
            "median_orientation_deg": orientation,
            "median_abs_size_pct": size,
        }

    default = scene(0.25, 0.05)
    ship = shipping.decide("cmaes", 0.6, 0.5, default, scene(0.26, 0.05))
    assert ship["ship"] and "candidate defaults" in ship["reason"]
    # 0.25 -> 0.40 deg: more than TOLERANCE worse on the default scene, not shipped.
    worse = shipping.decide("cmaes", 0.6, 0.5, default, scene(0.40, 0.05))
    assert not worse["ship"] and "orientation 0.25 -> 0.4" in worse["reason"]
    assert not shipping.decide("default", 0.6, 0.6, default, None)["ship"]
    assert "not checked" in shipping.decide("cmaes", 0.6, 0.5, None, None)["reason"]
