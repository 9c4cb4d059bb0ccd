"""The evaluators a :class:`~seqampc.systems.base.System` derives from its one model definition.

:class:`ComponentModel` (``system.components(ops)``: the component functions with any math namespace),
:class:`NumpyModel` (``system.numpy``: batched NumPy without input validation, NaN in -> NaN out) and
:class:`CasadiModel` (``system.casadi``: ``casadi.Function`` objects and their Jacobians). The checked NumPy and
the PyTorch evaluators are methods of :class:`~seqampc.systems.base.System` itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from seqampc.systems.ops import CASADI, NUMPY, Ops

if TYPE_CHECKING:
    from seqampc.systems.base import System

__all__ = ["CasadiModel", "ComponentModel", "NumpyModel"]


class ComponentModel:
    """The component functions of a :class:`System` with one math namespace ``ops``: lists of scalar components
    in (``x`` ``nx`` entries, ``u`` ``nu``, ``p`` ``n_p``; CasADi symbols, arrays or tensors), lists out. This is
    the form every evaluator (:attr:`System.casadi`, :attr:`System.numpy`, the PyTorch functions) is built from;
    a caller with its own namespace (e.g. a NaN-propagating CasADi one) evaluates the same model through it."""

    def __init__(self, system: System, ops: Ops) -> None:
        self.system, self.ops = system, ops

    def step(self, x: Sequence, u: Sequence, p: Sequence) -> list:
        """One sampling period, input held: ``nx`` components."""
        return self.system._step(x, u, p, self.ops)

    def rhs(self, x: Sequence, u: Sequence, p: Sequence) -> list:
        """``dx/dt``: ``nx`` components."""
        return self.system._rhs(x, u, p, self.ops)

    def constraints(self, x: Sequence, u: Sequence, p: Sequence) -> list:
        """Untightened ``g(x, u, p)``: ``n_g`` components (``<= 0`` satisfied)."""
        return self.system._constraints(x, u, p, self.ops)

    def stage_cost(self, x: Sequence, u: Sequence, p: Sequence) -> Any:
        """Stage cost ``l(x, u, p)``: one scalar."""
        return self.system._stage_cost(x, u, p, self.ops)

    def reference(self, p: Sequence) -> tuple[list, list]:
        """Set point ``(x_ref, u_ref)``: ``nx`` and ``nu`` components."""
        return self.system._reference(p, self.ops)

    def terminal_equalities(self, x: Sequence, p: Sequence) -> list:
        """``h(x)`` of the safe-stop terminal set (empty list for an ellipsoid)."""
        return self.system._terminal_equalities(x, p, self.ops)

    def hold_input(self, x: Sequence, p: Sequence) -> list:
        """Terminal controller of a safe-stop system: ``nu`` components."""
        return self.system._hold_input(x, p, self.ops)


class NumpyModel:
    """NumPy evaluators of a :class:`System` **without input validation** (``system.numpy``).

    Same functions and shapes as the checked ``system.step``, ``constraints``, ... (batched over the broadcast
    leading dims: ``x [..., nx]``, ``u [..., nu]``, ``p [..., n_p]``, ``p=None`` for ``n_p == 0``), and the same
    values bit for bit on valid input, but nothing is checked or converted: NaN and inf propagate (NaN in -> NaN
    out) instead of raising, and a wrong shape fails wherever NumPy notices it. For the admissibility checks,
    plant simulation and evaluation of proposals that may be non-finite. Floating-point warnings are the caller's
    (the checks wrap calls in ``np.errstate(all="ignore")``).
    """

    def __init__(self, system: System) -> None:
        self.system = system

    # shared by the checked evaluators (which validate first) and the unchecked methods below
    @staticmethod
    def _split(a: np.ndarray) -> list:
        return [a[..., i] for i in range(a.shape[-1])]

    @staticmethod
    def _stack(comps: list, batch: tuple) -> np.ndarray:
        if not comps:
            return np.zeros(batch + (0,))
        return np.stack([np.broadcast_to(np.asarray(c, dtype=float), batch) for c in comps], axis=-1)

    def _stacked(self, fn, batch: tuple, *arrays) -> np.ndarray:
        return self._stack(fn(*[self._split(a) for a in arrays], NUMPY), batch)

    def _scalar(self, fn, batch: tuple, *arrays) -> np.ndarray:
        c = fn(*[self._split(a) for a in arrays], NUMPY)
        return np.broadcast_to(np.asarray(c, dtype=float), batch).copy()

    def _args(self, x, u, p) -> tuple:
        """Arrays as given (no dtype conversion), ``p`` empty when None, and the broadcast batch shape."""
        arrays = [np.asarray(x)] + ([] if u is None else [np.asarray(u)])
        pa = np.zeros(arrays[0].shape[:-1] + (0,)) if p is None else np.asarray(p)
        return arrays + [pa], np.broadcast_shapes(*(a.shape[:-1] for a in arrays + [pa]))

    def step(self, x, u, p=None) -> np.ndarray:
        """One sampling period of the nominal model ``[..., nx]``."""
        arrays, batch = self._args(x, u, p)
        return self._stacked(self.system._step, batch, *arrays)

    def rhs(self, x, u, p=None) -> np.ndarray:
        """Continuous-time right-hand side ``dx/dt`` ``[..., nx]``."""
        arrays, batch = self._args(x, u, p)
        return self._stacked(self.system._rhs, batch, *arrays)

    def constraints(self, x, u, p=None) -> np.ndarray:
        """Untightened constraint values ``g(x, u, p) [..., n_g]`` (NaN where an input is NaN)."""
        arrays, batch = self._args(x, u, p)
        return self._stacked(self.system._constraints, batch, *arrays)

    def stage_cost(self, x, u, p=None) -> np.ndarray:
        """Stage cost ``l(x, u, p) [...]``."""
        arrays, batch = self._args(x, u, p)
        return self._scalar(self.system._stage_cost, batch, *arrays)

    def reference(self, p=None) -> tuple[np.ndarray, np.ndarray]:
        """Set point ``(x_ref [..., nx], u_ref [..., nu])`` for scenario ``p [..., n_p]``."""
        pa = np.zeros((0,)) if p is None else np.asarray(p)
        xr, ur = self.system._reference(self._split(pa), NUMPY)
        return self._stack(xr, pa.shape[:-1]), self._stack(ur, pa.shape[:-1])

    def terminal_equalities(self, x, p=None) -> np.ndarray:
        """``h(x) [..., n_h]`` of the safe-stop terminal set (``[..., 0]`` for an ellipsoid)."""
        arrays, batch = self._args(x, None, p)
        return self._stacked(self.system._terminal_equalities, batch, *arrays)

    def hold_input(self, x, p=None) -> np.ndarray:
        """Terminal controller ``K_f(x)`` of a safe-stop system ``[..., nu]``."""
        arrays, batch = self._args(x, None, p)
        return self._stacked(self.system._hold_input, batch, *arrays)

    def rollout(self, x0, U, p=None) -> np.ndarray:
        """Open-loop simulation ``x0 [..., nx]``, ``U [..., T, nu]`` -> ``X [..., T+1, nx]`` (``p`` broadcast to
        the batch of ``x0``)."""
        U = np.asarray(U)
        xs = [np.asarray(x0)]
        for k in range(U.shape[-2]):
            xs.append(self.step(xs[-1], U[..., k, :], p))
        return np.stack(xs, axis=-2)


class CasadiModel:
    """CasADi functions of a :class:`System`: ``step(x,u,p)``, ``rhs``, ``g``, ``cost``, ``ref``, ``h``, ``hold``.

    Every function takes column vectors ``x (nx)``, ``u (nu)``, ``p (n_p)`` (``p`` is empty for ``n_p == 0``).
    """

    def __init__(self, system: System) -> None:
        s = system
        x = ca.SX.sym("x", s.nx)
        u = ca.SX.sym("u", s.nu)
        p = ca.SX.sym("p", s.n_p)
        xs, us, ps = ca.vertsplit(x), ca.vertsplit(u), ca.vertsplit(p) if s.n_p else []
        vc = lambda comps: ca.vertcat(*[ca.SX(c) if not isinstance(c, ca.SX) else c for c in comps])
        self.x, self.u, self.p = x, u, p
        self.step = ca.Function("step", [x, u, p], [vc(s._step(xs, us, ps, CASADI))], ["x", "u", "p"], ["x_next"])
        self.rhs = ca.Function("rhs", [x, u, p], [vc(s._rhs(xs, us, ps, CASADI))], ["x", "u", "p"], ["xdot"])
        self.g = ca.Function("g", [x, u, p], [vc(s._constraints(xs, us, ps, CASADI))], ["x", "u", "p"], ["g"])
        self.cost = ca.Function("cost", [x, u, p], [s._stage_cost(xs, us, ps, CASADI)], ["x", "u", "p"], ["l"])
        xr, ur = s._reference(ps, CASADI)
        self.ref = ca.Function("ref", [p], [vc(xr), vc(ur)], ["p"], ["x_ref", "u_ref"])
        h = s._terminal_equalities(xs, ps, CASADI)
        self.h = ca.Function("h", [x, p], [vc(h) if h else ca.SX(0, 1)], ["x", "p"], ["h"])
        if s.terminal == "stop":
            self.hold = ca.Function("hold", [x, p], [vc(s._hold_input(xs, ps, CASADI))], ["x", "p"], ["u"])
        else:
            self.hold = None
        self.A = ca.Function("A", [x, u, p], [ca.jacobian(self.step(x, u, p), x)], ["x", "u", "p"], ["A"])
        self.B = ca.Function("B", [x, u, p], [ca.jacobian(self.step(x, u, p), u)], ["x", "u", "p"], ["B"])
        self.dg = ca.Function(
            "dg", [x, u, p], [ca.jacobian(self.g(x, u, p), x), ca.jacobian(self.g(x, u, p), u)], ["x", "u", "p"],
            ["dg_dx", "dg_du"],
        )

