"""studies/ablation.py: the best-combination rule, the acceptance check and the rendering of ABLATION.md and of
the report's "Improved controller" section, on a small folder of synthetic per-seed records (no training)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ab():
    spec = importlib.util.spec_from_file_location("ablation_study", ROOT / "studies" / "ablation.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is built
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def _metrics(steps: float, succ: float, target: float, expert: float = 40.0, safe_dist: float = 100.0) -> dict:
    cl = {"n": 200, "n_steps": 32000, "naive_safe_pct": 30.0, "wrapped_safe_pct": 100.0,
          "intervention_steps_pct": steps, "intervention_rollouts_pct": 95.0, "target_reached_pct": target,
          "naive_target_reached_pct": 5.0, "candidate_ok_steps_pct": 99.0,
          "reasons_pct": {"n": 100, "state": 60.0, "terminal": 50.0, "cost": 30.0},
          "cost_ratio": {"n": 90, "mean": 1.5}, "expert": {"n": 100, "target_reached_pct": expert}}
    return {"open_loop": {"n": 500, "successor_feasible_pct": succ, "state_fail_pct": 40.0, "terminal_fail_pct": 55.0},
            "closed_loop": cl, "closed_loop_disturbed": dict(cl, wrapped_safe_pct=safe_dist,
                                                             intervention_steps_pct=steps + 1)}


# config -> per-seed (intervention steps, successor feasibility, wrapped target reached)
_KIN = {"baseline": [(80.0, 40.0, 4.0), (82.0, 42.0, 6.0), (84.0, 44.0, 8.0)],
        "margin": [(70.0, 50.0, 30.0), (71.0, 51.0, 32.0), (72.0, 52.0, 34.0)],  # helps: -11 points
        "mae": [(79.0, 41.0, 5.0), (81.0, 43.0, 6.0), (83.0, 45.0, 7.0)],  # -1 point: below the threshold
        "gate_leq": [(80.0, 40.0, 4.0), (82.0, 42.0, 6.0), (84.0, 44.0, 8.0)],  # equal to strict
        "gate_decrease": [(50.0, 40.0, 4.0), (52.0, 42.0, 6.0), (54.0, 44.0, 8.0)]}  # not valid on vehicles


def _records(ab, table: dict, system: str = "kinematic_vehicle") -> dict[str, list[dict]]:
    b = ab.BUDGET[system]
    cfgs = {c.name: c for c in ab.single_levers(b)}
    return {name: [ab.record(system, cfgs[name], seed, _metrics(*row), b, {"train": 10.0}, "python x.py")
                   for seed, row in enumerate(rows)] for name, rows in table.items()}


def _write(folder: Path, system: str, recs: dict[str, list[dict]]) -> None:
    for name, rows in recs.items():
        for r in rows:
            p = folder / "ablation" / system / name / f"seed{r['seed']}.json"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(r))


def test_rule_takes_the_lever_that_clearly_helps_and_refuses_an_invalid_gate(ab):
    b = ab.BUDGET["kinematic_vehicle"]
    best, rows = ab.choose_best(b, _records(ab, _KIN))
    by = {r["config"]: r for r in rows}
    assert by["margin"]["helps"] and by["margin"]["gain"] == pytest.approx(11.0)
    assert by["margin"]["need"] == pytest.approx(2.0)  # both seed std are 1 and 2 -> pooled 1.58 < 2 points
    assert not by["mae"]["helps"] and by["mae"]["gain"] == pytest.approx(1.0)
    assert not by["gate_leq"]["helps"]
    assert not by["gate_decrease"]["helps"] and "not valid" in by["gate_decrease"]["note"]
    assert by["gate_decrease"]["gain"] == pytest.approx(30.0)  # measured, reported, but not chosen
    assert best.margin and not best.augment and not best.dagger and best.train == {} and best.gate == "strict"
    assert best.levers == ("margin data",)
    same = next(c for c in ab.single_levers(b) if c.signature() == best.signature())
    assert same.name == "margin"


def test_rule_refuses_a_lever_with_an_unsafe_rollout_and_weighs_the_seed_spread(ab):
    b = ab.BUDGET["kinematic_vehicle"]
    recs = _records(ab, {"baseline": _KIN["baseline"], "mae": [(60.0, 40.0, 4.0), (80.0, 40.0, 4.0),
                                                             (70.0, 40.0, 4.0)]})
    best, rows = ab.choose_best(b, recs)  # gain 12 points, pooled std sqrt((4 + 100) / 2) = 7.2: helps
    assert rows[0]["helps"] and rows[0]["need"] == pytest.approx((52.0) ** 0.5)
    assert best.train == {"loss": "mae"}
    recs["mae"][1]["metrics"]["closed_loop_disturbed"]["wrapped_safe_pct"] = 99.5
    best, rows = ab.choose_best(b, recs)
    assert not rows[0]["helps"] and "unsafe" in rows[0]["note"] and best.train == {}


def _gated(ab, b, table: dict) -> dict[str, list[dict]]:
    """Records of ``<lever>+<gate>`` configurations (the lever's runs evaluated with the gate)."""
    cfgs = {c.name: c for c in ab.single_levers(b)}
    out = {}
    for name, rows in table.items():
        lever, gate = name.split("+")
        cfg = ab.under_gate(cfgs[lever], cfgs[gate])
        out[name] = [ab.record(b.system, cfg, seed, _metrics(*row), b, {}, "python x.py") for seed, row in
                     enumerate(rows)]
    return out


def test_rule_picks_the_gate_first_then_judges_training_levers_with_it(ab):
    b = ab.BUDGET["quadcopter"]  # the decrease gate is valid here
    assert b.primary == ("intervention_steps", "min") and b.seeds == (0, 1, 2)
    strict = {"baseline": [(84.0, 20.0, 100.0)] * 3,
              "feasibility": [(86.0, 88.0, 100.0)] * 3,  # strict: no better than the baseline
              "cost": [(84.0, 30.0, 100.0)] * 3,
              "margin": [(70.0, 60.0, 100.0)] * 3,  # strict: 14 points better, with the gate worse
              "gate_leq": [(84.0, 20.0, 100.0)] * 3,
              "gate_decrease": [(60.0, 20.0, 100.0)] * 3,
              "gate_decrease_g0.1": [(46.0, 20.0, 100.0)] * 3}
    recs = _records(ab, strict, "quadcopter") | _gated(ab, b, {
        "feasibility+gate_decrease_g0.1": [(30.0, 88.0, 100.0)] * 3,  # with the gate: 16 points better
        "cost+gate_decrease_g0.1": [(20.0, 30.0, 100.0), (30.0, 30.0, 100.0), (40.0, 30.0, 100.0)],
        "margin+gate_decrease_g0.1": [(50.0, 60.0, 100.0)] * 3})
    gate, gate_rows = ab.choose_gate(b, recs)
    assert gate.name == "gate_decrease_g0.1" and gate.gamma == 0.1  # lowers 84 -> 46, more than gamma 0.5's 60
    assert [r["config"] for r in gate_rows] == ["gate_leq", "gate_decrease", "gate_decrease_g0.1"]
    best, rows = ab.choose_best(b, recs)
    by = {r["config"]: r for r in rows}
    assert by["feasibility+gate_decrease_g0.1"]["against"] == "gate_decrease_g0.1"
    assert by["feasibility+gate_decrease_g0.1"]["helps"] and by["feasibility+gate_decrease_g0.1"]["gain"] == 16.0
    assert by["cost+gate_decrease_g0.1"]["helps"]  # gain 16, need sqrt((0 + 100) / 2) = 7.07
    assert not by["margin+gate_decrease_g0.1"]["helps"]  # helped under strict, not with the chosen gate
    assert "margin" not in by  # the strict records of a training lever are not what is judged once a gate wins
    assert best.gate == "decrease" and best.gamma == 0.1 and not best.margin
    assert best.train == {**b.feasibility, **b.cost}
    assert best.levers == ("feasibility loss", "cost loss", "gate decrease (gamma 0.1)")
    one = ab.under_gate(next(c for c in ab.single_levers(b) if c.name == "feasibility"), gate)
    assert one.signature() == ab.Config("x", (), train=dict(b.feasibility), gate="decrease", gamma=0.1).signature()
    cfgs = {c.name: c for c in ab.single_levers(b)}
    for lever in ab.training_levers(b):  # a gated configuration evaluates exactly the lever's own runs
        src = ab.source_of(ab.under_gate(lever, gate))
        assert src.name == lever.name and src.signature() == cfgs[lever.name].signature()
    assert ab.source_of(cfgs["gate_decrease_g0.1"]).signature() == cfgs["baseline"].signature()
    assert ab._order(["best", "cost+gate_decrease_g0.1", "feasibility+gate_decrease_g0.1", "gate_leq",
                      "baseline"]) == ["baseline", "gate_leq", "feasibility+gate_decrease_g0.1",
                                       "cost+gate_decrease_g0.1", "best"]


def test_combinations_beyond_the_rule_are_measured_but_never_chosen(ab):
    b = ab.BUDGET["quadcopter"]
    assert b.extra[0] == ("feasibility", "dagger", "gate_decrease_g0.1")
    c = ab.combination(b, b.extra[0])
    assert c.beyond_rule and c.dagger and not c.margin and c.train == b.feasibility
    assert (c.gate, c.gamma, c.runs_of) == ("decrease", 0.1, None)
    assert c.levers == ("feasibility loss", "DAgger", "gate decrease (gamma 0.1)")
    with pytest.raises(ValueError, match="more than one gate"):
        ab.combination(b, ("gate_leq", "gate_decrease"))
    extra = ab.record(b.system, c, 0, _metrics(1.0, 99.0, 100.0), b, {}, "python x.py")
    recs = _records(ab, {"baseline": [(84.0, 20.0, 100.0)] * 3}, "quadcopter")
    best, rows = ab.choose_best(b, recs | {c.name: [extra] * 3})
    assert best.levers == () and c.name not in {r["config"] for r in rows}


def test_acceptance_rows_say_how_far_each_target_is_missed(ab):
    recs = _records(ab, {"margin": _KIN["margin"]})["margin"]
    rows = ab.acceptance("kinematic_vehicle", recs)
    safe, steps, target = rows
    assert safe["met"] and "safe" in safe["target"]
    assert not steps["met"] and steps["gap"] == pytest.approx(42.0)  # worst seed 72% against 30%
    assert target["met"] and "= 80% of it" in target["value"]  # wrapped 32% vs expert 40%: 80% of it exactly
    recs[0]["metrics"]["closed_loop"]["target_reached_pct"] = 27.0  # mean 31% < 32%: missed by 1 point
    target = ab.acceptance("kinematic_vehicle", recs)[2]
    assert not target["met"] and target["gap"] == pytest.approx(1.0)
    quad = ab.acceptance("quadcopter", recs)
    feas = next(r for r in quad if "successor" in r["target"])
    assert not feas["met"] and feas["gap"] == pytest.approx(30.0)  # worst seed 50%


def test_report_only_renders_the_committed_numbers(ab, tmp_path):
    recs = _records(ab, _KIN)
    best, rows = ab.choose_best(ab.BUDGET["kinematic_vehicle"], recs)
    recs["best"] = [dict(r, config="best", levers=list(best.levers)) for r in recs["margin"]]
    _write(tmp_path, "kinematic_vehicle", recs)
    (tmp_path / "ablation" / "kinematic_vehicle" / "decision.json").write_text(json.dumps(
        {"best": {"levers": list(best.levers)}, "rows": rows, "same_as": "margin"}))
    assert ab.main(["--report-only", str(tmp_path)]) == 0
    text = (tmp_path / "ABLATION.md").read_text()
    base = next(line for line in text.splitlines() if line.startswith("| baseline |"))
    cells = [c.strip() for c in base.strip("|").split("|")]
    assert cells[2] == "3 (0, 1, 2)" and cells[3].startswith("500 / 200 / 32000")
    assert cells[4] == "42.0 ± 2.0"  # successor feasibility 40, 42, 44
    assert cells[6] == "100.0 ± 0.0 / 100.0 ± 0.0"
    assert cells[7] == "82.0 ± 2.0"  # intervention steps
    assert cells[9] == "6.0 ± 2.0 / 5.0 ± 0.0 / 40.0 ± 0.0"
    assert cells[10] == "1.50 ± 0.00"
    assert "| margin | intervention_steps | baseline | 82.0 | 71.0 | +11.0 | 2.0 | 3 | yes |" in text
    assert "Best combination: **margin data** (identical to `margin`, whose runs it reuses)." in text
    assert ("| intervention steps <= 30% (nominal, every seed) | mean 71.0%, worst seed 72.0% | no | 42.0 points |"
            in text)
    assert ("| margin | min 100.0% | mean 71.0%, worst seed 72.0% (missed by 42.0) | 32.0% vs expert 40.0% = 80% of "
            "it | 2 of 3 |") in text  # every configuration against the targets
    sec = ab.report_section(tmp_path)
    assert sec.startswith("## Improved controller (ablation's best configuration)") and "ABLATION.md" in sec
    best_row = next(line for line in sec.splitlines() if line.startswith("| kinematic_vehicle | best |"))
    assert "| margin data | 3 | 51.0 ± 1.0 |" in best_row and "71.0 ± 1.0" in best_row


def test_report_only_refuses_a_folder_without_records(ab, tmp_path, capsys):
    assert ab.main(["--report-only", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no ablation/") and err.count("\n") == 1
    assert ab.report_section(tmp_path) == ""


def test_the_currency_configs_are_what_the_commands_run(ab, tmp_path):
    """The augment and DAgger stages run the CLI; their currency test (seqampc.artefacts.is_current) compares the
    identity of the config the ablation builds beside the command, which is the one the command builds."""
    import dataclasses

    from seqampc.aggregation.command import config_from_args
    from seqampc.cli import AUGMENT_FIELDS, build_parser
    from seqampc.data.augment import AugmentConfig
    from seqampc.utils.cli_fields import field_values

    parser = build_parser()
    for b in ab.BUDGET.values():
        if b.augment:
            _, cmd, cfg = ab.augment_job(b, tmp_path / "train")
            args = parser.parse_args([*cmd, "--quiet"])
            assert AugmentConfig(**field_values(args, "seqampc.data.augment:AugmentConfig", AUGMENT_FIELDS)) == cfg
        if b.dagger:
            cmd, acfg = ab.dagger_job(b, 1, tmp_path / "s", tmp_path / "d", tmp_path / "v", tmp_path / "r")
            got = config_from_args(parser.parse_args([*cmd, "--quiet"]))
            assert got == acfg and dataclasses.replace(acfg, rounds=9).identity() == got.identity()
