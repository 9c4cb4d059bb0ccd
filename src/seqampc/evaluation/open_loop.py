"""Open-loop feasibility of a policy's proposals (the paper's Table 1 protocol)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from seqampc.evaluation.stats import put_pct
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions

__all__ = ["open_loop"]


def open_loop(system, design, propose: Callable, x0: np.ndarray, p, batch: int = 2048, project: bool = True, *,
              problem=None, tol: float = CONSTRAINT_TOL) -> dict:
    """Feasibility of ``propose`` at the test states ``x0 [M, nx]`` (scenarios ``p [M, n_p]``) and at their
    successors.

    * at the test state: ``V^ = propose(x0)`` is admissible (:func:`seqampc.expert.check_decisions`);
    * at the successor: ``x1 = f(x0, K_delta x0 + v^_0)`` (applying the proposal's first input on the nominal
      model), then ``propose(x1)`` admissible at ``x1`` (a non-finite ``x1`` counts as infeasible) -- the
      paper's protocol for Table 1.

    ``project``: judge the proposal after clipping its inputs to the tightened input box, as the safety wrapper
    does (:class:`seqampc.safety.SafetyFilter`). ``problem``, ``tol``: the check's
    :class:`~seqampc.design.tube.TubeProblem` (default the design's) and tolerance, as the wrapper's.

    Returns ``{"n", "feasible_pct", "successor_feasible_pct", "state_fail_pct", "terminal_fail_pct"}`` with
    ``_ci95`` twins (Wilson, percent) and the per-point masks under ``"_masks"``.
    """
    M = x0.shape[0]
    feas, sfail, tfail, succ = (np.zeros(M, dtype=bool) for _ in range(4))
    for a in range(0, M, batch):
        b = min(M, a + batch)
        pp = None if p is None else p[a:b]
        V = propose(x0[a:b], pp)
        chk = check_decisions(system, design, x0[a:b], V, pp, tol, project, problem=problem)
        feas[a:b], sfail[a:b], tfail[a:b] = chk.feasible, ~chk.state_ok, ~chk.terminal_ok
        x1 = chk.X[:, 1]
        finite = np.all(np.isfinite(x1), axis=-1)
        x1s = np.where(finite[:, None], x1, x0[a:b])
        chk1 = check_decisions(system, design, x1s, propose(x1s, pp), pp, tol, project, problem=problem)
        succ[a:b] = finite & chk1.feasible
    out: dict = {"n": int(M)}
    put_pct(out, "feasible_pct", feas)
    put_pct(out, "successor_feasible_pct", succ)
    put_pct(out, "state_fail_pct", sfail)
    put_pct(out, "terminal_fail_pct", tfail)
    out["_masks"] = {"feasible": feas, "successor_feasible": succ}
    return out
