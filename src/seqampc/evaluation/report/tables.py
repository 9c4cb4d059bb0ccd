"""The report's tables: Table 1 (open loop), 2 and 2b (closed loop, nominal and disturbed plant, with the note on
which Table 2b cells repeat Table 2's), 3 (data scaling), 4 (reasons for the safe candidate), 4b (safety-driven and
cost-only interventions), 5 (constraints the naive policy violated), 6 (the repair step and the time per control
step), and the README's summary table.

Each builder takes the groups of :func:`seqampc.evaluation.report.entries.group` and returns Markdown lines.
Part of :mod:`seqampc.evaluation.report` (which re-exports :func:`summary_table`).
"""

from __future__ import annotations

import math

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.evaluation.report.cells import (HEAD, fraction_label, head, n_cell, paper_cell, paper_epochs, pol_name,
                                             seeds, src, sys_name, table)
from seqampc.evaluation.report.entries import (DASH, SYSTEM_ORDER, VARIANT, EvalEntry, aggregate, field_of, finite,
                                               group, load_entries, n_total, rank, split_protocols,
                                               unrepaired_policy)
from seqampc.evaluation.report.paper import PAPER, has_paper_system, is_paper_system, paper_row
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["SPLIT_KEYS", "closed_loop_rows", "lookup", "per_plant", "summary_table", "table1", "table2", "table3",
           "table4", "table4b", "table5", "table6"]


def lookup(sections: dict, key: str | None = None):
    """Getter ``entry -> sections[entry.id]`` (a closed-loop block), or its field ``key``; None where absent."""

    def get(e):
        sec = sections.get(e.id)
        return sec if sec is None or key is None else getattr(sec, key)

    return get


def _value(m):
    """The number of a :class:`~seqampc.evaluation.records.Measure` (None for none)."""
    return None if m is None else m.value


def summary_cell(vals, paper=None) -> str:
    """Mean ± sample std of the numbers ``vals`` (None left out; ``-`` without any), the paper's in brackets."""
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    txt = f"{vals[0]:.1f}" if len(vals) == 1 else f"{np.mean(vals):.1f} ± {np.std(vals, ddof=1):.1f}"
    return txt if paper is None else f"{txt} ({paper:g})"


def summary_table(eval_dirs) -> str:
    """One Markdown table of the headline numbers per (system, policy, fraction): mean ± std over seeds, the
    paper's number in brackets, the seeds as count and ids like the report's tables (``2 (ids 0, 1)``); the
    README's results table (``studies/summary_table.py`` prints it)."""
    groups = group(split_protocols(load_entries(eval_dirs))[0])  # the main protocol's
    rows = []
    for (system, pol, frac), es in groups.items():
        rs = [e.record for e in es]
        p1 = paper_row("table1_open_loop", system, pol, frac).get("feasible_pct")
        p2 = paper_row("table2_closed_loop", system, pol, frac)

        def vals(block, key, records=rs):
            return [_value(r.measure(block, key)) for r in records]  # None where a seed lacks the block

        experts = [r.closed_loop.expert for r in rs if r.closed_loop is not None and r.closed_loop.expert]
        rows.append([
            system, es[0].label if VARIANT in pol else POLICY_LABELS.get(pol, pol), str(rs[0].training.n_train),
            seeds(es),
            summary_cell(vals("open_loop", "successor_feasible_pct"), p1),
            summary_cell(vals("closed_loop", "naive_safe_pct"), p2.get("safe_pct")),
            (f"{summary_cell(vals('closed_loop', 'wrapped_safe_pct'))} / "
             f"{summary_cell(vals('closed_loop_disturbed', 'wrapped_safe_pct'))}"),
            summary_cell(vals("closed_loop", "intervention_rollouts_pct"), p2.get("interv_pct")),
            summary_cell(vals("closed_loop", "intervention_steps_pct")),
            (f"{summary_cell(vals('closed_loop', 'target_reached_pct'))} / "
             f"{summary_cell([_value(x.target_reached_pct) for x in experts])}")])
    header = ["system", "policy", "data", "seeds", "feas. successor [%] (paper)", "naive safe [%] (paper)",
              "wrapped safe [%] nominal / disturbed", "interv. rollouts [%] (paper)", "interv. steps [%]",
              "target reached wrapped / expert [%]"]
    return "\n".join(table(header, rows)) + "\n"




def table1(groups) -> list[str]:
    ol = lambda e: e.record.open_loop
    with_paper = has_paper_system(groups)
    rows = []
    for (s, p, f), es in groups.items():
        pap = paper_row("table1_open_loop", s, p, f)
        row = head(s, p, f, es)
        if with_paper:
            row.append(paper_epochs(pap.get("epochs_k")))
        row += [n_cell(es, ol), aggregate(es, field_of(ol, "feasible_pct")).cell(),
                aggregate(es, field_of(ol, "successor_feasible_pct")).cell()]
        if with_paper:
            row.append(paper_cell(pap.get("feasible_pct")))
        row += [aggregate(es, field_of(ol, "state_fail_pct")).cell(),
                aggregate(es, field_of(ol, "terminal_fail_pct")).cell(), src(es)]
        rows.append(row)
    header = HEAD + (["paper Epochs"] if with_paper else []) + ["n test points", "Feas. test state [%]",
                                                                 "Feas. successor [%]"]
    header += (["paper Feas. [%]"] if with_paper else []) + ["State fail [%]", "Term. fail [%]", "src"]
    return (["## Table 1: open loop", "",
             ("Feasibility of the naive policy's predicted input sequence (the feasible set U^N(x)) on the test "
             "data. **The paper's Table 1 protocol is the successor state**: the sequence is predicted at the state "
             "reached by applying the policy's first input at the feasible test state"
             + (", so compare the paper column with *Feas. successor*" if with_paper else "") + ". "
             "*Feas. test state* predicts at the test state itself. *Epochs*: "
             "epochs run until early stopping or the epoch limit (`training.epochs`"
             + ("; the paper's in the same unit" if with_paper else "") + "). State / Term. fail: % of test points "
             "whose prediction violates the state/input constraints / misses the terminal set."),
             ""] + table(header, rows) + [""])


def closed_loop_rows(groups, plant: str, with_paper: bool):
    """``(header, rows, keys)`` of the closed-loop table of ``plant``; ``keys[i] = (system, policy, fraction,
    eps)`` of ``rows[i]``."""
    rows, keys = [], []
    for (s, p, f), es in groups.items():
        secs = {}
        for e in es:
            for (pl, eps), sec in e.closed_loop_sections().items():
                if pl == plant:
                    secs.setdefault(eps, []).append((e, sec))
        for eps in sorted(secs):
            pairs = secs[eps]
            ents = [e for e, _ in pairs]
            by_id = {e.id: sec for e, sec in pairs}
            cl = lookup(by_id)
            n = n_total(ents, cl)
            pap = paper_row("table2_closed_loop", s, p, f) if with_paper else {}
            cost = aggregate(ents, field_of(lookup(by_id, "cost_ratio"), "mean"))
            med = aggregate(ents, field_of(lookup(by_id, "cost_ratio"), "median"))
            exp_ = lookup(by_id, "expert")
            row = head(s, p, f, ents)
            if plant != "nominal":
                row.append(f"{eps:g}")
            row += [DASH if n is None else str(n), task_cell(ents, by_id),
                    aggregate(ents, field_of(cl, "naive_safe_pct")).cell()]
            if with_paper:
                row.append(paper_cell(pap.get("safe_pct")))
            row += [aggregate(ents, field_of(cl, "wrapped_safe_pct")).cell(),
                    aggregate(ents, field_of(cl, "intervention_rollouts_pct")).cell()]
            if with_paper:
                row.append(paper_cell(pap.get("interv_pct")))
            row += [aggregate(ents, field_of(cl, "intervention_steps_pct")).cell(),
                    aggregate(ents, field_of(cl, "target_reached_pct")).cell(row_n=n),
                    aggregate(ents, field_of(cl, "naive_target_reached_pct")).cell(row_n=n),
                    aggregate(ents, field_of(exp_, "target_reached_pct")).cell(row_n=n),
                    cost.cell(2, row_n=n), med.cell(2, row_n=n), src(ents)]
            rows.append(row)
            keys.append((s, p, f, eps))
    header = list(HEAD) + (["eps"] if plant != "nominal" else []) + ["n rollouts", "Task, duration [s]",
                                                                     "Naive safe [%]"]
    header += (["paper Safe [%]"] if with_paper else []) + ["Wrapped safe [%]", "Interv. rollouts [%]"]
    header += (["paper Interv. [%]"] if with_paper else []) + [
        "Interv. steps [%]", "Target reached, wrapped [%]", "Target reached, naive [%]",
        "Target reached, expert [%]", "Cost ratio (mean)", "Cost ratio (median)", "src"]
    return header, rows, keys


def task_name(e: EvalEntry) -> str:
    """The task preset of ``e``'s system config (:func:`seqampc.systems.task_preset`; ``custom`` for a config no
    registered system rebuilds)."""
    from seqampc import systems

    cfg = e.record.system_config
    if not isinstance(cfg, dict):
        return "custom"
    try:
        return systems.task_preset(systems.from_config(cfg))
    except SeqampcError:
        return "custom"


def task_cell(entries, by_id: dict) -> str:
    """``task, duration`` of a closed-loop row, e.g. ``reach, 6``: the task preset of its runs' system config and
    the closed-loop duration of its sections (several values joined by ``/``)."""
    tasks = list(dict.fromkeys(task_name(e) for e in entries))
    secs = [by_id.get(e.id) for e in entries]
    durs = list(dict.fromkeys(f"{sec.duration_s:g}" for sec in secs if sec is not None and finite(sec.duration_s)))
    return f"{' / '.join(tasks)}, {' / '.join(durs) if durs else DASH}"


CL_TEXT = ("Rollouts of the naive policy alone and of the policy under the safety wrapper from the same start. "
           "*Naive safe*: % of naive rollouts satisfying all constraints at every step (the paper's *Safe*). "
           "*Wrapped safe*: the same for the wrapped policy. *Interv. rollouts*: % of wrapped rollouts in which "
           "the safe candidate was applied at least once (the paper's *Interv.*); *Interv. steps*: % of all "
           "wrapped steps (n rollouts x steps). *Target reached*: wrapped, naive and expert (the robust NMPC) "
           "closed loop. *Task, duration*: the system preset whose task the runs' system config poses (`arena`: "
           "the vehicles' default task; `reach`: a task the expert finishes, `seqampc.systems.REACH`; `default`, "
           "`custom`) and the closed-loop length in seconds (the task's `eval_duration` unless "
           "`seqampc evaluate --duration` set another). *Cost ratio*: closed-loop cost of the wrapped policy / "
           "that of the expert from the same start. A cell marked *(n = k)* comes from k rollouts, not the row's "
           "*n rollouts*: the expert runs only on the first rollouts (`seqampc evaluate --expert-rollouts`), and "
           "the cost ratio counts those in which both the wrapped policy and the expert stayed safe.")

SAME_COLUMNS_SKIP = {"src", "eps", "n rollouts"} | set(HEAD)
SMALL_EPS = 0.05
"""eps up to this share of the narrowest input range counts as small in the disturbed-vs-nominal note."""


def input_ranges(groups) -> dict[str, float]:
    """Per evaluated system the narrowest input range ``min_j (u_hi - u_lo)_j`` of its operating box (systems
    that cannot be rebuilt from their ``system_config`` here are left out)."""
    from seqampc.systems import from_config

    out = {}
    for (s, _p, _f), es in groups.items():
        if s in out:
            continue
        try:
            cfg = es[0].record.system_config
            if cfg is None:
                continue
            _xl, _xh, ul, uh = from_config(cfg).operating_box()
            width = np.asarray(uh, dtype=float) - np.asarray(ul, dtype=float)
        except (SeqampcError, KeyError, TypeError, ValueError, NotImplementedError):
            continue
        if width.size and np.all(np.isfinite(width)) and width.min() > 0:
            out[s] = float(width.min())
    return out


def disturbed_note(groups, nominal, disturbed) -> list[str]:
    """Which Table 2b columns repeat Table 2's value (same seeds), and whether that is expected at this eps."""
    (h_n, rows_n, keys_n), (h_d, rows_d, keys_d) = nominal, disturbed
    nom = {k[:3]: dict(zip(h_n, r)) for k, r in zip(keys_n, rows_n)}
    cols = [c for c in h_d if c in h_n and c not in SAME_COLUMNS_SKIP]
    same = dict.fromkeys(cols, 0)
    compared, all_same, eps_rel, systems = 0, [], {}, set()
    ranges = input_ranges(groups)
    for k, r in zip(keys_d, rows_d):
        d = dict(zip(h_d, r))
        n = nom.get(k[:3])
        if n is None or n["Seeds"] != d["Seeds"]:
            continue  # another set of seeds: the cells are not comparable
        compared += 1
        systems.add(k[0])
        eq = [c for c in cols if n[c] == d[c] and n[c] != DASH]
        for c in eq:
            same[c] += 1
        if len(eq) == len([c for c in cols if n[c] != DASH]):
            all_same.append(f"{sys_name(k[0])} / {pol_name(k[1])} / {fraction_label(k[2])}")
        if k[0] in ranges:
            eps_rel[k[0]] = max(eps_rel.get(k[0], 0.0), k[3] / ranges[k[0]])
    listed = [f"{c} ({same[c]} of {compared})" for c in cols if same[c]]
    if not compared or not listed:
        return []
    out = [f"**Cells equal to Table 2** (rows on the same seeds, to the digits shown): {', '.join(listed)}."]
    known = len(eps_rel) == len(systems)  # eps relative to the input ranges of every system compared
    small = known and max(eps_rel.values()) <= SMALL_EPS
    rel = ", ".join(f"{sys_name(s)} {100 * v:.2g} %" for s, v in eps_rel.items())
    size = f"of the narrowest input range (u_hi - u_lo of the operating box: {rel})"
    if all_same:  # flagged, never explained away
        out.append(f"Identical to the nominal row in every column: {'; '.join(all_same)}. That is not expected of "
                   f"a separately simulated disturbed plant" + (f", even at this small eps ({size})" if small else "")
                   + ": check that `closed_loop_disturbed.disturbance` in the metrics is the eps you asked for.")
    elif small:
        out.append(f"Every row differs from its Table 2 row in some column, so the disturbed rollouts were "
                   f"simulated separately. Expected at this eps: the disturbance bound is a small share {size}, so "
                   f"it flips the outcome only of rollouts that pass very close to a constraint boundary: rates at "
                   f"0 or 100 % and rates over the expert's few rollouts rarely move.")
    elif known:
        out.append(f"Every row differs from its Table 2 row in some column, so the disturbed rollouts were "
                   f"simulated separately. eps is not a small share {size}, so the equal cells are outcomes this "
                   f"disturbance did not change (typically rates at 0 or 100 %).")
    else:
        out.append("Every row differs from its Table 2 row in some column, so the disturbed rollouts were simulated "
                   "separately; whether the equal cells are expected depends on eps relative to the input ranges, "
                   "which this report could not read for every system (its `system_config` did not rebuild here).")
    return [" ".join(out), ""]


def table2(groups) -> tuple[list[str], list[str]]:
    with_paper = has_paper_system(groups)
    nominal = closed_loop_rows(groups, "nominal", with_paper=with_paper)
    t2 = ["## Table 2: closed loop, nominal plant", "", CL_TEXT, ""]
    t2 += table(nominal[0], nominal[1]) if nominal[1] else ["No closed-loop evaluation on the nominal plant."]
    t2.append("")
    disturbed = closed_loop_rows(groups, "disturbed", with_paper=False)
    t2b = []
    if disturbed[1]:
        t2b = ["## Table 2b: closed loop, disturbed plant", "",
               ("As Table 2 with an input disturbance ||d||_inf <= eps on the plant (column *eps*)."
                + (" The paper reports no disturbed-plant numbers; compare with the paper columns of Table 2."
                   if with_paper else "")), ""]
        t2b += table(disturbed[0], disturbed[1]) + [""] + disturbed_note(groups, nominal, disturbed)
    return t2, t2b


def table3(groups, notes: list[str]) -> list[str]:
    title = ["## Table 3: data scaling", ""]
    pairs = sorted({(s, p) for (s, p, f) in groups if f < 1 - 1e-9},
                   key=lambda sp: (rank(sp[0], SYSTEM_ORDER), sp))
    if not pairs:
        return title + [("Not shown: every evaluation given was trained on the full training set "
                         "(`training.fraction` = 1). Train on a fraction (`seqampc train --fraction F`, or a study "
                         "preset's `fractions`), evaluate that run and pass its EVAL directory too."), ""]
    pap_cfg = PAPER["table3_quad_scaling"]
    with_paper = (pap_cfg["system"], pap_cfg["policy"]) in pairs
    out = title + [("Training on a fraction of the training set (*Train samples*; `training.fraction`, nested "
                    "subsets). Feas.: open loop at the successor state (the paper's protocol); Safe / Interv.: naive "
                    "safe and intervention rollouts on the nominal plant."
                    + (" The paper's numbers are for the quadcopter Seq-AMPC only." if with_paper else "")), ""]
    header = list(HEAD) + (["paper Epochs"] if with_paper else []) + ["Feas. successor [%]"]
    header += (["paper Feas. [%]"] if with_paper else []) + ["Naive safe [%]"]
    header += (["paper Safe [%]"] if with_paper else []) + ["Interv. rollouts [%]"]
    header += (["paper Interv. [%]"] if with_paper else []) + ["src"]
    ol = lambda e: e.record.open_loop
    cl = lambda e: e.record.closed_loop
    rows = []
    for s, p in pairs:
        for (s2, p2, f), es in groups.items():
            if (s2, p2) != (s, p):
                continue
            pap = {}
            if (s, p) == (pap_cfg["system"], pap_cfg["policy"]):
                pap = next((v for k, v in pap_cfg["rows"].items() if math.isclose(k, f)), {})
            row = head(s, p, f, es)
            for cell, key in ((None, "epochs_k"),
                              (aggregate(es, field_of(ol, "successor_feasible_pct")), "feasible_pct"),
                              (aggregate(es, field_of(cl, "naive_safe_pct")), "safe_pct"),
                              (aggregate(es, field_of(cl, "intervention_rollouts_pct")), "interv_pct")):
                if cell is not None:
                    row.append(cell.cell())
                if with_paper:
                    row.append(paper_epochs(pap.get(key)) if key == "epochs_k" else paper_cell(pap.get(key)))
            rows.append(row + [src(es)])
    if not with_paper and any(is_paper_system(s) for s, _p in pairs):
        notes.append("Table 3: no quadcopter Seq-AMPC run with a training fraction < 1; the paper's scaling rows "
                     "have no counterpart here.")
    return out + table(header, rows) + [""]


def per_plant(groups):
    """``((system, policy, fraction), entries, plant, eps, entries with that plant, {entry id: its closed-loop
    section})`` for every group and every plant its evaluations ran, the nominal plant first (Tables 4, 4b)."""
    for key, es in groups.items():
        plants = sorted({k for e in es for k in e.closed_loop_sections()}, key=lambda k: (k[0] != "nominal", k))
        for plant, eps in plants:
            pairs = [(e, e.closed_loop_sections()[(plant, eps)]) for e in es
                     if (plant, eps) in e.closed_loop_sections()]
            yield key, es, plant, eps, [e for e, _ in pairs], {e.id: sec for e, sec in pairs}


def table4(groups) -> list[str]:
    with_paper = has_paper_system(groups)
    rows = []
    for (s, p, f), es, plant, eps, ents, by_id in per_plant(groups):
        st = lookup(by_id, "reasons_pct")
        ro = lookup(by_id, "reasons_rollouts_pct")
        pap = paper_row("table4_reasons", s, p, f) if plant == "nominal" else {}
        pl_name = plant if plant == "nominal" else f"{plant} (eps {eps:g})"
        row = head(s, p, f, ents) + [pl_name, n_cell(ents, st)]
        row += [aggregate(ents, field_of(st, k)).cell() for k in ("state", "terminal", "cost")]
        row += [n_cell(ents, ro)] + [aggregate(ents, field_of(ro, k)).cell() for k in ("state", "terminal", "cost")]
        if with_paper:
            row += [paper_cell(pap.get(k)) for k in ("state", "terminal", "cost")]
        rows.append(row + [src(ents)])
    if not rows:
        return []
    header = list(HEAD) + ["Plant", "n steps", "State [% steps]", "Term. [% steps]", "Cost [% steps]",
                           "n rollouts", "State [% rollouts]", "Term. [% rollouts]", "Cost [% rollouts]"]
    header += (["paper State", "paper Term.", "paper Cost"] if with_paper else []) + ["src"]
    return (["## Table 4: reasons for applying the safe candidate", "",
             ("Which acceptance check the policy's proposal failed when the wrapper applied the safe candidate "
             "(several may apply): *State* (predicted state/input constraints), *Term.* (X_N outside the terminal "
             "set), *Cost* (no cost decrease vs. the shifted candidate). *% steps*: over all intervention steps "
             "(*n steps*; the definition of the paper's text). *% rollouts*: over the rollouts with at least one "
             "intervention (*n rollouts*), % in which the reason occurred at least once (the definition of the "
             "paper's caption)." + (" The paper does not say which one its numbers use." if with_paper else "")), ""]
            + table(header, rows) + [""])


SPLIT_KEYS = ("safety_intervention_steps_pct", "cost_only_intervention_steps_pct", "safety_intervention_rollouts_pct",
             "cost_only_intervention_rollouts_pct")
"""The closed-loop keys of the split (evaluations written before them show a dash)."""

T4B_TEXT = ("The interventions of Tables 2 and 4 split by why the safe candidate was applied. *Safety-driven*: the "
            "proposal failed *State* or *Term.* (applying it could have broken a constraint or left the terminal "
            "set); *cost-only*: it passed both and lost only the cost test against the candidate (an admissible "
            "proposal that is dearer; the gate's choice, not the network's unsafety). *% steps*: of all wrapped steps"
            " (the two add up to *Interv. steps*). *% rollouts*: rollouts with at least one safety-driven "
            "intervention, and rollouts whose interventions were all cost-only. *Cost ratio*: the wrapped policy's "
            "closed-loop cost over the expert's from the same start (as in Table 2): near 1, the cost-only fallbacks "
            "cost little. A dash: the evaluation was written before the split was recorded (rerun `seqampc "
            "evaluate`).")


def table4b(groups) -> list[str]:
    """Table 4b: the interventions split into safety-driven (State or Term. failed) and cost-only ones (an
    admissible proposal that lost only the cost test), in % of steps and of rollouts, beside naive safe and the
    cost ratio (the paper's intervention columns count both alike, so a policy whose own closed loop is safe can
    show ~100 % interventions under the strict gate); one row per group and plant, [] without closed-loop
    evaluations, a note when none records the split."""
    rows = []
    for (s, p, f), es, plant, eps, ents, by_id in per_plant(groups):
        cl = lookup(by_id)
        n = n_total(ents, cl)
        cost = aggregate(ents, field_of(lookup(by_id, "cost_ratio"), "mean"))
        pl_name = plant if plant == "nominal" else f"{plant} (eps {eps:g})"
        row = head(s, p, f, ents) + [pl_name, DASH if n is None else str(n)]
        row += [aggregate(ents, field_of(cl, k)).cell() for k in ("intervention_steps_pct",) + SPLIT_KEYS[:2]]
        row += [aggregate(ents, field_of(cl, k)).cell() for k in ("intervention_rollouts_pct",) + SPLIT_KEYS[2:]]
        row += [aggregate(ents, field_of(cl, "naive_safe_pct")).cell(), cost.cell(2, row_n=n), src(ents)]
        rows.append(row)
    if not rows:
        return []
    title = ["## Table 4b: safety-driven and cost-only interventions", ""]
    if not any(getattr(sec, k) is not None for es in groups.values() for e in es
               for sec in e.closed_loop_sections().values() for k in SPLIT_KEYS):
        return title + ["Not shown: none of these evaluations records why the safe candidate was applied "
                        "(safety-driven or cost-only; they were written before seqampc recorded it): rerun "
                        "`seqampc evaluate` on their runs.", ""]
    header = list(HEAD) + ["Plant", "n rollouts", "Interv. [% steps]", "Safety-driven [% steps]",
                           "Cost-only [% steps]", "Interv. [% rollouts]", "Safety-driven [% rollouts]",
                           "Only cost-only [% rollouts]", "Naive safe [%]", "Cost ratio (mean)", "src"]
    return title + [T4B_TEXT, ""] + table(header, rows) + [""]


def table5(groups) -> list[str]:
    """Which constraints the naive (unwrapped) rollouts violated, nominal plant (% of rollouts, seed mean)."""
    rows = []
    for (s, p, f), es in groups.items():
        pairs = [(e, e.record.closed_loop.naive_violations_pct if e.record.closed_loop else None) for e in es]
        pairs = [(e, x) for e, x in pairs if x]
        if not pairs:
            continue
        ents, secs = [e for e, _ in pairs], [x for _, x in pairs]
        keys = list(secs[0])
        mean = {k: float(np.mean([x.get(k, 0.0) for x in secs])) for k in keys}
        top = sorted((k for k in keys if mean[k] > 0), key=lambda k: -mean[k])
        cell = ", ".join(f"{k} {mean[k]:.1f}" for k in top) or "none"
        rows.append(head(s, p, f, ents) + [cell, src(ents)])
    if not rows:
        return []
    return (["## Table 5: constraints the naive policy violated (nominal plant)", "",
             ("% of naive rollouts that violated each constraint at least once (mean over seeds; constraints "
              "never violated are left out). The naive policy's input is saturated at the actuator limits, so "
              "input bounds do not appear." + (" Not in the paper." if has_paper_system(groups) else "")), ""]
            + table(list(HEAD) + ["violated constraints [% rollouts]", "src"], rows) + [""])


T6_TEXT = ("The wrapper with the repair step (`seqampc evaluate --repair K`, issue #28: K Gauss-Newton iterations on the "
           "tightened OCP from each proposal before the unchanged check and gate) beside the same runs without it. "
           "*Target reached*: the wrapped policy's, and the expert's own closed loop on its rollouts (*expert*). "
           "*Time per control step* (nominal plant, from `--step-timing R`: R rollouts rerun one state at a time "
           "through the deployed controller, one thread, in the same process as the expert's warm-started solves "
           "from the same starts): the compiled safe step (repair -> check -> select; C through CasADi) median / "
           "p99 / max over every step, *worst*: the largest over the steps of the fastest of the repeats (the "
           "compute time without the machine's scheduling noise), and that worst case in % of the expert's median "
           "warm solve (*Expert warm*: its median, each solve also the fastest of the repeats on the same warm "
           "start); *RTI*: one real-time iteration from the shifted candidate, median; *policy*: the network's "
           "forward pass, median. Mean over seeds.")


def _timing_cells(ents) -> list[str]:
    """The time-per-step cells of entries ``ents`` (seed means of the nominal plant's timed steps)."""
    recs = [e.record.step_timing for e in ents if e.record.step_timing is not None]

    def m(piece, key):
        vals = [getattr(r.pieces[piece], key) for r in recs if piece in r.pieces]
        vals = [v for v in vals if finite(v)]
        return float(np.mean(vals)) if vals else None

    def ms(v):
        return DASH if v is None else f"{v:.3f}"

    if not recs:
        return [DASH] * 5
    share = [r.worst_safe_step_of_expert_median_pct for r in recs if finite(r.worst_safe_step_of_expert_median_pct)]
    return [f"{ms(m('safe_step', 'median_ms'))} / {ms(m('safe_step', 'p99_ms'))} / {ms(m('safe_step', 'max_ms'))}",
            ms(m("safe_step", "max_min_ms")) + ("" if not share else f" ({np.mean(share):.0f}%)"),
            ms(m("expert_warm", "median_min_ms")), ms(m("rti", "median_ms")), ms(m("policy", "median_ms"))]


def table6(groups) -> list[str]:
    """Table 6: every group evaluated with the repair step (issue #28) after the group of the same runs without
    it (same system, training and gate), per plant: the interventions split as in Table 4b, the target reached
    against the expert's, the cost ratio, and (nominal plant) the time per control step; [] without a repaired
    evaluation."""
    def base_key(key, es):
        s, _p, f = key
        return (s, unrepaired_policy(es[0]), f) if es[0].record.repair else None

    keys = list(groups)
    pairs = sorted(((b, key) for key, es in groups.items() if (b := base_key(key, es)) is not None),
                   key=lambda bk: (keys.index(bk[0]) if bk[0] in groups else len(keys), keys.index(bk[1])))
    if not pairs:
        return []
    order_keys = list(dict.fromkeys(k for b, key in pairs for k in ((b, key) if b in groups else (key,))))
    rows = []
    sub = {k: groups[k] for k in order_keys}
    for (s, p, f), _es, plant, eps, ents, by_id in per_plant(sub):
        cl = lookup(by_id)
        n = n_total(ents, cl)
        pl_name = plant if plant == "nominal" else f"{plant} (eps {eps:g})"
        row = head(s, p, f, ents) + [pl_name, DASH if n is None else str(n)]
        row += [aggregate(ents, field_of(cl, k)).cell()
                for k in ("wrapped_safe_pct", "intervention_steps_pct", *SPLIT_KEYS[:2], "target_reached_pct")]
        row.append(aggregate(ents, field_of(lookup(by_id, "expert"), "target_reached_pct")).cell())
        row.append(aggregate(ents, field_of(lookup(by_id, "cost_ratio"), "mean")).cell(3, row_n=n))
        row += _timing_cells(ents) if plant == "nominal" else [DASH] * 5
        rows.append(row + [src(ents)])
    header = list(HEAD) + ["Plant", "n rollouts", "Wrapped safe [%]", "Interv. [% steps]", "Safety-driven [% steps]",
                           "Cost-only [% steps]", "Target reached [%]", "Target reached, expert [%]",
                           "Cost ratio (mean)", "Safe step [ms] median / p99 / max", "Worst [ms] (of expert)",
                           "Expert warm [ms]", "RTI [ms]", "Policy [ms]", "src"]
    return ["## Table 6: the repair step and the time per control step", "", T6_TEXT, ""] + table(header, rows) + [""]
