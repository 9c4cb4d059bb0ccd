"""Expert speed: the landed path against the current default, side by side on the same states (single thread).

    python benchmarks/expert_speed.py [--n quadcopter=100 kinematic_vehicle=100 dynamic_vehicle=80] [--seed 0]

"landed": ``ExpertConfig(max_iter=300, hessian="exact", tol=1e-8)`` on CasADi's SX virtual machine with IPOPT's
default MUMPS settings (the expert before issue #14). "new": ``ExpertConfig()`` (iteration cap 60 as the cheap
rejection, the dynamic vehicle's Gauss-Newton Hessian and tolerance 1e-6, ``nmpc.IPOPT_MUMPS``) with NLP functions
compiled through :mod:`seqampc.expert.codegen` (the dynamic vehicle: the lifted step of
``RobustNMPC._build_lifted``). Both solve every state in turn, interleaved and in alternating order (landed first
on even states, new first on odd ones), so machine load hits both alike; every solve is a cold start. Initial
states: the quadcopter's ``compact`` box (the study's sampling box) and Hose et al.'s box, the vehicles' arena with
random obstacle scenarios, each system with today's terminal set. Reported per system: verified-feasible
shares, states only one path accepts (``lost``: landed verified, new not -- the cost of the cheap rejection),
the largest relative optimum difference on states both accept, median time of accepted and rejected attempts,
median and mean time per attempt, the speed-up of the mean with a 95% bootstrap interval (states resampled,
paired), and the build time of the new path (first build compiles into an empty cache; the second loads the
cached objects). The load average (``os.getloadavg``) before and after each case goes into the results. Writes
benchmarks/results/expert_speed.{md,json}.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np
from tqdm import tqdm

from seqampc import design, systems
from seqampc.expert import ExpertConfig, RobustNMPC, nmpc

LANDED = ExpertConfig(max_iter=300, hessian="exact", tol=1e-8)
LANDED_MUMPS = {"mumps_scaling": 77, "mumps_permuting_scaling": 7, "mumps_pivot_order": 7}  # IPOPT's defaults
CASES = {  # label -> (system, preset, default n)
    "quadcopter (compact box)": ("quadcopter", "compact", 100),
    "quadcopter (Hose et al.'s box)": ("quadcopter", None, 40),
    "kinematic_vehicle": ("kinematic_vehicle", None, 100),
    "dynamic_vehicle": ("dynamic_vehicle", None, 80),
}


def build_new(s, d, cache_root: Path):
    """Build the new path twice: into an empty compile cache (compile time), then from it (load time)."""
    old = os.environ.get("SEQAMPC_CACHE")
    os.environ["SEQAMPC_CACHE"] = str(cache_root)
    try:
        t0 = time.perf_counter()
        RobustNMPC(s, d, ExpertConfig(), codegen=True)
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        mpc = RobustNMPC(s, d, ExpertConfig(), codegen=True)
        t_load = time.perf_counter() - t0
    finally:
        if old is None:
            os.environ.pop("SEQAMPC_CACHE", None)
        else:
            os.environ["SEQAMPC_CACHE"] = old
    return mpc, t_compile, t_load


def summarise(rows):
    t = np.array([r[0] for r in rows])
    f = np.array([r[1] for r in rows])
    it = np.array([r[3] for r in rows])
    return {
        "verified_pct": float(100 * f.mean()),
        "accepted_median_ms": float(np.median(t[f]) * 1e3) if f.any() else None,
        "rejected_median_ms": float(np.median(t[~f]) * 1e3) if (~f).any() else None,
        "mean_ms": float(t.mean() * 1e3),
        "median_ms": float(np.median(t) * 1e3),
        "accepted_max_iter": int(it[f].max()) if f.any() else None,
        "accepted_p90_iter": float(np.percentile(it[f], 90)) if f.any() else None,
        "rejected_median_iter": float(np.median(it[~f])) if (~f).any() else None,
        "times": t.tolist(), "feasible": f.tolist(), "cost": [r[2] for r in rows], "iterations": it.tolist(),
    }


def run(label, n, seed, cache_root):
    name, preset, _ = CASES[label]
    s = systems.make(name, preset=preset)
    d = design.get(s, log=lambda m: print(f"  design: {m}", flush=True))
    rng = np.random.default_rng(seed)
    P = s.sample_scenarios(rng, n) if s.n_p else [None] * n
    X0 = np.stack([s.sample_initial_states(rng, 1, P[i])[0] for i in range(n)])
    with mock.patch.dict(nmpc.IPOPT_MUMPS, LANDED_MUMPS):
        landed = RobustNMPC(s, d, LANDED, codegen=False)
    new, t_compile, t_load = build_new(s, d, cache_root / label.split()[0])
    rows = {"landed": [], "new": []}
    load_before = os.getloadavg()
    for i in tqdm(range(n), desc=label, unit="state"):
        pair = (("landed", landed), ("new", new))
        for key, mpc in pair if i % 2 == 0 else pair[::-1]:
            r = mpc.solve(X0[i], P[i])
            rows[key].append((r.solve_time, bool(r.feasible), float(r.cost), int(r.iterations)))
    out = {k: summarise(v) for k, v in rows.items()}
    out["load_average"] = {"before": list(load_before), "after": list(os.getloadavg())}
    out["speedup_mean_ci95"] = bootstrap_ratio(out["landed"]["times"], out["new"]["times"], seed)
    fl, fn = np.array(out["landed"]["feasible"]), np.array(out["new"]["feasible"])
    both = fl & fn
    cl, cn = np.array(out["landed"]["cost"]), np.array(out["new"]["cost"])
    rel = np.abs(cn[both] - cl[both]) / np.maximum(1.0, np.abs(cl[both]))
    out.update(n=n, config=repr(new.config), compiled=new.compiler is not None, compile_s=t_compile, load_s=t_load,
               lost=int(np.sum(fl & ~fn)), gained=int(np.sum(fn & ~fl)),
               lost_pct_of_accepted=float(100 * np.sum(fl & ~fn) / max(1, fl.sum())),
               max_rel_cost_diff=float(rel.max()) if both.any() else None,
               speedup_mean=out["landed"]["mean_ms"] / out["new"]["mean_ms"])
    return out


def bootstrap_ratio(landed, new, seed, draws=2000):
    """95% percentile interval of ``mean(landed) / mean(new)`` over states resampled with replacement (pairs
    kept together)."""
    a, b = np.asarray(landed), np.asarray(new)
    idx = np.random.default_rng(seed).integers(0, len(a), size=(draws, len(a)))
    ratios = a[idx].mean(axis=1) / b[idx].mean(axis=1)
    return [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]


def fmt(v, spec=".1f"):
    return "-" if v is None else format(v, spec)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", nargs="*", default=[], metavar="SYSTEM=N",
                    help="states per case, by system name (quadcopter applies to both boxes)")
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    counts = dict(kv.split("=") for kv in args.n)
    t0 = time.time()
    results = {}
    with tempfile.TemporaryDirectory(prefix="expert-speed-cache-") as cache:
        for label in args.cases:
            name, _, n_default = CASES[label]
            results[label] = run(label, int(counts.get(name, n_default)), args.seed, Path(cache))
    lines = ["| system | n | verified landed / new [%] | lost / gained | max rel. optimum diff | "
             "accepted median landed / new [ms] | rejected median landed / new [ms] | "
             "median / mean per attempt landed [ms] | median / mean per attempt new [ms] | "
             "speed-up of the mean (95% bootstrap) | iterations of accepted: max landed (p90) | "
             "rejected median iterations landed / new | compile / cached build [s] | load average before / after |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, r in results.items():
        a, b = r["landed"], r["new"]
        lines.append(
            f"| {label} | {r['n']} | {a['verified_pct']:.1f} / {b['verified_pct']:.1f} | {r['lost']} / {r['gained']} | "
            f"{fmt(r['max_rel_cost_diff'], '.1e')} | {fmt(a['accepted_median_ms'])} / {fmt(b['accepted_median_ms'])} | "
            f"{fmt(a['rejected_median_ms'])} / {fmt(b['rejected_median_ms'])} | "
            f"{a['median_ms']:.1f} / {a['mean_ms']:.1f} | {b['median_ms']:.1f} / {b['mean_ms']:.1f} | "
            f"{r['speedup_mean']:.2f}x ({r['speedup_mean_ci95'][0]:.1f}-{r['speedup_mean_ci95'][1]:.1f}) | "
            f"{fmt(a['accepted_max_iter'], 'd')} ({fmt(a['accepted_p90_iter'], '.0f')}) | "
            f"{fmt(a['rejected_median_iter'], '.0f')} / {fmt(b['rejected_median_iter'], '.0f')} | "
            f"{r['compile_s']:.1f} / {r['load_s']:.2f} | "
            f"{r['load_average']['before'][0]:.1f} / {r['load_average']['after'][0]:.1f} |")
    table = "\n".join(lines) + (
        f"\n\nlanded = `{LANDED!r}` on the SX VM with IPOPT's default MUMPS settings; new = `ExpertConfig()` "
        f"resolved per system (see the JSON's `config`), compiled (`-O1`, cached). Interleaved per state in "
        f"alternating order, cold starts, one thread, seed {args.seed}; wall time {time.time() - t0:.0f} s. "
        f"Load average: 1-minute `os.getloadavg()` before / after each case on this machine's "
        f"{os.cpu_count()} cores (other jobs shared it): compare the two columns of one row, not rows across "
        f"runs.\n")
    print(table)
    md, js = write_results("expert_speed", table, {"results": results, "seed": args.seed})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
