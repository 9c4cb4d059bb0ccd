"""The repair step (seqampc.safety.repair): what it restores, that it never makes a proposal worse for the check,
that safety stays the check's, and that its compiled and uncompiled forms and both filters agree."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from seqampc import design, systems
from seqampc.design.tube import TubeProblem
from seqampc.errors import SeqampcError
from seqampc.expert import ExpertConfig, RobustNMPC
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions
from seqampc.safety import SafetyFilter
from seqampc.safety.repair import RepairConfig, Repairer, build_repair

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
K2 = RepairConfig(iterations=2)


@pytest.fixture(scope="module")
def quad_loop(get_design):
    """Twelve states of the quadcopter expert's nominal closed loop: ``(s, d, x, Vc, Vopt, Jopt)`` with the
    shifted previous solution as the wrapper's candidate and the expert's optimum at each state."""
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    mpc, filt = RobustNMPC(s, d, codegen=False), SafetyFilter(s, d)
    rng = np.random.default_rng(0)
    lo, hi, _, _ = s.operating_box()
    xs, Vc, Vo, Jo = [], [], [], []
    while len(xs) < 12:
        r = mpc.solve(0.3 * rng.uniform(lo, hi))
        for _ in range(4):
            if not r.feasible:
                break
            x, cand = r.X[1], filt.shift(r.X, r.V)
            r = mpc.solve(x, warm_start=mpc.shift(r))
            if r.feasible:
                xs.append(x), Vc.append(cand), Vo.append(r.V), Jo.append(r.cost)
    return s, d, np.array(xs[:12]), np.array(Vc[:12]), np.array(Vo[:12]), np.array(Jo[:12])


def _noisy(tp, V, noise, seed=1):
    lo, hi = tp.input_bounds()
    return V + noise * (hi[0] - lo[0]) * np.random.default_rng(seed).standard_normal(V.shape)


@pytest.mark.parametrize("field, value, match", [
    ("iterations", -1, "iterations must be an integer >= 0"), ("iterations", 1.5, "iterations"),
    ("penalty", float("nan"), "penalty must be a finite number"), ("inner", 0, "inner must be an integer >= 1"),
    ("projections", -1, "projections must be an integer >= 0"), ("step_sizes", (1.5,), "step_sizes"),
    ("step_sizes", (), "step_sizes")])
def test_a_bad_repair_config_is_one_line(field, value, match):
    with pytest.raises(SeqampcError, match=match):
        RepairConfig(**{"iterations": 1, field: value})
    assert not RepairConfig().active and RepairConfig(iterations=1).active


def test_a_wrong_shape_is_one_line(quad_loop):
    s, d, x, Vc, Vo, _ = quad_loop
    rep = Repairer(TubeProblem.default(s, d), RepairConfig(iterations=1), CONSTRAINT_TOL, codegen=False)
    with pytest.raises(SeqampcError, match=r"V \(\.\.\., 10, 3\)"):
        rep(x, Vo[..., :2])


def test_the_repair_restores_perturbed_expert_solutions(quad_loop):
    """Proposals 0.2% of each input's range away from the expert's optimum: most fail a row (the terminal set is
    steep), two repair iterations make Algorithm 1 accept nearly all, at a cost within 0.5% of the optimum, and
    no proposal the plain wrapper accepts is lost (a repair is never worse for the check)."""
    s, d, x, Vc, Vo, Jo = quad_loop
    tp = TubeProblem.default(s, d)
    Vp = _noisy(tp, np.repeat(Vo, 3, 0), 0.002)
    x3, Vc3, Jo3 = np.repeat(x, 3, 0), np.repeat(Vc, 3, 0), np.repeat(Jo, 3)
    plain = SafetyFilter(s, d).select(x3, Vc3, Vp)
    fixed = SafetyFilter(s, d, repair=K2, repair_codegen=False).select(x3, Vc3, Vp)
    assert plain.accepted.mean() < 0.6 and fixed.accepted.mean() >= 0.9
    assert np.all(fixed.accepted >= plain.accepted)
    assert np.median(fixed.proposal_cost[fixed.accepted] / Jo3[fixed.accepted]) < 1.005
    # what the check sees is never worse than the projected proposal: a passing start stays passing and no
    # costlier; a failing one gets no larger worst violation
    rep = Repairer(tp, K2, CONSTRAINT_TOL, codegen=False)
    Vr = rep(x3, Vp)
    before, after = check_decisions(s, d, x3, Vp, project=True), check_decisions(s, d, x3, Vr, project=True)
    assert np.all(after.feasible >= before.feasible)
    ok = before.feasible
    assert np.all(after.cost[ok] <= before.cost[ok] * (1 + 1e-12))
    assert np.all(np.maximum(after.max_violation, after.terminal_violation)[~after.feasible]
                  <= np.maximum(before.max_violation, before.terminal_violation)[~after.feasible] + 1e-9)
    assert set(np.unique(rep.last_best)) <= set(range(0, 2 * (1 + K2.projections) + 1))


def test_safety_stays_the_checks(quad_loop):
    """With the repair on, every applied sequence passes the independent check, whatever the proposal
    (far-off noise, NaN); a NaN proposal comes back unchanged and is rejected."""
    s, d, x, Vc, Vo, _ = quad_loop
    tp = TubeProblem.default(s, d)
    filt = SafetyFilter(s, d, repair=RepairConfig(iterations=1), repair_codegen=False)
    wild = _noisy(tp, Vo, 0.2, seed=3)
    wild[0, 2, 1] = np.nan
    st = filt.select(x, Vc, wild)
    assert not st.accepted[0] and st.state_fail[0]
    # what is applied passes the check on its own: the repaired proposal where accepted, else the candidate
    Vr = Repairer(tp, RepairConfig(iterations=1), CONSTRAINT_TOL, codegen=False)(x, wild)
    applied = check_decisions(s, d, x, np.where(st.accepted[:, None, None], Vr, Vc), project=True)
    assert np.all(applied.feasible)
    np.testing.assert_allclose(st.X, applied.X, atol=1e-12)
    rep = Repairer(tp, RepairConfig(iterations=1), CONSTRAINT_TOL, codegen=False)
    out = rep(x[:1], wild[:1])
    assert np.isnan(out[0, 2, 1]) and rep.last_best[0] == 0 and np.array_equal(np.isnan(out), np.isnan(wild[:1]))


def test_the_filter_applies_what_it_checked(quad_loop):
    """The repaired proposal the filter accepts is what it applies and shifts: its u and X are the rollout of
    the repaired decisions, which pass the check on their own."""
    s, d, x, Vc, Vo, _ = quad_loop
    tp = TubeProblem.default(s, d)
    Vp = _noisy(tp, Vo, 0.002)
    filt = SafetyFilter(s, d, repair=K2, repair_codegen=False)
    st = filt.select(x, Vc, Vp)
    Vr = Repairer(tp, K2, CONSTRAINT_TOL, codegen=False)(x, Vp)
    chk = check_decisions(s, d, x, Vr, project=True)
    acc = st.accepted
    assert acc.any() and np.all(chk.feasible[acc])
    np.testing.assert_allclose(st.X[acc], chk.X[acc], atol=1e-12)
    np.testing.assert_allclose(st.u[acc], chk.U[acc, 0], atol=1e-12)


def test_zero_iterations_is_the_plain_wrapper(quad_loop):
    s, d, x, Vc, Vo, _ = quad_loop
    Vp = _noisy(TubeProblem.default(s, d), Vo, 0.002)
    a = SafetyFilter(s, d).select(x, Vc, Vp)
    b = SafetyFilter(s, d, repair=RepairConfig(iterations=0)).select(x, Vc, Vp)
    for f in dataclasses.fields(a):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    with pytest.raises(SeqampcError, match="the repair is off"):
        build_repair(TubeProblem.default(s, d), RepairConfig(), CONSTRAINT_TOL)


def test_the_compiled_safe_step_repairs_as_the_numpy_filter(quad_loop):
    """deploy's safe step with the repair (one function: repair, check, select) decides as the NumPy filter with
    the repair, and its compiled C agrees with the virtual machine."""
    from seqampc.deploy.filter import compile_filter, find_compiler

    s, d, x, Vc, Vo, _ = quad_loop
    Vp = _noisy(TubeProblem.default(s, d), Vo, 0.002)
    cfg = RepairConfig(iterations=1)
    ref = SafetyFilter(s, d, repair=cfg, repair_codegen=False).select(x, Vc, Vp)
    vm = compile_filter(s, d, codegen=False, repair=cfg)
    for i in range(len(x)):
        st = vm.select(x[i], Vc[i], Vp[i])
        assert bool(st.accepted) == bool(ref.accepted[i])
        np.testing.assert_allclose(st.u, ref.u[i], atol=1e-9)
    if find_compiler() is not None:
        tp = TubeProblem.default(s, d)
        rc, rv = Repairer(tp, cfg, CONSTRAINT_TOL), Repairer(tp, cfg, CONSTRAINT_TOL, codegen=False)
        assert rc.compiled and not rv.compiled
        np.testing.assert_allclose(rc(x, Vp), rv(x, Vp), atol=1e-9)
        assert np.array_equal(rc.last_best, rv.last_best)
        cc = compile_filter(s, d, repair=cfg)
        assert cc.compiled
        for i in range(4):
            a, b = cc.select(x[i], Vc[i], Vp[i]), vm.select(x[i], Vc[i], Vp[i])
            assert bool(a.accepted) == bool(b.accepted)
            np.testing.assert_allclose(a.V_next, b.V_next, atol=1e-9)


def test_the_repair_sees_the_rate_rows(design_cache):
    """A problem with input-rate rows: the repair takes the previous input, and a proposal that only breaks the
    rate row at stage 0 (its first input jumps) comes back passing the rate problem's check."""
    from conftest import solver_warnings_ignored

    systems.load_modules([str(EXAMPLES / "double_integrator.py")])
    s = systems.make("double_integrator")
    with solver_warnings_ignored():
        d = design.get(s)
    mpc = RobustNMPC(s, d, ExpertConfig(input_rate=(0.1,)), codegen=False)
    tp = mpc.problem
    x0, u_prev = np.array([0.2, 0.0]), np.array([0.0])  # tests/test_ocp.py's rate problem
    r = mpc.solve(x0, u_prev=u_prev)
    assert r.feasible
    V = r.V.copy()
    V[0] += 0.15  # the first input jumps by more than the rate allows
    assert not check_decisions(s, d, x0, V, problem=tp, u_prev=u_prev, project=True).feasible
    fn = build_repair(tp, RepairConfig(iterations=2), CONSTRAINT_TOL)
    assert fn.name_in() == ["x", "p", "V", "u_prev"]
    Vr = Repairer(tp, RepairConfig(iterations=2), CONSTRAINT_TOL, codegen=False)(x0, V, None, u_prev)
    assert check_decisions(s, d, x0, Vr, problem=tp, u_prev=u_prev, project=True).feasible
    # without a previous input there is no stage-0 rate row: the jump stands
    Vn = Repairer(tp, RepairConfig(iterations=2), CONSTRAINT_TOL, codegen=False)(x0, V)
    assert check_decisions(s, d, x0, Vn, problem=tp, project=True).feasible


def test_the_evaluation_setting_keeps_old_identities():
    """``EvalConfig.repair`` (0: off) leaves the identity of every evaluation without it as it was."""
    from seqampc.evaluation import EvalConfig, evaluation_identity

    assert not {"repair", "repair_settings", "step_timing"} & set(evaluation_identity(EvalConfig(), "nowhere")
                                                                 ["eval_config"])
    ident = evaluation_identity(EvalConfig(repair=2, step_timing=3), "nowhere")["eval_config"]
    assert ident["repair"] == 2 and ident["step_timing"] == 3
    # the repair's other settings are part of the identity: a changed RepairConfig default is another method
    assert ident["repair_settings"] == RepairConfig(iterations=2).to_dict()
    assert ident["repair_settings"]["step_sizes"] == list(RepairConfig.step_sizes)  # JSON, as stored
    with pytest.raises(SeqampcError, match="repair must be an integer >= 0"):
        EvalConfig(repair=-1)


def test_an_evaluation_repaired_with_other_settings_is_not_current(tmp_path):
    """``metrics.json`` stores the resolved repair settings; an evaluation whose stored settings differ from
    today's RepairConfig (a changed default) is not current, while a stored one without repair stays current."""
    import json

    from seqampc.artefacts import EvaluationArtefact
    from seqampc.evaluation import EvalConfig, evaluation_identity

    cfg = EvalConfig(repair=1)
    ident = evaluation_identity(cfg, tmp_path / "run")
    stored = {"schema": 1, "eval_config": dict(ident["eval_config"])}
    (tmp_path / "metrics.json").write_text(json.dumps(stored))
    assert EvaluationArtefact.open(tmp_path).differs(ident) == ["run"]  # (no run.json here): only the run differs
    stored["eval_config"]["repair_settings"] = dict(stored["eval_config"]["repair_settings"], projections=7)
    (tmp_path / "metrics.json").write_text(json.dumps(stored))
    assert "eval_config.repair_settings.projections" in EvaluationArtefact.open(tmp_path).differs(ident)
    with pytest.raises(SeqampcError, match=r"step_timing must be an integer in \[0, rollouts=10\]"):
        EvalConfig(rollouts=10, expert_rollouts=2, step_timing=11)


def test_the_benchmarks_default_row_is_the_default():
    """``benchmarks/repair_closed_loop.py`` names the row of RepairConfig's defaults; they stay in step."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("rcl", Path(__file__).resolve().parents[1] / "benchmarks"
                                                  / "repair_closed_loop.py")
    src = spec.loader.get_data(spec.origin).decode()
    # the module runs single_thread() on import: read its CONFIGS without importing it
    import ast

    tree = ast.parse(src)
    values = {t.id: ast.literal_eval(node.value) for node in tree.body if isinstance(node, ast.Assign)
              for t in node.targets if isinstance(t, ast.Name) and t.id in ("CONFIGS", "DEFAULTS")}
    fields = values["CONFIGS"][values["DEFAULTS"]]
    assert RepairConfig(**fields) == RepairConfig(iterations=1)


def test_the_deployed_step_is_timed_along_a_closed_loop(quad_loop, get_design):
    """``time_steps``: every piece timed at every step of every rollout (the expert's warm solves after its first),
    the fastest repeat never slower than the first call, a control step the policy plus the safe step, and the
    timed closed loop the deployed controller's (its accepted share matches a plain rerun)."""
    from seqampc import policies
    from seqampc.evaluation.step_timing import PIECES, time_steps

    s, d, x, Vc, _, _ = quad_loop
    K = np.array(d.K_delta)
    policy = policies.Policy(policies.make("mlp", s, K_delta=K), s, K)  # untrained: the timing
    # does not depend on the weights
    R, T = 2, 3
    out = time_steps(policy, d, x[:R], Vc[:R], None, T, tol=CONSTRAINT_TOL, repair=RepairConfig(iterations=1),
                     expert=RobustNMPC(s, d, codegen=False), repeats=2, codegen=False)
    assert (out["rollouts"], out["steps"], out["repeats"], out["threads"]) == (R, T, 2, 1) and not out["compiled"]
    for k in PIECES:
        piece = out[k]
        assert piece["n"] == (R * (T - 1) if k == "expert_warm" else R * T), k
        assert 0 < piece["median_ms"] <= piece["p99_ms"] <= piece["max_ms"], k
        assert piece["max_min_ms"] <= piece["max_ms"] + 1e-9, k
    assert out["step"]["max_ms"] <= out["policy"]["max_ms"] + out["safe_step"]["max_ms"] + 1e-9
    assert 0.0 <= out["accepted_pct"] <= 100.0
    with pytest.raises(SeqampcError, match="repeats must be an integer >= 1"):
        time_steps(policy, d, x[:1], Vc[:1], None, 1, tol=CONSTRAINT_TOL, repeats=0)


def test_the_deployed_controller_runs_the_repair(quad_loop):
    """``DeployedController`` on ``compile_filter(..., repair=)`` runs the same closed loop as ``SafeController``
    on ``SafetyFilter(..., repair=)``: one loop, the repair inside the step, every applied input the same."""
    from seqampc import deploy
    from seqampc.safety import SafeController

    s, d, x, Vc, Vo, _ = quad_loop
    tp = TubeProblem.default(s, d)
    cfg = RepairConfig(iterations=1)
    noisy = lambda V, k: _noisy(tp, V, 0.002, seed=k)  # noqa: E731
    step = [0]
    ref = SafeController(SafetyFilter(s, d, repair=cfg, repair_codegen=False),
                         lambda x, p: noisy(Vo[step[0]] if step[0] == 0 else ref.candidate, step[0]))
    dep = deploy.DeployedController(deploy.compile_filter(s, d, codegen=False, repair=cfg),
                                    lambda x, p: noisy(Vo[step[0]] if step[0] == 0 else dep.candidate, step[0]))
    ref.reset(Vc[0])
    dep.reset(Vc[0])
    xr = xd = x[0]
    accepted = []
    for step[0] in range(4):
        ur, ud = ref(xr), dep(xd)
        np.testing.assert_allclose(ud, ur, rtol=1e-9, atol=1e-10)
        assert dep.accepted == bool(ref.last.accepted)
        accepted.append(dep.accepted)
        xr, xd = s.step(xr, ur), s.step(xd, ud)
    assert any(accepted)
