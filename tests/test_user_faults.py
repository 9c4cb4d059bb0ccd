"""A new user's second round of faults (issue #25): endless generation (the attempt budget), two writers of one
folder (real processes), incomplete datasets, damaged compiled caches and run records, the integrity of every
array, folders left behind, messages and defaults, and the content identity of runs and evaluations.

The system is the example double integrator (its design takes a few seconds, once per session cache)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_error_line

from seqampc import cli, data, systems
from seqampc.errors import SeqampcError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "double_integrator.py"
MOD = ("--module", str(EXAMPLE))
INFEASIBLE = ("--set", "a_max=0.02", "--set", "disturbance=0.001")
"""Inputs too weak to stop from almost any sampled start: (almost) every attempt is infeasible."""


def _error(capsys, *argv) -> str:
    """Run the CLI: exit status 2, one ``error: ...`` line and no traceback on stderr (progress lines such as
    "computing the robust design" may precede it); return the error line."""
    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert rc == 2 and len(errors) == 1 and "Traceback" not in err and err.rstrip().endswith(errors[0]), (rc, err)
    return errors[0]


def _cmd(*argv) -> list[str]:
    return [sys.executable, "-m", "seqampc.cli", *map(str, argv)]


@pytest.fixture(scope="module")
def di(design_cache):
    """The example system (registered in this process) with its default design in the session cache."""
    from seqampc import design

    systems.load_modules([str(EXAMPLE)])
    s = systems.make("double_integrator")
    design.get(s)
    return s


@pytest.fixture(scope="module")
def di_sets(di, tmp_path_factory):
    """Complete train / val / test sets of the example (40 / 16 / 24 samples)."""
    root = tmp_path_factory.mktemp("di_sets")
    out = {}
    for split, n in (("train", 40), ("val", 16), ("test", 24)):
        data.generate(di, n, root / split, split=split, workers=1, chunk_size=8, progress=False)
        out[split] = root / split
    return out


# ----------------------------------------------------------------------------------------------------------
# 4. the attempt budget
# ----------------------------------------------------------------------------------------------------------
def test_generation_stops_when_nothing_is_feasible_and_keeps_its_work(di, tmp_path, capsys):
    out = tmp_path / "never"
    argv = (*MOD, "generate", "--system", "double_integrator", *INFEASIBLE, "--samples", 50, "--out", out,
            "--workers", 1, "--chunk-size", 8, "--check-after", 16, "--quiet")
    line = _error(capsys, *argv)
    assert "generation stopped" in line and "--min-acceptance 0" in line and str(out) in line, line
    ds = data.open_dataset(out)
    c = ds.attrs["counts"]
    assert c["attempts"] == 16 and ds.attrs["complete"] is False  # stopped after the chunk that reached 16
    assert c["accepted"] + c["surplus"] < 0.01 * c["attempts"]
    ds.check_integrity()
    # a rerun stops again at once, without new attempts (the counts span resumes)
    assert "generation stopped" in cli_error_line(capsys, *argv)
    assert data.open_dataset(out).attrs["counts"]["attempts"] == 16
    # a larger budget goes on from the committed chunks, deterministic in chunk order
    line = cli_error_line(capsys, *argv[:-3], "--check-after", 40, "--quiet")
    assert data.open_dataset(out).attrs["counts"]["attempts"] == 40 and "after 40 attempts" in line


def test_attempt_budget_is_validated_in_one_line(capsys, tmp_path):
    with pytest.raises(SeqampcError, match="min_acceptance"):
        data.AttemptBudget(min_acceptance=1.5)
    with pytest.raises(SeqampcError, match="check_after"):
        data.AttemptBudget(check_after=0)
    line = cli_error_line(capsys, "generate", "--system", "kinematic_vehicle", "--samples", 5, "--out",
                          tmp_path / "x", "--min-acceptance", "2")
    assert "--min-acceptance" in line
    assert not (tmp_path / "x").exists()
    assert not data.AttemptBudget(min_acceptance=0).exhausted(10**6, 0)
    assert data.AttemptBudget(0.5, 10).exhausted(10, 4) and not data.AttemptBudget(0.5, 10).exhausted(9, 0)


# ----------------------------------------------------------------------------------------------------------
# 5. one writer per folder (two real processes), incomplete datasets refused
# ----------------------------------------------------------------------------------------------------------
def _wait_for_lock_owner(path: Path, pid: int, proc, timeout: float = 120.0) -> None:
    lock = path / ".seqampc.lock"
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if lock.is_file() and f"pid {pid} " in lock.read_text():
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError("the first writer never took the lock")


def test_a_second_writer_of_one_folder_gets_one_line(di, di_sets, tmp_path, capsys):
    from seqampc.utils.lock import is_locked

    out = tmp_path / "shared"
    argv = (*MOD, "generate", "--system", "double_integrator", "--samples", 100000, "--out", out, "--workers", 1,
            "--chunk-size", 8, "--quiet")
    first = subprocess.Popen(_cmd(*argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=os.environ.copy())
    try:
        _wait_for_lock_owner(out, first.pid, first)
        second = subprocess.run(_cmd(*argv), capture_output=True, text=True, env=os.environ.copy(), timeout=300)
        lines = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert "being written by another seqampc process" in lines[0] and f"pid {first.pid} " in lines[0]
        assert is_locked(out)
        # training or evaluating on it while it is written: refused, naming why
        line = cli_error_line(capsys, "train", "--data", out, "--val", di_sets["val"], "--policy", "mlp", "--out",
                              tmp_path / "run", "--epochs", 1, "--device", "cpu", "--quiet")
        assert "incomplete" in line and "being written by another process" in line and "--allow-incomplete" in line
        assert not (tmp_path / "run").exists()
    finally:
        if first.poll() is None:
            first.kill()  # killed: the kernel drops its lock, the committed prefix stays consistent
        first.communicate(timeout=120)
    assert not is_locked(out)
    ds = data.open_dataset(out)
    ds.check_integrity()
    assert ds.attrs["complete"] is False and ds.attrs["target_samples"] == 100000
    # no writer any more, but unfinished: refused unless asked for explicitly
    line = cli_error_line(capsys, "evaluate", "--run", tmp_path / "none", "--data", out, "--out", tmp_path / "ev")
    assert "incomplete" in line and "stopped before the end" in line
    if len(ds) >= 8:
        rc = cli.main(["train", "--data", str(out), "--val", str(di_sets["val"]), "--policy", "mlp", "--out",
                       str(tmp_path / "run"), "--epochs", "1", "--device", "cpu", "--quiet", "--allow-incomplete"])
        assert rc == 0
    capsys.readouterr()


def test_a_lock_held_elsewhere_refuses_the_api_too(di, tmp_path):
    """The library call takes the same lock (a held lock: one line; a folder it created and left empty is
    removed with its lock file)."""
    from seqampc.utils.lock import folder_lock

    out = tmp_path / "held"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from seqampc.utils.lock import folder_lock\n"
        f"with folder_lock({str(out)!r}):\n    print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SeqampcError, match="being written by another seqampc process"):
            data.generate(di, 8, out, workers=1, chunk_size=8, progress=False)
    finally:
        holder.kill()
        holder.communicate()
    fresh = tmp_path / "fresh"
    with folder_lock(fresh):
        assert fresh.is_dir()
    assert not fresh.exists()


# ----------------------------------------------------------------------------------------------------------
# 2. damaged compiled expert objects (real files), a compiler that writes garbage, an unwritable cache
# ----------------------------------------------------------------------------------------------------------
needs_cc = pytest.mark.skipif(__import__("shutil").which("gcc") is None and __import__("shutil").which("cc") is None,
                              reason="no C compiler")


def _expert(di, design):
    from seqampc.expert import RobustNMPC

    return RobustNMPC(di, design, codegen=True)


@needs_cc
@pytest.mark.parametrize("damage", ["random", "truncated"])
def test_damaged_cached_objects_are_rebuilt_once(di, tmp_path, monkeypatch, damage):
    from seqampc import design

    d = design.get(di)
    monkeypatch.setenv("SEQAMPC_CACHE", str(tmp_path))
    x0 = np.array([0.5, 0.0])
    want = _expert(di, d).solve(x0)
    objects = sorted((tmp_path / "expert").glob("*/objects/*.o"))
    assert objects and want.feasible
    for o in objects:  # what a crash, a full disk or a copy from another machine leaves
        if damage == "random":
            o.write_bytes(np.random.default_rng(0).bytes(300))
        else:
            with open(o, "r+b") as f:
                f.truncate(o.stat().st_size // 3)
    got = _expert(di, d).solve(x0)  # rebuilt from the source, no error
    assert got.feasible and got.cost == pytest.approx(want.cost, rel=1e-12)
    assert all(o.stat().st_size > 1000 for o in objects)


@needs_cc
def test_objects_that_never_load_are_one_line_naming_the_cache(di, tmp_path, monkeypatch, capsys):
    fake = tmp_path / "fakecc"
    fake.write_text('#!/bin/sh\nwhile [ $# -gt 0 ]; do [ "$1" = "-o" ] && out="$2"; shift; done\n'
                    'head -c 500 /dev/urandom > "$out"\n')
    fake.chmod(0o755)
    cache = tmp_path / "cache"
    from seqampc import design

    design.get(di)
    import shutil

    shutil.copytree(Path(os.environ["SEQAMPC_CACHE"]) / "designs", cache / "designs")
    monkeypatch.setenv("SEQAMPC_CACHE", str(cache))
    monkeypatch.setenv("CC", str(fake))
    monkeypatch.setenv("SEQAMPC_EXPERT_CODEGEN", "1")
    line = _error(capsys, *MOD, "solve", "--system", "double_integrator", "--steps", 1)
    assert "fail to build even after their objects were compiled afresh" in line
    assert str(cache / "expert") in line and "SEQAMPC_EXPERT_CODEGEN=0" in line


def test_an_unwritable_cache_is_one_line(di, tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SEQAMPC_CACHE", str(blocker / "cache"))
    line = _error(capsys, *MOD, "design", "--system", "double_integrator")
    assert "cannot write the cache" in line and "SEQAMPC_CACHE" in line
    from seqampc.expert.codegen import jit_options_in

    with pytest.raises(SeqampcError, match="cannot write the compiled-code cache"):
        jit_options_in(blocker / "cache" / "expert" / "p", "gcc")
