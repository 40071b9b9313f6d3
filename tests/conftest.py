"""Shared fixtures. Compiled functions are module-level so every test reuses one compilation."""

import functools
import os

from rfvjax import xla  # noqa: E402  (imports jax, but creates no backend yet)

xla.configure(devices=2)  # two host devices for the sharding tests, MJX batch-invariant
# The commands keep compiled programs in ~/.cache by default; the suite's own calls of them (and
# the processes it starts, which inherit this) compile afresh and write nothing there. The cache's
# tests pass folders of their own.
os.environ[xla.CACHE_ENV] = "off"

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
# The trusted reference, shared with the benchmark baseline: (mu, scipy simplex id).
from rfvjax.testing import scipy_membership_and_simplex as scipy_membership  # noqa: E402,F401


def _mapped_regions():
    """(memory maps of this process, the kernel's limit), or None where /proc does not say."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            limit = int(f.read())
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f), limit
    except (OSError, ValueError):
        return None


@pytest.fixture(autouse=True)
def _release_compiled_code_near_the_map_limit():
    """Frees jax's compiled executables when this worker nears the kernel's memory-map limit.

    XLA:CPU keeps every compiled executable's code in memory maps of its own (~900 for one
    membership compile, measured), and a test worker compiles hundreds of programs. Linux caps a
    process at vm.max_map_count maps (65,530 by default); past it, the next compile's mmap fails
    and XLA segfaults inside ``backend_compile_and_load``, which is how the full suite crashed a
    worker in CI (reproduced by filling the maps by hand). Clearing jax's caches unmaps the
    code; only tests after it recompile, and no number changes.
    """
    yield
    maps = _mapped_regions()
    if maps is not None and maps[0] > maps[1] // 2:
        jax.clear_caches()


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def assert_same_bits(a, b):
    """Two pytrees (GA states, history dicts) with the same structure and every leaf equal, bit for bit."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def assert_batch_invariant(f, pop, sizes=(1, 3, 16)):
    """``f`` (population -> one value per individual) gives every individual the same bits when
    the population is permuted and when it is evaluated in sub-batches of each size; returns
    ``f(pop)``."""
    full = np.asarray(f(pop))
    n = len(full)
    take = lambda idx: jax.tree.map(lambda a: a[idx], pop)  # noqa: E731
    perm = np.random.default_rng(1).permutation(n)
    np.testing.assert_array_equal(np.asarray(f(take(perm))), full[perm])
    for b in sizes:
        got = np.concatenate([np.asarray(f(take(slice(i, i + b)))) for i in range(0, n - n % b, b)])
        np.testing.assert_array_equal(got, full[:len(got)], err_msg=f"sub-batches of {b}")
    return full


@functools.cache
def _khepera_family():
    from rfvjax.tasks.khepera import scenario as S

    return tuple(S.family())


def khepera_family(names=None):
    """The eight Khepera scenarios (or those named), built once per process: each build runs the
    geodesic Dijkstra of every scenario, seconds that every test module would pay again at
    collection."""
    fam = _khepera_family()
    if names is None:
        return list(fam)
    by_name = {sc.name: sc for sc in fam}
    return [by_name[n] for n in names]
