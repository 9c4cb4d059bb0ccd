"""Threads per process and import time: ``seqampc evaluate`` / ``train`` with 1 and 2 PyTorch threads, and the
start-up cost of the CLI, each before (an earlier commit's ``src/``) and after (this working tree).

    python benchmarks/threads.py [--before d481625] [--repeats 3] [--work /tmp/seqampc_threads_bench]

Setup (once, kept in ``--work``): kinematic-vehicle datasets (train 1000 / val 100 / test 200, one worker) and a
5-epoch MLP run. Then, interleaved A B A B ... (the machine may be shared; medians are reported):

* ``seqampc evaluate`` of 200 closed-loop MLP rollouts (nominal plant, 200 open-loop points, no expert rollouts,
  no figures): the ``--before`` commit with PyTorch's default threads, and this tree with ``--threads 1`` and 2;
* ``seqampc train`` (MLP 20 epochs, RNN 5 epochs, batch 256) with ``--threads 1`` and 2: the training wall time
  that ``run.json`` records (imports excluded);
* ``seqampc --help`` wall time and the ``-X importtime`` total of ``import seqampc.cli`` plus ``build_parser()``,
  before and after; the wall time of a whole one-epoch ``seqampc train`` process, before and after; and the
  first ``torch.optim.Adam`` vs ``seqampc.training.optim.adam`` construction and step in a fresh process
  (``torch`` already imported; the difference is the ``torch._dynamo`` import).

Writes ``benchmarks/results/threads.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _env(src: Path | None) -> dict:
    env = dict(os.environ)
    env.pop("SEQAMPC_THREADS", None)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(var, None)  # the commands choose their threads themselves
    if src is not None:
        env["PYTHONPATH"] = str(src)
    return env


def _cli(args: list[str], src: Path | None = None, check: bool = True) -> float:
    """Wall time [s] of ``python -m seqampc.cli ARGS`` (``src``: another ``src/`` folder to import from)."""
    t0 = time.perf_counter()
    r = subprocess.run([PY, "-m", "seqampc.cli", *args], env=_env(src), capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if check and r.returncode != 0:
        raise SystemExit(f"seqampc {' '.join(args)} failed:\n{r.stderr[-2000:]}")
    return dt


def prepare(work: Path) -> None:
    from seqampc import data, design, systems
    from seqampc.training import TrainConfig, train

    s = systems.make("kinematic_vehicle")
    d = design.get(s)
    for split, n, seed in (("train", 1000, 1), ("val", 100, 2), ("test", 200, 3)):
        data.generate(s, n, work / split, seed=seed, split=split, workers=1, design=d, progress=False)
    if not (work / "run_mlp" / "policy.safetensors").exists():
        train(TrainConfig(policy="mlp", epochs=5, patience=5, progress=False), work / "train", work / "val",
              work / "run_mlp")


def old_src(rev: str, into: Path) -> Path:
    """``src/`` of commit ``rev`` (git archive), for the "before" runs."""
    tar = into / "src.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "-o", str(tar), rev, "src"], check=True)
    with tarfile.open(tar) as t:
        t.extractall(into, filter="data")
    return into / "src"


def evaluate_time(work: Path, threads: int | None, src: Path | None) -> float:
    out = Path(tempfile.mkdtemp(prefix="eval_", dir=work))
    args = ["evaluate", "--run", str(work / "run_mlp"), "--data", str(work / "test"), "--out", str(out),
            "--rollouts", "200", "--open-loop-points", "200", "--expert-rollouts", "0", "--no-figures", "--quiet"]
    if threads is not None:
        args += ["--threads", str(threads)]
    return _cli(args, src)


def train_time(work: Path, policy: str, epochs: int, threads: int) -> float:
    out = Path(tempfile.mkdtemp(prefix=f"train_{policy}_", dir=work))
    _cli(["train", "--data", str(work / "train"), "--val", str(work / "val"), "--policy", policy, "--out",
          str(out), "--epochs", str(epochs), "--patience", str(epochs), "--threads", str(threads), "--quiet"])
    return json.loads((out / "run.json").read_text())["wall_time"]


def train_total_time(work: Path, src: Path | None) -> float:
    """Wall time of a whole one-epoch ``seqampc train`` process (MLP): mostly start-up and imports."""
    out = Path(tempfile.mkdtemp(prefix="train_total_", dir=work))
    return _cli(["train", "--data", str(work / "train"), "--val", str(work / "val"), "--policy", "mlp", "--out",
                 str(out), "--epochs", "1", "--quiet"], src)


def help_time(src: Path | None) -> float:
    return _cli(["--help"], src)


def importtime_ms(src: Path | None) -> float:
    """``-X importtime`` cumulative time of every top-level import of ``seqampc.cli`` + ``build_parser()`` [ms]."""
    code = "import seqampc.cli as c; c.build_parser()"
    r = subprocess.run([PY, "-X", "importtime", "-c", code], env=_env(src), capture_output=True, text=True,
                       check=True)
    total = 0
    for line in r.stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, cum, name = line.split("|")
        if not name.startswith("  ") and name.strip():  # top level: not nested in another import
            total += int(cum)
    return total / 1e3


ADAM = """
import sys, time, torch
net = torch.nn.Linear(4, 3)
t0 = time.perf_counter()
{make}
net(torch.ones(2, 4)).sum().backward(); opt.step(); opt.zero_grad()
print(time.perf_counter() - t0, 'torch._dynamo' in sys.modules)
"""


def adam_time(ours: bool) -> tuple[float, bool]:
    make = ("from seqampc.training.optim import adam; opt = adam(net.parameters(), lr=1e-3)" if ours
            else "opt = torch.optim.Adam(net.parameters(), lr=1e-3)")
    r = subprocess.run([PY, "-c", ADAM.format(make=make)], env=_env(None), capture_output=True, text=True, check=True)
    dt, dyn = r.stdout.split()
    return float(dt), dyn == "True"


def _med(xs):
    return statistics.median(xs)


def _fmt(xs, unit="s", digits=1):
    return f"{_med(xs):.{digits}f} {unit} ({', '.join(f'{x:.{digits}f}' for x in xs)})"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", default="d481625", help="commit whose src/ is the 'before' (default d481625)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "seqampc_threads_bench"))
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter()
    prepare(work)
    print(f"setup {time.perf_counter() - t_setup:.1f} s", flush=True)
    before_src = old_src(args.before, Path(tempfile.mkdtemp(prefix="before_", dir=work)))

    import torch

    default_threads = torch.get_num_threads()
    ev = {"before": [], "after_1": [], "after_2": []}
    tr = {(p, n): [] for p in ("mlp", "rnn") for n in (1, 2)}
    imp = {"help_before": [], "help_after": [], "importtime_before": [], "importtime_after": [],
           "train_1_epoch_before": [], "train_1_epoch_after": []}
    adam = {"torch": [], "ours": []}
    dynamo = {}
    for rep in range(args.repeats):  # interleaved, so that a change in the machine's load hits every variant
        ev["before"].append(evaluate_time(work, None, before_src))
        ev["after_1"].append(evaluate_time(work, 1, None))
        ev["after_2"].append(evaluate_time(work, 2, None))
        for (pol, n), xs in tr.items():
            xs.append(train_time(work, pol, 20 if pol == "mlp" else 5, n))
        imp["help_before"].append(help_time(before_src))
        imp["help_after"].append(help_time(None))
        imp["importtime_before"].append(importtime_ms(before_src))
        imp["importtime_after"].append(importtime_ms(None))
        imp["train_1_epoch_before"].append(train_total_time(work, before_src))
        imp["train_1_epoch_after"].append(train_total_time(work, None))
        for key, ours in (("torch", False), ("ours", True)):
            dt, dyn = adam_time(ours)
            adam[key].append(dt)
            dynamo[key] = dyn
        print(f"repeat {rep + 1}/{args.repeats}: evaluate before {ev['before'][-1]:.1f} s, after (1 thread) "
              f"{ev['after_1'][-1]:.1f} s", flush=True)

    speedup = _med(ev["before"]) / _med(ev["after_1"])
    rows = [
        "## `seqampc evaluate`: 200 closed-loop MLP rollouts (kinematic vehicle, 160 steps, nominal plant)\n",
        "| variant | wall time, median (runs) |", "|---|---|",
        f"| before ({args.before}, PyTorch default: {default_threads} threads) | {_fmt(ev['before'])} |",
        f"| after, `--threads 1` (the default) | {_fmt(ev['after_1'])} |",
        f"| after, `--threads 2` | {_fmt(ev['after_2'])} |",
        f"\nspeed-up of the default: {speedup:.1f}x\n",
        "## `seqampc train` (training wall time from run.json, imports excluded; 1000 samples, batch 256)\n",
        "| policy, epochs | `--threads 1` | `--threads 2` |", "|---|---|---|",
    ]
    for pol, ep in (("mlp", 20), ("rnn", 5)):
        rows.append(f"| {pol}, {ep} | {_fmt(tr[(pol, 1)], digits=2)} | {_fmt(tr[(pol, 2)], digits=2)} |")
    rows += [
        "\n## Start-up\n",
        "| measurement | before | after |", "|---|---|---|",
        f"| `seqampc --help` wall time | {_fmt(imp['help_before'], digits=2)} | {_fmt(imp['help_after'], digits=2)} |",
        f"| `-X importtime`: `import seqampc.cli` + `build_parser()` | {_fmt(imp['importtime_before'], 'ms', 0)} | "
        f"{_fmt(imp['importtime_after'], 'ms', 0)} |",
        f"| `seqampc train`, whole process, 1 MLP epoch on 1000 samples | "
        f"{_fmt(imp['train_1_epoch_before'], digits=1)} | {_fmt(imp['train_1_epoch_after'], digits=1)} |",
        f"| first optimizer construction + step (torch imported) | `torch.optim.Adam`: {_fmt(adam['torch'], digits=2)}"
        f", imports torch._dynamo: {dynamo['torch']} | `training.optim.adam`: {_fmt(adam['ours'], digits=2)}, "
        f"imports torch._dynamo: {dynamo['ours']} |",
    ]
    table = "\n".join(rows)
    print(table)
    write_results("threads", table, {
        "before": args.before, "repeats": args.repeats, "torch_default_threads": default_threads,
        "evaluate_s": ev, "evaluate_speedup": speedup,
        "train_s": {f"{p}_threads{n}": xs for (p, n), xs in tr.items()},
        "startup": imp, "adam_first_use_s": adam, "adam_imports_dynamo": dynamo,
        "load_average_end": os.getloadavg(),
    })


if __name__ == "__main__":
    main()
