"""The algebras the robust OCP (:class:`seqampc.design.tube.TubeProblem`) is written over.

An *algebra* ``la`` is the vector operations (``matvec``, ``add``, ``sub``, ``cat``, ``clip``, ``quad``,
``relu``, ...) and the system's model (``step``, ``g``, ``hold``, ``h``, ``ref``, ``stage_cost``) in one
representation, the way :class:`~seqampc.systems.System` writes its model over ``ops``. The problem's formulas
take one and so evaluate, unchanged, on :class:`NumpyAlgebra` (batched arrays ``[..., n]``, NaN propagating: the
admissibility check and the safety wrapper), :class:`CasadiAlgebra` (CasADi column vectors: the expert's NLP),
:class:`TorchAlgebra` (batched differentiable tensors: the training loss), the NaN-faithful SX algebra of
:mod:`seqampc.deploy.filter` (component lists: the compiled safety filter) and :class:`SensitivityAlgebra`
(values with their Jacobians in the decisions: the repair step's Gauss-Newton model).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System

__all__ = ["CasadiAlgebra", "NumpyAlgebra", "Sensitive", "SensitivityAlgebra", "TorchAlgebra"]


class _ArrayAlgebra:
    """Vector sums of array-like vectors (NumPy arrays, CasADi matrices)."""

    @staticmethod
    def add(a, b):
        return a + b

    @staticmethod
    def sub(a, b):
        return a - b


class NumpyAlgebra(_ArrayAlgebra):
    """Batched NumPy vectors ``[..., n]`` with the system's unchecked model (:attr:`System.numpy`): NaN and inf
    propagate (callers silence floating-point warnings). ``p`` is ``[..., n_p]`` (empty for ``n_p == 0``)."""

    def __init__(self, system: System) -> None:
        self.system, self.m = system, system.numpy

    @staticmethod
    def matvec(M, x):
        return x @ np.asarray(M).T

    @staticmethod
    def clip(u, lo, hi):
        return np.minimum(np.maximum(u, lo), hi)

    @staticmethod
    def cat(parts):
        """Vectors ``[..., n_i]`` joined into ``[..., sum n_i]``."""
        return np.concatenate(parts, axis=-1)

    @staticmethod
    def relu(a):
        return np.maximum(a, 0.0)

    @staticmethod
    def total(a):
        """The sum of a vector's entries ``[..., n] -> [...]``."""
        return a.sum(axis=-1)

    @staticmethod
    def absolute(a):
        return np.abs(a)

    @staticmethod
    def const(a, like=None):
        """A constant of the problem (an array or a number) in this algebra."""
        return a

    @staticmethod
    def quad(e, W):
        return np.einsum("...i,ij,...j->...", e, W, e)

    def _pp(self, p):
        return p if self.system.n_p else None

    def ref(self, p):
        return self.m.reference(self._pp(p))

    def step(self, x, u, p):
        return self.m.step(x, u, self._pp(p))

    def g(self, x, u, p):
        return self.m.constraints(x, u, self._pp(p))

    def hold(self, x, p):
        return self.m.hold_input(x, self._pp(p))

    def h(self, x, p):
        return self.m.terminal_equalities(x, self._pp(p))

    def stage_cost(self, x, u, p):
        return self.m.stage_cost(x, u, self._pp(p))

    @staticmethod
    def finite_or_zero(x):
        """``(x with every non-finite vector replaced by 0, finite [..., 1])``."""
        finite = np.all(np.isfinite(x), axis=-1, keepdims=True)
        return np.where(finite, x, 0.0), finite

    @staticmethod
    def nan_unless(finite, a):
        return np.where(finite, a, np.nan)

    @staticmethod
    def keep_finite(new, old):
        """``new`` where all its entries are finite, else ``old``."""
        return np.where(np.all(np.isfinite(new), axis=-1, keepdims=True), new, old)


class CasadiAlgebra(_ArrayAlgebra):
    """CasADi column vectors (SX or MX) with the system's CasADi functions; ``step`` may be replaced (the
    expert's compiled model step)."""

    def __init__(self, system: System, step: ca.Function | None = None) -> None:
        self.cm = system.casadi
        self._step = step if step is not None else self.cm.step

    @staticmethod
    def matvec(M, x):
        return ca.DM(np.asarray(M, dtype=float)) @ x

    @staticmethod
    def clip(u, lo, hi):
        return ca.fmin(ca.fmax(u, ca.DM(lo)), ca.DM(hi))

    @staticmethod
    def cat(parts):
        return ca.vertcat(*parts)

    @staticmethod
    def relu(a):
        return ca.fmax(a, 0)

    @staticmethod
    def total(a):
        return ca.sum1(a)

    @staticmethod
    def absolute(a):
        return ca.fabs(a)

    @staticmethod
    def const(a, like=None):
        return ca.DM(np.asarray(a, dtype=float)) if np.ndim(a) else float(a)

    @staticmethod
    def quad(e, W):
        return ca.bilin(ca.DM(np.asarray(W, dtype=float)), e, e)

    def ref(self, p):
        return self.cm.ref(p)

    def step(self, x, u, p):
        return self._step(x, u, p)

    def g(self, x, u, p):
        return self.cm.g(x, u, p)

    def hold(self, x, p):
        return self.cm.hold(x, p)

    def h(self, x, p):
        return self.cm.h(x, p)

    def stage_cost(self, x, u, p):
        return self.cm.cost(x, u, p)

    @staticmethod
    def finite_or_zero(x):
        return x, True

    @staticmethod
    def nan_unless(finite, a):
        return a

    @staticmethod
    def keep_finite(new, old):
        """``new`` where all its entries are finite (``a - a == 0`` is false for NaN and inf), else ``old``."""
        return ca.if_else(ca.logic_all(new - new == 0), new, old)


class TorchAlgebra(_ArrayAlgebra):
    """Batched PyTorch tensors ``[..., n]`` (differentiable) with the system's PyTorch model (``step_torch``,
    ``constraints_torch``, ``stage_cost_torch`` and the component functions over the ``TORCH`` namespace): the
    training loss's feasibility penalty (:mod:`seqampc.training.feasibility`). Arrays of the problem (gains,
    weights, bounds) are converted to the dtype and device of the tensor they act on. ``p`` is ``[..., n_p]``
    (empty or None for ``n_p == 0``). NaN and inf propagate, as with :class:`NumpyAlgebra`."""

    def __init__(self, system: System) -> None:
        from seqampc.systems.base import TORCH

        self.system, self.cm = system, system.components(TORCH)

    @staticmethod
    def _t(a, like):
        import torch

        return torch.as_tensor(np.array(a, dtype=float), dtype=like.dtype, device=like.device)  # a copy: writable

    @classmethod
    def matvec(cls, M, x):
        import torch

        return x @ (M if isinstance(M, torch.Tensor) else cls._t(M, x)).T  # a tensor (a network's buffer) as is

    @classmethod
    def clip(cls, u, lo, hi):
        import torch

        return torch.minimum(torch.maximum(u, cls._t(lo, u)), cls._t(hi, u))

    @classmethod
    def quad(cls, e, W):
        import torch

        return torch.einsum("...i,ij,...j->...", e, cls._t(W, e), e)

    @staticmethod
    def cat(parts):
        import torch

        return torch.cat(parts, dim=-1)

    @staticmethod
    def relu(a):
        import torch

        return torch.relu(a)

    @staticmethod
    def total(a):
        return a.sum(dim=-1)

    @staticmethod
    def absolute(a):
        return a.abs()

    @classmethod
    def const(cls, a, like):
        return cls._t(a, like) if np.ndim(a) else float(a)

    def _pp(self, p):
        return p if self.system.n_p else None

    def _pc(self, p):
        return [p[..., i] for i in range(self.system.n_p)] if self.system.n_p else []

    @classmethod
    def _stack(cls, comps, like):
        """Components (tensors or numbers) -> ``[*like.shape[:-1], len(comps)]`` on ``like``'s dtype/device."""
        import torch

        batch = like.shape[:-1]
        if not comps:
            return like.new_zeros(batch + (0,))
        ts = [c if isinstance(c, torch.Tensor) else cls._t(c, like) for c in comps]
        return torch.stack([t.expand(batch) if t.shape != batch else t for t in ts], dim=-1)

    def ref(self, p):
        if p is None:
            raise SeqampcError("TorchAlgebra.ref needs p (an empty [..., 0] tensor for systems without scenario "
                               "parameters): it fixes the dtype, device and batch of the set point")
        xr, ur = self.cm.reference(self._pc(p))
        return self._stack(xr, p), self._stack(ur, p)

    def step(self, x, u, p):
        return self.system.step_torch(x, u, self._pp(p))

    def g(self, x, u, p):
        return self.system.constraints_torch(x, u, self._pp(p))

    def hold(self, x, p):
        return self._stack(self.cm.hold_input(self._split(x), self._pc(p)), x)

    def h(self, x, p):
        return self._stack(self.cm.terminal_equalities(self._split(x), self._pc(p)), x)

    def stage_cost(self, x, u, p):
        return self.system.stage_cost_torch(x, u, self._pp(p))

    @staticmethod
    def _split(x):
        return [x[..., i] for i in range(x.shape[-1])]

    @staticmethod
    def finite_or_zero(x):
        """``(x with every non-finite vector replaced by 0, finite [..., 1])``."""
        import torch

        finite = torch.isfinite(x).all(dim=-1, keepdim=True)
        return torch.where(finite, x, torch.zeros_like(x)), finite

    @staticmethod
    def nan_unless(finite, a):
        import torch

        return torch.where(finite, a, torch.full_like(a, float("nan")))


class Sensitive:
    """A value of :class:`SensitivityAlgebra`: the CasADi MX vector ``v [m]``, its Jacobian ``J [m, n]`` with
    respect to the decision vector, and for a scalar the Gauss-Newton Hessian ``H [n, n]`` (None: zero), the
    part of the second derivative that the model's curvature does not contribute. Sums add all three."""

    __slots__ = ("v", "J", "H")

    def __init__(self, v, J, H=None) -> None:
        self.v, self.J, self.H = v, J, H

    def __add__(self, other):
        return SensitivityAlgebra.add(self, other)

    __radd__ = __add__

    def __sub__(self, other):
        return SensitivityAlgebra.sub(self, other)


def _plus(a, b):
    return b if a is None else a if b is None else a + b


class SensitivityAlgebra:
    """First-order forward sensitivities of the problem's formulas with respect to ``n`` coordinates (the repair
    step's Gauss-Newton model, :mod:`seqampc.safety.repair`, linearises one stage in its ``(x_k, v_k)``): every
    value is a :class:`Sensitive` (value, Jacobian, Gauss-Newton Hessian of scalars), each model piece is one
    CasADi function call that returns the values and their Jacobians in ``(x, u)``, and constants (the
    reference, ``p``, bounds, a held previous input) are plain CasADi values with a zero Jacobian. The cost's
    curvature enters through ``stage_cost`` (``Z' l'' Z`` with ``Z = d(x, u)/d(coordinates)``) and ``quad``
    (``2 J' W J``)."""

    def __init__(self, system: System, n: int) -> None:
        self.system, self.n, self.cm = system, n, system.casadi
        x, u, p = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu), ca.SX.sym("p", system.n_p)
        xn, gx, l = self.cm.step(x, u, p), self.cm.g(x, u, p), self.cm.cost(x, u, p)
        z = ca.vertcat(x, u)
        self._step = ca.Function("sens_step", [x, u, p], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
        self._g = ca.Function("sens_g", [x, u, p], [gx, ca.jacobian(gx, x), ca.jacobian(gx, u)])
        self._hold = self._h = None  # stop-set systems only
        if self.cm.hold is not None:
            hx, hh = self.cm.hold(x, p), self.cm.h(x, p)
            self._hold = ca.Function("sens_hold", [x, p], [hx, ca.jacobian(hx, x)])
            self._h = ca.Function("sens_h", [x, p], [hh, ca.jacobian(hh, x)])
        self._cost = ca.Function("sens_cost", [x, u, p], [l, ca.gradient(l, z), ca.hessian(l, z)[0]])

    # --- values ------------------------------------------------------------------------------------------------
    @staticmethod
    def _j(a, n):
        return a if isinstance(a, Sensitive) else Sensitive(a, ca.MX(ca.MX(a).numel(), n))

    # --- vector operations -------------------------------------------------------------------------------------
    @staticmethod
    def add(a, b):
        if not isinstance(a, Sensitive):
            a, b = b, a
        if not isinstance(b, Sensitive):
            return Sensitive(a.v + b, a.J, a.H)
        return Sensitive(a.v + b.v, a.J + b.J, _plus(a.H, b.H))

    @staticmethod
    def sub(a, b):
        if isinstance(a, Sensitive) and isinstance(b, Sensitive):
            return Sensitive(a.v - b.v, a.J - b.J, _plus(a.H, None if b.H is None else -b.H))
        if isinstance(a, Sensitive):
            return Sensitive(a.v - b, a.J, a.H)
        return Sensitive(a - b.v, -b.J, None if b.H is None else -b.H)

    @staticmethod
    def matvec(M, a):
        M = ca.DM(np.asarray(M, dtype=float))
        return Sensitive(M @ a.v, M @ a.J) if isinstance(a, Sensitive) else M @ a

    @staticmethod
    def clip(u, lo, hi):
        raise SeqampcError("the sensitivity algebra differentiates an unclipped rollout (bounds=None)")

    @staticmethod
    def cat(parts):
        return Sensitive(ca.vertcat(*[p.v for p in parts]), ca.vertcat(*[p.J for p in parts]))

    @staticmethod
    def const(a, like=None):
        return ca.DM(np.asarray(a, dtype=float)) if np.ndim(a) else float(a)

    @staticmethod
    def absolute(a):
        return Sensitive(ca.fabs(a.v), ca.sign(a.v) * a.J if a.J.size1() == 1 else ca.diag(ca.sign(a.v)) @ a.J)

    @staticmethod
    def quad(e, W):
        W = ca.DM(np.asarray(W, dtype=float))
        We = W @ e.v
        return Sensitive(ca.dot(e.v, We), 2 * We.T @ e.J, 2 * e.J.T @ W @ e.J)

    # --- the model -------------------------------------------------------------------------------------------
    def ref(self, p):
        return self.cm.ref(p)

    def step(self, x, u, p):
        x, u = self._j(x, self.n), self._j(u, self.n)
        xn, A, B = self._step(x.v, u.v, p)
        return Sensitive(xn, A @ x.J + B @ u.J)

    def g(self, x, u, p):
        x, u = self._j(x, self.n), self._j(u, self.n)
        gv, Gx, Gu = self._g(x.v, u.v, p)
        return Sensitive(gv, Gx @ x.J + Gu @ u.J)

    def hold(self, x, p):
        hv, Hx = self._hold(x.v, p)
        return Sensitive(hv, Hx @ x.J)

    def h(self, x, p):
        hv, Hx = self._h(x.v, p)
        return Sensitive(hv, Hx @ x.J)

    def stage_cost(self, x, u, p):
        x, u = self._j(x, self.n), self._j(u, self.n)
        lv, lz, L = self._cost(x.v, u.v, p)
        Z = ca.vertcat(x.J, u.J)
        return Sensitive(lv, lz.T @ Z, Z.T @ L @ Z)

    finite_or_zero = staticmethod(CasadiAlgebra.finite_or_zero)  # symbolic values: nothing to mask
    nan_unless = staticmethod(CasadiAlgebra.nan_unless)
