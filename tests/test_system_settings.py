"""What a system declares beyond its model lives in typed settings (``System.evaluation``: EvaluationSettings with
the AnchorProtocol, ``System.solver_hints``: SolverHints), validated on construction; moving them there changed
no config: ``config_dict()`` (key for key, in order) and ``config_hash()`` of every system and preset are pinned in
``tests/data/system_configs.json`` (written from the code before the move). The policy kinds come from one
torch-free registry (``seqampc.policies.kinds``)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from seqampc import systems
from seqampc.errors import SeqampcError
from seqampc.systems import AnchorProtocol, EvaluationSettings, SolverHints, System

ROOT = Path(__file__).resolve().parents[1]
PINS = ROOT / "tests" / "data" / "system_configs.json"
EXAMPLES = ("double_integrator", "point_mass_stop")


@pytest.fixture(scope="module")
def with_examples():
    systems.load_modules([str(ROOT / "examples" / f"{name}.py") for name in EXAMPLES])


# ----------------------------------------------------------------------------------------------------------
# identity: every system and preset builds exactly the config it built before
# ----------------------------------------------------------------------------------------------------------
def test_config_dict_and_hash_of_every_system_and_preset_are_pinned(with_examples):
    pins = json.loads(PINS.read_text())
    built = {}
    for name in systems.names():
        for preset in [None, *sorted(systems.PRESETS)]:
            key = name if preset is None else f"{name}/{preset}"
            s = systems.make(name, preset=preset)
            built[key] = s
            cfg = json.loads(json.dumps(s.config_dict()))  # as written to a dataset, design or run
            assert list(cfg.items()) == list(pins[key]["config_dict"].items()), key  # same keys, same order
            assert s.config_hash() == pins[key]["config_hash"], key
    assert sorted(built) == sorted(pins)  # no system or preset left unpinned
    # a stored config rebuilds the same system, with the flat keys it always had
    reach = built["kinematic_vehicle/reach"]
    assert reach.config_dict()["eval_duration"] == 6.0 and reach.evaluation.duration == 6.0
    assert systems.from_config(reach.config_dict()) == reach


def test_no_setting_is_part_of_the_config():
    s = systems.make("kinematic_vehicle")
    assert not {"evaluation", "solver_hints", "anchor", "target_tolerance"} & set(s.config_dict())
    assert "eval_duration" not in s.config_dict()  # the default 8 s: a sampling field, out at its default
    longer = systems.make("kinematic_vehicle", eval_duration=12.0)  # the old flat key still sets it
    assert longer.evaluation.duration == 12.0 and longer.config_hash() == s.config_hash()
    assert list(longer.config_dict())[2] == "eval_duration"  # where it always was: before N


# ----------------------------------------------------------------------------------------------------------
# the settings: values of the benchmarks, defaults, validation
# ----------------------------------------------------------------------------------------------------------
def test_the_benchmarks_settings():
    q, k, d = (systems.make(n) for n in ("quadcopter", "kinematic_vehicle", "dynamic_vehicle"))
    assert q.evaluation == EvaluationSettings(duration=6.0, target_tolerance=0.1, target_unit="m",
                                              anchor=AnchorProtocol(batch_size=6250))
    assert q.evaluation.anchor == AnchorProtocol("", "unshifted", ("input", "state", "scenario"), 6250)
    for v in (k, d):
        assert (v.evaluation.duration, v.evaluation.target_tolerance, v.evaluation.target_unit) == (8.0, 0.2, "m")
        assert v.evaluation.anchor == AnchorProtocol("anchor", "proposal", ("input",), 1000)
    assert systems.make("dynamic_vehicle", preset="reach").evaluation.duration == 6.0
    assert d.solver_hints == SolverHints("ipopt", "gauss_newton", 1e-6)
    assert q.solver_hints == k.solver_hints == System.solver_hints == SolverHints("fatrop", "exact", 1e-8)
    assert System.evaluation == EvaluationSettings(5.0, 0.1, None, AnchorProtocol())


def test_the_expert_and_the_trainer_read_them(get_design):
    from seqampc.expert import ExpertConfig, RobustNMPC
    from seqampc.training.loop import paper_batch

    dyn = systems.make("dynamic_vehicle")
    cfg = RobustNMPC(dyn, get_design("dynamic_vehicle"), ExpertConfig()).config
    assert (cfg.backend, cfg.hessian, cfg.tol) == ("ipopt", "gauss_newton", 1e-6)
    assert (paper_batch("quadcopter"), paper_batch("kinematic_vehicle"), paper_batch("dynamic_vehicle")) == (
        6250, 1000, 1000)


BAD = [
    (EvaluationSettings, {"duration": 0.0},
     "EvaluationSettings: duration must be a positive finite number [s]; got 0.0"),
    (EvaluationSettings, {"duration": float("inf")}, "EvaluationSettings: duration must be a finite number; got inf"),
    (EvaluationSettings, {"target_tolerance": -0.1},
     "EvaluationSettings: target_tolerance must be a positive finite number; got -0.1"),
    (EvaluationSettings, {"target_unit": 3}, "EvaluationSettings: target_unit must be"),
    (EvaluationSettings, {"anchor": "anchor"}, "EvaluationSettings: anchor must be an AnchorProtocol; got str"),
    (AnchorProtocol, {"first_candidate": "auto"},
     "AnchorProtocol: first_candidate must be one of shifted, unshifted, proposal; got 'auto'"),
    (AnchorProtocol, {"check_kinds": ("input", "obstacle")},
     "AnchorProtocol: check_kinds must be a tuple of input, state, scenario; got ('input', 'obstacle')"),
    (AnchorProtocol, {"batch_size": 0}, "AnchorProtocol: batch_size must be a positive integer; got 0"),
    (AnchorProtocol, {"batch_size": 10.5}, "AnchorProtocol: batch_size must be an integer"),
    (SolverHints, {"backend": "acados"}, "SolverHints: backend must be one of fatrop, ipopt; got 'acados'"),
    (SolverHints, {"hessian": "bfgs"}, "SolverHints: hessian must be one of exact, gauss_newton; got 'bfgs'"),
    (SolverHints, {"tol": 1.0}, "SolverHints: tol must be in (0, 1); got 1.0"),
]


@pytest.mark.parametrize("cls, kwargs, message", BAD, ids=[f"{c.__name__}-{next(iter(k))}" for c, k, _ in BAD])
def test_bad_settings_are_one_line(cls, kwargs, message):
    with pytest.raises(SeqampcError, match="^" + re.escape(message)) as err:
        cls(**kwargs)
    assert "\n" not in str(err.value)


def test_the_settings_choices_are_the_experts_and_the_evaluations():
    from seqampc.evaluation.evaluate import FIRST_CANDIDATES
    from seqampc.expert.nmpc import BACKENDS, HESSIANS
    from seqampc.systems import settings

    assert set(settings.ANCHOR_FIRST_CANDIDATES) == set(FIRST_CANDIDATES) - {"auto"}
    assert (settings.EXPERT_BACKENDS, settings.EXPERT_HESSIANS) == (BACKENDS, HESSIANS)


def test_a_system_with_its_own_evaluation_property_is_checked_when_built(with_examples):
    import dataclasses
    from typing import ClassVar

    base = type(systems.make("double_integrator"))

    @dataclasses.dataclass(frozen=True)
    class Timed(base):
        name: ClassVar[str] = "timed_integrator"
        eval_duration: float = 2.0

        @property
        def evaluation(self):
            return EvaluationSettings(duration=self.eval_duration) if self.eval_duration > 1 else "none"

    systems.register(Timed.name, Timed)
    assert systems.make(Timed.name).evaluation.duration == 2.0
    assert systems.make(Timed.name, eval_duration=3.0).config_dict()["eval_duration"] == 3.0
    with pytest.raises(SeqampcError, match="^system timed_integrator: evaluation must be a EvaluationSettings; "
                                           "got str$"):
        systems.make(Timed.name, eval_duration=0.5)

    @dataclasses.dataclass(frozen=True)
    class Unread(base):  # a config field eval_duration that nothing reads
        name: ClassVar[str] = "unread_integrator"
        eval_duration: float = 2.0

    with pytest.raises(SeqampcError, match="config field eval_duration is not read; define evaluation as a "
                                           "property"):
        systems.register(Unread.name, Unread)


def test_obstacle_distance_is_declared_by_every_system(with_examples):
    q, k = systems.make("quadcopter"), systems.make("kinematic_vehicle")
    X = np.zeros((3, 5, q.nx))
    assert q.obstacle_distance(X, None) is None and systems.make("double_integrator").obstacle_distance(X, None) is None
    p = k.default_params()
    d = k.obstacle_distance(np.tile(k.start, (4, 1)), p)
    assert d.shape == (4,) and np.all(d > 0)  # the start window's centre is clear of the default obstacles


def test_system_public_members_hold_no_evaluation_protocol():
    public = {n for n in dir(System) if not n.startswith("_")}
    assert {"evaluation", "solver_hints", "obstacle_distance"} <= public
    assert not public & set(systems.settings.MOVED)  # eval_duration, target_tolerance, anchor_*, preferred_*


# ----------------------------------------------------------------------------------------------------------
# module sizes (issue #27: no module over 600 lines in src/)
# ----------------------------------------------------------------------------------------------------------
def test_every_module_of_the_package_is_under_600_lines():
    paths = sorted((ROOT / "src" / "seqampc").rglob("*.py"))
    assert len(paths) > 50  # the whole package, subpackages included
    long = {str(p.relative_to(ROOT)): n for p in paths if (n := len(p.read_text().splitlines())) >= 600}
    assert not long, f"split these modules: {long}"


# ----------------------------------------------------------------------------------------------------------
# the policy kinds
# ----------------------------------------------------------------------------------------------------------
def test_the_policy_kinds_come_from_one_torch_free_registry():
    code = ("import sys\n"
            "from seqampc.policies.kinds import KIND_NAMES, POLICY_LABELS\n"
            "from seqampc import policies\n"
            "import seqampc.training.command, seqampc.training.loop\n"
            "print(KIND_NAMES, POLICY_LABELS, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "('mlp', 'rnn') {'mlp': 'AMPC', 'rnn': 'Seq-AMPC'} False", out.stderr
    from seqampc import policies
    from seqampc.evaluation.evaluate import POLICY_LABELS
    from seqampc.policies.mlp import MLPConfig, MLPPolicy
    from seqampc.policies.rnn import RNNConfig, RNNPolicy
    from seqampc.training.loop import TrainConfig

    assert policies.KINDS == {"mlp": (MLPConfig, MLPPolicy), "rnn": (RNNConfig, RNNPolicy)}
    assert policies.RNNConfig is RNNConfig and POLICY_LABELS == policies.POLICY_LABELS
    assert TrainConfig.policy == policies.RNN  # the literal default the CLI reads from the source
    with pytest.raises(SeqampcError, match=r"^unknown policy 'cnn'; choose one of mlp, rnn$"):
        policies.make_config("cnn")


def test_the_study_trains_the_kinds_in_the_order_it_always_did():
    from seqampc.study.presets import PRESETS
    from seqampc.study.runner import _jobs

    st = next(s for s in PRESETS["ci"].systems)
    jobs = _jobs(st)
    assert jobs[:2] == [("mlp", 1.0, False), ("rnn", 1.0, False)]
    assert all(pol == "rnn" for pol, _, _ in jobs[2:])
