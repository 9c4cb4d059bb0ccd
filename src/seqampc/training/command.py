"""The ``seqampc train`` command: ``add_parser(subparsers)`` registers it (wired in by :mod:`seqampc.cli`).

    seqampc train --data DIR [--data DIR2 ...] --val DIR [--val DIR2 ...] --policy mlp|rnn --out RUN
                  [--fraction f] [--epochs E] [--patience P] [--batch-size B] [--lr LR] [--device auto|cpu|cuda]
                  [--seed S] [--step-input ...] [--target v|u] [--lr-schedule plateau|cosine|constant]
                  [--checkpoint-every K] [--threads N] [--init-from RUN] [--quiet]

Rerunning the same command on the same ``RUN`` resumes it from its last checkpoint (a larger ``--epochs``
trains further). Mistakes raise :class:`SeqampcError` (one line ``error: ...``, exit status 2).
"""

from __future__ import annotations


from seqampc.errors import SeqampcError
from seqampc.policies.kinds import KIND_NAMES, POLICY_LABELS, REGISTRY, RNN
from seqampc.utils.cli_fields import add_field_options, field_values, option_errors, option_name
from seqampc.utils.log import to_stderr

__all__ = ["add_parser", "check_paths", "cmd_train", "config_from_args"]


TRAIN_CONFIG = "seqampc.training.loop:TrainConfig"
TRAIN_FIELDS = ("fraction", "epochs", "patience", "batch_size", "lr", "lr_schedule", "device", "seed",
                "checkpoint_every", "init_from", "loss", "feasibility_weight", "terminal_weight", "feasibility_margin",
                "cost_weight")
"""The :class:`~seqampc.training.TrainConfig` fields ``seqampc train`` takes as options (flag, type, default and
help from the dataclass: :mod:`seqampc.utils.cli_fields`)."""
POLICY_CONFIG = REGISTRY[RNN].config  # "seqampc.policies.rnn:RNNConfig"
POLICY_FIELDS = ("topology", "step_input", "target")
"""Policy config fields (``TrainConfig.policy_config``) taken as options; ``target`` is also an MLPConfig field."""
_RANGES = {"fraction": (0, 1, True), "epochs": (1, None, False), "patience": (1, None, False),
           "batch_size": (1, None, False), "lr": (0, None, True), "seed": (0, None, False),
           "checkpoint_every": (1, None, False), "feasibility_weight": (0, None, False),
           "terminal_weight": (0, None, False), "cost_weight": (0, None, False), "feasibility_margin": (0, None, False)}
"""``(low, high, low_open)`` of the numeric options: TrainConfig checks the same, but constructing it imports
torch (its policy_config check), and a mistyped number must fail before that."""


def _check_range(name: str, text: str, x, low=None, high=None, low_open=False) -> None:
    """One line naming the option ``name`` if ``x`` (parsed from ``text``) is outside ``[low, high]`` (``(low,
    high]`` if ``low_open``)."""
    if (low is not None and (x <= low if low_open else x < low)) or (high is not None and x > high):
        lo = "" if low is None else f"{'>' if low_open else '>='} {low}"
        hi = "" if high is None else f"<= {high}"
        raise SeqampcError(f"{name} must be {' and '.join(b for b in (lo, hi) if b)}; got {text!r}")


def add_parser(subparsers):
    """Register ``train`` on an ``argparse`` subparsers object; returns the new parser."""
    p = subparsers.add_parser("train", help=f"train an {' or '.join(f'{POLICY_LABELS[k]} ({k})' for k in KIND_NAMES)} "
                                            f"policy on a dataset")
    p.add_argument("--data", required=True, metavar="DIR", action="append",
                   help="training dataset (seqampc generate --split train); repeat to train on several compatible "
                        "datasets (same system config and design) concatenated")
    p.add_argument("--val", required=True, metavar="DIR", action="append",
                   help="validation dataset (early stopping); may repeat like --data")
    p.add_argument("--policy", required=True, metavar="|".join(KIND_NAMES),
                   help=" or ".join(f"{k} ({POLICY_LABELS[k]})" for k in KIND_NAMES))
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (rerun to resume)")
    add_field_options(p, TRAIN_CONFIG, TRAIN_FIELDS,
                      metavars={"fraction": "f", "epochs": "E", "patience": "P", "batch_size": "B", "lr": "LR",
                                "lr_schedule": "plateau|cosine|constant", "device": "auto|cpu|cuda", "seed": "S",
                                "checkpoint_every": "K", "init_from": "RUN", "loss": "mse|mae",
                                "feasibility_weight": "W", "terminal_weight": "W", "feasibility_margin": "M",
                                "cost_weight": "W"})
    add_field_options(p, POLICY_CONFIG, POLICY_FIELDS,
                      metavars={"topology": "paper|stacked", "step_input": "encoding|state|prev_input|rollout",
                                "target": "v|u"},
                      helps={"topology": " (rnn only)", "step_input": " (rnn only)"})
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of this process (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="train on a dataset whose `seqampc generate` has not finished (refused otherwise)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)
    return p


def config_from_args(args):
    """The :class:`TrainConfig` of the command line. Every option is checked here, with its name, before torch is
    imported or a dataset is opened (the numeric ones first: they need nothing but the strings)."""
    from seqampc.training.loop import LR_SCHEDULES, TrainConfig

    opts = field_values(args, TRAIN_CONFIG, TRAIN_FIELDS)  # types (NaN, inf refused), named by the option
    for name, (low, high, low_open) in _RANGES.items():
        if name in opts:
            _check_range(option_name(name), getattr(args, name), opts[name], low, high, low_open)
    if opts.get("lr_schedule", "plateau") not in LR_SCHEDULES:
        raise SeqampcError(f"--lr-schedule must be one of {', '.join(LR_SCHEDULES)}; got {opts['lr_schedule']!r}")
    if opts.get("loss", "mse") not in ("mse", "mae"):  # = loop.LOSSES
        raise SeqampcError(f"--loss must be mse or mae; got {opts['loss']!r}")
    if opts.get("device", "auto") not in ("auto", "cpu", "cuda"):
        raise SeqampcError(f"--device must be auto, cpu or cuda; got {opts['device']!r}")
    if args.policy not in KIND_NAMES:  # TrainConfig checks it again
        raise SeqampcError(f"unknown policy {args.policy!r}; choose --policy {' or '.join(KIND_NAMES)}")
    pc = field_values(args, POLICY_CONFIG, POLICY_FIELDS)
    for name in ("topology", "step_input"):
        if name in pc and args.policy != RNN:
            raise SeqampcError(f"{option_name(name)} applies to --policy {RNN} only")
    with option_errors(TRAIN_FIELDS + POLICY_FIELDS):
        return TrainConfig(policy=args.policy, policy_config=pc, progress=not args.quiet, **opts)


def check_paths(args) -> None:
    """Cheap checks of ``--out``, ``--data``, ``--val`` and ``--init-from`` before any dataset is opened."""
    from pathlib import Path

    from seqampc.data.storage import require_complete
    from seqampc.utils.io import check_writable

    check_writable(args.out, "--out")
    for opt, paths in (("--data", args.data), ("--val", args.val)):
        for path in [paths] if isinstance(paths, str) else paths:
            if not Path(path).exists():
                raise SeqampcError(f"{opt} {path} does not exist; create it with `seqampc generate`")
            require_complete(path, opt, getattr(args, "allow_incomplete", False))
    if getattr(args, "init_from", None):
        from seqampc.training.warm import source_dir

        source_dir(args.init_from)


def cmd_train(args) -> int:
    from seqampc.training.loop import resolve_device, train

    from seqampc.utils.threads import limit_threads, resolve_threads

    cfg = config_from_args(args)
    threads = resolve_threads(args.threads)
    resolve_device(cfg.device)  # --device cuda without CUDA: one line, before the data are read
    check_paths(args)
    with limit_threads(threads):
        result = train(cfg, args.data, args.val, args.out, log=to_stderr)
    print(result.line())
    return 0
