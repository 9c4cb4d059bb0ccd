"""Tests of the dynamic single-track vehicle: CommonRoad cross-check, low speed, discretisation, back-ends."""

from __future__ import annotations

import numpy as np
import pytest

from seqampc.errors import SeqampcError
from seqampc.systems import DynamicVehicle, make


@pytest.fixture(scope="module")
def sys_():
    return make("dynamic_vehicle")


def _sample(s, rng, n, r_max=0.6, beta_max=0.25):
    """Random states/inputs in the operating region (r within +-0.6 rad/s covers the largest kinematic yaw rate
    0.51 rad/s at v_max, delta_max; beta within +-0.25 rad covers the largest kinematic slip angle 0.22 rad)."""
    x0, x1, y0, y1 = s.arena
    X = np.column_stack([
        rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(-np.pi, np.pi, n),
        rng.uniform(s.v_min, s.v_max, n), rng.uniform(-r_max, r_max, n), rng.uniform(-beta_max, beta_max, n),
        rng.uniform(s.a_min, s.a_max, n), rng.uniform(-s.delta_max, s.delta_max, n),
    ])
    U = np.column_stack([rng.uniform(-s.delta_dot_max, s.delta_dot_max, n), rng.uniform(s.a_min, s.a_max, n)])
    return X, U


# ----------------------------------------------------------------------------------------------------------
# CommonRoad cross-check
# ----------------------------------------------------------------------------------------------------------
def test_matches_commonroad_st(sys_):
    pytest.importorskip("vehiclemodels")
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
    from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

    s = sys_
    p = parameters_vehicle2()
    # paper geometry and our (rounded) parameter values; CommonRoad's ST code reads these attributes
    p.a, p.b = s.l_f, s.l_r
    p.m, p.I_z, p.h_s = s.m, s.I_z, s.h_cg
    assert s.C_Sf == s.C_Sr
    p.tire.p_dy1 = s.mu
    p.tire.p_ky1 = -s.C_Sf * s.mu  # CommonRoad: C_S = -p_ky1 / p_dy1
    pp = s.default_params()
    # (v, r, beta, delta, a_long, delta_dot, psi): v >= 2.5 m/s > v_blend[1] (w = 1); |delta_dot| < 0.4 rad/s,
    # |a_long| < 11.5 m/s^2 and |delta| < 1.066 rad stay inside CommonRoad's own input clipping.
    points = [
        (2.5, 0.3, 0.05, 0.2, 1.5, 0.1, 0.3),
        (3.0, -0.4, -0.1, -0.3, -4.0, -0.3, -1.2),
        (5.0, 0.1, 0.02, 0.05, 2.5, 0.35, 2.0),
        (10.0, 0.5, -0.03, 0.1, -6.0, -0.2, -2.9),
        (20.0, -0.2, 0.01, -0.02, 0.5, 0.0, 0.7),
    ]
    assert min(pt[0] for pt in points) > s.v_blend[1]
    for v, r, beta, delta, a_long, delta_dot, psi in points:
        x_cr = [0.7, -1.3, delta, v, psi, r, beta]
        f_cr = np.array(vehicle_dynamics_st(x_cr, [delta_dot, a_long], p), dtype=float)
        x = np.array([0.7, -1.3, psi, v, r, beta, a_long, delta])
        f = s.rhs(x, [delta_dot, a_long + 0.37], pp)  # commanded a only enters vdot'
        # ours [p_x, p_y, psi, v, r, beta, vdot, delta] vs CommonRoad [x, y, delta, v, psi, psidot, beta]
        ours = np.array([f[0], f[1], f[2], f[3], f[4], f[5], f[7]])
        theirs = np.array([f_cr[0], f_cr[1], f_cr[4], f_cr[3], f_cr[5], f_cr[6], f_cr[2]])
        np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-12)
        assert f[6] == pytest.approx(0.37 / s.tau_a, rel=1e-12)


# ----------------------------------------------------------------------------------------------------------
# low speed
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("v", [0.0, 0.01, 0.5, 1.0, 1.5, 2.0, 3.0])
def test_low_speed_finite_and_stable(sys_, v):
    s = sys_
    rng = np.random.default_rng(int(v * 100))
    X, U = _sample(s, rng, 200)
    X[:, 3] = v
    X[:, 6] = 0.0
    p = s.default_params()
    assert np.all(np.isfinite(s.rhs(X, U, p)))
    # hold the steering (delta_dot = 0) and the speed (a = vdot = 0): r and beta must settle, not blow up
    U[:] = 0.0
    x = X
    for _ in range(100):
        x = s.step(x, U, p)
    assert np.all(np.isfinite(x))
    assert np.all(np.abs(x[:, 4]) < 1.0) and np.all(np.abs(x[:, 5]) < 0.5)
    np.testing.assert_array_equal(x[:, 3], v)
    # settled: one more step changes r and beta by (almost) nothing
    x2 = s.step(x, U, p)
    assert np.abs(x2[:, 4:6] - x[:, 4:6]).max() < 1e-6


def test_standstill_position_fixed(sys_):
    s = sys_
    p = s.default_params()
    x0 = np.array([1.0, 2.0, 0.4, 0.0, 0.3, -0.1, 0.0, 0.2])
    u = s.hold_input(x0, p)
    np.testing.assert_array_equal(u, [0.0, 0.0])
    x = x0
    for _ in range(500):
        x = s.step(x, u, p)
    assert x[0] == x0[0] and x[1] == x0[1] and x[3] == 0.0 and x[6] == 0.0 and x[7] == x0[7]
    # beta relaxes to the kinematic value, r to 0
    beta_kin = np.arctan(np.tan(x0[7]) * s.l_r / (s.l_f + s.l_r))
    assert abs(x[5] - beta_kin) < 1e-9 and abs(x[4]) < 1e-9
    np.testing.assert_allclose(s.terminal_equalities(x, p), 0.0)


# ----------------------------------------------------------------------------------------------------------
# discretisation error against a tight ODE solution
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", [None, "paper"])
def test_discretisation_error(preset):
    from scipy.integrate import solve_ivp

    s = make("dynamic_vehicle", preset=preset)
    p = s.default_params()
    rng = np.random.default_rng(1)
    X, U = _sample(s, rng, 50)
    exact = np.array([
        solve_ivp(lambda t, y, u=U[i]: s.rhs(y, u, p), (0.0, s.Ts), X[i], method="DOP853",
                  rtol=1e-11, atol=1e-12).y[:, -1]
        for i in range(len(X))
    ])
    err = np.abs(s.step(X, U, p) - exact).max()
    print(f"\n{preset or 'default'}: Ts={s.Ts} substeps={s.substeps} max one-step error {err:.2e}")
    assert err < 1e-4


# ----------------------------------------------------------------------------------------------------------
# back-end agreement
# ----------------------------------------------------------------------------------------------------------
def test_numpy_casadi_torch_agree(sys_):
    torch = pytest.importorskip("torch")
    s = sys_
    rng = np.random.default_rng(3)
    X, U = _sample(s, rng, 40, r_max=1.0, beta_max=0.3)
    X[:5, 3] = [0.0, 0.5, 1.0, 1.5, 2.0]  # include the blend region and its ends
    P = np.tile(s.default_params(), (len(X), 1))
    P[:, :2] += rng.uniform(-1, 1, (len(X), 2))
    step_np = s.step(X, U, P)
    g_np = s.constraints(X, U, P)
    step_ca = np.array([np.array(s.casadi.step(X[i], U[i], P[i])).ravel() for i in range(len(X))])
    g_ca = np.array([np.array(s.casadi.g(X[i], U[i], P[i])).ravel() for i in range(len(X))])
    Xt, Ut, Pt = (torch.tensor(a, dtype=torch.float64) for a in (X, U, P))
    step_t = s.step_torch(Xt, Ut, Pt).numpy()
    g_t = s.constraints_torch(Xt, Ut, Pt).numpy()
    assert g_np.shape == (len(X), s.n_g) == g_ca.shape == g_t.shape
    np.testing.assert_allclose(step_ca, step_np, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(step_t, step_np, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g_ca, g_np, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g_t, g_np, rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------------------------------------
# structure and validation
# ----------------------------------------------------------------------------------------------------------
def test_structure(sys_):
    s = sys_
    assert (s.nx, s.nu, s.n_p) == (8, 2, 2 * s.n_obs + 2)
    assert len(s.constraint_labels) == s.n_g == 8 + 4 + s.n_obs
    p = s.default_params()
    xr, ur = s.reference(p)
    np.testing.assert_array_equal(xr, [3.0, 2.0, 0.0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(ur, [0.0, 0.0])
    np.testing.assert_array_equal(np.diag(s.Q), [10, 10, 0.5, 0.5, 0.2, 5, 1, 5])
    np.testing.assert_array_equal(np.diag(s.R), [2, 4])
    assert s.stage_cost(xr, ur, p) == 0.0
    # g <= 0 at the reference (target inside arena, away from the default obstacles)
    assert np.all(s.constraints(xr, ur, p) <= 0)
    assert s.config_hash() != make("dynamic_vehicle", tau_a=0.2).config_hash()


@pytest.mark.parametrize("bad", [{"v_blend": (2.0, 1.0)}, {"tau_a": 0.0}, {"tau_kin": -1.0}, {"m": 0.0},
                                 {"q_diag": (1.0,) * 4}, {"delta_dot_max": 0.0}, {"h_cg": 5.0}])
def test_validation(bad):
    with pytest.raises(SeqampcError):
        DynamicVehicle(**bad)
