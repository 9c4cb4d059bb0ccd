"""Which per-step input should the Seq-AMPC cell receive? Validation loss and open-loop feasibility per choice.

    python benchmarks/step_input.py [--system kinematic_vehicle] [--train 400] [--val 200] [--epochs 40] [--seed 0]

Generates a train and a val split with the expert (cached in a temp dir), trains the RNN once per
``step_input`` ("state", "prev_input", "rollout") and the MLP baseline with the same budget (epochs, batch size,
learning rate, seed), then reports the best validation loss, wall time, and the open-loop feasibility of the
predicted sequences at the validation states (the independent check: tightened constraints at every stage and
the terminal set). Writes benchmarks/results/step_input.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np
import torch

from seqampc import data, policies, systems
from seqampc.expert import check_sequences
from seqampc.training import TrainConfig, train


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="kinematic_vehicle")
    ap.add_argument("--train", type=int, default=400)
    ap.add_argument("--val", type=int, default=200)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    s = systems.make(args.system)
    root = Path(tempfile.mkdtemp(prefix="seqampc_step_input_"))
    t0 = time.time()
    data.generate(s, args.train, root / "train", split="train", seed=args.seed, workers=args.workers, progress=False)
    data.generate(s, args.val, root / "val", split="val", seed=args.seed, workers=args.workers, progress=False)
    va = data.open_dataset(root / "val")
    x_val, p_val = np.asarray(va.x0[:]), np.asarray(va.p[:])
    variants = [("rnn", {"step_input": k}) for k in ("state", "prev_input", "rollout")] + [("mlp", {})]
    rows = []
    for kind, pc in variants:
        cfg = TrainConfig(policy=kind, policy_config=pc, epochs=args.epochs, patience=args.epochs, batch_size=args.batch_size,
                          lr=args.lr, seed=args.seed, progress=False, checkpoint_every=10_000)
        run = root / f"run_{kind}_{pc.get('step_input', '')}"
        t = time.time()
        r = train(cfg, root / "train", root / "val", run)
        wall = time.time() - t
        pol = policies.load(run)
        U = pol.predict(x_val, p_val if s.n_p else None)
        chk = check_sequences(s, va.design, x_val, U, p_val if s.n_p else None)
        rows.append({"policy": kind, "step_input": pc.get("step_input", "-"), "best_val_loss": r.best_val_loss,
                     "best_epoch": r.best_epoch, "train_wall_s": wall, "feasible_pct": float(100 * chk.feasible.mean()),
                     "state_ok_pct": float(100 * chk.state_ok.mean()), "terminal_ok_pct": float(100 * chk.terminal_ok.mean())})
        print(rows[-1], flush=True)
    lines = [("| policy | step input | best val loss (normalised MSE) | best epoch | train wall [s] | open-loop feasible [%] | "
             "State ok [%] | Term. ok [%] |"), "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['step_input']} | {r['best_val_loss']:.4f} | {r['best_epoch']} | {r['train_wall_s']:.0f} | "
                     f"{r['feasible_pct']:.1f} | {r['state_ok_pct']:.1f} | {r['terminal_ok_pct']:.1f} |")
    table = "\n".join(lines) + (f"\n\n{args.system}: {args.train} train / {args.val} val samples, {args.epochs} epochs, batch "
                                f"{args.batch_size}, lr {args.lr}, seed {args.seed}, CPU one thread; feasibility at the "
                                f"{args.val} validation states; total wall {time.time() - t0:.0f} s.\n")
    print(table)
    md, js = write_results("step_input", table, {"rows": rows, "args": vars(args)})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
