"""The robust OCP as one description (issue #26): :class:`TubeProblem`'s row groups, the systems' declared bounds,
the problem built from its ingredients and its own config; no consumer assembles a row, a rollout or a shift
(an AST test); and the input-rate row kind, hard and soft, end to end on the double integrator through the
problem alone: the expert (both NLP formulations), the check, the compiled filter and the training loss."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from seqampc import design, systems
from seqampc.design.tube import ROW_KINDS, ProblemConfig, TubeIngredients, TubeProblem
from seqampc.errors import SeqampcError
from seqampc.expert import ExpertConfig, RobustNMPC
from seqampc.expert.feasibility import CONSTRAINT_TOL, check_decisions, check_sequences
from seqampc.safety import SafetyFilter
from seqampc.systems.bounds import Bound, resolve

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "seqampc"
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="module")
def di(design_cache):
    """The double integrator example and its design."""
    from conftest import solver_warnings_ignored

    systems.load_modules([str(EXAMPLES / "double_integrator.py")])
    s = systems.make("double_integrator")
    with solver_warnings_ignored():
        return s, design.get(s)


# ----------------------------------------------------------------------------------------------------------
# the description
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle"])
def test_the_default_problem_is_its_row_groups(name, get_design):
    s, d = systems.make(name), get_design(name)
    tp = TubeProblem.default(s, d)
    (path,) = tp.stage_groups
    assert (path.name, path.kind, path.labels, path.rows, path.soft) == (
        "path", "path", tuple(s.constraint_labels), tuple(range(s.n_g)), False)
    assert np.array_equal(path.rhs, -tp.stage_tightening) and not tp.has_rate
    assert np.array_equal(path.rhs_at(3), -d.tightening(3))  # bit for bit: g + c s_k <= 0 as g <= -c s_k
    kinds = [g.kind for g in tp.terminal_groups]
    assert all(k in ROW_KINDS for k in kinds)
    if s.terminal == "ellipsoid":
        (ell,) = tp.terminal_groups
        assert kinds == ["ellipsoid"] and ell.rhs == d.terminal_level and ell.tol_scale == max(1.0, ell.rhs)
    else:
        brake, rest = tp.terminal_groups
        assert kinds == ["braking", "rest"] and np.array_equal(brake.rhs, -d.terminal_tightening)
        assert rest.in_solver == (s.terminal_brake_steps == 0)
        rows = tp.terminal_rows(tp.numpy, s.default_initial_state(s.default_params()), s.default_params())
        assert [g.name for g, _, _ in rows] == ["braking"] * (s.terminal_brake_steps + 1) + ["rest"]
        assert [through for _, _, through in rows][1:-1] == [True] * s.terminal_brake_steps


def test_the_problem_is_built_from_its_ingredients(get_design):
    """The same problem from the finished design and from its bare ingredients; the design verifies with a
    problem of the ingredients it has (no draft design, no alpha = 0 design), and tube.py imports no design."""
    from seqampc.design import robust

    s, d = systems.make("kinematic_vehicle"), get_design("kinematic_vehicle")
    a, b = TubeProblem(s, d), TubeProblem(s, TubeIngredients.of(d))
    assert a.design is d and b.design is None
    for attr in ("stage_tightening", "terminal_tightening", "K_delta", "P"):
        assert np.array_equal(getattr(a, attr), getattr(b, attr)), attr
    assert a.terminal_level == b.terminal_level == d.terminal_level and a.identity() == b.identity()
    draft = robust._problem(s, {"K": d.K_delta, "c": d.c, "s": d.s, "s_inf": d.s_inf, "P_delta": d.P_delta},
                            d.P, d.K_f)
    assert draft.design is None and np.array_equal(draft.terminal_tightening, d.terminal_tightening)
    tree = ast.parse((SRC / "design" / "tube.py").read_text())
    imports = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert "seqampc.design.robust" not in imports  # not even under TYPE_CHECKING: the knot is gone
    src = ast.unparse(next(n for n in ast.parse((SRC / "design" / "verification.py").read_text()).body
                           if isinstance(n, ast.FunctionDef) and n.name == "_problem"))
    assert "RobustDesign(" not in src and "TubeIngredients(" in src


def test_problem_config_identity_and_the_expert_identity():
    assert ProblemConfig().identity() == {} and ProblemConfig().problem_is_default
    c = ProblemConfig(stage_margin=0.1, input_rate=(0.2,))
    assert c.identity() == {"stage_margin": 0.1, "input_rate": (0.2,)}
    assert ProblemConfig.from_identity({"backend": "ipopt", **c.identity()}) == c
    e = ExpertConfig(backend="ipopt", input_rate=(0.2,), input_rate_soft=True)
    ident = e.identity()
    assert list(ident)[:7] == [f.name for f in dataclasses.fields(ExpertConfig) if f.name not in e.PROBLEM_FIELDS]
    assert ident["input_rate_soft"] is True and "input_rate_weight" not in ident  # at its default: left out
    assert ExpertConfig.from_identity(ident) == e and e.problem_config() == ProblemConfig(input_rate=(0.2,),
                                                                                          input_rate_soft=True)
    assert "stage_margin" not in ExpertConfig().identity() and "input_rate" not in ExpertConfig().identity()
    for bad, word in (({"input_rate": (0.0,)}, "input_rate"), ({"input_rate_soft": True}, "input_rate_soft"),
                      ({"input_rate": (1.0,), "input_rate_soft": True, "input_rate_weight": 0.0}, "soft rate rows"),
                      ({"input_rate_weight": -1.0}, "input_rate_weight")):
        with pytest.raises(SeqampcError, match=word):
            ProblemConfig(**bad)
    with pytest.raises(SeqampcError, match="unknown field"):
        ExpertConfig.from_identity({"backend": "ipopt", "nope": 1})


# ----------------------------------------------------------------------------------------------------------
# declared bounds
# ----------------------------------------------------------------------------------------------------------
def _inferred_input_box(system, tp):
    """The input box read off the symbolic constraint Jacobians (the rows with one input at unit slope and
    nothing else), independent of the declarations."""
    x, u, p = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu), ca.SX.sym("p", system.n_p)
    g = system.casadi.g(x, u, p)
    lo, hi = np.full((tp.N, system.nu), -np.inf), np.full((tp.N, system.nu), np.inf)
    for j in range(system.n_g):
        Jx, Ju = ca.jacobian(g[j], ca.vertcat(x, p)), ca.jacobian(g[j], u)
        if Jx.nnz() or Ju.nnz() != 1 or not Ju.is_constant() or abs(abs(float(ca.DM(Ju).nz[0])) - 1) > 0:
            continue
        i = Ju.sparsity().get_col()[0]
        sgn = float(ca.DM(Ju).nz[0])
        b = -sgn * float(ca.Function("g", [x, u, p], [g[j]])(np.zeros(system.nx), np.zeros(system.nu),
                                                             np.zeros(system.n_p)))
        if sgn > 0:
            hi[:, i] = np.minimum(hi[:, i], b - tp.stage_tightening[:, j])
        else:
            lo[:, i] = np.maximum(lo[:, i], b + tp.stage_tightening[:, j])
    return lo, hi


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle", "dynamic_vehicle"])
def test_declared_bounds_give_the_input_box(name, get_design):
    s, d = systems.make(name), get_design(name)
    tp = TubeProblem.default(s, d)
    lo, hi = tp.input_bounds()
    want_lo, want_hi = _inferred_input_box(s, tp)  # exact values; the box's are rounded to 12 decimals
    np.testing.assert_allclose(lo, want_lo, rtol=0, atol=5e-13)
    np.testing.assert_allclose(hi, want_hi, rtol=0, atol=5e-13)
    assert np.isfinite(hi).sum() == np.isfinite(lo).sum() == s.nu * s.N  # every input is bounded
    assert {b.var for _, b in resolve(s)} == {"x", "u"}  # the state bounds are declared too


def test_a_wrong_bound_declaration_is_one_line(di):
    s, _ = di

    class Wrong(type(s)):
        def bounds(self):
            return (Bound("a<=max", "u", 0, True, 2 * self.a_max),)

    class Unknown(type(s)):
        def bounds(self):
            return (Bound("nope", "u", 0, True, 1.0),)

    for cls, word in ((Wrong, "the row is not"), (Unknown, "constraint label")):
        with pytest.raises(SeqampcError, match=word) as e:
            resolve(cls())
        assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------------------
# no row, rollout or shift outside the problem
# ----------------------------------------------------------------------------------------------------------
OWNERS = {"design/tube.py", "design/ingredients.py", "design/algebra.py"}
"""Where the rows, the rollout and the shift are written (ingredients.py: the problem's ingredients and row-group
record, split from tube.py; its ``TubeIngredients.input_tube`` multiplies ``K_delta`` for the rate
rows' tightening)."""
ROW_DATA = {"stage_tightening", "terminal_tightening", "terminal_level"}
"""The data a row is assembled from: read only by the design package (which defines and verifies them)."""
ROW_CALLS = {"braking", "shift_input", "constraints_torch"}
"""Calls that assemble terminal rows, the shift or the loss's rows by hand."""
CONTROLLER = {"applied_input", "apply_gain", "decision", "gain_decision", "terminal_input"}
LOOPS_ALLOWED = {
    ("expert/nlp.py", "add_ocp"): "multiple shooting: x_{k+1} are decision variables, the rows come from the "
                                  "problem's groups",
    ("evaluation/closed_loop.py", "simulate"): "the disturbed plant's closed loop, one applied input per step",
}


def _gain(node, aliases) -> bool:
    """Whether ``node`` is ``K_delta`` itself (an attribute or an alias; through ``.T``, an index or a
    ``np.asarray``/``ca.DM`` wrapper)."""
    while True:
        if isinstance(node, ast.Attribute) and node.attr == "T" or isinstance(node, ast.Subscript):
            node = node.value
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "asarray", "array", "DM", "as_tensor") and node.args:
            node = node.args[0]
        else:
            break
    return (isinstance(node, ast.Attribute) and node.attr == "K_delta") or (
        isinstance(node, ast.Name) and node.id in aliases)


def _names(node) -> set[str]:
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)} | {
        n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)}


def _called(node) -> set[str]:
    return {c.func.attr if isinstance(c.func, ast.Attribute) else getattr(c.func, "id", "")
            for c in ast.walk(node) if isinstance(c, ast.Call)}


def _functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def test_no_row_rollout_or_shift_is_assembled_outside_the_tube_problem():
    """Outside design/tube.py (and its algebras): no ``K_delta`` in arithmetic (a hand-written ``u = K x + v``,
    aliases included), no loop that steps the model under the tube or terminal controller (a rollout), no
    reading of the tightening or the terminal level outside the design package, and no hand-made braking rows
    or shift."""
    bad = []
    for f in sorted(SRC.rglob("*.py")):
        rel = f.relative_to(SRC).as_posix()
        if rel in OWNERS:
            continue
        tree = ast.parse(f.read_text())
        aliases = {"K_delta"}
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign):
                for t in node.targets:
                    elts = t.elts if isinstance(t, ast.Tuple) else [t]
                    vals = node.value.elts if isinstance(node.value, ast.Tuple) else [node.value] * len(elts)
                    aliases |= {e.id for e, v in zip(elts, vals) if isinstance(e, ast.Name) and _gain(v, aliases)}
        for node in ast.walk(tree):
            where = f"{rel}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.MatMult, ast.Mult)) and (
                    _gain(node.left, aliases) or _gain(node.right, aliases)):
                bad.append(f"{where}: K_delta in arithmetic ({ast.unparse(node)[:60]})")
            if isinstance(node, ast.Attribute) and node.attr in ROW_DATA and not rel.startswith("design/"):
                bad.append(f"{where}: reads {node.attr} (a row assembled outside the problem)")
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ROW_CALLS:
                bad.append(f"{where}: calls {node.func.attr}")
        for fn in _functions(tree):
            if (rel, fn.name) in LOOPS_ALLOWED:
                continue
            for loop in ast.walk(fn):
                if isinstance(loop, (ast.For, ast.While)):
                    calls = set().union(*(_called(s) for s in loop.body))
                    if "step" in calls and calls & CONTROLLER:
                        bad.append(f"{rel}:{loop.lineno}: {fn.name} rolls the model out under the controller")
    assert not bad, "\n".join(bad)


def test_the_ast_test_sees_what_it_forbids(tmp_path):
    """The rules of the test above, on hand-written offenders (so the test cannot pass vacuously)."""
    src = ("def roll(system, design, x, V):\n"
           "    K = design.K_delta\n"
           "    for k in range(V.shape[0]):\n"
           "        u = x @ K.T + V[k]\n"
           "        x = system.step(x, tp.terminal_input(la, x, p))\n"
           "    return tp.stage_tightening\n")
    tree = ast.parse(src)
    ops = [n for n in ast.walk(tree) if isinstance(n, ast.BinOp) and isinstance(n.op, ast.MatMult)]
    assert any(_gain(n.right, {"K_delta", "K"}) for n in ops)
    assert _gain(ast.parse("np.asarray(design.K_delta).T").body[0].value, set())
    loop = next(n for n in ast.walk(tree) if isinstance(n, ast.For))
    assert {"step", "terminal_input"} <= set().union(*(_called(s) for s in loop.body))
    assert any(isinstance(n, ast.Attribute) and n.attr in ROW_DATA for n in ast.walk(tree))


# ----------------------------------------------------------------------------------------------------------
# the input-rate rows, end to end on the double integrator
# ----------------------------------------------------------------------------------------------------------
X0, U_PREV, DELTA = np.array([0.2, 0.0]), np.array([0.0]), 0.1


def _rate_violation(tp, U, u_prev):
    """Largest ``|u_k - u_{k-1}| - (Delta - t_k)`` over the stages (``u_{-1} = u_prev``)."""
    (rate,) = [g for g in tp.stage_groups if g.kind == "rate"]
    prev = np.concatenate([u_prev[None], U[:-1]])
    return float((np.abs(U - prev) - rate.rhs[:, : U.shape[1]]).max())


@pytest.mark.parametrize("backend", ["fatrop", "ipopt"])
def test_hard_rate_rows_bind_the_expert(di, backend):
    s, d = di
    plain = RobustNMPC(s, d, ExpertConfig(backend=backend), codegen=False).solve(X0)
    mpc = RobustNMPC(s, d, ExpertConfig(backend=backend, input_rate=(DELTA,)), codegen=False)
    tp = mpc.problem
    assert tp.has_rate and not tp.is_default and tp.identity()["input_rate"] == (DELTA,)
    (rate,) = [g for g in tp.stage_groups if g.kind == "rate"]
    assert rate.labels == ("da<=rate", "da>=-rate") and rate.rhs[0].tolist() == [DELTA, DELTA]
    assert np.all(np.diff(rate.rhs[:, 0]) <= 0) and rate.rhs[-1, 0] < DELTA  # tightened by the growing tube
    assert _rate_violation(tp, plain.U, U_PREV) > 0.3  # not vacuous: the design's expert jumps
    r = mpc.solve(X0, u_prev=U_PREV)
    assert r.feasible and r.cost > plain.cost
    assert _rate_violation(tp, r.U, U_PREV) <= -mpc.config.backoff + 1e-7  # the back-off, to solver tolerance
    assert abs(r.U[0, 0] - U_PREV[0]) == pytest.approx(DELTA - mpc.config.backoff, abs=1e-7)  # active
    free = mpc.solve(X0)  # no previous input: no row at stage 0
    assert free.feasible and abs(free.U[0, 0]) > DELTA and _rate_violation(tp, free.U, free.U[0]) <= 0
    # the closed loop hands each step's applied input on as the next previous input
    steps = mpc.closed_loop(X0, steps=4, u_prev=U_PREV)
    U = np.array([r.U[0] for r in steps])
    assert all(r.feasible for r in steps)
    assert np.abs(np.diff(np.concatenate([U_PREV[None], U]), axis=0)).max() <= DELTA


def test_both_nlp_formulations_solve_the_rate_problem_alike(di):
    """The lifted formulation (built by the same row builder; here with uncompiled functions) and the Opti one
    give the same solution, with and without rate rows."""
    from seqampc.expert import nlp

    s, d = di
    for extra in ({}, {"input_rate": (DELTA,)}, {"input_rate": (DELTA,), "input_rate_soft": True}):
        cfg = ExpertConfig(backend="ipopt", hessian="gauss_newton", **extra)
        a, b = RobustNMPC(s, d, cfg, codegen=False), RobustNMPC(s, d, cfg, codegen=False)
        b._lifted, b._sizes = nlp.build_lifted(b.problem, b.config, s.casadi.step, lambda fns: fns)
        ra, rb = a.solve(X0, u_prev=U_PREV), b.solve(X0, u_prev=U_PREV)
        assert ra.feasible and rb.feasible, extra
        np.testing.assert_allclose(rb.U, ra.U, atol=1e-7)
        assert rb.cost == pytest.approx(ra.cost, rel=1e-8)


def test_soft_rate_rows_are_priced(di):
    """Soft rows: the expert may violate them, a larger quadratic weight buys a smaller violation, a large linear
    weight none (an exact penalty: the hard problem's solution); the check and the loss add ``z_l sum s + Z_l
    sum s^2`` of the violation ``s`` to the cost (exactly: the cost grows with the violation)."""
    from seqampc.training.feasibility import FeasibilityPenalty

    s, d = di
    hard = RobustNMPC(s, d, ExpertConfig(input_rate=(DELTA,)), codegen=False).solve(X0, u_prev=U_PREV)
    viol = []
    for wl, wq in ((0.0, 1.0), (0.0, 10.0), (0.0, 1000.0), (100.0, 0.0)):
        mpc = RobustNMPC(s, d, ExpertConfig(input_rate=(DELTA,), input_rate_soft=True, input_rate_weight=wl,
                                            input_rate_weight_quad=wq), codegen=False)
        assert mpc.config.backend == "ipopt"  # auto: IPOPT for soft rows
        r = mpc.solve(X0, u_prev=U_PREV)
        assert r.feasible and r.status == "success"  # a soft row is no admissibility condition
        viol.append(_rate_violation(mpc.problem, r.U, U_PREV))
    assert viol[0] > viol[1] > viol[2] > 0 >= viol[3] and viol[0] > 0.05
    assert r.cost == pytest.approx(hard.cost, rel=1e-4)  # the hard solution, up to its back-off of 1e-5
    tp = TubeProblem(s, d, ProblemConfig(input_rate=(DELTA,), input_rate_soft=True, input_rate_weight=3.0,
                                         input_rate_weight_quad=2.0))
    U = r.U[None] + np.linspace(0, 0.4, 6)[:, None, None] * (np.arange(s.N) % 2)[None, :, None]  # zig-zags
    plain = check_sequences(s, d, X0, U, problem=TubeProblem.default(s, d))
    soft = check_sequences(s, d, X0, U, problem=tp, u_prev=U_PREV)
    (rate,) = [g for g in tp.stage_groups if g.kind == "rate"]
    prev = np.concatenate([np.broadcast_to(U_PREV, (len(U), 1, 1)), U[:, :-1]], axis=1)
    excess = np.maximum(np.concatenate([U - prev, prev - U], axis=-1) - rate.rhs, 0.0)
    want = plain.cost + 3.0 * excess.sum(axis=(1, 2)) + 2.0 * (excess ** 2).sum(axis=(1, 2))
    np.testing.assert_allclose(soft.cost, want, rtol=1e-12)
    assert np.all(np.diff(soft.cost - plain.cost) > 0) and np.array_equal(soft.feasible, plain.feasible)
    pen = FeasibilityPenalty(s, d, "u", (0.0, 0.0, 1.0), problem=tp)
    t = torch.tensor(U)
    x = torch.tensor(np.broadcast_to(X0, (len(U), s.nx)).copy())
    J = pen._cost(*pen.rollout(x, t, None), x.new_zeros(len(U), 0), torch.tensor(np.broadcast_to(U_PREV, (len(U), 1))))
    np.testing.assert_allclose(J.numpy(), soft.cost, rtol=1e-12)


def test_the_check_the_filter_and_the_loss_see_the_rate_rows(di):
    """A proposal that violates only the rate rows: the check and the compiled filter of the rate problem reject
    it, the design's problem accepts it; the loss's stage hinge is positive exactly when a rate row is
    violated."""
    from seqampc.deploy.filter import compile_filter
    from seqampc.training.feasibility import FeasibilityPenalty

    s, d = di
    mpc = RobustNMPC(s, d, ExpertConfig(input_rate=(DELTA,)), codegen=False)
    tp, tp0 = mpc.problem, TubeProblem.default(s, d)
    r = mpc.solve(X0, u_prev=U_PREV)
    jumps = np.linspace(0.0, 0.1, 11)
    V = r.V[None] + jumps[:, None, None] * (np.arange(s.N) == 4)[None, :, None]  # one input moved
    X0b = np.broadcast_to(X0, (len(V), s.nx))
    chk = check_decisions(s, d, X0b, V, problem=tp, u_prev=U_PREV, project=True)
    chk0 = check_decisions(s, d, X0b, V, problem=tp0, project=True)
    rate_viol = np.array([_rate_violation(tp, U, U_PREV) for U in chk.U])
    violated = rate_viol > CONSTRAINT_TOL
    assert violated.any() and not violated.all() and np.all(chk0.state_ok)
    assert np.array_equal(chk.state_ok, ~violated)
    f, f0 = compile_filter(s, d, codegen=False, problem=tp), compile_filter(s, d, codegen=False)
    Vc = mpc.shift(r)[1]
    for Vi, bad in zip(V, violated):
        assert bool(f.select(X0, Vc, Vi).state_fail) == bad and not f0.select(X0, Vc, Vi).state_fail
    # the previous input reaches the filter's stage-0 row (raw(u_prev=)); none given: no row at stage 0
    state = lambda out: bool(out[3].item())  # noqa: E731 - the "state_ok" output
    assert state(f.raw(X0, Vc, r.V, u_prev=U_PREV)) and not state(f.raw(X0, Vc, r.V, u_prev=U_PREV + 0.5))
    assert state(f.raw(X0, Vc, r.V)) and f.has_rate and not f0.has_rate
    assert not check_decisions(s, d, X0, r.V, problem=tp, u_prev=U_PREV + 0.5).state_ok
    # the episode remembers the input it applied: the next step's stage-0 rate row sees it (both filters)
    nf = SafetyFilter(s, d, problem=tp)
    for filt in (f, nf):
        filt.reset(Vc, u_prev=U_PREV + 0.5)
        assert filt.step(X0, r.V).state_fail  # r.V's first input jumps from U_PREV + 0.5
        filt.reset(Vc, u_prev=U_PREV)
        st = filt.step(X0, r.V)
        assert st.accepted and not st.state_fail and np.array_equal(filt.u_prev, st.u)
        assert not filt.select(X0, Vc, r.V, u_prev=U_PREV).state_fail
        assert filt.select(X0, Vc, r.V, u_prev=U_PREV + 0.5).state_fail
    assert bool(nf.select(X0, Vc, r.V, u_prev=np.full(1, np.nan)).state_fail) == bool(
        f.select(X0, Vc, r.V, u_prev=np.full(1, np.nan)).state_fail) is False  # NaN: no previous input
    # the loss: positive exactly when violated
    pen = FeasibilityPenalty(s, d, "v", (1.0, 0.0, 0.0), problem=tp, project=False)
    for Vi, ok, U in zip(V, chk.feasible, chk.U):
        h = pen.parts(torch.tensor(X0[None]), torch.tensor(Vi[None]), None, u_prev=torch.tensor(U_PREV[None]))
        assert (float(h["stage"]) > 0) == (_rate_violation(tp, U, U_PREV) > 0)
        assert bool(h["feasible"][0]) == bool(ok)


def test_rate_rows_on_a_stop_set_system():
    """Any system: the stop-set example (braking rollout, scenario parameter) takes the rate rows too."""
    from conftest import solver_warnings_ignored

    systems.load_modules([str(EXAMPLES / "point_mass_stop.py")])
    s = systems.make("point_mass_stop")
    with solver_warnings_ignored():
        d = design.get(s)
    p = s.default_params()
    x0 = s.default_initial_state(p)
    plain = RobustNMPC(s, d, codegen=False).solve(x0, p)
    delta = 0.5 * float(np.abs(np.diff(np.concatenate([[0.0], plain.U[:, 0]]))).max())
    mpc = RobustNMPC(s, d, ExpertConfig(input_rate=(delta,)), codegen=False)
    r = mpc.solve(x0, p, u_prev=[0.0])
    assert plain.feasible and r.feasible
    assert _rate_violation(mpc.problem, r.U, np.zeros(1)) <= 0 < _rate_violation(mpc.problem, plain.U, np.zeros(1))
