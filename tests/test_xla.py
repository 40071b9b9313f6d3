"""rfvjax.xla: the flags it adds, the user's flags it keeps, and a late call that cannot act."""

import jax.numpy as jnp
import pytest

from rfvjax import ordered, xla


def test_configure_adds_the_flags_and_keeps_the_users(monkeypatch):
    monkeypatch.setattr(xla, "_backend_started", lambda: False)  # as if jax had not started
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3 --xla_cpu_max_isa=AVX2")
    flags = xla.configure(devices=8).split()
    assert "--xla_force_host_platform_device_count=3" in flags and "--xla_cpu_max_isa=AVX2" in flags
    assert "--xla_force_host_platform_device_count=8" not in flags and "--xla_cpu_max_isa=AVX" not in flags
    assert "--xla_cpu_experimental_ynn_fusion_type=" in flags
    assert not xla.is_deterministic()  # the user's AVX2 allows FMA: not rfvjax's settings


def test_a_call_after_jax_started_warns_and_does_not_count(monkeypatch):
    jnp.zeros(1).block_until_ready()  # jax starts here, with conftest's flags, if it had not yet
    assert xla.is_deterministic() and ordered._fused(jnp)  # conftest configured before jax started
    monkeypatch.setattr(xla, "_LATE", False)
    monkeypatch.setenv("XLA_FLAGS", "")
    assert xla._backend_started()
    with pytest.warns(UserWarning, match="new process"):
        xla.configure()
    assert not xla.is_deterministic()
    # So products are formed whole: fused multiply-adds may be on.
    assert not ordered._fused(jnp)


def test_a_late_device_count_alone_keeps_the_flags_effective(monkeypatch):
    jnp.zeros(1).block_until_ready()
    monkeypatch.setattr(xla, "_LATE", False)
    monkeypatch.setenv("XLA_FLAGS", " ".join(xla.DETERMINISTIC_FLAGS))  # present since the start, as in conftest
    with pytest.warns(UserWarning, match="device_count=5"):
        xla.configure(devices=5)
    assert xla.is_deterministic()


def test_the_cache_folder_comes_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(xla.CACHE_ENV, str(tmp_path / "c"))
    assert xla.default_cache_dir() == tmp_path / "c"
    for off in ("off", "OFF", "0", "", " none "):
        monkeypatch.setenv(xla.CACHE_ENV, off)
        assert xla.default_cache_dir() is None
        assert xla.compile_cache() is None  # off: jax's settings untouched
    monkeypatch.delenv(xla.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert xla.default_cache_dir() == tmp_path / "x" / "rfvjax" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert xla.default_cache_dir() == xla.Path.home() / ".cache" / "rfvjax" / "xla"


def test_the_cache_refuses_a_folder_others_may_write_and_one_it_cannot_make(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o777)
    shared.chmod(0o777)
    with pytest.warns(UserWarning, match="not private"):
        assert xla.compile_cache(shared) is None
    (tmp_path / "file").write_text("")
    with pytest.warns(UserWarning, match="cannot create"):
        assert xla.compile_cache(tmp_path / "file" / "cache") is None
    with pytest.raises(ValueError, match="max_bytes"):
        xla.compile_cache(tmp_path / "c", max_bytes=0)
    with pytest.raises(ValueError, match="min_compile_secs"):
        xla.compile_cache(tmp_path / "c", min_compile_secs=float("nan"))
    assert not (tmp_path / "c").exists()


# A membership solve compiled in one process and loaded from the cache in the next: prints how
# many programs came from the cache, then the memberships' bytes.
_CACHED_MEMBERSHIP = r"""
import sys
import numpy as np
from rfvjax import xla
xla.configure()
import jax
hits = []
jax.monitoring.register_event_listener(lambda name, **_: hits.append(name == "/jax/compilation_cache/cache_hits"))
assert xla.compile_cache(sys.argv[1], min_compile_secs=0) is not None
from rfvjax import delaunay
rng = np.random.default_rng(0)
sites, x = rng.random((12, 3), dtype=np.float32), rng.random((50, 3), dtype=np.float32)
mu = delaunay.membership(sites, np.arange(12) < 10, x)
print(sum(hits), np.asarray(mu).tobytes().hex())
"""


def test_a_program_from_the_cache_gives_the_same_bits(tmp_path):
    import subprocess
    import sys

    def run():
        r = subprocess.run([sys.executable, "-c", _CACHED_MEMBERSHIP, str(tmp_path / "cache")], capture_output=True,
                           text=True, timeout=600, check=False)
        assert r.returncode == 0, r.stderr[-3000:]
        hits, mu = r.stdout.split()
        return int(hits), mu

    hits1, mu1 = run()
    assert hits1 == 0 and xla.cache_size(tmp_path / "cache") > 0
    assert (tmp_path / "cache").stat().st_mode & 0o777 == 0o700
    hits2, mu2 = run()
    assert hits2 > 0 and mu2 == mu1
