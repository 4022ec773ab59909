"""The experiment cases: TOML configurations of `jaxscan simulate` with an `[experiment]` table.

A case file is an ordinary simulation configuration (`jaxscan.config`) plus:

```toml
[experiment]
name = "orientation_stationary"      # default: the file's stem
figure = "4.8"                        # the thesis figure it reproduces ("" if none)
claims = ["orientation_screw_converges"]   # ids of experiments.claims.CLAIMS it informs
description = "Stationary, no noise, 3 faces, orientation through the screw"

# Optional: expand the file into several cases, the Cartesian product of the axes.
# Each label maps to overrides of the simulation sections; case names get "_<label>".
[experiment.vary.predictions]
current = { observer = { predictions = "current" } }
stored = { observer = { predictions = "stored" } }
```

`[experiment]` is split off before the rest goes to `jaxscan.config.config_from_dict`, which
rejects unknown sections. Errors name the file and the key (`[experiment] claims`,
`[experiment.vary.motion.rotating] [motion] kind`). A file with a `[sweep]` table is a sweep
configuration (experiments.sweep), not a case.
"""

from __future__ import annotations

import copy
import itertools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jaxscan import config as config_lib

CONFIG_DIR = Path(__file__).parent / "configs"
_EXPERIMENT_KEYS = ("name", "figure", "claims", "description", "vary")


@dataclass(frozen=True)
class Case:
    """One simulated case of the reproduction.

    Arguments:
        name: unique case name (file name, or `[experiment] name`, plus variant labels).
        figure: thesis figure number it reproduces ("" if none).
        claims: ids of the claims (experiments.claims) it informs.
        description: what it is, in words.
        config: the validated simulation configuration.
        source: the TOML file it comes from.
    """

    name: str
    figure: str
    claims: tuple[str, ...]
    description: str
    config: config_lib.SimulationConfig
    source: Path = field(compare=False)


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; errors name the file."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from None


def is_sweep(data: dict[str, Any]) -> bool:
    """Whether a parsed configuration is a sweep (it has a [sweep] table)."""
    return "sweep" in data


def _text(where: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{where} = {value!r}: must be a string")
    return value


def parse_experiment(
    table: Any, default_name: str, known_claims: tuple[str, ...] | None = None
) -> dict[str, Any]:
    """Validate an `[experiment]` table; returns name, figure, claims, description, vary."""
    if not isinstance(table, dict):
        raise ValueError("[experiment]: must be a table")
    for key in table:
        if key not in _EXPERIMENT_KEYS:
            raise ValueError(
                f"unknown key [experiment] {key}: allowed {', '.join(_EXPERIMENT_KEYS)}"
            )
    name = _text("[experiment] name", table.get("name", default_name))
    if not name or not all(c.isalnum() or c in "_-." for c in name):
        raise ValueError(f"[experiment] name = {name!r}: letters, digits, '_', '-', '.' only")
    claims = table.get("claims", [])
    if not isinstance(claims, list) or not all(isinstance(c, str) for c in claims):
        raise ValueError(f"[experiment] claims = {claims!r}: must be an array of strings")
    if known_claims is not None:
        for claim in claims:
            if claim not in known_claims:
                allowed = ", ".join(known_claims)
                raise ValueError(f"[experiment] claims: unknown claim {claim!r}: allowed {allowed}")
    vary = table.get("vary", {})
    if not isinstance(vary, dict):
        raise ValueError("[experiment.vary]: must be a table of axes")
    for axis, labels in vary.items():
        if not isinstance(labels, dict) or not labels:
            raise ValueError(f"[experiment.vary.{axis}]: must be a non-empty table of labels")
        for label, overrides in labels.items():
            if not isinstance(overrides, dict):
                raise ValueError(
                    f"[experiment.vary.{axis}] {label}: must be a table of section overrides"
                )
    return {
        "name": name,
        "figure": _text("[experiment] figure", table.get("figure", "")),
        "claims": tuple(claims),
        "description": _text("[experiment] description", table.get("description", "")),
        "vary": vary,
    }


def _merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    merged = copy.deepcopy(base)
    for section, values in overrides.items():
        if isinstance(values, dict) and isinstance(merged.get(section), dict):
            merged[section] = {**merged[section], **values}
        else:
            merged[section] = values
    return merged


def cases_from_dict(
    data: dict[str, Any], source: Path, known_claims: tuple[str, ...] | None = None
) -> list[Case]:
    """The cases of one parsed case file (several with `[experiment.vary]`)."""
    if is_sweep(data):
        raise ValueError(f"{source}: a [sweep] configuration, not a case")
    data = dict(data)
    try:
        meta = parse_experiment(data.pop("experiment", {}), source.stem, known_claims)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from None
    axes = list(meta["vary"].items())
    combos = itertools.product(*[list(labels.items()) for _, labels in axes]) if axes else [()]
    cases = []
    for combo in combos:
        merged, labels = data, []
        for (axis, _), (label, overrides) in zip(axes, combo, strict=True):
            merged = _merge(merged, overrides)
            labels.append((axis, label))
        try:
            config = config_lib.config_from_dict(merged)
        except ValueError as error:
            where = "".join(f"[experiment.vary.{a}.{lab}] " for a, lab in labels)
            raise ValueError(f"{source}: {where}{error}") from None
        name = "_".join([meta["name"], *[label for _, label in labels]])
        cases.append(
            Case(name, meta["figure"], meta["claims"], meta["description"], config, source)
        )
    return cases


def load_cases(
    paths: list[Path] | None = None, known_claims: tuple[str, ...] | None = None
) -> list[Case]:
    """All cases of `paths` (default: every non-sweep `configs/*.toml`), names unique."""
    if paths is None:
        paths = sorted(CONFIG_DIR.glob("*.toml"))
    cases: list[Case] = []
    for path in paths:
        data = read_toml(path)
        if is_sweep(data):
            continue
        cases.extend(cases_from_dict(data, Path(path), known_claims))
    seen: dict[str, Path] = {}
    for case in cases:
        if case.name in seen:
            raise ValueError(
                f"{case.source}: case name {case.name!r} is already used by {seen[case.name]}"
            )
        seen[case.name] = case.source
    return cases


def sweep_paths(directory: Path | None = None) -> list[Path]:
    """The sweep configurations among `directory/*.toml` (default: configs/)."""
    directory = CONFIG_DIR if directory is None else directory
    return [p for p in sorted(directory.glob("*.toml")) if is_sweep(read_toml(p))]
