"""Training: both policies overfit a tiny dataset, early stopping, resume after a crash continues the same curve,
same seed -> identical training on CPU, nested fractions, run-folder files, the `train` command and its bad
input. Datasets: the real generator and loader, kinematic vehicle (16 train / 8 val samples, a few seconds)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import torch

from seqampc import data, policies, systems
from seqampc.errors import SeqampcError
from seqampc.training import TrainConfig, train
from seqampc.training import command as train_command
from seqampc.training.loop import subset_indices

FAST = {"progress": False, "batch_size": 8, "lr_schedule": "constant", "checkpoint_every": 1000}
RNN_SMALL = {"hidden": 32, "encoder_hidden": 32, "layers": 2}  # the loop's behaviour, not the network's size


@pytest.fixture(scope="module")
def kin(get_design, tmp_path_factory):
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("kin_train")
    s = systems.make("kinematic_vehicle")
    for split, n in (("train", 16), ("val", 8)):
        data.generate(s, n, root / split, split=split, workers=1, chunk_size=8, progress=False)
    return root / "train", root / "val"


def _curve(r):
    return [(row["epoch"], row["train_loss"], row["val_loss"], row["lr"]) for row in r.curve]


@pytest.mark.parametrize("kind", ["mlp", "rnn"])
def test_overfits_tiny_dataset(kin, tmp_path, kind):
    """MLP: 16 samples, 150 epochs (~15 s). RNN (default size, "state" step input): 8 samples, 300 epochs of 2
    steps at lr 3e-4 (~25 s; measured 167x; lr 3e-3 with "rollout" oscillated and reached only ~28x)."""
    tr, _ = kin
    torch.set_num_threads(1)
    cfg = (TrainConfig(policy="mlp", epochs=150, patience=1000, batch_size=16, lr=1e-3, progress=False,
                       checkpoint_every=1000) if kind == "mlp" else
           TrainConfig(policy="rnn", policy_config={"step_input": "state"}, epochs=300, patience=1000, batch_size=4,
                       lr=3e-4, fraction=0.5, lr_schedule="constant", progress=False, checkpoint_every=1000))
    r = train(cfg, tr, tr, tmp_path / "run")
    assert r.curve[-1]["train_loss"] <= r.initial_train_loss / 100, (r.initial_train_loss, r.curve[-1])
    if kind == "mlp":
        assert r.best_val_loss <= r.curve[0]["val_loss"] / 100
    # the restored best weights reproduce the expert's stored inputs closely on the training set
    pol = policies.load(tmp_path / "run")
    ds = data.open_dataset(tr)
    R = pol.predict_rollout(ds.x0[:], ds.p[:])
    np.testing.assert_allclose(R["U"], R["X"][:, :-1] @ ds.design.K_delta.T + R["V"], atol=1e-12)
    if kind == "mlp":
        rel = np.abs(R["V"] - ds.V[:]).mean() / np.abs(ds.V[:]).mean()
        assert rel < 0.1
    for f in ("policy.safetensors", "policy.json", "run.json", "last.pt", "curves.csv", "curves.json", "curves.png"):
        assert (tmp_path / "run" / f).stat().st_size > 0
    meta = json.loads((tmp_path / "run" / "policy.json").read_text())
    assert meta["system_hash"] == ds.system.config_hash() and meta["design_hash"] == ds.attrs["design_hash"]
    assert meta["dataset_manifest_hash"] and meta["provenance"]["git_commit"] and meta["normalization"]
    from seqampc.artefacts import is_current
    from seqampc.training import run_identity

    ident = run_identity(cfg, tr, tr)  # the run's identity: in policy.json and run.json, and the run is current
    assert meta["run_identity"] == json.loads((tmp_path / "run" / "run.json").read_text())["identity"] == ident
    assert ident["train"] == ident["val"] == meta["dataset_manifest_hash"] == ds.manifest()["hash"]
    assert is_current("run", tmp_path / "run", ident)
    from seqampc.artefacts import RunArtefact

    rec = RunArtefact.open(tmp_path / "run")  # the layout train writes now: schema 2, with what it was trained on
    assert rec.raw["schema"] == RunArtefact.schema == 2 and rec.content["train"][0]["hash"] == ident["train"]
    assert not is_current("run", tmp_path / "run", run_identity(dataclasses.replace(cfg, lr=cfg.lr * 2), tr, tr))
    lines = (tmp_path / "run" / "curves.csv").read_text().splitlines()
    assert lines[0] == "epoch,train_loss,val_loss,lr,wall_time" and len(lines) == r.epochs_run + 2


def test_early_stopping_stops_and_restores_best(kin, tmp_path):
    tr, va = kin
    cfg = TrainConfig(policy="mlp", epochs=500, patience=3, min_delta=0.5, lr=1e-3, **FAST)
    r = train(cfg, tr, va, tmp_path / "run")
    assert r.stopped == "early_stopping" and r.epochs_run == r.best_epoch + 3 < 500
    pol = policies.load(tmp_path / "run")
    assert pol.meta["best_epoch"] == r.best_epoch
    best = r.curve[r.best_epoch]["val_loss"]
    ds = data.open_dataset(va)
    T = pol.predict_target(ds.x0[:], ds.p[:])
    net = pol.net
    err = ((torch.as_tensor(T) - torch.as_tensor(np.asarray(ds.V[:]))) / net.out_std.double()).square().mean()
    assert math.isclose(float(err), best, rel_tol=1e-4)


def test_resume_continues_same_curve_and_seed_determinism(kin, tmp_path):
    tr, va = kin
    cfg = TrainConfig(policy="rnn", policy_config={**RNN_SMALL, "step_input": "state"}, epochs=10, patience=100,
                      seed=1, **{**FAST, "lr_schedule": "plateau", "checkpoint_every": 3})
    ref = train(cfg, tr, va, tmp_path / "ref")

    class Crash(RuntimeError):
        pass

    def crash(row):
        if row["epoch"] == 8:
            raise Crash

    with pytest.raises(Crash):
        train(cfg, tr, va, tmp_path / "crashed", on_epoch_end=crash)
    assert json.loads((tmp_path / "crashed" / "run.json").read_text())["status"] == "running"
    resumed = train(cfg, tr, va, tmp_path / "crashed")  # continues after epoch 6 (the last checkpoint)
    assert _curve(resumed) == _curve(ref)
    a, b = policies.load(tmp_path / "ref"), policies.load(tmp_path / "crashed")
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    # same seed, fresh folder: identical; more epochs on a finished run: continues it
    again = train(cfg, tr, va, tmp_path / "again")
    assert _curve(again) == _curve(ref)
    longer = train(TrainConfig(**{**cfg.__dict__, "epochs": 12}), tr, va, tmp_path / "again")
    assert _curve(longer)[:11] == _curve(ref) and len(longer.curve) == 13
    other = train(TrainConfig(**{**cfg.__dict__, "seed": 2}), tr, va, tmp_path / "seed2")
    assert _curve(other) != _curve(ref)
    with pytest.raises(SeqampcError, match="other settings.*lr"):
        train(TrainConfig(**{**cfg.__dict__, "lr": 3e-3}), tr, va, tmp_path / "ref")


def test_fraction_subsets_nested_and_reproducible(kin, tmp_path):
    a, b = subset_indices(1000, 0.1, 0), subset_indices(1000, 0.25, 0)
    assert a.size == 100 and b.size == 250 and set(a) <= set(b)
    np.testing.assert_array_equal(a, subset_indices(1000, 0.1, 0))
    assert subset_indices(1000, 1.0, 0).tolist() == list(range(1000))
    tr, va = kin
    r = train(TrainConfig(policy="mlp", fraction=0.25, epochs=1, **FAST), tr, va, tmp_path / "run")
    assert r.n_train == 4 and policies.load(tmp_path / "run").meta["n_train"] == 4


def _parser():
    ap = argparse.ArgumentParser(prog="seqampc")
    train_command.add_parser(ap.add_subparsers(dest="command", required=True))
    return ap


def test_train_command_end_to_end(kin, tmp_path, capsys):
    tr, va = kin
    args = _parser().parse_args(["train", "--data", str(tr), "--val", str(va), "--policy", "rnn", "--out",
                                 str(tmp_path / "run"), "--epochs", "2", "--batch-size", "8", "--step-input",
                                 "prev_input", "--device", "cpu", "--seed", "3", "--quiet"])
    assert args.func(args) == 0
    assert "rnn: " in capsys.readouterr().out
    pol = policies.load(tmp_path / "run")
    assert pol.net.config.step_input == "prev_input" and pol.meta["seed"] == 3


def test_bad_input(kin, tmp_path):
    tr, va = kin
    ap = _parser()

    def run(*extra, data_dir=tr, val=va, policy="mlp"):
        args = ap.parse_args(["train", "--data", str(data_dir), "--val", str(val), "--policy", policy, "--out",
                              str(tmp_path / "bad"), "--epochs", "1", "--quiet", *extra])
        with pytest.raises(SeqampcError) as e:
            args.func(args)
        assert "\n" not in str(e.value)
        return str(e.value)

    assert "does not exist" in run(data_dir=tmp_path / "missing")
    assert "fraction" in run("--fraction", "0")
    assert "fraction" in run("--fraction", "1.5")
    assert "unknown policy" in run(policy="cnn")
    assert "integer" in run("--epochs", "many")
    if not torch.cuda.is_available():
        assert "no CUDA device" in run("--device", "cuda")
    # an empty dataset and a dataset of another system config
    import zarr

    empty, foreign = tmp_path / "empty", tmp_path / "foreign"
    shutil.copytree(va, empty)
    shutil.copytree(va, foreign)
    zarr.open_group(str(empty), mode="r+").attrs.update({"n_samples": 0})
    zarr.open_group(str(foreign), mode="r+").attrs.update({"system_hash": "0" * 16})
    assert "empty" in run(val=empty)
    assert "is a dataset for another system config" in run(val=foreign)
    # a run folder of another system config is refused
    r = tmp_path / "bad"
    r.mkdir(exist_ok=True)
    (r / "run.json").write_text(json.dumps({"system": "kinematic_vehicle", "identity": {"system_hash": "x"}}))
    assert "another system config" in run()


def test_streaming_from_zarr_matches_in_memory_statistics(kin, tmp_path):
    """A dataset that does not fit the memory limit is streamed in blocks: same normalisation, and it learns."""
    tr, va = kin
    base = dict(policy="mlp", epochs=20, patience=100, lr=1e-3, **FAST)
    mem = train(TrainConfig(**base), tr, va, tmp_path / "mem")
    streamed = train(TrainConfig(**base, memory_limit_gb=1e-9, stream_block=5), tr, va, tmp_path / "stream")
    run = json.loads((tmp_path / "stream" / "run.json").read_text())
    assert run["in_memory"] is False
    assert json.loads((tmp_path / "mem" / "run.json").read_text())["in_memory"] is True
    n_mem = json.loads((tmp_path / "mem" / "policy.json").read_text())["normalization"]
    n_str = json.loads((tmp_path / "stream" / "policy.json").read_text())["normalization"]
    for key in n_mem:
        np.testing.assert_allclose(np.asarray(n_str[key], dtype=float), np.asarray(n_mem[key], dtype=float),
                                   rtol=1e-6, atol=1e-9)
    assert streamed.curve[-1]["train_loss"] < 0.5 * streamed.initial_train_loss
    assert mem.curve[0]["val_loss"] == pytest.approx(streamed.curve[0]["val_loss"], rel=1e-5)


def test_paper_recipe_and_large_batches_keep_one_pass_per_epoch(kin, tmp_path):
    """The paper's recipe (MAE, constant lr 1e-3, batch 6,250 / 1,000, patience 1,000); a batch larger than the data,
    or not dividing it, in memory or streamed, still makes an epoch one pass: every row once per epoch, and
    epochs / patience / checkpoint_every count passes."""
    from seqampc.training import RECIPES, paper_recipe, recipe
    from seqampc.training.loop import _splits

    assert paper_recipe("quadcopter") == {"loss": "mae", "lr": 1e-3, "lr_schedule": "constant", "batch_size": 6250,
                                          "patience": 1000}
    assert paper_recipe("kinematic_vehicle")["batch_size"] == paper_recipe("dynamic_vehicle")["batch_size"] == 1000
    cfg = recipe("paper", "dynamic_vehicle", epochs=7)
    assert (cfg.loss, cfg.batch_size, cfg.epochs, cfg.patience, cfg.policy) == ("mae", 1000, 7, 1000, "rnn")
    assert set(RECIPES) == {"paper"}
    with pytest.raises(SeqampcError, match="unknown training recipe 'keras'; choose one of paper"):
        recipe("keras", "quadcopter")
    tr, va = kin
    tr_ds, va_ds = data.open_dataset(tr), data.open_dataset(va)
    for batch, limit, block in ((6, 4.0, 65536), (6, 1e-9, 5), (6, 1e-9, 13), (6250, 4.0, 65536), (6250, 1e-9, 8)):
        c = TrainConfig(policy="mlp", batch_size=batch, memory_limit_gb=limit, stream_block=block, **{
            k: v for k, v in FAST.items() if k != "batch_size"})
        src, _, in_memory = _splits(c, tr_ds, va_ds, "cpu")
        assert in_memory == (limit > 1)
        gen = torch.Generator().manual_seed(0)
        sizes, rows = [], []
        for x, _p, _y in src.batches(batch, gen):
            sizes.append(x.shape[0])
            rows.append(x)
        assert sum(sizes) == 16  # one pass: every training row once
        # full minibatches but the pass's remainder (streamed blocks come in shuffled order): never cut at a block
        assert sorted(sizes) == ([4, 6, 6] if batch == 6 else [16]), (batch, limit, block, sizes)
        seen = torch.cat(rows)
        assert torch.unique(seen, dim=0).shape[0] == torch.unique(torch.as_tensor(np.asarray(tr_ds.x0[:]),
                                                                               dtype=torch.float32), dim=0).shape[0]
    # the recipe's batch on 16 samples: one Adam step per epoch; epochs, patience and checkpoints count epochs
    ends = []
    r = train(recipe("paper", "kinematic_vehicle", policy="rnn", policy_config={"hidden": 16, "encoder_widths": (16,)},
                     epochs=4, patience=2, progress=False, checkpoint_every=3), tr, va, tmp_path / "run",
              on_epoch_end=ends.append)
    assert r.epochs_run == len(ends) == len(r.curve) - 1 <= 4
    assert r.stopped == ("max_epochs" if r.epochs_run == 4 else "early_stopping")
    ident = json.loads((tmp_path / "run" / "run.json").read_text())["identity"]["config"]
    assert ident["loss"] == "mae" and ident["batch_size"] == 1000
    assert ident["policy_config"] == {"hidden": 16, "encoder_widths": [16], "topology": "paper"}


def test_run_identity_names_the_topology():
    """Run identities from before RNNConfig.topology (stacked networks) stay equal with topology="stacked"; the new
    default (the paper's network) is another identity, so an old run folder is not resumed with it."""
    assert TrainConfig(policy="rnn", policy_config={"topology": "stacked"}).identity()["policy_config"] == {}
    assert TrainConfig(policy="rnn", policy_config={"step_input": "rollout"}).identity()["policy_config"] == \
        {"step_input": "rollout"}
    assert TrainConfig(policy="rnn").identity()["policy_config"] == {"topology": "paper"}
    assert TrainConfig(policy="mlp").identity()["policy_config"] == {}
