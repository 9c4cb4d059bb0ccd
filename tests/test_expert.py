"""The robust NMPC expert: independent feasibility, backend agreement, failure statuses, bad inputs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from seqampc import systems
from seqampc.errors import SeqampcError
from seqampc.expert import ExpertConfig, RobustNMPC, check_sequences
from seqampc.expert.feasibility import CONSTRAINT_TOL, sequence_cost

NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")


def start_state(s, rng=None, spread=0.0):
    if s.name == "quadcopter":
        x0 = np.zeros(s.nx)
        x0[:3] = [-0.4, 0.3, -0.3]
        if rng is not None:
            lo, hi, _, _ = s.operating_box()
            x0 = x0 + spread * rng.uniform(lo, hi)
        return x0, None
    x0 = np.zeros(s.nx)
    x0[:4] = s.start
    if rng is not None:
        w = np.array(s.start_window)
        x0[:4] += spread * rng.uniform(-w, w)
        x0[3] = max(x0[3], 0.0)
    return x0, s.default_params()


_SOLVERS: dict = {}


def solver(name, backend, get_design):
    key = (name, backend)
    if key not in _SOLVERS:
        s = systems.make(name)
        _SOLVERS[key] = RobustNMPC(s, get_design(name), ExpertConfig(backend=backend))
    return _SOLVERS[key]


def independent_checks(mpc, r):
    """Everything the expert promises about a feasible result, recomputed here with NumPy only."""
    s, d = mpc.system, mpc.design
    p = r.p if s.n_p else None
    # dynamics: X[k+1] = f(X[k], U[k], p) with U = K_delta X + V
    np.testing.assert_allclose(r.U, r.X[:-1] @ d.K_delta.T + r.V, atol=1e-12)
    for k in range(s.N):
        np.testing.assert_allclose(r.X[k + 1], s.step(r.X[k], r.U[k], p), atol=1e-9)
    np.testing.assert_allclose(r.X[0], r.x0, atol=1e-12)
    # tightened constraints at every stage
    for k in range(s.N):
        g = s.constraints(r.X[k], r.U[k], p) + d.tightening(k)
        assert g.max() <= CONSTRAINT_TOL, (k, g.max())
    # terminal set
    xr, _ = s.reference(p)
    e = r.X[-1] - xr
    if s.terminal == "ellipsoid":
        assert e @ d.P @ e <= d.terminal_level * (1 + 1e-9)
    else:
        # braking rollout of the terminal controller: constraints hold all the way and it ends at rest
        z = r.X[-1]
        for _ in range(s.terminal_brake_steps):
            uz = s.hold_input(z, p)
            assert (s.constraints(z, uz, p) + d.terminal_tightening).max() <= CONSTRAINT_TOL
            z = s.step(z, uz, p)
        assert np.abs(s.terminal_equalities(z, p)).max() <= CONSTRAINT_TOL
        gN = s.constraints(z, s.hold_input(z, p), p) + d.terminal_tightening
        assert gN.max() <= CONSTRAINT_TOL
    # cost recomputed from its definition
    stage = sum(float(s.stage_cost(r.X[k], r.U[k], p)) for k in range(s.N))
    assert r.cost == pytest.approx(stage + float(e @ d.P @ e), rel=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_default_backend_solutions_pass_independent_check(name, get_design):
    mpc = solver(name, "fatrop", get_design)
    rng = np.random.default_rng(0)
    for i in range(3 if name == "dynamic_vehicle" else 6):
        x0, p = start_state(mpc.system, rng if i else None, spread=0.1 if name == "quadcopter" else 1.0)
        r = mpc.solve(x0, p)
        assert r.feasible, (r.status, r.raw_status, r.max_violation, r.terminal_violation)
        assert r.status in ("success", "acceptable")
        assert r.iterations > 0 and r.solve_time > 0
        independent_checks(mpc, r)


@pytest.mark.parametrize("name", NAMES)
def test_fatrop_and_ipopt_reach_the_same_optimum(name, get_design):
    x0, p = start_state(systems.make(name))
    a = solver(name, "fatrop", get_design).solve(x0, p)
    b = solver(name, "ipopt", get_design).solve(x0, p)
    assert a.feasible and b.feasible
    assert a.cost == pytest.approx(b.cost, rel=1e-5)
    np.testing.assert_allclose(a.U, b.U, atol=1e-3)


def test_quadcopter_closed_loop_cost_decreases(get_design):
    """Nominal closed loop: V*(x_{t+1}) <= V*(x_t) - l(x_t, u_t) (terminal ingredients make V* a Lyapunov function)."""
    mpc = solver("quadcopter", "fatrop", get_design)
    s = mpc.system
    x0, _ = start_state(s)
    res = mpc.closed_loop(x0, None, steps=8)
    assert all(r.feasible for r in res)
    for a, b in itertools.pairwise(res):
        ell = float(s.stage_cost(a.X[0], a.U[0]))
        assert b.cost <= a.cost - ell + 1e-4 * max(1.0, a.cost)


def test_kinematic_closed_loop_stays_feasible_and_approaches_target(get_design):
    mpc = solver("kinematic_vehicle", "fatrop", get_design)
    s = mpc.system
    x0, p = start_state(s)
    res = mpc.closed_loop(x0, p, steps=25)
    assert all(r.feasible for r in res)
    xr, _ = s.reference(p)
    d0 = np.linalg.norm(x0[:2] - xr[:2])
    d1 = np.linalg.norm(res[-1].X[1][:2] - xr[:2])
    assert d1 < d0 - 0.3
    assert s.obstacle_distance(np.array([r.X[0] for r in res]), p).min() > 0


def test_warm_start_gives_same_optimum_in_fewer_iterations(get_design):
    mpc = solver("kinematic_vehicle", "fatrop", get_design)
    x0, p = start_state(mpc.system)
    r0 = mpc.solve(x0, p)
    cold = mpc.solve(r0.X[1], p)
    warm = mpc.solve(r0.X[1], p, warm_start=mpc.shift(r0))
    assert warm.feasible and cold.feasible
    assert warm.cost == pytest.approx(cold.cost, rel=1e-5)
    assert warm.iterations <= cold.iterations


@pytest.mark.parametrize("backend", ["fatrop", "ipopt"])
def test_infeasible_start_is_a_status_not_an_exception(backend, get_design):
    mpc = solver("quadcopter", backend, get_design)
    x0 = np.zeros(10)
    x0[6] = 0.5  # phi1 beyond its 20 deg bound: no admissible sequence exists
    r = mpc.solve(x0)
    assert not r.feasible
    assert r.status in ("infeasible", "failed", "max_iter")
    assert isinstance(r.raw_status, str)


def test_non_finite_and_malformed_inputs(get_design):
    mpc = solver("kinematic_vehicle", "fatrop", get_design)
    s = mpc.system
    x0, p = start_state(s)
    r = mpc.solve(np.full(s.nx, np.nan), p)
    assert r.status == "invalid_input" and not r.feasible
    with pytest.raises(SeqampcError, match="x0 must have 4 entries"):
        mpc.solve(np.zeros(3), p)
    with pytest.raises(SeqampcError, match="needs scenario parameters"):
        mpc.solve(x0, None)
    with pytest.raises(SeqampcError, match="backend"):
        ExpertConfig(backend="acados")


def test_design_of_another_config_is_refused(get_design):
    other = systems.make("kinematic_vehicle", v_max=2.5)
    with pytest.raises(SeqampcError, match=r"for another system config \(kinematic_vehicle "):
        RobustNMPC(other, get_design("kinematic_vehicle"))


def test_check_sequences_rejects_perturbed_nan_and_batched(get_design):
    mpc = solver("kinematic_vehicle", "fatrop", get_design)
    s, d = mpc.system, mpc.design
    x0, p = start_state(s)
    r = mpc.solve(x0, p)
    good = check_sequences(s, d, x0, r.U, p)
    assert good.feasible and good.cost == pytest.approx(r.cost, rel=1e-12)
    bad = r.U.copy()
    bad[5, 1] = s.a_max + 1.0  # input bound violated
    nan = r.U.copy()
    nan[3, 0] = np.nan
    fast = r.U.copy()
    fast[:, 1] = s.a_max  # accelerates all horizon: no stop at the end
    batch = check_sequences(s, d, np.stack([x0] * 4), np.stack([r.U, bad, nan, fast]), np.stack([p] * 4))
    assert batch.feasible.tolist() == [True, False, False, False]
    assert not batch.state_ok[1] and not batch.state_ok[2]
    assert not batch.terminal_ok[3]
    assert np.isinf(batch.cost[2])
    assert sequence_cost(s, d, batch.X[:1], np.stack([r.U]), p[None])[0] == pytest.approx(r.cost)


def test_fallback_backend_is_used_when_the_first_fails(get_design):
    s = systems.make("quadcopter")
    mpc = RobustNMPC(s, get_design("quadcopter"), ExpertConfig(backend="fatrop", fallback="ipopt", max_iter=3))
    x0, _ = start_state(s)
    r = mpc.solve(x0)  # 3 iterations are too few for either back-end: both statuses are reported
    assert not r.feasible
    assert r.info["backend"] == "ipopt" and r.info["fallback_from"]["backend"] == "fatrop"
    with pytest.raises(SeqampcError, match="fallback"):
        ExpertConfig(fallback="acados")
