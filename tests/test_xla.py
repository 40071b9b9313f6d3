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
