"""Threads per process (``--threads`` / ``$SEQAMPC_THREADS``), what the CLI imports, and Adam without dynamo."""

from __future__ import annotations

import subprocess
import sys

import pytest

from seqampc.cli import main
from seqampc.errors import SeqampcError
from seqampc.utils.threads import DEFAULT_THREADS, ENV_VAR, limit_threads, resolve_threads


def test_threads_come_from_the_option_then_the_environment_then_the_default(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert DEFAULT_THREADS == 1
    assert resolve_threads(None) == 1
    assert resolve_threads(None, default=3) == 3
    monkeypatch.setenv(ENV_VAR, " 2 ")
    assert resolve_threads(None) == 2
    assert resolve_threads("4") == 4  # the option wins over the environment
    monkeypatch.setenv(ENV_VAR, "")
    assert resolve_threads(None) == 1  # an empty variable counts as unset


@pytest.mark.parametrize("value", ["0", "-1", "two", "1.5", "nan"])
def test_bad_thread_counts_are_one_line_errors(monkeypatch, value):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with pytest.raises(SeqampcError, match="--threads") as e:
        resolve_threads(value)
    assert "\n" not in str(e.value) and "positive integer" in str(e.value)
    monkeypatch.setenv(ENV_VAR, value)
    with pytest.raises(SeqampcError, match=r"\$SEQAMPC_THREADS"):
        resolve_threads(None)


def test_limit_threads_sets_torch_and_restores_it():
    import torch

    before = torch.get_num_threads()
    other = 2 if before == 1 else 1
    with limit_threads(other) as n:
        assert n == other and torch.get_num_threads() == other
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), limit_threads(other):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("argv", [
    ["evaluate", "--run", "nowhere", "--data", "nowhere", "--out", "nowhere", "--threads", "0"],
    ["train", "--data", "nowhere", "--val", "nowhere", "--policy", "mlp", "--out", "nowhere", "--threads", "x"],
    ["study", "--preset", "ci", "--out", "nowhere", "--threads", "-2"],
    ["demo", "--out", "nowhere", "--threads", "0"],
])
def test_commands_refuse_a_bad_thread_count_before_any_work(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --threads") and "\n" not in err
    assert not any(tmp_path.iterdir())  # nothing was created


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


HEAVY = ("cvxpy", "torch", "casadi", "matplotlib", "zarr", "scipy")


def test_help_and_argument_errors_import_no_heavy_package():
    mods = _modules_after("import contextlib, io\nfrom seqampc.cli import main\n"
                          "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
                          "    main(['--help'])\n"
                          "with contextlib.redirect_stderr(io.StringIO()):\n"
                          "    argv = ['evaluate', '--run', 'r', '--data', 'd', '--out', 'o', '--threads', '0']\n"
                          "    assert main(argv) == 2")
    assert not [m for m in HEAVY if m in mods]
    # and the packages still load on first use
    mods = _modules_after("import seqampc\nassert seqampc.systems.make('quadcopter').nx == 10")
    assert "casadi" in mods and "cvxpy" not in mods and "torch" not in mods


def test_evaluation_names_are_the_functions_whatever_is_imported_first():
    import seqampc.evaluation.evaluate  # noqa: F401  (the submodule first: it must not shadow the function)
    import seqampc.evaluation as ev
    from seqampc.evaluation import EvalConfig, evaluate, open_loop, simulate

    assert callable(evaluate) and evaluate is ev.evaluate and evaluate.__name__ == "evaluate"
    assert callable(open_loop) and open_loop is ev.open_loop and open_loop.__name__ == "open_loop"
    assert EvalConfig().rollouts == 1000 and simulate.__module__ == "seqampc.evaluation.closed_loop"
    with pytest.raises(AttributeError):
        ev.no_such_name  # noqa: B018


def _train_steps(opt_cls, steps=25):
    import torch

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3))
    opt = opt_cls(net.parameters(), lr=3e-2, weight_decay=1e-3)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=2)
    gen = torch.Generator().manual_seed(1)
    x, y = torch.randn(64, 4, generator=gen), torch.randn(64, 3, generator=gen)
    for k in range(steps):
        opt.zero_grad(set_to_none=True)
        loss = (net(x) - y).square().mean()
        loss.backward()
        opt.step()
        sched.step(1.0)  # constant: the plateau schedule lowers the learning rate
        if k == steps // 2:  # a resume in the middle
            state = opt.state_dict()
            opt = opt_cls(net.parameters(), lr=3e-2, weight_decay=1e-3)
            opt.load_state_dict(state)
            sched.optimizer = opt
    return [p.detach().clone() for p in net.parameters()], opt.param_groups[0]["lr"]


def test_eager_adam_takes_exactly_torch_adams_steps():
    import torch

    from seqampc.training.optim import _eager_adam_class

    eager = _eager_adam_class()
    assert eager is not None and issubclass(eager, torch.optim.Adam)
    p_ref, lr_ref = _train_steps(torch.optim.Adam)
    p_new, lr_new = _train_steps(eager)
    assert lr_new == lr_ref < 3e-2
    for a, b in zip(p_ref, p_new):
        assert torch.equal(a, b)


def test_adam_does_not_import_dynamo():
    mods = _modules_after(
        "import torch\nfrom seqampc.training.optim import adam\n"
        "net = torch.nn.Linear(3, 2)\nopt = adam(net.parameters(), lr=1e-3)\n"
        "for _ in range(3):\n"
        "    opt.zero_grad(); net(torch.ones(5, 3)).sum().backward(); opt.step()\n"
        "opt.load_state_dict(opt.state_dict())\nassert type(opt).__name__ == 'EagerAdam'")
    assert "torch" in mods and "torch._dynamo" not in mods


def test_run_study_trains_and_evaluates_with_the_thread_setting(monkeypatch, tmp_path):
    import torch

    from seqampc.study import PRESETS, runner

    seen = []
    monkeypatch.setattr(runner, "_run_study", lambda *a, **k: seen.append(torch.get_num_threads()) or "report")
    monkeypatch.delenv(ENV_VAR, raising=False)
    before = torch.get_num_threads()
    assert runner.run_study(PRESETS["demo"], tmp_path) == "report"
    monkeypatch.setenv(ENV_VAR, "2")
    runner.run_study(PRESETS["demo"], tmp_path)
    runner.run_study(PRESETS["demo"], tmp_path, threads=3)
    assert seen == [1, 2, 3] and torch.get_num_threads() == before


def test_evaluate_and_train_commands_run_with_the_thread_setting(monkeypatch, tmp_path, capsys):
    import torch

    import seqampc.evaluation
    import seqampc.training.loop
    from seqampc.evaluation import EvalResult

    seen = {}

    def fake_evaluate(run, data, out, cfg, log=None):
        seen["evaluate"] = torch.get_num_threads()
        return EvalResult(str(out), {"open_loop": {"n": 1, "feasible_pct": 100.0, "successor_feasible_pct": 100.0}})

    class Result:
        def line(self):
            return "trained"

    def fake_train(cfg, data, val, out, log=None):
        seen["train"] = torch.get_num_threads()
        return Result()

    monkeypatch.setattr(seqampc.evaluation, "evaluate", fake_evaluate)
    monkeypatch.setattr(seqampc.training.loop, "train", fake_train)
    monkeypatch.delenv(ENV_VAR, raising=False)
    before = torch.get_num_threads()
    (tmp_path / "d").mkdir()
    assert main(["evaluate", "--run", "r", "--data", "d", "--out", str(tmp_path / "ev"), "--threads", "3"]) == 0
    assert main(["train", "--data", str(tmp_path / "d"), "--val", str(tmp_path / "d"), "--policy", "mlp",
                 "--out", str(tmp_path / "run")]) == 0
    assert seen == {"evaluate": 3, "train": 1} and torch.get_num_threads() == before
    assert "trained" in capsys.readouterr().out
