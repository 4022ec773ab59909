"""Validation shared by the windowed observers' option tables (`[observer_options]`):
`robust.options_from_dict` and `gauss_newton.options_from_dict` parse the same kinds of keys
(numbers, integers, booleans) and check the same "must be > 0" fields."""

from __future__ import annotations


def parse_table(values: dict, allowed: dict[str, type], variant: str) -> dict:
    """The keys of a TOML table converted to their types (float, int or bool).

    Raises:
        ValueError naming an unknown key (with the allowed ones) or a value of the wrong kind.
    """
    parsed = {}
    for key, value in values.items():
        if key not in allowed:
            raise ValueError(
                f"{key}: unknown for variant {variant!r}; allowed {', '.join(allowed)}"
            )
        kind = allowed[key]
        if kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f"{key} = {value!r}: must be true or false")
        elif kind is int:
            if not (isinstance(value, int) and not isinstance(value, bool)):
                raise ValueError(f"{key} = {value!r}: must be an integer")
        elif isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{key} = {value!r}: must be a number")
        parsed[key] = kind(value)
    return parsed


def build(cls, parsed: dict):
    """`cls(**parsed)`, its validation error worded for a TOML table (the key, no class)."""
    try:
        return cls(**parsed)
    except ValueError as error:
        raise ValueError(str(error).removeprefix(f"{cls.__name__}.")) from None


def check_positive(options, names: tuple[str, ...]) -> None:
    """Raise ValueError naming the first of `names` whose value on `options` is not > 0."""
    for name in names:
        value = getattr(options, name)
        if not value > 0:
            raise ValueError(f"{type(options).__name__}.{name} = {value!r}: must be > 0")
