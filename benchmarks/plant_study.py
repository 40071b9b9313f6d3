"""Plant control beyond the paper (issue 14): fine-tuning of sites, a tuned GA, more training
references, and the reference construction, side by side on one protocol.

Every row is ``rfvjax.experiments.plant.run`` with the same seed, runs and generations (reduced
by default: 10 x 300, so that the whole study fits in well under an hour on 2 cores; the
paper's is 50 x 1200), its results folder under ``--out``. Rows:

* ``faithful``: the paper's GA with our mutation scales (0.1 sites, 0.2 coefficients);
* ``tuned``: the same GA with the mutation scales divided by 4 (a *tuned* row: the paper gives
  no scales, and smaller steps are what a stalled search asks for);
* ``shrink``: the faithful GA with both mutation scales shrinking geometrically to a tenth by
  the last generation (:class:`rfvjax.evolution.MutationSchedule`; a *tuned* row);
* ``ft``: + Lamarckian Adam on the consequents (every 100 generations, top 5, 20 steps);
* ``ft-sites``: the same, moving the sites too;
* ``ft-sites-end``: sites and consequents fine-tuned once, after the last generation
  (top 5, 200 steps): when to apply it;
* ``ft-sites-refs``: ``ft-sites`` trained on the paper's reference plus 4 others;
* ``construction``: no GA; 40 rules built from the ideal trajectory, then refined by Adam
  (:func:`rfvjax.experiments.plant.reference_construction`).

Prints Table 1 with the held-out figures and wall times and, unless --no-record, appends it to
benchmarks/RESULTS.md. Rows run one after another: never beside another job when timed.
"""

from __future__ import annotations

try:  # run as a module or as a script from benchmarks/ (neither imports jax: no backend yet)
    from benchmarks._record import configure_xla, report
except ImportError:  # pragma: no cover
    from _record import configure_xla, report

configure_xla(devices="cores")  # RFVJAX_XLA_DEFAULTS=1: jax's defaults

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


ROWS = ("faithful", "tuned", "shrink", "ft", "ft-sites", "ft-sites-end", "ft-sites-refs", "construction")


def _row_settings(name: str, generations: int) -> dict:
    import jax.numpy as jnp

    from rfvjax.evolution import FinetuneConfig, MutationSchedule, default_params

    if name == "faithful":
        return {}
    if name == "tuned":
        p = default_params()
        ops = p.ops._replace(sigma_site=jnp.float32(0.025), sigma_coeff=jnp.float32(0.05))
        return {"params": p._replace(ops=ops), "label": "tuned GA (mutation scales 0.025 / 0.05)"}
    if name == "shrink":
        return {"schedule": MutationSchedule(final=0.1)}
    if name == "ft":
        return {"finetune": FinetuneConfig()}
    if name == "ft-sites":
        return {"finetune": FinetuneConfig(sites=True)}
    if name == "ft-sites-end":
        return {"finetune": FinetuneConfig(sites=True, every=generations, steps=200),
                "label": "rfvjax GA + fine-tuning (sites), at the end only"}
    if name == "ft-sites-refs":
        return {"finetune": FinetuneConfig(sites=True), "train_references": 4}
    raise ValueError(name)


def construction_row(n_rules: int = 40) -> list:
    from rfvjax.experiments.plant import reference_construction

    r = reference_construction(n_rules)
    print(f"reference construction: one-step {r['one_step_rms']:.4f}, least squares {r['rms_lstsq']:.4f} "
          f"(held-out {r['rms_lstsq_held_out']:.4f}), refined {r['rms']:.4f} (held-out {r['rms_held_out']:.4f})")
    return [f"reference construction ({n_rules} rules: corners + k-means, least squares, then "
            f"{r['refine_steps']} Adam steps on sites and consequents); least squares alone "
            f"{r['rms_lstsq']:.4f}", "1 x 0", "", "", f"{r['rms']:.4f}", "", f"{r['rms_held_out']:.4f}", "",
            f"{r['wall_time_s'] / 60:.1f}"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--generations", type=int, default=300)
    ap.add_argument("--out", default="results/plant_study")
    ap.add_argument("--reuse", action="store_true",
                    help="take a row whose folder already holds a finished summary.json from it (same protocol)")
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args(argv)

    from rfvjax.experiments import plant

    summaries, extra = [], []
    t0 = time.perf_counter()
    for name in a.rows:
        if name == "construction":
            extra.append(construction_row())
            continue
        folder = Path(a.out) / name
        done = folder / "summary.json"
        if a.reuse and done.exists():
            s = json.loads(done.read_text())
            if (s["protocol"]["runs"], s["protocol"]["generations"]) != (a.runs, a.generations):
                raise SystemExit(f"{done}: another protocol ({s['protocol']['runs']} x {s['protocol']['generations']})")
            print(f"{name}: reusing {done}")
            summaries.append(s)
            continue
        summaries.append(plant.run(folder, runs=a.runs, generations=a.generations, progress=False,
                                   **_row_settings(name, a.generations)))
    text = plant.table1(summaries, benchmark=True)
    if extra:
        from rfvjax.experiments.common import markdown_table

        text += "\n" + "\n".join(markdown_table([""] * 9, extra).splitlines()[2:])
    report(f"Plant study (issue 14): {a.runs} runs x {a.generations} generations", text,
           {"rows": " ".join(a.rows), "total_min": f"{(time.perf_counter() - t0) / 60:.1f}",
            "command": "python -m benchmarks.plant_study " + " ".join(argv or [])}, save=not a.no_record)


if __name__ == "__main__":
    main()
