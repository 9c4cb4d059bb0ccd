"""Margin experts: ExpertConfig.stage_margin / terminal_eta tighten the expert's problem beyond the design's set."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from seqampc import data, systems
from seqampc.data.generate import dataset_identity
from seqampc.data.verify import expert_problem, verify_samples
from seqampc.design.tube import TubeProblem
from seqampc.errors import SeqampcError
from seqampc.expert import ExpertConfig, RobustNMPC
from seqampc.utils.identity import stable_hash

CONTENT = ("x0", "p", "U", "V", "X", "cost", "status", "iterations")
MARGIN = 0.05


def gen(name, n, out, **kw):
    return data.generate(systems.make(name), n, out, progress=False, chunk_size=4, workers=1, **kw)


def stage_slack(system, design, ds) -> np.ndarray:
    """``-(g + c s_k) / scale`` of every stored sample: ``[n, N, n_g]``, slack against the design's own set in
    units of each constraint's scale."""
    X, U = np.asarray(ds.X[:]), np.asarray(ds.U[:])
    p = np.asarray(ds.p[:]) if system.n_p else None
    pp = None if p is None else np.broadcast_to(p[:, None, :], X[:, :-1].shape[:2] + (system.n_p,))
    g = system.numpy.constraints(X[:, :-1], U, pp)
    return -(g + design.c * design.s[:-1, None]) / system.constraint_scales()


@pytest.fixture(scope="module")
def kin_pair(get_design, tmp_path_factory):
    """Kinematic-vehicle datasets (8 samples) of the default expert and of one with ``stage_margin = MARGIN``."""
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("margin")
    gen("kinematic_vehicle", 8, root / "plain")
    gen("kinematic_vehicle", 8, root / "margin", expert_config=ExpertConfig(stage_margin=MARGIN))
    return root / "plain", root / "margin"


def test_margin_config_validation_and_identity():
    for bad in ({"stage_margin": -0.01}, {"stage_margin": 1.0}, {"stage_margin": float("nan")},
                {"terminal_eta": 1.0}, {"terminal_eta": -0.1}, {"terminal_eta": float("inf")}):
        with pytest.raises(SeqampcError, match=next(iter(bad))):
            ExpertConfig(**bad)
    default = ExpertConfig().identity()
    assert "stage_margin" not in default and "terminal_eta" not in default
    old = {f.name: getattr(ExpertConfig(), f.name) for f in dataclasses.fields(ExpertConfig)
           if f.name not in ExpertConfig.PROBLEM_FIELDS}  # the identity before the problem fields existed
    assert default == old and ExpertConfig(stage_margin=0.0, terminal_eta=0).identity() == old
    m = ExpertConfig(stage_margin=0.1, terminal_eta=0.2).identity()
    assert m["stage_margin"] == 0.1 and m["terminal_eta"] == 0.2


def test_margin_zero_reproduces_default_dataset_bit_for_bit(get_design, kin_pair, tmp_path):
    s = systems.make("kinematic_vehicle")
    d = get_design("kinematic_vehicle")
    explicit = ExpertConfig(stage_margin=0.0, terminal_eta=0.0)
    ident = dataset_identity(s, d, explicit)
    assert stable_hash(ident) == stable_hash(dataset_identity(s, d)) == stable_hash(dataset_identity(s, d, None))
    gen("kinematic_vehicle", 8, tmp_path / "zero", expert_config=explicit)
    a, b = data.open_dataset(kin_pair[0]), data.open_dataset(tmp_path / "zero")
    assert a.attrs["expert"] == b.attrs["expert"] == ExpertConfig().identity()
    assert len(a) == len(b) == 8
    for k in CONTENT:
        np.testing.assert_array_equal(np.asarray(getattr(a, k)[:]), np.asarray(getattr(b, k)[:]), err_msg=k)
    assert RobustNMPC(s, d, explicit).problem is TubeProblem.default(s, d)


def test_margin_samples_keep_slack_against_the_design_set(get_design, kin_pair):
    s = systems.make("kinematic_vehicle")
    d = get_design("kinematic_vehicle")
    plain, margin = (data.open_dataset(p) for p in kin_pair)
    assert margin.attrs["expert"]["stage_margin"] == MARGIN and len(margin) == 8
    slack = stage_slack(s, d, margin)
    assert slack.min() >= MARGIN - 1e-6  # every stage constraint of every sample keeps the margin
    # the default expert's solutions use the slack (some constraint is active): the margin is not vacuous
    assert stage_slack(s, d, plain).min() < MARGIN / 2
    # the safe-stop braking rollout from x_N keeps the margin on the terminally tightened constraints
    tp = TubeProblem.default(s, d)
    XN = np.asarray(margin.X[:, -1])
    p = np.asarray(margin.p[:])
    zs, uzs = tp.braking(tp.numpy, XN, p)
    for z, uz in zip(zs, uzs):
        gz = s.numpy.constraints(z, uz, p)
        assert np.all(-(gz + d.terminal_tightening) / s.constraint_scales() >= MARGIN - 1e-6)
    # re-verification uses the problem recorded in the identity: margin samples pass, default samples that
    # spend the margin fail against it but pass the design's own problem
    assert margin.verify().all() and plain.verify().all()
    tight = expert_problem(s, d, margin.attrs["expert"])
    assert np.allclose(tight.stage_tightening - tp.stage_tightening, MARGIN * s.constraint_scales())
    arr = {k: np.asarray(getattr(plain, k)[:]) for k in ("x0", "p", "X", "U", "V", "cost")}
    ok_tight = verify_samples(s, d, **arr, problem=tight)
    tight_enough = stage_slack(s, d, plain).min(axis=(1, 2)) >= MARGIN - 1e-6
    assert not ok_tight.all() and not np.any(ok_tight & ~tight_enough)


def test_terminal_eta_shrinks_the_experts_terminal_level(get_design):
    s = systems.make("quadcopter")
    d = get_design("quadcopter")
    eta = 0.3
    mpc = RobustNMPC(s, d, ExpertConfig(terminal_eta=eta))
    assert mpc.problem.terminal_level == pytest.approx((1 - eta) * d.terminal_level, rel=1e-12)
    base = RobustNMPC(s, d)
    tp = TubeProblem.default(s, d)
    x0 = s.default_initial_state()
    r, r0 = mpc.solve(x0), base.solve(x0)
    assert r.feasible and r0.feasible
    VN = float(tp.terminal_value(tp.numpy, r.X[-1], None))
    VN0 = float(tp.terminal_value(tp.numpy, r0.X[-1], None))
    assert VN <= (1 - eta) * d.terminal_level * (1 + 1e-6)
    assert VN0 > (1 - eta) * d.terminal_level  # the default expert ends outside the shrunk level: not vacuous
    with pytest.raises(SeqampcError, match="not both"):
        RobustNMPC(s, d, ExpertConfig(terminal_eta=eta), problem=tp)


def test_generate_cli_records_the_margin_and_inspect_shows_it(get_design, tmp_path, capsys):
    from seqampc import cli

    get_design("kinematic_vehicle")
    out = tmp_path / "cli"
    rc = cli.main(["generate", "--system", "kinematic_vehicle", "--samples", "2", "--out", str(out), "--workers", "1",
                   "--chunk-size", "4", "--stage-margin", "0.05", "--terminal-eta", "0.1", "--quiet"])
    assert rc == 0
    assert data.open_dataset(out).attrs["expert"]["stage_margin"] == 0.05
    assert data.open_dataset(out).attrs["expert"]["terminal_eta"] == 0.1
    capsys.readouterr()
    assert cli.main(["inspect", str(out)]) == 0
    assert "stage_margin 0.05, terminal_eta 0.1" in capsys.readouterr().out
    assert cli.main(["generate", "--system", "kinematic_vehicle", "--samples", "2", "--out", str(tmp_path / "x"),
                     "--stage-margin", "-0.1"]) == 2
    assert "--stage-margin must be in [0, 1)" in capsys.readouterr().err
