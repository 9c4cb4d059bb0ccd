"""Margin experts: does training on a tighter expert (ExpertConfig.stage_margin / terminal_eta) make a small policy's
proposals pass the design's own check more often?

    python benchmarks/margin_experts.py [--system kinematic_vehicle] [--preset P] [--margins 0 0.05 0.1] [--etas 0]
                                        [--train 400] [--val 100] [--test 200] [--epochs 300] [--workers 1]

For each (stage_margin, terminal_eta): generate train/val datasets with that expert (seeds fixed, so margin 0 is
the default expert's data), train a small MLP (AMPC, 2x64, target v) for ``--epochs`` epochs, and measure open-loop
feasibility (:func:`seqampc.evaluation.open_loop`, inputs projected as the wrapper does) against the *design's*
tightened set at one common test set: the test split of the default expert (margin 0), so every margin is judged
at the same states. Also reports the expert's acceptance (the tighter problem rejects more states) and the
smallest stage slack of the stored samples (units of each constraint's scale). Writes
benchmarks/results/margin_experts.{md,json} (other systems: margin_experts_<system>.{md,json}). Datasets and runs
go to a temporary folder.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np

from seqampc import data, policies, systems
from seqampc import design as design_mod
from seqampc.evaluation.open_loop import open_loop
from seqampc.expert import ExpertConfig
from seqampc.training.loop import TrainConfig, train


def min_slack(system, design, ds) -> float:
    X, U = np.asarray(ds.X[:]), np.asarray(ds.U[:])
    pp = None
    if system.n_p:
        p = np.asarray(ds.p[:])
        pp = np.broadcast_to(p[:, None, :], X[:, :-1].shape[:2] + (system.n_p,))
    g = system.numpy.constraints(X[:, :-1], U, pp)
    return float((-(g + design.c * design.s[:-1, None]) / system.constraint_scales()).min())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="kinematic_vehicle")
    ap.add_argument("--preset", default=None, help="system preset (e.g. compact for the quadcopter)")
    ap.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.05, 0.1])
    ap.add_argument("--etas", type=float, nargs="+", default=[0.0])
    ap.add_argument("--train", type=int, default=400)
    ap.add_argument("--val", type=int, default=100)
    ap.add_argument("--test", type=int, default=200)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    s = systems.make(a.system, preset=a.preset)
    d = design_mod.get(s)
    root = Path(tempfile.mkdtemp(prefix="margin_experts_"))
    kw = {"progress": False, "workers": a.workers, "design": d}
    test = root / "test"
    data.generate(s, a.test, test, split="test", seed=0, **kw)
    tds = data.open_dataset(test)
    x0 = np.asarray(tds.x0[:])
    p0 = np.asarray(tds.p[:]) if s.n_p else None
    rows = []
    for eta in a.etas:
        for m in a.margins:
            cfg = ExpertConfig(stage_margin=m, terminal_eta=eta)
            tag = f"m{m:g}_e{eta:g}"
            t0 = time.perf_counter()
            summ = data.generate(s, a.train, root / f"train_{tag}", split="train", seed=0, expert_config=cfg, **kw)
            data.generate(s, a.val, root / f"val_{tag}", split="val", seed=0, expert_config=cfg, **kw)
            t_gen = time.perf_counter() - t0
            tc = TrainConfig(policy="mlp", policy_config={"widths": [64, 64], "target": "v"}, epochs=a.epochs,
                             patience=a.epochs, seed=0, device="cpu", progress=False, checkpoint_every=a.epochs)
            res = train(tc, root / f"train_{tag}", root / f"val_{tag}", root / f"run_{tag}")
            pol = policies.load(root / f"run_{tag}")
            ol = open_loop(s, d, pol.decisions, x0, p0, project=True)
            ol.pop("_masks")
            row = {"stage_margin": m, "terminal_eta": eta, "acceptance_pct": 100 * summ.acceptance,
                   "min_slack": min_slack(s, d, data.open_dataset(root / f"train_{tag}")),
                   "best_val_loss": res.best_val_loss, "generation_s": t_gen, **ol}
            rows.append(row)
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    table = (f"{a.system}{f' (preset {a.preset})' if a.preset else ''}: {a.train} train / {a.val} val samples per "
             f"expert, MLP 2x64 (target v), {a.epochs} epochs; open loop at {a.test} test states of the default "
             f"expert (test split, seed 0), inputs projected, "
             f"checked against the design's own tightened set.\n\n"
             "| stage_margin | terminal_eta | expert acceptance | min stage slack / scale | best val loss "
             "| feasible at x0 | successor feasible | state fail | terminal fail |\n"
             "|---|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        ci = r["successor_feasible_pct_ci95"]
        table += (f"| {r['stage_margin']:g} | {r['terminal_eta']:g} | {r['acceptance_pct']:.1f}% "
                  f"| {r['min_slack']:.4f} | {r['best_val_loss']:.4g} | {r['feasible_pct']:.1f}% "
                  f"| {r['successor_feasible_pct']:.1f}% "
                  f"[{ci[0]:.1f}, {ci[1]:.1f}] | {r['state_fail_pct']:.1f}% | {r['terminal_fail_pct']:.1f}% |\n")
    name = "margin_experts" if a.system == "kinematic_vehicle" else f"margin_experts_{a.system}"
    md, _ = write_results(name, table, {"rows": rows, "args": vars(a)})
    shutil.rmtree(root, ignore_errors=True)
    print(table)
    print(f"-> {md}")


if __name__ == "__main__":
    main()
