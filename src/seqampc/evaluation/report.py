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
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["PAPER", "PAPER_COMPARISONS", "PAPER_ROW_NAMES", "POLICY_LABELS", "SIG_METRICS", "EvalEntry",
           "ReportResult", "build_report", "load_eval", "ordering_sentence", "summary_table"]

# ----------------------------------------------------------------------------------------------------------------
# The paper's published numbers (LaTeX source: Tables tab:open_loop, tab:closed_loop, tab:quad_scaling_closedloop,
# tab:veh_reason_closed_loop). Percentages in %, epochs in 10^3.
# ----------------------------------------------------------------------------------------------------------------
PAPER_ROW_NAMES = {"quadcopter": "Quadcopter", "kinematic_vehicle": "ST-Vehicle Kinematic",
                   "dynamic_vehicle": "ST-Vehicle Dynamic"}
"""Our system name -> the row label of the paper's tables."""

POLICY_LABELS = {"mlp": "AMPC", "rnn": "Seq-AMPC"}

PAPER: dict = {
    "table1_open_loop": {
        "source": "Table 1 (tab:open_loop): open loop, 1,000 test points; Epochs [10^3] until early stopping "
                  "(patience 1,000) or termination; Feas. [%] at the successor state reached by applying the "
                  "naive policy's first input at the feasible test state",
        "rows": {
            "quadcopter": {"paper_row": "Quadcopter",
                           "mlp": {"epochs_k": 100.0, "feasible_pct": 72.0},
                           "rnn": {"epochs_k": 2.75, "feasible_pct": 83.6}},
            "kinematic_vehicle": {"paper_row": "ST-Vehicle Kinematic",
                                  "mlp": {"epochs_k": 7.9, "feasible_pct": 35.3},
                                  "rnn": {"epochs_k": 4.1, "feasible_pct": 36.4}},
            "dynamic_vehicle": {"paper_row": "ST-Vehicle Dynamic",
                                "mlp": {"epochs_k": 3.7, "feasible_pct": 35.6},
                                "rnn": {"epochs_k": 7.9, "feasible_pct": 39.5}},
        },
    },
    "table2_closed_loop": {
        "source": "Table 2 (tab:closed_loop): closed loop from 1,000 random feasible initial states; Safe [%] = "
                  "rollouts of the naive NN satisfying all constraints; Interv. [%] = rollouts in which the safe "
                  "candidate was applied",
        "rows": {
            "quadcopter": {"paper_row": "Quadcopter",
                           "mlp": {"safe_pct": 84.8, "interv_pct": 8.2},
                           "rnn": {"safe_pct": 89.1, "interv_pct": 78.8}},
            "kinematic_vehicle": {"paper_row": "ST-Vehicle Kinematic",
                                  "mlp": {"safe_pct": 92.2, "interv_pct": 90.6},
                                  "rnn": {"safe_pct": 92.9, "interv_pct": 90.0}},
            "dynamic_vehicle": {"paper_row": "ST-Vehicle Dynamic",
                                "mlp": {"safe_pct": 54.1, "interv_pct": 94.4},
                                "rnn": {"safe_pct": 58.7, "interv_pct": 95.6}},
        },
    },
    "table3_quad_scaling": {
        "source": "Table 3 (tab:quad_scaling_closedloop): quadcopter Seq-AMPC (RNN) with fewer training samples; "
                  "Epochs [10^3], Feas. [%] (open loop), Safe [%] and Interv. [%] (closed loop)",
        "system": "quadcopter", "policy": "rnn",
        "rows": {
            1.0: {"paper_row": "1x", "epochs_k": 2.75, "feasible_pct": 83.6, "safe_pct": 89.1, "interv_pct": 78.8},
            0.25: {"paper_row": "1/4x", "epochs_k": 4.92, "feasible_pct": 83.5, "safe_pct": 87.5, "interv_pct": 78.4},
            0.1: {"paper_row": "1/10x", "epochs_k": 6.59, "feasible_pct": 79.9, "safe_pct": 82.8, "interv_pct": 78.2},
        },
    },
    "table4_reasons": {
        "source": "Table 4 (tab:veh_reason_closed_loop): reasons for applying the safe candidate (several may "
                  "apply): State (predicted state/input infeasible), Term. (X_N outside the terminal set), Cost "
                  "(no cost decrease vs. the shifted candidate). The caption says % over rollouts where the "
                  "candidate is applied, the text says over time steps where it is applied",
        "rows": {
            "quadcopter": {"paper_row": "Quadcopter",
                           "mlp": {"state": 72.5, "terminal": 2.6, "cost": 40.6},
                           "rnn": {"state": 9.2, "terminal": 98.5, "cost": 44.5}},
            "kinematic_vehicle": {"paper_row": "ST-Vehicle Kinematic",
                                  "mlp": {"state": 0.0, "terminal": 90.5, "cost": 57.7},
                                  "rnn": {"state": 0.0, "terminal": 89.5, "cost": 64.0}},
            "dynamic_vehicle": {"paper_row": "ST-Vehicle Dynamic",
                                "mlp": {"state": 0.0, "terminal": 90.0, "cost": 79.6},
                                "rnn": {"state": 0.0, "terminal": 90.0, "cost": 71.6}},
        },
    },
}
"""The paper's published numbers, by table: ``rows[system][policy][metric]`` (Table 3: ``rows[fraction]``)."""

LEVER_FIELDS = ("loss", "feasibility_weight", "terminal_weight", "feasibility_margin", "cost_weight")
"""TrainConfig fields of the issue-#12 levers: a run's identity records them only when they are not the paper's
training (MSE, no penalties), so a run with any of them is labelled a variant (:attr:`EvalEntry.variant`)."""
_VARIANT = "+"
"""Separates the policy and the variant in a group key's policy, e.g. ``rnn+feasibility_weight 1``."""

_SYSTEM_ORDER = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
_POLICY_ORDER = ("mlp", "rnn")
_DASH = "—"


# ----------------------------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class EvalEntry:
    """One EVAL directory: its ``metrics.json`` and the grouping keys read from it."""

    dir: Path
    metrics: dict
    id: str = ""
    system: str = field(init=False)
    policy: str = field(init=False)
    seed: int = field(init=False)
    fraction: float = field(init=False)

    def __post_init__(self) -> None:
        m = self.metrics
        self.system = str(m["system"])
        self.policy = str(m["policy"])
        self.seed = int(m["seed"])
        self.fraction = float((m.get("training") or {}).get("fraction", 1.0))

    @property
    def metrics_path(self) -> Path:
        return self.dir / "metrics.json"

    @property
    def label(self) -> str:
        base = self.metrics.get("policy_label") or POLICY_LABELS.get(self.policy, self.policy)
        return f"{base} + {self.variant}" if self.variant else base

    @property
    def protocol(self) -> str:
        """The evaluation protocol, ``metrics["protocol"]["name"]`` (files written before it: ``paper``)."""
        return str((self.metrics.get("protocol") or {}).get("name", "paper"))

    @property
    def train_levers(self) -> str:
        """The training levers of the run, e.g. ``feasibility_weight 1`` (:data:`LEVER_FIELDS` its run identity
        records; they are left out at their defaults) and ``DAgger (2 rounds)`` (a policy of ``seqampc aggregate``:
        ``metrics["training"]["dagger_rounds"]``), '' for the paper's training."""
        cfg = _get(self.metrics, "run_identity", "config") or {}
        parts = [f"{k} {cfg[k]:g}" if _finite(cfg[k]) else f"{k} {cfg[k]}" for k in LEVER_FIELDS if k in cfg]
        rounds = _get(self.metrics, "training", "dagger_rounds")
        if rounds:
            parts.append(f"DAgger ({rounds} round{'s' if rounds != 1 else ''})")
        return ", ".join(parts)

    @property
    def variant(self) -> str:
        """What makes this evaluation's controller not the paper's method: :attr:`train_levers` and, under the
        paper protocol, a cost gate other than the paper's strict one (``gate decrease (gamma 0.1)``); ''
        for the paper's method. Rows of a variant are their own group, labelled "Safe Seq-AMPC + <variant>"."""
        gate = _get(self.metrics, "protocol", "gate") or _get(self.metrics, "eval_config", "gate") or "strict"
        parts = [self.train_levers] if self.train_levers else []
        if self.protocol == "paper" and gate != "strict":
            gamma = _get(self.metrics, "eval_config", "gamma")
            parts.append(f"gate {gate}" + (f" (gamma {gamma:g})" if gate == "decrease" and _finite(gamma) else ""))
        return ", ".join(parts)

    def closed_loop_sections(self) -> dict[tuple[str, float], dict]:
        """``{(plant, disturbance): section}`` of the closed-loop evaluations in this directory."""
        out = {}
        for key, default_plant in (("closed_loop", "nominal"), ("closed_loop_disturbed", "disturbed")):
            sec = self.metrics.get(key)
            if isinstance(sec, dict):
                out[(str(sec.get("plant", default_plant)), float(sec.get("disturbance", 0.0) or 0.0))] = sec
        return out


def load_eval(eval_dir) -> EvalEntry:
    """Read ``EVAL/metrics.json`` (``eval_dir`` may also be the metrics file itself) into an :class:`EvalEntry`."""
    d = Path(eval_dir)
    if d.is_file() and d.name == "metrics.json":
        d = d.parent
    path = d / "metrics.json"
    if not path.is_file():
        raise SeqampcError(f"{d}: no metrics.json there; pass the EVAL directory written by `seqampc evaluate` "
                           f"(run `seqampc evaluate` on the training run first)")
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SeqampcError(f"{path}: unreadable metrics file ({exc}); re-run `seqampc evaluate`") from None
    if not isinstance(m, dict) or m.get("schema") != 1:
        got = m.get("schema") if isinstance(m, dict) else type(m).__name__
        raise SeqampcError(f"{path}: metrics schema {got!r} is not supported (expected 1); re-run `seqampc evaluate` "
                           f"with this version of seqampc")
    missing = [k for k in ("system", "policy", "seed") if k not in m]
    if missing:
        raise SeqampcError(f"{path}: metrics lack {', '.join(missing)}; re-run `seqampc evaluate`")
    try:
        return EvalEntry(d, m)
    except (TypeError, ValueError) as exc:
        raise SeqampcError(f"{path}: malformed metrics ({exc}); re-run `seqampc evaluate`") from None


# ----------------------------------------------------------------------------------------------------------------
# aggregation and formatting
# ----------------------------------------------------------------------------------------------------------------
def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class _Agg:
    values: list[float]
    cis: list
    n: int | None
    n_entries: int

    def cell(self, digits: int = 1, scale: float = 1.0, row_n: int | None = None) -> str:
        """The formatted value; ``row_n``: the row's *n* -- a cell from another count says its own ``(n = k)``."""
        if not self.values:
            return _DASH
        f = f"{{:.{digits}f}}"
        if len(self.values) == 1:
            v = self.values[0] * scale
            ci = self.cis[0]
            if ci is not None and len(ci) == 2 and all(_finite(c) for c in ci):
                s = f"{f.format(v)} [{f.format(ci[0] * scale)}, {f.format(ci[1] * scale)}]"
            else:
                s = f.format(v)
        else:
            a = np.asarray(self.values, dtype=float) * scale
            s = f"{f.format(a.mean())} ± {f.format(a.std(ddof=1))}"
            if len(self.values) < self.n_entries:
                s += f" ({len(self.values)} seeds)"
        if row_n is not None and self.n is not None and self.n != row_n:
            s += f" (n = {self.n})"
        return s


def _agg(entries: list, get) -> _Agg:
    """Collect ``get(entry) -> (value, ci95 | None, n | None) | None`` over the seeds of a group."""
    vals, cis, ns = [], [], []
    for e in entries:
        r = get(e)
        if r is None or not _finite(r[0]):
            continue
        vals.append(float(r[0]))
        cis.append(r[1])
        if r[2] is not None:
            ns.append(int(r[2]))
    return _Agg(vals, cis, sum(ns) if ns else None, len(entries))


def _pct(section_of, key):
    """Getter of a percentage ``key`` (and ``key_ci95``) from the dict ``section_of(entry)``, n = its ``n``."""

    def get(e):
        sec = section_of(e)
        if not isinstance(sec, dict) or key not in sec:
            return None
        return sec[key], sec.get(f"{key}_ci95"), sec.get("n")

    return get


def _lookup(sections: dict, *keys):
    """Getter ``entry -> sections[entry.id][keys...]`` (None where absent)."""
    return lambda e: _get(sections.get(e.id), *keys)


def _value(section_of, key: str, ci_key: str | None = None, n_key: str | None = None):
    """Getter ``entry -> (section[key], section[ci_key], section[n_key])`` of the dict ``section_of(entry)``."""

    def get(e):
        sec = section_of(e)
        if not isinstance(sec, dict) or key not in sec:
            return None
        return sec[key], sec.get(ci_key) if ci_key else None, sec.get(n_key) if n_key else None

    return get


def _n_total(entries, section_of) -> int | None:
    ns = [_get(section_of(e), "n") for e in entries]
    ns = [int(n) for n in ns if _finite(n)]
    return sum(ns) if ns else None


def _n_cell(entries, section_of) -> str:
    n = _n_total(entries, section_of)
    return _DASH if n is None else str(n)


def _paper(v, digits=1) -> str:
    return _DASH if v is None else f"{v:.{digits}f}"


def _fraction_label(f: float) -> str:
    if math.isclose(f, 1.0):
        return "1x"
    inv = 1.0 / f if f > 0 else float("inf")
    if math.isfinite(inv) and abs(inv - round(inv)) < 1e-6:
        return f"1/{round(inv)}x"
    return f"{f:g}x"


def _rank(v, preferred) -> int:
    return preferred.index(v) if v in preferred else len(preferred)


def _order(values, preferred):
    return sorted(values, key=lambda v: (_rank(v, preferred), v))


def _sys_name(s: str) -> str:
    return PAPER_ROW_NAMES.get(s, s)


def _pol_name(p: str) -> str:
    if _VARIANT in p:  # e.g. "Safe Seq-AMPC + feasibility_weight 1 (RNN; not the paper's method)"
        base, levers = p.split(_VARIANT, 1)
        return f"Safe {POLICY_LABELS.get(base, base)} + {levers} ({base.upper()}; not the paper's method)"
    return f"{POLICY_LABELS[p]} ({p.upper()})" if p in POLICY_LABELS else p


def _group_policy(e: EvalEntry) -> str:
    """The policy of ``e``'s group key: its policy, with ``+<variant>`` for a controller that is not the paper's."""
    return f"{e.policy}{_VARIANT}{e.variant}" if e.variant else e.policy


def _src(entries) -> str:
    return ", ".join(e.id for e in entries)


def _seeds(entries) -> str:
    """Count and ids of the seeds, e.g. ``2 (ids 0, 1)`` (a bare ``0`` reads as "zero seeds")."""
    ids = ", ".join(str(e.seed) for e in entries)
    return f"{len(entries)} (id{'s' if len(entries) > 1 else ''} {ids})"


def _train_samples(entries, fraction: float) -> str:
    """Training-set size in samples and the fraction of the full set, e.g. ``96,000 (1x)``."""
    ns = []
    for e in entries:
        n = _get(e.metrics, "training", "n_train")
        if _finite(n) and int(n) not in ns:
            ns.append(int(n))
    size = " / ".join(f"{n:,}" for n in ns) if ns else _DASH
    return f"{size} ({_fraction_label(fraction)})"


def _epochs(entries) -> str:
    """Epochs trained (``training.epochs``): one seed -> the count, several -> mean ± sample std."""
    return _agg(entries, lambda e: (_get(e.metrics, "training", "epochs"), None, None)).cell(0)


_HEAD = ["System", "Policy", "Train samples", "Epochs", "Seeds"]
"""The first columns of every table: what was trained on how much data for how long, over which seeds."""


def _head(s: str, p: str, f: float, entries) -> list[str]:
    return [_sys_name(s), _pol_name(p), _train_samples(entries, f), _epochs(entries), _seeds(entries)]


def _paper_epochs(v) -> str:
    return _DASH if v is None else f"{v * 1e3:,.0f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _paper_row(table: str, system: str, policy: str, fraction: float) -> dict:
    if not math.isclose(fraction, 1.0):
        return {}
    return PAPER[table]["rows"].get(system, {}).get(policy, {})


def _summary_cell(vals, paper=None) -> str:
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    txt = f"{vals[0]:.1f}" if len(vals) == 1 else f"{np.mean(vals):.1f} ± {np.std(vals, ddof=1):.1f}"
    return txt if paper is None else f"{txt} ({paper:g})"


def summary_table(eval_dirs) -> str:
    """One Markdown table of the headline numbers per (system, policy, fraction): mean ± std over seeds, the
    paper's number in brackets, the seeds as count and ids like the report's tables (``2 (ids 0, 1)``); the
    README's results table (``studies/summary_table.py`` prints it)."""
    groups = _group(_split_protocols([load_eval(d) for d in eval_dirs])[0])  # the main protocol's
    rows = []
    for (system, pol, frac), es in groups.items():
        ms = [e.metrics for e in es]
        p1 = _paper_row("table1_open_loop", system, pol, frac).get("feasible_pct")
        p2 = _paper_row("table2_closed_loop", system, pol, frac)
        cl = [m["closed_loop"] for m in ms]
        dist = [m["closed_loop_disturbed"]["wrapped_safe_pct"] for m in ms if m.get("closed_loop_disturbed")]
        rows.append([
            system, es[0].label if _VARIANT in pol else POLICY_LABELS.get(pol, pol), str(ms[0]["training"]["n_train"]),
            _seeds(es),
            _summary_cell([m["open_loop"]["successor_feasible_pct"] for m in ms], p1),
            _summary_cell([c["naive_safe_pct"] for c in cl], p2.get("safe_pct")),
            f"{_summary_cell([c['wrapped_safe_pct'] for c in cl])} / {_summary_cell(dist)}",
            _summary_cell([c["intervention_rollouts_pct"] for c in cl], p2.get("interv_pct")),
            _summary_cell([c["intervention_steps_pct"] for c in cl]),
            (f"{_summary_cell([c['target_reached_pct'] for c in cl])} / "
             f"{_summary_cell([c['expert']['target_reached_pct'] for c in cl if c.get('expert')])}")])
    header = ["system", "policy", "data", "seeds", "feas. successor [%] (paper)", "naive safe [%] (paper)",
              "wrapped safe [%] nominal / disturbed", "interv. rollouts [%] (paper)", "interv. steps [%]",
              "target reached wrapped / expert [%]"]
    return "\n".join(_table(header, rows)) + "\n"


# ----------------------------------------------------------------------------------------------------------------
# the report
# ----------------------------------------------------------------------------------------------------------------
def _group(entries: list[EvalEntry]) -> dict[tuple[str, str, float], list[EvalEntry]]:
    groups: dict[tuple[str, str, float], list[EvalEntry]] = {}
    for e in entries:
        key = (e.system, _group_policy(e), round(e.fraction, 9))
        groups.setdefault(key, []).append(e)
    systems = _order({k[0] for k in groups}, _SYSTEM_ORDER)
    out = {}
    for s in systems:
        for p in _order({k[1] for k in groups if k[0] == s}, _POLICY_ORDER):
            for f in sorted({k[2] for k in groups if k[:2] == (s, p)}, reverse=True):
                out[(s, p, f)] = sorted(groups[(s, p, f)], key=lambda e: (e.seed, str(e.dir)))
    return out


def _is_paper_system(system: str) -> bool:
    return system in PAPER_ROW_NAMES


def _with_paper(groups) -> bool:
    """Whether any evaluated system is one of the paper's benchmarks (else the tables have no paper columns)."""
    return any(_is_paper_system(s) for (s, _p, _f) in groups)


def _table1(groups) -> list[str]:
    ol = lambda e: e.metrics.get("open_loop")
    with_paper = _with_paper(groups)
    rows = []
    for (s, p, f), es in groups.items():
        pap = _paper_row("table1_open_loop", s, p, f)
        row = _head(s, p, f, es)
        if with_paper:
            row.append(_paper_epochs(pap.get("epochs_k")))
        row += [_n_cell(es, ol), _agg(es, _pct(ol, "feasible_pct")).cell(),
                _agg(es, _pct(ol, "successor_feasible_pct")).cell()]
        if with_paper:
            row.append(_paper(pap.get("feasible_pct")))
        row += [_agg(es, _pct(ol, "state_fail_pct")).cell(), _agg(es, _pct(ol, "terminal_fail_pct")).cell(),
                _src(es)]
        rows.append(row)
    header = _HEAD + (["paper Epochs"] if with_paper else []) + ["n test points", "Feas. test state [%]",
                                                                  "Feas. successor [%]"]
    header += (["paper Feas. [%]"] if with_paper else []) + ["State fail [%]", "Term. fail [%]", "src"]
    return (["## Table 1: open loop", "",
             ("Feasibility of the naive policy's predicted input sequence (the feasible set U^N(x)) on the test "
             "data. **The paper's Table 1 protocol is the successor state**: the sequence is predicted at the state "
             "reached by applying the policy's first input at the feasible test state"
             + (", so compare the paper column with *Feas. successor*" if with_paper else "") + ". "
             "*Feas. test state* predicts at the test state itself. *Epochs*: "
             "epochs run until early stopping or the epoch limit (`training.epochs`"
             + ("; the paper's in the same unit" if with_paper else "") + "). State / Term. fail: % of test points whose prediction violates the state/input constraints / "
             "misses the terminal set."),
             ""] + _table(header, rows) + [""])


def _closed_loop_rows(groups, plant: str, with_paper: bool):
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
            cl = _lookup(by_id)
            n = _n_total(ents, cl)
            pap = _paper_row("table2_closed_loop", s, p, f) if with_paper else {}
            cost = _agg(ents, _value(_lookup(by_id, "cost_ratio"), "mean", "mean_ci95", "n"))
            med = _agg(ents, _value(_lookup(by_id, "cost_ratio"), "median", None, "n"))
            exp_ = _lookup(by_id, "expert")
            row = _head(s, p, f, ents)
            if plant != "nominal":
                row.append(f"{eps:g}")
            row += [_DASH if n is None else str(n), _task_cell(ents, by_id),
                    _agg(ents, _pct(cl, "naive_safe_pct")).cell()]
            if with_paper:
                row.append(_paper(pap.get("safe_pct")))
            row += [_agg(ents, _pct(cl, "wrapped_safe_pct")).cell(),
                    _agg(ents, _pct(cl, "intervention_rollouts_pct")).cell()]
            if with_paper:
                row.append(_paper(pap.get("interv_pct")))
            row += [_agg(ents, _pct(cl, "intervention_steps_pct")).cell(),
                    _agg(ents, _pct(cl, "target_reached_pct")).cell(row_n=n),
                    _agg(ents, _pct(cl, "naive_target_reached_pct")).cell(row_n=n),
                    _agg(ents, _pct(exp_, "target_reached_pct")).cell(row_n=n),
                    cost.cell(2, row_n=n), med.cell(2, row_n=n), _src(ents)]
            rows.append(row)
            keys.append((s, p, f, eps))
    header = list(_HEAD) + (["eps"] if plant != "nominal" else []) + ["n rollouts", "Task, duration [s]",
                                                                      "Naive safe [%]"]
    header += (["paper Safe [%]"] if with_paper else []) + ["Wrapped safe [%]", "Interv. rollouts [%]"]
    header += (["paper Interv. [%]"] if with_paper else []) + [
        "Interv. steps [%]", "Target reached, wrapped [%]", "Target reached, naive [%]",
        "Target reached, expert [%]", "Cost ratio (mean)", "Cost ratio (median)", "src"]
    return header, rows, keys


def _task_name(e: EvalEntry) -> str:
    """The task preset of ``e``'s system config (:func:`seqampc.systems.task_preset`; ``custom`` for a config no
    registered system rebuilds)."""
    from seqampc import systems

    cfg = e.metrics.get("system_config")
    if not isinstance(cfg, dict):
        return "custom"
    try:
        return systems.task_preset(systems.from_config(cfg))
    except SeqampcError:
        return "custom"


def _task_cell(entries, by_id: dict) -> str:
    """``task, duration`` of a closed-loop row, e.g. ``reach, 6``: the task preset of its runs' system config and
    the closed-loop duration of its sections (several values joined by ``/``)."""
    tasks = list(dict.fromkeys(_task_name(e) for e in entries))
    durs = list(dict.fromkeys(f"{float(by_id[e.id]['duration_s']):g}" for e in entries
                              if _finite((by_id.get(e.id) or {}).get("duration_s"))))
    return f"{' / '.join(tasks)}, {' / '.join(durs) if durs else _DASH}"


_CL_TEXT = ("Rollouts of the naive policy alone and of the policy under the safety wrapper from the same start. "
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

_SAME_COLUMNS_SKIP = {"src", "eps", "n rollouts"} | set(_HEAD)
_SMALL_EPS = 0.05
"""eps up to this share of the narrowest input range counts as small in the disturbed-vs-nominal note."""


def _input_ranges(groups) -> dict[str, float]:
    """Per evaluated system the narrowest input range ``min_j (u_hi - u_lo)_j`` of its operating box (systems
    that cannot be rebuilt from their ``system_config`` here are left out)."""
    from seqampc.systems import from_config

    out = {}
    for (s, _p, _f), es in groups.items():
        if s in out:
            continue
        try:
            _xl, _xh, ul, uh = from_config(es[0].metrics["system_config"]).operating_box()
            width = np.asarray(uh, dtype=float) - np.asarray(ul, dtype=float)
        except (SeqampcError, KeyError, TypeError, ValueError, NotImplementedError):
            continue
        if width.size and np.all(np.isfinite(width)) and width.min() > 0:
            out[s] = float(width.min())
    return out


def _disturbed_note(groups, nominal, disturbed) -> list[str]:
    """Which Table 2b columns repeat Table 2's value (same seeds), and whether that is expected at this eps."""
    (h_n, rows_n, keys_n), (h_d, rows_d, keys_d) = nominal, disturbed
    nom = {k[:3]: dict(zip(h_n, r)) for k, r in zip(keys_n, rows_n)}
    cols = [c for c in h_d if c in h_n and c not in _SAME_COLUMNS_SKIP]
    same = dict.fromkeys(cols, 0)
    compared, all_same, eps_rel, systems = 0, [], {}, set()
    ranges = _input_ranges(groups)
    for k, r in zip(keys_d, rows_d):
        d = dict(zip(h_d, r))
        n = nom.get(k[:3])
        if n is None or n["Seeds"] != d["Seeds"]:
            continue  # another set of seeds: the cells are not comparable
        compared += 1
        systems.add(k[0])
        eq = [c for c in cols if n[c] == d[c] and n[c] != _DASH]
        for c in eq:
            same[c] += 1
        if len(eq) == len([c for c in cols if n[c] != _DASH]):
            all_same.append(f"{_sys_name(k[0])} / {_pol_name(k[1])} / {_fraction_label(k[2])}")
        if k[0] in ranges:
            eps_rel[k[0]] = max(eps_rel.get(k[0], 0.0), k[3] / ranges[k[0]])
    listed = [f"{c} ({same[c]} of {compared})" for c in cols if same[c]]
    if not compared or not listed:
        return []
    out = [f"**Cells equal to Table 2** (rows on the same seeds, to the digits shown): {', '.join(listed)}."]
    known = len(eps_rel) == len(systems)  # eps relative to the input ranges of every system compared
    small = known and max(eps_rel.values()) <= _SMALL_EPS
    rel = ", ".join(f"{_sys_name(s)} {100 * v:.2g} %" for s, v in eps_rel.items())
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


def _table2(groups) -> tuple[list[str], list[str]]:
    with_paper = _with_paper(groups)
    nominal = _closed_loop_rows(groups, "nominal", with_paper=with_paper)
    t2 = ["## Table 2: closed loop, nominal plant", "", _CL_TEXT, ""]
    t2 += _table(nominal[0], nominal[1]) if nominal[1] else ["No closed-loop evaluation on the nominal plant."]
    t2.append("")
    disturbed = _closed_loop_rows(groups, "disturbed", with_paper=False)
    t2b = []
    if disturbed[1]:
        t2b = ["## Table 2b: closed loop, disturbed plant", "",
               ("As Table 2 with an input disturbance ||d||_inf <= eps on the plant (column *eps*)."
                + (" The paper reports no disturbed-plant numbers; compare with the paper columns of Table 2."
                   if with_paper else "")), ""]
        t2b += _table(disturbed[0], disturbed[1]) + [""] + _disturbed_note(groups, nominal, disturbed)
    return t2, t2b


def _table3(groups, notes: list[str]) -> list[str]:
    title = ["## Table 3: data scaling", ""]
    pairs = sorted({(s, p) for (s, p, f) in groups if f < 1 - 1e-9},
                   key=lambda sp: (_rank(sp[0], _SYSTEM_ORDER), sp))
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
    header = list(_HEAD) + (["paper Epochs"] if with_paper else []) + ["Feas. successor [%]"]
    header += (["paper Feas. [%]"] if with_paper else []) + ["Naive safe [%]"]
    header += (["paper Safe [%]"] if with_paper else []) + ["Interv. rollouts [%]"]
    header += (["paper Interv. [%]"] if with_paper else []) + ["src"]
    ol = lambda e: e.metrics.get("open_loop")
    cl = lambda e: e.metrics.get("closed_loop")
    rows = []
    for s, p in pairs:
        for (s2, p2, f), es in groups.items():
            if (s2, p2) != (s, p):
                continue
            pap = {}
            if (s, p) == (pap_cfg["system"], pap_cfg["policy"]):
                pap = next((v for k, v in pap_cfg["rows"].items() if math.isclose(k, f)), {})
            row = _head(s, p, f, es)
            for cell, key in ((None, "epochs_k"), (_agg(es, _pct(ol, "successor_feasible_pct")), "feasible_pct"),
                              (_agg(es, _pct(cl, "naive_safe_pct")), "safe_pct"),
                              (_agg(es, _pct(cl, "intervention_rollouts_pct")), "interv_pct")):
                if cell is not None:
                    row.append(cell.cell())
                if with_paper:
                    row.append(_paper_epochs(pap.get(key)) if key == "epochs_k" else _paper(pap.get(key)))
            rows.append(row + [_src(es)])
    if ("quadcopter", "rnn") not in pairs and any(_is_paper_system(s) for s, _p in pairs):
        notes.append("Table 3: no quadcopter Seq-AMPC run with a training fraction < 1; the paper's scaling rows "
                     "have no counterpart here.")
    return out + _table(header, rows) + [""]


def _per_plant(groups):
    """``((system, policy, fraction), entries, plant, eps, entries with that plant, {entry id: its closed-loop
    section})`` for every group and every plant its evaluations ran, the nominal plant first (Tables 4, 4b)."""
    for key, es in groups.items():
        plants = sorted({k for e in es for k in e.closed_loop_sections()}, key=lambda k: (k[0] != "nominal", k))
        for plant, eps in plants:
            pairs = [(e, e.closed_loop_sections()[(plant, eps)]) for e in es
                     if (plant, eps) in e.closed_loop_sections()]
            yield key, es, plant, eps, [e for e, _ in pairs], {e.id: sec for e, sec in pairs}


def _table4(groups) -> list[str]:
    with_paper = _with_paper(groups)
    rows = []
    for (s, p, f), es, plant, eps, ents, by_id in _per_plant(groups):
        st = _lookup(by_id, "reasons_pct")
        ro = _lookup(by_id, "reasons_rollouts_pct")
        pap = _paper_row("table4_reasons", s, p, f) if plant == "nominal" else {}
        pl_name = plant if plant == "nominal" else f"{plant} (eps {eps:g})"
        row = _head(s, p, f, ents) + [pl_name, _n_cell(ents, st)]
        row += [_agg(ents, _pct(st, k)).cell() for k in ("state", "terminal", "cost")]
        row += [_n_cell(ents, ro)] + [_agg(ents, _pct(ro, k)).cell() for k in ("state", "terminal", "cost")]
        if with_paper:
            row += [_paper(pap.get(k)) for k in ("state", "terminal", "cost")]
        rows.append(row + [_src(ents)])
    if not rows:
        return []
    header = list(_HEAD) + ["Plant", "n steps", "State [% steps]", "Term. [% steps]", "Cost [% steps]",
                            "n rollouts", "State [% rollouts]", "Term. [% rollouts]", "Cost [% rollouts]"]
    header += (["paper State", "paper Term.", "paper Cost"] if with_paper else []) + ["src"]
    return (["## Table 4: reasons for applying the safe candidate", "",
             ("Which acceptance check the policy's proposal failed when the wrapper applied the safe candidate "
             "(several may apply): *State* (predicted state/input constraints), *Term.* (X_N outside the terminal "
             "set), *Cost* (no cost decrease vs. the shifted candidate). *% steps*: over all intervention steps "
             "(*n steps*; the definition of the paper's text). *% rollouts*: over the rollouts with at least one "
             "intervention (*n rollouts*), % in which the reason occurred at least once (the definition of the "
             "paper's caption)." + (" The paper does not say which one its numbers use." if with_paper else "")), ""]
            + _table(header, rows) + [""])


_SPLIT_KEYS = ("safety_intervention_steps_pct", "cost_only_intervention_steps_pct", "safety_intervention_rollouts_pct",
              "cost_only_intervention_rollouts_pct")
"""The closed-loop keys of the split (evaluations written before them show a dash)."""

_T4B_TEXT = ("The interventions of Tables 2 and 4 split by why the safe candidate was applied. *Safety-driven*: the "
             "proposal failed *State* or *Term.* (applying it could have broken a constraint or left the terminal "
             "set); *cost-only*: it passed both and lost only the cost test against the candidate (an admissible "
             "proposal that is dearer; the gate's choice, not the network's unsafety). *% steps*: of all wrapped steps"
             " (the two add up to *Interv. steps*). *% rollouts*: rollouts with at least one safety-driven "
             "intervention, and rollouts whose interventions were all cost-only. *Cost ratio*: the wrapped policy's "
             "closed-loop cost over the expert's from the same start (as in Table 2): near 1, the cost-only fallbacks "
             "cost little. A dash: the evaluation was written before the split was recorded (rerun `seqampc "
             "evaluate`).")


def _table4b(groups) -> list[str]:
    """Table 4b: the interventions split into safety-driven (State or Term. failed) and cost-only ones (an
    admissible proposal that lost only the cost test), in % of steps and of rollouts, beside naive safe and the
    cost ratio (the paper's intervention columns count both alike, so a policy whose own closed loop is safe can
    show ~100 % interventions under the strict gate); one row per group and plant, [] without closed-loop
    evaluations, a note when none records the split."""
    rows = []
    for (s, p, f), es, plant, eps, ents, by_id in _per_plant(groups):
        cl = _lookup(by_id)
        n = _n_total(ents, cl)
        cost = _agg(ents, _value(_lookup(by_id, "cost_ratio"), "mean", "mean_ci95", "n"))
        pl_name = plant if plant == "nominal" else f"{plant} (eps {eps:g})"
        row = _head(s, p, f, ents) + [pl_name, _DASH if n is None else str(n)]
        row += [_agg(ents, _pct(cl, k)).cell() for k in ("intervention_steps_pct",) + _SPLIT_KEYS[:2]]
        row += [_agg(ents, _pct(cl, k)).cell() for k in ("intervention_rollouts_pct",) + _SPLIT_KEYS[2:]]
        row += [_agg(ents, _pct(cl, "naive_safe_pct")).cell(), cost.cell(2, row_n=n), _src(ents)]
        rows.append(row)
    if not rows:
        return []
    title = ["## Table 4b: safety-driven and cost-only interventions", ""]
    if not any(k in sec for es in groups.values() for e in es for sec in e.closed_loop_sections().values()
               for k in _SPLIT_KEYS):
        return title + ["Not shown: none of these evaluations records why the safe candidate was applied "
                        "(safety-driven or cost-only; they were written before seqampc recorded it): rerun "
                        "`seqampc evaluate` on their runs.", ""]
    header = list(_HEAD) + ["Plant", "n rollouts", "Interv. [% steps]", "Safety-driven [% steps]",
                            "Cost-only [% steps]", "Interv. [% rollouts]", "Safety-driven [% rollouts]",
                            "Only cost-only [% rollouts]", "Naive safe [%]", "Cost ratio (mean)", "src"]
    return title + [_T4B_TEXT, ""] + _table(header, rows) + [""]


def _table5(groups) -> list[str]:
    """Which constraints the naive (unwrapped) rollouts violated, nominal plant (% of rollouts, seed mean)."""
    rows = []
    for (s, p, f), es in groups.items():
        pairs = [(e, e.metrics.get("closed_loop", {}).get("naive_violations_pct")) for e in es]
        pairs = [(e, x) for e, x in pairs if x]
        if not pairs:
            continue
        ents, secs = [e for e, _ in pairs], [x for _, x in pairs]
        keys = list(secs[0])
        mean = {k: float(np.mean([x.get(k, 0.0) for x in secs])) for k in keys}
        top = sorted((k for k in keys if mean[k] > 0), key=lambda k: -mean[k])
        cell = ", ".join(f"{k} {mean[k]:.1f}" for k in top) or "none"
        rows.append(_head(s, p, f, ents) + [cell, _src(ents)])
    if not rows:
        return []
    return (["## Table 5: constraints the naive policy violated (nominal plant)", "",
             ("% of naive rollouts that violated each constraint at least once (mean over seeds; constraints "
              "never violated are left out). The naive policy's input is saturated at the actuator limits, so "
              "input bounds do not appear." + (" Not in the paper." if _with_paper(groups) else "")), ""]
            + _table(list(_HEAD) + ["violated constraints [% rollouts]", "src"], rows) + [""])


# ----------------------------------------------------------------------------------------------------------------
# Seq-AMPC vs AMPC: differences with 95 % intervals over seeds and test points (issue #15)
# ----------------------------------------------------------------------------------------------------------------
PAPER_COMPARISONS: dict = {
    "source": "root_arxiv.tex of the paper (in ../shared/paper/000_414a7de3279f3be2.txt, where root_arxiv.tex "
              "line L is line L + 1); nominal plant only, full training data",
    "rows": {
        "quadcopter": {
            "successor_feasible_pct": {"mlp": 72.0, "rnn": 83.6, "tex": "root_arxiv.tex:404 (tab:open_loop, Feas.)"},
            "naive_safe_pct": {"mlp": 84.8, "rnn": 89.1, "tex": "root_arxiv.tex:426 (tab:closed_loop, Safe)"},
            "intervention_rollouts_pct": {"mlp": 8.2, "rnn": 78.8,
                                          "tex": "root_arxiv.tex:426 (tab:closed_loop, Interv.)"}},
        "kinematic_vehicle": {
            "successor_feasible_pct": {"mlp": 35.3, "rnn": 36.4, "tex": "root_arxiv.tex:405 (tab:open_loop, Feas.)"},
            "naive_safe_pct": {"mlp": 92.2, "rnn": 92.9, "tex": "root_arxiv.tex:427 (tab:closed_loop, Safe)"},
            "intervention_rollouts_pct": {"mlp": 90.6, "rnn": 90.0,
                                          "tex": "root_arxiv.tex:427 (tab:closed_loop, Interv.)"}},
        "dynamic_vehicle": {
            "successor_feasible_pct": {"mlp": 35.6, "rnn": 39.5, "tex": "root_arxiv.tex:406 (tab:open_loop, Feas.)"},
            "naive_safe_pct": {"mlp": 54.1, "rnn": 58.7, "tex": "root_arxiv.tex:428 (tab:closed_loop, Safe)"},
            "intervention_rollouts_pct": {"mlp": 94.4, "rnn": 95.6,
                                          "tex": "root_arxiv.tex:428 (tab:closed_loop, Interv.)"}},
    },
}
"""The paper's AMPC and Seq-AMPC numbers of each "Seq-AMPC vs AMPC" comparison it publishes, with the LaTeX line
they stand on: ``rows[system][metric] = {"mlp", "rnn", "tex"}`` (the same numbers as :data:`PAPER`)."""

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


def _entry_outcomes(e: EvalEntry, block: str, key: str, name: str, binary: bool):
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
    sec = e.metrics.get(block)
    if binary and isinstance(sec, dict) and _finite(sec.get(key)) and _finite(sec.get("n")):
        from seqampc.evaluation.stats import binary_outcomes

        return binary_outcomes(sec[key], int(sec["n"])), "counts"
    return None, None


def _ordering(paper_diff: float | None, res: dict | None) -> str | None:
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


_ORDER_WORDS = {"holds": "holds", "reversed": "is reversed", "not resolved": "is not resolved (the interval "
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
            parts.append(f"{_ORDER_WORDS[word]} for {', '.join(labels)}")
    if not parts:
        return f"{_sys_name(system)}: the paper publishes no Seq-AMPC vs AMPC comparison of these metrics."
    return f"{_sys_name(system)}: the paper's ordering (sign of Seq-AMPC − AMPC) {'; '.join(parts)}."


def _sig_row(s: str, plant: str, spec, mlp: list, rnn: list, paper: dict | None):
    """One table row of the comparison and its verdict (None without a paper number)."""
    from seqampc.evaluation.stats import bootstrap_difference

    block, key, name, label, digits, binary = spec
    got = [[_entry_outcomes(e, block, key, name, binary) for e in es] for es in (mlp, rnn)]
    sources = {w for g in got for _o, w in g}
    f = f"{{:.{digits}f}}"
    pdiff = None if paper is None else paper["rnn"] - paper["mlp"]
    pcell = _DASH if paper is None else f"{f.format(paper['mlp'])} / {f.format(paper['rnn'])} ({pdiff:+.{digits}f})"
    ptex = _DASH if paper is None else paper["tex"]
    row = [_sys_name(s), plant, label]
    if None in sources:  # the seed means from metrics.json, no interval
        get = (_value(lambda e: _get(e.metrics, block, "cost_ratio"), "mean") if key == "cost_ratio"
               else _value(lambda e: e.metrics.get(block), key))
        means = [_agg(es, get) for es in (mlp, rnn)]
        cells = [_DASH if not m.values else f"{f.format(np.mean(m.values))} ({len(m.values)} seeds)" for m in means]
        return row + cells + ["no interval: needs outcomes.npz (re-run `seqampc evaluate`)", pcell, ptex,
                              _DASH if paper is None else "not judged", _src(mlp + rnn)], _ordering(pdiff, None)
    scale = 1.0 if key == "cost_ratio" else 100.0
    res = bootstrap_difference([o for o, _ in got[0]], [o for o, _ in got[1]], scale=scale, **SIG_BOOTSTRAP)
    cells = [f"{f.format(res[x])} ({k} seed{'s' if k != 1 else ''})" if _finite(res[x]) else _DASH
             for x, k in (("a", res["n_seeds"][0]), ("b", res["n_seeds"][1]))]
    if not _finite(res["diff"]):
        diff = _DASH
    elif min(res["n_seeds"]) < 2:
        few = ", ".join(f"{POLICY_LABELS[p]} {k}" for p, k in zip(("mlp", "rnn"), res["n_seeds"]) if k < 2)
        diff = f"{res['diff']:+.{digits}f}, no interval: seeds {few} (an interval over seeds needs ≥ 2)"
    else:
        lo, hi = res["ci95"]
        diff = f"{res['diff']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"
    verdict = _ordering(pdiff, res)
    how = "outcomes.npz" if sources == {"outcomes.npz"} else "counts" if sources == {"counts"} else "both"
    return row + cells + [diff, pcell, ptex, verdict or _DASH, f"{how}; {_src(mlp + rnn)}"], verdict


_SIG_TEXT = (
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


def _significance_section(groups) -> list[str]:
    """The report's "Seq-AMPC vs AMPC: differences with 95% intervals" section: per system (with both policies
    at a training fraction) and plant a row per :data:`SIG_METRICS` metric, then one sentence per system on the
    paper's orderings (:func:`ordering_sentence`). No section without such a pair."""
    rows, sentences = [], []
    for s in _order({s for (s, _p, _f) in groups}, _SYSTEM_ORDER):
        for f in sorted({f for (s2, p, f) in groups if s2 == s and p == "mlp" and (s, "rnn", f) in groups},
                        reverse=True):
            mlp, rnn = groups[(s, "mlp", f)], groups[(s, "rnn", f)]
            full = math.isclose(f, 1.0)
            verdicts = []
            for block, plant in (("open_loop", "open loop"), ("closed_loop", "nominal"),
                                 ("closed_loop_disturbed", "disturbed")):
                if not all(isinstance(e.metrics.get(block), dict) for e in mlp + rnn):
                    continue  # a plant not evaluated for every seed of both policies
                for spec in SIG_METRICS:
                    if spec[0] != ("open_loop" if block == "open_loop" else "closed_loop"):
                        continue
                    spec = (block, *spec[1:])
                    paper = PAPER_COMPARISONS["rows"].get(s, {}).get(spec[1]) if full and block != \
                        "closed_loop_disturbed" else None
                    row, verdict = _sig_row(s, plant if full else f"{plant} ({_fraction_label(f)})", spec, mlp, rnn,
                                            paper)
                    rows.append(row)
                    if verdict is not None:
                        verdicts.append((spec[3].split(" [")[0], verdict))
            if full and _is_paper_system(s):
                sentences.append(ordering_sentence(s, verdicts))
    if not rows:
        return []
    header = ["System", "Plant", "Metric", "AMPC", "Seq-AMPC", "Seq-AMPC − AMPC [95 % interval]",
              "paper AMPC / Seq-AMPC (diff.)", "tex", "ordering", "from; src"]
    return (["## Seq-AMPC vs AMPC: differences with 95% intervals", "", _SIG_TEXT.format(**SIG_BOOTSTRAP), ""]
            + _table(header, rows) + [""] + [f"- {x}" for x in sentences] + ([""] if sentences else []))


def _pick(entries: list[EvalEntry]) -> EvalEntry:
    """Seed 0 if present, else the smallest seed."""
    return next((e for e in entries if e.seed == 0), entries[0])


def _learning_curve_lines(s: str, groups, fig_dir: Path, rel, notes: list[str]) -> list[str]:
    """System ``s``'s learning-curve figure: per policy the group of the largest data fraction, seed 0 (else the
    smallest seed); Markdown lines (image and caption), or none."""
    from seqampc.evaluation.figures import learning_curves

    sets, bests, used = [], [], []
    for p in _order({p for (s2, p, _f) in groups if s2 == s}, _POLICY_ORDER):
        f = max(f for (s2, p2, f) in groups if (s2, p2) == (s, p))
        e = _pick(groups[(s, p, f)])
        cpath = e.dir / "curves.json"
        if not cpath.is_file():
            notes.append(f"{_sys_name(s)} {_pol_name(p)}: {rel(cpath)} missing, no learning curve drawn.")
            continue
        try:
            rows = json.loads(cpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            notes.append(f"{rel(cpath)}: unreadable ({exc}); no learning curve drawn.")
            continue
        lab = e.label + ("" if math.isclose(f, 1.0) else f" {_fraction_label(f)}")
        sets.append((lab, rows))
        bests.append(_get(e.metrics, "training", "best_epoch"))
        used.append(e)
    if not sets:
        return []
    try:
        png = learning_curves(sets, fig_dir / f"{s}_learning_curves.png",
                              title=f"{_sys_name(s)}: learning curves", best_epochs=bests)
    except SeqampcError as exc:
        notes.append(f"{_sys_name(s)} learning curves not drawn: {exc}")
        return []
    src = ", ".join(f"{e.id} (seed {e.seed})" for e in used)
    return [f"![{_sys_name(s)} learning curves]({rel(png)})", "",
            (f"*Learning curves, {_sys_name(s)}: validation (solid) and training (dashed) loss; circle: "
             f"best epoch (restored weights). From the curves.json of {src}.*"), ""]


def _scaling_lines(s: str, groups, fig_dir: Path, rel) -> list[str]:
    """System ``s``'s data-scaling figures: learning curves by training-set fraction of each policy with
    several fractions; Markdown lines."""
    from seqampc.evaluation.figures import learning_curves

    lines = []
    for p in _order({p for (s2, p, _f) in groups if s2 == s}, _POLICY_ORDER):
        fr = sorted((f for (s2, p2, f) in groups if (s2, p2) == (s, p)), reverse=True)
        if len(fr) < 2:
            continue
        sets, bests, used = [], [], []
        for f in fr:
            e = _pick(groups[(s, p, f)])
            cpath = e.dir / "curves.json"
            try:
                rows = json.loads(cpath.read_text())
            except (OSError, json.JSONDecodeError):
                continue  # a missing or unreadable curves.json just leaves that fraction out of this figure
            if rows:
                sets.append((_fraction_label(f), rows))
                bests.append(_get(e.metrics, "training", "best_epoch"))
                used.append(e)
        if len(sets) >= 2:
            png = learning_curves(sets, fig_dir / f"{s}_{p}_scaling_curves.png",
                                  title=f"{_sys_name(s)} {_pol_name(p)}: training-set fraction",
                                  best_epochs=bests)
            lines += [f"![{_sys_name(s)} {_pol_name(p)} scaling]({rel(png)})", "",
                      (f"*Learning curves by training-set fraction, {_sys_name(s)} {_pol_name(p)} "
                       f"({', '.join(e.id for e in used)}).*"), ""]
    return lines


def _trajectory_lines(s: str, groups, fig_dir: Path, rel, notes: list[str]) -> list[str]:
    """System ``s``'s trajectory figure (Seq-AMPC preferred, largest fraction, seed 0): re-rendered from the
    evaluation's ``rollouts.npz``, else copied from its PNG; Markdown lines, or none."""
    from seqampc.evaluation.figures import trajectory_caption, trajectory_figure

    pols = _order({p for (s2, p, _f) in groups if s2 == s}, ("rnn", "mlp"))
    p = pols[0]
    f = max(f for (s2, p2, f) in groups if (s2, p2) == (s, p))
    e = _pick(groups[(s, p, f)])
    npz = e.dir / "rollouts.npz"
    target = fig_dir / f"{s}_trajectory.png"
    how = None
    if npz.is_file():
        try:
            trajectory_figure(e.metrics["system_config"], npz, target,
                              title=f"{_sys_name(s)}, {e.label}: naive vs safe (example 0)")
            how = f"Re-rendered from {rel(npz)}"
        except (SeqampcError, KeyError) as exc:
            notes.append(f"{rel(npz)}: trajectory figure not re-rendered ({exc}).")
    if how is None:
        name = _get(e.metrics, "figures", "trajectory")
        src_png = e.dir / name if name else None
        if src_png is not None and src_png.is_file():
            shutil.copyfile(src_png, target)
            how = f"Copied from {rel(src_png)}"
        else:
            notes.append(f"{_sys_name(s)}: no rollouts.npz or trajectory figure in {rel(e.dir)}; "
                         f"no trajectory figure.")
            return []
    try:
        from seqampc.systems import from_config

        what = trajectory_caption(from_config(e.metrics["system_config"]))
    except (SeqampcError, KeyError, TypeError):
        what = "naive (orange) vs safe wrapped (blue) closed loop, red cross at the naive's first violation"
    return [f"![{_sys_name(s)} trajectory]({rel(target)})", "",
            (f"*{_sys_name(s)}, {e.label} ({e.id}, seed {e.seed}): {what}; grey: steps in which the safe "
             f"candidate was applied. {how}.*"), ""]


def _figures(groups, out_dir: Path, report_dir: Path, notes: list[str]) -> list[str]:
    """The report's "Figures" section: per system its learning curves, data-scaling curves and trajectory
    (PNGs written to ``out_dir``, linked relative to ``report_dir``); problems go to ``notes``."""
    out = []

    def rel(p):
        return Path(os.path.relpath(p, report_dir)).as_posix()

    for s in _order({s for (s, _p, _f) in groups}, _SYSTEM_ORDER):
        lines = (_learning_curve_lines(s, groups, out_dir, rel, notes) + _scaling_lines(s, groups, out_dir, rel)
                 + _trajectory_lines(s, groups, out_dir, rel, notes))
        if lines:
            out += [f"### {_sys_name(s)}", ""] + lines
    return (["## Figures", ""] + out) if out else []


def _sources(entries: list[EvalEntry], report_dir: Path) -> list[str]:
    rows = []
    details = []
    for e in entries:
        m = e.metrics
        prov = m.get("provenance") or {}
        cmd = m.get("command") or prov.get("command") or prov.get("argv")
        if isinstance(cmd, list):
            cmd = " ".join(str(c) for c in cmd)
        rows.append([e.id, f"`{Path(os.path.relpath(e.metrics_path, report_dir)).as_posix()}`", e.system, e.policy,
                     str(e.seed), _fraction_label(e.fraction), f"`{m.get('run', _DASH)}`", f"`{m.get('data', _DASH)}`",
                     str(prov.get("git_commit", _DASH)), str(prov.get("date", _DASH)),
                     str(prov.get("machine", _DASH)), f"`{cmd}`" if cmd else "not recorded"])
        cfg = m.get("eval_config")
        if cfg:
            details.append(f"- {e.id} eval_config: `{json.dumps(cfg, sort_keys=True, separators=(',', ':'))}`")
        vers = prov.get("versions")
        if vers:
            details.append(f"- {e.id} versions: " + ", ".join(f"{k} {v}" for k, v in vers.items()))
        content = m.get("content")  # the content identity of its data and design (evaluations since #25)
        if isinstance(content, dict):
            data = [f"{split} {r.get('content_hash')}" for split, recs in
                    (("test", content.get("test")), ("train", (content.get("run") or {}).get("train")))
                    for r in (recs or [])]
            details.append(f"- {e.id} content: design {content.get('design_hash')}, " + ", ".join(data))
    header = ["id", "metrics file", "system", "policy", "seed", "data", "run", "test data", "git commit", "date",
              "machine", "command"]
    return (["## Sources", "",
             ("Every number above comes from these files (column *src* of the tables; paths relative to this "
             "report)." + (" Paper numbers: `seqampc.evaluation.report.PAPER`."
                          if any(_is_paper_system(e.system) for e in entries) else "")), ""]
            + _table(header, rows) + [""] + details + [""])


def _unique(entries) -> list[EvalEntry]:
    """``entries`` without repeats of a metrics file (first occurrence kept)."""
    seen, unique = set(), []
    for e in entries:
        key = e.metrics_path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(e)
    return unique


def _coverage_notes(groups, entries: list[EvalEntry]) -> list[str]:
    """The report's notes on what the evaluations cover: systems without paper numbers, (system, policy) pairs
    missing or only trained on a fraction, seeds repeated within a group, several system configs of one system."""
    notes: list[str] = []
    present = {(s, p) for (s, p, _f) in groups}
    full = {(s, p) for (s, p, f) in groups if math.isclose(f, 1.0)}
    evaluated = _order({s for (s, _p, _f) in groups}, _SYSTEM_ORDER)
    for s in evaluated:  # only the systems evaluated here: a report on one system does not list the others
        if not _is_paper_system(s):
            notes.append(f"{_sys_name(s)} is not one of the paper's benchmarks: its rows have no paper numbers.")
        for p in _POLICY_ORDER:
            if (s, p) not in present:
                notes.append(f"{_sys_name(s)} / {_pol_name(p)}: no evaluation given; not shown.")
            elif (s, p) not in full and _is_paper_system(s):
                notes.append(f"{_sys_name(s)} / {_pol_name(p)}: only trained on a fraction of the data; its rows "
                             f"have no paper numbers beside them.")
    for (s, p, f), es in groups.items():
        seeds = [e.seed for e in es]
        dup = sorted({x for x in seeds if seeds.count(x) > 1})
        if dup:
            notes.append(f"{_sys_name(s)} / {_pol_name(p)} / {_fraction_label(f)}: seed(s) {dup} appear in several "
                         f"EVAL directories ({_src(es)}; different test data?); they are aggregated as if seeds.")
    for s in {k[0] for k in groups}:
        cfgs = {json.dumps(e.metrics.get("system_config"), sort_keys=True) for e in entries if e.system == s}
        if len(cfgs) > 1:
            notes.append(f"{_sys_name(s)}: the evaluations use {len(cfgs)} different system configs "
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


def _split_protocols(entries: list[EvalEntry]) -> tuple[list[EvalEntry], dict[str, list[EvalEntry]]]:
    """The entries of the main protocol (``paper`` when present, else the first one given) and ``{protocol:
    entries}`` of the others: each protocol's evaluations are aggregated only among themselves."""
    by: dict[str, list[EvalEntry]] = {}
    for e in entries:
        by.setdefault(e.protocol, []).append(e)
    main = "paper" if "paper" in by else next(iter(by))
    return by.pop(main), by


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
    pr = e.metrics.get("protocol") or {"gate": _get(e.metrics, "eval_config", "gate") or "strict",
                                       "check": "tightened", "check_kinds": "all", "first_candidate": "shifted",
                                       "intervention": "intervention_rollouts_pct"}
    kinds = pr.get("check_kinds")
    kinds = ", ".join(kinds) if isinstance(kinds, list) else str(kinds)
    scen = f"system preset {pr['test_preset']!r}" if pr.get("test_preset") else "the study's own"
    return (f"gate {pr.get('gate')}, {pr.get('check')} check of the {kinds} rows (tol {pr.get('tol', _DASH)}), "
            f"first candidate {pr.get('first_candidate')}, test scenarios {scen}, headline {pr.get('intervention')}")


def _mean(entries, *path) -> float | None:
    vals = [float(v) for v in (_get(e.metrics, *path) for e in entries) if _finite(v)]
    return float(np.mean(vals)) if vals else None


def _pair_key(key, entries) -> tuple:
    """Group key of the protocol comparison: the variant's gate belongs to its protocol, so a run's evaluations
    pair up by its training (policy and :attr:`EvalEntry.train_levers`) and fraction."""
    s, p, f = key
    lev = entries[0].train_levers
    return s, p.split(_VARIANT, 1)[0] + (f"{_VARIANT}{lev}" if lev else ""), f


def _why(name: str, moves: list[str], a_es, b_es, tags) -> str:
    """One bullet: the large moves of group ``name`` and the measured inputs of a sentence "why"."""
    reasons = []
    for k in ("state", "terminal", "cost"):
        ra, rb = _mean(a_es, "closed_loop", "reasons_pct", k), _mean(b_es, "closed_loop", "reasons_pct", k)
        reasons.append(f"{k} {_fmt(ra)} → {_fmt(rb)}")
    viol = []
    for which in ("wrapped", "naive"):
        keys = {k for e in b_es for k in (_get(e.metrics, "closed_loop", f"{which}_violations_pct") or {})}
        top = sorted(((k, _mean(b_es, "closed_loop", f"{which}_violations_pct", k)) for k in keys),
                     key=lambda kv: -(kv[1] or 0))
        viol.append(f"{which} " + (", ".join(f"{k} {v:.1f}" for k, v in top if v) or "none"))
    return (f"- **{name}**: {'; '.join(moves)}. Measured with {tags[0]} {_settings(a_es[0])}; {tags[1]} "
            f"{_settings(b_es[0])}. Reasons for the safe candidate [% intervention steps] {tags[0]} → {tags[1]}: "
            f"{', '.join(reasons)}. Constraints violated under {tags[1]} [% rollouts]: {'; '.join(viol)}.")


def _fmt(v) -> str:
    return _DASH if v is None else f"{v:.1f}"


def _protocol_comparison(groups, other, tags) -> list[str]:
    """The (a) vs (b) table (seed means, nominal plant) and, for each group with a move of at least
    :data:`_LARGE_MOVE` points, the bullet of :func:`_why`."""
    a_by = {_pair_key(k, es): es for k, es in groups.items()}
    rows, bullets = [], []
    for key, b_es in other.items():
        pk = _pair_key(key, b_es)
        a_es = a_by.get(pk)
        if a_es is None:
            continue
        s, p, f = pk
        row, moves = [_sys_name(s), _pol_name(p), _fraction_label(f), f"{_seeds(a_es)} / {_seeds(b_es)}"], []
        for path, col in _COMPARED:
            va, vb = _mean(a_es, *path), _mean(b_es, *path)
            d = None if va is None or vb is None else vb - va
            row.append(f"{_fmt(va)} → {_fmt(vb)}" + ("" if d is None else f" ({d:+.1f})"))
            if d is not None and abs(d) >= _LARGE_MOVE:
                moves.append(f"{col} {_fmt(va)} → {_fmt(vb)} ({d:+.1f})")
        rows.append(row + [f"{_src(a_es)} / {_src(b_es)}"])
        if moves:
            bullets.append(_why(f"{_sys_name(s)} / {_pol_name(p)}", moves, a_es, b_es, tags))
    if not rows:
        return []
    header = ["System", "Policy", "Data", f"Seeds {tags[0]} / {tags[1]}"] + [f"{c} [%]" for _, c in _COMPARED]
    text = (f"Seed means, nominal plant, {tags[0]} → {tags[1]} (difference in points). The same trained runs; only "
            f"the measurement differs (and, where the protocol names one, the test scenarios).")
    large = ([f"Differences of at least {_LARGE_MOVE:g} points, with what each protocol measured them with:", ""]
             + bullets if bullets else [f"No difference reaches {_LARGE_MOVE:g} points."])
    return ([f"### {tags[0]} vs {tags[1]}", "", text, ""] + _table(header + ["src"], rows) + [""] + large + [""])


def _protocol_sections(groups, others: dict, main: str) -> list[str]:
    """Per protocol besides the main one: its section with Tables 1, 2, 2b and 4 of its evaluations and the
    comparison with the main protocol (:func:`_protocol_comparison`)."""
    out = []
    for proto, og in others.items():
        tags = (_tag(main), _tag(proto))
        t2, t2b = _table2(og)
        first = next(iter(og.values()))[0]
        out += ([f"## Protocol {tags[1]}: `--protocol {proto}`", "",
                 (f"The tables above are protocol {tags[0]} (`--protocol {main}`); these are the same runs evaluated "
                  f"with `seqampc evaluate --protocol {proto}` (README \"Evaluation protocols\"): {_settings(first)}. "
                  f"The paper columns are the published numbers, as above."), ""]
                + _retitle(_table1(og), tags[1]) + _retitle(t2, tags[1]) + _retitle(t2b, tags[1])
                + _retitle(_table4(og), tags[1]) + _protocol_comparison(groups, og, tags))
    return out


def _variant_notes(groups) -> list[str]:
    """A note naming the rows that are not the paper's method (the improved controller), if any."""
    names = [_pol_name(p) for (s, p, _f) in groups if _VARIANT in p]
    if not names:
        return []
    return [(f"Rows \"Safe Seq-AMPC + ...\" are not the paper's method: Seq-AMPC trained and/or wrapped with the "
             f"levers named (TrainConfig loss fields recorded in the run identity; DAgger rounds of "
             f"`seqampc aggregate`; a cost gate other than the paper's strict one), e.g. {names[0]}; they have "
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
        SeqampcError: no directories given, or a directory without a readable ``metrics.json``.
    """
    from seqampc.utils.io import atomic_write_text
    from seqampc.utils.provenance import provenance

    eval_dirs = [eval_dirs] if isinstance(eval_dirs, (str, os.PathLike)) else list(eval_dirs)
    if not eval_dirs:
        raise SeqampcError("build_report needs at least one EVAL directory (written by `seqampc evaluate`)")
    entries, rest = _split_protocols(_unique(load_eval(d) for d in eval_dirs))
    main = entries[0].protocol
    out_md = Path(out_md)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    report_dir = out_md.parent
    groups = _group(entries)
    others = {proto: _group(es) for proto, es in rest.items()}
    entries = [e for g in (groups, *others.values()) for es in g.values() for e in es]
    for k, e in enumerate(entries, 1):
        e.id = f"M{k}"

    notes = _coverage_notes(groups, [e for es in groups.values() for e in es]) + _variant_notes(groups)
    if others:
        notes.insert(0, f"Tables 1-5 are protocol {_tag(main)} (`--protocol {main}`); section *Protocol "
                        f"{_tag(next(iter(others)))}* repeats Tables 1, 2, 2b and 4 under the other protocol and "
                        f"compares the two.")
    t1 = _table1(groups)
    t2, t2b = _table2(groups)
    t3 = _table3(groups, notes)
    t4 = _table4(groups)
    t4 += _table4b(groups)  # safety-driven vs cost-only interventions, beside the cost ratio
    t5 = _table5(groups)
    sig = _significance_section(groups)  # Seq-AMPC vs AMPC with intervals over seeds and test points
    figs = _figures(groups, report_dir / "figures", report_dir, notes)

    if title is None:
        names = ", ".join(dict.fromkeys(_sys_name(s) for (s, _p, _f) in groups))
        title = ("Safe Seq-AMPC reproduction: evaluation report" if _with_paper(groups)
                 else f"Safe Seq-AMPC evaluation report: {names}")
    prov = provenance()
    lines = [f"# {title}", "",
             (f"Generated {prov['date']} by seqampc {prov['versions'].get('seqampc')} (git {prov['git_commit']}) from "
             f"{len(entries)} evaluation(s). AMPC = MLP policy (`mlp`), Seq-AMPC = RNN policy (`rnn`)."), "",
             ("Cells: one seed -> value [95 % interval] (Wilson for percentages, normal approximation for means); "
             "several seeds -> mean ± sample std over seeds (column *Seeds*: how many, and their ids), with *n* "
             "the pooled count; a cell with its own *(n = k)* comes from k samples instead of the row's *n*. "
             "*Train samples*: the training-set size and its fraction of the full set; *Epochs*: epochs trained. "
             + ("*paper ...*: the published number (full training data only; Table 3: the paper's fractions). "
                if _with_paper(groups) else "")
             + "*src*: the metrics files (see Sources)."), ""]
    if notes:
        lines += ["**Notes**", ""] + [f"- {n}" for n in notes] + [""]
    lines += (t1 + t2 + t2b + t3 + t4 + t5 + sig + _protocol_sections(groups, others, main) + figs
              + _sources(entries, report_dir))
    atomic_write_text(out_md, "\n".join(lines).rstrip() + "\n")
    return ReportResult(path=out_md, metrics_files=tuple(e.metrics_path for e in entries), notes=tuple(notes))
