"""Datasets: generation for all systems, re-verification, determinism across workers and executors, resume after
kill -9, corrupt pending chunks, bad input, loader checks. Small sizes: the whole module runs in about a minute
(plus the designs, which the session shares with the other test modules)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import solver_warnings_ignored

from seqampc import cli, data, systems
from seqampc.errors import SeqampcError

CONTENT = ("x0", "p", "U", "V", "X", "cost", "status", "iterations")  # everything but the solve times
REJECTED_CONTENT = ("x0", "p", "status", "iterations")


def assert_same(a_dir, b_dir):
    a, b = data.open_dataset(a_dir), data.open_dataset(b_dir)
    assert len(a) == len(b) and a.n_rejected == b.n_rejected
    for k in CONTENT:
        np.testing.assert_array_equal(np.asarray(getattr(a, k)[:]), np.asarray(getattr(b, k)[:]), err_msg=k)
    for k in REJECTED_CONTENT:
        np.testing.assert_array_equal(getattr(a.rejected, k)[:], getattr(b.rejected, k)[:], err_msg=f"rejected/{k}")
    assert a.attrs["counts"] == b.attrs["counts"]
    assert a.attrs["committed_chunks"] == b.attrs["committed_chunks"]


def gen(name, n, out, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("chunk_size", 4)
    return data.generate(systems.make(name), n, out, **kw)


def run_cli(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def kin(get_design, tmp_path_factory):
    """A reference kinematic-vehicle dataset (12 samples, chunks of 4, in-process)."""
    get_design("kinematic_vehicle")
    out = tmp_path_factory.mktemp("kin") / "ref"
    summary = gen("kinematic_vehicle", 12, out, workers=1)
    return out, summary


# ----------------------------------------------------------------------------------------------------------------
def test_kinematic_dataset_format_and_verification(kin):
    out, summary = kin
    ds = data.open_dataset(out)
    s = ds.system
    assert len(ds) == 12 == summary.samples
    assert ds.x0.shape == (12, s.nx) and ds.p.shape == (12, s.n_p)
    assert ds.U.shape == ds.V.shape == (12, s.N, s.nu) and ds.X.shape == (12, s.N + 1, s.nx)
    assert ds.cost.shape == ds.status.shape == ds.iterations.shape == ds.solve_time.shape == (12,)
    assert ds.status.dtype == np.int8 and ds.iterations.dtype == np.int32
    a = ds.attrs
    assert a["format"] == "seqampc-dataset" and a["split"] == "train" and a["seed"] == 0 and a["chunk_size"] == 4
    assert a["system_hash"] == s.config_hash() and a["design_hash"] == data.design_hash(ds.design.to_dict())
    assert a["provenance"]["git_commit"] and a["provenance"]["versions"]["zarr"]
    assert tuple(a["status_names"]) == data.STATUS_NAMES
    c = a["counts"]
    assert c["attempts"] == 12 + ds.n_rejected + c["surplus"] == 4 * a["committed_chunks"]
    assert sum(c["rejected"].values()) == ds.n_rejected
    assert ds.verify().all()
    np.testing.assert_array_equal(ds.X[:, 0, :], ds.x0[:])
    np.testing.assert_allclose(ds.U[:], ds.X[:, :-1, :] @ ds.design.K_delta.T + ds.V[:], rtol=0, atol=1e-12)
    names = {data.STATUS_NAMES[i] for i in np.unique(ds.status[:])}
    assert names <= {"success", "acceptable", "max_iter"}
    assert not (out / "pending").exists()  # removed once complete
    # lazy views only show committed rows and index like arrays
    assert ds.U[3].shape == (s.N, s.nu) and ds.U[[0, 2]].shape == (2, s.N, s.nu) and ds.cost[-1] == ds.cost[11]
    with pytest.raises(IndexError):
        ds.cost[12]


def test_tampered_samples_fail_verification(kin):
    ds = data.open_dataset(kin[0])
    args = [np.asarray(getattr(ds, k)[:]) for k in ("x0", "p", "X", "U", "V", "cost")]
    assert data.verify_samples(ds.system, ds.design, *args).all()
    for k, (i, delta) in {"U": (3, 1e-3), "V": (3, 1e-6), "X": (2, 1e-6), "cost": (5, 1e-3)}.items():
        bad = [a.copy() for a in args]
        j = ("x0", "p", "X", "U", "V", "cost").index(k)
        bad[j][i] = bad[j][i] + delta
        ok = data.verify_samples(ds.system, ds.design, *bad)
        assert not ok[i] and ok.sum() == len(ok) - 1, k


def test_determinism_across_workers(kin, tmp_path):
    two = tmp_path / "two"
    summary = gen("kinematic_vehicle", 12, two, workers=2)
    assert summary.workers == 2
    assert_same(kin[0], two)


def test_ray_executor_same_as_local(kin, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    summary = gen("kinematic_vehicle", 12, out, executor="ray", workers=1)
    assert summary.executor == "ray"
    assert_same(kin[0], out)


def test_extension_equals_fresh_run(kin, tmp_path):
    small = tmp_path / "small"
    gen("kinematic_vehicle", 5, small, workers=1)
    assert len(data.open_dataset(small)) == 5
    again = gen("kinematic_vehicle", 5, small, workers=1)  # same command: nothing to do
    assert again.new_samples == 0
    gen("kinematic_vehicle", 12, small, workers=1)  # grow: the dropped surplus of the last chunk comes back
    assert_same(kin[0], small)


def test_is_current_matches_what_generate_would_do(kin, tmp_path):
    """data.is_current: True exactly when generate() with the same arguments has nothing to add."""
    from seqampc import design as design_mod
    from seqampc.expert import ExpertConfig

    out, _ = kin
    s = systems.make("kinematic_vehicle")
    d = design_mod.get(s)
    ident = data.dataset_identity(s, d, None, seed=0, split="train", chunk_size=4)
    assert {k: data.open_dataset(out).attrs[k] for k in ident} == ident  # the identity generate() stored
    assert data.is_current(out, 12, ident) and data.is_current(out, 5, ident)
    assert not data.is_current(out, 13, ident)  # generate() would extend it
    for other in ({"seed": 1}, {"split": "val"}, {"chunk_size": 8}):
        kw = {"seed": 0, "split": "train", "chunk_size": 4, **other}
        assert not data.is_current(out, 12, data.dataset_identity(s, d, None, **kw)), other
    assert not data.is_current(out, 12, data.dataset_identity(s, d, ExpertConfig(max_iter=7), chunk_size=4))
    assert not data.is_current(tmp_path / "missing", 1, ident)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "zarr.json").write_text("not json")
    assert not data.is_current(tmp_path / "junk", 1, ident)
    with pytest.raises(SeqampcError, match="unknown split"):
        data.dataset_identity(s, d, None, split="training")


def test_splits_and_seeds_differ_and_compatibility(kin, tmp_path):
    gen("kinematic_vehicle", 2, tmp_path / "val", workers=1, split="val")
    ref, val = data.open_dataset(kin[0]), data.open_dataset(tmp_path / "val")
    assert val.attrs["split"] == "val"
    assert not np.any(np.all(ref.x0[:][:, None, :] == val.x0[:][None, :, :], axis=-1))
    data.check_compatible(ref, val)
    x_tr, _ = data.sample_chunk(ref.system, 0, "train", 0, 4)
    x_te, _ = data.sample_chunk(ref.system, 0, "test", 0, 4)
    x_s1, _ = data.sample_chunk(ref.system, 1, "train", 0, 4)
    assert not np.array_equal(x_tr, x_te) and not np.array_equal(x_tr, x_s1)
    np.testing.assert_array_equal(x_tr, data.sample_chunk(ref.system, 0, "train", 0, 4)[0])


def test_resume_after_kill_equals_uninterrupted(get_design, tmp_path, capsys):
    get_design("kinematic_vehicle")  # cached, so the subprocess does not recompute it
    M, C = 60, 4
    ref = tmp_path / "ref"
    gen("kinematic_vehicle", M, ref, workers=1, chunk_size=C)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "seqampc.cli", "generate", "--system", "kinematic_vehicle", "--samples", str(M),
           "--out", str(out), "--workers", "2", "--chunk-size", str(C), "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=dict(os.environ))
    committed, t0 = 0, time.time()
    try:
        while time.time() - t0 < 120 and proc.poll() is None:
            try:
                committed = json.loads((out / "zarr.json").read_text())["attributes"]["committed_chunks"]
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                committed = 0
            if committed >= 1:
                break
            time.sleep(0.01)
        still_running = proc.poll() is None
        os.killpg(proc.pid, signal.SIGKILL)  # the parent and its workers, like a machine crash
    finally:
        proc.wait(timeout=30)
        proc.stderr.close()
    assert still_running and committed >= 1, "the run finished before it could be killed; raise M"
    partial = data.open_dataset(out)
    assert 0 < len(partial) < M and not partial.attrs["complete"]
    # rerun the same command (here in-process with one worker: the worker count does not matter)
    rc, stdout, _ = run_cli(capsys, "generate", "--system", "kinematic_vehicle", "--samples", M, "--out", out,
                            "--workers", 1, "--chunk-size", C, "--quiet")
    assert rc == 0 and f"{M} verified samples" in stdout
    assert_same(ref, out)
    assert data.open_dataset(out).attrs["complete"]


def test_corrupt_pending_chunks_are_regenerated(kin, tmp_path):
    out = tmp_path / "corrupt"
    gen("kinematic_vehicle", 1, out, workers=1)  # commits chunk 0 only
    pend = out / "pending"
    pend.mkdir()
    (pend / "chunk_00000001.npz").write_bytes(os.urandom(200))  # garbage
    np.savez(pend / "chunk_00000002.npz", x0=np.zeros(3))  # a valid npz of the wrong content
    full = pend / "tmp_full.npz"
    np.savez(full, **{k: np.zeros((4, 40, 4)) for k in "abc"})
    (pend / "chunk_00000003.npz").write_bytes(full.read_bytes()[:300])  # truncated
    full.unlink()
    (pend / ".chunk_00000004.npz.x.tmp").write_bytes(b"half-written")  # an interrupted atomic write
    msgs: list[str] = []
    summary = gen("kinematic_vehicle", 12, out, workers=1, log=msgs.append)
    assert summary.regenerated_corrupt == 3 and sum("corrupt" in m for m in msgs) == 3, msgs
    assert_same(kin[0], out)
    assert not pend.exists()


def test_pending_chunk_roundtrip_and_checks(get_design, tmp_path):
    from seqampc.data.storage import DatasetWriter, trailing_shapes

    s = systems.make("kinematic_vehicle")
    shapes = trailing_shapes(s.nx, s.nu, s.n_p, s.N)
    ident = {k: 0 for k in ("format_version", "system_config", "system_hash", "design_hash", "expert", "seed",
                            "split", "chunk_size")}
    w = DatasetWriter(tmp_path / "w", ident, {"status_names": list(data.STATUS_NAMES)}, shapes)
    C = 3
    res = {"index": np.int64(7), "x0": np.ones((C, s.nx)), "p": np.ones((C, s.n_p)),
           "X": np.zeros((C, s.N + 1, s.nx)), "U": np.zeros((C, s.N, s.nu)), "V": np.zeros((C, s.N, s.nu)),
           "cost": np.zeros(C), "status": np.zeros(C, np.int8), "feasible": np.ones(C, bool),
           "iterations": np.zeros(C, np.int32), "solve_time": np.zeros(C), "wall": np.float64(1.0)}
    w.save_pending(res)
    got = w.load_pending(C)
    assert list(got) == [7] and all(np.array_equal(got[7][k], res[k]) for k in res)
    # a pending chunk of another dataset configuration is refused
    w2 = DatasetWriter.__new__(DatasetWriter)
    w2.__dict__.update(w.__dict__)
    w2.__dict__.pop("fingerprint", None)
    w2.identity = {**ident, "seed": 1}
    msgs = []
    assert w2.load_pending(C, log=msgs.append) == {} and "another dataset configuration" in msgs[0]


def test_dynamic_vehicle_dataset(get_design, tmp_path, capsys):
    get_design("dynamic_vehicle")
    out = tmp_path / "dyn"
    rc, stdout, _ = run_cli(capsys, "generate", "--system", "dynamic_vehicle", "--samples", 2, "--out", out,
                            "--workers", 1, "--chunk-size", 2, "--quiet")
    assert rc == 0, stdout
    ds = data.open_dataset(out)
    assert len(ds) == 2 and ds.X.shape == (2, ds.system.N + 1, 8) and ds.verify().all()


def test_quadcopter_dataset_via_cli(design_cache, tmp_path, capsys):
    base = systems.make("quadcopter")
    # positions, velocities and angular rates from 0.3 x the box of Hose et al. (most starts are feasible; in the
    # full box only about 3% are), attitude angles over their full range
    scale = (0.3,) * 6 + (1.0, 0.3, 1.0, 0.3)
    box = tuple((f * lo, f * hi) for f, (lo, hi) in zip(scale, base.sample_box))
    s = systems.make("quadcopter", sample_box=box)
    from seqampc import design

    with solver_warnings_ignored():
        design.get(s)
    out = tmp_path / "quad"
    rc, stdout, _ = run_cli(capsys, "generate", "--system", "quadcopter", "--set", f"sample_box={box!r}",
                            "--samples", 4, "--out", out, "--workers", 1, "--chunk-size", 4, "--seed", 3,
                            "--max-iter", 60, "--quiet")
    assert rc == 0 and "4 verified samples" in stdout
    ds = data.open_dataset(out)
    assert ds.p.shape == (4, 0) and ds.attrs["system_hash"] == s.config_hash() and ds.attrs["seed"] == 3
    assert ds.attrs["expert"]["max_iter"] == 60 and int(np.max(ds.iterations[:])) <= 60
    rc, stdout, _ = run_cli(capsys, "inspect", out, "--all")
    assert rc == 0 and "re-verified 4 (all) samples: 4 pass" in stdout and "acceptance" in stdout
    with pytest.raises(SeqampcError, match="is a dataset for another system config"):
        data.check_compatible(ds, _fake(ds, system_hash="0" * 16))
    with pytest.raises(SeqampcError, match=r"other settings \(different design_hash\)"):
        data.check_compatible(ds, _fake(ds, design_hash="0" * 16))


def _fake(ds, **attrs):
    class F:
        pass

    f = F()
    f.path, f.attrs = "other", {**ds.attrs, **attrs}
    return f


def test_inspect_random_subset(kin, capsys):
    rc, stdout, _ = run_cli(capsys, "inspect", kin[0], "--n", 5)
    assert rc == 0 and "re-verified 5 random samples: 5 pass" in stdout and "solve time" in stdout


# ----------------------------------------------------------------------------------------------------------------
# bad input: one line on stderr, exit status 2
# ----------------------------------------------------------------------------------------------------------------
def _one_line_error(capsys, *argv, match):
    rc, _, err = run_cli(capsys, *argv)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:") and match in lines[0], err
    return lines[0]


@pytest.mark.parametrize("samples", ["0", "-3", "many"])
def test_bad_sample_count(samples, tmp_path, capsys):
    _one_line_error(capsys, "generate", "--system", "kinematic_vehicle", "--samples", samples, "--out",
                    tmp_path / "x", match="--samples")
    assert not (tmp_path / "x").exists()


def test_bad_inputs(kin, tmp_path, capsys, monkeypatch):
    base = ["generate", "--system", "kinematic_vehicle", "--samples", 3]
    _one_line_error(capsys, "generate", "--system", "nope", "--samples", 3, "--out", tmp_path / "a",
                    match="unknown system")
    line = _one_line_error(capsys, *base, "--out", kin[0], "--seed", 1, "--chunk-size", 4, match="other settings")
    assert "(different seed)" in line and "choose another --out or delete" in line
    _one_line_error(capsys, *base, "--out", kin[0], "--chunk-size", 4, match="already holds 12 samples")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("x")
    _one_line_error(capsys, *base, "--out", foreign, match="not a seqampc dataset")
    _one_line_error(capsys, *base, "--out", tmp_path / "b", "--workers", 0, match="--workers")
    _one_line_error(capsys, *base, "--out", tmp_path / "b", "--max-iter", "lots", match="--max-iter")
    _one_line_error(capsys, *base, "--out", tmp_path / "b", "--split", "dev", match="invalid choice")
    _one_line_error(capsys, *base, "--out", tmp_path / "b", "--ray-address", "127.0.0.1:1", match="--executor ray")
    _one_line_error(capsys, "inspect", tmp_path / "nothing", match="not a seqampc dataset")
    if _has_ray():
        _one_line_error(capsys, *base, "--out", tmp_path / "r", "--executor", "ray", "--ray-address", "127.0.0.1:1",
                        match="127.0.0.1:1")
        assert not (tmp_path / "r").exists()
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    _one_line_error(capsys, *base, "--out", tmp_path / "r", "--executor", "ray", match="pip install seqampc[ray]")


def _has_ray() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def test_cli_default_chunk_size_matches_library():
    assert cli.DEFAULT_CHUNK_SIZE == data.DEFAULT_CHUNK_SIZE


def test_status_codes_extend_the_expert_statuses():
    from seqampc.expert import STATUSES

    assert data.STATUS_NAMES[: len(STATUSES)] == tuple(STATUSES)
