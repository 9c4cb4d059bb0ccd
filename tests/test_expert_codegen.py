"""The expert's compiled NLP functions (cache keyed by source, per problem; SX VM without a compiler), the
Gauss-Newton Hessian and the status contract."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from seqampc import systems
from seqampc.errors import SeqampcError
from seqampc.expert import ExpertConfig, RobustNMPC
from seqampc.expert.codegen import building, codegen_enabled, jit_options_in
from seqampc.deploy.filter import find_compiler

needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")


def _objects(directory):
    return sorted(p.name for p in (directory / "objects").glob("*.o"))


def _jitted(c: float, directory):
    x = ca.SX.sym("x", 2)
    opts = jit_options_in(directory, find_compiler())
    with building(opts):
        return ca.Function("f", [x], [ca.sin(x) * c + x[0] * x[1]], opts)


@needs_cc
def test_compiled_objects_are_reused_for_the_same_source_and_rebuilt_when_it_changes(tmp_path):
    cwd = Path.cwd()
    f1 = _jitted(2.0, tmp_path)
    objs = _objects(tmp_path)
    assert len(objs) == 1
    mtime = (tmp_path / "objects" / objs[0]).stat().st_mtime_ns
    f2 = _jitted(2.0, tmp_path)  # same source: loaded from the cache, not compiled again
    assert _objects(tmp_path) == objs
    assert (tmp_path / "objects" / objs[0]).stat().st_mtime_ns == mtime
    f3 = _jitted(3.0, tmp_path)  # another constant is another source: a new object
    assert len(_objects(tmp_path)) == 2
    x = np.array([0.3, -1.2])
    want = np.sin(x) * 2.0 + x[0] * x[1]
    np.testing.assert_allclose(np.asarray(f1(x)).ravel(), want, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(f2(x)).ravel(), want, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(f3(x)).ravel(), np.sin(x) * 3.0 + x[0] * x[1], rtol=1e-15)
    assert not list(tmp_path.glob("tmp/*"))  # the temporary build directories are removed
    assert Path.cwd() == cwd and not list(cwd.glob("seqampc_expert*"))


def test_expert_runs_on_the_sx_vm_without_a_compiler(get_design, monkeypatch, tmp_path):
    s = systems.make("kinematic_vehicle")
    d = get_design("kinematic_vehicle")
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # hides gcc and cc
    monkeypatch.setenv("SEQAMPC_CACHE", str(tmp_path / "cache"))
    assert codegen_enabled(True) is None
    mpc = RobustNMPC(s, d, codegen=True)
    assert mpc.compiler is None
    x0 = np.zeros(s.nx)
    x0[:4] = s.start
    r = mpc.solve(x0, s.default_params())
    assert r.feasible and r.status in ("success", "acceptable")
    assert not (tmp_path / "cache" / "expert").exists()


@needs_cc
@pytest.mark.slow
def test_compiled_expert_same_optimum_and_objects_never_shared_across_configs(get_design, monkeypatch, tmp_path):
    s = systems.make("kinematic_vehicle")
    d = get_design("kinematic_vehicle")
    monkeypatch.setenv("SEQAMPC_CACHE", str(tmp_path))
    vm = RobustNMPC(s, d, codegen=False)
    cc = RobustNMPC(s, d, codegen=True)
    assert cc.compiler is not None
    (problem,) = (tmp_path / "expert").iterdir()
    objs = _objects(problem)
    assert len(objs) >= 1
    p = s.default_params()
    rng = np.random.default_rng(3)
    for _ in range(3):
        x0 = np.zeros(s.nx)
        x0[:4] = s.start + 0.5 * rng.uniform(-1, 1, 4) * np.array(s.start_window)
        x0[3] = max(x0[3], 0.0)
        a, b = vm.solve(x0, p), cc.solve(x0, p)
        assert a.feasible == b.feasible
        if a.feasible:
            assert b.cost == pytest.approx(a.cost, rel=1e-9)
            np.testing.assert_allclose(b.U, a.U, atol=1e-7)
    RobustNMPC(s, d, codegen=True)  # same problem: the cached objects, nothing new
    assert _objects(problem) == objs
    # another config: its own directory, compiled there (never loaded from another config's directory)
    RobustNMPC(s, d, ExpertConfig(backoff=2e-5), codegen=True)
    dirs = sorted((tmp_path / "expert").iterdir())
    assert len(dirs) == 2
    other = next(x for x in dirs if x != problem)
    assert _objects(other)
    assert not list(tmp_path.glob("expert/*/tmp/*"))  # temporary build directories are removed


def test_gauss_newton_hessian_reaches_the_exact_hessian_optimum(get_design):
    s = systems.make("kinematic_vehicle")
    d = get_design("kinematic_vehicle")
    exact = RobustNMPC(s, d, ExpertConfig(backend="ipopt", hessian="exact"))
    gn = RobustNMPC(s, d, ExpertConfig(backend="ipopt", hessian="gauss_newton"))
    assert gn.config.hessian == "gauss_newton" and exact.config.hessian == "exact"
    x0 = np.zeros(s.nx)
    x0[:4] = s.start
    a, b = exact.solve(x0, s.default_params()), gn.solve(x0, s.default_params())
    assert a.feasible and b.feasible
    assert b.cost == pytest.approx(a.cost, rel=1e-7)
    np.testing.assert_allclose(b.U, a.U, atol=1e-5)
    with pytest.raises(SeqampcError, match="needs backend 'ipopt'"):
        RobustNMPC(s, d, ExpertConfig(backend="fatrop", hessian="gauss_newton"))
    with pytest.raises(SeqampcError, match="unknown expert hessian"):
        ExpertConfig(hessian="bfgs")


def test_tolerance_none_takes_the_systems_solver_hints_tol(get_design):
    assert ExpertConfig().tol is None
    kin = systems.make("kinematic_vehicle")
    dyn = systems.make("dynamic_vehicle")
    assert RobustNMPC(kin, get_design("kinematic_vehicle"), ExpertConfig(backend="ipopt")).config.tol == 1e-8
    assert dyn.solver_hints.tol == 1e-6
    assert RobustNMPC(kin, get_design("kinematic_vehicle"), ExpertConfig(tol=1e-7)).config.tol == 1e-7
    for bad in (0.0, 1.0, -1e-6):
        with pytest.raises(SeqampcError, match="expert tol must be in"):
            ExpertConfig(tol=bad)


def test_ipopt_mumps_settings_change_neither_iterates_nor_optimum(get_design):
    """nmpc.IPOPT_MUMPS (no KKT scaling, AMD ordering) against IPOPT's default MUMPS settings: pure linear
    algebra, so the same iteration count and the same optimum on feasible and infeasible states."""
    from unittest import mock

    from seqampc.expert import nmpc

    s = systems.make("kinematic_vehicle")
    d = get_design("kinematic_vehicle")
    cfg = ExpertConfig(backend="ipopt")
    new = RobustNMPC(s, d, cfg)
    with mock.patch.dict(nmpc.IPOPT_MUMPS, {"mumps_scaling": 77, "mumps_permuting_scaling": 7,
                                            "mumps_pivot_order": 7}):
        default = RobustNMPC(s, d, cfg)
    assert nmpc.IPOPT_MUMPS["mumps_scaling"] == 0
    rng = np.random.default_rng(3)
    P = s.sample_scenarios(rng, 6)
    feasible = 0
    for p in P:
        x0 = s.sample_initial_states(rng, 1, p)[0]
        a, b = default.solve(x0, p), new.solve(x0, p)
        assert (a.status, a.iterations, a.feasible) == (b.status, b.iterations, b.feasible)
        if a.feasible:
            feasible += 1
            assert b.cost == pytest.approx(a.cost, rel=1e-9)
            np.testing.assert_allclose(b.U, a.U, atol=1e-7)
    assert feasible >= 3


def test_status_contract(get_design):
    """Malformed calls raise; every well-formed call is a status; fatrop never says "infeasible"."""
    s = systems.make("quadcopter")
    d = get_design("quadcopter")
    fat = RobustNMPC(s, d, ExpertConfig(backend="fatrop"))
    ipo = RobustNMPC(s, d, ExpertConfig(backend="ipopt"))
    bad = np.zeros(s.nx)
    bad[6] = 0.5  # tilt beyond its 20 deg bound: no admissible sequence
    rf, ri = fat.solve(bad), ipo.solve(bad)
    assert not rf.feasible and rf.status in ("max_iter", "failed")
    assert not ri.feasible and ri.status == "infeasible"
    assert rf.iterations <= fat.config.max_iter and ri.iterations <= ipo.config.max_iter
    x0 = np.zeros(s.nx)
    x0[:3] = [-0.4, 0.3, -0.3]
    capped = RobustNMPC(s, d, ExpertConfig(backend="fatrop", max_iter=4, accept_max_iter=False)).solve(x0)
    assert capped.status == "max_iter" and capped.iterations in (4, 5) and not capped.feasible  # fatrop counts 0..4
    nan = x0.copy()
    nan[2] = np.nan
    assert fat.solve(nan).status == "invalid_input"
    with pytest.raises(SeqampcError, match="x0 must have 10 entries"):
        fat.solve(np.zeros(9))


@needs_cc
@pytest.mark.slow  # compiles the lifted problem's functions (~20-40 s)
def test_dynamic_vehicle_compiled_step_reaches_the_landed_optimum(get_design, monkeypatch, tmp_path):
    """Too large to compile whole: the default expert lifts the compiled RK4 step out of the problem (Gauss-Newton
    Hessian, state and arena bounds as variable bounds) and reaches the landed optimum; the SX VM's Opti
    formulation and the lifted one agree."""
    s = systems.make("dynamic_vehicle")
    d = get_design("dynamic_vehicle")
    monkeypatch.setenv("SEQAMPC_CACHE", str(tmp_path))
    new = RobustNMPC(s, d, codegen=True)
    assert new.config.hessian == "gauss_newton" and new.config.backend == "ipopt"
    assert new.compiler is not None and "lifted step" in new.codegen_skipped
    assert len(list(tmp_path.glob("expert/dynamic_vehicle-*-step/step-*.so"))) == 1
    assert len(list(tmp_path.glob("expert/dynamic_vehicle-*-*-*/nlp-*.so"))) == 1
    solver, lbg, ubg, lbx, ubx = new._lifted
    assert np.isfinite(lbx).sum() == np.isfinite(ubx).sum() == 4 * (s.N + 1)  # v, delta, p_x, p_y of x_0..x_N
    vm = RobustNMPC(s, d, codegen=False)  # the Opti formulation, same Gauss-Newton Hessian
    landed = RobustNMPC(s, d, ExpertConfig(max_iter=300, hessian="exact", tol=1e-8), codegen=False)
    x0 = np.zeros(s.nx)
    x0[:4] = s.start
    a, b = landed.solve(x0, s.default_params()), new.solve(x0, s.default_params())
    assert a.feasible and b.feasible
    assert b.cost == pytest.approx(a.cost, rel=1e-7)
    np.testing.assert_allclose(b.U, a.U, atol=1e-5)
    c = vm.solve(x0, s.default_params())
    assert c.feasible and b.cost == pytest.approx(c.cost, rel=1e-9) and abs(b.iterations - c.iterations) <= 1
    rng = np.random.default_rng(3)
    p = s.sample_scenarios(rng, 1)[0]
    far = s.sample_initial_states(rng, 1, p)[0]
    r1, r2 = new.solve(far, p), vm.solve(far, p)
    assert r1.feasible == r2.feasible
    if r1.feasible:
        assert r1.cost == pytest.approx(r2.cost, rel=1e-7)
    assert new.solve(np.full(s.nx, np.nan), s.default_params()).status == "invalid_input"


def test_simple_bounds_turn_one_variable_rows_into_variable_bounds():
    """Rows ``lbg <= a z_j + c <= ubg`` become bounds on ``z_j`` (intersected per variable); equalities, nonlinear
    rows, rows of several variables and rows that depend on parameters stay constraints."""
    import casadi as ca

    z, p = ca.SX.sym("z", 3), ca.SX.sym("p")
    g = ca.vertcat(2 * z[0] - 1, -z[1], z[0] * z[1], z[2] - p, z[0], z[0] + z[1], 4 - z[1])
    lbg = np.array([-np.inf, -np.inf, -np.inf, -np.inf, 0.0, -np.inf, -np.inf])
    ubg = np.array([0.0, 3.0, 1.0, 0.0, 0.0, 2.0, 0.0])
    keep, lbx, ubx = RobustNMPC._simple_bounds(z, g, lbg, ubg, p)
    assert keep.tolist() == [False, False, True, True, True, True, False]
    np.testing.assert_allclose(lbx, [-np.inf, 4.0, -np.inf])  # -z1 <= 3 and 4 - z1 <= 0: z1 >= max(-3, 4)
    np.testing.assert_allclose(ubx, [0.5, np.inf, np.inf])
