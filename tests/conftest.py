"""Shared fixtures. Compiled functions are module-level so every test reuses one compilation."""

import os

from rfvjax import xla  # noqa: E402  (imports jax, but creates no backend yet)

xla.configure(devices=2)  # two host devices for the sharding tests, MJX batch-invariant

import numpy as np  # noqa: E402
import pytest  # noqa: E402
# The trusted reference, shared with the benchmark baseline: (mu, scipy simplex id).
from benchmarks.bench_membership import scipy_membership_and_simplex as scipy_membership  # noqa: E402,F401


@pytest.fixture
def rng():
    return np.random.default_rng(0)
