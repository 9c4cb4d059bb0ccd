"""The robust optimal control problem, written once: :class:`TubeProblem`.

The tube MPC problem of a system and its robust design (paper, eq. (1)-(4)) is, for decisions ``v_0..v_{N-1}``:

* **rollout** ``u_k = K_delta x_k + v_k`` (optionally clipped to the tightened input box of stage ``k``),
  ``x_{k+1} = f(x_k, u_k, p)``;
* **stage constraints** ``g(x_k, u_k, p) + t_k <= 0`` with the per-stage tightening
  ``t_k = c s_k + stage_margin`` (``stage_tightening [N, n_g]``);
* **terminal constraint**: ellipsoid ``||x_N - x_ref||_P^2 <= terminal_level`` (the design's
  ``(sqrt(alpha) - alpha_s s_N)^2`` times ``terminal_scale``), or safe stop: the ``M``-step braking rollout of the
  hold controller from ``x_N`` (:meth:`TubeProblem.braking`) keeps ``g + terminal_tightening <= 0`` and ends at
  rest (``h(z_M) = 0``);
* **terminal input** ``K_f(x_N)`` (ellipsoid: ``u_ref + K_f (x_N - x_ref)``; safe stop: the hold input) and the
  **shift** ``[v_1..v_{N-1}, K_f(x_N) - K_delta x_N]``;
* **cost** ``sum_k l(x_k, u_k, p) + ||x_N - x_ref||_P^2`` (``l`` the system's stage cost).

The formulas are methods that take an *algebra* ``la``: the vector operations (``matvec``, ``add``, ``clip``,
``quad``, ...) and the system's model (``step``, ``g``, ``hold``, ``h``, ``ref``, ``stage_cost``) in one
representation, the way :class:`~seqampc.systems.System` writes its model over ``ops``. Four algebras evaluate
them: :class:`NumpyAlgebra` (batched arrays ``[..., n]``, NaN propagating: the admissibility check of
:mod:`seqampc.expert.feasibility` and the safety wrapper), :class:`CasadiAlgebra` (CasADi column vectors: the
expert's ``Opti`` problem, written stage by stage for fatrop), the NaN-faithful SX algebra of
:mod:`seqampc.deploy.filter` (component lists: the compiled safety filter) and :class:`TorchAlgebra` (batched,
differentiable PyTorch tensors: the feasibility-aware training loss). How each compares the values with
its tolerance (solver back-off, check tolerance) stays with the evaluator; what is constrained, by how much,
and what is applied lives here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System

if TYPE_CHECKING:  # robust.py verifies with braking_rollout, so the import goes one way only at run time
    from seqampc.design.robust import RobustDesign

__all__ = ["CasadiAlgebra", "NumpyAlgebra", "TorchAlgebra", "TubeProblem", "braking_rollout"]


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
        return x @ cls._t(M, x).T

    @classmethod
    def clip(cls, u, lo, hi):
        import torch

        return torch.minimum(torch.maximum(u, cls._t(lo, u)), cls._t(hi, u))

    @classmethod
    def quad(cls, e, W):
        import torch

        return torch.einsum("...i,ij,...j->...", e, cls._t(W, e), e)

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


def braking_rollout(la, brake_steps: int, x, p) -> tuple[list, list]:
    """The safe stop's braking rollout ``z_0 = x``, ``z_{j+1} = f(z_j, K_f(z_j))`` (``K_f``: the hold input) ->
    ``(zs [M+1], us [M+1])`` with ``us[j] = K_f(z_j)``, ``M = brake_steps`` (:meth:`TubeProblem.braking`; the
    design verifies with it that ``K_f`` brings the operating box to rest, before a problem exists)."""
    zs, us = [x], []
    for j in range(brake_steps + 1):
        us.append(la.hold(zs[-1], p))
        if j < brake_steps:
            zs.append(la.step(zs[-1], us[-1], p))
    return zs, us


class TubeProblem:
    """The robust OCP of ``system`` with its verified ``design`` (see the module docstring).

    Args:
        stage_margin: extra tightening added to every stage constraint and to the terminal (stop-set)
            tightening, ``>= 0``; a scalar or ``[n_g]`` (same units as ``g``). 0 is the paper's problem.
        terminal_scale: factor in ``(0, 1]`` on the tightened terminal level (ellipsoid systems). 1 is the
            paper's problem.
        tightened: False gives the *untightened* problem: no stage or terminal tightening (``c s_k`` and the
            stop set's ``c s_inf`` are 0) and the full terminal level ``alpha`` (ellipsoid) instead of
            ``(sqrt(alpha) - alpha_s s_N)^2``; margins must then be the defaults. A check against it, not a
            problem for the expert (the anchor implementation's check, :meth:`anchor`).
        check_kinds: which constraint rows the checks test, by :attr:`System.constraint_kinds` (None: all); the
            rows of other kinds are left out of the stage check and of the stop set's braking rollout. The
            expert always imposes every row.

    Attributes (arrays, read only): ``K_delta [nu, nx]``, ``K_f [nu, nx]``, ``P [nx, nx]``,
    ``stage_tightening [N, n_g]`` (``c s_k + stage_margin``), ``terminal_tightening [n_g]`` (``c s_inf +
    stage_margin``), ``terminal_level`` (float), ``N``, ``terminal`` ("ellipsoid" or "stop"),
    ``brake_steps`` (``M``), ``tightened`` (bool), ``check_rows`` (indices of the rows the checks test).
    """

    def __init__(self, system: System, design: RobustDesign, *, stage_margin=0.0, terminal_scale: float = 1.0,
                 tightened: bool = True, check_kinds: tuple[str, ...] | None = None) -> None:
        N = len(design.s) - 1
        if N != system.N:
            raise SeqampcError(f"design horizon {N} != system horizon {system.N}; recompute the design")
        margin = np.asarray(stage_margin, dtype=float)
        if margin.shape not in ((), (system.n_g,)) or not np.all(np.isfinite(margin)) or np.any(margin < 0):
            raise SeqampcError(f"stage_margin must be a finite number >= 0 or {system.n_g} of them; "
                               f"got {stage_margin!r}")
        if not (isinstance(terminal_scale, (int, float)) and 0 < terminal_scale <= 1):
            raise SeqampcError(f"terminal_scale must be in (0, 1]; got {terminal_scale!r}")
        if not isinstance(tightened, bool) or (not tightened and (np.any(margin) or terminal_scale != 1)):
            raise SeqampcError(f"tightened must be True or False, and False (the untightened check) takes no "
                               f"stage_margin or terminal_scale; got tightened={tightened!r}")
        self.check_rows = self._check_rows(system, check_kinds)
        self.tightened = tightened
        self.system, self.design = system, design
        self.N, self.terminal = N, system.terminal
        self.brake_steps = system.terminal_brake_steps if system.terminal == "stop" else 0
        self.stage_margin, self.terminal_scale = margin, float(terminal_scale)
        self.K_delta = np.asarray(design.K_delta, dtype=float)
        self.K_f = None if design.K_f is None else np.asarray(design.K_f, dtype=float)
        self.P = np.asarray(design.P, dtype=float)
        tight = design.c * design.s[:-1, None]  # [N, n_g]; c_j s_k
        term = design.terminal_tightening
        if np.any(margin):
            tight, term = tight + margin, term + margin
        level = design.terminal_level
        if not tightened:
            tight, term, level = np.zeros_like(tight), np.zeros_like(term), float(design.alpha)
        self.stage_tightening = tight
        self.terminal_tightening = term
        self.terminal_level = float(level * terminal_scale) if terminal_scale != 1 else level
        for a in (self.stage_tightening, self.terminal_tightening, self.K_delta, self.P):
            a.setflags(write=False)
        self._bounds = None
        self.numpy = NumpyAlgebra(system)
        """The NumPy algebra of this problem's system (batched, NaN-faithful)."""

    @staticmethod
    def _check_rows(system: System, check_kinds) -> tuple[int, ...]:
        from seqampc.systems.base import CONSTRAINT_KINDS

        if check_kinds is None:
            return tuple(range(system.n_g))
        if isinstance(check_kinds, str) or not all(k in CONSTRAINT_KINDS for k in check_kinds):
            raise SeqampcError(f"check_kinds must be a tuple of constraint kinds ({', '.join(CONSTRAINT_KINDS)}); "
                               f"got {check_kinds!r}")
        return tuple(j for j, k in enumerate(system.constraint_kinds) if k in check_kinds)

    @classmethod
    def anchor(cls, system: System, design: RobustDesign) -> TubeProblem:
        """The anchor implementation's check (REFERENCE §4, README "Evaluation protocols"): the untightened
        constraints and the full terminal set (``tightened=False``), of the rows
        ``system.evaluation.anchor.check_kinds`` declares (the vehicles: input bounds only). Candidates and proposals still come from the tightened
        expert; the shift and the terminal controller are the design's."""
        return cls(system, design, tightened=False, check_kinds=tuple(system.evaluation.anchor.check_kinds))

    @classmethod
    def default(cls, system: System, design: RobustDesign) -> TubeProblem:
        """The paper's problem (no extra margins) of ``system`` and ``design``, cached on the design."""
        cached = design.__dict__.get("_tube_problem")
        if cached is not None and cached.system is system:
            return cached
        tp = cls(system, design)
        design.__dict__["_tube_problem"] = tp  # per-design cache (not a dataclass field)
        return tp

    @property
    def is_default(self) -> bool:
        """No extra margins, tightened, every row checked (the paper's problem)."""
        return (not np.any(self.stage_margin) and self.terminal_scale == 1.0 and self.tightened
                and len(self.check_rows) == self.system.n_g)

    def identity(self) -> dict:
        """The margins (what distinguishes this problem from the design's default one); ``tightened`` and
        ``check_rows`` only where they differ from it."""
        out = {"stage_margin": self.stage_margin.tolist(), "terminal_scale": self.terminal_scale}
        if not self.tightened:
            out["tightened"] = False
        if len(self.check_rows) != self.system.n_g:
            out["check_rows"] = list(self.check_rows)
        return out

    # --- the formulas (over an algebra ``la``) ----------------------------------------------------------------
    def applied_input(self, la, x, v, k: int | None = None, bounds=None):
        """``u = K_delta x + v``; with ``bounds = (u_lo, u_hi)`` (``[N, nu]``) clipped to row ``k``."""
        u = la.add(la.matvec(self.K_delta, x), v)
        if bounds is not None:
            u = la.clip(u, bounds[0][k], bounds[1][k])
        return u

    def decision(self, la, x, u):
        """The decision that applies ``u`` at ``x``: ``v = u - K_delta x``."""
        return la.sub(u, la.matvec(self.K_delta, x))

    def rollout(self, la, x0, vs, p, bounds=None) -> tuple[list, list]:
        """Nominal rollout of decisions ``vs`` (a sequence of ``N`` decision vectors) -> ``(xs [N+1], us [N])``."""
        xs, us = [x0], []
        for k, v in enumerate(vs):
            u = self.applied_input(la, xs[-1], v, k, bounds)
            us.append(u)
            xs.append(la.step(xs[-1], u, p))
        return xs, us

    def terminal_input(self, la, xN, p):
        """The terminal controller ``K_f(x_N)`` (ellipsoid: ``u_ref + K_f (x_N - x_ref)``; stop: hold input)."""
        if self.terminal == "stop":
            return la.hold(xN, p)
        xr, ur = la.ref(p)
        return la.add(ur, la.matvec(self.K_f, la.sub(xN, xr)))

    def shift_input(self, la, xN, p):
        """The decision appended by the shift, ``K_f(x_N) - K_delta x_N`` (NaN where ``x_N`` is not finite)."""
        xz, finite = la.finite_or_zero(xN)
        return la.nan_unless(finite, self.decision(la, xz, self.terminal_input(la, xz, p)))

    def terminal_value(self, la, xN, p, error=None):
        """``||x_N - x_ref||_P^2``: the terminal cost and the ellipsoid's constraint function (``error``: the
        :meth:`terminal_error` if already computed, so that symbolic callers share one expression)."""
        return la.quad(self.terminal_error(la, xN, p) if error is None else error, self.P)

    @staticmethod
    def terminal_error(la, xN, p):
        """``x_N - x_ref``."""
        xr, _ = la.ref(p)
        return la.sub(xN, xr)

    def braking(self, la, xN, p) -> tuple[list, list]:
        """Safe stop: the braking rollout ``z_0 = x_N``, ``z_{j+1} = f(z_j, K_f(z_j))`` -> ``(zs [M+1], us
        [M+1])`` with ``us[j] = K_f(z_j)``; each ``g(z_j, us[j]) + terminal_tightening <= 0`` and ``h(z_M) = 0``
        (for ``M > 0`` the rest state is reached by construction of ``K_f``, so the expert leaves the equality
        out; the checks verify it). Stop-set systems only."""
        if self.terminal != "stop":
            raise SeqampcError(f"{self.system.name} has an ellipsoidal terminal set: no braking rollout")
        return braking_rollout(la, self.brake_steps, xN, p)

    @staticmethod
    def cost(stage_costs, terminal_value):
        """``V = sum_k l_k + V_f``: the stage costs ``l_k`` (:meth:`stage_cost`) summed in stage order plus the
        terminal cost ``V_f = ||x_N - x_ref||_P^2`` (:meth:`terminal_value`)."""
        total = stage_costs[0]
        for lk in stage_costs[1:]:
            total = total + lk
        return total + terminal_value

    @staticmethod
    def stage_cost(la, x, u, p):
        """The system's stage cost ``l(x, u, p)``."""
        return la.stage_cost(x, u, p)

    # --- derived data ----------------------------------------------------------------------------------------
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Tightened input box ``(u_lo, u_hi)`` ``[N, nu]`` per stage, from the constraint rows that are pure
        input bounds (``g_j = +-(u_i - b)``: no state dependence, unit slope in one input), tightened by
        ``stage_tightening[k, j]``; ``-inf``/``inf`` for inputs without such rows. Detected numerically from the
        CasADi Jacobians at random points."""
        if self._bounds is not None:
            return self._bounds
        system = self.system
        rng = np.random.default_rng(0)
        xlo, xhi, ulo, uhi = system.operating_box()
        p = system.default_params() if system.n_p else np.zeros(0)
        rows = None
        for _ in range(3):
            x, u = rng.uniform(xlo, xhi), rng.uniform(ulo, uhi)
            gx, gu = (np.asarray(a) for a in system.casadi.dg(x, u, p))
            g = np.asarray(system.casadi.g(x, u, p)).ravel()
            here = {}
            for j in range(g.size):
                nz = np.flatnonzero(gu[j])
                if np.any(gx[j]) or nz.size != 1 or abs(abs(gu[j, nz[0]]) - 1) > 1e-12:
                    continue
                i, sgn = int(nz[0]), float(np.sign(gu[j, nz[0]]))
                here[j] = (i, sgn, round(float(u[i] - sgn * g[j]), 12))  # g = sgn (u_i - b)  ->  b = u_i - sgn g
            rows = here if rows is None else {j: v for j, v in rows.items() if here.get(j) == v}
        lo, hi = np.full((self.N, system.nu), -np.inf), np.full((self.N, system.nu), np.inf)
        for j, (i, sgn, b) in rows.items():
            tight = self.stage_tightening[:, j]
            if sgn > 0:
                hi[:, i] = np.minimum(hi[:, i], b - tight)
            else:
                lo[:, i] = np.maximum(lo[:, i], b + tight)
        self._bounds = (lo, hi)
        return lo, hi
