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
