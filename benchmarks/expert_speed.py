"""Expert solve time, solver success and verified-feasible rate per system and back-end (single thread).

    python benchmarks/expert_speed.py [--n 200] [--systems ...] [--backends fatrop ipopt] [--seed 0]

Initial states: the quadcopter's sampling box of Hose et al. (uniform; most states are infeasible by nature,
and the box scaled by 0.3 where most are feasible),
the vehicles' start window with randomly sampled obstacle scenarios. Every solve is a cold start. "success" is
the solver's own status (success/acceptable); "verified" additionally requires the independent NumPy check.
Writes benchmarks/results/expert_speed.{md,json}.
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
from tqdm import tqdm

from seqampc import design, systems
from seqampc.expert import ExpertConfig, RobustNMPC


def run(name, backends, n, seed, scale=1.0):
    s = systems.make(name)
    d = design.get(s, progress=lambda m: print(f"  design: {m}", flush=True))
    rng = np.random.default_rng(seed)
    P = s.sample_scenarios(rng, n)
    X0 = np.stack([s.sample_initial_states(rng, 1, P[i])[0] for i in range(n)]) * scale
    out = {}
    for b in backends:
        mpc = RobustNMPC(s, d, ExpertConfig(backend=b))
        rows = []
        for i in tqdm(range(n), desc=f"{name}/{b}", unit="solve"):
            r = mpc.solve(X0[i], P[i] if s.n_p else None)
            rows.append((r.solve_time, r.status in ("success", "acceptable"), r.feasible, r.cost, r.iterations))
        t = np.array([a[0] for a in rows])
        out[b] = {
            "n": n,
            "median_ms": float(np.median(t) * 1e3),
            "p90_ms": float(np.percentile(t, 90) * 1e3),
            "success_pct": float(100 * np.mean([a[1] for a in rows])),
            "verified_pct": float(100 * np.mean([a[2] for a in rows])),
            "median_iterations": float(np.median([a[4] for a in rows])),
            "times": t.tolist(),
            "feasible": [bool(a[2]) for a in rows],
            "cost": [float(a[3]) for a in rows],
        }
    if "ipopt" in out:
        ref = out["ipopt"]
        for b, res in out.items():
            both = np.array(res["feasible"]) & np.array(ref["feasible"])
            res["speedup_vs_ipopt_median"] = float(np.median(np.array(ref["times"])[both] / np.array(res["times"])[both])) if both.any() else None
            rel = np.abs(np.array(res["cost"])[both] - np.array(ref["cost"])[both]) / np.maximum(1.0, np.abs(np.array(ref["cost"])[both]))
            res["same_optimum_pct"] = float(100 * np.mean(rel < 1e-4)) if both.any() else None
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--systems", nargs="*", default=["quadcopter", "kinematic_vehicle", "dynamic_vehicle"])
    ap.add_argument("--backends", nargs="*", default=["fatrop", "ipopt"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quad-scales", nargs="*", type=float, default=[1.0, 0.3],
                    help="quadcopter: also sample from the box scaled by these factors (1.0 = Hose et al.'s box)")
    args = ap.parse_args()
    t0 = time.time()
    results = {}
    for name in args.systems:
        if name == "quadcopter":
            for sc in args.quad_scales:
                label = "quadcopter" if sc == 1.0 else f"quadcopter (box x {sc:g})"
                results[label] = run(name, args.backends, args.n, args.seed, scale=sc)
        else:
            results[name] = run(name, args.backends, args.n, args.seed)
    lines = [("| system | backend | n | median [ms] | p90 [ms] | solver success [%] | verified feasible [%] | "
             "median iters | speed-up vs IPOPT (median, both feasible) | same optimum as IPOPT [%] |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        for b, r in res.items():
            sp = r.get("speedup_vs_ipopt_median")
            so = r.get("same_optimum_pct")
            lines.append(f"| {name} | {b} | {r['n']} | {r['median_ms']:.2f} | {r['p90_ms']:.2f} | {r['success_pct']:.1f} | "
                         f"{r['verified_pct']:.1f} | {r['median_iterations']:.0f} | "
                         f"{'-' if sp is None else f'{sp:.2f}x'} | {'-' if so is None else f'{so:.1f}'} |")
    table = "\n".join(lines) + f"\n\nwall time {time.time() - t0:.0f} s, seed {args.seed}, cold starts, one thread.\n"
    print(table)
    md, js = write_results("expert_speed", table, {"results": results, "seed": args.seed})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
