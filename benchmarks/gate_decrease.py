"""Does the shifted candidate meet the ``decrease`` cost gate on the nominal plant? (per system)

    python benchmarks/gate_decrease.py [--n quadcopter=300 kinematic_vehicle=300 dynamic_vehicle=100] [--seed 0]

For expert solutions ``(X, V)`` at sampled initial states ``x_0`` (the vehicles: their own sampler with random
scenarios; the quadcopter: at rest with a position offset in ``[-0.6, 0.6]^3``), with ``J_0 = J(x_0, V)`` and
``l_0 = l(x_0, u_0)``, the candidate at ``x_1 = X_1`` is the shifted solution (terminal controller appended) with cost ``J_1`` (NumPy model, :class:`seqampc.safety.SafetyFilter`).
The decrease gate's promise for the candidate is ``J_1 <= J_0 - gamma l_0``; the bracket
``J_1 - (J_0 - l_0) = l(x_N, K_f(x_N)) + V_f(x_{N+1}) - V_f(x_N)`` is the terminal cost's failure to decrease by the
stage cost. Reported: the share of solutions where the candidate meets the bound for gamma = 1 and 0.5 (up to a
relative 1e-9), the largest gamma it meets (``(J_0 - J_1) / l_0``: min and median) and the worst bracket relative
to ``J_0``. Writes benchmarks/results/gate_decrease.{md,json}.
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
from seqampc.expert.feasibility import check_decisions
from seqampc.safety import SafetyFilter

DEFAULT_N = {"quadcopter": 300, "kinematic_vehicle": 300, "dynamic_vehicle": 100}
REL = 1e-9


def measure(name: str, n: int, seed: int) -> dict:
    s = systems.make(name)
    d = design.get(s)
    mpc = RobustNMPC(s, d)
    f = SafetyFilter(s, d)
    rng = np.random.default_rng(seed)
    J0, L0, J1, tried = [], [], [], 0
    while len(J0) < n and tried < 5 * n:
        tried += 1
        p = s.sample_scenarios(rng, 1)[0] if s.n_p else None
        if name == "quadcopter":  # hover with a position offset (most of the sampler's box is infeasible)
            x0 = np.zeros(s.nx)
            x0[:3] = rng.uniform(-0.6, 0.6, 3)
        else:
            x0 = s.sample_initial_states(rng, 1, p)[0]
        r = mpc.solve(x0, p)
        if not r.feasible:
            continue
        c0 = check_decisions(s, d, x0, r.V, p)
        Vn = f.shift(c0.X, r.V, p)
        c1 = check_decisions(s, d, c0.X[1], Vn, p)
        if not (c0.feasible and c1.feasible):
            continue
        u0 = d.K_delta @ x0 + r.V[0]
        J0.append(float(c0.cost))
        L0.append(float(f.problem.stage_cost(f.problem.numpy, x0, u0, p)))
        J1.append(float(c1.cost))
    J0, L0, J1 = map(np.array, (J0, L0, J1))
    slack = J0 - L0 - J1  # >= 0: the candidate meets the bound with gamma = 1
    gmax = (J0 - J1) / np.maximum(L0, 1e-300)
    tol = REL * np.maximum(J0, 1.0)
    return {"system": name, "terminal": s.terminal, "n": int(len(J0)), "solves": tried,
            "meets_gamma_1_pct": float(100 * np.mean(slack >= -tol)),
            "meets_gamma_0.5_pct": float(100 * np.mean(J1 <= J0 - 0.5 * L0 + tol)),
            "gamma_max_min": float(gmax.min()), "gamma_max_median": float(np.median(gmax)),
            "worst_bracket_rel": float((-slack / np.maximum(J0, 1e-300)).max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", nargs="*", default=[], help="system=count pairs")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    counts = dict(DEFAULT_N)
    for kv in args.n:
        k, v = kv.split("=")
        counts[k] = int(v)
    rows = []
    for name, n in counts.items():
        r = measure(name, n, args.seed)
        print(r, flush=True)
        rows.append(r)
    table = ("| system | terminal set | solutions | meets gamma=1 | meets gamma=0.5 | largest gamma met: min / median "
             "| worst bracket / J_0 |\n|---|---|---|---|---|---|---|\n")
    for r in rows:
        table += (f"| {r['system']} | {r['terminal']} | {r['n']} | {r['meets_gamma_1_pct']:.1f}% | "
                  f"{r['meets_gamma_0.5_pct']:.1f}% | {r['gamma_max_min']:.3g} / {r['gamma_max_median']:.3g} | "
                  f"{r['worst_bracket_rel']:.3g} |\n")
    print(table)
    write_results("gate_decrease", table, {"rows": rows, "seed": args.seed})


if __name__ == "__main__":
    main()
