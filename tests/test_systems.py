"""Tests of the benchmark systems: the three back-ends agree, Jacobians, discretisation, errors, identity."""

from __future__ import annotations

import json
import pickle

import casadi as ca
import numpy as np
import pytest
import torch

from seqampc import systems
from seqampc.errors import SeqampcError

NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")


@pytest.fixture(scope="module", params=NAMES)
def sys_(request):
    return systems.make(request.param)


def _sample(s, rng, n):
    """``n`` random ``(x, u, p)`` in the operating box; ``p`` is the default scenario, slightly perturbed."""
    xlo, xhi, ulo, uhi = s.operating_box()
    x = rng.uniform(xlo, xhi, size=(n, s.nx))
    u = rng.uniform(ulo, uhi, size=(n, s.nu))
    p = np.repeat(s.default_params()[None], n, axis=0)
    if s.n_p:
        p = p + rng.uniform(-0.3, 0.3, size=p.shape)
    return x, u, p


def _np_p(s, p):
    return p if s.n_p else None


def _ca(f, *args):
    return np.asarray(f(*args), dtype=float).ravel()


# ----------------------------------------------------------------------------------------------------------
# NumPy vs CasADi vs PyTorch
# ----------------------------------------------------------------------------------------------------------
def test_backends_agree(sys_):
    s = sys_
    rng = np.random.default_rng(1)
    X, U, P = _sample(s, rng, 20)
    cm = s.casadi
    for x, u, p in zip(X, U, P):
        pn = _np_p(s, p)
        f_np, g_np, l_np = s.step(x, u, pn), s.constraints(x, u, pn), s.stage_cost(x, u, pn)
        f_ca, g_ca, l_ca = _ca(cm.step, x, u, p), _ca(cm.g, x, u, p), _ca(cm.cost, x, u, p)
        xt, ut = torch.tensor(x, dtype=torch.float64), torch.tensor(u, dtype=torch.float64)
        pt = torch.tensor(p, dtype=torch.float64) if s.n_p else None
        f_t = s.step_torch(xt, ut, pt).numpy()
        g_t = s.constraints_torch(xt, ut, pt).numpy()
        l_t = s.stage_cost_torch(xt, ut, pt).numpy()
        assert f_np.shape == (s.nx,) and g_np.shape == (s.n_g,) and l_np.shape == ()
        assert f_t.shape == (s.nx,) and g_t.shape == (s.n_g,)
        for a, b in ((f_np, f_ca), (f_np, f_t), (g_np, g_ca), (g_np, g_t)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(l_np, l_ca[0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(l_np, l_t, rtol=1e-9, atol=1e-9)


def test_torch_batched_matches_numpy(sys_):
    s = sys_
    rng = np.random.default_rng(2)
    X, U, P = _sample(s, rng, 20)
    t = lambda a: torch.tensor(a, dtype=torch.float64)
    pt = t(P) if s.n_p else None
    np.testing.assert_allclose(s.step_torch(t(X), t(U), pt).numpy(), s.step(X, U, _np_p(s, P)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s.stage_cost_torch(t(X), t(U), pt).numpy(), s.stage_cost(X, U, _np_p(s, P)),
                               rtol=1e-12, atol=1e-12)


def test_numpy_batched_equals_per_sample(sys_):
    s = sys_
    rng = np.random.default_rng(3)
    X, U, P = _sample(s, rng, 20)
    Xb, Ub, Pb = X.reshape(4, 5, s.nx), U.reshape(4, 5, s.nu), P.reshape(4, 5, s.n_p)
    pb = _np_p(s, Pb)
    F, G, L = s.step(Xb, Ub, pb), s.constraints(Xb, Ub, pb), s.stage_cost(Xb, Ub, pb)
    R = s.rhs(Xb, Ub, pb)
    assert F.shape == (4, 5, s.nx) and G.shape == (4, 5, s.n_g) and L.shape == (4, 5) and R.shape == F.shape
    for i in range(4):
        for j in range(5):
            args = (Xb[i, j], Ub[i, j], _np_p(s, Pb[i, j]))
            np.testing.assert_array_equal(F[i, j], s.step(*args))
            np.testing.assert_array_equal(G[i, j], s.constraints(*args))
            np.testing.assert_array_equal(L[i, j], s.stage_cost(*args))
            np.testing.assert_array_equal(R[i, j], s.rhs(*args))
    # a single scenario broadcasts against a batch of states
    if s.n_p:
        p0 = s.default_params()
        np.testing.assert_array_equal(s.step(Xb, Ub, p0), s.step(Xb, Ub, np.broadcast_to(p0, (4, 5, s.n_p))))


# ----------------------------------------------------------------------------------------------------------
# Jacobians and differentiability
# ----------------------------------------------------------------------------------------------------------
def _fd_jacobians(s, x, u, p):
    pn = _np_p(s, p)
    A = np.zeros((s.nx, s.nx))
    B = np.zeros((s.nx, s.nu))
    for i in range(s.nx):
        h = 1e-6 * max(1.0, abs(x[i]))
        e = np.zeros(s.nx)
        e[i] = h
        A[:, i] = (s.step(x + e, u, pn) - s.step(x - e, u, pn)) / (2 * h)
    for i in range(s.nu):
        h = 1e-6 * max(1.0, abs(u[i]))
        e = np.zeros(s.nu)
        e[i] = h
        B[:, i] = (s.step(x, u + e, pn) - s.step(x, u - e, pn)) / (2 * h)
    return A, B


def test_casadi_jacobians_match_finite_differences(sys_):
    s = sys_
    rng = np.random.default_rng(4)
    X, U, P = _sample(s, rng, 5)
    for x, u, p in zip(X, U, P):
        A = np.asarray(s.casadi.A(x, u, p), dtype=float)
        B = np.asarray(s.casadi.B(x, u, p), dtype=float)
        Afd, Bfd = _fd_jacobians(s, x, u, p)
        assert A.shape == (s.nx, s.nx) and B.shape == (s.nx, s.nu)
        np.testing.assert_allclose(A, Afd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(A).max()))
        np.testing.assert_allclose(B, Bfd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(B).max()))


def test_torch_rollout_gradient(sys_):
    """The PyTorch rollout cost is differentiable and its gradient equals CasADi's and finite differences."""
    s = sys_
    T = 5
    rng = np.random.default_rng(5)
    xlo, xhi, ulo, uhi = s.operating_box()
    x0 = 0.5 * (xlo + xhi) + 0.2 * (xhi - xlo) * rng.uniform(-1, 1, s.nx)
    p = s.default_params()
    _, ur = s.reference(p if s.n_p else None)
    U = np.clip(ur + 0.2 * (uhi - ulo) * rng.uniform(-1, 1, (T, s.nu)), ulo, uhi)

    # PyTorch
    x0t = torch.tensor(x0, dtype=torch.float64, requires_grad=True)
    Ut = torch.tensor(U, dtype=torch.float64, requires_grad=True)
    pt = torch.tensor(p, dtype=torch.float64) if s.n_p else None
    Xt = s.rollout_torch(x0t, Ut, pt)
    J = s.stage_cost_torch(Xt[:-1], Ut, pt).sum() + (Xt[-1] ** 2).sum()
    J.backward()
    gx_t, gU_t = x0t.grad.numpy(), Ut.grad.numpy()

    # NumPy value and CasADi gradient of the same cost
    def cost_np(x0_, U_):
        X = s.rollout(x0_, U_, _np_p(s, p))
        return float(s.stage_cost(X[:-1], U_, _np_p(s, p)).sum() + (X[-1] ** 2).sum())

    np.testing.assert_allclose(J.item(), cost_np(x0, U), rtol=1e-12)
    xs = ca.MX.sym("x0", s.nx)
    Us = ca.MX.sym("U", s.nu, T)
    xk, Jc = xs, 0
    for k in range(T):
        Jc = Jc + s.casadi.cost(xk, Us[:, k], p)
        xk = s.casadi.step(xk, Us[:, k], p)
    Jc = Jc + ca.sumsqr(xk)
    grad = ca.Function("grad", [xs, Us], [ca.gradient(Jc, xs), ca.gradient(Jc, Us)])
    gx_c, gU_c = grad(x0, U.T)
    gx_c, gU_c = np.asarray(gx_c).ravel(), np.asarray(gU_c).T
    scale = max(1.0, np.abs(gx_c).max(), np.abs(gU_c).max())
    np.testing.assert_allclose(gx_t, gx_c, rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(gU_t, gU_c, rtol=1e-9, atol=1e-9 * scale)

    # finite differences on the NumPy rollout (a few coordinates)
    h = 1e-6
    for i in range(min(3, s.nx)):
        e = np.zeros(s.nx)
        e[i] = h
        fd = (cost_np(x0 + e, U) - cost_np(x0 - e, U)) / (2 * h)
        assert abs(fd - gx_t[i]) <= 1e-5 * max(1.0, abs(fd))
    for k, j in ((0, 0), (T - 2, s.nu - 1)):
        E = np.zeros_like(U)
        E[k, j] = h
        fd = (cost_np(x0, U + E) - cost_np(x0, U - E)) / (2 * h)
        assert abs(fd - gU_t[k, j]) <= 1e-5 * max(1.0, abs(fd))


# ----------------------------------------------------------------------------------------------------------
# discretisation
# ----------------------------------------------------------------------------------------------------------
def test_quadcopter_discretisation_vs_solve_ivp():
    from scipy.integrate import solve_ivp

    s = systems.make("quadcopter")
    rng = np.random.default_rng(6)
    box = np.array(s.sample_box, dtype=float)
    lo, hi = box[:, 0].copy(), box[:, 1].copy()
    for i in (6, 8):
        lo[i], hi[i] = max(lo[i], -s.phi_max), min(hi[i], s.phi_max)
    _, _, ulo, uhi = s.operating_box()
    X = rng.uniform(lo, hi, size=(100, s.nx))
    U = rng.uniform(ulo, uhi, size=(100, s.nu))
    err = 0.0
    for x, u in zip(X, U):
        sol = solve_ivp(lambda t, y, u=u: s.rhs(y, u), (0.0, s.Ts), x, method="DOP853", rtol=1e-11, atol=1e-12)
        assert sol.success
        err = max(err, float(np.abs(s.step(x, u) - sol.y[:, -1]).max()))
    print(f"quadcopter one-step discretisation error (RK4, {s.substeps} substeps) vs solve_ivp: {err:.3e}")
    assert err < 1e-4


def test_kinematic_vehicle_is_the_papers_forward_euler():
    s = systems.make("kinematic_vehicle")
    rng = np.random.default_rng(7)
    X, U, P = _sample(s, rng, 50)
    Ts = s.Ts
    px, py, psi, v = X.T
    delta, a = U.T
    expected = np.column_stack([px + Ts * v * np.cos(psi), py + Ts * v * np.sin(psi), psi + Ts * delta, v + Ts * a])
    np.testing.assert_allclose(s.step(X, U, P), expected, rtol=0, atol=1e-14)
    # the paper preset (Ts = 0.01) too
    sp = systems.make("kinematic_vehicle", preset="paper")
    expected = np.column_stack([px + 0.01 * v * np.cos(psi), py + 0.01 * v * np.sin(psi), psi + 0.01 * delta,
                                v + 0.01 * a])
    np.testing.assert_allclose(sp.step(X, U, P), expected, rtol=0, atol=1e-14)


# ----------------------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------------------
def _one_line(excinfo):
    msg = str(excinfo.value)
    assert msg and "\n" not in msg, msg
    return msg


def test_unknown_system_lists_valid_names():
    with pytest.raises(SeqampcError) as ei:
        systems.make("nope")
    msg = _one_line(ei)
    for n in NAMES:
        assert n in msg


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("overrides", [{"not_a_field": 1}, {"N": 0}, {"Ts": -1}, {"Ts": float("nan")}])
def test_bad_config_raises_one_line(name, overrides):
    with pytest.raises(SeqampcError) as ei:
        systems.make(name, **overrides)
    msg = _one_line(ei)
    assert next(iter(overrides)) in msg


def test_bad_arrays_raise_one_line(sys_):
    s = sys_
    x = np.zeros(s.nx)
    x[0] = 0.1
    _, ur = s.reference(s.default_params() if s.n_p else None)
    p = s.default_params() if s.n_p else None
    bad = [
        (np.full(s.nx, np.nan), ur, p),
        (np.r_[x[:-1], np.inf], ur, p),
        (np.zeros(s.nx + 1), ur, p),
        (x, np.zeros(s.nu + 1), p),
        (x, ur[:, None], p),
        (x, ["a"] * s.nu, p),
        (np.zeros((3, s.nx)), np.zeros((4, s.nu)), p),
    ]
    if s.n_p:
        bad += [(x, ur, np.zeros(s.n_p + 1)), (x, ur, None), (x, ur, np.full(s.n_p, np.nan))]
    for args in bad:
        for f in (s.step, s.constraints, s.stage_cost, s.rhs):
            with pytest.raises(SeqampcError) as ei:
                f(*args)
            _one_line(ei)


def test_vehicle_needs_p():
    for name in ("kinematic_vehicle", "dynamic_vehicle"):
        s = systems.make(name)
        with pytest.raises(SeqampcError) as ei:
            s.step(np.zeros(s.nx), np.zeros(s.nu))
        msg = _one_line(ei)
        assert "p" in msg and "default_params" in msg
        with pytest.raises(SeqampcError) as ei:
            s.step_torch(torch.zeros(s.nx, dtype=torch.float64), torch.zeros(s.nu, dtype=torch.float64))
        _one_line(ei)


# ----------------------------------------------------------------------------------------------------------
# identity: hashing, config round trip, pickling, presets
# ----------------------------------------------------------------------------------------------------------
def test_config_hash_stable(sys_):
    s = sys_
    name = s.name
    h = s.config_hash()
    assert len(h) == 16 and all(c in "0123456789abcdef" for c in h)
    assert systems.make(name).config_hash() == h
    assert s.replace().config_hash() == h
    assert s.replace(N=s.N + 1).config_hash() != h
    assert s.replace(disturbance=s.disturbance * 2).config_hash() != h
    assert s.replace(Ts=s.Ts * 0.5).config_hash() != h


def test_from_config_round_trip(sys_):
    s = sys_
    cfg = s.config_dict()
    assert cfg["system"] == s.name
    assert systems.from_config(cfg) == s
    # through JSON (nested tuples come back as lists)
    s2 = systems.from_config(json.loads(json.dumps(cfg)))
    assert s2 == s and s2.config_hash() == s.config_hash()
    s3 = s.replace(N=s.N + 3)
    assert systems.from_config(json.loads(json.dumps(s3.config_dict()))) == s3
    with pytest.raises(SeqampcError) as ei:
        systems.from_config({k: v for k, v in cfg.items() if k != "system"})
    _one_line(ei)


def test_pickle_round_trip(sys_):
    s = sys_
    rng = np.random.default_rng(8)
    X, U, P = _sample(s, rng, 3)
    _ = s.casadi  # populate the cached CasADi functions before pickling
    s2 = pickle.loads(pickle.dumps(s))
    assert s2 == s and s2.config_hash() == s.config_hash()
    pn = _np_p(s, P)
    np.testing.assert_array_equal(s2.step(X, U, pn), s.step(X, U, pn))
    np.testing.assert_allclose(_ca(s2.casadi.step, X[0], U[0], P[0]), s.step(X[0], U[0], _np_p(s, P[0])),
                               rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_paper_preset(name):
    s = systems.make(name, preset="paper")
    assert s.name == name
    if name != "quadcopter":
        assert s.Ts == 0.01
        assert s.N == 40
        assert s.stop_time() < s.N * s.Ts
    else:
        assert s == systems.make(name)
    x = np.zeros(s.nx)
    _, ur = s.reference(s.default_params() if s.n_p else None)
    assert np.all(np.isfinite(s.step(x, ur, s.default_params() if s.n_p else None)))
    # overrides still apply on top of a preset
    assert systems.make(name, preset="paper", N=50).N == 50
    with pytest.raises(SeqampcError) as ei:
        systems.make(name, preset="nope")
    _one_line(ei)


def _same(a, b):
    """Bit-for-bit equal arrays (shape, dtype and bytes; NaN equal to NaN)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_unchecked_numpy_evaluator(sys_):
    """``s.numpy`` equals the checked evaluators bit for bit on valid input and lets NaN/inf through row by row."""
    s = sys_
    rng = np.random.default_rng(11)
    X, U, P = _sample(s, rng, 6)
    pn = _np_p(s, P)
    m = s.numpy
    assert s.numpy is m  # cached like s.casadi
    for fn in ("step", "rhs", "constraints", "stage_cost"):
        assert _same(getattr(m, fn)(X, U, pn), getattr(s, fn)(X, U, pn)), fn
    for fn in ("terminal_equalities",) + (("hold_input",) if s.terminal == "stop" else ()):
        assert _same(getattr(m, fn)(X, pn), getattr(s, fn)(X, pn)), fn
    assert all(_same(a, b) for a, b in zip(m.reference(pn), s.reference(pn)))
    Us = rng.uniform(*s.operating_box()[2:], size=(6, 4, s.nu))
    assert _same(m.rollout(X, Us, pn), s.rollout(X, Us, pn))
    if s.n_p:  # one scenario broadcast over the batch
        assert _same(m.constraints(X, U, P[0]), s.constraints(X, U, P[0]))

    Xb, Ub = X.copy(), U.copy()
    Xb[1], Ub[1], Ub[2, 0], Ub[3, -1] = np.nan, np.nan, np.nan, np.inf
    with pytest.raises(SeqampcError, match="NaN or inf"):
        s.step(Xb, Ub, pn)
    with np.errstate(all="ignore"):
        xn, gn, ln = m.step(Xb, Ub, pn), m.constraints(Xb, Ub, pn), m.stage_cost(Xb, Ub, pn)
    assert xn.shape == (6, s.nx) and gn.shape == (6, s.n_g) and ln.shape == (6,)
    assert np.isnan(xn[1]).all() and np.isnan(gn[1]).all() and np.isnan(ln[1])
    assert np.isnan(xn[2]).any() and np.isnan(ln[2]) and not np.isfinite(xn[3]).all() and not np.isfinite(ln[3])
    ok = [0, 4, 5]  # the finite rows are untouched by their neighbours
    assert _same(xn[ok], s.step(X[ok], U[ok], None if pn is None else pn[ok]))
    assert _same(gn[ok], s.constraints(X[ok], U[ok], None if pn is None else pn[ok]))


def test_component_model_is_the_casadi_model(sys_):
    """``s.components(ops)`` evaluates the definition ``s.casadi`` is built from, with any namespace."""
    from seqampc.systems.base import CASADI, NUMPY

    s = sys_
    X, U, P = _sample(s, np.random.default_rng(12), 1)
    x, u, p = ca.SX.sym("x", s.nx), ca.SX.sym("u", s.nu), ca.SX.sym("p", s.n_p)
    xs, us, ps = ca.vertsplit(x), ca.vertsplit(u), ca.vertsplit(p) if s.n_p else []
    c = s.components(CASADI)
    f = ca.Function("f", [x, u, p], [ca.vertcat(*c.step(xs, us, ps)), ca.vertcat(*c.constraints(xs, us, ps))])
    xn, g = (np.asarray(v, dtype=float).ravel() for v in f(X[0], U[0], P[0]))
    np.testing.assert_array_equal(xn, _ca(s.casadi.step, X[0], U[0], P[0]))
    np.testing.assert_array_equal(g, _ca(s.casadi.g, X[0], U[0], P[0]))
    split = lambda a: [a[..., i] for i in range(a.shape[-1])]
    n = s.components(NUMPY).step(split(X), split(U), split(P))
    assert _same(np.stack(n, axis=-1), s.step(X, U, _np_p(s, P)))


@pytest.mark.parametrize("name", ("kinematic_vehicle", "dynamic_vehicle"))
def test_vehicle_obstacle_centres_and_target(name):
    """The arena accessors read the scenario layout ``(o1x, o1y, ..., tx, ty)`` and agree with the clearance."""
    s = systems.make(name)
    P = s.sample_scenarios(np.random.default_rng(13), 5)
    c, t = s.obstacle_centres(P), s.target_position(P)
    assert c.shape == (5, s.n_obs, 2) and t.shape == (5, 2)
    assert _same(c.reshape(5, -1), P[:, :2 * s.n_obs]) and _same(t, P[:, 2 * s.n_obs:])
    X = s.sample_initial_states(np.random.default_rng(14), 5, P)
    d = np.hypot(X[:, None, 0] - c[..., 0], X[:, None, 1] - c[..., 1]).min(axis=1) - s.r_safe
    np.testing.assert_allclose(d, s.obstacle_distance(X, P), rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.target_error(X, P), np.hypot(*(X[:, :2] - t).T), rtol=0, atol=1e-12)
    assert s.obstacle_centres(s.default_params()).tolist() == [list(o) for o in s.default_obstacles[: s.n_obs]]
