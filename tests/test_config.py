import tomllib

import jax
import numpy as np
import pytest

from jaxscan import config as config_lib


def test_default_toml_round_trips():
    text = config_lib.default_config_toml()
    parsed = config_lib.config_from_dict(tomllib.loads(text))
    default = config_lib.SimulationConfig()
    # The printed config states the variant's default gains, which the default leaves implicit.
    assert config_lib.config_to_dict(parsed) == config_lib.config_to_dict(default)
    assert config_lib.resolved_gains(default) == {
        "R": 0.02,
        "omega": 0.0,
        "alpha": 0.0,
        "p": 0.02,
        "v": 0.0,
        "a": 0.0,
        "s": 0.02,
    }


def test_gains_left_out_take_the_variants_defaults():
    thesis = config_lib.config_from_dict({"observer": {"variant": "thesis"}, "gains": {"R": 0.1}})
    assert config_lib.resolved_gains(thesis)["R"] == 0.1
    assert config_lib.resolved_gains(thesis)["s"] == 0.003
    with pytest.raises(ValueError, match=r"\[observer_options\]"):
        config_lib.config_from_dict(
            {"observer": {"variant": "thesis"}, "observer_options": {"window": 3}}
        )
    with pytest.raises(ValueError, match=r"\[observer_options\] colour: unknown"):
        config_lib.config_from_dict({"observer_options": {"colour": 1}})


@pytest.mark.parametrize(
    "data, message",
    [
        ({"scene": {"colour": "red"}}, r"unknown key \[scene\] colour"),
        ({"sceen": {}}, r"unknown section \[sceen\]"),
        ({"scene": {"true_size": -1.0}}, r"\[scene\] true_size = -1.0"),
        ({"scene": {"faces_visible": 4}}, r"\[scene\] faces_visible = 4"),
        ({"gains": {"R": -0.1}}, r"\[gains\] R = -0.1"),
        ({"gains": {"R": "big"}}, r"\[gains\] R = 'big'"),
        ({"run": {"duration": 0}}, r"\[run\] duration = 0"),
        ({"run": {"save": "all"}}, r"\[run\] save = 'all'"),
        ({"motion": {"twist": [1, 2]}}, r"\[motion\] twist"),
        ({"observer": {"predictions": "later"}}, r"\[observer\] predictions"),
        ({"scanner": {"n_scans": 1.5}}, r"\[scanner\] n_scans = 1.5"),
        ({"noise": {"walk": 1}}, r"\[noise\] walk = 1"),
    ],
)
def test_bad_values_name_the_key(data, message):
    with pytest.raises(ValueError, match=message):
        config_lib.config_from_dict(data)


def test_load_config_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[run]\nduration = -2.0\n")
    with pytest.raises(ValueError, match=r"bad.toml: \[run\] duration"):
        config_lib.load_config(path)
    path.write_text("[run\n")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        config_lib.load_config(path)
    with pytest.raises(ValueError, match="no such configuration file"):
        config_lib.load_config(tmp_path / "missing.toml")


def test_build_makes_a_consistent_scenario():
    config = config_lib.config_from_dict(
        {"motion": {"kind": "twist", "twist": [0, 0, 0.17, 0, 0, 0]}, "run": {"duration": 0.5}}
    )
    scenario, gains = config_lib.build(config)
    assert scenario.n_steps == round(0.5 / scenario.scanner.dt)
    assert float(scenario.motion.T[2]) == pytest.approx(0.17)
    # The default variant is "recursive" (no window) with the noise model's bias subtracted.
    assert float(gains.R) == pytest.approx(0.02)
    assert scenario.observer.variant == "recursive"
    assert scenario.observer.window_size == 0
    assert scenario.observer.bias_model is not None
    # The observer's parts alone (what replay builds) are the scenario's, to the bit.
    parts = config_lib.build_observer(config)
    same = jax.tree.map(
        lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))),
        (parts.observer, parts.gains, parts.target, parts.symmetry, parts.initial_error),
        (scenario.observer, gains, scenario.target, scenario.symmetry, scenario.initial_error),
    )
    assert all(jax.tree.leaves(same))
    assert parts.scanner == scenario.scanner and parts.noise == scenario.noise


def test_gains_file(tmp_path):
    path = tmp_path / "gains.toml"
    path.write_text("[gains]\nR = 0.01\ns = 0.002\n")
    gains = config_lib.gains_from_toml(path)
    # A gain left out is None: it takes the variant's default when the config is built.
    assert gains.R == 0.01 and gains.s == 0.002 and gains.p is None
    path.write_text("[gains]\nQ = 1.0\n")
    with pytest.raises(ValueError, match=r"gains.toml: unknown key \[gains\] Q"):
        config_lib.gains_from_toml(path)


def test_scanner_presets_by_name_with_their_noise_models():
    from jaxscan import noise, scanner

    default = config_lib.build(config_lib.SimulationConfig())[0]
    assert default.scanner == scanner.hokuyo_ubg04lx()
    assert noise.to_dict(default.noise) == noise.to_dict(noise.hokuyo_ubg04lx())
    for name, beams in (("hokuyo_urg04lx", 683), ("hokuyo_utm30lx", 1081)):
        data = {"scanner": {"preset": name}, "run": {"duration": 0.05}}
        scenario, _ = config_lib.build(config_lib.config_from_dict(data))
        assert scenario.scanner == scanner.preset(name)
        assert scenario.scanner.in_view_per_rev == beams
        assert noise.to_dict(scenario.noise) == noise.to_dict(noise.preset(name))
        assert scenario.observer.n_scans == scenario.scanner.n_scans
    # Overrides replace the preset's value; the noise model can be chosen apart.
    data = {"scanner": {"preset": "hokuyo_utm30lx", "r_max": 10.0}, "noise": {"model": "none"}}
    scenario, _ = config_lib.build(config_lib.config_from_dict(data))
    assert scenario.scanner.r_max == 10.0 and scenario.scanner.n_scans == 1440
    assert scenario.noise is None
    with pytest.raises(ValueError, match=r"\[scanner\] preset = 'utm'.*allowed 'hokuyo_ubg04lx'"):
        config_lib.config_from_dict({"scanner": {"preset": "utm"}})
    with pytest.raises(ValueError, match=r"\[noise\] model = 'x'.*'hokuyo_utm30lx', 'none'"):
        config_lib.config_from_dict({"noise": {"model": "x"}})
    with pytest.raises(ValueError, match=r"\[noise\] printed_b01"):
        config_lib.config_from_dict(
            {"scanner": {"preset": "hokuyo_urg04lx"}, "noise": {"printed_b01": True}}
        )
