"""The study's second edition (issue #15) at CI scale: both protocols and the improved Seq-AMPC as study stages,
exported and rendered; the ``second`` preset's shape; its wall-time estimate."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from seqampc.errors import SeqampcError

ROOT = Path(__file__).resolve().parents[1]
IMPROVED = {"feasibility_weight": 1.0, "gate": "decrease", "gamma": 0.1}
RUNS = ("mlp_s0", "rnn_s0", "rnn_improved_s0")


def _module(name: str):
    spec = importlib.util.spec_from_file_location(f"seqampc_test_{name}", ROOT / "studies" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tiny():
    from seqampc.study import StudyConfig, SystemStudy

    return StudyConfig(name="second_tiny", seeds=(0,), workers=1, systems=(SystemStudy(
        "kinematic_vehicle", n_train=30, n_val=10, n_test=10, train={"epochs": 1, "patience": 1},
        evaluate={"rollouts": 4, "open_loop_points": 10, "expert_rollouts": 0, "duration": 1.0},
        anchor_protocol=True, improved=IMPROVED),))


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory, design_cache):
    from seqampc.study import run_study

    out = tmp_path_factory.mktemp("study_second_tiny")
    logs: list[str] = []
    res = run_study(_tiny(), out, device="cpu", progress=False, log=logs.append)
    return out, res, logs


@pytest.mark.slow
def test_both_protocols_and_the_improved_runs_are_study_stages(tiny_study):
    from seqampc import data

    out, res, logs = tiny_study
    ev = out / "eval" / "kinematic_vehicle"
    assert sorted(p.name for p in ev.iterdir()) == sorted(RUNS + tuple(f"{r}_anchor" for r in RUNS))
    assert [e.name for e in res.evaluations] == [n for r in RUNS for n in (r, f"{r}_anchor")]
    anchor_set = data.open_dataset(out / "data" / "kinematic_vehicle" / "test_anchor")
    assert len(anchor_set) == 10 and tuple(anchor_set.system.obstacle_counts) == (0.2, 0.4, 0.4)
    assert tuple(data.open_dataset(out / "data" / "kinematic_vehicle" / "test").system.obstacle_counts) == ()
    for run in RUNS:
        paper = json.loads((ev / run / "metrics.json").read_text())
        anchor = json.loads((ev / f"{run}_anchor" / "metrics.json").read_text())
        assert paper["protocol"]["name"] == "paper" and paper["data"].endswith("test")
        assert anchor["protocol"]["name"] == "anchor" and anchor["data"].endswith("test_anchor")
        assert anchor["protocol"]["gate"] == "leq" and anchor["protocol"]["check"] == "untightened"
        assert paper["closed_loop"]["wrapped_safe_pct"] == 100.0 == paper["closed_loop_disturbed"]["wrapped_safe_pct"]
        improved = run.startswith("rnn_improved")
        assert paper["protocol"]["gate"] == ("decrease" if improved else "strict")
        assert paper["eval_config"]["gamma"] == (0.1 if improved else 1.0)
        assert paper["run_identity"]["config"].get("feasibility_weight") == (1.0 if improved else None)
        assert paper["run_identity"] == anchor["run_identity"]  # one trained run, two measurements
    stages = [line[len("[stage] "):] for line in logs if line.startswith("[stage]")]
    assert "kinematic_vehicle: generate test_anchor (10)" in stages
    assert "kinematic_vehicle: train rnn_improved_s0" in stages
    assert "kinematic_vehicle: evaluate rnn_improved_s0_anchor" in stages


@pytest.mark.slow
def test_a_rerun_skips_every_finished_stage(tiny_study):
    from seqampc.study import run_study

    out, _, _ = tiny_study
    logs: list[str] = []
    run_study(_tiny(), out, device="cpu", progress=False, write_report=False, log=logs.append)
    assert [line for line in logs if line.startswith("[stage]")] == []
    assert sum(line.startswith("[skip]") for line in logs) == 1 + 4 + 3 + 6  # design, data, train, evaluate


@pytest.mark.slow
def test_exported_report_has_both_protocols_and_the_improved_rows(tiny_study, tmp_path):
    out, _, _ = tiny_study
    export = _module("export_results")
    dst = tmp_path / "results"
    assert export.main(str(out), str(dst)) == 0
    assert sorted(p.name for p in (dst / "eval" / "kinematic_vehicle").iterdir()) == sorted(
        RUNS + tuple(f"{r}_anchor" for r in RUNS))
    assert (dst / "data" / "kinematic_vehicle" / "test_anchor" / "manifest.json").is_file()
    text = (dst / "REPORT.md").read_text()
    main, _, second = text.partition("## Protocol (b): `--protocol anchor`")
    assert second, "no protocol (b) section"
    for heading in ("### Table 1 (b)", "### Table 2 (b)", "### Table 2b (b)", "### Table 4 (b)", "### (a) vs (b)"):
        assert heading in second
    label = "Safe Seq-AMPC + feasibility_weight 1, gate decrease (gamma 0.1) (RNN; not the paper's method)"
    t2 = main.partition("## Table 2: closed loop")[2].partition("## Table 3")[0]
    assert t2.count(f"| {label} |") == 2  # nominal (Table 2) and disturbed (Table 2b)
    assert "| Safe Seq-AMPC + feasibility_weight 1 (RNN; not the paper's method) |" in second  # the anchor's gate
    # the comparison's cells are the two evaluations' numbers
    ev = dst / "eval" / "kinematic_vehicle"
    a, b = (json.loads((ev / n / "metrics.json").read_text())["closed_loop"] for n in ("mlp_s0", "mlp_s0_anchor"))
    row = next(r for r in second.partition("### (a) vs (b)")[2].splitlines() if r.startswith("| ST-Vehicle Kinematic "
                                                                                           "| AMPC (MLP) |"))
    d = b["intervention_steps_pct"] - a["intervention_steps_pct"]
    assert f"{a['intervention_steps_pct']:.1f} → {b['intervention_steps_pct']:.1f} ({d:+.1f})" in row


def test_improved_and_anchor_fields_are_checked():
    from seqampc.study import SystemStudy

    base = {"n_train": 30, "n_val": 10, "n_test": 10, "evaluate": {"rollouts": 4}}
    st = SystemStudy("quadcopter", **base, improved=IMPROVED, anchor_protocol=True)
    assert st.train_config("rnn", improved=True).feasibility_weight == 1.0
    assert st.train_config("rnn").feasibility_weight == 0.0 and st.train_config("mlp").feasibility_weight == 0.0
    assert (st.eval_config(improved=True).gate, st.eval_config(improved=True).gamma) == ("decrease", 0.1)
    assert st.eval_config().gate == "strict"
    anchor = st.eval_config(protocol="anchor", improved=True)
    assert (anchor.protocol, anchor.gate, anchor.gamma) == ("anchor", "leq", 1.0)  # the protocol's own gate
    for bad, msg in (({"stage_margin": 0.1}, "margin-expert"), ({"policy": "mlp"}, "Seq-AMPC"),
                     ({"epochs_x": 1}, "not a field of TrainConfig"), ({"seed": 1}, "set per run"),
                     ({"gate": "nope"}, "improved: gate")):
        with pytest.raises(SeqampcError, match=msg) as exc:
            SystemStudy("quadcopter", **base, improved=bad)
        assert "\n" not in str(exc.value)
    with pytest.raises(SeqampcError, match="set per run"):
        SystemStudy("quadcopter", **dict(base, evaluate={"rollouts": 4, "protocol": "anchor"}))


def test_second_preset_shape():
    from seqampc.study import PRESETS
    from seqampc.study.command import _preset

    cfg = _preset("second").select(None, None)  # what `seqampc study --preset second` builds first
    sizes = {st.system: st.n_train for st in cfg.systems}
    assert sizes == {"quadcopter": 96000, "kinematic_vehicle": 55000, "dynamic_vehicle": 116000}
    quad = next(st for st in cfg.systems if st.system == "quadcopter")
    assert quad.improved == {"dagger": {"rounds": 2, "rollouts": 32, "max_states": 500, "epochs": 10},
                             "gate": "decrease", "gamma": 0.1}  # the ablation's best (results/ABLATION.md)
    kin = next(st for st in cfg.systems if st.system == "kinematic_vehicle")
    # the kinematic vehicle on the reach task: DAgger with the strict gate (benchmarks/results/vehicle_task.md)
    assert kin.improved == {"dagger": {"rounds": 2, "rollouts": 32, "max_states": 500, "epochs": 10}}
    assert not quad.improved_trains and not kin.improved_trains
    assert kin.dagger_config(0).val_share == 0.2  # the rounds early-stop on their held-out states too
    dyn = next(st for st in cfg.systems if st.system == "dynamic_vehicle")
    assert dyn.improved == kin.improved and not dyn.improved_trains
    for st in cfg.systems:
        assert tuple(st.seeds or cfg.seeds) == (0, 1, 2) and st.anchor_protocol
        epochs = {st.train_config(p, improved=imp).epochs for p, imp in (("mlp", False), ("rnn", False),
                                                                         ("rnn", True))}
        assert len(epochs) == 1, (st.system, epochs)  # one epoch limit for both policies within a benchmark
    assert "estimate_wall.py second" in PRESETS["second"].description


def test_wall_time_estimate_reproduces_the_full_study_it_is_scaled_from():
    """Estimating ``full`` from its own stage times gives its recorded total (plus the stage time stages.json does
    not hold; training at the epoch limit, so never below); ``second`` scales it by its sizes."""
    from seqampc.study import PRESETS

    est_mod = _module("estimate_wall")
    results = ROOT / "results"
    rows = json.loads((results / "stages.json").read_text())
    recorded = sum(r["wall_s"] + r.get("interrupted_s", 0.0) for r in rows if r["stage"] != "report"
                   and not r["stage"].endswith("design")) + sum(est_mod.UNRECORDED_S.values())
    full = est_mod.estimate(PRESETS["full"], results)
    assert recorded <= full["total"] <= 1.05 * recorded
    assert full["total_sped_up"] < full["total"]
    second = est_mod.estimate(PRESETS["second"], results)
    kin_full, kin_second = full["kinematic_vehicle"], second["kinematic_vehicle"]
    # the second edition's vehicles run the reach task, whose test set already has the anchor protocol's
    # 0/1/2 obstacles in 20/40/40 %: no second test set (full: the arena task, which needs one); the DAgger rounds
    # of its improved Seq-AMPC label states too (counted as generation)
    import dataclasses

    kin = next(st for st in PRESETS["second"].systems if st.system == "kinematic_vehicle")
    plain = dataclasses.replace(PRESETS["second"], systems=(dataclasses.replace(kin, improved={}),))
    kin_plain = est_mod.estimate(plain, results)["kinematic_vehicle"]
    assert np.isclose(kin_plain["generate"] / kin_full["generate"], (55000 + 2000 + 1000) / (3000 + 400 + 1000))
    assert kin_second["generate"] > kin_plain["generate"] and kin_second["train"] > kin_plain["train"]
    assert second["total"] > full["total"]


DAGGER = {"dagger": {"rounds": 1, "rollouts": 3, "steps": 10, "max_states": 4, "epochs": 1, "evaluate": False},
          "gate": "decrease", "gamma": 0.1}
"""The quadcopter's shape of ``second`` (DAgger + the decrease gate, no training levers) at CI scale."""
DAGGER_RUN = "rnn_improved_dagger_s0"


@pytest.fixture(scope="module")
def dagger_study(tiny_study, tmp_path_factory):
    """The tiny study's data and runs (copied) with DAgger as the improved controller: only the DAgger rounds from
    ``rnn_s0`` and their evaluations run."""
    import dataclasses
    import shutil

    from seqampc.study import run_study

    src, _, _ = tiny_study
    out = tmp_path_factory.mktemp("study_second_dagger")
    for sub in ("data", "runs", "eval"):  # (not the tiny study's improved runs)
        shutil.copytree(src / sub, out / sub, ignore=shutil.ignore_patterns("rnn_improved*"))
    shutil.copy2(src / "study.json", out / "study.json")
    cfg = _tiny()
    cfg = dataclasses.replace(cfg, systems=(dataclasses.replace(cfg.systems[0], improved=DAGGER),))
    logs: list[str] = []
    res = run_study(cfg, out, device="cpu", progress=False, log=logs.append)
    return out, cfg, res, logs


@pytest.mark.slow
def test_dagger_rounds_are_a_study_stage_and_their_last_round_is_evaluated(dagger_study, tmp_path):
    from seqampc.study import run_study
    from seqampc.training.warm import source_identity

    out, cfg, res, logs = dagger_study
    stages = [line[len("[stage] "):] for line in logs if line.startswith("[stage]")]
    sys_ = "kinematic_vehicle"
    assert stages == [f"{sys_}: dagger {DAGGER_RUN}", f"{sys_}: evaluate {DAGGER_RUN}",
                      f"{sys_}: evaluate {DAGGER_RUN}_anchor", "report"]  # rnn_s0 is not trained twice
    adir = out / "runs" / sys_ / DAGGER_RUN
    round_run = adir / "round_1" / "run"
    assert not (out / "runs" / sys_ / "rnn_improved_s0").exists()
    rm = json.loads((adir / "round_1" / "metrics.json").read_text())
    assert 0 < rm["states"]["labelled"] <= 4 and rm["train"]["epochs_run"] == 1
    assert [e.name for e in res.evaluations][-2:] == [DAGGER_RUN, f"{DAGGER_RUN}_anchor"]
    run_id = json.loads((round_run / "run.json").read_text())["identity"]
    assert run_id["config"]["init_from"] == source_identity(out / "runs" / sys_ / "rnn_s0")  # started from rnn_s0
    for en, gate in ((DAGGER_RUN, "decrease"), (f"{DAGGER_RUN}_anchor", "leq")):
        m = json.loads((out / "eval" / sys_ / en / "metrics.json").read_text())
        assert Path(m["run"]) == round_run and m["run_identity"] == run_id  # the final round's policy
        assert m["training"]["dagger_rounds"] == 1 and m["protocol"]["gate"] == gate
        assert m["closed_loop"]["wrapped_safe_pct"] == 100.0 or en.endswith("_anchor")  # (its untightened check)
    plain = json.loads((out / "eval" / sys_ / "rnn_s0" / "metrics.json").read_text())
    assert "dagger_rounds" not in plain["training"]
    label = "Safe Seq-AMPC + DAgger (1 round), gate decrease (gamma 0.1) (RNN; not the paper's method)"
    main = (out / "REPORT.md").read_text().partition("## Protocol (b)")[0]
    t2 = main.partition("## Table 2: closed loop")[2].partition("## Table 3")[0]
    assert t2.count(f"| {label} |") == 2  # nominal and disturbed
    dst = tmp_path / "results"
    assert _module("export_results").main(str(out), str(dst)) == 0
    for f in ("aggregate.json", "rounds.csv", "round_1/metrics.json", "round_1/run/run.json"):
        assert (dst / "runs" / sys_ / DAGGER_RUN / f).is_file(), f
    assert not (dst / "runs" / sys_ / DAGGER_RUN / "round_1" / "data").exists()  # no datasets exported
    again: list[str] = []
    run_study(cfg, out, device="cpu", progress=False, write_report=False, log=again.append)
    assert [line for line in again if line.startswith("[stage]")] == []
    assert f"[skip] {sys_}: dagger {DAGGER_RUN} (already complete)" in again


def test_dagger_fields_are_checked():
    from seqampc.study import SystemStudy

    base = {"n_train": 30, "n_val": 10, "n_test": 10, "evaluate": {"rollouts": 4}}
    st = SystemStudy("quadcopter", **base, improved=DAGGER)
    assert st.dagger and not st.improved_trains
    acfg = st.dagger_config(seed=2, workers=3, progress=False)
    assert (acfg.rounds, acfg.rollouts, acfg.max_states, acfg.epochs, acfg.seed, acfg.workers) == (1, 3, 4, 1, 2, 3)
    assert st.train_config("rnn", improved=True) == st.train_config("rnn")  # "dagger" is no TrainConfig field
    assert SystemStudy("quadcopter", **base, improved=IMPROVED).dagger_config() is None
    both = SystemStudy("quadcopter", **base, improved={**IMPROVED, **DAGGER})
    assert both.improved_trains and both.train_config("rnn", improved=True).feasibility_weight == 1.0
    for bad, msg in (({"roundz": 1}, "improved dagger 'roundz': not a field of AggregateConfig"),
                     ({"seed": 1}, "improved dagger 'seed': set per run"),
                     ({"workers": 1}, "set per run"), ({"rounds": 0}, "improved dagger: rounds must be"),
                     ({"beta": 2.0}, "beta must be in"), ([2], "must be a non-empty dict"),
                     ({}, "must be a non-empty dict")):
        with pytest.raises(SeqampcError, match=msg) as exc:
            SystemStudy("quadcopter", **base, improved={"dagger": bad})
        assert "\n" not in str(exc.value)


def test_wall_time_estimate_counts_dagger_rounds_instead_of_a_second_training():
    """The ``second`` quadcopter (DAgger from ``rnn_s<seed>``, no training levers): its estimate is the one without
    improved runs plus the rounds (:func:`dagger`: 2 x 10 epochs on 96K + the labelled states) and the last
    round's evaluations; no 30-epoch improved training."""
    import dataclasses

    from seqampc.study import PRESETS

    est_mod = _module("estimate_wall")
    results = ROOT / "results"
    second = PRESETS["second"]
    quad = next(st for st in second.systems if st.system == "quadcopter")
    plain = dataclasses.replace(second, systems=(dataclasses.replace(quad, improved={}),))
    a, b = est_mod.estimate(plain, results)["quadcopter"], est_mod.estimate(second, results)["quadcopter"]
    rt = est_mod.rates(results)
    seeds = second.seeds
    d = [est_mod.dagger(quad, s, rt) for s in seeds]
    assert np.isclose(b["train"] - a["train"], sum(x["train"] for x in d))
    assert np.isclose(sum(x["train"] for x in d), len(seeds) * 10 * (2 * 96000 + 500 + 1000) * rt["train"][
        ("quadcopter", "rnn")] / est_mod.TOPOLOGY_SPEEDUP["quadcopter"])  # the paper's Seq-AMPC: faster than results/
    assert np.isclose(b["generate"] - a["generate"], len(seeds) * 2 * 500 * rt["generate"]["quadcopter"])
    evals = sum(2 * quad.eval_config(s).rollouts * 2 * rt["evaluate"][("quadcopter", "rnn")] for s in seeds)
    assert np.isclose(b["evaluate"] - a["evaluate"], sum(x["evaluate"] for x in d) + evals)


@pytest.mark.slow
def test_a_gate_only_improved_controller_evaluates_the_plain_run_without_training_it_again(tiny_study,
                                                                                          tmp_path_factory):
    import dataclasses
    import shutil

    from seqampc.study import run_study

    src, _, _ = tiny_study
    out = tmp_path_factory.mktemp("study_second_gate_only")
    for sub in ("data", "runs", "eval"):
        shutil.copytree(src / sub, out / sub, ignore=shutil.ignore_patterns("rnn_improved*"))
    shutil.copy2(src / "study.json", out / "study.json")
    cfg = _tiny()
    cfg = dataclasses.replace(cfg, systems=(dataclasses.replace(cfg.systems[0],
                                                                improved={"gate": "decrease", "gamma": 0.1}),))
    logs: list[str] = []
    run_study(cfg, out, device="cpu", progress=False, write_report=False, log=logs.append)
    sys_ = "kinematic_vehicle"
    stages = [line[len("[stage] "):] for line in logs if line.startswith("[stage]")]
    assert stages == [f"{sys_}: evaluate rnn_improved_s0", f"{sys_}: evaluate rnn_improved_s0_anchor"]
    assert not (out / "runs" / sys_ / "rnn_improved_s0").exists()
    plain = json.loads((out / "eval" / sys_ / "rnn_s0" / "metrics.json").read_text())
    gated = json.loads((out / "eval" / sys_ / "rnn_improved_s0" / "metrics.json").read_text())
    assert Path(gated["run"]) == out / "runs" / sys_ / "rnn_s0" and gated["run_identity"] == plain["run_identity"]
    assert (gated["protocol"]["gate"], gated["eval_config"]["gamma"]) == ("decrease", 0.1)
    assert plain["protocol"]["gate"] == "strict"


def _stage_names(logs) -> list[str]:
    """The stages a study run announced, run or skipped, in order."""
    return [m.split("] ", 1)[1].removesuffix(" (already complete)") for m in logs
            if m.startswith(("[stage] ", "[skip] "))]


@pytest.mark.slow
def test_the_plan_is_every_stage_the_study_runs(tiny_study, dagger_study):
    """``plan_stages`` (the denominator of a long run's progress) lists exactly the stages the runner ran or
    skipped, in order: both protocols, the anchor test set, the improved runs and the DAgger rounds."""
    from seqampc.study import plan_stages

    _, _, logs = tiny_study
    plan = plan_stages(_tiny())
    assert plan == _stage_names(logs)
    assert "kinematic_vehicle: generate test_anchor (10)" in plan and "report" in plan
    _, cfg, _, dlogs = dagger_study
    assert plan_stages(cfg) == _stage_names(dlogs)
    assert any(": dagger " in n for n in plan_stages(cfg))


@pytest.mark.slow
def test_a_progress_snapshot_copies_the_finished_work_and_counts_the_stages(tiny_study, tmp_path, monkeypatch):
    """``export_results.py --progress`` (what a session commits while the second edition runs): the finished
    evaluations with their outcomes, the stage log, and PROGRESS.md with stages done of planned; a stage that has
    not run yet is counted as to do."""
    import json as _json

    from seqampc.study import presets

    out, _, _ = tiny_study
    monkeypatch.setitem(presets.PRESETS, "second_tiny", _tiny())
    exp = _module("export_results")
    assert exp.main(str(out), str(tmp_path / "snap"), partial=True) == 0
    snap = tmp_path / "snap"
    assert (snap / "stages.json").exists() and not (snap / "REPORT.md").exists()
    assert sorted(p.parent.name for p in snap.glob("eval/kinematic_vehicle/*/metrics.json")) == sorted(
        p.parent.name for p in out.glob("eval/kinematic_vehicle/*/metrics.json"))
    assert list(snap.glob("eval/kinematic_vehicle/*/outcomes.npz"))
    from seqampc.study import plan_stages

    n = len(plan_stages(_tiny()))
    text = (snap / "PROGRESS.md").read_text()
    assert f"**{n} of {n} stages done**" in text
    rows = _json.loads((out / "stages.json").read_text())
    (tmp_path / "partial").mkdir()
    __import__("shutil").copy2(out / "study.json", tmp_path / "partial" / "study.json")
    (tmp_path / "partial" / "stages.json").write_text(_json.dumps(rows[:3]))
    want = 3 + (0 if any(r["stage"].endswith(": design") for r in rows[:3]) else 1)  # (a cached design: no row)
    assert f"**{want} of {n} stages done**" in exp.progress(tmp_path / "partial", snap)


@pytest.mark.slow
def test_repair_evaluations_are_study_stages_with_their_own_rows(tiny_study, tmp_path_factory, monkeypatch):
    """``SystemStudy.repair``: Seq-AMPC on the full set and the improved controller are also evaluated with the
    repair step (``<run>_repair<k>``, paper protocol, the improved run with its gate), each with timed steps;
    nothing else reruns; the plan names them; the report labels them and renders Table 6 beside the runs
    without repair."""
    import dataclasses
    import shutil

    from seqampc.evaluation.report import build_report
    from seqampc.study import plan_stages, run_study

    monkeypatch.setattr("seqampc.utils.ccompile.find_compiler", lambda: None)  # the SX virtual machine: fast
    monkeypatch.setattr("seqampc.deploy.filter.find_compiler", lambda: None)
    src, _, _ = tiny_study
    out = tmp_path_factory.mktemp("study_second_repair")
    for sub in ("data", "runs", "eval"):
        shutil.copytree(src / sub, out / sub)
    shutil.copy2(src / "study.json", out / "study.json")
    cfg = _tiny()
    cfg = dataclasses.replace(cfg, systems=(dataclasses.replace(cfg.systems[0], repair=(1,), repair_timing=1),))
    logs: list[str] = []
    res = run_study(cfg, out, device="cpu", progress=False, log=logs.append)
    sys_ = "kinematic_vehicle"
    stages = [line[len("[stage] "):] for line in logs if line.startswith("[stage]")]
    assert stages == [f"{sys_}: evaluate rnn_s0_repair1", f"{sys_}: evaluate rnn_improved_s0_repair1", "report"]
    assert plan_stages(cfg) == _stage_names(logs)
    ev = out / "eval" / sys_
    plain, imp = (json.loads((ev / n / "metrics.json").read_text()) for n in ("rnn_s0", "rnn_improved_s0"))
    for name, base, gate in (("rnn_s0_repair1", plain, "strict"), ("rnn_improved_s0_repair1", imp, "decrease")):
        m = json.loads((ev / name / "metrics.json").read_text())
        assert m["run_identity"] == base["run_identity"] and m["protocol"]["name"] == "paper"
        assert m["protocol"]["gate"] == gate and m["eval_config"]["repair"] == 1
        assert m["eval_config"]["repair_settings"]["iterations"] == 1
        assert m["closed_loop"]["wrapped_safe_pct"] == 100.0 == m["closed_loop_disturbed"]["wrapped_safe_pct"]
        st = m["step_timing"]
        assert st["rollouts"] == 1 and st["safe_step"]["n"] == st["steps"] and not st["compiled"]
        assert st["worst_safe_step_of_expert_median_pct"] > 0
    assert [e.name for e in res.evaluations][-2:] == ["rnn_improved_s0_anchor", "rnn_improved_s0_repair1"]
    rep = build_report(res.evaluations, out / "REPORT2.md")
    text = rep.path.read_text()
    t6 = text.partition("## Table 6: the repair step")[2].partition("\n## ")[0]
    rows = [r for r in t6.splitlines() if r.startswith("| ST-Vehicle Kinematic")]
    labels = [r.split(" | ")[1] for r in rows]
    base, repaired = "Seq-AMPC (RNN)", "Safe Seq-AMPC + repair (1) (RNN; not the paper's method)"
    gated = "Safe Seq-AMPC + feasibility_weight 1, gate decrease (gamma 0.1)"
    assert labels == [base, base, repaired, repaired, f"{gated} (RNN; not the paper's method)",
                      f"{gated} (RNN; not the paper's method)", f"{gated}, repair (1) (RNN; not the paper's method)",
                      f"{gated}, repair (1) (RNN; not the paper's method)"]  # nominal and disturbed, base first
    nominal_repaired = rows[2].split(" | ")
    assert nominal_repaired[5] == "nominal" and "—" not in nominal_repaired[14:19]  # its timing cells
    # the protocol comparison pairs the run's own evaluations, not a repaired one
    cmp_rows = text.partition("### (a) vs (b)")[2].splitlines()
    row = next(r for r in cmp_rows if r.startswith("| ST-Vehicle Kinematic | Seq-AMPC (RNN) |"))
    rep1 = json.loads((ev / "rnn_s0_repair1" / "metrics.json").read_text())
    a, r1 = plain["closed_loop"]["intervention_steps_pct"], rep1["closed_loop"]["intervention_steps_pct"]
    cell = row.split(" | ")[9]  # Interv. steps: "a -> b (d)"
    assert cell.startswith(f"{a:.1f} →"), (cell, a, r1)
    again: list[str] = []
    run_study(cfg, out, device="cpu", progress=False, write_report=False, log=again.append)
    assert [line for line in again if line.startswith("[stage]")] == []
