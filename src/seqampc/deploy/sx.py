"""The NaN-faithful SX pieces of the compiled safety step (:mod:`seqampc.deploy.filter`).

CasADi's ``fmin``/``fmax`` drop a NaN operand; the compiled filter must propagate it instead, so that a non-finite
proposal is rejected exactly as the NumPy filter rejects it. These helpers (the algebra :class:`_SXAlgebra` the
filter evaluates :class:`~seqampc.design.tube.TubeProblem`'s rows over, the model's functions as call nodes) are
private to the deploy package.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from seqampc.systems.base import CasadiOps, System

_DBL_MAX = float(np.finfo(float).max)

# --------------------------------------------------------------------------------------------------------------
# NaN-faithful symbolic helpers
# --------------------------------------------------------------------------------------------------------------
def _finite(a):
    """1 iff ``a`` is finite (false for NaN and +-inf); never simplified away by SX."""
    return ca.fabs(a) <= _DBL_MAX


def _not_nan(a):
    return ca.logic_or(a <= _DBL_MAX, a > _DBL_MAX)


def _all(flags):
    out = ca.SX(1)
    for f in flags:
        out = ca.logic_and(out, f)
    return out


def _nan_if_not(cond, a):
    """``a`` where ``cond`` holds, NaN elsewhere (``if_else`` never mixes the two branches: ``c?a:0 + !c?b:0``)."""
    return ca.if_else(cond, a, ca.SX(np.nan))


class _NanFaithfulCasadiOps(CasadiOps):
    """CasADi math namespace whose ``fmin``/``fmax``/``clip`` propagate NaN like NumPy's ``minimum``/``maximum``."""

    @staticmethod
    def fmin(a, b):
        return _nan_if_not(ca.logic_and(_not_nan(a), _not_nan(b)), ca.fmin(a, b))

    @staticmethod
    def fmax(a, b):
        return _nan_if_not(ca.logic_and(_not_nan(a), _not_nan(b)), ca.fmax(a, b))

    @staticmethod
    def clip(a, lo, hi):
        return _NanFaithfulCasadiOps.fmin(_NanFaithfulCasadiOps.fmax(a, lo), hi)


NAN_FAITHFUL = _NanFaithfulCasadiOps()
"""The CasADi namespace used to build ``safe_step`` (NaN propagation as in NumPy)."""


def _sx(c):
    return c if isinstance(c, ca.SX) else ca.SX(float(c))


def _matvec(M: np.ndarray, xs: list) -> list:
    """``M @ x`` on component lists; where ``M`` has zeros the entry is NaN if NumPy's ``0 * x_j`` would be."""
    out = []
    for i in range(M.shape[0]):
        acc = ca.SX(0)
        zero_cols = []
        for j in range(M.shape[1]):
            m = float(M[i, j])
            if m != 0.0:
                acc = acc + m * xs[j]
            else:
                zero_cols.append(xs[j])
        if zero_cols:
            acc = _nan_if_not(_all([_finite(z) for z in zero_cols]), acc)
        out.append(acc)
    return out


def _quad(d: list, W: np.ndarray):
    total = ca.SX(0)
    for i in range(len(d)):
        for j in range(len(d)):
            w = float(W[i, j])
            if w != 0.0:
                total = total + w * d[i] * d[j]
    return total


# --------------------------------------------------------------------------------------------------------------
# the symbolic safety step
# --------------------------------------------------------------------------------------------------------------
class _SXAlgebra:
    """The :class:`~seqampc.design.tube.TubeProblem` algebra on SX component lists, NaN-faithful: the system's
    component functions evaluated with :data:`NAN_FAITHFUL`, matrix products that poison the entries NumPy's
    ``0 * inf`` would make NaN, and NaN-propagating clipping. With ``calls`` (:func:`_model_calls`) the model step,
    the constraints and the stage cost are call nodes of SX functions (one copy each in the generated C)."""

    def __init__(self, system: System, calls: dict | None = None) -> None:
        self.m = system.components(NAN_FAITHFUL)
        self.calls = calls

    @staticmethod
    def matvec(M, xs):
        return _matvec(np.asarray(M, dtype=float), xs)

    @staticmethod
    def add(a, b):
        return [x + y for x, y in zip(a, b)] if isinstance(a, list) else a + b

    @staticmethod
    def sub(a, b):
        return [x - y for x, y in zip(a, b)] if isinstance(a, list) else a - b

    @staticmethod
    def cat(parts):
        return [c for part in parts for c in part]

    @staticmethod
    def clip(u, lo, hi):  # np.minimum(np.maximum(u, lo), hi): +-inf bounds leave u (and NaN) as it is
        return [NAN_FAITHFUL.fmin(NAN_FAITHFUL.fmax(u[i], _sx(lo[i])), _sx(hi[i])) for i in range(len(u))]

    @staticmethod
    def relu(a):
        return [NAN_FAITHFUL.fmax(c, 0.0) for c in a]

    @staticmethod
    def total(a):
        out = ca.SX(0)
        for c in a:
            out = out + c
        return out

    @staticmethod
    def absolute(a):
        return [ca.fabs(c) for c in a]

    @staticmethod
    def const(a, like=None):
        return [float(c) for c in np.ravel(a)] if np.ndim(a) else float(a)

    @staticmethod
    def quad(e, W):
        return _quad(e, np.asarray(W, dtype=float))

    def _call(self, name, *args):
        return ca.vertsplit(self.calls[name](*[ca.vertcat(*a) if a else ca.SX(0, 1) for a in args]))

    def ref(self, ps):
        xr, ur = self.m.reference(ps)
        return [_sx(c) for c in xr], [_sx(c) for c in ur]

    def step(self, x, u, ps):
        if self.calls:
            return self._call("step", x, u, ps)
        return [_sx(c) for c in self.m.step(x, u, ps)]

    def g(self, x, u, ps):
        if self.calls:
            return self._call("g", x, u, ps)
        return [_sx(c) for c in self.m.constraints(x, u, ps)]

    def hold(self, x, ps):
        return [_sx(c) for c in self.m.hold_input(x, ps)]

    def h(self, x, ps):
        return [_sx(c) for c in self.m.terminal_equalities(x, ps)]

    def stage_cost(self, x, u, ps):
        if self.calls:
            return self._call("l", x, u, ps)[0]
        return _sx(self.m.stage_cost(x, u, ps))

    @staticmethod
    def finite_or_zero(xs):
        finite = _all([_finite(a) for a in xs])
        return [ca.if_else(finite, a, 0.0) for a in xs], finite

    @staticmethod
    def nan_unless(finite, a):
        return [_nan_if_not(finite, c) for c in a]


def _syms(system: System):
    x = ca.SX.sym("x", system.nx)
    p = ca.SX.sym("p", system.n_p)
    return x, p, ca.vertsplit(x), (ca.vertsplit(p) if system.n_p else [])


_CALL = {"never_inline": True}  # kept as call nodes: the generated C has one copy of each piece, not N


def _model_calls(system: System) -> dict:
    """The NaN-faithful model step, constraints and stage cost as SX functions ``(x, u, p)``, embedded as call
    nodes (the rollout's stages call them)."""
    x, p, xs, ps = _syms(system)
    u = ca.SX.sym("u", system.nu)
    la, us = _SXAlgebra(system), ca.vertsplit(u)
    return {name: ca.Function(name, [x, u, p], [ca.vertcat(*out) if isinstance(out, list) else out], ["x", "u", "p"],
                              [name], _CALL)
            for name, out in (("step", la.step(xs, us, ps)), ("g", la.g(xs, us, ps)),
                              ("l", la.stage_cost(xs, us, ps)))}
