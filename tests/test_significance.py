"""Seq-AMPC vs AMPC with intervals over training seeds and test points (issue #15): the two-level bootstrap of
``stats.bootstrap_difference`` on synthetic outcomes, and the report's section and its sentences."""

from __future__ import annotations

import numpy as np
import pytest
from test_report import _row, _write_eval

from seqampc import systems
from seqampc.evaluation.report import PAPER, PAPER_COMPARISONS, build_report, ordering_sentence
from seqampc.evaluation.stats import binary_outcomes, bootstrap_difference


def _width(r) -> float:
    return r["ci95"][1] - r["ci95"][0]


# ------------------------------------------------------------------------------------------------------------------
# the bootstrap
# ------------------------------------------------------------------------------------------------------------------
def test_binary_outcomes_rebuild_the_count():
    assert binary_outcomes(55.7, 1000).sum() == 557 and binary_outcomes(55.7, 1000).size == 1000
    assert binary_outcomes(100.0, 3).all() and not binary_outcomes(0.0, 3).any()
    with pytest.raises(ValueError, match="not a share"):
        binary_outcomes(120.0, 10)


def test_identical_policies_give_an_interval_around_zero():
    a = [binary_outcomes(p, 1000) for p in (45.0, 50.0, 55.0)]
    r = bootstrap_difference(a, a)
    assert r["diff"] == 0.0 and r["a"] == r["b"] == pytest.approx(50.0)
    lo, hi = r["ci95"]
    assert lo < 0 < hi and abs(lo + hi) < 0.25 * (hi - lo)  # symmetric up to bootstrap noise
    assert r["n_seeds"] == [3, 3] and r["n"] == [3000, 3000]


def test_a_large_shift_excludes_zero():
    a = [binary_outcomes(p, 1000) for p in (29.0, 30.0, 31.0)]
    b = [binary_outcomes(p, 1000) for p in (59.0, 60.0, 61.0)]
    r = bootstrap_difference(a, b)
    assert r["diff"] == pytest.approx(30.0) and 0 < r["ci95"][0] < 30.0 < r["ci95"][1]
    r = bootstrap_difference(b, a)  # the sign is b - a
    assert r["diff"] == pytest.approx(-30.0) and r["ci95"][1] < 0


def test_seed_variation_widens_the_interval():
    a = [binary_outcomes(50.0, 1000)] * 3
    one = bootstrap_difference(a, [binary_outcomes(50.0, 1000)])
    same = bootstrap_difference(a, [binary_outcomes(50.0, 1000)] * 3)
    spread = bootstrap_difference(a, [binary_outcomes(p, 1000) for p in (35.0, 50.0, 65.0)])
    assert spread["diff"] == pytest.approx(0.0)
    assert _width(spread) > 2.0 * _width(one) and _width(spread) > 2.0 * _width(same)
    # test points alone: one seed of 1000 rollouts per policy at p = 0.5 -> 1.96 * sqrt(2 * 0.25 / 1000) ~ 4.4 pt
    only_points = bootstrap_difference([binary_outcomes(50.0, 1000)], [binary_outcomes(50.0, 1000)])
    assert _width(only_points) == pytest.approx(2 * 1.96 * 100 * np.sqrt(0.5 / 1000), rel=0.15)
    assert only_points["n_seeds"] == [1, 1]


def test_the_bootstrap_is_deterministic_with_its_seed():
    a = [binary_outcomes(p, 300) for p in (40.0, 45.0)]
    b = [binary_outcomes(p, 300) for p in (50.0, 52.0)]
    assert bootstrap_difference(a, b, seed=3) == bootstrap_difference(a, b, seed=3)
    assert bootstrap_difference(a, b, seed=3)["ci95"] != bootstrap_difference(a, b, seed=4)["ci95"]


def test_mean_metrics_resample_points_and_drop_nan():
    rng = np.random.default_rng(0)
    a = [rng.normal(1.0, 0.2, 400)]
    b = [np.concatenate([rng.normal(1.3, 0.2, 400), [np.nan] * 50])]  # NaN: rollouts not counted
    r = bootstrap_difference(a, b, scale=1.0)
    assert r["n"] == [400, 400] and r["diff"] == pytest.approx(np.nanmean(b[0]) - a[0].mean())
    assert _width(r) == pytest.approx(2 * 1.96 * np.sqrt(2 * 0.04 / 400), rel=0.2) and r["ci95"][0] > 0
    # the binomial shortcut of 0/1 outcomes draws what resampling the points draws
    x, y = [binary_outcomes(p, 500) for p in (40.0, 60.0)], [binary_outcomes(p, 500) for p in (45.0, 70.0)]
    fast = bootstrap_difference(x, y, n_boot=4000)
    slow = bootstrap_difference([v.astype(float) for v in x], [v.astype(float) for v in y], n_boot=4000)
    assert fast["diff"] == pytest.approx(slow["diff"]) and _width(fast) == pytest.approx(_width(slow), rel=0.1)


def test_a_policy_without_outcomes_has_no_interval():
    r = bootstrap_difference([], [binary_outcomes(50.0, 10)])
    assert np.isnan(r["diff"]) and r["n_seeds"] == [0, 1]
    r = bootstrap_difference([np.array([np.nan])], [binary_outcomes(50.0, 10)])
    assert np.isnan(r["diff"]) and r["n_seeds"] == [0, 1]
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_difference([binary_outcomes(50.0, 10)], [binary_outcomes(50.0, 10)], n_boot=10)


# ------------------------------------------------------------------------------------------------------------------
# the paper's numbers and the report's section
# ------------------------------------------------------------------------------------------------------------------
def test_paper_comparisons_are_the_papers_table_numbers():
    t1, t2 = PAPER["table1_open_loop"]["rows"], PAPER["table2_closed_loop"]["rows"]
    for s, rows in PAPER_COMPARISONS["rows"].items():
        for p in ("mlp", "rnn"):
            assert rows["successor_feasible_pct"][p] == t1[s][p]["feasible_pct"]
            assert rows["naive_safe_pct"][p] == t2[s][p]["safe_pct"]
            assert rows["intervention_rollouts_pct"][p] == t2[s][p]["interv_pct"]
    from pathlib import Path

    tex = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "000_414a7de3279f3be2.txt"
    if not tex.is_file():
        pytest.skip("the paper's LaTeX (../shared/paper) is not next to this checkout")
    lines = tex.read_text().splitlines()
    for s, rows in PAPER_COMPARISONS["rows"].items():
        for r in rows.values():
            line = lines[int(r["tex"].split(":")[1].split()[0])]  # root_arxiv.tex line L is the file's line L + 1
            assert line.split("&")[0].strip() == PAPER["table1_open_loop"]["rows"][s]["paper_row"], (s, line)
            for p in ("mlp", "rnn"):
                assert f"{r[p]:g}" in line, (s, r, line)


def test_ordering_sentence():
    assert ordering_sentence("quadcopter", [("Naive safe", "holds"), ("Feas. successor", "reversed"),
                                            ("Interv. rollouts", "holds")]) == (
        "Quadcopter: the paper's ordering (sign of Seq-AMPC − AMPC) holds for Naive safe, Interv. rollouts; is "
        "reversed for Feas. successor.")
    s = ordering_sentence("dynamic_vehicle", [("Naive safe", "not resolved"), ("Feas. successor", "not judged")])
    assert "is not resolved (the interval contains 0) for Naive safe" in s
    assert "cannot be judged (fewer than 2 seeds of a policy) for Feas. successor" in s


@pytest.fixture(scope="module")
def sig_report(tmp_path_factory):
    """Kinematic vehicle, 3 seeds a policy: Seq-AMPC far above AMPC in successor feasibility (the paper's sign),
    far below in naive safety (reversed), equal interventions; per-point files for AMPC seed 0 only. Quadcopter:
    one Seq-AMPC seed."""
    root = tmp_path_factory.mktemp("sig")
    kin, quad = systems.make("kinematic_vehicle"), systems.make("quadcopter")
    dirs = []
    for s in range(3):
        dirs.append(_write_eval(root / f"kin_mlp_s{s}", kin, "mlp", s, succ=20.0 + s, safe=95.0, interv=90.0))
        dirs.append(_write_eval(root / f"kin_rnn_s{s}", kin, "rnn", s, succ=60.0 + s, safe=60.0 + s, interv=90.0))
    for p in ("mlp", "rnn"):
        dirs.append(_write_eval(root / f"quad_{p}", quad, p, 0, succ=50.0, safe=90.0, interv=50.0))
    out = build_report(dirs, root / "report.md").path
    text = out.read_text()
    return text.split("## Seq-AMPC vs AMPC: differences with 95% intervals")[1].split("\n## ")[0]


def test_report_section_rows_and_sentences(sig_report):
    sec = sig_report
    r = _row(sec, "ST-Vehicle Kinematic", "open loop", "Feas. successor")
    assert "| 21.0 (3 seeds) | 61.0 (3 seeds) | +40.0 [" in r and "35.3 / 36.4 (+1.1)" in r
    assert "root_arxiv.tex:405" in r and "| holds |" in r and "counts" in r
    r = _row(sec, "ST-Vehicle Kinematic", "nominal", "Naive safe")
    assert "-34.0 [" in r and "| reversed |" in r
    r = _row(sec, "ST-Vehicle Kinematic", "nominal", "Interv. rollouts")
    assert "+0.0 [" in r and "| not resolved |" in r
    # the share of intervention steps needs the per-point file
    assert "needs outcomes.npz" in _row(sec, "ST-Vehicle Kinematic", "nominal", "Interv. steps")
    # one seed of a policy: said so instead of an interval
    r = _row(sec, "Quadcopter", "nominal", "Naive safe")
    assert "no interval: seeds AMPC 1, Seq-AMPC 1" in r and "| not judged |" in r
    assert ("- ST-Vehicle Kinematic: the paper's ordering (sign of Seq-AMPC − AMPC) holds for Feas. successor; is "
            "reversed for Naive safe; is not resolved (the interval contains 0) for Interv. rollouts.") in sec
    assert "- Quadcopter: the paper's ordering (sign of Seq-AMPC − AMPC) cannot be judged (fewer than 2 seeds" in sec


def test_report_section_reads_per_point_files(tmp_path):
    """With ``outcomes.npz`` in every evaluation the step share and the cost ratio get intervals too, and the
    per-point file is preferred to the counts."""
    kin = systems.make("kinematic_vehicle")
    dirs = []
    for s in range(2):
        for p, share, ratio in (("mlp", 0.2, 1.1), ("rnn", 0.6, 1.5)):
            d = _write_eval(tmp_path / f"{p}{s}", kin, p, s, safe=95.0)
            rng = np.random.default_rng(s)
            n = 100
            np.savez(d / "outcomes.npz", closed_loop__naive_safe=np.arange(n) < 50,  # 50 %, not the 95 % counted
                     closed_loop__intervention_steps=np.clip(rng.normal(share, 0.05, n), 0, 1),
                     closed_loop__cost_ratio=np.r_[rng.normal(ratio, 0.05, 20), np.full(n - 20, np.nan)])
            dirs.append(d)
    text = build_report(dirs, tmp_path / "r.md").path.read_text()
    sec = text.split("## Seq-AMPC vs AMPC")[1].split("\n## ")[0]
    r = _row(sec, "nominal", "Interv. steps")
    assert "outcomes.npz" in r and "+40." in r and "needs" not in r
    r = _row(sec, "nominal", "Cost ratio")
    assert "+0.4" in r and "(2 seeds)" in r
    r = _row(sec, "nominal", "Naive safe")
    assert "| 50.0 (2 seeds) | 50.0 (2 seeds) |" in r and "| outcomes.npz;" in r
    assert "| counts;" in _row(sec, "nominal", "Wrapped safe")  # not in the files: rebuilt from the counts
