"""Shared fixtures. Compiled functions are module-level so every test reuses one compilation."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
# The trusted reference, shared with the benchmark baseline: (mu, scipy simplex id).
from benchmarks.bench_membership import scipy_membership_and_simplex as scipy_membership  # noqa: E402,F401


@pytest.fixture
def rng():
    return np.random.default_rng(0)
