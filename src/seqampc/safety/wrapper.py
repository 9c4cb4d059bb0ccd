"""Algorithm 1 of the paper (Hose et al.'s safety-augmented approximate MPC), batched.

Coordinates. Policies and candidates are *decision* sequences ``V [..., N, nu]`` of the tube controller: along a
nominal rollout from the current state ``x`` the applied inputs are ``u_k = K_delta x_k + v_k``. A candidate
shifted in these coordinates stays feasible under the bounded disturbance (that is what the tube tightening
``c s_k`` pays for); the same shift in applied inputs would not.

One step from state ``x`` with the stored safe candidate ``V~`` and the policy's proposal ``V^``:

1. check both with :func:`seqampc.expert.check_decisions` (nominal rollout; tightened stage constraints
   ``g + c s_k <= tol``; terminal set; cost ``V(x, .)``); NaN, inf or absurd proposals are simply inadmissible;
2. the proposal is *admissible* iff its stage (``State``) and terminal (``Term.``) checks pass; it is applied iff
   admissible and it passes the cost gate (``Cost``, below), or admissible while the candidate itself fails its
   check (only possible off-nominal; the anchor implementation does the same);
3. apply the first input ``u_0 = K_delta x + v_0`` of the chosen sequence; the next candidate is the chosen
   sequence shifted by one with the terminal controller appended, ``v_N = K_f(x_N) - K_delta x_N``.

Costs. The *cost of a sequence* at ``x`` is ``J(x, V) = sum_k l(x_k, u_k) + ||x_N - x_ref||_P^2`` along its
nominal (projected) rollout (:func:`seqampc.expert.check_decisions`' ``cost``; ``inf`` when not finite). The
*candidate's cost* is the cost of the stored candidate (the last chosen sequence shifted) at the new state ``x``;
the *applied cost* ``J_t`` of a step is the cost of the sequence it chose, and ``l_t = l(x_t, u_t)`` the stage cost
of the input it applied (``FilterStep.cost`` / ``FilterStep.stage_cost``).

Cost gates (``gate=``; the proposal's ``Cost`` check):

* ``"strict"`` (default; the paper's rule, used for its tables): ``J(x, V^) < J(x, V~)``;
* ``"leq"``: ``J(x, V^) <= J(x, V~)`` (what the anchor implementation does; accepts ties);
* ``"decrease"``: ``J(x_t, V^) <= J_{t-1} - gamma l_{t-1}`` with ``gamma in (0, 1]`` (``gamma=``), the last
  step's applied cost and stage cost passed as ``cost_bound`` (:meth:`SafetyFilter.cost_bound`); without a last
  step (NaN bound) it is ``leq``. An applied proposal thus decreases the applied cost by at least
  ``gamma l_{t-1}`` by construction, on every system and under disturbances. Whether the *whole* applied sequence
  decreases depends on the candidate (applied when the proposal fails): the shifted candidate costs
  ``J_{t-1} - l_{t-1} + [l(x_N, K_f(x_N)) + V_f(x_{N+1}) - V_f(x_N)]``, so it meets the bound on the nominal plant
  when the terminal cost decreases under ``K_f`` by at least the stage cost. That is the quadcopter's verified
  terminal condition (ellipsoid; up to the design's ``terminal_decrease_margin``). The vehicles' braking stop
  set holds the stopped state, so the bracket is ``l(x_N, u_hold) >= 0`` and the candidate does not meet the
  bound in general: there ``decrease`` is the rule "apply the proposal if it decreases the cost as promised,
  otherwise the candidate", and the promise is the per-proposal one (README "Safety wrapper").

The reasons a proposal was not applied are recorded per step (several may apply): ``state_fail``,
``terminal_fail``, ``cost_fail`` (the cost gate failed, ``inf`` cost included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.errors import SeqampcError
from seqampc.design.tube import TubeProblem
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions, shift_decisions
from seqampc.systems.base import System

__all__ = ["GATES", "FilterStep", "SafeController", "SafetyFilter", "initial_candidate"]

GATES = ("strict", "leq", "decrease")
"""The cost gates of :class:`SafetyFilter` (module docstring)."""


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
        cost: applied cost ``J_t``, the cost of the chosen sequence ``[...]`` (``inf`` when not finite).
        stage_cost: ``l(x, u)`` of the applied input ``[...]``.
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
    cost: np.ndarray
    stage_cost: np.ndarray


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
        gate: the cost gate, ``"strict"`` (default, the paper's ``<``), ``"leq"`` (``<=``) or ``"decrease"``
            (module docstring).
        gamma: the decrease fraction of the ``"decrease"`` gate, in ``(0, 1]``.
    """

    def __init__(self, system: System, design: RobustDesign, tol: float = CONSTRAINT_TOL, project: bool = True, *,
                 problem: TubeProblem | None = None, gate: str = "strict", gamma: float = 1.0) -> None:
        from seqampc.utils.identity import require_same

        check_gate(gate, gamma)
        self.gate, self.gamma = gate, float(gamma)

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

    def cost_bound(self, last: FilterStep | None) -> np.ndarray | None:
        """The ``"decrease"`` gate's bound ``J_{t-1} - gamma l_{t-1}`` after step ``last`` (None: no last step)."""
        if last is None:
            return None
        return np.asarray(last.cost - self.gamma * last.stage_cost, dtype=float)

    def step(self, x, V_candidate, V_proposal, p=None, cost_bound=None) -> FilterStep:
        """One step of Algorithm 1 from states ``x [..., nx]`` (see the module docstring).

        ``V_candidate``, ``V_proposal``: ``[..., N, nu]``; ``p``: ``[..., n_p]`` for systems with scenarios.
        ``cost_bound``: ``[...]``, the ``"decrease"`` gate's bound :meth:`cost_bound` of the last step (None or NaN
        where there is none: then the gate is ``"leq"``); ignored by the other gates.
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
        if self.gate == "strict":
            cheaper = cost_p < cost_c
        elif self.gate == "leq" or cost_bound is None:
            cheaper = cost_p <= cost_c
        else:
            b = np.broadcast_to(np.asarray(cost_bound, dtype=float), batch)
            cheaper = cost_p <= np.where(np.isnan(b), cost_c, b)
        accepted = admissible & (cheaper | ~cand_ok)
        pick = accepted[..., None, None]
        V = np.where(pick, both[1], both[0])
        X = np.where(pick, chk.X[1], chk.X[0])
        U = np.where(pick, chk.U[1], chk.U[0])
        u = U[..., 0, :]
        with np.errstate(all="ignore"):
            l0 = self.problem.stage_cost(self.problem.numpy, x, u, pb)
        return FilterStep(u=u, V_next=self.shift(X, V, pb), X=X, accepted=accepted,
                          state_fail=~prop_state, terminal_fail=~prop_term, cost_fail=~cheaper,
                          candidate_ok=cand_ok, proposal_cost=cost_p, candidate_cost=cost_c,
                          cost=np.where(accepted, cost_p, cost_c), stage_cost=np.asarray(l0, dtype=float))


def check_gate(gate, gamma) -> None:
    """One-line :class:`SeqampcError` unless ``gate`` is one of :data:`GATES` and ``gamma`` is in ``(0, 1]``."""
    if gate not in GATES:
        raise SeqampcError(f"gate must be one of {', '.join(GATES)} (the safety wrapper's cost gate); got {gate!r}")
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.floating, np.integer)) \
            or not 0.0 < float(gamma) <= 1.0:
        raise SeqampcError(f"gamma must be a number in (0, 1] (the decrease gate's fraction of the stage cost); "
                           f"got {gamma!r}")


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
        self.candidate, self.last = V_init, None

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
        st = self.filter.step(x, self.candidate, proposal, p, cost_bound=self.filter.cost_bound(self.last))
        self.candidate, self.last = st.V_next, st
        return st.u
