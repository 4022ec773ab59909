"""Dense measurements: the measured range of every step (the noise model applied to the
ground truth, Algorithm 1 line 11) and the target flags c of Algorithm 3 (separation).

`jaxscan.gated` computes the same values at only the steps that can reach the observer
(the batch-last engines); these are the definitions it reproduces bit for bit.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from jaxscan import noise as noise_lib
from jaxscan import observer as obs
from jaxscan.scenario import GroundTruth, Scenario

__all__ = ["identify", "measure", "measurement_scenario"]


def measure(scenario: Scenario, truth: GroundTruth, key: PRNGKeyArray) -> Float[Array, " n"]:
    """Measured ranges (Algorithm 1 line 11, `addnoise`): NaN where there is no measurement.

    The surface random walk of the noise model runs along each revolution's scan line and
    restarts wherever the line reaches a new surface (the mesh hit changes, a miss included):
    the draft fits it to "small objects like the cube" and notes it "can get too large" over
    1 m surfaces, which a walk accumulated from the start of the field of view would already
    be on the cube (about 17 mm after the ~340 steps before it; docs/conventions.md).
    """
    if scenario.noise is None:
        return truth.ranges
    n_scans = scenario.scanner.n_scans
    n = scenario.n_steps
    n_lines = -(-n // n_scans)
    pad = n_lines * n_scans - n

    def lines(x):
        return jnp.pad(x, (0, pad), constant_values=jnp.nan).reshape(n_lines, n_scans)

    mesh_lines = jnp.pad(truth.mesh, (0, pad), constant_values=-1).reshape(n_lines, n_scans)
    new_surface = jnp.concatenate(
        [jnp.ones((n_lines, 1), bool), mesh_lines[:, 1:] != mesh_lines[:, :-1]], axis=1
    )
    measured = noise_lib.sample(
        scenario.noise,
        key,
        lines(truth.ranges),
        lines(truth.incidence),
        restart=new_surface,
    )
    measured = measured.reshape(-1)[:n]
    config = scenario.scanner
    inside = (measured >= config.r_min) & (measured <= config.r_max)
    return jnp.where(inside, measured, jnp.nan)


def identify(scenario: Scenario, measured: Float[Array, " n"]) -> Bool[Array, " n"]:
    """Algorithm 3 with the scenario's observer settings."""
    config = scenario.observer
    return obs.identify(
        measured,
        difference_assumption=config.difference_assumption,
        range_assumption=config.range_assumption,
        delta_max=config.delta_max,
        r_max=config.r_max,
    )


def measurement_scenario(scenario: Scenario) -> Scenario:
    """`scenario` with an observer configuration that holds only what `identify` reads (the
    separation settings, with the target, dt and n_scans): the ground truth, the measured
    ranges and the flags do not depend on the observer's variant, options, bias model or
    gains, so that runs differing only in those share one compiled program of them (each is
    a new XLA program otherwise: ~4-6 s of compiling on the 2-core machine). Same values."""
    config = scenario.observer
    separation = obs.ObserverConfig(
        target=config.target,
        dt=config.dt,
        n_scans=config.n_scans,
        difference_assumption=config.difference_assumption,
        range_assumption=config.range_assumption,
        delta_max=config.delta_max,
        r_max=config.r_max,
    )
    return eqx.tree_at(lambda s: s.observer, scenario, separation)
