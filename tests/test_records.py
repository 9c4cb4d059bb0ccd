"""Typed evaluation records (seqampc.evaluation.records): the metrics.json of every layout reads into one typed
record (the older layouts through the migrations), and a malformed file is one line naming it."""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import pytest
from test_report import _write_eval

from seqampc import systems
from seqampc.errors import SeqampcError
from seqampc.evaluation.records import (METRICS_SCHEMA, MIGRATIONS, EvalRecord, Measure, migrate, read_record,
                                        record_from_dict)
from seqampc.evaluation.report import build_report, load_eval


@pytest.fixture(scope="module")
def new_layout(tmp_path_factory) -> dict:
    """A metrics dict in the current layout (what ``seqampc evaluate`` writes today)."""
    d = _write_eval(tmp_path_factory.mktemp("ev") / "e", systems.make("kinematic_vehicle"), "rnn", 1,
                    disturbed=True)
    m = json.loads((d / "metrics.json").read_text())
    m["protocol"] = {"name": "paper", "gate": "decrease", "tol": 1e-6, "check": "tightened",
                     "check_kinds": ["state", "input", "terminal"], "first_candidate": "shifted",
                     "intervention": "intervention_rollouts_pct", "test_preset": None}
    m["eval_config"] = {"gate": "decrease", "gamma": 0.1, "rollouts": 100}
    m["provenance"]["command"] = "seqampc evaluate --run runs/rnn1 --data data/test --out ev"
    m["run_identity"] = {"config": {"policy": "rnn", "feasibility_weight": 1.0, "loss": "huber"}}
    m["content"] = {"design_hash": "abc", "test": [{"content_hash": "t1"}], "run": {"train": [{"content_hash": "r1"}]}}
    for sec in (m["closed_loop"], m["closed_loop_disturbed"]):
        sec["safety_intervention_steps_pct"] = 30.0
        sec["cost_only_intervention_steps_pct"] = 15.0
        sec["cost_ratio"]["mean"] = float("nan")  # no rollout counted: json writes NaN
    return m


def _old(m: dict, *steps: str) -> dict:
    """``m`` in the layout before the migrations ``steps`` (a file written before those keys existed)."""
    m = copy.deepcopy(m)
    if "protocol" in steps:  # before the evaluation protocols: the gate stood in eval_config only
        del m["protocol"]
    if "fraction" in steps:  # before data scaling (full training set)
        del m["training"]["fraction"]
    if "plant" in steps:
        for k in ("closed_loop", "closed_loop_disturbed"):
            m[k].pop("plant")
        m["closed_loop"].pop("disturbance")
    if "policy_label" in steps:
        del m["policy_label"]
    if "command" in steps:  # the command line as an argv list
        m["provenance"]["argv"] = m["provenance"].pop("command").split()
    return m


def _not_recorded_before_protocols(r: EvalRecord) -> EvalRecord:
    """``r`` without what a file written before the protocols cannot say (tolerance and rows checked)."""
    return dataclasses.replace(r, protocol=dataclasses.replace(r.protocol, tol=None, check_kinds=None))


def test_the_record_has_typed_fields(new_layout, tmp_path):
    r = record_from_dict(new_layout, tmp_path / "metrics.json")
    assert r.schema == METRICS_SCHEMA and r.migrations == () and r.dir == tmp_path
    assert (r.system, r.policy, r.policy_label, r.seed) == ("kinematic_vehicle", "rnn", "Seq-AMPC", 1)
    assert r.training.fraction == 1.0 and r.training.epochs == 4100 and r.training.dagger_rounds == 0
    assert r.open_loop.successor_feasible_pct == Measure(35.0, (33.0, 37.0), 200)
    cl, cd = r.closed_loop, r.closed_loop_disturbed
    assert (cl.plant, cl.disturbance, cd.plant, cd.disturbance) == ("nominal", 0.0, "disturbed", 0.005)
    assert cl.naive_safe_pct == Measure(92.0, (90.0, 94.0), 100)
    assert cl.reasons_pct.terminal == Measure(90.0, (88.0, 92.0), 500)  # n: the intervention steps
    assert cl.reasons_rollouts_pct.terminal.n == 40
    assert math.isnan(cl.cost_ratio.mean.value) and cl.cost_ratio.median == Measure(1.05, None, 80)
    assert cl.expert.target_reached_pct == Measure(97.0, (92.0, 99.0), 100)
    assert cl.safety_intervention_steps_pct.value == 30.0 and cl.safety_intervention_rollouts_pct is None
    assert r.protocol.gate == "decrease" and r.protocol.check_kinds == ("state", "input", "terminal")
    assert r.gamma == 0.1 and r.levers == (("loss", "huber"), ("feasibility_weight", 1.0))
    assert r.content.test == ("t1",) and r.content.train == ("r1",)
    assert r.measure("closed_loop", "wrapped_safe_pct").value == 100.0
    assert r.measure("open_loop", "feasible_pct").n == 200
    e = load_eval_of(new_layout, tmp_path)
    assert e.variant == "loss huber, feasibility_weight 1, gate decrease (gamma 0.1)"
    assert e.label == "Seq-AMPC + " + e.variant


def load_eval_of(m: dict, d):
    d.mkdir(parents=True, exist_ok=True)
    (d / "metrics.json").write_text(json.dumps(m))
    return load_eval(d)


@pytest.mark.parametrize("step", ["fraction", "plant", "policy_label", "command"])
def test_each_older_layout_reads_into_the_same_record(new_layout, tmp_path, step):
    path = tmp_path / "metrics.json"
    old = _old(new_layout, step)
    assert old != new_layout
    r_old, r_new = record_from_dict(old, path), record_from_dict(new_layout, path)
    assert r_old == r_new
    assert r_old.migrations == (step,)
    before = copy.deepcopy(old)
    assert migrate(old)[0] != old and old == before  # migrate works on a copy


def test_the_command_of_the_oldest_layout_stood_at_the_top(new_layout, tmp_path):
    old = copy.deepcopy(new_layout)
    old["command"] = old["provenance"].pop("command")
    r = record_from_dict(old, tmp_path / "metrics.json")
    assert r == record_from_dict(new_layout, tmp_path / "metrics.json") and r.migrations == ("command",)


def test_a_file_before_the_protocols_is_the_paper_protocol_with_its_gate(new_layout, tmp_path):
    path = tmp_path / "metrics.json"
    r_old = record_from_dict(_old(new_layout, "protocol"), path)
    r_new = record_from_dict(new_layout, path)
    assert r_old.migrations == ("protocol",)
    assert r_old.protocol.name == "paper" and r_old.protocol.gate == "decrease"  # from eval_config
    assert r_old == _not_recorded_before_protocols(r_new)
    no_gate = _old(new_layout, "protocol")
    del no_gate["eval_config"]["gate"]
    assert record_from_dict(no_gate, path).protocol.gate == "strict"  # the paper's gate


def test_the_oldest_layout_reads_into_the_same_record(new_layout, tmp_path):
    old = _old(new_layout, *(name for name, _ in MIGRATIONS))
    r_old = record_from_dict(old, tmp_path / "metrics.json")
    assert r_old.migrations == tuple(name for name, _ in MIGRATIONS)
    assert r_old == _not_recorded_before_protocols(record_from_dict(new_layout, tmp_path / "metrics.json"))
    # and the report renders both alike (same relative paths; its timestamp line aside)
    a, b = (build_report([load_eval_of(m, tmp_path / which / "ev").dir], tmp_path / which / "R.md").path.read_text()
            for which, m in (("old", old), ("new", new_layout)))
    assert "gate decrease" in a and "Table 4b: safety-driven" in a
    strip = lambda t: [x for x in t.splitlines() if not x.startswith("Generated ")]
    assert strip(a) == strip(b)


@pytest.mark.parametrize("edit, why", [
    (lambda m: m.update(seed="x"), "invalid literal"),
    (lambda m: m["closed_loop"].update(naive_safe_pct="92"), "closed_loop.naive_safe_pct is '92', not a number"),
    (lambda m: m["open_loop"].update(feasible_pct_ci95=[1.0]), "open_loop.feasible_pct_ci95"),
    (lambda m: m.update(open_loop=[1, 2]), "open_loop is list, not an object"),
    (lambda m: m["training"].update(epochs=4.5), "training.epochs is 4.5, not a whole number"),
    (lambda m: m["closed_loop"]["reasons_pct"].update(state=True), "closed_loop.reasons_pct.state is True"),
    (lambda m: m.update(schema=2), "metrics schema 2 is not supported (expected 1)"),
    (lambda m: m.pop("seed"), "metrics lack seed"),
])
def test_a_malformed_metrics_file_is_one_line_naming_it(new_layout, tmp_path, edit, why):
    m = copy.deepcopy(new_layout)
    edit(m)
    d = tmp_path / "ev"
    d.mkdir()
    (d / "metrics.json").write_text(json.dumps(m))
    for call in (lambda: read_record(d), lambda: build_report([d], tmp_path / "R.md")):
        with pytest.raises(SeqampcError) as exc:
            call()
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith(str(d / "metrics.json")), msg
        assert why in msg and "re-run `seqampc evaluate`" in msg, msg


@pytest.mark.parametrize("text, why", [("{not json", "unreadable metrics file"), ("[1, 2]", "schema 'list'")])
def test_an_unreadable_metrics_file_is_one_line_naming_it(tmp_path, text, why):
    (tmp_path / "metrics.json").write_text(text)
    with pytest.raises(SeqampcError) as exc:
        read_record(tmp_path / "metrics.json")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(str(tmp_path / "metrics.json")) and why in msg, msg
