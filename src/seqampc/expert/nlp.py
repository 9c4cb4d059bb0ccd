"""The expert's NLP, written once: the robust OCP's rows (:class:`~seqampc.design.tube.TubeProblem`) added stage by
stage to a *sink*, which either poses them on CasADi's ``Opti`` (:class:`OptiRows`: fatrop's structure detection,
IPOPT) or collects them as ``lbg <= g <= ubg`` (:class:`ListRows`: the lifted formulation of a problem too large
to compile whole, :func:`build_lifted`).

Decision variables per stage ``k``: ``x_k`` (multiple shooting), ``w_k`` (the previous input, only with rate
rows: a lifted state ``w_{k+1} = u_k``, so every row involves one stage only, as fatrop needs), ``v_k`` and
``s_k`` (the slacks of soft rows, :attr:`~seqampc.design.tube.RowGroup.slacks`). ``z`` stacks them stage by stage, ``[x_0, (w_0,) v_0, (s_0,) x_1, ..., x_N
(, w_N)]``. Per stage the dynamics come first, then the initial condition (stage 0), then the row groups; the
terminal groups last. Hard rows are imposed with the solver back-off, ``expr <= rhs - backoff`` (the ellipsoid
also ``rhs (1 - 1e-6)``); a soft row is ``expr - s <= rhs``, ``s >= 0``, with ``z_l sum s + Z_l sum s^2`` in the
cost. The rate rows' parameter ``r = [u_prev (nu), has_prev (1)]`` fixes ``w_0 = u_prev`` when ``has_prev = 1``
and ``w_0 = u_0`` (no rate row at stage 0) when it is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from seqampc.design.tube import CasadiAlgebra, TubeProblem
from seqampc.errors import SeqampcError

__all__ = ["IPOPT_MUMPS", "ListRows", "NLPVariables", "OptiRows", "add_ocp", "build_lifted", "build_solver",
           "gauss_newton_hessian", "simple_bounds"]

IPOPT_MUMPS = {"mumps_scaling": 0, "mumps_permuting_scaling": 0, "mumps_pivot_order": 0}
"""MUMPS settings of every IPOPT solve: no scaling of the KKT matrix and AMD ordering (the defaults compute a
scaling and choose an ordering in every factorisation). Pure linear algebra: on the benchmark states the iterates
are the same (same iteration counts, optima equal to 1e-15 on the kinematic vehicle and quadcopter, to 1e-9 on
the dynamic vehicle), and a dynamic vehicle solve takes ~25% less time (``benchmarks/results/expert_speed.md``)."""


@dataclass
class NLPVariables:
    """The NLP's symbols, per stage: ``X [N+1]`` (nx), ``V [N]`` (nu), ``W [N+1]`` (nu; rate rows only, else
    empty), ``S [N]`` (soft rows' slacks, else empty)."""

    X: list
    V: list
    W: list
    S: list

    @classmethod
    def make(cls, tp: TubeProblem, sym) -> NLPVariables:
        """``sym(name, n)`` creates a symbol (``opti.variable``, ``SX.sym``), in stage order."""
        s, N = tp.system, tp.N
        n_soft = sum(g.n_slacks for g in tp.stage_groups)
        X, V, W, S = [], [], [], []
        for k in range(N + 1):
            X.append(sym(f"x{k}", s.nx))
            if tp.has_rate:
                W.append(sym(f"w{k}", s.nu))
            if k < N:
                V.append(sym(f"v{k}", s.nu))
                if n_soft:
                    S.append(sym(f"s{k}", n_soft))
        return cls(X, V, W, S)

    def blocks(self, k: int) -> list:
        """The variables of stage ``k`` in ``z`` order."""
        out = [self.X[k]] + ([self.W[k]] if self.W else [])
        if k < len(self.V):
            out += [self.V[k]] + ([self.S[k]] if self.S else [])
        return out

    def z(self):
        return ca.vertcat(*[b for k in range(len(self.X)) for b in self.blocks(k)])

    def sizes(self) -> list[tuple[str, int]]:
        """``[(kind, size)]`` of the blocks of ``z`` in order (kind ``"x"``, ``"w"``, ``"v"``, ``"s"``)."""
        out = []
        for k in range(len(self.X)):
            out.append(("x", self.X[k].numel()))
            if self.W:
                out.append(("w", self.W[k].numel()))
            if k < len(self.V):
                out.append(("v", self.V[k].numel()))
                if self.S:
                    out.append(("s", self.S[k].numel()))
        return out


def unpack(sizes: list[tuple[str, int]], z: np.ndarray) -> dict[str, list[np.ndarray]]:
    """``z`` split into its blocks -> ``{"x": [...], "w": [...], "v": [...], "s": [...]}``."""
    out = {"x": [], "w": [], "v": [], "s": []}
    i = 0
    for kind, n in sizes:
        out[kind].append(z[i:i + n])
        i += n
    return out


def pack(sizes: list[tuple[str, int]], parts: dict[str, list]) -> np.ndarray:
    """The inverse of :func:`unpack`."""
    it = {k: iter(v) for k, v in parts.items()}
    return np.concatenate([np.asarray(next(it[kind]), dtype=float).reshape(n) for kind, n in sizes])


class OptiRows:
    """Poses the rows on an ``Opti``; ``step_rows``: the constraint indices that contain the model step (left out
    of the Gauss-Newton Hessian, :func:`gauss_newton_hessian`)."""

    def __init__(self, opti: ca.Opti) -> None:
        self.opti, self.step_rows = opti, []

    def _mark(self, expr, through_step: bool) -> None:
        if through_step:
            self.step_rows.extend(range(self.opti.ng, self.opti.ng + expr.numel()))

    def eq(self, lhs, rhs=None, through_step: bool = False) -> None:
        self._mark(lhs, through_step)
        self.opti.subject_to(lhs == (0 if rhs is None else rhs))

    def le(self, expr, ub, through_step: bool = False) -> None:
        self._mark(expr, through_step)
        self.opti.subject_to(expr <= (float(ub) if np.ndim(ub) == 0 else ca.DM(np.asarray(ub, dtype=float))))


class ListRows:
    """Collects the rows as ``lbg <= g <= ubg`` -> :meth:`result` ``(g, lbg, ubg)``."""

    def __init__(self) -> None:
        self.rows, self.lo, self.hi = [], [], []

    def _add(self, expr, lower, upper) -> None:
        self.rows.append(expr)
        self.lo.append(np.broadcast_to(lower, (expr.numel(),)))
        self.hi.append(np.broadcast_to(upper, (expr.numel(),)))

    def eq(self, lhs, rhs=None, through_step: bool = False) -> None:
        self._add(lhs if rhs is None else lhs - rhs, 0.0, 0.0)

    def le(self, expr, ub, through_step: bool = False) -> None:
        self._add(expr, -np.inf, ub)

    def result(self):
        return ca.vertcat(*self.rows), np.concatenate(self.lo), np.concatenate(self.hi)


def add_ocp(tp: TubeProblem, la, v: NLPVariables, x0, p, r, backoff: float, rows):
    """Add the robust OCP's rows (module docstring) to ``rows`` (:class:`OptiRows` or :class:`ListRows`) and
    return its cost. ``r``: the rate rows' parameter ``[u_prev; has_prev]`` (unused without rate rows)."""
    N, nu = tp.N, tp.system.nu
    X, V, W, S = v.X, v.V, v.W, v.S
    stage_costs, penalties = [], []
    for k in range(N):
        uk = tp.applied_input(la, X[k], V[k])
        rows.eq(X[k + 1], la.step(X[k], uk, p), through_step=True)
        if W:
            rows.eq(W[k + 1], uk)
        if k == 0:
            rows.eq(X[0], x0)
            if W:
                rows.eq(W[0], r[nu] * r[:nu] + (1 - r[nu]) * uk)
        i = 0
        for grp, expr in tp.stage_rows(la, X[k], uk, p, W[k] if W else None):
            if not grp.soft:
                rows.le(expr, grp.rhs_at(k) - backoff)
                continue
            sk = S[k][i:i + grp.n_slacks]
            i += grp.n_slacks
            rows.le(expr - (sk if grp.slacks is None else ca.vertcat(*[sk[j] for j in grp.slacks])), grp.rhs_at(k))
            rows.le(-sk, 0.0)
            zl, Zl = grp.weights
            penalties.append(zl * ca.sum1(sk) + Zl * ca.sumsqr(sk))
        stage_costs.append(tp.stage_cost(la, X[k], uk, p))
    eN = tp.terminal_error(la, X[N], p)
    # one error expression, two quadratic forms (cost and constraint): sharing the form would change the
    # derivatives' rounding and so the iterates of a solve stopped at max_iter
    cost = tp.cost(stage_costs, tp.terminal_value(la, X[N], p, eN), penalties)
    for grp, expr, through in tp.terminal_rows(la, X[N], p, eN):
        if not grp.in_solver:
            continue  # the rest of a braking rollout with M > 0 holds by construction of K_f (the check verifies)
        if grp.kind == "rest":
            rows.eq(expr, through_step=through)
        elif grp.kind == "ellipsoid":
            if grp.rhs <= 0:
                raise SeqampcError(f"{tp.system.name}: the tightened terminal set is empty; reduce the disturbance "
                                   f"bound")
            rows.le(expr, grp.rhs * (1 - grp.relative_backoff) - backoff)
        else:
            rows.le(expr, grp.rhs - backoff, through_step=through)
    return cost


def gauss_newton_hessian(opti: ca.Opti, step_rows: list[int]) -> ca.Function:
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
        idx = list(range(row, row + expr.numel()))
        row += expr.numel()
        if not skip.intersection(idx):
            lag = lag + ca.dot(lam_g[idx], ca.vec(expr))
    H = ca.triu(ca.hessian(lag, z)[0])
    return ca.Function("nlp_hess_l", [z, par, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                       ["hess_gamma_x_x"]).expand()


def build_solver(opti, cfg, jit: dict, hess: ca.Function | None = None, expand: bool = True) -> None:
    """Attach fatrop or IPOPT (``cfg``: the resolved :class:`~seqampc.expert.ExpertConfig`) to ``opti``."""
    if cfg.backend == "fatrop":
        opts = {"expand": True, "structure_detection": "auto", "print_time": False, "debug": False,
                "fatrop": {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "mu_init": 1e-1}, **jit}
        opti.solver("fatrop", opts)
    else:
        extra = {"hess_lag": hess} if hess is not None else {}
        opti.solver("ipopt", {"expand": expand, "print_time": False, **jit, **extra},
                    {"print_level": 0, "max_iter": cfg.max_iter, "tol": cfg.tol, "sb": "yes",
                     "constr_viol_tol": 1e-9, "mu_strategy": "adaptive", **IPOPT_MUMPS})


def simple_bounds(z, g, lbg, ubg, others) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


class _LiftedStep:
    """A stand-in for the model step while :func:`build_lifted` writes the OCP: call ``k`` returns column ``k`` of
    the symbolic step results ``S`` and records its arguments (``x``, ``u``). With Jacobians ``JX[k]``, ``JU[k]``
    and argument values ``XA``, ``UA`` it returns the linearisation ``S_k + JX_k (x - XA_k) + JU_k (u - UA_k)``
    instead, whose derivative in the decisions is the chain rule through the step."""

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


def build_lifted(tp: TubeProblem, cfg, step: ca.Function, library):
    """The expert of a problem too large to compile whole (the dynamic vehicle: 42 calls of the 8-substep RK4),
    IPOPT with the Gauss-Newton Hessian. The step outputs are lifted out of the problem's expressions: with ``S``
    the ``nx x (N + M)`` matrix of step results, the cost, the constraints (state and arena bounds as variable
    bounds, :func:`simple_bounds`), the constraint Jacobian (``dg/dz + dg/dS dS/dz``, with the step's Jacobians
    as inputs) and the Hessian (``S`` held fixed: exactly the Gauss-Newton Hessian of
    :func:`gauss_newton_hessian`) are small SX functions of ``(z, [x0; p; r], S)``, compiled by ``library(fns)``
    into one cached library per problem; a solve evaluates the compiled step and its Jacobian once per stage and
    call (a map over the horizon, then the braking rollout) and these functions, without symbolic
    differentiation through the step at run time. Same iterates as the Opti formulation up to the variable
    bounds (``benchmarks/results/expert_speed.md``) -> ``((solver, lbg, ubg, lbx, ubx), z sizes)``."""
    s = tp.system
    N, nx, nu, n_p = s.N, s.nx, s.nu, s.n_p
    M = tp.brake_steps
    v = NLPVariables.make(tp, lambda name, n: ca.SX.sym(name, n))
    z = v.z()
    n_r = nu + 1 if tp.has_rate else 0
    x0, p, r, S = ca.SX.sym("x0", nx), ca.SX.sym("p", n_p), ca.SX.sym("r", n_r), ca.SX.sym("S", nx, N + M)
    xp = ca.vertcat(x0, p, r)

    def ocp(lifted):
        sink = ListRows()
        f = add_ocp(tp, CasadiAlgebra(s, lifted), v, x0, p, r, cfg.backoff, sink)
        return (f, *sink.result())

    lifted = _LiftedStep(S)
    f, g, lbg, ubg = ocp(lifted)
    keep, lbx, ubx = simple_bounds(z, g, lbg, ubg, ca.vertcat(xp, ca.vec(S)))
    rows = np.flatnonzero(keep).tolist()
    g, lbg, ubg = g[rows], lbg[keep], ubg[keep]
    jstep = step.jacobian()
    JX = [ca.SX.sym(f"jx{k}", jstep.sparsity_out(0)) for k in range(N + M)]
    JU = [ca.SX.sym(f"ju{k}", jstep.sparsity_out(1)) for k in range(N + M)]
    XA, UA = ca.SX.sym("xa", nx, N + M), ca.SX.sym("ua", nu, N + M)
    g_lin = ocp(_LiftedStep(S, JX, JU, XA, UA))[1][rows]
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.numel())
    H = ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), z)[0])
    hess_in = [z, xp, S] if ca.depends_on(H, ca.vec(S)) else [z, xp]  # no step evaluation when possible
    fns = [ca.Function("nmpc_args", [z, xp, S], [ca.horzcat(*lifted.x), ca.horzcat(*lifted.u)]),
           ca.Function("nmpc_f", [z, xp], [f, ca.gradient(f, z)]),
           ca.Function("nmpc_g", [z, xp, S], [g]),
           ca.Function("nmpc_jac_g", [z, xp, S, ca.horzcat(*JX), ca.horzcat(*JU), XA, UA], [ca.jacobian(g_lin, z)]),
           ca.Function("nmpc_hess", [*hess_in, lam_f, lam_g], [H])]
    args, fc, gc, jac, hess = library(fns)
    return (_lifted_solver(tp, cfg, step, args, fc, gc, jac, hess), lbg, ubg, lbx, ubx), v.sizes()


def _lifted_solver(tp: TubeProblem, cfg, step, args, fc, gc, jac, hess) -> ca.Function:
    """IPOPT on the compiled functions of :func:`build_lifted`, glued in MX: ``S`` from the mapped step over the
    horizon, then the ``M`` braking steps (their arguments depend on the previous results)."""
    s, M = tp.system, tp.brake_steps
    N, nx = s.N, s.nx
    z, xp = ca.MX.sym("z", gc.size1_in(0)), ca.MX.sym("xp", gc.size1_in(1))
    p = xp[nx:] if not tp.has_rate else xp[nx:nx + s.n_p]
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
