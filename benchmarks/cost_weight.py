"""The value-aware loss term on the quadcopter: the ablation's best combination plus ``cost_weight``.

    python benchmarks/cost_weight.py [--study study_ablation] [--seeds 0 1] [--cost-weight 1.0]

The ablation (``studies/ablation.py``, ``results/ABLATION.md``) left the quadcopter's interventions at 62% of the
steps with 99% of them failing only the cost test: the proposals are admissible but dearer than the decrease bound.
The one lever aimed at exactly that, the value-aware term ``cost_weight`` ((J - J_label) / J_label of the
differentiable nominal rollout, ``training/feasibility.py``), was not among the ablation's configurations. This
script trains the best combination's configuration (margin data + tube-guided augmentation, feasibility loss
weights 1 / 1, margin 0.05; Seq-AMPC, 40 epochs, patience 20) with ``--cost-weight`` added, on the ablation's own
datasets (``<study>/data/quadcopter/``, which the ablation must have generated), through ``seqampc train`` (resumes
a finished run without work), evaluates it like the ablation's best (``seqampc evaluate`` on the same test set,
200 rollouts nominal and disturbed, 500 open-loop points, 20 expert rollouts, decrease gate gamma 0.1, evaluation
seed 0) and tabulates it beside the committed ``results/ablation/quadcopter/{best,gate_decrease_g0.1}`` records.
Writes benchmarks/results/cost_weight.{md,json}.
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
KEYS = (("successor feasible [%]", "open_loop", "successor_feasible_pct"),
        ("naive safe [%]", "closed_loop", "naive_safe_pct"),
        ("wrapped safe [%]", "closed_loop", "wrapped_safe_pct"),
        ("wrapped safe, disturbed [%]", "closed_loop_disturbed", "wrapped_safe_pct"),
        ("intervention steps [%]", "closed_loop", "intervention_steps_pct"),
        ("intervention steps, disturbed [%]", "closed_loop_disturbed", "intervention_steps_pct"),
        ("target reached, wrapped [%]", "closed_loop", "target_reached_pct"))


def run(cmd: list[str]) -> float:
    t = time.time()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return time.time() - t


def numbers(metrics: dict) -> dict:
    return {label: metrics[block][key] for label, block, key in KEYS}


def committed(config: str, seed: int) -> dict:
    rec = json.loads((ROOT / "results" / "ablation" / "quadcopter" / config / f"seed{seed}.json").read_text())
    return numbers(rec["metrics"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="study_ablation")
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1])
    ap.add_argument("--cost-weight", type=float, default=1.0)
    args = ap.parse_args()
    d = Path(args.study) / "data" / "quadcopter"
    out = Path(args.study) / "cost_weight"
    rows, data = [], {"cost_weight": args.cost_weight, "seeds": {}}
    for s in args.seeds:
        rd, ed = out / f"run_s{s}", out / f"eval_s{s}"
        t_train = run(SEQAMPC + ["train", "--policy", "rnn", "--data", d / "train_margin", "--data",
                                 d / "train_margin_aug_c1_s0.5_all", "--val", d / "val_margin", "--out", rd,
                                 "--epochs", "40", "--patience", "20", "--checkpoint-every", "5",
                                 "--feasibility-weight", "1", "--terminal-weight", "1", "--feasibility-margin",
                                 "0.05", "--cost-weight", str(args.cost_weight), "--seed", str(s), "--device", "cpu",
                                 "--quiet"])
        t_eval = run(SEQAMPC + ["evaluate", "--run", rd, "--data", d / "test", "--out", ed, "--rollouts", "200",
                                "--open-loop-points", "500", "--expert-rollouts", "20", "--disturbance", "--gate",
                                "decrease", "--gamma", "0.1", "--seed", "0", "--quiet"])
        t_train = json.loads((rd / "run.json").read_text())["wall_time"]  # the run's own (0 s here if resumed)
        m = numbers(json.loads((ed / "metrics.json").read_text()))
        data["seeds"][s] = {"cost_weight": m, "best": committed("best", s),
                            "gate_decrease_g0.1": committed("gate_decrease_g0.1", s),
                            "train_s": t_train, "evaluate_s": t_eval}
        for name, vals in (("baseline + decrease gate (committed)", data["seeds"][s]["gate_decrease_g0.1"]),
                           ("best combination (committed)", data["seeds"][s]["best"]),
                           (f"best combination + cost_weight {args.cost_weight:g}", m)):
            rows.append(f"| {name} | {s} | " + " | ".join(f"{vals[k]:.1f}" for k, _, _ in KEYS) + " |")
    head = "| configuration (decrease gate, gamma 0.1) | seed | " + " | ".join(k for k, _, _ in KEYS) + " |"
    table = "\n".join([head, "|" + "---|" * (len(KEYS) + 2)] + rows) + (
        "\n\nQuadcopter (`compact` box), Seq-AMPC, the ablation's budget and test set (see the module docstring); "
        "training wall time per seed " + ", ".join(f"{data['seeds'][s]['train_s']:.0f} s" for s in args.seeds)
        + " (the run's own `wall_time`), evaluation in the JSON (`evaluate_s`).\n")
    print(table)
    print("wrote", *write_results("cost_weight", table, data))


if __name__ == "__main__":
    main()
