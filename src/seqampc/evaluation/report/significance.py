"""The report's "Seq-AMPC vs AMPC: differences with 95% intervals" section (issue #15): per system, plant and
metric the difference of the policies' seed means with a two-level bootstrap interval over seeds and test points
(:func:`seqampc.evaluation.stats.bootstrap_difference`), the paper's difference
(:data:`~seqampc.evaluation.report.paper.PAPER_COMPARISONS`) and one sentence per system on whether the paper's
ordering holds.

Part of :mod:`seqampc.evaluation.report` (which re-exports :data:`SIG_METRICS`, :data:`SIG_BOOTSTRAP` and
:func:`ordering_sentence`).
"""

from __future__ import annotations

import math

import numpy as np

from seqampc.evaluation.report.cells import fraction_label, src, sys_name, table
from seqampc.evaluation.report.entries import (DASH, SYSTEM_ORDER, EvalEntry, aggregate, field_of, finite, order)
from seqampc.evaluation.report.paper import PAPER_COMPARISONS, is_paper_system
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["SIG_BOOTSTRAP", "SIG_METRICS", "ordering", "ordering_sentence", "significance_section"]

SIG_METRICS = (  # (block, metrics key, outcomes.npz name, label, digits, 0/1 outcomes)
    ("open_loop", "feasible_pct", "feasible", "Feas. test state [%]", 1, True),
    ("open_loop", "successor_feasible_pct", "successor_feasible", "Feas. successor [%]", 1, True),
    ("closed_loop", "naive_safe_pct", "naive_safe", "Naive safe [%]", 1, True),
    ("closed_loop", "wrapped_safe_pct", "wrapped_safe", "Wrapped safe [%]", 1, True),
    ("closed_loop", "intervention_rollouts_pct", "intervention_rollouts", "Interv. rollouts [%]", 1, True),
    ("closed_loop", "intervention_steps_pct", "intervention_steps", "Interv. steps [%]", 1, False),
    ("closed_loop", "target_reached_pct", "target_reached", "Target reached, wrapped [%]", 1, True),
    ("closed_loop", "cost_ratio", "cost_ratio", "Cost ratio (mean)", 2, False),
)
"""The compared metrics; the closed-loop ones also for ``closed_loop_disturbed``. 0/1 outcomes (a percentage of
points) are rebuilt from ``metrics.json``'s percentage and ``n`` when ``outcomes.npz`` is absent; the per-rollout
share of intervention steps and the cost ratio need ``outcomes.npz``."""

SIG_BOOTSTRAP = {"n_boot": 2000, "seed": 0}
"""Replicates and seed of :func:`seqampc.evaluation.stats.bootstrap_difference` in the report."""


def entry_outcomes(e: EvalEntry, block: str, key: str, name: str, binary: bool):
    """``(per-point outcomes of e, where from)``: ``outcomes.npz``'s ``<block>__<name>``, else for 0/1 outcomes
    the percentage and ``n`` in ``metrics.json``; ``(None, None)`` when neither has them."""
    path = e.dir / "outcomes.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                if f"{block}__{name}" in z.files:
                    return np.asarray(z[f"{block}__{name}"]), "outcomes.npz"
        except (OSError, ValueError):
            pass  # an unreadable file: fall back to the counts below
    sec = e.record.block(block)
    m = None if sec is None else getattr(sec, key)
    if binary and m is not None and finite(m.value) and sec.n is not None:
        from seqampc.evaluation.stats import binary_outcomes

        return binary_outcomes(m.value, sec.n), "counts"
    return None, None


def ordering(paper_diff: float | None, res: dict | None) -> str | None:
    """``holds`` / ``reversed`` / ``not resolved`` / ``not judged`` (fewer than 2 seeds) / ``tie`` (the paper's
    numbers are equal); None without a paper difference."""
    if paper_diff is None:
        return None
    if res is None or min(res["n_seeds"]) < 2:
        return "not judged"
    if paper_diff == 0:
        return "tie"
    lo, hi = res["ci95"]
    if not (lo > 0 or hi < 0):
        return "not resolved"
    return "holds" if (lo > 0) == (paper_diff > 0) else "reversed"


ORDER_WORDS = {"holds": "holds", "reversed": "is reversed", "not resolved": "is not resolved (the interval "
               "contains 0)", "not judged": "cannot be judged (fewer than 2 seeds of a policy)",
               "tie": "is a tie in the paper"}


def ordering_sentence(system: str, verdicts: list[tuple[str, str]]) -> str:
    """One plain sentence on the paper's orderings of ``system`` from ``[(metric label, verdict)]``
    (:func:`_ordering`'s words), e.g. "Quadcopter: the paper's ordering holds for Naive safe; is reversed for
    Feas. successor."."""
    parts = []
    for word in ("holds", "reversed", "not resolved", "not judged", "tie"):
        labels = [lab for lab, v in verdicts if v == word]
        if labels:
            parts.append(f"{ORDER_WORDS[word]} for {', '.join(labels)}")
    if not parts:
        return f"{sys_name(system)}: the paper publishes no Seq-AMPC vs AMPC comparison of these metrics."
    return f"{sys_name(system)}: the paper's ordering (sign of Seq-AMPC − AMPC) {'; '.join(parts)}."


def sig_row(s: str, plant: str, spec, mlp: list, rnn: list, paper: dict | None):
    """One table row of the comparison and its verdict (None without a paper number)."""
    from seqampc.evaluation.stats import bootstrap_difference

    block, key, name, label, digits, binary = spec
    got = [[entry_outcomes(e, block, key, name, binary) for e in es] for es in (mlp, rnn)]
    sources = {w for g in got for _o, w in g}
    f = f"{{:.{digits}f}}"
    pdiff = None if paper is None else paper["rnn"] - paper["mlp"]
    pcell = DASH if paper is None else f"{f.format(paper['mlp'])} / {f.format(paper['rnn'])} ({pdiff:+.{digits}f})"
    ptex = DASH if paper is None else paper["tex"]
    row = [sys_name(s), plant, label]
    if None in sources:  # the seed means from metrics.json, no interval
        get = (field_of(lambda e: e.record.measure(block, "cost_ratio"), "mean") if key == "cost_ratio"
               else lambda e: e.record.measure(block, key))
        means = [aggregate(es, get) for es in (mlp, rnn)]
        cells = [DASH if not m.values else f"{f.format(np.mean(m.values))} ({len(m.values)} seeds)" for m in means]
        return row + cells + ["no interval: needs outcomes.npz (re-run `seqampc evaluate`)", pcell, ptex,
                              DASH if paper is None else "not judged", src(mlp + rnn)], ordering(pdiff, None)
    scale = 1.0 if key == "cost_ratio" else 100.0
    res = bootstrap_difference([o for o, _ in got[0]], [o for o, _ in got[1]], scale=scale, **SIG_BOOTSTRAP)
    cells = [f"{f.format(res[x])} ({k} seed{'s' if k != 1 else ''})" if finite(res[x]) else DASH
             for x, k in (("a", res["n_seeds"][0]), ("b", res["n_seeds"][1]))]
    if not finite(res["diff"]):
        diff = DASH
    elif min(res["n_seeds"]) < 2:
        few = ", ".join(f"{POLICY_LABELS[p]} {k}" for p, k in zip(("mlp", "rnn"), res["n_seeds"]) if k < 2)
        diff = f"{res['diff']:+.{digits}f}, no interval: seeds {few} (an interval over seeds needs ≥ 2)"
    else:
        lo, hi = res["ci95"]
        diff = f"{res['diff']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"
    verdict = ordering(pdiff, res)
    how = "outcomes.npz" if sources == {"outcomes.npz"} else "counts" if sources == {"counts"} else "both"
    return row + cells + [diff, pcell, ptex, verdict or DASH, f"{how}; {src(mlp + rnn)}"], verdict


SIG_TEXT = (
    "Per system, plant and metric: the seed means of AMPC and Seq-AMPC (full training data, the paper's method), "
    "their difference Seq-AMPC − AMPC and its 95 % interval from a two-level bootstrap over training seeds and "
    "test points / rollouts (`seqampc.evaluation.stats.bootstrap_difference`, {n_boot} replicates, seed {seed}: "
    "each replicate redraws each policy's seeds with replacement, then each drawn seed's per-point outcomes with "
    "replacement; the policies independently). Per-point outcomes come from each evaluation's `outcomes.npz` or, "
    "for a percentage of points (0/1 outcomes), from the percentage and *n* in its `metrics.json` (*from*: "
    "`counts`; the same resampling distribution); the per-rollout share of intervention steps and the cost ratio "
    "need `outcomes.npz` (written by `seqampc evaluate` since it stores per-point outcomes). With 2-3 seeds the "
    "seed level has few distinct draws and underestimates the between-seed spread by about (k − 1) / k: read the "
    "intervals as approximate. *paper*: AMPC / Seq-AMPC (difference) in the paper's tables, *tex*: the LaTeX line "
    "(`report.PAPER_COMPARISONS`). *ordering*: the paper's sign of the difference *holds* (our interval excludes "
    "0 on the paper's side), is *reversed* (excludes 0 on the other side) or is *not resolved* (contains 0).")


def significance_section(groups) -> list[str]:
    """The report's "Seq-AMPC vs AMPC: differences with 95% intervals" section: per system (with both policies
    at a training fraction) and plant a row per :data:`SIG_METRICS` metric, then one sentence per system on the
    paper's orderings (:func:`ordering_sentence`). No section without such a pair."""
    rows, sentences = [], []
    for s in order({s for (s, _p, _f) in groups}, SYSTEM_ORDER):
        for f in sorted({f for (s2, p, f) in groups if s2 == s and p == "mlp" and (s, "rnn", f) in groups},
                        reverse=True):
            mlp, rnn = groups[(s, "mlp", f)], groups[(s, "rnn", f)]
            full = math.isclose(f, 1.0)
            verdicts = []
            for block, plant in (("open_loop", "open loop"), ("closed_loop", "nominal"),
                                 ("closed_loop_disturbed", "disturbed")):
                if not all(e.record.block(block) is not None for e in mlp + rnn):
                    continue  # a plant not evaluated for every seed of both policies
                for spec in SIG_METRICS:
                    if spec[0] != ("open_loop" if block == "open_loop" else "closed_loop"):
                        continue
                    spec = (block, *spec[1:])
                    paper = PAPER_COMPARISONS["rows"].get(s, {}).get(spec[1]) if full and block != \
                        "closed_loop_disturbed" else None
                    row, verdict = sig_row(s, plant if full else f"{plant} ({fraction_label(f)})", spec, mlp, rnn,
                                            paper)
                    rows.append(row)
                    if verdict is not None:
                        verdicts.append((spec[3].split(" [")[0], verdict))
            if full and is_paper_system(s):
                sentences.append(ordering_sentence(s, verdicts))
    if not rows:
        return []
    header = ["System", "Plant", "Metric", "AMPC", "Seq-AMPC", "Seq-AMPC − AMPC [95 % interval]",
              "paper AMPC / Seq-AMPC (diff.)", "tex", "ordering", "from; src"]
    return (["## Seq-AMPC vs AMPC: differences with 95% intervals", "", SIG_TEXT.format(**SIG_BOOTSTRAP), ""]
            + table(header, rows) + [""] + [f"- {x}" for x in sentences] + ([""] if sentences else []))
