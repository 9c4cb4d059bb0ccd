"""Dataset integrity: damaged files are refused with one line naming the file, at open (metadata) or by
``Dataset.check_integrity`` (every chunk of the rows the dataset claims), through ``inspect``, ``train``,
``evaluate`` and a continuing ``generate``. Datasets: the real generator, kinematic vehicle (12 train / 8 val /
8 test samples) and a 1-epoch MLP run, built once per module (a few seconds plus the session's design)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from seqampc import cli, data, systems
from seqampc.errors import SeqampcError


def _gen(root, split, n):
    data.generate(systems.make("kinematic_vehicle"), n, root / split, split=split, workers=1, chunk_size=4,
                  progress=False)
    return root / split


@pytest.fixture(scope="module")
def sets(get_design, tmp_path_factory):
    """Intact train / val / test datasets and a trained run (the commands below succeed on them)."""
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("integrity")
    tr, va, te = _gen(root, "train", 12), _gen(root, "val", 8), _gen(root, "test", 8)
    run = root / "run"
    assert cli.main(["train", "--data", str(tr), "--val", str(va), "--policy", "mlp", "--out", str(run), "--epochs",
                     "1", "--batch-size", "8", "--device", "cpu", "--quiet"]) == 0
    return {"train": tr, "val": va, "test": te, "run": run}


def _damaged(src, tmp_path, damage, name="bad"):
    """A copy of dataset ``src`` in ``tmp_path / name`` with ``damage(copy)`` applied."""
    dst = tmp_path / name
    shutil.copytree(src, dst)
    damage(dst)
    return dst


def _truncate(path, size=100):
    assert path.is_file() and path.stat().st_size > size, path
    with open(path, "r+b") as f:
        f.truncate(size)


def _drop_attrs(*keys):
    def damage(d):
        meta = json.loads((d / "zarr.json").read_text())
        for k in keys:
            del meta["attributes"][k]
        (d / "zarr.json").write_text(json.dumps(meta))
    return damage


def _cli_error(capsys, *argv, names):
    """Run the CLI: exit status 2 and exactly one stderr line ``error: ...`` that contains ``names``."""
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert str(names) in lines[0], lines[0]
    return lines[0]


def _train(sets, tmp_path, data_dir=None, val=None):
    return ("train", "--data", data_dir or sets["train"], "--val", val or sets["val"], "--policy", "mlp", "--out",
            tmp_path / "run", "--epochs", "1", "--batch-size", "8", "--device", "cpu", "--quiet")


U_CHUNK = ("U", "c", "0", "0", "0")


# ----------------------------------------------------------------------------------------------------------------
# the cases, through the command line
# ----------------------------------------------------------------------------------------------------------------
def test_group_attributes_missing(sets, tmp_path, capsys):
    bad = _damaged(sets["train"], tmp_path, _drop_attrs("system", "design"))
    line = _cli_error(capsys, "inspect", bad, names=bad / "zarr.json")
    assert "system, design" in line and f"delete {bad}" in line and "seqampc generate" in line
    line = _cli_error(capsys, *_train(sets, tmp_path, data_dir=bad), names=bad / "zarr.json")
    assert "design" in line
    assert not (tmp_path / "run").exists()


def test_group_attribute_of_wrong_type_or_inconsistent(sets, tmp_path, capsys):
    def damage(d):
        meta = json.loads((d / "zarr.json").read_text())
        meta["attributes"]["n_samples"] = "12"
        meta["attributes"]["sizes"]["nu"] = 3  # the design's K_delta is 2 x 4
        (d / "zarr.json").write_text(json.dumps(meta))

    bad = _damaged(sets["train"], tmp_path, damage)
    line = _cli_error(capsys, "inspect", bad, names=bad / "zarr.json")
    assert "malformed" in line and "n_samples" in line


def test_corrupt_group_and_array_metadata(sets, tmp_path, capsys):
    bad = _damaged(sets["train"], tmp_path, lambda d: (d / "U" / "zarr.json").write_text("{\n"))
    line = _cli_error(capsys, "inspect", bad, names=bad / "U" / "zarr.json")
    assert "corrupt" in line and f"delete {bad}" in line
    bad2 = _damaged(sets["train"], tmp_path, lambda d: (d / "zarr.json").write_text("{"), name="bad2")
    _cli_error(capsys, "inspect", bad2, names=bad2 / "zarr.json")


def test_truncated_chunk_inspect_and_train(sets, tmp_path, capsys):
    bad = _damaged(sets["train"], tmp_path, lambda d: _truncate(d.joinpath(*U_CHUNK)))
    chunk = bad.joinpath(*U_CHUNK)
    line = _cli_error(capsys, "inspect", bad, names=chunk)
    assert "array U" in line and "rows 0-11" in line and "truncated or corrupt" in line and f"delete {bad}" in line
    # U is not what the policy learns (V is), so this used to train silently
    _cli_error(capsys, *_train(sets, tmp_path, data_dir=bad), names=chunk)
    assert not (tmp_path / "run").exists()


def test_truncated_validation_set(sets, tmp_path, capsys):
    bad = _damaged(sets["val"], tmp_path, lambda d: _truncate(d.joinpath("V", "c", "0", "0", "0")))
    _cli_error(capsys, *_train(sets, tmp_path, val=bad), names=bad.joinpath("V", "c", "0", "0", "0"))


def test_truncated_test_set_evaluate(sets, tmp_path, capsys):
    bad = _damaged(sets["test"], tmp_path, lambda d: _truncate(d.joinpath("x0", "c", "0", "0"), 20))
    _cli_error(capsys, "evaluate", "--run", sets["run"], "--data", bad, "--out", tmp_path / "eval", "--rollouts", 2,
               "--open-loop-points", 2, "--no-figures", "--quiet", names=bad.joinpath("x0", "c", "0", "0"))
    assert not (tmp_path / "eval" / "metrics.json").exists()


def test_missing_chunk_file_and_array(sets, tmp_path, capsys):
    bad = _damaged(sets["train"], tmp_path, lambda d: d.joinpath(*U_CHUNK).unlink())
    line = _cli_error(capsys, "inspect", bad, names=bad.joinpath(*U_CHUNK))
    assert "is missing" in line
    bad2 = _damaged(sets["train"], tmp_path, lambda d: shutil.rmtree(d / "rejected"), name="bad2")
    line = _cli_error(capsys, "inspect", bad2, names=bad2 / "rejected" / "x0" / "zarr.json")
    assert "array rejected/x0 is missing" in line


def test_truncated_rejected_chunk(sets, tmp_path, capsys):
    ds = data.open_dataset(sets["train"])
    assert ds.n_rejected > 0
    bad = _damaged(sets["train"], tmp_path, lambda d: _truncate(d.joinpath("rejected", "x0", "c", "0", "0"), 10))
    line = _cli_error(capsys, "inspect", bad, names=bad.joinpath("rejected", "x0", "c", "0", "0"))
    assert f"rows 0-{ds.n_rejected - 1}" in line


def test_generate_refuses_to_continue_damaged_data(sets, tmp_path, capsys):
    bad = _damaged(sets["train"], tmp_path, lambda d: _truncate(d.joinpath(*U_CHUNK)))
    before = sorted(p.name for p in bad.rglob("*"))
    line = _cli_error(capsys, "generate", "--system", "kinematic_vehicle", "--samples", 16, "--chunk-size", 4,
                      "--workers", 1, "--out", bad, "--quiet", names=bad.joinpath(*U_CHUNK))
    assert f"delete {bad}" in line
    assert sorted(p.name for p in bad.rglob("*")) == before and data.open_dataset(bad).attrs["n_samples"] == 12


# ----------------------------------------------------------------------------------------------------------------
# the library check: what it reads and what it tolerates
# ----------------------------------------------------------------------------------------------------------------
def test_intact_datasets_pass_and_open_validates_arrays(sets, tmp_path):
    for k in ("train", "val", "test"):
        ds = data.open_dataset(sets[k])
        assert ds.check_integrity() is None
        assert ds.U.shape == (len(ds), ds.system.N, ds.system.nu)
    # a dtype that disagrees with the format is refused at open
    bad = _damaged(sets["train"], tmp_path, lambda d: _rewrite(d, "status", lambda a: a.astype("int16")))
    with pytest.raises(SeqampcError, match="status/zarr.json describes a int16 array"):
        data.open_dataset(bad)
    # fewer stored rows than n_samples claims
    bad2 = _damaged(sets["train"], tmp_path, lambda d: _rewrite(d, "X", lambda a: a[:5]), name="bad2")
    with pytest.raises(SeqampcError, match=r"shape \(>= 12,\)"):
        data.open_dataset(bad2)


def _rewrite(d, name, fn, chunks=None):
    """Replace array ``name`` of dataset ``d`` by ``fn(its data)`` (optionally with other chunks along samples)."""
    import zarr

    g = zarr.open_group(str(d), mode="r+")
    a = np.asarray(g[name][: int(g.attrs["n_samples"])])  # the data rows (the writer allocates ahead)
    new = fn(a)
    g.create_array(name, shape=new.shape, dtype=new.dtype, chunks=(chunks or g[name].chunks[0],) + new.shape[1:],
                   fill_value=0, overwrite=True)
    g[name][:] = new


def test_only_rows_below_n_samples_are_checked(sets, tmp_path):
    """Arrays may be allocated larger than n_samples: damage beyond the claimed rows is not data."""
    def damage(d):
        _rewrite(d, "U", lambda a: np.concatenate([a, np.ones((8,) + a.shape[1:])]), chunks=4)
        _truncate(d / "U" / "c" / "4" / "0" / "0", 5)  # rows 16-19, beyond n_samples = 12
        (d / "U" / "c" / "3" / "0" / "0").unlink()  # rows 12-15

    bad = _damaged(sets["train"], tmp_path, damage)
    ds = data.open_dataset(bad)
    ds.check_integrity()
    np.testing.assert_array_equal(ds.U[:], data.open_dataset(sets["train"]).U[:])


@pytest.mark.parametrize("block_bytes", [1, 2**20])
def test_damaged_chunk_is_located_in_any_block_size(sets, tmp_path, block_bytes):
    """Chunks of 4 rows: the failing chunk (rows 4-7) is named whether blocks hold one chunk or all of them."""
    def damage(d):
        _rewrite(d, "V", lambda a: a, chunks=4)
        _truncate(d / "V" / "c" / "1" / "0" / "0", 30)

    bad = _damaged(sets["train"], tmp_path, damage)
    with pytest.raises(SeqampcError) as e:
        data.open_dataset(bad).check_integrity(block_bytes=block_bytes)
    msg = str(e.value)
    assert "\n" not in msg and "array V" in msg and "rows 4-7" in msg and str(bad / "V" / "c" / "1" / "0" / "0") in msg


def _legacy(d):
    """Make dataset ``d`` one written before every chunk was stored (no ``chunks_stored`` attribute)."""
    meta = json.loads((d / "zarr.json").read_text())
    del meta["attributes"]["chunks_stored"]
    (d / "zarr.json").write_text(json.dumps(meta))


def test_absent_chunk_of_all_zero_status_is_content_in_legacy_datasets(sets, tmp_path):
    """Before every chunk was stored, Zarr did not store a chunk that holds only the fill value: an all-``success``
    status chunk is absent on disk and reads as zeros, which is the data; the same absence in a continuous array
    (cost) is lost data. (Datasets written now store every chunk: test_user_faults.py.)"""
    ds = data.open_dataset(sets["train"])
    codes = np.asarray(ds.status[:])
    bad = _damaged(sets["train"], tmp_path, lambda d: (_rewrite(d, "status", lambda a: np.zeros_like(a)), _legacy(d)))
    assert not (bad / "status" / "c" / "0").exists()
    assert np.all(data.open_dataset(bad).status[:] == 0)
    data.open_dataset(bad).check_integrity()
    assert set(codes.tolist()) <= {0, 1}  # accepted samples are success or acceptable
    bad2 = _damaged(sets["train"], tmp_path, lambda d: (d / "cost" / "c" / "0").unlink(), name="bad2")
    with pytest.raises(SeqampcError, match="cost.*is missing"):
        data.open_dataset(bad2).check_integrity()


def test_nothing_committed_yet_is_repaired_by_a_rerun(sets, tmp_path, capsys):
    """A crash after the group was created but before the arrays were: the message says to rerun, and the rerun
    yields the same dataset as the uninterrupted one."""
    import zarr

    ref = data.open_dataset(sets["train"])

    def damage(d):
        g = zarr.open_group(str(d), mode="r+")
        g.attrs.update({"n_samples": 0, "n_rejected": 0, "committed_chunks": 0, "last_chunk": None, "complete": False,
                        "counts": {"attempts": 0, "accepted": 0, "surplus": 0,
                                   "rejected": {n: 0 for n in ref.status_names}}})
        shutil.rmtree(d / "X")
        shutil.rmtree(d / "pending", ignore_errors=True)

    bad = _damaged(sets["train"], tmp_path, damage, name="train")
    line = _cli_error(capsys, "inspect", bad, names=bad / "X" / "zarr.json")
    assert "nothing was committed yet" in line and "delete" not in line
    _gen(tmp_path, "train", 12)
    new = data.open_dataset(bad)
    new.check_integrity()
    assert len(new) == 12 and new.n_rejected == ref.n_rejected
    for k in ("x0", "X", "U", "V", "cost"):
        np.testing.assert_array_equal(getattr(new, k)[:], getattr(ref, k)[:], err_msg=k)
