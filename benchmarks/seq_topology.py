"""Seq-AMPC topologies side by side: the paper's network ("paper") against this project's first one ("stacked").

    python benchmarks/seq_topology.py [--systems kinematic_vehicle quadcopter] [--seeds 0 1 2] [--out DIR]
                                      [--rate-steps 20] [--rate-rounds 5] [--workers 1]

Two parts, one run:

1. **Training rate at batch 256, one thread** (``torch.set_num_threads(1)``): Adam steps (forward, backward, step)
   of the untrained networks on random inputs of each system's sizes, "paper" and "stacked" interleaved in
   ``--rate-rounds`` rounds of ``--rate-steps`` steps (a loaded machine slows both alike); reported: samples/s per
   topology (median over rounds) and the median of the per-round ratios; all three systems (their ``N``).
2. **The ablation's budget** (``studies/ablation.py`` :data:`BUDGET`: its datasets, seeds, TrainConfig fields and
   EvalConfig fields, evaluation seed 0; the datasets and runs are built by :class:`Ablation` itself, so they are
   the ablation's, cached in ``--out``): per system and seed it trains AMPC (``mlp``, needed for the comparison),
   Seq-AMPC "paper" and Seq-AMPC "stacked" with the same settings, evaluates them (nominal and disturbed plant) and
   reports training samples/s (``n_train * epochs_run / wall_time``), best validation loss, successor feasibility,
   intervention steps (nominal plant) and the online step time (seed 0's networks: exported TorchScript proposal
   plus the compiled safety step, one thread, median over ``--repeats`` calls at states along the expert's closed
   loop, as ``benchmarks/online_step.py``). For each topology the paper's claim Seq-AMPC >= AMPC is judged on
   successor feasibility (higher is better) and intervention steps (lower is better) by the report's two-level
   bootstrap (:func:`seqampc.evaluation.stats.bootstrap_difference`, 2,000 replicates, seed 0) over the seeds
   and the per-point outcomes in each evaluation's ``outcomes.npz``; a last row per system compares the topologies
   (paper - stacked) the same way.

The training settings are the ablation's (MSE, batch 256, plateau schedule, its epochs), not the paper recipe
(``seqampc.training.RECIPES["paper"]``): with 3,000-5,000 training samples a batch of 1,000-6,250 leaves a few
Adam steps per epoch. Results are written after every seed to ``benchmarks/results/seq_topology.{md,json}``
(command, date, machine, git commit), so an interrupted run leaves what finished; a rerun skips every dataset,
run and evaluation that is current.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
from _common import single_thread, write_results

single_thread()

import numpy as np
import torch

from seqampc import policies, systems

VARIANTS = {"mlp": ("mlp", {}), "paper": ("rnn", {"topology": "paper"}), "stacked": ("rnn", {"topology": "stacked"})}
"""Row name -> (policy kind, policy_config)."""
LABELS = {"mlp": "AMPC (mlp)", "paper": "Seq-AMPC paper", "stacked": "Seq-AMPC stacked"}
METRICS = {"successor_feasible": ("open_loop", "successor_feasible_pct", "successor_feasible", "max"),
           "intervention_steps": ("closed_loop", "intervention_steps_pct", "intervention_steps", "min")}
"""name -> (metrics.json block, key, outcomes.npz name, better)."""
PAPER_VS_STACKED = "paper − stacked"
"""The row of section 3 that compares the topologies directly."""
RATE_SYSTEMS = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
"""Systems of part 1 (untrained networks on random inputs: cheap, so all three horizons N)."""


# --------------------------------------------------------------------------------------------------------------
# 1. training rate at batch 256, one thread
# --------------------------------------------------------------------------------------------------------------
def training_rate(name: str, batch: int, steps: int, rounds: int) -> dict:
    """Samples/s of Adam steps per topology (medians over interleaved rounds) and the per-round ratios."""
    from seqampc.training.optim import adam

    s = systems.make(name)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(batch, s.nx, generator=gen)
    p = torch.randn(batch, s.n_p, generator=gen) if s.n_p else None
    y = torch.randn(batch, s.N, s.nu, generator=gen)
    nets = {}
    for topo in ("paper", "stacked"):
        torch.manual_seed(0)
        net = policies.make("rnn", s, topology=topo)
        nets[topo] = (net, adam(net.parameters(), lr=1e-3))

    def step(topo):
        net, opt = nets[topo]
        loss = (net(x, p) - y).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for topo in nets:  # warm-up
        for _ in range(2):
            step(topo)
    rates = {t: [] for t in nets}
    for _ in range(rounds):
        for topo in nets:
            t0 = time.perf_counter()
            for _ in range(steps):
                step(topo)
            rates[topo].append(steps * batch / (time.perf_counter() - t0))
    ratios = [a / b for a, b in zip(rates["paper"], rates["stacked"])]
    return {"system": name, "N": s.N, "batch": batch, "steps": steps, "rounds": rounds,
            "params": {t: nets[t][0].n_parameters() for t in nets},
            "samples_per_s": {t: float(np.median(v)) for t, v in rates.items()},
            "samples_per_s_rounds": rates, "ratio_rounds": ratios, "ratio_median": float(np.median(ratios))}


# --------------------------------------------------------------------------------------------------------------
# 2. the ablation's budget
# --------------------------------------------------------------------------------------------------------------
def train_and_evaluate(ab, variant: str, seed: int) -> dict:
    """Train (or find current) and evaluate one run at the ablation's budget; returns its row."""
    from seqampc.artefacts import is_current
    from seqampc.evaluation import EvalConfig, evaluate, evaluation_identity
    from seqampc.training import TrainConfig, run_identity, train

    b = ab.b
    kind, pc = VARIANTS[variant]
    tr = ab.dataset("train", b.n_train, False)
    va = ab.dataset("val", b.n_val, False)
    te = ab.dataset("test", b.n_test, False)
    tcfg = TrainConfig(**{**b.train, "policy": kind, "policy_config": pc}, seed=seed, device="cpu", progress=False)
    run = ab.out / "runs" / b.system / variant / f"s{seed}"
    ab.stages.run(f"{b.system}: train {variant} s{seed}", lambda: train(tcfg, tr, va, run),
                  skip=is_current("run", run, lambda: run_identity(tcfg, tr, va)))
    rj = json.loads((run / "run.json").read_text())
    ecfg = EvalConfig(**b.evaluate, seed=0, figures=False, progress=False)
    edir = ab.out / "eval" / b.system / variant / f"s{seed}"
    ab.stages.run(f"{b.system}: evaluate {variant} s{seed}", lambda: evaluate(run, te, edir, ecfg),
                  skip=is_current("evaluation", edir, evaluation_identity(ecfg, run)))
    m = json.loads((edir / "metrics.json").read_text())
    row = {"system": b.system, "variant": variant, "seed": seed, "run": str(run), "eval": str(edir),
           "n_parameters": json.loads((run / "policy.json").read_text())["n_parameters"],
           "n_train": rj["n_train"], "epochs_run": rj["epochs_run"], "stopped": rj["stopped"],
           "train_wall_s": rj["wall_time"], "samples_per_s": rj["n_train"] * rj["epochs_run"] / rj["wall_time"],
           "best_val_loss": rj["best_val_loss"], "best_epoch": rj["best_epoch"]}
    for name, (block, key, _, _) in METRICS.items():
        row[name] = m[block][key]
    row["intervention_steps_disturbed"] = m.get("closed_loop_disturbed", {}).get("intervention_steps_pct")
    return row


def online_step(ab, rows: list[dict], repeats: int, max_seconds: float) -> dict:
    """Median TorchScript forward / safe step [ms] of seed 0's trained networks (benchmarks/online_step.py)."""
    import online_step as osb

    from seqampc import deploy

    s, d = ab.system, ab.design
    torch.set_num_threads(1)
    visits, warm, _, _ = osb.expert_states(s, d, 2, 10, 0, 0.3)
    cf = deploy.compile_filter(s, d)
    out = {"expert_warm_median_ms": float(np.median(warm) * 1e3), "n_states": len(visits)}
    with tempfile.TemporaryDirectory(prefix="seqampc-topology-") as tmp:
        for r in rows:
            if r["seed"] != min(x["seed"] for x in rows):
                continue
            pol = policies.load(r["run"], s)
            ts = deploy.TorchScriptPolicy(deploy.export_torchscript(pol, Path(tmp) / f"{r['variant']}.pt"), system=s)
            res = osb.bench_variant(ts, cf.raw, deploy.DeployedController(cf, ts), visits, repeats, max_seconds)
            out[r["variant"]] = {"forward_ms": res["forward"]["median_ms"], "step_ms": res["step"]["median_ms"],
                                 "forward_p99_ms": res["forward"]["p99_ms"], "step_p99_ms": res["step"]["p99_ms"]}
    return out


def comparison(rows: list[dict], system: str, variant: str, base: str = "mlp") -> dict:
    """``variant - base`` per metric (Seq-AMPC - AMPC by default) with the report's bootstrap interval, and the
    verdict ("Seq-AMPC better" / "worse" / "not resolved"; against another topology: "paper better" ...)."""
    from seqampc.evaluation.report import SIG_BOOTSTRAP
    from seqampc.evaluation.stats import bootstrap_difference

    def outcomes(v, block, name):
        got = []
        for r in rows:
            if r["system"] == system and r["variant"] == v:
                with np.load(Path(r["eval"]) / "outcomes.npz", allow_pickle=False) as z:
                    got.append(np.asarray(z[f"{block}__{name}"]))
        return got

    out = {}
    for metric, (block, _, name, better) in METRICS.items():
        a, bb = outcomes(base, block, name), outcomes(variant, block, name)
        if not a or not bb:
            continue
        res = bootstrap_difference(a, bb, **SIG_BOOTSTRAP)
        lo, hi = res["ci95"]
        good = (lo > 0) if better == "max" else (hi < 0)
        bad = (hi < 0) if better == "max" else (lo > 0)
        who = "Seq-AMPC" if base == "mlp" else variant
        res["verdict"] = ("not judged (1 seed)" if min(res["n_seeds"]) < 2 else
                          f"{who} better" if good else f"{who} worse" if bad else "not resolved")
        out[metric] = res
    return out


def system_comparisons(rows: list[dict], system: str) -> dict:
    """Section 3 of one system: each topology against AMPC, and paper against stacked."""
    out = {v: comparison(rows, system, v) for v in ("paper", "stacked")}
    out[PAPER_VS_STACKED] = comparison(rows, system, "paper", base="stacked")
    return out


# --------------------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------------------
def _ms(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "–"
    return f"{np.mean(xs):.3g}" if len(xs) == 1 else f"{np.mean(xs):.3g} ± {np.std(xs, ddof=1):.2g}"


def render(rates: list[dict], rows: list[dict], online: dict, comps: dict, budget: dict, seeds, wall) -> str:
    lines = ["## 1. Training rate, batch 256, one thread (forward + backward + Adam, untrained networks)", "",
             "| system | N | paper params | stacked params | paper [samples/s] | stacked [samples/s] | "
             "paper / stacked (median of rounds) | per-round ratios |", "|---|---|---|---|---|---|---|---|"]
    for r in rates:
        lines.append(f"| {r['system']} | {r['N']} | {r['params']['paper']:,} | {r['params']['stacked']:,} | "
                     f"{r['samples_per_s']['paper']:.0f} | {r['samples_per_s']['stacked']:.0f} | "
                     f"**{r['ratio_median']:.2f}x** | {', '.join(f'{x:.2f}' for x in r['ratio_rounds'])} |")
    lines += ["", "## 2. The ablation's budget (studies/ablation.py BUDGET): mean ± std over seeds", "",
              "| system | policy | seeds | params | training [samples/s] | best val loss (MSE) | epochs run | "
              "successor feasible [%] | intervention steps [%] | interv. steps, disturbed [%] | "
              "online: forward / safe step [ms] (seed 0, TorchScript + C check) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for system in dict.fromkeys(r["system"] for r in rows):
        for v in VARIANTS:
            rs = [r for r in rows if r["system"] == system and r["variant"] == v]
            if not rs:
                continue
            o = online.get(system, {}).get(v)
            oc = "–" if o is None else f"{o['forward_ms']:.3f} / {o['step_ms']:.3f}"
            lines.append(f"| {system} | {LABELS[v]} | {', '.join(str(r['seed']) for r in rs)} | "
                         f"{rs[0]['n_parameters']:,} | {_ms([r['samples_per_s'] for r in rs])} | "
                         f"{_ms([r['best_val_loss'] for r in rs])} | {_ms([r['epochs_run'] for r in rs])} | "
                         f"{_ms([r['successor_feasible'] for r in rs])} | {_ms([r['intervention_steps'] for r in rs])} | "
                         f"{_ms([r['intervention_steps_disturbed'] for r in rs])} | {oc} |")
    lines += ["", "## 3. Seq-AMPC − AMPC (and paper − stacked) with 95 % bootstrap intervals (the report's "
              "two-level bootstrap)", "",
              "| system | topology | successor feasible [pp] | intervention steps [pp] | Seq-AMPC >= AMPC? |",
              "|---|---|---|---|---|"]
    for system, per in comps.items():
        for v, c in per.items():
            cells = []
            for metric in METRICS:
                r = c.get(metric)
                cells.append("–" if r is None else
                             f"{r['diff']:+.1f} [{r['ci95'][0]:+.1f}, {r['ci95'][1]:+.1f}] ({r['verdict']})")
            verdicts = [c[m]["verdict"] for m in METRICS if m in c]
            holds = ("not judged (1 seed)" if any(x.startswith("not judged") for x in verdicts) else
                     "yes" if verdicts and all(x == "Seq-AMPC better" for x in verdicts) else
                     "no (worse on " + ", ".join(m for m in METRICS if c.get(m, {}).get("verdict") == "Seq-AMPC worse")
                     + ")" if any(x == "Seq-AMPC worse" for x in verdicts) else
                     "not resolved" if verdicts else "–")
            if v == PAPER_VS_STACKED:
                holds = "(the topologies compared)"
            lines.append(f"| {system} | {v} | {cells[0]} | {cells[1]} | {holds} |")
    lines += ["", f"Budget per system (studies/ablation.py BUDGET; seeds: the tables' column; last run's seeds: "
                  f"{', '.join(map(str, seeds))}): "
              + "; ".join(f"{k}: {v['n_train']} train / {v['n_val']} val / {v['n_test']} test samples, TrainConfig "
                          f"{v['train']}, EvalConfig {v['evaluate']}" for k, v in budget.items())
              + ". All three policies train with these settings (MSE, batch 256, the plateau schedule) on the same "
                "datasets; evaluation seed 0 (the same starts and disturbances for every run). Training samples/s: "
                "n_train x epochs run / training wall time (includes the validation pass and checkpoints; CPU, one "
                "thread, on a 2-core machine shared with other work, so runs that overlapped other jobs are slower: "
                "part 1's interleaved ratio is the rate comparison). Online step: one state, medians of "
                "timed calls while other jobs ran (compare with benchmarks/results/online_step.md). "
                "Intervention steps: nominal plant. Seq-AMPC >= AMPC: 'yes' where both intervals exclude 0 on "
                "Seq-AMPC's side, 'no' where one excludes 0 on AMPC's side, else 'not resolved'.",
              f"Wall time of this run {wall:.0f} s."]
    return "\n".join(lines) + "\n"


def main():
    from ablation import BUDGET, Ablation

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="*", default=["kinematic_vehicle", "quadcopter"], choices=sorted(BUDGET))
    ap.add_argument("--seeds", nargs="*", type=int, default=None, help="default: the budget's seeds (0 1 2)")
    ap.add_argument("--out", default="study_seq_topology", help="working folder (datasets, runs, evaluations)")
    ap.add_argument("--rate-steps", type=int, default=20)
    ap.add_argument("--rate-rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=500, help="online step: timed calls per measurement (at most)")
    ap.add_argument("--max-seconds", type=float, default=2.0, help="online step: time cap per measurement")
    ap.add_argument("--workers", type=int, default=1, help="generation processes")
    ap.add_argument("--skip-rate", action="store_true", help="reuse part 1 from the existing results file")
    ap.add_argument("--merge", action="store_true",
                    help="keep the existing results file's rows of the systems not run now (a system run later, "
                         "e.g. at another commit: every part's systems and commit are listed)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    prev = {}
    js = Path(__file__).resolve().parent / "results" / "seq_topology.json"
    if (args.skip_rate or args.merge) and js.exists():
        prev = json.loads(js.read_text())
    if not args.skip_rate:
        prev.pop("training_rate", None)
    if not args.merge:
        prev = {k: v for k, v in prev.items() if k == "training_rate"}
    rates = prev.get("training_rate") or [training_rate(n, 256, args.rate_steps, args.rate_rounds)
                                         for n in RATE_SYSTEMS]
    for r in rates:
        print(f"{r['system']}: paper/stacked {r['ratio_median']:.2f}x ({r['samples_per_s']})", flush=True)
    import dataclasses

    abs_ = {}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    for name in args.systems:
        try:
            b = dataclasses.replace(BUDGET[name], workers=args.workers)
            abs_[name] = Ablation(b, Path(args.out), Path(args.out) / "results", progress=False)
        except Exception as exc:  # noqa: BLE001 - e.g. a design that fails here: the other system still runs
            print(f"[skip] {name}: {type(exc).__name__}: {exc}", flush=True)
    seeds = args.seeds if args.seeds is not None else list(BUDGET[args.systems[0]].seeds)
    other = lambda d: {k: v for k, v in (d or {}).items() if k not in args.systems}  # noqa: E731
    kept = [r for r in prev.get("rows", []) if r["system"] not in args.systems]
    rows, online, comps, done_seeds = [], other(prev.get("online_step")), other(prev.get("comparison")), []
    from seqampc.utils.provenance import provenance

    parts = [q for q in prev.get("parts", []) if not set(q["systems"]) <= set(args.systems)]
    parts.append({"systems": list(abs_), "git_commit": provenance()["git_commit"], "date": provenance()["date"]})
    budget = other(prev.get("budget")) | {n: {"n_train": a.b.n_train, "n_val": a.b.n_val, "n_test": a.b.n_test, "train": a.b.train,
                  "evaluate": a.b.evaluate, "preset": a.b.preset, "expert": a.b.expert} for n, a in abs_.items()}
    for name in dict.fromkeys(r["system"] for r in kept):  # kept systems: recomputed where their outcomes exist
        if all((Path(r["eval"]) / "outcomes.npz").is_file() for r in kept if r["system"] == name):
            comps[name] = system_comparisons(kept, name)
    for seed in seeds:
        for name, ab in abs_.items():
            for v in VARIANTS:
                rows.append(train_and_evaluate(ab, v, seed))
                print({k: rows[-1][k] for k in ("system", "variant", "seed", "samples_per_s", "best_val_loss",
                                                "successor_feasible", "intervention_steps")}, flush=True)
            if name not in online:
                online[name] = online_step(ab, [r for r in rows if r["system"] == name], args.repeats,
                                           args.max_seconds)
            comps[name] = system_comparisons(rows, name)
        done_seeds.append(seed)
        text = render(rates, kept + rows, online, comps, budget, done_seeds, time.time() - t0)
        if len(parts) > 1:
            text += "\nRun in parts: " + "; ".join(f"{', '.join(q['systems'])} at {q['git_commit'][:7]} ({q['date']})"
                                                   for q in parts) + ".\n"
        print(text, flush=True)
        write_results("seq_topology", text, {"training_rate": rates, "rows": kept + rows, "online_step": online,
                                             "comparison": comps, "budget": budget, "seeds": done_seeds,
                                             "parts": parts, "args": vars(args)})


if __name__ == "__main__":
    main()
