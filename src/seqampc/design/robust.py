"""Offline robust ingredients of the tube-based NMPC (paper, section II-A), computed from LMIs and verified.

Everything is discrete time (the model is the discretised ``System.step``):

* **Pre-stabilisation and contraction.** ``K_delta`` and an incremental metric ``P_delta`` with
  ``(A_i + B_i K_delta)^T P_delta (A_i + B_i K_delta) <= rho^2 P_delta`` at every grid point ``i`` of
  linearisations ``A_i = df/dx``, ``B_i = df/du`` over the operating region. In ``X = P_delta^-1``,
  ``Y = K_delta X``: ``[[rho^2 X, (A_i X + B_i Y)^T], [A_i X + B_i Y, X]] >= 0``.
* **Disturbance.** ``w_bar = max ||P_delta^(1/2) B d||`` over the vertices ``d`` of the input-disturbance box
  ``||d||_inf <= epsilon`` (LMI: ``[[gamma, (B_i d)^T], [B_i d, X]] >= 0``, ``gamma = w_bar^2`` minimised).
* **Tube.** ``s_0 = 0``, ``s_{k+1} = rho s_k + w_bar``, so ``s_k = w_bar (1 - rho^k)/(1 - rho)``.
* **Tightening.** ``c_j = max ||P_delta^(-1/2) [I, K_delta^T] grad g_j||`` over the region (exact for linear
  constraints and for the distance-form obstacle constraints); the tightened constraints are
  ``g_j(x_k, u_k) + c_j s_k <= 0``. LMI rows ``[[1, L_j [X; Y]], [., X]] >= 0`` bound each ``c_j`` relative to
  the constraint's slack at the set point, so minimising ``gamma`` minimises the relative tightening.
* ``rho`` is chosen from ``DesignConfig.rates`` (continuous rates ``lambda``, ``rho = exp(-lambda Ts)``) as the
  feasible value with the smallest worst relative asymptotic tightening ``c_j s_inf / slack_j``. When no
  ``rho < 1`` is feasible (the vehicles: at standstill the lateral direction cannot be stabilised), the design
  falls back to the slowest feasible growth rate (``rho = exp(+lambda Ts) >= 1``); the tube then grows
  geometrically and the tightening holds over the horizon (``s_N``) rather than forever. The artefact says so in ``notes``.
* **Terminal ingredients** (``terminal == "ellipsoid"``): ``P``, ``K_f`` from
  ``[[X, (A_i X + B_i Y)^T, (Q^.5 X)^T, (R^.5 Y)^T], [., X, 0, 0], [., 0, I, 0], [., 0, 0, I]] >= 0`` with the
  stage cost backed off to ``(1 + epsilon)(Q, R)`` (``DesignConfig.terminal_backoff``), maximising ``log det X``;
  ``alpha`` slightly inside the largest level with the ellipsoid inside the constraints tightened by
  ``c_j s_inf``, then shrunk until the *nonlinear* model passes the decrease condition
  ``V_f(f(x, K_f x)) - V_f(x) <= -l(x, K_f x)`` on ``n_verify`` samples. ``alpha_s = ||P^.5 P_delta^-.5||``; the
  OCP uses the tightened terminal set ``||x_N - x_ref||_P <= sqrt(alpha) - alpha_s s_N``.

**LMIs with positive slack.** Every LMI is posed in scaled coordinates (:func:`_scaling`: the set point's LQR
for the terminal LMI, the operating box for the tube LMI) with ``X`` and every block ``>= lmi_slack * I``, and
solved by Clarabel. Its status is not trusted: the certificate is checked *exactly* on the returned numbers
before any sampling (:func:`_terminal_certificate`: the decrease holds at every grid point with
``terminal_lmi_certificate`` times the stage cost to spare, required ``>= min_certificate``; the tube's grid
contraction factor stays below ``rho``). A terminal LMI that fails is retried along
``DesignConfig.terminal_ladder`` (larger back-off, no scaling, a smaller grid around the set point); when every
rung fails, one line names the LMI, what each rung returned and the knobs. The status, iterations and slack of
both LMIs are stored in ``verification``. (Before this, a Clarabel ``optimal_inaccurate`` answer whose decrease
LMI was violated by 0.12 at the set point was used as is, and the design failed on some machines.)
  (``terminal == "stop"``): a safe-stop set (the system's terminal equalities, path constraints tightened with
  the terminal tube size) with the system's hold input as terminal controller; ``P = stop_cost_scale * Q``.

Verification on the nonlinear model (``n_verify`` fresh samples, never the grid): contraction factor of the
Jacobians, disturbance bound of the true one-step map, terminal decrease/invariance. Worst margins are stored
in the artefact and must be *positive*: the terminal decrease (relative to ``V_f``), the terminal constraint
margin and the stop set's constraint margin ``>= DesignConfig.min_margin`` (1e-6), the contraction margin
``>= 0`` (by construction), the stop set's equalities exact to :data:`STOP_SET_TOL`
(:meth:`RobustDesign.margin_thresholds`); otherwise :class:`~seqampc.errors.VerificationError`. The summary
prints each margin with its verdict.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from seqampc.design.lmi import (_alpha_from_constraints, _constraint_gradients, _contraction_factor, _jacobians,
                                _rows_for_lmi, _sample_region, _slack_scales, _sqrtm_psd,
                                _terminal_certificate, _terminal_grid, _terminal_lmi, _tightening_constants,
                                _tube_lmi, _tube_sizes, _w_bar, _with_corners)
from seqampc.design.tube import TubeIngredients
from seqampc.design.verification import (STOP_SET_TOL, _check_stopped_set_point, _problem, _verify_stop,
                                         _verify_terminal)
from seqampc.errors import DesignInfeasibleError, SeqampcError, VerificationError
from seqampc.systems.base import System

__all__ = ["STOP_SET_TOL", "DesignConfig", "RobustDesign", "compute_design"]


SCALINGS = ("lqr", "none", "box")
"""State/input scalings of the LMIs (:func:`seqampc.design.lmi._scaling`)."""


@dataclass(frozen=True)
class DesignConfig:
    """How the offline design is computed. Part of the artefact's cache key."""

    rates: tuple[float, ...] = (0.5, 1.0, 2.0)
    """Continuous-time contraction rates lambda [1/s] tried; rho = exp(-lambda Ts)."""
    growth_rates: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
    """Tried in order when no contraction rate is feasible: rho = exp(+lambda Ts) >= 1 (a growing tube)."""
    n_grid: int = 30
    """Linearisation points (random in the operating region, plus box corners where cheap) for the LMIs."""
    n_grid_disturbance: int = 5
    """Grid points used for the disturbance LMI (each contributes 2^nu vertices)."""
    n_verify: int = 10_000
    """Fresh samples of the nonlinear model used to verify every condition."""
    rho_margin: float = 0.02
    """LMIs are solved for rho_lmi = rho - rho_margin (1 - rho) ... so sampled points between grid points pass."""
    stop_cost_scale: float = 10.0
    """Stop-set systems: terminal cost P = stop_cost_scale * Q (a cost-to-go proxy for the stopped state)."""
    terminal_backoff: float = 0.2
    """Back-off ``epsilon`` of the terminal decrease LMI: it is solved with ``(1 + epsilon) Q`` and
    ``(1 + epsilon) R``, so the returned ``(P, K_f)`` satisfy the decrease with ``epsilon`` times the stage cost to
    spare at every grid point (``terminal_lmi_certificate`` ~ ``epsilon``), far above any solver tolerance; the
    nonlinear model between grid points and inside the ellipsoid eats into that spare. 0.2 verified on every
    benchmark and example; the issue's measurement (1.2 Q) found the same."""
    terminal_ladder: tuple[tuple[float, str, float], ...] = (
        (1.0, "lqr", 1.0), (2.5, "lqr", 1.0), (1.0, "none", 1.0), (1.0, "lqr", 0.5), (2.5, "lqr", 0.25))
    """Retries of the terminal LMI, in order, until one verifies: ``(back-off multiplier, state scaling, grid
    extent)``. The back-off is ``multiplier * terminal_backoff``; the scaling is ``"lqr"`` (states divided by
    ``sqrt(diag P_lqr)`` of the set point's discrete LQR, inputs by ``sqrt(diag(R + B' P_lqr B))``) or
    ``"none"``; the grid extent shrinks the terminal grid's box towards the set point (1 = the operating box)."""
    tube_scaling: str = "box"
    """State/input scaling of the tube (contraction) LMI: ``"box"`` (the operating box's half-widths, the scale
    of the constraint rows it bounds) or ``"none"``."""
    lmi_slack: float = 1e-6
    """Every LMI block matrix, and ``X``, is required ``>= lmi_slack * I`` in the scaled coordinates."""
    lmi_tol: float = 1e-8
    """Clarabel's feasibility and gap tolerances (``tol_feas``, ``tol_gap_abs``, ``tol_gap_rel``)."""
    min_certificate: float = 1e-3
    """Required slack of the exact certificate checks on the returned numbers, before any sampling. Terminal:
    ``P - A_cl' P A_cl >= (1 + slack)(Q + K_f' R K_f)`` at every terminal grid point (``slack`` ~
    ``terminal_backoff`` when the solver is exact). Tube (contraction rates): the grid contraction factor
    ``||P_delta^.5 (A + B K_delta) P_delta^-.5||`` stays ``slack * (rho - rho_lmi)`` below ``rho``. 1e-3 is 1e5
    times Clarabel's default tolerance."""
    min_margin: float = 1e-6
    """Required *positive* margin of the nonlinear verification: the terminal decrease
    ``-(V_f(x+) - V_f(x) + l(x, K_f x)) / V_f(x)``, the terminal constraint margin ``-(g + tightening)`` over the
    ellipsoid, and the stop set's constraint margin at the stopped set point, each ``>= min_margin``."""
    alpha_backoff: float = 0.01
    """The terminal level starts at ``((1 - alpha_backoff) * r)^2``, ``r`` the largest radius inside the tightened
    constraints (linearised), so the constraint margin is positive for linear constraints by construction."""
    seed: int = 0
    """Seed of the grid and verification samples."""
    # (rates are overridden per system by System.contraction_rates(), e.g. the vehicles have none < 1)

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, "design: ")  # types of every field; NaN and inf refused
        if not self.rates or min(self.rates) <= 0:
            raise SeqampcError("design: rates must be a non-empty tuple of positive contraction rates [1/s]")
        if self.n_grid < 4 or self.n_verify < 100 or self.n_grid_disturbance < 1:
            raise SeqampcError("design: need n_grid >= 4, n_grid_disturbance >= 1 and n_verify >= 100")
        if not 0 <= self.rho_margin < 1:
            raise SeqampcError("design: rho_margin must be in [0, 1)")
        if self.stop_cost_scale <= 0:
            raise SeqampcError("design: stop_cost_scale must be > 0")
        if self.terminal_backoff <= 0 or self.lmi_slack <= 0 or self.lmi_tol <= 0 or self.min_certificate <= 0:
            raise SeqampcError("design: terminal_backoff, lmi_slack, lmi_tol and min_certificate must be > 0 "
                               "(the LMIs are solved with a positive back-off and their certificates checked with "
                               "a positive slack)")
        if self.min_margin <= 0 or not 0 <= self.alpha_backoff < 1:
            raise SeqampcError("design: min_margin must be > 0 and alpha_backoff in [0, 1)")
        if not self.terminal_ladder or any(m <= 0 or sc not in SCALINGS or not 0 < ext <= 1
                                           for m, sc, ext in self.terminal_ladder):
            raise SeqampcError("design: terminal_ladder needs (back-off multiplier > 0, scaling in "
                               f"{SCALINGS[:2]}, grid extent in (0, 1]) entries")
        if self.tube_scaling not in ("box", "none"):
            raise SeqampcError("design: tube_scaling must be 'box' or 'none'")


@dataclass(frozen=True)
class RobustDesign:
    """The offline ingredients of one system config (NumPy arrays; JSON via :meth:`to_dict`): the design stage's
    result (:func:`compute_design`, ``seqampc.design.get``).

    Shapes: ``K_delta [nu, nx]``, ``P_delta [nx, nx]``, ``c [n_g]``, ``s [N+1]``, ``P [nx, nx]``,
    ``K_f [nu, nx]`` (zeros for stop sets), scalars ``rho``, ``w_bar``, ``s_inf``, ``alpha``, ``alpha_s``.
    """

    system: str
    system_hash: str
    terminal: str
    K_delta: np.ndarray
    P_delta: np.ndarray
    rho: float
    w_bar: float
    c: np.ndarray
    s: np.ndarray
    s_inf: float
    P: np.ndarray
    K_f: np.ndarray
    alpha: float
    alpha_s: float
    constraint_labels: tuple[str, ...]
    verification: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    config: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    # --- derived quantities used by the expert, the checks and the safety wrapper -----------------------
    def tightening(self, k: int) -> np.ndarray:
        """``c_j s_k`` for stage ``k`` (``[n_g]``); stages past ``N`` use the terminal tube size."""
        return self.c * self.s_term(k)

    def s_term(self, k: int) -> float:
        N = len(self.s) - 1
        if k <= N:
            return float(self.s[k])
        return self.s_inf if np.isfinite(self.s_inf) else float(self.s[N])

    @property
    def terminal_tightening(self) -> np.ndarray:
        """Tightening used for the terminal (stop) set: ``c * s_inf`` (or ``c * s_N`` for rho = 1)."""
        return TubeIngredients.of(self).terminal_tightening

    @property
    def terminal_level(self) -> float:
        """``(sqrt(alpha) - alpha_s s_N)^2``: the tightened terminal level used in the OCP (ellipsoid)."""
        return TubeIngredients.of(self).terminal_level

    def ingredients(self) -> TubeIngredients:
        """What the robust OCP (:class:`~seqampc.design.tube.TubeProblem`) is built from."""
        return TubeIngredients.of(self)

    def to_dict(self) -> dict:
        d = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            d[f.name] = v.tolist() if isinstance(v, np.ndarray) else (list(v) if isinstance(v, tuple) else v)
        d["s_inf"] = None if not np.isfinite(self.s_inf) else self.s_inf
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RobustDesign:
        kw = dict(d)
        for k in ("K_delta", "P_delta", "c", "s", "P", "K_f"):
            kw[k] = np.asarray(kw[k], dtype=float)
        kw["s_inf"] = float("inf") if kw.get("s_inf") is None else float(kw["s_inf"])
        kw["constraint_labels"] = tuple(kw["constraint_labels"])
        return cls(**kw)

    def identity(self) -> dict:
        """``{"system", "system_hash", "config_hash", "content_hash"}`` (:mod:`seqampc.utils.identity`): the
        config hash names the cached artefact file (None for a design without its recorded config); the content
        hash (no timings) is the ``design_hash`` that datasets and policies store."""
        from seqampc.artefacts.design import design_identity

        return design_identity(self.to_dict())

    def margin_thresholds(self) -> dict[str, float]:
        """``{margin name: threshold}``: the design was accepted because each ``verification[name] >= threshold``.

        Positive (``DesignConfig.min_margin``, 1e-6 by default) for the terminal decrease and constraint margins
        and the stop set's constraint margin; 0 for the contraction margin (``rho`` is at least the worst sampled
        rate, so it is ``>= 0`` by construction); ``-STOP_SET_TOL`` for the stop set's equality and motion margins
        (``-max |h|`` and ``-max |moved|``: exact up to round-off, never positive).
        """
        min_margin = float(self.config.get("design", {}).get("min_margin", DesignConfig.min_margin))
        thr = {"contraction_margin": 0.0, "terminal_decrease_margin": min_margin,
               "terminal_constraint_margin": min_margin, "stop_set_constraint_margin": min_margin,
               "stop_set_equality_margin": -STOP_SET_TOL, "stop_set_motion_margin": -STOP_SET_TOL}
        return {k: thr[k] for k in self.verification if k in thr}

    def summary(self) -> str:
        lines = [
            f"system {self.system} ({self.system_hash}), terminal set: {self.terminal}",
            (f"  rho = {self.rho:.6f}, w_bar = {self.w_bar:.3e}, s_N = {self.s[-1]:.3e}, "
             f"s_inf = {self.s_inf:.3e}"),
            "  K_delta = " + np.array2string(self.K_delta, precision=3, max_line_width=200).replace("\n", "\n" + " " * 12),
            "  tightening c_j * s_N per constraint:",
        ]
        for lab, cj in zip(self.constraint_labels, self.c):
            lines.append(f"    {lab:<14s} c = {cj:9.4f}   c*s_N = {cj * self.s[-1]:.3e}")
        if self.terminal == "ellipsoid":
            lines.append(f"  terminal: alpha = {self.alpha:.4e}, alpha_s = {self.alpha_s:.4f}, tightened level "
                         f"{self.terminal_level:.4e}")
            lines.append("  K_f = " + np.array2string(self.K_f, precision=3, max_line_width=200).replace("\n", "\n" + " " * 8))
        else:
            lines.append("  terminal: safe stop (hold input), P = stop_cost_scale * Q")
        thr = self.margin_thresholds()
        lines.append("  LMI certificates (exact, on the returned matrices) and verification on fresh samples of the "
                     "nonlinear model (worst values; a margin passes if >= its threshold):")
        for k, v in self.verification.items():
            if k not in thr:
                shown = f"{v:.6g}" if isinstance(v, float) else v
                lines.append(f"    {k}: {shown}")
            else:
                verdict = "pass" if v >= thr[k] else "FAIL"
                lines.append(f"    {k}: {v + 0.0:.6g}  ({verdict}: >= {thr[k] + 0.0:g})")  # + 0.0: no "-0"
        for n in self.notes:
            lines.append(f"  note: {n}")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------------
# main entry point and its steps
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Linearisation:
    """Jacobians of the design grid (for the LMIs) and of the verification samples (to check them on)."""

    A: np.ndarray
    """Grid state Jacobians, shape (n_grid', nx, nx)."""
    B: np.ndarray
    """Grid input Jacobians, shape (n_grid', nx, nu)."""
    rows: np.ndarray
    """Scaled constraint-gradient rows the tube LMI bounds (:func:`_rows_for_lmi`)."""
    Bd: np.ndarray
    """Grid input Jacobians the disturbance LMI uses, shape (<= n_grid_disturbance, nx, nu)."""
    scale: np.ndarray
    """Slack scale per constraint, shape (n_g,) (:func:`_slack_scales`)."""
    xv: np.ndarray
    """Verification states, shape (n_verify', nx)."""
    uv: np.ndarray
    """Verification inputs, shape (n_verify', nu)."""
    pv: np.ndarray
    """Verification parameters (the defaults), shape (n_verify', n_p)."""
    Av: np.ndarray
    """Verification state Jacobians, shape (n_verify', nx, nx)."""
    Bv: np.ndarray
    """Verification input Jacobians, shape (n_verify', nx, nu)."""
    gx: np.ndarray
    """Constraint state gradients on grid and verification samples, shape (n', n_g, nx)."""
    gu: np.ndarray
    """Constraint input gradients on grid and verification samples, shape (n', n_g, nu)."""


def _linearise(system: System, cfg: DesignConfig, rng: np.random.Generator) -> _Linearisation:
    """Sample the design grid (random, corners, the system's structured grid) and the verification set (random
    and corners) of the operating region, and linearise the dynamics and constraints on both."""
    xg, ug, pg = _sample_region(system, rng, cfg.n_grid)
    xg, ug = _with_corners(system, xg, ug, max_dims=4)
    extra = system.structured_grid()
    if extra is not None:
        xg = np.concatenate([xg, extra[:, : system.nx]])
        ug = np.concatenate([ug, extra[:, system.nx :]])
    pg = np.repeat(system.default_params()[None], xg.shape[0], axis=0)
    A, B = _jacobians(system, xg, ug, pg)
    gx, gu = _constraint_gradients(system, xg, ug, pg)
    scale = _slack_scales(system)
    rows = _rows_for_lmi(system, gx, gu, scale)
    Bd = B[rng.choice(B.shape[0], size=min(cfg.n_grid_disturbance, B.shape[0]), replace=False)]

    xv, uv, pv = _sample_region(system, rng, cfg.n_verify)
    xv, uv = _with_corners(system, xv, uv, max_dims=10)  # the extremes are where linearisations differ most
    pv = np.repeat(system.default_params()[None], xv.shape[0], axis=0)
    Av, Bv = _jacobians(system, xv, uv, pv)
    gxv, guv = _constraint_gradients(system, xv, uv, pv)
    return _Linearisation(A=A, B=B, rows=rows, Bd=Bd, scale=scale, xv=xv, uv=uv, pv=pv, Av=Av, Bv=Bv,
                          gx=np.concatenate([gx, gxv]), gu=np.concatenate([gu, guv]))


def _tube_candidate(system: System, cfg: DesignConfig, lin: _Linearisation, rho_target: float,
                    rho_lmi: float) -> dict:
    """Solve the tube LMI at ``rho_lmi``, check its certificate exactly on the grid, and evaluate it on the
    verification samples. ``{"ok": False, "why": ..., "lmi": _LMISolve}`` when there is no solution or the grid
    certificate fails.

    The tube rate is ``max(rho_target, worst sampled rate)``; ``score`` is the largest scaled tightening
    ``c_j s / scale_j`` (``s = s_inf``, or ``s_N`` for a growing tube), smaller is better. The certificate is
    ``rho_target - max_grid ||P_delta^.5 (A + B K) P_delta^-.5||``; for a contraction rate it must be at least
    ``cfg.min_certificate * (rho_target - rho_lmi)``, for a growth rate (``rho_lmi = rho_target``) it is recorded
    only: the tube then uses the sampled rate."""
    eps = float(system.disturbance)
    P_delta, K, res = _tube_lmi(system, cfg, rho_lmi, lin.A, lin.B, lin.rows, lin.Bd, eps)
    if P_delta is None:
        return {"ok": False, "why": f"no solution ({res.status})", "lmi": res}
    cert = float(rho_target - _contraction_factor(P_delta, K, lin.A, lin.B).max())
    need = cfg.min_certificate * (rho_target - rho_lmi)
    if rho_lmi < rho_target and cert < need:
        return {"ok": False, "lmi": res, "certificate": cert,
                "why": f"{res.status}, grid certificate {cert:.3e} < {need:.3e}"}
    rho_v = float(_contraction_factor(P_delta, K, lin.Av, lin.Bv).max())
    rho_used = max(rho_target, rho_v)
    c = _tightening_constants(P_delta, K, lin.gx, lin.gu)
    w_bar = _w_bar(system, P_delta, lin.xv, lin.uv, lin.pv, eps)
    s, s_inf = _tube_sizes(rho_used, w_bar, system.N)
    s_score = s_inf if np.isfinite(s_inf) else s[-1]
    return {"ok": True, "score": float(np.max(c * s_score / lin.scale)), "rho": rho_used, "rho_lmi": rho_target,
            "P_delta": P_delta, "K": K, "rho_v": rho_v, "c": c, "w_bar": w_bar, "s": s, "s_inf": s_inf,
            "lmi": res, "certificate": cert}


def _select_tube(system: System, cfg: DesignConfig, lin: _Linearisation, say, notes: list[str]) -> dict:
    """The best-scoring verified tube over the contraction rates (``System.contraction_rates()`` or
    ``cfg.rates``); without one, the tube of the slowest feasible growth rate of ``cfg.growth_rates`` (a note
    says so). Raises :class:`DesignInfeasibleError` if there is neither."""
    candidates, tried = [], []
    rates = system.contraction_rates()
    for lam in sorted(cfg.rates if rates is None else rates):
        rho = float(np.exp(-lam * system.Ts))
        say(f"tube LMI: rho = {rho:.5f} (lambda = {lam:g} 1/s)")
        cand = _tube_candidate(system, cfg, lin, rho, rho - cfg.rho_margin * (1 - rho))
        if cand["ok"] and cand["rho_v"] >= 1:
            cand = {**cand, "ok": False,
                    "why": f"contraction verified only to {cand['rho_v']:.5f} on the nonlinear samples"}
        if not cand["ok"]:
            say(f"  rejected: {cand['why']}")
            tried.append(f"rho {rho:.5f}: {cand['why']}")
            continue
        candidates.append(cand)
    if candidates:
        return min(candidates, key=lambda t: t["score"])
    # No contraction: find the slowest *growth* rate lambda >= 0 (rho = exp(lambda Ts) >= 1) for which an
    # incremental metric exists. The tube then grows geometrically, and the tightening is valid over the
    # horizon (k <= N) rather than for all time.
    why = f" ({system.no_contraction_reason})" if system.no_contraction_reason else ""
    for lam in cfg.growth_rates:
        rho = float(np.exp(lam * system.Ts))
        say(f"tube LMI: no contraction; trying growth rate {lam:g} 1/s (rho = {rho:.5f})")
        cand = _tube_candidate(system, cfg, lin, rho, rho)
        if not cand["ok"]:
            tried.append(f"growth rho {rho:.5f}: {cand['why']}")
            continue
        notes.append(
            f"no contraction rate < 1 exists over the operating region{why}; the smallest feasible growth "
            f"rate is {lam:g} 1/s (rho = {cand['rho']:.5f} "
            f"after verification), so the tube grows over the horizon and robust constraint satisfaction "
            f"is guaranteed for the predicted horizon (tightening c_j s_k, k <= N), not for all time")
        return cand
    shown = "; ".join(tried[:3]) + ("; ..." if len(tried) > 3 else "")
    raise DesignInfeasibleError(
        f"{system.name}: tube (contraction) LMI: no incremental metric for any rate in DesignConfig.rates or "
        f"growth_rates ({shown}); shrink the operating region or the constraint set, reduce the disturbance "
        f"bound (currently {float(system.disturbance)}), or set DesignConfig.tube_scaling")


def _terminal_ingredients(system: System, cfg: DesignConfig, rng: np.random.Generator, tube: dict, p0,
                          verification: dict):
    """``(P, K_f, alpha, alpha_s)`` of the terminal set, verified on the nonlinear model (margins added to
    ``verification``): an ellipsoid ``{e' P e <= alpha}`` under ``u = u_r + K_f e`` (``alpha`` shrunk until the
    sampled decrease and constraint margins hold), or the stop set (``P = stop_cost_scale Q``, no ``K_f``)."""
    if system.terminal != "ellipsoid":
        P = cfg.stop_cost_scale * system.Q
        K_f = np.zeros((system.nu, system.nx))
        problem = _problem(system, tube, P, K_f)
        hmarg, moved = _verify_stop(problem, rng, cfg.n_verify)
        verification["stop_set_equality_margin"] = hmarg
        verification["stop_set_motion_margin"] = moved
        if min(hmarg, moved) < -STOP_SET_TOL:
            raise VerificationError(f"{system.name}: the terminal controller does not bring states to rest and "
                                    f"hold them there")
        verification["stop_set_constraint_margin"] = _check_stopped_set_point(problem, p0, cfg.min_margin)
        return P, K_f, 0.0, 0.0
    # the ladder: each rung solves the decrease LMI with its back-off, scaling and grid, checks the certificate
    # exactly on the returned numbers, then shrinks alpha until the nonlinear model passes; the first rung that
    # passes both is the design (DesignConfig.terminal_ladder)
    tried = []
    for mult, scaling, extent in cfg.terminal_ladder:
        backoff = mult * cfg.terminal_backoff
        rung = f"back-off {backoff:g}, scaling {scaling}, grid {extent:g}"
        xt, ut = _terminal_grid(system, extent=extent)
        At, Bt = _jacobians(system, xt, ut, np.repeat(system.default_params()[None], xt.shape[0], axis=0))
        P, K_f, res = _terminal_lmi(system, cfg, At, Bt, backoff, scaling)
        if P is None:
            tried.append(f"{rung}: {res.status}")
            continue
        cert = _terminal_certificate(system, P, K_f, At, Bt)
        if cert < cfg.min_certificate:
            tried.append(f"{rung}: {res.status}, certificate {cert:.3g} < {cfg.min_certificate:g}")
            continue
        problem = _problem(system, tube, P, K_f)
        alpha = _alpha_from_constraints(system, P, K_f, problem.terminal_tightening, p0, cfg.alpha_backoff)
        for _ in range(40):
            dec, gmarg = _verify_terminal(problem, alpha, rng, cfg.n_verify)
            if dec >= cfg.min_margin and gmarg >= cfg.min_margin:
                break
            alpha *= 0.7
        else:
            tried.append(f"{rung}: certificate {cert:.3g} but the nonlinear decrease/constraint margins stay below "
                         f"{cfg.min_margin:g} (worst {min(dec, gmarg):.3g}) for every alpha tried")
            continue
        break
    else:
        raise VerificationError(
            f"{system.name}: terminal (decrease) LMI: no rung of DesignConfig.terminal_ladder verifies ("
            + "; ".join(tried) + "); change Q/R or the operating box, raise DesignConfig.terminal_backoff, or use "
            "terminal = 'stop'")
    verification["terminal_lmi_status"] = res.status
    verification["terminal_lmi_iterations"] = res.iterations
    verification["terminal_lmi_backoff"] = backoff
    verification["terminal_lmi_scaling"] = scaling
    verification["terminal_lmi_grid_extent"] = extent
    verification["terminal_lmi_certificate"] = cert
    verification["terminal_lmi_attempts"] = len(tried) + 1
    verification["terminal_decrease_margin"] = dec
    verification["terminal_constraint_margin"] = gmarg
    alpha_s = float(np.linalg.norm(_sqrtm_psd(P) @ np.linalg.inv(_sqrtm_psd(tube["P_delta"])), ord=2))
    if np.sqrt(alpha) <= alpha_s * tube["s"][-1]:
        raise DesignInfeasibleError(
            f"{system.name}: the terminal set (sqrt(alpha) = {np.sqrt(alpha):.3e}) is smaller than the tube "
            f"(alpha_s s_N = {alpha_s * tube['s'][-1]:.3e}); reduce the disturbance bound")
    return P, K_f, alpha, alpha_s


def compute_design(system: System, config: DesignConfig | None = None, *,
                   log: Callable[[str], None] | None = None) -> RobustDesign:
    """Compute and verify the robust design of ``system``. Raises on infeasibility or failed verification.

    ``log(message)`` receives one-line progress messages (the tube LMI rates tried; None: silent)."""
    cfg = config or DesignConfig()
    say = log or (lambda msg: None)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    p0 = system.default_params() if system.n_p else None

    lin = _linearise(system, cfg, rng)
    notes: list[str] = []
    best = _select_tube(system, cfg, lin, say, notes)
    rho, rho_lmi_target, rho_v, s, s_inf = best["rho"], best["rho_lmi"], best["rho_v"], best["s"], best["s_inf"]
    t_tube = time.perf_counter() - t0

    # The tube uses rho = max(LMI rate, worst rate measured on the nonlinear samples), so the margin below is
    # >= 0 by construction; how far the grid design was off is recorded too.
    verification = {
        "tube_lmi_status": best["lmi"].status,
        "tube_lmi_iterations": best["lmi"].iterations,
        "tube_lmi_certificate": best["certificate"],
        "contraction_rho_lmi": rho_lmi_target,
        "contraction_rho_sampled_max": rho_v,
        "contraction_margin": rho - rho_v,
        "contraction_samples": int(lin.xv.shape[0]),
    }
    if rho_v > rho_lmi_target + 1e-9:
        notes.append(f"the grid LMI rate {rho_lmi_target:.5f} was exceeded between grid points (worst sampled "
                     f"{rho_v:.5f}); the tube uses the sampled rate")
    # the disturbance bound is computed on the verification samples of the true map (not the grid)
    verification["disturbance_w_bar"] = best["w_bar"]

    t1 = time.perf_counter()
    P, K_f, alpha, alpha_s = _terminal_ingredients(system, cfg, rng, best, p0, verification)
    t_term = time.perf_counter() - t1

    return RobustDesign(
        system=system.name,
        system_hash=system.config_hash(),
        terminal=system.terminal,
        K_delta=best["K"],
        P_delta=best["P_delta"],
        rho=rho,
        w_bar=best["w_bar"],
        c=best["c"],
        s=s,
        s_inf=s_inf,
        P=P,
        K_f=K_f,
        alpha=float(alpha),
        alpha_s=float(alpha_s),
        constraint_labels=tuple(system.constraint_labels),
        verification=verification,
        notes=notes,
        config={"system": system.config_dict(), "design": dataclasses.asdict(cfg)},
        timings={"tube_s": t_tube, "terminal_s": t_term, "total_s": time.perf_counter() - t0},
    )
