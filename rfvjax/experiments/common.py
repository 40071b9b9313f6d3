"""What the experiments share: result files, figures, compile-time accounting, statistics over
runs, the GA settings their summaries record, Markdown tables and the machine they ran on."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np

from rfvjax.jsonio import atomic_write  # temporary file, fsync, rename
from rfvjax.xla import compile_clock

__all__ = ["atomic_write", "compile_clock", "elapsed", "ga_settings", "machine", "markdown_table", "savefig",
           "stats", "versions"]


def savefig(fig, path: Path) -> None:
    """Writes ``fig`` as a PNG atomically (temporary file, then rename) and closes it."""
    import matplotlib.pyplot as plt

    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)


def elapsed(checkpoint: Path, measured: float) -> float:
    """A GA run's wall seconds over all its sessions, as its checkpoint recorded them; the
    ``measured`` seconds of this session where the file does not say (written by an older
    rfvjax): a resumed run reports its whole cost, not the last session's."""
    from rfvjax.evolution.checkpoint import read_meta

    total = read_meta(checkpoint).get("elapsed_s") if Path(checkpoint).exists() else None
    return measured if total is None else float(total)


def stats(x, *, maximize: bool) -> dict:
    """Mean, median, best, worst, variance and standard deviation of one value per run (float64).

    ``maximize`` says which end is best: True for a fitness (the Khepera task), False for an
    error (the plant's RMS).
    """
    x = np.asarray(x, np.float64)
    best, worst = (x.max(), x.min()) if maximize else (x.min(), x.max())
    return {"mean": float(x.mean()), "median": float(np.median(x)), "best": float(best), "worst": float(worst),
            "var": float(x.var()), "std": float(x.std())}


def compare(a, b, *, n_boot: int = 10_000, seed: int = 0) -> dict:
    """Is ``b`` (one value per run) above ``a``, and steadier? For small numbers of runs (the
    paper's ten): a two-sided Mann-Whitney U test (``p_mann_whitney``; ``p_b_greater``, the
    one-sided p for "b above a") and bootstrap 95% percentile intervals (runs resampled with
    replacement, ``n_boot`` times, from a fixed ``seed``, so a summary is reproducible) of each
    mean, of the difference of means b - a and of the difference of standard deviations.
    """
    from scipy import stats as sps

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 1 or b.ndim != 1 or len(a) < 2 or len(b) < 2:
        raise ValueError(f"compare needs two 1-D samples of >= 2 runs, got shapes {a.shape} and {b.shape}")
    rng = np.random.default_rng(seed)
    ra, rb = (x[rng.integers(0, len(x), (n_boot, len(x)))] for x in (a, b))
    ci = lambda v: [float(q) for q in np.percentile(v, [2.5, 97.5])]  # noqa: E731
    return {"n": [len(a), len(b)],
            "p_mann_whitney": float(sps.mannwhitneyu(b, a, alternative="two-sided").pvalue),
            "p_b_greater": float(sps.mannwhitneyu(b, a, alternative="greater").pvalue),
            "mean_a_ci95": ci(ra.mean(1)), "mean_b_ci95": ci(rb.mean(1)),
            "mean_diff": float(b.mean() - a.mean()), "mean_diff_ci95": ci(rb.mean(1) - ra.mean(1)),
            "std_diff": float(b.std() - a.std()), "std_diff_ci95": ci(rb.std(1) - ra.std(1)),
            "bootstrap": {"n_boot": n_boot, "seed": seed}}


def ga_settings(config, params=None) -> dict:
    """The GA's rates (``params``, default :func:`rfvjax.evolution.default_params`) and the
    selection settings of ``config`` (a :class:`~rfvjax.evolution.GAConfig`), as a summary
    records them. Rates are written at their own precision (0.8, not float32's 0.800000011920929)."""
    from rfvjax.evolution import default_params

    params = default_params() if params is None else params
    short = lambda v: float(np.format_float_positional(np.asarray(v)[()]))  # noqa: E731
    rates = {k: short(getattr(params, k)) for k in params._fields if k.startswith("p_")}
    # The mutation scales are ours (the paper gives none): a tuned row differs from the faithful
    # one there, so a summary records them.
    scales = {k: short(getattr(params.ops, k)) for k in params.ops._fields}
    # The out-of-hull rule changes what every controller computes, so a summary names it.
    return {**rates, **scales, "tournament_size": config.tournament_size, "elites": config.elites,
            "out_of_hull": config.spec.out_of_hull}


def markdown_table(header, rows, *, tight_blanks: bool = False) -> str:
    """A Markdown table (no trailing newline): the header, its rule, one line per row.

    ``tight_blanks`` writes an empty cell as ``| |`` instead of ``|  |``.
    """

    def line(cells):
        return "|" + "|".join(" " if tight_blanks and str(c) == "" else f" {c} " for c in cells) + "|"

    return "\n".join([line(header), "|" + "---|" * len(header)] + [line(r) for r in rows])


def machine() -> dict:
    """The platform, core count and jax devices, for a summary."""
    import jax

    return {"platform": platform.platform(), "cpus": os.cpu_count(), "devices": [str(d) for d in jax.devices()]}


def versions(*packages: str) -> dict:
    """Installed versions of ``packages``, for a summary."""
    import importlib.metadata as md

    return {p: md.version(p) for p in packages}
