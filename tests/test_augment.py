"""Tube-guided augmentation (``seqampc augment``, ``data.augment``): every kept sample passes the dataset check and
lies in the scaled tube around its source trajectory with the source's (shifted) decisions; scale 0 reproduces the
source samples; a killed run continues to the same dataset; bad input is one line; the result trains beside its
source. Datasets: the real generator, kinematic vehicle (safe-stop terminal set) and the double integrator example
(ellipsoid terminal set)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from seqampc import cli, data, systems
from seqampc.data.augment import AugmentConfig, tube_radii
from seqampc.errors import SeqampcError
from seqampc.training import TrainConfig, train


@pytest.fixture(scope="module")
def kin_src(get_design, tmp_path_factory):
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("kin_aug")
    s = systems.make("kinematic_vehicle")
    for split, n in (("train", 16), ("val", 8)):
        data.generate(s, n, root / split, split=split, workers=1, chunk_size=8, progress=False)
    return root / "train", root / "val"


@pytest.fixture(scope="module")
def ell_src(design_cache, tmp_path_factory):
    """A dataset of the double integrator example (ellipsoid terminal set; its design takes about 2 s)."""
    from conftest import solver_warnings_ignored

    systems.load_modules([str(Path(__file__).resolve().parents[1] / "examples" / "double_integrator.py")])
    root = tmp_path_factory.mktemp("di_aug")
    with solver_warnings_ignored():
        data.generate(systems.make("double_integrator"), 12, root / "train", workers=1, chunk_size=12,
                      progress=False)
    return root / "train"


def _tube_properties(src_path, aug_path, cfg: AugmentConfig):
    """Every row of the augmented dataset: verified, its state inside the scaled tube of its source row's stage,
    its decisions the source's shifted by its stage; counts add up."""
    src, aug = data.open_dataset(src_path), data.open_dataset(aug_path)
    aug.check_integrity()
    assert aug.verify().all()
    origin, stage = np.asarray(aug.origin), np.asarray(aug.stage)
    assert origin.min() >= 0 and origin.max() < len(src)
    Xs, Vs = np.asarray(src.X), np.asarray(src.V)
    delta = np.asarray(aug.x0) - Xs[origin, stage]
    L = np.linalg.cholesky(src.design.P_delta)
    size = np.linalg.norm(delta @ L, axis=1)  # ||delta||_{P_delta}
    bound = cfg.tube_scale * tube_radii(src.design)[stage]
    assert np.all(size <= bound * (1 + 1e-9) + 1e-15)
    assert np.max(size / np.maximum(bound, 1e-300)) > 0.5  # the draws fill the tube, not only its centre
    N = src.system.N
    V = np.asarray(aug.V)
    for i in range(len(aug)):  # v_k..v_{N-1} of the source come first
        np.testing.assert_array_equal(V[i, : N - stage[i]], Vs[origin[i], stage[i]:])
    c = aug.attrs["counts"]
    assert c["attempts"] == cfg.copies * len(src) == len(aug) + aug.n_rejected
    assert c["rejected"]["failed_check"] == aug.n_rejected
    a = aug.attrs["augment"]
    assert a["source"] == src.manifest()["hash"] and a["copies"] == cfg.copies and a["stages"] == cfg.stages
    assert aug.manifest()["hash"] != src.manifest()["hash"]
    return src, aug


@pytest.mark.parametrize("stages", ["0", "all"])
def test_kept_samples_pass_the_check_and_lie_in_the_scaled_tube(kin_src, tmp_path, stages):
    cfg = AugmentConfig(copies=4, tube_scale=0.5, seed=3, stages=stages, chunk_rows=5)
    res = data.augment(kin_src[0], tmp_path / "aug", cfg)
    src, aug = _tube_properties(kin_src[0], tmp_path / "aug", cfg)
    assert res.kept == len(aug) > 0 and res.tried == 64
    if stages == "all":
        assert len(set(np.asarray(aug.stage).tolist())) > 5
        assert len(aug.rejected.x0) == res.tried - res.kept  # every refused perturbation is kept in rejected/


def test_ellipsoid_terminal_continuation(ell_src, tmp_path):
    cfg = AugmentConfig(copies=3, tube_scale=1.0, stages="all", seed=1)
    res = data.augment(ell_src, tmp_path / "aug", cfg)
    _, aug = _tube_properties(ell_src, tmp_path / "aug", cfg)
    assert res.kept > 0
    # rows of a later stage end with the terminal controller's decisions along the nominal continuation
    src = data.open_dataset(ell_src)
    i = int(np.argmax(np.asarray(aug.stage)))
    o, k = int(aug.origin[i]), int(aug.stage[i])
    from seqampc.expert.feasibility import shift_decisions

    X, V = np.asarray(src.X[o]), np.asarray(src.V[o])
    for _ in range(k):  # the shift applied k times along the nominal continuation
        xN = X[-1]
        V = shift_decisions(src.system, src.design, X, V, None)
        X = np.concatenate([X[1:], src.system.step(xN, V[-1] + src.design.K_delta @ xN)[None]])
    np.testing.assert_allclose(np.asarray(aug.V[i]), V, rtol=1e-12, atol=1e-12)


def test_scale_zero_reproduces_the_source_samples(kin_src, tmp_path):
    res = data.augment(kin_src[0], tmp_path / "aug", copies=2, tube_scale=0.0, seed=5)
    src, aug = data.open_dataset(kin_src[0]), data.open_dataset(tmp_path / "aug")
    assert res.kept == res.tried == 2 * len(src)
    o = np.asarray(aug.origin)
    np.testing.assert_array_equal(o, np.repeat(np.arange(len(src)), 2))
    for name in ("x0", "p", "V", "status", "iterations", "solve_time"):
        np.testing.assert_array_equal(np.asarray(getattr(aug, name)), np.asarray(getattr(src, name))[o])
    for name in ("U", "X", "cost"):  # recomputed by the NumPy rollout: the expert's own, to rounding
        np.testing.assert_allclose(np.asarray(getattr(aug, name)), np.asarray(getattr(src, name))[o], rtol=1e-9,
                                   atol=1e-12)


def test_a_killed_run_continues_to_the_same_dataset(kin_src, tmp_path, monkeypatch):
    mod = sys.modules["seqampc.data.augment"]
    cfg = AugmentConfig(copies=3, tube_scale=1.0, stages="all", seed=2, chunk_rows=4)
    data.augment(kin_src[0], tmp_path / "whole", cfg)
    real, calls = mod.augment_chunk, []

    def dies_at_chunk_2(*args, **kw):
        if args[4] == 2:
            raise KeyboardInterrupt
        calls.append(args[4])
        return real(*args, **kw)

    monkeypatch.setattr(mod, "augment_chunk", dies_at_chunk_2)
    with pytest.raises(KeyboardInterrupt):
        data.augment(kin_src[0], tmp_path / "killed", cfg)
    part = data.open_dataset(tmp_path / "killed")
    assert part.attrs["committed_chunks"] == 2 and not part.attrs["complete"]
    monkeypatch.setattr(mod, "augment_chunk", real)
    res = data.augment(kin_src[0], tmp_path / "killed", cfg)
    assert calls == [0, 1] and res.new == len(data.open_dataset(tmp_path / "killed")) - len(part)
    a, b = data.open_dataset(tmp_path / "whole"), data.open_dataset(tmp_path / "killed")
    for name in data.storage.SAMPLE_ARRAYS + ("origin", "stage"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    assert a.manifest()["hash"] == b.manifest()["hash"]


def _cli(*argv):
    return cli.main([str(a) for a in argv])


def test_command_and_bad_input(kin_src, tmp_path, capsys):
    src = kin_src[0]
    out = tmp_path / "aug"
    assert _cli("augment", "--data", src, "--out", out, "--copies", "2", "--tube-scale", "0.25", "--stages", "all",
                "--quiet") == 0
    assert "augmented samples kept of 32 perturbed states" in capsys.readouterr().out
    assert _cli("inspect", out, "--all") == 0
    shown = capsys.readouterr().out
    assert "re-verified" in shown and "2 copies, tube scale 0.25, stages all" in shown
    for argv, words in ((["--copies", "0"], "--copies must be an integer >= 1"),
                        (["--tube-scale", "1.5"], "--tube-scale must be in [0, 1]"),
                        (["--stages", "3"], "--stages must be one of 0, all"),
                        (["--check", "none"], "--check must be one of expert, design"),
                        (["--copies", "3"], "other settings (different augment.copies")):
        assert _cli("augment", "--data", src, "--out", out, "--quiet", *argv) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err, err
    for data_dir, out_dir, words in ((tmp_path / "nowhere", tmp_path / "x", "does not exist"),
                                     (src, src, "is the source dataset")):
        assert _cli("augment", "--data", data_dir, "--out", out_dir, "--quiet") == 2
        assert words in capsys.readouterr().err


def test_check_design_records_the_expert_without_margins(kin_src, tmp_path):
    from seqampc.data.verify import expert_problem

    res = data.augment(kin_src[0], tmp_path / "aug", copies=2, tube_scale=0.5, check="design")
    aug = data.open_dataset(tmp_path / "aug")
    assert "stage_margin" not in aug.attrs["expert"] and aug.attrs["augment"]["check"] == "design"
    assert expert_problem(aug.system, aug.design, aug.attrs["expert"]).is_default
    assert res.kept == len(aug) and aug.verify().all()


def test_the_augmented_dataset_trains_beside_its_source(kin_src, tmp_path):
    tr, va = kin_src
    data.augment(tr, tmp_path / "aug", copies=2, tube_scale=0.5, stages="all")
    n_aug = len(data.open_dataset(tmp_path / "aug"))
    fast = {"progress": False, "batch_size": 8, "lr_schedule": "constant", "checkpoint_every": 1000}
    r = train(TrainConfig(policy="mlp", policy_config={"widths": (64, 64)}, epochs=15, patience=100, lr=3e-3,
                          **fast), [tr, tmp_path / "aug"], va, tmp_path / "run")
    assert r.n_train == 16 + n_aug
    assert r.curve[-1]["train_loss"] < 0.5 * r.initial_train_loss
    ident = json.loads((tmp_path / "run" / "run.json").read_text())["identity"]
    assert ident["train_parts"][1] == data.open_dataset(tmp_path / "aug").manifest()["hash"]
    with pytest.raises(SeqampcError):  # the augmented dataset is not the source: no accidental double use
        data.augment(tr, tr)
