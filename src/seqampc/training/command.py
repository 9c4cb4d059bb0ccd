"""The ``seqampc train`` command: ``add_parser(subparsers)`` registers it (wired in by :mod:`seqampc.cli`).

    seqampc train --data DIR --val DIR --policy mlp|rnn --out RUN [--fraction f] [--epochs E] [--patience P]
                  [--batch-size B] [--lr LR] [--device auto|cpu|cuda] [--seed S] [--step-input ...]
                  [--target v|u] [--lr-schedule plateau|cosine|constant] [--checkpoint-every K] [--quiet]

Rerunning the same command on the same ``RUN`` resumes it from its last checkpoint (a larger ``--epochs``
trains further). Mistakes raise :class:`SeqampcError` (one line ``error: ...``, exit status 2).
"""

from __future__ import annotations

import sys

from seqampc.errors import SeqampcError

__all__ = ["add_parser", "cmd_train", "config_from_args"]


def _number(name: str, v, kind=float):
    try:
        return kind(v)
    except (TypeError, ValueError):
        raise SeqampcError(f"{name} expects {'an integer' if kind is int else 'a number'}, got {v!r}") from None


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
    p.add_argument("--seed", default="0", metavar="S")
    p.add_argument("--step-input", default=None, metavar="state|prev_input|rollout",
                   help="rnn: what the cell receives at each step (default state)")
    p.add_argument("--target", default=None, metavar="v|u", help="predicted target (default v = u - K_delta x)")
    p.add_argument("--checkpoint-every", default="1", metavar="K", help="resume checkpoint every K epochs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)
    return p


def config_from_args(args):
    from seqampc.training.loop import TrainConfig

    pc = {}
    if args.step_input is not None:
        if args.policy != "rnn":
            raise SeqampcError("--step-input applies to --policy rnn only")
        pc["step_input"] = args.step_input
    if args.target is not None:
        pc["target"] = args.target
    return TrainConfig(policy=args.policy, policy_config=pc, fraction=_number("--fraction", args.fraction),
                       epochs=_number("--epochs", args.epochs, int), patience=_number("--patience", args.patience, int),
                       batch_size=_number("--batch-size", args.batch_size, int), lr=_number("--lr", args.lr),
                       lr_schedule=args.lr_schedule, device=args.device, seed=_number("--seed", args.seed, int),
                       checkpoint_every=_number("--checkpoint-every", args.checkpoint_every, int),
                       progress=not args.quiet)


def cmd_train(args) -> int:
    from seqampc.training.loop import train

    cfg = config_from_args(args)
    result = train(cfg, args.data, args.val, args.out, report=lambda m: print(m, file=sys.stderr, flush=True))
    print(result.line())
    return 0
