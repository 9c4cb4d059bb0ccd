"""Run a :class:`~seqampc.study.presets.StudyConfig` stage by stage (each stage resumable and timed); the configs
of the stages are the presets' (``SystemStudy.expert_config``, ``train_config``, ``eval_config``).

Layout of ``OUT``::

    study.json                 the resolved config, seed list, provenance
    stages.json                every stage: name, wall time [s], status, machine, start date
    data/<system>/{train,val,test}   Zarr datasets (seqampc generate)
    runs/<system>/<policy>[_f<fraction>]_s<seed>     training runs (seqampc train)
    eval/<system>/<policy>[_f<fraction>]_s<seed>     evaluations (seqampc evaluate)
    REPORT.md, figures/        seqampc report over every eval directory
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from seqampc.study.presets import StudyConfig, SystemStudy
from seqampc.utils.io import atomic_write_text
from seqampc.utils.log import renamed_keywords
from seqampc.utils.provenance import machine, provenance

__all__ = ["StudyResult", "run_name", "run_study"]

_SPLIT_SEEDS = {"train": 1, "val": 2, "test": 3}


def run_name(policy: str, fraction: float, seed: int) -> str:
    """``rnn_s0``, ``rnn_f0.25_s1``, ..."""
    f = "" if fraction == 1.0 else f"_f{fraction:g}"
    return f"{policy}{f}_s{seed}"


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


@renamed_keywords(say="log", report="write_report")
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


def _run_study(cfg: StudyConfig, out, *, device: str, progress: bool, write_report: bool, say) -> StudyResult:
    from seqampc import data, design
    from seqampc.evaluation import evaluate, evaluation_identity
    from seqampc.evaluation.report import build_report
    from seqampc.training import run_identity, train
    from seqampc.utils.identity import is_current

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
        name = st.system
        ddir = out / "data" / name
        # every stage is skipped exactly when its artefact is finished with the identity this run would give it
        # (seqampc.utils.identity.is_current); else the stage runs, and continues its artefact or says in one
        # line what differs (a finished run on other data is refused, so a changed preset never reuses it)
        done = is_current("design", design.artefact_path(system), design.identity(system))
        dsg = stages.run(f"{name}: design", lambda system=system: design.get(system), skip=done) or design.get(system)
        sizes = {"train": st.n_train, "val": st.n_val, "test": st.n_test}
        expert = st.expert_config()
        for split, n in sizes.items():
            path = ddir / split
            identity = data.dataset_identity(system, dsg, expert, seed=_SPLIT_SEEDS[split], split=split)
            stages.run(f"{name}: generate {split} ({n})",
                       lambda path=path, split=split, n=n, system=system, expert=expert, dsg=dsg: data.generate(
                           system, n, path, seed=_SPLIT_SEEDS[split], split=split, workers=cfg.workers,
                           expert_config=expert, design=dsg, progress=progress, log=say),
                       skip=is_current("dataset", path, identity, samples=n))
        jobs = [(pol, 1.0) for pol in ("mlp", "rnn")] + [("rnn", f) for f in st.fractions if f != 1.0]
        for seed in (st.seeds or cfg.seeds):
            for pol, frac in jobs:
                rn = run_name(pol, frac, seed)
                run = out / "runs" / name / rn
                tcfg = st.train_config(pol, frac, seed, device=device, progress=progress)
                stages.run(f"{name}: train {rn}",
                           lambda tcfg=tcfg, run=run, ddir=ddir: train(tcfg, ddir / "train", ddir / "val", run),
                           skip=(run / "run.json").exists()  # (the identity opens and checks both datasets)
                           and is_current("run", run, run_identity(tcfg, ddir / "train", ddir / "val")))
                edir = out / "eval" / name / rn
                ecfg = st.eval_config(seed, progress=progress)
                stages.run(f"{name}: evaluate {rn}",
                           lambda ecfg=ecfg, run=run, edir=edir, ddir=ddir: evaluate(run, ddir / "test", edir, ecfg,
                                                                                     log=say),
                           skip=is_current("evaluation", edir, evaluation_identity(ecfg, run)))
                evals.append(edir)
        stages.prune(f"{name}: ")
    rep = out / "REPORT.md"
    if write_report:
        stages.run("report", lambda: build_report(evals, rep, title=f"seqampc study `{cfg.name}`"))
    return StudyResult(out_dir=out, report=rep if write_report else None, evaluations=tuple(evals),
                       stages=tuple(stages.rows))

