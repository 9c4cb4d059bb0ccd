"""The deployment path: the compiled safety step agrees with SafetyFilter (every registered cost gate); the
deployed controller runs SafeController's loop; exported policies match eager ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqampc import deploy, policies, systems
from seqampc.expert import RobustNMPC
from seqampc.policies import Policy
from seqampc.safety import GATES, SafeController, SafetyFilter, initial_candidate
from seqampc.safety.gates import NUMPY_OPS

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
    ref = SafetyFilter(s, d).select(x, Vcs, Vp, None if p is None else np.broadcast_to(p, (len(Vp), s.n_p)))
    for i in range(len(Vp)):
        assert_same(ref, cf.select(x, Vcs[i], Vp[i], p), i)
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
    ref = SafetyFilter(s, d, project=project).select(x, Vc, Vp, p)
    for i in range(len(Vp)):
        assert_same(ref, vm.select(x, Vc, Vp[i], p), i)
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
    ext = [np.array(o) for o in cf.function(x, p, Vc, Vp, np.zeros(0))]
    assert cf.function.name() == "safe_step" and cf.function.name_out() == list(deploy.OUTPUTS)
    assert cf.function.name_in() == list(deploy.filter.INPUTS)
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


def _memories(gate, costs, rng):
    """Memory ``[n, m]`` of ``gate`` for the proposals of :func:`proposals`: each value around the given costs
    ``[n]`` (a little below/above, far below/above), NaN (the initial memory) in some rows and +-inf / NaN in the
    first three."""
    n, m = costs.size, gate.memory_size
    mem = costs[:, None] * rng.choice([1 - 1e-9, 1 + 1e-9, 1.5, 0.5], (n, m))
    mem[rng.random((n, m)) < 0.15] = np.nan
    mem[:3] = np.array([np.inf, -np.inf, np.nan])[:, None]
    return mem


@pytest.mark.parametrize("name, codegen", [("quadcopter", True), ("kinematic_vehicle", False)])
@pytest.mark.parametrize("gate", list(GATES))  # every registered gate, in both back-ends
def test_every_gate_decides_the_same_compiled_and_in_numpy(gate, name, codegen, get_design, design_cache):
    """For every gate of the registry: the compiled step (C on the quadcopter, the SX VM on the kinematic vehicle)
    makes the same decisions, costs and memory updates as SafetyFilter on the strict test's proposals (ties,
    optima, noise, NaN/inf/overflowing entries) with memories around the costs, NaN and +-inf; on the boundary
    (every memory value equal to the back-end's own proposal cost, or candidate cost) too; and its memory update
    is the gate's NumPy update of its own applied cost and stage cost, bit for bit."""
    s, d, x, p, Vc, Vopt = scenario(name, get_design)
    cf = deploy.compile_filter(s, d, codegen=codegen, gate=gate, gamma=0.5)
    g = cf.cost_gate
    assert cf.gate == gate and g.name == gate and cf.function.size1_in(4) == g.memory_size
    if codegen:
        assert cf.compiled == (deploy.find_compiler() is not None)
    rng = np.random.default_rng(4)
    Vp = proposals(s, Vc, Vopt, rng)
    n = len(Vp)
    pb = None if p is None else np.broadcast_to(p, (n, s.n_p))
    f = SafetyFilter(s, d, gate=gate, gamma=0.5)
    assert f.cost_gate == g
    base = f.select(x, np.broadcast_to(Vc, Vp.shape), Vp, pb)  # the initial memory
    assert base.memory.shape == (n, g.memory_size)
    ref_c = np.where(np.isfinite(base.proposal_cost), base.proposal_cost, base.candidate_cost)
    memories = [None, _memories(g, ref_c, rng)]
    for mem in memories:
        ref = f.select(x, np.broadcast_to(Vc, Vp.shape), Vp, pb, memory=mem)
        for i in range(n):
            got = cf.select(x, Vc, Vp[i], p, memory=None if mem is None else mem[i])
            assert_same(ref, got, i)
            for fld in ("cost", "stage_cost"):
                np.testing.assert_allclose(getattr(got, fld), getattr(ref, fld)[i], rtol=1e-9)
            np.testing.assert_allclose(got.memory, ref.memory[i], rtol=1e-9)  # inf == inf, NaN == NaN
            prev = tuple(np.float64(v) for v in (g.initial_memory() if mem is None else mem[i]))
            want = g.update(NUMPY_OPS, prev, got.cost, got.stage_cost)
            np.testing.assert_array_equal(got.memory, np.array(want, dtype=float).reshape(-1))
    # the boundary: memory equal to each back-end's own cost (bit for bit), so the gate sees cost == bound
    rows = [i for i in range(n) if np.isfinite(base.proposal_cost[i])][:8]
    for which in ("proposal_cost", "candidate_cost"):
        ref_b = f.select(x, np.broadcast_to(Vc, (len(rows),) + Vc.shape), Vp[rows], None if pb is None else pb[rows],
                         memory=np.repeat(getattr(base, which)[rows, None], g.memory_size, 1))
        for j, i in enumerate(rows):
            own = cf.select(x, Vc, Vp[i], p)
            got = cf.select(x, Vc, Vp[i], p, memory=np.full(g.memory_size, getattr(own, which)))
            assert_same(ref_b, got, j)
    # the tie (row 0: the candidate proposed again, equal costs in both back-ends) decides as the gate says
    assert base.proposal_cost[0] == base.candidate_cost[0]
    assert bool(base.accepted[0]) == bool(g.accept(NUMPY_OPS, base.proposal_cost[:1], base.candidate_cost[:1],
                                                   tuple(np.full(1, v) for v in g.initial_memory()))[0])


def test_decrease_gate_uses_its_memory(get_design):
    """The memory matters: a bound between a proposal's and the candidate's cost flips decisions (compiled)."""
    s, d, x, p, Vc, Vopt = scenario("quadcopter", get_design)
    cf = deploy.compile_filter(s, d, codegen=False, gate="decrease", gamma=0.5)
    strict = SafetyFilter(s, d)
    Vp = proposals(s, Vc, Vopt, np.random.default_rng(4))
    first = [cf.select(x, Vc, V, p) for V in Vp]
    assert first[0].accepted  # no memory: leq, the tie is applied
    flipped = [i for i, st_ in enumerate(first) if st_.accepted and np.isfinite(st_.proposal_cost)
               and not cf.select(x, Vc, Vp[i], p, memory=[0.5 * st_.proposal_cost]).accepted]
    assert flipped
    ref = strict.select(x, np.broadcast_to(Vc, Vp.shape), Vp, None)
    assert (ref.accepted != np.array([st_.accepted for st_ in first])).any()


def test_compiled_filter_keeps_its_episode(get_design):
    """reset / step: the candidate and the memory stay inside the compiled filter; a step before reset and a
    wrong shape are one-line errors."""
    from seqampc.errors import SeqampcError

    s, d, x, p, Vc, Vopt = scenario("quadcopter", get_design)
    cf = deploy.compile_filter(s, d, codegen=False, gate="decrease", gamma=0.5)
    fresh = deploy.compile_filter(s, d, codegen=False, gate="decrease", gamma=0.5)
    with pytest.raises(SeqampcError, match="reset") as e:
        fresh.step(x, Vc, p)
    assert "\n" not in str(e.value)
    cf.reset(Vc)
    assert np.isnan(cf.memory).all() and cf.last is None
    st1 = cf.step(x, Vopt, p)
    np.testing.assert_array_equal(cf.candidate, st1.V_next)
    assert cf.memory[0] == st1.cost - 0.5 * st1.stage_cost and cf.last is st1
    x2 = s.step(x, st1.u, p)
    st2 = cf.step(x2, cf.candidate + 1e-3, p)
    ref = cf.select(x2, st1.V_next, st1.V_next + 1e-3, p, memory=st1.memory)
    assert st2.accepted == ref.accepted
    np.testing.assert_array_equal(st2.u, ref.u)
    with pytest.raises(SeqampcError, match=r"V_proposal must have shape"):
        cf.step(x2, Vc[:-1], p)
    cf.reset(Vc)  # a new episode forgets the memory
    assert np.isnan(cf.memory).all() and cf.last is None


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
        np.testing.assert_allclose(dep.filter.memory, ref.filter.memory, rtol=1e-9)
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
