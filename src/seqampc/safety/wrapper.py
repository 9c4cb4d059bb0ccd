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

Cost gates (``gate=``; the proposal's ``Cost`` check) are the :class:`~seqampc.safety.gates.Gate` objects of
:mod:`seqampc.safety.gates`, each written once for this NumPy filter and the compiled one:

* ``"strict"`` (default; the paper's rule, used for its tables): ``J(x, V^) < J(x, V~)``;
* ``"leq"``: ``J(x, V^) <= J(x, V~)`` (what the anchor implementation does; accepts ties);
* ``"decrease"``: ``J(x_t, V^) <= J_{t-1} - gamma l_{t-1}`` with ``gamma in (0, 1]`` (``gamma=``), the last
  step's applied cost and stage cost, which the filter keeps as the gate's *memory*; without a last step (the
  first step after :meth:`SafetyFilter.reset`) it is ``leq``. An applied proposal thus decreases the applied cost
  by at least ``gamma l_{t-1}`` by construction, on every system and under disturbances. Whether the *whole*
  applied sequence decreases depends on the candidate (applied when the proposal fails): the shifted candidate
  costs ``J_{t-1} - l_{t-1} + [l(x_N, K_f(x_N)) + V_f(x_{N+1}) - V_f(x_N)]``, so it meets the bound on the
  nominal plant when the terminal cost decreases under ``K_f`` by at least the stage cost. That is the
  quadcopter's verified terminal condition (ellipsoid; up to the design's ``terminal_decrease_margin``). The
  vehicles' braking stop set holds the stopped state, so the bracket is ``l(x_N, u_hold) >= 0`` and the candidate
  does not meet the bound in general: there ``decrease`` is the rule "apply the proposal if it decreases the cost
  as promised, otherwise the candidate", and the promise is the per-proposal one (README "Safety wrapper").

State. A filter runs one episode at a time and keeps its state: the safe candidate and the gate's memory
(:meth:`SafetyFilter.reset` starts an episode, :meth:`SafetyFilter.step` ``(x, proposal)`` advances it).
:class:`SafeController` is the controller loop around a filter and a proposal function; the evaluation's
lock-step closed loop (:func:`seqampc.evaluation.simulate`) and the deployed controller
(:class:`seqampc.deploy.DeployedController`) run the same loop.

The reasons a proposal was not applied are recorded per step (several may apply): ``state_fail``,
``terminal_fail``, ``cost_fail`` (the cost gate failed, ``inf`` cost included).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.errors import SeqampcError
from seqampc.design.tube import TubeProblem
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions, shift_decisions
from seqampc.safety.gates import GATES, NUMPY_OPS, Gate, check_gate, make_gate
from seqampc.safety.repair import RepairConfig, Repairer
from seqampc.systems.base import System

__all__ = ["GATES", "FilterStep", "SafeController", "SafetyFilter", "check_gate", "initial_candidate"]


@dataclass
class FilterStep:
    """Result of one step of Algorithm 1 (:meth:`SafetyFilter.step`), batched over ``[B]`` (``B`` may be ``()`` for
    a single system).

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
        memory: the cost gate's memory after this step, the next step's ``[..., m]``
            (``m = Gate.memory_size``: 0 for ``strict`` / ``leq``; ``decrease``: the bound ``J_t - gamma l_t``).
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
    memory: np.ndarray


class SafetyFilter:
    """Algorithm 1 for ``system`` with its robust ``design`` (NumPy, batched), keeping its episode's state.

    ``reset(V_init)`` starts an episode with safe candidates ``[..., N, nu]``; then ``step(x, proposal, p)``
    once per period returns the :class:`FilterStep` and keeps the next candidate and the cost gate's memory
    (:attr:`candidate`, :attr:`memory`, :attr:`last`). :meth:`select` is the same step on an explicit state.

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
        gate: the cost gate's name, one of :data:`seqampc.safety.gates.GATES`: ``"strict"`` (default, the
            paper's ``<``), ``"leq"`` (``<=``) or ``"decrease"`` (module docstring).
        gamma: the decrease fraction of the ``"decrease"`` gate, in ``(0, 1]``.
        repair: repair each proposal before its check (:class:`seqampc.safety.repair.RepairConfig`: ``k``
            Gauss-Newton iterations on the problem from the proposal; None or ``iterations = 0``: off). The check
            and the gate decide on the repaired proposal, so what may be applied is unchanged.
        repair_codegen: compile the repair to C (cached; the CasADi virtual machine without a compiler).
    """

    def __init__(self, system: System, design: RobustDesign, tol: float = CONSTRAINT_TOL, project: bool = True, *,
                 problem: TubeProblem | None = None, gate: str = "strict", gamma: float = 1.0,
                 repair: RepairConfig | None = None, repair_codegen: bool = True) -> None:
        from seqampc.utils.identity import require_same

        self.cost_gate: Gate = make_gate(gate, gamma)
        """The cost gate (:class:`seqampc.safety.gates.Gate`)."""
        self.gate, self.gamma = gate, float(gamma)

        require_same("robust design", {"system": system.name, "system_hash": system.config_hash()},
                     {"system": design.system, "system_hash": design.system_hash}, "the design",
                     "compute the design of this system config")
        self.system, self.design, self.tol, self.project = system, design, tol, project
        self.problem = problem if problem is not None else TubeProblem.default(system, design)
        """The robust OCP checked and shifted (:class:`seqampc.design.tube.TubeProblem`; default: the design's)."""
        self.N = system.N
        self.repairer: Repairer | None = None
        """The repair step (:class:`seqampc.safety.repair.Repairer`; None: off)."""
        if repair is not None and repair.active:
            self.repairer = Repairer(self.problem, repair, tol, codegen=repair_codegen)
        self.candidate: np.ndarray | None = None
        """The safe candidate ``[..., N, nu]`` of the next step (None before the first step of an episode that
        starts from the first proposal)."""
        self.memory: np.ndarray | None = None
        """The cost gate's memory ``[..., m]`` for the next step (None: the gate's initial memory)."""
        self.last: FilterStep | None = None
        """The episode's last step (None before its first)."""
        self.u_prev: np.ndarray | None = None
        """The previously applied inputs ``[..., nu]`` the next step's input-rate rows see (None: none; only a
        problem with rate rows, :attr:`TubeProblem.has_rate`, keeps them)."""
        self._episode = False

    def __repr__(self) -> str:
        return f"SafetyFilter({self.system.name}, {self.cost_gate!r})"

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

    # ---- the episode: reset, then step -------------------------------------------------------------------
    def reset(self, V_init, u_prev=None) -> None:
        """Start an episode from the safe candidates ``V_init [..., N, nu]`` (e.g. :func:`initial_candidate`);
        the cost gate's memory starts empty (no last step). ``u_prev [..., nu]``: the inputs applied before the
        episode, for the rate rows' stage 0 (None: none, no rate row at stage 0).

        ``V_init=None`` starts from the first proposal instead: the first step compares the proposal with itself
        and applies it (the anchor implementation's vehicle protocol; no safe candidate backs that step).
        """
        if V_init is not None:
            V_init = np.array(V_init, dtype=float)
            if V_init.shape[-2:] != (self.N, self.system.nu):
                raise SeqampcError(f"the initial candidate must have shape (..., {self.N}, {self.system.nu}); got "
                                   f"{V_init.shape}")
        self.candidate, self.memory, self.last, self._episode = V_init, None, None, True
        self.u_prev = None if u_prev is None else np.array(u_prev, dtype=float)

    def step(self, x, proposal, p=None) -> FilterStep:
        """One step of Algorithm 1 from states ``x [..., nx]`` with the policy's ``proposal [..., N, nu]`` (NaN or
        inf entries are inadmissible) and ``p [..., n_p]`` for systems with scenarios. Uses and advances the
        episode's candidate, gate memory and (rate rows) previous input; returns the step (also :attr:`last`)."""
        if not self._episode:
            raise SeqampcError("SafetyFilter.step needs a safe initial candidate: call reset(V_init) first (e.g. "
                               "safety.initial_candidate of an expert solution)")
        Vc = self.candidate if self.candidate is not None else np.array(proposal, dtype=float)
        st = self.select(x, Vc, proposal, p, self.memory, self.u_prev)
        self.candidate, self.memory, self.last = st.V_next, st.memory, st
        if self.problem.has_rate:
            self.u_prev = st.u
        return st

    def apply(self, x, proposal, p=None) -> np.ndarray:
        """:meth:`step`, returning only the applied input ``u [..., nu]`` (the controller loop's call; the
        compiled filter builds its :class:`FilterStep` only when :attr:`last` is read)."""
        return self.step(x, proposal, p).u

    # ---- the step on an explicit state (low level) --------------------------------------------------------
    def select(self, x, V_candidate, V_proposal, p=None, memory=None, u_prev=None) -> FilterStep:
        """One step of Algorithm 1 on an explicit state, without touching the episode's (module docstring).

        Low level, for callers that hold the state themselves (tests comparing back-ends on arbitrary
        candidates and bounds, timing the check alone); a closed loop uses :meth:`reset` / :meth:`step`.
        ``V_candidate``, ``V_proposal``: ``[..., N, nu]``; ``p``: ``[..., n_p]`` for systems with scenarios;
        ``memory``: the gate's memory ``[..., m]`` (:attr:`FilterStep.memory` of the last step; None: the initial
        memory, as at the first step of an episode); ``u_prev``: the previously applied inputs ``[..., nu]`` of a
        problem with input-rate rows (None or NaN: none, no rate row at stage 0).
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
        mem = self._memory(memory, batch)
        # one rollout for both sequences (halves the Python overhead of the batched check); the candidate is
        # admissible already, so projecting it changes nothing beyond the tolerance
        both = np.stack([np.broadcast_to(Vc, batch + Vc.shape[-2:]), np.broadcast_to(Vp, batch + Vp.shape[-2:])])
        if u_prev is not None:
            u_prev = np.asarray(u_prev, dtype=float)
            if u_prev.shape[-1:] != (s.nu,):
                raise SeqampcError(f"u_prev must have shape (..., {s.nu}) (the previously applied inputs); got "
                                   f"{u_prev.shape}")
        if self.repairer is not None:  # the proposal the check sees: repaired (a NaN/inf one stays as it is)
            both[1] = self.repairer(x, both[1], pb, u_prev)
        chk = check_decisions(s, self.design, x[None], both, None if pb is None else pb[None], tol=self.tol,
                              project=self.project, problem=self.problem, u_prev=u_prev)
        if self.project:  # the decisions actually applied: U - K_delta X along the (clipped) rollout
            both = self.problem.decision(self.problem.numpy, chk.X[..., :-1, :], chk.U)
        # a proposal with any NaN/inf entry is inadmissible as such (not repaired by the projection)
        finite = np.all(np.isfinite(Vp), axis=(-1, -2))
        cand_ok = chk.feasible[0]
        prop_state, prop_term = chk.state_ok[1] & finite, chk.terminal_ok[1] & finite
        cost_c, cost_p = chk.cost[0], chk.cost[1]
        admissible = prop_state & prop_term
        cheaper = np.broadcast_to(self.cost_gate.accept(NUMPY_OPS, cost_p, cost_c, mem), batch)
        accepted = admissible & (cheaper | ~cand_ok)
        pick = accepted[..., None, None]
        V = np.where(pick, both[1], both[0])
        X = np.where(pick, chk.X[1], chk.X[0])
        U = np.where(pick, chk.U[1], chk.U[0])
        u = U[..., 0, :]
        with np.errstate(all="ignore"):
            l0 = np.asarray(self.problem.stage_cost(self.problem.numpy, x, u, pb), dtype=float)
        cost = np.where(accepted, cost_p, cost_c)
        with np.errstate(all="ignore"):
            nxt = self.cost_gate.update(NUMPY_OPS, mem, cost, l0)
        memory_next = np.stack([np.broadcast_to(np.asarray(v, dtype=float), batch) for v in nxt], axis=-1) \
            if nxt else np.zeros(batch + (0,))
        return FilterStep(u=u, V_next=self.shift(X, V, pb), X=X, accepted=accepted,
                          state_fail=~prop_state, terminal_fail=~prop_term, cost_fail=~cheaper,
                          candidate_ok=cand_ok, proposal_cost=cost_p, candidate_cost=cost_c,
                          cost=cost, stage_cost=l0, memory=memory_next)

    def _memory(self, memory, batch) -> tuple:
        """The gate's memory as a tuple of ``m`` arrays ``[batch]`` (None: the initial memory)."""
        m = self.cost_gate.memory_size
        if memory is None:
            return tuple(np.full(batch, v) for v in self.cost_gate.initial_memory())
        memory = np.asarray(memory, dtype=float)
        if memory.shape[-1:] != (m,):
            raise SeqampcError(f"the {self.gate} gate's memory must have shape (..., {m}); got {memory.shape}")
        memory = np.broadcast_to(memory, batch + (m,))
        return tuple(memory[..., i] for i in range(m))


def initial_candidate(system: System, design: RobustDesign, X: np.ndarray, V: np.ndarray, p=None):
    """Start of a wrapped rollout from an expert solution ``(X [..., N+1, nx], V [..., N, nu])`` at ``x_0``.

    Returns ``(x_1, V~_1)``: the post-action state ``x_1 = f(x_0, K_delta x_0 + v_0)`` (nominal) and the expert
    solution shifted by one step, the safe candidate at ``x_1`` (the paper's protocol).
    """
    f = SafetyFilter(system, design)
    return np.array(X[..., 1, :]), f.shift(X, V, p)


Propose = Callable[[np.ndarray, "np.ndarray | None"], np.ndarray]
"""``propose(x [..., nx], p [..., n_p] | None) -> V [..., N, nu]``: a policy's decision sequences."""


class SafeController:
    """The controller loop of Algorithm 1: ``reset(V_init)`` with a safe candidate, then ``u = ctrl(x, p)`` every
    period (one system, or a batch ``[B]`` with the batched :class:`SafetyFilter`).

    Each call asks ``propose(x, p) -> V [..., N, nu]`` (any proposal function, e.g. ``policy.decisions``) through
    :meth:`proposal` and hands it to the filter's ``step``, which keeps the candidate and the cost gate's memory.
    The same loop serves the deployed controller (:class:`seqampc.deploy.DeployedController`: this class with a
    compiled filter) and the evaluation's lock-step closed loop (:func:`seqampc.evaluation.simulate`, which
    shares one policy forward between its naive and wrapped rollouts and so calls :meth:`proposal` and
    :meth:`step` itself).

    Args:
        filt: the safety filter (a :class:`SafetyFilter`).
        propose: the proposal function.
        contain_errors: a proposal function that raises or returns the wrong shape proposes NaN, an inadmissible
            proposal (deployment: the candidate is applied). False re-raises (evaluation: a broken policy fails
            loudly instead of counting as rejected).
    """

    _filter_types: tuple = (SafetyFilter,)
    _filter_hint = "a SafetyFilter"

    def __init__(self, filt, propose: Propose, *, contain_errors: bool = True) -> None:
        if not isinstance(filt, self._filter_types):
            raise SeqampcError(f"{type(self).__name__}(filt, propose): filt must be {self._filter_hint}, got "
                               f"{type(filt).__name__}; the filter comes first, then the proposal function (the same "
                               f"order in SafeController and deploy.DeployedController)")
        self.filter, self.propose, self.contain_errors = filt, propose, contain_errors
        s = filt.system
        self.N, self.nu, self.nx = filt.N, s.nu, s.nx

    @property
    def candidate(self) -> np.ndarray | None:
        """The filter's safe candidate for the next call ``[..., N, nu]``."""
        return self.filter.candidate

    @candidate.setter
    def candidate(self, V) -> None:  # for timing one step at a stored state (benchmarks/online_step.py)
        self.filter.candidate = V

    @property
    def last(self) -> FilterStep | None:
        """The last step as a :class:`FilterStep` (None before the first call)."""
        return self.filter.last

    @property
    def accepted(self):
        """Whether the last call applied the proposal: a bool for one system, ``[B]`` for a batch (None before
        the first call)."""
        last = self.filter.last
        if last is None:
            return None
        return bool(last.accepted) if np.ndim(last.accepted) == 0 else last.accepted

    def reset(self, V_init, u_prev=None) -> None:
        """Start an episode from the safe candidate ``V_init [..., N, nu]`` (the filter's ``reset``; ``u_prev``:
        the input applied before the episode, for a problem with input-rate rows)."""
        self.filter.reset(V_init, u_prev)

    def proposal(self, x: np.ndarray, p=None) -> np.ndarray:
        """``propose(x, p)`` made safe to hand to the filter ``[..., N, nu]``: non-finite entries of ``x`` reach the
        policy as 0 and their rows propose NaN; with ``contain_errors`` a raising proposal function or one of the
        wrong shape proposes NaN (otherwise that is an error)."""
        shape = x.shape[:-1] + (self.N, self.nu)
        finite = np.isfinite(x)
        all_finite = bool(finite.all())  # the usual case: x reaches the policy as it is
        try:
            V = np.asarray(self.propose(x if all_finite else np.where(finite, x, 0.0), p), dtype=float)
        except Exception:  # noqa: BLE001 -- a crashing policy is just an inadmissible proposal
            if not self.contain_errors:
                raise
            return np.full(shape, np.nan)
        if V.shape != shape:
            if not self.contain_errors:
                raise SeqampcError(f"the proposal function returned shape {V.shape}; expected {shape} (decision "
                                   f"sequences V for states x of shape {x.shape})")
            return np.full(shape, np.nan)
        return V if all_finite else np.where(np.all(finite, axis=-1)[..., None, None], V, np.nan)

    def step(self, x: np.ndarray, proposal: np.ndarray, p=None) -> FilterStep:
        """The filter's step on a proposal already computed (:meth:`proposal`); returns the :class:`FilterStep`."""
        return self.filter.step(x, proposal, p)

    def __call__(self, x, p=None) -> np.ndarray:
        """The input to apply at state ``x [..., nx]`` (scenario ``p`` for systems with scenarios); before
        :meth:`reset` the filter's step refuses in one line."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.nx,):
            raise SeqampcError(f"x must have shape (..., {self.nx}); got {x.shape}")
        return self.filter.apply(x, self.proposal(x, p), p)
