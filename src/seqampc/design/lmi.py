"""The numerical pieces of the offline design (:mod:`seqampc.design.robust`): sampling and linearising the
operating region, the tube (contraction) and terminal (decrease) LMIs posed in scaled coordinates and solved by
Clarabel, the exact certificate checks on their returned numbers, and the tube sizes, tightening constants and
terminal level derived from them. Shapes: ``A [n, nx, nx]``, ``B [n, nx, nu]`` (one per sample), ``gx [n, n_g,
nx]``, ``gu [n, n_g, nu]``, ``P_delta``, ``P [nx, nx]``, ``K [nu, nx]``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from seqampc.errors import DesignInfeasibleError, SeqampcError
from seqampc.systems.base import System

if TYPE_CHECKING:  # cvxpy (~1 s to import) is loaded only where a design is computed, not to load a cached one
    import cvxpy as cp

    from seqampc.design.robust import DesignConfig


def _sample_region(system: System, rng: np.random.Generator, n: int):
    """``n`` samples ``(x [n,nx], u [n,nu], p [n,n_p])`` uniformly in the system's operating box."""
    xlo, xhi, ulo, uhi = system.operating_box()
    x = rng.uniform(xlo, xhi, size=(n, system.nx))
    u = rng.uniform(ulo, uhi, size=(n, system.nu))
    p = np.repeat(system.default_params()[None], n, axis=0)
    return x, u, p


def _jacobians(system: System, x: np.ndarray, u: np.ndarray, p: np.ndarray):
    """Discrete Jacobians ``A [n,nx,nx]``, ``B [n,nx,nu]`` (CasADi, mapped over samples)."""
    cm = system.casadi
    n = x.shape[0]
    Af = cm.A.map(n)
    Bf = cm.B.map(n)
    A = np.asarray(Af(x.T, u.T, p.T)).reshape(system.nx, n, system.nx).transpose(1, 0, 2)
    B = np.asarray(Bf(x.T, u.T, p.T)).reshape(system.nx, n, system.nu).transpose(1, 0, 2)
    return A, B


def _constraint_gradients(system: System, x, u, p):
    """``dg/dx [n, n_g, nx]``, ``dg/du [n, n_g, nu]``."""
    n = x.shape[0]
    f = system.casadi.dg.map(n)
    gx, gu = f(x.T, u.T, p.T)
    gx = np.asarray(gx).reshape(system.n_g, n, system.nx).transpose(1, 0, 2)
    gu = np.asarray(gu).reshape(system.n_g, n, system.nu).transpose(1, 0, 2)
    return gx, gu


def _sqrtm_psd(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(np.clip(w, 0, None))) @ V.T


def _box_vertices(eps: float, nu: int) -> np.ndarray:
    return np.array(list(itertools.product([-eps, eps], repeat=nu)), dtype=float)


@dataclass(frozen=True)
class _LMISolve:
    """What Clarabel said about one LMI: ``status`` (cvxpy's), ``iterations`` and the solve time [s]."""

    status: str
    iterations: int
    solve_s: float


def _solve(prob: cp.Problem, cfg: DesignConfig) -> _LMISolve:
    """Solve with Clarabel at ``cfg.lmi_tol``. ``"optimal_inaccurate"`` is not trusted as such: every caller
    checks the certificate on the returned numbers exactly (:func:`_terminal_certificate`,
    :func:`_tube_certificate`) and retries or refuses when it does not hold with a positive slack."""
    import warnings

    import cvxpy as cp

    t0 = time.perf_counter()
    tol = cfg.lmi_tol
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        try:
            prob.solve(solver=cp.CLARABEL, tol_feas=tol, tol_gap_abs=tol, tol_gap_rel=tol)
        except cp.error.SolverError:
            return _LMISolve("solver_error", 0, time.perf_counter() - t0)
    stats = prob.solver_stats
    iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
    return _LMISolve(str(prob.status), iters, time.perf_counter() - t0)


def _scaling(system: System, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal state and input scalings ``(s_x [nx], s_u [nu])``: the LMIs are posed in ``x = diag(s_x) x~``,
    ``u = diag(s_u) u~`` (the same problem, better conditioned; the results are mapped back exactly).

    ``"box"``: the operating box's half-widths (1 where a width is 0). ``"lqr"``: ``1/sqrt(diag P_lqr)`` and
    ``1/sqrt(diag(R + B' P_lqr B))`` of the discrete LQR at the set point, so the terminal cost is ~1 per
    coordinate (unit scaling where the set point is not stabilisable). ``"none"``: ones."""
    nx, nu = system.nx, system.nu
    if kind == "none":
        return np.ones(nx), np.ones(nu)
    if kind == "box":
        xlo, xhi, ulo, uhi = system.operating_box()
        half = lambda lo, hi: np.where(np.asarray(hi) > np.asarray(lo), (np.asarray(hi) - np.asarray(lo)) / 2, 1.0)
        return half(xlo, xhi), half(ulo, uhi)
    import scipy.linalg

    p0 = system.default_params()
    xr, ur = system.reference(p0 if system.n_p else None)
    A, B = _jacobians(system, np.asarray(xr)[None], np.asarray(ur)[None], p0[None])
    try:
        with np.errstate(all="ignore"):
            P = scipy.linalg.solve_discrete_are(A[0], B[0], system.Q, system.R)
    except (np.linalg.LinAlgError, ValueError):
        return np.ones(nx), np.ones(nu)
    dx, du = np.diag(P), np.diag(system.R + B[0].T @ P @ B[0])
    if not (np.all(np.isfinite(dx)) and np.all(dx > 0) and np.all(np.isfinite(du)) and np.all(du > 0)):
        return np.ones(nx), np.ones(nu)
    return 1 / np.sqrt(dx), 1 / np.sqrt(du)


def _slack_scales(system: System) -> np.ndarray:
    """Per-constraint normaliser ``[n_g]``: :meth:`System.constraint_scales` (by default the slack ``-g_j`` at
    the set point, >= 1e-3), checked to be positive and finite."""
    scale = np.asarray(system.constraint_scales(), dtype=float)
    if scale.shape != (system.n_g,) or not np.all(np.isfinite(scale) & (scale > 0)):
        raise SeqampcError(f"{system.name}: constraint_scales() must return {system.n_g} positive finite values "
                           f"(one per constraint); got {scale.tolist() if scale.size <= 20 else scale.shape}")
    return scale


def _tube_lmi(system, cfg: DesignConfig, rho_lmi, A, B, rows, Bd_grid, eps):
    """The contraction, tightening-row and disturbance LMIs in ``X = P_delta^-1``, ``Y = K_delta X``, posed in the
    scaled coordinates of ``cfg.tube_scaling`` with every block ``>= cfg.lmi_slack * I``
    -> ``(P_delta, K_delta, _LMISolve)``, or ``(None, None, _LMISolve)`` when no solution came back."""
    import cvxpy as cp

    nx, nu = system.nx, system.nu
    sx, su = _scaling(system, cfg.tube_scaling)
    Sx, Su, Sxi = np.diag(sx), np.diag(su), np.diag(1 / sx)
    d = cfg.lmi_slack
    X = cp.Variable((nx, nx), symmetric=True)
    Y = cp.Variable((nu, nx))
    gamma = cp.Variable(nonneg=True)
    cons = [X >> d * np.eye(nx)]
    for Ai, Bi in zip(A, B):
        AXBY = (Sxi @ Ai @ Sx) @ X + (Sxi @ Bi @ Su) @ Y
        cons.append(cp.bmat([[rho_lmi**2 * X, AXBY.T], [AXBY, X]]) >> d * np.eye(2 * nx))
    for Lx, Lu in rows:
        r = cp.reshape((Lx @ Sx) @ X + (Lu @ Su) @ Y, (1, nx), order="C")
        cons.append(cp.bmat([[np.ones((1, 1)), r], [r.T, X]]) >> 0)
    verts = _box_vertices(eps, nu)
    for Bi in Bd_grid:
        for dv in verts:
            w = (Sxi @ Bi @ dv).reshape(nx, 1)
            cons.append(cp.bmat([[cp.reshape(gamma, (1, 1), order="C"), w.T], [w, X]]) >> 0)
    prob = cp.Problem(cp.Minimize(gamma), cons)
    return _metric_and_gain(_solve(prob, cfg), X, Y, Sxi, Su)


def _metric_and_gain(res, X, Y, Sxi, Su):
    """``(P, K, res)`` of a solved ``X = P~^-1``, ``Y = K~ X`` LMI in the scaled coordinates (``Sxi``, ``Su``: the
    state's inverse scaling and the input's scaling): ``P = Sxi X^-1 Sxi`` (symmetrised), ``K = Su Y X^-1 Sxi``;
    ``(None, None, res)`` when the solver gave no usable ``X`` (not optimal, not finite, not positive
    definite)."""
    if res.status not in ("optimal", "optimal_inaccurate") or X.value is None or Y.value is None:
        return None, None, res
    Xv = 0.5 * (X.value + X.value.T)
    if not np.all(np.isfinite(Xv)) or np.min(np.linalg.eigvalsh(Xv)) <= 0:
        return None, None, res
    Pt = np.linalg.inv(Xv)
    P = Sxi @ Pt @ Sxi
    return 0.5 * (P + P.T), Su @ (Y.value @ Pt) @ Sxi, res


def _rows_for_lmi(system, gx, gu, scale, max_rows: int = 8):
    """Normalised constraint gradient rows ``(L_x [nx], L_u [nu])`` for the LMI.

    A constraint whose gradient is the same at every grid point (a linear constraint) contributes one row; a
    nonlinear one (e.g. an obstacle, whose gradient direction varies) contributes up to ``max_rows`` rows
    taken evenly over the grid.
    """
    rows = []
    n = gx.shape[0]
    for j in range(system.n_g):
        G = np.concatenate([gx[:, j], gu[:, j]], axis=1) / scale[j]  # [n, nx + nu]
        if np.allclose(G, G[0], rtol=1e-9, atol=1e-12):
            picks = [0]
        else:
            picks = np.unique(np.linspace(0, n - 1, min(max_rows, n)).astype(int))
        rows += [(G[i, : system.nx], G[i, system.nx :]) for i in picks]
    return rows


def _contraction_factor(P_delta, K, A, B) -> np.ndarray:
    """``|| P^.5 (A + B K) P^-.5 ||_2`` per sample ``[n]``."""
    Ph = _sqrtm_psd(P_delta)
    Phi = np.linalg.inv(Ph)
    M = Ph @ (A + B @ K) @ Phi
    return np.linalg.norm(M, ord=2, axis=(1, 2))


def _tightening_constants(P_delta, K, gx, gu) -> np.ndarray:
    """``c_j = max_i || P^-.5 (grad_x g_j + K^T grad_u g_j) ||`` over samples ``i`` -> ``[n_g]``."""
    Phi = np.linalg.inv(_sqrtm_psd(P_delta))
    G = gx + np.einsum("inu,ux->inx", gu, K)  # [n, n_g, nx]
    return np.linalg.norm(G @ Phi, axis=-1).max(axis=0)


def _w_bar(system, P_delta, x, u, p, eps) -> float:
    """max over samples and disturbance vertices of ``||P^.5 (f(x, u + d) - f(x, u))||`` (true model)."""
    if eps == 0:
        return 0.0
    Ph = _sqrtm_psd(P_delta)
    f0 = system.step(x, u, p if system.n_p else None)
    best = 0.0
    for d in _box_vertices(eps, system.nu):
        f1 = system.step(x, u + d, p if system.n_p else None)
        best = max(best, float(np.linalg.norm((f1 - f0) @ Ph.T, axis=-1).max()))
    return best


def _tube_sizes(rho, w_bar, N):
    """``s_k = sum_{i<k} rho^i w_bar`` for ``k = 0..N`` and ``s_inf`` (``inf`` unless ``rho < 1``)."""
    k = np.arange(N + 1, dtype=float)
    if rho == 1.0:
        return w_bar * k, float("inf")
    s = w_bar * (rho**k - 1) / (rho - 1)
    return s, (w_bar / (1 - rho) if rho < 1 else float("inf"))


def _terminal_lmi(system, cfg: DesignConfig, A, B, backoff: float, scaling: str):
    """The terminal decrease LMI at every grid Jacobian ``(A [n,nx,nx], B [n,nx,nu])`` with stage cost
    ``(1 + backoff)(Q, R)``, maximising ``log det X``, posed in the ``scaling`` coordinates with ``X`` and every
    block ``>= cfg.lmi_slack * I`` -> ``(P, K_f, _LMISolve)`` (``P``, ``K_f`` None when no solution came back)."""
    import cvxpy as cp

    nx, nu = system.nx, system.nu
    sx, su = _scaling(system, scaling)
    Sx, Su, Sxi = np.diag(sx), np.diag(su), np.diag(1 / sx)
    Qh = _sqrtm_psd((1 + backoff) * Sx @ system.Q @ Sx)
    Rh = _sqrtm_psd((1 + backoff) * Su @ system.R @ Su)
    d = cfg.lmi_slack
    X = cp.Variable((nx, nx), symmetric=True)
    Y = cp.Variable((nu, nx))
    cons = [X >> d * np.eye(nx)]
    Z = lambda a, b: np.zeros((a, b))
    for Ai, Bi in zip(A, B):
        AXBY = (Sxi @ Ai @ Sx) @ X + (Sxi @ Bi @ Su) @ Y
        M = cp.bmat([
            [X, AXBY.T, (Qh @ X).T, (Rh @ Y).T],
            [AXBY, X, Z(nx, nx), Z(nx, nu)],
            [Qh @ X, Z(nx, nx), np.eye(nx), Z(nx, nu)],
            [Rh @ Y, Z(nu, nx), Z(nu, nx), np.eye(nu)],
        ])
        cons.append(0.5 * (M + M.T) >> d * np.eye(3 * nx + nu))
    prob = cp.Problem(cp.Maximize(cp.log_det(X)), cons)
    return _metric_and_gain(_solve(prob, cfg), X, Y, Sxi, Su)


def _terminal_certificate(system, P, K_f, A, B) -> float:
    """Exact slack of the terminal decrease LMI on the returned numbers: the largest ``s`` with
    ``P - A_cl,i' P A_cl,i >= (1 + s) W`` at every grid point ``i`` (``A_cl = A + B K_f``, ``W = Q + K_f' R K_f``,
    regularised by ``1e-12 tr(P)/nx I`` for a semidefinite ``Q``). ``s >= 0`` means ``V_f(x+) - V_f(x) <= -l(x,
    K_f x)`` holds for the linearisations with ``s`` times the stage cost to spare."""
    W = system.Q + K_f.T @ system.R @ K_f
    W = 0.5 * (W + W.T) + 1e-12 * np.trace(P) / system.nx * np.eye(system.nx)
    Wi = np.linalg.inv(_sqrtm_psd(W))
    Acl = A + B @ K_f  # [n, nx, nx]
    D = P[None] - np.transpose(Acl, (0, 2, 1)) @ P @ Acl
    return float(np.linalg.eigvalsh(Wi @ (0.5 * (D + np.transpose(D, (0, 2, 1)))) @ Wi).min() - 1.0)


def _alpha_from_constraints(system, P, K_f, tight, p0, backoff: float = 0.0):
    """Level ``((1 - backoff) r)^2``, ``r^2`` the largest level with the ellipsoid inside ``g + tight <= 0``
    (linearised; exact for linear g)."""
    xr, ur = system.reference(p0)
    g0 = system.constraints(xr, ur, p0)
    gx, gu = _constraint_gradients(system, xr[None], ur[None], (np.zeros((1, 0)) if p0 is None else p0[None]))
    G = gx[0] + gu[0] @ K_f
    Phi = np.linalg.inv(_sqrtm_psd(P))
    nrm = np.linalg.norm(G @ Phi, axis=-1)
    slack = -(g0 + tight)
    if np.any(slack <= 0):
        bad = [lab for lab, s in zip(system.constraint_labels, slack) if s <= 0]
        raise DesignInfeasibleError(f"{system.name}: the set point violates the tightened constraints {bad}; "
                                    f"reduce the disturbance bound")
    ratios = np.where(nrm > 1e-12, slack / np.maximum(nrm, 1e-300), np.inf)
    return float(((1.0 - backoff) * np.min(ratios)) ** 2)


def _sample_ellipsoid(rng, P, alpha, n):
    nx = P.shape[0]
    z = rng.standard_normal((n, nx))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    r = rng.uniform(0, 1, size=(n, 1)) ** (1.0 / nx)
    r[: n // 4] = 1.0  # a quarter exactly on the boundary
    Phi = np.linalg.inv(_sqrtm_psd(P))
    return (np.sqrt(alpha) * r * z) @ Phi.T


def _with_corners(system, x, u, max_dims: int = 6):
    """Add the corners of the box of (the first ``max_dims``) coordinates the Jacobians depend on."""
    dep = system.jacobian_dependence()
    if not dep:
        return x, u
    dep = dep[:max_dims]
    xlo, xhi, ulo, uhi = system.operating_box()
    lo = np.concatenate([xlo, ulo])
    hi = np.concatenate([xhi, uhi])
    mid = 0.5 * (lo + hi)
    corners = []
    for bits in itertools.product([0, 1], repeat=len(dep)):
        z = mid.copy()
        for b, i in zip(bits, dep):
            z[i] = hi[i] if b else lo[i]
        corners.append(z)
    corners = np.array(corners)
    return np.concatenate([x, corners[:, : system.nx]]), np.concatenate([u, corners[:, system.nx :]])


def _terminal_grid(system, max_dims: int = 2, extent: float = 1.0):
    """Set point plus a {low, set point, high} grid over the first ``max_dims`` dependence coordinates, low and
    high moved towards the set point by ``extent`` (1: the operating box's bounds).

    The terminal set is a small neighbourhood of the set point, so the grid stays around it; the nonlinear
    verification (and the shrinking of alpha) covers what the grid misses.
    """
    xr, ur = system.reference(None)
    z0 = np.concatenate([xr, ur])
    dep = (system.jacobian_dependence() or ())[:max_dims]
    xlo, xhi, ulo, uhi = system.operating_box()
    lo = np.concatenate([xlo, ulo])
    hi = np.concatenate([xhi, uhi])
    pts = []
    for combo in itertools.product(range(3), repeat=len(dep)):
        z = z0.copy()
        for lev, i in zip(combo, dep):
            z[i] = [z0[i] + extent * (lo[i] - z0[i]), z0[i], z0[i] + extent * (hi[i] - z0[i])][lev]
        pts.append(z)
    pts = np.array(pts) if pts else z0[None]
    return pts[:, : system.nx], pts[:, system.nx :]
