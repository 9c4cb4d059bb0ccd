"""A user's own system: loading modules (--module, $SEQAMPC_MODULES, worker processes), the example double
integrator through design -> generate -> train -> evaluate -> report, and worker processes that exit with
their parent (kill -9) and run one thread each."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import solver_warnings_ignored

from seqampc import cli, data, systems
from seqampc.errors import SeqampcError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "double_integrator.py"


def run_cli(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(capsys, *argv, match: str):
    rc, out, err = run_cli(capsys, *argv)
    assert rc == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    assert match in lines[0], lines[0]
    return lines[0]


def cli_cmd(*argv) -> list[str]:
    return [sys.executable, "-m", "seqampc.cli", *map(str, argv)]


@pytest.fixture(scope="module")
def di():
    """The example system, loaded from its file as `--module examples/double_integrator.py` would."""
    systems.load_modules([str(EXAMPLE)])
    return systems.make("double_integrator")


# ----------------------------------------------------------------------------------------------------------
# loading user modules
# ----------------------------------------------------------------------------------------------------------
def test_load_modules_registers_the_example_once(di):
    assert "double_integrator" in systems.names()
    assert (di.nx, di.nu, di.n_p, di.n_g, di.terminal) == (2, 1, 0, 6, "ellipsoid")
    specs = systems.load_modules([str(EXAMPLE), os.path.relpath(EXAMPLE)])
    assert specs == (str(EXAMPLE), str(EXAMPLE))  # normalised to the absolute path, imported once
    assert systems.user_modules().count(str(EXAMPLE)) == 1
    assert systems.modules_for(di) == list(systems.user_modules())  # what a worker process must import
    # the model: RK4 of the double integrator is exact, x+ = [p + Ts v + Ts^2/2 a, v + Ts a]
    x, u = np.array([0.3, -0.2]), np.array([0.5])
    np.testing.assert_allclose(di.step(x, u), [0.3 - 0.02 + 0.0025, -0.2 + 0.05], atol=1e-12)


def test_module_errors_are_one_line(tmp_path, capsys):
    one_line_error(capsys, "--module", tmp_path / "missing.py", "systems", match="no such file")
    one_line_error(capsys, "--module", "no_such_pkg_xyz.mod", "systems", match="no module named 'no_such_pkg_xyz'")
    one_line_error(capsys, "--module", "not a module", "systems", match="neither a dotted module name")
    bad = tmp_path / "broken_user_system.py"
    bad.write_text("raise RuntimeError('boom\\nsecond line')\n")
    line = one_line_error(capsys, "--module", bad, "systems", match="raised RuntimeError: boom")
    assert "second line" not in line
    assert "broken_user_system" not in sys.modules  # a failed import leaves nothing half-registered


def test_register_checks_the_system_contract(di):
    import dataclasses
    from typing import ClassVar

    base = type(di)

    @dataclasses.dataclass(frozen=True)
    class Bare(systems.System):  # what the user wrote: no disturbance, sampler or constraint labels
        name: ClassVar[str] = "bare"
        state_labels: ClassVar[tuple[str, ...]] = ("p", "v")
        input_labels: ClassVar[tuple[str, ...]] = ("a",)

        def _rhs(self, x, u, p, ops):
            return [x[1], u[0]]

    with pytest.raises(SeqampcError) as err:
        systems.register("bare", Bare)
    msg = str(err.value)
    for member in ("_constraints", "constraint_labels", "_reference", "Q (", "R (", "operating_box",
                   "sample_initial_states", "disturbance"):
        assert member in msg, member
    assert "_rhs" not in msg and "\n" not in msg and "bare" not in systems.names()

    @dataclasses.dataclass(frozen=True)
    class Stopping(base):
        terminal: ClassVar[str] = "stop"

    with pytest.raises(SeqampcError, match="_terminal_equalities.*_hold_input.*project_stopped"):
        systems.register("stopping", Stopping)

    class Undecorated(base):  # its field would silently not be config (not in config_dict, not hashed)
        gain: float = 2.0

    with pytest.raises(SeqampcError, match="frozen=True"):
        systems.register("undecorated", Undecorated)

    @dataclasses.dataclass(frozen=True)
    class OneLabelShort(base):
        @property
        def constraint_labels(self):
            return super().constraint_labels[:-1]

    systems.register("one_label_short", OneLabelShort)  # only an instance can tell
    with pytest.raises(SeqampcError, match="_constraints returns 6 values but constraint_labels has 5"):
        systems.make("one_label_short")


def _fake_distribution(root: Path, name: str, entry_points: str) -> None:
    info = root / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{systems.ENTRY_POINT_GROUP}]\n{entry_points}\n")


def test_installed_packages_register_through_entry_points(di, tmp_path, monkeypatch):
    monkeypatch.setattr(systems, "_REGISTRY", dict(systems._REGISTRY))  # the plugins' systems vanish afterwards
    monkeypatch.setattr(systems, "_DISCOVERED", False)
    (tmp_path / "ep_plugin_mod.py").write_text(
        "from dataclasses import dataclass\nfrom typing import ClassVar\nfrom seqampc import systems\n\n"
        "@dataclass(frozen=True)\nclass Plugged(systems._REGISTRY['double_integrator']):\n"
        "    name: ClassVar[str] = 'plugged_integrator'\n    v_max: float = 0.5\n")
    _fake_distribution(tmp_path, "ep_plugin", "plugged_integrator = ep_plugin_mod:Plugged")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "plugged_integrator" not in systems._REGISTRY  # nothing is loaded before it is needed
    s = systems.make("plugged_integrator")  # a miss loads the entry points
    assert s.name == "plugged_integrator" and s.v_max == 0.5 and s.nx == 2
    assert "plugged_integrator" in systems.names()
    assert systems.modules_for(s)[-1] == "ep_plugin_mod"  # what a worker process imports to rebuild it
    # a broken plugin is one line naming the entry point
    monkeypatch.setattr(systems, "_DISCOVERED", False)
    broken = tmp_path / "broken"
    _fake_distribution(broken, "ep_broken", "broken_system = ep_no_such_module:Thing")
    monkeypatch.syspath_prepend(str(broken))
    with pytest.raises(SeqampcError, match=r"entry point broken_system = 'ep_no_such_module:Thing' failed to load: "
                                           r"ModuleNotFoundError"):
        systems.names()


def test_unknown_system_names_the_module_option(capsys):
    one_line_error(capsys, "design", "--system", "no_such_system", match="--module")


def test_from_config_names_the_recorded_module(di):
    cfg = dict(di.config_dict(), system="not_registered_anywhere")
    with pytest.raises(SeqampcError, match=r"'not_registered_anywhere' is not registered; pass --module /x/y\.py"):
        systems.from_config(cfg, ["/x/y.py"])
    with pytest.raises(SeqampcError, match="pass --module MODULE"):
        systems.from_config(cfg)
    assert systems.from_config(di.config_dict()) == di


def test_cli_module_option_and_environment(tmp_path, design_cache):
    env = dict(os.environ)
    # without the module the CLI does not know the system ...
    r = subprocess.run(cli_cmd("design", "--system", "double_integrator"), capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and "unknown system 'double_integrator'" in r.stderr and "--module" in r.stderr
    # ... with --module after the subcommand, a dotted name found from the current directory, or the variable
    for argv, extra in ((("design", "--system", "double_integrator", "--module", EXAMPLE), {}),
                        (("--module", "examples.double_integrator", "systems"), {}),
                        (("systems",), {"SEQAMPC_MODULES": f"{tmp_path / 'none.py'}{os.pathsep}{EXAMPLE}"})):
        if extra.get("SEQAMPC_MODULES"):
            (tmp_path / "none.py").write_text("")  # an empty module is fine; empty entries are ignored
        dotted = "examples.double_integrator" in argv
        # the dotted name through the installed `seqampc` script, whose sys.path lacks the current directory
        script = Path(sys.executable).with_name("seqampc")
        cmd = [str(script), *map(str, argv)] if dotted and script.exists() else cli_cmd(*argv)
        r = subprocess.run(cmd, capture_output=True, text=True, env={**env, **extra}, cwd=ROOT if dotted else tmp_path,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        assert "double_integrator" in r.stdout


# ----------------------------------------------------------------------------------------------------------
# design: the margins and the tolerance they are accepted with
# ----------------------------------------------------------------------------------------------------------
def test_design_of_the_example_verifies_and_states_its_thresholds(di, design_cache, capsys):
    from seqampc import design

    with solver_warnings_ignored():
        d = design.get(di)
    assert d.rho < 1 and d.alpha > 0 and d.terminal_level > 0
    assert d.K_delta.shape == (1, 2) and d.K_f.shape == (1, 2)
    thr = d.margin_thresholds()
    margins = {k: v for k, v in d.verification.items() if k.endswith("_margin")}
    assert set(margins) == {"contraction_margin", "terminal_decrease_margin", "terminal_constraint_margin"}
    for k, v in margins.items():
        assert v >= thr[k], (k, v)
    # the terminal margins are required positive, not merely >= -round-off
    assert thr["terminal_decrease_margin"] == design.DesignConfig().min_margin == 1e-6
    assert margins["terminal_decrease_margin"] > 1e-6 and margins["terminal_constraint_margin"] > 1e-6
    assert d.verification["terminal_lmi_certificate"] >= design.DesignConfig().min_certificate
    text = d.summary()
    header = next(ln for ln in text.splitlines() if "verification" in ln)
    assert "passes if >= its threshold" in header
    for k in margins:  # every printed margin says whether it passed and against which threshold
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"{k}:"))
        assert f"(pass: >= {thr[k] + 0.0:g})" in line, line


def test_solve_runs_the_expert_on_the_user_system(di, design_cache, capsys):
    rc, out, err = run_cli(capsys, "--module", EXAMPLE, "solve", "--system", "double_integrator", "--steps", 15)
    assert rc == 0, err  # 0: every closed-loop step was verified feasible
    row = next(ln for ln in out.splitlines() if ln.startswith("double_integrator "))
    steps, feasible = (int(a) for a in row.split()[1:3])
    d0, d1 = float(row.split("->")[0].split()[-1]), float(row.split("->")[1].split()[0])
    assert steps == feasible == 15 and d1 < 0.5 * d0  # ||x - x_ref|| shrinks towards the set point


# ----------------------------------------------------------------------------------------------------------
# the whole pipeline on the user system, through the command line
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_user_system_end_to_end(di, tmp_path, design_cache, capsys):
    """design -> generate (new process, --module, 2 workers) -> train -> evaluate -> report (~40 s)."""
    mod = ("--module", EXAMPLE)
    rc, out, _ = run_cli(capsys, *mod, "design", "--system", "double_integrator")
    assert rc == 0 and "double_integrator" in out and "pass" in out
    train, val, test = tmp_path / "train", tmp_path / "val", tmp_path / "test"
    # generation in a fresh process: the CLI imports the module, and so must both of its workers
    r = subprocess.run(cli_cmd(*mod, "generate", "--system", "double_integrator", "--samples", 96, "--out", train,
                               "--workers", 2, "--chunk-size", 16, "--quiet"),
                       capture_output=True, text=True, cwd=tmp_path, env=dict(os.environ), timeout=300)
    assert r.returncode == 0, r.stderr
    assert "96 verified samples (double_integrator, train)" in r.stdout and "2 workers" in r.stdout
    for split, path in (("val", val), ("test", test)):
        rc, out, err = run_cli(capsys, *mod, "generate", "--system", "double_integrator", "--samples", 40, "--out",
                               path, "--split", split, "--workers", 1, "--chunk-size", 16, "--quiet")
        assert rc == 0, err
    ds = data.open_dataset(train)
    assert len(ds) == 96 and ds.system == di and ds.attrs["system_modules"] == [str(EXAMPLE)]
    assert ds.verify().all()  # every stored sample passes the independent check again
    X = np.asarray(ds.X[:])
    assert np.all(np.abs(X[..., 0]) <= di.p_max) and np.all(np.abs(X[..., 1]) <= di.v_max)
    # the same dataset as one worker in this process would produce (chunk streams do not depend on workers)
    one = tmp_path / "one"
    data.generate(di, 96, one, workers=1, chunk_size=16, progress=False)
    np.testing.assert_array_equal(np.asarray(data.open_dataset(one).U[:]), np.asarray(ds.U[:]))

    run = tmp_path / "run"
    rc, out, err = run_cli(capsys, *mod, "train", "--data", train, "--val", val, "--policy", "mlp", "--out", run,
                           "--epochs", 3, "--quiet")
    assert rc == 0, err
    policy_meta = json.loads((run / "policy.json").read_text())
    assert policy_meta["system"] == "double_integrator" and str(EXAMPLE) in policy_meta["system_modules"]

    ev = tmp_path / "eval"
    rc, out, err = run_cli(capsys, *mod, "evaluate", "--run", run, "--data", test, "--out", ev, "--rollouts", 10,
                           "--open-loop-points", 30, "--expert-rollouts", 3, "--quiet")
    assert rc == 0, err
    metrics = json.loads((ev / "metrics.json").read_text())
    assert metrics["system"] == "double_integrator" and metrics["system_hash"] == di.config_hash()
    cl = metrics["closed_loop"]
    assert cl["n"] == 10 and cl["wrapped_safe_pct"] == 100.0  # the wrapper keeps every rollout safe
    assert set(cl["wrapped_violations_pct"]) >= set(di.constraint_labels)

    report = tmp_path / "REPORT.md"
    rc, out, err = run_cli(capsys, *mod, "report", ev, "--out", report)
    assert rc == 0, err
    assert "double_integrator" in report.read_text()


@pytest.mark.slow
def test_ray_tasks_import_the_user_module(di, tmp_path, design_cache):
    """Ray workers know nothing of this process's registry: the task's system_modules bring the system (~15 s)."""
    pytest.importorskip("ray")
    with solver_warnings_ignored():
        local = data.generate(di, 24, tmp_path / "local", workers=1, chunk_size=8, progress=False)
        ray = data.generate(di, 24, tmp_path / "ray", executor="ray", workers=1, chunk_size=8, progress=False)
    assert ray.executor == "ray" and ray.samples == local.samples == 24
    a, b = data.open_dataset(tmp_path / "local"), data.open_dataset(tmp_path / "ray")
    np.testing.assert_array_equal(np.asarray(a.U[:]), np.asarray(b.U[:]))
    assert str(EXAMPLE) in b.attrs["system_modules"]  # with any other user module this process loaded


# ----------------------------------------------------------------------------------------------------------
# worker processes
# ----------------------------------------------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")  # a zombie has exited (it only waits to be reaped)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_the_generate_parent_is_killed(di, tmp_path, design_cache):
    from seqampc import design

    with solver_warnings_ignored():
        design.get(di)  # cached, so the subprocess starts its workers at once
    proc = subprocess.Popen(cli_cmd("--module", EXAMPLE, "generate", "--system", "double_integrator", "--samples",
                                    10**6, "--out", tmp_path / "big", "--workers", 2, "--quiet"),
                            cwd=tmp_path, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    kids: list[int] = []
    try:
        workers, t0 = [], time.time()
        while time.time() - t0 < 120 and proc.poll() is None:
            kids = _children(proc.pid)
            workers = [k for k in kids if "spawn_main" in _cmdline(k)]
            committed = (tmp_path / "big" / "c").exists() or (tmp_path / "big" / "pending").exists()
            if len(workers) == 2 and committed:  # both workers are up and solving
                break
            time.sleep(0.05)
        kids = _children(proc.pid)
        assert proc.poll() is None and len(workers) == 2, "generate did not start 2 workers"
        tracker = [k for k in kids if "resource_tracker" in _cmdline(k)]
        os.kill(proc.pid, signal.SIGKILL)  # the parent only, as `kill -9 PID` does
        proc.wait(timeout=30)
        t0 = time.time()
        while time.time() - t0 < 15 and any(_alive(k) for k in kids):
            time.sleep(0.05)
        left = [(k, _cmdline(k)) for k in kids if _alive(k)]
        assert not left, f"still running {time.time() - t0:.1f} s after the parent died: {left}"
        assert all(not _alive(k) for k in workers + tracker)
    finally:  # never leave processes behind, even when the test fails
        if proc.poll() is None:
            kids += _children(proc.pid)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        for k in kids:
            if _alive(k):
                os.kill(k, signal.SIGKILL)


def test_pool_workers_run_one_thread_and_load_user_modules(di):
    from seqampc.data.executors import THREAD_ENV, LocalExecutor

    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    ex = LocalExecutor(2)
    try:
        futs = [ex._pool.submit(os.getenv, k) for k in THREAD_ENV]
        assert [f.result(timeout=120) for f in futs] == ["1"] * len(THREAD_ENV)
        status = ex._pool.submit(Path.read_text, Path("/proc/self/status")).result(timeout=60)
        threads = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("Threads:")))
        assert threads <= 2, f"{threads} threads in a worker (main + parent watchdog expected)"
        # the worker imported the user module in its initializer: the system is registered there
        assert ex._pool.submit(systems.make, "double_integrator").result(timeout=60) == di
    finally:
        ex.close()
    assert {k: os.environ.get(k) for k in THREAD_ENV} == saved  # the parent's environment is untouched


def test_in_process_generation_leaves_the_callers_threads_alone(di, tmp_path, design_cache):
    import torch

    from seqampc.data.executors import THREAD_ENV

    before = torch.get_num_threads(), {k: os.environ.get(k) for k in THREAD_ENV}
    torch.set_num_threads(2)
    try:
        with solver_warnings_ignored():
            data.generate(di, 8, tmp_path / "inline", workers=1, chunk_size=8, progress=False)
        assert torch.get_num_threads() == 2  # only worker processes are limited to one thread
        assert {k: os.environ.get(k) for k in THREAD_ENV} == before[1]
    finally:
        torch.set_num_threads(before[0])
