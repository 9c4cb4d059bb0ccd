"""End to end: the CI preset of the study (every stage on every system, tiny sizes), resumability, metrics
schema, report; and the evaluation's one-line errors for bad input."""

from __future__ import annotations

import contextlib
import json
import time

import numpy as np
import pytest

from seqampc.cli import main
from seqampc.errors import SeqampcError

REQUIRED = {
    "open_loop": ["n", "feasible_pct", "successor_feasible_pct"],
    "closed_loop": ["n", "naive_safe_pct", "wrapped_safe_pct", "intervention_rollouts_pct", "intervention_steps_pct",
                    "target_reached_pct"],
}


@pytest.fixture(scope="module")
def ci_study(tmp_path_factory, design_cache, request):
    """The CI preset, run once per module (most of the suite's time; its users are marked ``slow`` by
    conftest.py). Every stage it starts and finishes is printed to the terminal, so a long run shows progress."""
    from seqampc.study import PRESETS, run_study

    out = tmp_path_factory.mktemp("study_ci")
    logs: list[str] = []
    plugins = request.config.pluginmanager
    terminal, capture = plugins.getplugin("terminalreporter"), plugins.getplugin("capturemanager")
    t0 = time.perf_counter()
    started = []

    def say(msg: str) -> None:
        logs.append(msg)
        if terminal is None or not msg.startswith(("[stage]", "[done]")):
            return
        with capture.global_and_fixture_disabled() if capture is not None else contextlib.nullcontext():
            if not started:  # off the line of progress dots
                terminal.write("\n")
                started.append(True)
            terminal.write_line(f"  ci study, {time.perf_counter() - t0:4.0f} s: {msg}")
            terminal.flush()

    rep = run_study(PRESETS["ci"], out, device="cpu", progress=False, log=say).report
    return out, rep, logs


def test_the_plan_is_the_stages_the_ci_study_ran(ci_study):
    """``seqampc.study.plan_stages`` names the CI study's stages as the runner ran them, in order."""
    from seqampc.study import PRESETS, plan_stages

    out, _, logs = ci_study
    ran = [m.split("] ", 1)[1].removesuffix(" (already complete)") for m in logs
           if m.startswith(("[stage] ", "[skip] "))]
    assert plan_stages(PRESETS["ci"]) == ran
    executed = [m.split("] ", 1)[1] for m in logs if m.startswith("[stage] ")]  # (skipped ones leave no row)
    assert [r["stage"] for r in json.loads((out / "stages.json").read_text())] == executed


def test_ci_study_runs_end_to_end(ci_study):
    out, rep, _ = ci_study
    text = rep.read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "Table 4"):
        assert heading in text
    evals = sorted(out.glob("eval/*/*/metrics.json"))
    # 3 systems x (mlp, rnn) + the quadcopter's 0.25 fraction
    assert len(evals) == 7
    for path in evals:
        m = json.loads(path.read_text())
        assert m["system"] in ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
        assert m["policy"] in ("mlp", "rnn")
        for sec, keys in REQUIRED.items():
            for k in keys:
                assert k in m[sec]
                if k.endswith("_pct"):
                    lo, hi = m[sec][k + "_ci95"]
                    assert 0 <= lo <= m[sec][k] <= hi <= 100
        for k in ("state", "terminal", "cost"):
            assert k in m["closed_loop"]["reasons_pct"] and k + "_ci95" in m["closed_loop"]["reasons_pct"]
        # the wrapper is safe whatever the (barely trained) network does, nominal and disturbed
        assert m["closed_loop"]["wrapped_safe_pct"] == 100.0
        assert m["closed_loop_disturbed"]["wrapped_safe_pct"] == 100.0
        assert m["provenance"]["git_commit"] and m["provenance"]["versions"]["torch"]
        assert (path.parent / "trajectory.png").stat().st_size > 1000
    stages = json.loads((out / "stages.json").read_text())
    assert all(r["status"] == "done" and r["wall_s"] >= 0 for r in stages)


def test_ci_study_resumes_without_redoing_work(ci_study):
    from seqampc.study import PRESETS, run_study

    out, _, _ = ci_study
    logs: list[str] = []
    run_study(PRESETS["ci"], out, device="cpu", progress=False, write_report=False, log=logs.append)
    redone = [line for line in logs if line.startswith("[stage]") and "design" not in line]
    assert redone == []


def test_evaluate_refuses_bad_input(ci_study, tmp_path, capsys):
    out, _, _ = ci_study
    run = out / "runs" / "kinematic_vehicle" / "mlp_s0"
    quad_test = out / "data" / "quadcopter" / "test"
    kin_test = out / "data" / "kinematic_vehicle" / "test"
    cases = [
        (["--run", str(run), "--data", str(quad_test)], "trained for kinematic_vehicle"),
        (["--run", str(tmp_path / "missing"), "--data", str(kin_test)], "does not exist"),
        (["--run", str(run), "--data", str(kin_test), "--rollouts", "100000"], "fewer than the 100000 rollouts"),
        (["--run", str(run), "--data", str(kin_test), "--rollouts", "x"], "expects an integer"),
    ]
    for args, msg in cases:
        rc = main(["evaluate", *args, "--out", str(tmp_path / "e"), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and msg in err and len(err.splitlines()) == 1, err
    rc = main(["report", str(tmp_path / "nothing"), "--out", str(tmp_path / "r.md")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    rc = main(["study", "--preset", "nope", "--out", str(tmp_path / "s")])
    assert rc == 2 and "unknown study preset" in capsys.readouterr().err


def test_open_loop_of_the_expert_data_is_fully_feasible(ci_study):
    """The stored expert solutions as 'proposals' pass the open-loop check at every test state."""
    from seqampc import data
    from seqampc.evaluation import open_loop

    out, _, _ = ci_study
    ds = data.open_dataset(out / "data" / "kinematic_vehicle" / "test")
    x0, V, p = np.asarray(ds.x0[:]), np.asarray(ds.V[:]), np.asarray(ds.p[:])
    lookup = {x.tobytes(): v for x, v in zip(x0, V)}

    def expert_proposals(x, pp):
        return np.stack([lookup.get(xi.tobytes(), np.full(V.shape[1:], np.nan)) for xi in x])

    res = open_loop(ds.system, ds.design, expert_proposals, x0, p)
    assert res["feasible_pct"] == 100.0 and res["n"] == len(ds)


def test_study_config_validation():
    from seqampc.study import PRESETS, SystemStudy

    with pytest.raises(SeqampcError, match="rollouts"):
        SystemStudy("kinematic_vehicle", n_train=10, n_val=5, n_test=5, evaluate={"rollouts": 10})
    with pytest.raises(SeqampcError, match="no system"):
        PRESETS["ci"].select(["nope"])


def test_a_grown_dataset_extends_and_a_stale_run_is_not_reused(ci_study, tmp_path):
    """Changing a preset's n_train extends the dataset (same samples first) and refuses, in one line, to pass off
    the run trained on the smaller set as current; deleting the run retrains it, and its evaluation is redone."""
    import dataclasses
    import shutil

    from seqampc import data
    from seqampc.study import PRESETS, run_study

    out, _, _ = ci_study
    study = tmp_path / "study"
    shutil.copytree(out, study, ignore=shutil.ignore_patterns("quadcopter", "dynamic_vehicle"))
    base = PRESETS["ci"].select(["kinematic_vehicle"])
    st = base.systems[0]
    x0_before = np.asarray(data.open_dataset(study / "data" / "kinematic_vehicle" / "train").x0[:])
    grown = dataclasses.replace(base, systems=(dataclasses.replace(st, n_train=st.n_train + 20),))
    logs: list[str] = []
    with pytest.raises(SeqampcError, match="other settings") as exc:
        run_study(grown, study, device="cpu", progress=False, write_report=False, log=logs.append)
    assert "\n" not in str(exc.value)
    assert any(line.startswith("[stage]") and "generate train" in line for line in logs)
    x0_after = np.asarray(data.open_dataset(study / "data" / "kinematic_vehicle" / "train").x0[:])
    assert len(x0_after) == st.n_train + 20 and np.array_equal(x0_after[: len(x0_before)], x0_before)

    shutil.rmtree(study / "runs" / "kinematic_vehicle" / "mlp_s0")
    logs.clear()
    with pytest.raises(SeqampcError, match="other settings"):  # the next stale run, rnn_s0
        run_study(grown, study, device="cpu", progress=False, write_report=False, log=logs.append)
    stages = [line for line in logs if line.startswith("[stage]")]
    assert any("train mlp_s0" in line for line in stages) and any("evaluate mlp_s0" in line for line in stages)


def test_stage_log_keeps_interrupted_time_and_drops_unplanned_stages(tmp_path):
    from seqampc.study.runner import _Stages

    path = tmp_path / "stages.json"
    st = _Stages(path, lambda m: None)
    st.run("quad: generate train (100)", lambda: None)

    def killed():
        import time

        time.sleep(0.05)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        st.run("quad: generate train (200)", killed)
    st2 = _Stages(path, lambda m: None)  # the rerun after the interruption
    st2.run("quad: generate train (200)", lambda: None)
    st2.run("car: train mlp_s0", lambda: None)
    st2.prune("quad: ")
    rows = {r["stage"]: r for r in json.loads(path.read_text())}
    assert set(rows) == {"quad: generate train (200)", "car: train mlp_s0"}
    assert rows["quad: generate train (200)"]["status"] == "done"
    assert rows["quad: generate train (200)"]["interrupted_s"] >= 0.05 and "interrupted_s" not in rows["car: train mlp_s0"]


def test_terminal_margin_benchmark_on_the_ci_study(ci_study):
    """benchmarks/terminal_margin.py: the expert's own solutions pass the terminal check at every test state,
    each trained run gets a row, and a proposal's terminal error is measured against the expert's x_N."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "terminal_margin.py"
    spec = importlib.util.spec_from_file_location("terminal_margin", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, _, _ = ci_study
    res = mod.measure(out, "quadcopter", points=1000)
    runs = sorted(d.name for d in (out / "runs" / "quadcopter").iterdir() if (d / "run.json").exists())
    assert list(res["rows"]) == ["expert", *runs] and runs
    exp = res["rows"]["expert"]
    assert exp["inside_pct"] == 100.0 and exp["quantiles"]["0.9"] <= 1 + 1e-6
    assert res["n_points"] == 30
    for name in runs:
        te = res["rows"][name]["terminal_error"]
        assert 0.0 <= te["0.1"] <= te["0.5"] <= te["0.9"]
    assert "| expert |" in mod.table(res)
    with pytest.raises(SystemExit, match="ellipsoid"):
        mod.measure(out, "kinematic_vehicle", points=10)


CI_METRICS_FIXTURE = __import__("pathlib").Path(__file__).parent / "data" / "ci_study_metrics.json"
_METRIC_SECTIONS = ("open_loop", "closed_loop", "closed_loop_disturbed", "training", "n_parameters")


def ci_metrics(out) -> dict:
    """``{"<system>/<run>": {"<section>/<key>/...": number}}``: every numeric leaf of the evaluations' metrics
    sections (open and closed loop, disturbed, training outcome) of a study directory, without wall-clock
    times. ``python tests/test_study.py <study dir>`` writes them to the committed fixture."""

    def leaves(d, pre, acc):
        if isinstance(d, dict):
            for k, v in d.items():
                leaves(v, f"{pre}/{k}" if pre else k, acc)
        elif isinstance(d, list):
            for i, v in enumerate(d):
                leaves(v, f"{pre}/{i}", acc)
        elif isinstance(d, (int, float)) and not isinstance(d, bool) and not pre.endswith(("wall_s", "_time")):
            acc[pre] = float(d)
        return acc

    res = {}
    for path in sorted(out.glob("eval/*/*/metrics.json")):
        m = json.loads(path.read_text())
        res[f"{path.parent.parent.name}/{path.parent.name}"] = leaves({k: m[k] for k in _METRIC_SECTIONS if k in m},
                                                                      "", {})
    return res


def test_ci_study_metrics_match_the_committed_fixture(ci_study):
    """The CI preset's metrics agree to 1e-9 with ``tests/data/ci_study_metrics.json``, produced by the code
    before the robust OCP moved into :class:`seqampc.design.tube.TubeProblem` (issue #13: the move changes no
    result). The fixture is only valid while the CI preset and the defaults of the expert, data generation,
    training and evaluation stay fixed (and on this platform's NumPy/PyTorch arithmetic, which the trained
    networks depend on); a deliberate change of any of them regenerates it with
    ``python tests/test_study.py <study dir of the CI preset>``, saying so in the commit."""
    out, _, _ = ci_study
    got, want = ci_metrics(out), json.loads(CI_METRICS_FIXTURE.read_text())
    assert sorted(got) == sorted(want)
    for run, ref in want.items():
        assert set(ref) <= set(got[run]), (run, sorted(set(ref) - set(got[run])))  # metrics added later may be new
        for key, v in ref.items():
            g = got[run][key]
            assert (np.isnan(g) and np.isnan(v)) or abs(g - v) <= 1e-9 * max(1.0, abs(v)), (run, key, g, v)


if __name__ == "__main__":  # regenerate the fixture from a finished CI study directory
    import sys
    from pathlib import Path

    CI_METRICS_FIXTURE.parent.mkdir(exist_ok=True)
    CI_METRICS_FIXTURE.write_text(json.dumps(ci_metrics(Path(sys.argv[1])), indent=1, sort_keys=True) + "\n")
