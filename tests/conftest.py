"""Shared fixtures. Compiled functions are module-level so every test reuses one compilation."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial import Delaunay  # noqa: E402


def scipy_membership(sites: np.ndarray, x: np.ndarray):
    """Trusted reference: barycentric coordinates in scipy's Delaunay simplex; (mu, simplex id)."""
    K, n = sites.shape
    tri = Delaunay(sites)
    s = tri.find_simplex(x)
    T = tri.transform[s]
    b = np.einsum("qij,qj->qi", T[:, :n, :], x - T[:, n, :])
    mu = np.zeros((len(x), K))
    np.put_along_axis(mu, tri.simplices[s], np.c_[b, 1.0 - b.sum(1)], 1)
    mu[s < 0] = np.nan
    return mu, s


@pytest.fixture
def rng():
    return np.random.default_rng(0)
