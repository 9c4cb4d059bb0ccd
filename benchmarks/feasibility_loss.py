"""Which training loss lands more proposals inside the sets? MSE vs MAE vs MSE + the feasibility-aware penalty.

    python benchmarks/feasibility_loss.py --data ROOT [--systems quadcopter kinematic_vehicle] [--epochs 5]
        [--train 0] [--policy rnn] [--seed 0] [--variants mse mae mse+penalty] [--results NAME]

``ROOT/<system>/{train,val}`` are datasets of ``seqampc generate`` (several training datasets
``ROOT/<system>/train*`` are read as one concatenation; made beforehand, e.g. ``seqampc generate --system
kinematic_vehicle --samples 3000 --split train --seed 0 --out ROOT/kinematic_vehicle/train`` and 600 with ``--split
val --seed 1``); ``--train N`` trains on a seeded, nested subset of N rows (``fraction = N / rows``), 0 on all.
For each system the same policy is trained once per loss variant with the same budget (epochs, batch size,
learning rate, seed; early stopping off: ``patience = epochs``), and the best weights are judged on the validation
states with the project's check (:func:`seqampc.evaluation.open_loop.open_loop`: the proposal admissible at the
state and at its nominal successor, inputs clipped to the tightened box as the wrapper does) and by their imitation
error (normalised MSE and MAE of the predicted target, both for every variant). Writes
benchmarks/results/NAME.{md,json} (``--results NAME``, default ``feasibility_loss``).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np
import torch

from seqampc import data, policies
from seqampc.evaluation.open_loop import open_loop
from seqampc.training import TrainConfig, train

VARIANTS = {
    "mse": {},
    "mae": {"loss": "mae"},
    "mse+penalty": {"feasibility_weight": 1.0, "terminal_weight": 1.0, "feasibility_margin": 0.05},
    "mae+penalty": {"loss": "mae", "feasibility_weight": 1.0, "terminal_weight": 1.0, "feasibility_margin": 0.05},
}
"""Loss variants (TrainConfig fields) compared at one budget."""


def _imitation(pol, ds) -> tuple[float, float]:
    """Normalised MSE and MAE of the policy's predicted target on dataset ``ds``."""
    net = pol.net
    key = net.config.target.upper()
    x = torch.as_tensor(np.asarray(ds.x0[:]), dtype=torch.float32)
    p = torch.as_tensor(np.asarray(ds.p[:]), dtype=torch.float32) if ds.system.n_p else None
    y = torch.as_tensor(np.asarray(getattr(ds, key)[:]), dtype=torch.float32)
    with torch.no_grad():
        err = (net(x, p) - net.normalize_target(y)).double()
    return float(err.square().mean()), float(err.abs().mean())


def _one(args, name: str, variant: str, root: Path, out: Path) -> dict:
    tr, va = sorted((root / name).glob("train*")), root / name / "val"  # train, train2, ...: read as one
    n_all = sum(len(data.open_dataset(t)) for t in tr)
    fraction = 1.0 if not args.train or args.train >= n_all else args.train / n_all
    cfg = TrainConfig(policy=args.policy, epochs=args.epochs, patience=args.epochs, batch_size=args.batch_size,
                      lr=args.lr, seed=args.seed, fraction=fraction, progress=False, checkpoint_every=10_000,
                      **VARIANTS[variant])
    run = out / f"{name}-{variant}"
    shutil.rmtree(run, ignore_errors=True)  # a fresh run (an old one would be resumed as finished)
    r = train(cfg, tr, va, run)
    pol = policies.load(out / f"{name}-{variant}")
    ds = data.open_dataset(va)
    x0, p = np.asarray(ds.x0[:]), np.asarray(ds.p[:]) if ds.system.n_p else None
    ol = open_loop(ds.system, ds.design, lambda x, pp: pol.decisions(x, pp), x0, p)
    mse, mae = _imitation(pol, ds)
    last = r.curve[-1]
    return {"system": name, "variant": variant, "n_train": r.n_train, "n_val": r.n_val, "best_epoch": r.best_epoch,
            "val_mse": mse, "val_mae": mae, "feasible_pct": ol["feasible_pct"],
            "successor_feasible_pct": ol["successor_feasible_pct"], "state_fail_pct": ol["state_fail_pct"],
            "terminal_fail_pct": ol["terminal_fail_pct"], "train_wall_s": r.wall_time,
            "proxy_val_feasible_last": last.get("val_feasible"),
            **{k: v for k, v in ol.items() if k.endswith("_ci95")}}


def _table(rows, args, wall) -> str:
    lines = ["| system | loss | train / val | best epoch | val MSE (norm.) | val MAE (norm.) | "
             "open-loop feasible [%] | successor feasible [%] | State fail [%] | Term. fail [%] | train wall [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['system']} | {r['variant']} | {r['n_train']} / {r['n_val']} | {r['best_epoch']} | "
                     f"{r['val_mse']:.4f} | {r['val_mae']:.4f} | {r['feasible_pct']:.1f} | "
                     f"{r['successor_feasible_pct']:.1f} | {r['state_fail_pct']:.1f} | {r['terminal_fail_pct']:.1f} | "
                     f"{r['train_wall_s']:.0f} |")
    pen = VARIANTS["mse+penalty"]
    return "\n".join(lines) + (
        f"\n\nBudget: policy {args.policy} (default size), {args.epochs} epochs (no early stopping), batch "
        f"{args.batch_size}, lr {args.lr}, seed {args.seed}, one CPU thread; the penalty variants use "
        f"feasibility_weight {pen['feasibility_weight']}, terminal_weight {pen['terminal_weight']}, "
        f"feasibility_margin {pen['feasibility_margin']}, cost_weight 0. Feasibility: the project's open-loop "
        f"check at every validation state (best weights, inputs projected on the tightened box). One seed: "
        f"differences of a few points are within noise (Wilson 95% intervals in the JSON). Total wall "
        f"{wall:.0f} s.\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path, help="ROOT with ROOT/<system>/{train,val}")
    ap.add_argument("--systems", nargs="+", default=["quadcopter", "kinematic_vehicle"])
    ap.add_argument("--variants", nargs="+", default=["mse", "mae", "mse+penalty"], choices=list(VARIANTS))
    ap.add_argument("--policy", default="rnn")
    ap.add_argument("--train", type=int, default=0, help="training rows to use (0: all)")
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="run folders (default: ROOT/runs-feasibility-loss)")
    ap.add_argument("--results", default="feasibility_loss", help="results file name (benchmarks/results/NAME.md)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = args.out or args.data / "runs-feasibility-loss"
    t0 = time.time()
    rows = []
    for name in args.systems:
        for variant in args.variants:
            rows.append(_one(args, name, variant, args.data, out))
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[-1].items()}, flush=True)
    table = _table(rows, args, time.time() - t0)
    print(table)
    md, js = write_results(args.results, table, {"rows": rows, "args": {k: str(v) for k, v in vars(args).items()}})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
