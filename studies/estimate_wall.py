"""Wall-time estimate of a study preset on the machine that ran ``results/`` (the ``full`` preset), scaled by size.

    python studies/estimate_wall.py second [--results results]

Every stage's time is a measured rate of the ``full`` study (``results/stages.json``) times the preset's size:

* generation: seconds per verified sample of that system (all its generate stages, plus the quadcopter's
  resumed first 48K of the training set that ``stages.json`` does not hold: :data:`UNRECORDED_S`), given twice:
  as measured, and divided by the expert's speed-up measured since (:data:`EXPERT_SPEEDUP`,
  ``benchmarks/results/expert_speed.md``, mean per attempt; ``full`` ran before it);
* training: seconds per sample-epoch of that system and policy (each run's ``n_train * epochs_run`` from
  ``results/runs/*/run.json``), times ``n_train * fraction * epochs`` (the preset's epoch limit: an upper bound
  where early stopping ends a run sooner); the improved Seq-AMPC at :data:`PENALTY_FACTOR` times the RNN's rate;
  ``results/`` trained the stacked Seq-AMPC, so a run of the paper's topology (``RNNConfig.topology``) is at that
  rate divided by the measured :data:`TOPOLOGY_SPEEDUP` (:func:`rnn_factor`);
* evaluation: seconds per closed-loop rollout and plant of that system and policy, times ``rollouts`` times the
  plants run (nominal, and disturbed where the preset runs it); an anchor-protocol evaluation as a paper one;
* DAgger rounds (``improved["dagger"]``, :func:`dagger`): their warm-started epochs as training (RNN rate, on the
  training set plus the states labelled so far), their labelled states as generation (per verified sample) and
  their rollouts (naive and wrapped, each plant, again after training with ``evaluate``) as evaluation.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

UNRECORDED_S = {"quadcopter: generate train (96000)": 85 * 60}
"""Generation time of stages that ``stages.json`` does not record: the quadcopter's first 48K training samples
(about 85 min, resumed before the recorded stage; README "Results")."""
EXPERT_SPEEDUP = {"quadcopter": 3.63, "kinematic_vehicle": 1.56, "dynamic_vehicle": 14.08}
"""Expert speed-up on the mean per attempt since ``full`` was generated (``benchmarks/results/expert_speed.md``,
one thread, landed vs new expert)."""
TOPOLOGY_SPEEDUP = {"quadcopter": 2.95, "kinematic_vehicle": 3.15, "dynamic_vehicle": 3.51}
"""Training-rate factor of the paper's Seq-AMPC (``RNNConfig`` topology "paper") over the stacked one that
``results/`` trained, per system (its ``N``): ``benchmarks/results/seq_topology.md`` part 1 (forward + backward +
Adam at batch 256, one thread, median of 5 interleaved rounds). The recipe's larger batches (6,250 / 1,000) are
not credited, which can only overestimate."""
PENALTY_FACTOR = 1.5
"""Training-time factor of the loss levers over plain imitation (``benchmarks/results/feasibility_loss_*.md``
measured 0.6-2.8x on five-epoch runs; not measured in a study)."""

_STAGE = re.compile(r"^(?P<sys>\w+): (?P<kind>generate|train|evaluate) (?P<what>\S+)(?: \((?P<n>\d+)\))?$")


def rates(results: Path) -> dict:
    """Measured rates of the ``full`` study in ``results``: ``{"generate": {system: s/sample}, "train":
    {(system, policy): s/sample-epoch}, "evaluate": {(system, policy): s/rollout-plant}}``."""
    rows = json.loads((results / "stages.json").read_text())
    cfg = json.loads((results / "study.json").read_text())["config"]
    per_sys = {s["system"]: s for s in cfg["systems"]}
    acc: dict = {"generate": {}, "train": {}, "evaluate": {}}
    for r in rows:
        m = _STAGE.match(r["stage"])
        if not m or r["status"] != "done":
            continue
        sys_, kind, what = m["sys"], m["kind"], m["what"]
        wall = r["wall_s"] + r.get("interrupted_s", 0.0) + UNRECORDED_S.get(r["stage"], 0.0)
        if kind == "generate":
            key, units = sys_, int(m["n"])
        else:
            policy = what.split("_")[0]
            key = (sys_, policy)
            if kind == "train":
                run = json.loads((results / "runs" / sys_ / what / "run.json").read_text())
                units = run["n_train"] * run["epochs_run"]
            else:
                st = per_sys[sys_]
                ev = st.get("evaluate") or st  # (results/ of the flat config layout before SystemStudy.evaluate)
                seed = int(what.rsplit("_s", 1)[1])
                dist = ev.get("disturbance", True) and (st.get("disturbance_seeds") is None
                                                        or seed in st["disturbance_seeds"])
                units = ev["rollouts"] * (2 if dist else 1)
        w, u = acc[kind].get(key, (0.0, 0))
        acc[kind][key] = (w + wall, u + units)
    return {k: {key: w / u for key, (w, u) in v.items()} for k, v in acc.items()}


def rnn_factor(st, seed: int = 0) -> float:
    """Time factor of ``st``'s Seq-AMPC runs on the stacked rate of ``results/``: ``1 / TOPOLOGY_SPEEDUP`` for the
    paper topology, 1 for the stacked one."""
    from seqampc.policies import RNNConfig

    topology = RNNConfig(**st.train_config("rnn", 1.0, seed).policy_config).topology
    return 1.0 / TOPOLOGY_SPEEDUP[st.system] if topology == "paper" else 1.0


def estimate(preset, results: Path) -> dict:
    """``{system: {"generate", "generate_sped_up", "train", "evaluate"}}`` in seconds, and ``"total"`` /
    ``"total_sped_up"``, for the :class:`~seqampc.study.StudyConfig` ``preset``."""
    from seqampc.study.runner import _anchor_system, _system

    rt = rates(results)
    out: dict = {}
    for st in preset.systems:
        s = st.system
        n_gen = st.n_train + st.n_val + st.n_test
        if st.anchor_protocol and _anchor_system(_system(st)) is not None:
            n_gen += st.n_test
        gen = n_gen * rt["generate"][s]
        train = evaluate = 0.0
        protocols = 2 if st.anchor_protocol else 1
        jobs = [("mlp", 1.0, False), ("rnn", 1.0, False)] + [("rnn", f, False) for f in st.fractions if f != 1.0]
        jobs += [("rnn", 1.0, True)] if st.improved and (st.improved_trains or not st.dagger) else []
        for seed in st.seeds or preset.seeds:
            plants = 2 if st.eval_config(seed).disturbance else 1
            for pol, frac, imp in jobs:
                tc = st.train_config(pol, frac, seed, improved=imp)
                topo = rnn_factor(st, seed) if pol == "rnn" else 1.0
                train += (st.n_train * frac * tc.epochs * rt["train"][(s, pol)] * topo
                          * (PENALTY_FACTOR if imp else 1.0))
                if not (imp and st.dagger):  # (a DAgger start is evaluated through its last round)
                    evaluate += protocols * st.eval_config(seed).rollouts * plants * rt["evaluate"][(s, pol)]
            if st.dagger:
                d = dagger(st, seed, rt)
                gen, train = gen + d["generate"], train + d["train"]
                evaluate += d["evaluate"] + protocols * st.eval_config(seed).rollouts * plants * rt["evaluate"][
                    (s, "rnn")]  # its last round's evaluations
        out[s] = {"generate": gen, "generate_sped_up": gen / EXPERT_SPEEDUP[s], "train": train, "evaluate": evaluate}
    out["total"] = sum(v["generate"] + v["train"] + v["evaluate"] for v in out.values())
    out["total_sped_up"] = sum(v["generate_sped_up"] + v["train"] + v["evaluate"]
                               for k, v in out.items() if isinstance(v, dict))
    return out


def dagger(st, seed: int, rt: dict) -> dict:
    """``{"generate", "train", "evaluate"}`` seconds of the DAgger rounds of ``st`` (module docstring)."""
    a, s = st.dagger_config(seed), st.system
    states = a.max_states or a.rollouts  # (0, every collected state: one per rollout counted, a lower bound)
    epochs = sum(a.epochs * (st.n_train + states * k) for k in range(1, a.rounds + 1))
    rollouts = a.rounds * a.rollouts * 2 * (2 if a.disturbed else 1) * (2 if a.evaluate else 1)
    return {"generate": a.rounds * states * rt["generate"][s],
            "train": epochs * rt["train"][(s, "rnn")] * rnn_factor(st, seed),
            "evaluate": rollouts * rt["evaluate"][(s, "rnn")]}


def table(est: dict) -> str:
    lines = ["| system | generate [h] (with the expert's speed-up) | train [h] | evaluate [h] |", "|---|---|---|---|"]
    for s, v in est.items():
        if isinstance(v, dict):
            lines.append(f"| {s} | {v['generate'] / 3600:.2f} ({v['generate_sped_up'] / 3600:.2f}) | "
                         f"{v['train'] / 3600:.2f} | {v['evaluate'] / 3600:.2f} |")
    lines.append(f"| total | {est['total'] / 3600:.1f} h ({est['total_sped_up'] / 3600:.1f} h with the speed-up) "
                 f"| | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("preset")
    ap.add_argument("--results", default=str(Path(__file__).resolve().parents[1] / "results"))
    args = ap.parse_args(argv)
    from seqampc.study import PRESETS

    if args.preset not in PRESETS:
        print(f"error: unknown study preset {args.preset!r}; choose one of {', '.join(PRESETS)}", file=sys.stderr)
        return 2
    print(table(estimate(PRESETS[args.preset], Path(args.results))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
