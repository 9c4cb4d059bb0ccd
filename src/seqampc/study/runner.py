"""Run a :class:`~seqampc.study.presets.StudyConfig` stage by stage (each stage resumable and timed); the configs
of the stages are the presets' (``SystemStudy.expert_config``, ``train_config``, ``eval_config``).

Layout of ``OUT``::

    study.json                 the resolved config, seed list, provenance
    stages.json                every stage: name, wall time [s], status, machine, start date
    data/<system>/{train,val,test}   Zarr datasets (seqampc generate)
    data/<system>/test_anchor        the anchor preset's test scenarios (``anchor_protocol``, vehicles)
    runs/<system>/<policy>[_f<fraction>]_s<seed>     training runs (seqampc train)
    runs/<system>/rnn_improved_s<seed>               the improved Seq-AMPC (``SystemStudy.improved``)
    runs/<system>/rnn_improved_dagger_s<seed>        its DAgger rounds (``improved["dagger"]``; seqampc
                                                     aggregate): round_<k>/run, the last one evaluated
    eval/<system>/<run>                evaluations (seqampc evaluate), paper protocol
    eval/<system>/<run>_anchor         the same run under the anchor protocol (``anchor_protocol``)
    eval/<system>/<run>_repair<k>      Seq-AMPC runs with the repair step of k iterations (``repair``)
    REPORT.md, figures/        seqampc report over every eval directory
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from seqampc.policies.kinds import KIND_NAMES, RNN
from seqampc.study.presets import StudyConfig, SystemStudy
from seqampc.utils.io import atomic_write_text
from seqampc.utils.provenance import machine, provenance

__all__ = ["StudyResult", "plan_stages", "run_name", "run_study"]

_SPLIT_SEEDS = {"train": 1, "val": 2, "test": 3, "test_anchor": 4}


def run_name(policy: str, fraction: float, seed: int, improved: bool = False, dagger: bool = False) -> str:
    """``rnn_s0``, ``rnn_f0.25_s1``, ``rnn_improved_s2`` (``improved``: the improved Seq-AMPC),
    ``rnn_improved_dagger_s2`` (``dagger``: its DAgger rounds), ..."""
    f = "" if fraction == 1.0 else f"_f{fraction:g}"
    return f"{policy}{'_improved' if improved else ''}{'_dagger' if dagger else ''}{f}_s{seed}"


REPAIR_SUFFIX = "_repair"
"""``eval/<system>/<run>_repair<k>``: the run's evaluation with the repair step of ``k`` iterations
(:attr:`SystemStudy.repair`)."""
ANCHOR_SUFFIX = "_anchor"
"""``eval/<system>/<run>_anchor``: the run's evaluation under the anchor protocol; ``data/<system>/test_anchor``."""


class _Stages:
    def __init__(self, path: Path, say) -> None:
        self.path, self.say = path, say
        self.rows = json.loads(path.read_text()) if path.exists() else []
        self.seen: set[str] = set()

    def prune(self, prefix: str) -> None:
        """Drop the rows of ``prefix`` stages this run did not plan (e.g. a dataset size the preset no longer has)."""
        keep = [r for r in self.rows if not r["stage"].startswith(prefix) or r["stage"] in self.seen]
        if len(keep) != len(self.rows):
            self.rows = keep
            atomic_write_text(self.path, json.dumps(self.rows, indent=1))

    def run(self, name: str, fn: Callable[[], object], skip: bool = False):
        self.seen.add(name)
        if skip:
            self.say(f"[skip] {name} (already complete)")
            return None
        self.say(f"[stage] {name}")
        t0 = time.perf_counter()
        start = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        try:
            out = fn()
        except BaseException:
            self._add(name, time.perf_counter() - t0, "failed", start)
            raise
        dt = time.perf_counter() - t0
        self._add(name, dt, "done", start)
        self.say(f"[done]  {name} in {dt:.1f} s")
        return out

    def _add(self, name, dt, status, start) -> None:
        # time spent in interrupted earlier attempts of a resumable stage (their finished work was kept)
        before = sum(r.get("interrupted_s", 0.0) + (r["wall_s"] if r["status"] == "failed" else 0.0)
                     for r in self.rows if r["stage"] == name)
        self.rows = [r for r in self.rows if r["stage"] != name]
        row = {"stage": name, "wall_s": round(dt, 2), "status": status, "started": start, "machine": machine()}
        if before:
            row["interrupted_s"] = round(before, 2)
        self.rows.append(row)
        atomic_write_text(self.path, json.dumps(self.rows, indent=1))


@dataclass(frozen=True)
class StudyResult:
    """What :func:`run_study` returns: where the study's artefacts are (layout: the module docstring)."""

    out_dir: Path
    """The study folder ``OUT``."""
    report: Path | None
    """``OUT/REPORT.md`` (None when the report was not written: ``write_report=False``)."""
    evaluations: tuple[Path, ...]
    """The EVAL folders of every (system, policy, fraction, seed), in the order run."""
    stages: tuple[dict, ...]
    """The rows of ``OUT/stages.json`` (stage, wall time, status, machine, start date)."""


def _system(st: SystemStudy):
    from seqampc import systems

    return systems.make(st.system, preset=st.preset, **st.overrides)


def run_study(cfg: StudyConfig, out, *, device: str = "auto", progress: bool = True, write_report: bool = True,
              log: Callable[[str], None] | None = None, threads: int | None = None) -> StudyResult:
    """Run (or continue) the study ``cfg`` in ``out``; returns a :class:`StudyResult`.

    ``progress`` switches the stages' tqdm bars; ``log(message)`` receives one line per stage started, skipped
    and done and the stages' own messages (None: silent; ``seqampc study`` prints them); ``write_report``: write
    ``OUT/REPORT.md`` at the end. ``threads``: PyTorch threads of this process while it trains and evaluates
    (``None``: ``$SEQAMPC_THREADS``, else 1; :mod:`seqampc.utils.threads`), restored afterwards. Generation
    workers set their own."""
    from seqampc.utils.threads import limit_threads, resolve_threads

    with limit_threads(resolve_threads(threads)):
        return _run_study(cfg, out, device=device, progress=progress, write_report=write_report,
                          say=log or (lambda m: None))


def _data_stages(cfg: StudyConfig, st: SystemStudy, system, ddir: Path, stages: _Stages, progress: bool, say):
    """The design and dataset stages of one system; returns the design and ``{protocol: test set folder}``."""
    from seqampc import data, design
    from seqampc.artefacts import is_current

    name = st.system
    # every stage is skipped exactly when its artefact is finished with the identity this run would give it
    # (seqampc.artefacts.is_current, the one currency test); else the stage runs, and continues its artefact or
    # says in one line what differs (a finished run on other data is refused, so a changed preset never reuses it)
    done = is_current("design", design.artefact_path(system), design.identity(system))
    dsg = stages.run(f"{name}: design", lambda: design.get(system), skip=done) or design.get(system)
    expert = st.expert_config()
    sets = [(split, split, system, n) for split, n in (("train", st.n_train), ("val", st.n_val), ("test", st.n_test))]
    tests = {"paper": ddir / "test"}
    if st.anchor_protocol:
        tests["anchor"] = ddir / "test"
        anchor = _anchor_system(system)
        if anchor is not None:  # the anchor preset's test scenarios differ from ours: their own test set
            sets.append((f"test{ANCHOR_SUFFIX}", "test", anchor, st.n_test))
            tests["anchor"] = ddir / f"test{ANCHOR_SUFFIX}"
    for folder, split, sys_, n in sets:
        path = ddir / folder
        seed = _SPLIT_SEEDS[folder]
        identity = data.dataset_identity(sys_, dsg, expert, seed=seed, split=split)
        stages.run(f"{name}: generate {folder} ({n})",
                   lambda path=path, split=split, n=n, sys_=sys_, seed=seed: data.generate(
                       sys_, n, path, seed=seed, split=split, workers=cfg.workers, expert_config=expert,
                       design=dsg, progress=progress, log=say),
                   skip=is_current("dataset", path, identity, samples=n))
    return dsg, tests


def plan_stages(cfg: StudyConfig, write_report: bool = True) -> list[str]:
    """The names of every stage :func:`run_study` runs for ``cfg``, in the order it runs them (nothing is computed
    or opened: the progress of a long study is ``done / len(plan_stages(cfg))``, ``studies/progress.py``). The
    same loops as the runner's (:func:`_data_stages`, :func:`_run_stages`, :func:`_eval_stages`); the CI study
    checks that the two agree."""
    names: list[str] = []
    for st in cfg.systems:
        name, system = st.system, _system(st)
        names.append(f"{name}: design")
        sets = [("train", st.n_train), ("val", st.n_val), ("test", st.n_test)]
        protocols = [""]
        if st.anchor_protocol:
            protocols.append(ANCHOR_SUFFIX)
            if _anchor_system(system) is not None:
                sets.append((f"test{ANCHOR_SUFFIX}", st.n_test))
        names += [f"{name}: generate {folder} ({n})" for folder, n in sets]
        jobs = _jobs(st)
        for seed in (st.seeds or cfg.seeds):
            for pol, frac, imp in jobs:
                rn = run_name(pol, frac, seed, improved=imp)
                if not (imp and not st.improved_trains):
                    names.append(f"{name}: train {rn}")
                if not (imp and st.dagger):
                    names += [f"{name}: evaluate {rn}{suffix}" for suffix in protocols]
                    names += [f"{name}: evaluate {rn}{REPAIR_SUFFIX}{k}" for k in _repairs(st, pol, frac)]
            if st.dagger:
                rn = run_name(RNN, 1.0, seed, improved=True, dagger=True)
                names.append(f"{name}: dagger {rn}")
                names += [f"{name}: evaluate {rn}{suffix}" for suffix in protocols]
                names += [f"{name}: evaluate {rn}{REPAIR_SUFFIX}{k}" for k in st.repair]
    return names + (["report"] if write_report else [])


def _jobs(st: SystemStudy) -> list[tuple[str, float, bool]]:
    """The training runs of one seed of ``st``, ``(policy kind, fraction, improved)`` in the order they run: every
    kind on the full training set, Seq-AMPC on each smaller fraction, then the improved Seq-AMPC. Without training
    levers the improved Seq-AMPC is rnn_s<seed> itself (evaluated with the improved gate, or the start of the
    DAgger rounds): the same run is never trained twice."""
    jobs = [(pol, 1.0, False) for pol in KIND_NAMES] + [(RNN, f, False) for f in st.fractions if f != 1.0]
    return jobs + ([(RNN, 1.0, True)] if st.improved and (st.improved_trains or not st.dagger) else [])


def _repairs(st: SystemStudy, policy: str, fraction: float) -> tuple[int, ...]:
    """The repair budgets a run is also evaluated with (:attr:`SystemStudy.repair`): Seq-AMPC on the full set
    (the plain and the improved run), nothing else."""
    return st.repair if policy == RNN and fraction == 1.0 else ()


def _anchor_system(system):
    """``system`` with the sampling fields of its anchor preset (the anchor protocol's test scenarios), or None
    where that preset changes nothing (the quadcopter: its anchor test set is the test set)."""
    from seqampc.systems import PRESETS

    preset = system.evaluation.anchor.preset
    fields = PRESETS.get(preset, {}).get(system.name, {}) if preset else {}
    anchor = system.replace(**fields) if fields else system
    return None if anchor.config_dict() == system.config_dict() else anchor


def _run_stages(cfg: StudyConfig, st: SystemStudy, out: Path, tests: dict, stages: _Stages, device: str,
                progress: bool, say) -> list[Path]:
    """The training and evaluation stages of one system (every seed, policy, fraction, the improved runs and their
    DAgger rounds, each evaluation under every protocol in ``tests``); returns the EVAL folders in the order run."""
    name = st.system
    jobs = _jobs(st)
    evals = []
    for seed in (st.seeds or cfg.seeds):
        for pol, frac, imp in jobs:
            rn = run_name(pol, frac, seed, improved=imp)
            run = out / "runs" / name / rn
            if imp and not st.improved_trains:  # only a gate: the plain rnn_s<seed> run, evaluated with it
                run = out / "runs" / name / run_name(pol, frac, seed)
            else:
                _train_stage(st, stages, st.train_config(pol, frac, seed, device=device, progress=progress,
                                                         improved=imp), out, run, rn)
            if not (imp and st.dagger):  # a DAgger start is evaluated through its last round
                evals += _eval_stages(st, stages, out, tests, run, rn, seed, imp, progress, say,
                                      _repairs(st, pol, frac))
        if st.dagger:
            start = out / "runs" / name / run_name(RNN, 1.0, seed, improved=st.improved_trains)
            rn = run_name(RNN, 1.0, seed, improved=True, dagger=True)
            run = _dagger_stage(cfg, st, stages, out, start, out / "runs" / name / rn, rn, seed, progress, say)
            evals += _eval_stages(st, stages, out, tests, run, rn, seed, True, progress, say, st.repair)
    return evals


def _train_stage(st: SystemStudy, stages: _Stages, tcfg, out: Path, run: Path, rn: str) -> None:
    """``<system>: train <run>`` (skipped when the run is finished with this identity)."""
    from seqampc.artefacts import is_current
    from seqampc.training import run_identity, train

    ddir = out / "data" / st.system
    # the identity opens and checks both datasets: computed only for a finished run
    stages.run(f"{st.system}: train {rn}", lambda: train(tcfg, ddir / "train", ddir / "val", run),
               skip=is_current("run", run, lambda: run_identity(tcfg, ddir / "train", ddir / "val")))


def _dagger_stage(cfg: StudyConfig, st: SystemStudy, stages: _Stages, out: Path, start: Path, adir: Path, rn: str,
                  seed: int, progress: bool, say) -> Path:
    """``<system>: dagger <run>``: the DAgger rounds of ``improved["dagger"]`` from the trained run ``start`` into
    the rounds folder ``adir`` (:func:`seqampc.aggregation.aggregate`: resumable; skipped when every round is
    finished with this identity); returns the last round's run."""
    from seqampc.aggregation import aggregate
    from seqampc.artefacts import is_current
    from seqampc.artefacts.aggregation import aggregation_identity

    ddir = out / "data" / st.system
    acfg = st.dagger_config(seed, workers=cfg.workers, progress=progress)
    data, val = ddir / "train", ddir / "val"
    stages.run(f"{st.system}: dagger {rn}", lambda: aggregate(start, data, val, adir, acfg, log=say),
               skip=is_current("aggregation", adir, lambda: aggregation_identity(acfg, start, data, val),
                               rounds=acfg.rounds))
    return adir / f"round_{acfg.rounds}" / "run"


def _eval_stages(st: SystemStudy, stages: _Stages, out: Path, tests: dict, run: Path, rn: str, seed: int,
                 imp: bool, progress: bool, say, repairs: tuple[int, ...] = ()) -> list[Path]:
    """``<system>: evaluate <run>[_anchor]`` of ``run`` under every protocol in ``tests``, then
    ``<system>: evaluate <run>_repair<k>`` for every ``k`` in ``repairs`` (paper protocol); returns the EVAL
    folders."""
    from seqampc.artefacts import is_current
    from seqampc.evaluation import evaluate, evaluation_identity

    evals = []
    jobs = [(proto, test, 0) for proto, test in tests.items()] + [("paper", tests["paper"], k) for k in repairs]
    for proto, test, k in jobs:
        en = rn + (ANCHOR_SUFFIX if proto == "anchor" else "") + (f"{REPAIR_SUFFIX}{k}" if k else "")
        edir = out / "eval" / st.system / en
        ecfg = st.eval_config(seed, progress=progress, protocol=proto, improved=imp, repair=k)
        stages.run(f"{st.system}: evaluate {en}",
                   lambda ecfg=ecfg, edir=edir, test=test: evaluate(run, test, edir, ecfg, log=say),
                   skip=is_current("evaluation", edir, evaluation_identity(ecfg, run)))
        evals.append(edir)
    return evals


def _run_study(cfg: StudyConfig, out, *, device: str, progress: bool, write_report: bool, say) -> StudyResult:
    from seqampc.evaluation.report import build_report

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study_json = out / "study.json"
    if study_json.exists():
        old = json.loads(study_json.read_text())
        if old.get("config", {}).get("name") not in (None, cfg.name):
            from seqampc.errors import SeqampcError

            raise SeqampcError(f"{out} holds study {old['config']['name']!r}, not {cfg.name!r}; use another --out")
    atomic_write_text(study_json, json.dumps({"config": cfg.to_dict(), "provenance": provenance()}, indent=1,
                                             default=str))
    stages = _Stages(out / "stages.json", say)
    evals: list[Path] = []
    for st in cfg.systems:
        system = _system(st)
        _dsg, tests = _data_stages(cfg, st, system, out / "data" / st.system, stages, progress, say)
        evals += _run_stages(cfg, st, out, tests, stages, device, progress, say)
        stages.prune(f"{st.system}: ")
    rep = out / "REPORT.md"
    if write_report:
        stages.run("report", lambda: build_report(evals, rep, title=f"seqampc study `{cfg.name}`"))
    return StudyResult(out_dir=out, report=rep if write_report else None, evaluations=tuple(evals),
                       stages=tuple(stages.rows))

