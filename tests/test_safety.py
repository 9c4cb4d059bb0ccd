"""Safety wrapper (Algorithm 1): unit checks and property tests with random, adversarial and NaN proposals.

Property: whatever the proposals, every applied input and state of the closed loop satisfies the tightened
constraints of stage 0 (nominal plant: ``g(x_t, u_t) + c s_0 <= tol``; disturbed plant ``||d||_inf <= eps``:
the original constraints ``g <= tol``), and the stored candidate stays admissible on the nominal plant.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from seqampc import expert, systems
from seqampc.errors import SeqampcError
from seqampc.evaluation.closed_loop import constraint_max, plant_step, simulate
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions, terminal_input
from seqampc.safety import SafeController, SafetyFilter, initial_candidate

_CASES: dict = {}


def case(name, get_design):
    """(system, design, filter, x1, V1, p): the post-action state of an expert solution and its shifted candidate."""
    if name not in _CASES:
        s = systems.make(name)
        d = get_design(name)
        mpc = expert.RobustNMPC(s, d)
        rng = np.random.default_rng(3)
        for _ in range(200):
            p = s.sample_scenarios(rng, 1)[0] if s.n_p else None
            if name == "quadcopter":
                x0 = np.zeros(s.nx)
                x0[:3] = rng.uniform(-0.6, 0.6, 3)
            else:
                x0 = s.sample_initial_states(rng, 1, p)[0]
            r = mpc.solve(x0, p)
            if r.feasible:
                break
        else:  # pragma: no cover
            pytest.fail(f"no feasible expert solution for {name}")
        x1, V1 = initial_candidate(s, d, r.X, r.V, p)
        _CASES[name] = (s, d, SafetyFilter(s, d), x1, V1, p, r)
    return _CASES[name]


MODES = ("random", "nan", "inf", "huge", "tiny", "small", "medium", "candidate", "zeros")


def proposal(mode: str, seed: int, Vc: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if mode == "random":
        return rng.uniform(-5, 5, Vc.shape)
    if mode == "nan":
        V = Vc.copy()
        V[rng.integers(Vc.shape[0]), rng.integers(Vc.shape[1])] = np.nan
        return V
    if mode == "inf":
        V = Vc.copy()
        V[rng.integers(Vc.shape[0]), rng.integers(Vc.shape[1])] = rng.choice([np.inf, -np.inf])
        return V
    if mode == "huge":
        return rng.choice([-1, 1], Vc.shape) * 1e200
    if mode == "zeros":
        return np.zeros_like(Vc)
    if mode == "candidate":
        return Vc.copy()
    scale = {"tiny": 1e-7, "small": 1e-3, "medium": 5e-2}[mode]
    return Vc + scale * rng.standard_normal(Vc.shape)


def _closed_loop(s, d, f, x1, V1, p, plan, eps):
    """Run Algorithm 1 with the planned proposals; return applied (x, u) pairs and per-step info."""
    x = x1.copy()
    f.reset(V1)
    rng = np.random.default_rng(len(plan))
    log = []
    for mode, seed in plan:
        st_ = f.step(x, proposal(mode, seed, f.candidate), p)
        log.append((x.copy(), st_.u.copy(), st_))
        dist = rng.uniform(-eps, eps, s.nu) if eps else 0.0
        x = s.step(x, st_.u + dist, p)
    return log


plans = st.lists(st.tuples(st.sampled_from(MODES), st.integers(0, 2**31 - 1)), min_size=12, max_size=12)


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle", "dynamic_vehicle"])
@pytest.mark.parametrize("plant", ["nominal", "disturbed"])
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plan=plans)
def test_applied_trajectory_satisfies_constraints_whatever_the_proposals(name, plant, plan, get_design):
    s, d, f, x1, V1, p, _ = case(name, get_design)
    eps = s.disturbance if plant == "disturbed" else 0.0
    for x, u, st_ in _closed_loop(s, d, f, x1, V1, p, plan, eps):
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(u))
        g = s.constraints(x, u, p) + d.tightening(0)
        assert g.max() <= CONSTRAINT_TOL, (plant, g.max())
        if plant == "nominal":
            assert st_.candidate_ok  # recursive feasibility of the candidate
        # the chosen sequence is admissible at x
        assert check_decisions(s, d, x, _chosen_V(st_, f, x, p), p).feasible


def _chosen_V(st_, f, x, p):
    """Recover the chosen decision sequence: V_next is it shifted, so undo the shift with u_0 at x."""
    V = np.empty_like(st_.V_next)
    V[1:] = st_.V_next[:-1]
    V[0] = st_.u - f.design.K_delta @ x
    return V


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle"])
def test_decision_rules_and_reasons(name, get_design):
    s, d, f, x1, V1, p, _ = case(name, get_design)
    # NaN proposal: inadmissible, every reason set, candidate applied
    bad = f.select(x1, V1, np.full_like(V1, np.nan), p)
    assert not bad.accepted and bad.state_fail and bad.terminal_fail and bad.cost_fail
    np.testing.assert_allclose(bad.u, d.K_delta @ x1 + V1[0])
    # identical proposal: admissible but not strictly cheaper -> candidate kept, only "cost" as reason
    same = f.select(x1, V1, V1, p)
    assert same.candidate_ok and not same.accepted and not same.state_fail and not same.terminal_fail
    assert same.cost_fail
    # the expert's re-solve at x1 is admissible and cheaper than the shifted candidate -> applied
    mpc = expert.RobustNMPC(s, d)
    r = mpc.solve(x1, p, warm_start=(np.vstack([x1[None], x1[None].repeat(s.N, 0)]), V1))
    assert r.feasible
    better = f.select(x1, V1, r.V, p)
    assert better.proposal_cost <= better.candidate_cost + 1e-9
    if better.proposal_cost < better.candidate_cost:
        assert better.accepted and not better.cost_fail
        np.testing.assert_allclose(better.u, r.U[0], atol=1e-9)


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle", "dynamic_vehicle"])
def test_shift_appends_the_terminal_controller(name, get_design):
    s, d, f, _x1, _V1, p, r = case(name, get_design)
    Vn = f.shift(r.X, r.V, p)
    np.testing.assert_array_equal(Vn[:-1], r.V[1:])
    uN = terminal_input(s, d, r.X[-1], p)
    np.testing.assert_allclose(Vn[-1], uN - d.K_delta @ r.X[-1], atol=1e-12)
    # the shifted expert solution is admissible at the successor (nominal recursive feasibility)
    assert check_decisions(s, d, r.X[1], Vn, p).feasible
    # and so is the shifted candidate after another step
    x2 = s.step(r.X[1], d.K_delta @ r.X[1] + Vn[0], p)
    chk = check_decisions(s, d, r.X[1], Vn, p)
    assert check_decisions(s, d, x2, f.shift(chk.X, Vn, p), p).feasible


def test_terminal_set_has_volume_for_the_vehicles(get_design):
    """Changing the expert's last acceleration by 1e-3 m/s^2 towards rest keeps x_N terminal (the old exact-stop
    set v_N = 0 would be missed by Ts * 1e-3 = 5e-5 m/s, 50x its tolerance): the set has volume."""
    for name in ("kinematic_vehicle", "dynamic_vehicle"):
        s, d, _f, _x1, _V1, p, r = case(name, get_design)
        assert s.terminal_brake_steps >= 1
        V = r.V.copy()
        V[-1, 1] -= 1e-3 * np.sign(r.X[-1, 3])
        chk = check_decisions(s, d, r.x0, V, p)
        assert chk.state_ok and chk.terminal_ok, name
        assert abs(chk.X[-1, 3] - r.X[-1, 3]) > 1e-6 or name == "dynamic_vehicle"  # lag: a_{N-1} acts on vdot


def test_projection_repairs_input_overshoot(get_design):
    """An overshoot of a saturated input is clipped to the tightened box (admissible), not rejected; without
    projection the same proposal fails the State check."""
    from seqampc.expert.feasibility import input_bounds

    s, d, f, x1, V1, p, _ = case("kinematic_vehicle", get_design)
    lo, hi = input_bounds(s, d)
    assert np.isfinite(lo).all() and np.isfinite(hi).all()  # delta and a are boxed
    np.testing.assert_allclose(hi[0], [s.delta_max, s.a_max])  # s_0 = 0: the original bounds
    assert np.all(hi[1:] <= hi[:1]) and np.all(lo[1:] >= lo[:1])  # tightened along the horizon
    # a proposal whose applied inputs are the candidate's, plus an overshoot wherever the candidate sits on
    # (within 2e-5 of; the expert backs off 1e-5) a bound: projected, it is the candidate again (admissible); raw, it fails "State"
    chk = check_decisions(s, d, x1, V1, p)
    U = chk.U.copy()
    on_hi, on_lo = U >= hi - 2e-5, U <= lo + 2e-5
    U = np.where(on_hi, hi + 0.3, np.where(on_lo, lo - 0.3, U))
    Vp = U - chk.X[:-1] @ d.K_delta.T
    raw = check_decisions(s, d, x1, Vp, p)
    fixed = check_decisions(s, d, x1, Vp, p, project=True)
    assert fixed.feasible
    np.testing.assert_allclose(fixed.U, np.where(on_hi, hi, np.where(on_lo, lo, chk.U)), atol=1e-4)
    if on_hi.any() or on_lo.any():
        assert not raw.state_ok
    # whatever is proposed, the filter's applied input lies in the box
    st_ = f.select(x1, V1, V1 + 1e3, p)
    assert np.all(st_.u <= hi[0] + 1e-12) and np.all(st_.u >= lo[0] - 1e-12)


def test_batched_step_equals_single_steps(get_design):
    _s, _d, f, x1, V1, p, _ = case("kinematic_vehicle", get_design)
    rng = np.random.default_rng(0)
    B = 6
    Vp = V1[None] + np.array([0, 1e-7, 1e-3, 1e-1, 1.0, np.nan])[:, None, None] * rng.standard_normal((B,) + V1.shape)
    batch = f.select(np.repeat(x1[None], B, 0), np.repeat(V1[None], B, 0), Vp, np.repeat(p[None], B, 0))
    for i in range(B):
        one = f.select(x1, V1, Vp[i], p)
        np.testing.assert_allclose(batch.u[i], one.u)
        np.testing.assert_allclose(batch.V_next[i], one.V_next)
        assert batch.accepted[i] == one.accepted and batch.cost_fail[i] == one.cost_fail


def test_safe_controller_survives_a_crashing_policy(get_design):
    s, d, _f, x1, V1, p, _ = case("kinematic_vehicle", get_design)

    def crashing(x, p):
        raise RuntimeError("network exploded")

    ctrl = SafeController(SafetyFilter(s, d), crashing)  # a filter of its own: one episode at a time
    with pytest.raises(SeqampcError, match="reset"):
        ctrl(x1, p)
    ctrl.reset(V1)
    x = x1
    for _ in range(5):
        u = ctrl(x, p)
        assert not ctrl.last.accepted
        assert s.constraints(x, u, p).max() <= CONSTRAINT_TOL
        x = s.step(x, u, p)


def test_controller_loop_guards_the_proposal(get_design):
    """SafeController.proposal: a non-finite state reaches the policy as 0 and its row proposes NaN; a raising
    or misshapen policy proposes NaN (contain_errors) or fails loudly (the evaluation's setting); the loop's
    decisions are the filter's select on the same state."""
    s, d, _f, x1, V1, p, _ = case("kinematic_vehicle", get_design)
    seen = []

    def propose(x, pp):
        seen.append(x.copy())
        return np.broadcast_to(V1 * 1.01, x.shape[:-1] + V1.shape)

    ctrl = SafeController(SafetyFilter(s, d), propose)
    X = np.stack([x1, np.where(np.arange(s.nx) == 1, np.nan, x1), np.where(np.arange(s.nx) == 0, np.inf, x1)])
    V = ctrl.proposal(X, np.broadcast_to(p, (3, s.n_p)))
    np.testing.assert_array_equal(seen[-1][1:, :2], [[x1[0], 0.0], [0.0, x1[1]]])
    assert np.isfinite(V[0]).all() and np.isnan(V[1:]).all()
    for bad in (lambda x, pp: 1 / 0, lambda x, pp: np.zeros((s.N + 1, s.nu))):
        assert np.isnan(SafeController(SafetyFilter(s, d), bad).proposal(x1, p)).all()
        with pytest.raises((ZeroDivisionError, SeqampcError)) as e:
            SafeController(SafetyFilter(s, d), bad, contain_errors=False).proposal(x1, p)
        assert "\n" not in str(e.value)
    ctrl.reset(V1)
    u = ctrl(x1, p)
    ref = SafetyFilter(s, d).select(x1, V1, V1 * 1.01, p)
    np.testing.assert_array_equal(u, ref.u)
    np.testing.assert_array_equal(ctrl.candidate, ref.V_next)
    assert ctrl.accepted == bool(ref.accepted) and ctrl.last.memory.shape == (0,)
    with pytest.raises(SeqampcError, match="x must have shape"):
        ctrl(x1[:-1], p)


def test_lockstep_simulation_matches_single_rollouts(get_design):
    s, _d, f, x1, V1, p, _ = case("kinematic_vehicle", get_design)
    B, T = 3, 6
    X0 = np.repeat(x1[None], B, 0) + np.array([0.0, 1e-3, -1e-3])[:, None]
    # perturbing x1 breaks nothing: the candidate is still checked; use the unperturbed one as candidate
    V0 = np.repeat(V1[None], B, 0)
    P = np.repeat(p[None], B, 0)

    def propose(x, pp):
        return np.repeat(V1[None], x.shape[0], 0) * 1.01

    res = simulate(f, propose, X0, V0, P, T)
    for i in range(B):
        one = simulate(f, propose, X0[i:i + 1], V0[i:i + 1], P[i:i + 1], T)
        np.testing.assert_allclose(res["wrapped"].X[i], one["wrapped"].X[0])
        np.testing.assert_allclose(res["naive"].X[i], one["naive"].X[0])
    # no-validation helpers propagate NaN instead of raising
    assert np.isnan(plant_step(s, np.full((1, s.nx), np.nan), np.zeros((1, s.nu)), P[:1])).all()
    assert constraint_max(s, np.full((1, s.nx), np.nan), np.zeros((1, s.nu)), P[:1])[0] == np.inf


def test_filter_refuses_a_design_of_another_system(get_design):
    s = systems.make("kinematic_vehicle", n_obs=1)
    with pytest.raises(SeqampcError, match="design"):
        SafetyFilter(s, get_design("kinematic_vehicle"))


# --------------------------------------------------------------------------------------------------------------
# cost gates
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, match", [({"gate": "lt"}, "gate must be one of strict, leq, decrease"),
                                       ({"gamma": 0.0}, r"\(0, 1\]"),
                                       ({"gamma": 1.5}, r"\(0, 1\]"), ({"gamma": True}, "gamma"),
                                       ({"gamma": "0.5"}, "gamma"), ({"gamma": float("nan")}, "gamma")])
def test_gate_options_are_validated(kw, match, get_design):
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    with pytest.raises(SeqampcError, match=match) as e:
        SafetyFilter(s, d, **kw)
    assert "\n" not in str(e.value)


def test_gate_decisions_on_ties_and_bounds(get_design):
    """A tie (the candidate proposed again) passes leq and decrease-without-history, not strict; the decrease
    gate accepts a proposal dearer than the candidate iff it is within the bound."""
    s, d, _f, x1, V1, p, _ = case("quadcopter", get_design)
    f = {g: SafetyFilter(s, d, gate=g, gamma=0.5) for g in ("strict", "leq", "decrease")}
    tie = {g: f[g].select(x1, V1, V1, p) for g in f}
    assert not tie["strict"].accepted and tie["strict"].cost_fail
    assert tie["leq"].accepted and not tie["leq"].cost_fail
    assert tie["decrease"].accepted  # no last step: leq
    np.testing.assert_allclose(tie["leq"].cost, tie["leq"].candidate_cost)
    np.testing.assert_allclose(tie["leq"].stage_cost, s.stage_cost(x1, tie["leq"].u))
    Vp = V1.copy()
    Vp[0] += 0.05  # admissible, dearer than the candidate
    one = f["decrease"].select(x1, V1, Vp, p)
    assert not one.state_fail and not one.terminal_fail and one.proposal_cost > one.candidate_cost
    assert not f["strict"].select(x1, V1, Vp, p).accepted and not one.accepted  # no memory (NaN): leq
    for bound, ok in ((one.proposal_cost * (1 + 1e-12), True), (one.proposal_cost * (1 - 1e-12), False)):
        st_ = f["decrease"].select(x1, V1, Vp, p, memory=[bound])
        assert bool(st_.accepted) == ok and bool(st_.cost_fail) == (not ok)
        np.testing.assert_allclose(st_.cost, st_.proposal_cost if ok else st_.candidate_cost)
    nan = f["decrease"].select(x1, V1, Vp, p, memory=[np.nan])
    assert not nan.accepted  # NaN bound: the candidate's cost


_NOISE = st.lists(st.tuples(st.sampled_from([0.0, 1e-4, 1e-3, 1e-2, 1e-1]), st.integers(0, 2**31 - 1)),
                  min_size=6, max_size=6)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plan=_NOISE, gamma=st.sampled_from([0.1, 0.5, 1.0]))
def test_decrease_gate_decreases_the_applied_cost(plan, gamma, get_design):
    """Quadcopter, nominal plant, proposals = expert solution (first) or candidate + noise: whenever the gate
    applied a proposal, ``J_t <= J_{t-1} - gamma l_{t-1}`` exactly; and the candidate meets it too up to the
    design's verified terminal decrease margin, so the whole applied cost sequence decreases."""
    s, d, _f, x1, V1, p, _ = case("quadcopter", get_design)
    r1 = expert.RobustNMPC(s, d).solve(x1, p) if "quad_r1" not in _CASES else _CASES["quad_r1"]
    _CASES["quad_r1"] = r1
    f = SafetyFilter(s, d, gate="decrease", gamma=gamma)
    queue = [r1.V] + [None] * len(plan)

    def propose(x, pp):
        k = len(log)
        if queue[k] is not None:
            return queue[k]
        scale, seed = plan[k - 1]
        return ctrl.candidate + scale * np.random.default_rng(seed).standard_normal(ctrl.candidate.shape)

    ctrl, log, x = SafeController(f, propose), [], x1
    ctrl.reset(V1)
    for _ in range(len(queue)):
        u = ctrl(x, p)
        log.append(ctrl.last)
        x = s.step(x, u, p)
    assert log[0].accepted  # the expert's re-solve is cheaper than the shifted candidate
    for prev, cur in zip(log, log[1:]):
        bound = prev.cost - gamma * prev.stage_cost
        assert cur.candidate_ok
        if cur.accepted:
            assert cur.cost <= bound  # by construction
        else:  # the candidate: the terminal decrease is verified on samples (benchmarks/gate_decrease.py: worst
            # miss 5e-7 J over 300 expert solutions)
            slack = max(0.0, -d.verification["terminal_decrease_margin"]) * d.alpha + 1e-6 * max(1.0, prev.cost)
            assert cur.cost <= prev.cost - prev.stage_cost + slack
            assert cur.cost <= bound + slack


def test_simulate_carries_the_decrease_bound(get_design):
    """The lock-step closed loop passes each step's bound to the next: same decisions as a manual loop."""
    s, d, _f, x1, V1, p, _ = case("quadcopter", get_design)
    f = SafetyFilter(s, d, gate="decrease", gamma=0.5)
    props = [V1 + 1e-3 * np.random.default_rng(k).standard_normal(V1.shape) for k in range(5)]
    calls = []

    def propose(x, pp):
        calls.append(0)
        return props[len(calls) - 1][None]

    res = simulate(f, propose, x1[None], V1[None], None, len(props), naive=False)["wrapped"]
    x, Vc, last, acc = x1, V1, None, []
    for Vp in props:  # the bound by hand: J_{t-1} - gamma l_{t-1}
        st_ = f.select(x, Vc, Vp, None, memory=None if last is None else [last.cost - 0.5 * last.stage_cost])
        acc.append(bool(st_.accepted))
        assert st_.memory.shape == (1,) and st_.memory[0] == st_.cost - 0.5 * st_.stage_cost
        x, Vc, last = s.step(x, st_.u), st_.V_next, st_
    assert res.flags["accepted"][0].tolist() == acc
    np.testing.assert_allclose(res.X[0, -1], x, rtol=1e-12, atol=1e-12)
    x, Vc, acc_leq = x1, V1, []  # without the bound (leq at every step) the decisions differ on these proposals
    for Vp in props:
        st_ = f.select(x, Vc, Vp, None)
        acc_leq.append(bool(st_.accepted))
        x, Vc = s.step(x, st_.u), st_.V_next
    assert acc_leq != acc
