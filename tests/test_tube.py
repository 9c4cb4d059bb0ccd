"""The robust OCP's one home, :class:`seqampc.design.tube.TubeProblem`: its data equal the design's, a change in
it (extra margins) reaches the expert's constraints, the NumPy check and the compiled filter alike, and its
formulas give the same numbers on every algebra."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from seqampc import systems
from seqampc.design.tube import CasadiAlgebra, ProblemConfig, TubeProblem
from seqampc.errors import SeqampcError


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle"])
def test_default_problem_is_the_designs(name, get_design):
    s, d = systems.make(name), get_design(name)
    tp = TubeProblem.default(s, d)
    assert TubeProblem.default(s, d) is tp and tp.is_default and tp.N == s.N
    for k in range(s.N):
        assert np.array_equal(tp.stage_tightening[k], d.tightening(k))  # bit for bit: no margin added
    assert np.array_equal(tp.terminal_tightening, d.terminal_tightening)
    assert tp.terminal_level == d.terminal_level
    tm = TubeProblem(s, d, ProblemConfig(stage_margin=0.01, terminal_eta=0.5))
    m = 0.01 * s.constraint_scales()  # the margin is relative to each row's scale
    assert not tm.is_default and tm.config == ProblemConfig(stage_margin=0.01, terminal_eta=0.5)
    np.testing.assert_allclose(tm.stage_tightening, tp.stage_tightening + m, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tm.terminal_tightening, tp.terminal_tightening + m, rtol=0, atol=1e-15)
    assert tm.terminal_level == pytest.approx(0.5 * d.terminal_level, rel=1e-15)
    lo0, hi0 = tp.input_bounds()
    lo, hi = tm.input_bounds()
    assert np.all(hi <= hi0) and np.all(lo >= lo0) and np.any(hi < hi0)  # the margin tightens the input box too


@pytest.mark.parametrize("bad", [dict(stage_margin=-0.1), dict(stage_margin=float("nan")), dict(stage_margin=[0.1]),
                                 dict(stage_margin=1.0), dict(terminal_eta=1.0), dict(terminal_eta=-0.5)])
def test_bad_margins_are_refused_in_one_line(bad):
    with pytest.raises(SeqampcError) as e:
        ProblemConfig(**bad)
    assert "\n" not in str(e.value) and next(iter(bad)) in str(e.value)


def test_a_margin_reaches_the_expert_the_check_and_the_filter(get_design):
    """Extra margins on the steering, acceleration and obstacle rows: the expert's solution of the default
    problem (active on those rows) fails the NumPy check and the compiled filter of the margined problem, and
    the expert built on the margined problem keeps the margin and passes both."""
    from seqampc.deploy.filter import compile_filter
    from seqampc.expert import RobustNMPC
    from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions

    name = "kinematic_vehicle"
    s, d = systems.make(name), get_design(name)
    p = s.default_params()
    x0 = s.default_initial_state(p)
    rows = [0, 1, 2, 3, 10, 11]
    tp0, tp = TubeProblem.default(s, d), TubeProblem(s, d, ProblemConfig(stage_margin=0.05))
    m = 0.05 * s.constraint_scales()
    r0 = RobustNMPC(s, d).solve(x0, p)
    r = RobustNMPC(s, d, problem=tp).solve(x0, p)
    assert r0.feasible and r.feasible and r.cost > r0.cost
    # the expert's constraints moved: with the default tightening its solution keeps the margin on those rows
    g = s.constraints(r.X[:-1], r.U, np.broadcast_to(p, (s.N, s.n_p))) + tp0.stage_tightening
    assert (g + m).max() <= CONSTRAINT_TOL
    g0 = s.constraints(r0.X[:-1], r0.U, np.broadcast_to(p, (s.N, s.n_p))) + tp0.stage_tightening
    assert (g0 + m)[:, rows].max() > 0  # ... which the default solution does not
    # the NumPy check
    assert check_decisions(s, d, x0, r0.V, p).state_ok and check_decisions(s, d, x0, r.V, p, problem=tp).state_ok
    assert not check_decisions(s, d, x0, r0.V, p, problem=tp).state_ok
    # the compiled filter (same graph on the SX VM)
    f0, f = compile_filter(s, d, codegen=False), compile_filter(s, d, codegen=False, problem=tp)
    assert not f0.select(x0, r0.V, r0.V, p).state_fail
    assert f.select(x0, r0.V, r0.V, p).state_fail and not f.select(x0, r.V, r.V, p).state_fail
    with pytest.raises(SeqampcError, match="another system or design"):
        RobustNMPC(s, type(d).from_dict(d.to_dict()), problem=tp)  # an equal design, but not the problem's


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle"])
def test_formulas_agree_on_numpy_and_casadi(name, get_design):
    """The shift's appended decision, the terminal value and the braking rollout: one formula, evaluated on
    NumPy arrays and on CasADi vectors, gives the same numbers."""
    s, d = systems.make(name), get_design(name)
    tp = TubeProblem.default(s, d)
    x, p = ca.SX.sym("x", s.nx), ca.SX.sym("p", s.n_p)
    la = CasadiAlgebra(s)
    zM = tp.braking(la, x, p)[0][-1] if s.terminal == "stop" else x  # (no braking rollout for an ellipsoid)
    fn = ca.Function("f", [x, p], [tp.shift_input(la, x, p), tp.terminal_value(la, x, p), zM])
    rng = np.random.default_rng(0)
    pp = s.default_params() if s.n_p else np.zeros(0)
    xs = s.sample_initial_states(rng, 5, pp if s.n_p else None)
    for xi in xs:
        vN, vf, zM = (np.asarray(a).ravel() for a in fn(xi, pp))
        pb = pp if s.n_p else np.zeros(0)
        np.testing.assert_allclose(tp.shift_input(tp.numpy, xi, pb), vN, rtol=1e-12, atol=1e-12)
        assert tp.terminal_value(tp.numpy, xi, pb) == pytest.approx(vf[0], rel=1e-12)
        if s.terminal == "stop":
            np.testing.assert_allclose(tp.braking(tp.numpy, xi, pb)[0][-1], zM, rtol=1e-12, atol=1e-12)


def test_expert_and_wrapper_shift_alike(get_design):
    """The expert's warm-start shift and the wrapper's candidate shift append the same decision
    (:meth:`TubeProblem.shift_input`), and the expert's successor state is the nominal step under it."""
    from seqampc.expert import RobustNMPC
    from seqampc.safety import SafetyFilter

    s, d = systems.make("kinematic_vehicle"), get_design("kinematic_vehicle")
    p = s.default_params()
    mpc = RobustNMPC(s, d)
    r = mpc.solve(s.default_initial_state(p), p)
    X1, V1 = mpc.shift(r)
    X2, V2 = mpc.shift_prediction(r.X, r.V, p)
    assert np.array_equal(X1, X2) and np.array_equal(V1, V2)
    Vw = SafetyFilter(s, d).shift(r.X, r.V, p)
    np.testing.assert_allclose(V1, Vw, rtol=0, atol=1e-12)
    assert np.array_equal(V1[:-1], r.V[1:])
    np.testing.assert_allclose(X1[-1], s.step(r.X[-1], d.K_delta @ r.X[-1] + V1[-1], p), rtol=0, atol=1e-12)


def test_a_terminal_scale_reaches_the_expert_the_check_and_the_filter(get_design):
    """A smaller terminal level (quadcopter, ellipsoid): the expert's terminal row bound scales, and the default
    expert solution, whose terminal value lies above the scaled level, fails the terminal check of the NumPy
    check and of the filter built on the scaled problem."""
    import casadi as ca

    from seqampc.deploy.filter import compile_filter
    from seqampc.expert import RobustNMPC
    from seqampc.expert.feasibility import check_decisions

    s, d = systems.make("quadcopter"), get_design("quadcopter")
    mpc0 = RobustNMPC(s, d)
    r0 = mpc0.solve(s.default_initial_state())
    assert r0.feasible
    tp0 = TubeProblem.default(s, d)
    vf = float(tp0.terminal_value(tp0.numpy, r0.X[-1], np.zeros(0)))
    scale = 0.5 * vf / d.terminal_level
    assert 0 < scale < 0.5
    tp = TubeProblem(s, d, ProblemConfig(terminal_eta=1 - scale))
    ub = [np.asarray(ca.Function("ub", [m._x0], [m._opti.ubg])(np.zeros(s.nx))).ravel()
          for m in (mpc0, RobustNMPC(s, d, problem=tp))]
    (rows,) = np.nonzero(ub[0] != ub[1])
    assert rows.size == 1 and ub[1][rows[0]] == pytest.approx(scale * d.terminal_level * (1 - 1e-6) - 1e-5, rel=1e-12)
    assert check_decisions(s, d, r0.x0, r0.V).terminal_ok
    assert not check_decisions(s, d, r0.x0, r0.V, problem=tp).terminal_ok
    f0, f = compile_filter(s, d, codegen=False), compile_filter(s, d, codegen=False, problem=tp)
    assert not f0.select(r0.x0, r0.V, r0.V).terminal_fail and f.select(r0.x0, r0.V, r0.V).terminal_fail
