"""Is the vehicle benchmark meaningful? Feasible starts and closed-loop target rates per horizon setting.

    python benchmarks/vehicle_horizon.py [--systems kinematic_vehicle dynamic_vehicle] [--n-starts 100]
                                         [--n-rollouts 40] [--sim-time 8] [--seed 0]

For our default (Ts = 0.05 s, N = 40: 2 s horizon) and the paper's preset (Ts = 0.01 s, N = 40: 0.4 s), with
the safe-stop terminal set: the fraction of sampled (start, scenario) pairs for which the robust NMPC is
feasible, and for feasible ones the nominal closed loop over ``sim-time`` seconds: reached the target
(|p - target| <= 0.1 m, |v| <= 0.1 m/s), collisions (must be 0), time to target, and how often the expert had
to fall back to its shifted previous solution. Writes benchmarks/results/vehicle_horizon.{md,json}.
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


def closed_loop(mpc, x0, p, steps):
    s = mpc.system
    x, warm, cand = x0, None, None
    xr, _ = s.reference(p)
    fallbacks = 0
    traj = [x0]
    for t in range(steps):
        r = mpc.solve(x, p, warm_start=warm)
        if r.feasible:
            X, V = r.X, r.V
        elif cand is not None:  # keep the shifted previous solution (recursive feasibility)
            fallbacks += 1
            X, V = cand
        else:
            return {"ok": False, "reached": False, "fallbacks": fallbacks, "traj": np.array(traj), "t": None}
        x = X[1]  # the plant is the nominal model
        traj.append(x)
        cand = mpc.shift_prediction(X, V, p)
        warm = cand
        if np.linalg.norm(x[:2] - xr[:2]) <= 0.1 and abs(x[3]) <= 0.1:
            return {"ok": True, "reached": True, "fallbacks": fallbacks, "traj": np.array(traj), "t": (t + 1) * s.Ts}
    return {"ok": True, "reached": False, "fallbacks": fallbacks, "traj": np.array(traj), "t": None}


def study(name, preset, n_starts, n_rollouts, sim_time, seed):
    s = systems.make(name, preset=preset)
    d = design.get(s, log=lambda m: print(f"  design {name}/{preset}: {m}", flush=True))
    mpc = RobustNMPC(s, d, ExpertConfig())
    rng = np.random.default_rng(seed)
    P = s.sample_scenarios(rng, n_starts)
    X0 = np.stack([s.sample_initial_states(rng, 1)[0] for _ in range(n_starts)])
    feas = []
    for i in tqdm(range(n_starts), desc=f"{name}/{preset or 'default'} starts", unit="solve"):
        feas.append(mpc.solve(X0[i], P[i]).feasible)
    feas = np.array(feas)
    idx = np.flatnonzero(feas)[:n_rollouts]
    steps = round(sim_time / s.Ts)
    rolls = []
    for i in tqdm(idx, desc=f"{name}/{preset or 'default'} closed loop", unit="rollout"):
        res = closed_loop(mpc, X0[i], P[i], steps)
        res["min_clearance"] = float(s.obstacle_distance(res["traj"], P[i]).min())
        rolls.append(res)
    reached = np.array([r["reached"] for r in rolls])
    t_reach = [r["t"] for r in rolls if r["reached"]]
    return {
        "system": name, "preset": preset or "default", "Ts": s.Ts, "N": s.N, "horizon_s": s.Ts * s.N,
        "v_max": s.v_max, "n_starts": int(n_starts), "feasible_pct": float(100 * feas.mean()),
        "n_rollouts": len(rolls), "sim_time_s": sim_time,
        "reached_pct": float(100 * reached.mean()) if rolls else None,
        "median_time_to_target_s": float(np.median(t_reach)) if t_reach else None,
        "collisions": int(sum(r["min_clearance"] < -1e-6 for r in rolls)),
        "min_clearance_m": float(min(r["min_clearance"] for r in rolls)) if rolls else None,
        "rollouts_with_fallback_pct": float(100 * np.mean([r["fallbacks"] > 0 for r in rolls])) if rolls else None,
        "expert_failed_rollouts": int(sum(not r["ok"] for r in rolls)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="*", default=["kinematic_vehicle", "dynamic_vehicle"])
    ap.add_argument("--n-starts", type=int, default=100)
    ap.add_argument("--n-rollouts", type=int, default=40)
    ap.add_argument("--dynamic-scale", type=float, default=0.2,
                    help="the dynamic vehicle (~1 s per solve) uses this fraction of the starts")
    ap.add_argument("--dynamic-rollouts", type=int, nargs=2, default=[3, 1],
                    help="closed-loop rollouts of the dynamic vehicle for (default, paper) settings")
    ap.add_argument("--sim-time", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.time()
    rows = []
    for name in args.systems:
        k = args.dynamic_scale if name == "dynamic_vehicle" else 1.0
        for j, preset in enumerate((None, "paper")):
            n_roll = args.dynamic_rollouts[j] if name == "dynamic_vehicle" else args.n_rollouts
            rows.append(study(name, preset, max(5, int(args.n_starts * k)), n_roll, args.sim_time, args.seed))
            print(rows[-1], flush=True)
    lines = [("| system | setting | Ts [s] | N | horizon [s] | v_max [m/s] | feasible starts [%] (n) | "
             "reached target [%] (n rollouts) | median time to target [s] | collisions | min clearance [m] | "
             "rollouts with fallback [%] |"), "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fmt = lambda v, f="{:.1f}": "-" if v is None else f.format(v)
        lines.append(f"| {r['system']} | {r['preset']} | {r['Ts']} | {r['N']} | {r['horizon_s']:.2f} | {r['v_max']} | "
                     f"{r['feasible_pct']:.1f} ({r['n_starts']}) | {fmt(r['reached_pct'])} ({r['n_rollouts']}) | "
                     f"{fmt(r['median_time_to_target_s'], '{:.2f}')} | {r['collisions']} | "
                     f"{fmt(r['min_clearance_m'], '{:.3f}')} | {fmt(r['rollouts_with_fallback_pct'])} |")
    table = "\n".join(lines) + (f"\n\nclosed loop: nominal model, {args.sim_time} s, robust NMPC (fatrop) with the "
                                f"shifted previous solution as fallback; seed {args.seed}; wall time "
                                f"{time.time() - t0:.0f} s.\n")
    print(table)
    md, js = write_results("vehicle_horizon", table, {"rows": rows, "seed": args.seed})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
