"""The command-line and config boundary: typed ``--set`` parsing, NaN/inf/str refused by every config,
``--out`` locations that cannot work, ``train`` options checked before any data are read, and the README's
command list. Every case runs through :func:`seqampc.cli.main` (exit status 2, one ``error: ...`` line naming
the field or option) or through the config classes themselves; nothing here computes a design or reads data."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest
from conftest import cli_error_line

from seqampc import cli, systems
from seqampc.design.robust import DesignConfig
from seqampc.errors import SeqampcError
from seqampc.evaluation.evaluate import EvalConfig
from seqampc.expert import ExpertConfig
from seqampc.utils.config import field_types, parse_field

NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
ROOT = Path(__file__).resolve().parents[1]


def _kinds(cls):
    """``(float fields, float-tuple fields, int fields, str fields)`` of a dataclass, from its annotations."""
    out = {"float": [], "tuple": [], "int": [], "str": []}
    for name, tp in field_types(cls).items():
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        inner = args[0] if type(None) in typing.get_args(tp) and len(args) == 1 else tp  # X | None -> X
        if inner is float:
            out["float"].append(name)
        elif inner is int:
            out["int"].append(name)
        elif inner is str:
            out["str"].append(name)
        elif str(inner).startswith("tuple[float"):
            out["tuple"].append(name)
    return out


# ----------------------------------------------------------------------------------------------------------
# --set FIELD=VALUE: parsed by the field's type
# ----------------------------------------------------------------------------------------------------------
def test_set_parses_by_field_type():
    kv = systems.KinematicVehicle
    sets = cli._parse_sets(["v_max=2", "N=50", "arena=0,5.2,0,3.6", "start=(0.1, 0.2, 1, 0.5)",
                            "sample_region=start", "default_obstacles=((1, 2), (3.5, 1))"], kv, "kinematic_vehicle")
    assert sets["v_max"] == 2.0 and type(sets["v_max"]) is float
    assert sets["N"] == 50 and type(sets["N"]) is int
    assert sets["arena"] == (0.0, 5.2, 0.0, 3.6) and all(type(a) is float for a in sets["arena"])
    assert sets["start"] == (0.1, 0.2, 1.0, 0.5)
    assert sets["sample_region"] == "start"
    assert sets["default_obstacles"] == ((1.0, 2.0), (3.5, 1.0))
    s = systems.make("kinematic_vehicle", **sets)
    assert s.v_max == 2.0 and s.N == 50 and s.arena == (0.0, 5.2, 0.0, 3.6)
    # the same config whether the number is written as an integer or not
    h2 = systems.make("kinematic_vehicle", **cli._parse_sets(["v_max=2"], kv)).config_hash()
    assert h2 == systems.make("kinematic_vehicle", **cli._parse_sets(["v_max=2.0"], kv)).config_hash()
    assert h2 != systems.make("kinematic_vehicle").config_hash()
    # X | None: "none" or a number
    q = systems.Quadcopter
    assert cli._parse_sets(["wall=none"], q)["wall"] is None
    assert cli._parse_sets(["wall=0.145"], q)["wall"] == 0.145
    assert systems.make("quadcopter", **cli._parse_sets(["wall=0.145"], q)).wall == 0.145
    # nested tuples of floats
    box = cli._parse_sets(["sample_box=" + ",".join(["(-1, 1)"] * 10)], q)["sample_box"]
    assert box == ((-1.0, 1.0),) * 10


def test_parse_field_bool_and_str():
    assert [parse_field("flag", v, bool) for v in ("true", "False", "1", "0", "yes", "off")] == \
        [True, False, True, False, True, False]
    with pytest.raises(SeqampcError, match="flag expects true or false, got 'maybe'"):
        parse_field("flag", "maybe", bool)
    assert parse_field("backend", "'ipopt'", str) == "ipopt" and parse_field("backend", "ipopt", str) == "ipopt"
    assert parse_field("fallback", "none", str | None) is None
    assert parse_field("n", "7", int) == 7
    with pytest.raises(SeqampcError, match=r"n expects an integer \(e.g. 10\), got '7.5'"):
        parse_field("n", "7.5", int)


@pytest.mark.parametrize("item, field, what", [
    ("v_max=nan", "v_max", "finite"),
    ("v_max=inf", "v_max", "finite"),
    ("v_max=-inf", "v_max", "finite"),
    ("v_max=1e400", "v_max", "finite"),  # overflows to inf
    ("r_safe=Infinity", "r_safe", "finite"),
    ("r_safe=NaN", "r_safe", "finite"),
    ("v_max=abc", "v_max", "expects a float (e.g. 3.0), got 'abc'"),
    ("N=2.5", "N", "expects an integer"),
    ("N=forty", "N", "expects an integer"),
    ("arena=(0, 5, 0, nan)", "arena[3]", "finite"),
    ("arena=(0, 5, 0)", "arena", "tuple of 4 floats"),
    ("arena=abc", "arena", "expects a tuple"),
    ("start=(0, 0.2, 1.1, inf)", "start[3]", "finite"),
    ("default_obstacles=((1, 2), (3, nan))", "default_obstacles[1][1]", "finite"),
    ("not_a_field=1", "not_a_field", "valid fields: N, Ts"),
    ("v_max", "v_max", "FIELD=VALUE"),
])
def test_set_refuses_bad_values_in_one_line(capsys, item, field, what):
    line = cli_error_line(capsys, "design", "--system", "kinematic_vehicle", "--set", item)
    assert field in line and what in line, line


def test_set_on_other_commands_and_systems(capsys, tmp_path):
    line = cli_error_line(capsys, "solve", "--system", "quadcopter", "--set", "m=nan")
    assert "quadcopter: m must be a finite number" in line
    line = cli_error_line(capsys, "generate", "--system", "dynamic_vehicle", "--samples", 3, "--out", tmp_path / "d",
                       "--set", "mu=inf")
    assert "dynamic_vehicle: mu must be a finite number" in line
    assert not (tmp_path / "d").exists()
    line = cli_error_line(capsys, "design", "--system", "quadcopter", "--set", "wall=abc")
    assert "wall expects a float or none" in line


# ----------------------------------------------------------------------------------------------------------
# the configs themselves (from Python): every float field refuses NaN and inf, by name
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_every_system_float_field_refuses_nan_and_inf(name):
    cls = type(systems.make(name))
    kinds = _kinds(cls)
    assert kinds["float"] and kinds["tuple"]
    for f in kinds["float"]:
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(SeqampcError) as ei:
                systems.make(name, **{f: bad})
            msg = str(ei.value)
            assert "\n" not in msg and msg.startswith(f"{name}: {f} must be a finite number"), msg
        with pytest.raises(SeqampcError, match=f"{name}: {f} must be a number; got 'abc'"):
            systems.make(name, **{f: "abc"})
    default = systems.make(name)
    for f in kinds["tuple"]:
        value = getattr(default, f) or (0.5,)  # an empty default (the vehicles' obstacle_counts): one entry
        flat = value[0] if isinstance(value[0], tuple) else value
        bad = (flat[:-1] + (math.nan,), *value[1:]) if flat is not value else value[:-1] + (math.nan,)
        with pytest.raises(SeqampcError) as ei:
            systems.make(name, **{f: bad})
        assert f"{name}: {f}[" in str(ei.value) and "finite" in str(ei.value), str(ei.value)
    for f in kinds["int"]:
        with pytest.raises(SeqampcError, match=f"{f} must be an integer"):
            systems.make(name, **{f: 2.5})


def test_system_values_are_converted_to_the_declared_types():
    a = systems.make("kinematic_vehicle", arena=[0, 5, 0, 3], v_max=2, Ts=1 / 20)
    b = systems.make("kinematic_vehicle", arena=(0.0, 5.0, 0.0, 3.0), v_max=2.0, Ts=0.05)
    assert a == b and a.config_hash() == b.config_hash()
    assert type(a.v_max) is float and a.arena == (0.0, 5.0, 0.0, 3.0) and all(type(v) is float for v in a.arena)
    import numpy as np

    c = systems.make("kinematic_vehicle", N=np.int64(40), v_max=np.float32(2.0))
    assert type(c.N) is int and type(c.v_max) is float and c == systems.make("kinematic_vehicle", v_max=2.0)
    with pytest.raises(SeqampcError, match="n_obs must be an integer; got True"):
        systems.make("kinematic_vehicle", n_obs=True)


@pytest.mark.parametrize("cls, where", [(ExpertConfig, "expert "), (DesignConfig, "design: "), (EvalConfig, "")])
def test_other_configs_refuse_nan_inf_and_wrong_types(cls, where):
    kinds = _kinds(cls)
    assert kinds["float"] or kinds["tuple"]
    for f in kinds["float"]:
        for bad in (math.nan, math.inf):
            with pytest.raises(SeqampcError) as ei:
                cls(**{f: bad})
            assert str(ei.value).startswith(f"{where}{f} must be a finite number"), str(ei.value)
    for f in kinds["tuple"]:
        with pytest.raises(SeqampcError, match=re.escape(f"{where}{f}[1] must be a finite number")):
            cls(**{f: (1.0, math.inf)})
    for f in kinds["int"]:
        with pytest.raises(SeqampcError, match=f"{f} must be an integer; got '3'"):
            cls(**{f: "3"})
    for f in kinds["str"]:
        with pytest.raises(SeqampcError, match=f"{f} must be a string; got 3"):
            cls(**{f: 3})


def test_train_config_refuses_nan_inf_and_wrong_types():
    from seqampc.training.loop import TrainConfig

    for f in _kinds(TrainConfig)["float"]:
        for bad in (math.nan, math.inf):
            with pytest.raises(SeqampcError, match=f"^{f} must be a finite number"):
                TrainConfig(**{f: bad})
    with pytest.raises(SeqampcError, match="epochs must be an integer; got '5'"):
        TrainConfig(epochs="5")
    with pytest.raises(SeqampcError, match="progress must be true or false"):
        TrainConfig(progress="no")
    assert TrainConfig(fraction=1).fraction == 1.0 and type(TrainConfig(fraction=1).fraction) is float


def test_policy_configs_check_their_field_types():
    from seqampc.policies import make_config

    assert make_config("mlp", widths=[10, 20]).widths == (10, 20)  # a list (e.g. from JSON) is stored as a tuple
    with pytest.raises(SeqampcError, match=re.escape("mlp widths[1] must be an integer; got 2.5")):
        make_config("mlp", widths=(10, 2.5))  # was silently truncated to 2
    for bad in (math.nan, math.inf):
        with pytest.raises(SeqampcError, match="rnn state_clip must be a finite number"):
            make_config("rnn", state_clip=bad)
    with pytest.raises(SeqampcError, match="rnn hidden must be an integer; got '8'"):
        make_config("rnn", hidden="8")
    with pytest.raises(SeqampcError, match="rnn rollout_grad must be true or false"):
        make_config("rnn", rollout_grad="yes")


# ----------------------------------------------------------------------------------------------------------
# --out: a file where a folder is needed (and the reverse), or a path below a file
# ----------------------------------------------------------------------------------------------------------
def test_out_locations_that_cannot_work(capsys, tmp_path):
    f = tmp_path / "a_file"
    f.write_text("keep me")
    below = f / "sub"
    cases = [
        ("evaluate", "--run", tmp_path / "run", "--data", tmp_path / "test", "--out", f),
        ("evaluate", "--run", tmp_path / "run", "--data", tmp_path / "test", "--out", below),
        ("report", tmp_path / "eval", "--out", below / "REPORT.md"),
        ("report", tmp_path / "eval", "--out", tmp_path),
        ("study", "--preset", "demo", "--out", f),
        ("study", "--preset", "demo", "--out", below),
        ("demo", "--out", f),
        ("generate", "--system", "kinematic_vehicle", "--samples", 3, "--out", f),
        ("generate", "--system", "kinematic_vehicle", "--samples", 3, "--out", below),
        ("train", "--data", tmp_path / "tr", "--val", tmp_path / "va", "--policy", "mlp", "--out", f),
        ("train", "--data", tmp_path / "tr", "--val", tmp_path / "va", "--policy", "mlp", "--out", below),
    ]
    for argv in cases:
        line = cli_error_line(capsys, *argv)
        assert "--out" in line and ("is a file" in line or "is a folder" in line), (argv, line)
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_evaluate_library_refuses_a_file_before_loading(tmp_path):
    from seqampc.evaluation import evaluate

    f = tmp_path / "metrics"
    f.write_text("")
    with pytest.raises(SeqampcError, match="out_dir .* is a file"):
        evaluate(tmp_path / "no_run", tmp_path / "no_data", f)  # not "run ... does not exist": out comes first


# ----------------------------------------------------------------------------------------------------------
# train: every option is checked before a dataset is opened
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture
def no_data(monkeypatch):
    """Make opening any dataset fail loudly: a check that reaches the data is a test failure."""
    from seqampc import data

    def boom(*a, **k):
        raise AssertionError("a dataset was opened before the options were checked")

    monkeypatch.setattr(data, "open_dataset", boom)


@pytest.mark.parametrize("opt, value, what", [
    ("--epochs", "0", ">= 1"), ("--epochs", "2.5", "expects an integer"), ("--epochs", "many", "expects an integer"),
    ("--patience", "0", ">= 1"), ("--batch-size", "0", ">= 1"), ("--batch-size", "-8", ">= 1"),
    ("--lr", "nan", "finite"), ("--lr", "inf", "finite"), ("--lr", "0", "> 0"), ("--lr", "fast", "expects a float"),
    ("--fraction", "0", "> 0 and <= 1"), ("--fraction", "1.5", "<= 1"), ("--fraction", "nan", "finite"),
    ("--seed", "-1", ">= 0"), ("--checkpoint-every", "0", ">= 1"),
    ("--device", "tpu", "auto, cpu or cuda"), ("--lr-schedule", "linear", "plateau, cosine, constant"),
])
def test_train_checks_options_before_data(capsys, tmp_path, no_data, opt, value, what):
    # --data exists (an empty folder): only the option can be at fault, and nothing may be read
    (tmp_path / "tr").mkdir()
    line = cli_error_line(capsys, "train", "--data", tmp_path / "tr", "--val", tmp_path / "tr", "--policy", "mlp",
                       "--out", tmp_path / "run", opt, value)
    assert opt in line and what in line, line
    assert not (tmp_path / "run").exists()


def test_train_checks_policy_device_and_paths_before_data(capsys, tmp_path, no_data):
    base = ["train", "--data", tmp_path / "missing", "--val", tmp_path / "missing", "--out", tmp_path / "run"]
    assert "unknown policy 'cnn'" in cli_error_line(capsys, *base, "--policy", "cnn")
    assert "--step-input applies to --policy rnn only" in cli_error_line(capsys, *base, "--policy", "mlp",
                                                                      "--step-input", "state")
    # the option is reported, not the missing dataset
    assert "--epochs" in cli_error_line(capsys, *base, "--policy", "mlp", "--epochs", "0")
    line = cli_error_line(capsys, *base, "--policy", "mlp")
    assert "--data" in line and "does not exist" in line
    import torch

    if not torch.cuda.is_available():
        assert "no CUDA device" in cli_error_line(capsys, *base, "--policy", "mlp", "--device", "cuda")


def test_train_option_errors_do_not_import_torch():
    code = ("import sys; from seqampc import cli; rc = cli.main(['train', '--data', 'nowhere', '--val', 'nowhere', "
            "'--policy', 'rnn', '--out', 'nowhere_run', '--epochs', '0']); "
            "print(rc, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split() == ["2", "False"], (out.stdout, out.stderr)
    assert out.stderr.strip() == "error: --epochs must be >= 1; got '0'"


# ----------------------------------------------------------------------------------------------------------
# documentation: every command is listed on the docs site's "Command line" page (docs/cli.md) and in cli.py's docstring
# ----------------------------------------------------------------------------------------------------------
def _commands():
    ap = cli.build_parser()
    sub = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    return sorted(sub.choices)


def test_every_command_is_documented():
    cmds = _commands()
    assert len(cmds) >= 11
    page = (ROOT / "docs" / "cli.md").read_text()  # the documentation site's "Command line" page
    assert page.startswith("# Command line\n"), "docs/cli.md is not the 'Command line' page"
    section = page
    doc = cli.__doc__
    for c in cmds:
        assert re.search(rf"^seqampc {c}\b", section, re.M), f"docs/cli.md does not list `seqampc {c}`"
        assert re.search(rf"^\s+seqampc {c}\b", doc, re.M), f"cli.py docstring does not list `seqampc {c}`"


def test_a_closed_pipe_ends_quietly(tmp_path):
    """`seqampc ... | head` closes the pipe early: exit quietly (status 141, like a shell tool), no traceback."""
    import subprocess
    import sys

    code = ("import sys\nfrom seqampc import cli\n"
            "class Closed:\n"
            "    def write(self, s): raise BrokenPipeError(32, 'Broken pipe')\n"
            "    def flush(self): pass\n"
            "    def fileno(self): return sys.__stdout__.fileno()\n"
            "sys.stdout = Closed()\n"
            "sys.exit(cli.main(['systems']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 141, r.stderr
    assert "Traceback" not in r.stderr and "BrokenPipeError" not in r.stderr
