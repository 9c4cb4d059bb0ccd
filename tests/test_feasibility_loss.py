"""The feasibility-aware training loss: :class:`TorchAlgebra` evaluates the one robust OCP
(:class:`TubeProblem`) like :class:`NumpyAlgebra` on every benchmark system and on a user's safe-stop system;
the penalty is zero on the expert's labels, positive with a finite, nonzero gradient on infeasible proposals, and
its feasibility proxy is the admissibility check's verdict; the MAE/MSE choice; a short training with the
penalty on writes the component columns (and a default run keeps the header); bad loss options are refused in
one line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from seqampc import data, systems
from seqampc.design.tube import TorchAlgebra, TubeProblem
from seqampc.errors import SeqampcError
from seqampc.expert.feasibility import check_decisions
from seqampc.training import TrainConfig, train
from seqampc.training.feasibility import FeasibilityPenalty
from seqampc.training.loop import imitation_loss

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle", "point_mass_stop")
FAST = {"progress": False, "batch_size": 8, "lr_schedule": "constant", "checkpoint_every": 1000}
RNN_SMALL = {"hidden": 32, "encoder_hidden": 32, "layers": 2}


def _system(name):
    if name == "point_mass_stop":
        systems.load_modules([str(ROOT / "examples" / "point_mass_stop.py")])
    return systems.make(name)


def _batch(s, B=6, seed=0, scale=0.3):
    """States, scenarios and decisions ``V`` around the operating box (some infeasible)."""
    rng = np.random.default_rng(seed)
    p = s.sample_scenarios(rng, B) if s.n_p else np.zeros((B, 0))
    x0 = s.sample_initial_states(rng, B, p if s.n_p else None)
    _, _, ulo, uhi = s.operating_box()
    V = scale * rng.uniform(ulo, uhi, size=(B, s.N, s.nu))
    return x0, p, V


def _t(a):
    return torch.as_tensor(np.array(a, dtype=float), dtype=torch.float64)


@pytest.mark.parametrize("name", NAMES)
def test_torch_algebra_agrees_with_numpy(name, get_design):
    """Rollout (with and without the input box), tightened stage constraints, stage costs, terminal value, cost,
    shift and (safe stop) braking rollout and rest equalities: the same formula on tensors and on arrays, to
    1e-10 in float64."""
    s, d = _system(name), get_design(name)
    tp, la_t = TubeProblem.default(s, d), TorchAlgebra(s)
    x0, p, V = _batch(s)
    close = lambda t, a: np.testing.assert_allclose(t.detach().numpy(), a, rtol=1e-10, atol=1e-10)
    for bounds in (None, tp.input_bounds()):
        xs, us = tp.rollout(tp.numpy, x0, [V[:, k] for k in range(s.N)], p, bounds)
        xt, ut = tp.rollout(la_t, _t(x0), [_t(V[:, k]) for k in range(s.N)], _t(p), bounds)
        for a, t in zip(xs + us, xt + ut):
            close(t, a)
    for k, (a, t, ua, uta) in enumerate(zip(xs, xt, us, ut)):
        close(la_t.g(t, uta, _t(p)) + _t(tp.stage_tightening[k]), tp.numpy.g(a, ua, p) + tp.stage_tightening[k])
        close(tp.stage_cost(la_t, t, uta, _t(p)), tp.stage_cost(tp.numpy, a, ua, p))
    close(tp.terminal_value(la_t, xt[-1], _t(p)), tp.terminal_value(tp.numpy, xs[-1], p))
    cost = lambda la, xx, uu, pp: tp.cost([tp.stage_cost(la, x, u, pp) for x, u in zip(xx[:-1], uu)],
                                          tp.terminal_value(la, xx[-1], pp))
    close(cost(la_t, xt, ut, _t(p)), cost(tp.numpy, xs, us, p))
    close(tp.shift_input(la_t, xt[-1], _t(p)), tp.shift_input(tp.numpy, xs[-1], p))
    if s.terminal == "stop":
        zs, uzs = tp.braking(tp.numpy, xs[-1], p)
        zt, uzt = tp.braking(la_t, xt[-1], _t(p))
        assert len(zt) == tp.brake_steps + 1
        for a, t in zip(zs + uzs, zt + uzt):
            close(t, a)
        close(la_t.h(zt[-1], _t(p)), tp.numpy.h(zs[-1], p))
    # the penalty's proxy is the admissibility check's verdict (with and without the input box)
    for project in (True, False):
        pen = FeasibilityPenalty(s, d, "v", (1.0, 1.0, 0.0), project=project)
        ok = pen.parts(_t(x0), _t(V), _t(p) if s.n_p else None)["feasible"].numpy()
        assert np.array_equal(ok, check_decisions(s, d, x0, V, p, project=project).feasible)


@pytest.fixture(scope="module")
def kin(get_design, tmp_path_factory):
    """Kinematic vehicle datasets of the real generator (16 train / 8 val expert labels, verified)."""
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("kin_feas")
    s = systems.make("kinematic_vehicle")
    for split, n in (("train", 16), ("val", 8)):
        data.generate(s, n, root / split, split=split, workers=1, chunk_size=8, progress=False)
    return root / "train", root / "val"


@pytest.mark.parametrize("target", ["v", "u"])
def test_penalty_zero_on_expert_labels_positive_with_gradient_when_violated(kin, target):
    ds = data.open_dataset(kin[0])
    s, d = ds.system, ds.design
    x0, p, Y = (_t(getattr(ds, k)[:]) for k in ("x0", "p", target.upper()))
    pen = FeasibilityPenalty(s, d, target, (1.0, 1.0, 1.0))
    parts = pen.parts(x0, Y, p, label=Y)
    assert bool(parts["feasible"].all())  # the verified expert labels pass the proxy ...
    # ... with zero penalty, up to the solver's round-off on constraints the labels hold with equality (the braking
    # set's speed bound: a hinge of 4e-21 on the target "u" labels of the current design)
    assert 0.0 <= float(parts["stage"]) < 1e-12 and 0.0 <= float(parts["terminal"]) < 1e-12
    assert abs(float(parts["cost"])) < 1e-12  # the label's own cost relative to itself
    # a margin of a tenth of each constraint's scale makes the labels' active constraints count
    assert float(FeasibilityPenalty(s, d, target, (1.0, 1.0, 0.0), margin=0.1).parts(x0, Y, p)["stage"]) > 0
    # perturbed: the steering/acceleration offset drives the rollout out of the tightened sets
    _, _, ulo, uhi = s.operating_box()
    T = (Y + 0.8 * _t(uhi - ulo)).requires_grad_(True)
    parts = pen.parts(x0, T, p, label=Y)
    assert float(parts["stage"].detach()) > 0 and not bool(parts["feasible"].any())
    loss = pen.loss(parts)
    loss.backward()
    assert torch.isfinite(T.grad).all() and float(T.grad.abs().max()) > 0
    if target == "v":  # labels with growing perturbations: the proxy is the check's verdict, feasible or not
        rng = np.random.default_rng(1)
        eps = np.linspace(0, 0.3, len(Y))[:, None, None] * rng.normal(size=tuple(Y.shape)) * (uhi - ulo)
        V = Y.numpy() + eps
        for project in (True, False):
            ok = FeasibilityPenalty(s, d, "v", (1.0, 0.0, 0.0), project=project).parts(x0, _t(V), p)["feasible"]
            want = check_decisions(s, d, x0.numpy(), V, p.numpy(), project=project).feasible
            assert np.array_equal(ok.numpy(), want) and want.any() and not want.all()
    # the weights scale the components: twice the stage weight, twice its share of the loss
    pen2 = FeasibilityPenalty(s, d, target, (2.0, 1.0, 1.0))
    want = float(loss.detach()) + float(parts["stage"].detach())
    assert float(pen2.loss(parts).detach()) == pytest.approx(want, rel=1e-12)


def test_ellipsoid_terminal_penalty_normalised_by_the_level(get_design):
    """Quadcopter: the terminal hinge is ``relu(V_f / level - (1 - margin))``, computed from the terminal value."""
    s, d = systems.make("quadcopter"), get_design("quadcopter")
    tp = TubeProblem.default(s, d)
    x0, p, V = _batch(s, B=5, seed=3)
    pen = FeasibilityPenalty(s, d, "v", (0.0, 1.0, 0.0), margin=0.2)
    xs, _ = tp.rollout(tp.numpy, x0, [V[:, k] for k in range(s.N)], p)
    vf = tp.terminal_value(tp.numpy, xs[-1], p)
    want = np.maximum(vf / tp.terminal_level - 0.8, 0).mean()
    assert float(pen.parts(_t(x0), _t(V), None)["terminal"]) == pytest.approx(want, rel=1e-10)
    assert want > 0


def test_mae_and_mse_select_the_loss():
    err = torch.tensor([[[1.0, -2.0]], [[0.5, 0.0]]])  # [B=2, N=1, nu=2]
    assert imitation_loss(err, "mse").tolist() == [2.5, 0.125]
    assert imitation_loss(err, "mae").tolist() == [1.5, 0.25]


def test_training_with_the_penalty_writes_the_components(kin, tmp_path):
    """A few epochs with feasibility_weight > 0 (MAE): the curve has the component columns, its imitation loss is
    the MAE (row 0 from the untrained network), and a default run's CSV header is unchanged."""
    tr, va = kin
    torch.set_num_threads(1)
    cfg = TrainConfig(policy="rnn", policy_config=RNN_SMALL, epochs=3, loss="mae", feasibility_weight=1.0,
                      terminal_weight=0.5, cost_weight=0.1, feasibility_margin=0.05, **FAST)
    r = train(cfg, tr, va, tmp_path / "pen")
    cols = ["train_stage", "train_terminal", "train_cost", "train_feasible", "train_total", "val_stage",
            "val_terminal", "val_cost", "val_feasible"]
    with open(tmp_path / "pen" / "curves.csv") as f:
        header = next(csv.reader(f))
    assert header[:5] == ["epoch", "train_loss", "val_loss", "lr", "wall_time"] and set(cols) <= set(header)
    rows = json.loads((tmp_path / "pen" / "curves.json").read_text())
    assert len(rows) == 4 and all(0 <= row["val_feasible"] <= 1 for row in rows)
    for row in rows[1:]:
        w = row["train_loss"] + 1.0 * row["train_stage"] + 0.5 * row["train_terminal"] + 0.1 * row["train_cost"]
        assert row["train_total"] == pytest.approx(w, rel=1e-9)
    assert r.curve[0]["val_stage"] > 0  # an untrained network's proposals violate the tightened constraints
    assert (tmp_path / "pen" / "curves.png").stat().st_size > 0
    ident = json.loads((tmp_path / "pen" / "run.json").read_text())["identity"]["config"]
    assert ident["loss"] == "mae" and ident["feasibility_weight"] == 1.0
    # a default run (MSE, no penalty) from the same seeded start
    d = train(TrainConfig(policy="rnn", policy_config=RNN_SMALL, epochs=1, **FAST), tr, va, tmp_path / "plain")
    with open(tmp_path / "plain" / "curves.csv") as f:
        assert next(csv.reader(f)) == ["epoch", "train_loss", "val_loss", "lr", "wall_time"]
    ident = json.loads((tmp_path / "plain" / "run.json").read_text())["identity"]["config"]
    assert "loss" not in ident and "feasibility_weight" not in ident  # defaults: identities of earlier runs hold
    assert d.curve[0]["val_loss"] != pytest.approx(r.curve[0]["val_loss"])  # MSE vs MAE of the same start


@pytest.mark.parametrize("bad,match", [(dict(feasibility_weight=-1.0), "feasibility_weight must be >= 0"),
                                       (dict(terminal_weight=-0.1), "terminal_weight must be >= 0"),
                                       (dict(cost_weight=-2.0), "cost_weight must be >= 0"),
                                       (dict(feasibility_margin=1.0), "feasibility_margin must be in [0, 1)"),
                                       (dict(feasibility_margin=-0.1), "feasibility_margin must be in [0, 1)"),
                                       (dict(loss="huber"), "loss must be one of mse, mae")])
def test_bad_loss_options_are_refused_in_one_line(bad, match):
    with pytest.raises(SeqampcError) as e:
        TrainConfig(**bad)
    assert "\n" not in str(e.value) and match in str(e.value)


@pytest.mark.parametrize("argv,match", [(["--feasibility-weight", "-1"], "--feasibility-weight must be >= 0"),
                                        (["--feasibility-margin", "1"], "--feasibility-margin must be in [0, 1)"),
                                        (["--loss", "l1"], "--loss must be mse or mae")])
def test_train_command_refuses_bad_loss_options_in_one_line(argv, match, tmp_path, capsys):
    from seqampc import cli

    rc = cli.main(["train", "--data", str(tmp_path), "--val", str(tmp_path), "--policy", "rnn", "--out",
                   str(tmp_path / "run"), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and match in err[0], err
