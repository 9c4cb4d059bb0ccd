"""The deployment path: the compiled safety step agrees with SafetyFilter.step; exported policies match eager ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqampc import deploy, policies, systems
from seqampc.expert import RobustNMPC
from seqampc.policies import Policy
from seqampc.safety import SafeController, SafetyFilter, initial_candidate

NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
_FILTERS: dict = {}


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Single-state inference on one thread (as deployed; several threads only add overhead, and on a loaded
    machine their spinning makes these tests ~5x slower); the previous setting is restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def start_state(s):
    x0 = np.zeros(s.nx)
    if s.name == "quadcopter":
        x0[:3] = [-0.4, 0.3, -0.3]
        return x0, None
    x0[:4] = s.start
    return x0, s.default_params()


def compiled(name, get_design, codegen=True):
    key = (name, codegen)
    if key not in _FILTERS:
        s = systems.make(name)
        _FILTERS[key] = deploy.compile_filter(s, get_design(name), codegen=codegen)
    return _FILTERS[key]


def scenario(name, get_design):
    """Two expert solves along the closed loop: the shifted first solution is the candidate at ``x1``."""
    s = systems.make(name)
    d = get_design(name)
    mpc = RobustNMPC(s, d)
    x0, p = start_state(s)
    r0 = mpc.solve(x0, p)
    assert r0.feasible
    x1, Vc = initial_candidate(s, d, r0.X, r0.V, p)
    r1 = mpc.solve(x1, p, warm_start=mpc.shift(r0))
    assert r1.feasible
    return s, d, x1, p, Vc, r1.V


def proposals(s, Vc, Vopt, rng):
    """Candidate itself (a tie), the optimum, perturbed optima, random sequences, NaN/inf/overflowing ones."""
    N, nu = Vc.shape
    out = [Vc.copy(), Vopt.copy()]
    for t in (0.02, 0.1, 0.3, 0.6, 0.9, 0.99):  # between the optimum and the candidate: mostly cheaper and feasible
        out.append(Vopt + t * (Vc - Vopt))
    for scale in (1e-5, 1e-4, 1e-3, 1e-2):  # noise: active constraints make most of these infeasible
        out += [Vopt + scale * rng.normal(size=Vopt.shape) for _ in range(3)]
    _, _, u_lo, u_hi = s.operating_box()
    out += [rng.uniform(u_lo, u_hi, size=(N, nu)) for _ in range(4)]
    bad = [np.full((N, nu), np.nan), np.full((N, nu), np.inf), np.full((N, nu), -np.inf),
           np.full((N, nu), 1e200)]
    for val in (np.nan, np.inf, -np.inf, 1e200, -1e300):
        for k in (0, N // 2, N - 1):
            V = Vopt.copy()
            V[k, rng.integers(nu)] = val
            bad.append(V)
    return np.stack(out + bad)


def assert_same(ref, got, i, finite_X=True):
    for f in ("accepted", "state_fail", "terminal_fail", "cost_fail", "candidate_ok"):
        assert bool(getattr(ref, f)[i]) == bool(getattr(got, f)), (i, f)
    np.testing.assert_allclose(got.u, ref.u[i], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(got.V_next, ref.V_next[i], rtol=1e-9, atol=1e-10)  # NaN == NaN
    for f in ("proposal_cost", "candidate_cost"):
        np.testing.assert_allclose(getattr(got, f), getattr(ref, f)[i], rtol=1e-9)  # inf == inf
    if finite_X and np.all(np.isfinite(ref.X[i])):
        np.testing.assert_allclose(got.X, ref.X[i], rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_compiled_filter_agrees_with_safety_filter(name, get_design):
    s, d, x, p, Vc, Vopt = scenario(name, get_design)
    cf = compiled(name, get_design)
    assert cf.compiled == (deploy.find_compiler() is not None)
    rng = np.random.default_rng(0)
    Vp = proposals(s, Vc, Vopt, rng)
    n = len(Vp)
    # candidates: the safe shifted solution for all, plus a failing (random) and a NaN candidate for a few
    Vcs = np.broadcast_to(Vc, Vp.shape).copy()
    _, _, u_lo, u_hi = s.operating_box()
    extra_c = [rng.uniform(u_lo, u_hi, size=Vc.shape), np.full(Vc.shape, np.nan)]
    extra_p = [Vopt, Vopt, Vc, np.full(Vc.shape, np.nan)]
    Vcs = np.concatenate([Vcs, np.stack([extra_c[0], extra_c[1], extra_c[0], extra_c[1]])])
    Vp = np.concatenate([Vp, np.stack(extra_p)])
    ref = SafetyFilter(s, d).step(x, Vcs, Vp, None if p is None else np.broadcast_to(p, (len(Vp), s.n_p)))
    for i in range(len(Vp)):
        assert_same(ref, cf.step(x, Vcs[i], Vp[i], p), i)
    # the cases that make the comparison meaningful
    assert not ref.accepted[0] and ref.candidate_ok[0]  # the candidate itself is not strictly cheaper
    assert ref.accepted[1]  # the optimum is
    assert ref.accepted[2:20].any() and not ref.accepted[2:20].all()  # perturbed optima: some, not all
    nan_rows = [i for i in range(24, n) if np.isnan(Vp[i]).any()]
    assert nan_rows and not ref.accepted[nan_rows].any()  # NaN proposals are never applied
    assert ref.accepted[n] and not ref.candidate_ok[n]  # admissible proposal over a failing candidate


@pytest.mark.parametrize("project", [True, False])
def test_sx_virtual_machine_fallback(project, get_design, monkeypatch):
    s, d, x, p, Vc, Vopt = scenario("kinematic_vehicle", get_design)
    vm = deploy.compile_filter(s, d, codegen=False, project=project)
    assert not vm.compiled and vm.library is None and vm.project == project
    Vp = proposals(s, Vc, Vopt, np.random.default_rng(1))
    ref = SafetyFilter(s, d, project=project).step(x, Vc, Vp, p)
    for i in range(len(Vp)):
        assert_same(ref, vm.step(x, Vc, Vp[i], p), i)
    monkeypatch.setattr("seqampc.deploy.filter.find_compiler", lambda: None)  # no compiler: the same fallback
    assert not deploy.compile_filter(s, d, project=project).compiled


def test_compiled_library_is_cached(get_design, design_cache):
    cf = compiled("kinematic_vehicle", get_design)
    if not cf.compiled:
        pytest.skip("no C compiler")
    assert design_cache in cf.library.parents
    again = deploy.compile_filter(cf.system, cf.design)
    assert again.library == cf.library
    # the casadi.external function and the ctypes fast path give the same outputs
    s = cf.system
    rng = np.random.default_rng(5)
    x, p = start_state(s)
    Vc, Vp = rng.normal(size=(2, s.N, s.nu))
    fast = [np.array(o) for o in cf.raw(x, Vc, Vp, p)]
    ext = [np.array(o) for o in cf.function(x, p, Vc, Vp)]
    assert cf.function.name() == "safe_step" and cf.function.name_out() == list(deploy.OUTPUTS)
    for a, b in zip(fast, ext):
        np.testing.assert_array_equal(a.reshape(b.shape), b)


def test_deployed_controller_matches_safe_controller(get_design):
    s, d, x, p, Vc, Vopt = scenario("kinematic_vehicle", get_design)
    rng = np.random.default_rng(2)
    noise = [1e-2 * rng.normal(size=Vc.shape) for _ in range(4)]
    calls = {"ref": 0, "dep": 0}

    def propose(key):
        def f(x, p):  # a deterministic "policy": the previous optimum, perturbed, then a crash
            i = calls[key]
            calls[key] += 1
            if i == 3:
                raise RuntimeError("policy crashed")
            return Vopt + noise[i]
        return f

    ref = SafeController(SafetyFilter(s, d), propose("ref"))
    dep = deploy.DeployedController(compiled("kinematic_vehicle", get_design), propose("dep"))
    ref.reset(Vc)
    dep.reset(Vc)
    xr = xd = x
    for _ in range(4):
        ur, ud = ref(xr, p), dep(xd, p)
        np.testing.assert_allclose(ud, ur, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(dep.candidate, ref.candidate, rtol=1e-9, atol=1e-10)
        assert dep.accepted == bool(ref.last.accepted) == bool(dep.last.accepted)
        xr, xd = s.step(xr, ur, p), s.step(xd, ud, p)
    assert not dep.accepted  # the crash was an inadmissible proposal


@pytest.mark.parametrize("name, gate, codegen", [("quadcopter", "leq", False), ("quadcopter", "decrease", True),
                                                  ("kinematic_vehicle", "decrease", False)])
def test_compiled_gate_agrees_with_safety_filter(name, gate, codegen, get_design, design_cache):
    """The leq and decrease gates: the same decisions, costs and stage costs as SafetyFilter on the proposals of
    the strict test, with decrease bounds around the proposal's and the candidate's costs, NaN and +-inf."""
    s, d, x, p, Vc, Vopt = scenario(name, get_design)
    cf = deploy.compile_filter(s, d, codegen=codegen, gate=gate, gamma=0.5)
    assert cf.gate == gate and cf.function.n_in() == (5 if gate == "decrease" else 4)
    if codegen:
        assert cf.compiled == (deploy.find_compiler() is not None)
    rng = np.random.default_rng(4)
    Vp = proposals(s, Vc, Vopt, rng)
    n = len(Vp)
    pb = None if p is None else np.broadcast_to(p, (n, s.n_p))
    f = SafetyFilter(s, d, gate=gate, gamma=0.5)
    base = f.step(x, np.broadcast_to(Vc, Vp.shape), Vp, pb)
    bound = None
    if gate == "decrease":
        ref_c = np.where(np.isfinite(base.proposal_cost), base.proposal_cost, base.candidate_cost)
        # (not exactly a proposal's cost: the two implementations' sums may differ in the last bit)
        bound = ref_c * rng.choice([1 - 1e-9, 1 + 1e-9, 1.5, 0.5], n)
        bound[rng.random(n) < 0.15] = np.nan
        bound[:3] = [np.inf, -np.inf, np.nan]
    ref = f.step(x, np.broadcast_to(Vc, Vp.shape), Vp, pb, cost_bound=bound)
    for i in range(n):
        got = cf.step(x, Vc, Vp[i], p, cost_bound=None if bound is None else bound[i])
        assert_same(ref, got, i)
        for fld in ("cost", "stage_cost"):
            np.testing.assert_allclose(getattr(got, fld), getattr(ref, fld)[i], rtol=1e-9)
    # the gate matters on these proposals: the tie (row 0) is applied, unlike under strict
    assert ref.accepted[0]  # decrease: row 0 has the bound inf
    if gate == "decrease":
        strict = SafetyFilter(s, d).step(x, np.broadcast_to(Vc, Vp.shape), Vp, pb)
        assert (ref.accepted != strict.accepted).any()


def test_deployed_controller_matches_safe_controller_with_decrease_gate(get_design):
    s, d, x, p, Vc, Vopt = scenario("quadcopter", get_design)
    rng = np.random.default_rng(7)
    noise = [s_ * rng.normal(size=Vc.shape) for s_ in (0.0, 1e-3, 1e-2, 0.3, 1e-3)]
    ref = SafeController(SafetyFilter(s, d, gate="decrease", gamma=0.5),
                         lambda x, p: (Vopt if k[0] == 0 else ref.candidate) + noise[k[0]])
    dep = deploy.DeployedController(deploy.compile_filter(s, d, codegen=False, gate="decrease", gamma=0.5),
                                    lambda x, p: (Vopt if k[0] == 0 else dep.candidate) + noise[k[0]])
    k = [0]
    ref.reset(Vc)
    dep.reset(Vc)
    xr = xd = x
    accepted = []
    for k[0] in range(len(noise)):
        ur, ud = ref(xr, p), dep(xd, p)
        np.testing.assert_allclose(ud, ur, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(dep.last.cost, ref.last.cost, rtol=1e-9)
        assert dep.accepted == bool(ref.last.accepted)
        accepted.append(dep.accepted)
        xr, xd = s.step(xr, ur, p), s.step(xd, ud, p)
    assert any(accepted[1:]) and not all(accepted)  # both outcomes after the first step (history in use)


# --------------------------------------------------------------------------------------------------------------
# exported policies
# --------------------------------------------------------------------------------------------------------------
def _policy(name, kind, **config):
    """An untrained policy with a random ``K_delta`` (no design needed: the export does not depend on it)."""
    s = systems.make(name)
    torch.manual_seed(0)
    K = 0.1 * np.random.default_rng(4).normal(size=(s.nu, s.nx))
    return Policy(policies.make(kind, s, K_delta=K, **config), s, K)


def _states(pol, n=3):
    s = pol.system
    rng = np.random.default_rng(3)
    P = s.sample_scenarios(rng, n)
    return [(s.sample_initial_states(rng, 1, P[i])[0], P[i] if s.n_p else None) for i in range(n)]


CASES = [  # both architectures on every system, plus target "u" (the RNN with the model-rollout step input) and
    # both Seq-AMPC topologies (the paper's, default, with its hoisted input projection; the stacked one)
    ("quadcopter", "mlp", {}), ("quadcopter", "rnn", {}), ("kinematic_vehicle", "mlp", {}),
    ("kinematic_vehicle", "rnn", {"step_input": "rollout", "target": "u"}), ("dynamic_vehicle", "mlp", {}),
    ("dynamic_vehicle", "rnn", {}), ("quadcopter", "mlp", {"target": "u"}),
    ("quadcopter", "rnn", {"topology": "stacked"}),
]
IDS = [f"{c[0]}-{c[1]}-{c[2].get('target', 'v')}" + ("-stacked" if c[2].get("topology") == "stacked" else "")
       for c in CASES]


@pytest.mark.parametrize("name,kind,config", CASES, ids=IDS)
def test_torchscript_matches_eager(name, kind, config, tmp_path):
    pol = _policy(name, kind, **config)
    runner = deploy.TorchScriptPolicy(deploy.export_torchscript(pol, tmp_path / "policy.pt"))
    assert (runner.N, runner.nu, runner.target) == (pol.system.N, pol.system.nu, pol.target)
    for x, p in _states(pol):
        np.testing.assert_allclose(runner(x, p), pol.decisions(x, p), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name,kind,config", CASES, ids=IDS)
def test_onnx_matches_eager(name, kind, config, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    pol = _policy(name, kind, **config)
    runner = deploy.OnnxPolicy(deploy.export_onnx(pol, tmp_path / "policy.onnx"), system=pol.system)
    for x, p in _states(pol):
        V = runner(x, p)
        assert V.shape == (pol.system.N, pol.system.nu) and V.dtype == np.float64
        np.testing.assert_allclose(V, pol.decisions(x, p), rtol=1e-5, atol=1e-5)
