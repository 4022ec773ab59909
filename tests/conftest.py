"""Shared test set-up: float64 available everywhere so that references can be exact.

Library functions keep the dtype they are given; float32 behaviour is tested by passing
float32 arrays explicitly.
"""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    One pytest process compiles several hundred programs (the windowed observers' Jacobians
    through the ray cast are large); keeping them all alive to the end of the session ended
    in a segmentation fault inside XLA's compiler on the 2-core CI machine, late in the run.
    Tests do not share compiled programs across modules, so this costs nothing."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()
