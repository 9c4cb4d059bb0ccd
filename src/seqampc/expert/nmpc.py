"""The robust NMPC expert (paper, eq. (1)-(4)) on CasADi's ``Opti``, with fatrop or IPOPT.

Decision variables ``x_0..x_N`` (multiple shooting) and ``v_0..v_{N-1}``; applied inputs
``u_k = K_delta x_k + v_k``; dynamics ``x_{k+1} = f(x_k, u_k, p)``; the row groups of the robust OCP,
:class:`seqampc.design.tube.TubeProblem` (``RobustNMPC(..., problem=)``), with a solver back-off (tightened
constraints ``g(x_k, u_k, p) + c s_k + backoff <= 0``, the terminal set, the input rate when configured); cost
``sum_k l(x_k, u_k, p) + (x_N - x_ref)^T P (x_N - x_ref)``. One builder, :func:`seqampc.expert.nlp.add_ocp`, writes
the NLP for both formulations below.

The problem is written stage by stage (per stage: dynamics first, then the path constraints) so fatrop's
structure detection finds the OCP structure. The *description* (:class:`ExpertConfig`) is separate from the
built solver (:class:`RobustNMPC`), which is built once and reused for every solve. The solver's NLP functions
are JIT-compiled and cached on disk (:mod:`seqampc.expert.codegen`); a problem too large to compile whole (the
dynamic vehicle) lifts the compiled model step out of the problem (:meth:`RobustNMPC._build_lifted`: the rest is
compiled as small functions of the decisions and the step results, :func:`seqampc.expert.nlp.build_lifted`) and uses
IPOPT with a Gauss-Newton Hessian.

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
from seqampc.design.tube import CasadiAlgebra, ProblemConfig, TubeProblem
from seqampc.errors import SeqampcError
from seqampc.expert import nlp
from seqampc.expert.codegen import (CFLAGS, FALLBACK, build_cached, codegen_enabled, compiled_step, expert_cache_dir,
                                    jit_options, problem_key)
from seqampc.expert.feasibility import check_sequences
from seqampc.expert.nlp import IPOPT_MUMPS
from seqampc.systems.base import System

__all__ = ["BACKENDS", "HESSIANS", "IPOPT_MUMPS", "STATUSES", "ExpertConfig", "ExpertResult", "RobustNMPC"]

BACKENDS = ("fatrop", "ipopt")
HESSIANS = ("exact", "gauss_newton")
CODEGEN_MAX_INSTRUCTIONS = 50_000
"""Largest NLP (SX instructions of objective and constraints) whose derivatives are compiled. Measured with gcc
-O1: the quadcopter (12.6k) compiles in ~17 s, the kinematic vehicle (4.2k) in ~7 s; the dynamic vehicle
(139k: 40 stages of the 8-substep RK4) did not finish in 9 minutes (7 GB), and at -O0 it took 6 minutes and ran
slower than the SX VM; it stays on the VM."""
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
class ExpertConfig(ProblemConfig):
    """Description of the expert: the robust OCP it solves (the :class:`~seqampc.design.tube.ProblemConfig`
    fields it extends: ``stage_margin``, ``terminal_eta``, the input rate) and the solver settings below."""

    backend: str = "auto"
    """"fatrop" (structure-exploiting interior point), "ipopt" (reference), or "auto": the system's
    ``solver_hints.backend``, chosen per system by speed x verified success in ``benchmarks/expert_speed.py``; IPOPT
    for a problem with soft rows (on the double integrator fatrop reached IPOPT's optimum to 1e-10 with active
    slacks but reported "failed" or hit its iteration limit, while IPOPT converged in 11-14 iterations)."""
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

    _PREFIX = "expert "

    def __post_init__(self) -> None:
        super().__post_init__()  # every field's type, then the problem fields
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

    def identity(self) -> dict:
        """The solver fields (``dataclasses.asdict`` order) followed by the problem's
        :meth:`~seqampc.design.tube.ProblemConfig.identity` (its fields at their default left out, so datasets of
        the design's problem keep the identity they had before the fields existed)."""
        d = dataclasses.asdict(self)
        return {**{k: v for k, v in d.items() if k not in self.PROBLEM_FIELDS}, **ProblemConfig.identity(self)}

    @classmethod
    def from_identity(cls, identity: dict) -> ExpertConfig:
        """The expert config an :meth:`identity` dict (e.g. a dataset's ``expert`` attribute) describes; an
        unknown key is one line."""
        valid = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(identity) - valid)
        if bad:
            raise SeqampcError(f"expert identity has unknown field(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}")
        return cls(**identity)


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
        if problem is not None and not cfg.problem_is_default and cfg.problem_config() != problem.config:
            raise SeqampcError("RobustNMPC: pass either problem= or an ExpertConfig with problem fields "
                               "(stage_margin/terminal_eta/input_rate), not both")
        self.problem = problem if problem is not None else cfg.problem(system, design)
        if cfg.backend == "auto":  # soft rows: IPOPT (fatrop stops short of converging when slacks are active)
            soft = any(g.soft for g in self.problem.stage_groups)
            cfg = dataclasses.replace(cfg, backend="ipopt" if soft else system.solver_hints.backend)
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
        s, d, cfg, tp = self.system, self.design, self.config, self.problem
        cm = s.casadi
        N, nx, n_p = s.N, s.nx, s.n_p
        if len(d.s) != N + 1:
            raise SeqampcError(f"design horizon {len(d.s) - 1} != system horizon {N}; recompute the design")
        self._lifted = None
        if self.compiler:
            M = tp.brake_steps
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
        opti = ca.Opti()
        v = nlp.NLPVariables.make(tp, lambda name, n: opti.variable(n))
        x0 = opti.parameter(nx)
        p = opti.parameter(n_p) if n_p else ca.DM.zeros(0, 1)
        r = opti.parameter(s.nu + 1) if tp.has_rate else None  # [u_prev; has_prev] of the rate rows
        rows = nlp.OptiRows(opti)
        # the TubeProblem's rows on CasADi vectors, with the (compiled) step
        opti.minimize(nlp.add_ocp(tp, CasadiAlgebra(s, cm.step), v, x0, p, r, cfg.backoff, rows))
        # One Function (x0, p, z_init) -> z over all stage-ordered variables z = [x_0, v_0, ..., x_N]: calling it
        # skips Opti's per-solve bookkeeping (measured ~20 ms on the kinematic vehicle vs 0.4 ms here).
        z = v.z()
        self._sizes = v.sizes()
        p_in = p if n_p else opti.parameter(0)
        self._opti, self._X, self._V, self._x0, self._p = opti, v.X, v.V, x0, p
        # the NLP functions are generated and compiled (or loaded from the cache) here
        jit = jit_options(s, d, cfg, self.compiler, tp) if self.compiler else {}
        hess = nlp.gauss_newton_hessian(opti, rows.step_rows) if cfg.hessian == "gauss_newton" else None
        ins, names = ([x0, p_in, r, z], ["x0", "p", "r", "z_init"]) if r is not None else \
            ([x0, p_in, z], ["x0", "p", "z_init"])

        def build(jit: dict) -> None:  # again with fresh objects if cached ones fail to link or load
            nlp.build_solver(opti, cfg, jit, hess)
            self._fn = opti.to_function("robust_nmpc", ins, [z], names, ["z"])

        build_cached(jit, build, self.compiler)
        self._guess = self._guess_function()

    _simple_bounds = staticmethod(nlp.simple_bounds)

    def _build_lifted(self, step: ca.Function) -> None:
        """The lifted formulation (:func:`seqampc.expert.nlp.build_lifted`), its functions compiled into one
        cached library per problem."""
        from seqampc.utils.ccompile import load_library

        s, cfg = self.system, self.config
        key = expert_cache_dir() / problem_key(s, self.design, cfg, self.problem)

        def library(fns):
            return load_library(fns, key, "nlp", self.compiler, [*CFLAGS, "-fPIC", "-shared"], FALLBACK,
                                lambda so: [ca.external(fn.name(), str(so)) for fn in fns])

        self._lifted, self._sizes = nlp.build_lifted(self.problem, cfg, step, library)

    # ----------------------------------------------------------------------------------------------------
    def _guess_function(self) -> ca.Function:
        """The cold-start guess as one SX function ``(x0, p) -> z_init`` in the solver's stage order
        (:meth:`TubeProblem.initial_guess`; with rate rows ``w_k`` the guess's previous input, ``w_0 = u_0``, and
        zero slacks)."""
        s, tp = self.system, self.problem
        x0, p = ca.SX.sym("x0", s.nx), ca.SX.sym("p", s.n_p)
        la = CasadiAlgebra(s)
        xs, vs = tp.initial_guess(la, x0, p)
        parts = {"x": xs, "v": vs, "w": [], "s": []}
        if tp.has_rate:
            us = [tp.applied_input(la, x, v) for x, v in zip(xs, vs)]
            parts["w"] = tp.previous_inputs(us) + [us[-1]]
        it = {k: iter(v) for k, v in parts.items()}
        z = [next(it[kind]) if kind != "s" else ca.SX.zeros(n) for kind, n in self._sizes]
        return ca.Function("initial_guess", [x0, p], [ca.vertcat(*z)], ["x0", "p"], ["z_init"])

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

    def solve(self, x0, p=None, warm_start=None, u_prev=None) -> ExpertResult:
        """Solve the robust OCP from ``x0 [nx]`` with scenario ``p [n_p]``.

        Args:
            warm_start: ``None`` (cold start), an :class:`ExpertResult`, or ``(X [N+1, nx], V [N, nu])``.
                A previous closed-loop solution should be shifted first (:meth:`shift`).
            u_prev: the previously applied input ``[nu]`` (the rate rows' ``u_{-1}``; None: no rate row at stage
                0). Ignored by a problem without rate rows.
        Returns:
            An :class:`ExpertResult`; ``feasible`` is True only if the NumPy check passed. Statuses follow the
            rule of :data:`STATUSES`: NaN/inf values give ``invalid_input``, an unsolvable state a status.
        Raises:
            SeqampcError: ``x0``, ``p`` or ``u_prev`` of the wrong shape, or ``p`` missing for a system with
            parameters.
        """
        r = self._solve_once(x0, p, warm_start, u_prev)
        fb = self.config.fallback
        if not r.feasible and r.status != "invalid_input" and fb is not None and fb != self.config.backend:
            if self._fallback_solver is None:
                self._fallback_solver = RobustNMPC(self.system, self.design,
                                                   dataclasses.replace(self.config, backend=fb, fallback=None,
                                                                       hessian="auto"),
                                                   codegen=self._codegen_arg, problem=self.problem)
            r2 = self._fallback_solver._solve_once(x0, p, warm_start, u_prev)
            r2.solve_time += r.solve_time
            r2.info["fallback_from"] = {"backend": self.config.backend, "status": r.status}
            return r2
        return r

    def _rate_parameter(self, u_prev) -> np.ndarray | None:
        """``[u_prev; has_prev]`` of the rate rows (None without them)."""
        if not self.problem.has_rate:
            return None
        nu = self.system.nu
        if u_prev is None:
            return np.zeros(nu + 1)
        u = np.asarray(u_prev, dtype=float).reshape(-1)
        if u.shape != (nu,) or not np.all(np.isfinite(u)):
            raise SeqampcError(f"u_prev must be {nu} finite entries (the previously applied input); got {u_prev!r}")
        return np.concatenate([u, [1.0]])

    def _solve_once(self, x0, p, warm_start, u_prev=None) -> ExpertResult:
        s, tp = self.system, self.problem
        x0, p = self._validate(x0, p)
        r = self._rate_parameter(u_prev)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(p))):
            return self._failed(x0, p, "invalid_input", "non-finite x0 or p", 0, 0.0)
        if warm_start is None:
            z_init = np.asarray(self._guess(x0, p)).reshape(-1)
        else:
            Xg, Vg = (warm_start.X, warm_start.V) if isinstance(warm_start, ExpertResult) else warm_start
            z_init = self._pack(Xg, Vg, u_prev)
        t0 = time.perf_counter()
        try:
            if self._lifted is None:
                args = (x0, p, z_init) if r is None else (x0, p, r, z_init)
                z = np.asarray(self._fn(*args)).reshape(-1)
                stats = self._fn.stats()
            else:
                solver, lbg, ubg, lbx, ubx = self._lifted
                xp = np.concatenate([x0, p] + ([] if r is None else [r]))
                z = np.asarray(solver(x0=z_init, p=xp, lbg=lbg, ubg=ubg, lbx=lbx, ubx=ubx)["x"]).reshape(-1)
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
        blocks = nlp.unpack(self._sizes, z)
        X, V = np.stack(blocks["x"]), np.stack(blocks["v"])
        U = tp.applied_input(tp.numpy, X[:-1], V)
        return self._finish(x0, p, X, U, V, status, raw, iters, solve_time, u_prev)

    def _pack(self, X, V, u_prev=None) -> np.ndarray:
        """The solver's ``z`` of a prediction ``X [N+1, nx]``, ``V [N, nu]`` (with rate rows: ``w`` the previous
        inputs along it, slacks 0)."""
        if len(self._sizes) == 2 * self.system.N + 1:  # [x_0, v_0, ..., x_N]
            return np.concatenate([np.hstack([X[:-1], V]).ravel(), X[-1]])
        tp = self.problem
        us = list(tp.applied_input(tp.numpy, np.asarray(X)[:-1], np.asarray(V)))
        w = tp.previous_inputs(us, None if u_prev is None else np.asarray(u_prev, dtype=float)) + [us[-1]]
        return nlp.pack(self._sizes, {"x": list(X), "v": list(V), "w": w,
                                      "s": [np.zeros(n) for kind, n in self._sizes if kind == "s"]})

    def _finish(self, x0, p, X, U, V, status, raw, iters, solve_time, u_prev=None) -> ExpertResult:
        s = self.system
        candidate = status in ("success", "acceptable") or (status == "max_iter" and self.config.accept_max_iter)
        chk = check_sequences(s, self.design, x0, U, p if s.n_p else None, problem=self.problem, u_prev=u_prev)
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
        candidate rather than a solver result) -> ``(X' [N+1, nx], V' [N, nu])`` (:meth:`TubeProblem.shift`)."""
        tp = self.problem
        xs, vs = tp.shift(tp.numpy, list(V), X[-1], p if self.system.n_p else None, xs=list(X))
        return np.stack(xs), np.stack(vs)

    def closed_loop(self, x0, p=None, steps: int = 10, *, on_step=None, u_prev=None) -> list[ExpertResult]:
        """Receding-horizon simulation on the nominal model with warm starts; stops early on failure.
        ``on_step(t, result)`` is called after each solve (e.g. to advance a progress bar). ``u_prev``: the input
        applied before ``x0`` (rate rows; later steps pass the input applied at the step before)."""
        x0, p = self._validate(x0, p)
        out: list[ExpertResult] = []
        x, warm = x0, None
        for t in range(steps):
            r = self.solve(x, p if self.system.n_p else None, warm_start=warm, u_prev=u_prev)
            out.append(r)
            if on_step:
                on_step(t, r)
            if not r.feasible:
                break
            x, u_prev = r.X[1], r.U[0]
            warm = self.shift(r)
        return out
