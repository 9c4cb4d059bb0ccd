"""Independent NumPy check of input sequences against the robust OCP's constraints (batched).

This is the one place that decides whether an input sequence is admissible: the expert's solutions are
accepted only if they pass it, datasets re-verify every sample with it, and the safety wrapper uses it on
every network proposal. It never calls CasADi or the solver.

A sequence ``U [..., N, nu]`` of *applied* inputs from ``x0`` is admissible iff, rolling the nominal model
forward (``X [..., N+1, nx]``),

* every stage ``k < N`` satisfies the tightened constraints ``g(X_k, U_k, p) + c s_k <= tol``;
* the terminal state is in the tightened terminal set: ``||X_N - x_ref||_P^2 <= (sqrt(alpha) - alpha_s s_N)^2``
  (ellipsoid); or, for a safe stop with ``M = system.terminal_brake_steps``, the ``M``-step rollout of the
  terminal controller ``z_{j+1} = f(z_j, K_f(z_j))`` from ``z_0 = X_N`` satisfies
  ``g(z_j, K_f(z_j), p) + c s_term <= tol`` for ``j = 0..M`` and ends at rest, ``|h(z_M)| <= tol``.

:func:`check_sequences` takes applied inputs ``U``; :func:`check_decisions` takes the tube controller's decision
inputs ``V`` and applies ``u_k = K_delta x_k + v_k`` along the rollout (the safety wrapper's coordinates: a
shifted ``V`` stays robustly feasible under disturbances, a shifted ``U`` does not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.systems.base import System

__all__ = [
    "CONSTRAINT_TOL",
    "SequenceCheck",
    "check_decisions",
    "check_sequences",
    "input_bounds",
    "rollout_decisions",
    "sequence_cost",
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


def _rollout(system: System, x0: np.ndarray, U: np.ndarray, p) -> np.ndarray:
    """Like ``System.rollout`` but without input validation: NaN/inf proposals must propagate, not raise."""
    with np.errstate(all="ignore"):
        return system.numpy.rollout(x0, U, p)


def rollout_decisions(system: System, K_delta: np.ndarray, x0: np.ndarray, V: np.ndarray, p,
                      u_lo: np.ndarray | None = None, u_hi: np.ndarray | None = None):
    """Nominal rollout of decision inputs: ``u_k = K_delta x_k + v_k`` -> ``(X [..., N+1, nx], U [..., N, nu])``.

    With ``u_lo``, ``u_hi`` (``[N, nu]``) the applied inputs are clipped to them stage by stage (NaN stays NaN).
    No input validation (NaN/inf propagate); ``p`` must already be broadcast to the batch.
    """
    xs, us = [x0], []
    with np.errstate(all="ignore"):
        for k in range(V.shape[-2]):
            u = xs[-1] @ K_delta.T + V[..., k, :]
            if u_lo is not None:
                u = np.minimum(np.maximum(u, u_lo[k]), u_hi[k])
            us.append(u)
            xs.append(system.numpy.step(xs[-1], u, p))
    return np.stack(xs, axis=-2), np.stack(us, axis=-2)


def terminal_input(system: System, design: RobustDesign, xN, p) -> np.ndarray:
    """The terminal controller ``K_f(x_N)`` ``[..., nu]`` (ellipsoid: ``u_ref + K_f (x - x_ref)``; safe stop:
    the system's braking/hold controller)."""
    if system.terminal == "stop":
        return system.hold_input(xN, p if system.n_p else None)
    xr, ur = system.reference(p if system.n_p else None)
    return ur + (xN - xr) @ design.K_f.T


def _g(system: System, x, u, p):
    with np.errstate(all="ignore"):
        return system.numpy.constraints(x, u, p)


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


def _batch_args(system: System, design: RobustDesign, x0, W, p, name: str):
    """Validate a sequence ``W [..., N, nu]`` and broadcast ``x0``, ``W`` and ``p`` to one batch shape."""
    W = np.asarray(W, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    N = design.s.shape[0] - 1
    if W.shape[-2:] != (N, system.nu):
        raise ValueError(f"{name} must have shape (..., {N}, {system.nu}); got {W.shape}")
    batch = np.broadcast_shapes(x0.shape[:-1], W.shape[:-2])
    return (np.broadcast_to(x0, batch + (system.nx,)), np.broadcast_to(W, batch + (N, system.nu)),
            _broadcast_p(system, p, batch), batch)


def check_sequences(system: System, design: RobustDesign, x0, U, p=None, tol: float = CONSTRAINT_TOL) -> SequenceCheck:
    """Check applied input sequences ``U [..., N, nu]`` from ``x0 [..., nx]`` (NaN/inf inputs are inadmissible).

    ``p [..., n_p]`` is the scenario (ignored when ``n_p == 0``). Returns a :class:`SequenceCheck`.
    """
    x0, U, p_b, batch = _batch_args(system, design, x0, U, p, "U")
    X = _rollout(system, x0, U, p_b)
    return _check_rollout(system, design, X, U, p_b, batch, tol)


def input_bounds(system: System, design: RobustDesign) -> tuple[np.ndarray, np.ndarray]:
    """Tightened input box ``(u_lo, u_hi)`` ``[N, nu]`` per stage, from the constraint rows that are pure input
    bounds (``g_j = +-(u_i - b)``: no state dependence, unit slope in one input), tightened by ``c_j s_k``;
    ``-inf``/``inf`` for inputs without such rows. Detected numerically from the CasADi Jacobians at random points."""
    cached = design.__dict__.get("_input_bounds")
    if cached is not None and cached[0] is system:
        return cached[1]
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
    N = design.s.shape[0] - 1
    lo, hi = np.full((N, system.nu), -np.inf), np.full((N, system.nu), np.inf)
    for j, (i, sgn, b) in rows.items():
        tight = design.c[j] * design.s[:-1]
        if sgn > 0:
            hi[:, i] = np.minimum(hi[:, i], b - tight)
        else:
            lo[:, i] = np.maximum(lo[:, i], b + tight)
    design.__dict__["_input_bounds"] = (system, (lo, hi))  # per-design cache (not a dataclass field)
    return lo, hi


def check_decisions(system: System, design: RobustDesign, x0, V, p=None, tol: float = CONSTRAINT_TOL,
                    project: bool = False) -> SequenceCheck:
    """Like :func:`check_sequences` for decision inputs ``V [..., N, nu]`` (``u_k = K_delta x_k + v_k`` along the
    rollout); the applied inputs are returned in ``SequenceCheck.U``. NaN/inf decisions are inadmissible.

    ``project``: clip every applied input to the tightened input box of its stage first (:func:`input_bounds`),
    so a proposal that overshoots a saturated input by a little is repaired instead of rejected; the check then
    judges the clipped sequence (``U``; its decisions are ``U - K_delta X``)."""
    x0, V, p_b, batch = _batch_args(system, design, x0, V, p, "V")
    lo, hi = input_bounds(system, design) if project else (None, None)
    X, U = rollout_decisions(system, design.K_delta, x0, V, p_b, lo, hi)
    return _check_rollout(system, design, X, U, p_b, batch, tol)


def _check_rollout(system, design, X, U, p_b, batch, tol) -> SequenceCheck:
    N = U.shape[-2]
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
        z = xN_safe
        gmax = np.full(batch, -np.inf)
        with np.errstate(all="ignore"):
            for _ in range(system.terminal_brake_steps + 1):
                uz = system.numpy.hold_input(z, p_b)
                gz = _g(system, z, uz, p_b) + design.terminal_tightening
                gmax = np.maximum(gmax, np.where(np.isnan(gz), np.inf, gz).max(axis=-1))
                z_last = z
                z = system.numpy.step(z, uz, p_b)
        with np.errstate(all="ignore"):
            hc = system.numpy.terminal_equalities(z_last, p_b)  # [..., n_h], n_h = 0 for no equalities
            hmax = np.abs(hc).max(axis=-1) if hc.shape[-1] else np.full(batch, -np.inf)
        term_viol = np.maximum(np.where(np.isnan(hmax), np.inf, hmax), gmax)
        term_viol = np.where(finite_N, term_viol, np.inf)
        terminal_ok = term_viol <= tol

    cost = sequence_cost(system, design, X, U, p_b)
    return SequenceCheck(X=X, state_ok=state_ok & np.isfinite(cost), terminal_ok=terminal_ok & finite_N, cost=cost,
                         max_violation=max_viol, terminal_violation=term_viol, U=U)
