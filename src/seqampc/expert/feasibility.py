"""Independent NumPy check of input sequences against the robust OCP's constraints (batched).

This is the one place that decides whether an input sequence is admissible: the expert's solutions are
accepted only if they pass it, datasets re-verify every sample with it, and the safety wrapper uses it on
every network proposal. It never calls CasADi or the solver.

A sequence ``U [..., N, nu]`` of *applied* inputs from ``x0`` is admissible iff, rolling the nominal model
forward (``X [..., N+1, nx]``),

* every stage ``k < N`` satisfies the tightened constraints ``g(X_k, U_k, p) + c s_k <= tol``;
* the terminal state is in the tightened terminal set: ``||X_N - x_ref||_P^2 <= (sqrt(alpha) - alpha_s s_N)^2``
  (ellipsoid), or ``|h(X_N)| <= tol`` and ``g(X_N, u_hold, p) + c s_term <= tol`` (safe stop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.systems.base import NUMPY, System

__all__ = ["SequenceCheck", "check_sequences", "sequence_cost", "CONSTRAINT_TOL"]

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

    @property
    def feasible(self) -> np.ndarray:
        return self.state_ok & self.terminal_ok


def _rollout(system: System, x0: np.ndarray, U: np.ndarray, p) -> np.ndarray:
    """Like ``System.rollout`` but without input validation: NaN/inf proposals must propagate, not raise."""
    xs = [x0]
    with np.errstate(all="ignore"):
        for k in range(U.shape[-2]):
            xs.append(system._np_stack(system._step(system._split(xs[-1]), system._split(U[..., k, :]),
                                                    system._split(p), NUMPY), xs[-1].shape[:-1]))
    return np.stack(xs, axis=-2)


def _g(system: System, x, u, p):
    with np.errstate(all="ignore"):
        comps = system._constraints(system._split(x), system._split(u), system._split(p), NUMPY)
        return system._np_stack(comps, x.shape[:-1])


def _terminal_value(system: System, design: RobustDesign, xN, p):
    xr, _ = system.reference(p if system.n_p else None)
    e = xN - xr
    return np.einsum("...i,ij,...j->...", e, design.P, e)


def sequence_cost(system: System, design: RobustDesign, X: np.ndarray, U: np.ndarray, p) -> np.ndarray:
    """``sum_k l(X_k, U_k) + V_f(X_N)`` for rollouts ``X [..., N+1, nx]``, ``U [..., N, nu]`` -> ``[...]``."""
    p_b = _broadcast_p(system, p, X.shape[:-2])
    with np.errstate(all="ignore"):
        xr, ur = system.reference(p_b if system.n_p else None)
        dx = X[..., :-1, :] - xr[..., None, :]
        du = U - ur[..., None, :]
        stage = np.einsum("...ki,ij,...kj->...", dx, system.Q, dx) + np.einsum("...ki,ij,...kj->...", du, system.R, du)
        total = stage + _terminal_value(system, design, X[..., -1, :], p_b)
    return np.where(np.isfinite(total), total, np.inf)


def _broadcast_p(system: System, p, batch):
    if system.n_p == 0:
        return np.zeros(batch + (0,))
    return np.broadcast_to(np.asarray(p, dtype=float), batch + (system.n_p,))


def check_sequences(system: System, design: RobustDesign, x0, U, p=None, tol: float = CONSTRAINT_TOL) -> SequenceCheck:
    """Check applied input sequences ``U [..., N, nu]`` from ``x0 [..., nx]`` (NaN/inf inputs are inadmissible).

    ``p [..., n_p]`` is the scenario (ignored when ``n_p == 0``). Returns a :class:`SequenceCheck`.
    """
    U = np.asarray(U, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    N = design.s.shape[0] - 1
    if U.shape[-2:] != (N, system.nu):
        raise ValueError(f"U must have shape (..., {N}, {system.nu}); got {U.shape}")
    batch = np.broadcast_shapes(x0.shape[:-1], U.shape[:-2])
    x0 = np.broadcast_to(x0, batch + (system.nx,))
    U = np.broadcast_to(U, batch + (N, system.nu))
    p_b = _broadcast_p(system, p, batch)

    X = _rollout(system, x0, U, p_b)
    p_stage = np.broadcast_to(p_b[..., None, :], batch + (N, system.n_p))
    g = _g(system, X[..., :-1, :], U, p_stage) + design.c * design.s[:-1, None]  # [..., N, n_g]
    g = np.where(np.isnan(g), np.inf, g)
    max_viol = g.max(axis=(-1, -2))
    state_ok = max_viol <= tol

    xN = X[..., -1, :]
    finite_N = np.all(np.isfinite(xN), axis=-1)
    xN_safe = np.where(finite_N[..., None], xN, 0.0)
    if system.terminal == "ellipsoid":
        val = _terminal_value(system, design, xN_safe, p_b)
        term_viol = np.where(finite_N, val - design.terminal_level, np.inf)
        terminal_ok = term_viol <= tol * max(1.0, design.terminal_level)
    else:
        h = system.terminal_equalities(xN_safe, p_b)
        uh = system.hold_input(xN_safe, p_b)
        gN = _g(system, xN_safe, uh, p_b) + design.terminal_tightening
        term_viol = np.maximum(np.abs(h).max(axis=-1) if h.shape[-1] else -np.inf, gN.max(axis=-1))
        term_viol = np.where(finite_N, term_viol, np.inf)
        terminal_ok = term_viol <= tol

    cost = sequence_cost(system, design, X, U, p_b)
    return SequenceCheck(X=X, state_ok=state_ok & np.isfinite(cost), terminal_ok=terminal_ok & finite_N, cost=cost,
                         max_violation=max_viol, terminal_violation=term_viol)
