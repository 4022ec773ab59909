"""Shared test set-up: float64 available everywhere so that references can be exact, and one
compilation cache for the whole test run.

Library functions keep the dtype they are given; float32 behaviour is tested by passing
float32 arrays explicitly.

Compiling dominates the suite's time (a simulation's observer is an XLA program of 5-50 s on
the 2-core machine), and many tests of different modules compile the same programs. So a run
keeps JAX's persistent compilation cache in one folder that its pytest-xdist workers, its
modules (after `jax.clear_caches()` below) and the `jaxscan` subprocesses it starts all
share. The folder is new for every run (it starts cold, as on a clean machine) and is removed
at the end; `JAXSCAN_TEST_COMPILATION_CACHE=DIR` keeps one across runs, `=off` turns it off.
Each module runs whole on one worker, the slowest first (`pytest_collection_modifyitems`
below), so that its tests' shared programs are compiled once, in one process.
The suite compiles with XLA:CPU's elemental emitters, as `import jaxscan` sets for every
user (`jaxscan._compiler`), which halves most compiles.
"""

import os
import shutil
import tempfile

import jax
import numpy as np
import pytest

# `import jaxscan` sets its compiler flag (`jaxscan._compiler.configure`); imported here,
# before the workers start, so that they and the `jaxscan` subprocesses inherit it.
import jaxscan  # noqa: F401

_CACHE_VARIABLE = "JAXSCAN_TEST_COMPILATION_CACHE"
# Set before pytest-xdist starts its workers, so that they inherit the controller's folder;
# `_OWNED` marks the process that made it (and removes it).
_OWNED = _CACHE_VARIABLE not in os.environ
if _OWNED:
    os.environ[_CACHE_VARIABLE] = tempfile.mkdtemp(prefix="jaxscan-test-cache-")
_CACHE_DIR = os.environ[_CACHE_VARIABLE]
if _CACHE_DIR != "off":
    jax.config.update("jax_compilation_cache_dir", _CACHE_DIR)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    # Subprocesses (the CLI tests) read JAX's configuration from the environment.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE_DIR
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
else:
    # The `jaxscan` commands' own cache (`jaxscan._cache`) off too: no user folder written.
    os.environ["JAXSCAN_COMPILATION_CACHE"] = "off"

jax.config.update("jax_enable_x64", True)


def pytest_unconfigure(config):
    if _OWNED and _CACHE_DIR != "off" and not hasattr(config, "workerinput"):
        shutil.rmtree(_CACHE_DIR, ignore_errors=True)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compiled programs after each test module.

    One pytest process compiles several hundred programs (the windowed observers' Jacobians
    through the ray cast are large); keeping them all alive to the end of the session ended
    in a segmentation fault inside XLA's compiler on the 2-core CI machine, late in the run.
    A later module that needs one of them again reads it from the run's compilation cache."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()


_COSTS = os.path.join(
    os.path.dirname(__file__), "..", "benchmarks", "results", "test_compiles.json"
)


def _module_costs() -> dict[str, float]:
    """Each test module's measured seconds (its tests' wall times summed), from the last
    `benchmarks/bench_test_compiles.py` run; empty when the file is missing or unreadable."""
    import json

    try:
        with open(_COSTS) as file:
            tests = json.load(file)["tests"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    costs: dict[str, float] = {}
    for test in tests:
        module = str(test.get("test", "")).split("::")[0]
        costs[module] = costs.get(module, 0.0) + float(test.get("wall_s") or 0.0)
    return costs


def pytest_collection_modifyitems(session, config, items):
    """The slowest modules first, each module's tests in their order.

    The suite runs whole modules on one worker each (`--dist loadscope` in pyproject.toml),
    so that the tests of a module that share a compiled program compile it once, in one
    process; handing the longest modules out first lets the workers finish together.
    """
    costs = _module_costs()
    if not costs:
        return

    def module_cost(item) -> float:
        path = os.path.relpath(str(item.path), os.path.join(os.path.dirname(__file__), ".."))
        return costs.get(path.replace(os.sep, "/"), 0.0)

    items.sort(key=lambda item: -module_cost(item))  # stable: a module's order is kept
