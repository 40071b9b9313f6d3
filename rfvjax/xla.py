"""The XLA:CPU settings rfvjax's commands run with: one host device per core, and the two
settings that make code we do not own (MuJoCo MJX) give a lane the same bits in any batch.

rfvjax's own code needs neither: it adds in a fixed order (:mod:`rfvjax.ordered`) and runs a
lone lane as two, so a membership, a plant rollout or a GA step is bit-identical alone, in any
slot of any batch and on any device count under jax's defaults (under these settings it fuses
the terms of its small products, which compiles faster and gives the same bits). ``mjx.step``
is not: measured with jax/jaxlib 0.10.2 on an AVX-512 CPU (``benchmarks/RESULTS.md`` has the reproduction), a
robot's positions after a few steps differ in the last bits between a batch of 64 and one of
1,024, and between batches of 12 or 1 and one of 64, because

* XLA hands large reductions to YNNPACK, whose order of addition follows the array's shape
  (``--xla_cpu_experimental_ynn_fusion_type=`` keeps them in XLA's own loops), and
* LLVM contracts ``a * b + c`` into a fused multiply-add in some loop bodies and not in others
  (vector body against remainder, a squeezed batch of one), and a fused multiply-add rounds
  once instead of twice (``--xla_cpu_max_isa=AVX`` leaves out the FMA instructions, so every
  loop rounds the same way).

A third setting is for speed alone, and changes no bit: XLA:CPU compiles a ``while_loop`` whose
body it estimates to move fewer than ``xla_cpu_small_while_loop_byte_threshold`` bytes an
iteration (1 KiB by default) into one function, and runs any larger one kernel by kernel, each
with its own dispatch. rfvjax's solvers (the simplex pivots, the warm tracking, the walks, the
closed loops and the GA around them) are loops of a few hundred tiny kernels an iteration over
batches bigger than that, so they ran bound by that dispatch, not by arithmetic.
:data:`LOOP_OPTION` raises the threshold past any loop's size (a backend option, inside
``--xla_backend_extra_options``): the closed loops and solvers run 1.5-2x faster (on one
device the warm trajectories 1.7x, the plant's fitness 2.0x, the Khepera fitness 2.0x; sharded
over two, 1.6x and 1.1x; the GA alone is unchanged), with the same bits on every output
measured (``benchmarks/RESULTS.md``, 2026-12-24).

XLA reads ``XLA_FLAGS`` once, when jax first creates its CPU backend, so :func:`configure` must
run before any array exists; it leaves every flag a user has set alone. It is the one place that
sets ``XLA_FLAGS``: the commands, the benchmarks, the notebooks and the test suite call it. What
the settings cost (and what the fixed-order sums cost) is in ``benchmarks/RESULTS.md``.

:func:`compile_clock` sums the time jax spends compiling (tracing, lowering, XLA), for the
experiments' summaries and the first-chunk line of ``evolve``'s progress.

:func:`compile_cache` keeps compiled programs on disk (jax's persistent compilation cache), so
that running a command again, resuming it, or restarting a notebook skips XLA's compiles, which
are most of a short run's time on CPU. The commands turn it on; a library user calls it.
"""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path

__all__ = ["CACHE_ENV", "CACHE_MAX_BYTES", "DETERMINISTIC_FLAGS", "LOOP_OPTION", "cache_size", "compile_cache",
           "compile_clock", "configure", "default_cache_dir", "is_deterministic"]

DETERMINISTIC_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_max_isa=AVX")
# Every while loop compiled into one function (see the module's docstring): 1e9 bytes an
# iteration is past any loop that fits in memory.
LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold=1000000000"
_EXTRA = "--xla_backend_extra_options"


# Set when configure() added the determinism flags after jax had created its backend, where
# they do nothing.
_LATE = False


def _name(flag: str) -> str:
    return flag.split("=", 1)[0].lstrip("-")


def configure(devices: int | str | None = None, deterministic: bool = True, fast_loops: bool = True) -> str:
    """Adds rfvjax's settings to ``XLA_FLAGS`` (those the user has not set) and returns it.

    Args:
      devices: host devices to force (``--xla_force_host_platform_device_count``): a number, or
        ``"cores"`` for one per core (``os.cpu_count()``; batched runs are then sharded over the
        cores, as XLA:CPU runs one program mostly on one core); None: leave the device count
        alone.
      deterministic: add :data:`DETERMINISTIC_FLAGS`.
      fast_loops: add :data:`LOOP_OPTION` to ``--xla_backend_extra_options`` (after the
        user's own options there; a threshold of the user's is kept).
    """
    flags = os.environ.get("XLA_FLAGS", "").split()
    present = {_name(f) for f in flags}
    wanted = list(DETERMINISTIC_FLAGS) if deterministic else []
    if devices == "cores":
        devices = os.cpu_count() or 1
    elif isinstance(devices, str):
        raise ValueError(f"devices must be a number, 'cores' or None, got {devices!r}")
    if devices is not None:
        wanted.append(f"--xla_force_host_platform_device_count={int(devices)}")
    added = [f for f in wanted if _name(f) not in present]
    flags = flags + added
    if fast_loops:
        flags, option = _with_loop_option(flags)
        added += option
    if added and _backend_started():
        global _LATE
        # Only the determinism flags decide is_deterministic(); a late device count does not.
        _LATE = _LATE or any(f in DETERMINISTIC_FLAGS for f in added)
        warnings.warn(f"jax has already created its backend, so {' '.join(added)} take effect only in a new "
                      "process: call rfvjax.xla.configure() before anything touches jax arrays", stacklevel=2)
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return os.environ["XLA_FLAGS"]


def _with_loop_option(flags: list) -> tuple[list, list]:
    """``flags`` with :data:`LOOP_OPTION` in its backend options, and what was added (for the
    late-call warning). The options are one comma-separated flag: the last one XLA reads wins,
    so the option joins the user's flag rather than a second one."""
    key = LOOP_OPTION.split("=", 1)[0]
    for i, f in enumerate(flags):
        if _name(f) == _EXTRA.lstrip("-"):
            opts = [o for o in f.split("=", 1)[1].split(",") if o] if "=" in f else []
            if any(o.split("=", 1)[0] == key for o in opts):
                return flags, []
            return flags[:i] + [f"{_EXTRA}={','.join(opts + [LOOP_OPTION])}"] + flags[i + 1:], [LOOP_OPTION]
    return flags + [f"{_EXTRA}={LOOP_OPTION}"], [f"{_EXTRA}={LOOP_OPTION}"]


def _backend_started() -> bool:
    import sys

    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge  # no public query; guarded so that a jax without it still works

    return bool(getattr(xla_bridge, "backends_are_initialized", lambda: False)())


def is_deterministic() -> bool:
    """Whether ``XLA_FLAGS`` holds :data:`DETERMINISTIC_FLAGS`, and :func:`configure` did not add
    them too late (they act only if present when jax created its backend; setting
    ``os.environ`` by hand after that is not detected)."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    return not _LATE and all(f in flags for f in DETERMINISTIC_FLAGS)


_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


def compile_clock():
    """Starts summing jax's compile-time events (tracing, lowering, XLA compilation); the
    returned function stops the clock and gives the sum in seconds."""
    import jax

    total = [0.0]

    def listen(name, secs, **_):
        if name in _COMPILE_EVENTS:
            total[0] += secs

    jax.monitoring.register_event_duration_secs_listener(listen)

    def stop():
        jax.monitoring.unregister_event_duration_listener(listen)
        return total[0]

    return stop


CACHE_ENV = "RFVJAX_COMPILE_CACHE"  # a folder, or "off"
# Least recently used programs are dropped past this size.
CACHE_MAX_BYTES = 2 * 1024**3
_OFF = ("", "off", "0", "no", "false", "none")


def default_cache_dir() -> Path | None:
    """Where :func:`compile_cache` keeps programs: ``$RFVJAX_COMPILE_CACHE`` if set (None if it
    says ``off``), else ``$XDG_CACHE_HOME/rfvjax/xla``, else ``~/.cache/rfvjax/xla``."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rfvjax" / "xla"


def compile_cache(path: str | os.PathLike | None = None, max_bytes: int = CACHE_MAX_BYTES,
                  min_compile_secs: float = 1.0) -> Path | None:
    """Turns on jax's persistent compilation cache in ``path`` and returns it (None: left off).

    A program compiled once (the same computation, shapes, jax and XLA versions, devices and
    ``XLA_FLAGS``) is then loaded from disk by later processes instead of compiled again. It is
    the same machine code, so it gives the same bits (checked on a protocol's checkpoints in
    ``benchmarks/RESULTS.md``). ``path`` None means :func:`default_cache_dir`. Past
    ``max_bytes`` the least recently used programs are dropped; programs that compile in less
    than ``min_compile_secs`` are not kept (jax's default: not worth a file).

    The folder holds code that jax loads and runs, so it must be the user's own: it is created
    private (mode 700), and a folder that another user owns or that others may write to is
    refused with a warning. That is the trust model of Python's ``__pycache__``; rfvjax's data
    files (rule files, scenarios, checkpoints) never run code. A folder that cannot be created
    leaves the cache off with a warning too: nothing fails for want of a cache.
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    if not isinstance(max_bytes, int) or isinstance(max_bytes, bool) or max_bytes < 1:
        raise ValueError(f"max_bytes must be a positive int, got {max_bytes!r}")
    if not min_compile_secs >= 0:
        raise ValueError(f"min_compile_secs must be >= 0, got {min_compile_secs!r}")
    p = default_cache_dir() if path is None else Path(path).expanduser()
    if p is None:
        return None
    try:
        p.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = p.stat()
    except OSError as e:
        warnings.warn(f"compile cache left off: cannot create {p} ({e})", stacklevel=2)
        return None
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        warnings.warn(f"compile cache left off: {p} is not private to this user, and it would hold code that jax "
                      "runs (use a folder of your own, or chmod go-w it)", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_max_size", max_bytes)  # needs filelock, a dependency
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
    cc.set_cache_dir(str(p))
    cc.reset_cache()  # jax decides once per process whether it uses a cache: make it ask again
    return p


def cache_size(path: str | os.PathLike) -> int:
    """Bytes held in a compile cache folder (0 if it does not exist)."""
    p = Path(path)
    return sum(f.stat().st_size for f in p.iterdir() if f.is_file()) if p.is_dir() else 0
