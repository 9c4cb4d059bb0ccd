"""Lock-step closed-loop simulation of many rollouts at once: naive policy, wrapped policy, expert.

All rollouts advance together (NumPy over the batch, one batched policy forward per step), so 1000 rollouts cost
about as many Python steps as one. The plant is the system's own discretised model, optionally with a bounded
input disturbance ``x+ = f(x, u + d, p)``, ``d ~ U([-eps, eps]^nu)`` drawn once per rollout and step from the
seed, so naive, wrapped and expert rollouts from the same start see the same disturbance sequence.

* **naive**: apply the first input ``u_0 = K_delta x + v_0`` of the proposal, no check, saturated at the
  actuator limits (the operating box's input bounds; ``saturate=False`` applies it as is). Without saturation
  almost every naive rollout "fails" at once because the expert's inputs sit on their bounds and a network's
  output overshoots them by a little; with it the naive safety rate measures what matters, the state
  constraints (obstacles, arena, speed, attitude).
* **wrapped**: Algorithm 1 from the initial safe candidate: the controller loop of
  :class:`seqampc.safety.SafeController` around :class:`seqampc.safety.SafetyFilter` (batched over the
  rollouts; the filter keeps the candidates and the cost gate's memory), fed the same proposals as the naive loop.
* Safety of a rollout: ``g(x_t, u_t, p) <= tol`` (the *original* state and input constraints) at every step and
  every state finite.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from seqampc.safety import SafeController, SafetyFilter
from seqampc.systems.base import System

__all__ = ["ClosedLoopResult", "constraint_max", "disturbance_sequence", "plant_step", "simulate"]

Propose = Callable[[np.ndarray, np.ndarray | None], np.ndarray]
"""``propose(x [B, nx], p [B, n_p] | None) -> V [B, N, nu]`` (decision sequences; NaN/inf allowed)."""


def plant_step(system: System, x: np.ndarray, u: np.ndarray, p) -> np.ndarray:
    """One period of the plant, no validation (NaN/inf propagate): ``x [B, nx]``, ``u [B, nu]`` -> ``[B, nx]``."""
    pp = np.zeros(x.shape[:-1] + (0,)) if p is None else p
    with np.errstate(all="ignore"):
        return system.numpy.step(x, u, pp)


def constraint_max(system: System, x: np.ndarray, u: np.ndarray, p) -> np.ndarray:
    """Largest original constraint value ``max_j g_j(x, u, p)`` ``[B]`` (``inf`` where not finite)."""
    pp = np.zeros(x.shape[:-1] + (0,)) if p is None else p
    with np.errstate(all="ignore"):
        g = system.numpy.constraints(x, u, pp)
    g = np.where(np.isnan(g), np.inf, g).max(axis=-1)
    finite = np.all(np.isfinite(x), axis=-1) & np.all(np.isfinite(u), axis=-1)
    return np.where(finite, g, np.inf)


def disturbance_sequence(system: System, B: int, steps: int, eps: float, seed: int) -> np.ndarray:
    """``D [steps, B, nu]`` uniform in ``[-eps, eps]`` (zeros for ``eps = 0``)."""
    if eps <= 0:
        return np.zeros((steps, B, system.nu))
    return np.random.default_rng(seed).uniform(-eps, eps, size=(steps, B, system.nu))


@dataclass
class ClosedLoopResult:
    """Trajectories and per-step flags of a batch of ``B`` rollouts over ``T`` steps.

    ``X [B, T+1, nx]``, ``U [B, T, nu]``, ``g_max [B, T]`` (largest original constraint value per step). Wrapped
    rollouts also carry ``accepted``, ``state_fail``, ``terminal_fail``, ``cost_fail``, ``candidate_ok``
    (each ``[B, T]``).
    """

    X: np.ndarray
    U: np.ndarray
    g_max: np.ndarray
    tol: float
    flags: dict = field(default_factory=dict)

    @property
    def safe(self) -> np.ndarray:
        """Rollouts that satisfied every constraint at every step ``[B]``."""
        return np.all(self.g_max <= self.tol, axis=1) & np.all(np.isfinite(self.X), axis=(1, 2))

    @property
    def first_violation(self) -> np.ndarray:
        """Index of the first violating step, ``-1`` if none ``[B]``."""
        bad = ~(self.g_max <= self.tol)
        return np.where(bad.any(axis=1), bad.argmax(axis=1), -1)

    def stage_cost(self, system: System, p) -> np.ndarray:
        """Closed-loop cost ``sum_t l(x_t, u_t)`` ``[B]`` (``inf`` where not finite)."""
        xr, ur = system.reference(p if system.n_p else None)
        xr = np.broadcast_to(xr, (self.X.shape[0], system.nx))
        ur = np.broadcast_to(ur, (self.X.shape[0], system.nu))
        with np.errstate(all="ignore"):
            dx = self.X[:, :-1] - xr[:, None]
            du = self.U - ur[:, None]
            J = np.einsum("btI,IJ,btJ->b", dx, system.Q, dx) + np.einsum("btI,IJ,btJ->b", du, system.R, du)
        return np.where(np.isfinite(J), J, np.inf)


def simulate(filt: SafetyFilter, propose: Propose, x_init: np.ndarray, V_init: np.ndarray, p, steps: int, *,
             disturbance: np.ndarray | None = None, naive: bool = True, wrapped: bool = True,
             saturate: bool = True, on_step: Callable[[int], None] | None = None) -> dict[str, ClosedLoopResult]:
    """Simulate ``B`` rollouts in lock-step for ``steps`` periods.

    Args:
        filt: the safety filter (system + design); the wrapped loop runs its episode (``filt.reset(V_init)``
            first, so its state afterwards is the last step's).
        propose: batched proposal function (see :data:`Propose`).
        x_init: initial states ``[B, nx]``; ``V_init``: safe initial candidates ``[B, N, nu]`` (wrapped only;
            None: the first candidate is the policy's own first proposal, the anchor implementation's vehicle
            protocol -- step 0 then compares the proposal with itself, and applies it either way).
        p: scenarios ``[B, n_p]`` (``None`` without scenario parameters).
        disturbance: ``D [steps, B, nu]`` added to the applied inputs in the plant (``None``: nominal plant).
        naive, wrapped: which closed loops to run.
        saturate: clip the naive policy's input to the actuator limits.
        on_step: called with the step index after each step (e.g. to advance a progress bar).

    Returns ``{"naive": ClosedLoopResult, "wrapped": ClosedLoopResult}`` (those requested).
    """
    s = filt.system
    x_init = np.asarray(x_init, dtype=float)
    B = x_init.shape[0]
    pb = None if not s.n_p else np.broadcast_to(np.asarray(p, dtype=float), (B, s.n_p))
    D = np.zeros((steps, B, s.nu)) if disturbance is None else disturbance
    tp = filt.problem  # the naive policy applies the proposal's first input u_0 = K_delta x + v_0
    _, _, u_lo, u_hi = s.operating_box()
    modes = [m for m, on in (("naive", naive), ("wrapped", wrapped)) if on]
    X = {m: np.empty((B, steps + 1, s.nx)) for m in modes}
    U = {m: np.empty((B, steps, s.nu)) for m in modes}
    G = {m: np.empty((B, steps)) for m in modes}
    for m in modes:
        X[m][:, 0] = x_init
    flags = {k: np.zeros((B, steps), dtype=bool) for k in
             ("accepted", "state_fail", "terminal_fail", "cost_fail", "candidate_ok")} if wrapped else {}
    # the controller loop of Algorithm 1 (safety.SafeController); its proposal is shared with the naive loop
    ctrl = SafeController(filt, propose, contain_errors=False)
    if wrapped:
        ctrl.reset(V_init)  # None: the first candidate is the first proposal
    for t in range(steps):
        xs = np.concatenate([X[m][:, t] for m in modes])
        ps = None if pb is None else np.concatenate([pb] * len(modes))
        with np.errstate(all="ignore"):
            Vp_all = ctrl.proposal(xs, ps)
        for i, m in enumerate(modes):
            x = X[m][:, t]
            Vp = Vp_all[i * B:(i + 1) * B]
            if m == "naive":
                with np.errstate(all="ignore"):
                    u = tp.applied_input(tp.numpy, x, Vp[:, 0])
                    if saturate:
                        u = np.clip(u, u_lo, u_hi)  # NaN stays NaN
            else:
                st = ctrl.step(x, Vp, pb)
                u = st.u
                flags["accepted"][:, t] = st.accepted
                flags["state_fail"][:, t] = st.state_fail
                flags["terminal_fail"][:, t] = st.terminal_fail
                flags["cost_fail"][:, t] = st.cost_fail
                flags["candidate_ok"][:, t] = st.candidate_ok
            U[m][:, t] = u
            G[m][:, t] = constraint_max(s, x, u, pb)
            X[m][:, t + 1] = plant_step(s, x, u + D[t], pb)
        if on_step:
            on_step(t)
    out = {}
    for m in modes:
        out[m] = ClosedLoopResult(X=X[m], U=U[m], g_max=G[m], tol=filt.tol, flags=flags if m == "wrapped" else {})
    return out


class ExpertProposer:
    """The robust NMPC as a batched proposal function (one warm-started solve per rollout and step).

    A failed or unverified solve proposes NaN, so the safety filter keeps the candidate: the expert's closed
    loop then has the same safety semantics as the wrapped policy's.
    """

    def __init__(self, mpc, on_solve: Callable[[], None] | None = None) -> None:
        self.mpc, self.on_solve = mpc, on_solve
        self._warm: dict[int, object] = {}

    def __call__(self, x: np.ndarray, p) -> np.ndarray:
        s = self.mpc.system
        out = np.full((x.shape[0], s.N, s.nu), np.nan)
        for i in range(x.shape[0]):
            warm = self._warm.get(i)
            r = self.mpc.solve(x[i], None if p is None else p[i], warm_start=warm)
            if r.feasible:
                out[i] = r.V
                self._warm[i] = self.mpc.shift(r)
            else:
                self._warm.pop(i, None)
            if self.on_solve:
                self.on_solve()
        return out
