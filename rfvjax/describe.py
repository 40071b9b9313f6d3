"""Reading a rule base: its rules as if-then text, and how much each rule fires along a path.

An RFV controller is readable because every rule is a point (its *site*) with a linear
consequent, and an input belongs to the rules of the Delaunay simplex around it with its
barycentric weights. This module turns that into what a reader of a fuzzy controller expects:

* :func:`rule_text`: one ``IF ... THEN ...`` block per active rule, with the input, output and
  internal-unit names of the rule file (:func:`names_of` reads them, :func:`default_names`
  makes ``x1.., y1.., h1..``);
* :func:`firing`: per-rule statistics of the memberships along a path of normalised inputs
  (the firing strengths of fuzzy libraries), and :func:`firing_table` to print them;
* :func:`plot_firing`: each rule's membership over time as a stacked area.

``rfvjax rules FILE [--trajectory SCENARIO]`` is the command-line front end. Everything here is
a pure function of a spec, a controller and (for the statistics) the inputs; only
:func:`names_of` reads a file and only :func:`plot_firing` imports matplotlib.
"""

from __future__ import annotations

import numpy as np

from rfvjax import delaunay
from rfvjax.controller import Controller, ControllerSpec

__all__ = ["FIRES", "default_names", "names_of", "rule_text", "firing", "firing_table", "plot_firing"]

# A rule "fires" at a step when its membership exceeds this. Memberships are exact zeros off the
# current simplex in exact arithmetic; the threshold keeps float rounding (1e-8 and below in
# float32) from counting as firing.
FIRES = 1e-6

_NAME_KEYS = ("input_names", "output_names", "internal_names")


def default_names(spec: ControllerSpec) -> dict:
    """``x1..``, ``y1..``, ``h1..``: the names of inputs, outputs and internal units when a rule
    file gives none (the letters of :mod:`rfvjax.controller`'s equations)."""
    return {"input_names": [f"x{i + 1}" for i in range(spec.n_inputs)],
            "output_names": [f"y{i + 1}" for i in range(spec.n_outputs)],
            "internal_names": [f"h{i + 1}" for i in range(spec.n_internal)]}


def names_of(path, spec: ControllerSpec) -> dict:
    """The names a rule file gives in its spec, each list defaulting to :func:`default_names`.

    Call it after :func:`rfvjax.rules.load` succeeded on ``path``: the file is then known to be
    valid, names included (``rules.load`` checks them but does not return them).
    """
    from rfvjax.jsonio import read_json
    from rfvjax.rules import RuleFileError

    s = read_json(path, RuleFileError)["spec"]
    return {k: list(s.get(k, v)) for k, v in default_names(spec).items()}


def _names(spec: ControllerSpec, names: dict | None) -> dict:
    """``names`` completed with the defaults, every list checked against the spec's sizes."""
    out = default_names(spec)
    for k, v in (names or {}).items():
        if k not in _NAME_KEYS:
            raise ValueError(f"unknown names key {k!r} (allowed: {', '.join(_NAME_KEYS)})")
        if len(v) != len(out[k]):
            raise ValueError(f"{k} has {len(v)} names, the spec needs {len(out[k])}")
        out[k] = [str(n) for n in v]
    return out


def _num(v: float, digits: int) -> str:
    # "+ 0.0" keeps a negative zero from printing as "-0.000".
    return f"{float(v) + 0.0:.{digits}f}"


def _is_unit(low, high) -> bool:
    return all(lo == 0.0 for lo in low) and all(hi == 1.0 for hi in high)


def rule_text(spec: ControllerSpec, ctrl: Controller, names: dict | None = None, digits: int = 3) -> str:
    """The active rules of ``ctrl`` as text: a header, then one ``IF ... THEN ...`` block per rule.

    ``R<k>`` is slot ``k`` of the controller (for a loaded rule file, ``rules[k]`` of the file).
    The ``IF`` part gives the rule's site, in normalised input coordinates; when the spec's
    bounds are not [0, 1], each coordinate is followed by its raw-unit value in parentheses.
    The ``THEN`` part gives each output (external outputs, then each internal unit's next value
    ``h'``) as its linear consequent in the normalised inputs, zero terms left out (the
    constant is always shown).

    Args:
      names: ``{"input_names": [...], "output_names": [...], "internal_names": [...]}``, any
        subset (:func:`names_of` reads a rule file's); the rest default to ``x1.., y1.., h1..``.
      digits: decimals of the coefficients; site coordinates, which lie in [0, 1], get one fewer
        (at least one).
    """
    nm = _names(spec, names)
    ins = nm["input_names"] + nm["internal_names"]
    outs = nm["output_names"] + [f"{h}'" for h in nm["internal_names"]]
    sites, coeffs = np.asarray(ctrl.sites, np.float64), np.asarray(ctrl.coeffs, np.float64)
    active, frozen = np.asarray(ctrl.active, bool), np.asarray(ctrl.frozen, bool)
    n, o = spec.n_rule_inputs, spec.n_rule_outputs
    if sites.shape != (spec.capacity, n) or coeffs.shape != (spec.capacity, o, n + 1):
        raise ValueError(f"controller shapes {sites.shape}, {coeffs.shape} do not match the spec "
                         f"({spec.capacity}, {n}), ({spec.capacity}, {o}, {n + 1})")
    # The raw value of a normalised site coordinate: inputs map from [input_low, input_high],
    # internal units from [internal_low, internal_high] (rfvjax.controller.normalize_inputs).
    low = np.array(spec.input_low + spec.internal_low, np.float64)
    high = np.array(spec.input_high + spec.internal_high, np.float64)
    raw = not _is_unit(low, high)
    sd = max(digits - 1, 1)

    idx = np.flatnonzero(active)
    what = f"outputs {', '.join(outs[:spec.n_outputs]) or 'none'}"
    if spec.n_internal:
        fed = ", ".join(outs[spec.n_outputs:])
        what += (f"; {fed} is the next value of the internal unit " if spec.n_internal == 1 else
                 f"; {fed} are the next values of the internal units ") + ", ".join(nm["internal_names"])
    lines = [
        f"{len(idx)} rule{'s' if len(idx) != 1 else ''} ({int((active & frozen).sum())} frozen) over "
        f"I = ({', '.join(ins)}); {what}.",
        "Sites are in normalised input coordinates, [0, 1] each"
        + (" (raw units in parentheses)" if raw else "") + "; the consequents act on the normalised inputs.",
        "Rule k fires with the barycentric weight of the input in the Delaunay simplex that contains it: "
        "1 at its own site, falling linearly to 0 at its neighbours' sites, the weights summing to 1 "
        "(outside the sites' convex hull, the continuous extension of rfvjax.delaunay).",
    ]
    for k in idx:
        conds = []
        for j in range(n):
            c = f"{ins[j]} is {_num(sites[k, j], sd)}"
            if raw:
                c += f" ({_num(low[j] + sites[k, j] * (high[j] - low[j]), digits)})"
            conds.append(c)
        parts = []
        for i in range(o):
            row = coeffs[k, i]
            terms = [_num(row[0], digits)]
            for j in range(n):
                a = row[j + 1]
                if a != 0.0:  # exact zeros only: a small coefficient still shows
                    terms.append(f"{'-' if a < 0 else '+'} {_num(abs(a), digits)}*{ins[j]}")
            parts.append(f"{outs[i]} = {' '.join(terms)}")
        lines.append(f"R{k}{' [frozen]' if frozen[k] else ''}  IF {' AND '.join(conds)}")
        lines.append(f"  THEN {'; '.join(parts)}")
    return "\n".join(lines)


def firing(spec: ControllerSpec, ctrl: Controller, I) -> dict:
    """Per-rule firing statistics of ``ctrl`` along a path of normalised inputs ``I`` (T, n).

    The memberships of all T steps come from one :func:`rfvjax.delaunay.membership` call on the
    whole batch; they are the weights the controller's own inference gives its rules.

    Returns a dict of NumPy arrays over the K slots (inactive slots are 0):

    * ``share`` (K,): the mean membership of each rule over the path; sums to 1 over the rules,
      since the memberships of every step do;
    * ``top`` (K,): the fraction of steps at which the rule has the largest weight (ties go to
      the lowest slot);
    * ``fires`` (K,): the fraction of steps at which its weight exceeds :data:`FIRES`;
    * ``membership`` (T, K): the memberships themselves, ``active`` and ``frozen`` (K,) bool and
      ``steps`` (T, an int).
    """
    I = np.asarray(I)
    n = spec.n_rule_inputs
    if I.ndim != 2 or I.shape[1] != n or I.shape[0] < 1:
        raise ValueError(f"I must have shape (T, {n}) with T >= 1, got {I.shape}")
    active = np.asarray(ctrl.active, bool)
    sites = np.asarray(ctrl.sites)
    mu = np.asarray(delaunay.membership(sites, active, I.astype(sites.dtype), out_of_hull=spec.out_of_hull), np.float64)
    T, K = mu.shape
    top = np.bincount(np.argmax(mu, axis=1), minlength=K) / T
    return {"share": mu.mean(0), "top": top, "fires": (mu > FIRES).mean(0), "membership": mu, "active": active,
            "frozen": np.asarray(ctrl.frozen, bool) & active, "steps": T}


def firing_table(stats: dict) -> str:
    """A Markdown table of :func:`firing`'s statistics, one row per active rule in slot order,
    then a line with the frozen rules' total share (no trailing newline)."""
    from rfvjax.experiments.common import markdown_table

    pct = lambda v: f"{100 * v:.1f}%"  # noqa: E731
    rows = [[f"R{k}", "yes" if stats["frozen"][k] else "", pct(stats["share"][k]), pct(stats["top"][k]),
             pct(stats["fires"][k])] for k in np.flatnonzero(stats["active"])]
    table = markdown_table(["rule", "frozen", "mean share of the weight", "steps with the largest weight",
                            "steps it fires"], rows)
    fr = stats["frozen"]
    return (f"{table}\nover {stats['steps']} steps; frozen rules: {int(fr.sum())}, carrying "
            f"{pct(stats['share'][fr].sum())} of the weight")


def plot_firing(stats: dict, ax=None, title: str | None = None):
    """Each active rule's membership over the path, stacked (the stack is 1 at every step);
    returns the figure. Frozen rules are hatched when some rules are not."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(9, 3.2))
    else:
        fig = ax.figure
    idx = np.flatnonzero(stats["active"])
    mu = stats["membership"][:, idx]
    t = np.arange(mu.shape[0])
    polys = ax.stackplot(t, mu.T, labels=[f"R{k}" + (" (frozen)" if stats["frozen"][k] else "") for k in idx],
                         linewidth=0)
    frozen = stats["frozen"][idx]
    if frozen.any() and not frozen.all():  # hatching tells frozen from evolved rules; all alike, it is noise
        for p, fr in zip(polys, frozen):
            if fr:
                p.set_hatch("//")
    ax.set(xlabel="control step", ylabel="membership", xlim=(0, max(len(t) - 1, 1)), ylim=(0, 1),
           title=title or "membership of each rule along the path")
    ax.legend(fontsize=7, ncol=max(1, len(idx) // 12 + 1), loc="center left", bbox_to_anchor=(1.0, 0.5))
    return fig
