"""Time per control step of the deployed safe controller over a closed loop (issue #28), one state at a time.

The batched evaluation (:mod:`seqampc.evaluation.closed_loop`) advances every rollout at once, so its wall time
per step says nothing about one controller's latency. :func:`time_steps` reruns the first ``R`` wrapped rollouts
of an evaluation on the nominal plant the way a deployed controller runs them: per period, the policy's forward
pass for one state (eager PyTorch, one intra-op thread) and the compiled safe step
(:func:`seqampc.deploy.compile_filter`: repair -> check -> cost gate -> select, one C function). At every visited
state it also times, on the same state and candidate:

* ``check``: the compiled safe step without the repair (the paper's wrapper; with ``repair`` off it is the step);
* ``rti``: one real-time iteration of the same OCP, i.e. one repair iteration
  (:class:`~seqampc.safety.repair.Repairer`, the repair's settings with ``k = 1``) from the shifted candidate
  instead of the proposal;

and, from the same start states, the expert's own warm-started nominal closed loop (``ExpertResult.solve_time``
of every solve after the first, the NLP solve alone). All in one process, one after
the other, so the numbers compare on the same machine in the same run.

Every timed call is repeated ``repeats`` times on the same inputs (the compiled functions are pure; the
controller's episode advances once, with the first call's result): ``median`` / ``p99`` / ``max`` are over the
first calls, ``max_min`` the largest and ``median_min`` the median of the fastest repeat of each call -- the
compute time without the machine's scheduling noise (a busy 2-core machine preempts a process for milliseconds
now and then; the expert's warm solve is repeated on the same warm start likewise). Times in milliseconds.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["PIECES", "time_steps"]

PIECES = ("step", "policy", "safe_step", "check", "rti", "expert_warm")
"""The timed pieces: ``step`` = ``policy`` + ``safe_step`` (one control period of the deployed controller),
``safe_step`` the compiled repair + check + select, ``check`` the compiled step without repair, ``rti`` one
real-time iteration from the candidate, ``expert_warm`` the expert's warm solve."""


def _stats(first: list[float], best: list[float] | None = None) -> dict:
    a = np.asarray(first, dtype=float) * 1e3
    if a.size == 0:
        return {"n": 0}
    out = {"n": int(a.size), "median_ms": float(np.median(a)), "p99_ms": float(np.quantile(a, 0.99)),
           "max_ms": float(a.max())}
    if best is not None:
        b = np.asarray(best, dtype=float) * 1e3
        out["max_min_ms"], out["median_min_ms"] = float(b.max()), float(np.median(b))
    return out


def _timed(fn, repeats: int):
    """``(result of the first call, its time, the fastest of repeats)`` [s]."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    best = first
    for _ in range(repeats - 1):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def _deployed_loop(policy, tp, safe, check, rti, x0, V0, p, steps: int, repeats: int, first: dict, best: dict,
                   accepted: list) -> None:
    """One closed loop of the deployed controller from ``x0`` (candidate ``V0``; None: the first proposal) on the
    nominal plant, every piece timed at every step into ``first`` / ``best`` (``{piece: [s]}``)."""
    s = policy.system
    pz = np.zeros(0)
    x = np.array(x0, dtype=float)
    for t in range(steps):
        Vp, tf, bf = _timed(lambda x=x: policy.decisions(x[None], None if p is None else p[None])[0], repeats)
        if t == 0:
            safe.reset(Vp if V0 is None else V0)
            if check is not safe:
                check.reset(safe.candidate)
        cand, mem, up = safe.candidate.copy(), safe.memory.copy(), safe.u_prev
        # the step on the episode's state: the first call advances it, the repeats recompute it
        u, ts, bs = _timed(lambda: safe.apply(x, Vp, p), 1)
        for _ in range(repeats - 1):
            t0 = time.perf_counter()
            safe.raw(x, cand, Vp, p, mem, up)
            bs = min(bs, time.perf_counter() - t0)
        accepted.append(bool(safe.last.accepted))
        if check is not safe:
            _, tc, bc = _timed(lambda: check.raw(x, cand, Vp, p, mem, up), repeats)
        else:
            tc, bc = ts, bs
        rargs = [x, pz if p is None else p, cand] + ([np.full(s.nu, np.nan) if up is None else up]
                                                     if tp.has_rate else [])
        _, tr, br = _timed(lambda: rti.function(*rargs), repeats)
        for k, a, b in (("policy", tf, bf), ("safe_step", ts, bs), ("check", tc, bc), ("rti", tr, br),
                        ("step", tf + ts, bf + bs)):
            first[k].append(a)
            best[k].append(b)
        with np.errstate(all="ignore"):
            x = s.numpy.step(x[None], np.asarray(u, dtype=float)[None], (pz if p is None else p)[None])[0]
        if not np.all(np.isfinite(x)):
            return


def _expert_loop(mpc, x0, p, steps: int, repeats: int, first: list, best: list) -> None:
    """The expert's nominal closed loop from ``x0`` with warm starts (the first solve cold, not timed): each warm
    solve ``repeats`` times on the same warm start (``ExpertResult.solve_time``, the NLP solve alone), the first
    result applied."""
    x, warm = np.asarray(x0, dtype=float), None
    for t in range(steps):
        r = mpc.solve(x, p, warm_start=warm)
        if t > 0:
            times = [r.solve_time] + [mpc.solve(x, p, warm_start=warm).solve_time for _ in range(repeats - 1)]
            first.append(times[0])
            best.append(min(times))
        if not r.feasible:
            return
        warm = mpc.shift(r)
        x = r.X[1]  # the nominal plant under the expert's first input


def time_steps(policy, design, x1, V1, p, steps: int, *, tol: float, project: bool = True, problem=None,
               gate: str = "strict", gamma: float = 1.0, repair=None, expert=None, repeats: int = 3,
               codegen: bool = True) -> dict:
    """Time the deployed controller's control steps along ``R`` closed loops (module docstring).

    Args:
        policy: the trained :class:`seqampc.policies.Policy`.
        design: its robust design; ``problem`` the evaluation's :class:`~seqampc.design.tube.TubeProblem`
            (None: the design's own), ``tol``, ``project``, ``gate``, ``gamma`` the evaluation's wrapper settings.
        x1, V1: start states ``[R, nx]`` and safe first candidates ``[R, N, nu]`` (the wrapped closed loop's;
            a None candidate is the first proposal, as in the evaluation).
        p: scenarios ``[R, n_p]`` (None without scenario parameters).
        steps: periods per rollout.
        repair: :class:`~seqampc.safety.repair.RepairConfig` of the safe step (None or ``k = 0``: no repair;
            the RTI reference then uses one iteration at the repair's defaults).
        expert: a :class:`~seqampc.expert.RobustNMPC` for the warm-solve reference (None: not timed).
        repeats: calls per timed piece (>= 1; ``max_min`` is over their fastest).
        codegen: compile to C (False: the SX virtual machine, e.g. without a compiler).

    Returns ``{"rollouts", "steps", "repeats", "compiled", "accepted_pct", <piece>: {"n", "median_ms", "p99_ms",
    "max_ms", "max_min_ms", "median_min_ms"} for every piece of :data:`PIECES`, "threads": 1}``.
    """
    from seqampc.deploy import compile_filter
    from seqampc.design.tube import TubeProblem
    from seqampc.safety.repair import RepairConfig, Repairer
    from seqampc.utils.threads import limit_threads

    if not (isinstance(repeats, int) and repeats >= 1):
        raise SeqampcError(f"time_steps: repeats must be an integer >= 1; got {repeats!r}")
    s = policy.system
    tp = problem if problem is not None else TubeProblem.default(s, design)
    active = repair is not None and repair.active
    kw = {"tol": tol, "project": project, "problem": problem, "gate": gate, "gamma": gamma, "codegen": codegen}
    safe = compile_filter(s, design, repair=repair if active else None, **kw)
    check = compile_filter(s, design, **kw) if active else safe
    rti_cfg = dataclasses.replace(repair, iterations=1) if repair is not None else RepairConfig(iterations=1)
    rti = Repairer(tp, rti_cfg, tol, codegen=codegen)
    x1 = np.asarray(x1, dtype=float)
    R = x1.shape[0]
    first = {k: [] for k in PIECES}
    best = {k: [] for k in PIECES}
    accepted: list[bool] = []
    with limit_threads(1):
        for i in range(R):
            pi = None if p is None else np.asarray(p[i], dtype=float)
            V0 = None if V1 is None else np.asarray(V1[i], dtype=float)
            _deployed_loop(policy, tp, safe, check, rti, x1[i], V0, pi, steps, repeats, first, best, accepted)
            if expert is not None:
                _expert_loop(expert, x1[i], pi, steps, repeats, first["expert_warm"], best["expert_warm"])
    out = {"rollouts": R, "steps": steps, "repeats": repeats, "compiled": bool(safe.compiled and rti.compiled),
           "threads": 1, "accepted_pct": 100.0 * float(np.mean(accepted)) if accepted else float("nan")}
    for k in PIECES:
        out[k] = _stats(first[k], best[k])
    return out
