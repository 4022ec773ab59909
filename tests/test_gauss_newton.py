import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxscan import config as config_lib
from jaxscan import gauss_newton as gn
from jaxscan import mesh
from jaxscan import observer as obs
from jaxscan import simulate as sim
from jaxscan.faces import mesh_faces


@pytest.fixture(autouse=True)
def _x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


# One static structure serves every simulation (a Gauss-Newton observer program costs 20-45 s
# to compile): the noise-free scene seen with a fast pan for DURATION, a window of WINDOW rays,
# MAX_UPDATES scan entries and the whole history saved. The faces shown, the initial error and
# the gains are traced values.
DURATION = 1.5
WINDOW = 256
MAX_UPDATES = 1536


def _build(faces=2, duration=DURATION, noise=False, window=WINDOW, **error):
    config = config_lib.config_from_dict(
        {
            "scene": {"faces_visible": faces},
            "noise": {"model": "hokuyo_ubg04lx" if noise else "none", "walk": False},
            "observer": {"variant": "gauss_newton", "window_size": window},
            "scanner": {"sweep_time": 0.25},
            "initial_error": {"rotation_deg": 0.0, "size": 0.0, **error},
            "run": {"duration": duration},
        }
    )
    return config_lib.build(config)


def _simulate(scenario, gains):
    result = sim.simulate(scenario, gains, save="full", max_updates=MAX_UPDATES)
    assert not bool(result.summary.update_overflow)
    return result


def test_chord_of_the_unit_cube():
    faces = mesh_faces(mesh.cube(1.0))
    size = jnp.asarray(0.1)
    origins = jnp.array([[-1.0, 0.0, 0.0], [-1.0, 0.03, 0.0], [-1.0, 0.08, 0.0]])
    directions = jnp.array([[1.0, 0.0, 0.0]] * 3)
    chords = gn.chord(origins, directions, faces, size)
    # Through the cube along x: the edge; parallel to a face and 30 mm past it: -30 mm.
    np.testing.assert_allclose(chords, [0.1, 0.1, -0.03], atol=1e-12)
    # A ray diagonal in the xy plane, aimed at the cube's centre: chord sqrt(2) size.
    diagonal = gn.chord(
        jnp.array([-1.0, -1.0, 0.0]), jnp.array([1.0, 1.0, 0.0]) / np.sqrt(2), faces, size
    )
    np.testing.assert_allclose(diagonal, 0.1 * np.sqrt(2), atol=1e-12)
    # A generic ray moved across the silhouette: the chord passes through 0 continuously.
    direction = jnp.array([1.0, 0.2, 0.1]) / jnp.linalg.norm(jnp.array([1.0, 0.2, 0.1]))
    heights = jnp.linspace(-0.3, 0.3, 20001)
    sweep = jax.vmap(lambda z: gn.chord(jnp.array([-1.0, -0.2, z]), direction, faces, size))(
        heights
    )
    assert float(jnp.max(jnp.abs(jnp.diff(sweep)))) < 1e-3
    assert float(jnp.max(sweep)) > 0 > float(jnp.min(sweep))


@eqx.filter_jit
def _last_window(scenario, truth, measured, is_target, count, window_size):
    """The observer state and the (flipped) window of the last of the first `count` updates
    (one program: run op by op, these and the residuals below took 10 s of this test)."""
    (update_steps,) = jnp.nonzero(is_target, size=count)
    source = obs.window_source(
        update_steps.astype(jnp.int32),
        jnp.ones(count, bool),
        truth.origins,
        truth.directions,
        measured,
        is_target,
        truth.in_view,
        window_size,
    )
    index = count - 1
    window = jax.tree.map(
        lambda v: jnp.flip(jax.lax.dynamic_slice_in_dim(v, index + 1, window_size), 0), source
    )
    estimate, size = sim.initial_estimate(scenario)
    state = obs.init_state(estimate, size, scenario.observer)
    state = obs.estimate(state, update_steps[index], scenario.observer)
    return state, window


@eqx.filter_jit
def _jacobians(state, window, config, options, step):
    """The residuals' presence at x = 0, then jacfwd of the residuals with that presence at
    x = 0 (columns) and their central differences (columns)."""
    faces = mesh_faces(config.target)
    present = gn.residuals(jnp.zeros(13), state, window, config, faces, options).present

    def values(x):
        return gn.residuals(x, state, window, config, faces, options, present).values

    jacobian = jax.jacfwd(values)(jnp.zeros(13))
    # The 2 x 13 displaced points in one batch (one batched copy of the residuals to compile).
    deltas = step * jnp.eye(13)
    plus, minus = jnp.split(jax.vmap(values)(jnp.concatenate([deltas, -deltas])), 2)
    numeric = (plus - minus) / (2 * step)
    return present, jacobian, numeric.T


def test_jacobian_of_the_residuals_matches_finite_differences():
    # The simulation's scenario (its ground truth is compiled once); the window of the last
    # update in the first 0.5 s.
    scenario, gains = _build(faces=2, rotation_deg=3.0, position=[0.004, 0.0, 0.002])
    truth, measured, is_target = sim.prepare(scenario)
    count = int(jnp.sum(is_target[: round(0.5 / scenario.scanner.dt)]))
    state, window = _last_window(scenario, truth, measured, is_target, count, 128)
    options = gn.GaussNewtonOptions()
    present, jacobian, numeric = _jacobians(state, window, scenario.observer, options, 1e-7)
    assert int(jnp.sum(present)) > 100
    for column in range(13):
        np.testing.assert_allclose(jacobian[:, column], numeric[:, column], rtol=1e-4, atol=1e-3)


def test_noise_free_two_faces_converges_from_a_2_cm_position_error():
    scenario, gains = _build(faces=2, position=[0.0, 0.02, 0.0])
    summary = _simulate(scenario, gains).summary
    assert float(summary.final_position_error) < 1e-3
    assert float(jnp.rad2deg(summary.final_orientation_error)) < 0.5
    assert abs(float(summary.final_size_error)) < 0.01


def test_size_never_drops_below_its_floor():
    scenario, _ = _build(faces=3, size=-0.5)
    gains = obs.Gains(R=3.0, omega=0.0, alpha=0.0, p=3.0, v=0.0, a=0.0, s=30.0)
    result = _simulate(scenario, gains)
    assert float(jnp.min(result.history.size)) >= gn.GaussNewtonOptions().min_size


def test_options_are_validated():
    with pytest.raises(ValueError, match="colour: unknown for variant 'gauss_newton'"):
        gn.options_from_dict({"colour": 1})
    with pytest.raises(ValueError, match="edges = 1: must be true or false"):
        gn.options_from_dict({"edges": 1})
    with pytest.raises(ValueError, match=r"\[observer_options\] damping = -1"):
        config_lib.config_from_dict(
            {"observer": {"variant": "gauss_newton"}, "observer_options": {"damping": -1.0}}
        )
    scenario, _ = _build(duration=0.1)
    with pytest.raises(ValueError, match="window_size = 0"):
        obs.ObserverConfig(
            target=scenario.observer.target,
            dt=scenario.observer.dt,
            n_scans=scenario.observer.n_scans,
            variant="gauss_newton",
        )
