"""The report's split of the interventions into safety-driven and cost-only ones (Table 4b of
:func:`seqampc.evaluation.report.build_report`).

The safety wrapper applies the safe candidate when the policy's proposal fails a safety check (*State*: predicted
state or input constraints; *Term.*: ``x_N`` outside the terminal set) or when it passes both and only fails the
cost test (the gate: the proposal is not cheaper than the candidate). The paper's intervention columns count both
alike, so a policy whose own closed loop is safe can show ~100 % interventions under the strict gate. This table
keeps them apart (``metrics.json`` keys ``safety_intervention_steps_pct``, ``cost_only_intervention_steps_pct``,
``safety_intervention_rollouts_pct``, ``cost_only_intervention_rollouts_pct``) and puts the closed-loop cost ratio
beside them: a cost ratio near 1 says the cost-only fallbacks cost (or saved) little.
"""

from __future__ import annotations

__all__ = ["SPLIT_KEYS", "intervention_split_section"]

SPLIT_KEYS = ("safety_intervention_steps_pct", "cost_only_intervention_steps_pct", "safety_intervention_rollouts_pct",
              "cost_only_intervention_rollouts_pct")
"""The closed-loop keys of the split (evaluations written before them show a dash)."""

_TEXT = ("The interventions of Tables 2 and 4 split by why the safe candidate was applied. *Safety-driven*: the "
         "proposal failed *State* or *Term.* (applying it could have broken a constraint or left the terminal set); "
         "*cost-only*: it passed both and lost only the cost test against the candidate (an admissible proposal "
         "that is dearer; the gate's choice, not the network's unsafety). *% steps*: of all wrapped steps (the two "
         "add up to *Interv. steps*). *% rollouts*: rollouts with at least one safety-driven intervention, and "
         "rollouts whose interventions were all cost-only. *Cost ratio*: the wrapped policy's closed-loop cost "
         "over the expert's from the same start (as in Table 2): near 1, the cost-only fallbacks cost little. A "
         "dash: the evaluation was written before the split was recorded (rerun `seqampc evaluate`).")


def intervention_split_section(groups) -> list[str]:
    """Markdown lines of Table 4b for the report's ``groups`` (``{(system, policy, fraction): [EvalEntry]}``), one
    row per group and plant; [] without closed-loop evaluations."""
    from seqampc.evaluation import report as r

    rows = []
    for (s, p, f), es in groups.items():
        plants = sorted({k for e in es for k in e.closed_loop_sections()}, key=lambda k: (k[0] != "nominal", k))
        for plant, eps in plants:
            pairs = [(e, e.closed_loop_sections()[(plant, eps)]) for e in es if (plant, eps) in e.closed_loop_sections()]
            ents = [e for e, _ in pairs]
            by_id = {e.id: sec for e, sec in pairs}
            cl = r._lookup(by_id)
            n = r._n_total(ents, cl)
            cost = r._agg(ents, r._value(r._lookup(by_id, "cost_ratio"), "mean", "mean_ci95", "n"))
            pl_name = plant if plant == "nominal" else f"{plant} (eps {eps:g})"
            row = r._head(s, p, f, ents) + [pl_name, r._DASH if n is None else str(n)]
            row += [r._agg(ents, r._pct(cl, k)).cell() for k in ("intervention_steps_pct",) + SPLIT_KEYS[:2]]
            row += [r._agg(ents, r._pct(cl, k)).cell() for k in ("intervention_rollouts_pct",) + SPLIT_KEYS[2:]]
            row += [r._agg(ents, r._pct(cl, "naive_safe_pct")).cell(), cost.cell(2, row_n=n), r._src(ents)]
            rows.append(row)
    if not rows:
        return []
    title = ["## Table 4b: safety-driven and cost-only interventions", ""]
    if not any(k in sec for es in groups.values() for e in es for sec in e.closed_loop_sections().values()
               for k in SPLIT_KEYS):
        return title + ["Not shown: none of these evaluations records why the safe candidate was applied "
                        "(safety-driven or cost-only; they were written before seqampc recorded it): rerun "
                        "`seqampc evaluate` on their runs.", ""]
    header = list(r._HEAD) + ["Plant", "n rollouts", "Interv. [% steps]", "Safety-driven [% steps]",
                              "Cost-only [% steps]", "Interv. [% rollouts]", "Safety-driven [% rollouts]",
                              "Only cost-only [% rollouts]", "Naive safe [%]", "Cost ratio (mean)", "src"]
    return title + [_TEXT, ""] + r._table(header, rows) + [""]
