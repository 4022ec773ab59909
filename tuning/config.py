"""The tuning configuration of `jaxscan tune`: a TOML file, parsed and validated up front.

Layout (every key is optional unless marked; `tuning/configs/default.toml` is the default):

```toml
[simulation]            # the base `jaxscan simulate` configuration (jaxscan.config)
config = "base.toml"    # optional: a simulate TOML, relative to this file
[simulation.observer]   # inline sections override it (any simulate section)
variant = "thesis"

[scenarios]             # the training batch: motions x faces_visible x per_motion draws
motions = [{ kind = "stationary" }, { kind = "twist", twist = [0, 0, 0.2, 0, 0, 0] }]
faces_visible = [1, 2, 3]   # every motion with each (default: the [simulation] scene's)
per_motion = 32         # noise key + initial error drawn per (motion, faces) case
rotation_deg = [10.0, 30.0]   # initial rotation error, uniform angle, random axis
size = [0.1, 0.3]       # |initial relative size error|, uniform; sign: size_sign
size_sign = "random"    # "random", "positive" or "negative"
position_m = [0.0, 0.0] # |initial position error|, uniform, random direction
seed = 0

[heldout]               # the held-out batch: new keys and initial errors
extra_motions = [{ kind = "twist", twist = [0.26, 0, 0, 0, 0, 0] }]  # held out only
per_motion = 32
seed = 1                # must differ from [scenarios] seed; ranges default to [scenarios]'

[gains]
tune = ["R", "omega", "alpha", "p", "v", "a", "s"]  # default: all seven less `frozen`;
                        # "time_constant" too (variant "recursive": its forgetting, s)
frozen = []             # kept at their [simulation] values
bounds = { R = [1e-4, 0.1], s = [1e-4, 0.1] }        # required for every tuned gain
initial = { R = 0.005 } # start of the gradient and CMA-ES: default the [simulation] gain

[loss]                  # weights of the normalised time-averaged errors, and their floors
orientation = 1.0
position = 0.0
size = 1.0
floor_orientation_deg = 1.0
floor_position_m = 0.005
floor_size = 0.01

[method]
name = "gradient"       # "gradient", "cmaes", "random" or "tpe" (`--method` overrides)
optimiser = "bfgs"      # "bfgs" (optimistix.BFGS) or "adam" (optimistix.OptaxMinimiser)
learning_rate = 0.1     # adam, per step in the normalised parameters
temperatures = [0.1, 0.03]  # relaxation schedule, one stage each; [] = exact gradients
budget = 150            # simulations of the training batch; a gradient counts as 3
population = 16         # CMA-ES population (one batched simulation a generation)
cmaes_sigma = 0.25      # CMA-ES initial step, in units of the log-space box
seed = 0                # random search and CMA-ES draws

[shipping]              # the held-out winner on `jaxscan simulate`'s default scene
duration = 5.0          # s; the winner ships only if it keeps its final errors
seeds = 8               # noise keys (0: no check)   (tuning.shipping)
```

Errors are `ValueError`s that name the section and key (`[gains] bounds.R = [0.1, 0.01]:
must be two numbers 0 < low < high`), raised before any simulation. `tuning_config_toml`
writes a configuration with every key at the value it runs with (`jaxscan tune
--print-config`); loading that file gives the same configuration.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from jaxscan import config as config_lib

GAIN_NAMES = ("R", "omega", "alpha", "p", "v", "a", "s")
OPTION_NAMES = ("time_constant",)
"""Observer options the tuners can tune beside the gains ([gains] tune, bounds, initial), and
the variant each belongs to (`OPTION_VARIANTS`): the recursive observer's forgetting time
constant, s (`jaxscan.recursive.RecursiveOptions.time_constant`)."""
OPTION_VARIANTS = {"time_constant": "recursive"}
PARAMETER_NAMES = GAIN_NAMES + OPTION_NAMES
"""Everything [gains] tune may name, in the order of the tuned vector u."""
METHODS = ("gradient", "cmaes", "random", "tpe")
OPTIMISERS = ("bfgs", "adam")
SIZE_SIGNS = ("random", "positive", "negative")
_SECTIONS = ("simulation", "scenarios", "heldout", "gains", "loss", "method", "shipping")


def default_config_path() -> Path:
    """The built-in default tuning configuration (package data)."""
    return Path(__file__).parent / "configs" / "default.toml"


@dataclass(frozen=True)
class Draws:
    """How one batch of scenarios is drawn: per motion, `per_motion` scenarios, each with its
    own noise key and initial error (angle, |size|, |position| uniform in their ranges)."""

    per_motion: int = 32
    seed: int = 0
    rotation_deg: tuple[float, float] = (10.0, 30.0)
    size: tuple[float, float] = (0.1, 0.3)
    size_sign: str = "random"
    position_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class LossWeights:
    """Weights of the time-averaged errors, each normalised by the scenario's initial error
    (or the floor, when the initial error is smaller)."""

    orientation: float = 1.0
    position: float = 0.0
    size: float = 1.0
    floor_orientation_deg: float = 1.0
    floor_position_m: float = 0.005
    floor_size: float = 0.01


@dataclass(frozen=True)
class MethodSection:
    """The tuner and its budget (see the module doc)."""

    name: str = "gradient"
    optimiser: str = "bfgs"
    learning_rate: float = 0.1
    temperatures: tuple[float, ...] = (0.1, 0.03)
    budget: int = 150
    population: int = 16
    cmaes_sigma: float = 0.25
    seed: int = 0


@dataclass(frozen=True)
class ShippingSection:
    """The check of the held-out winner on the default scene (`tuning.shipping`): the
    scene's duration (s, > 0) and noise keys (>= 1); 0 keys: not checked."""

    duration: float = 5.0
    seeds: int = 8


@dataclass(frozen=True)
class TuningConfig:
    """A validated tuning configuration.

    Arguments:
        simulation: the base simulation (scene, scanner, noise, observer, [gains] = the
            default gains and the values of frozen gains, [run] duration and dtype).
        motions: the [motion] sections of the scenarios (at least one).
        training, heldout: how the two batches are drawn.
        tuned: names of the tuned gains and options (in `PARAMETER_NAMES` order); the gains
            not named are frozen, the options not named keep their [simulation] values.
        bounds: (low, high) of each tuned name, 0 < low < high (the search is log-uniform).
        initial: the starting value of each tuned name, inside its bounds.
        loss: the loss weights and floors.
        method: the tuner and its budget.
        shipping: the default-scene check of the held-out winner (`tuning.shipping`).
        source: the file it was read from (None: built in Python).
        faces_visible: the visible faces of the cases: every motion is simulated with each
            ([scenarios] faces_visible; empty: the [simulation] scene's).
        extra_heldout_motions: motions of the held-out batch only ([heldout] extra_motions):
            a test of generalisation to a motion the tuner never saw.
    """

    simulation: config_lib.SimulationConfig
    motions: tuple[config_lib.MotionSection, ...]
    training: Draws
    heldout: Draws
    tuned: tuple[str, ...]
    bounds: dict[str, tuple[float, float]]
    initial: dict[str, float]
    loss: LossWeights = field(default_factory=LossWeights)
    method: MethodSection = field(default_factory=MethodSection)
    shipping: ShippingSection = field(default_factory=ShippingSection)
    source: Path | None = None
    faces_visible: tuple[int, ...] = ()
    extra_heldout_motions: tuple[config_lib.MotionSection, ...] = ()

    def cases_faces(self) -> tuple[int, ...]:
        """The visible faces of every case (default: the [simulation] scene's)."""
        return self.faces_visible or (self.simulation.scene.faces_visible,)

    @property
    def frozen(self) -> tuple[str, ...]:
        return tuple(name for name in GAIN_NAMES if name not in self.tuned)

    def base_gains(self) -> dict[str, float]:
        """The [simulation] gains (the variant's defaults where left out)."""
        return config_lib.resolved_gains(self.simulation)

    @property
    def tuned_options(self) -> tuple[str, ...]:
        """The tuned observer options (of `OPTION_NAMES`)."""
        return tuple(name for name in self.tuned if name in OPTION_NAMES)

    def base_parameters(self) -> dict[str, float]:
        """The [simulation] gains and the value of every tuned option there (the starting
        point that "default" means in the report)."""
        options = base_options(self.simulation)
        return self.base_gains() | {name: options[name] for name in self.tuned_options}

    def with_method(self, name: str) -> TuningConfig:
        """The same configuration with another tuner (`--method`), validated."""
        _check("--method", name in METHODS, name, "allowed " + ", ".join(map(repr, METHODS)))
        config = dataclasses.replace(self, method=dataclasses.replace(self.method, name=name))
        _validate_method(config)
        return config


def _check(where: str, ok: bool, value: Any, allowed: str) -> None:
    if not ok:
        raise ValueError(f"{where} = {value!r}: {allowed}")


def _number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _integer(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _table(where: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"{where}: must be a table")
    return value


def _known(where: str, table: dict[str, Any], allowed: tuple[str, ...]) -> None:
    for key in table:
        if key not in allowed:
            raise ValueError(f"unknown key {where} {key}: allowed {', '.join(allowed)}")


def _pair(where: str, value: Any, low: float, high: float, unit: str) -> tuple[float, float]:
    _check(
        where,
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(_number(v) for v in value)
        and low <= value[0] <= value[1] <= high,
        value,
        f"must be [low, high] with {low} <= low <= high <= {high} {unit}".rstrip(),
    )
    return float(value[0]), float(value[1])


def _simulation(table: Any, folder: Path) -> config_lib.SimulationConfig:
    table = dict(_table("[simulation]", table))
    base = config_lib.SimulationConfig()
    path = table.pop("config", None)
    if path is not None:
        _check("[simulation] config", isinstance(path, str) and path, path, "must be a file path")
        base = config_lib.load_config(folder / path)
    try:
        return config_lib.config_from_dict(table, base)
    except ValueError as error:
        raise ValueError(f"[simulation] {error}") from None


def motion_label(motion: config_lib.MotionSection) -> str:
    """A short name of a motion for reports: "stationary", or its twist in deg/s and mm/s
    ("rotating 10 deg/s about z", "translating 5 mm/s along y", "screw ...")."""
    if motion.kind == "stationary" or (motion.kind == "twist" and not any(motion.twist)):
        return "stationary"
    if motion.kind == "wrench":
        return f"wrench {list(motion.wrench)}"
    omega, velocity = motion.twist[:3], motion.twist[3:]

    def along(vector, scale, unit, word):
        norm = math.sqrt(sum(v * v for v in vector))
        nonzero = [i for i, v in enumerate(vector) if v != 0]
        axis = (
            "xyz"[nonzero[0]]
            if len(nonzero) == 1
            else "[" + ", ".join(f"{v / norm:.2f}" for v in vector) + "]"
        )
        return f"{scale * norm:.3g} {unit} {word} {axis}"

    parts = []
    if any(omega):
        parts.append("rotating " + along(omega, 180 / math.pi, "deg/s", "about"))
    if any(velocity):
        parts.append("translating " + along(velocity, 1000.0, "mm/s", "along"))
    return " + ".join(parts)


def _faces(value: Any) -> tuple[int, ...]:
    _check(
        "[scenarios] faces_visible",
        isinstance(value, list)
        and len(value) >= 1
        and all(_integer(v) and v in (1, 2, 3) for v in value)
        and len(set(value)) == len(value),
        value,
        "must be a non-empty array of distinct values from 1, 2, 3",
    )
    return tuple(value)


def _motions(value: Any, base: config_lib.SimulationConfig, where_key="[scenarios] motions"):
    if value is None:
        return (base.motion,)
    _check(
        where_key,
        isinstance(value, list) and len(value) >= 1,
        value,
        "must be a non-empty array of [motion] tables",
    )
    motions = []
    for index, motion in enumerate(value):
        where = f"{where_key}[{index}]"
        motion = _table(where, motion)
        try:
            # Start from the defaults, not the base's motion: each entry is a whole [motion].
            parsed = config_lib.config_from_dict(
                {"motion": motion}, dataclasses.replace(base, motion=config_lib.MotionSection())
            )
        except ValueError as error:
            raise ValueError(f"{where}: {error}") from None
        motions.append(parsed.motion)
    return tuple(motions)


_DRAW_KEYS = ("per_motion", "seed", "rotation_deg", "size", "size_sign", "position_m")


def _draws(section: str, table: dict[str, Any], base: Draws) -> Draws:
    values = {}
    if "per_motion" in table:
        value = table["per_motion"]
        _check(f"[{section}] per_motion", _integer(value) and value >= 1, value, "must be >= 1")
        values["per_motion"] = value
    if "seed" in table:
        value = table["seed"]
        _check(f"[{section}] seed", _integer(value) and value >= 0, value, "must be an int >= 0")
        values["seed"] = value
    if "rotation_deg" in table:
        values["rotation_deg"] = _pair(
            f"[{section}] rotation_deg", table["rotation_deg"], 0.0, 180.0, "deg"
        )
    if "size" in table:
        values["size"] = _pair(f"[{section}] size", table["size"], 0.0, 0.99, "(relative)")
    if "size_sign" in table:
        value = table["size_sign"]
        _check(
            f"[{section}] size_sign",
            value in SIZE_SIGNS,
            value,
            "allowed " + ", ".join(map(repr, SIZE_SIGNS)),
        )
        values["size_sign"] = value
    if "position_m" in table:
        values["position_m"] = _pair(f"[{section}] position_m", table["position_m"], 0.0, 1.0, "m")
    return dataclasses.replace(base, **values)


def _names(where: str, value: Any, allowed: tuple[str, ...] = GAIN_NAMES) -> tuple[str, ...]:
    _check(
        where,
        isinstance(value, list) and all(v in allowed for v in value),
        value,
        "must be an array of names from " + ", ".join(allowed),
    )
    _check(where, len(set(value)) == len(value), value, "must not repeat a gain")
    return tuple(value)


def base_options(simulation: config_lib.SimulationConfig) -> dict[str, float]:
    """The value each of `OPTION_NAMES` has in `simulation` (its [observer_options], else the
    variant's default); only the options of `simulation`'s variant."""
    from jaxscan import observer

    variant = simulation.observer.variant
    values = {}
    for name in OPTION_NAMES:
        if OPTION_VARIANTS[name] != variant:
            continue
        options = observer.variant_module(variant).options_from_dict(
            simulation.observer_options.as_dict()
        )
        values[name] = float(getattr(options, name))
    return values


def _gains(table: dict[str, Any], base_gains: dict[str, float], variant: str = "recursive"):
    _known("[gains]", table, ("tune", "frozen", "bounds", "initial"))
    frozen = _names("[gains] frozen", table.get("frozen", []))
    tune = _names(
        "[gains] tune",
        table.get("tune", [n for n in GAIN_NAMES if n not in frozen]),
        PARAMETER_NAMES,
    )
    both = [name for name in tune if name in frozen]
    _check("[gains] tune", not both, list(tune), f"{both} also listed in [gains] frozen")
    _check("[gains] tune", len(tune) >= 1, list(tune), "must name at least one gain")
    for name in tune:
        if name in OPTION_VARIANTS:
            _check(
                "[gains] tune",
                OPTION_VARIANTS[name] == variant,
                list(tune),
                f"{name!r} is an option of the {OPTION_VARIANTS[name]} observer, not of "
                f"[simulation.observer] variant = {variant!r}",
            )
    tuned = tuple(name for name in PARAMETER_NAMES if name in tune)
    bounds_table = _table("[gains] bounds", table.get("bounds", {}))
    _known("[gains] bounds", bounds_table, tuned)
    bounds = {}
    for name in tuned:
        where = f"[gains] bounds.{name}"
        _check(where, name in bounds_table, None, "missing: every tuned gain needs [low, high]")
        value = bounds_table[name]
        _check(
            where,
            isinstance(value, list | tuple)
            and len(value) == 2
            and all(_number(v) for v in value)
            and 0 < value[0] < value[1],
            value,
            "must be two numbers 0 < low < high",
        )
        bounds[name] = (float(value[0]), float(value[1]))
    initial_table = _table("[gains] initial", table.get("initial", {}))
    _known("[gains] initial", initial_table, tuned)
    initial = {}
    for name in tuned:
        low, high = bounds[name]
        if name in initial_table:
            value = initial_table[name]
            _check(
                f"[gains] initial.{name}",
                _number(value) and low <= value <= high,
                value,
                f"must be inside [gains] bounds.{name} = [{low}, {high}]",
            )
            initial[name] = float(value)
        else:
            initial[name] = min(max(float(base_gains[name]), low), high)
    return tuned, bounds, initial


def _loss(table: dict[str, Any]) -> LossWeights:
    names = tuple(f.name for f in dataclasses.fields(LossWeights))
    _known("[loss]", table, names)
    values = {}
    for key, value in table.items():
        if key.startswith("floor_"):
            _check(f"[loss] {key}", _number(value) and value > 0, value, "must be > 0")
        else:
            _check(f"[loss] {key}", _number(value) and value >= 0, value, "must be >= 0")
        values[key] = float(value)
    loss = LossWeights(**values)
    total = loss.orientation + loss.position + loss.size
    _check("[loss] orientation + position + size", total > 0, total, "must be > 0")
    return loss


def _method(table: dict[str, Any]) -> MethodSection:
    names = tuple(f.name for f in dataclasses.fields(MethodSection))
    _known("[method]", table, names)
    values: dict[str, Any] = {}
    if "name" in table:
        value = table["name"]
        _check("[method] name", value in METHODS, value, "allowed " + ", ".join(map(repr, METHODS)))
        values["name"] = value
    if "optimiser" in table:
        value = table["optimiser"]
        _check(
            "[method] optimiser",
            value in OPTIMISERS,
            value,
            "allowed " + ", ".join(map(repr, OPTIMISERS)),
        )
        values["optimiser"] = value
    for key in ("learning_rate", "cmaes_sigma"):
        if key in table:
            value = table[key]
            _check(f"[method] {key}", _number(value) and value > 0, value, "must be > 0")
            values[key] = float(value)
    if "temperatures" in table:
        value = table["temperatures"]
        _check(
            "[method] temperatures",
            isinstance(value, list) and all(_number(v) and v > 0 for v in value),
            value,
            "must be an array of numbers > 0 (the relaxation schedule; [] for exact gradients)",
        )
        _check(
            "[method] temperatures",
            all(a >= b for a, b in zip(value, value[1:], strict=False)),
            value,
            "must not increase (the relaxation is annealed towards the exact simulation)",
        )
        values["temperatures"] = tuple(float(v) for v in value)
    for key, low in (("budget", 1), ("population", 2), ("seed", 0)):
        if key in table:
            value = table[key]
            _check(f"[method] {key}", _integer(value) and value >= low, value, f"must be >= {low}")
            values[key] = value
    return MethodSection(**values)


def _shipping(table: dict[str, Any]) -> ShippingSection:
    _known("[shipping]", table, ("duration", "seeds"))
    values: dict[str, Any] = {}
    if "duration" in table:
        value = table["duration"]
        _check("[shipping] duration", _number(value) and value > 0, value, "must be > 0 s")
        values["duration"] = float(value)
    if "seeds" in table:
        value = table["seeds"]
        _check(
            "[shipping] seeds",
            _integer(value) and value >= 0,
            value,
            "must be an int >= 0 (0: no check)",
        )
        values["seeds"] = value
    return ShippingSection(**values)


def gradient_budget_minimum(method: MethodSection) -> int:
    """The smallest budget the gradient tuner runs with: the exact loss of the start, then
    each stage (at least one) one gradient (3) and the exact loss of its result (1)."""
    return 1 + 4 * max(1, len(method.temperatures))


def _validate_method(config: TuningConfig) -> None:
    method = config.method
    _check(
        "[method] budget",
        method.budget >= gradient_budget_minimum(method),
        method.budget,
        f"must be >= {gradient_budget_minimum(method)} (1 + 4 per temperature stage)",
    )
    _check(
        "[method] budget",
        method.budget >= method.population,
        method.budget,
        f"must be >= [method] population = {method.population} (one CMA-ES generation)",
    )
    observer = config.simulation.observer
    if method.temperatures:
        _check(
            "[simulation.observer] variant",
            observer.variant == "thesis",
            observer.variant,
            "must be 'thesis' for [method] temperatures (the relaxation is of the thesis "
            "update; use temperatures = [] for exact gradients)",
        )
        _check(
            "[simulation.observer] predictions",
            observer.predictions == "current",
            observer.predictions,
            "must be 'current' for [method] temperatures",
        )
        _check(
            "[simulation.scene] target",
            config.simulation.scene.target in ("cube", "tetrahedron"),
            config.simulation.scene.target,
            "must be 'cube' or 'tetrahedron' for [method] temperatures (a convex target)",
        )


def tuning_config_from_dict(data: dict[str, Any], source: Path | None = None) -> TuningConfig:
    """A validated TuningConfig from a parsed TOML document (`source`: its file, for paths
    and messages)."""
    data = _table("tuning configuration", data)
    for key in data:
        if key not in _SECTIONS:
            raise ValueError(
                f"unknown section [{key}]: allowed {', '.join(f'[{s}]' for s in _SECTIONS)}"
            )
    folder = source.parent if source is not None else Path.cwd()
    simulation = _simulation(data.get("simulation", {}), folder)
    scenarios = dict(_table("[scenarios]", data.get("scenarios", {})))
    _known("[scenarios]", scenarios, ("motions", "faces_visible", *_DRAW_KEYS))
    motions = _motions(scenarios.pop("motions", None), simulation)
    faces_visible = (
        _faces(scenarios.pop("faces_visible"))
        if "faces_visible" in scenarios
        else (simulation.scene.faces_visible,)
    )
    training = _draws("scenarios", scenarios, Draws())
    heldout_table = dict(_table("[heldout]", data.get("heldout", {})))
    _known("[heldout]", heldout_table, ("extra_motions", *_DRAW_KEYS))
    extra = heldout_table.pop("extra_motions", [])
    extra_motions = _motions(extra, simulation, "[heldout] extra_motions") if extra != [] else ()
    heldout = _draws(
        "heldout", heldout_table, dataclasses.replace(training, seed=training.seed + 1)
    )
    _check(
        "[heldout] seed",
        heldout.seed != training.seed,
        heldout.seed,
        f"must differ from [scenarios] seed = {training.seed} (held-out keys must be new)",
    )
    tuned, bounds, initial = _gains(
        _table("[gains]", data.get("gains", {})),
        config_lib.resolved_gains(simulation) | base_options(simulation),
        simulation.observer.variant,
    )
    config = TuningConfig(
        simulation=simulation,
        motions=motions,
        training=training,
        heldout=heldout,
        tuned=tuned,
        bounds=bounds,
        initial=initial,
        loss=_loss(_table("[loss]", data.get("loss", {}))),
        method=_method(_table("[method]", data.get("method", {}))),
        shipping=_shipping(_table("[shipping]", data.get("shipping", {}))),
        source=source,
        faces_visible=faces_visible,
        extra_heldout_motions=extra_motions,
    )
    _validate_method(config)
    return config


def _plain(value: Any) -> Any:
    """A TOML-writable value: tuples as arrays."""
    return list(value) if isinstance(value, tuple) else value


def _section_dict(section: Any) -> dict[str, Any]:
    """Every field of a section dataclass, TOML-writable."""
    return {f.name: _plain(getattr(section, f.name)) for f in dataclasses.fields(section)}


def tuning_config_to_dict(config: TuningConfig) -> dict[str, Any]:
    """Nested plain dict of what `config` runs, every key at its value (TOML-writable).

    [simulation] is the base simulation merged (`[simulation] config` file and inline
    sections) and written out as `jaxscan.config.config_to_dict` writes it, every option at
    the value it runs with; the motions, both batches' draws (held-out ranges copied from
    [scenarios] where they were left out), tuned and frozen gains, bounds, initial values
    (defaulted ones at the [simulation] gain, clipped into the bounds), loss and method
    (`--method` applied) are all stated. `tuning_config_from_dict` of the result gives the
    same configuration (the simulation as `jaxscan.config.effective_config` of it).
    """
    return {
        "simulation": config_lib.config_to_dict(config.simulation),
        "scenarios": {
            "motions": [_section_dict(motion) for motion in config.motions],
            "faces_visible": list(config.cases_faces()),
            **_section_dict(config.training),
        },
        "heldout": {
            "extra_motions": [_section_dict(motion) for motion in config.extra_heldout_motions],
            **_section_dict(config.heldout),
        },
        "gains": {
            "tune": list(config.tuned),
            "frozen": list(config.frozen),
            "bounds": {name: list(config.bounds[name]) for name in config.tuned},
            "initial": {name: config.initial[name] for name in config.tuned},
        },
        "loss": _section_dict(config.loss),
        "method": _section_dict(config.method),
        "shipping": _section_dict(config.shipping),
    }


def tuning_config_toml(config: TuningConfig) -> str:
    """`tuning_config_to_dict(config)` as TOML (what `jaxscan tune --print-config` prints)."""
    return tomli_w.dumps(tuning_config_to_dict(config))


def load_tuning_config(path: str | Path | None = None) -> TuningConfig:
    """Read and validate a tuning TOML (None: the built-in default); errors name the file
    and the key."""
    path = default_config_path() if path is None else Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such tuning configuration file") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from None
    try:
        return tuning_config_from_dict(data, source=path)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
