"""Is the kinematic vehicle's gap data- and epoch-limited? The ablation's best combination at a larger budget.

    python benchmarks/kinematic_scale.py [--study study_ablation] [--samples 12000] [--epochs 60] [--seeds 0 1 2]

The ablation (``studies/ablation.py``, ``results/ABLATION.md``) left the kinematic vehicle's best combination (the
feasibility-aware loss alone) at 72% intervention steps and 2.3% wrapped target reached against the expert's 16%,
at 3,000 training samples and 30 epochs, and every run's best epoch was one of its last three (the budget, not
early stopping, ended training). This script trains the same configuration (Seq-AMPC, feasibility weights 1 / 1,
margin 0.05, patience 20) on ``--samples`` training samples (a new expert dataset of the same system, expert and
seed as the ablation's, ``seqampc generate``) for ``--epochs`` epochs, through ``seqampc train`` (resumes a finished
run without work), evaluates it exactly like the ablation (``seqampc evaluate`` on the ablation's own test set,
200 rollouts nominal and disturbed, 500 open-loop points, 100 expert rollouts, strict gate, evaluation seed 0)
and tabulates it beside the committed ``results/ablation/kinematic_vehicle/{baseline,feasibility}`` records.
Writes benchmarks/results/kinematic_scale.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

ROOT = Path(__file__).resolve().parents[1]
SEQAMPC = [sys.executable, "-m", "seqampc.cli"]
SYSTEM = "kinematic_vehicle"
KEYS = (("successor feasible [%]", "open_loop", "successor_feasible_pct"),
        ("naive safe [%]", "closed_loop", "naive_safe_pct"),
        ("wrapped safe [%]", "closed_loop", "wrapped_safe_pct"),
        ("wrapped safe, disturbed [%]", "closed_loop_disturbed", "wrapped_safe_pct"),
        ("intervention steps [%]", "closed_loop", "intervention_steps_pct"),
        ("reason State [%]", "closed_loop", "reasons_pct", "state"),
        ("reason Term. [%]", "closed_loop", "reasons_pct", "terminal"),
        ("reason Cost [%]", "closed_loop", "reasons_pct", "cost"),
        ("target reached, wrapped [%]", "closed_loop", "target_reached_pct"),
        ("target reached, expert [%]", "closed_loop", "expert", "target_reached_pct"))


def run(cmd: list) -> float:
    t = time.time()
    subprocess.run([str(c) for c in cmd], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return time.time() - t


def numbers(metrics: dict) -> dict:
    out = {}
    for label, *path in KEYS:
        d = metrics
        for k in path:
            d = d.get(k, {}) if isinstance(d, dict) else {}
        out[label] = float(d) if isinstance(d, (int, float)) else float("nan")
    return out


def committed(config: str, seed: int) -> dict | None:
    f = ROOT / "results" / "ablation" / SYSTEM / config / f"seed{seed}.json"
    return numbers(json.loads(f.read_text())["metrics"]) if f.exists() else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="study_ablation")
    ap.add_argument("--samples", type=int, default=12000)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    d = Path(args.study) / "data" / SYSTEM
    if not (d / "val").exists() or not (d / "test").exists():
        raise SystemExit(f"error: no ablation datasets under {d}; run `python studies/ablation.py --systems {SYSTEM}` "
                         "first")
    out = Path(args.study) / "scale" / f"n{args.samples}_e{args.epochs}"
    train = Path(args.study) / "scale" / f"train_{args.samples}"
    t_gen = run(SEQAMPC + ["generate", "--system", SYSTEM, "--samples", args.samples, "--out", train, "--seed", 0,
                           "--split", "train", "--workers", args.workers, "--quiet"])
    rows, data = [], {"samples": args.samples, "epochs": args.epochs, "generate_s": t_gen, "seeds": {}}
    for s in args.seeds:
        rd, ed = out / f"run_s{s}", out / f"eval_s{s}"
        run(SEQAMPC + ["train", "--policy", "rnn", "--data", train, "--val", d / "val", "--out", rd,
                       "--epochs", args.epochs, "--patience", "20", "--checkpoint-every", "5",
                       "--feasibility-weight", "1", "--terminal-weight", "1", "--feasibility-margin", "0.05",
                       "--seed", s, "--device", "cpu", "--quiet"])
        t_eval = run(SEQAMPC + ["evaluate", "--run", rd, "--data", d / "test", "--out", ed, "--rollouts", "200",
                                "--open-loop-points", "500", "--expert-rollouts", "100", "--disturbance",
                                "--seed", "0", "--quiet"])
        rj = json.loads((rd / "run.json").read_text())
        m = numbers(json.loads((ed / "metrics.json").read_text()))
        data["seeds"][s] = {"scaled": m, "feasibility": committed("feasibility", s),
                            "baseline": committed("baseline", s),
                            "train_s": rj["wall_time"], "best_epoch": rj.get("best_epoch"), "evaluate_s": t_eval}
        for name, vals in (("baseline, 3,000 samples, 30 epochs (committed)", data["seeds"][s]["baseline"]),
                           ("feasibility loss, 3,000 samples, 30 epochs (committed)", data["seeds"][s]["feasibility"]),
                           (f"feasibility loss, {args.samples:,} samples, {args.epochs} epochs", m)):
            if vals is not None:
                rows.append(f"| {name} | {s} | " + " | ".join(f"{vals[k]:.1f}" for k, *_ in KEYS) + " |")
    head = "| configuration (strict gate) | seed | " + " | ".join(k for k, *_ in KEYS) + " |"
    table = "\n".join([head, "|" + "---|" * (len(KEYS) + 2)] + rows) + (
        f"\n\nKinematic vehicle, Seq-AMPC, the ablation's validation and test sets and evaluation (see the module "
        f"docstring). Generation of the {args.samples:,} samples {t_gen:.0f} s ({args.workers} worker); training "
        "wall time per seed " + ", ".join(f"{data['seeds'][s]['train_s']:.0f} s (best epoch "
                                          f"{data['seeds'][s]['best_epoch']})" for s in args.seeds) + ".\n")
    print(table)
    print("wrote", *write_results("kinematic_scale", table, data))


if __name__ == "__main__":
    main()
