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


def _build(faces=2, duration=1.5, noise=False, window=256, **error):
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


def test_jacobian_of_the_residuals_matches_finite_differences():
    scenario, gains = _build(faces=2, duration=0.5, rotation_deg=3.0, position=[0.004, 0.0, 0.002])
    truth, measured, is_target = sim.prepare(scenario)
    count = int(jnp.sum(is_target))
    (update_steps,) = jnp.nonzero(is_target, size=count)
    window_size = 128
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
    faces = mesh_faces(scenario.observer.target)
    options = gn.GaussNewtonOptions()
    base = gn.residuals(jnp.zeros(13), state, window, scenario.observer, faces, options)
    assert int(jnp.sum(base.present)) > 100

    def values(x):
        return gn.residuals(
            x, state, window, scenario.observer, faces, options, base.present
        ).values

    jacobian = jax.jacfwd(values)(jnp.zeros(13))
    step = 1e-7
    for column in range(13):
        delta = jnp.zeros(13).at[column].set(step)
        numeric = (values(delta) - values(-delta)) / (2 * step)
        np.testing.assert_allclose(jacobian[:, column], numeric, rtol=1e-4, atol=1e-3)


def test_noise_free_two_faces_converges_from_a_2_cm_position_error():
    scenario, gains = _build(faces=2, duration=1.5, position=[0.0, 0.02, 0.0])
    summary = sim.simulate(scenario, gains, save="summary").summary
    assert float(summary.final_position_error) < 1e-3
    assert float(jnp.rad2deg(summary.final_orientation_error)) < 0.5
    assert abs(float(summary.final_size_error)) < 0.01


def test_size_never_drops_below_its_floor():
    scenario, _ = _build(faces=3, duration=0.4, size=-0.5)
    gains = obs.Gains(R=3.0, omega=0.0, alpha=0.0, p=3.0, v=0.0, a=0.0, s=30.0)
    result = sim.simulate(scenario, gains, save="full")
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
