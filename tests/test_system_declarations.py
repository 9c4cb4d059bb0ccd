"""Systems describe themselves: the declarations other stages read (position indices, stopped set, evaluation
duration, target tolerance, constraint scales, start state), no system name or constraint label tested outside
``systems/``, and a user system with a safe-stop terminal set (examples/point_mass_stop.py) through
design -> expert -> generate -> train -> evaluate."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import solver_warnings_ignored

from seqampc import cli, data, design, systems
from seqampc.errors import DesignInfeasibleError, SeqampcError
from seqampc.evaluation.evaluate import default_duration, default_target_tolerance

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
BENCHMARKS = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")

pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")


@pytest.fixture(scope="module")
def pm():
    """The stop-type example, loaded as `--module examples/point_mass_stop.py` would."""
    systems.load_modules([str(EXAMPLES / "point_mass_stop.py")])
    return systems.make("point_mass_stop")


def run_cli(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


# ----------------------------------------------------------------------------------------------------------
# declarations and their defaults
# ----------------------------------------------------------------------------------------------------------
def test_benchmarks_declare_what_the_other_stages_need():
    # the evaluation lengths and tolerances the benchmarks always had (they were keyed by name before)
    expect = {"quadcopter": (6.0, 0.1, (0, 1, 2), ()), "kinematic_vehicle": (8.0, 0.2, (0, 1), (3,)),
              "dynamic_vehicle": (8.0, 0.2, (0, 1), (3, 6))}
    for name, (duration, tol, pos, stop) in expect.items():
        s = systems.make(name)
        assert (default_duration(s), default_target_tolerance(s)) == (duration, tol), name
        assert (s.position_indices, s.stop_states) == (pos, stop), name
        assert [s.state_units[i] for i in pos] == ["m"] * len(pos)  # the position indices are positions
        x = np.random.default_rng(0).normal(size=(5, s.nx))
        xs = s.project_stopped(x)
        assert np.all(xs[:, list(stop)] == 0)
        np.testing.assert_array_equal(np.delete(xs, list(stop), axis=1), np.delete(x, list(stop), axis=1))
        if s.terminal == "stop":  # a projected state satisfies the stop equalities h(x) = 0
            assert np.all(s.terminal_equalities(xs, s.default_params()) == 0)
    # the start states `seqampc solve` used before (quadcopter offset, the vehicles' start window centre)
    q, k = systems.make("quadcopter"), systems.make("kinematic_vehicle")
    np.testing.assert_array_equal(cli._sample_start(q)[0], [-0.4, 0.3, -0.3] + [0.0] * 7)
    assert cli._sample_start(q)[1] is None
    np.testing.assert_array_equal(cli._sample_start(k)[0], k.start)
    np.testing.assert_array_equal(cli._sample_start(k)[1], k.default_params())


def test_constraint_scales_default_to_the_set_point_slack():
    for name in BENCHMARKS:
        s = systems.make(name)
        p0 = s.default_params() if s.n_p else None
        xr, ur = s.reference(p0)
        slack = np.maximum(-s.constraints(xr, ur, p0), 1e-3)
        scale = s.constraint_scales()
        assert scale.shape == (s.n_g,) and np.all(scale > 0)
        obstacles = [j for j, lab in enumerate(s.constraint_labels) if lab.startswith("obstacle")]
        np.testing.assert_array_equal(np.delete(scale, obstacles), np.delete(slack, obstacles))
        assert np.all(scale[obstacles] == s.r_safe) if obstacles else name == "quadcopter"
    assert np.all(systems.make("kinematic_vehicle", r_safe=0.7).constraint_scales()[-2:] == 0.7)


def test_user_systems_get_the_defaults(pm):
    systems.load_modules([str(EXAMPLES / "double_integrator.py")])
    di = systems.make("double_integrator")
    assert (default_duration(di), default_target_tolerance(di), di.position_indices, di.stop_states) == (
        5.0, 0.1, (), ())
    xr, _ = di.reference()
    first = di.sample_initial_states(np.random.default_rng(0), 1)[0]
    np.testing.assert_allclose(di.default_initial_state(), 0.5 * (xr + first), rtol=0, atol=0)
    np.testing.assert_allclose(di.constraint_scales(), [1, 1, 1, 1, 1, 1])  # box of half-widths 1 about 0
    # the stop example declares its own
    assert (default_duration(pm), default_target_tolerance(pm)) == (3.0, 0.05)
    np.testing.assert_array_equal(pm.project_stopped([[0.3, -0.2]]), [[0.3, 0.0]])


def test_register_checks_the_declarations(pm):
    import dataclasses
    from typing import ClassVar

    base = type(pm)
    cases = {"position_indices": ((0, 2), "position_indices must be a tuple of state indices in [0, 2)"),
             "stop_states": ([1], "stop_states must be a tuple of state indices"),
             # the declarations of before the settings objects: refused, naming where they live now
             "eval_duration": (3.0, "eval_duration is no longer read; declare evaluation = "
                                    "EvaluationSettings(duration=...)"),
             "target_tolerance": (0.1, "target_tolerance is no longer read; declare evaluation = "
                                       "EvaluationSettings(target_tolerance=...)"),
             "preferred_backend": ("ipopt", "preferred_backend is no longer read; declare solver_hints = "
                                            "SolverHints(backend=...)"),
             "evaluation": (0.1, "evaluation must be a class attribute EvaluationSettings(...)"),
             "solver_hints": (None, "solver_hints must be a class attribute SolverHints(...)")}
    for attr, (value, match) in cases.items():
        bad = dataclasses.make_dataclass(f"Bad_{attr}", [(attr, ClassVar, value)], bases=(base,), frozen=True,
                                         namespace={"name": f"bad_{attr}"})
        with pytest.raises(SeqampcError, match=re.escape(match)) as err:
            systems.register(f"bad_{attr}", bad)
        assert "\n" not in str(err.value) and f"bad_{attr}" not in systems.names()

    @dataclasses.dataclass(frozen=True)
    class NoStopStates(base):  # stop-type without stop_states or project_stopped: the design cannot verify it
        stop_states: ClassVar[tuple[int, ...]] = ()

    with pytest.raises(SeqampcError, match="stop_states or project_stopped"):
        systems.register("no_stop_states", NoStopStates)


# ----------------------------------------------------------------------------------------------------------
# acceptance: no stage outside systems/ tests a system's name or a constraint's label
# ----------------------------------------------------------------------------------------------------------
# the report's paper data names the paper's systems; the study presets choose the systems to run
NAMES_ALLOWED = {"evaluation/report/paper.py", "study/presets.py"}


def _code_strings(tree):
    """String constants of a module that are not docstrings, and the string arguments of startswith/endswith."""
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    consts = [n for n in ast.walk(tree)
              if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs]
    affix = [a for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
             and n.func.attr in ("startswith", "endswith") for a in n.args
             if isinstance(a, ast.Constant) and isinstance(a.value, str)]
    return consts, affix


def test_no_stage_outside_systems_tests_system_names_or_constraint_labels():
    src = ROOT / "src" / "seqampc"
    labels = set()
    for name in BENCHMARKS:
        labels |= set(systems.make(name).constraint_labels)
        labels |= set(systems.make(name, preset="wall").constraint_labels) if name == "quadcopter" else set()
    assert {"v>=min", "obstacle1", "x1<=wall"} <= labels
    found = []
    for f in sorted(src.rglob("*.py")):
        rel = f.relative_to(src).as_posix()
        if rel.startswith("systems/"):
            continue
        consts, affix = _code_strings(ast.parse(f.read_text()))
        found += [f"{rel}:{c.lineno} label {c.value!r}" for c in consts if c.value in labels]
        found += [f"{rel}:{c.lineno} name {c.value!r}" for c in consts
                  if c.value in BENCHMARKS and rel not in NAMES_ALLOWED]
        found += [f"{rel}:{a.lineno} {a.value!r} tests a label's prefix or suffix" for a in affix
                  if any(lab.startswith(a.value) or lab.endswith(a.value) for lab in labels)]
    assert not found, found
    # the scan sees what it looks for: the old design's label test and the report's names
    consts, affix = _code_strings(ast.parse('if lab.startswith("obstacle") or lab == "v>=min": pass'))
    assert [c.value for c in consts] == ["obstacle", "v>=min"] and [a.value for a in affix] == ["obstacle"]
    consts, _ = _code_strings(ast.parse((src / "evaluation" / "report" / "paper.py").read_text()))
    assert "quadcopter" in {c.value for c in consts}


# ----------------------------------------------------------------------------------------------------------
# a user system with a safe-stop terminal set
# ----------------------------------------------------------------------------------------------------------
def test_design_of_the_stop_type_user_system(pm, design_cache):
    with solver_warnings_ignored():
        d = design.get(pm)
    assert d.terminal == "stop" and d.rho < 1 and d.constraint_labels == pm.constraint_labels
    np.testing.assert_array_equal(d.K_f, np.zeros((1, 2)))
    np.testing.assert_array_equal(d.P, design.DesignConfig().stop_cost_scale * pm.Q)
    thr = d.margin_thresholds()
    for k in ("contraction_margin", "stop_set_equality_margin", "stop_set_motion_margin",
              "stop_set_constraint_margin"):
        assert d.verification[k] >= thr[k], k
    assert d.verification["stop_set_constraint_margin"] >= design.DesignConfig().min_margin > 0
    # linear constraints: c_j = ||P_delta^-1/2 (grad_x g_j + K_delta^T grad_u g_j)|| exactly
    w, V = np.linalg.eigh(d.P_delta)
    Phi = (V / np.sqrt(w)) @ V.T
    G = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0], [0, 0]], float) + np.outer([0, 0, 0, 0, 1, -1],
                                                                                        d.K_delta[0])
    np.testing.assert_allclose(d.c, np.linalg.norm(G @ Phi, axis=1), rtol=1e-9)


def test_a_stopped_set_point_outside_the_tightened_constraints_is_refused(pm, tmp_path):
    # v_min = 0: any tightening of "speed>=min" makes the stopped state (v = 0) inadmissible; the design says
    # so naming the system's own label (it knows nothing of speeds)
    s = pm.replace(v_min=0.0)
    with solver_warnings_ignored(), pytest.raises(DesignInfeasibleError) as err:
        design.get(s, design.DesignConfig(n_verify=500, n_grid=8), directory=tmp_path)
    msg = str(err.value)
    assert msg.startswith("point_mass_stop: the stopped set point violates the tightened constraints")
    assert "speed>=min (" in msg and "speed<=max" not in msg and "\n" not in msg
    assert "lower the disturbance bound" in msg and not list(tmp_path.glob("*.json"))


def test_stop_type_user_system_end_to_end(pm, tmp_path, design_cache, capsys):
    """design -> expert -> generate (train/val/test) -> train (2 epochs) -> evaluate, all in this process."""
    from seqampc.expert import RobustNMPC

    with solver_warnings_ignored():
        d = design.get(pm)
        x0, p = cli._sample_start(pm)
        first = pm.sample_initial_states(np.random.default_rng(0), 1, p)[0]
        np.testing.assert_array_equal(x0, 0.5 * (pm.reference(p)[0] + first))  # the System default
        r = RobustNMPC(pm, d).solve(x0, p)
        assert r.feasible and r.X.shape == (pm.N + 1, 2)
        assert abs(r.X[-1, 1]) <= pm.Ts * (pm.a_max - d.c[4] * d.s[-1]) + 1e-7  # the terminal brake is admissible
        # the safe stop: the hold input from x_N stops the mass
        assert abs(pm.step(r.X[-1], pm.hold_input(r.X[-1], p), p)[1]) < 1e-12
        for split, n in (("train", 64), ("val", 24), ("test", 24)):
            data.generate(pm, n, tmp_path / split, split=split, workers=1, chunk_size=16, progress=False)
    ds = data.open_dataset(tmp_path / "train")
    assert len(ds) == 64 and ds.system == pm and ds.verify().all()
    P = np.asarray(ds.p[:])
    assert P.shape == (64, 1) and np.abs(P).max() <= pm.target_range and np.unique(P).size > 1  # scenarios vary

    run = tmp_path / "run"
    rc, out, err = run_cli(capsys, "train", "--data", tmp_path / "train", "--val", tmp_path / "val", "--policy",
                           "mlp", "--out", run, "--epochs", 2, "--quiet")
    assert rc == 0, err
    ev = tmp_path / "eval"
    rc, out, err = run_cli(capsys, "evaluate", "--run", run, "--data", tmp_path / "test", "--out", ev, "--rollouts",
                           8, "--open-loop-points", 16, "--expert-rollouts", 2, "--no-figures", "--quiet")
    assert rc == 0, err
    m = json.loads((ev / "metrics.json").read_text())
    cl = m["closed_loop"]
    assert m["system"] == "point_mass_stop" and cl["n"] == 8
    assert cl["duration_s"] == pm.evaluation.duration and cl["steps"] == round(pm.evaluation.duration / pm.Ts)
    assert cl["wrapped_safe_pct"] == 100.0  # the wrapper keeps every rollout safe
    assert set(cl["wrapped_violations_pct"]) == set(pm.constraint_labels) | {"non_finite"}
    assert all(v == 0.0 for v in cl["wrapped_violations_pct"].values())
    assert cl["expert"]["n"] == 2 and cl["expert"]["safe_pct"] == 100.0
    assert m["open_loop"]["n"] == 16


def test_the_growth_fallback_note_quotes_the_system_s_reason(pm, tmp_path):
    import dataclasses
    from typing import ClassVar

    @dataclasses.dataclass(frozen=True)
    class NoContraction(type(pm)):  # declares that no contraction rate < 1 exists: the design grows the tube
        no_contraction_reason: ClassVar[str] = "a reason only this system knows"

        def contraction_rates(self):
            return ()

    cfg = design.DesignConfig(n_verify=500, n_grid=8)
    with solver_warnings_ignored():
        d = design.compute_design(NoContraction(), cfg)
    assert d.rho >= 1 and np.isinf(d.s_inf)
    assert any("exists over the operating region (a reason only this system knows); the smallest" in n
               for n in d.notes), d.notes
    @dataclasses.dataclass(frozen=True)
    class Silent(NoContraction):  # no reason given: the note says nothing about why
        no_contraction_reason: ClassVar[str] = ""

    with solver_warnings_ignored():
        bare = design.compute_design(Silent(), cfg)
    assert any("exists over the operating region; the smallest" in n for n in bare.notes), bare.notes
    kin = systems.make("kinematic_vehicle")  # the benchmark's note is the one its designs always carried
    assert kin.no_contraction_reason == "at standstill the lateral position cannot be influenced"
