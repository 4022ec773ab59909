"""Compiled programs kept on disk under a key that needs no tracing: the command line's next
run of the same configuration starts its programs in a fraction of a second.

JAX's persistent compilation cache (`jaxscan._cache`) saves XLA's compile, but its key is the
lowered program: every run still traces the Python function and lowers it to StableHLO before
it can look the program up. For the observer's scan that is most of a short run's time
(measured, default `jaxscan simulate` of 0.2 s, second run, 2-core machine: the observer's
program traced in 1.2 s, lowered in 0.7 s, loaded from JAX's cache in 0.5 s; the ground-truth,
noise and separation program 0.6 + 0.5 + 0.25 s). This module keeps, beside JAX's cache, the
serialized executables of the programs wrapped with `filter_jit` (a drop-in for
`equinox.filter_jit`), keyed on what determines them without tracing:

- the function (module and qualified name) and a fingerprint of the code that builds it: the
  source of every jaxscan module and of the function's own module, the versions of Python,
  jax, jaxlib, equinox, jaxlie, jaxtyping and numpy, every JAX configuration value that is not
  about logging, the `JAX_`, `XLA_`, `EQX_` and `JAXSCAN_` environment variables, the device
  (platform, kind, version, count) and the CPU (its model and feature flags);
- the arguments as `equinox.filter_jit` splits them: the static part (everything that is not
  an array) by its pickle, the arrays by their tree structure, shape, dtype, weak type and
  sharding.

A key that matches loads the executable (`jax.experimental.serialize_executable`) without
running the function's Python; anything else compiles as `equinox.filter_jit` would and
writes the executable (atomically; a file that cannot be read is compiled again and
replaced). Nothing changes for library use: the store is used only inside `enabled(folder)`,
which `jaxscan.cli.main` opens in the compilation cache's folder (so `--no-compilation-cache`
and `JAXSCAN_COMPILATION_CACHE=off` turn both off), and only for calls outside any trace and
outside `jax.disable_jit`. A static argument that cannot be pickled, a program with host
callbacks (the observer's progress callbacks) or with non-array outputs, and any failure to
serialize fall back to `equinox.filter_jit`: the store only ever skips work, it never decides
what runs. The executables are the same XLA programs `equinox.filter_jit` runs (tested: bit
for bit the same results). The folder is safe to delete at any time.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import inspect
import os
import pickle
import platform
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

__all__ = ["FOLDER_NAME", "enabled", "filter_jit", "folder"]

# The store's subfolder of the compilation cache's folder.
FOLDER_NAME = "jaxscan-executables"

# Configuration values that change what JAX logs, not what it compiles.
_NOT_IN_KEY = frozenset(
    {
        "jax_log_compiles",
        "jax_logging_level",
        "jax_explain_cache_misses",
        "jax_debug_log_modules",
        "jax_pprint_use_color",
        "jax_traceback_filtering",
        "jax_include_full_tracebacks_in_locations",
        "jax_traceback_in_locations_limit",
        "jax_tracer_error_num_traceback_frames",
    }
)
_ENV_PREFIXES = ("JAX_", "XLA_", "EQX_", "JAXSCAN_")
_VERSIONED = ("jax", "jaxlib", "equinox", "jaxlie", "jaxtyping", "numpy")

_folder: Path | None = None
# Marks a key whose program jax.jit cannot compile on its own (non-array outputs).
_NOT_KEPT = object()
# Executables loaded or compiled in this process, by key (the store's in-memory layer).
_loaded: dict[str, Any] = {}


def folder() -> Path | None:
    """The folder in use, None outside `enabled`."""
    return _folder


@contextlib.contextmanager
def enabled(path: str | os.PathLike | None) -> Iterator[Path | None]:
    """Use the store in `path` (made if missing; None: off) for the calls inside."""
    global _folder
    previous = _folder
    new = None
    if path is not None:
        try:
            new = Path(path)
            new.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            print(f"jaxscan: executable store off: cannot make {path}: {error}", file=sys.stderr)
            new = None
    _folder = new
    try:
        yield new
    finally:
        _folder = previous


def filter_jit(fn: Callable) -> Callable:
    """`equinox.filter_jit(fn)`, whose executables are kept in the store (inside `enabled`).

    `fn` must be a module-level function whose result depends only on its arguments, the code
    and the configuration of the key (module docstring; no module state changed at run time),
    and return a pytree of arrays (what `jax.jit` returns), for its programs to be kept;
    otherwise, and wherever the store does not apply, the call is `equinox.filter_jit(fn)`'s.
    """
    jitted = eqx.filter_jit(fn)
    # The key names the function by module and qualified name: a closure or a function made
    # inside another (two lambdas of one line with different captured values) would share a
    # name and not a program, so such functions are never kept.
    if getattr(fn, "__closure__", None) or "<" in getattr(fn, "__qualname__", "<"):
        return jitted

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if _folder is None or jax.config.jax_disable_jit:
            return jitted(*args, **kwargs)
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, structure = jax.tree.flatten(dynamic)
        if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            return jitted(*args, **kwargs)
        key = _key(fn, static, structure, leaves)
        if key is None:
            return jitted(*args, **kwargs)
        path = _folder / f"{key}.bin"
        entry = _loaded.get(key)
        loaded_now = False
        if entry is None:
            entry = _load(path, dynamic)
            loaded_now = entry is not None
            if entry is None:
                entry = _compile_and_store(fn, static, dynamic, path)
            _loaded[key] = _NOT_KEPT if entry is None else entry
        if entry is _NOT_KEPT:
            return jitted(*args, **kwargs)
        if not loaded_now:
            return entry(dynamic)
        # A file from another process runs once to completion here: XLA reports a program
        # it cannot run only when it runs (an incomplete executable, see
        # `_without_jax_cache`); such a file is compiled again and replaced.
        try:
            return jax.block_until_ready(entry(dynamic))
        except jax.errors.JaxRuntimeError:
            with contextlib.suppress(OSError):
                path.unlink()
            entry = _compile_and_store(fn, static, dynamic, path)
            _loaded[key] = _NOT_KEPT if entry is None else entry
            return jitted(*args, **kwargs) if entry is None else entry(dynamic)

    return call


def _key(fn, static, structure, leaves) -> str | None:
    """The store's key of a call, None when its static part cannot be pickled."""
    try:
        static_bytes = pickle.dumps(static, protocol=4)
    except Exception:  # noqa: BLE001 - anything unpicklable is simply not stored
        return None
    digest = hashlib.sha256()
    digest.update(_fingerprint(_module_file(fn)).encode())
    digest.update(f"{fn.__module__}.{fn.__qualname__}".encode())
    digest.update(static_bytes)
    digest.update(str(structure).encode())
    for leaf in leaves:
        weak = bool(getattr(leaf, "weak_type", False))
        # Where the array lives is part of the program (a sweep shards across devices).
        sharding = getattr(leaf, "sharding", "host")
        digest.update(f"{leaf.shape}|{leaf.dtype}|{weak}|{sharding};".encode())
    return digest.hexdigest()


def _module_file(fn) -> str | None:
    try:
        return inspect.getsourcefile(fn)
    except TypeError:
        return None


@functools.cache
def _fingerprint(module_file: str | None) -> str:
    """Everything besides the arguments that decides a compiled program (module docstring)."""
    import importlib.metadata

    digest = hashlib.sha256()
    package = Path(__file__).resolve().parent
    files = sorted(package.rglob("*.py"))
    if module_file is not None and Path(module_file).resolve().parent != package:
        files.append(Path(module_file))
    for path in files:
        digest.update(str(path.relative_to(path.anchor)).encode())
        digest.update(path.read_bytes())
    digest.update(sys.version.encode())
    for name in _VERSIONED:
        try:
            digest.update(f"{name}={importlib.metadata.version(name)};".encode())
        except importlib.metadata.PackageNotFoundError:
            digest.update(f"{name}=none;".encode())
    values = sorted((k, repr(v)) for k, v in jax.config.values.items() if k not in _NOT_IN_KEY)
    digest.update(repr(values).encode())
    environment = sorted((k, v) for k, v in os.environ.items() if k.startswith(_ENV_PREFIXES))
    digest.update(repr(environment).encode())
    devices = jax.devices()
    device = devices[0]
    client = device.client
    digest.update(
        f"{device.platform}|{device.device_kind}|{client.platform_version}|{len(devices)}".encode()
    )
    digest.update(f"{platform.machine()}|{_cpu_identity()}".encode())
    return digest.hexdigest()


def _cpu_identity() -> str:
    """The CPU's model name and feature flags (Linux), so that a store shared between
    machines (a home folder on a cluster) never loads code built for other instructions."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    wanted = ("model name", "flags", "Features", "CPU implementer", "CPU part")
    lines = [line for line in text.splitlines() if line.split(":")[0].strip() in wanted]
    return "\n".join(sorted(set(lines)))


def _load(path: Path, dynamic):
    """The executable stored at `path` for arguments like `dynamic`, None if absent or
    unreadable."""
    from jax.experimental import serialize_executable

    try:
        data = path.read_bytes()
    except OSError:
        return None
    try:
        payload, skeleton = pickle.loads(data)
        in_tree = jax.tree.structure(((dynamic,), {}))
        out_tree = jax.tree.structure(skeleton)
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # noqa: BLE001 - a damaged or foreign file is compiled again
        return None


@contextlib.contextmanager
def _without_jax_cache() -> Iterator[None]:
    """JAX's persistent cache off for the compiles inside.

    An executable that JAX loaded from its persistent cache serialises incompletely on
    XLA:CPU (jaxlib 0.10.1, seen: the next process's load failed at its first run with
    "Function select_rsqrt_fusion.1 not found"), so what the store keeps is always compiled
    afresh. JAX decides once per process whether its cache is used
    (`jax._src.compilation_cache.is_cache_used`, memoised in `_cache_used`: a private name,
    looked up without failing; where it is missing the load-time check in `call` still
    catches a bad file).
    """
    try:
        from jax._src import compilation_cache
    except ImportError:
        yield
        return
    if not hasattr(compilation_cache, "_cache_used"):
        yield
        return
    compilation_cache.is_cache_used(jax.devices()[0].client)
    saved = compilation_cache._cache_used
    compilation_cache._cache_used = False
    try:
        yield
    finally:
        compilation_cache._cache_used = saved


def _compile_and_store(fn, static, dynamic, path: Path):
    """Compiles `fn` for arguments `dynamic` (with `static` combined in) and returns it,
    written to `path` unless it cannot be kept (host callbacks, serialisation refused); None
    when `jax.jit` cannot compile it (non-array outputs)."""
    from jax.experimental import serialize_executable

    def on_arrays(arrays):
        args, kwargs = eqx.combine(arrays, static)
        return fn(*args, **kwargs)

    # The program carries the function's name (logs, profiles, JAX's cache keys).
    on_arrays.__name__ = getattr(fn, "__name__", "on_arrays")
    on_arrays.__qualname__ = getattr(fn, "__qualname__", on_arrays.__name__)
    try:
        lowered = jax.jit(on_arrays).lower(dynamic)
        with _without_jax_cache():
            compiled = lowered.compile()
    except TypeError:
        # Non-array outputs (jax.jit refuses them): equinox.filter_jit handles them.
        return None
    unloaded = getattr(compiled._executable, "_unloaded_executable", None)
    if unloaded is None or getattr(unloaded, "host_callbacks", None):
        # Host callbacks are Python objects the executable points to: never kept.
        return compiled
    try:
        payload, _, out_tree = serialize_executable.serialize(compiled)
        skeleton = jax.tree.unflatten(out_tree, [0] * out_tree.num_leaves)
        data = pickle.dumps((payload, skeleton), protocol=4)
    except Exception:  # noqa: BLE001 - not serialisable: run it, do not keep it
        return compiled
    try:
        with tempfile.NamedTemporaryFile(dir=path.parent, delete=False, suffix=".tmp") as file:
            file.write(data)
        os.replace(file.name, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(file.name)
    return compiled
