"""Expert speed: the landed path against the current default, side by side on the same states (single thread).

    python benchmarks/expert_speed.py [--n quadcopter=100 kinematic_vehicle=100 dynamic_vehicle=20] [--seed 0]

"landed": ``ExpertConfig(max_iter=300, hessian="exact", tol=1e-8)`` on CasADi's SX virtual machine with IPOPT's
default MUMPS settings (the expert before issue #14). "new": ``ExpertConfig()`` (iteration cap 60 as the cheap
rejection, the dynamic vehicle's Gauss-Newton Hessian and tolerance 1e-6, ``nmpc.IPOPT_MUMPS``) with NLP functions
compiled through :mod:`seqampc.expert.codegen`. Both solve every state
in turn (interleaved, so machine load hits both alike); every solve is a cold start. Initial states: the
quadcopter's ``compact`` box (the study's sampling box) and Hose et al.'s box, the vehicles' arena with
random obstacle scenarios, each system with today's terminal set. Reported per system: verified-feasible
shares, states only one path accepts (``lost``: landed verified, new not -- the cost of the cheap rejection),
the largest relative optimum difference on states both accept, median time of accepted and rejected attempts,
mean time per attempt, and the build time of the new path (first build compiles into an empty cache; the
second loads the cached objects). Writes benchmarks/results/expert_speed.{md,json}.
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
    "dynamic_vehicle": ("dynamic_vehicle", None, 20),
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
    for i in tqdm(range(n), desc=label, unit="state"):
        for key, mpc in (("landed", landed), ("new", new)):
            r = mpc.solve(X0[i], P[i])
            rows[key].append((r.solve_time, bool(r.feasible), float(r.cost), int(r.iterations)))
    out = {k: summarise(v) for k, v in rows.items()}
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
             "mean per attempt landed / new [ms] | speed-up (mean) | iterations of accepted: max landed (p90) | "
             "rejected median iterations landed / new | compile / cached build [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, r in results.items():
        a, b = r["landed"], r["new"]
        lines.append(
            f"| {label} | {r['n']} | {a['verified_pct']:.1f} / {b['verified_pct']:.1f} | {r['lost']} / {r['gained']} | "
            f"{fmt(r['max_rel_cost_diff'], '.1e')} | {fmt(a['accepted_median_ms'])} / {fmt(b['accepted_median_ms'])} | "
            f"{fmt(a['rejected_median_ms'])} / {fmt(b['rejected_median_ms'])} | "
            f"{a['mean_ms']:.1f} / {b['mean_ms']:.1f} | "
            f"{r['speedup_mean']:.2f}x | {fmt(a['accepted_max_iter'], 'd')} ({fmt(a['accepted_p90_iter'], '.0f')}) | "
            f"{fmt(a['rejected_median_iter'], '.0f')} / {fmt(b['rejected_median_iter'], '.0f')} | "
            f"{r['compile_s']:.1f} / {r['load_s']:.2f} |")
    table = "\n".join(lines) + (
        f"\n\nlanded = `{LANDED!r}` on the SX VM with IPOPT's default MUMPS settings; new = `ExpertConfig()` "
        f"resolved per system (see the JSON's `config`), compiled (`-O1`, cached). Interleaved per state, cold "
        f"starts, one thread, seed {args.seed}; "
        f"wall time {time.time() - t0:.0f} s. The machine was shared with other jobs: compare the two columns of "
        f"one row, not rows across runs.\n")
    print(table)
    md, js = write_results("expert_speed", table, {"results": results, "seed": args.seed})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
