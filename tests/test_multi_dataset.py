"""Training on several datasets (``seqampc train --data D1 --data D2``, ``train(cfg, [D1, D2], ...)``): the union's
rows are the concatenation, training uses every row (normalisation moments of the concatenation, in memory and
streamed), the run identity lists every part's hash, a single path keeps today's identity, incompatible or
repeated datasets are refused in one line. Datasets: the real generator, kinematic vehicle (16 + 8 train, 8 val)."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest

from seqampc import data, systems
from seqampc.data.union import ConcatRows
from seqampc.errors import SeqampcError
from seqampc.training import TrainConfig, run_identity, train
from seqampc.training import command as train_command

FAST = {"progress": False, "batch_size": 8, "lr_schedule": "constant", "checkpoint_every": 1000,
        "policy_config": {"widths": (32, 32)}}  # the loop's data handling, not the network's size


@pytest.fixture(scope="module")
def kin2(get_design, tmp_path_factory):
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("kin_multi")
    s = systems.make("kinematic_vehicle")
    for name, split, n, seed in (("a", "train", 16, 0), ("b", "train", 8, 1), ("val", "val", 8, 0)):
        data.generate(s, n, root / name, split=split, seed=seed, workers=1, chunk_size=8, progress=False)
    return root / "a", root / "b", root / "val"


def test_concat_rows_index_like_the_concatenation():
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(n, 3, 2)) for n in (5, 0, 7, 4)]
    rows, full = ConcatRows(parts), np.concatenate(parts)
    assert rows.shape == full.shape and len(rows) == 16
    np.testing.assert_array_equal(np.asarray(rows), full)
    for key in (slice(None), slice(3, 11), slice(None, None, 3), slice(-4, None), 0, 6, -1,
                rng.permutation(16)[:9], np.sort(rng.permutation(16)[:9]), np.array([2, 2, 14, 0]),
                rng.random(16) < 0.5, (slice(2, 9), 1), (np.array([15, 1]), slice(None), 0)):
        np.testing.assert_array_equal(rows[key], full[key])
    with pytest.raises(IndexError):
        rows[16]
    with pytest.raises(IndexError):
        rows[np.array([3, 16])]


def _norm(run):
    return json.loads((run / "policy.json").read_text())["normalization"]


def test_training_on_two_datasets_uses_all_rows_and_records_both_hashes(kin2, tmp_path):
    a, b, va = kin2
    da, db = data.open_dataset(a), data.open_dataset(b)
    cfg = TrainConfig(policy="mlp", epochs=2, patience=10, **FAST)
    r = train(cfg, [a, b], va, tmp_path / "mem")
    assert r.n_train == len(da) + len(db) == 24
    run = json.loads((tmp_path / "mem" / "run.json").read_text())
    ident = run["identity"]
    assert ident["train_parts"] == [da.manifest()["hash"], db.manifest()["hash"]]
    assert "val_parts" not in ident
    assert ident["train"] == run["datasets"]["train"]["hash"] not in ident["train_parts"]
    parts = run["datasets"]["train"]["parts"]
    assert [p["n_samples"] for p in parts] == [16, 8] and all(p["expert"] == da.attrs["expert"] for p in parts)
    assert json.loads((tmp_path / "mem" / "policy.json").read_text())["run_identity"] == ident
    # every row enters: the input normalisation is the moments of the concatenated x0 (the kinematic vehicle's
    # p are the obstacle centres, appended)
    z = np.concatenate([np.concatenate([np.asarray(d.x0), np.asarray(d.p)], axis=1) for d in (da, db)])
    norm = _norm(tmp_path / "mem")
    np.testing.assert_allclose(np.asarray(norm["in_mean"], dtype=float), z.mean(axis=0), rtol=1e-6)  # float32
    assert np.max(np.abs(z[:16].mean(axis=0) - z.mean(axis=0))) > 1e-3  # (what part a alone would give differs)
    # streamed in blocks that straddle the two parts: the same statistics
    train(TrainConfig(policy="mlp", epochs=2, patience=10, memory_limit_gb=1e-9, stream_block=5, **FAST),
          [a, b], va, tmp_path / "stream")
    assert json.loads((tmp_path / "stream" / "run.json").read_text())["in_memory"] is False
    for k, v in norm.items():
        np.testing.assert_allclose(np.asarray(_norm(tmp_path / "stream")[k], dtype=float), np.asarray(v, dtype=float),
                                   rtol=1e-6, atol=1e-9)
    # the order of the parts is part of the identity (it fixes the fraction subsets and the batches)
    assert run_identity(cfg, [b, a], va)["train"] != ident["train"]


def test_single_path_identity_is_todays(kin2):
    a, _, va = kin2
    cfg = TrainConfig(policy="mlp", epochs=2, **FAST)
    one = run_identity(cfg, a, va)
    assert one == run_identity(cfg, [a], [str(va)])
    da = data.open_dataset(a)
    assert one == json.loads(json.dumps({"config": cfg.identity(), "system_hash": da.system.config_hash(),
                                         "train": da.manifest()["hash"],
                                         "val": data.open_dataset(va).manifest()["hash"]}))


def test_fraction_subsets_the_union(kin2, tmp_path):
    """``fraction`` is a nested subset of the union's 24 rows (not per dataset): ceil(0.5 * 24) = 12 rows."""
    from seqampc.training.loop import subset_indices

    a, b, va = kin2
    r = train(TrainConfig(policy="mlp", epochs=1, fraction=0.5, **FAST), [a, b], va, tmp_path / "half")
    assert r.n_train == 12
    half, most = subset_indices(24, 0.5, 0), subset_indices(24, 0.9, 0)
    assert set(half) <= set(most) and (half >= 16).any() and (half < 16).any()  # rows of both parts


def test_incompatible_or_repeated_datasets_are_one_line(kin2, tmp_path):
    import zarr

    a, b, va = kin2
    foreign, other_design = tmp_path / "foreign", tmp_path / "other_design"
    for d in (foreign, other_design):
        shutil.copytree(b, d)
    zarr.open_group(str(foreign), mode="r+").attrs.update({"system_hash": "0" * 16})
    zarr.open_group(str(other_design), mode="r+").attrs.update({"design_hash": "f" * 16})
    cfg = TrainConfig(policy="mlp", epochs=1, **FAST)
    for bad, words in ((foreign, "another system config"), (other_design, "different design_hash"),
                       (a, "given twice"), (tmp_path / "missing", "does not exist")):
        with pytest.raises(SeqampcError) as e:
            train(cfg, [a, bad], va, tmp_path / "run")
        assert words in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()


def test_train_command_repeats_data(kin2, tmp_path, capsys):
    a, b, va = kin2
    ap = argparse.ArgumentParser(prog="seqampc")
    train_command.add_parser(ap.add_subparsers(dest="command", required=True))
    out = tmp_path / "run"
    args = ap.parse_args(["train", "--data", str(a), "--data", str(b), "--val", str(va), "--policy", "mlp",
                          "--out", str(out), "--epochs", "1", "--batch-size", "8", "--device", "cpu", "--quiet"])
    assert train_command.cmd_train(args) == 0
    assert "24 train / 8 val samples" in capsys.readouterr().out
    assert len(json.loads((out / "run.json").read_text())["identity"]["train_parts"]) == 2
