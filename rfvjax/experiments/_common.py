"""Helpers shared by the experiments: atomic result files, figures, compile-time accounting."""

from __future__ import annotations

import os
from pathlib import Path

from rfvjax._jsonio import atomic_write as _atomic_write  # temporary file, fsync, rename

__all__ = ["_atomic_write", "_savefig", "_compile_clock"]


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)


_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


def _compile_clock():
    """Starts summing jax's compile-time events; the returned function stops and gives the sum."""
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
