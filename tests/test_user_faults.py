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
    assert "generation stopped" in line and "pass --min-acceptance 0 to go on" in line and str(out) in line, line
    assert "< --min-acceptance 0.002 after 16 attempts" in line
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
        from seqampc.data.label import label  # DAgger's labelled datasets take the same lock

        with pytest.raises(SeqampcError, match="being written by another seqampc process"):
            label(di, np.array([[0.5, 0.0], [0.2, 0.1]]), None, out, workers=1, chunk_size=2, progress=False)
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
@pytest.mark.parametrize("damage", ["random", "truncated"])
def test_a_damaged_compiled_safety_filter_is_rebuilt_once(di, tmp_path, damage):
    """The deployed safety step's cached C library, damaged, is rebuilt once and decides as the SX function does.
    The library is built in another process (a library loaded here must not be overwritten under its mapping)."""
    import subprocess
    import sys

    from seqampc import design
    from seqampc.deploy import compile_filter

    d = design.get(di)
    code = ("import sys; from seqampc import systems, design; from seqampc.deploy import compile_filter; "
            f"systems.load_modules([{str(EXAMPLE)!r}]); s = systems.make('double_integrator'); "
            f"print(compile_filter(s, design.get(s), directory={str(tmp_path)!r}).library)")
    lib = Path(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                              env=os.environ.copy()).stdout.strip().splitlines()[-1])
    assert lib.exists()
    if damage == "random":
        lib.write_bytes(np.random.default_rng(0).bytes(300))
    else:
        with open(lib, "r+b") as fh:
            fh.truncate(lib.stat().st_size // 3)
    f = compile_filter(di, d, directory=tmp_path)  # the damaged file does not load: rebuilt, then used
    assert f.compiled and f.library == lib and lib.stat().st_size > 1000
    ref = compile_filter(di, d, codegen=False)
    x0, V = np.array([0.5, 0.0]), np.zeros((di.N, di.nu))
    for a_, b_ in zip(ref.raw(x0, V, V), f.raw(x0, V, V)):
        np.testing.assert_allclose(np.asarray(b_), np.asarray(a_), rtol=1e-12, atol=1e-12)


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
    # generate, in a fresh process (this one keeps the experts it built): the same line, no folder left (8.)
    out = tmp_path / "never_built"
    r = subprocess.run(_cmd(*MOD, "generate", "--system", "double_integrator", "--samples", 8, "--out", out,
                            "--workers", 1, "--quiet"), capture_output=True, text=True, env=os.environ.copy(),
                       timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and lines[-1].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    assert "fail to build even after" in lines[-1] and not out.exists()


def test_an_unwritable_cache_is_one_line(di, tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SEQAMPC_CACHE", str(blocker / "cache"))
    line = _error(capsys, *MOD, "design", "--system", "double_integrator")
    assert "cannot write" in line and "SEQAMPC_CACHE" in line and str(blocker) in line
    from seqampc.expert.codegen import jit_options_in

    with pytest.raises(SeqampcError, match="cannot write the compiled-code cache"):
        jit_options_in(blocker / "cache" / "expert" / "p", "gcc")


# ----------------------------------------------------------------------------------------------------------
# 6. a damaged run.json; damaged weights of a finished run are rewritten with a message, never silently
# ----------------------------------------------------------------------------------------------------------
def _train_argv(di_sets, run, *extra):
    return ("train", "--data", di_sets["train"], "--val", di_sets["val"], "--policy", "mlp", "--out", run,
            "--epochs", 1, "--batch-size", 16, "--device", "cpu", "--quiet", *extra)


@pytest.fixture(scope="module")
def di_run(di_sets, tmp_path_factory):
    run = tmp_path_factory.mktemp("di_run") / "run"
    assert cli.main([str(a) for a in _train_argv(di_sets, run)]) == 0
    return run


def _copy_run(di_run, tmp_path):
    import shutil

    dst = tmp_path / "run"
    shutil.copytree(di_run, dst)
    return dst


@pytest.mark.parametrize("damage", [b"{\"format\": \"seqampc-run\", \"ident", b"", b"[1, 2]"])
def test_a_damaged_run_json_is_one_line_in_evaluate_and_resume(di_sets, di_run, tmp_path, capsys, damage):
    run = _copy_run(di_run, tmp_path)
    (run / "run.json").write_bytes(damage)
    for argv in (_train_argv(di_sets, run),
                 ("evaluate", "--run", run, "--data", di_sets["test"], "--out", tmp_path / "ev", "--rollouts", 4,
                  "--open-loop-points", 4, "--expert-rollouts", 0, "--no-figures", "--quiet")):
        line = cli_error_line(capsys, *argv)
        assert f"{run / 'run.json'} is damaged" in line, line
    assert not (tmp_path / "ev").exists()


def test_resume_says_it_rewrites_damaged_weights(di_sets, di_run, tmp_path, capsys):
    from seqampc import policies

    run = _copy_run(di_run, tmp_path)
    rc = cli.main([str(a) for a in _train_argv(di_sets, run)])
    err = capsys.readouterr().err
    assert rc == 0 and "nothing to do" in err and "rewriting" not in err  # intact: nothing to do, nothing said
    want = (run / "policy.safetensors").read_bytes()
    (run / "policy.safetensors").write_bytes(want[: len(want) // 2])
    rc = cli.main([str(a) for a in _train_argv(di_sets, run)])
    err = capsys.readouterr().err
    assert rc == 0 and "nothing to do" not in err, err
    assert "policy.safetensors" in err and "rewriting the policy from the best weights" in err
    from safetensors.torch import load as load_bytes
    from safetensors.torch import load_file

    got, ref = load_file(str(run / "policy.safetensors")), load_bytes(want)
    assert set(got) == set(ref) and all((got[k] == ref[k]).all() for k in ref)  # the same best weights again
    policies.load(run)


# ----------------------------------------------------------------------------------------------------------
# 7. every array the dataset claims is covered by the integrity check
# ----------------------------------------------------------------------------------------------------------
def test_a_deleted_status_or_iterations_chunk_is_detected(di_sets, tmp_path, capsys):
    import shutil

    src = di_sets["train"]
    ds = data.open_dataset(src)
    assert ds.attrs["chunks_stored"] == "all"
    names = ["status", "iterations", "solve_time", "x0"] + (["rejected/status", "rejected/iterations",
                                                             "rejected/solve_time"] if ds.n_rejected else [])
    for name in names:
        ndim = len(json.loads((src / name / "zarr.json").read_text())["shape"])
        key = Path("c", *["0"] * ndim)  # the first chunk's file
        assert (src / name / key).is_file(), name  # all-zero chunks are stored too
        bad = tmp_path / name.replace("/", "_")
        shutil.copytree(src, bad)
        (bad / name / key).unlink()
        line = cli_error_line(capsys, "inspect", bad)
        assert f"array {name}, chunk file {bad / name / key}" in line and "is missing" in line, line


# ----------------------------------------------------------------------------------------------------------
# 13. runs and evaluations record the content identity of their datasets and design; inspect shows them
# ----------------------------------------------------------------------------------------------------------
def test_runs_and_evaluations_record_what_they_were_made_from(di_sets, di_run, tmp_path, capsys):
    import shutil

    from seqampc.training import run_identity

    run_json = json.loads((di_run / "run.json").read_text())
    c = run_json["content"]
    tr, va = data.open_dataset(di_sets["train"]), data.open_dataset(di_sets["val"])
    assert c["design_hash"] == tr.attrs["design_hash"]
    assert [r["content_hash"] for r in c["train"]] == [tr.content_hash()]
    assert [r["content_hash"] for r in c["val"]] == [va.content_hash()] and tr.content_hash() != va.content_hash()
    assert c["train"][0]["hash"] == run_json["identity"]["train"]  # the manifest hash the identity holds
    # provenance, not identity: the run identity of these settings is what it always was (no content key)
    assert "content" not in run_json["identity"] and not any("content" in k for k in run_json["identity"])
    # the same settings, other content (what a changed expert would give): the manifests agree, the content not
    other = tmp_path / "train"
    shutil.copytree(di_sets["train"], other)
    import zarr

    g = zarr.open_group(str(other), mode="r+")
    g["cost"][0] = g["cost"][0] * (1 + 1e-9)
    assert data.open_dataset(other).manifest()["hash"] == tr.manifest()["hash"]
    assert data.open_dataset(other).content_hash() != tr.content_hash()
    from seqampc.training.loop import TrainConfig

    cfg = TrainConfig(policy="mlp", epochs=1, batch_size=16, device="cpu", progress=False)
    assert run_identity(cfg, other, di_sets["val"]) == run_identity(cfg, di_sets["train"], di_sets["val"])

    # resuming the run on the other content is refused: it would mix data and misrecord what it was trained on
    run = _copy_run(di_run, tmp_path)
    line = cli_error_line(capsys, "train", "--data", other, "--val", di_sets["val"], "--policy", "mlp", "--out", run,
                          "--epochs", 1, "--batch-size", 16, "--device", "cpu", "--quiet")
    assert "trained on other train data" in line and tr.content_hash() in line

    ev = tmp_path / "ev"
    assert cli.main(["evaluate", "--run", str(di_run), "--data", str(di_sets["test"]), "--out", str(ev),
                     "--rollouts", "4", "--open-loop-points", "4", "--expert-rollouts", "0", "--no-figures",
                     "--quiet"]) == 0
    m = json.loads((ev / "metrics.json").read_text())
    te = data.open_dataset(di_sets["test"])
    assert m["content"]["test"][0]["content_hash"] == te.content_hash() and m["content"]["run"] == c
    assert m["content"]["design_hash"] == c["design_hash"]
    capsys.readouterr()
    for folder, wants in ((di_run, [tr.content_hash(), va.content_hash(), c["design_hash"]]),
                          (ev, [te.content_hash(), tr.content_hash(), c["design_hash"]]),
                          (di_sets["train"], [tr.content_hash()])):
        assert cli.main(["inspect", str(folder)]) == 0
        out = capsys.readouterr().out
        assert all(w in out for w in wants), out


# ----------------------------------------------------------------------------------------------------------
# 14. the report splits the interventions into safety-driven and cost-only ones, beside the cost ratio
# 11. its title and notes do not assume the paper's systems
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def di_eval(di_sets, di_run, tmp_path_factory):
    ev = tmp_path_factory.mktemp("di_eval") / "ev"
    assert cli.main(["evaluate", "--run", str(di_run), "--data", str(di_sets["test"]), "--out", str(ev),
                     "--rollouts", "6", "--open-loop-points", "6", "--expert-rollouts", "3", "--disturbance",
                     "--no-figures", "--quiet"]) == 0
    return ev


def test_interventions_are_split_into_safety_driven_and_cost_only(di_eval, tmp_path):
    from seqampc.evaluation.report import build_report

    m = json.loads((di_eval / "metrics.json").read_text())
    for block in ("closed_loop", "closed_loop_disturbed"):
        c = m[block]
        assert c["safety_intervention_steps_pct"] + c["cost_only_intervention_steps_pct"] == pytest.approx(
            c["intervention_steps_pct"])
        assert c["safety_intervention_rollouts_pct"] + c["cost_only_intervention_rollouts_pct"] == pytest.approx(
            c["intervention_rollouts_pct"])
        # a step counted as safety-driven failed State or Term.: at most the share those reasons have
        n_steps = c["n_steps"]
        k_safe = round(c["safety_intervention_steps_pct"] * n_steps / 100)
        r = c["reasons_pct"]
        assert k_safe <= round((r["state"] + r["terminal"]) * r["n"] / 100) + 1
    text = build_report([di_eval], tmp_path / "R.md").path.read_text()
    assert text.startswith("# Safe Seq-AMPC evaluation report: ") and "reproduction" not in text.splitlines()[0]
    assert "Paper numbers" not in text and "the paper's in the same unit" not in text  # no paper columns here
    assert f"M1 content: design {m['content']['design_hash']}, test {m['content']['test'][0]['content_hash']}" in text
    t4b = text.split("## Table 4b: safety-driven and cost-only interventions")[1].split("\n## ")[0]
    lines = [ln for ln in t4b.splitlines() if ln.startswith("|")]
    header = [h.strip() for h in lines[0].strip("|").split("|")]
    rows = [dict(zip(header, (c.strip() for c in ln.strip("|").split("|")))) for ln in lines[2:]]
    assert [r["Plant"] for r in rows] == ["nominal", f"disturbed (eps {m['closed_loop_disturbed']['disturbance']:g})"]
    nom = rows[0]
    c = m["closed_loop"]
    assert nom["Safety-driven [% steps]"].startswith(f"{c['safety_intervention_steps_pct']:.1f}")
    assert nom["Cost-only [% steps]"].startswith(f"{c['cost_only_intervention_steps_pct']:.1f}")
    assert nom["Cost ratio (mean)"].startswith(f"{c['cost_ratio']['mean']:.2f}") or c["cost_ratio"]["n"] == 0
    # the paper's tables keep their columns
    assert "| State [% steps] | Term. [% steps] | Cost [% steps] |" in text.replace("  ", " ")


def test_evaluations_without_the_split_show_dashes_or_a_note(di_eval, tmp_path):
    import shutil

    from seqampc.evaluation.report import build_report

    old = tmp_path / "old"
    shutil.copytree(di_eval, old)
    m = json.loads((old / "metrics.json").read_text())
    m["seed"] = 1  # another seed of the same group: one row, one seed with the split and one without
    for block in ("closed_loop", "closed_loop_disturbed"):
        for k in [k for k in m[block] if k.startswith(("safety_", "cost_only_"))]:
            del m[block][k]
    (old / "metrics.json").write_text(json.dumps(m))
    t4b = build_report([old], tmp_path / "R.md").path.read_text().split("## Table 4b")[1].split("\n## ")[0]
    assert "Not shown: none of these evaluations records" in t4b and "|" not in t4b
    t4b = build_report([old, di_eval], tmp_path / "R2.md").path.read_text().split("## Table 4b")[1].split("\n## ")[0]
    assert t4b.count("| nominal |") == 1 and "rerun `seqampc evaluate`" in t4b  # the seed that has it


# ----------------------------------------------------------------------------------------------------------
# 3. `seqampc run` reports every system; 11. the error column's unit is the system's
# ----------------------------------------------------------------------------------------------------------
def test_run_reports_each_system_past_a_failing_one(di, capsys):
    rc = cli.main([*MOD, "run", "--systems", "no_such_system", "double_integrator", "--steps", "2"])
    out, err = capsys.readouterr()
    assert rc == 2 and err.strip().splitlines()[-1].startswith("error: 1 of 2 systems failed: no_such_system"), err
    assert "Traceback" not in err
    table = out.split("last status")[1]
    bad = next(ln for ln in table.splitlines() if ln.startswith("no_such_system"))
    good = next(ln for ln in table.splitlines() if ln.startswith("double_integrator"))
    assert "FAILED: unknown system 'no_such_system'" in bad
    assert " ||x-x_ref|| " in good and "[m]" not in out  # the example's error is ||x - x_ref||, not metres


def test_the_error_unit_is_the_systems(di):
    from seqampc.cli import _target_unit

    assert _target_unit(systems.make("kinematic_vehicle")) == "m"  # the benchmarks' position error
    assert _target_unit(systems.make("double_integrator")) == "||x-x_ref||"


# ----------------------------------------------------------------------------------------------------------
# 8. failed commands leave no empty --out folder; an interrupted evaluate says nothing was written
# ----------------------------------------------------------------------------------------------------------
def test_a_failed_train_leaves_no_empty_run_folder(di_sets, tmp_path, capsys, monkeypatch):
    from seqampc.training import loop

    def fail(*a, **k):
        raise SeqampcError("simulated failure after the run folder was made")

    monkeypatch.setattr(loop, "_splits", fail)
    run = tmp_path / "runs" / "r1"
    assert "simulated failure" in cli_error_line(capsys, *_train_argv(di_sets, run))
    assert not run.exists()
    existing = tmp_path / "mine"
    existing.mkdir()  # a folder the user made is theirs: kept even when empty
    cli_error_line(capsys, *_train_argv(di_sets, existing))
    assert existing.is_dir()


def test_an_interrupted_evaluate_says_nothing_was_written(di_sets, di_run, tmp_path, capsys, monkeypatch):
    import importlib

    ev_mod = importlib.import_module("seqampc.evaluation.evaluate")

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev_mod, "_closed_loops", interrupt)
    out = tmp_path / "ev"
    rc = cli.main(["evaluate", "--run", str(di_run), "--data", str(di_sets["test"]), "--out", str(out), "--rollouts",
                   "4", "--open-loop-points", "4", "--expert-rollouts", "0", "--no-figures", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 130 and err[-1].startswith("interrupted; evaluate writes its results only when it ends")
    assert "finished work is saved" not in err[-1] and not out.exists()


# ----------------------------------------------------------------------------------------------------------
# 9. "another system config" names the fields that differ
# ----------------------------------------------------------------------------------------------------------
def test_another_system_config_names_the_differing_fields(di, di_sets, capsys):
    from seqampc.utils.identity import require_same

    line = _error(capsys, *MOD, "generate", "--system", "double_integrator", "--set", "p_max=1.5", "--samples", 40,
                  "--out", di_sets["train"], "--quiet")
    assert "for another system config (double_integrator " in line and ": different p_max)" in line, line
    a, b = di.config_dict(), di.replace(v_max=0.5, a_max=2.0).config_dict()
    other = {"system": "kinematic_vehicle", "system_hash": "h3", "system_config": systems.make("kinematic_vehicle")
             .config_dict()}
    with pytest.raises(SeqampcError, match=r"\(kinematic_vehicle h3 != double_integrator h1\); fix"):  # no field list
        require_same("dataset", {"system": "double_integrator", "system_hash": "h1", "system_config": a}, other, "D",
                     "fix")
    with pytest.raises(SeqampcError, match=r"!= double_integrator h1: different v_max, a_max\); fix"):
        require_same("dataset", {"system": "double_integrator", "system_hash": "h1", "system_config": a},
                     {"system": "double_integrator", "system_hash": "h2", "system_config": b}, "D", "fix")


# ----------------------------------------------------------------------------------------------------------
# 10. evaluate fits its defaults to the test set, with a note; an explicit --rollouts above it is one line
# ----------------------------------------------------------------------------------------------------------
def test_evaluate_defaults_to_what_the_test_set_holds(di_sets, di_run, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = cli.main(["evaluate", "--run", str(di_run), "--data", str(di_sets["test"]), "--out", str(out),
                   "--open-loop-points", "500", "--expert-rollouts", "0", "--no-figures", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0, err
    note = next(ln for ln in err.splitlines() if ln.startswith("note: "))
    assert "holds 24 test points: evaluating 24 closed-loop rollouts (the default is 1000" in note
    assert "24 open-loop points (--open-loop-points 500 is more than it holds)" in note
    m = json.loads((out / "metrics.json").read_text())
    assert m["eval_config"]["rollouts"] == 24 and m["closed_loop"]["n"] == 24 and m["open_loop"]["n"] == 24
    line = cli_error_line(capsys, "evaluate", "--run", di_run, "--data", di_sets["test"], "--out", tmp_path / "ev2",
                          "--rollouts", 100)
    assert "has 24 test points, fewer than the 100 rollouts requested" in line
    # the notes come only once evaluate accepted run and data: a refusal is still exactly one line
    line = cli_error_line(capsys, "evaluate", "--run", tmp_path / "missing", "--data", di_sets["test"], "--out",
                          tmp_path / "ev3")
    assert "does not exist" in line


# ----------------------------------------------------------------------------------------------------------
# 12. the README says how to call seqampc after `make run`
# ----------------------------------------------------------------------------------------------------------
def test_readme_says_how_to_call_seqampc_after_make_run():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Two commands")[1].split("\n## ")[0]
    assert "`.venv/bin/seqampc`" in quick and "source .venv/bin/activate" in quick
