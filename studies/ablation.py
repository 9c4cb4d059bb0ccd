"""The ablation of issue #12: which lever makes the safety wrapper accept the learned proposals.

    python studies/ablation.py [--out study_ablation] [--results results] [--systems S ...] [--seeds K ...]
    python studies/ablation.py --report-only results

One command reruns everything: for every system of :data:`BUDGET` it generates the datasets (baseline and margin
expert), trains Seq-AMPC for every configuration and seed, evaluates every run (nominal and disturbed plant, a
fixed test set, evaluation seed 0 for every configuration, so every configuration sees the same starts and
disturbances), picks the best combination of levers by :func:`choose_best` (a rule, not by hand), trains and
evaluates it, and renders ``RESULTS/ABLATION.md``. It drives the public API of the stages (``data.generate``,
``training.train``, ``evaluation.evaluate``; ``seqampc augment`` / ``seqampc aggregate`` through the CLI) and skips
every stage whose artefact is current (``seqampc.artefacts.is_current``, the study's currency test; timed by its stage
log), so a rerun after a crash or kill continues where it stopped; ``--systems`` splits the work over processes
(each system has its own stage log ``OUT/stages_<system>.json``).

Outputs: ``OUT/`` (datasets, runs, evaluations; not committed) and, committed, ``RESULTS/ablation/<system>/
<config>/seed<k>.json`` (one small JSON per configuration and seed: the metrics of the evaluation with command,
date, machine, commit and the budget), ``RESULTS/ablation/<system>/stages.json`` (wall time of every stage) and
``RESULTS/ABLATION.md``. ``--report-only RESULTS`` re-renders ``ABLATION.md`` from the committed JSON files.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------------------------------- the budget


@dataclass(frozen=True)
class SystemBudget:
    """The fixed compute budget of one system: data sizes, training and evaluation settings, lever parameters.
    Every configuration of a system trains with the same ``train`` settings and is evaluated with ``evaluate``."""

    system: str
    seeds: tuple[int, ...]
    n_train: int
    n_val: int
    n_test: int
    train: dict
    """TrainConfig fields of every run (Seq-AMPC)."""
    evaluate: dict
    """EvalConfig fields of every evaluation (seed fixed to 0: the same starts for every configuration)."""
    primary: tuple[str, str]
    """(metric, "min" | "max") that decides whether a training lever helps (see :func:`choose_best`): nominal
    intervention steps on both systems, the metric the acceptance targets and a deployed controller are judged
    on (the first edition judged the quadcopter's levers on successor feasibility, which did not predict them)."""
    preset: str | None = None
    expert: dict = field(default_factory=dict)
    """ExpertConfig fields of the data generation (the margin configuration adds ``margin``)."""
    margin: dict = field(default_factory=dict)
    """ExpertConfig margin fields of the margin-expert configuration (``stage_margin``, ``terminal_eta``)."""
    feasibility: dict = field(default_factory=dict)
    """TrainConfig fields of the feasibility-aware loss configuration."""
    cost: dict = field(default_factory=dict)
    """TrainConfig fields of the value-aware (MPC cost) loss configuration (empty: not part of the budget)."""
    augment: dict = field(default_factory=dict)
    """``seqampc augment`` options (``copies``, ``tube_scale``)."""
    dagger: dict = field(default_factory=dict)
    """``seqampc aggregate`` options."""
    gamma: float = 0.5
    """gamma of the decrease gate."""
    extra_gammas: tuple[float, ...] = ()
    """Further gamma values of the decrease gate, each its own configuration ``gate_decrease_g<gamma>``."""
    gate_expert_rollouts: int = 20
    """Expert rollouts of the evaluations with another gate (the expert's cost ratio there is over these)."""
    decrease_valid: bool = False
    """Whether the shifted candidate meets the decrease bound on this system (benchmarks/results/gate_decrease.md:
    quadcopter yes, vehicles no); only then may the decrease gate enter the best combination."""
    workers: int = 1
    """Generation processes."""
    levers: tuple[str, ...] | None = None
    """The single-lever configurations this system runs (None: all of :func:`single_levers`); a smaller set states
    a smaller budget (the dynamic vehicle's: its expert and its evaluations cost several times the others')."""
    extra: tuple[tuple[str, ...], ...] = ()
    """Combinations measured beyond the rule (each a tuple of single-lever names, at most one gate): the rule adds
    levers that help alone, so it cannot see two levers that only help together; these rows show two such
    candidates with their numbers. They are labelled and never become the best combination."""


BUDGET: dict[str, SystemBudget] = {
    "kinematic_vehicle": SystemBudget(
        "kinematic_vehicle", seeds=(0, 1, 2), n_train=3000, n_val=400, n_test=500,
        train={"policy": "rnn", "epochs": 30, "patience": 20, "checkpoint_every": 5},
        evaluate={"rollouts": 200, "open_loop_points": 500, "expert_rollouts": 100, "disturbance": True},
        primary=("intervention_steps", "min"),
        margin={"stage_margin": 0.05},
        feasibility={"feasibility_weight": 1.0, "terminal_weight": 1.0, "feasibility_margin": 0.05},
        augment={"copies": 1, "tube_scale": 0.5, "stages": "all"},
        cost={"cost_weight": 1.0},
        dagger={"rounds": 2, "rollouts": 32, "max_states": 500, "epochs": 10},
        decrease_valid=False, extra=(("margin", "feasibility", "augment"),)),
    "quadcopter": SystemBudget(
        "quadcopter", seeds=(0, 1, 2), n_train=5000, n_val=500, n_test=500, preset="compact",
        expert={"max_iter": 36},
        train={"policy": "rnn", "epochs": 40, "patience": 20, "checkpoint_every": 5},
        evaluate={"rollouts": 200, "open_loop_points": 500, "expert_rollouts": 50, "disturbance": True},
        primary=("intervention_steps", "min"),
        margin={"stage_margin": 0.05, "terminal_eta": 0.1},
        feasibility={"feasibility_weight": 1.0, "terminal_weight": 1.0, "feasibility_margin": 0.05},
        cost={"cost_weight": 1.0},
        augment={"copies": 1, "tube_scale": 0.5, "stages": "all"},
        dagger={"rounds": 2, "rollouts": 32, "max_states": 500, "epochs": 10},
        extra_gammas=(0.1,), decrease_valid=True,
        extra=(("feasibility", "dagger", "gate_decrease_g0.1"),
               ("margin", "feasibility", "cost", "augment", "gate_decrease_g0.1"))),
    "dynamic_vehicle": SystemBudget(
        "dynamic_vehicle", seeds=(0, 1, 2), n_train=3000, n_val=400, n_test=300, expert={"max_iter": 60},
        train={"policy": "rnn", "epochs": 30, "patience": 20, "checkpoint_every": 5},
        evaluate={"rollouts": 100, "open_loop_points": 300, "expert_rollouts": 20, "disturbance": True},
        primary=("intervention_steps", "min"),
        feasibility={"feasibility_weight": 1.0, "terminal_weight": 1.0, "feasibility_margin": 0.05},
        levers=("baseline", "feasibility", "gate_leq"), decrease_valid=False),
}
"""The stated budget (2-core CPU machine shared with other jobs; everything in about two hours)."""

THRESHOLD_POINTS = 2.0
"""A lever helps only if it moves the primary metric by more than this many percentage points and more than the
pooled seed standard deviation (see :func:`choose_best`)."""


@dataclass(frozen=True)
class Config:
    """One configuration: which data, which loss, which gate."""

    name: str
    levers: tuple[str, ...]
    margin: bool = False
    augment: bool = False
    dagger: bool = False
    train: dict = field(default_factory=dict)
    gate: str = "strict"
    gamma: float = 1.0
    runs_of: str | None = None
    """Evaluate the runs of this configuration (gate variants need no retraining)."""
    expert_rollouts: int | None = None
    """Expert rollouts of its evaluations (None: the budget's). The gate variants run fewer: the wrapped expert's
    closed loop is cached per gate, and the acceptance check takes the expert's target rate from the baseline."""
    beyond_rule: bool = False
    """A combination of :attr:`SystemBudget.extra`: measured and shown, never chosen by the rule."""

    def signature(self) -> tuple:
        return (self.margin, self.augment, self.dagger, tuple(sorted(self.train.items())), self.gate, self.gamma)

    def folder(self) -> str:
        """Folder name of its runs and evaluations: the name, or for the combination the name and a hash of what
        it combines (a combination chosen anew never reuses a run of another one)."""
        if self.name != "best":
            return self.name
        from seqampc.utils.identity import stable_hash

        return f"best_{stable_hash(list(self.signature()), 8)}"


def single_levers(b: SystemBudget) -> list[Config]:
    """The baseline and each lever alone (those of ``b.levers`` when it names them)."""
    cfgs = [
        Config("baseline", ()),
        Config("margin", ("margin data",), margin=True),
        Config("mae", ("MAE loss",), train={"loss": "mae"}),
        Config("feasibility", ("feasibility loss",), train=dict(b.feasibility)),
        *([Config("cost", ("cost loss",), train=dict(b.cost))] if b.cost else []),
        Config("augment", ("augmentation",), augment=True),
        Config("dagger", ("DAgger",), dagger=True),
        Config("gate_leq", ("gate leq",), gate="leq", runs_of="baseline", expert_rollouts=b.gate_expert_rollouts),
        Config("gate_decrease", (f"gate decrease (gamma {b.gamma:g})",), gate="decrease", gamma=b.gamma,
               runs_of="baseline", expert_rollouts=b.gate_expert_rollouts),
        *[Config(f"gate_decrease_g{g:g}", (f"gate decrease (gamma {g:g})",), gate="decrease", gamma=g,
                 runs_of="baseline", expert_rollouts=b.gate_expert_rollouts) for g in b.extra_gammas],
    ]
    return cfgs if b.levers is None else [c for c in cfgs if c.name in b.levers]


# ------------------------------------------------------------------------------------- the best-combination rule


def _mean_std(vals: list[float]) -> tuple[float, float, int]:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return math.nan, math.nan, 0
    m = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return m, sd, len(vals)


def merge(name: str, parts: list[Config], beyond_rule: bool = False) -> Config:
    """One configuration doing what every config in ``parts`` does: their levers in order, their data and DAgger
    flags, their training fields, and the gate of the one gate among them (the strict gate without one)."""
    gates = [c for c in parts if c.runs_of is not None]
    if len(gates) > 1:
        raise ValueError(f"combination {tuple(c.name for c in parts)}: more than one gate")
    g = gates[0] if gates else None
    train: dict = {}
    for c in parts:
        if c.runs_of is None:
            train.update(c.train)
    return Config(name, tuple(lv for c in parts for lv in c.levers), margin=any(c.margin for c in parts),
                  augment=any(c.augment for c in parts), dagger=any(c.dagger for c in parts), train=train,
                  gate=g.gate if g else "strict", gamma=g.gamma if g else 1.0,
                  expert_rollouts=g.expert_rollouts if g else None, beyond_rule=beyond_rule)


def combination(b: SystemBudget, names: tuple[str, ...]) -> Config:
    """The configuration combining the single levers ``names`` (at most one gate), marked ``beyond_rule``."""
    cfgs = {c.name: c for c in single_levers(b)}
    return merge("+".join(names), [cfgs[n] for n in names], beyond_rule=True)


def training_levers(b: SystemBudget) -> list[Config]:
    """The single levers that train (data, loss, DAgger), without the baseline and the gates."""
    return [c for c in single_levers(b) if c.runs_of is None and c.name != "baseline"]


def under_gate(lever: Config, gate: Config) -> Config:
    """``lever``'s runs evaluated with ``gate``'s cost test (name ``<lever>+<gate>``; no training). Its signature is
    that of the combination of the two, so a best combination of one training lever and a gate reuses it."""
    return Config(f"{lever.name}+{gate.name}", lever.levers + gate.levers, margin=lever.margin,
                  augment=lever.augment, dagger=lever.dagger, train=dict(lever.train), gate=gate.gate,
                  gamma=gate.gamma, runs_of=lever.name, expert_rollouts=gate.expert_rollouts)


def source_of(cfg: Config) -> Config:
    """The configuration whose runs ``cfg`` evaluates: itself, or for a gate or ``<lever>+<gate>`` configuration
    the one it names in ``runs_of`` with the strict gate (same data, loss and DAgger: the same runs)."""
    return cfg if cfg.runs_of is None else dataclasses.replace(cfg, name=cfg.runs_of, gate="strict", gamma=1.0)


def _judge(b: SystemBudget, name: str, recs: list[dict], ref: list[dict], metric: str, sense: str,
           against: str, cfg: Config) -> dict:
    """One decision row: does ``recs`` beat ``ref`` on ``metric`` by more than the threshold, safely?"""
    mb, sb, _ = _mean_std([metric_of(r, metric) for r in ref])
    ml, sl, n = _mean_std([metric_of(r, metric) for r in recs])
    gain = (mb - ml) if sense == "min" else (ml - mb)
    need = max(THRESHOLD_POINTS, math.sqrt((sb ** 2 + sl ** 2) / 2))
    safe = all(metric_of(r, "wrapped_safe") == 100.0 and metric_of(r, "wrapped_safe_disturbed") in (100.0, None)
               for r in recs)
    valid = not (cfg.gate == "decrease" and not b.decrease_valid)
    why = ("" if valid else "decrease gate not valid on this system (the candidate misses the bound)") or (
        "" if safe else "a wrapped rollout was unsafe")
    return {"config": name, "metric": metric, "against": against, "baseline": mb, "value": ml, "gain": gain,
            "need": need, "n": n, "helps": bool(gain > need and safe and valid), "note": why}


def choose_gate(b: SystemBudget, results: dict[str, list[dict]]) -> tuple[Config | None, list[dict]]:
    """The gate of the best combination, judged on the baseline's runs: among the valid gates that lower the mean
    nominal intervention steps by more than the threshold (see :func:`choose_best`), the one that lowers them
    most; None (the strict gate) if none does. Returns the gate and one decision row per gate measured."""
    base = results.get("baseline") or []
    rows, best = [], None
    for cfg in single_levers(b):
        if cfg.runs_of is None or not results.get(cfg.name) or not base:
            continue
        row = _judge(b, cfg.name, results[cfg.name], base, "intervention_steps", "min", "baseline", cfg)
        rows.append(row)
        if row["helps"] and (best is None or row["gain"] > best[0]):
            best = (row["gain"], cfg)
    return (best[1] if best else None), rows


def choose_best(b: SystemBudget, results: dict[str, list[dict]]) -> tuple[Config, list[dict]]:
    """The best combination from the single-lever results ``results[config] = [seed record, ...]``.

    Rule, in two steps, each judged on the mean over seeds against a reference, a lever "helps" iff it beats the
    reference by more than ``THRESHOLD_POINTS`` and more than the pooled seed standard deviation, with every seed's
    wrapped closed loop 100% safe on both plants:

    1. **the gate** (:func:`choose_gate`): on the baseline's runs, the valid gate (the decrease gate only where
       ``b.decrease_valid``) that lowers the nominal intervention steps most;
    2. **the training levers** (margin data, a loss, augmentation, DAgger), each judged on ``b.primary`` *with the
       chosen gate*: its runs evaluated with that gate (``under_gate``, records ``<lever>+<gate>``) against the
       baseline's runs with that gate, so a lever is kept for what it does to the controller that is deployed.

    The combination is the chosen gate plus every training lever that helps. Levers without results (not run) are
    skipped. Returns the configuration and one decision row per lever (gates first)."""
    gate, rows = choose_gate(b, results)
    key, sense = b.primary
    ref_name = gate.name if gate else "baseline"
    ref = results.get(ref_name) or []
    chosen: list[Config] = []
    for cfg in training_levers(b):
        name = under_gate(cfg, gate).name if gate else cfg.name
        if not results.get(name) or not ref:
            continue
        row = _judge(b, name, results[name], ref, key, sense, ref_name, cfg)
        rows.append(row)
        if row["helps"]:
            chosen.append(cfg)
    return merge("best", chosen + ([gate] if gate else [])), rows


# ---------------------------------------------------------------------------------------- metrics of a record


_METRICS = {
    "successor_feasible": ("open_loop", "successor_feasible_pct"),
    "feasible": ("open_loop", "feasible_pct"),
    "naive_safe": ("closed_loop", "naive_safe_pct"),
    "wrapped_safe": ("closed_loop", "wrapped_safe_pct"),
    "wrapped_safe_disturbed": ("closed_loop_disturbed", "wrapped_safe_pct"),
    "intervention_steps": ("closed_loop", "intervention_steps_pct"),
    "intervention_rollouts": ("closed_loop", "intervention_rollouts_pct"),
    "intervention_steps_disturbed": ("closed_loop_disturbed", "intervention_steps_pct"),
    "target_wrapped": ("closed_loop", "target_reached_pct"),
    "target_naive": ("closed_loop", "naive_target_reached_pct"),
    "target_expert": ("closed_loop", "expert", "target_reached_pct"),
    "target_wrapped_disturbed": ("closed_loop_disturbed", "target_reached_pct"),
    "cost_ratio": ("closed_loop", "cost_ratio", "mean"),
    "reason_state": ("closed_loop", "reasons_pct", "state"),
    "reason_terminal": ("closed_loop", "reasons_pct", "terminal"),
    "reason_cost": ("closed_loop", "reasons_pct", "cost"),
}


def metric_of(rec: dict, name: str):
    """A metric of a seed record (None where it was not measured)."""
    d = rec.get("metrics", {})
    for k in _METRICS[name]:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return float(d) if isinstance(d, (int, float)) and d is not None else None


def record(system: str, cfg: Config, seed: int, metrics: dict, budget: SystemBudget, stage_s: dict,
           command: str) -> dict:
    """The committed per-seed JSON: the evaluation's numbers (open loop, both closed loops, training), the
    configuration, the budget and the provenance."""
    from seqampc.utils.provenance import provenance

    keep = ("open_loop", "closed_loop", "closed_loop_disturbed", "training", "eval_config", "n_parameters")
    return {"system": system, "config": cfg.name, "levers": list(cfg.levers), "seed": seed,
            "configuration": dataclasses.asdict(cfg), "budget": dataclasses.asdict(budget),
            "metrics": {k: metrics[k] for k in keep if k in metrics}, "stage_s": stage_s,
            "command": command, "provenance": provenance(seed)}


# ------------------------------------------------------------------------------------------------ the stages


def augment_job(b: SystemBudget, base: Path):
    """``(out, seqampc augment arguments, the AugmentConfig they make)`` of ``base``'s augmented set (seed 0)."""
    from seqampc.data.augment import AugmentConfig

    a = b.augment
    out = base.with_name(f"{base.name}_aug_c{a['copies']}_s{a['tube_scale']:g}_{a['stages']}")
    cmd = ["augment", "--data", str(base), "--out", str(out), "--copies", str(a["copies"]),
           "--tube-scale", str(a["tube_scale"]), "--stages", a["stages"], "--seed", "0"]
    return out, cmd, AugmentConfig(copies=a["copies"], tube_scale=a["tube_scale"], stages=a["stages"], seed=0)


def dagger_job(b: SystemBudget, seed: int, start: Path, data: Path, va: Path, run: Path):
    """``(seqampc aggregate arguments, the AggregateConfig they make)`` of the DAgger rounds from ``start``."""
    from seqampc.aggregation import AggregateConfig

    cmd = ["aggregate", "--run", str(start), "--data", str(data), "--val", str(va), "--out", str(run),
           "--seed", str(seed), "--workers", str(b.workers),
           *[a for k, v in b.dagger.items() for a in (f"--{k.replace('_', '-')}", str(v))]]
    return cmd, AggregateConfig(**b.dagger, seed=seed, workers=b.workers, progress=False)


class Ablation:
    """The stages of one system in ``out`` (datasets, runs, evaluations), each skipped when current."""

    def __init__(self, b: SystemBudget, out: Path, results: Path, say=print, progress: bool = False,
                 tag: str = "") -> None:
        from seqampc import design, systems
        from seqampc.artefacts import is_current
        from seqampc.study.runner import _Stages

        self.b, self.out, self.results, self.say, self.progress = b, Path(out), Path(results), say, progress
        self.system = systems.make(b.system, preset=b.preset)
        # one stage log per process (--configs splits a system over processes): stages_<system>[_<configs>].json
        self.stages = _Stages(self.out / f"stages_{b.system}{'_' + tag if tag else ''}.json", say)
        done = is_current("design", design.artefact_path(self.system), design.identity(self.system))
        self.design = self.stages.run(f"{b.system}: design", lambda: design.get(self.system), skip=done) \
            or design.get(self.system)
        self.data = self.out / "data" / b.system
        self.command = " ".join(shlex.quote(a) for a in ["python", "studies/ablation.py", *sys.argv[1:]])

    def train_fields(self) -> set[str]:
        from seqampc.training import TrainConfig

        return {f.name for f in dataclasses.fields(TrainConfig)}

    def available(self, cfg: Config) -> str:
        """'' if the configuration can run at this commit, else why not."""
        missing = sorted(set(cfg.train) - self.train_fields())
        if missing:
            return f"TrainConfig has no field {', '.join(missing)} at this commit"
        for flag, cmd in ((cfg.augment, "augment"), (cfg.dagger, "aggregate")):
            if flag and not _has_command(cmd):
                return f"no `seqampc {cmd}` command at this commit"
        return ""

    def dataset(self, split: str, n: int, margin: bool) -> Path:
        from seqampc import data
        from seqampc.artefacts import is_current
        from seqampc.expert import ExpertConfig

        name = split + ("_margin" if margin else "")
        expert = ExpertConfig(**self.b.expert, **(self.b.margin if margin else {}))
        path = self.data / name
        ident = data.dataset_identity(self.system, self.design, expert, seed=0, split=split)
        self.stages.run(f"{self.b.system}: generate {name} ({n})",
                        lambda: data.generate(self.system, n, path, seed=0, split=split, workers=self.b.workers,
                                              expert_config=expert, design=self.design, progress=self.progress),
                        skip=is_current("dataset", path, ident, samples=n))
        return path

    def augmented(self, base: Path, seed: int) -> Path:
        """``seqampc augment`` of ``base`` (one augmented set per base dataset; seed 0)."""
        from seqampc.artefacts import is_current
        from seqampc.data.augment import augment_identity

        out, cmd, cfg = augment_job(self.b, base)
        self.stages.run(f"{self.b.system}: augment {base.name}", lambda: _seqampc(cmd),
                        skip=is_current("dataset", out, lambda: augment_identity(base, cfg)))
        return out

    def train_config(self, cfg: Config, seed: int):
        from seqampc.training import TrainConfig

        return TrainConfig(**{**self.b.train, **cfg.train}, seed=seed, device="cpu", progress=self.progress)

    def run(self, cfg: Config, seed: int) -> Path:
        """Train (or find current) the run of ``cfg`` and ``seed``; returns the run folder."""
        from seqampc.artefacts import is_current
        from seqampc.training import run_identity, train

        b = self.b
        tr = self.dataset("train", b.n_train, cfg.margin)
        va = self.dataset("val", b.n_val, cfg.margin)
        data = [tr, self.augmented(tr, seed)] if cfg.augment else tr
        run = self.out / "runs" / b.system / cfg.folder() / f"s{seed}"
        tcfg = self.train_config(cfg, seed)
        if cfg.dagger:
            return self.dagger(cfg, seed, data, va, run, tcfg)
        self.stages.run(f"{b.system}: train {cfg.folder()} s{seed}", lambda: train(tcfg, data, va, run),
                        skip=is_current("run", run, lambda: run_identity(tcfg, data, va)))
        return run

    def dagger(self, cfg: Config, seed: int, data, va: Path, run: Path, tcfg) -> Path:
        """``seqampc aggregate``: DAgger rounds from the trained run of the same data and loss (warm start)."""
        from seqampc.artefacts import is_current
        from seqampc.artefacts.aggregation import aggregation_identity

        # the same data and loss without DAgger (and with the strict gate, which training does not see): a run
        base = dataclasses.replace(cfg, dagger=False, gate="strict", gamma=1.0, beyond_rule=False)
        same = next((c for c in single_levers(self.b) if c.signature() == base.signature()), None)
        start = self.run(dataclasses.replace(base, name=same.name) if same else base, seed)
        first = data[0] if isinstance(data, list) else data  # aggregate retrains on one dataset + its rounds
        cmd, acfg = dagger_job(self.b, seed, start, first, va, run)
        self.stages.run(f"{self.b.system}: dagger {cfg.folder()} s{seed}", lambda: _seqampc(cmd),
                        skip=is_current("aggregation", run, lambda: aggregation_identity(acfg, start, first, va),
                                        rounds=acfg.rounds))
        return run / f"round_{acfg.rounds}" / "run"

    def evaluate(self, cfg: Config, seed: int, run: Path) -> dict:
        from seqampc.artefacts import is_current
        from seqampc.evaluation import EvalConfig, evaluate, evaluation_identity

        b = self.b
        test = self.dataset("test", b.n_test, False)
        ev = dict(b.evaluate, **({} if cfg.expert_rollouts is None else {"expert_rollouts": cfg.expert_rollouts}))
        ecfg = EvalConfig(**ev, gate=cfg.gate, gamma=cfg.gamma, seed=0, figures=False, progress=self.progress)
        edir = self.out / "eval" / b.system / cfg.folder() / f"s{seed}"
        self.stages.run(f"{b.system}: evaluate {cfg.folder()} s{seed}",
                        lambda: evaluate(run, test, edir, ecfg),
                        skip=is_current("evaluation", edir, evaluation_identity(ecfg, run)))
        return json.loads((edir / "metrics.json").read_text())

    def config(self, cfg: Config) -> list[dict]:
        """Every seed of ``cfg``: train, evaluate, write its committed JSON; returns the seed records."""
        why = self.available(cfg)
        dst = self.results / "ablation" / self.b.system / cfg.name
        if why:
            self.say(f"[skip] {self.b.system}: {cfg.name}: {why}")
            dst.mkdir(parents=True, exist_ok=True)
            _write(dst / "unavailable.json", {"config": cfg.name, "levers": list(cfg.levers), "reason": why})
            return []
        (dst / "unavailable.json").unlink(missing_ok=True)
        recs = []
        for seed in self.b.seeds:
            src = source_of(cfg)
            run = self.run(src, seed)
            m = self.evaluate(cfg, seed, run)
            st = {r["stage"]: r["wall_s"] for r in self.stages.rows}
            times = {k: st.get(f"{self.b.system}: {k} {n} s{seed}") for k, n in
                     (("train", src.folder()), ("dagger", src.folder()), ("evaluate", cfg.folder()))}
            budget = dataclasses.replace(self.b, seeds=BUDGET[self.b.system].seeds) if self.b.system in BUDGET \
                else self.b  # the whole budget, also when --seeds ran a part of it
            rec = record(self.b.system, cfg, seed, m, budget, {k: v for k, v in times.items() if v is not None},
                         self.command)
            _write(dst / f"seed{seed}.json", rec)
            recs.append(rec)
        rows = [r for f in sorted(self.out.glob(f"stages_{self.b.system}*.json")) for r in json.loads(f.read_text())]
        _write(self.results / "ablation" / self.b.system / "stages.json", rows)
        return recs

    def all(self, only: list[str] | None = None) -> None:
        """Every single-lever configuration (or those in ``only``), then, unless ``only``, the training levers'
        runs with the chosen gate (:func:`choose_gate`) and the best combination."""
        results = {}
        for cfg in single_levers(self.b):
            if only is None or cfg.name in only:
                results[cfg.name] = self.config(cfg)
        if only is not None and "best" not in only:
            return
        results = {name: recs for name, recs in load_results(self.results).get(self.b.system, {})
                   .get("configs", {}).items() if name != "best"} | {k: v for k, v in results.items() if v}
        gate, _ = choose_gate(self.b, results)
        gated = [under_gate(c, gate) for c in training_levers(self.b)] if gate else []
        for cfg in gated:
            if results.get(cfg.runs_of):
                results[cfg.name] = self.config(cfg)
        best, rows = choose_best(self.b, results)
        known = single_levers(self.b) + gated
        same = next((c for c in known if c.signature() == best.signature()), None)
        _write(self.results / "ablation" / self.b.system / "decision.json",
               {"best": dataclasses.asdict(best), "rows": rows, "same_as": same.name if same else None})
        for names in self.b.extra:
            self.config(combination(self.b, names))
        if same is None or not results.get(same.name):
            self.config(best)
            return
        dst = self.results / "ablation" / self.b.system / "best"  # already measured: its records, relabelled
        for old in dst.glob("seed*.json"):
            old.unlink()
        for rec in results[same.name]:
            _write(dst / f"seed{rec['seed']}.json", rec | {"config": "best", "levers": list(best.levers),
                                                           "same_as": same.name})


def _has_command(name: str) -> bool:
    exe = Path(sys.executable).parent / "seqampc"
    return subprocess.run([str(exe), name, "--help"], capture_output=True, check=False).returncode == 0


def _seqampc(args: list[str]) -> None:
    exe = Path(sys.executable).parent / "seqampc"
    r = subprocess.run([str(exe), *args, "--quiet"], check=False)
    if r.returncode != 0:
        raise SystemExit(f"error: seqampc {' '.join(args)} failed with status {r.returncode}")


def _write(path: Path, obj) -> None:
    from seqampc.utils.io import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=1, default=str) + "\n")


# ------------------------------------------------------------------------------------------------ ABLATION.md


_COLUMNS = [  # (header, metric(s)); two metrics share a cell as "a / b"
    ("succ. feas. [%]", ("successor_feasible",)),
    ("naive safe [%]", ("naive_safe",)),
    ("wrapped safe nom. / dist. [%]", ("wrapped_safe", "wrapped_safe_disturbed")),
    ("interv. steps [%]", ("intervention_steps",)),
    ("interv. rollouts [%]", ("intervention_rollouts",)),
    ("target wrapped / naive / expert [%]", ("target_wrapped", "target_naive", "target_expert")),
    ("cost ratio", ("cost_ratio",)),
    ("reasons state / term. / cost [%]", ("reason_state", "reason_terminal", "reason_cost")),
]
_DISTURBED = [("interv. steps, disturbed [%]", ("intervention_steps_disturbed",)),
              ("target wrapped, disturbed [%]", ("target_wrapped_disturbed",))]


def _fmt(vals: list, digits: int = 1) -> str:
    m, sd, n = _mean_std(vals)
    if n == 0:
        return "—"
    return f"{m:.{digits}f}" if n == 1 else f"{m:.{digits}f} ± {sd:.{digits}f}"


def _cell(recs: list[dict], metrics: tuple[str, ...]) -> str:
    digits = 2 if metrics == ("cost_ratio",) else 1
    return " / ".join(_fmt([metric_of(r, k) for r in recs], digits) for k in metrics)


def _n_line(recs: list[dict]) -> str:
    """Sample counts of one seed: open-loop points / rollouts / steps (expert rollouts, cost-ratio pairs)."""
    r = recs[0]["metrics"]
    cl = r.get("closed_loop", {})
    return (f"{r.get('open_loop', {}).get('n', '?')} / {cl.get('n', '?')} / {cl.get('n_steps', '?')} "
            f"(expert {cl.get('expert', {}).get('n', 0)}, cost {cl.get('cost_ratio', {}).get('n', 0)})")


def load_results(results: Path) -> dict[str, dict]:
    """``{system: {"configs": {name: [seed records]}, "unavailable": {name: reason}, "decision": ...,
    "stages": [...]}}`` from ``results/ablation/``."""
    out: dict[str, dict] = {}
    for sdir in sorted((Path(results) / "ablation").glob("*/")):
        entry = {"configs": {}, "unavailable": {}, "decision": None, "stages": []}
        for cdir in sorted(p for p in sdir.iterdir() if p.is_dir()):
            recs = [json.loads(f.read_text()) for f in sorted(cdir.glob("seed*.json"))]
            if recs:
                entry["configs"][cdir.name] = sorted(recs, key=lambda r: r["seed"])
            if (cdir / "unavailable.json").exists():
                entry["unavailable"][cdir.name] = json.loads((cdir / "unavailable.json").read_text())["reason"]
        for name in ("decision", "stages"):
            if (sdir / f"{name}.json").exists():
                entry[name] = json.loads((sdir / f"{name}.json").read_text())
        out[sdir.name] = entry
    return out


def _order(names) -> list[str]:
    """Single levers in budget order, then each ``<lever>+<gate>`` after them (in lever order), then ``best``."""
    known = list(dict.fromkeys(c.name for b in BUDGET.values() for c in single_levers(b)))

    def key(n: str):
        if n == "best":
            return (2, 0, "")
        lever, _, gate = n.partition("+")
        return (1 if gate else 0, known.index(lever) if lever in known else len(known), n)

    return sorted(names, key=key)


def _system_table(entry: dict) -> list[str]:
    head = ["config", "levers", "seeds", "n per seed: points / rollouts / steps"] + [h for h, _ in _COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in _order(entry["configs"]):
        recs = entry["configs"][name]
        levers = ", ".join(recs[0]["levers"]) or "none"
        seeds = f"{len(recs)} ({', '.join(str(r['seed']) for r in recs)})"
        mark = " (beyond the rule)" if recs[0].get("configuration", {}).get("beyond_rule") else ""
        cells = [name + mark, levers, seeds, _n_line(recs)] + [_cell(recs, m) for _, m in _COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _disturbed_table(entry: dict) -> list[str]:
    head = ["config"] + [h for h, _ in _DISTURBED]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in _order(entry["configs"]):
        lines.append("| " + " | ".join([name] + [_cell(entry["configs"][name], m) for _, m in _DISTURBED]) + " |")
    return lines


def acceptance(system: str, recs: list[dict], expert_recs: list[dict] | None = None) -> list[dict]:
    """The #12 acceptance targets for ``system`` checked on the seed records ``recs``: one row per target with
    ``target``, ``value`` (text), ``met`` and ``gap`` (how far, in the target's units; 0 when met). The expert's
    target rate comes from ``expert_recs`` (the baseline's, over the most expert rollouts) when given."""
    def per_seed(k):
        return [metric_of(r, k) for r in recs]

    def worst(vals, sense):
        vals = [v for v in vals if v is not None]
        return (max(vals) if sense == "max" else min(vals)) if vals else math.nan

    rows = []
    safe = per_seed("wrapped_safe") + per_seed("wrapped_safe_disturbed")
    w = worst(safe, "min")
    rows.append({"target": "wrapped safe 100% nominal and disturbed (every seed)", "value": f"min {w:.1f}%",
                 "met": w == 100.0, "gap": max(0.0, 100.0 - w)})
    steps = per_seed("intervention_steps")
    m, _, _ = _mean_std(steps)
    hi = worst(steps, "max")
    rows.append({"target": "intervention steps <= 30% (nominal, every seed)",
                 "value": f"mean {m:.1f}%, worst seed {hi:.1f}%", "met": hi <= 30.0, "gap": max(0.0, hi - 30.0)})
    if system == "quadcopter":
        sf = per_seed("successor_feasible")
        lo = worst(sf, "min")
        rows.append({"target": "Seq-AMPC successor feasibility >= 80% on every seed",
                     "value": "seeds " + ", ".join(f"{v:.1f}%" for v in sf), "met": lo >= 80.0,
                     "gap": max(0.0, 80.0 - lo)})
    else:
        tw, _, _ = _mean_std(per_seed("target_wrapped"))
        te, _, _ = _mean_std([metric_of(r, "target_expert") for r in (expert_recs or recs)])
        ratio = tw / te if te and te > 0 else math.nan
        rows.append({"target": "wrapped target reached >= 80% of the expert's rate (nominal)",
                     "value": f"{tw:.1f}% vs expert {te:.1f}% = {100 * ratio:.0f}% of it", "met": ratio >= 0.8,
                     "gap": max(0.0, 0.8 * te - tw)})
    return rows


def _targets_lines(system: str, entry: dict) -> list[str]:
    """Every configuration against the #12 targets (``acceptance``): how far each one is from each target, so the
    reader sees whether any measured configuration, chosen by the rule or not, meets them all."""
    names = [n for n in _order(entry["configs"]) if n != "best"]
    if not names:
        return []
    base = entry["configs"].get("baseline")
    heads = [a["target"] for a in acceptance(system, entry["configs"][names[0]], base)]
    lines = ["| config | " + " | ".join(heads) + " | targets met |", "|" + "---|" * (len(heads) + 2)]
    for n in names:
        rows = acceptance(system, entry["configs"][n], base)
        cells = [a["value"] + ("" if a["met"] else f" (missed by {a['gap']:.1f})") for a in rows]
        lines.append(f"| {n} | " + " | ".join(cells) + f" | {sum(a['met'] for a in rows)} of {len(rows)} |")
    return lines


def _budget_lines(entry: dict) -> list[str]:
    b = max((r for rs in entry["configs"].values() for r in rs), key=lambda r: r["provenance"]["date"])["budget"]
    t = b["train"]
    e = b["evaluate"]
    return [f"- data: {b['n_train']} train / {b['n_val']} val / {b['n_test']} test expert samples"
            f"{' (preset ' + b['preset'] + ')' if b.get('preset') else ''}, expert {b['expert'] or 'defaults'}; "
            f"margin expert {b['margin']}",
            f"- training: Seq-AMPC, {t.get('epochs')} epochs max (patience {t.get('patience')}), seeds "
            f"{', '.join(map(str, b['seeds']))}; lever settings: feasibility {b['feasibility']}, cost {b['cost']}, "
            f"augment {b['augment']}, DAgger {b['dagger']}",
            f"- evaluation: {e.get('rollouts')} closed-loop rollouts (nominal and disturbed), "
            f"{e.get('open_loop_points')} open-loop points, {e.get('expert_rollouts')} expert rollouts, evaluation "
            f"seed 0 for every configuration (the same starts and disturbances); decrease gate gamma {b['gamma']:g} "
            f"({'valid' if b['decrease_valid'] else 'not valid: the candidate misses the decrease bound'} here)",
            f"- primary metric of the rule: nominal `{b['primary'][0]}` ({b['primary'][1]})"]


def _decision_lines(entry: dict) -> list[str]:
    dec = entry.get("decision")
    if not dec:
        return ["(no decision yet: the single-lever configurations have not all finished)"]
    lines = ["| lever | metric | against | reference | lever | gain | needed | seeds | helps |", "|" + "---|" * 9]
    for r in dec["rows"]:
        helps = ("yes" if r["helps"] else "no") + (f" ({r['note']})" if r["note"] else "")
        lines.append(f"| {r['config']} | {r['metric']} | {r.get('against', 'baseline')} | {r['baseline']:.1f} | "
                     f"{r['value']:.1f} | {r['gain']:+.1f} | {r['need']:.1f} | {r['n']} | {helps} |")
    best = dec["best"]
    same = f" (identical to `{dec['same_as']}`, whose runs it reuses)" if dec.get("same_as") else ""
    lines += ["", f"Best combination: **{', '.join(best['levers']) or 'the baseline (no lever helps)'}**{same}."]
    return lines


def _stage_lines(entry: dict) -> list[str]:
    groups: dict[str, list[float]] = {}
    for r in entry.get("stages") or []:
        kind = r["stage"].split(": ", 1)[-1].split(" ")[0]
        groups.setdefault(kind, []).append(float(r["wall_s"]) + float(r.get("interrupted_s", 0.0)))
    if not groups:
        return []
    lines = ["| stage | count | total [s] | median [s] |", "|---|---|---|---|"]
    for kind, v in sorted(groups.items()):
        v = sorted(v)
        lines.append(f"| {kind} | {len(v)} | {sum(v):.0f} | {v[len(v) // 2]:.1f} |")
    return lines


def _why_lines(recs: list[dict]) -> list[str]:
    """What fails, measured: reasons over the intervention steps and the open-loop failure split."""
    def mean(k, *path):
        vals = []
        for r in recs:
            d = r["metrics"]
            for p in path:
                d = d.get(p, {}) if isinstance(d, dict) else {}
            vals.append(d.get(k) if isinstance(d, dict) else None)
        return _fmt(vals)

    return [f"- of the nominal intervention steps, {mean('state', 'closed_loop', 'reasons_pct')}% fail State, "
            f"{mean('terminal', 'closed_loop', 'reasons_pct')}% Term., {mean('cost', 'closed_loop', 'reasons_pct')}% "
            f"Cost (a step can fail several); the candidate itself passed its check at "
            f"{mean('candidate_ok_steps_pct', 'closed_loop')}% of steps",
            f"- open loop: {mean('state_fail_pct', 'open_loop')}% of proposals fail State, "
            f"{mean('terminal_fail_pct', 'open_loop')}% Term. at the test state"]


def render(results: Path) -> str:
    """The text of ``ABLATION.md`` from ``results/ablation/`` (the committed per-seed JSON files)."""
    res = load_results(results)
    lines = ["# Ablation of issue #12: proposals the safety wrapper accepts", "",
             "Generated by `python studies/ablation.py` (rerun everything, resumable) or "
             "`python studies/ablation.py --report-only results` (re-render from `results/ablation/`). Every cell is "
             "mean ± standard deviation over the training seeds (one value: one seed); *n per seed* gives the "
             "open-loop points / closed-loop rollouts / closed-loop steps each percentage is counted over (the "
             "expert's target rate over its expert rollouts, the cost ratio over the rollouts where both stayed "
             "safe). Closed-loop columns are the nominal plant unless marked; reasons are shares of the "
             "intervention steps. Policy: Seq-AMPC. Gate configurations (`gate_*`) evaluate the baseline's runs "
             "with another cost test, `<lever>+<gate>` a lever's runs with the chosen gate (no retraining).", ""]
    for system, entry in res.items():
        if not entry["configs"]:
            continue
        recs = [r for rs in entry["configs"].values() for r in rs]
        dates = sorted(r["provenance"]["date"] for r in recs)
        seen = lambda key: ", ".join(f"`{v}`" for v in sorted({key(r) for r in recs}))  # noqa: E731
        lines += [f"## {system}", "", f"Measured {dates[0]} to {dates[-1]} on "
                  f"{seen(lambda r: r['provenance']['machine'])} at commit(s) "
                  f"{seen(lambda r: r['provenance']['git_commit'])}, by {seen(lambda r: r['command'])} "
                  "(the work of one `python studies/ablation.py` split over processes).", "",
                  "Budget:", *_budget_lines(entry), "",
                  *_system_table(entry), "", "Disturbed plant:", "", *_disturbed_table(entry), ""]
        if entry["unavailable"]:
            lines += ["Not run at this commit:", *[f"- `{k}`: {v}" for k, v in sorted(entry["unavailable"].items())],
                      ""]
        lines += ["### Which levers help (the rule of `choose_best`)", "",
                  f"Two steps; in each, a lever *helps* iff it beats its reference by more than "
                  f"{THRESHOLD_POINTS:g} points and more than the pooled seed standard deviation (*needed*), "
                  f"with every wrapped rollout safe. First the gate: on the baseline's runs, the valid gate that "
                  f"lowers the nominal intervention steps most. Then each training lever, on the primary metric, "
                  f"with that gate: its runs evaluated with the chosen gate (`<lever>+<gate>`) against the "
                  f"baseline's runs with it (*against*). The best combination is the gate and every training "
                  f"lever that helps.", "", *_decision_lines(entry), ""]
        best = entry["configs"].get("best")
        if best:
            lines += ["### Acceptance targets (#12) with the best combination", "",
                      "| target | measured | met | missed by |", "|---|---|---|---|"]
            for a in acceptance(system, best, entry["configs"].get("baseline")):
                gap = "" if a["met"] else f"{a['gap']:.1f} points"
                lines.append(f"| {a['target']} | {a['value']} | {'yes' if a['met'] else 'no'} | {gap} |")
            lines += ["", "Why, measured (best combination):", *_why_lines(best), ""]
        tl = _targets_lines(system, entry)
        if tl:
            lines += ["### Every configuration against the targets", "",
                      "The same targets for every measured configuration (rule or not; gate variants and "
                      "`<lever>+<gate>` rows included), worst seed where the target is per seed:", "", *tl, ""]
        st = _stage_lines(entry)
        if st:
            lines += ["### Stage times", "", *st, ""]
    disc = ROOT / "studies" / "ablation_discussion.md"
    if disc.exists():
        lines += [disc.read_text().rstrip(), ""]
    return "\n".join(lines)


def report_section(results: Path) -> str:
    """The short "Improved controller" section of ``results/REPORT.md``: the best combination of each system beside
    its baseline (both at the ablation's budget), linked to ``ABLATION.md``; '' without ablation results."""
    res = load_results(results)
    rows = []
    for system, entry in res.items():
        for name in ("baseline", "best"):
            recs = entry["configs"].get(name)
            if recs:
                levers = ", ".join(recs[0]["levers"]) or "none"
                rows.append([system, name, levers, str(len(recs))] + [_cell(recs, m) for _, m in _COLUMNS[:6]])
    if not rows:
        return ""
    head = ["system", "config", "levers", "seeds"] + [h for h, _ in _COLUMNS[:6]]
    return "\n".join(["## Improved controller (ablation's best configuration)", "",
                      "Not the paper's protocol: Seq-AMPC at the ablation's smaller budget (its own datasets, "
                      "training and test sets), with the levers of issue #12 the ablation's rule chose; the "
                      "tables above stay computed with the strict gate. Details, every lever and the budget: "
                      "[ABLATION.md](ABLATION.md).", "",
                      "| " + " | ".join(head) + " |", "|" + "---|" * len(head),
                      *["| " + " | ".join(r) + " |" for r in rows], ""])


# ------------------------------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="study_ablation", help="working folder (datasets, runs, evaluations)")
    ap.add_argument("--results", default="results", help="folder of ablation/ and ABLATION.md (committed)")
    ap.add_argument("--systems", nargs="*", default=None, help=f"subset of {', '.join(BUDGET)}")
    ap.add_argument("--report-only", metavar="RESULTS", default=None,
                    help="only re-render RESULTS/ABLATION.md from RESULTS/ablation/")
    ap.add_argument("--configs", nargs="*", default=None,
                    help="only these configurations (names of single_levers, or best); default all, then best")
    ap.add_argument("--seeds", nargs="*", type=int, default=None,
                    help="only these training seeds (default the budget's)")
    ap.add_argument("--progress", action="store_true", help="progress bars")
    args = ap.parse_args(argv)
    if args.report_only is not None:
        res = Path(args.report_only)
        if not any((res / "ablation").glob("*/*/seed*.json")):
            print(f"error: no ablation/<system>/<config>/seed<k>.json under {res}; run the ablation first",
                  file=sys.stderr)
            return 2
        (res / "ABLATION.md").write_text(render(res))
        print(f"re-rendered {res / 'ABLATION.md'}")
        return 0
    bad = [s for s in args.systems or [] if s not in BUDGET]
    if bad:
        print(f"error: --systems {bad[0]!r} is not in the budget; choose from {', '.join(BUDGET)}", file=sys.stderr)
        return 2
    from seqampc.utils.threads import limit_threads

    with limit_threads(1):
        for name in args.systems or list(BUDGET):
            b = BUDGET[name]
            if args.seeds:
                b = dataclasses.replace(b, seeds=tuple(s for s in b.seeds if s in args.seeds))
            tag = "-".join((args.configs or []) + [f"s{s}" for s in args.seeds or []])
            Ablation(b, Path(args.out), Path(args.results), progress=args.progress, tag=tag).all(args.configs)
    res = Path(args.results)
    (res / "ABLATION.md").write_text(render(res))
    print(f"wrote {res / 'ABLATION.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
