"""`segmented.simulate_batch_segmented` (summaries in time segments) against the one-piece
batch-last run, `batch_paths.lanes_path`, in float64."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxscan import gated as gated_lib
from jaxscan import observer as obs
from jaxscan import segmented
from jaxscan import simulate as sim

N_SCANS = 1024


def _scenario(duration, **observer):
    """The default scene, noise on, a faster pan (short runs see the cube), an initial
    error; `observer` changes the observer's separation settings."""
    scenario = sim.default_scenario(noise=True, duration=duration, variant="thesis")
    scanner = dataclasses.replace(scenario.scanner, sweep_time=0.25)
    config = dataclasses.replace(scenario.observer, **observer)
    scenario = dataclasses.replace(scenario, scanner=scanner, observer=config)
    error = sim.InitialError(rotation=jnp.array([0.2, 0.0, 0.1]), size=0.2)
    return eqx.tree_at(lambda s: s.initial_error, scenario, error)


def _assert_same(segmented_result, one_piece):
    for name in one_piece.summary.__dataclass_fields__:
        a = np.asarray(getattr(segmented_result.summary, name))
        b = np.asarray(getattr(one_piece.summary, name))
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13, err_msg=name)
    leaves = jax.tree.leaves(segmented_result.final), jax.tree.leaves(one_piece.final)
    for a, b in zip(*leaves, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)


def test_segments_equal_the_one_piece_run():
    """Six segments of two scan lines (every update's lookback in the previous segment)
    give the one-piece run's summaries and final states: same update counts, errors to
    rounding; batched gains and noise keys."""
    scenario = _scenario(0.3)
    keys = jax.random.split(jax.random.key(5), 4)
    gains = jax.tree.map(
        lambda x: jnp.asarray(x) * jnp.array([0.5, 1.0, 2.0, 4.0]), obs.Gains(R=0.005, s=0.003)
    )
    assert segmented.segment_plan(scenario.n_steps, N_SCANS, 2 * N_SCANS) == (6, 2 * N_SCANS)
    one_piece = sim.simulate_batch(
        scenario, gains, keys=keys, batched_gains=True, segment_steps=16 * N_SCANS
    )
    pieces = sim.simulate_batch(
        scenario, gains, keys=keys, batched_gains=True, segment_steps=2 * N_SCANS
    )
    assert int(np.min(one_piece.summary.n_updates)) > 200
    _assert_same(pieces, one_piece)


def test_segments_carry_the_separation_state():
    """Without the range assumption every wall step is an entry of Algorithm 3 (no
    certainly-far resets), so the flags depend on the state carried across segments and
    on the lookback's flags; the segmented run still equals the one piece, on a target
    that turns (constant twist)."""
    scenario = _scenario(0.2, range_assumption=False)
    twist = jnp.array([0.0, 0.0, 0.5, 0.02, 0.0, 0.0])
    scenario = eqx.tree_at(lambda s: s.motion.T, scenario, twist)
    keys = jax.random.split(jax.random.key(1), 2)
    gains = obs.Gains(R=0.005, s=0.003)
    one_piece = sim.simulate_batch(scenario, gains, keys=keys, segment_steps=16 * N_SCANS)
    pieces = sim.simulate_batch(scenario, gains, keys=keys, segment_steps=3 * N_SCANS)
    assert int(np.min(one_piece.summary.n_updates)) > 50
    _assert_same(pieces, one_piece)


def test_identify_continues_from_a_carried_state():
    """`identify_gated_from` on a sequence cut in two, the second part started from the
    first part's state, gives the flags of the whole sequence."""
    config = sim.default_scenario(variant="thesis").observer
    rng = np.random.default_rng(3)
    measured = rng.choice([np.nan, 0.0], (3, 400), p=[0.2, 0.8]) + rng.uniform(0.3, 1.5, (3, 400))
    reset = jnp.asarray(rng.random(400) < 0.05)
    state = gated_lib.identify_state((3,), jnp.float64)
    whole, _ = gated_lib.identify_gated_from(config, reset, measured, state)
    first, middle = gated_lib.identify_gated_from(config, reset[:150], measured[:, :150], state)
    second, _ = gated_lib.identify_gated_from(config, reset[150:], measured[:, 150:], middle)
    np.testing.assert_array_equal(np.concatenate([first, second], axis=1), whole)
    assert np.asarray(whole).any() and not np.asarray(whole).all()


@settings(max_examples=300, deadline=None)
@given(
    n_steps=st.integers(1, 3_000_000),
    n_scans=st.integers(2, 2048),
    segment_lines=st.integers(2, 200),
)
def test_segment_plan_covers_the_run_in_whole_lines(n_steps, n_scans, segment_lines):
    segment_steps = segment_lines * n_scans
    segments, length = segmented.segment_plan(n_steps, n_scans, segment_steps)
    assert length % n_scans == 0 and 2 * n_scans <= length <= segment_steps
    assert (segments - 1) * length < n_steps <= segments * length
    assert segments == -(-n_steps // segment_steps)


def test_bad_segment_steps_raise():
    scenario = _scenario(0.05)
    keys = jax.random.split(jax.random.key(0), 2)
    for bad in (1000, N_SCANS, 2.5 * N_SCANS, True):
        with pytest.raises(ValueError, match="segment_steps"):
            sim.simulate_batch(scenario, keys=keys, segment_steps=bad)
