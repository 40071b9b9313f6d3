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


def test_the_loop_option_joins_the_users_backend_options_and_keeps_their_threshold(monkeypatch):
    monkeypatch.setattr(xla, "_backend_started", lambda: False)
    opt = "--xla_backend_extra_options="
    key = xla.LOOP_OPTION.split("=")[0]

    def extra(flags):  # the backend options flag(s) that configure leaves
        return [f for f in flags.split() if f.startswith(opt)]

    for user, want in (("", [opt + xla.LOOP_OPTION]),
                       (opt, [opt + xla.LOOP_OPTION]),
                       (opt + "a=1,b=2", [opt + "a=1,b=2," + xla.LOOP_OPTION]),
                       (opt + f"a=1,{key}=7", [opt + f"a=1,{key}=7"])):  # the user's threshold wins
        monkeypatch.setenv("XLA_FLAGS", user)
        once = xla.configure()
        assert extra(once) == want, (user, once)
        assert xla.configure() == once  # a second call changes nothing
    monkeypatch.setenv("XLA_FLAGS", "")
    assert extra(xla.configure(fast_loops=False)) == []


def test_the_loop_option_reaches_xla():
    """Under conftest's configure() a while loop whose body moves ~8 KB an iteration (past XLA's
    1 KiB default) is compiled into one function, which XLA marks as a small call."""
    import jax

    def loop(x):
        return jax.lax.while_loop(lambda c: c[1] < 10, lambda c: (jnp.sin(c[0]) + jnp.cumsum(c[0]), c[1] + 1),
                                  (x, 0))[0]

    assert "xla_cpu_small_call" in jax.jit(loop).lower(jnp.ones(1000)).compile().as_text()


# A warm trajectory batch, a cold membership batch and a plant fitness, in a fresh process with
# or without the loop option: prints their bytes.
_LOOP_BITS = r"""
import sys
import numpy as np
from rfvjax import xla
xla.configure(fast_loops=sys.argv[1] == "1")
import jax, jax.numpy as jnp
from rfvjax import delaunay
from rfvjax.controller import Controller
from rfvjax.tasks import plant
rng = np.random.default_rng(0)
sites = rng.random((3, 12, 3), dtype=np.float32)
xs = (rng.dirichlet(np.ones(12), (3, 40)) @ sites[0]).astype(np.float32)
act = np.arange(12) < 11
mu_w, _ = jax.vmap(lambda s, x: delaunay.membership_trajectory(s, act, x))(sites, xs)
mu_c = delaunay.membership(sites[0], act, rng.random((64, 3), dtype=np.float32))
spec = plant.make_spec(capacity=12)
pop = Controller(jnp.asarray(sites), jnp.asarray(rng.normal(0, 0.5, (3, 12, 2, 4)), jnp.float32),
                 jnp.asarray(np.broadcast_to(act, (3, 12))), jnp.zeros((3, 12), bool))
fit = jax.jit(plant.paper_fitness(spec))(pop)
print(";".join(np.asarray(a).tobytes().hex() for a in (mu_w, mu_c, fit)))
"""


def _python(code: str, *args: str) -> str:
    """The standard output of ``code`` run in a fresh Python process (its own XLA flags)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=600, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


@pytest.mark.slow
def test_the_loop_option_changes_no_bit():
    def run(fast):
        return _python(_LOOP_BITS, fast).split()[-1].split(";")

    slow, fast = run("0"), run("1")
    assert len(slow) == 3 and all(len(a) > 0 for a in slow)
    assert fast == slow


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
    def run():
        hits, mu = _python(_CACHED_MEMBERSHIP, str(tmp_path / "cache")).split()
        return int(hits), mu

    hits1, mu1 = run()
    assert hits1 == 0 and xla.cache_size(tmp_path / "cache") > 0
    assert (tmp_path / "cache").stat().st_mode & 0o777 == 0o700
    hits2, mu2 = run()
    assert hits2 > 0 and mu2 == mu1
