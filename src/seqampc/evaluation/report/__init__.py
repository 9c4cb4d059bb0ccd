"""Markdown report of several evaluations next to the paper's published numbers.

:func:`build_report` reads the ``metrics.json`` of every EVAL directory written by ``seqampc evaluate``, groups
them by ``(system, policy, training.fraction)`` (and the closed-loop plant), and writes one Markdown file with

* Table 1, open loop: feasibility at the test state and at the successor state;
* Table 2, closed loop on the nominal plant (Table 2b: the disturbed plant, when evaluated, with a note on which
  cells repeat Table 2's and whether that is expected at its eps): naive and wrapped safe rollouts,
  interventions (rollouts and steps), target reached (wrapped, naive, expert), cost ratio;
* Table 3, data scaling (training fraction < 1; the paper's is the quadcopter Seq-AMPC), or a line saying why
  it is missing;
* Table 4, reasons for applying the safe candidate, per intervention step and per intervention rollout; Table 4b,
  the interventions split into safety-driven (State or Term. failed) and cost-only ones, beside the cost ratio;
* Table 5, the constraints the naive rollouts violated;
* "Seq-AMPC vs AMPC: differences with 95% intervals" (:func:`_significance_section`): per system, plant and
  metric the difference with a two-level bootstrap interval over seeds and test points
  (:func:`seqampc.evaluation.stats.bootstrap_difference`), the paper's difference (:data:`PAPER_COMPARISONS`)
  and one sentence per system on whether the paper's ordering holds;
* per system a learning-curve figure (both policies) and the naive-vs-safe trajectory figure (``figures/``);
* the list of every ``metrics.json`` used (paths relative to the report) with its provenance.

Every table starts with *System, Policy, Train samples* (training-set size and fraction), *Epochs* and *Seeds*
(count and ids). Several EVAL directories of one group with different seeds are seeds of one experiment: a cell
shows the mean over seeds ``± the sample std over seeds`` and the table's ``n`` is the pooled count; a cell
counted over other samples than the row's ``n`` (the expert's rollouts, the cost ratio) says its own
``(n = k)``. A single-seed cell shows the value with its 95 % interval, e.g. ``83.6 [81.2, 85.8]``. The paper's
numbers (:data:`PAPER`) stand in the ``paper ...`` columns beside ours, for full data only (the scaling table
excepted); a report on systems that are not the paper's has no paper columns and names only the systems given.

The modules, one job each: :mod:`~seqampc.evaluation.report.paper` (the paper's numbers),
:mod:`~seqampc.evaluation.report.entries` (loading the EVAL directories into typed records,
:mod:`seqampc.evaluation.records`, grouping them and aggregating over seeds),
:mod:`~seqampc.evaluation.report.cells` (the names and cells every table shares),
:mod:`~seqampc.evaluation.report.tables` (Tables 1-5 and the summary table),
:mod:`~seqampc.evaluation.report.significance` (the differences with bootstrap intervals) and
:mod:`~seqampc.evaluation.report.render` (the document: notes, protocols side by side, figures, sources).
"""

from __future__ import annotations

from seqampc.evaluation.records import LEVER_FIELDS
from seqampc.evaluation.report.entries import EvalEntry, load_eval
from seqampc.evaluation.report.paper import PAPER, PAPER_COMPARISONS, PAPER_ROW_NAMES
from seqampc.evaluation.report.render import ReportResult, build_report
from seqampc.evaluation.report.significance import SIG_BOOTSTRAP, SIG_METRICS, ordering_sentence
from seqampc.evaluation.report.tables import summary_table
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["LEVER_FIELDS", "PAPER", "PAPER_COMPARISONS", "PAPER_ROW_NAMES", "POLICY_LABELS", "SIG_BOOTSTRAP",
           "SIG_METRICS", "EvalEntry", "ReportResult", "build_report", "load_eval", "ordering_sentence",
           "summary_table"]
