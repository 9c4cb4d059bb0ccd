"""Declared simple bounds: the constraint rows of a system that bound one input or one state.

A system lists them in :meth:`System.bounds <seqampc.systems.base.System.bounds>` (default: none). Each
:class:`Bound` names its constraint row by label and says what it bounds::

    def bounds(self):
        return (*box("u", 0, -self.a_max, self.a_max, ("a<=max", "a>=-max")),
                *box("x", 1, -self.v_max, self.v_max, ("v<=max", "v>=-max")))

Row ``g_j`` of an upper bound must be ``z_i - value`` and of a lower bound ``value - z_i`` (``z`` the input
``u`` or the state ``x``): unit slope in one variable, nothing else. :func:`resolve` checks every declaration
exactly on the symbolic CasADi constraint (its Jacobian in ``(x, u, p)`` is constant with that one entry, and
its value at the origin is ``-value`` / ``value``), so a wrong declaration is one line, never a silently wrong
box. The robust OCP (:class:`seqampc.design.tube.TubeProblem`) tightens the declared input bounds stage by stage
into the box that the admissibility check, the safety filter and the training proxy clip to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["Bound", "box", "input_rows", "resolve"]

VARIABLES = ("x", "u")


@dataclass(frozen=True)
class Bound:
    """``z_i <= value`` (``upper``) or ``z_i >= value`` of ``z = var`` ("x" or "u"), expressed by the constraint
    row labelled ``row`` (``g = z_i - value`` resp. ``value - z_i``, units of ``z_i``)."""

    row: str
    var: str
    index: int
    upper: bool
    value: float


def box(var: str, index: int, lo: float, hi: float, rows: tuple[str, str]) -> tuple[Bound, Bound]:
    """``lo <= var[index] <= hi`` as two :class:`Bound`s; ``rows``: the labels of the upper and the lower row."""
    return Bound(rows[0], var, index, True, float(hi)), Bound(rows[1], var, index, False, float(lo))


def resolve(system) -> tuple[tuple[int, Bound], ...]:
    """``((row index j, bound), ...)`` of ``system.bounds()``, each checked against ``g_j`` exactly (module
    docstring); cached on the system. One-line :class:`SeqampcError` for a declaration that does not match."""
    cached = system.__dict__.get("_cached_bounds")
    if cached is not None:
        return cached
    import casadi as ca

    declared = tuple(system.bounds())
    labels = list(system.constraint_labels)
    x, u, p = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu), ca.SX.sym("p", system.n_p)
    g = system.casadi.g(x, u, p)
    z = ca.vertcat(x, u, p)
    out = []
    for b in declared:
        where = f"system {system.name}: bound on {b.var}[{b.index}] (row {b.row!r})"
        if not isinstance(b, Bound) or b.var not in VARIABLES or b.row not in labels:
            raise SeqampcError(f"system {system.name}: bounds() must return Bound entries on 'x' or 'u' naming a "
                               f"constraint label ({', '.join(labels)}); got {b!r}")
        n = system.nx if b.var == "x" else system.nu
        if not (isinstance(b.index, (int, np.integer)) and 0 <= b.index < n and np.isfinite(b.value)):
            raise SeqampcError(f"{where}: index must be in 0..{n - 1} and value finite; got {b.index!r}, {b.value!r}")
        j = labels.index(b.row)
        J = ca.jacobian(g[j], z)
        col = b.index + (system.nx if b.var == "u" else 0)
        want = np.zeros(z.numel())
        want[col] = 1.0 if b.upper else -1.0
        at0 = float(ca.Function("g0", [x, u, p], [g[j]])(np.zeros(system.nx), np.zeros(system.nu),
                                                         np.zeros(system.n_p)))
        ok = J.is_constant() and np.array_equal(np.asarray(ca.DM(J)).ravel(), want)
        if not ok or at0 != (-b.value if b.upper else b.value):
            form = f"{b.var}[{b.index}] - {b.value:g}" if b.upper else f"{b.value:g} - {b.var}[{b.index}]"
            raise SeqampcError(f"{where}: the row is not {form}; declare the bound the row expresses, or leave it "
                               f"out of bounds()")
        out.append((j, b))
    rows = [j for j, _ in out]
    if len(set(rows)) != len(rows):
        raise SeqampcError(f"system {system.name}: bounds() declares a constraint row twice")
    resolved = tuple(out)
    system.__dict__["_cached_bounds"] = resolved
    return resolved


def input_rows(system) -> tuple[tuple[int, Bound], ...]:
    """The resolved bounds on inputs (:func:`resolve`), in declaration order."""
    return tuple((j, b) for j, b in resolve(system) if b.var == "u")
