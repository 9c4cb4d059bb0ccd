"""seqampc.artefacts: the typed records of the five artefact kinds and the one currency test.

1. The currency test decides as the tests it replaced did (``utils.identity.is_current`` and
   ``aggregation.is_finished`` before this package, kept here verbatim as the reference) on a current, a stale, a
   partial, a foreign and a corrupt artefact of every kind, and where it decides otherwise on purpose, that is
   asserted and said: an edited or format-1 design file is stale (``design.get`` recomputes it), a run from before
   a TrainConfig field existed is current where the field is at its default (the ablation's rule, now everyone's).
2. Every record committed under ``results/`` (written by older code: no ``schema``, ``content``, ``run_identity``,
   gate or protocol) opens, migrates, and every committed evaluation is current for its committed run.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from seqampc import artefacts
from seqampc.artefacts import (AggregationArtefact, DatasetArtefact, DesignArtefact, EvaluationArtefact,
                               RunArtefact)
from seqampc.artefacts.design import design_identity
from seqampc.errors import SeqampcError
from seqampc.utils.identity import design_config_hash, design_content_hash, differing_fields, same_json

RESULTS = Path(__file__).resolve().parents[1] / "results"


# ------------------------------------------------------------------------------------------------------------
# the reference: the currency tests before seqampc.artefacts (utils/identity.py and aggregation/loop.py at 49e638f)
# ------------------------------------------------------------------------------------------------------------
_KEYS = ("format_version", "system_config", "system_hash", "design_hash", "expert", "seed", "split", "chunk_size")
_OPTIONAL = ("labels", "augment")
_OMITTED = {"protocol": "paper", "first_candidate": "auto"}


def before(stage: str, path, identity: dict, *, samples: int | None = None) -> bool:
    path = Path(path)
    try:
        if stage == "design":
            return not differing_fields(identity, design_identity(json.loads(path.read_text())["design"]))
        if stage == "dataset":
            attrs = json.loads((path / "zarr.json").read_text())["attributes"]
            want = {k: identity.get(k) for k in _KEYS + _OPTIONAL}
            return (attrs.get("format") == "seqampc-dataset" and not differing_fields(want, attrs)
                    and bool(attrs.get("complete")) and int(attrs.get("n_samples", 0)) >= samples)
        if stage == "run":
            info = json.loads((path / "run.json").read_text())
            return info.get("status") == "done" and not differing_fields(identity, info.get("identity") or {})
        metrics = json.loads((path / "metrics.json").read_text())
        old = {"gate": "strict", "gamma": 1.0, **_OMITTED, **metrics.get("eval_config", {})}
        if differing_fields({**_OMITTED, **identity["eval_config"]}, old):
            return False
        run = identity["run"]
        if run is None:
            return False
        if "run_identity" in metrics:
            return same_json(metrics["run_identity"], run.get("identity"))
        tr = metrics.get("training", {})
        return tr.get("n_train") == run.get("n_train") and tr.get("best_val_loss") == run.get("best_val_loss")
    except (OSError, ValueError, KeyError, TypeError, AttributeError, SeqampcError):
        return False


def before_aggregation(out: Path, identity: dict, rounds: int) -> bool:
    try:
        found = json.loads((out / "aggregate.json").read_text()).get("identity")
        same = found == identity
    except (OSError, ValueError, KeyError, TypeError, AttributeError, SeqampcError):
        return False
    return same and all((out / f"round_{k}" / "metrics.json").is_file() for k in range(1, rounds + 1))


# ------------------------------------------------------------------------------------------------------------
# artefacts of every kind, written as their producers write them
# ------------------------------------------------------------------------------------------------------------
def _write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


def _design_dict(n_grid: int = 15) -> dict:
    from seqampc.design import DesignConfig

    cfg = dataclasses.asdict(DesignConfig(n_grid=n_grid))
    return {"system": "toy", "system_hash": "a" * 16, "config": {"design": cfg}, "rho": 0.9, "K_delta": [[0.5]],
            "timings": {"total": 1.0}}


def _design_file(path: Path, design: dict, version: int = 2, checksum: str | None = None) -> Path:
    body = {"format": "seqampc-design", "format_version": version, "design": design}
    if version >= 2:
        body["content_hash"] = checksum or design_content_hash(design)
    return _write(path, body)


def test_design_currency(tmp_path):
    from seqampc.design import DesignConfig

    d = _design_dict()
    want = {"system": "toy", "system_hash": "a" * 16, "config_hash": design_config_hash(DesignConfig(n_grid=15))}
    cases = {
        "current": (_design_file(tmp_path / "ok.json", d), want, True),
        "stale: other config": (_design_file(tmp_path / "ok2.json", d), {**want, "config_hash": "x" * 10}, False),
        "stale: other system": (_design_file(tmp_path / "ok3.json", d), {**want, "system_hash": "b" * 16}, False),
        "partial: truncated": (_write(tmp_path / "cut.json", json.dumps({"design": d})[:40]), want, False),
        "foreign: a run.json": (_write(tmp_path / "run.json", {"format": "seqampc-run", "identity": {}}), want, False),
        "corrupt: not JSON": (_write(tmp_path / "bad.json", "{not json"), want, False),
        "missing": (tmp_path / "none.json", want, False),
    }
    for name, (path, ident, expected) in cases.items():
        assert artefacts.is_current("design", path, ident) is expected == before("design", path, ident), name
    # on purpose: a file design.get would recompute is not current (it was, and the stage was skipped while
    # design.get recomputed it unannounced): an edited one (checksum) and one of format 1 (no checksum)
    edited = _design_file(tmp_path / "edited.json", {**d, "rho": 0.5}, checksum=design_content_hash(d))
    v1 = _design_file(tmp_path / "v1.json", d, version=1)
    for path in (edited, v1):
        assert before("design", path, want) and not artefacts.is_current("design", path, want)
    rec = DesignArtefact.open(edited)
    assert rec.version == 2 and rec.checksum[0] != rec.checksum[1] and rec.matches(want) and not rec.finished()
    with pytest.raises(SeqampcError, match="layout version 3; this seqampc reads up to 2: upgrade"):
        DesignArtefact.open(_design_file(tmp_path / "v3.json", d, version=3))


def _attrs(**kw) -> dict:
    a = {"format": "seqampc-dataset", "format_version": 1, "system_config": {"system": "toy", "N": 3},
         "system_hash": "a" * 16, "design_hash": "d" * 16, "expert": {"backend": "auto", "max_iter": 36},
         "seed": 1, "split": "train", "chunk_size": 32, "n_samples": 10, "complete": True, "chunks_stored": "all"}
    return {k: v for k, v in {**a, **kw}.items() if v is not None}


def _dataset(path: Path, **kw) -> Path:
    _write(path / "zarr.json", {"zarr_format": 3, "node_type": "group", "attributes": _attrs(**kw)})
    return path


def test_dataset_currency(tmp_path):
    ident = {k: _attrs()[k] for k in _KEYS}
    lab = _dataset(tmp_path / "lab", labels={"round": 1})
    cases = {
        "current": (_dataset(tmp_path / "ok"), ident, 10),
        "current, fewer wanted": (_dataset(tmp_path / "ok"), ident, 4),
        "stale: other seed": (_dataset(tmp_path / "ok"), {**ident, "seed": 2}, 10),
        "stale: other expert": (_dataset(tmp_path / "ok"), {**ident, "expert": {"backend": "auto"}}, 10),
        "stale: labelled states asked for": (_dataset(tmp_path / "ok"), {**ident, "labels": {"round": 1}}, 10),
        "stale: a labelled dataset": (lab, ident, 10),
        "labelled, current": (lab, {**ident, "labels": {"round": 1}}, 10),
        "partial: being written": (_dataset(tmp_path / "part", complete=False, n_samples=4), ident, 10),
        "partial: too few": (_dataset(tmp_path / "ok"), ident, 11),
        "legacy: no complete flag": (_dataset(tmp_path / "old", complete=None), ident, 10),
        "foreign: other format": (_dataset(tmp_path / "zarr", format="other"), ident, 1),
        "foreign: a run folder": (_write(tmp_path / "run" / "run.json", "{}").parent, ident, 1),
        "corrupt: not JSON": (_write(tmp_path / "bad" / "zarr.json", "{").parent, ident, 1),
        "corrupt: no attributes": (_write(tmp_path / "na" / "zarr.json", {"zarr_format": 3}).parent, ident, 1),
        "missing": (tmp_path / "none", ident, 1),
    }
    for name, (path, want, n) in cases.items():
        got = artefacts.is_current("dataset", path, want, samples=n)
        assert got == before("dataset", path, want, samples=n), name
        assert got is name.startswith(("current", "labelled")), name
    # the legacy layouts, read as they were written
    old = DatasetArtefact.open(tmp_path / "old")
    assert old.complete is None and not old.finished() and DatasetArtefact.open(tmp_path / "part").complete is False
    assert not DatasetArtefact.open(_dataset(tmp_path / "nochunks", chunks_stored=None)).chunks_stored
    assert DatasetArtefact.open(tmp_path / "lab").identity == {**ident, "labels": {"round": 1}}
    with pytest.raises(SeqampcError, match="different seed"):
        DatasetArtefact.open(tmp_path / "ok").require({**ident, "seed": 2}, "--out ok")


def _run(path: Path, identity: dict, status: str = "done", **kw) -> Path:
    return _write(path / "run.json", {"format": "seqampc-run", "system": "toy", "identity": identity,
                                      "status": status, "n_train": 8, "best_val_loss": 0.5, **kw}).parent


def test_run_currency(tmp_path):
    from seqampc.training import TrainConfig

    cfg = TrainConfig(epochs=3, progress=False)
    rid = {"config": cfg.identity(), "system_hash": "a" * 16, "train": "t" * 16, "val": "v" * 16}
    lr = {**rid, "config": {**rid["config"], "lr": 0.01}}
    cases = {
        "current": (_run(tmp_path / "ok", rid), rid, True),
        "current, recorded before schema 2": (_run(tmp_path / "v1", rid), rid, True),
        "stale: other lr": (_run(tmp_path / "ok", rid), lr, False),
        "stale: other data": (_run(tmp_path / "ok", rid), {**rid, "train": "u" * 16}, False),
        "stale: a field the request lacks": (_run(tmp_path / "x", {**rid, "config": {**rid["config"], "new": 1}}),
                                             rid, False),
        "partial: still training": (_run(tmp_path / "part", rid, status="running"), rid, False),
        "foreign: an evaluation folder": (_write(tmp_path / "ev" / "metrics.json", "{}").parent, rid, False),
        "foreign: other format": (_run(tmp_path / "fmt", rid, format="seqampc-other"), rid, False),
        "corrupt": (_write(tmp_path / "bad" / "run.json", "{no").parent, rid, False),
        "missing": (tmp_path / "none", rid, False),
    }
    for name, (path, want, expected) in cases.items():
        assert artefacts.is_current("run", path, want) is expected, name
        if name != "foreign: other format":  # the old test did not look at the format
            assert before("run", path, want) is expected, name
    # the identity may be computed lazily, only for a finished run; one that cannot be computed: not current
    calls = []
    assert artefacts.is_current("run", tmp_path / "ok", lambda: calls.append(1) or rid) and calls == [1]
    assert not artefacts.is_current("run", tmp_path / "part", lambda: calls.append(2) or rid) and calls == [1]

    def fails():
        raise SeqampcError("data dataset missing")

    assert not artefacts.is_current("run", tmp_path / "ok", fails)
    # on purpose: a run from before a config field existed is current where the field is at its default (the
    # ablation's _run_current, which the study and train() now share); at another value it is stale
    lacks = _run(tmp_path / "lacks", {**rid, "config": {k: v for k, v in rid["config"].items() if k != "grad_clip"}})
    assert not before("run", lacks, rid) and artefacts.is_current("run", lacks, rid)
    assert not artefacts.is_current("run", lacks, {**rid, "config": {**rid["config"], "grad_clip": 1.0}})
    RunArtefact.open(lacks).require({"system": "toy", **rid}, "--out lacks")  # train() resumes it
    with pytest.raises(SeqampcError, match=r"--out ok is a training run with other settings \(different config.lr\)"):
        RunArtefact.open(tmp_path / "ok").require({"system": "toy", **lr}, "--out ok")
    # the layouts: schema 1 (no content) is migrated, a newer one refused
    assert RunArtefact.open(tmp_path / "v1").content is None and RunArtefact.version_of({"content": {}}) == 2
    with pytest.raises(SeqampcError, match="layout version 3; this seqampc reads up to 2"):
        RunArtefact.open(_run(tmp_path / "v3", rid, schema=3))


def test_run_defaults_read_from_the_source_are_the_dataclass_defaults():
    from seqampc.artefacts.run import train_defaults
    from seqampc.training import TrainConfig

    want = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    assert train_defaults() == want and "lr" in want and "policy_config" not in want


def test_evaluation_currency(tmp_path):
    from seqampc.evaluation import EvalConfig, evaluation_identity

    rid = {"config": {"lr": 0.001}, "system_hash": "a" * 16}
    run = _run(tmp_path / "run", rid)
    cfg = EvalConfig(rollouts=4, expert_rollouts=2, progress=False)
    stored = json.loads(json.dumps(dataclasses.asdict(cfg))) | {"steps": 50, "duration": 2.5}
    legacy = {k: v for k, v in stored.items() if k not in ("gate", "gamma", "protocol", "first_candidate")}

    def ev(name, **m):
        return _write(tmp_path / name / "metrics.json", {"schema": 1, **m}).parent

    want = evaluation_identity(cfg, run)
    cases = {
        "current": (ev("ok", eval_config=stored, run_identity=rid), want, True),
        "current: written before gate and protocol were recorded": (ev("leg", eval_config=legacy, run_identity=rid),
                                                                    want, True),
        "current: written before run_identity, same n_train and loss": (
            ev("old", eval_config=legacy, training={"n_train": 8, "best_val_loss": 0.5}), want, True),
        "stale: other rollouts": (ev("ok", eval_config=stored, run_identity=rid),
                                  evaluation_identity(dataclasses.replace(cfg, rollouts=5), run), False),
        "stale: the anchor protocol": (ev("leg", eval_config=legacy, run_identity=rid),
                                       evaluation_identity(EvalConfig(rollouts=4, expert_rollouts=2,
                                                                      protocol="anchor"), run), False),
        "stale: the run was retrained": (ev("re", eval_config=stored, run_identity={**rid, "train": "x"}), want,
                                         False),
        "stale: the run is gone": (ev("ok", eval_config=stored, run_identity=rid),
                                   evaluation_identity(cfg, tmp_path / "no_run"), False),
        "partial: no metrics.json yet": (_write(tmp_path / "part" / "curves.json", "[]").parent, want, False),
        "foreign: a run folder": (run, want, False),
        "corrupt": (_write(tmp_path / "bad" / "metrics.json", "[1,").parent, want, False),
    }
    for name, (path, ident, expected) in cases.items():
        assert artefacts.is_current("evaluation", path, ident) is expected == before("evaluation", path, ident), name
    rec = EvaluationArtefact.open(tmp_path / "old")
    assert rec.eval_config["gate"] == "strict" and rec.eval_config["protocol"] == "paper" and rec.run_identity is None
    assert "gate" not in rec.metrics["eval_config"]  # the file's content stays what it is


def test_aggregation_currency(tmp_path):
    ident = {"config": {"rollouts": 32, "seed": 0}, "run": {"run_identity_hash": "r" * 16, "weights_hash": "w" * 16},
             "data": "d" * 16, "val": "v" * 16}

    def folder(name, identity, rounds, **extra):
        out = tmp_path / name
        _write(out / "aggregate.json", {"format": "seqampc-aggregate", "identity": identity, **extra})
        for k in range(1, rounds + 1):
            _write(out / f"round_{k}" / "metrics.json", {"round": k})
        return out

    cases = {
        "current": (folder("ok", ident, 2), ident, 2),
        "current, fewer rounds asked": (folder("ok", ident, 2), ident, 1),
        "partial: round 3 missing": (folder("ok", ident, 2), ident, 3),
        "stale: other rollouts": (folder("ok", ident, 2), {**ident, "config": {"rollouts": 64, "seed": 0}}, 2),
        "stale: other source run": (folder("ok", ident, 2), {**ident, "run": {**ident["run"], "weights_hash": "x"}},
                                    2),
        "foreign: a run folder": (_run(tmp_path / "run", {}), ident, 1),
        "corrupt": (_write(tmp_path / "bad" / "aggregate.json", "{").parent, ident, 1),
        "missing": (tmp_path / "none", ident, 1),
    }
    for name, (out, want, rounds) in cases.items():
        got = artefacts.is_current("aggregation", out, want, rounds=rounds)
        assert got == before_aggregation(out, want, rounds) and got is name.startswith("current"), name
    with pytest.raises(SeqampcError, match=r"is a DAgger folder with other settings \(different config.rollouts\)"):
        AggregationArtefact.open(tmp_path / "ok").require({**ident, "config": {"rollouts": 64, "seed": 0}}, "--out ok")


def test_one_currency_test_for_every_kind():
    """The study, the ablation and the aggregation ask the same function: every kind's record is one class with
    the same test (Artefact.is_current), and no other currency mechanism is left in them."""
    import inspect

    from seqampc.aggregation import loop
    from seqampc.study import runner

    assert set(artefacts.KINDS) == {"design", "dataset", "run", "evaluation", "aggregation"}
    assert all(c.is_current.__func__ is artefacts.Artefact.is_current.__func__ for c in artefacts.KINDS.values())
    ablation = (Path(__file__).resolve().parents[1] / "studies" / "ablation.py").read_text()
    for src in (inspect.getsource(runner), ablation):
        assert src.count("is_current(") >= 5 and "is_finished" not in src and "_run_current" not in src
    assert "AggregationArtefact.is_current" in inspect.getsource(loop.is_finished)
    with pytest.raises(ValueError, match="unknown stage 'deploy'"):
        artefacts.is_current("deploy", "x", {})


# ------------------------------------------------------------------------------------------------------------
# the committed records (written by older code) open
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.skipif(not (RESULTS / "runs").is_dir(), reason="no committed results/")
def test_every_committed_record_opens(tmp_path):
    from seqampc.evaluation import EvalConfig, evaluation_identity

    # the first edition's records (results/{runs,eval,data}); the second edition's, written by this code, below
    runs = sorted(p.parent for p in (RESULTS / "runs").rglob("run.json"))
    evals = sorted(p.parent for p in (RESULTS / "eval").glob("*/*/metrics.json"))
    manifests = sorted((RESULTS / "data").rglob("manifest.json"))
    assert len(runs) >= 20 and len(evals) >= 20 and len(manifests) >= 9
    for r in runs:
        rec = RunArtefact.open(r)
        stored = json.loads((r / "run.json").read_text())
        assert rec.finished() and rec.matches(stored["identity"]) and rec.content is None, r  # schema 1, migrated
        assert rec.identity == {"system": stored["system"], **stored["identity"]}
        assert artefacts.is_current("run", r, stored["identity"]) and before("run", r, stored["identity"])
    fields, legacy = {f.name for f in dataclasses.fields(EvalConfig)}, 0
    for e in evals:
        rec = EvaluationArtefact.open(e)
        assert rec.eval_config["gate"] == "strict" and rec.eval_config["protocol"] == "paper", e
        assert rec.metrics == json.loads((e / "metrics.json").read_text())
        # the evaluation is current for its committed run and the settings it stored (by run_identity where it
        # recorded it, else by n_train and best_val_loss)
        cfg = EvalConfig(**{k: v for k, v in rec.metrics["eval_config"].items() if k in fields})
        run = RESULTS / "runs" / e.parent.name / e.name
        ident = evaluation_identity(cfg, run)
        assert artefacts.is_current("evaluation", e, ident) and before("evaluation", e, ident), e
        legacy += rec.run_identity is None
        assert not artefacts.is_current("evaluation", e, evaluation_identity(dataclasses.replace(cfg, seed=9), run))
    assert legacy > 0  # some predate run_identity (the legacy branch is exercised on real files)
    for m in manifests:  # a committed dataset's attributes, as the dataset's zarr.json holds them
        attrs = json.loads(m.read_text())
        d = _write(tmp_path / m.parent.parent.name / m.parent.name / "zarr.json", {"attributes": attrs}).parent
        rec = DatasetArtefact.open(d)
        assert rec.identity == {k: attrs[k] for k in _KEYS if k in attrs} | {"system_config": attrs["system_config"]}
        assert rec.finished(attrs["n_samples"]) is bool(attrs.get("complete")), m
        assert artefacts.is_current("dataset", d, rec.identity, samples=attrs["n_samples"]) is rec.finished(), m


@pytest.mark.skipif(not (RESULTS / "second" / "runs").is_dir(), reason="no committed second edition")
def test_the_second_editions_records_open_in_the_current_layout():
    """The second edition's committed records (results/second, written by this code base while the run goes on)
    open, match their stored identity and carry what the current layout records: a run its ``content`` (a run
    still training at the snapshot is ``running``), an evaluation its ``run_identity``."""
    second = RESULTS / "second"
    runs = sorted(p.parent for p in (second / "runs").rglob("run.json"))
    evals = sorted(p.parent for p in (second / "eval").glob("*/*/metrics.json"))
    assert runs and evals
    for r in runs:
        rec = RunArtefact.open(r)
        stored = json.loads((r / "run.json").read_text())
        assert rec.matches(stored["identity"]) and rec.content is not None, r
        assert rec.finished() == (rec.status == "done") and rec.status in ("done", "running"), r
    assert sum(RunArtefact.open(r).finished() for r in runs) >= len(runs) - 1  # at most the one in training
    for e in evals:
        rec = EvaluationArtefact.open(e)
        assert rec.run_identity is not None and rec.eval_config["protocol"] in ("paper", "anchor"), e
        assert rec.metrics == json.loads((e / "metrics.json").read_text())
        if rec.eval_config.get("repair"):  # issue #28's rows: resolved repair settings and the timed steps
            from seqampc.evaluation.records import read_record

            assert rec.eval_config["repair_settings"]["iterations"] == rec.eval_config["repair"], e
            timing = read_record(e).step_timing
            assert timing is not None and timing.pieces["safe_step"].n == timing.rollouts * timing.steps, e


def test_the_evaluation_artefact_and_the_report_record_read_one_schema():
    """The evaluation artefact and the report's record are one schema and one reading of the same file."""
    from seqampc.artefacts.evaluation import SCHEMA, EvaluationArtefact
    from seqampc.evaluation.records import METRICS_SCHEMA, read_record

    assert SCHEMA == METRICS_SCHEMA
    for metrics in sorted(Path(__file__).resolve().parent.parent.glob("results/eval/*/*/metrics.json"))[:4]:
        art, rec = EvaluationArtefact.open(metrics.parent), read_record(metrics.parent)
        assert (rec.system, rec.seed, rec.policy) == (art.metrics["system"], art.metrics["seed"], art.metrics["policy"])
        assert dict(rec.eval_config or {}).items() <= art.eval_config.items()
