"""The ``seqampc train`` command: ``add_parser(subparsers)`` registers it (wired in by :mod:`seqampc.cli`).

    seqampc train --data DIR --val DIR --policy mlp|rnn --out RUN [--fraction f] [--epochs E] [--patience P]
                  [--batch-size B] [--lr LR] [--device auto|cpu|cuda] [--seed S] [--step-input ...]
                  [--target v|u] [--lr-schedule plateau|cosine|constant] [--checkpoint-every K] [--threads N]
                  [--quiet]

Rerunning the same command on the same ``RUN`` resumes it from its last checkpoint (a larger ``--epochs``
trains further). Mistakes raise :class:`SeqampcError` (one line ``error: ...``, exit status 2).
"""

from __future__ import annotations

import sys

from seqampc.errors import SeqampcError

__all__ = ["add_parser", "check_paths", "cmd_train", "config_from_args"]


def _number(name: str, v, kind=float, low=None, high=None, low_open=False):
    """``v`` (a command-line string) as ``kind``, finite and within ``[low, high]`` (``(low, high]`` if
    ``low_open``), or one line naming the option ``name``."""
    import math

    try:
        x = kind(v)
    except (TypeError, ValueError):
        raise SeqampcError(f"{name} expects {'an integer' if kind is int else 'a number'}, got {v!r}") from None
    if kind is float and not math.isfinite(x):
        raise SeqampcError(f"{name} must be a finite number; got {v!r}")
    if (low is not None and (x <= low if low_open else x < low)) or (high is not None and x > high):
        lo = "" if low is None else f"{'>' if low_open else '>='} {low}"
        hi = "" if high is None else f"<= {high}"
        raise SeqampcError(f"{name} must be {' and '.join(b for b in (lo, hi) if b)}; got {v!r}")
    return x


def add_parser(subparsers):
    """Register ``train`` on an ``argparse`` subparsers object; returns the new parser."""
    p = subparsers.add_parser("train", help="train an AMPC (mlp) or Seq-AMPC (rnn) policy on a dataset")
    p.add_argument("--data", required=True, metavar="DIR", help="training dataset (seqampc generate --split train)")
    p.add_argument("--val", required=True, metavar="DIR", help="validation dataset (early stopping)")
    p.add_argument("--policy", required=True, metavar="mlp|rnn", help="mlp (AMPC) or rnn (Seq-AMPC)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (rerun to resume)")
    p.add_argument("--fraction", default="1.0", metavar="f", help="fraction in (0, 1] of the training set")
    p.add_argument("--epochs", default="1000", metavar="E")
    p.add_argument("--patience", default="100", metavar="P", help="early-stopping patience in epochs")
    p.add_argument("--batch-size", default="256", metavar="B")
    p.add_argument("--lr", default="1e-3", metavar="LR", help="initial Adam learning rate")
    p.add_argument("--lr-schedule", default="plateau", metavar="plateau|cosine|constant")
    p.add_argument("--device", default="auto", metavar="auto|cpu|cuda")
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of this process (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--seed", default="0", metavar="S")
    p.add_argument("--step-input", default=None, metavar="state|prev_input|rollout",
                   help="rnn: what the cell receives at each step (default state)")
    p.add_argument("--target", default=None, metavar="v|u", help="predicted target (default v = u - K_delta x)")
    p.add_argument("--checkpoint-every", default="1", metavar="K", help="resume checkpoint every K epochs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)
    return p


def config_from_args(args):
    """The :class:`TrainConfig` of the command line. Every option is checked here, with its name, before torch is
    imported or a dataset is opened (the numeric ones first: they need nothing but the strings)."""
    from seqampc.training.loop import LR_SCHEDULES, TrainConfig

    opts = dict(fraction=_number("--fraction", args.fraction, float, 0, 1, low_open=True),
                epochs=_number("--epochs", args.epochs, int, 1), patience=_number("--patience", args.patience, int, 1),
                batch_size=_number("--batch-size", args.batch_size, int, 1),
                lr=_number("--lr", args.lr, float, 0, low_open=True), seed=_number("--seed", args.seed, int, 0),
                checkpoint_every=_number("--checkpoint-every", args.checkpoint_every, int, 1))
    if args.lr_schedule not in LR_SCHEDULES:
        raise SeqampcError(f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}; got {args.lr_schedule!r}")
    if args.device not in ("auto", "cpu", "cuda"):
        raise SeqampcError(f"--device must be auto, cpu or cuda; got {args.device!r}")
    if args.policy not in ("mlp", "rnn"):  # = seqampc.policies.KINDS, which TrainConfig checks again (with torch)
        raise SeqampcError(f"unknown policy {args.policy!r}; choose --policy mlp or rnn")
    pc = {}
    if args.step_input is not None:
        if args.policy != "rnn":
            raise SeqampcError("--step-input applies to --policy rnn only")
        pc["step_input"] = args.step_input
    if args.target is not None:
        pc["target"] = args.target
    return TrainConfig(policy=args.policy, policy_config=pc, lr_schedule=args.lr_schedule, device=args.device,
                       progress=not args.quiet, **opts)


def check_paths(args) -> None:
    """Cheap checks of ``--out``, ``--data`` and ``--val`` before any dataset is opened."""
    from pathlib import Path

    from seqampc.utils.io import check_writable

    check_writable(args.out, "--out")
    for opt, path in (("--data", args.data), ("--val", args.val)):
        if not Path(path).exists():
            raise SeqampcError(f"{opt} {path} does not exist; create it with `seqampc generate`")


def cmd_train(args) -> int:
    from seqampc.training.loop import resolve_device, train

    from seqampc.utils.threads import limit_threads, resolve_threads

    cfg = config_from_args(args)
    threads = resolve_threads(args.threads)
    resolve_device(cfg.device)  # --device cuda without CUDA: one line, before the data are read
    check_paths(args)
    with limit_threads(threads):
        result = train(cfg, args.data, args.val, args.out, report=lambda m: print(m, file=sys.stderr, flush=True))
    print(result.line())
    return 0
