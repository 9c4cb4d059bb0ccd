"""Command-line options derived from the config dataclasses (seqampc.utils.cli_fields) and their use by the
train, evaluate and generate commands."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from seqampc import cli
from seqampc.errors import SeqampcError
from seqampc.utils.cli_fields import add_field_options, config_fields, field_values, option_errors, option_name
from seqampc.utils.config import field_types

ROOT = Path(__file__).resolve().parents[1]
SPECS = ["seqampc.training.loop:TrainConfig", "seqampc.evaluation.evaluate:EvalConfig",
         "seqampc.expert.nmpc:ExpertConfig", "seqampc.policies.rnn:RNNConfig", "seqampc.policies.mlp:MLPConfig"]


def _cls(spec):
    import importlib

    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


@pytest.mark.parametrize("spec", SPECS)
def test_source_reading_agrees_with_the_dataclass(spec):
    """What the parser is built from (the source, read without importing) is what the dataclass holds: the same
    fields in order, the same types (where they are simple), the same defaults; every field has a docstring."""
    cls = _cls(spec)
    info = config_fields(spec)
    assert list(info) == [f.name for f in dataclasses.fields(cls)]
    types = field_types(cls)
    for f in dataclasses.fields(cls):
        got = info[f.name]
        if got.annotation is not object:
            assert got.annotation == types[f.name], f.name
        if f.default is not dataclasses.MISSING:
            assert got.default == f.default and type(got.default) is type(f.default), f.name
        assert got.doc.strip() and got.help and not got.help.endswith("."), f.name
        assert "``" not in got.help and ":func:" not in got.help


def test_help_is_the_first_sentence():
    info = config_fields("seqampc.expert.nmpc:ExpertConfig")
    assert info["max_iter"].help == ("Iteration limit of the NLP solver; it is also the cheap rejection of "
                                     "infeasible states")
    assert config_fields("seqampc.training.loop:TrainConfig")["batch_size"].help == "Minibatch size"


def _parser(spec, fields, **kw):
    p = argparse.ArgumentParser(prog="t")
    add_field_options(p, spec, fields, **kw)
    return p


def test_options_flags_defaults_and_parsed_values():
    spec = "seqampc.training.loop:TrainConfig"
    p = _parser(spec, ("batch_size", "lr", "fraction"))
    flags = {a.dest: a for a in p._actions if a.dest != "help"}
    assert [a.option_strings for a in flags.values()] == [["--batch-size"], ["--lr"], ["--fraction"]]
    assert all(a.default is None for a in flags.values())  # None: the dataclass default
    assert flags["batch_size"].help == "Minibatch size (default 256)"
    assert flags["lr"].help == "Initial Adam learning rate (default 0.001)"
    args = p.parse_args(["--batch-size", "8", "--lr", "2"])
    values = field_values(args, spec, ("batch_size", "lr", "fraction"))
    assert values == {"batch_size": 8, "lr": 2.0} and type(values["lr"]) is float  # fraction not given: absent
    with pytest.raises(SeqampcError, match=r"^--batch-size expects an integer \(e.g. 256\), got '2.5'$"):
        field_values(p.parse_args(["--batch-size", "2.5"]), spec, ("batch_size",))
    with pytest.raises(SeqampcError, match=r"^--lr must be a finite number; got inf$"):
        field_values(p.parse_args(["--lr", "inf"]), spec, ("lr",))


def test_bool_fields_are_switches_and_optional_fields_take_none():
    spec = "seqampc.evaluation.evaluate:EvalConfig"
    fields = ("disturbance", "figures", "duration")
    p = _parser(spec, fields, flags={"figures": "--no-figures"})
    assert field_values(p.parse_args([]), spec, fields) == {}
    assert field_values(p.parse_args(["--disturbance", "--no-figures", "--duration", "none"]), spec, fields) == \
        {"disturbance": True, "figures": False, "duration": None}
    assert field_values(p.parse_args(["--duration", "3"]), spec, fields) == {"duration": 3.0}
    with pytest.raises(SeqampcError, match="defaults to True"):  # a --figures switch could only say 'on'
        _parser(spec, ("figures",))
    with pytest.raises(SeqampcError, match="no field 'nope'"):
        _parser(spec, ("nope",))


def test_config_errors_name_the_option():
    from seqampc.evaluation import EvalConfig
    from seqampc.expert import ExpertConfig

    with pytest.raises(SeqampcError, match=r"^--eps must be in \[0, 1\); got 2.0$"):
        with option_errors(("disturbance_bound",), flags={"disturbance_bound": "--eps"}):
            EvalConfig(disturbance_bound=2.0)
    with pytest.raises(SeqampcError, match=r"^--max-iter must be a positive integer; got 0$"):
        with option_errors(("backend", "max_iter")):  # "expert max_iter must ..." -> "--max-iter must ..."
            ExpertConfig(max_iter=0)
    with pytest.raises(SeqampcError, match=r"^unknown expert backend 'x'"):  # not about a field: unchanged
        with option_errors(("backend", "max_iter")):
            ExpertConfig(backend="x")
    assert option_name("open_loop_points") == "--open-loop-points"


@pytest.fixture
def no_data(monkeypatch):
    """Opening a dataset or a run fails the test: the options must be refused before."""
    from seqampc import data, policies

    def boom(*a, **k):
        raise AssertionError("data were read before the options were checked")

    monkeypatch.setattr(data, "open_dataset", boom)
    monkeypatch.setattr(policies, "load", boom)


def _args(*argv):
    return cli.build_parser().parse_args([str(a) for a in argv])


def test_train_options_build_the_train_config():
    from seqampc.training import TrainConfig
    from seqampc.training.command import config_from_args

    base = ("train", "--data", "d", "--val", "v", "--out", "o")
    cfg = config_from_args(_args(*base, "--policy", "rnn", "--epochs", "7", "--lr", "0.01", "--step-input",
                                 "rollout", "--target", "u", "--lr-schedule", "cosine", "--quiet"))
    assert cfg == TrainConfig(policy="rnn", epochs=7, lr=0.01, lr_schedule="cosine", progress=False,
                              policy_config={"step_input": "rollout", "target": "u"})
    assert config_from_args(_args(*base, "--policy", "mlp")) == TrainConfig(policy="mlp")  # defaults: the dataclass'


def test_evaluate_options_build_the_eval_config(tmp_path, capsys, no_data):
    from seqampc.evaluation import EvalConfig, command

    base = ("evaluate", "--run", tmp_path / "r", "--data", tmp_path / "t", "--out", tmp_path / "e")
    cfg = command.config_from_args(_args(*base, "--rollouts", "5", "--eps", "0.1", "--no-figures", "--disturbance",
                                         "--seed", "2", "--quiet"))
    assert cfg == EvalConfig(rollouts=5, expert_rollouts=5, disturbance_bound=0.1, figures=False, disturbance=True,
                             seed=2, progress=False)  # expert rollouts: at most --rollouts
    assert command.config_from_args(_args(*base)) == EvalConfig()
    for argv, line in ((("--rollouts", "0"), "error: --rollouts must be an integer >= 1; got 0"),
                       (("--eps", "2"), "error: --eps must be in [0, 1); got 2.0"),
                       (("--duration", "nan"), "error: --duration must be a finite number; got nan"),
                       (("--seed", "-1"), "error: --seed must be an integer >= 0; got -1"),
                       (("--expert-rollouts", "-1"),
                        "error: --expert-rollouts must be an integer in [0, rollouts=1000]; got -1"),
                       (("--expert-rollouts", "x"), "error: --expert-rollouts expects an integer (e.g. 20), got 'x'")):
        assert cli.main([str(a) for a in (*base, *argv)]) == 2
        assert capsys.readouterr().err.strip() == line
    assert not (tmp_path / "e").exists()


def test_generate_expert_options():
    from seqampc.expert import ExpertConfig

    base = ("generate", "--system", "kinematic_vehicle", "--samples", "2", "--out", "x")
    assert cli._expert_config(_args(*base)) == ExpertConfig()
    assert cli._expert_config(_args(*base, "--max-iter", "30", "--fallback", "ipopt", "--tol", "1e-6")) == \
        ExpertConfig(max_iter=30, fallback="ipopt", tol=1e-6)
    with pytest.raises(SeqampcError, match=r"^--max-iter must be a positive integer; got 0$"):
        cli._expert_config(_args(*base, "--max-iter", "0"))
    with pytest.raises(SeqampcError, match=r"^--tol must be in \(0, 1\); got 2.0$"):
        cli._expert_config(_args(*base, "--tol", "2"))


def test_building_the_parser_imports_no_torch_nor_casadi():
    code = ("import sys; from seqampc import cli; cli.build_parser(); "
            "print('torch' in sys.modules, 'casadi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split() == ["False", "False"], out.stderr
