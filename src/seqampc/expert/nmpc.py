"""The robust NMPC expert (paper, eq. (1)-(4)) on CasADi's ``Opti``, with fatrop or IPOPT.

Decision variables ``x_0..x_N`` (multiple shooting) and ``v_0..v_{N-1}``; applied inputs
``u_k = K_delta x_k + v_k``; dynamics ``x_{k+1} = f(x_k, u_k, p)``; tightened constraints
``g(x_k, u_k, p) + c s_k + backoff <= 0``; terminal set (tightened ellipsoid or safe stop); cost
``sum_k l(x_k, u_k, p) + (x_N - x_ref)^T P (x_N - x_ref)``. These are the formulas of
:class:`seqampc.design.tube.TubeProblem` (``RobustNMPC(..., problem=)``), evaluated on CasADi vectors.

The problem is written stage by stage (per stage: dynamics first, then the path constraints) so fatrop's
structure detection finds the OCP structure. The *description* (:class:`ExpertConfig`) is separate from the
built solver (:class:`RobustNMPC`), which is built once and reused for every solve. The solver's NLP functions
are JIT-compiled and cached on disk (:mod:`seqampc.expert.codegen`); a problem too large to compile whole (the
dynamic vehicle) lifts the compiled model step out of the problem (:meth:`RobustNMPC._build_lifted`: the rest is
compiled as small functions of the decisions and the step results) and uses IPOPT with a Gauss-Newton Hessian.

A solution counts as feasible only after the independent NumPy check of
:func:`seqampc.expert.feasibility.check_sequences` passes; a solver failure is a status, never an exception.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.design.tube import CasadiAlgebra, TubeProblem
from seqampc.errors import SeqampcError
from seqampc.expert.codegen import (CFLAGS, FALLBACK, build_cached, codegen_enabled, compiled_step, expert_cache_dir,
                                    jit_options, problem_key)
from seqampc.expert.feasibility import check_sequences
from seqampc.systems.base import System

__all__ = ["BACKENDS", "HESSIANS", "IPOPT_MUMPS", "STATUSES", "ExpertConfig", "ExpertResult", "RobustNMPC"]

BACKENDS = ("fatrop", "ipopt")
HESSIANS = ("exact", "gauss_newton")
CODEGEN_MAX_INSTRUCTIONS = 50_000
"""Largest NLP (SX instructions of objective and constraints) whose derivatives are compiled. Measured with gcc
-O1: the quadcopter (12.6k) compiles in ~17 s, the kinematic vehicle (4.2k) in ~7 s; the dynamic vehicle
(139k: 40 stages of the 8-substep RK4) did not finish in 9 minutes (7 GB), and at -O0 it took 6 minutes and ran
slower than the SX VM; it stays on the VM."""
IPOPT_MUMPS = {"mumps_scaling": 0, "mumps_permuting_scaling": 0, "mumps_pivot_order": 0}
"""MUMPS settings of every IPOPT solve: no scaling of the KKT matrix and AMD ordering (the defaults compute a
scaling and choose an ordering in every factorisation). Pure linear algebra: on the benchmark states the iterates
are the same (same iteration counts, optima equal to 1e-15 on the kinematic vehicle and quadcopter, to 1e-9 on
the dynamic vehicle), and a dynamic vehicle solve takes ~25% less time (``benchmarks/results/expert_speed.md``)."""
STATUSES = ("success", "acceptable", "max_iter", "infeasible", "failed", "invalid_input")
"""Normalised statuses (the raw solver string is kept in ``ExpertResult.raw_status``). The contract is one rule:
a call that cannot describe a problem (``x0``/``p`` of the wrong shape, ``p`` missing) raises
:class:`~seqampc.errors.SeqampcError`; every well-formed call returns a result whose ``status`` says why the
solver stopped and whose ``feasible`` says whether the result may be used. ``success``/``acceptable``: converged;
``max_iter``: the iteration limit (the cheap rejection) was reached; ``infeasible``: the solver itself declared
the problem locally infeasible (IPOPT does; fatrop has no such status, so its infeasible states come back
``max_iter`` or ``failed``); ``failed``: any other stop, a solver crash included; ``invalid_input``: a
non-finite ``x0`` or ``p`` (not solved). No status other than success/acceptable/max_iter can be feasible, and
those only after the independent NumPy check passed; no status proves that no admissible sequence exists."""


@dataclass(frozen=True)
class ExpertConfig:
    """Description of the expert solver."""

    backend: str = "auto"
    """"fatrop" (structure-exploiting interior point), "ipopt" (reference), or "auto": the system's
    ``solver_hints.backend``, chosen per system by speed x verified success in ``benchmarks/expert_speed.py``."""
    max_iter: int = 60
    """Iteration limit of the NLP solver; it is also the cheap rejection of infeasible states. Measured
    (``benchmarks/results/expert_speed.md``): every state the expert accepted with a limit of 300 needed at most
    26 iterations (quadcopter), 23 (kinematic vehicle) and 22 (dynamic vehicle), while rejected states ran for a
    median of 94-157; at 60 the benchmark lost no accepted state (dataset generation: 1 of ~400 kinematic
    states, ``benchmarks/results/generation_before_after.md``). A max_iter result is still a candidate
    (``accept_max_iter``)."""
    tol: float | None = None
    """Solver optimality tolerance (IPOPT: of the scaled NLP error); None: the system's ``solver_hints.tol``
    (1e-8 unless the system sets another; the dynamic vehicle: 1e-6, measured in
    ``benchmarks/results/expert_speed.md``: 17 instead of 20 iterations per accepted state, the same verified
    states, optima within 6e-9 relative of the exact-Hessian 1e-8 solution)."""
    backoff: float = 1e-5
    """Extra constraint back-off inside the solver, so its solutions pass the NumPy check (tolerance 1e-6)."""
    accept_max_iter: bool = True
    """Treat "max iterations" as a candidate (it is still accepted only if the NumPy check passes)."""
    hessian: str = "auto"
    """"exact" (the Lagrangian's exact Hessian), "gauss_newton" (IPOPT only: the Hessian of the cost and of the
    path/terminal constraints without the dynamics' second derivatives; same optima, cheaper iterations), or
    "auto": the system's ``solver_hints.hessian`` ("gauss_newton" for the dynamic vehicle, whose 8-substep RK4 makes
    the exact Hessian the bulk of a solve; "exact" elsewhere)."""
    fallback: str | None = None
    """Back-end retried when the first one returns no verified solution (e.g. "ipopt" behind fatrop: on the
    kinematic vehicle it lifts the verified rate from 97.5% to 99%, but on mostly-infeasible quadcopter samples
    each infeasible state then costs an extra IPOPT run of up to max_iter iterations). None disables it."""
    stage_margin: float = 0.0
    """Extra tightening of every stage (and stop-set) constraint, relative to the constraint's scale
    (``System.constraint_scales()``): the expert solves with ``g_j + c_j s_k + stage_margin * scale_j <= 0``, so its
    solutions keep that much slack against the design's own tightened set, which the safety wrapper checks (slack
    a learned policy's error can spend). ``>= 0``; 0 is the design's problem."""
    terminal_eta: float = 0.0
    """Shrinks the expert's terminal level to ``(1 - terminal_eta)`` times the design's (ellipsoid systems; the
    stop-set systems take the stage margin instead). In ``[0, 1)``; 0 is the design's problem."""

    MARGIN_FIELDS = ("stage_margin", "terminal_eta")
    """Fields left out of :meth:`identity` at their default 0 (so datasets of the design's problem keep the
    identity they had before the fields existed)."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, "expert ")  # types of every field; NaN and inf refused
        if self.backend not in BACKENDS + ("auto",):
            raise SeqampcError(f"unknown expert backend {self.backend!r}; choose one of auto, {', '.join(BACKENDS)}")
        if not (isinstance(self.max_iter, int) and self.max_iter > 0):
            raise SeqampcError(f"expert max_iter must be a positive integer; got {self.max_iter!r}")
        if self.tol is not None and not (0 < self.tol < 1):
            raise SeqampcError(f"expert tol must be in (0, 1); got {self.tol!r}")
        if self.fallback is not None and self.fallback not in BACKENDS:
            raise SeqampcError(f"unknown fallback backend {self.fallback!r}; choose one of {', '.join(BACKENDS)} or None")
        if self.hessian not in HESSIANS + ("auto",):
            raise SeqampcError(f"unknown expert hessian {self.hessian!r}; choose one of auto, {', '.join(HESSIANS)}")
        if not (0 <= self.backoff < 1e-2):
            raise SeqampcError(f"expert backoff must be in [0, 1e-2); got {self.backoff!r}")
        if not (0 <= self.stage_margin < 1):
            raise SeqampcError(f"expert stage_margin must be in [0, 1) (a fraction of each constraint's scale); "
                               f"got {self.stage_margin!r}")
        if not (0 <= self.terminal_eta < 1):
            raise SeqampcError(f"expert terminal_eta must be in [0, 1); got {self.terminal_eta!r}")

    @property
    def has_margins(self) -> bool:
        """True iff the expert solves a tighter problem than the design's (``stage_margin`` or ``terminal_eta``)."""
        return bool(self.stage_margin or self.terminal_eta)

    def identity(self) -> dict:
        """The fields as a dict (``dataclasses.asdict``) without the margin fields at their default 0."""
        d = dataclasses.asdict(self)
        for k in self.MARGIN_FIELDS:
            if not d[k]:
                del d[k]
        return d

    def problem(self, system: System, design: RobustDesign) -> TubeProblem:
        """The robust OCP this expert solves: the design's own (``TubeProblem.default``) without margins, else
        ``TubeProblem(system, design, stage_margin=stage_margin * system.constraint_scales(),
        terminal_scale=1 - terminal_eta)``."""
        if not self.has_margins:
            return TubeProblem.default(system, design)
        scales = np.asarray(system.constraint_scales(), dtype=float)
        return TubeProblem(system, design, stage_margin=self.stage_margin * scales,
                           terminal_scale=1.0 - self.terminal_eta)


@dataclass
class ExpertResult:
    """One solve. Arrays: ``X [N+1, nx]``, ``U [N, nu]`` (applied), ``V [N, nu]`` (``U = K_delta X + V``)."""

    x0: np.ndarray
    p: np.ndarray
    X: np.ndarray
    U: np.ndarray
    V: np.ndarray
    cost: float
    status: str
    raw_status: str
    iterations: int
    solve_time: float
    feasible: bool
    """True iff the solver returned a candidate and the independent NumPy check passed."""
    max_violation: float = float("nan")
    terminal_violation: float = float("nan")
    info: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.feasible


class _LiftedStep:
    """A stand-in for the model step while :meth:`RobustNMPC._build_lifted` writes the OCP: call ``k`` returns
    column ``k`` of the symbolic step results ``S`` and records its arguments (``x``, ``u``). With Jacobians
    ``JX[k]``, ``JU[k]`` and argument values ``XA``, ``UA`` it returns the linearisation ``S_k + JX_k (x -
    XA_k) + JU_k (u - UA_k)`` instead, whose derivative in the decisions is the chain rule through the step."""

    def __init__(self, S, JX=None, JU=None, XA=None, UA=None) -> None:
        self.S, self.lin, self.x, self.u = S, (JX, JU, XA, UA), [], []

    def __call__(self, x, u, p):
        k = len(self.x)
        self.x.append(x)
        self.u.append(u)
        JX, JU, XA, UA = self.lin
        if JX is None:
            return self.S[:, k]
        return self.S[:, k] + JX[k] @ (x - XA[:, k]) + JU[k] @ (u - UA[:, k])


class RobustNMPC:
    """The robust NMPC expert of one system and design; build once, call :meth:`solve` many times."""

    def __init__(self, system: System, design: RobustDesign, config: ExpertConfig | None = None,
                 codegen: bool | None = None, *, problem: TubeProblem | None = None) -> None:
        """Build the solver.

        Args:
            problem: the robust OCP to solve (:class:`seqampc.design.tube.TubeProblem`, e.g. with extra
                margins); default the design's own, ``TubeProblem.default(system, design)``. Its solutions are
                verified against the same problem.
            codegen: JIT-compile the NLP functions with the system C compiler, cached on disk
                (:mod:`seqampc.expert.codegen`; the first build of a problem compiles, later builds and other
                processes load the cached objects). None: on unless ``SEQAMPC_EXPERT_CODEGEN=0``; without a
                compiler the SX virtual machine is used. Results do not depend on it (same optima to ~1e-9).
        """
        from seqampc.utils.identity import require_same

        require_same("robust design", {"system": system.name, "system_hash": system.config_hash()},
                     {"system": design.system, "system_hash": design.system_hash}, "the design",
                     f"recompute it with `seqampc design --system {system.name}` for this config")
        self.system = system
        self.design = design
        if problem is not None and (problem.system is not system or problem.design is not design):
            raise SeqampcError("RobustNMPC: the TubeProblem belongs to another system or design")
        cfg = config or ExpertConfig()
        if problem is not None and cfg.has_margins:
            raise SeqampcError("RobustNMPC: pass either problem= or an ExpertConfig with stage_margin/terminal_eta, "
                               "not both")
        self.problem = problem if problem is not None else cfg.problem(system, design)
        if cfg.backend == "auto":
            cfg = dataclasses.replace(cfg, backend=system.solver_hints.backend)
        if cfg.hessian == "auto":
            h = system.solver_hints.hessian
            cfg = dataclasses.replace(cfg, hessian=h if cfg.backend == "ipopt" else "exact")
        if cfg.tol is None:
            cfg = dataclasses.replace(cfg, tol=float(system.solver_hints.tol))
        if cfg.hessian == "gauss_newton" and cfg.backend != "ipopt":
            raise SeqampcError(f"expert hessian 'gauss_newton' needs backend 'ipopt' (fatrop derives its own "
                               f"Hessian); got backend {cfg.backend!r}")
        self.config = cfg
        self._fallback_solver: RobustNMPC | None = None
        self._codegen_arg = codegen
        self.compiler = codegen_enabled(codegen)
        """The real C compiler of the JIT-compiled NLP functions, or None (SX virtual machine)."""
        self.codegen_skipped: str | None = None
        """Why a found compiler was not used (the problem is too large to compile quickly), else None."""
        self._build()

    # ----------------------------------------------------------------------------------------------------
    def _build(self) -> None:
        s, d, cfg = self.system, self.design, self.config
        cm = s.casadi
        N, nx, nu, n_p = s.N, s.nx, s.nu, s.n_p
        if len(d.s) != N + 1:
            raise SeqampcError(f"design horizon {len(d.s) - 1} != system horizon {N}; recompute the design")
        opti = ca.Opti()
        X, V = [], []
        for k in range(N):
            X.append(opti.variable(nx))
            V.append(opti.variable(nu))
        X.append(opti.variable(nx))
        x0 = opti.parameter(nx)
        p = opti.parameter(n_p) if n_p else ca.DM.zeros(0, 1)
        tp = self.problem
        cost = 0
        step, self._lifted = cm.step, None
        if self.compiler:
            M = s.terminal_brake_steps if s.terminal == "stop" else 0
            size = ((N + M) * cm.step.n_instructions() + (N + M + 1) * cm.g.n_instructions()
                    + N * cm.cost.n_instructions())
            if size > CODEGEN_MAX_INSTRUCTIONS:
                if cfg.backend == "ipopt" and cfg.hessian == "gauss_newton":
                    self.codegen_skipped = f"~{size} SX instructions > {CODEGEN_MAX_INSTRUCTIONS}: lifted step"
                    self._build_lifted(compiled_step(s, self.compiler))  # IPOPT needs only the step's Jacobian
                    self._guess = self._guess_function()
                    return
                self.codegen_skipped = f"~{size} SX instructions > {CODEGEN_MAX_INSTRUCTIONS}"
                self.compiler = None  # gcc would take many minutes and gigabytes on one flat function
        la = CasadiAlgebra(s, step)  # the TubeProblem's formulas on CasADi vectors, with the (compiled) step
        step_rows: list[int] = []  # rows that contain the model step (their curvature is left out by "gauss_newton")
        stage_costs = []
        for k in range(N):
            uk = tp.applied_input(la, X[k], V[k])
            step_rows.extend(range(opti.ng, opti.ng + nx))
            opti.subject_to(X[k + 1] == la.step(X[k], uk, p))
            if k == 0:
                opti.subject_to(X[0] == x0)
            tight = ca.DM(tp.stage_tightening[k] + cfg.backoff)
            opti.subject_to(la.g(X[k], uk, p) <= -tight)
            stage_costs.append(tp.stage_cost(la, X[k], uk, p))
        eN = tp.terminal_error(la, X[N], p)
        # one error expression, two quadratic forms (cost and constraint): sharing the form would change the
        # derivatives' rounding and so the iterates of a solve stopped at max_iter
        cost = tp.cost(stage_costs, tp.terminal_value(la, X[N], p, eN))
        if s.terminal == "ellipsoid":
            level = tp.terminal_level
            if level <= 0:
                raise SeqampcError(f"{s.name}: the tightened terminal set is empty; reduce the disturbance bound")
            opti.subject_to(tp.terminal_value(la, X[N], p, eN) <= level * (1 - 1e-6) - cfg.backoff)
        else:
            # safe stop: the M-step braking rollout of K_f from x_N keeps the terminally tightened constraints
            # and ends at rest (for M > 0 the rest state is reached by construction of K_f; M = 0: h(x_N) = 0)
            tight_f = -ca.DM(tp.terminal_tightening + cfg.backoff)
            zs, uzs = tp.braking(la, X[N], p)
            for j, (z, uz) in enumerate(zip(zs, uzs)):
                if j:
                    step_rows.extend(range(opti.ng, opti.ng + cm.g.size1_out(0)))
                if j == tp.brake_steps == 0:
                    opti.subject_to(la.h(z, p) == 0)
                opti.subject_to(la.g(z, uz, p) <= tight_f)
        opti.minimize(cost)
        # One Function (x0, p, z_init) -> z over all stage-ordered variables z = [x_0, v_0, ..., x_N]: calling it
        # skips Opti's per-solve bookkeeping (measured ~20 ms on the kinematic vehicle vs 0.4 ms here).
        z = ca.vertcat(*[ca.vertcat(X[k], V[k]) for k in range(N)], X[N])
        p_in = p if n_p else opti.parameter(0)
        self._opti, self._X, self._V, self._x0, self._p = opti, X, V, x0, p
        # the NLP functions are generated and compiled (or loaded from the cache) here
        jit = jit_options(s, d, cfg, self.compiler, tp) if self.compiler else {}
        hess = self._gauss_newton_hessian(opti, step_rows) if cfg.hessian == "gauss_newton" else None
        def build(jit: dict) -> None:  # again with fresh objects if cached ones fail to link or load
            self._build_solver(opti, cfg, jit, hess)
            self._fn = opti.to_function("robust_nmpc", [x0, p_in, z], [z], ["x0", "p", "z_init"], ["z"])

        build_cached(jit, build, self.compiler)
        self._guess = self._guess_function()

    @staticmethod
    def _gauss_newton_hessian(opti: ca.Opti, step_rows: list[int]) -> ca.Function:
        """IPOPT's ``hess_lag`` without the model step's second derivatives: ``triu(d^2/dz^2 (lam_f f + sum_{i not
        in step_rows} lam_g,i g_i))`` (``step_rows``: the dynamics and the terminal braking rollout after its first
        step). The KKT conditions do not involve the Hessian, so the optima are the same; only the steps differ
        (the multiple-shooting dynamics are near-linear over one period)."""
        z, par, g = opti.x, opti.p, opti.g
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", opti.ng)
        lag, row, skip = lam_f * opti.f, 0, set(step_rows)
        # the constraint expressions one by one (indexing opti.g would differentiate through all of it, the
        # compiled step included, which has no second derivatives)
        for expr in [g.dep(i) for i in range(g.n_dep())] if g.is_op(ca.OP_VERTCAT) else [g]:
            rows = list(range(row, row + expr.numel()))
            row += expr.numel()
            if not skip.intersection(rows):
                lag = lag + ca.dot(lam_g[rows], ca.vec(expr))
        H = ca.triu(ca.hessian(lag, z)[0])
        return ca.Function("nlp_hess_l", [z, par, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                           ["hess_gamma_x_x"]).expand()

    @staticmethod
    def _build_solver(opti, cfg, jit: dict, hess: ca.Function | None = None, expand: bool = True) -> None:
        if cfg.backend == "fatrop":
            opts = {"expand": True, "structure_detection": "auto", "print_time": False, "debug": False,
                    "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "mu_init": 1e-1}, **jit}
            opti.solver("fatrop", opts)
        else:
            extra = {"hess_lag": hess} if hess is not None else {}
            opti.solver("ipopt", {"expand": expand, "print_time": False, **jit, **extra},
                        {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "sb": "yes",
                         "constr_viol_tol": 1e-9, "mu_strategy": "adaptive", **IPOPT_MUMPS})

    # ----------------------------------------------------------------------------------------------------
    def _lifted_ocp(self, X, V, x0, p, step) -> tuple:
        """The OCP of :meth:`_build` (same rows in the same order, same cost) on SX decision vectors, with the
        model step replaced by ``step`` (a :class:`_LiftedStep`) -> ``(cost, g, lbg, ubg)``."""
        s, tp, cfg = self.system, self.problem, self.config
        la = CasadiAlgebra(s, step)
        rows, lo, hi = [], [], []

        def add(expr, lower, upper):
            rows.append(expr)
            lo.append(np.broadcast_to(lower, (expr.numel(),)))
            hi.append(np.broadcast_to(upper, (expr.numel(),)))

        stage_costs = []
        for k in range(s.N):
            uk = tp.applied_input(la, X[k], V[k])
            add(X[k + 1] - la.step(X[k], uk, p), 0.0, 0.0)
            if k == 0:
                add(X[0] - x0, 0.0, 0.0)
            add(la.g(X[k], uk, p), -np.inf, -(tp.stage_tightening[k] + cfg.backoff))
            stage_costs.append(tp.stage_cost(la, X[k], uk, p))
        eN = tp.terminal_error(la, X[s.N], p)
        cost = tp.cost(stage_costs, tp.terminal_value(la, X[s.N], p, eN))
        if s.terminal == "ellipsoid":
            if tp.terminal_level <= 0:
                raise SeqampcError(f"{s.name}: the tightened terminal set is empty; reduce the disturbance bound")
            add(tp.terminal_value(la, X[s.N], p, eN), -np.inf, tp.terminal_level * (1 - 1e-6) - cfg.backoff)
        else:
            zs, uzs = tp.braking(la, X[s.N], p)
            for j, (z, uz) in enumerate(zip(zs, uzs)):
                if j == tp.brake_steps == 0:
                    add(la.h(z, p), 0.0, 0.0)
                add(la.g(z, uz, p), -np.inf, -(tp.terminal_tightening + cfg.backoff))
        return cost, ca.vertcat(*rows), np.concatenate(lo), np.concatenate(hi)

    @staticmethod
    def _simple_bounds(z, g, lbg, ubg, others) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Inequality rows ``lbg <= a z_j + c <= ubg`` (one decision variable, constant ``a``, ``c``; e.g. the
        state and arena bounds) as variable bounds -> ``(keep [ng] bool: the rows that stay, lbx, ubx)``. The
        feasible set is the same; IPOPT needs no slack for a variable bound, so its KKT system is smaller."""
        keep = np.ones(g.numel(), dtype=bool)
        lbx, ubx = np.full(z.numel(), -np.inf), np.full(z.numel(), np.inf)
        zero = ca.DM.zeros(z.numel())
        for i in range(g.numel()):
            if lbg[i] == ubg[i] or ca.depends_on(g[i], others):
                continue
            J = ca.jacobian(g[i], z)
            if J.nnz() != 1 or not J.is_constant():
                continue
            a, j = float(ca.DM(J).nz[0]), J.sparsity().get_col()[0]
            c = float(ca.substitute(g[i], z, zero))
            lo, hi = sorted(((lbg[i] - c) / a, (ubg[i] - c) / a))
            lbx[j], ubx[j], keep[i] = max(lbx[j], lo), min(ubx[j], hi), False
        return keep, lbx, ubx

    def _build_lifted(self, step: ca.Function) -> None:
        """The expert of a problem too large to compile whole (the dynamic vehicle: 42 calls of the 8-substep
        RK4), IPOPT with the Gauss-Newton Hessian. The step outputs are lifted out of the problem's expressions:
        with ``S`` the ``nx x (N + M)`` matrix of step results, the cost, the constraints (state and arena bounds
        as variable bounds, :meth:`_simple_bounds`), the constraint Jacobian (``dg/dz + dg/dS dS/dz``, with the
        step's Jacobians as inputs) and the Hessian (``S`` held fixed: exactly the Gauss-Newton Hessian of
        :meth:`_gauss_newton_hessian`) are small SX functions of ``(z, x0, p, S)``, compiled into one cached
        library per problem; a solve evaluates the compiled step and its Jacobian once per stage and call (a
        map over the horizon, then the braking rollout) and these functions, without symbolic differentiation
        through the step at run time. Same iterates as the Opti formulation up to the variable bounds
        (``benchmarks/results/expert_speed.md``)."""
        s, cfg = self.system, self.config
        N, nx, nu, n_p = s.N, s.nx, s.nu, s.n_p
        M = self.problem.brake_steps if s.terminal == "stop" else 0
        X = [ca.SX.sym(f"x{k}", nx) for k in range(N + 1)]
        V = [ca.SX.sym(f"v{k}", nu) for k in range(N)]
        z = ca.vertcat(*[ca.vertcat(X[k], V[k]) for k in range(N)], X[N])
        x0, p, S = ca.SX.sym("x0", nx), ca.SX.sym("p", n_p), ca.SX.sym("S", nx, N + M)
        xp = ca.vertcat(x0, p)
        lifted = _LiftedStep(S)
        f, g, lbg, ubg = self._lifted_ocp(X, V, x0, p, lifted)
        keep, lbx, ubx = self._simple_bounds(z, g, lbg, ubg, ca.vertcat(xp, ca.vec(S)))
        rows = np.flatnonzero(keep).tolist()
        g, lbg, ubg = g[rows], lbg[keep], ubg[keep]
        jstep = step.jacobian()
        JX = [ca.SX.sym(f"jx{k}", jstep.sparsity_out(0)) for k in range(N + M)]
        JU = [ca.SX.sym(f"ju{k}", jstep.sparsity_out(1)) for k in range(N + M)]
        XA, UA = ca.SX.sym("xa", nx, N + M), ca.SX.sym("ua", nu, N + M)
        g_lin = self._lifted_ocp(X, V, x0, p, _LiftedStep(S, JX, JU, XA, UA))[1][rows]
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.numel())
        H = ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), z)[0])
        hess_in = [z, xp, S] if ca.depends_on(H, ca.vec(S)) else [z, xp]  # no step evaluation when possible
        fns = [ca.Function("nmpc_args", [z, xp, S], [ca.horzcat(*lifted.x), ca.horzcat(*lifted.u)]),
               ca.Function("nmpc_f", [z, xp], [f, ca.gradient(f, z)]),
               ca.Function("nmpc_g", [z, xp, S], [g]),
               ca.Function("nmpc_jac_g", [z, xp, S, ca.horzcat(*JX), ca.horzcat(*JU), XA, UA],
                           [ca.jacobian(g_lin, z)]),
               ca.Function("nmpc_hess", [*hess_in, lam_f, lam_g], [H])]
        from seqampc.utils.ccompile import load_library

        args, fc, gc, jac, hess = load_library(
            fns, expert_cache_dir() / problem_key(s, self.design, cfg, self.problem), "nlp", self.compiler,
            [*CFLAGS, "-fPIC", "-shared"], FALLBACK, lambda so: [ca.external(fn.name(), str(so)) for fn in fns])
        self._lifted = (self._lifted_solver(step, args, fc, gc, jac, hess, M), lbg, ubg, lbx, ubx)

    def _lifted_solver(self, step, args, fc, gc, jac, hess, M: int) -> ca.Function:
        """IPOPT on the compiled functions of :meth:`_build_lifted`, glued in MX: ``S`` from the mapped step
        over the horizon, then the ``M`` braking steps (their arguments depend on the previous results)."""
        s, cfg = self.system, self.config
        N, nx = s.N, s.nx
        z, xp = ca.MX.sym("z", gc.size1_in(0)), ca.MX.sym("xp", gc.size1_in(1))
        p = xp[nx:]
        XA, UA = args(z, xp, ca.MX.zeros(nx, N + M))
        cols = [step.map(N)(XA[:, :N], UA[:, :N], p)]
        for j in range(M):
            XA, UA = args(z, xp, ca.horzcat(*cols, ca.MX.zeros(nx, M - j)))
            cols.append(step(XA[:, N + j], UA[:, N + j], p))
        S = ca.horzcat(*cols)
        XA, UA = args(z, xp, S)
        JX, JU, _ = step.jacobian().map(N + M)(XA, UA, p, S)
        f, grad = fc(z, xp)
        g = gc(z, xp, S)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.numel())
        opts = {"expand": False, "print_time": False, "no_nlp_grad": True, "calc_lam_p": False,
                "grad_f": ca.Function("nlp_grad_f", [z, xp], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
                "jac_g": ca.Function("nlp_jac_g", [z, xp], [g, jac(z, xp, S, JX, JU, XA, UA)], ["x", "p"],
                                     ["g", "jac_g_x"]),
                "hess_lag": ca.Function("nlp_hess_l", [z, xp, lam_f, lam_g],
                                        [hess(*([z, xp, S] if hess.n_in() == 5 else [z, xp]), lam_f, lam_g)],
                                        ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"]),
                "ipopt": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "sb": "yes",
                          "constr_viol_tol": 1e-9, "mu_strategy": "adaptive", **IPOPT_MUMPS}}
        return ca.nlpsol("robust_nmpc", "ipopt", {"x": z, "p": xp, "f": f, "g": g}, opts)

    # ----------------------------------------------------------------------------------------------------
    def _guess_function(self) -> ca.Function:
        """The cold-start guess as one SX function ``(x0, p) -> z_init`` in the solver's stage order: hold the
        reference input (the hold input for stop sets) with ``v = u - K_delta x`` along a rollout, keeping the last
        finite state where the rollout leaves the reals."""
        s, cm = self.system, self.system.casadi
        x0, p = ca.SX.sym("x0", s.nx), ca.SX.sym("p", s.n_p)
        K = ca.DM(self.design.K_delta)
        _, ur = cm.ref(p)
        x, parts = x0, []
        for _ in range(s.N):
            u = cm.hold(x, p) if s.terminal == "stop" else ur
            parts += [x, u - K @ x]
            xn = cm.step(x, u, p)
            finite = xn - xn == 0  # false for NaN and inf
            x = ca.if_else(ca.logic_all(finite), xn, x)  # keep the last finite state, as the NumPy version does
        return ca.Function("initial_guess", [x0, p], [ca.vertcat(*parts, x)], ["x0", "p"], ["z_init"])

    def _validate(self, x0, p):
        s = self.system
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (s.nx,):
            raise SeqampcError(f"x0 must have {s.nx} entries for {s.name}; got shape {np.shape(x0)}")
        if s.n_p:
            if p is None:
                raise SeqampcError(f"{s.name} needs scenario parameters p ({s.n_p} entries); e.g. "
                                   f"system.default_params()")
            p = np.asarray(p, dtype=float).reshape(-1)
            if p.shape != (s.n_p,):
                raise SeqampcError(f"p must have {s.n_p} entries for {s.name}; got shape {p.shape}")
        else:
            p = np.zeros(0)
        return x0, p

    def solve(self, x0, p=None, warm_start=None) -> ExpertResult:
        """Solve the robust OCP from ``x0 [nx]`` with scenario ``p [n_p]``.

        Args:
            warm_start: ``None`` (cold start), an :class:`ExpertResult`, or ``(X [N+1, nx], V [N, nu])``.
                A previous closed-loop solution should be shifted first (:meth:`shift`).
        Returns:
            An :class:`ExpertResult`; ``feasible`` is True only if the NumPy check passed. Statuses follow the
            rule of :data:`STATUSES`: NaN/inf values give ``invalid_input``, an unsolvable state a status.
        Raises:
            SeqampcError: ``x0`` or ``p`` of the wrong shape, or ``p`` missing for a system with parameters.
        """
        r = self._solve_once(x0, p, warm_start)
        fb = self.config.fallback
        if not r.feasible and r.status != "invalid_input" and fb is not None and fb != self.config.backend:
            if self._fallback_solver is None:
                self._fallback_solver = RobustNMPC(self.system, self.design,
                                                   dataclasses.replace(self.config, backend=fb, fallback=None,
                                                                       hessian="auto"),
                                                   codegen=self._codegen_arg, problem=self.problem)
            r2 = self._fallback_solver._solve_once(x0, p, warm_start)
            r2.solve_time += r.solve_time
            r2.info["fallback_from"] = {"backend": self.config.backend, "status": r.status}
            return r2
        return r

    def _solve_once(self, x0, p, warm_start) -> ExpertResult:
        s = self.system
        x0, p = self._validate(x0, p)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(p))):
            return self._failed(x0, p, "invalid_input", "non-finite x0 or p", 0, 0.0)
        if warm_start is None:
            z_init = self._guess(x0, p)
        else:
            Xg, Vg = (warm_start.X, warm_start.V) if isinstance(warm_start, ExpertResult) else warm_start
            z_init = np.concatenate([np.hstack([Xg[:-1], Vg]).ravel(), Xg[-1]])
        t0 = time.perf_counter()
        try:
            if self._lifted is None:
                z = np.asarray(self._fn(x0, p, z_init)).reshape(-1)
                stats = self._fn.stats()
            else:
                solver, lbg, ubg, lbx, ubx = self._lifted
                z = np.asarray(solver(x0=z_init, p=np.concatenate([x0, p]), lbg=lbg, ubg=ubg, lbx=lbx,
                                      ubx=ubx)["x"]).reshape(-1)
                stats = solver.stats()
        except RuntimeError as exc:  # the solver itself crashed (e.g. NaN in an evaluation)
            return self._failed(x0, p, "failed", str(exc).splitlines()[0][:200], 0, time.perf_counter() - t0)
        solve_time = time.perf_counter() - t0
        raw = str(stats.get("return_status", ""))
        unified = str(stats.get("unified_return_status", ""))
        iters = int(stats.get("iter_count", -1))
        status = self._normalise(raw, unified, bool(stats.get("success", False)))
        if status == "failed" and iters >= self.config.max_iter:
            status = "max_iter"  # fatrop reports the iteration limit with the same code as other failures
        nz = s.nx + s.nu
        stages = z[: s.N * nz].reshape(s.N, nz)
        X = np.vstack([stages[:, : s.nx], z[s.N * nz :][None]])
        V = stages[:, s.nx :]
        U = X[:-1] @ self.design.K_delta.T + V
        return self._finish(x0, p, X, U, V, status, raw, iters, solve_time)

    def _finish(self, x0, p, X, U, V, status, raw, iters, solve_time) -> ExpertResult:
        s = self.system
        candidate = status in ("success", "acceptable") or (status == "max_iter" and self.config.accept_max_iter)
        chk = check_sequences(s, self.design, x0, U, p if s.n_p else None, problem=self.problem)
        dyn_err = float(np.max(np.abs(chk.X - X))) if np.all(np.isfinite(X)) else float("inf")
        feasible = bool(candidate and chk.feasible and dyn_err <= 1e-5)
        return ExpertResult(x0=x0, p=p, X=chk.X, U=U, V=V, cost=float(chk.cost), status=status, raw_status=raw,
                            iterations=iters, solve_time=solve_time, feasible=feasible,
                            max_violation=float(chk.max_violation), terminal_violation=float(chk.terminal_violation),
                            info={"dynamics_error": dyn_err, "backend": self.config.backend})

    def _failed(self, x0, p, status, raw, iters, t) -> ExpertResult:
        s = self.system
        nanX = np.full((s.N + 1, s.nx), np.nan)
        nanU = np.full((s.N, s.nu), np.nan)
        return ExpertResult(x0=x0, p=p, X=nanX, U=nanU, V=nanU.copy(), cost=float("inf"), status=status,
                            raw_status=raw, iterations=iters, solve_time=t, feasible=False,
                            info={"backend": self.config.backend})

    @staticmethod
    def _normalise(raw: str, unified: str, success: bool) -> str:
        r, u = raw.lower(), unified.upper()
        if "acceptable" in r:
            return "acceptable"
        if success or u == "SOLVER_RET_SUCCESS":
            return "success"
        if u == "SOLVER_RET_LIMITED" or "maximum_iterations" in r:
            return "max_iter"
        if u == "SOLVER_RET_INFEASIBLE" or "infeasib" in r:
            return "infeasible"
        return "failed"

    def shift(self, result: ExpertResult) -> tuple[np.ndarray, np.ndarray]:
        """Warm start for the next step: drop stage 0 and append the terminal controller's input
        (:meth:`TubeProblem.terminal_input`, as decision ``K_f(x_N) - K_delta x_N``) and its successor state."""
        return self.shift_prediction(result.X, result.V, result.p)

    def shift_prediction(self, X: np.ndarray, V: np.ndarray, p=None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`shift` of a prediction ``X [N+1, nx]``, ``V [N, nu]`` with scenario ``p`` (e.g. a kept
        candidate rather than a solver result) -> ``(X' [N+1, nx], V' [N, nu])``."""
        s, tp = self.system, self.problem
        pp = p if s.n_p else None
        xN = X[-1]
        uN = tp.terminal_input(tp.numpy, xN, pp)
        xN1 = s.step(xN, uN, pp)
        return np.vstack([X[1:], xN1[None]]), np.vstack([V[1:], tp.decision(tp.numpy, xN, uN)[None]])

    def closed_loop(self, x0, p=None, steps: int = 10, *, on_step=None) -> list[ExpertResult]:
        """Receding-horizon simulation on the nominal model with warm starts; stops early on failure.
        ``on_step(t, result)`` is called after each solve (e.g. to advance a progress bar)."""
        x0, p = self._validate(x0, p)
        out: list[ExpertResult] = []
        x, warm = x0, None
        for t in range(steps):
            r = self.solve(x, p if self.system.n_p else None, warm_start=warm)
            out.append(r)
            if on_step:
                on_step(t, r)
            if not r.feasible:
                break
            x = r.X[1]
            warm = self.shift(r)
        return out
