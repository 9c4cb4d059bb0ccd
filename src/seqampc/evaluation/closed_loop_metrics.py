"""The closed-loop block of ``metrics.json`` (``closed_loop`` / ``closed_loop_disturbed``; keys: the module
docstring of :mod:`seqampc.evaluation.evaluate`) from one plant's naive, wrapped and expert rollouts, the example
rollouts kept for the figures, and the one-line summary ``seqampc evaluate`` prints per plant."""

from __future__ import annotations

import math

import numpy as np

from seqampc.evaluation.stats import mean_ci, pct, put_pct

__all__ = ["closed_loop_block", "examples", "summary_line", "violations_by_constraint"]


def closed_loop_block(s, res: dict, expert: dict | None, p, cfg_tol: float, steps: int, eps: float,
                       label: str) -> dict:
    wr, nv = res["wrapped"], res["naive"]
    B = wr.X.shape[0]
    out: dict = {"plant": label, "disturbance": float(eps), "n": int(B), "steps": int(steps),
                 "duration_s": float(steps * s.Ts)}
    reached_w = wr.safe & (s.target_error(wr.X[:, -1], p) <= cfg_tol)
    with np.errstate(all="ignore"):
        reached_n = nv.safe & (s.target_error(nv.X[:, -1], p) <= cfg_tol)
    acc = wr.flags["accepted"]
    interv = ~acc
    put_pct(out, "naive_safe_pct", nv.safe)
    put_pct(out, "wrapped_safe_pct", wr.safe)
    put_pct(out, "intervention_rollouts_pct", interv.any(axis=1))
    put_pct(out, "intervention_steps_pct", interv)
    out["n_steps"] = int(interv.size)
    put_pct(out, "target_reached_pct", reached_w)
    put_pct(out, "naive_target_reached_pct", reached_n)
    put_pct(out, "candidate_ok_steps_pct", wr.flags["candidate_ok"])
    # why the safe candidate was applied: a proposal failing a safety check (State or Term.) or one that passed
    # every safety check and only lost the cost test (the gate's choice, not the network's unsafety)
    unsafe = interv & (wr.flags["state_fail"] | wr.flags["terminal_fail"])
    put_pct(out, "safety_intervention_steps_pct", unsafe)
    put_pct(out, "cost_only_intervention_steps_pct", interv & ~unsafe)
    put_pct(out, "safety_intervention_rollouts_pct", unsafe.any(axis=1))
    put_pct(out, "cost_only_intervention_rollouts_pct", interv.any(axis=1) & ~unsafe.any(axis=1))
    out["_outcomes"] = {"naive_safe": nv.safe, "wrapped_safe": wr.safe, "intervention_rollouts": interv.any(axis=1),
                        "intervention_steps": interv.mean(axis=1), "target_reached": reached_w,
                        "naive_target_reached": reached_n, "cost_ratio": np.zeros(0)}
    out["naive_violations_pct"] = violations_by_constraint(s, nv, p)
    out["wrapped_violations_pct"] = violations_by_constraint(s, wr, p)
    reasons, reasons_r = {"n": int(interv.sum())}, {"n": int(interv.any(axis=1).sum())}
    rows = interv.any(axis=1)
    for key, flag in (("state", "state_fail"), ("terminal", "terminal_fail"), ("cost", "cost_fail")):
        f = wr.flags[flag]
        reasons[key], reasons[key + "_ci95"] = pct(f[interv])
        reasons_r[key], reasons_r[key + "_ci95"] = pct((f & interv).any(axis=1)[rows])
    out["reasons_pct"], out["reasons_rollouts_pct"] = reasons, reasons_r
    if expert is not None and expert["wrapped"].X.shape[0]:
        ex = expert["wrapped"]
        n_e = ex.X.shape[0]
        pe = None if p is None else p[:n_e]
        Jw = wr.stage_cost(s, p)[:n_e]
        Je = ex.stage_cost(s, pe)
        with np.errstate(all="ignore"):
            ratio = np.where(wr.safe[:n_e] & ex.safe & (Je > 0), Jw / Je, np.nan)
        out["cost_ratio"] = mean_ci(ratio)
        out["_outcomes"]["cost_ratio"] = ratio
        e_out: dict = {"n": int(n_e)}
        put_pct(e_out, "safe_pct", ex.safe)
        put_pct(e_out, "target_reached_pct", ex.safe & (s.target_error(ex.X[:, -1], pe) <= cfg_tol))
        out["expert"] = e_out
    else:
        out["cost_ratio"] = mean_ci([])
        out["expert"] = {"n": 0}
    return out


def violations_by_constraint(s, r, p) -> dict:
    """% of rollouts violating each constraint at least once (``non_finite``: the state blew up)."""
    B, T = r.U.shape[:2]
    pp = np.zeros((B, T, 0)) if p is None else np.broadcast_to(p[:, None], (B, T, s.n_p))
    with np.errstate(all="ignore"):
        g = s.numpy.constraints(r.X[:, :-1], r.U, pp)  # [B, T, n_g], NaN where the rollout blew up
    out = {lab: 100.0 * float(np.mean(np.any(g[..., j] > r.tol, axis=1))) for j, lab in enumerate(s.constraint_labels)}
    out["non_finite"] = 100.0 * float(np.mean(~np.all(np.isfinite(r.X), axis=(1, 2))))
    return out


def examples(s, res: dict, p, k: int, tol: float) -> dict:
    """Pick up to ``k`` example rollouts, preferring naive-unsafe / wrapped-safe-and-reached ones."""
    wr, nv = res["wrapped"], res["naive"]
    reached = wr.safe & (s.target_error(wr.X[:, -1], p) <= tol)
    score = (~nv.safe).astype(int) * 2 + reached.astype(int) + wr.safe.astype(int)
    idx = np.argsort(-score, kind="stable")[:k]
    T = wr.U.shape[1]
    ex = {"t": np.arange(T + 1) * s.Ts, "index": idx, "naive_X": nv.X[idx], "naive_U": nv.U[idx],
          "wrapped_X": wr.X[idx], "wrapped_U": wr.U[idx], "naive_violation_step": nv.first_violation[idx],
          "wrapped_accepted": wr.flags["accepted"][idx], "p": np.zeros((len(idx), 0)) if p is None else p[idx]}
    if p is not None:
        with np.errstate(all="ignore"):
            naive, wrapped = (s.obstacle_distance(X[idx], p[idx][:, None]) for X in (nv.X, wr.X))
        if naive is not None and wrapped is not None:  # None: a system without obstacles
            ex["naive_clearance"], ex["wrapped_clearance"] = naive, wrapped
    return ex


def summary_line(key: str, m: dict) -> str:
    r = m["reasons_pct"]
    ratio = m.get("cost_ratio", {}).get("mean")
    return (f"{key}: naive safe {m['naive_safe_pct']:.1f}%, wrapped safe {m['wrapped_safe_pct']:.1f}%, "
            f"interventions {m['intervention_rollouts_pct']:.1f}% of rollouts / {m['intervention_steps_pct']:.1f}% "
            f"of steps (state {r['state']:.0f}%, term. {r['terminal']:.0f}%, cost {r['cost']:.0f}%; safety-driven "
            f"{m['safety_intervention_steps_pct']:.1f}% / cost-only {m['cost_only_intervention_steps_pct']:.1f}% of "
            f"steps), target reached {m['target_reached_pct']:.1f}%"
            + (f", cost ratio {ratio:.3f}" if isinstance(ratio, float) and math.isfinite(ratio) else ""))
