"""One short DAgger round (``seqampc aggregate --rounds 1``): how many states, how long each phase takes.

Generates a small training / validation set (``--samples`` / ``--val-samples``), trains a baseline policy
(``--policy``, ``--epochs``), then runs one round of :func:`seqampc.aggregation.aggregate` (``--rollouts`` per loop,
naive and wrapped, nominal and disturbed, at most ``--max-states`` labelled, ``--round-epochs`` warm-started
epochs) and writes ``results/dagger_round.{md,json}``: states visited / collected / labelled / accepted, the wall
time of rollouts, labelling (and its states per second) and training, and the rollout statistics of the policy
before and after the round (same starts and disturbances).

    python benchmarks/dagger_round.py [--system kinematic_vehicle] [--samples 512] [--rollouts 32]
        [--max-states 400] [--workers 2] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results  # noqa: E402


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="kinematic_vehicle")
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--val-samples", type=int, default=128)
    ap.add_argument("--policy", default="mlp", choices=["mlp", "rnn"])
    ap.add_argument("--epochs", type=int, default=40, help="baseline training epochs")
    ap.add_argument("--round-epochs", type=int, default=20, help="warm-started epochs of the round")
    ap.add_argument("--round-lr", type=float, default=0.0, help="learning rate of the round (0: the baseline's)")
    ap.add_argument("--rollouts", type=int, default=32)
    ap.add_argument("--steps", type=int, default=0, help="closed-loop steps (0: the system's evaluation length)")
    ap.add_argument("--max-states", type=int, default=400)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default=None, help="keep the data and runs here (default: a temporary folder)")
    return ap.parse_args()


def _setup(a, work: Path) -> tuple[dict, Path, Path, Path]:
    """Data and the baseline run (timed); ``(timings, train, val, run)``."""
    from seqampc import data, systems
    from seqampc.training import TrainConfig, train

    s = systems.make(a.system)
    t = {}
    t0 = time.perf_counter()
    for split, n in (("train", a.samples), ("val", a.val_samples)):
        data.generate(s, n, work / split, split=split, seed=a.seed, workers=a.workers, progress=False)
    t["generate_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cfg = TrainConfig(policy=a.policy, epochs=a.epochs, patience=a.epochs, seed=a.seed, progress=False,
                      device="cpu")
    train(cfg, work / "train", work / "val", work / "run")
    t["baseline_train_s"] = time.perf_counter() - t0
    return t, work / "train", work / "val", work / "run"


def _table(m: dict, setup: dict, wall: float) -> str:
    st, tm, tr = m["states"], m["timing_s"], m["train"]
    rate = st["labelled"] / tm["label"] if tm["label"] > 0 else float("nan")
    lines = ["| states visited | collected | labelled | accepted | rollouts [s] | labelling [s] | labelled/s | "
             "training [s] | round total [s] |", "|---|---|---|---|---|---|---|---|---|",
             f"| {st['visited']} | {st['collected']} | {st['labelled']} | {st['accepted']} | {tm['rollouts']:.1f} | "
             f"{tm['label']:.1f} | {rate:.1f} | {tm['train']:.1f} | {wall:.1f} |", "",
             "| rollout statistic [%] | before the round | after the round |", "|---|---|---|"]
    before, after = m["rollouts"], m.get("rollouts_after", {})
    for k in sorted(k for k in before if k != "n"):
        lines.append(f"| {k} | {before[k]:.1f} | {after.get(k, float('nan')):.1f} |")
    lines += ["", f"{before['n']} rollouts per loop; training set {tr['n_train']} rows after the round (best val loss "
              f"{tr['best_val_loss']:.4g}, untrained-from-source {tr['initial_val_loss']:.4g}); setup: generation "
              f"{setup['generate_s']:.1f} s, baseline training {setup['baseline_train_s']:.1f} s (not part of the "
              f"round). One round on small data says how long a round takes and how many visited states the "
              f"expert can label, not whether DAgger helps: that is the ablation's question."]
    return "\n".join(lines)


def main() -> int:
    single_thread()
    a = _args()
    from seqampc.aggregation import AggregateConfig, aggregate

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(a.work) if a.work else Path(tmp)
        setup, tr, va, run = _setup(a, work)
        cfg = AggregateConfig(rounds=1, rollouts=a.rollouts, steps=a.steps, max_states=a.max_states,
                              epochs=a.round_epochs, lr=a.round_lr, workers=a.workers, seed=a.seed,
                              progress=False)
        t0 = time.perf_counter()
        (r1,) = aggregate(run, tr, va, work / "dagger", cfg,
                          log=lambda m: print(m, file=sys.stderr, flush=True)).rounds
        wall = time.perf_counter() - t0
    table = _table(r1.metrics, setup, wall)
    md, _ = write_results("dagger_round", table, {"system": a.system, "config": vars(a), "setup_s": setup,
                                                  "round_wall_s": wall, "metrics": r1.metrics})
    print(table)
    print(f"-> {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
