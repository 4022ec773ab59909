"""Tests of the exact sparse measurement and separation (`jaxscan.gated`).

The subset samplers must give the bits of `jax.random` (so an upgrade of jax that changes
them fails here), and `measure_gated`/`identify_gated` must equal the dense
`simulate.measure`/`simulate.identify` at the relevant steps, bit for bit, with the dense
flags false everywhere else.
"""

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import observer_reference
import pytest

from jaxscan import config as config_lib
from jaxscan import gated
from jaxscan import observer as obs
from jaxscan import simulate as sim

SEEDS = (0, 2**31 - 1)
# (36, 1024) is the (n_lines, n_scans) of `measure`'s draw for the 1 s benchmark.
FULL = (36, 1024)
SHAPES = ((), (3, 5), FULL)
# Every subset sampler is called on indices of this one length (one compilation each).
N_INDEX = 36864 + 256


@pytest.fixture(params=[True, False], ids=["x64", "x32"])
def x64(request):
    """Run with jax_enable_x64 on and off (the rademacher draw depends on it)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param)
    yield request.param
    jax.config.update("jax_enable_x64", previous)


def _bits(x) -> np.ndarray:
    x = np.asarray(x)
    return x.view({1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}[x.dtype.itemsize])


def _check_sampler(draw, at, shapes=SHAPES):
    """`at` at every flat index, then at random ones (repeats, any order), equals `draw` on
    the full shape, bit for bit, for typed keys of several seeds and a raw key."""
    keys = [jax.random.key(seed) for seed in SEEDS] + [jax.random.PRNGKey(SEEDS[0])]
    for shape in shapes:
        size = int(np.prod(shape))
        rng = np.random.default_rng(size)
        index = np.concatenate([np.arange(size), rng.integers(0, size, N_INDEX - size)])
        for key in keys:
            full = np.asarray(draw(key, shape)).reshape(-1)
            subset = at(key, jnp.asarray(index, jnp.int32))
            np.testing.assert_array_equal(_bits(subset), _bits(full[index]), err_msg=str(shape))


# --------------------------------------------------------------------------- samplers


def test_random_bits_at_equals_jax():
    for width, dtype in ((32, jnp.uint32), (64, jnp.uint64)):
        _check_sampler(
            lambda key, s, d=dtype: jax.random.bits(key, s, d),
            lambda key, i, w=width: gated.random_bits_at(key, i, w),
            shapes=(FULL,),
        )


def test_normal_at_equals_jax_float32_float64():
    for dtype in (jnp.float32, jnp.float64):
        _check_sampler(
            lambda key, s, d=dtype: jax.random.normal(key, s, d),
            lambda key, i, d=dtype: gated.normal_at(key, i, d),
        )


def test_rademacher_at_equals_jax(x64):
    _check_sampler(
        lambda key, s: jax.random.rademacher(key, s, jnp.int32),
        lambda key, i: gated.rademacher_at(key, i, jnp.int32),
    )
    # The float32 normal without x64 as well (the benchmark's setting).
    if not x64:
        _check_sampler(
            lambda key, s: jax.random.normal(key, s, jnp.float32),
            lambda key, i: gated.normal_at(key, i, jnp.float32),
            shapes=(FULL,),
        )


def test_uniform_at_equals_jax():
    """minval/maxval other than (-1, 1) exercise the multiply-add jax contracts into an FMA."""
    _check_sampler(
        lambda key, s: jax.random.uniform(key, s, jnp.float32, -2.0, 3.0),
        lambda key, i: gated.uniform_at(key, i, jnp.float32, -2.0, 3.0),
        shapes=(FULL,),
    )


def test_normal_is_bounded_by_z_bound():
    """|z| <= Z_BOUND for every float32 normal jax can draw, and at the float64 extremes."""
    mantissas = jnp.arange(2**23, dtype=jnp.uint32)
    z = np.asarray(gated.bits_to_normal(mantissas << 9, jnp.float32))
    assert np.all(np.isfinite(z))
    assert np.abs(z).max() < gated.Z_BOUND
    assert 5.0 < np.abs(z).max() < 5.6
    ends = np.concatenate([np.arange(2**16), 2**52 - 1 - np.arange(2**16)]).astype(np.uint64)
    z = np.asarray(gated.bits_to_normal(jnp.asarray(ends << np.uint64(12)), jnp.float64))
    assert np.all(np.isfinite(z))
    assert np.abs(z).max() < gated.Z_BOUND
    assert 8.0 < np.abs(z).max() < 9.0
    # erfinv is increasing, so the ends bound every value in between.
    assert np.all(np.diff(z[: 2**16]) >= 0) and np.all(np.diff(z[2**16 :]) <= 0)


def test_unsupported_keys_are_refused():
    with pytest.raises(ValueError, match="threefry2x32"):
        gated.normal_at(jax.random.key(0, impl="rbg"), jnp.arange(3))
    with pytest.raises(ValueError, match="single key"):
        gated.normal_at(jax.random.split(jax.random.key(0), 2), jnp.arange(3))


# --------------------------------------------------------------------------- scenes

_ground_truth = eqx.filter_jit(sim.ground_truth)
# Compilation dominates this file's runtime, so the scenes share compiled programs: the
# ground truth and measure() get one reference observer (they do not depend on it), every
# batch has BATCH keys, and the scenes with many relevant steps are padded to one length.
BATCH = 4
LONG = 6272
_dense_measure = eqx.filter_jit(jax.vmap(sim.measure, in_axes=(None, None, 0)))
_dense_identify = eqx.filter_jit(jax.vmap(sim.identify, in_axes=(None, 0)))
_sparse_measure = eqx.filter_jit(jax.vmap(gated.measure_gated, in_axes=(None, None, None, 0)))
_sparse_identify = eqx.filter_jit(jax.vmap(gated.identify_gated, in_axes=(None, None, 0)))


def _reference_observer(scenario):
    """The scenario with the default thesis observer (what cast and noise do not use)."""
    reference = obs.ObserverConfig(
        target=scenario.observer.target,
        dt=scenario.observer.dt,
        n_scans=scenario.observer.n_scans,
    )
    return dataclasses.replace(scenario, observer=reference)


def _config(duration=0.25, dtype="float32", **sections):
    data = {
        "observer": {"variant": "thesis", "bias_compensation": False},
        "run": {"duration": duration, "dtype": dtype},
    }
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    scenario, _ = config_lib.build(config_lib.config_from_dict(data))
    return scenario


def _scene(**sections):
    """A 0.25 s variant of the benchmark scenario and its ground truth."""
    scenario = _config(**sections)
    return scenario, _ground_truth(_reference_observer(scenario))


class _Observer(NamedTuple):
    """What simulate.identify uses of a Scenario (so that its program is shared by scenes
    with other noise models)."""

    observer: obs.ObserverConfig


def _with_observer(scenario, **changes):
    observer = dataclasses.replace(scenario.observer, **changes)
    return dataclasses.replace(scenario, observer=observer)


def _sequential_flags(scenario, measured):
    """Algorithm 3 step by step (tests/observer_reference.py), per batch member."""
    config = scenario.observer
    return np.stack(
        [
            observer_reference.identify(
                row,
                difference=config.difference_assumption,
                range_rule=config.range_assumption,
                delta_max=config.delta_max,
                r_max=config.r_max,
            )
            for row in measured
        ]
    )


def _check_exact(scenario, truth, steps, seed=0, dense_flags=True):
    """Measured bits and flags at the relevant steps equal the dense ones; dense flags are
    false off the set; the padding is NaN / false. The dense flags are `simulate.identify`'s
    or, with dense_flags=False, the sequential reference's (which spares compiling
    simulate.identify, an associative scan, once more per observer setting;
    test_benchmark_scene_is_sparse_and_exact checks that the two agree). Returns the dense
    (measured, flags)."""
    keys = jax.random.split(jax.random.key(seed), BATCH)
    plain = _reference_observer(scenario)
    if scenario.noise is None:
        dense_measured = np.stack([sim.measure(plain, truth, key) for key in keys])
    else:
        dense_measured = np.asarray(_dense_measure(plain, truth, keys))
    measured = np.asarray(_sparse_measure(plain, truth, steps, keys))
    flags = np.asarray(_sparse_identify(scenario, steps, measured))
    if dense_flags:
        reference = np.asarray(_dense_identify(_Observer(scenario.observer), dense_measured))
    else:
        reference = _sequential_flags(scenario, dense_measured)
    k = steps.n_relevant
    index = np.asarray(steps.steps)
    position = np.asarray(steps.position)
    n = scenario.n_steps
    assert index.shape[0] % gated.PAD_MULTIPLE == 0 and index.shape[0] >= max(k, 1)
    assert np.all(np.diff(index[:k]) > 0) and np.all(index[k:] == n)
    np.testing.assert_array_equal(position[index[:k]], np.arange(k))
    assert np.sum(position >= 0) == k
    np.testing.assert_array_equal(_bits(measured[:, :k]), _bits(dense_measured[:, index[:k]]))
    assert np.all(np.isnan(measured[:, k:]))
    np.testing.assert_array_equal(flags[:, :k], reference[:, index[:k]])
    assert not flags[:, k:].any()
    off = position < 0
    assert not reference[:, off].any()
    # Which steps returned a range (the silhouettes' edge rays read it): the dense draw's.
    for member in range(len(keys)):
        returned = gated.dense_returned(steps, jnp.asarray(measured[member]))
        np.testing.assert_array_equal(np.asarray(returned), np.isfinite(dense_measured[member]))
    if scenario.observer.range_assumption:
        # The margin's premise: a skipped measurement is missing or above r_max + delta_max.
        skipped = dense_measured[:, off]
        limit = scenario.observer.r_max + scenario.observer.delta_max
        assert np.all(np.isnan(skipped) | (skipped > limit))
    return dense_measured, reference


@pytest.fixture(scope="module")
def bench():
    """The benchmark scenario (bench_simulate._scenario: thesis observer, no bias
    compensation, Hokuyo noise), float32, shortened to 0.25 s (9143 steps)."""
    return _scene()


def test_benchmark_scene_is_sparse_and_exact(bench):
    scenario, truth = bench
    steps = gated.gate_steps(scenario, truth)
    cube = np.asarray(truth.mesh) == 0
    # Only the cube's segments (68 of 9143 steps here; 931 of 36571 for the full 1 s).
    assert scenario.n_steps == 9143
    assert steps.n_relevant == cube.sum() == 68
    assert steps.steps.shape == (128,)
    np.testing.assert_array_equal(np.asarray(steps.position) >= 0, cube)
    assert int(steps.reset_before.sum()) > 0
    for seed in (0, 1):
        measured, flags = _check_exact(scenario, truth, steps, seed=seed)
        assert flags.any()
        np.testing.assert_array_equal(_sequential_flags(scenario, measured), flags)


def test_benchmark_scene_float64(bench):
    """The same truth in float64: the noise arithmetic and the draws in float64."""
    scenario, truth = bench
    truth = jax.tree.map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, truth)
    steps = gated.gate_steps(scenario, truth)
    assert steps.n_relevant == np.sum(np.asarray(truth.mesh) == 0) > 0
    _check_exact(scenario, truth, steps, seed=7, dense_flags=False)


def test_benchmark_scene_without_x64(bench):
    """The benchmark runs with x64 off, where jax draws the walk's signs differently."""
    truth = bench[1]
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        scenario = _config()
        steps = gated.gate_steps(scenario, truth)
        assert steps.n_relevant == np.sum(np.asarray(truth.mesh) == 0)
        _check_exact(scenario, truth, steps, seed=11, dense_flags=False)
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_nearer_room_makes_walls_relevant():
    """Walls at 1.5 m: within the walk's worst case of the gate, so whole wall segments are
    drawn; Hoeffding's bound (walk_tail) keeps only the cube."""
    scenario, truth = _scene(scene={"room_extents": (3.0, 3.0, 3.0)})
    cube = np.asarray(truth.mesh) == 0
    finite = np.isfinite(np.asarray(truth.ranges))
    worst = gated.gate_steps(scenario, truth, size=LONG)
    assert cube.sum() < worst.n_relevant < finite.sum()
    assert int(worst.reset_before.sum()) > 0
    _check_exact(scenario, truth, worst, seed=3)
    tail = gated.gate_steps(scenario, truth, walk_tail=10.0)
    assert tail.n_relevant == cube.sum()
    _check_exact(scenario, truth, tail, seed=3)


def test_walls_inside_the_gate():
    """Walls at 0.8-1.1 m cross r_max = 1 m, so every wall step is drawn; with delta_max =
    1 cm the noise toggles c on the walls, far from the cube's flags."""
    scenario, truth = _scene(scene={"room_extents": (1.6, 1.6, 3.0)})
    scenario = _with_observer(scenario, delta_max=0.01)
    steps = gated.gate_steps(scenario, truth, size=LONG)
    assert steps.n_relevant == np.isfinite(np.asarray(truth.ranges)).sum()
    _, flags = _check_exact(scenario, truth, steps, seed=5, dense_flags=False)
    assert (flags & (np.asarray(truth.mesh) != 0)).sum() > 100


def test_range_assumption_off_and_no_noise(bench):
    scenario, truth = bench
    finite = np.isfinite(np.asarray(truth.ranges))
    plain = _with_observer(scenario, range_assumption=False)
    steps = gated.gate_steps(plain, truth, size=LONG)
    assert steps.n_relevant == finite.sum()
    assert not steps.reset_before.any()
    _check_exact(plain, truth, steps, dense_flags=False)
    quiet = dataclasses.replace(scenario, noise=None)
    steps = gated.gate_steps(quiet, truth)
    assert steps.n_relevant == np.sum(np.asarray(truth.mesh) == 0)
    _check_exact(quiet, truth, steps)


def test_vmap_equals_one_by_one(bench):
    """Unbatched calls equal the unbatched dense draw, batched calls the batched one. Both
    equal each other except where the dense draw itself changes under vmap (XLA contracts
    multiply-adds differently there, 1 ulp; none on this short scene so far)."""
    scenario, truth = bench
    plain = _reference_observer(scenario)
    steps = gated.gate_steps(scenario, truth)
    index = np.asarray(steps.steps)[: steps.n_relevant]
    keys = jax.random.split(jax.random.key(21), BATCH)
    batched = np.asarray(_sparse_measure(plain, truth, steps, keys))
    dense_batched = np.asarray(_dense_measure(plain, truth, keys))
    batched_flags = np.asarray(_sparse_identify(scenario, steps, batched))
    dense_measure = eqx.filter_jit(sim.measure)
    one = np.stack([gated.measure_gated(plain, truth, steps, key) for key in keys[:2]])
    dense_one = np.stack([dense_measure(plain, truth, key) for key in keys[:2]])
    np.testing.assert_array_equal(_bits(one[:, : index.size]), _bits(dense_one[:, index]))
    changed = _bits(one) != _bits(batched[:2])
    np.testing.assert_array_equal(
        changed[:, : index.size], _bits(dense_one[:, index]) != _bits(dense_batched[:2, index])
    )
    assert np.all(np.abs(_bits(one).astype(np.int64) - _bits(batched[:2]).astype(np.int64)) <= 1)
    for i in range(2):
        flags = gated.identify_gated(scenario, steps, one[i])
        np.testing.assert_array_equal(flags, batched_flags[i])
    # identify_gated also takes leading batch axes directly.
    np.testing.assert_array_equal(gated.identify_gated(scenario, steps, batched), batched_flags)


def test_identify_gated_on_random_sequences(bench):
    """The compression rule alone: random dense sequences whose skipped steps are missing or
    far, against simulate.identify on the whole sequence."""
    rng = np.random.default_rng(0)
    scenario = bench[0]
    n = scenario.n_steps
    limit = scenario.observer.r_max + scenario.observer.delta_max
    trials = []
    for fraction in (0.05, 0.3, 0.6, 0.3):
        relevant = rng.random(n) < fraction
        # Skipped steps: missing, far, or just above r_max + delta_max.
        kind = rng.integers(0, 3, n)
        far_value = np.where(kind == 1, rng.uniform(limit + 0.01, 5.0, n), limit + 1e-4)
        skipped = np.where(kind == 0, np.nan, far_value)
        # Relevant steps: 10% missing, the rest around the gate, with jumps > delta_max.
        values = rng.choice([np.nan, 0.0], n, p=[0.1, 0.9]) + rng.uniform(0.3, 1.3, n)
        trials.append((relevant, np.where(relevant, values, skipped).astype(np.float32)))
    dense = np.stack([sequence for _, sequence in trials])
    expected = np.asarray(_dense_identify(_Observer(scenario.observer), dense))
    for (relevant, sequence), want in zip(trials, expected, strict=True):
        index = np.flatnonzero(relevant).astype(np.int32)
        far = ~relevant & np.isfinite(sequence)
        reset = np.array(
            [far[(index[e - 1] + 1 if e else 0) : index[e]].any() for e in range(index.size)]
        )
        pad = LONG - index.size
        position = np.full(n, -1, np.int32)
        position[index] = np.arange(index.size)
        steps = gated.GatedSteps(
            steps=jnp.asarray(np.concatenate([index, np.full(pad, n, np.int32)])),
            position=jnp.asarray(position),
            segment_start=jnp.ones(LONG, bool),
            reset_before=jnp.asarray(np.concatenate([reset, np.zeros(pad, bool)])),
            count=jnp.asarray(index.size, jnp.int32),
            n_steps=n,
        )
        compressed = np.concatenate([sequence[index], np.full(pad, np.nan, np.float32)])
        flags = np.asarray(gated.identify_gated(scenario, steps, compressed))
        np.testing.assert_array_equal(flags[: index.size], want[index])
        assert not want[~relevant].any() and not flags[index.size :].any()
        assert want[index].any() and not want[index].all() and reset.any() and not reset.all()


def test_gate_steps_refuses_tracers_and_other_scenarios(bench):
    scenario, truth = bench
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda t: gated.gate_steps(scenario, t).steps)(truth)
    steps = gated.gate_steps(scenario, truth)
    longer = dataclasses.replace(scenario, n_steps=scenario.n_steps + 1)
    with pytest.raises(ValueError, match="n_steps"):
        gated.measure_gated(longer, truth, steps, jax.random.key(0))
    with pytest.raises(ValueError, match="walk_tail"):
        gated.gate_steps(scenario, truth, walk_tail=0.0)
    with pytest.raises(ValueError, match="size"):
        gated.gate_steps(scenario, truth, size=100)


def test_window_draws_the_whole_runs_noise(bench):
    """`measure_gated(..., first_step=a)` on a window of the truth that starts on a scan line
    draws the whole run's noise there: bit for bit the dense draw at the global steps
    (what `jaxscan.segmented` relies on); `far_after` says whether a certainly-far step
    follows the last entry."""
    scenario, truth = bench
    plain = _reference_observer(scenario)
    n_scans = scenario.scanner.n_scans
    first, length = 3 * n_scans, 4 * n_scans
    window = jax.tree.map(lambda x: x[first : first + length], truth)
    window_scenario = dataclasses.replace(plain, n_steps=length)
    steps = gated.gate_steps(window_scenario, window)
    index = np.asarray(steps.steps)[: steps.n_relevant]
    assert index.size > 0
    keys = jax.random.split(jax.random.key(4), BATCH)
    windowed = np.asarray(
        jax.vmap(lambda key: gated.measure_gated(window_scenario, window, steps, key, first))(keys)
    )
    dense = np.asarray(_dense_measure(plain, truth, keys))
    np.testing.assert_array_equal(_bits(windowed[:, : index.size]), _bits(dense[:, first + index]))
    # The walls after the cube's last segment in the window are certainly far: every key
    # measures them above r_max + delta_max.
    assert bool(steps.far_after)
    limit = scenario.observer.r_max + scenario.observer.delta_max
    after = dense[:, first + index[-1] + 1 : first + length]
    assert np.any(np.all(after > limit, axis=0))


def test_data_sheet_noise_model_is_gated_exactly(bench):
    """The URG-04LX's data-sheet model (sigma = max(30 mm, 3 % of r): `sigma_floor`) on the
    benchmark scene: the gate's bounds hold it, the measured bits equal the dense ones."""
    _, truth = bench
    scenario = _config(noise={"model": "hokuyo_urg04lx"})
    assert float(scenario.noise.sigma_floor) == 0.03
    steps = gated.gate_steps(scenario, truth, size=LONG)
    assert 0 < steps.n_relevant
    _check_exact(scenario, truth, steps, seed=7, dense_flags=False)
