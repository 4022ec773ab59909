"""JAX's persistent compilation cache for the command-line entry points.

Every `jaxscan` invocation is a new process, and a simulation's programs (the ground-truth
ray cast, the observer's scan) take seconds to tens of seconds to compile; JAX's persistent
compilation cache keeps the compiled programs on disk so that the next run with the same
shapes loads them instead. The command lines (`jaxscan`, `python -m tuning.cli`,
`python -m experiments.sweep`, `python -m experiments.reproduce`) turn it on by default;
importing jaxscan as a library changes nothing.

Which folder, first match wins:

1. `--no-compilation-cache`: off.
2. `JAXSCAN_COMPILATION_CACHE=off` (or `0`, `false`, `no`): off.
3. `JAX_COMPILATION_CACHE_DIR` set: JAX's own setting, respected as it is.
4. `JAXSCAN_COMPILATION_CACHE=DIR`: that folder.
5. `$XDG_CACHE_HOME/jaxscan/jax`, or `~/.cache/jaxscan/jax` without `XDG_CACHE_HOME`.

Every program is written, however fast it compiles (`MIN_COMPILE_TIME_S` = 0): a command's
start runs dozens of small programs (the configuration's mesh and rotations, one per eager
operation, 10-30 ms of compile each), and loading them is faster (measured, second run of a
0.2-s default `jaxscan simulate`, 2-core machine: 89 programs, backend compile 2.4 s with a
0.5-s minimum, 0.2 s with none; the run 8.5 -> 5.3 s inside the command; the first run's
writes cost nothing measurable). `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`, when set, is
respected instead. The command line (`jaxscan.cli.main`) also keeps, in the subfolder
`jaxscan-executables`, the large programs' executables under keys that need no tracing
(`jaxscan._executables`). The folder is safe to delete at any time; JAX rebuilds it. This
module imports jax only in `configure`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Mapping
from pathlib import Path

ENV = "JAXSCAN_COMPILATION_CACHE"
JAX_ENV = "JAX_COMPILATION_CACHE_DIR"
MIN_TIME_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
OPTION = "--no-compilation-cache"
MIN_COMPILE_TIME_S = 0.0
_OFF = ("off", "0", "false", "no")


@dataclasses.dataclass(frozen=True)
class CacheChoice:
    """Where compiled programs go.

    Attributes:
        folder: the cache folder, None when the cache is off.
        source: what decided it: the option, one of the two environment variables, or
            "default".
    """

    folder: str | None
    source: str


def default_folder(environ: Mapping[str, str]) -> Path:
    """`$XDG_CACHE_HOME/jaxscan/jax`, or `~/.cache/jaxscan/jax` (HOME from `environ`)."""
    base = environ.get("XDG_CACHE_HOME", "")
    if not base:
        home = environ.get("HOME", "")
        base = os.path.join(home, ".cache") if home else os.path.expanduser("~/.cache")
    return Path(base) / "jaxscan" / "jax"


def resolve(environ: Mapping[str, str], disabled: bool = False) -> CacheChoice:
    """The cache folder that `environ` and the `--no-compilation-cache` flag ask for
    (precedence in the module docstring; a relative folder is taken from the current one).
    Pure: reads only its arguments (`configure` finds out whether the folder can be made)."""
    if disabled:
        return CacheChoice(None, OPTION)
    value = environ.get(ENV, "").strip()
    if value.lower() in _OFF:
        return CacheChoice(None, ENV)
    if environ.get(JAX_ENV, ""):
        return CacheChoice(environ[JAX_ENV], JAX_ENV)
    if value:
        return CacheChoice(os.path.abspath(os.path.expanduser(value)), ENV)
    return CacheChoice(str(default_folder(environ)), "default")


def configure(choice: CacheChoice, environ: Mapping[str, str] | None = None) -> CacheChoice:
    """Applies `choice` to JAX's configuration (before anything compiles) and returns what
    is in effect: `choice`, or off with a warning on stderr when its folder cannot be made
    (a run never fails for want of a cache). JAX's own `JAX_COMPILATION_CACHE_DIR` is left
    as JAX read it; the minimum compile time is set unless `environ` (default `os.environ`)
    sets `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`."""
    import jax

    environ = os.environ if environ is None else environ
    if choice.folder is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return choice
    if choice.source != JAX_ENV:
        try:
            Path(choice.folder).mkdir(parents=True, exist_ok=True)
        except OSError as error:
            print(
                f"jaxscan: compilation cache off: cannot make {choice.folder}: {error} "
                f"(set {ENV} to a writable folder, or to 'off')",
                file=sys.stderr,
            )
            jax.config.update("jax_enable_compilation_cache", False)
            return CacheChoice(None, choice.source)
        jax.config.update("jax_compilation_cache_dir", choice.folder)
    if not environ.get(MIN_TIME_ENV, ""):
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return choice


def add_option(parser: argparse.ArgumentParser) -> None:
    """Adds `--no-compilation-cache` to `parser` (`args.no_compilation_cache`)."""
    parser.add_argument(
        OPTION,
        action="store_true",
        help=f"do not read or write JAX's persistent compilation cache (default folder: "
        f"$XDG_CACHE_HOME/jaxscan/jax or ~/.cache/jaxscan/jax; {ENV}=DIR moves it, "
        f"{ENV}=off turns it off, {JAX_ENV} is respected)",
    )


def setup(args: argparse.Namespace, program: bool = False) -> CacheChoice:
    """`configure(resolve(os.environ, args.no_compilation_cache))`: what an entry point
    calls after parsing its arguments, before anything compiles. `program`: the entry point
    runs as its own process (its `main()` was called without arguments, not by a test or a
    notebook); then, with the cache on, the lines XLA prints for every program it loads
    from the cache are kept off stderr (`jaxscan._xla_log_filter`)."""
    choice = configure(resolve(os.environ, getattr(args, "no_compilation_cache", False)))
    if program and choice.folder is not None:
        from jaxscan import _xla_log_filter

        _xla_log_filter.install()
    return choice
