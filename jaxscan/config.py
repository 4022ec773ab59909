"""TOML configuration of a simulation: parsed, validated, then turned into Scenario and Gains.

Every section is a frozen dataclass; `load_config`/`config_from_dict` reject an unknown
section or key, a value of the wrong type and a value out of range with a `ValueError` that
names it (`[scene] true_size = -1.0: must be > 0`), before any work starts. Angles are in
degrees in TOML files (`*_deg` keys) and radians everywhere in the library.
`effective_config()` fills every option left out with the value it runs with (the scanner
preset's fields, the preset's noise model, the variant's window, gains and options);
`config_to_dict`/`config_toml` write that, what `jaxscan simulate --print-config` prints,
and loading the printed file gives a configuration that runs the same simulation.
`default_config_toml()` is the full default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import tomli_w

# [scanner] preset names (`jaxscan.scanner.PRESETS`; the same names as the noise presets).
SCANNER_PRESETS = ("hokuyo_ubg04lx", "hokuyo_urg04lx", "hokuyo_utm30lx")


@dataclass(frozen=True)
class ScannerSection:
    """[scanner]: a preset ("hokuyo_ubg04lx", the default; "hokuyo_urg04lx";
    "hokuyo_utm30lx": `jaxscan.scanner`) with overrides; a field left out (None) takes the
    preset's value (`effective_config`)."""

    preset: str = "hokuyo_ubg04lx"
    half_fov_deg: float | None = None
    n_scans: int | None = None
    rev_per_s: float | None = None
    r_min: float | None = None
    r_max: float | None = None
    pan_half_angle_deg: float | None = None
    pan_axis: tuple[float, float, float] | None = None
    sweep_time: float | None = None


@dataclass(frozen=True)
class SceneSection:
    """[scene]: the target (cube, tetrahedron or a mesh file at unit size) and the room."""

    target: str = "cube"
    true_size: float = 0.1
    position: tuple[float, float, float] = (0.5, 0.0, 0.0)
    faces_visible: int = 3
    orientation_rotvec_deg: tuple[float, float, float] | None = None
    room_extents: tuple[float, float, float] = (4.0, 4.0, 3.0)


@dataclass(frozen=True)
class MotionSection:
    """[motion]: the target's true motion; twist/wrench in {B}: (omega rad/s, v m/s)."""

    kind: str = "stationary"
    twist: tuple[float, ...] = (0.0,) * 6
    wrench: tuple[float, ...] = (0.0,) * 6


@dataclass(frozen=True)
class NoiseSection:
    """[noise]: "hokuyo_ubg04lx" (tables 5.1/5.2), "hokuyo_urg04lx" or "hokuyo_utm30lx"
    (data-sheet sigma models, `jaxscan.noise`), or "none"; left out (None), the [scanner]
    preset's model. `printed_b01` applies to "hokuyo_ubg04lx" only."""

    model: str | None = None
    printed_b01: bool = False
    walk: bool = True


@dataclass(frozen=True)
class InitialErrorSection:
    """[initial_error]: rotation by `rotation_deg` about `rotation_axis` ({F}), position
    offset (m), relative size error, and the estimate's initial twist/wrench (absolute)."""

    rotation_deg: float = 20.0
    rotation_axis: tuple[float, float, float] = (1.0, 2.0, 3.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    size: float = 0.3
    twist: tuple[float, ...] = (0.0,) * 6
    wrench: tuple[float, ...] = (0.0,) * 6


@dataclass(frozen=True)
class ObserverSection:
    """[observer]: separation (Algorithm 3), predictions and update-rule options.

    `variant` is "recursive" by default (per-face statistics, O(new rays) an update, see
    `jaxscan.recursive`); "robust" is its windowed reference, "thesis" section 4.1.5.3.
    `bias_compensation` subtracts the [noise] model's mean bias from measured ranges (on by
    default; it does nothing without a noise model; the thesis experiments turn it off);
    `min_size` (m) floors the estimated size, 0 disables it (the thesis); `window_size` is
    the number of recent target rays a windowed variant fits, 0 meaning the variant's default
    (none for "thesis" and "recursive")."""

    difference_assumption: bool = True
    range_assumption: bool = True
    delta_max: float = 0.1
    r_max: float = 1.0
    predictions: str = "current"
    history_size: int = 64
    quarter_pi_rule: bool = True
    size_signs: tuple[float, float] = (1.0, -1.0)
    variant: str = "recursive"
    bias_compensation: bool = True
    min_size: float = 0.0
    window_size: int = 0


@dataclass(frozen=True)
class ObserverOptionsSection:
    """[observer_options]: the options of a variant beyond the thesis (`[observer] variant`),
    a free table checked by that variant's `options_from_dict` (its module documents the
    keys); it must be empty for variant "thesis"."""

    values: tuple[tuple[str, Any], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return dict(self.values)


@dataclass(frozen=True)
class GainsSection:
    """[gains]: the gain scales of the update paths (zero disables a path). A gain left out
    takes the default of the [observer] variant (`jaxscan.observer.default_gains`)."""

    R: float | None = None
    omega: float | None = None
    alpha: float | None = None
    p: float | None = None
    v: float | None = None
    a: float | None = None
    s: float | None = None


@dataclass(frozen=True)
class RunSection:
    """[run]: duration (s), noise seed, what to save, precision."""

    duration: float = 5.0
    seed: int = 0
    save: str = "full"
    save_every: int = 64
    dtype: str = "float64"


@dataclass(frozen=True)
class ReplaySection:
    """[replay]: the initial estimate of `jaxscan replay`: "auto" (from the first revolution's
    target points, at [scene] true_size) or "truth" (the recording's first true pose,
    perturbed by [initial_error])."""

    initial: str = "auto"


@dataclass(frozen=True)
class SimulationConfig:
    """The whole configuration of `jaxscan simulate`."""

    scanner: ScannerSection = field(default_factory=ScannerSection)
    scene: SceneSection = field(default_factory=SceneSection)
    motion: MotionSection = field(default_factory=MotionSection)
    noise: NoiseSection = field(default_factory=NoiseSection)
    initial_error: InitialErrorSection = field(default_factory=InitialErrorSection)
    observer: ObserverSection = field(default_factory=ObserverSection)
    observer_options: ObserverOptionsSection = field(default_factory=ObserverOptionsSection)
    gains: GainsSection = field(default_factory=GainsSection)
    run: RunSection = field(default_factory=RunSection)
    replay: ReplaySection = field(default_factory=ReplaySection)


def _check(where: str, ok: bool, value: Any, allowed: str) -> None:
    if not ok:
        raise ValueError(f"{where} = {value!r}: {allowed}")


def _finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _preset_section(name: str) -> dict[str, Any]:
    """The [scanner] fields of preset `name` in the section's units (degrees)."""
    from jaxscan import scanner

    preset = scanner.preset(name)
    # Degrees as written: radians(120) converted back is 119.99999999999999.
    return {
        "half_fov_deg": round(math.degrees(preset.half_fov), 9),
        "n_scans": preset.n_scans,
        "rev_per_s": preset.rev_per_s,
        "r_min": preset.r_min,
        "r_max": preset.r_max,
        "pan_half_angle_deg": round(math.degrees(preset.pan_half_angle), 9),
        "pan_axis": preset.pan_axis,
        "sweep_time": preset.sweep_time,
    }


def _allowed(names) -> str:
    return "allowed " + ", ".join(repr(n) for n in names)


def effective_scanner(section: ScannerSection) -> ScannerSection:
    """The section with every field left out (None) at its preset's value."""
    _check("[scanner] preset", section.preset in SCANNER_PRESETS, section.preset,
           _allowed(SCANNER_PRESETS))  # fmt: skip
    given = {k: v for k, v in dataclasses.asdict(section).items() if v is not None}
    return ScannerSection(**{**_preset_section(section.preset), **given})


def _noise_model_name(config: SimulationConfig) -> str:
    return config.scanner.preset if config.noise.model is None else config.noise.model


def _validate(config: SimulationConfig) -> None:
    """Ranges and choices; types are checked while parsing."""
    s = effective_scanner(config.scanner)
    _check(
        "[scanner] half_fov_deg", 0 < s.half_fov_deg <= 180, s.half_fov_deg, "must be in (0, 180]"
    )
    _check("[scanner] n_scans", s.n_scans >= 2, s.n_scans, "must be >= 2")
    _check("[scanner] rev_per_s", s.rev_per_s > 0, s.rev_per_s, "must be > 0 Hz")
    _check("[scanner] r_min", s.r_min >= 0, s.r_min, "must be >= 0 m")
    _check("[scanner] r_max", s.r_max > s.r_min, s.r_max, f"must be > r_min = {s.r_min}")
    _check(
        "[scanner] pan_half_angle_deg",
        0 <= s.pan_half_angle_deg < 90,
        s.pan_half_angle_deg,
        "must be in [0, 90)",
    )
    _check("[scanner] pan_axis", any(c != 0 for c in s.pan_axis), s.pan_axis, "must be nonzero")
    _check("[scanner] sweep_time", s.sweep_time > 0, s.sweep_time, "must be > 0 s")
    c = config.scene
    _check(
        "[scene] target",
        c.target in ("cube", "tetrahedron")
        or Path(c.target).suffix.lower() in (".stl", ".obj", ".ply"),
        c.target,
        "allowed 'cube', 'tetrahedron' or a .stl/.obj/.ply file",
    )
    _check("[scene] true_size", c.true_size > 0, c.true_size, "must be > 0 m")
    _check(
        "[scene] faces_visible", c.faces_visible in (1, 2, 3), c.faces_visible, "allowed 1, 2, 3"
    )
    _check(
        "[scene] room_extents",
        all(e > 0 for e in c.room_extents),
        c.room_extents,
        "must be three values > 0 m",
    )
    m = config.motion
    _check(
        "[motion] kind",
        m.kind in ("stationary", "twist", "wrench"),
        m.kind,
        "allowed 'stationary', 'twist', 'wrench'",
    )
    for name in ("twist", "wrench"):
        _check(
            f"[motion] {name}", len(getattr(m, name)) == 6, getattr(m, name), "must have 6 values"
        )
    n = config.noise
    model = _noise_model_name(config)
    _check("[noise] model", model in (*SCANNER_PRESETS, "none"), model,
           _allowed((*SCANNER_PRESETS, "none")))  # fmt: skip
    _check(
        "[noise] printed_b01",
        not n.printed_b01 or model == "hokuyo_ubg04lx",
        n.printed_b01,
        f"applies to model 'hokuyo_ubg04lx' only (the model is {model!r})",
    )
    e = config.initial_error
    _check(
        "[initial_error] rotation_deg",
        0 <= e.rotation_deg <= 180,
        e.rotation_deg,
        "must be in [0, 180]",
    )
    _check(
        "[initial_error] rotation_axis",
        any(v != 0 for v in e.rotation_axis),
        e.rotation_axis,
        "must be nonzero",
    )
    _check("[initial_error] size", e.size > -1, e.size, "must be > -1 (relative)")
    for name in ("twist", "wrench"):
        _check(
            f"[initial_error] {name}",
            len(getattr(e, name)) == 6,
            getattr(e, name),
            "must have 6 values",
        )
    o = config.observer
    _check("[observer] delta_max", o.delta_max > 0, o.delta_max, "must be > 0 m")
    _check("[observer] r_max", o.r_max > 0, o.r_max, "must be > 0 m")
    _check(
        "[observer] predictions",
        o.predictions in ("current", "stored"),
        o.predictions,
        "allowed 'current', 'stored'",
    )
    _check("[observer] history_size", o.history_size >= 1, o.history_size, "must be >= 1")
    _check(
        "[observer] size_signs",
        len(o.size_signs) == 2 and all(v in (-1, 1) for v in o.size_signs),
        o.size_signs,
        "must be two values from -1, +1",
    )
    from jaxscan.observer import VARIANTS

    _check(
        "[observer] variant",
        o.variant in VARIANTS,
        o.variant,
        "allowed " + ", ".join(repr(v) for v in VARIANTS),
    )
    if o.variant == "thesis":
        _check(
            "[observer_options]",
            not config.observer_options.values,
            config.observer_options.as_dict(),
            "must be empty for [observer] variant = 'thesis'",
        )
    else:
        _variant_options(config)
    _check(
        "[observer] window_size",
        0 <= o.window_size <= 4096,
        o.window_size,
        "must be in [0, 4096] (0: no window)",
    )
    _check("[observer] min_size", o.min_size >= 0, o.min_size, "must be >= 0 m (0: no floor)")
    _check(
        "[observer] difference_assumption / range_assumption",
        o.difference_assumption or o.range_assumption,
        (o.difference_assumption, o.range_assumption),
        "at least one must be true",
    )
    for name in ("R", "omega", "alpha", "p", "v", "a", "s"):
        value = getattr(config.gains, name)
        if value is not None:
            _check(f"[gains] {name}", value >= 0, value, "must be >= 0")
    _check(
        "[replay] initial",
        config.replay.initial in ("auto", "truth"),
        config.replay.initial,
        "allowed 'auto', 'truth'",
    )
    r = config.run
    _check("[run] duration", r.duration > 0, r.duration, "must be > 0 s")
    _check("[run] seed", r.seed >= 0, r.seed, "must be >= 0")
    _check(
        "[run] save",
        r.save in ("full", "decimated", "summary"),
        r.save,
        "allowed 'full', 'decimated', 'summary'",
    )
    _check("[run] save_every", r.save_every >= 1, r.save_every, "must be >= 1")
    _check(
        "[run] dtype", r.dtype in ("float32", "float64"), r.dtype, "allowed 'float32', 'float64'"
    )


def _variant_options(config: SimulationConfig):
    """The variant's options object from [observer_options] (errors name the key)."""
    from jaxscan.observer import variant_module

    module = variant_module(config.observer.variant)
    try:
        return module.options_from_dict(config.observer_options.as_dict())
    except ValueError as error:
        raise ValueError(f"[observer_options] {error}") from None


def _parse_value(where: str, value: Any, default: Any, annotation: str) -> Any:
    """Coerce a TOML value to the field's type (ints accepted for floats); errors name it."""
    if "tuple" not in annotation:
        # TOML has no null: an optional scalar field given a value has the scalar's type.
        annotation = annotation.removesuffix(" | None")
    if "tuple" in annotation:
        if value is None and "None" in annotation:
            return None
        _check(where, isinstance(value, list | tuple), value, "must be an array of numbers")
        _check(where, all(_finite(v) for v in value), value, "must contain finite numbers")
        if default is not None and "..." not in annotation:
            _check(where, len(value) == len(default), value, f"must have {len(default)} values")
        return tuple(float(v) for v in value)
    if annotation == "bool":
        _check(where, isinstance(value, bool), value, "must be true or false")
        return value
    if annotation == "int":
        _check(
            where,
            isinstance(value, int) and not isinstance(value, bool),
            value,
            "must be an integer",
        )
        return value
    if annotation == "float":
        _check(where, _finite(value), value, "must be a finite number")
        return float(value)
    if annotation == "str":
        _check(where, isinstance(value, str), value, "must be a string")
        return value
    raise TypeError(f"unsupported field annotation {annotation!r} for {where}")


def config_from_dict(
    data: dict[str, Any], base: SimulationConfig | None = None
) -> SimulationConfig:
    """A validated SimulationConfig from a nested dict (a parsed TOML document), starting from
    `base` (the defaults) and overriding what `data` gives."""
    base = SimulationConfig() if base is None else base
    if not isinstance(data, dict):
        raise ValueError("configuration: must be a table of sections")
    sections = {f.name: f for f in dataclasses.fields(SimulationConfig)}
    updates = {}
    for section_name, section_data in data.items():
        if section_name not in sections:
            raise ValueError(
                f"unknown section [{section_name}]: allowed {', '.join(f'[{n}]' for n in sections)}"
            )
        if not isinstance(section_data, dict):
            raise ValueError(f"[{section_name}]: must be a table")
        current = getattr(base, section_name)
        if section_name == "observer_options":
            for key, value in section_data.items():
                _check(
                    f"[observer_options] {key}",
                    isinstance(value, bool | str) or _finite(value),
                    value,
                    "must be a number, true/false or a string",
                )
            merged = {**current.as_dict(), **section_data}
            updates[section_name] = ObserverOptionsSection(tuple(sorted(merged.items())))
            continue
        fields = {f.name: f for f in dataclasses.fields(current)}
        values = {}
        for key, value in section_data.items():
            if key not in fields:
                raise ValueError(
                    f"unknown key [{section_name}] {key}: allowed {', '.join(sorted(fields))}"
                )
            values[key] = _parse_value(
                f"[{section_name}] {key}", value, getattr(current, key), str(fields[key].type)
            )
        updates[section_name] = dataclasses.replace(current, **values)
    config = dataclasses.replace(base, **updates)
    _validate(config)
    return config


def load_config(path: str | Path) -> SimulationConfig:
    """Read and validate a TOML configuration file (errors name the file and the key)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from None
    try:
        return config_from_dict(data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _written(value: float) -> float:
    """A float as a person writes it: a value that is exactly a float32 (a default that went
    through float32, 0.019999999552965164) becomes the shortest decimal that rounds to that
    float32 (0.02); any other float is kept (its repr round-trips)."""
    import numpy as np

    if isinstance(value, float) and math.isfinite(value) and float(np.float32(value)) == value:
        return float(np.format_float_positional(np.float32(value), unique=True, trim="0"))
    return value


def _effective_options(config: SimulationConfig) -> ObserverOptionsSection:
    """[observer_options] with every option of the variant at the value it runs with: the
    given ones and the defaults of the variant's options (those its table accepts)."""
    if config.observer.variant == "thesis":
        return config.observer_options
    from jaxscan.observer import variant_module

    module = variant_module(config.observer.variant)
    options = _variant_options(config)
    values = dict(config.observer_options.values)
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        if f.name in values or not isinstance(value, bool | int | float | str):
            continue
        value = _written(value) if isinstance(value, float) else value
        try:  # only the keys the variant's table accepts, at values it takes back
            module.options_from_dict({f.name: value})
        except (ValueError, TypeError):
            continue
        values[f.name] = value
    return ObserverOptionsSection(tuple(sorted(values.items())))


def effective_config(config: SimulationConfig) -> SimulationConfig:
    """`config` with every option left out at the value it runs with: [scanner] fields from
    the preset, [noise] model from the [scanner] preset, [observer] window_size 0 as the
    variant's window, [observer_options] and [gains] from the variant's defaults. `build`
    of the result makes the same scenario and gains as `build(config)`."""
    from jaxscan import observer

    o = config.observer
    window = o.window_size or observer.default_window_size(o.variant)
    gains = {name: _written(value) for name, value in resolved_gains(config).items()}
    given = {name: getattr(config.gains, name) for name in observer.Gains.names()}
    gains = {name: given[name] if given[name] is not None else gains[name] for name in gains}
    return dataclasses.replace(
        config,
        scanner=effective_scanner(config.scanner),
        noise=dataclasses.replace(config.noise, model=_noise_model_name(config)),
        observer=dataclasses.replace(o, window_size=window),
        observer_options=_effective_options(config),
        gains=GainsSection(**gains),
    )


def config_to_dict(config: SimulationConfig) -> dict[str, Any]:
    """Nested plain dict of `effective_config(config)` (TOML-writable: None values, the
    optional [scene] orientation when not given, are left out)."""
    config = effective_config(config)

    def clean(section):
        if isinstance(section, ObserverOptionsSection):
            return section.as_dict()
        out = {}
        for key, value in dataclasses.asdict(section).items():
            if value is None:
                continue
            out[key] = list(value) if isinstance(value, tuple) else value
        return out

    return {f.name: clean(getattr(config, f.name)) for f in dataclasses.fields(config)}


def config_toml(config: SimulationConfig) -> str:
    """The effective configuration (`config_to_dict`) as TOML."""
    return tomli_w.dumps(config_to_dict(config))


def default_config_toml() -> str:
    """The full default configuration as TOML."""
    return config_toml(SimulationConfig())


class ObserverParts(NamedTuple):
    """What a configuration says about the observer alone (`build_observer`): all a replay
    of a recording needs (`jaxscan replay`), without the simulated scene."""

    observer: Any  # observer.ObserverConfig
    gains: Any  # observer.Gains
    target: Any  # mesh.Mesh, unit size, the run's dtype
    symmetry: Any  # (G, 3, 3) the target's rotation group, the run's dtype
    initial_error: Any  # scenario.InitialError
    scanner: Any  # scanner.ScannerConfig
    noise: Any  # the range-noise model (None: none), also the observer's bias model source


def build_observer(config: SimulationConfig) -> ObserverParts:
    """The observer, gains, target, symmetry, initial error and scanner of `config`: the
    parts of `build` that do not depend on the simulated scene, computed the same way (each
    eager operation costs ~10 ms in a new process: replay skips the scene's)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from jaxscan import mesh, metrics, noise, observer, scanner
    from jaxscan.scenario import InitialError

    dtype = jnp.float64 if config.run.dtype == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    s = effective_scanner(config.scanner)
    scan = scanner.preset(
        s.preset,
        half_fov=math.radians(s.half_fov_deg),
        n_scans=s.n_scans,
        rev_per_s=s.rev_per_s,
        r_min=s.r_min,
        r_max=s.r_max,
        pan_half_angle=math.radians(s.pan_half_angle_deg),
        pan_axis=s.pan_axis,
        sweep_time=s.sweep_time,
    )
    c = config.scene
    if c.target == "cube":
        target, symmetry = mesh.cube(1.0), metrics.cube_rotations()
    elif c.target == "tetrahedron":
        target, symmetry = mesh.tetrahedron(1.0), metrics.tetrahedron_rotations()
    else:
        target, symmetry = mesh.load(c.target), jnp.eye(3)[None]
    model_name = _noise_model_name(config)
    if model_name == "none":
        noise_model = None
    elif model_name == "hokuyo_ubg04lx":
        noise_model = noise.hokuyo_ubg04lx(printed_b01=config.noise.printed_b01)
    else:
        noise_model = noise.preset(model_name)
    if noise_model is not None and not config.noise.walk:
        noise_model = eqx.tree_at(lambda model: model.walk_step, noise_model, jnp.asarray(0.0))
    e = config.initial_error
    axis = jnp.asarray(e.rotation_axis) / jnp.linalg.norm(jnp.asarray(e.rotation_axis))
    initial_error = InitialError(
        rotation=(math.radians(e.rotation_deg) * axis).astype(dtype),
        position=jnp.asarray(e.position, dtype),
        size=jnp.asarray(e.size, dtype),
        twist=jnp.asarray(e.twist, dtype),
        wrench=jnp.asarray(e.wrench, dtype),
    )
    o = config.observer
    observer_config = observer.ObserverConfig(
        target=_cast_mesh(target, dtype),
        dt=scan.dt,
        n_scans=scan.n_scans,
        difference_assumption=o.difference_assumption,
        range_assumption=o.range_assumption,
        delta_max=o.delta_max,
        r_max=o.r_max,
        predictions=o.predictions,
        history_size=o.history_size,
        quarter_pi_rule=o.quarter_pi_rule,
        size_signs=tuple(float(v) for v in o.size_signs),
        variant=o.variant,
        bias_model=noise_model if o.bias_compensation else None,
        min_size=o.min_size if o.min_size > 0 else None,
        window_size=o.window_size or observer.default_window_size(o.variant),
        options=None if o.variant == "thesis" else _variant_options(config),
    )
    gains = resolved_gains(config)
    gains = observer.Gains(**{name: jnp.asarray(value, dtype) for name, value in gains.items()})
    return ObserverParts(
        observer=observer_config,
        gains=gains,
        target=_cast_mesh(target, dtype),
        symmetry=symmetry.astype(dtype),
        initial_error=initial_error,
        scanner=scan,
        noise=noise_model,
    )


def build(config: SimulationConfig):
    """The (Scenario, Gains) a configuration describes."""
    import jax
    import jax.numpy as jnp

    from jaxscan import mesh
    from jaxscan.kinematics import RigidState
    from jaxscan.lie import make_pose, so3_exp
    from jaxscan.scenario import Scenario, three_faces_rotation, two_faces_rotation

    parts = build_observer(config)
    dtype = parts.target.vertices.dtype
    c = config.scene
    if c.orientation_rotvec_deg is not None:
        rotation = so3_exp(jnp.deg2rad(jnp.asarray(c.orientation_rotvec_deg)))
    else:
        # Only the rotation asked for: each eager op costs ~10 ms in a new process.
        faces_rotation = {1: lambda: jnp.eye(3), 2: two_faces_rotation, 3: three_faces_rotation}
        rotation = faces_rotation[c.faces_visible]()
    m = config.motion
    twist = jnp.asarray(m.twist) if m.kind in ("twist", "wrench") else jnp.zeros(6)
    wrench = jnp.asarray(m.wrench) if m.kind == "wrench" else jnp.zeros(6)
    motion = RigidState(
        S=make_pose(rotation, jnp.asarray(c.position)).astype(dtype),
        T=twist.astype(dtype),
        W=wrench.astype(dtype),
    )
    room = mesh.box(jnp.asarray(c.room_extents))
    scenario = Scenario(
        scanner=parts.scanner,
        target=parts.target,
        background=(_cast_mesh(room, dtype),),
        motion=motion,
        true_size=jnp.asarray(c.true_size, dtype),
        noise=parts.noise,
        initial_error=parts.initial_error,
        key=jax.random.key(config.run.seed),
        n_steps=max(1, int(round(config.run.duration / parts.scanner.dt))),
        observer=parts.observer,
        symmetry=parts.symmetry,
    )
    return scenario, parts.gains


def resolved_gains(config: SimulationConfig) -> dict[str, float]:
    """The [gains] of `config` with the ones left out taken from the variant's defaults, as
    written (a default read while float64 is off, 0.004999999888241291, is 0.005: the value
    it has with float64 on and the one `effective_config` prints)."""
    from jaxscan import observer

    defaults = observer.default_gains(config.observer.variant).to_dict()
    defaults = {name: _written(value) for name, value in defaults.items()}
    given = {name: getattr(config.gains, name) for name in observer.Gains.names()}
    return {name: defaults[name] if value is None else value for name, value in given.items()}


def _cast_mesh(target, dtype):
    import equinox as eqx

    return eqx.tree_at(lambda m: m.vertices, target, target.vertices.astype(dtype))


def gains_from_toml(path: str | Path):
    """Gains from a TOML file with a [gains] table (e.g. `tuned_gains.toml`)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (FileNotFoundError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path}: cannot read gains: {error}") from None
    try:
        config = config_from_dict({"gains": data.get("gains", data)})
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    return config.gains
