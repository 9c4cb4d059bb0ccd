"""Algorithm 1 of the paper (Hose et al.'s safety-augmented approximate MPC), batched.

Coordinates. Policies and candidates are *decision* sequences ``V [..., N, nu]`` of the tube controller: along a
nominal rollout from the current state ``x`` the applied inputs are ``u_k = K_delta x_k + v_k``. A candidate
shifted in these coordinates stays feasible under the bounded disturbance (that is what the tube tightening
``c s_k`` pays for); the same shift in applied inputs would not.

One step from state ``x`` with the stored safe candidate ``V~`` and the policy's proposal ``V^``:

1. check both with :func:`seqampc.expert.check_decisions` (nominal rollout; tightened stage constraints
   ``g + c s_k <= tol``; terminal set; cost ``V(x, .)``); NaN, inf or absurd proposals are simply inadmissible;
2. the proposal is *admissible* iff its stage (``State``) and terminal (``Term.``) checks pass; it is applied iff
   admissible and strictly cheaper than the candidate (``Cost``), or admissible while the candidate itself fails
   its check (only possible off-nominal; the anchor implementation does the same);
3. apply the first input ``u_0 = K_delta x + v_0`` of the chosen sequence; the next candidate is the chosen
   sequence shifted by one with the terminal controller appended, ``v_N = K_f(x_N) - K_delta x_N``.

The reasons a proposal was not applied are recorded per step (several may apply): ``state_fail``,
``terminal_fail``, ``cost_fail`` (not strictly cheaper than the candidate, ``inf`` cost included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.errors import SeqampcError
from seqampc.design.tube import TubeProblem
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions, shift_decisions
from seqampc.systems.base import System

__all__ = ["FilterStep", "SafeController", "SafetyFilter", "initial_candidate"]


@dataclass
class FilterStep:
    """Result of :meth:`SafetyFilter.step`, batched over ``[B]`` (``B`` may be ``()`` for a single system).

    Attributes:
        u: applied input ``[..., nu]`` (first input of the chosen sequence).
        V_next: next safe candidate ``[..., N, nu]`` (chosen sequence shifted, terminal controller appended).
        X: nominal prediction of the chosen sequence ``[..., N+1, nx]``.
        accepted: the proposal was applied ``[...]``.
        state_fail, terminal_fail, cost_fail: why the proposal failed (each ``[...]``; several may hold).
        candidate_ok: the candidate passed its own check ``[...]`` (always true on the nominal plant).
        proposal_cost, candidate_cost: ``V(x, .)`` of both ``[...]`` (``inf`` when not finite).
    """

    u: np.ndarray
    V_next: np.ndarray
    X: np.ndarray
    accepted: np.ndarray
    state_fail: np.ndarray
    terminal_fail: np.ndarray
    cost_fail: np.ndarray
    candidate_ok: np.ndarray
    proposal_cost: np.ndarray
    candidate_cost: np.ndarray

    @property
    def intervened(self) -> np.ndarray:
        """The candidate was applied instead of the proposal ``[...]``."""
        return ~self.accepted


class SafetyFilter:
    """The check-and-select step of Algorithm 1 for ``system`` with its robust ``design`` (NumPy, batched).

    Args:
        system, design: the benchmark and its verified robust design (the same the expert used).
        tol: absolute tolerance on tightened constraint values (:data:`seqampc.expert.CONSTRAINT_TOL`).
        project: clip the proposal's applied inputs to the tightened input box of each stage before checking
            it (Hose et al.'s implementation does the same). The expert's inputs sit on their bounds wherever it
            brakes or steers hard, and a network overshoots them by a little: unprojected, such a proposal fails
            the State check for a violation a saturating actuator would never produce. The projection is a
            fixed function of the proposal, so the check still decides on exactly what is applied.
        problem: the robust OCP to check and shift against (:class:`seqampc.design.tube.TubeProblem`, e.g. with
            extra margins); default the design's own, ``TubeProblem.default(system, design)``.
    """

    def __init__(self, system: System, design: RobustDesign, tol: float = CONSTRAINT_TOL, project: bool = True, *,
                 problem: TubeProblem | None = None) -> None:
        from seqampc.utils.identity import require_same

        require_same("robust design", {"system": system.name, "system_hash": system.config_hash()},
                     {"system": design.system, "system_hash": design.system_hash}, "the design",
                     "compute the design of this system config")
        self.system, self.design, self.tol, self.project = system, design, tol, project
        self.problem = problem if problem is not None else TubeProblem.default(system, design)
        """The robust OCP checked and shifted (:class:`seqampc.design.tube.TubeProblem`; default: the design's)."""
        self.N = system.N

    def _p(self, p, batch):
        s = self.system
        if not s.n_p:
            return None
        if p is None:
            raise SeqampcError(f"{s.name} needs scenario parameters p of shape (..., {s.n_p})")
        return np.broadcast_to(np.asarray(p, dtype=float), batch + (s.n_p,))

    def shift(self, X: np.ndarray, V: np.ndarray, p=None) -> np.ndarray:
        """``[V_1..V_{N-1}, K_f(x_N) - K_delta x_N]`` for predictions ``X [..., N+1, nx]``, ``V [..., N, nu]``."""
        return shift_decisions(self.system, self.design, X, V, self._p(p, X.shape[:-2]), problem=self.problem)

    def step(self, x, V_candidate, V_proposal, p=None) -> FilterStep:
        """One step of Algorithm 1 from states ``x [..., nx]`` (see the module docstring).

        ``V_candidate``, ``V_proposal``: ``[..., N, nu]``; ``p``: ``[..., n_p]`` for systems with scenarios.
        """
        s = self.system
        x = np.asarray(x, dtype=float)
        Vc = np.asarray(V_candidate, dtype=float)
        Vp = np.asarray(V_proposal, dtype=float)
        if x.shape[-1:] != (s.nx,):
            raise SeqampcError(f"x must have shape (..., {s.nx}); got {x.shape}")
        for name, V in (("V_candidate", Vc), ("V_proposal", Vp)):
            if V.shape[-2:] != (self.N, s.nu):
                raise SeqampcError(f"{name} must have shape (..., {self.N}, {s.nu}); got {V.shape}")
        batch = np.broadcast_shapes(x.shape[:-1], Vc.shape[:-2], Vp.shape[:-2])
        x = np.broadcast_to(x, batch + (s.nx,))
        pb = self._p(p, batch)
        # one rollout for both sequences (halves the Python overhead of the batched check); the candidate is
        # admissible already, so projecting it changes nothing beyond the tolerance
        both = np.stack([np.broadcast_to(Vc, batch + Vc.shape[-2:]), np.broadcast_to(Vp, batch + Vp.shape[-2:])])
        chk = check_decisions(s, self.design, x[None], both, None if pb is None else pb[None], tol=self.tol,
                              project=self.project, problem=self.problem)
        if self.project:  # the decisions actually applied: U - K_delta X along the (clipped) rollout
            both = self.problem.decision(self.problem.numpy, chk.X[..., :-1, :], chk.U)
        # a proposal with any NaN/inf entry is inadmissible as such (not repaired by the projection)
        finite = np.all(np.isfinite(Vp), axis=(-1, -2))
        cand_ok = chk.feasible[0]
        prop_state, prop_term = chk.state_ok[1] & finite, chk.terminal_ok[1] & finite
        cost_c, cost_p = chk.cost[0], chk.cost[1]
        admissible = prop_state & prop_term
        cheaper = cost_p < cost_c
        accepted = admissible & (cheaper | ~cand_ok)
        pick = accepted[..., None, None]
        V = np.where(pick, both[1], both[0])
        X = np.where(pick, chk.X[1], chk.X[0])
        U = np.where(pick, chk.U[1], chk.U[0])
        return FilterStep(u=U[..., 0, :], V_next=self.shift(X, V, pb), X=X, accepted=accepted,
                          state_fail=~prop_state, terminal_fail=~prop_term, cost_fail=~cheaper,
                          candidate_ok=cand_ok, proposal_cost=cost_p, candidate_cost=cost_c)


def initial_candidate(system: System, design: RobustDesign, X: np.ndarray, V: np.ndarray, p=None):
    """Start of a wrapped rollout from an expert solution ``(X [..., N+1, nx], V [..., N, nu])`` at ``x_0``.

    Returns ``(x_1, V~_1)``: the post-action state ``x_1 = f(x_0, K_delta x_0 + v_0)`` (nominal) and the expert
    solution shifted by one step, the safe candidate at ``x_1`` (the paper's protocol).
    """
    f = SafetyFilter(system, design)
    return np.array(X[..., 1, :]), f.shift(X, V, p)


class SafeController:
    """Deployable safe policy: ``reset(V_init)`` with a safe candidate, then ``u = ctrl(x, p)`` every period.

    ``propose(x, p) -> V [N, nu]`` is any proposal function (e.g. ``policy.decisions``); the controller keeps the
    candidate between calls and records the last :class:`FilterStep` in ``last``.
    """

    def __init__(self, filt: SafetyFilter, propose) -> None:
        if not isinstance(filt, SafetyFilter):
            raise SeqampcError(f"SafeController(filt, propose): filt must be a SafetyFilter, got "
                               f"{type(filt).__name__}; the filter comes first, then the proposal function, as in "
                               f"deploy.DeployedController")
        self.filter, self.propose = filt, propose
        self.candidate: np.ndarray | None = None
        self.last: FilterStep | None = None

    def reset(self, V_init) -> None:
        V_init = np.asarray(V_init, dtype=float)
        if V_init.shape != (self.filter.N, self.filter.system.nu):
            raise SeqampcError(f"the initial candidate must have shape ({self.filter.N}, "
                               f"{self.filter.system.nu}); got {V_init.shape}")
        self.candidate = V_init

    def __call__(self, x, p=None) -> np.ndarray:
        if self.candidate is None:
            raise SeqampcError("SafeController needs a safe initial candidate: call reset(V_init) first "
                               "(e.g. an expert solution at the initial state)")
        try:
            proposal = np.asarray(self.propose(x, p), dtype=float)
        except Exception:  # noqa: BLE001 -- a crashing policy is just an inadmissible proposal
            proposal = np.full_like(self.candidate, np.nan)
        if proposal.shape != self.candidate.shape:
            proposal = np.full_like(self.candidate, np.nan)
        st = self.filter.step(x, self.candidate, proposal, p)
        self.candidate, self.last = st.V_next, st
        return st.u
