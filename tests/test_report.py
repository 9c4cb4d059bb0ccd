"""Report and figures from synthetic EVAL directories (fake metrics.json, curves.json, rollouts.npz): every table,
seed aggregation (mean ± std, pooled n), single-seed CIs, the paper's numbers, PNG figures, bad input."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from seqampc import systems
from seqampc.errors import SeqampcError
from seqampc.evaluation.figures import learning_curves, trajectory_figure
from seqampc.evaluation.report import PAPER, build_report, load_eval

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _ci(v, w=2.0):
    return [max(0.0, v - w), min(100.0, v + w)]


def _section(plant, eps, safe, interv, n=100, state=0.0):
    sec = {"plant": plant, "disturbance": eps, "n": n, "steps": 60, "duration_s": 3.0}
    for k, v in {"naive_safe_pct": safe, "wrapped_safe_pct": 100.0, "intervention_rollouts_pct": interv,
                 "intervention_steps_pct": interv / 2, "target_reached_pct": 80.0,
                 "naive_target_reached_pct": 60.0}.items():
        sec[k], sec[k + "_ci95"] = v, _ci(v)
    reasons = {"n": 500, "state": state, "terminal": 90.0, "cost": 55.0}
    for k in ("state", "terminal", "cost"):
        reasons[k + "_ci95"] = _ci(reasons[k])
    sec["reasons_pct"] = reasons
    sec["reasons_rollouts_pct"] = dict(reasons, n=40, terminal=95.0)
    sec["cost_ratio"] = {"n": 80, "mean": 1.07, "mean_ci95": [1.03, 1.11], "median": 1.05}
    sec["expert"] = {"n": 100, "target_reached_pct": 97.0, "target_reached_pct_ci95": [92.0, 99.0], "safe_pct": 100.0}
    return sec


def _rollouts(system, T=40, k=2):
    """Two example rollouts of the kinematic vehicle: the naive drives straight into obstacle 2, the safe one turns."""
    p = system.default_params()
    x0 = np.array([0.0, 0.2, 0.5, 1.0])
    naive_U = np.tile([0.0, 0.5], (T, 1))
    wrapped_U = np.tile([0.6, 0.0], (T, 1))
    nX = system.rollout(x0, naive_U, p)
    wX = system.rollout(x0, wrapped_U, p)
    nd, wd = system.obstacle_distance(nX, p), system.obstacle_distance(wX, p)
    viol = int(np.argmax(nd < 0)) if (nd < 0).any() else -1
    acc = np.ones(T, dtype=bool)
    acc[10:20] = False
    rep = lambda a: np.stack([a] * k)
    return {"t": np.arange(T + 1) * system.Ts, "p": rep(p), "naive_X": rep(nX), "naive_U": rep(naive_U),
            "wrapped_X": rep(wX), "wrapped_U": rep(wrapped_U), "naive_violation_step": np.array([viol] * k),
            "wrapped_accepted": rep(acc), "naive_clearance": rep(nd), "wrapped_clearance": rep(wd)}


def _write_eval(d, system, policy, seed, *, fraction=1.0, epochs=4100, feas=36.4, succ=35.0, safe=92.0,
                interv=90.0, rollouts=None, disturbed=False):
    d.mkdir(parents=True)
    m = {"schema": 1, "system": system.name, "system_config": system.config_dict(), "policy": policy,
         "policy_label": {"mlp": "AMPC", "rnn": "Seq-AMPC"}[policy], "seed": seed, "run": f"runs/{policy}{seed}",
         "data": "data/test", "n_parameters": 1000,
         "training": {"epochs": epochs, "best_epoch": 40 + seed, "n_train": int(1000 * fraction),
                      "fraction": fraction, "best_val_loss": 0.01, "stopped": "early_stopping", "wall_s": 10.0},
         "open_loop": {"n": 200, "feasible_pct": feas, "feasible_pct_ci95": _ci(feas), "successor_feasible_pct": succ,
                       "successor_feasible_pct_ci95": _ci(succ), "state_fail_pct": 1.0, "state_fail_pct_ci95": _ci(1.0),
                       "terminal_fail_pct": 60.0, "terminal_fail_pct_ci95": _ci(60.0)},
         "closed_loop": _section("nominal", 0.0, safe, interv),
         "figures": {"learning_curve": "learning_curve.png", "trajectory": "trajectory.png"},
         "provenance": {"date": "2025-01-01T00:00:00+00:00", "machine": "test", "git_commit": "abc123",
                        "versions": {"seqampc": "0.1.0"}},
         "eval_config": {"n_open_loop": 200}, "timings_s": {}}
    if disturbed:
        m["closed_loop_disturbed"] = _section("disturbed", 0.005, safe - 10, interv)
    (d / "metrics.json").write_text(json.dumps(m))
    rows = [{"epoch": e, "train_loss": 1.0 / (e + 1) + 0.001 * seed, "val_loss": 1.2 / (e + 1) + 0.01,
             "lr": 1e-3, "wall_time": 0.1 * e} for e in range(50)]
    (d / "curves.json").write_text(json.dumps(rows))
    if rollouts is not None:
        np.savez(d / "rollouts.npz", **rollouts)
    return d


@pytest.fixture(scope="module")
def evals(tmp_path_factory):
    root = tmp_path_factory.mktemp("evals")
    kin = systems.make("kinematic_vehicle")
    quad = systems.make("quadcopter")
    ro = _rollouts(kin)
    dirs = [
        _write_eval(root / "kin_mlp_s0", kin, "mlp", 0, epochs=8000, feas=35.0, succ=30.0, safe=90.0, interv=91.0),
        _write_eval(root / "kin_mlp_s1", kin, "mlp", 1, epochs=7000, feas=37.0, succ=34.0, safe=94.0, interv=89.0),
        _write_eval(root / "kin_rnn_s0", kin, "rnn", 0, epochs=4000, feas=40.0, succ=38.0, safe=93.0, interv=90.0,
                    rollouts=ro, disturbed=True),
        _write_eval(root / "kin_rnn_s1", kin, "rnn", 1, epochs=4200, feas=42.0, succ=39.0, safe=95.0, interv=88.0,
                    rollouts=ro, disturbed=True),
        _write_eval(root / "quad_rnn_q", quad, "rnn", 0, fraction=0.25, epochs=4920, feas=83.6, succ=83.4,
                    safe=87.5, interv=78.4),
    ]
    out = build_report(dirs, root / "report" / "report.md").path
    return root, dirs, out, out.read_text()


def _row(text, *cells):
    """The first table row containing all ``cells``."""
    for line in text.splitlines():
        if line.startswith("|") and all(c in line for c in cells):
            return line
    raise AssertionError(f"no row with {cells}")


def test_report_tables_and_numbers(evals):
    _root, _dirs, _out, text = evals
    for heading in ("## Table 1: open loop", "## Table 2: closed loop, nominal plant",
                    "## Table 2b: closed loop, disturbed plant", "## Table 3: data scaling",
                    "## Table 4: reasons for applying the safe candidate", "## Figures", "## Sources"):
        assert heading in text, heading
    assert "successor state" in text
    # Table 1, AMPC kinematic: two seeds -> mean ± sample std; epochs 8000, 7000 -> 7500 ± 707
    r = _row(text, "ST-Vehicle Kinematic", "AMPC (MLP)", "| 1,000 (1x) |", "| 2 (ids 0, 1) |")
    assert "| 7500 ± 707 |" in r
    assert "36.0 ± 1.4" in r  # feasible 35, 37
    assert "32.0 ± 2.8" in r  # successor 30, 34
    assert "| 400 |" in r  # pooled n = 200 + 200
    assert "| 7,900 |" in r and "| 35.3 |" in r  # paper epochs and Feas.
    # Table 2 Seq-AMPC kinematic: naive safe 93, 95 -> 94.0 ± 1.4; paper 92.9 / 90.0
    r = _row(text, "ST-Vehicle Kinematic", "Seq-AMPC (RNN)", "| 200 |", "94.0 ± 1.4")
    assert "| 92.9 |" in r and "| 90.0 |" in r
    assert "1.07 ± 0.00" in r and "100.0 ± 0.0" in r
    # single seed: value [CI]
    r = _row(text, "Quadcopter", "Seq-AMPC (RNN)", "1/4x", "| 100 |")
    assert "87.5 [85.5, 89.5]" in r and "1.07 [1.03, 1.11]" in r
    assert "| 84.8 |" not in r  # no paper numbers beside a fraction-0.25 row in Table 2
    # Table 2b: disturbed, eps column
    t2b = text.split("## Table 2b")[1].split("## Table 3")[0]
    assert "0.005" in t2b and "84.0 ± 1.4" in t2b  # 83, 85
    # Table 3: quadcopter 1/4x row next to the paper's 1/4x row
    t3 = text.split("## Table 3")[1].split("## Table 4")[0]
    r = _row(t3, "Quadcopter", "1/4x")
    for v in ("4,920", "83.4 [81.4, 85.4]", "83.5", "87.5 [85.5, 89.5]", "78.4 [76.4, 80.4]", "| 250 (1/4x) |",
              "| 4920 |", "| 1 (id 0) |"):
        assert v in r, v
    # Table 4: steps and rollouts definitions and the paper's numbers
    t4 = text.split("## Table 4")[1].split("## Figures")[0]
    r = _row(t4, "ST-Vehicle Kinematic", "AMPC (MLP)", "nominal")
    assert "| 1000 |" in r and "90.0 ± 0.0" in r and "95.0 ± 0.0" in r and "| 80 |" in r
    assert "| 0.0 | 90.5 | 57.7 |" in r
    # missing policies of the evaluated systems are noted (not the systems that were not evaluated at all)
    assert "Quadcopter / AMPC (MLP): no evaluation given" in text
    assert "ST-Vehicle Dynamic" not in text
    assert PAPER["table1_open_loop"]["rows"]["quadcopter"]["rnn"]["feasible_pct"] == 83.6


def test_report_figures_and_sources(evals):
    _root, dirs, out, text = evals
    figs = sorted((out.parent / "figures").glob("*.png"))
    names = {f.name for f in figs}
    assert {"kinematic_vehicle_learning_curves.png", "kinematic_vehicle_trajectory.png",
            "quadcopter_learning_curves.png"} <= names
    for f in figs:
        assert f.read_bytes()[:8] == PNG_MAGIC
    for link in re.findall(r"!\[[^]]*\]\(([^)]+)\)", text):
        assert (out.parent / link).is_file(), link
    # every metrics file listed relative to the report, with provenance
    srcs = text.split("## Sources")[1]
    for d in dirs:
        assert f"`../{d.name}/metrics.json`" in srcs
    assert "abc123" in srcs and srcs.count("| M") == len(dirs)


def test_trajectory_figures_direct(tmp_path):
    kin = systems.make("kinematic_vehicle")
    ro = _rollouts(kin)
    assert ro["naive_violation_step"][0] > 0  # the example collides
    png = trajectory_figure(kin, ro, tmp_path / "kin.png", title="kinematic")
    assert png.read_bytes()[:8] == PNG_MAGIC
    dyn = systems.make("dynamic_vehicle")
    T = 30
    p = dyn.default_params()
    X = np.zeros((T + 1, dyn.nx))
    X[:, 0] = np.linspace(0, 2, T + 1)
    X[:, 1] = 0.2
    U = np.zeros((T, dyn.nu))
    r = {"t": np.arange(T + 1) * dyn.Ts, "p": p[None], "naive_X": X[None], "naive_U": U[None],
         "wrapped_X": X[None], "wrapped_U": U[None], "naive_violation_step": np.array([-1])}
    assert trajectory_figure(dyn.config_dict(), r, tmp_path / "dyn.png").is_file()
    quad = systems.make("quadcopter")
    Xq = np.zeros((T + 1, quad.nx))
    Xq[:, 0] = np.linspace(-1, 0, T + 1)
    Uq = np.zeros((T, quad.nu))
    Uq[:, 0] = np.linspace(0, 0.5, T)
    rq = {"t": np.arange(T + 1) * quad.Ts, "p": np.zeros((1, 0)), "naive_X": Xq[None], "naive_U": Uq[None],
          "wrapped_X": Xq[None] * 0.5, "wrapped_U": Uq[None] * 0.5, "naive_violation_step": np.array([12]),
          "wrapped_accepted": np.ones((1, T), dtype=bool)}
    assert trajectory_figure(quad, rq, tmp_path / "quad.png").read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(SeqampcError, match="out of range"):
        trajectory_figure(quad, rq, tmp_path / "bad.png", index=3)
    with pytest.raises(SeqampcError, match="state dimension"):
        trajectory_figure(kin, rq, tmp_path / "bad.png")
    rows = [{"epoch": e, "train_loss": 1 / (e + 1), "val_loss": 2 / (e + 1)} for e in range(5)]
    assert learning_curves([("AMPC", rows), ("Seq-AMPC", rows)], tmp_path / "lc.png").is_file()


def test_bad_inputs(tmp_path):
    empty = tmp_path / "not_an_eval"
    empty.mkdir()
    with pytest.raises(SeqampcError, match="not_an_eval: no metrics.json"):
        build_report([empty], tmp_path / "r.md")
    with pytest.raises(SeqampcError, match="at least one"):
        build_report([], tmp_path / "r.md")
    (empty / "metrics.json").write_text(json.dumps({"schema": 99}))
    with pytest.raises(SeqampcError, match="schema"):
        load_eval(empty)
    (empty / "metrics.json").write_text("{not json")
    with pytest.raises(SeqampcError, match="unreadable"):
        load_eval(empty / "metrics.json")
    with pytest.raises(SeqampcError, match="no such rollouts"):
        trajectory_figure(systems.make("quadcopter"), tmp_path / "missing.npz", tmp_path / "x.png")


def test_summary_table_matches_the_metrics(tmp_path):
    """The README's summary: one row per (system, policy, fraction), the paper's number beside the full-data rows."""
    import json
    from pathlib import Path

    from seqampc.evaluation.report import summary_table

    root = Path(__file__).resolve().parent.parent / "results"
    evals = sorted(p.parent for p in root.glob("eval/*/*/metrics.json"))
    if not evals:
        pytest.skip("no committed results")
    table = summary_table(evals).splitlines()
    ms = [json.loads((e / "metrics.json").read_text()) for e in evals]
    assert len(table) == 2 + len({(m["system"], m["policy"], m["training"]["fraction"]) for m in ms})
    quad_mlp = next(r for r in table if r.startswith("| quadcopter | AMPC |"))
    sel = [m for m in ms if m["system"] == "quadcopter" and m["policy"] == "mlp" and m["training"]["fraction"] == 1.0]
    v = np.array([m["open_loop"]["successor_feasible_pct"] for m in sel])
    cell = f"{v[0]:.1f}" if v.size == 1 else f"{v.mean():.1f} ± {v.std(ddof=1):.1f}"  # mean ± sample std over seeds
    ids = sorted(int(m["seed"]) for m in sel)
    seeds = f"{len(ids)} (id{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))})"  # count and ids, as the report
    assert f"| {seeds} | {cell} (72) |" in quad_mlp


def test_summary_table_counts_a_metrics_file_given_twice_once(tmp_path):
    """As the report does, the summary table reads each metrics file once (a directory passed twice is not a
    second seed)."""
    from seqampc.evaluation.report import summary_table

    d = _write_eval(tmp_path / "e", systems.make("kinematic_vehicle"), "mlp", 0)
    row = summary_table([d, d / "metrics.json", d]).splitlines()[2]
    assert row.startswith("| kinematic_vehicle | AMPC | 1000 | 1 (id 0) | 35.0 (35.3) | 92.0 (92.2) |"), row


def test_the_report_needs_no_torch():
    """Reading metrics and writing the report import neither PyTorch nor the networks (the policy kinds' labels
    come from seqampc.policies.kinds)."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys; import seqampc.evaluation.report as r, seqampc.evaluation.records, seqampc.policies as p; "
            "from seqampc.evaluation.evaluate import POLICY_LABELS as ev; "
            "print('torch' in sys.modules, r.POLICY_LABELS is p.POLICY_LABELS is ev, "
            "list(r.POLICY_LABELS) == list(p.KINDS), 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["False", "True", "True", "True"], out.stderr  # KINDS loads the networks


def _tables(text):
    """``{heading: (header cells, data rows as cell lists)}`` of every Markdown table in the report."""
    out = {}
    for block in text.split("\n## ")[1:]:
        heading = block.splitlines()[0]
        lines = [ln for ln in block.splitlines() if ln.startswith("|")]
        if lines:
            cells = lambda ln: [c.strip() for c in ln.strip().strip("|").split("|")]
            out[heading] = (cells(lines[0]), [cells(ln) for ln in lines[2:]])
    return out


def test_every_table_says_training_size_epochs_and_seeds(evals):
    _root, _dirs, _out, text = evals
    tables = {h: t for h, t in _tables(text).items() if h.startswith("Table")}
    assert len(tables) == 5  # 1, 2, 2b, 3, 4 (the fabricated metrics have no naive_violations_pct: no Table 5, and
    # no split of the interventions: Table 4b is a note)
    for heading, (header, rows) in tables.items():
        assert header[:5] == ["System", "Policy", "Train samples", "Epochs", "Seeds"], heading
        assert len(set(header)) == len(header), f"{heading}: duplicate column names {header}"
        for r in rows:
            cell = dict(zip(header, r))
            if cell["System"] == "Quadcopter":  # one seed, 1/4 of 1,000 samples, 4,920 epochs
                assert (cell["Train samples"], cell["Epochs"], cell["Seeds"]) == ("250 (1/4x)", "4920", "1 (id 0)")
            else:  # two seeds of the kinematic vehicle on 1,000 samples
                assert cell["Train samples"] == "1,000 (1x)" and cell["Seeds"] == "2 (ids 0, 1)", heading
    h1 = tables["Table 1: open loop"][0]
    assert "paper Epochs" in h1 and "paper Feas. [%]" in h1 and "paper" not in h1
    r = _row(text, "ST-Vehicle Kinematic", "Seq-AMPC (RNN)", "| 4100 ± 141 |")  # epochs 4000, 4200
    assert "| 4,100 |" in r  # the paper's 4.1 x 10^3 in the same unit


def test_cells_with_their_own_n(tmp_path):
    """The expert's target rate and the cost ratio come from fewer rollouts than the row's n: they say so."""
    kin = systems.make("kinematic_vehicle")
    d = _write_eval(tmp_path / "e", kin, "rnn", 0)
    m = json.loads((d / "metrics.json").read_text())
    m["closed_loop"]["expert"]["n"] = 20
    m["closed_loop"]["cost_ratio"]["n"] = 15
    (d / "metrics.json").write_text(json.dumps(m))
    text = build_report([d], tmp_path / "r.md").path.read_text()
    header, rows = _tables(text)["Table 2: closed loop, nominal plant"]
    cell = dict(zip(header, rows[0]))
    assert cell["n rollouts"] == "100"
    assert cell["Target reached, expert [%]"] == "97.0 [92.0, 99.0] (n = 20)"
    assert cell["Cost ratio (mean)"] == "1.07 [1.03, 1.11] (n = 15)"
    assert cell["Cost ratio (median)"] == "1.05 (n = 15)"
    assert cell["Target reached, wrapped [%]"] == "80.0 [78.0, 82.0]"  # counted over the row's n: no suffix
    # and a missing Table 3 says why
    t3 = text.split("## Table 3: data scaling")[1].split("##")[0]
    assert "Not shown: every evaluation given was trained on the full training set" in t3


def test_disturbed_table_says_which_cells_equal_the_nominal_and_why(evals, tmp_path):
    _root, _dirs, _out, text = evals
    t2b = text.split("## Table 2b")[1].split("## Table 3")[0]
    # kinematic Seq-AMPC: wrapped safe, interventions, target rates and cost equal (only naive safe moved, -10)
    assert "**Cells equal to Table 2**" in t2b and "Wrapped safe [%] (1 of 1)" in t2b
    assert "Naive safe [%] (" not in t2b and "Interv. steps [%] (1 of 1)" in t2b
    # eps 0.005 over the narrowest input range 2 delta_max = 0.873 rad/s
    kin = systems.make("kinematic_vehicle")
    assert f"ST-Vehicle Kinematic {100 * 0.005 / (2 * kin.delta_max):.2g} %" in t2b
    assert "Expected at this eps" in t2b and "simulated separately" in t2b
    # a disturbed section identical to the nominal one in every column is flagged, not explained away
    d = _write_eval(tmp_path / "same", kin, "mlp", 0)
    m = json.loads((d / "metrics.json").read_text())
    m["closed_loop_disturbed"] = dict(m["closed_loop"], plant="disturbed", disturbance=0.005)
    (d / "metrics.json").write_text(json.dumps(m))
    t2b = build_report([d], tmp_path / "r.md").path.read_text().split("## Table 2b")[1].split("## Table 3")[0]
    assert "Identical to the nominal row in every column: ST-Vehicle Kinematic / AMPC (MLP) / 1x" in t2b
    assert "simulated separately" not in t2b
    assert "Expected at this eps" not in t2b and "even at this small eps" in t2b  # flagged, not contradicted


def _double_integrator():
    """The README's user-system example (registers ``double_integrator``), loaded as ``--module`` does, so that
    the registry and :func:`systems.modules_for` name the importable file for later tests and worker processes."""
    from pathlib import Path

    systems.load_modules([str(Path(__file__).resolve().parent.parent / "examples" / "double_integrator.py")])
    return systems.make("double_integrator")


def test_report_on_a_user_system(tmp_path):
    """A system that is not one of the paper's: its own tables and figures, no paper rows or columns."""
    di = _double_integrator()
    T = 30
    x0 = np.array([0.0, 0.5])
    nU, wU = np.full((T, 1), di.a_max), np.full((T, 1), -0.2)
    nX, wX = di.rollout(x0, nU), di.rollout(x0, wU)
    k = int(np.argmax(di.constraints(nX[:-1], nU).max(axis=1) > 0))
    ro = {"t": np.arange(T + 1) * di.Ts, "p": np.zeros((1, 0)), "naive_X": nX[None], "naive_U": nU[None],
          "wrapped_X": wX[None], "wrapped_U": wU[None], "naive_violation_step": np.array([k]),
          "wrapped_accepted": np.ones((1, T), dtype=bool)}
    dirs = [_write_eval(tmp_path / f"di_{p}", di, p, 0, rollouts=ro, disturbed=True) for p in ("mlp", "rnn")]
    out = build_report(dirs, tmp_path / "report" / "REPORT.md").path
    text = out.read_text()
    assert "no evaluation given" not in text
    for paper_name in ("Quadcopter", "ST-Vehicle", "quadcopter", "kinematic"):
        assert paper_name not in text, paper_name
    assert "double_integrator is not one of the paper's benchmarks" in text
    tables = {h: t for h, t in _tables(text).items() if h.startswith("Table")}
    assert {"Table 1: open loop", "Table 2: closed loop, nominal plant", "Table 2b: closed loop, disturbed plant",
            "Table 4: reasons for applying the safe candidate"} <= set(tables)
    for heading, (header, rows) in tables.items():
        assert not any(c.startswith("paper") for c in header), heading
        assert [r[0] for r in rows] == ["double_integrator"] * len(rows)
    assert "Not shown: every evaluation given" in text  # Table 3
    # eps 0.005 of the input range 2 a_max = 2 m/s^2
    assert "double_integrator 0.25 %" in text
    png = out.parent / "figures" / "double_integrator_trajectory.png"
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert "left the states over time" in text and "Re-rendered from" in text


def _export_script():
    """``studies/export_results.py`` as a module (it is a script, not part of the package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "studies" / "export_results.py"
    spec = importlib.util.spec_from_file_location("export_results", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_export_report_only_rerenders_the_committed_report(tmp_path, capsys):
    """``export_results.py --report-only`` on a copy of results/ writes the committed REPORT.md (bar the
    'Generated' line) with the discussion appended; exporting a folder onto itself is one error line."""
    import shutil
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    if not (root / "results" / "study.json").exists():
        pytest.skip("no committed results")
    res = tmp_path / "results"
    shutil.copytree(root / "results", res, ignore=shutil.ignore_patterns("REPORT.md", "figures"))
    exp = _export_script()
    assert exp.main(str(res), str(res)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--report-only" in err and err.startswith("error:")
    assert not (res / "REPORT.md").exists()  # refused before anything was written

    assert exp.report_only(str(res)) == 0
    new = (res / "REPORT.md").read_text()
    name = json.loads((res / "study.json").read_text())["config"]["name"]
    n = len(list(res.glob("eval/*/*/metrics.json")))
    assert new.startswith(f"# seqampc study `{name}`") and f"from {n} evaluation(s)" in new
    disc = root / "studies" / f"discussion_{name}.md"
    if disc.exists():
        assert new.endswith("\n" + disc.read_text())
    drop = lambda t: [ln for ln in t.splitlines() if not ln.startswith("Generated ")]
    assert drop(new) == drop((root / "results" / "REPORT.md").read_text()), (
        "results/REPORT.md is stale: run `python studies/export_results.py --report-only results`")
    figs = sorted(p.name for p in (res / "figures").glob("*.png"))
    assert figs == sorted(p.name for p in (root / "results" / "figures").glob("*.png")) and figs

    empty = tmp_path / "empty"
    empty.mkdir()
    assert exp.report_only(str(empty)) == 2
    assert "no study.json" in capsys.readouterr().err


def test_the_paper_seq_ampc_loss_is_not_a_lever():
    """The second edition trains Seq-AMPC with the paper's recipe (MAE loss): its rows are the paper's method, not
    a variant; a repaired evaluation of the same run is the variant "repair (1)" alone."""
    import copy

    from seqampc.evaluation.records import record_from_dict
    from seqampc.evaluation.report.entries import EvalEntry

    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "results/second/eval/quadcopter/rnn_s0/metrics.json"
    m = json.loads(path.read_text())
    assert m["run_identity"]["config"]["loss"] == "mae"
    e = EvalEntry(record_from_dict(m, path))
    assert e.variant == "" and e.label == "Seq-AMPC"
    r = copy.deepcopy(m)
    r["eval_config"]["repair"] = 1
    assert EvalEntry(record_from_dict(r, path)).variant == "repair (1)"
    mlp = copy.deepcopy(m)
    mlp["policy"] = "mlp"  # MAE is not AMPC's training in the paper: a lever there
    assert EvalEntry(record_from_dict(mlp, path)).train_levers == "loss mae"
