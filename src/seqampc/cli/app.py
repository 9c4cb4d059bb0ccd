"""The ``seqampc`` parser and entry point: every command group registers its subcommands here, and
:func:`main` turns user errors into one line ``error: ...`` (exit status 2) and an interrupt into what it kept."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from seqampc.cli import datasets, expert
from seqampc.cli.common import _MODULE_HELP, _Parser, load_user_modules
from seqampc.errors import SeqampcError


def build_parser() -> argparse.ArgumentParser:
    """The ``seqampc`` parser with every subcommand (nothing heavy is imported: no torch, no CasADi)."""
    from seqampc import __version__

    ap = _Parser(prog="seqampc", description="Safe learning-based nonlinear MPC.")
    ap.add_argument("--version", action="version", version=f"seqampc {__version__}")
    ap.add_argument("--module", action="append", dest="modules", default=None, metavar="MOD", help=_MODULE_HELP)
    sub = ap.add_subparsers(dest="command", required=True)

    def add_system(p, required=True):
        p.add_argument("--system", required=required,
                       help="quadcopter | kinematic_vehicle | dynamic_vehicle, or a user system (see --module)")
        p.add_argument("--preset", default=None, help="named preset, e.g. 'paper' (the paper's Ts and N)")
        p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a system config field")

    expert.add_parsers(sub, add_system)
    datasets.add_generate_parser(sub, add_system)
    datasets.add_augment_parser(sub)

    from seqampc.aggregation.command import add_parser as add_aggregate_parser
    from seqampc.training.command import add_parser as add_train_parser

    add_train_parser(sub)
    add_aggregate_parser(sub)

    from seqampc.evaluation.command import add_parsers as add_eval_parsers
    from seqampc.study.command import add_parsers as add_study_parsers

    add_eval_parsers(sub)
    add_study_parsers(sub)

    datasets.add_inspect_parser(sub)
    for p in sub.choices.values():  # also accepted after the subcommand: seqampc generate --module MOD ...
        p.add_argument("--module", action="append", dest="modules_after", default=argparse.SUPPRESS, metavar="MOD",
                       help=_MODULE_HELP)
    return ap


def _cache_write_error(exc: OSError) -> str | None:
    """The one line for a file error inside the cache root (``$SEQAMPC_CACHE``: designs, compiled code, expert
    rollouts) that cannot be written, or None for any other error (which is not the cache's)."""
    from pathlib import Path

    from seqampc.utils.identity import cache_root

    names = [n for n in (exc.filename, exc.filename2) if n]
    root = cache_root()
    for name in names:
        p = Path(os.fspath(name)).absolute()
        if p == root.absolute() or root.absolute() in p.parents:
            return (f"cannot write the cache {root} ({exc.strerror or type(exc).__name__}: {p}); set SEQAMPC_CACHE "
                    f"to a writable folder")
    return None


_RESUMABLE = frozenset({"generate", "augment", "train", "aggregate", "study", "demo"})
"""Commands whose finished work survives an interrupt and that a rerun continues."""


def _interrupted(command: str | None) -> str:
    """The line printed on Ctrl-C (or SIGTERM): what the interrupted command kept."""
    if command in _RESUMABLE:
        return "interrupted; finished work is saved, rerun the same command to resume"
    if command == "evaluate":
        return ("interrupted; evaluate writes its results only when it ends, so nothing was written to --out (expert "
                "closed loops already simulated are cached); rerun the same command")
    return "interrupted; nothing was written"


def _remove_if_left_empty(out: str) -> None:
    """Remove the folder ``out`` (created by the failed call) if it holds nothing but, at most, a lock file."""
    from seqampc.utils.lock import LOCK_NAME, only_lock_left

    with contextlib.suppress(OSError):
        if only_lock_left(out):
            for name in os.listdir(out):
                if name == LOCK_NAME:
                    os.unlink(os.path.join(out, name))
            os.rmdir(out)


def _terminate(signum, frame):
    raise KeyboardInterrupt  # a scheduler's SIGTERM unwinds like Ctrl-C: finished work is saved, workers are stopped


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    parser = build_parser()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _terminate)
    args = None
    new_out = None  # an --out folder this call creates: removed again if the call fails leaving it empty
    try:
        args = parser.parse_args(argv)
        out = getattr(args, "out", None)
        new_out = out if isinstance(out, str) and not os.path.lexists(out) else None
        load_user_modules(args)
        rc = int(args.func(args) or 0)
        new_out = None
        return rc
    except SeqampcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(_interrupted(getattr(args, "command", None)), file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`seqampc inspect D | head`): stop quietly, like other tools
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at interpreter exit
        return 141
    except OSError as exc:
        line = _cache_write_error(exc)
        if line is None:
            raise
        print(f"error: {line}", file=sys.stderr)
        return 2
    finally:
        if new_out is not None:
            _remove_if_left_empty(new_out)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
