"""The repair step (issue #28) in the wrapped closed loop of a TRAINED policy: which settings make the wrapper apply
the policy's (repaired) proposals, at what cost against the expert, in how much time per step. ONE core.

    python benchmarks/repair_closed_loop.py --run RUN --data TEST [--rollouts 100] [--expert-rollouts 20]
                                            [--timing-rollouts 2] [--gate strict] [--gamma 1] [--quick]

``RUN`` a trained run (``seqampc train``; a DAgger round's ``round_<k>/run`` too), ``TEST`` its test set. The
rollouts are the first ``--rollouts`` of the evaluation's (``EvalConfig`` seed 0: the same test points and the
paper protocol's shifted first candidate), nominal plant, for every configuration of :data:`CONFIGS` (``none``:
the paper's wrapper; the others :class:`~seqampc.safety.repair.RepairConfig` fields over its defaults):

* intervention steps, split into safety-driven (the checked proposal failed State or Term.) and cost-only;
* wrapped safety (the study's evaluations add the target reached);
* closed-loop cost over the expert's on the first ``--expert-rollouts`` (the wrapped expert from the same start
  and candidate, cached like the evaluation's), mean and median;
* time per control step of the deployed controller (:func:`seqampc.evaluation.step_timing.time_steps` on
  ``--timing-rollouts`` rollouts, one state at a time): the compiled safe step median and worst (largest of the
  fastest of three repeats), next to the expert's median warm solve (each the fastest of three on the same warm
  start) from the same starts, measured once in the same run.

Writes ``benchmarks/results/repair_closed_loop_<system>.{md,json}`` (``--name`` for another name).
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

from seqampc import expert
from seqampc.errors import SeqampcError
from seqampc.evaluation.closed_loop import disturbance_sequence, simulate
from seqampc.evaluation.evaluate import _cached_expert, _first_candidates, _load, default_duration
from seqampc.evaluation.step_timing import time_steps
from seqampc.expert.feasibility import CONSTRAINT_TOL
from seqampc.safety import SafetyFilter
from seqampc.safety.repair import RepairConfig

CONFIGS = {
    "none": None,
    "k1 damping 10, proj 1, inner 2 (first defaults)": {"iterations": 1, "damping": 10.0, "projections": 1,
                                                         "inner": 2},
    "k1 damping 0.001, proj 1, inner 2": {"iterations": 1, "damping": 0.001, "projections": 1, "inner": 2},
    "k1 damping 0, proj 1, inner 2": {"iterations": 1, "damping": 0.0, "projections": 1, "inner": 2},
    "k1 damping 0, proj 1, inner 1": {"iterations": 1, "damping": 0.0, "projections": 1, "inner": 1},
    "k1 damping 0, proj 2, inner 1": {"iterations": 1, "damping": 0.0, "projections": 2, "inner": 1},
    "k1 damping 0, proj 4, inner 1": {"iterations": 1, "damping": 0.0, "projections": 4, "inner": 1},
    "k1 damping 0, proj 6, inner 1": {"iterations": 1, "damping": 0.0, "projections": 6, "inner": 1},
    "k2 damping 0, proj 1, inner 1": {"iterations": 2, "damping": 0.0, "projections": 1, "inner": 1},
}
"""Configuration name -> RepairConfig fields (the rest at their defaults; None: no repair). Explicit, so the
names stay true when a default changes."""
DEFAULTS = "k1 damping 0, proj 1, inner 1"
"""The row of RepairConfig's defaults (``iterations = 1``): a test keeps the two in step."""
QUICK = ("none", DEFAULTS)


def run(args) -> list[dict]:
    pol, ds = _load(args.run, args.data)
    s, d = pol.system, ds.design
    M = len(ds)
    rng = np.random.default_rng(0)  # the evaluation's draw (evaluate(): open-loop points first, then rollouts)
    rng.permutation(M)
    idx = np.sort(rng.permutation(M)[:args.rollouts])
    p = np.asarray(ds.p[idx]) if s.n_p else None
    x1, V1 = _first_candidates("shifted", s, d, np.asarray(ds.X[idx]), np.asarray(ds.V[idx]), p)
    steps = int(round(default_duration(s) / s.Ts))  # noqa: RUF046
    ne = min(args.expert_rollouts, len(idx))
    mpc = expert.RobustNMPC(s, d)
    base = SafetyFilter(s, d, gate=args.gate, gamma=args.gamma)
    D = disturbance_sequence(s, ne, steps, 0.0, 1)
    pe = None if p is None else p[:ne]
    ex = _cached_expert(mpc, base, x1[:ne], V1[:ne], pe, steps, D, False, "nominal")["wrapped"]
    J_expert = ex.stage_cost(s, pe)
    nt = args.timing_rollouts
    warm = time_steps(pol, d, x1[:nt], V1[:nt], None if p is None else p[:nt], steps, tol=CONSTRAINT_TOL,
                      gate=args.gate, gamma=args.gamma, expert=mpc)["expert_warm"]
    print(f"{s.name}: {len(idx)} rollouts x {steps} steps; expert warm solve median {warm['median_min_ms']:.3f} ms "
          f"(fastest of 3 per solve)")
    names = QUICK if args.quick else tuple(CONFIGS)
    rows = []
    for name in names:
        fields = CONFIGS[name]
        cfg = None if fields is None else RepairConfig(**fields)
        t0 = time.perf_counter()
        filt = SafetyFilter(s, d, gate=args.gate, gamma=args.gamma, repair=cfg)
        build = time.perf_counter() - t0
        res = simulate(filt, lambda x, pp: pol.decisions(x, pp), x1, V1, p, steps, naive=False)["wrapped"]
        f = res.flags
        safety = f["state_fail"] | f["terminal_fail"]
        ratio = res.stage_cost(s, p)[:ne] / J_expert
        tm = time_steps(pol, d, x1[:args.timing_rollouts], V1[:args.timing_rollouts],
                        None if p is None else p[:args.timing_rollouts], steps, tol=CONSTRAINT_TOL,
                        gate=args.gate, gamma=args.gamma, repair=cfg)
        row = {"system": s.name, "config": name, "fields": fields, "rollouts": len(idx), "steps": steps,
               "intervention_steps_pct": 100 * float(1 - f["accepted"].mean()),
               "safety_driven_steps_pct": 100 * float(safety.mean()),
               "cost_only_steps_pct": 100 * float((f["cost_fail"] & ~safety).mean()),
               "wrapped_safe_pct": 100 * float(res.safe.mean()),
               "cost_ratio_mean": float(np.mean(ratio)), "cost_ratio_median": float(np.median(ratio)),
               "expert_rollouts": ne, "build_s": round(build, 1),
               "safe_step_median_ms": tm["safe_step"]["median_ms"], "safe_step_worst_ms": tm["safe_step"]["max_min_ms"],
               "expert_warm_median_ms": warm["median_min_ms"],
               "worst_of_expert_pct": 100 * tm["safe_step"]["max_min_ms"] / warm["median_min_ms"]}
        rows.append(row)
        print(f"  {name:48s} interv {row['intervention_steps_pct']:5.1f}% (safety {row['safety_driven_steps_pct']:.1f}, "
              f"cost only {row['cost_only_steps_pct']:.1f})  safe {row['wrapped_safe_pct']:.1f}%  cost ratio "
              f"{row['cost_ratio_mean']:.3f} / {row['cost_ratio_median']:.3f}  step {row['safe_step_median_ms']:.3f}"
              f" / {row['safe_step_worst_ms']:.3f} ms ({row['worst_of_expert_pct']:.0f}%)", flush=True)
    return rows


def table(rows) -> str:
    head = ("| system | config | interv. [% steps] | safety-driven | cost-only | wrapped safe [%] | cost ratio mean / "
            "median (expert rollouts) | safe step median / worst [ms] | worst of expert median |")
    out = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in rows:
        out.append(f"| {r['system']} | {r['config']} | {r['intervention_steps_pct']:.1f} | "
                   f"{r['safety_driven_steps_pct']:.1f} | {r['cost_only_steps_pct']:.1f} | {r['wrapped_safe_pct']:.1f} | "
                   f"{r['cost_ratio_mean']:.3f} / {r['cost_ratio_median']:.3f} ({r['expert_rollouts']}) | "
                   f"{r['safe_step_median_ms']:.3f} / {r['safe_step_worst_ms']:.3f} | "
                   f"{r['worst_of_expert_pct']:.0f}% of {r['expert_warm_median_ms']:.2f} ms |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="trained run folder (seqampc train / a DAgger round's run)")
    ap.add_argument("--data", required=True, help="its test set")
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--expert-rollouts", type=int, default=20)
    ap.add_argument("--timing-rollouts", type=int, default=2)
    ap.add_argument("--gate", default="strict")
    ap.add_argument("--gamma", type=float, default=1.0)
    ap.add_argument("--name", default=None, help="results file name (default repair_closed_loop_<system>)")
    ap.add_argument("--quick", action="store_true", help="no repair and the defaults only")
    args = ap.parse_args()
    t0 = time.perf_counter()
    try:
        rows = run(args)
    except SeqampcError as exc:  # a wrong --run / --data: one line, nothing written
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tab = table(rows)
    print(tab)
    note = (f"\nRun `{args.run}`, test set `{args.data}`, gate {args.gate} (gamma {args.gamma:g}), nominal plant. "
            f"RepairConfig defaults: {RepairConfig(iterations=1)}. Wall time {time.perf_counter() - t0:.0f} s "
            f"(the machine also ran other work: the worst-case times are the fastest of three repeats).")
    write_results(args.name or f"repair_closed_loop_{rows[0]['system']}", tab + "\n" + note,
                  {"rows": rows, "args": vars(args)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
