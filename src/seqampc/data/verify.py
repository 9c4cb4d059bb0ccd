"""Independent re-verification of stored expert samples (batched NumPy; never calls the solver).

A sample ``(x0 [nx], p [n_p], X [N+1, nx], U [N, nu], V [N, nu], cost)`` passes iff

* everything is finite and ``X[0] == x0``;
* ``X`` is the nominal rollout of ``U`` from ``x0``: ``X[k+1] = f(X[k], U[k], p)`` (relative 1e-9);
* ``U == K_delta X[:-1] + V`` (relative 1e-9);
* the tightened constraints hold at every stage and ``X[N]`` is in the tightened terminal set
  (:func:`seqampc.expert.check_sequences`, tolerance ``CONSTRAINT_TOL``), of the problem the expert solved: the
  design's own, or with the expert's ``stage_margin``/``terminal_eta`` (recorded in the dataset identity) the
  tighter one (:func:`expert_problem`), so a margin dataset's samples all keep that slack;
* the stored cost equals the recomputed ``sum_k l(X_k, U_k) + V_f(X_N)`` (relative 1e-9).
"""

from __future__ import annotations

import numpy as np

from seqampc.design.robust import RobustDesign
from seqampc.design.tube import ProblemConfig, TubeProblem
from seqampc.expert.feasibility import check_sequences
from seqampc.systems.base import System

__all__ = ["REL_TOL", "expert_problem", "verify_samples"]

REL_TOL = 1e-9
"""Relative tolerance of the equality checks (rollout, ``U = K X + V``, cost)."""


def _close(a: np.ndarray, b: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        ok = np.abs(a - b) <= REL_TOL * (1.0 + np.abs(b))
    return np.all(ok, axis=axes)


def expert_problem(system: System, design: RobustDesign, expert: dict | None):
    """The :class:`~seqampc.design.tube.TubeProblem` the expert of a dataset identity's ``expert`` dict solved
    (its problem fields, :meth:`seqampc.design.tube.ProblemConfig.from_identity`; the design's own when the dict
    has none)."""
    return ProblemConfig.from_identity(expert).problem(system, design)


def verify_samples(system: System, design: RobustDesign, x0, p, X, U, V, cost, *, problem=None) -> np.ndarray:
    """Per-sample pass/fail ``[n]`` (bool) for batched arrays ``x0 [n, nx]``, ``p [n, n_p]``, ``X [n, N+1, nx]``,
    ``U [n, N, nu]``, ``V [n, N, nu]``, ``cost [n]``; constraints checked against ``problem`` (a
    :class:`~seqampc.design.tube.TubeProblem`, default the design's own; see :func:`expert_problem`)."""
    x0, p, X, U, V, cost = (np.asarray(a, dtype=float) for a in (x0, p, X, U, V, cost))
    n = x0.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    finite = (np.all(np.isfinite(x0), axis=1) & np.all(np.isfinite(p.reshape(n, -1)), axis=1)
              & np.all(np.isfinite(X), axis=(1, 2)) & np.all(np.isfinite(U), axis=(1, 2))
              & np.all(np.isfinite(V), axis=(1, 2)) & np.isfinite(cost))
    # check on sanitised copies so that one bad row cannot poison the batch
    safe = finite[:, None]
    x0s = np.where(safe, x0, 0.0)
    Us = np.where(safe[..., None], U, 0.0)
    ps = np.where(safe, p, system.default_params()) if system.n_p else None
    chk = check_sequences(system, design, x0s, Us, ps, problem=problem)
    tp = problem if problem is not None else TubeProblem.default(system, design)
    ok = finite & chk.feasible
    ok &= np.all(X[:, 0, :] == x0, axis=1)
    ok &= _close(X, chk.X, (1, 2))
    with np.errstate(all="ignore"):
        ok &= _close(U, tp.applied_input(tp.numpy, X[:, :-1, :], V), (1, 2))
    ok &= _close(cost, chk.cost, ())
    return ok
