"""What every table of the report shares: the Markdown table syntax, the names of systems, policies and training
fractions, the first columns (*System, Policy, Train samples, Epochs, Seeds*) and the paper's cells.

Part of :mod:`seqampc.evaluation.report`.
"""

from __future__ import annotations

import math

from seqampc.evaluation.records import Measure
from seqampc.evaluation.report.entries import DASH, VARIANT, aggregate, n_total
from seqampc.evaluation.report.paper import PAPER_ROW_NAMES
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["HEAD", "epochs", "fmt", "fraction_label", "head", "n_cell", "paper_cell", "paper_epochs", "pol_name",
           "seeds", "src", "sys_name", "table", "train_samples"]


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    """The Markdown lines of a table."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def sys_name(s: str) -> str:
    """The paper's row label of system ``s`` (its own name for another system)."""
    return PAPER_ROW_NAMES.get(s, s)


def pol_name(p: str) -> str:
    """The name of a group key's policy: ``Seq-AMPC (RNN)``, or for a variant ``Safe Seq-AMPC + feasibility_weight 1
    (RNN; not the paper's method)``."""
    if VARIANT in p:
        base, levers = p.split(VARIANT, 1)
        return f"Safe {POLICY_LABELS.get(base, base)} + {levers} ({base.upper()}; not the paper's method)"
    return f"{POLICY_LABELS[p]} ({p.upper()})" if p in POLICY_LABELS else p


def fraction_label(f: float) -> str:
    """A training fraction as the paper writes it: ``1x``, ``1/4x``, else ``0.3x``."""
    if math.isclose(f, 1.0):
        return "1x"
    inv = 1.0 / f if f > 0 else float("inf")
    if math.isfinite(inv) and abs(inv - round(inv)) < 1e-6:
        return f"1/{round(inv)}x"
    return f"{f:g}x"


def src(entries) -> str:
    """The report ids of ``entries``: ``M1, M2``."""
    return ", ".join(e.id for e in entries)


def seeds(entries) -> str:
    """Count and ids of the seeds, e.g. ``2 (ids 0, 1)`` (a bare ``0`` reads as "zero seeds")."""
    ids = ", ".join(str(e.seed) for e in entries)
    return f"{len(entries)} (id{'s' if len(entries) > 1 else ''} {ids})"


def train_samples(entries, fraction: float) -> str:
    """Training-set size in samples and the fraction of the full set, e.g. ``96,000 (1x)``."""
    ns = []
    for e in entries:
        n = e.record.training.n_train
        if n is not None and n not in ns:
            ns.append(n)
    size = " / ".join(f"{n:,}" for n in ns) if ns else DASH
    return f"{size} ({fraction_label(fraction)})"


def epochs(entries) -> str:
    """Epochs trained (``training.epochs``): one seed -> the count, several -> mean ± sample std."""
    def get(e):
        ep = e.record.training.epochs
        return None if ep is None else Measure(ep)

    return aggregate(entries, get).cell(0)


HEAD = ["System", "Policy", "Train samples", "Epochs", "Seeds"]
"""The first columns of every table: what was trained on how much data for how long, over which seeds."""


def head(s: str, p: str, f: float, entries) -> list[str]:
    """The :data:`HEAD` cells of group ``(s, p, f)``."""
    return [sys_name(s), pol_name(p), train_samples(entries, f), epochs(entries), seeds(entries)]


def n_cell(entries, section_of) -> str:
    """The pooled count of the blocks ``section_of(entry)``, a dash without one."""
    n = n_total(entries, section_of)
    return DASH if n is None else str(n)


def paper_cell(v, digits: int = 1) -> str:
    """A paper number (a dash where the paper has none)."""
    return DASH if v is None else f"{v:.{digits}f}"


def paper_epochs(v) -> str:
    """The paper's epochs, given in 10^3, as a count."""
    return DASH if v is None else f"{v * 1e3:,.0f}"


def fmt(v) -> str:
    """A mean to one digit (a dash for None)."""
    return DASH if v is None else f"{v:.1f}"
