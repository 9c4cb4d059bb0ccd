"""The ``seqampc aggregate`` command (DAgger rounds): ``add_parser(subparsers)`` registers it.

    seqampc aggregate --run RUN --data D [--data D2 ...] --val V --out DIR [--rounds K] [--rollouts R]
                      [--steps S] [--beta B] [--seed N] [--workers W] [--max-states M] [--epochs E]
                      [--val-share SHARE] [--stride K] [--dedup F] [--chunk-size C] [--lr LR] [--no-disturbed] [--no-evaluate] [--threads N] [--quiet]

Rerunning the same command on ``DIR`` resumes it (a larger ``--rounds`` adds rounds); see
:mod:`seqampc.aggregation.loop`. Mistakes raise :class:`SeqampcError` (one line ``error: ...``, exit status 2).
"""

from __future__ import annotations


from seqampc.utils.cli_fields import add_field_options, field_values, option_errors
from seqampc.utils.log import to_stderr

__all__ = ["AGGREGATE_FIELDS", "add_parser", "cmd_aggregate", "config_from_args"]

AGGREGATE_CONFIG = "seqampc.aggregation.loop:AggregateConfig"
AGGREGATE_FIELDS = ("rounds", "rollouts", "steps", "beta", "seed", "workers", "max_states", "epochs", "val_share",
                    "stride", "dedup", "chunk_size", "disturbed", "evaluate", "lr")
"""The :class:`~seqampc.aggregation.AggregateConfig` fields taken as options (flag, type, default and help from
the dataclass: :mod:`seqampc.utils.cli_fields`)."""
_FLAGS = {"disturbed": "--no-disturbed", "evaluate": "--no-evaluate"}


def add_parser(subparsers):
    """Register ``aggregate`` on an ``argparse`` subparsers object; returns the new parser."""
    p = subparsers.add_parser("aggregate", help="DAgger rounds: label the states the policy visits, retrain "
                                                "warm-started (resumable)")
    p.add_argument("--run", required=True, metavar="RUN", help="trained policy to start from (seqampc train --out)")
    p.add_argument("--data", required=True, action="append", metavar="D",
                   help="its training dataset (rollout starts; retrained on); repeatable: several read as one")
    p.add_argument("--val", required=True, action="append", metavar="V",
                   help="validation dataset (early stopping); repeatable")
    p.add_argument("--out", required=True, metavar="DIR", help="rounds folder (rerun to resume)")
    add_field_options(p, AGGREGATE_CONFIG, AGGREGATE_FIELDS, flags=_FLAGS,
                      metavars={"rounds": "K", "rollouts": "R", "steps": "S", "beta": "B", "seed": "N",
                                "workers": "W", "max_states": "M", "epochs": "E", "val_share": "SHARE", "stride": "K", "dedup": "F",
                                "chunk_size": "C", "lr": "LR"})
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of this process (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_aggregate)
    return p


def config_from_args(args):
    """The :class:`AggregateConfig` of the command line (errors name the option)."""
    from seqampc.aggregation.loop import AggregateConfig

    opts = field_values(args, AGGREGATE_CONFIG, AGGREGATE_FIELDS, flags=_FLAGS)
    with option_errors(AGGREGATE_FIELDS, flags=_FLAGS):
        return AggregateConfig(progress=not args.quiet, **opts)


def cmd_aggregate(args) -> int:
    from seqampc.aggregation.loop import aggregate
    from seqampc.utils.io import check_writable
    from seqampc.utils.threads import limit_threads, resolve_threads

    cfg = config_from_args(args)
    threads = resolve_threads(args.threads)
    check_writable(args.out, "--out")
    with limit_threads(threads):
        one = lambda paths: paths[0] if len(paths) == 1 else paths  # noqa: E731
        result = aggregate(args.run, one(args.data), one(args.val), args.out, cfg,
                           log=to_stderr)
    print(result.line())
    return 0
