"""The cost gates (seqampc.safety.gates): every registered gate evaluates the same in NumPy, on CasADi's SX VM and
in C; registering a gate that one back-end cannot evaluate, or evaluates differently, fails in one line; an unknown
gate is one line at every boundary; the filters carry no gate logic of their own."""

from __future__ import annotations

import ast
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import casadi as ca
import numpy as np
import pytest

from seqampc import deploy, systems
from seqampc.errors import SeqampcError
from seqampc.safety import gates
from seqampc.safety.gates import GATES, NUMPY_OPS, SX_OPS, Decrease, Gate, gate_names, make_gate, register_gate
from seqampc.utils.ccompile import find_compiler

GAMMAS = (1.0, 0.5, 0.1)
SRC = Path(__file__).resolve().parents[1] / "src" / "seqampc"


def _batch(m: int, n: int = 4000, seed: int = 0):
    """``(proposal_cost, candidate_cost, memory [m, n], cost, stage_cost)`` with ties (proposal = candidate),
    boundaries (memory = proposal cost, memory = candidate cost), neighbours one ulp apart, +-inf, NaN, huge."""
    rng = np.random.default_rng(seed)
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e308, 5e-324])

    def draw():
        v = rng.lognormal(0.0, 2.0, n)
        k = rng.random(n)
        v = np.where(k < 0.12, rng.choice(special, n), v)
        return np.where((k > 0.12) & (k < 0.2), np.nextafter(v, np.inf), v)

    cp, cc = draw(), draw()
    tie = rng.random(n) < 0.15
    cp = np.where(tie, cc, cp)
    mem = np.stack([draw() for _ in range(m)]) if m else np.zeros((0, n))
    if m:
        r = rng.random(n)
        mem = np.where(r < 0.15, cp, np.where(r < 0.3, cc, mem))  # the boundary: cost equal to the memory
    return cp, cc, mem, draw(), draw()


def _sx_function(gate: Gate) -> ca.Function:
    s = [ca.SX.sym(k) for k in ("proposal_cost", "candidate_cost", "cost", "stage_cost")]
    ms = [ca.SX.sym(f"memory_{i}") for i in range(gate.memory_size)]
    outs = [gate.accept(SX_OPS, s[0], s[1], tuple(ms))] + list(gate.update(SX_OPS, tuple(ms), s[2], s[3]))
    return ca.Function("gate_fn", s + ms, outs)


def _c_function(fn: ca.Function, directory: Path) -> ca.Function | None:
    """``fn`` compiled to C with the compiled filter's flags (None without a compiler)."""
    from seqampc.deploy.filter import _CFLAGS

    cc = find_compiler()
    if cc is None:
        return None
    cg = ca.CodeGenerator("gate_fn.c")
    cg.add(fn)
    cg.generate(str(directory) + "/")
    so = directory / "gate_fn.so"
    subprocess.run([cc, *_CFLAGS, str(directory / "gate_fn.c"), "-o", str(so)], check=True)
    return ca.external("gate_fn", str(so))


def _evaluate(fn: ca.Function, cp, cc, mem, cost, l0):
    n = cp.size
    res = fn.map(n)(cp[None], cc[None], cost[None], l0[None], *[mem[i][None] for i in range(mem.shape[0])])
    res = list(res) if isinstance(res, (list, tuple)) else [res]
    return np.asarray(res[0]).ravel() != 0, [np.asarray(r).ravel() for r in res[1:]]


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("name", gate_names())  # every registered gate
def test_every_gate_is_the_same_in_numpy_sx_and_c(name, gamma, tmp_path):
    """Random batches with NaN/inf costs and memory, ties and boundaries: the same accept decisions and the same
    memory updates, bit for bit (NaN equal to NaN), in NumPy, on the SX VM and compiled to C."""
    g = make_gate(name, gamma)
    cp, cc, mem, cost, l0 = _batch(g.memory_size, seed=int(gamma * 10))
    with np.errstate(all="ignore"):
        acc = np.asarray(g.accept(NUMPY_OPS, cp, cc, tuple(mem)))
        upd = [np.asarray(u, dtype=float) for u in g.update(NUMPY_OPS, tuple(mem), cost, l0)]
    assert acc.dtype == bool and acc.shape == cp.shape and len(upd) == g.memory_size
    fn = _sx_function(g)
    backs = {"sx": fn}
    c = _c_function(fn, tmp_path)
    if c is not None:
        backs["c"] = c
    for back, f in backs.items():
        a, u = _evaluate(f, cp, cc, mem, cost, l0)
        np.testing.assert_array_equal(a, acc, err_msg=f"{name} accept, {back}")
        for k in range(g.memory_size):
            np.testing.assert_array_equal(u[k], upd[k], err_msg=f"{name} update {k}, {back}")  # NaN == NaN
    # the batch exercises both outcomes, ties and the boundary
    assert acc.any() and not acc.all()
    if g.memory_size:
        assert (mem[0] == cp).any() and not np.isnan(mem[0]).all()


def test_builtin_gates_decide_as_documented():
    """strict: <; leq: <=; decrease: <= the bound, leq without one (NaN); its update J - gamma l."""
    cp, cc = np.array([1.0, 1.0, 2.0, np.nan, np.inf]), np.array([1.0, 2.0, 1.0, 1.0, np.inf])
    none = ()
    assert make_gate("strict").accept(NUMPY_OPS, cp, cc, none).tolist() == [False, True, False, False, False]
    assert make_gate("leq").accept(NUMPY_OPS, cp, cc, none).tolist() == [True, True, False, False, True]
    dec = make_gate("decrease", 0.5)
    assert dec.accept(NUMPY_OPS, cp, cc, (np.full(5, np.nan),)).tolist() == [True, True, False, False, True]
    assert dec.accept(NUMPY_OPS, cp, cc, (np.full(5, 1.0),)).tolist() == [True, True, False, False, False]
    assert dec.update(NUMPY_OPS, (None,), np.array([3.0]), np.array([2.0]))[0].tolist() == [2.0]
    assert [make_gate(n).memory_size for n in ("strict", "leq", "decrease")] == [0, 0, 1]
    assert np.isnan(dec.initial_memory()).all()


def test_gate_identity_and_names():
    assert tuple(GATES) == gate_names() == ("strict", "leq", "decrease")
    assert "leq" in GATES and "auto" not in GATES and len(GATES) == 3
    assert make_gate("decrease", 0.5).identity() == {"gate": "decrease", "gamma": 0.5}
    assert make_gate("strict", 0.5).identity() == {"gate": "strict"}  # no fraction: gamma is not its parameter
    for name in gate_names():
        for gamma in GAMMAS:
            g = make_gate(name, gamma)
            assert make_gate(**{"gamma": gamma, **g.identity()}) == g


# --------------------------------------------------------------------------------------------------------------
# registering
# --------------------------------------------------------------------------------------------------------------
@pytest.fixture
def registry(monkeypatch):
    """A copy of the registry for the test (restored afterwards)."""
    monkeypatch.setattr(gates, "_REGISTRY", dict(gates._REGISTRY))
    return gates._REGISTRY


def _gate(name_, memory_size_=1, accept=None, update=None):
    @dataclass(frozen=True)
    class Custom(Gate):
        gamma: float = 1.0
        name: ClassVar[str] = name_
        memory_size: ClassVar[int] = memory_size_

        @classmethod
        def from_options(cls, gamma):
            return cls(float(gamma))

        def accept(self, ops, proposal_cost, candidate_cost, memory):
            return accept(ops, proposal_cost, candidate_cost, memory)

        def update(self, ops, memory, cost, stage_cost):
            return update(self, ops, memory, cost, stage_cost) if update else (cost,) * memory_size_

    return Custom


@pytest.mark.filterwarnings("ignore::FutureWarning")  # casadi's notice when numpy is called on SX
@pytest.mark.parametrize("case, match", [
    # NumPy only: np.isnan has no SX evaluation
    (("numpy_only", 1, lambda ops, cp, cc, m: cp <= np.where(np.isnan(m[0]), cc, m[0])), "cannot be evaluated on "
                                                                                         "CasADi SX"),
    # SX only: casadi's if_else does not give NumPy booleans
    (("sx_only", 0, lambda ops, cp, cc, m: ca.if_else(cp < cc, 1, 0)), "on NumPy"),
    # Python's `and` on arrays
    (("python_and", 1, lambda ops, cp, cc, m: (cp <= cc) and (cp <= m[0])), "cannot be evaluated on NumPy"),
    # both run, but differ: np.minimum propagates NaN, SX's fmin does not
    (("nan_min", 1, lambda ops, cp, cc, m: cp <= np.minimum(cc, m[0])), "disagree on accept"),
    # both run, but SX simplifies a != a to 0: the NaN test is lost
    (("self_compare", 1, lambda ops, cp, cc, m: cp <= ops.where(m[0] != m[0], cc, m[0])), "disagree on accept"),
])
def test_registering_a_gate_one_back_end_cannot_evaluate_fails_loudly(case, match, registry):
    cls = _gate(*case)
    before = dict(registry)
    with pytest.raises(SeqampcError, match=match) as e:
        register_gate(cls)
    assert "\n" not in str(e.value) and repr(case[0]) in str(e.value)
    assert registry == before and case[0] not in GATES
    with pytest.raises(SeqampcError, match="gate must be one of strict, leq, decrease"):
        make_gate(case[0])


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_registering_a_gate_whose_update_differs_fails_loudly(registry):
    def update(self, ops, m, cost, l0):
        return (np.fmax(cost, l0) if isinstance(cost, np.ndarray) else cost,)  # NumPy-only branch

    cls = _gate("branchy", 1, lambda ops, cp, cc, m: cp <= ops.where(ops.isnan(m[0]), cc, m[0]), update)
    with pytest.raises(SeqampcError, match="disagree on update"):
        register_gate(cls)
    assert "branchy" not in GATES


def test_registry_refuses_bad_classes(registry):
    with pytest.raises(SeqampcError, match="subclass of seqampc.safety.gates.Gate"):
        register_gate(object)
    with pytest.raises(SeqampcError, match="subclass"):
        register_gate(Gate)
    with pytest.raises(SeqampcError, match="registered already"):
        register_gate(_gate("decrease"))
    with pytest.raises(SeqampcError, match="other than 'auto'"):
        register_gate(_gate("auto"))
    with pytest.raises(SeqampcError, match="lower-case identifier"):
        register_gate(_gate("Fancy gate"))
    assert tuple(GATES) == ("strict", "leq", "decrease")


def test_unknown_gate_is_one_line_at_every_boundary(get_design):
    from seqampc.evaluation import EvalConfig
    from seqampc.safety import SafetyFilter

    s, d = systems.make("quadcopter"), get_design("quadcopter")
    for make in (lambda: make_gate("lt"), lambda: SafetyFilter(s, d, gate="lt"),
                 lambda: deploy.build_safe_step(s, d, gate="lt"), lambda: deploy.compile_filter(s, d, gate="lt"),
                 lambda: EvalConfig(gate="lt")):
        with pytest.raises(SeqampcError, match="gate must be one of .*strict, leq, decrease") as e:
            make()
        assert "\n" not in str(e.value)
    with pytest.raises(SeqampcError, match=r"\(0, 1\]"):
        deploy.build_safe_step(s, d, gate="decrease", gamma=0.0)


@dataclass(frozen=True)
class _SplitDecrease(Gate):
    """The decrease gate with its memory kept as two values (the last cost and stage cost): the same decisions,
    through a memory of size 2."""

    gamma: float = 1.0
    name: ClassVar[str] = "split_decrease"
    memory_size: ClassVar[int] = 2

    @classmethod
    def from_options(cls, gamma):
        return cls(float(gamma))

    def accept(self, ops, proposal_cost, candidate_cost, memory):
        cost, l0 = memory
        return proposal_cost <= ops.where(ops.isnan(cost), candidate_cost, cost - self.gamma * l0)

    def update(self, ops, memory, cost, stage_cost):
        return cost, stage_cost


def test_a_registered_gate_runs_in_both_filters_without_touching_them(registry, get_design):
    """A gate registered from outside works in SafetyFilter and the compiled filter (no branch to add): the
    two-value form of decrease makes decrease's decisions, step by step, in both."""
    from seqampc.safety import SafeController, SafetyFilter, initial_candidate

    register_gate(_SplitDecrease)
    assert tuple(GATES)[-1] == "split_decrease"
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    from seqampc.expert import RobustNMPC

    x0 = np.zeros(s.nx)
    x0[:3] = [-0.4, 0.3, -0.3]
    r0 = RobustNMPC(s, d).solve(x0)
    assert r0.feasible
    x1, V1 = initial_candidate(s, d, r0.X, r0.V)
    noise = [sc * np.random.default_rng(k).standard_normal(V1.shape)
             for k, sc in enumerate((0.0, 1e-3, 1e-2, 1e-3, 0.0, 1e-1))]
    runs = {}
    for gate in ("decrease", "split_decrease"):
        for kind in ("numpy", "compiled"):
            filt = (SafetyFilter(s, d, gate=gate, gamma=0.5) if kind == "numpy"
                    else deploy.compile_filter(s, d, codegen=False, gate=gate, gamma=0.5))
            cls = SafeController if kind == "numpy" else deploy.DeployedController
            k = [0]
            ctrl = cls(filt, lambda x, p: (r0.V if k[0] == 0 else filt.candidate) + noise[k[0]])
            ctrl.reset(V1)
            x, acc = x1, []
            for k[0] in range(len(noise)):
                u = ctrl(x, None)
                acc.append(bool(ctrl.accepted))
                x = s.step(x, u)
            assert filt.memory.shape == (Decrease.memory_size if gate == "decrease" else 2,)
            runs[gate, kind] = acc, x
    ref_acc, ref_x = runs["decrease", "numpy"]
    assert any(ref_acc[1:]) and not all(ref_acc)  # the memory decides
    for key, (acc, x) in runs.items():
        assert acc == ref_acc, key
        np.testing.assert_allclose(x, ref_x, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------------------------------------------
# no gate logic outside the gate objects
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", ["safety/wrapper.py", "deploy/filter.py", "deploy/controller.py",
                                  "evaluation/closed_loop.py"])
def test_no_gate_logic_outside_the_gate_objects(path):
    """The filters, the controller loop and the closed loop never compare with a gate's name, and the old
    hand-carried bound (``cost_bound``) is gone: the gate objects decide, the filters keep the memory."""
    tree = ast.parse((SRC / path).read_text())
    names = set(gate_names())
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            consts = [c.value for c in [node.left, *node.comparators] if isinstance(c, ast.Constant)]
            assert not names & {c for c in consts if isinstance(c, str)}, (path, node.lineno)
        if isinstance(node, (ast.Name, ast.Attribute, ast.arg)):
            ident = getattr(node, "id", None) or getattr(node, "attr", None) or getattr(node, "arg", None)
            assert ident != "cost_bound", (path, node.lineno)
