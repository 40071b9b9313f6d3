"""Shared helpers for benchmark scripts: a Markdown table and an entry in RESULTS.md."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from pathlib import Path

RESULTS = Path(__file__).with_name("RESULTS.md")


def configure_xla(devices=None) -> bool:
    """``rfvjax.xla.configure()`` as the commands run it, or jax's defaults where
    ``RFVJAX_XLA_DEFAULTS`` is set (every XLA setting of rfvjax's left out); True for the
    defaults. Call it before jax starts: this module imports no jax at load."""
    from rfvjax import xla

    defaults = bool(os.environ.get("RFVJAX_XLA_DEFAULTS"))
    xla.configure(devices=devices, deterministic=not defaults, fast_loops=not defaults)
    return defaults


def table(header, rows) -> str:
    from rfvjax.experiments.common import markdown_table

    return markdown_table(header, rows)


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, seconds."""
    import statistics
    import time

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(statistics.median(ts))


def machine() -> str:
    import jax
    import mujoco

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    dev = jax.devices()[0]
    return (
        f"{cpu}, {os.cpu_count()} cores; device {dev.platform}:{dev.device_kind}; Python {platform.python_version()}, "
        f"jax {jax.__version__}, mujoco {mujoco.__version__}"
    )


def report(title: str, text: str, meta: dict | None = None, *, save: bool = True, path: Path = RESULTS) -> None:
    """Prints ``text``; with ``save`` (the scripts' default, off with --no-record) records it too."""
    print(text)
    if save:
        record(title, text, meta, path=path)


def record(title: str, text: str, meta: dict | None = None, path: Path = RESULTS) -> None:
    """Appends one dated, attributed entry; written in one call so a crash leaves no half row."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    when = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    extra = ", ".join(f"{k}={v}" for k, v in (meta or {}).items())
    entry = f"\n## {title}\n\n{when}, commit {commit or '?'}; {machine()}\n{extra}\n\n{text}\n"
    with open(path, "a") as f:
        f.write(entry)
