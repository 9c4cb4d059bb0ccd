"""Study presets compose the stage configs: the TrainConfig / EvalConfig / ExpertConfig every stage of each
preset runs with (the values below are the presets' data: what ci, demo and full ran with before the presets
held config overrides), and their validation."""

from __future__ import annotations

import dataclasses
import json

import pytest

from seqampc.errors import SeqampcError
from seqampc.evaluation import EvalConfig
from seqampc.expert import ExpertConfig
from seqampc.study import PRESETS, SystemStudy
from seqampc.study.runner import run_name
from seqampc.training import TrainConfig

_QUAD_CI = dict(epochs=3, patience=3)
STACKED = {"policy_config": {"topology": "stacked"}}  # full: the Seq-AMPC of results/
EXPECTED = {
    "demo": {
        "kinematic_vehicle": dict(
            sizes=(2000, 300, 300), expert={}, seeds=(0,), fractions=(1.0,),
            train={"mlp": dict(epochs=60, patience=20, checkpoint_every=6),
                   "rnn": dict(epochs=60, patience=20, checkpoint_every=6)},
            eval={0: dict(rollouts=200, open_loop_points=300, expert_rollouts=8, disturbance=True)}),
    },
    "ci": {
        "quadcopter": dict(
            sizes=(120, 30, 30), expert=dict(max_iter=80), seeds=(0,), fractions=(1.0, 0.25),
            train={"mlp": _QUAD_CI, "rnn": dict(_QUAD_CI)},
            eval={0: dict(rollouts=20, open_loop_points=30, expert_rollouts=2, disturbance=True)}),
        "kinematic_vehicle": dict(
            sizes=(120, 30, 30), expert={}, seeds=(0,), fractions=(1.0,),
            train={"mlp": dict(epochs=3, patience=3), "rnn": dict(epochs=3, patience=3)},
            eval={0: dict(rollouts=20, open_loop_points=30, expert_rollouts=2, disturbance=True)}),
        "dynamic_vehicle": dict(
            sizes=(24, 8, 8), expert=dict(max_iter=60), seeds=(0,), fractions=(1.0,),
            train={"mlp": dict(epochs=2, patience=2), "rnn": dict(epochs=2, patience=2)},
            eval={0: dict(rollouts=4, open_loop_points=8, expert_rollouts=0, disturbance=True)}),
    },
    "full": {
        "quadcopter": dict(
            sizes=(96000, 1000, 1000), expert=dict(max_iter=36), seeds=(0, 1), fractions=(1.0, 0.25, 0.1),
            train={"mlp": dict(epochs=30, patience=10, checkpoint_every=3),
                   "rnn": dict(epochs=20, patience=10, checkpoint_every=3, **STACKED)},
            eval={s: dict(rollouts=1000, open_loop_points=1000, expert_rollouts=10, disturbance=True) for s in (0, 1)}),
        "kinematic_vehicle": dict(
            sizes=(3000, 400, 1000), expert={}, seeds=(0, 1, 2), fractions=(1.0,),
            train={"mlp": dict(epochs=200, patience=30, checkpoint_every=10),
                   "rnn": dict(epochs=50, patience=30, checkpoint_every=10, **STACKED)},
            eval={s: dict(rollouts=1000, open_loop_points=1000, expert_rollouts=10, disturbance=True)
                  for s in (0, 1, 2)}),
        "dynamic_vehicle": dict(
            sizes=(800, 200, 1000), expert=dict(max_iter=60), seeds=(0, 1, 2), fractions=(1.0,),
            train={"mlp": dict(epochs=200, patience=30, checkpoint_every=10),
                   "rnn": dict(epochs=50, patience=30, checkpoint_every=10, **STACKED)},
            eval={s: dict(rollouts=1000, open_loop_points=1000, expert_rollouts=2, disturbance=s == 0)
                  for s in (0, 1, 2)}),
    },
}


@pytest.mark.parametrize("preset", sorted(EXPECTED))
def test_preset_stage_configs(preset):
    cfg = PRESETS[preset]
    assert [st.system for st in cfg.systems] == list(EXPECTED[preset])
    for st in cfg.systems:
        want = EXPECTED[preset][st.system]
        assert (st.n_train, st.n_val, st.n_test) == want["sizes"] and st.fractions == want["fractions"]
        assert st.expert_config() == ExpertConfig(**want["expert"])
        assert tuple(st.seeds or cfg.seeds) == want["seeds"]
        for seed in want["seeds"]:
            for pol, frac in [("mlp", 1.0), ("rnn", 1.0)] + [("rnn", f) for f in st.fractions if f != 1.0]:
                got = st.train_config(pol, frac, seed, device="cpu", progress=False)
                assert got == TrainConfig(policy=pol, fraction=frac, seed=seed, device="cpu", progress=False,
                                          **want["train"][pol]), (st.system, run_name(pol, frac, seed))
            assert st.eval_config(seed, progress=False) == EvalConfig(seed=seed, progress=False, **want["eval"][seed])
    json.dumps(cfg.to_dict())  # study.json holds it


def test_caps_and_defaults():
    st = SystemStudy("kinematic_vehicle", n_train=10, n_val=5, n_test=5, evaluate={"rollouts": 3})
    e = st.eval_config(1)
    assert (e.open_loop_points, e.expert_rollouts, e.disturbance, e.seed) == (5, 3, True, 1)  # caps; study default
    t = st.train_config("rnn", 0.5, 2)
    assert t == TrainConfig(policy="rnn", fraction=0.5, seed=2, checkpoint_every=10)  # TrainConfig's 1000 epochs
    assert SystemStudy("kinematic_vehicle", n_train=1, n_val=1, n_test=1, evaluate={"disturbance": False,
                                                                                    "rollouts": 1}
                       ).eval_config().disturbance is False


@pytest.mark.parametrize("kw, match", [
    (dict(train={"epoch": 3}), r"^study kinematic_vehicle: train 'epoch': not a field of TrainConfig$"),
    (dict(train={"seed": 3}), r"^study kinematic_vehicle: train 'seed': set per run by the study$"),
    (dict(rnn={"epochs": 0}), r"^study kinematic_vehicle: train: epochs must be a positive integer; got 0$"),
    (dict(train={"lr": float("nan")}), r"^study kinematic_vehicle: train: lr must be a finite number"),
    (dict(evaluate={"rollouts": 10}), r"^study kinematic_vehicle: rollouts \(10\) > n_test \(5\)$"),
    (dict(evaluate={}), r"^study kinematic_vehicle: rollouts \(1000\) > n_test \(5\)$"),  # EvalConfig's default
    (dict(evaluate={"roll_outs": 1}), r"evaluate 'roll_outs': not a field of EvalConfig"),
    (dict(expert={"max_iter": 0}), r"^study kinematic_vehicle: expert: expert max_iter must be a positive integer"),
    (dict(expert={"backend": "x"}), r"unknown expert backend 'x'"),
    (dict(n_train=0), r"n_train must be a positive integer"),
])
def test_bad_overrides_are_refused_on_construction(kw, match):
    with pytest.raises(SeqampcError, match=match):
        SystemStudy(**{**dict(system="kinematic_vehicle", n_train=10, n_val=5, n_test=5,
                              evaluate={"rollouts": 5}), **kw})


def test_override_dicts_are_copied():
    train = {"epochs": 2}
    st = SystemStudy("kinematic_vehicle", n_train=10, n_val=5, n_test=5, train=train, evaluate={"rollouts": 5})
    train["epochs"] = 0
    assert st.train_config("mlp").epochs == 2
    assert dataclasses.replace(st, evaluate={"rollouts": 4}).eval_config().rollouts == 4


def test_second_preset_trains_the_papers_seq_ampc():
    """second: Seq-AMPC is the paper's network with the paper's recipe (MAE, constant lr 1e-3) at the preset's
    epoch limit, patience and minibatch (AMPC's 256: the paper's 6,250 / 1,000 would leave 480 Adam steps for the
    quadcopter at these epoch limits); AMPC keeps the defaults; every Seq-AMPC run of the preset (data fractions,
    the improved runs) is the paper topology. The demo and CI presets train the default (paper) network; full
    keeps the stacked one (the committed results/, the same run identities as before the topology field)."""
    from seqampc.policies import RNNConfig

    for st in PRESETS["second"].systems:
        batch = 256
        rnn = st.train_config("rnn", 1.0, 0, device="cpu", progress=False)
        assert (rnn.policy_config, rnn.loss, rnn.lr, rnn.lr_schedule, rnn.batch_size) == \
            ({"topology": "paper"}, "mae", 1e-3, "constant", batch)
        assert rnn.patience == st.train["patience"] and rnn.epochs == st.train["epochs"]
        mlp = st.train_config("mlp", 1.0, 0, device="cpu", progress=False)
        assert (mlp.policy_config, mlp.loss, mlp.batch_size) == ({}, "mse", 256)
        for frac in st.fractions:
            assert st.train_config("rnn", frac, 1).policy_config == {"topology": "paper"}
        if st.improved_trains:
            assert st.train_config("rnn", 1.0, 0, improved=True).policy_config == {"topology": "paper"}
    for name, topology in (("ci", "paper"), ("demo", "paper"), ("full", "stacked")):
        for st in PRESETS[name].systems:
            assert RNNConfig(**st.train_config("rnn").policy_config).topology == topology
    ci = [st.train_config("rnn").identity()["policy_config"] for st in PRESETS["ci"].systems]
    assert ci == [{"topology": "paper"}] * 3  # the CI study trains the default network, the paper's
