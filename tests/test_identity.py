"""seqampc.utils.identity: stable hashes, the cache root, "same config?"; seqampc.artefacts.is_current: "is this stage
current?"."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from seqampc import artefacts, design, systems
from seqampc.errors import SeqampcError
from seqampc.utils import identity as ident

RESULTS = Path(__file__).resolve().parents[1] / "results"


def test_stable_hash_is_independent_of_dict_order_process_and_numpy():
    a = {"b": [1.0, 2.5], "a": {"y": None, "x": "s"}, "c": 3}
    b = {"c": 3, "a": {"x": "s", "y": None}, "b": [1.0, 2.5]}
    h = ident.stable_hash(a)
    assert h == ident.stable_hash(b) and len(h) == 16 and int(h, 16) >= 0
    assert ident.stable_hash(a, 10) == h[:10] and len(ident.stable_hash(a, 64)) == 64
    assert ident.stable_hash({**a, "b": np.array([1.0, 2.5]), "c": np.int64(3)}) == h  # NumPy = plain JSON
    assert ident.stable_hash({**a, "c": 4}) != h
    code = ("import json, sys; from seqampc.utils.identity import stable_hash; "
            "print(stable_hash(json.loads(sys.argv[1])))")
    for seed in ("0", "12345"):  # Python's own hash() is salted per process; this one is not
        out = subprocess.run([sys.executable, "-c", code, json.dumps(b)], capture_output=True, text=True, check=True,
                             env={**os.environ, "PYTHONHASHSEED": seed}).stdout.strip()
        assert out == h
    with pytest.raises(TypeError):
        ident.stable_hash({"f": object()})
    with pytest.raises(ValueError):
        ident.stable_hash(a, 0)


def test_named_hashes_keep_their_lengths_and_meanings(get_design):
    d = get_design("quadcopter")
    dd = d.to_dict()
    content = ident.design_content_hash(dd)
    assert len(content) == 16 and content == ident.design_content_hash({**dd, "timings": {"total": 1e9}})
    full = ident.design_artefact_hash(d)
    assert len(full) == 10 and full == ident.design_artefact_hash(dd)
    assert full != ident.design_artefact_hash({**dd, "timings": {"total": 1e9}})  # libraries follow a recompute
    cfg = design.DesignConfig()
    assert ident.design_config_hash(cfg) == ident.design_config_hash(d.config["design"])
    assert len(ident.design_config_hash(cfg)) == 10
    s = systems.make("quadcopter")
    assert s.config_hash() == ident.stable_hash(s.config_dict(), 16) != systems.make("quadcopter", N=11).config_hash()
    assert d.identity() == {"system": "quadcopter", "system_hash": s.config_hash(),
                            "config_hash": ident.design_config_hash(cfg), "content_hash": content}


def test_cache_root_honours_seqampc_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("SEQAMPC_CACHE", str(tmp_path / "c"))
    assert ident.cache_root() == tmp_path / "c"
    for kind in ident.CACHE_KINDS:
        assert ident.cache_root(kind) == tmp_path / "c" / kind
    from seqampc.deploy.filter import deploy_cache_dir
    from seqampc.expert.codegen import expert_cache_dir

    assert (design.cache_dir(), deploy_cache_dir(), expert_cache_dir()) == (
        tmp_path / "c" / "designs", tmp_path / "c" / "deploy", tmp_path / "c" / "expert")
    monkeypatch.setenv("SEQAMPC_CACHE", "")  # unset or empty: the default under the home directory
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert ident.cache_root("designs") == tmp_path / "home" / ".cache" / "seqampc" / "designs"
    with pytest.raises(ValueError, match="unknown cache kind"):
        ident.cache_root("nope")


def test_require_same_names_every_differing_field_in_one_line():
    want = {"system": "quadcopter", "system_hash": "a" * 16, "config": {"lr": 1e-3, "seed": 0}, "train": "t1"}
    ident.require_same("training run", want, {**want, "extra": 1}, "--out r")  # extra recorded fields are fine
    ident.require_same("training run", want, json.loads(json.dumps(want)) | {"config": {"seed": 0, "lr": 0.001}},
                       "--out r")
    # compared as JSON text, like the hashes: an integer is not the float of the same value, nor a bool
    got = ident.differing_fields({"a": 1, "b": True, "c": (1.0, 2.0)}, {"a": 1.0, "b": 1, "c": [1.0, 2.0]})
    assert got == ["a", "b"]
    with pytest.raises(SeqampcError) as exc:
        ident.require_same("training run", want, {**want, "config": {"lr": 1e-2, "seed": 0, "new": 1}, "train": "t2"},
                           "--out r")
    msg = str(exc.value)
    assert msg == ("--out r is a training run with other settings (different config.lr, config.new, train); "
                   "choose another --out or delete --out r")
    with pytest.raises(SeqampcError) as exc:
        ident.require_same("design", want, {**want, "system_hash": "b" * 16, "train": "t2"}, "design file f",
                           "recompute it")
    assert str(exc.value) == (f"design file f is a design for another system config (quadcopter {'b' * 16} != "
                              f"quadcopter {'a' * 16}); recompute it")
    # a field an older artefact did not record yet is compared only where listed optional
    older = {k: v for k, v in want.items() if k != "system"}
    ident.require_same("training run", want, older, "--out r", optional=("system",))
    with pytest.raises(SeqampcError, match=r"\(different system\)"):
        ident.require_same("training run", want, older, "--out r")


def test_is_current_design(get_design, tmp_path):
    s = systems.make("quadcopter")
    get_design("quadcopter")
    path = design.artefact_path(s)
    want = design.identity(s)
    assert path.name == f"quadcopter-{s.config_hash()}-{want['config_hash']}.json" and path.exists()
    assert artefacts.is_current("design", path, want)
    assert not artefacts.is_current("design", path, design.identity(s, design.DesignConfig(n_grid=31)))
    assert not artefacts.is_current("design", path, design.identity(systems.make("quadcopter", N=11)))
    assert not artefacts.is_current("design", tmp_path / "missing.json", want)
    (tmp_path / "bad.json").write_text("{not json")
    assert not artefacts.is_current("design", tmp_path / "bad.json", want)
    with pytest.raises(ValueError, match="unknown stage"):
        artefacts.is_current("deploy", path, want)
    with pytest.raises(ValueError, match="takes no keyword; got samples"):
        artefacts.is_current("design", path, want, samples=3)
    with pytest.raises(ValueError, match="takes samples; got rounds"):
        artefacts.is_current("dataset", tmp_path, {}, rounds=3)


def test_is_current_run_and_evaluation(tmp_path):
    from seqampc.evaluation import EvalConfig, evaluation_identity

    run, ev = tmp_path / "run", tmp_path / "eval"
    run.mkdir()
    ev.mkdir()
    rid = {"config": {"lr": 0.001}, "system_hash": "h", "train": "t", "val": "v"}
    (run / "run.json").write_text(json.dumps({"status": "done", "identity": rid, "n_train": 8, "best_val_loss": 0.5}))
    assert artefacts.is_current("run", run, rid)
    assert not artefacts.is_current("run", run, {**rid, "train": "t2"})
    assert not artefacts.is_current("run", tmp_path / "none", rid)
    cfg = EvalConfig(rollouts=4, expert_rollouts=2, progress=False)
    stored = json.loads(json.dumps(dataclasses.asdict(cfg))) | {"steps": 50, "duration": 2.5}
    (ev / "metrics.json").write_text(json.dumps({"eval_config": stored, "run_identity": rid}))
    assert artefacts.is_current("evaluation", ev, evaluation_identity(cfg, run))
    other = EvalConfig(rollouts=5, expert_rollouts=2, progress=False)
    assert not artefacts.is_current("evaluation", ev, evaluation_identity(other, run))
    (run / "run.json").write_text(json.dumps({"status": "done", "identity": {**rid, "train": "t2"}}))
    assert not artefacts.is_current("evaluation", ev, evaluation_identity(cfg, run))  # the run was retrained
    # metrics written before run_identity was recorded: the run's n_train and best_val_loss decide
    (run / "run.json").write_text(json.dumps({"status": "done", "identity": rid, "n_train": 8, "best_val_loss": 0.5}))
    (ev / "metrics.json").write_text(json.dumps({"eval_config": stored,
                                                 "training": {"n_train": 8, "best_val_loss": 0.5}}))
    assert artefacts.is_current("evaluation", ev, evaluation_identity(cfg, run))
    (run / "run.json").write_text(json.dumps({"status": "done", "identity": rid, "n_train": 9, "best_val_loss": 0.5}))
    assert not artefacts.is_current("evaluation", ev, evaluation_identity(cfg, run))
    assert not artefacts.is_current("evaluation", ev, evaluation_identity(cfg, tmp_path / "no_run"))


@pytest.mark.skipif(not (RESULTS / "eval").is_dir(), reason="no committed results/")
def test_committed_results_identities_still_recognised():
    """The hashes stored in the committed results/ recompute from the stored fields with the identity module."""
    metrics = sorted((RESULTS / "eval").glob("*/*/metrics.json"))
    policies = sorted((RESULTS / "runs").glob("*/*/policy.json"))
    manifests = sorted((RESULTS / "data").glob("*/*/manifest.json"))
    assert metrics and policies and manifests
    from seqampc.data.storage import MANIFEST_KEYS

    sys_hash, data_hash = {}, {}
    for f in manifests:  # the committed dataset attributes, as Dataset.manifest() hashes them
        a = json.loads(f.read_text())
        assert systems.from_config(a["system_config"]).config_hash() == a["system_hash"], f
        sys_hash[a["system"]] = a["system_hash"]
        man = {k: a[k] for k in MANIFEST_KEYS} | {"n_samples": a["n_samples"]}
        data_hash[a["system"], a["split"]] = ident.dataset_manifest_hash(man)
    for f in metrics + policies:
        m = json.loads(f.read_text())
        assert m["system_hash"] == sys_hash[m["system"]], f
        stored = [m["test_data"]["manifest"]] if "test_data" in m else list(m["datasets"].values())
        for man in stored:
            assert ident.dataset_manifest_hash({k: v for k, v in man.items() if k not in ("hash", "path")}) == \
                man["hash"] == data_hash[man["system"], man["split"]], f
    for f in policies:  # the run identity names its datasets by manifest hash
        p, r = json.loads(f.read_text()), json.loads((f.parent / "run.json").read_text())
        assert r["identity"]["train"] == p["datasets"]["train"]["hash"] == p["dataset_manifest_hash"]
        assert r["identity"]["val"] == p["datasets"]["val"]["hash"] and r["identity"]["system_hash"] == p["system_hash"]


def test_stage_clis_do_not_import_the_cli_module():
    """No import circle: the stage parsers (which seqampc.cli imports) do not import seqampc.cli; their option
    helpers live in seqampc.utils.options."""
    code = ("import sys; import seqampc.evaluation.command, seqampc.training.command, seqampc.study.command; "
            "print('seqampc.cli' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
    from seqampc import cli
    from seqampc.utils.options import float_option, int_option

    assert cli._int_arg is int_option and int_option("--n", "3") == 3 and float_option("--x", "2.5") == 2.5
    for bad, fn, match in (("0", int_option, "--n must be positive"), ("x", int_option, "expects an integer"),
                           ("nan", float_option, "finite"), ("x", float_option, "expects a number")):
        with pytest.raises(SeqampcError, match=match):
            fn("--n" if fn is int_option else "--x", bad)


def test_study_skips_exactly_the_current_stages(get_design, tmp_path):
    """run_study asks artefacts.is_current for every stage: a rerun skips all of them; a changed evaluation setting
    reruns only the evaluations; a deleted run is retrained, and its evaluation stays current because the retrained
    run has the same identity (same settings and datasets; training is deterministic on CPU) (tiny sizes, ~10 s)."""
    import shutil

    from seqampc.study import run_study
    from seqampc.study.presets import StudyConfig, SystemStudy

    get_design("kinematic_vehicle")  # the session's cached design: the design stage is current from the start
    st = SystemStudy("kinematic_vehicle", n_train=8, n_val=4, n_test=4, train={"epochs": 1, "patience": 1},
                     evaluate={"rollouts": 2, "open_loop_points": 4, "expert_rollouts": 0, "disturbance": False})
    cfg = StudyConfig(name="tiny", systems=(st,), workers=1)

    def stages(c):
        logs: list[str] = []
        run_study(c, tmp_path, device="cpu", progress=False, write_report=False, log=logs.append)
        return [line.split("kinematic_vehicle: ")[1].split(" (")[0].split(" in ")[0]
                for line in logs if line.startswith("[stage]")]

    assert stages(cfg) == ["generate train", "generate val", "generate test", "train mlp_s0", "evaluate mlp_s0",
                           "train rnn_s0", "evaluate rnn_s0"]
    assert stages(cfg) == []
    more = dataclasses.replace(cfg, systems=(dataclasses.replace(st, evaluate={**st.evaluate, "rollouts": 3}),))
    assert stages(more) == \
        ["evaluate mlp_s0", "evaluate rnn_s0"]
    shutil.rmtree(tmp_path / "runs" / "kinematic_vehicle" / "rnn_s0")
    assert stages(more) == ["train rnn_s0"]


def test_evaluation_identity_records_the_cost_gate(tmp_path):
    """A changed gate (or gamma) is a different evaluation; metrics from before the gate was recorded count as
    the strict gate."""
    from seqampc.evaluation import EvalConfig, evaluation_identity

    run, ev = tmp_path / "run", tmp_path / "eval"
    run.mkdir()
    ev.mkdir()
    rid = {"config": {"lr": 0.001}}
    (run / "run.json").write_text(json.dumps({"status": "done", "identity": rid}))
    cfg = EvalConfig(rollouts=4, expert_rollouts=2, progress=False)
    stored = json.loads(json.dumps(dataclasses.asdict(cfg)))
    legacy = {k: v for k, v in stored.items() if k not in ("gate", "gamma")}
    for written in (stored, legacy):
        (ev / "metrics.json").write_text(json.dumps({"eval_config": written, "run_identity": rid}))
        assert artefacts.is_current("evaluation", ev, evaluation_identity(cfg, run))
        for other in (EvalConfig(rollouts=4, expert_rollouts=2, gate="leq"),
                      EvalConfig(rollouts=4, expert_rollouts=2, gate="decrease", gamma=0.5)):
            assert not artefacts.is_current("evaluation", ev, evaluation_identity(other, run))
    dec = EvalConfig(rollouts=4, expert_rollouts=2, gate="decrease", gamma=0.5)
    (ev / "metrics.json").write_text(json.dumps({"eval_config": dataclasses.asdict(dec), "run_identity": rid}))
    assert artefacts.is_current("evaluation", ev, evaluation_identity(dec, run))
    assert not artefacts.is_current("evaluation", ev, evaluation_identity(EvalConfig(
        rollouts=4, expert_rollouts=2, gate="decrease", gamma=1.0), run))
    with pytest.raises(SeqampcError, match="gate must be one of"):
        EvalConfig(gate="<")
