"""The three cost gates side by side on a synthetic policy: how often each applies the proposal, and the cost.

    python benchmarks/gate_compare.py [--rollouts 40] [--steps 40] [--seed 0]

No trained policy: the proposal at every step is the filter's own candidate plus Gaussian noise of scale
``sigma`` (a policy that is close to, but not exactly, the shifted plan). Initial states as in
``benchmarks/gate_decrease.py`` (expert solutions; the candidate at ``x_1`` is the shifted solution). Nominal
plant, :meth:`seqampc.safety.SafetyFilter.step` batched over the rollouts. Reported per system, sigma and gate: the share of steps
whose proposal was applied, the mean closed-loop cost ``sum_t l(x_t, u_t)`` over the rollouts, and the share of
rollouts that kept the constraints. Writes benchmarks/results/gate_compare.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np

from seqampc import design, systems
from seqampc.expert import RobustNMPC
from seqampc.safety import SafetyFilter, initial_candidate

SIGMAS = (1e-3, 1e-2)
GATES = (("strict", 1.0), ("leq", 1.0), ("decrease", 1.0), ("decrease", 0.5))


def starts(s, d, n, rng):
    mpc = RobustNMPC(s, d)
    X1, V1, P = [], [], []
    for _ in range(10 * n):
        if len(X1) == n:
            break
        p = s.sample_scenarios(rng, 1)[0] if s.n_p else None
        if s.name == "quadcopter":
            x0 = np.zeros(s.nx)
            x0[:3] = rng.uniform(-0.6, 0.6, 3)
        else:
            x0 = s.sample_initial_states(rng, 1, p)[0]
        r = mpc.solve(x0, p)
        if r.feasible:
            x1, v1 = initial_candidate(s, d, r.X, r.V, p)
            X1.append(x1)
            V1.append(v1)
            P.append(p)
    return np.array(X1), np.array(V1), (np.array(P) if s.n_p else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=40)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--systems", nargs="*", default=["quadcopter", "kinematic_vehicle"])
    args = ap.parse_args()
    rows = []
    for name in args.systems:
        s = systems.make(name)
        d = design.get(s)
        x1, V1, P = starts(s, d, args.rollouts, np.random.default_rng(args.seed))
        for sigma in SIGMAS:
            for gate, gamma in GATES:
                f = SafetyFilter(s, d, gate=gate, gamma=gamma)
                rng = np.random.default_rng(args.seed + 1)  # the same noise for every gate
                xs, acc = x1.copy(), []
                f.reset(V1)  # the filter keeps the candidates and the gate's memory
                cost, safe = np.zeros(len(x1)), np.ones(len(x1), bool)
                for _ in range(args.steps):
                    Vp = f.candidate + sigma * rng.standard_normal(f.candidate.shape)
                    st = f.step(xs, Vp, P)
                    acc.append(st.accepted)
                    cost += st.stage_cost
                    safe &= s.constraints(xs, st.u, P).max(axis=-1) <= 1e-6
                    xs = s.step(xs, st.u, P)
                rows.append({"system": name, "sigma": sigma, "gate": gate, "gamma": gamma, "n": int(len(x1)),
                             "applied_pct": float(100 * np.mean(acc)), "cost_mean": float(cost.mean()),
                             "safe_pct": float(100 * safe.mean())})
                print(rows[-1], flush=True)
    table = "| system | sigma | gate | gamma | rollouts | proposals applied | mean cost | safe |\n"
    table += "|---|---|---|---|---|---|---|---|\n"
    for r in rows:
        table += (f"| {r['system']} | {r['sigma']:g} | {r['gate']} | {r['gamma']:g} | {r['n']} | "
                  f"{r['applied_pct']:.1f}% | {r['cost_mean']:.4g} | {r['safe_pct']:.0f}% |\n")
    print(table)
    write_results("gate_compare", table, {"rows": rows, "steps": args.steps, "seed": args.seed})


if __name__ == "__main__":
    main()
