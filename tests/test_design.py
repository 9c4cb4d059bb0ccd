"""Tests of the offline robust design, checked independently on fresh samples of the nonlinear model."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from seqampc import design, systems
from seqampc.design import DesignConfig
from seqampc.errors import DesignInfeasibleError, SeqampcError

# The design checks the certificate of every LMI solution exactly, "optimal_inaccurate" ones included; CVXPY warns
# about those.
pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")

NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
N_FRESH = 2000
FRESH_SEED = 12345  # differs from DesignConfig.seed (0): these samples are not the design's


@pytest.fixture(scope="module", params=NAMES)
def case(request, designs):
    return systems.make(request.param), designs[request.param]


def _sqrtm(M):
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(w)) @ V.T


def _fresh(s, n, seed):
    rng = np.random.default_rng(seed)
    xlo, xhi, ulo, uhi = s.operating_box()
    x = rng.uniform(xlo, xhi, size=(n, s.nx))
    u = rng.uniform(ulo, uhi, size=(n, s.nu))
    p = np.repeat(s.default_params()[None], n, axis=0)
    return x, u, p, rng


def _jac(s, x, u, p):
    n = x.shape[0]
    A = np.asarray(s.casadi.A.map(n)(x.T, u.T, p.T)).reshape(s.nx, n, s.nx).transpose(1, 0, 2)
    B = np.asarray(s.casadi.B.map(n)(x.T, u.T, p.T)).reshape(s.nx, n, s.nu).transpose(1, 0, 2)
    return A, B


def _pn(s, p):
    return p if s.n_p else None


# ----------------------------------------------------------------------------------------------------------
# every system
# ----------------------------------------------------------------------------------------------------------
def test_design_shapes_and_identity(case):
    s, d = case
    assert d.system == s.name and d.system_hash == s.config_hash() and d.terminal == s.terminal
    assert d.K_delta.shape == (s.nu, s.nx) and d.P_delta.shape == (s.nx, s.nx)
    assert d.c.shape == (s.n_g,) and d.s.shape == (s.N + 1,)
    assert d.P.shape == (s.nx, s.nx) and d.K_f.shape == (s.nu, s.nx)
    assert tuple(d.constraint_labels) == tuple(s.constraint_labels)
    assert np.allclose(d.P_delta, d.P_delta.T) and np.linalg.eigvalsh(d.P_delta).min() > 0


def test_verification_margins(case):
    """Every margin passes its threshold, and the ones a design guarantees positive are positive: terminal
    decrease and constraint margins, the stop set's constraint margin (>= DesignConfig.min_margin); the stop
    set's equalities hold to 1e-9; the tube LMI's status, iterations and certificate are recorded."""
    s, d = case
    margins = {k: v for k, v in d.verification.items() if k.endswith("_margin")}
    assert margins, d.verification
    thr = d.margin_thresholds()
    assert set(thr) == set(margins)
    for k, v in margins.items():
        assert v >= thr[k], f"{s.name}: {k} = {v}"
    positive = ("terminal_decrease_margin", "terminal_constraint_margin") if s.terminal == "ellipsoid" else (
        "stop_set_constraint_margin",)
    for k in positive:
        assert thr[k] == DesignConfig().min_margin > 0 and margins[k] >= 1e-6, (s.name, k, margins[k])
    assert d.verification["tube_lmi_status"] in ("optimal", "optimal_inaccurate")
    assert d.verification["tube_lmi_iterations"] > 0


def test_contraction_on_fresh_samples(case):
    s, d = case
    x, u, p, _ = _fresh(s, N_FRESH, FRESH_SEED)
    A, B = _jac(s, x, u, p)
    Ph = _sqrtm(d.P_delta)
    M = Ph @ (A + B @ d.K_delta) @ np.linalg.inv(Ph)
    worst = float(np.linalg.norm(M, ord=2, axis=(1, 2)).max())
    print(f"{s.name}: worst fresh contraction factor {worst:.6f}, design rho {d.rho:.6f}")
    assert worst <= d.rho * (1 + 1e-3)


def test_tube_sizes(case):
    _s, d = case
    assert d.s[0] == 0.0
    np.testing.assert_allclose(d.s[1:], d.rho * d.s[:-1] + d.w_bar, rtol=1e-12, atol=1e-15)
    if d.rho < 1:
        assert np.isclose(d.s_inf, d.w_bar / (1 - d.rho))
    else:
        assert d.s_inf == float("inf")
    np.testing.assert_allclose(d.tightening(3), d.c * d.s[3])
    assert np.all(d.c >= 0) and np.all(np.isfinite(d.c))
    assert d.w_bar > 0 and 0 < d.rho


def test_disturbance_bound_on_fresh_samples(case):
    s, d = case
    x, u, p, rng = _fresh(s, N_FRESH, FRESH_SEED + 1)
    eps = s.disturbance
    dist = rng.uniform(-eps, eps, size=u.shape)
    dist[: N_FRESH // 4] = eps * np.sign(dist[: N_FRESH // 4])  # a quarter at the box vertices
    f0 = s.step(x, u, _pn(s, p))
    f1 = s.step(x, u + dist, _pn(s, p))
    w = np.linalg.norm((f1 - f0) @ _sqrtm(d.P_delta).T, axis=-1)
    print(f"{s.name}: worst fresh disturbance effect {w.max():.6e}, design w_bar {d.w_bar:.6e}")
    assert w.max() <= d.w_bar * (1 + 1e-3)


# ----------------------------------------------------------------------------------------------------------
# quadcopter terminal set
# ----------------------------------------------------------------------------------------------------------
def test_quadcopter_terminal_set(designs):
    s = systems.make("quadcopter")
    d = designs["quadcopter"]
    assert d.terminal == "ellipsoid" and d.alpha > 0
    n = 5000
    rng = np.random.default_rng(FRESH_SEED + 2)
    z = rng.standard_normal((n, s.nx))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    r = rng.uniform(0, 1, size=(n, 1)) ** (1.0 / s.nx)
    r[: n // 5] = 1.0  # a fifth on the boundary
    e = (np.sqrt(d.alpha) * r * z) @ np.linalg.inv(_sqrtm(d.P)).T
    Vf = np.einsum("ni,ij,nj->n", e, d.P, e)
    assert Vf.max() <= d.alpha * (1 + 1e-9)
    xr, ur = s.reference()
    x = xr + e
    u = ur + e @ d.K_f.T
    xn = s.step(x, u)
    en = xn - xr
    Vn = np.einsum("ni,ij,nj->n", en, d.P, en)
    ell = s.stage_cost(x, u)
    worst = float((Vn - Vf + ell).max())
    print(f"quadcopter terminal decrease: worst V_f+ - V_f + l = {worst:.3e} (alpha = {d.alpha:.3e})")
    assert worst <= 1e-9 * d.alpha
    g = s.constraints(x, u)
    assert g.max() <= 0.0
    assert (g + d.terminal_tightening).max() <= 1e-9  # the design claims the tightened ones too


def test_quadcopter_terminal_controller_stabilises_hover(designs):
    s = systems.make("quadcopter")
    d = designs["quadcopter"]
    xr, ur = s.reference()
    A = np.asarray(s.casadi.A(xr, ur, []), dtype=float)
    B = np.asarray(s.casadi.B(xr, ur, []), dtype=float)
    rad = np.abs(np.linalg.eigvals(A + B @ d.K_f)).max()
    assert rad < 1, rad
    assert np.abs(np.linalg.eigvals(A + B @ d.K_delta)).max() <= d.rho * (1 + 1e-6)


# ----------------------------------------------------------------------------------------------------------
# vehicles: safe-stop terminal set
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["kinematic_vehicle", "dynamic_vehicle"])
def test_stop_set_holds(name, designs):
    s = systems.make(name)
    d = designs[name]
    assert d.terminal == "stop" and np.all(d.K_f == 0)
    x, _, p, _ = _fresh(s, 500, FRESH_SEED + 3)
    x0 = s.project_stopped(x)
    assert np.all(s.terminal_equalities(x0, p) == 0)
    xk = x0
    for _ in range(100):
        u = s.hold_input(xk, p)
        xk = s.step(xk, u, p)
        assert np.all(s.terminal_equalities(xk, p) == 0)
    np.testing.assert_array_equal(xk[:, :2], x0[:, :2])  # the car has not moved
    if name == "kinematic_vehicle":
        np.testing.assert_array_equal(xk, x0)
    else:  # at standstill yaw rate relaxes to 0, slip to its kinematic value; the heading turns a little
        beta_kin = np.arctan(np.tan(x0[:, 7]) * s.l_r / (s.l_f + s.l_r))
        assert np.abs(xk[:, 4]).max() < 1e-9 and np.abs(xk[:, 5] - beta_kin).max() < 1e-9
        np.testing.assert_array_equal(xk[:, 7], x0[:, 7])  # steering angle held
        print(f"dynamic vehicle: heading change while stopped <= {np.abs(xk[:, 2] - x0[:, 2]).max():.3e} rad")


# ----------------------------------------------------------------------------------------------------------
# cache
# ----------------------------------------------------------------------------------------------------------
def _assert_same_design(a, b):
    for k in ("K_delta", "P_delta", "c", "s", "P", "K_f"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    for k in ("rho", "w_bar", "s_inf", "alpha", "alpha_s", "system_hash", "terminal", "constraint_labels"):
        assert getattr(a, k) == getattr(b, k), k
    assert a.verification == b.verification


def test_cache_reload_is_fast_and_identical(designs, design_cache):
    s = systems.make("quadcopter")
    d = designs["quadcopter"]
    path = design.artefact_path(s)
    assert path.exists() and path.parent == design_cache / "designs"
    t = time.perf_counter()
    d2 = design.get(s)
    assert time.perf_counter() - t < 2.0
    _assert_same_design(d, d2)
    payload = json.loads(path.read_text())
    assert payload["format"] == "seqampc-design" and payload["design"]["system_hash"] == s.config_hash()
    _assert_same_design(d, design.load(path, s))


def test_load_refuses_other_system_config(designs):
    s = systems.make("quadcopter")
    _ = designs["quadcopter"]
    path = design.artefact_path(s)
    with pytest.raises(SeqampcError) as ei:
        design.load(path, s.replace(N=s.N + 1))
    assert "\n" not in str(ei.value)
    with pytest.raises(SeqampcError) as ei:
        design.load(path, systems.make("kinematic_vehicle"))
    assert "\n" not in str(ei.value)
    with pytest.raises(SeqampcError) as ei:
        design.load(path.with_name("missing.json"))
    assert "\n" not in str(ei.value)


def test_corrupt_cache_is_recomputed(tmp_path):
    s = systems.make("kinematic_vehicle")
    cfg = DesignConfig(n_verify=200, n_grid=8)
    d1 = design.get(s, cfg, directory=tmp_path)
    path = design.artefact_path(s, cfg, tmp_path)
    assert path.exists()
    for junk in ("{not json", "[]", json.dumps({"design": {"rho": 1.0}}), ""):
        path.write_text(junk)
        with pytest.raises(SeqampcError) as ei:
            design.load(path, s)
        assert "\n" not in str(ei.value)
        d2 = design.get(s, cfg, directory=tmp_path)
        np.testing.assert_allclose(d2.P_delta, d1.P_delta, rtol=1e-8)
        assert d2.rho == pytest.approx(d1.rho, rel=1e-10)
        _assert_same_design(d2, design.load(path, s))  # the file was rewritten
    # a different design config is a different artefact
    assert design.artefact_path(s, DesignConfig(n_verify=300, n_grid=8), tmp_path) != path


# ----------------------------------------------------------------------------------------------------------
# infeasible designs
# ----------------------------------------------------------------------------------------------------------
def test_infeasible_design_is_a_clear_error(tmp_path):
    s = systems.make("kinematic_vehicle", disturbance=0.5)
    with pytest.raises(DesignInfeasibleError) as ei:
        design.get(s, directory=tmp_path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith("kinematic_vehicle")
    assert "disturbance" in msg and ("lower" in msg or "reduce" in msg)
    assert not list(tmp_path.glob("*.json"))  # nothing cached


# Key numbers of the default benchmark designs (the LMIs with back-off, issue #21). Their content hashes are not
# pinned: the last digits of an LMI solution differ between machines and solver builds, and a design must not
# hinge on them (tests/test_design_certificates.py); a real change of the design moves these numbers.
DESIGN_NUMBERS = {"quadcopter": {"rho": 0.871990, "w_bar": 9.781e-3, "alpha": 2.4268},
                  "kinematic_vehicle": {"rho": 1.005013, "w_bar": 5.085e-3},
                  "dynamic_vehicle": {"rho": 1.008113, "w_bar": 1.725e-3}}


def test_design_numbers_unchanged(case):
    """The session's freshly computed designs have the recorded rate, disturbance bound and terminal level (to
    the solver-independent digits)."""
    s, d = case
    want = DESIGN_NUMBERS[s.name]
    assert d.rho == pytest.approx(want["rho"], rel=1e-4)
    assert d.w_bar == pytest.approx(want["w_bar"], rel=1e-3)
    if "alpha" in want:
        assert d.alpha == pytest.approx(want["alpha"], rel=1e-2)


def test_terminal_verification_reads_the_tube_problem(designs):
    """The design's terminal checks evaluate the TubeProblem they are given: an extra stage margin m (a fraction of
    each row's scale) lowers the quadcopter's sampled terminal constraint margin by m times the scale of the
    worst row (same samples), and the decrease margin and the stop-set margins, which do not depend on the
    tightening, stay the same."""
    from seqampc.design import robust
    from seqampc.design.tube import ProblemConfig, TubeProblem

    s, d = systems.make("quadcopter"), designs["quadcopter"]
    scales = s.constraint_scales()
    dec0, g0 = robust._verify_terminal(TubeProblem(s, d), d.alpha, np.random.default_rng(1), 500)
    dec1, g1 = robust._verify_terminal(TubeProblem(s, d, ProblemConfig(stage_margin=1e-3)), d.alpha,
                                       np.random.default_rng(1), 500)
    assert dec1 == dec0 and g0 >= 1e-6
    assert g0 - 1e-3 * scales.max() - 1e-12 <= g1 <= g0 - 1e-3 * scales.min() + 1e-12
    k, dk = systems.make("kinematic_vehicle"), designs["kinematic_vehicle"]
    m0 = robust._verify_stop(TubeProblem(k, dk), np.random.default_rng(2), 200)
    assert m0 == robust._verify_stop(TubeProblem(k, dk, ProblemConfig(stage_margin=0.1)), np.random.default_rng(2),
                                     200)
    assert min(m0) >= -robust.STOP_SET_TOL
    assert robust._check_stopped_set_point(TubeProblem(k, dk), k.default_params(), 1e-6) == pytest.approx(
        dk.verification["stop_set_constraint_margin"], abs=1e-12)
    with pytest.raises(DesignInfeasibleError, match="stopped set point violates"):
        robust._check_stopped_set_point(TubeProblem(k, dk, ProblemConfig(stage_margin=0.99)), k.default_params(),
                                        1e-6)
