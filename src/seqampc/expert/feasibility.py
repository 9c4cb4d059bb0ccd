"""Independent NumPy check of input sequences against the robust OCP's constraints (batched).

This is the one place that decides whether an input sequence is admissible: the expert's solutions are
accepted only if they pass it, datasets re-verify every sample with it, and the safety wrapper uses it on
every network proposal. It never calls the solver. It is the NumPy evaluator of the one problem definition,
:class:`seqampc.design.tube.TubeProblem` (rollout, tightening, terminal set, cost, shift); every function takes
``problem=`` to check against another problem than the design's default one (e.g. with extra margins).

A sequence ``U [..., N, nu]`` of *applied* inputs from ``x0`` is admissible iff, rolling the nominal model
forward (``X [..., N+1, nx]``),

* every hard stage row group of the problem (:attr:`TubeProblem.stage_groups`) holds at every stage ``k < N``:
  its largest :meth:`~TubeProblem.violation` is ``<= tol`` (the tightened constraints ``g(X_k, U_k, p) + t_k``,
  ``t_k = c s_k + stage_margin``, of the rows ``TubeProblem.check_rows``; the input rate when configured, from
  ``u_prev``);
* every terminal row group holds (:attr:`TubeProblem.terminal_groups`, each within ``tol`` times its
  ``tol_scale``): ``||X_N - x_ref||_P^2 <= (sqrt(alpha) - alpha_s s_N)^2`` (ellipsoid); or, for a safe stop with
  ``M = system.terminal_brake_steps``, the ``M``-step rollout of the terminal controller ``z_{j+1} = f(z_j,
  K_f(z_j))`` from ``z_0 = X_N`` satisfies ``g(z_j, K_f(z_j), p) + c s_term (+ stage_margin) <= tol`` for
  ``j = 0..M`` and ends at rest, ``|h(z_M)| <= tol``.

Soft rows are no condition: their penalty enters the cost.

:func:`check_sequences` takes applied inputs ``U``; :func:`check_decisions` takes the tube controller's decision
inputs ``V`` and applies ``u_k = K_delta x_k + v_k`` along the rollout (the safety wrapper's coordinates: a
shifted ``V`` stays robustly feasible under disturbances, a shifted ``U`` does not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.design.tube import TubeProblem
from seqampc.errors import SeqampcError
from seqampc.systems.base import System

__all__ = [
    "CONSTRAINT_TOL",
    "SequenceCheck",
    "check_decisions",
    "check_sequences",
    "input_bounds",
    "rollout_decisions",
    "sequence_cost",
    "shift_decisions",
    "terminal_input",
]

CONSTRAINT_TOL = 1e-6
"""Absolute tolerance on tightened constraint values and terminal equalities (the expert backs off 1e-5)."""


@dataclass
class SequenceCheck:
    """Result of :func:`check_sequences`; every field is batched over the leading dims ``[...]``.

    Attributes:
        X: nominal rollout ``[..., N+1, nx]``.
        state_ok: all stage constraints hold ``[...]`` (the paper's "State" check).
        terminal_ok: terminal-set membership of ``X_N`` ``[...]`` (the paper's "Term." check).
        cost: ``V(x0, U)`` ``[...]`` (stage costs plus terminal cost), ``inf`` where not finite.
        max_violation: largest tightened constraint value over stages ``[...]`` (<= tol passes).
        terminal_violation: terminal-set violation ``[...]`` (<= tol passes).
    """

    X: np.ndarray
    state_ok: np.ndarray
    terminal_ok: np.ndarray
    cost: np.ndarray
    max_violation: np.ndarray
    terminal_violation: np.ndarray
    U: np.ndarray | None = None
    """Applied inputs ``[..., N, nu]`` (set by :func:`check_decisions`, which computes them)."""

    @property
    def feasible(self) -> np.ndarray:
        return self.state_ok & self.terminal_ok


def _problem(system: System, design: RobustDesign, problem: TubeProblem | None) -> TubeProblem:
    if problem is None:
        return TubeProblem.default(system, design)
    if problem.system is not system or problem.design is not design:
        raise SeqampcError("the TubeProblem passed as problem= belongs to another system or design")
    return problem


def rollout_decisions(system: System, design: RobustDesign, x0: np.ndarray, V: np.ndarray, p, project: bool = False,
                      *, problem: TubeProblem | None = None):
    """Nominal rollout of decision inputs: ``u_k = K_delta x_k + v_k`` -> ``(X [..., N+1, nx], U [..., N, nu])``
    (:meth:`TubeProblem.rollout` on NumPy arrays).

    With ``project`` the applied inputs are clipped to the tightened input box stage by stage (NaN stays NaN).
    No input validation (NaN/inf propagate); ``p`` must already be broadcast to the batch.
    """
    tp = _problem(system, design, problem)
    bounds = tp.input_bounds() if project else None
    with np.errstate(all="ignore"):
        xs, us = tp.rollout(tp.numpy, x0, [V[..., k, :] for k in range(V.shape[-2])], p, bounds)
    return np.stack(xs, axis=-2), np.stack(us, axis=-2)


def terminal_input(system: System, design: RobustDesign, xN, p, *, problem: TubeProblem | None = None) -> np.ndarray:
    """The terminal controller ``K_f(x_N)`` ``[..., nu]`` (ellipsoid: ``u_ref + K_f (x - x_ref)``; safe stop:
    the system's braking/hold controller); :meth:`TubeProblem.terminal_input`."""
    tp = _problem(system, design, problem)
    return tp.terminal_input(tp.numpy, xN, _broadcast_p(system, p, np.shape(xN)[:-1]))


def shift_decisions(system: System, design: RobustDesign, X: np.ndarray, V: np.ndarray, p=None, *,
                    problem: TubeProblem | None = None) -> np.ndarray:
    """The shift ``[v_1..v_{N-1}, K_f(x_N) - K_delta x_N]`` for predictions ``X [..., N+1, nx]`` and decisions
    ``V [..., N, nu]`` (:meth:`TubeProblem.shift`; NaN where ``x_N`` is not finite)."""
    tp = _problem(system, design, problem)
    xN = X[..., -1, :]
    with np.errstate(all="ignore"):
        vs = tp.shift(tp.numpy, [V[..., k, :] for k in range(V.shape[-2])], xN,
                      _broadcast_p(system, p, xN.shape[:-1]))
    return np.stack(vs, axis=-2)


def sequence_cost(system: System, design: RobustDesign, X: np.ndarray, U: np.ndarray, p, *,
                  problem: TubeProblem | None = None, u_prev=None) -> np.ndarray:
    """``sum_k l(X_k, U_k) + V_f(X_N)`` (plus the penalties of soft rows, from ``u_prev``) for rollouts
    ``X [..., N+1, nx]``, ``U [..., N, nu]`` -> ``[...]`` (:meth:`TubeProblem.cost`; ``inf`` where not finite)."""
    tp = _problem(system, design, problem)
    p_b = _broadcast_p(system, p, X.shape[:-2])
    N = U.shape[-2]
    with np.errstate(all="ignore"):
        p_stage = np.broadcast_to(p_b[..., None, :], X.shape[:-2] + (N, system.n_p))
        stage = tp.stage_cost(tp.numpy, X[..., :-1, :], U, p_stage)  # [..., N]
        soft = any(grp.soft for grp in tp.stage_groups)
        penalties = [tp.penalty(tp.numpy, grp, v).sum(axis=-1) for grp, _, v in
                     (_stage_violations(tp, X, U, p_stage, u_prev) if soft else ()) if grp.soft]
        total = tp.cost([stage[..., k] for k in range(N)], tp.terminal_value(tp.numpy, X[..., -1, :], p_b),
                        penalties)
    return np.where(np.isfinite(total), total, np.inf)


def _stage_violations(tp: TubeProblem, X, U, p_stage, u_prev) -> list:
    """``[(group, expr, violation [..., N, n])]`` of the stage groups over stacked stages."""
    la = tp.numpy
    prev = None
    if tp.has_rate:
        us = [U[..., k, :] for k in range(U.shape[-2])]
        up = None if u_prev is None else np.broadcast_to(np.asarray(u_prev, dtype=float), us[0].shape)
        if up is not None:  # a non-finite previous input is none (as in the compiled filter): row 0 is u_0 - u_0
            up = np.where(np.isfinite(up), up, us[0])
        prev = np.stack(tp.previous_inputs(us, up), axis=-2)
    return [(grp, expr, tp.violation(la, grp, expr, slice(None)))
            for grp, expr in tp.stage_rows(la, X[..., :-1, :], U, p_stage, prev)]


def _broadcast_p(system: System, p, batch):
    if system.n_p == 0:
        return np.zeros(batch + (0,))
    return np.broadcast_to(np.asarray(p, dtype=float), batch + (system.n_p,))


def _batch_args(system: System, tp: TubeProblem, x0, W, p, name: str):
    """Validate a sequence ``W [..., N, nu]`` and broadcast ``x0``, ``W`` and ``p`` to one batch shape."""
    W = np.asarray(W, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    N = tp.N
    if W.shape[-2:] != (N, system.nu):
        raise ValueError(f"{name} must have shape (..., {N}, {system.nu}); got {W.shape}")
    batch = np.broadcast_shapes(x0.shape[:-1], W.shape[:-2])
    return (np.broadcast_to(x0, batch + (system.nx,)), np.broadcast_to(W, batch + (N, system.nu)),
            _broadcast_p(system, p, batch), batch)


def check_sequences(system: System, design: RobustDesign, x0, U, p=None, tol: float = CONSTRAINT_TOL, *,
                    problem: TubeProblem | None = None, u_prev=None) -> SequenceCheck:
    """Check applied input sequences ``U [..., N, nu]`` from ``x0 [..., nx]`` (NaN/inf inputs are inadmissible).

    ``p [..., n_p]`` is the scenario (ignored when ``n_p == 0``); ``problem``: the :class:`TubeProblem` to check
    against (default: the design's, :meth:`TubeProblem.default`); ``u_prev [..., nu]``: the previously applied
    input of the rate rows (None: no rate row at stage 0). Returns a :class:`SequenceCheck`.
    """
    tp = _problem(system, design, problem)
    x0, U, p_b, batch = _batch_args(system, tp, x0, U, p, "U")
    with np.errstate(all="ignore"):
        X = system.numpy.rollout(x0, U, p_b)  # no input validation: NaN/inf proposals propagate, not raise
    return _check_rollout(system, tp, X, U, p_b, batch, tol, u_prev)


def input_bounds(system: System, design: RobustDesign, *, problem: TubeProblem | None = None):
    """Tightened input box ``(u_lo, u_hi)`` ``[N, nu]`` per stage (:meth:`TubeProblem.input_bounds`)."""
    return _problem(system, design, problem).input_bounds()


def check_decisions(system: System, design: RobustDesign, x0, V, p=None, tol: float = CONSTRAINT_TOL,
                    project: bool = False, *, problem: TubeProblem | None = None, u_prev=None) -> SequenceCheck:
    """Like :func:`check_sequences` for decision inputs ``V [..., N, nu]`` (``u_k = K_delta x_k + v_k`` along the
    rollout); the applied inputs are returned in ``SequenceCheck.U``. NaN/inf decisions are inadmissible.

    ``project``: clip every applied input to the tightened input box of its stage first (:func:`input_bounds`),
    so a proposal that overshoots a saturated input by a little is repaired instead of rejected; the check then
    judges the clipped sequence (``U``; its decisions are ``U - K_delta X``)."""
    tp = _problem(system, design, problem)
    x0, V, p_b, batch = _batch_args(system, tp, x0, V, p, "V")
    X, U = rollout_decisions(system, design, x0, V, p_b, project, problem=tp)
    return _check_rollout(system, tp, X, U, p_b, batch, tol, u_prev)


def _worst(v, rows, batch_axes):
    """The largest entry of ``v [..., rows]`` over ``batch_axes`` (NaN counts as ``inf``; ``-inf`` when no row)."""
    v = v if rows is None else v[..., rows]
    v = np.where(np.isnan(v), np.inf, v)
    return v.max(axis=batch_axes, initial=-np.inf)


def _check_rollout(system: System, tp: TubeProblem, X, U, p_b, batch, tol, u_prev=None) -> SequenceCheck:
    """The verdict of the row groups on a rollout: the check takes each group's largest violation."""
    N = U.shape[-2]
    la = tp.numpy
    p_stage = np.broadcast_to(p_b[..., None, :], batch + (N, system.n_p))
    max_viol = np.full(batch, -np.inf)  # -inf where no row is checked
    with np.errstate(all="ignore"):
        for grp, _, v in _stage_violations(tp, X, U, p_stage, u_prev):
            if not grp.soft:  # every row, unless the problem checks a selection (TubeProblem.check_rows)
                rows = None if len(grp.rows) == grp.n else list(grp.rows)
                max_viol = np.maximum(max_viol, _worst(v, rows, (-1, -2)))
    state_ok = max_viol <= tol

    xN = X[..., -1, :]
    xN_safe, finite_N = la.finite_or_zero(xN)
    finite_N = finite_N[..., 0]
    term_viol, terminal_ok = np.full(batch, -np.inf), np.ones(batch, dtype=bool)
    with np.errstate(all="ignore"):
        for grp, expr, _ in tp.terminal_rows(la, xN_safe, p_b):
            rows = None if len(grp.rows) == grp.n else list(grp.rows)
            v = _worst(tp.violation(la, grp, np.asarray(expr)[..., None] if grp.kind == "ellipsoid" else expr),
                       rows, -1)
            term_viol = np.maximum(term_viol, v)
            terminal_ok &= v <= tol * grp.tol_scale
    term_viol = np.where(finite_N, term_viol, np.inf)

    cost = sequence_cost(system, tp.design, X, U, p_b, problem=tp, u_prev=u_prev)
    return SequenceCheck(X=X, state_ok=state_ok & np.isfinite(cost), terminal_ok=terminal_ok & finite_N, cost=cost,
                         max_violation=max_viol, terminal_violation=term_viol, U=U)
