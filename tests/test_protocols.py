"""Evaluation protocols (issue #15): ``--protocol paper`` is the evaluation as it was; ``--protocol anchor`` the
anchor implementation's conventions -- the untightened check of the declared rows with the full terminal set
(:meth:`TubeProblem.anchor`, the same problem object for the NumPy check, the wrapper and the compiled filter),
the leq gate, its first candidate, the per-step headline rate and its test scenarios (``obstacle_counts``)."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from conftest import cli_error_line
from test_deploy import assert_same, proposals, scenario

from seqampc import artefacts, cli, data, deploy, systems
from seqampc.design.tube import ProblemConfig, TubeProblem
from seqampc.errors import SeqampcError
from seqampc.evaluation import EvalConfig, evaluate, evaluation_identity
from seqampc.evaluation.closed_loop import simulate
from seqampc.evaluation.evaluate import ANCHOR_TOL, _first_candidates, protocol_settings
from seqampc.expert import RobustNMPC, check_sequences
from seqampc.safety import SafetyFilter, initial_candidate


def _raw_g(s, x0, U, p):
    """Original constraint values ``[B, N, n_g]`` along the nominal rollouts of applied inputs ``U``."""
    X = s.numpy.rollout(x0, U, p)
    pp = np.broadcast_to(p[:, None], U.shape[:2] + (s.n_p,)) if s.n_p else np.zeros(U.shape[:2] + (0,))
    return s.numpy.constraints(X[:, :-1], U, pp)


# ----------------------------------------------------------------------------------------------------------
# the anchor problem: untightened, full alpha, declared rows
# ----------------------------------------------------------------------------------------------------------
def test_anchor_problem_is_untightened_with_the_full_terminal_set(get_design):
    for name, rows in (("quadcopter", None), ("kinematic_vehicle", ("input",))):
        s, d = systems.make(name), get_design(name)
        a, t = TubeProblem.anchor(s, d), TubeProblem.default(s, d)
        assert not a.tightened and not a.is_default and t.is_default
        assert np.all(a.stage_tightening == 0) and np.all(a.terminal_tightening == 0)
        assert np.any(t.stage_tightening > 0)
        assert a.terminal_level == d.alpha and t.terminal_level == d.terminal_level
        want = [j for j, k in enumerate(s.constraint_kinds) if rows is None or k in rows]
        assert list(a.check_rows) == want and list(t.check_rows) == list(range(s.n_g))
        assert a.identity()["tightened"] is False and ("check_rows" in a.identity()) == (rows is not None)
        lo, hi = a.input_bounds()  # the projection of the anchor check: the untightened input box
        _, _, ulo, uhi = s.operating_box()
        assert np.allclose(lo, ulo) and np.allclose(hi, uhi)
    # what the vehicles' rows are (systems declare it; the labels only name them here)
    k = systems.make("kinematic_vehicle")
    assert [lab for lab, kind in zip(k.constraint_labels, k.constraint_kinds) if kind == "input"] == \
        ["delta<=max", "delta>=-max", "a<=max", "a>=min"]
    assert [lab for lab, kind in zip(k.constraint_labels, k.constraint_kinds) if kind == "scenario"] == \
        ["obstacle1", "obstacle2"]
    assert set(systems.make("quadcopter").constraint_kinds) == {"input", "state"}


def test_anchor_check_accepts_what_violates_only_the_tightening(get_design):
    """Quadcopter: inputs near the reference with one entry pushed into the band between the tightened and the
    untightened bound. The anchor check is exactly ``g <= 1e-4`` on the original constraints, the default one
    ``g + c s_k <= 1e-6``; the pushed sequences pass the first and fail the second."""
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    a, t = TubeProblem.anchor(s, d), TubeProblem.default(s, d)
    rng = np.random.default_rng(0)
    B, N = 200, s.N
    xr, ur = s.reference()
    x0 = xr + rng.normal(scale=0.05, size=(B, s.nx))
    U = ur + rng.normal(scale=0.02, size=(B, N, s.nu))
    hi = a.input_bounds()[1][0]  # the untightened upper bounds; u_i <= hi_i is row 2 i (+max rows come first)
    assert [s.constraint_labels[2 * i] for i in range(s.nu)] == ["u1<=max", "u2<=max", "u3<=max"]
    for b in range(0, B, 2):  # half of them: one input inside the tightening band of its upper bound
        k, i = rng.integers(N), rng.integers(s.nu)
        U[b, k, i] = hi[i] - 0.5 * t.stage_tightening[k, 2 * i]
    g = _raw_g(s, x0, U, None)
    ca, ct = check_sequences(s, d, x0, U, tol=ANCHOR_TOL, problem=a), check_sequences(s, d, x0, U, problem=t)
    np.testing.assert_array_equal(ca.state_ok, np.all(g <= ANCHOR_TOL, axis=(1, 2)))
    np.testing.assert_array_equal(ct.state_ok, np.all(g + t.stage_tightening <= 1e-6, axis=(1, 2)))
    only_tightening = ca.state_ok & ~ct.state_ok
    assert only_tightening[::2].sum() >= 80 and not only_tightening[1::2].any()


def test_anchor_terminal_test_uses_the_full_alpha(get_design):
    """Quadcopter: terminal-controller rollouts from ``x_ref + lam e``, ``lam`` bisected so that ``V_f(x_N)`` lies
    between the tightened level and ``alpha``: in the anchor's terminal set, not in the tightened one."""
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    a, t = TubeProblem.anchor(s, d), TubeProblem.default(s, d)
    xr, _ = s.reference()
    rng = np.random.default_rng(1)
    for target in (0.5 * (t.terminal_level + d.alpha), 0.98 * d.alpha, 1.02 * t.terminal_level):
        e = rng.normal(size=s.nx)

        def rollout(lam):
            xs, us = [xr + lam * e], []
            for _ in range(s.N):
                us.append(t.terminal_input(t.numpy, xs[-1], np.zeros(0)))
                xs.append(s.numpy.step(xs[-1], us[-1]))
            return xs[0], np.array(us), t.terminal_value(t.numpy, xs[-1], np.zeros(0))

        lo, hi = 0.0, 1.0
        while rollout(hi)[2] < target:
            hi *= 2
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if rollout(mid)[2] < target else (lo, mid)
        x0, U, vf = rollout(hi)
        assert t.terminal_level < vf < d.alpha
        assert check_sequences(s, d, x0, U, tol=ANCHOR_TOL, problem=a).terminal_ok
        assert not check_sequences(s, d, x0, U, problem=t).terminal_ok


def test_anchor_check_of_the_vehicles_has_no_state_or_obstacle_rows(get_design):
    """Kinematic vehicle: full throttle towards an obstacle (speed over v_max, into the obstacle, out of the
    arena) with inputs inside their bounds passes the anchor check and fails ours; an input outside its bound
    fails both."""
    s, d = systems.make("kinematic_vehicle"), get_design("kinematic_vehicle")
    a, t = TubeProblem.anchor(s, d), TubeProblem.default(s, d)
    p = s.default_params()
    x0 = np.array([1.7, -0.4, np.pi / 2, 2.5])  # below obstacle 2 at (1.7, 0.9), heading at it
    U = np.tile([0.0, s.a_max], (s.N, 1))
    g = _raw_g(s, x0[None], U[None], p[None])[0]
    assert np.all(g[:, :4] <= 0) and np.any(g[:, 4:] > 0.5)  # inputs in bounds, states far outside
    ca = check_sequences(s, d, x0, U, p, tol=ANCHOR_TOL, problem=a)
    assert ca.state_ok and not check_sequences(s, d, x0, U, p, problem=t).state_ok
    U2 = U.copy()
    U2[3, 1] = s.a_max + 1e-3  # the a <= max row is checked by both
    assert not check_sequences(s, d, x0, U2, p, tol=ANCHOR_TOL, problem=a).state_ok
    U2[3, 1] = s.a_max + 5e-5  # within the anchor's tolerance
    assert check_sequences(s, d, x0, U2, p, tol=ANCHOR_TOL, problem=a).state_ok


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle"])
def test_compiled_filter_decides_as_the_safety_filter_under_the_anchor_problem(name, get_design):
    s, d, x, p, Vc, Vopt = scenario(name, get_design)
    a = TubeProblem.anchor(s, d)
    cf = deploy.compile_filter(s, d, codegen=False, tol=ANCHOR_TOL, problem=a, gate="leq")
    rng = np.random.default_rng(5)
    Vp = proposals(s, Vc, Vopt, rng)
    n = len(Vp)
    pb = None if p is None else np.broadcast_to(p, (n, s.n_p))
    ref = SafetyFilter(s, d, tol=ANCHOR_TOL, problem=a, gate="leq").select(x, np.broadcast_to(Vc, Vp.shape), Vp, pb)
    for i in range(n):
        assert_same(ref, cf.select(x, Vc, Vp[i], p), i)
    paper = SafetyFilter(s, d).select(x, np.broadcast_to(Vc, Vp.shape), Vp, pb)
    assert ref.accepted[0] and not paper.accepted[0]  # the tie: leq
    assert (ref.accepted[1:] & ~paper.accepted[1:]).any()  # the untightened check admits more
    assert not (paper.accepted & ~ref.accepted).any()


# ----------------------------------------------------------------------------------------------------------
# first candidate, resolution, rates
# ----------------------------------------------------------------------------------------------------------
def test_first_candidate_options(get_design):
    s, d = systems.make("kinematic_vehicle"), get_design("kinematic_vehicle")
    mpc = RobustNMPC(s, d)
    p = s.default_params()
    r = mpc.solve(np.array(s.start), p)
    assert r.feasible
    X, V, P = r.X[None], r.V[None], p[None]
    x1, V1 = _first_candidates("shifted", s, d, X, V, P)
    x1r, V1r = initial_candidate(s, d, X, V, P)
    np.testing.assert_array_equal(x1, x1r)
    np.testing.assert_array_equal(V1, V1r)
    x0, V0 = _first_candidates("unshifted", s, d, X, V, P)
    np.testing.assert_array_equal(x0, X[:, 0])
    np.testing.assert_array_equal(V0, V)
    xp, Vn = _first_candidates("proposal", s, d, X, V, P)
    np.testing.assert_array_equal(xp, X[:, 0])
    assert Vn is None
    # "proposal": step 0 compares the proposal with itself -- accepted when admissible (leq: the tie), and
    # applied either way (the candidate is that proposal)
    filt = SafetyFilter(s, d, gate="leq")
    bad = V.copy()
    bad[0, :, 1] = 100.0  # projected: full throttle all along, far too fast for the terminal set
    for Vprop, ok in ((V, True), (bad, False)):
        res = simulate(filt, lambda x, pp, Vprop=Vprop: np.broadcast_to(Vprop, (x.shape[0],) + Vprop.shape[1:]),
                       xp, None, P, 1, naive=False)["wrapped"]
        assert bool(res.flags["accepted"][0, 0]) == ok
        assert bool(res.flags["candidate_ok"][0, 0]) == ok
        np.testing.assert_allclose(res.U[0, 0], filt.select(xp[0], Vprop[0], Vprop[0], p).u)


def test_protocol_settings_resolve_per_system():
    q, k, dv = (systems.make(n) for n in ("quadcopter", "kinematic_vehicle", "dynamic_vehicle"))
    paper, anchor = EvalConfig(), EvalConfig(protocol="anchor")
    assert anchor.gate == "leq" and paper.gate == "strict"
    for s in (q, k, dv):
        ps = protocol_settings(paper, s)
        assert ps["first_candidate"] == "shifted" and ps["intervention"] == "intervention_rollouts_pct"
        assert ps["check"] == "tightened" and ps["tol"] == 1e-6 and ps["gate"] == "strict"
        pa = protocol_settings(anchor, s)
        assert pa["gate"] == "leq" and pa["tol"] == 1e-4 and pa["check"] == "untightened"
        assert pa["intervention"] == "intervention_steps_pct"
    assert protocol_settings(anchor, q)["first_candidate"] == "unshifted"
    assert protocol_settings(anchor, q)["check_kinds"] == protocol_settings(paper, q)["check_kinds"] == \
        ["input", "state"]
    assert protocol_settings(paper, k)["check_kinds"] == ["input", "state", "scenario"]
    for s in (k, dv):
        assert protocol_settings(anchor, s)["first_candidate"] == "proposal"
        assert protocol_settings(anchor, s)["check_kinds"] == ["input"]
        assert protocol_settings(anchor, s)["test_preset"] == "anchor"
    assert protocol_settings(EvalConfig(protocol="anchor", first_candidate="shifted"), k)["first_candidate"] == \
        "shifted"


# ----------------------------------------------------------------------------------------------------------
# the anchor's scenario distribution
# ----------------------------------------------------------------------------------------------------------
def test_obstacle_count_distribution_is_sampled_at_its_proportions():
    n = 4000
    for name in ("kinematic_vehicle", "dynamic_vehicle"):
        base, anc = systems.make(name), systems.make(name, preset="anchor")
        assert anc.obstacle_counts == (0.2, 0.4, 0.4) and base.obstacle_counts == ()
        # a sampling field: same hash (same design, policies evaluate across), config only when set
        assert anc.config_hash() == base.config_hash() and "obstacle_counts" not in base.config_dict()
        assert anc.config_dict()["obstacle_counts"] == [0.2, 0.4, 0.4]
        for s, want in ((anc, [0.2, 0.4, 0.4]), (base, [0.04, 0.32, 0.64])):  # default: 0.8 each, independent
            P = s.sample_scenarios(np.random.default_rng(7), n)
            active = np.all(np.abs(s.obstacle_centres(P)) < 10, axis=-1)  # [n, n_obs]; inactive ones at (20, 20)
            share = np.bincount(active.sum(axis=1), minlength=3) / n
            np.testing.assert_allclose(share, want, atol=0.03)  # 4 sigma at n = 4000
            assert abs(active[:, 0].mean() - active[:, 1].mean()) < 0.04  # which ones: uniform
    with pytest.raises(SeqampcError, match=r"obstacle_counts must be empty or n_obs \+ 1 = 3 probabilities"):
        systems.make("kinematic_vehicle", obstacle_counts=(0.5, 0.5))
    with pytest.raises(SeqampcError, match="summing to 1"):
        systems.make("kinematic_vehicle", obstacle_counts=(0.2, 0.4, 0.5))


# ----------------------------------------------------------------------------------------------------------
# evaluate end to end, identity, errors
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sets(get_design, tmp_path_factory):
    """Kinematic vehicle: default train / val / test data, an anchor-preset test set, an MLP trained 1 epoch."""
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("protocols")
    for split, n, preset, name in (("train", 12, None, "train"), ("val", 8, None, "val"),
                                   ("test", 8, None, "test"), ("test", 8, "anchor", "test_anchor")):
        data.generate(systems.make("kinematic_vehicle", preset=preset), n, root / name, split=split, workers=1,
                      chunk_size=4, progress=False)
    assert cli.main(["train", "--data", str(root / "train"), "--val", str(root / "val"), "--policy", "mlp", "--out",
                     str(root / "run"), "--epochs", "1", "--batch-size", "8", "--device", "cpu", "--quiet"]) == 0
    return root


SMALL = {"rollouts": 4, "open_loop_points": 4, "expert_rollouts": 0, "duration": 0.5, "figures": False,
         "progress": False}


def test_paper_and_anchor_evaluations(sets, tmp_path):
    run = sets / "run"
    paper = EvalConfig(**SMALL)
    # the paper protocol's identity is what it always was (no new keys at their defaults)
    assert "protocol" not in evaluation_identity(paper, run)["eval_config"]
    assert "first_candidate" not in evaluation_identity(paper, run)["eval_config"]
    mp = evaluate(run, sets / "test", tmp_path / "paper", paper).metrics
    assert mp["protocol"]["name"] == "paper" and mp["closed_loop"]["headline_intervention"] == \
        "intervention_rollouts_pct"
    assert "intervention_pct" not in mp["closed_loop"]
    anchor = EvalConfig(protocol="anchor", **SMALL)
    ma = evaluate(run, sets / "test_anchor", tmp_path / "anchor", anchor).metrics
    assert ma["protocol"] == protocol_settings(anchor, systems.make("kinematic_vehicle"))
    assert ma["eval_config"]["protocol"] == "anchor" and ma["eval_config"]["gate"] == "leq"
    assert ma["closed_loop"]["headline_intervention"] == "intervention_steps_pct"
    assert ma["closed_loop"]["n_steps"] == 4 * 10
    # the vehicles start at the test state x_0 (the paper protocol at x_1)
    x0 = np.asarray(data.open_dataset(sets / "test_anchor").x0)
    x1 = np.asarray(data.open_dataset(sets / "test").X)[:, 1]
    for ev, starts in (("anchor", x0), ("paper", x1)):
        with np.load(tmp_path / ev / "rollouts.npz") as z:
            assert len(z["index"]) and all(np.any(np.all(z["wrapped_X"][i, 0] == starts, axis=1))
                                           for i in range(len(z["index"])))
    # each is current for its own settings only
    for ev, cfg, other in (("paper", paper, anchor), ("anchor", anchor, paper)):
        assert artefacts.is_current("evaluation", tmp_path / ev, evaluation_identity(cfg, run))
        assert not artefacts.is_current("evaluation", tmp_path / ev, evaluation_identity(other, run))
    # a metrics file written before the protocol was recorded is a paper evaluation
    m = json.loads((tmp_path / "paper" / "metrics.json").read_text())
    for k in ("protocol", "first_candidate"):
        m["eval_config"].pop(k)
    (tmp_path / "paper" / "metrics.json").write_text(json.dumps(m))
    assert artefacts.is_current("evaluation", tmp_path / "paper", evaluation_identity(paper, run))
    assert not artefacts.is_current("evaluation", tmp_path / "paper", evaluation_identity(anchor, run))
    # the paper protocol evaluates on the anchor test scenarios too (same system hash), the anchor one refuses ours
    evaluate(run, sets / "test_anchor", tmp_path / "paper2", paper)
    with pytest.raises(SeqampcError, match=r"--preset anchor --split test") as ei:
        evaluate(run, sets / "test", tmp_path / "anchor2", anchor)
    assert "\n" not in str(ei.value)


def test_bad_protocol_values_are_one_line_errors(capsys, tmp_path, get_design):
    base = ("evaluate", "--run", tmp_path / "run", "--data", tmp_path / "data", "--out", tmp_path / "ev")
    assert "protocol must be one of paper, anchor; got 'bogus'" in cli_error_line(capsys, *base, "--protocol", "bogus")
    assert "--first-candidate must be one of auto, shifted, unshifted, proposal; got 'x0'" in \
        cli_error_line(capsys, *base, "--first-candidate", "x0")
    assert "protocol anchor uses the anchor implementation's cost gate" in \
        cli_error_line(capsys, *base, "--protocol", "anchor", "--gate", "decrease")
    with pytest.raises(SeqampcError, match="protocol must be one of"):
        dataclasses.replace(EvalConfig(), protocol="Anchor")
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    with pytest.raises(SeqampcError, match="takes no margins or rate rows"):
        TubeProblem(s, d, ProblemConfig(stage_margin=0.01), tightened=False)
    with pytest.raises(SeqampcError, match="check_kinds must be a tuple of constraint kinds"):
        TubeProblem(s, d, check_kinds=("obstacle",))
    with pytest.raises(SeqampcError, match="check_kinds must be a tuple"):
        TubeProblem(s, d, check_kinds="input")
    # a system's declarations are checked when it registers
    import dataclasses as dc

    from seqampc.systems import Quadcopter

    for attr, bad, what in (("anchor_check_kinds", ("input",), re.escape("declare evaluation = EvaluationSettings("
                                                                          "anchor=AnchorProtocol(check_kinds=...))")),
                            ("anchor_first_candidate", "proposal", "anchor_first_candidate is no longer read")):
        cls = dc.dataclass(frozen=True)(type("Q2", (Quadcopter,), {attr: bad, "__annotations__": {}}))
        with pytest.raises(SeqampcError, match=what):
            systems.register("q2", cls)
    # ... and the protocol's own settings validate themselves
    with pytest.raises(SeqampcError, match=r"^AnchorProtocol: check_kinds must be a tuple of input, state, scenario"):
        systems.AnchorProtocol(check_kinds=("obstacle",))
    with pytest.raises(SeqampcError, match=r"^AnchorProtocol: first_candidate must be one of shifted, unshifted, "
                                           r"proposal; got 'x0'$"):
        systems.AnchorProtocol(first_candidate="x0")


def test_an_explicit_gate_that_contradicts_the_anchor_protocol_is_refused(capsys, tmp_path):
    """``--gate`` defaults to ``auto``, the protocol's gate (strict under paper, leq under anchor), stored resolved;
    an explicit gate other than leq under ``--protocol anchor`` is a one-line error, not silently replaced."""
    from seqampc.evaluation.command import config_from_args

    base = ("evaluate", "--run", tmp_path / "run", "--data", tmp_path / "data", "--out", tmp_path / "ev")
    for gate in ("strict", "decrease"):
        line = cli_error_line(capsys, *base, "--protocol", "anchor", "--gate", gate)
        assert f"not --gate {gate}; drop --gate {gate}" in line and "--protocol paper" in line
    assert "not --gamma 0.5" in cli_error_line(capsys, *base, "--protocol", "anchor", "--gamma", "0.5")
    assert "gate must be one of auto, strict, leq, decrease" in cli_error_line(capsys, *base, "--gate", "lt")
    parse = lambda *a: config_from_args(cli.build_parser().parse_args([str(x) for x in base + a]))
    assert parse("--protocol", "anchor").gate == parse("--protocol", "anchor", "--gate", "leq").gate == "leq"
    assert parse().gate == parse("--gate", "auto").gate == "strict" and parse("--gate", "leq").gate == "leq"
    # the paper default resolves to the value the default always had: the identity of every stored evaluation holds
    run = tmp_path / "run"
    default = evaluation_identity(EvalConfig(), run)
    assert default == evaluation_identity(EvalConfig(gate="strict"), run)
    assert default["eval_config"]["gate"] == "strict" and "protocol" not in default["eval_config"]
    assert dataclasses.asdict(EvalConfig())["gate"] == "strict"
    assert evaluation_identity(EvalConfig(protocol="anchor"), run)["eval_config"]["gate"] == "leq"


def test_outcomes_npz_holds_the_per_point_outcomes_behind_the_percentages(sets, tmp_path):
    """``outcomes.npz`` (for the report's intervals over seeds and test points): per test point and per rollout
    the 0/1 outcomes whose shares are the percentages of ``metrics.json``, the per-rollout share of intervention
    steps and the per-expert-rollout cost ratio (NaN where not counted), for both plants."""
    cfg = EvalConfig(**(SMALL | {"expert_rollouts": 1, "disturbance": True}))
    m = evaluate(sets / "run", sets / "test", tmp_path / "ev", cfg).metrics
    with np.load(tmp_path / "ev" / "outcomes.npz", allow_pickle=False) as z:
        o = {k: z[k] for k in z.files}
    assert len(o["open_loop__index"]) == m["open_loop"]["n"] == len(o["open_loop__successor_feasible"])
    for name in ("feasible", "successor_feasible"):
        assert o[f"open_loop__{name}"].dtype == bool
        assert 100 * o[f"open_loop__{name}"].mean() == pytest.approx(m["open_loop"][f"{name}_pct"])
    for block in ("closed_loop", "closed_loop_disturbed"):
        sec = m[block]
        for name in ("naive_safe", "wrapped_safe", "intervention_rollouts", "target_reached", "naive_target_reached"):
            a = o[f"{block}__{name}"]
            assert a.dtype == bool and a.size == sec["n"] == len(o["closed_loop__index"])
            assert 100 * a.mean() == pytest.approx(sec[f"{name}_pct"])
        steps = o[f"{block}__intervention_steps"]
        assert steps.size == sec["n"] and 100 * steps.mean() == pytest.approx(sec["intervention_steps_pct"])
        ratio = o[f"{block}__cost_ratio"]
        assert ratio.size == 1 and np.isfinite(ratio).sum() == sec["cost_ratio"]["n"]
        if sec["cost_ratio"]["n"]:
            assert np.nanmean(ratio) == pytest.approx(sec["cost_ratio"]["mean"])
    assert "_outcomes" not in m["closed_loop"] and "_masks" not in m["open_loop"]
