"""Repair a proposal in bounded time before the check (issue #28): ``k`` Gauss-Newton iterations on the tightened
OCP, warm-started from the proposal, as one fixed-size CasADi function (compiled to C like the filter).

Why. The wrapper applies the candidate whenever the proposal fails its check, and on the vehicles most failures
are the cost gate alone: the network is close to the expert but not close enough to beat a shifted optimal plan.
A few Newton-type iterations on the same problem from the proposal lower its cost and restore its rows; the
unchanged check and gate then decide, so safety does not depend on the repair (a repaired proposal is applied only
if it passes exactly the test a proposal passes).

The problem. Decisions ``V [N, nu]`` (``u_k = K_delta x_k + v_k``) from the current state ``x``; everything is
:class:`~seqampc.design.tube.TubeProblem`'s: its nominal rollout, its cost ``J(V)`` and its row groups (stage
rows, input-rate rows, the terminal set or the braking rows; soft groups are treated as hard rows, the rest
equalities as equalities), evaluated on CasADi values (the merit of a point) and, stage by stage
(:meth:`TubeProblem.stage`), on :class:`~seqampc.design.algebra.SensitivityAlgebra` values (its linearisation).
Each row is normalised (``viol / scale``; the ellipsoid in its norm form ``sqrt(V_f / level) - 1``, the same set
with a linearisation that holds over longer steps: ``P`` is steep) and enters through a quadratic exterior
penalty at a margin ``m``: ``phi(V) = J(V) + mu/2 sum_i max(0, c_i(V) + m)^2``.

One iteration (:class:`RepairConfig`):

1. a **Gauss-Newton step** on ``phi``: the linearised dynamics ``dx_{k+1} = A_k dx_k + B_k dv_k``, the cost's
   Gauss-Newton Hessian per stage, the active rows' ``mu C' C``, an optional relative damping of the cost's input block;
   solved by a Riccati recursion (``O(N (nx + nu)^3)``, not the ``O((N nu)^3)`` of a condensed solve) ``inner``
   times, each time with the rows active at the last solution (semismooth Newton on the linearised penalty);
   then a fixed backtracking: each of ``step_sizes`` is tried and the trial with the lowest ``phi`` goes on;
2. ``projections`` **restoration steps**: the same solve without the cost (the minimum-norm correction onto the
   linearised rows) at a fresh linearisation, a full step each.

The start is the proposal projected like the check projects it (applied inputs clipped to the tightened box). The
output is the best of every point evaluated (the start included) under the check's own verdict: a sequence that
passes every row beats one that does not, the cheaper of two passing ones wins, and of two failing ones the
smaller worst normalised violation. A repair therefore never returns something the check likes less than the
projected proposal. A proposal with a NaN or inf entry is returned as it is (inadmissible as such). The rate rows'
previous input is held at its value in the linearisation (the rows are evaluated exactly in the merit).

Cost. Fixed: per iteration ``1 + projections`` linearisations (``N`` model Jacobians), ``(1 + projections) inner``
Riccati passes and ``len(step_sizes) + projections`` rollouts; no loop runs to convergence, so the worst case is
the typical case. ``benchmarks/repair.py`` times it against the expert's warm solve and a real-time iteration.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from seqampc.design.algebra import Sensitive, SensitivityAlgebra
from seqampc.design.tube import CasadiAlgebra, TubeProblem
from seqampc.errors import SeqampcError

__all__ = ["REPAIR_INPUTS", "REPAIR_OUTPUTS", "RepairConfig", "Repairer", "build_repair"]

_DBL_MAX = float(np.finfo(float).max)

REPAIR_INPUTS = ("x", "p", "V")
"""Input names of the repair function; a problem with input-rate rows appends ``"u_prev"`` (NaN: none)."""
REPAIR_OUTPUTS = ("V_repaired", "best", "cost", "violation")
"""Output names: the repaired decisions ``[N, nu]``, the iterate chosen (0: the projected proposal), its cost
``J`` and its worst normalised violation (``<= 0``: every row holds with the margin)."""


@dataclass(frozen=True)
class RepairConfig:
    """The repair step (module docstring). ``iterations = 0`` switches it off.

    The defaults were chosen by measurement: in the wrapped closed loop of trained Seq-AMPC policies
    (``benchmarks/repair_closed_loop.py``: ``benchmarks/results/repair_closed_loop_<system>.md``, the second
    edition's ``rnn_s0``) and on synthetic proposals (``benchmarks/results/repair.md``, ``repair_damping.md``)."""

    iterations: int = 0
    """Gauss-Newton iterations ``k`` (0: no repair; the proposal reaches the check as it is)."""
    penalty: float = 1e8
    """Weight ``mu`` of the rows' quadratic exterior penalty (rows normalised by their scale)."""
    margin: float = 1e-3
    """Margin ``m`` the penalty pushes each normalised row to (``c_i <= -m``): the exterior penalty leaves an
    active row violated by about ``lambda_i / mu``, which the margin absorbs."""
    damping: float = 0.0
    """Levenberg-Marquardt damping of the cost's input block per stage, relative: ``damping tr(L_vv) / nu`` (0: a
    full Gauss-Newton step; ``1e-12`` is always added). In the closed loop each step's repaired proposal must
    beat the shifted repaired plan of the step before, which is close to the optimum, so only a step that
    reaches the linearised problem's minimiser passes the strict cost gate: on the quadcopter (k = 1, 100
    rollouts, ``repair_closed_loop_quadcopter.md``) 77.2 / 10.9 / 3.6% intervention steps at damping 10 /
    0.001 / 0. On synthetic proposals (the optimum plus i.i.d. noise, ``repair_damping.md``) a damped step
    restores a few more rows, which a trained policy's closed loop does not need."""
    projections: int = 1
    """Restoration steps after each iteration's step (rows only, at a fresh linearisation): the rows of a
    steep terminal set curve away from a step along them, and each projection brings them closer. On the
    quadcopter (k = 1, inner 1) 1 / 2 / 4 / 6 projections left 3.7 / 1.7 / 0.9 / 0.4% intervention steps and a
    mean cost ratio of 1.30 / 1.17 / 1.12 / 1.05 against the expert, the worst repaired step at 19 / 24 / 36 /
    46% of the expert's median warm solve: one keeps issue #28's bound (25%) with a margin on a busy machine;
    on the kinematic vehicle a second changed nothing."""
    inner: int = 1
    """Riccati passes per step (semismooth Newton on the linearised rows: each pass after the first uses the
    rows active at the last one's solution). One: a second pass left the quadcopter's intervention steps at
    3.6% (3.7% with one) for 1.5x the time, and the kinematic vehicle's at 87.0% (88.3%)."""
    step_sizes: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1)
    """The fixed backtracking of each iteration: every fraction of the Gauss-Newton step is tried (one rollout
    each), the trial with the lowest penalty function ``phi`` is the next iterate."""

    def __post_init__(self) -> None:
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 0:
            raise SeqampcError(f"repair iterations must be an integer >= 0 (0: off); got {self.iterations!r}")
        for name in ("projections", "inner"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "projections" else 1):
                raise SeqampcError(f"repair {name} must be an integer >= {0 if name == 'projections' else 1}; "
                                   f"got {v!r}")
        for name in ("penalty", "margin", "damping"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise SeqampcError(f"repair {name} must be a finite number >= 0; got {v!r}")
        if not (isinstance(self.step_sizes, tuple) and self.step_sizes
                and all(isinstance(a, (int, float)) and 0 < a <= 1 for a in self.step_sizes)):
            raise SeqampcError(f"repair step_sizes must be a non-empty tuple of fractions in (0, 1]; got "
                               f"{self.step_sizes!r}")
        if self.iterations and self.penalty <= 0:
            raise SeqampcError("repair penalty must be > 0 when the repair is on (the rows enter through it)")

    @property
    def active(self) -> bool:
        return self.iterations > 0

    def to_dict(self) -> dict:
        """The fields as JSON values (tuples as lists): what an evaluation's identity records of its repair."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in dataclasses.fields(self)}


def _finite(a):
    """1 iff the scalar ``a`` is finite (false for NaN and +-inf)."""
    return ca.fabs(a) <= _DBL_MAX


def _value(a):
    return a.v if isinstance(a, Sensitive) else a


def _scaled(a, d):
    """``a / d`` row by row (``d`` a vector of positive scales, or a number)."""
    if not isinstance(a, Sensitive):
        return a / d
    inv = 1 / d
    return Sensitive(a.v * inv, (ca.diag(inv) if np.ndim(inv) else inv) @ a.J)


def _norm_form(a, level: float):
    """The ellipsoid row ``V_f - level`` in its norm form ``sqrt(V_f / level) - 1``: the same set, with a
    linearisation that holds over much larger steps than the quadratic's (``P`` is steep)."""
    if not isinstance(a, Sensitive):
        return ca.sqrt(a / level + 1e-12) - 1
    r = ca.sqrt(a.v / level + 1e-12)
    return Sensitive(r - 1, a.J / (2 * level * r))


def _pieces(tp: TubeProblem, la, x0, vs, p, u_prev, tol: float):
    """The problem's rollout, rows and cost at decisions ``vs`` (a list of ``N`` vectors) on CasADi values ->
    ``(c, t, eq, cost, xs, prev)``: the hard rows' normalised values ``c`` (soft rows too: the step treats them
    as hard; the ellipsoid in its norm form), their margins to the check's tolerance ``t`` (``<= 0``: the check
    passes them; soft rows excluded, their penalties are in ``cost``), the equality flags (a constant), ``J``,
    the rollout's states and the rate rows' previous inputs (None without rate rows)."""
    xs, us = tp.rollout(la, x0, vs, p)
    prev = [None] * tp.N
    if tp.has_rate:  # u_prev given: a fixed input; none (NaN): the row of stage 0 is u_0 - u_0
        prev = tp.previous_inputs(us, ca.if_else(_finite(ca.sum1(u_prev)), u_prev, us[0]))
    cs, ts, eq, pens, ls = [], [], [], [], []
    for k in range(tp.N):
        for grp, expr in tp.stage_rows(la, xs[k], us[k], p, prev[k]):
            viol = tp.violation(la, grp, expr, k)
            cs.append(_scaled(viol, _scale(grp)))
            eq += [0.0] * grp.n
            if grp.soft:  # the check prices them instead of requiring them: so does the merit
                pens.append(tp.penalty(la, grp, viol))
            else:
                ts.append(viol - tol)
        ls.append(tp.stage_cost(la, xs[k], us[k], p))
    cT, tT, eqT, vf = _terminal(tp, la, xs[-1], p, tol)
    cost = tp.cost(ls, vf, pens)
    return ca.vertcat(*cs, cT), ca.vertcat(*ts, tT), ca.vertcat(ca.DM(eq), eqT), cost, xs, prev


def _scale(grp):
    return np.broadcast_to(np.asarray(grp.scale, dtype=float), (grp.n,))


def _terminal(tp: TubeProblem, alg, xN, p, tol: float):
    """The terminal rows at ``x_N`` over ``alg`` -> ``(c, t, eq, V_f)`` as in :func:`_pieces`; the ellipsoid in
    its norm form."""
    cs, ts, eq = [], [], []
    for grp, expr, _ in tp.terminal_rows(alg, xN, p):
        if not grp.in_solver:  # the rest of a braking rollout with M > 0: it holds by construction
            continue
        if grp.kind == "rest":  # equalities: their residual itself, no margin
            cs.append(expr)
            ts.append(ca.fabs(_value(expr)) - tol * grp.tol_scale)
            eq += [1.0] * _value(expr).numel()
            continue
        viol = tp.violation(alg, grp, expr)
        cs.append(_norm_form(expr, float(grp.rhs)) if grp.kind == "ellipsoid" else _scaled(viol, _scale(grp)))
        ts.append(_value(viol) - tol * grp.tol_scale)
        eq += [0.0] * _value(viol).numel()
    sens = isinstance(alg, SensitivityAlgebra)
    c = (SensitivityAlgebra.cat(cs) if sens else ca.vertcat(*cs)) if cs else (
        Sensitive(ca.MX(0, 1), ca.MX(0, alg.n)) if sens else ca.MX(0, 1))
    return c, ca.vertcat(*ts) if ts else ca.MX(0, 1), ca.DM(eq) if eq else ca.DM(0, 1), \
        tp.terminal_value(alg, xN, p)


class _Graph:
    """The symbols of one repair function and the two evaluations every phase needs: the merit of a point and
    its stage-wise Gauss-Newton model."""

    def __init__(self, tp: TubeProblem, cfg: RepairConfig, tol: float) -> None:
        s = tp.system
        self.tp, self.cfg, self.tol = tp, cfg, tol
        self.N, self.nx, self.nu = tp.N, s.nx, s.nu
        self.la = CasadiAlgebra(s)
        self.x0, self.p = ca.MX.sym("x", s.nx), ca.MX.sym("p", s.n_p)
        self.V = ca.MX.sym("V", tp.N, s.nu)
        self.u_prev = ca.MX.sym("u_prev", s.nu) if tp.has_rate else None
        # the stage-wise model's state: x_k, and with rate rows the previous input w_k too (w_{k+1} = u_k), so
        # the rate rows, which couple two stages, are stage-local; its coordinates per stage are (state, v_k)
        self.ns = s.nx + (s.nu if tp.has_rate else 0)
        nz = self.ns + s.nu
        self.sl, self.st = SensitivityAlgebra(s, nz), SensitivityAlgebra(s, s.nx)  # (x_k, (w_k,) v_k) and x_N
        self.eye_z = ca.DM.eye(nz)

    def start(self):
        """The proposal projected as the check projects it (inputs clipped to the tightened box) ``[N nu]``."""
        tp, la = self.tp, self.la
        xs, us = tp.rollout(la, self.x0, [self.V[k, :].T for k in range(self.N)], self.p, tp.input_bounds())
        return ca.vertcat(*[tp.decision(la, xk, uk) for xk, uk in zip(xs, us)])

    def linearise(self, xs, vs, prev):
        """The stage-wise Gauss-Newton model along the rollout ``xs`` of ``vs``: per stage ``(A, B, C, c, eq, g,
        L)`` in the stage's state and ``v_k``, and ``(C, c, eq, g, L)`` of the terminal rows and cost in the
        state at ``N``."""
        tp, nx, ns, eye = self.tp, self.nx, self.ns, self.eye_z
        stages = []
        for k in range(self.N):
            xk, vk = Sensitive(xs[k], eye[:nx, :]), Sensitive(vs[k], eye[ns:, :])
            # w_0 = u_prev is fixed (its row is u_0 - u_0 without one: zero either way)
            wk = None if prev[k] is None else Sensitive(prev[k], eye[nx:ns, :] * (k > 0))
            uk, xn, rows, lk = tp.stage(self.sl, xk, vk, self.p, k, wk)
            c = SensitivityAlgebra.cat([_scaled(viol, _scale(grp)) for grp, viol in rows])
            nxt = ca.vertcat(xn.J, uk.J) if tp.has_rate else xn.J  # (x_{k+1}, w_{k+1} = u_k)
            stages.append((nxt[:, :ns], nxt[:, ns:], c.J, c.v, ca.DM.zeros(c.v.numel(), 1), lk.J.T, lk.H))
        cT, _, eqT, vf = _terminal(tp, self.st, Sensitive(xs[-1], ca.DM.eye(nx)), self.p, self.tol)
        pad = ns - nx
        return stages, (ca.horzcat(cT.J, ca.DM(cT.J.shape[0], pad)), cT.v, eqT,
                        ca.vertcat(vf.J.T, ca.DM(pad, 1)), ca.diagcat(vf.H, ca.DM(pad, pad)))

    def evaluate(self, v, jac: bool):
        """The merit ``(cost, feasible, worst, phi)`` at the decision vector ``v [N nu]`` and, with ``jac``, the
        stage-wise Gauss-Newton model."""
        nu, cfg = self.nu, self.cfg
        vs = [v[k * nu:(k + 1) * nu] for k in range(self.N)]
        c, t, eq, cost, xs, prev = _pieces(self.tp, self.la, self.x0, vs, self.p, self.u_prev, self.tol)
        ineq = 1 - eq  # constant 0/1 masks (if_else takes a scalar condition)
        # CasADi's mmax/fmax drop NaN: a point is valid only if its rows and cost are finite (sums propagate NaN)
        valid = ca.logic_and(_finite(ca.sum1(t) + ca.sum1(c)), _finite(cost))
        feasible = ca.logic_and(ca.mmax(t) <= 0, valid)
        worst = ca.if_else(valid, ca.mmax(eq * ca.fabs(c) + ineq * c), ca.inf)
        excess = eq * c + ineq * ca.fmax(c + cfg.margin, 0)
        merit = (cost, feasible, worst, cost + 0.5 * cfg.penalty * ca.sumsqr(excess))
        return merit, (self.linearise(xs, vs, prev) if jac else None)


def _keep_better(best, v, i, merit):
    """``best = (v, iterate, cost, feasible, worst)`` updated with the point ``v`` of phase ``i``: passing beats
    failing, then the cheaper, and of two failing ones the smaller worst violation."""
    cost, feas, worst, _ = merit
    b_v, b_i, b_cost, b_feas, b_worst = best
    better = ca.if_else(feas, ca.logic_or(ca.logic_not(b_feas), cost < b_cost),
                        ca.logic_and(ca.logic_not(b_feas), worst < b_worst))
    return (ca.if_else(better, v, b_v), ca.if_else(better, i, b_i), ca.if_else(better, cost, b_cost),
            ca.logic_or(b_feas, feas), ca.if_else(better, worst, b_worst))


def build_repair(tp: TubeProblem, cfg: RepairConfig, tol: float, name: str = "repair") -> ca.Function:
    """The repair of one state's proposal as a :class:`casadi.Function` (MX graph over SX pieces)::

        repair(x [nx], p [n_p], V [N, nu] (, u_prev [nu])) -> (V_repaired [N, nu], best, cost, violation)

    ``tol``: the check's tolerance (:data:`seqampc.expert.CONSTRAINT_TOL`; terminal rows at ``tol * tol_scale``),
    which decides which iterate passes. The rollout, rows, shift and cost are :class:`TubeProblem`'s, evaluated
    on CasADi values (the merit of a point) and on :class:`~seqampc.design.algebra.SensitivityAlgebra` values
    (its Gauss-Newton model). See the module docstring for the step."""
    if not cfg.active:
        raise SeqampcError("build_repair: the repair is off (iterations = 0)")
    g = _Graph(tp, cfg, tol)
    v = g.start()
    merit, model_ = g.evaluate(v, jac=True)
    best = (v, ca.MX(0), *merit[:3])
    # the schedule: each iteration is a Gauss-Newton step on the penalised problem (cost and rows, with the
    # fixed backtracking), then `projections` restoration steps (rows only: the minimum-norm correction onto the
    # linearised rows), each at a fresh linearisation; every point evaluated competes for the output
    phases = [kind for _ in range(cfg.iterations) for kind in ["step"] + ["project"] * cfg.projections]
    for i, kind in enumerate(phases, start=1):
        step = _riccati_step(model_, cfg, g.ns, g.nu, kind == "project")
        trial_v, trial_phi = None, None
        for alpha in (cfg.step_sizes if kind == "step" else (1.0,)):
            vt = v + alpha * step
            mt, _ = g.evaluate(vt, jac=False)
            best = _keep_better(best, vt, i, mt)
            if trial_v is None:
                trial_v, trial_phi = vt, mt[3]
            else:
                lower = mt[3] < trial_phi
                trial_v, trial_phi = ca.if_else(lower, vt, trial_v), ca.if_else(lower, mt[3], trial_phi)
        v = trial_v
        if i < len(phases):
            _, model_ = g.evaluate(v, jac=True)
    best_v, best_i, best_cost, _, best_worst = best
    finite = _finite(ca.sum1(ca.sum2(ca.fabs(g.V))))
    V_out = ca.if_else(finite, ca.reshape(best_v, g.nu, g.N).T, g.V)
    ins, names = [g.x0, g.p, g.V], list(REPAIR_INPUTS)
    if tp.has_rate:
        ins, names = ins + [g.u_prev], names + ["u_prev"]
    return ca.Function(name, ins, [V_out, ca.if_else(finite, best_i, 0), best_cost, best_worst], names,
                       list(REPAIR_OUTPUTS))


def _riccati_step(model_, cfg: RepairConfig, nx: int, nu: int, project: bool):
    """The step of one iteration: the minimiser of the linearised problem's penalty function over the stage-wise
    model (``dx_{k+1} = A_k dx_k + B_k dv_k``, ``dx_0 = 0``),
    ``sum_k [1/2 dz' L_k dz + g_k' dz] + mu/2 sum_i max(0, c_i + m + C_i dz)^2`` (``dz = (dx_k, dv_k)``; the
    terminal rows and cost in ``dx_N``; equalities squared), by ``inner`` semismooth Newton iterations from
    ``dv = 0``: each is one Riccati backward pass and one forward pass with the rows active at the last step.
    ``project``: the restoration step (no cost: ``L = I``, ``g = 0``). Cost ``O(N (nx + nu)^3)``, not
    ``O((N nu)^3)``. The cost's part is damped by ``damping`` times the mean diagonal of each ``L_k``'s input
    block."""
    stages, (CT, cT, eqT, gT, LT) = model_
    N, nz = len(stages), nx + nu
    mu, m = cfg.penalty, cfg.margin
    if project:
        stages = [(A, B, C, c, eq, ca.DM.zeros(nz, 1), ca.DM.eye(nz)) for A, B, C, c, eq, _, _ in stages]
        gT, LT = ca.DM.zeros(nx, 1), ca.DM.eye(nx)
    tg = [c + m * (1 - eq) for _, _, _, c, eq, _, _ in stages]  # rows pushed to c + C dz = -m (equalities: 0)
    tgT = cT + m * (1 - eqT)
    damp = [ca.diagcat(ca.DM.zeros(nx, nx), (cfg.damping * ca.trace(L[nx:, nx:]) / nu + 1e-12) * ca.DM.eye(nu))
            for *_, L in stages]
    dz = [ca.MX.zeros(nz, 1) for _ in range(N)]
    dxN = ca.MX.zeros(nx, 1)
    for _ in range(cfg.inner):
        # rows active at the last step (dz = 0 at the first pass)
        acts = [eq + (1 - eq) * (t + C @ z > 0) for (_, _, C, _, eq, _, _), t, z in zip(stages, tg, dz)]
        actT = eqT + (1 - eqT) * (tgT + CT @ dxN > 0)
        CaT = CT * ca.repmat(actT, 1, nx)
        P, pv = LT + mu * (CaT.T @ CaT), gT + mu * (CaT.T @ tgT)
        gains = []
        for k in reversed(range(N)):
            A, B, C, _, _, g, L = stages[k]
            Ca = C * ca.repmat(acts[k], 1, nz)
            Q = L + damp[k] + mu * (Ca.T @ Ca)
            q = g + mu * (Ca.T @ tg[k])
            Qxx = Q[:nx, :nx] + A.T @ P @ A
            Qvx = Q[nx:, :nx] + B.T @ P @ A
            Qvv = Q[nx:, nx:] + B.T @ P @ B
            qx, qv = q[:nx] + A.T @ pv, q[nx:] + B.T @ pv
            Kk = -ca.solve(Qvv, Qvx)
            kk = -ca.solve(Qvv, qv)
            gains.append((Kk, kk))
            P = Qxx + Qvx.T @ Kk
            P = 0.5 * (P + P.T)
            pv = qx + Qvx.T @ kk
        gains.reverse()
        dx, dz = ca.MX.zeros(nx, 1), []
        for (A, B, *_), (Kk, kk) in zip(stages, gains):
            dv = Kk @ dx + kk
            dz.append(ca.vertcat(dx, dv))
            dx = A @ dx + B @ dv
        dxN = dx
    return ca.vertcat(*[z[nx:] for z in dz])


def _compile(fn: ca.Function, tp: TubeProblem) -> Path | None:
    """``fn`` compiled to C into the deploy cache (keyed like the compiled filter's libraries, and by the hash of
    the generated source); None without a C compiler."""
    from seqampc.utils.ccompile import IEEE_FLAGS, find_compiler, load_library
    from seqampc.utils.identity import cache_root, design_artefact_hash

    compiler = find_compiler()
    if compiler is None:
        return None
    s = tp.system
    directory = cache_root("deploy") / f"{s.name}-{s.config_hash()}-{design_artefact_hash(tp.design)}-repair"

    def load(so: Path) -> Path:
        ca.external(fn.name(), str(so))  # a library that does not load is rebuilt once (load_library)
        return so

    return load_library([fn], directory, fn.name(), compiler, IEEE_FLAGS,
                        "Repairer(..., codegen=False) evaluates it on the CasADi virtual machine instead", load)


class Repairer:
    """The repair of a batch of proposals: ``repairer(x [..., nx], V [..., N, nu], p, u_prev) -> V [..., N, nu]``
    (the :func:`build_repair` function, compiled to C and cached when a compiler is found, else evaluated by
    CasADi's virtual machine). :attr:`last_best` holds the iterate chosen per state of the last call."""

    def __init__(self, tp: TubeProblem, cfg: RepairConfig, tol: float, codegen: bool = True) -> None:
        self.problem, self.config, self.tol = tp, cfg, tol
        self.function = build_repair(tp, cfg, tol)
        self.compiled = False
        if codegen:
            lib = _compile(self.function, tp)
            if lib is not None:
                self.function = ca.external(self.function.name(), str(lib))
                self.compiled = True
        self._maps: dict[int, ca.Function] = {}
        self.last_best: np.ndarray | None = None

    def __repr__(self) -> str:
        return f"Repairer({self.problem.system.name}, k={self.config.iterations}, compiled={self.compiled})"

    def _map(self, B: int) -> ca.Function:
        if B not in self._maps:
            self._maps[B] = self.function.map(B)
        return self._maps[B]

    def __call__(self, x, V, p=None, u_prev=None) -> np.ndarray:
        """The repaired decisions ``[..., N, nu]`` of proposals ``V [..., N, nu]`` at states ``x [..., nx]``
        (``p [..., n_p]`` for systems with scenarios; ``u_prev [..., nu]``: the previously applied inputs of a
        problem with rate rows, None or NaN for none)."""
        s, N = self.problem.system, self.problem.N
        x = np.asarray(x, dtype=float)
        V = np.asarray(V, dtype=float)
        if x.shape[-1:] != (s.nx,) or V.shape[-2:] != (N, s.nu):
            raise SeqampcError(f"repair: x must have shape (..., {s.nx}) and V (..., {N}, {s.nu}); got {x.shape} "
                               f"and {V.shape}")
        if s.n_p and p is None:
            raise SeqampcError(f"repair: {s.name} needs scenario parameters p of shape (..., {s.n_p})")
        batch = np.broadcast_shapes(x.shape[:-1], V.shape[:-2])
        B = int(np.prod(batch))
        xb = np.broadcast_to(x, batch + (s.nx,)).reshape(B, s.nx)
        pb = np.zeros((B, 0)) if not s.n_p else np.broadcast_to(np.asarray(p, dtype=float),
                                                                   batch + (s.n_p,)).reshape(B, s.n_p)
        # the map takes each state's V [N, nu] side by side: [N, B nu]
        Vb = np.broadcast_to(V, batch + (N, s.nu)).reshape(B, N, s.nu).transpose(1, 0, 2).reshape(N, B * s.nu)
        args = [xb.T, pb.T, Vb]
        if self.problem.has_rate:
            up = np.full(batch + (s.nu,), np.nan) if u_prev is None else np.broadcast_to(
                np.asarray(u_prev, dtype=float), batch + (s.nu,))
            args.append(up.reshape(B, s.nu).T)
        out = self._map(B)(*args)
        Vr = np.asarray(out[0]).reshape(N, B, s.nu).transpose(1, 0, 2)
        self.last_best = np.asarray(out[1]).reshape(batch)
        return Vr.reshape(batch + (N, s.nu))
