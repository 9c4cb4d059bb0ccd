"""The report's entries and their aggregation over seeds: one :class:`EvalEntry` per EVAL directory (its typed
:class:`~seqampc.evaluation.records.EvalRecord` and its id in the report), grouped by ``(system, policy,
training fraction)`` and by evaluation protocol; :func:`aggregate` collects one number over a group's seeds.

Part of :mod:`seqampc.evaluation.report` (which re-exports :class:`EvalEntry` and :func:`load_eval`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqampc.evaluation.records import EvalRecord, Measure, read_record
from seqampc.evaluation.report.paper import PAPER_ROW_NAMES
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["DASH", "POLICY_ORDER", "SYSTEM_ORDER", "VARIANT", "Agg", "EvalEntry", "aggregate", "field_of", "finite",
           "group", "group_policy", "load_entries", "load_eval", "mean", "n_total", "order", "pick", "rank",
           "split_protocols", "unique", "unrepaired_policy"]

VARIANT = "+"
"""Separates the policy and the variant in a group key's policy, e.g. ``rnn+feasibility_weight 1``."""
SYSTEM_ORDER = tuple(PAPER_ROW_NAMES)
"""The paper's systems in the order of its tables (other systems follow, by name)."""
POLICY_ORDER = tuple(POLICY_LABELS)
"""AMPC (``mlp``) before Seq-AMPC (``rnn``)."""
PAPER_LOSS = {"rnn": "mae"}
"""The imitation loss of the paper's own training per policy kind (:func:`seqampc.training.paper_recipe`: its
Seq-AMPC trains with MAE): not a lever, so the second edition's paper Seq-AMPC is not labelled a variant."""
DASH = "—"
"""A cell without a value."""


def finite(v) -> bool:
    """Whether ``v`` is a finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class EvalEntry:
    """One EVAL directory in a report: its typed metrics (``record``) and its id in the report (``M1``, ...)."""

    record: EvalRecord
    id: str = ""

    @property
    def dir(self) -> Path:
        return self.record.dir

    @property
    def metrics_path(self) -> Path:
        return self.record.path

    @property
    def system(self) -> str:
        return self.record.system

    @property
    def policy(self) -> str:
        return self.record.policy

    @property
    def seed(self) -> int:
        return self.record.seed

    @property
    def fraction(self) -> float:
        """The training fraction (``training.fraction``)."""
        return self.record.training.fraction

    @property
    def label(self) -> str:
        """The policy's name, e.g. ``Seq-AMPC`` or ``Seq-AMPC + feasibility_weight 1`` for a variant."""
        base = self.record.policy_label
        return f"{base} + {self.variant}" if self.variant else base

    @property
    def protocol(self) -> str:
        """The evaluation protocol (``protocol.name``; files written before it: ``paper``)."""
        return self.record.protocol.name

    @property
    def train_levers(self) -> str:
        """The training levers of the run, e.g. ``feasibility_weight 1`` (the record's
        :data:`~seqampc.evaluation.records.LEVER_FIELDS`; left out at their defaults) and ``DAgger (2 rounds)``
        (a policy of ``seqampc aggregate``: ``training.dagger_rounds``), '' for the paper's training (the MAE
        loss of the paper's Seq-AMPC, :data:`PAPER_LOSS`, is not a lever)."""
        parts = [f"{k} {v:g}" if finite(v) else f"{k} {v}" for k, v in self.record.levers
                 if (k, v) != ("loss", PAPER_LOSS.get(self.policy))]
        rounds = self.record.training.dagger_rounds
        if rounds:
            parts.append(f"DAgger ({rounds} round{'s' if rounds != 1 else ''})")
        return ", ".join(parts)

    @property
    def variant(self) -> str:
        """What makes this evaluation's controller not the paper's method: :attr:`train_levers`, under the
        paper protocol a cost gate other than the paper's strict one (``gate decrease (gamma 0.1)``), and the
        wrapper's repair step (``repair (1)``: ``k`` iterations, issue #28); '' for the paper's method. Rows of a variant are their own group, labelled "Safe Seq-AMPC + <variant>"."""
        gate = self.record.protocol.gate
        parts = [self.train_levers] if self.train_levers else []
        if self.protocol == "paper" and gate != "strict":
            gamma = self.record.gamma
            parts.append(f"gate {gate}" + (f" (gamma {gamma:g})" if gate == "decrease" and finite(gamma) else ""))
        if self.record.repair:
            parts.append(self.repair_label)
        return ", ".join(parts)

    @property
    def repair_label(self) -> str:
        """``repair (k)`` of a repaired evaluation, '' without repair (the last part of :attr:`variant`)."""
        return f"repair ({self.record.repair})" if self.record.repair else ""

    def closed_loop_sections(self) -> dict:
        """``{(plant, disturbance): ClosedLoop}`` of the closed-loop evaluations in this directory."""
        secs = (self.record.closed_loop, self.record.closed_loop_disturbed)
        return {(sec.plant, sec.disturbance): sec for sec in secs if sec is not None}


def load_eval(eval_dir) -> EvalEntry:
    """Read ``EVAL/metrics.json`` (``eval_dir`` may also be the metrics file itself) into an :class:`EvalEntry`
    (:func:`seqampc.evaluation.records.read_record`; bad input raises one line of SeqampcError naming it)."""
    return EvalEntry(read_record(eval_dir))


def unique(entries: Iterable[EvalEntry]) -> list[EvalEntry]:
    """``entries`` without repeats of a metrics file (first occurrence kept)."""
    seen, out = set(), []
    for e in entries:
        key = e.metrics_path.resolve()
        if key not in seen:
            seen.add(key)
            out.append(e)
    return out


def load_entries(eval_dirs) -> list[EvalEntry]:
    """The entries of the EVAL directories ``eval_dirs``, each metrics file once."""
    return unique(load_eval(d) for d in eval_dirs)


# ----------------------------------------------------------------------------------------------------------------
# grouping
# ----------------------------------------------------------------------------------------------------------------
def rank(v, preferred) -> int:
    return preferred.index(v) if v in preferred else len(preferred)


def order(values, preferred) -> list:
    """``values`` sorted: those in ``preferred`` first, in its order, then the others by value."""
    return sorted(values, key=lambda v: (rank(v, preferred), v))


def group_policy(e: EvalEntry) -> str:
    """The policy of ``e``'s group key: its policy, with ``+<variant>`` for a controller that is not the paper's."""
    return f"{e.policy}{VARIANT}{e.variant}" if e.variant else e.policy


def unrepaired_policy(e: EvalEntry) -> str:
    """:func:`group_policy` of ``e`` without its repair: the group of the same run and gate without repair."""
    v = e.variant.removesuffix(e.repair_label).removesuffix(", ")
    return f"{e.policy}{VARIANT}{v}" if v else e.policy


def group(entries: list[EvalEntry]) -> dict[tuple[str, str, float], list[EvalEntry]]:
    """``{(system, group policy, fraction): entries}`` in report order (systems, policies, fractions largest
    first), each group's entries by seed."""
    groups: dict[tuple[str, str, float], list[EvalEntry]] = {}
    for e in entries:
        key = (e.system, group_policy(e), round(e.fraction, 9))
        groups.setdefault(key, []).append(e)
    out = {}
    for s in order({k[0] for k in groups}, SYSTEM_ORDER):
        for p in order({k[1] for k in groups if k[0] == s}, POLICY_ORDER):
            for f in sorted({k[2] for k in groups if k[:2] == (s, p)}, reverse=True):
                out[(s, p, f)] = sorted(groups[(s, p, f)], key=lambda e: (e.seed, str(e.dir)))
    return out


def split_protocols(entries: list[EvalEntry]) -> tuple[list[EvalEntry], dict[str, list[EvalEntry]]]:
    """The entries of the main protocol (``paper`` when present, else the first one given) and ``{protocol:
    entries}`` of the others: each protocol's evaluations are aggregated only among themselves."""
    by: dict[str, list[EvalEntry]] = {}
    for e in entries:
        by.setdefault(e.protocol, []).append(e)
    main = "paper" if "paper" in by else next(iter(by))
    return by.pop(main), by


def pick(entries: list[EvalEntry]) -> EvalEntry:
    """Seed 0 if present, else the smallest seed."""
    return next((e for e in entries if e.seed == 0), entries[0])


# ----------------------------------------------------------------------------------------------------------------
# aggregation over seeds
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class Agg:
    """One number over the seeds of a group: the seeds' values and intervals, the pooled count."""

    values: list[float]
    cis: list
    n: int | None
    n_entries: int

    def cell(self, digits: int = 1, scale: float = 1.0, row_n: int | None = None) -> str:
        """The formatted value: one seed -> ``value [low, high]``, several -> ``mean ± sample std`` (with
        ``(k seeds)`` when fewer seeds than the group has); ``row_n``: the row's *n* -- a cell from another
        count says its own ``(n = k)``."""
        if not self.values:
            return DASH
        f = f"{{:.{digits}f}}"
        if len(self.values) == 1:
            v = self.values[0] * scale
            ci = self.cis[0]
            if ci is not None and len(ci) == 2 and all(finite(c) for c in ci):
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


def aggregate(entries: list, get: Callable[[EvalEntry], Measure | None]) -> Agg:
    """Collect the :class:`~seqampc.evaluation.records.Measure` ``get(entry)`` over the seeds of a group (seeds
    without one, or with a NaN, are left out; the count is pooled)."""
    vals, cis, ns = [], [], []
    for e in entries:
        m = get(e)
        if m is None or not finite(m.value):
            continue
        vals.append(float(m.value))
        cis.append(m.ci95)
        if m.n is not None:
            ns.append(int(m.n))
    return Agg(vals, cis, sum(ns) if ns else None, len(entries))


def field_of(section_of: Callable, key: str) -> Callable[[EvalEntry], Measure | None]:
    """Getter ``entry -> section_of(entry).<key>`` (``key`` a metrics key of the block, e.g. ``naive_safe_pct``;
    None where the block is absent)."""

    def get(e):
        sec = section_of(e)
        return None if sec is None else getattr(sec, key)

    return get


def n_total(entries, section_of: Callable) -> int | None:
    """The pooled count ``n`` of the blocks ``section_of(entry)`` (None where none has one)."""
    ns = [sec.n for sec in map(section_of, entries) if sec is not None and sec.n is not None]
    return sum(ns) if ns else None


def mean(entries, value_of: Callable) -> float | None:
    """The mean over ``entries`` of the finite numbers ``value_of(record)`` (None without any)."""
    vals = [float(v) for v in (value_of(e.record) for e in entries) if finite(v)]
    return float(np.mean(vals)) if vals else None
