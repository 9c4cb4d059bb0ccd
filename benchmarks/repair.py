"""The repair step (issue #28) on proposals near the expert's, against the wrapper without it: what it restores,
what it costs, how long it takes. ONE core.

    python benchmarks/repair.py [--systems ...] [--starts 3] [--steps 8] [--draws 4] [--noise 0.002 0.01]
                                [--k 1 2 3] [--quick]

States: the expert's nominal closed loop (``online_step.expert_states``: ``--starts`` feasible starts, ``--steps``
warm-started steps each); at every visited state ``x`` the wrapper's candidate is the shifted previous expert
solution, as in the wrapped closed loop. Proposals: the expert's own optimum at ``x`` plus ``--draws`` draws of
i.i.d. Gaussian noise of ``--noise`` times each input's tightened range (SYNTHETIC proposals: a trained network's
errors are correlated along the horizon; the closed-loop rows with trained policies are the study's and the
ablation's). For each noise level and each configuration:

* ``accepted``: the proposal the check sees passes its rows and the strict cost gate against the candidate
  (Algorithm 1's decision), and why the others fail (``state/terminal``: a row; ``cost only``);
* ``J / J*``: median cost of the admissible checked proposals over the expert's optimum at ``x``;
* time of the compiled repair per call (median / p99 / max over every call; ``max (min of 3)``: the largest over
  the calls of the fastest of three repeats, the compute time without the machine's scheduling noise), next to
  the expert's median warm solve measured on the same states and machine (the issue's bound: 25% of it).

Configurations: ``none`` (the paper's wrapper), ``repair k`` (:class:`seqampc.safety.repair.RepairConfig` with
``iterations = k``, the other fields at their defaults) and ``RTI`` (one Gauss-Newton iteration from the shifted
candidate instead of the proposal: a real-time iteration of the same OCP, timed as a reference). Writes
benchmarks/results/repair.{md,json}; with ``--damping d1 d2 ...`` (``repair k (damping d)`` rows)
benchmarks/results/repair_damping.{md,json}. The closed loop of a trained policy: ``benchmarks/repair_closed_loop.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np

from online_step import SYSTEMS, expert_states
from seqampc import design, systems
from seqampc.design.tube import TubeProblem
from seqampc.expert.feasibility import CONSTRAINT_TOL
from seqampc.safety import SafetyFilter
from seqampc.safety.repair import RepairConfig, Repairer


def _proposals(tp, visits, noise, draws, rng):
    """``(x [M, nx], p [M, n_p] | None, V_candidate [M, N, nu], V_opt [M, N, nu], J_opt [M], V_proposal)``."""
    s = tp.system
    lo, hi = tp.input_bounds()
    x = np.stack([v[0] for v in visits])
    Vc = np.stack([v[2] for v in visits])
    Vo = np.stack([v[3].V for v in visits])
    Jo = np.array([v[3].cost for v in visits])
    width = np.where(np.isfinite(hi[0] - lo[0]), hi[0] - lo[0], Vo.reshape(-1, s.nu).std(0))
    rep = lambda a: np.repeat(a, draws, axis=0)  # noqa: E731
    x, Vc, Vo, Jo = rep(x), rep(Vc), rep(Vo), rep(Jo)
    p = rep(np.stack([v[1] for v in visits])) if s.n_p else None
    Vp = Vo + noise * width * rng.standard_normal(Vo.shape)
    return x, p, Vc, Jo, Vp


def _decide(filt, x, p, Vc, Vp, Jo):
    st = filt.select(x, Vc, Vp, p)
    adm = ~st.state_fail & ~st.terminal_fail
    ratio = st.proposal_cost[adm] / Jo[adm]
    return {"accepted_pct": 100 * float(st.accepted.mean()),
            "row_fail_pct": 100 * float((~adm).mean()),
            "cost_only_pct": 100 * float((adm & ~st.accepted).mean()),
            "cost_ratio_median": float(np.median(ratio)) if ratio.size else float("nan")}


def _time(fn, calls, repeats=3):
    first, best = [], []
    for args in calls:
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(*args)
            ts.append(time.perf_counter() - t0)
        first.append(ts[0])
        best.append(min(ts))
    first, best = np.array(first) * 1e3, np.array(best) * 1e3
    return {"median_ms": float(np.median(first)), "p99_ms": float(np.quantile(first, 0.99)),
            "max_ms": float(first.max()), "max_min3_ms": float(best.max())}


def run_system(name, args, rng):
    s = systems.make(name)
    d = design.get(s)
    tp = TubeProblem.default(s, d)
    visits, warm_t, _, _ = expert_states(s, d, args.starts, args.steps, args.seed, args.quad_scale,
                                         with_solution=True)
    visits = [v for v in visits if v[3].feasible]
    warm_ms = float(np.median(warm_t) * 1e3)
    print(f"  {name}: {len(visits)} states, expert warm solve median {warm_ms:.2f} ms")
    dampings = args.damping or [RepairConfig.damping]
    named = len(dampings) > 1 or dampings[0] != RepairConfig.damping  # the damping in the name when it varies
    configs = [("none", None, False)] + [
        (f"repair {k}" + (f" (damping {dmp:g})" if named else ""), RepairConfig(iterations=k, damping=dmp), False)
        for dmp in dampings for k in args.k] + [("RTI", RepairConfig(iterations=1), True)]
    rows = []
    for cname, cfg, rti in configs:
        t_build = time.perf_counter()
        filt = SafetyFilter(s, d, repair=None if rti else cfg)
        rep = Repairer(tp, cfg, CONSTRAINT_TOL) if cfg is not None else None
        t_build = time.perf_counter() - t_build
        for noise in args.noise:
            x, p, Vc, Jo, Vp = _proposals(tp, visits, noise, args.draws, np.random.default_rng(args.seed))
            if rti:  # the real-time iteration replaces the proposal with one iteration from the candidate
                Vp = rep(x, Vc, p)
            row = {"system": name, "config": cname, "noise": noise, "states": len(x), **_decide(filt, x, p, Vc, Vp, Jo),
                   "expert_warm_ms": warm_ms, "compiled": bool(rep.compiled) if rep else None,
                   "build_s": round(t_build, 1)}
            if rep is not None:
                pz = np.zeros(0)
                calls = [(x[i], pz if p is None else p[i], (Vc if rti else Vp)[i]) for i in range(len(x))]
                row |= _time(rep.function, calls)
                row["share_of_expert_pct"] = 100 * row["max_min3_ms"] / warm_ms
            rows.append(row)
            print(f"    {cname:9s} noise {noise:g}: accepted {row['accepted_pct']:5.1f}%  rows fail "
                  f"{row['row_fail_pct']:5.1f}%  cost only {row['cost_only_pct']:5.1f}%  J/J* "
                  f"{row['cost_ratio_median']:.4f}" + (f"  {row['median_ms']:.3f} / {row['max_min3_ms']:.3f} ms"
                                                      if rep is not None else ""))
    return rows


def table(rows) -> str:
    head = ("| system | config | noise | accepted [%] | a row fails [%] | cost only [%] | J / J* (median) | "
            "repair [ms] median / p99 / max | max (min of 3) [ms] | of expert warm median |")
    out = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in rows:
        t = (f"{r['median_ms']:.3f} / {r['p99_ms']:.3f} / {r['max_ms']:.3f} | {r['max_min3_ms']:.3f} | "
             f"{r['share_of_expert_pct']:.0f}% of {r['expert_warm_ms']:.2f} ms") if "median_ms" in r else \
            f"- | - | expert {r['expert_warm_ms']:.2f} ms"
        out.append(f"| {r['system']} | {r['config']} | {r['noise']:g} | {r['accepted_pct']:.1f} | "
                   f"{r['row_fail_pct']:.1f} | {r['cost_only_pct']:.1f} | {r['cost_ratio_median']:.4f} | {t} |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    ap.add_argument("--starts", type=int, default=3, help="feasible initial states per system")
    ap.add_argument("--steps", type=int, default=8, help="expert closed-loop steps per start")
    ap.add_argument("--draws", type=int, default=4, help="noise draws per visited state")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.002, 0.01],
                    help="noise std as a fraction of each input's tightened range")
    ap.add_argument("--k", type=int, nargs="+", default=[1, 2, 3], help="repair iterations to compare")
    ap.add_argument("--damping", type=float, nargs="+", default=None,
                    help="RepairConfig.damping values to compare (default: its default)")
    ap.add_argument("--quad-scale", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="one start, three steps, one draw, k = 1")
    args = ap.parse_args()
    if args.quick:
        args.starts, args.steps, args.draws, args.k = 1, 3, 1, [1]
    t0 = time.perf_counter()
    rows = []
    for name in args.systems:
        rows += run_system(name, args, np.random.default_rng(args.seed))
    tab = table(rows)
    print(tab)
    note = (f"\nSynthetic proposals: the expert's optimum plus i.i.d. noise (module docstring); candidate: the "
            f"shifted previous expert solution; strict gate. Repair defaults: {RepairConfig(iterations=1)}. "
            f"Wall time {time.perf_counter() - t0:.0f} s, seed {args.seed}.")
    # a damping comparison is its own result (benchmarks/results/repair_damping.md), not the defaults' table
    write_results("repair_damping" if args.damping else "repair", tab + "\n" + note,
                  {"rows": rows, "args": vars(args)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
