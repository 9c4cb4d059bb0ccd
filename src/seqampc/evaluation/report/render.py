"""Rendering the report: the Markdown document of :func:`build_report` -- its heading and notes, the tables
(:mod:`~seqampc.evaluation.report.tables`, :mod:`~seqampc.evaluation.report.significance`), each other protocol's
tables and its comparison with the main one, the figures with their captions and the sources.

Part of :mod:`seqampc.evaluation.report` (which re-exports :func:`build_report` and :class:`ReportResult`).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from seqampc.errors import SeqampcError
from seqampc.evaluation.report.cells import fmt, fraction_label, pol_name, seeds, src, sys_name, table
from seqampc.evaluation.report.entries import (DASH, POLICY_ORDER, SYSTEM_ORDER, VARIANT, EvalEntry, group,
                                               load_entries, mean, order, pick, split_protocols)
from seqampc.evaluation.report.paper import has_paper_system, is_paper_system
from seqampc.evaluation.report.significance import significance_section
from seqampc.evaluation.report.tables import table1, table2, table3, table4, table4b, table5, table6
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["ReportResult", "build_report"]


def _number(m):
    """The number of a :class:`~seqampc.evaluation.records.Measure` (None for none)."""
    return None if m is None else m.value


# ----------------------------------------------------------------------------------------------------------------
# figures, sources, notes
# ----------------------------------------------------------------------------------------------------------------
def _learning_curve_lines(s: str, groups, fig_dir: Path, rel, notes: list[str]) -> list[str]:
    """System ``s``'s learning-curve figure: per policy the group of the largest data fraction, seed 0 (else the
    smallest seed); Markdown lines (image and caption), or none."""
    from seqampc.evaluation.figures import learning_curves

    sets, bests, used = [], [], []
    for p in order({p for (s2, p, _f) in groups if s2 == s}, POLICY_ORDER):
        f = max(f for (s2, p2, f) in groups if (s2, p2) == (s, p))
        e = pick(groups[(s, p, f)])
        cpath = e.dir / "curves.json"
        if not cpath.is_file():
            notes.append(f"{sys_name(s)} {pol_name(p)}: {rel(cpath)} missing, no learning curve drawn.")
            continue
        try:
            rows = json.loads(cpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            notes.append(f"{rel(cpath)}: unreadable ({exc}); no learning curve drawn.")
            continue
        lab = e.label + ("" if math.isclose(f, 1.0) else f" {fraction_label(f)}")
        sets.append((lab, rows))
        bests.append(e.record.training.best_epoch)
        used.append(e)
    if not sets:
        return []
    try:
        png = learning_curves(sets, fig_dir / f"{s}_learning_curves.png",
                              title=f"{sys_name(s)}: learning curves", best_epochs=bests)
    except SeqampcError as exc:
        notes.append(f"{sys_name(s)} learning curves not drawn: {exc}")
        return []
    ids = ", ".join(f"{e.id} (seed {e.seed})" for e in used)
    return [f"![{sys_name(s)} learning curves]({rel(png)})", "",
            (f"*Learning curves, {sys_name(s)}: validation (solid) and training (dashed) loss; circle: "
             f"best epoch (restored weights). From the curves.json of {ids}.*"), ""]


def _scaling_lines(s: str, groups, fig_dir: Path, rel) -> list[str]:
    """System ``s``'s data-scaling figures: learning curves by training-set fraction of each policy with
    several fractions; Markdown lines."""
    from seqampc.evaluation.figures import learning_curves

    lines = []
    for p in order({p for (s2, p, _f) in groups if s2 == s}, POLICY_ORDER):
        fr = sorted((f for (s2, p2, f) in groups if (s2, p2) == (s, p)), reverse=True)
        if len(fr) < 2:
            continue
        sets, bests, used = [], [], []
        for f in fr:
            e = pick(groups[(s, p, f)])
            cpath = e.dir / "curves.json"
            try:
                rows = json.loads(cpath.read_text())
            except (OSError, json.JSONDecodeError):
                continue  # a missing or unreadable curves.json just leaves that fraction out of this figure
            if rows:
                sets.append((fraction_label(f), rows))
                bests.append(e.record.training.best_epoch)
                used.append(e)
        if len(sets) >= 2:
            png = learning_curves(sets, fig_dir / f"{s}_{p}_scaling_curves.png",
                                  title=f"{sys_name(s)} {pol_name(p)}: training-set fraction",
                                  best_epochs=bests)
            lines += [f"![{sys_name(s)} {pol_name(p)} scaling]({rel(png)})", "",
                      (f"*Learning curves by training-set fraction, {sys_name(s)} {pol_name(p)} "
                       f"({', '.join(e.id for e in used)}).*"), ""]
    return lines


def _trajectory_lines(s: str, groups, fig_dir: Path, rel, notes: list[str]) -> list[str]:
    """System ``s``'s trajectory figure (Seq-AMPC preferred, largest fraction, seed 0): re-rendered from the
    evaluation's ``rollouts.npz``, else copied from its PNG; Markdown lines, or none."""
    from seqampc.evaluation.figures import trajectory_caption, trajectory_figure

    pols = order({p for (s2, p, _f) in groups if s2 == s}, ("rnn", "mlp"))
    p = pols[0]
    f = max(f for (s2, p2, f) in groups if (s2, p2) == (s, p))
    e = pick(groups[(s, p, f)])
    npz = e.dir / "rollouts.npz"
    target = fig_dir / f"{s}_trajectory.png"
    how = None
    cfg = e.record.system_config
    if npz.is_file() and cfg is None:
        notes.append(f"{rel(npz)}: trajectory figure not re-rendered (the metrics record no system_config).")
    elif npz.is_file():
        try:
            trajectory_figure(cfg, npz, target, title=f"{sys_name(s)}, {e.label}: naive vs safe (example 0)")
            how = f"Re-rendered from {rel(npz)}"
        except (SeqampcError, KeyError) as exc:
            notes.append(f"{rel(npz)}: trajectory figure not re-rendered ({exc}).")
    if how is None:
        name = e.record.trajectory_figure
        src_png = e.dir / name if name else None
        if src_png is not None and src_png.is_file():
            shutil.copyfile(src_png, target)
            how = f"Copied from {rel(src_png)}"
        else:
            notes.append(f"{sys_name(s)}: no rollouts.npz or trajectory figure in {rel(e.dir)}; "
                         f"no trajectory figure.")
            return []
    what = "naive (orange) vs safe wrapped (blue) closed loop, red cross at the naive's first violation"
    if cfg is not None:
        from seqampc.systems import from_config

        try:
            what = trajectory_caption(from_config(cfg))
        except (SeqampcError, KeyError, TypeError):
            pass  # a config no registered system rebuilds here: the generic caption
    return [f"![{sys_name(s)} trajectory]({rel(target)})", "",
            (f"*{sys_name(s)}, {e.label} ({e.id}, seed {e.seed}): {what}; grey: steps in which the safe "
             f"candidate was applied. {how}.*"), ""]


def _figures(groups, out_dir: Path, report_dir: Path, notes: list[str]) -> list[str]:
    """The report's "Figures" section: per system its learning curves, data-scaling curves and trajectory
    (PNGs written to ``out_dir``, linked relative to ``report_dir``); problems go to ``notes``."""
    out = []

    def rel(p):
        return Path(os.path.relpath(p, report_dir)).as_posix()

    for s in order({s for (s, _p, _f) in groups}, SYSTEM_ORDER):
        lines = (_learning_curve_lines(s, groups, out_dir, rel, notes) + _scaling_lines(s, groups, out_dir, rel)
                 + _trajectory_lines(s, groups, out_dir, rel, notes))
        if lines:
            out += [f"### {sys_name(s)}", ""] + lines
    return (["## Figures", ""] + out) if out else []


def _sources(entries: list[EvalEntry], report_dir: Path) -> list[str]:
    """The report's "Sources" section: per metrics file its id, path (relative to ``report_dir``), grouping keys
    and provenance, then its eval_config, versions and content identity."""
    rows = []
    details = []
    for e in entries:
        r = e.record
        prov = r.provenance
        cmd = prov.command
        rows.append([e.id, f"`{Path(os.path.relpath(e.metrics_path, report_dir)).as_posix()}`", e.system, e.policy,
                     str(e.seed), fraction_label(e.fraction), f"`{r.run or DASH}`", f"`{r.data or DASH}`",
                     prov.git_commit or DASH, prov.date or DASH, prov.machine or DASH,
                     f"`{cmd}`" if cmd else "not recorded"])
        if r.eval_config:
            cfg = json.dumps(r.eval_config, sort_keys=True, separators=(",", ":"))
            details.append(f"- {e.id} eval_config: `{cfg}`")
        if prov.versions:
            details.append(f"- {e.id} versions: " + ", ".join(f"{k} {v}" for k, v in prov.versions.items()))
        if r.content is not None:  # the content identity of its data and design (evaluations since #25)
            data = [f"test {h}" for h in r.content.test] + [f"train {h}" for h in r.content.train]
            details.append(f"- {e.id} content: design {r.content.design_hash}, " + ", ".join(data))
    header = ["id", "metrics file", "system", "policy", "seed", "data", "run", "test data", "git commit", "date",
              "machine", "command"]
    return (["## Sources", "",
             ("Every number above comes from these files (column *src* of the tables; paths relative to this "
             "report)." + (" Paper numbers: `seqampc.evaluation.report.PAPER`."
                          if any(is_paper_system(e.system) for e in entries) else "")), ""]
            + table(header, rows) + [""] + details + [""])


def _coverage_notes(groups, entries: list[EvalEntry]) -> list[str]:
    """The report's notes on what the evaluations cover: systems without paper numbers, (system, policy) pairs
    missing or only trained on a fraction, seeds repeated within a group, several system configs of one system."""
    notes: list[str] = []
    present = {(s, p) for (s, p, _f) in groups}
    full = {(s, p) for (s, p, f) in groups if math.isclose(f, 1.0)}
    evaluated = order({s for (s, _p, _f) in groups}, SYSTEM_ORDER)
    for s in evaluated:  # only the systems evaluated here: a report on one system does not list the others
        if not is_paper_system(s):
            notes.append(f"{sys_name(s)} is not one of the paper's benchmarks: its rows have no paper numbers.")
        for p in POLICY_ORDER:
            if (s, p) not in present:
                notes.append(f"{sys_name(s)} / {pol_name(p)}: no evaluation given; not shown.")
            elif (s, p) not in full and is_paper_system(s):
                notes.append(f"{sys_name(s)} / {pol_name(p)}: only trained on a fraction of the data; its rows "
                             f"have no paper numbers beside them.")
    for (s, p, f), es in groups.items():
        ids = [e.seed for e in es]
        dup = sorted({x for x in ids if ids.count(x) > 1})
        if dup:
            notes.append(f"{sys_name(s)} / {pol_name(p)} / {fraction_label(f)}: seed(s) {dup} appear in several "
                         f"EVAL directories ({src(es)}; different test data?); they are aggregated as if seeds.")
    for s in dict.fromkeys(k[0] for k in groups):  # report order (a set's order changed from run to run)
        cfgs = {json.dumps(e.record.system_config, sort_keys=True) for e in entries if e.system == s}
        if len(cfgs) > 1:
            notes.append(f"{sys_name(s)}: the evaluations use {len(cfgs)} different system configs "
                         f"(`system_config` of the metrics); rows are not strictly comparable.")
    return notes


# ----------------------------------------------------------------------------------------------------------------
# protocols side by side, variants (the improved controller)
# ----------------------------------------------------------------------------------------------------------------
_PROTOCOL_TAGS = {"paper": "(a)", "anchor": "(b)"}
"""How the report names each evaluation protocol (``EvalConfig.protocol``; README "Evaluation protocols")."""
_LARGE_MOVE = 10.0
"""A difference between the protocols of at least this many percentage points counts as large: the report then
lists, beside it, what each protocol measured it with (check rows, gate, first candidate, reasons)."""
_COMPARED = ((("open_loop", "feasible_pct"), "Feas. test state"),
             (("open_loop", "successor_feasible_pct"), "Feas. successor"),
             (("closed_loop", "naive_safe_pct"), "Naive safe"), (("closed_loop", "wrapped_safe_pct"), "Wrapped safe"),
             (("closed_loop", "intervention_rollouts_pct"), "Interv. rollouts"),
             (("closed_loop", "intervention_steps_pct"), "Interv. steps"),
             (("closed_loop", "target_reached_pct"), "Target reached, wrapped"))
"""The numbers compared between the protocols (nominal plant): metrics path and column name."""


def _tag(protocol: str) -> str:
    return _PROTOCOL_TAGS.get(protocol, f"({protocol})")


def _retitle(lines: list[str], tag: str) -> list[str]:
    """A table section one heading level down with ``tag`` in its title: ``### Table 1 (b): open loop``."""
    if not lines or not lines[0].startswith("## "):
        return lines
    head, sep, rest = lines[0][3:].partition(":")
    return [f"### {head} {tag}{sep}{rest}"] + lines[1:]


def _settings(e: EvalEntry) -> str:
    """What ``e``'s protocol measured with, from its ``metrics["protocol"]`` (files without it: the paper's)."""
    pr = e.record.protocol
    kinds = "all" if pr.check_kinds is None else ", ".join(pr.check_kinds)
    scen = f"system preset {pr.test_preset!r}" if pr.test_preset else "the study's own"
    tol = DASH if pr.tol is None else pr.tol
    return (f"gate {pr.gate}, {pr.check} check of the {kinds} rows (tol {tol}), "
            f"first candidate {pr.first_candidate}, test scenarios {scen}, headline {pr.intervention}")


def _pair_key(key, entries) -> tuple:
    """Group key of the protocol comparison: the variant's gate belongs to its protocol, so a run's evaluations
    pair up by its training (policy and :attr:`EvalEntry.train_levers`) and fraction."""
    s, p, f = key
    lev = entries[0].train_levers
    return s, p.split(VARIANT, 1)[0] + (f"{VARIANT}{lev}" if lev else ""), f


def _reason_pct(r, k: str) -> float | None:
    """% of the nominal intervention steps of record ``r`` with reason ``k`` (``state``/``terminal``/``cost``)."""
    reasons = r.closed_loop.reasons_pct if r.closed_loop else None
    return _number(None if reasons is None else getattr(reasons, k))


def _violations(r, which: str) -> dict:
    """``{constraint: % of rollouts}`` the ``which`` (``wrapped``/``naive``) nominal rollouts of ``r`` violated."""
    return {} if r.closed_loop is None else getattr(r.closed_loop, f"{which}_violations_pct")


def _why(name: str, moves: list[str], a_es, b_es, tags) -> str:
    """One bullet: the large moves of group ``name`` and the measured inputs of a sentence "why"."""
    reasons = []
    for k in ("state", "terminal", "cost"):
        ra, rb = (mean(es, lambda r: _reason_pct(r, k)) for es in (a_es, b_es))
        reasons.append(f"{k} {fmt(ra)} → {fmt(rb)}")
    viol = []
    for which in ("wrapped", "naive"):
        keys = dict.fromkeys(k for e in b_es for k in _violations(e.record, which))  # first seen first on ties
        top = sorted(((k, mean(b_es, lambda r: _violations(r, which).get(k))) for k in keys),
                     key=lambda kv: -(kv[1] or 0))
        viol.append(f"{which} " + (", ".join(f"{k} {v:.1f}" for k, v in top if v) or "none"))
    return (f"- **{name}**: {'; '.join(moves)}. Measured with {tags[0]} {_settings(a_es[0])}; {tags[1]} "
            f"{_settings(b_es[0])}. Reasons for the safe candidate [% intervention steps] {tags[0]} → {tags[1]}: "
            f"{', '.join(reasons)}. Constraints violated under {tags[1]} [% rollouts]: {'; '.join(viol)}.")


def _protocol_comparison(groups, other, tags) -> list[str]:
    """The (a) vs (b) table (seed means, nominal plant) and, for each group with a move of at least
    :data:`_LARGE_MOVE` points, the bullet of :func:`_why`."""
    # the paper protocol's repaired evaluations (Table 6) are not the run's measurement under protocol (a)
    a_by = {_pair_key(k, es): es for k, es in groups.items() if not es[0].record.repair}
    rows, bullets = [], []
    for key, b_es in other.items():
        pk = _pair_key(key, b_es)
        a_es = a_by.get(pk)
        if a_es is None:
            continue
        s, p, f = pk
        row, moves = [sys_name(s), pol_name(p), fraction_label(f), f"{seeds(a_es)} / {seeds(b_es)}"], []
        for path, col in _COMPARED:
            va, vb = (mean(es, lambda r: _number(r.measure(*path))) for es in (a_es, b_es))
            d = None if va is None or vb is None else vb - va
            row.append(f"{fmt(va)} → {fmt(vb)}" + ("" if d is None else f" ({d:+.1f})"))
            if d is not None and abs(d) >= _LARGE_MOVE:
                moves.append(f"{col} {fmt(va)} → {fmt(vb)} ({d:+.1f})")
        rows.append(row + [f"{src(a_es)} / {src(b_es)}"])
        if moves:
            bullets.append(_why(f"{sys_name(s)} / {pol_name(p)}", moves, a_es, b_es, tags))
    if not rows:
        return []
    header = ["System", "Policy", "Data", f"Seeds {tags[0]} / {tags[1]}"] + [f"{c} [%]" for _, c in _COMPARED]
    text = (f"Seed means, nominal plant, {tags[0]} → {tags[1]} (difference in points). The same trained runs; only "
            f"the measurement differs (and, where the protocol names one, the test scenarios).")
    large = ([f"Differences of at least {_LARGE_MOVE:g} points, with what each protocol measured them with:", ""]
             + bullets if bullets else [f"No difference reaches {_LARGE_MOVE:g} points."])
    return ([f"### {tags[0]} vs {tags[1]}", "", text, ""] + table(header + ["src"], rows) + [""] + large + [""])


def _protocol_sections(groups, others: dict, main: str) -> list[str]:
    """Per protocol besides the main one: its section with Tables 1, 2, 2b and 4 of its evaluations and the
    comparison with the main protocol (:func:`_protocol_comparison`)."""
    out = []
    for proto, og in others.items():
        tags = (_tag(main), _tag(proto))
        t2, t2b = table2(og)
        first = next(iter(og.values()))[0]
        out += ([f"## Protocol {tags[1]}: `--protocol {proto}`", "",
                 (f"The tables above are protocol {tags[0]} (`--protocol {main}`); these are the same runs evaluated "
                  f"with `seqampc evaluate --protocol {proto}` (README \"Evaluation protocols\"): {_settings(first)}. "
                  f"The paper columns are the published numbers, as above."), ""]
                + _retitle(table1(og), tags[1]) + _retitle(t2, tags[1]) + _retitle(t2b, tags[1])
                + _retitle(table4(og), tags[1]) + _protocol_comparison(groups, og, tags))
    return out


def _variant_notes(groups) -> list[str]:
    """A note naming the rows that are not the paper's method (the improved controller), if any."""
    names = [pol_name(p) for (s, p, _f) in groups if VARIANT in p]
    if not names:
        return []
    return [(f"Rows \"Safe Seq-AMPC + ...\" are not the paper's method: Seq-AMPC trained and/or wrapped with the "
             f"levers named (TrainConfig loss fields recorded in the run identity; DAgger rounds of "
             f"`seqampc aggregate`; a cost gate other than the paper's strict one; `repair (k)`: k repair "
             f"iterations before the check, Table 6), e.g. {names[0]}; they have "
             f"no paper numbers beside them.")]


@dataclass(frozen=True)
class ReportResult:
    """What :func:`build_report` returns."""

    path: Path
    """The Markdown report written (its figures are in ``figures/`` beside it)."""
    metrics_files: tuple[Path, ...]
    """The metrics files the report used, in report order (its ids ``M1``, ``M2``, ...)."""
    notes: tuple[str, ...]
    """The report's notes (what the evaluations cover, figures left out)."""


def build_report(eval_dirs, out_md, title: str | None = None) -> ReportResult:
    """Write a Markdown report of the EVAL directories ``eval_dirs`` to ``out_md`` (figures in ``figures/`` next
    to it); returns a :class:`ReportResult` (``.path``: the report).

    Args:
        eval_dirs: EVAL directories written by ``seqampc evaluate`` (each with a ``metrics.json``; the metrics
            file itself is accepted too). Directories of one (system, policy, training fraction) with different
            seeds are aggregated as seeds (mean ± std over seeds, pooled n).
        out_md: the Markdown file to write (its folder is created).
        title: the report's heading (default: "Safe Seq-AMPC reproduction: evaluation report" when the paper's
            systems are among the evaluations, else "Safe Seq-AMPC evaluation report: <the systems>").

    Raises:
        SeqampcError: no directories given, or a directory without a readable ``metrics.json`` of this version
            (one line naming it, :func:`seqampc.evaluation.records.read_record`).
    """
    from seqampc.utils.io import atomic_write_text
    from seqampc.utils.provenance import provenance

    eval_dirs = [eval_dirs] if isinstance(eval_dirs, (str, os.PathLike)) else list(eval_dirs)
    if not eval_dirs:
        raise SeqampcError("build_report needs at least one EVAL directory (written by `seqampc evaluate`)")
    entries, rest = split_protocols(load_entries(eval_dirs))
    main = entries[0].protocol
    out_md = Path(out_md)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    report_dir = out_md.parent
    groups = group(entries)
    others = {proto: group(es) for proto, es in rest.items()}
    entries = [e for g in (groups, *others.values()) for es in g.values() for e in es]
    for k, e in enumerate(entries, 1):
        e.id = f"M{k}"

    notes = _coverage_notes(groups, [e for es in groups.values() for e in es]) + _variant_notes(groups)
    if others:
        notes.insert(0, f"Tables 1-5 are protocol {_tag(main)} (`--protocol {main}`); section *Protocol "
                        f"{_tag(next(iter(others)))}* repeats Tables 1, 2, 2b and 4 under the other protocol and "
                        f"compares the two.")
    t1 = table1(groups)
    t2, t2b = table2(groups)
    t3 = table3(groups, notes)
    t4 = table4(groups)
    t4 += table4b(groups)  # safety-driven vs cost-only interventions, beside the cost ratio
    t5 = table5(groups) + table6(groups)
    sig = significance_section(groups)  # Seq-AMPC vs AMPC with intervals over seeds and test points
    figs = _figures(groups, report_dir / "figures", report_dir, notes)

    if title is None:
        names = ", ".join(dict.fromkeys(sys_name(s) for (s, _p, _f) in groups))
        title = ("Safe Seq-AMPC reproduction: evaluation report" if has_paper_system(groups)
                 else f"Safe Seq-AMPC evaluation report: {names}")
    prov = provenance()
    kinds = ", ".join(f"{label} = {kind.upper()} policy (`{kind}`)" for kind, label in POLICY_LABELS.items())
    lines = [f"# {title}", "",
             (f"Generated {prov['date']} by seqampc {prov['versions'].get('seqampc')} (git {prov['git_commit']}) from "
             f"{len(entries)} evaluation(s). {kinds}."), "",
             ("Cells: one seed -> value [95 % interval] (Wilson for percentages, normal approximation for means); "
             "several seeds -> mean ± sample std over seeds (column *Seeds*: how many, and their ids), with *n* "
             "the pooled count; a cell with its own *(n = k)* comes from k samples instead of the row's *n*. "
             "*Train samples*: the training-set size and its fraction of the full set; *Epochs*: epochs trained. "
             + ("*paper ...*: the published number (full training data only; Table 3: the paper's fractions). "
                if has_paper_system(groups) else "")
             + "*src*: the metrics files (see Sources)."), ""]
    if notes:
        lines += ["**Notes**", ""] + [f"- {n}" for n in notes] + [""]
    lines += (t1 + t2 + t2b + t3 + t4 + t5 + sig + _protocol_sections(groups, others, main) + figs
              + _sources(entries, report_dir))
    atomic_write_text(out_md, "\n".join(lines).rstrip() + "\n")
    return ReportResult(path=out_md, metrics_files=tuple(e.metrics_path for e in entries), notes=tuple(notes))
