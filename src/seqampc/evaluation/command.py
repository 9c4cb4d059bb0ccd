"""CLI of the evaluation stage: ``seqampc evaluate`` and ``seqampc report``.

    seqampc evaluate --run RUN --data TEST --out EVAL [--rollouts R] [--open-loop-points M] [--disturbance]
                     [--duration S] [--expert-rollouts K] [--seed S] [--gate G] [--gamma F] [--repair K]
                     [--step-timing R] [--protocol paper|anchor] [--first-candidate C] [--no-figures] [--threads N] [--quiet]
    seqampc report EVAL [EVAL ...] --out REPORT.md
"""

from __future__ import annotations

from seqampc.utils.cli_fields import add_field_options, field_values, option_errors
from seqampc.utils.log import to_stderr

EVAL_CONFIG = "seqampc.evaluation.evaluate:EvalConfig"
EVAL_FIELDS = ("rollouts", "open_loop_points", "duration", "disturbance", "disturbance_bound", "expert_rollouts",
               "seed", "naive_saturation", "project_inputs", "gate", "gamma", "repair", "step_timing", "protocol",
               "first_candidate", "figures")
"""The :class:`~seqampc.evaluation.EvalConfig` fields ``seqampc evaluate`` takes as options (flag, type, default
and help from the dataclass: :mod:`seqampc.utils.cli_fields`)."""
EVAL_FLAGS = {"disturbance_bound": "--eps", "naive_saturation": "--no-saturation",
              "project_inputs": "--no-projection", "figures": "--no-figures"}


def cmd_evaluate(args) -> int:
    from seqampc.utils.threads import limit_threads, resolve_threads

    threads = resolve_threads(args.threads)  # before the heavy imports below

    from seqampc.evaluation import evaluate
    from seqampc.utils.io import check_writable

    check_writable(args.out, "--out")  # a file or an unwritable place: one line now, not after the work
    cfg = config_from_args(args)
    from seqampc.data.storage import require_complete

    require_complete(args.data, "--data", args.allow_incomplete)
    notes: list[str] = []
    cfg = fit_to_test_set(cfg, args, log=notes.append)

    def log(message: str) -> None:  # the notes once evaluate has accepted run and data (before its first line)
        while notes:
            to_stderr(notes.pop(0))
        print(message)

    with limit_threads(threads):
        res = evaluate(args.run, args.data, args.out, cfg, log=log)
    ol = res.open_loop
    print(f"open loop ({ol['n']} points): feasible {ol['feasible_pct']:.1f}% at the test state, "
          f"{ol['successor_feasible_pct']:.1f}% at the successor")
    print(f"wrote {args.out}/metrics.json" + "".join(f", {args.out}/{f}" for f in res.figures.values()))
    return 0


def fit_to_test_set(cfg, args, log=print):
    """``cfg`` with what the options left at their defaults fitted to the test set ``args.data`` (``M`` points):
    ``rollouts`` (default 1000) and ``expert_rollouts`` become at most ``M``, and ``open_loop_points`` at most
    ``M`` (given or not), each with a note to ``log``. An explicit ``--rollouts`` above ``M`` is one
    :class:`SeqampcError` line; an unreadable test set is left to :func:`~seqampc.evaluation.evaluate` to report."""
    import dataclasses
    import json
    from pathlib import Path

    try:
        M = int(json.loads((Path(args.data) / "zarr.json").read_text())["attributes"]["n_samples"])
    except (OSError, ValueError, KeyError, TypeError):
        return cfg
    if M < 1:
        return cfg
    given = field_values(args, EVAL_CONFIG, ("rollouts", "open_loop_points", "expert_rollouts"), flags=EVAL_FLAGS)
    if given.get("rollouts", 0) > M:  # asked for explicitly: refused before any note
        from seqampc.errors import SeqampcError

        raise SeqampcError(f"{args.data} has {M} test points, fewer than the {given['rollouts']} rollouts requested; "
                           f"generate more test data or lower --rollouts")
    notes, change = [], {}
    if "rollouts" not in given and cfg.rollouts > M:
        change["rollouts"] = M
        notes.append(f"{M} closed-loop rollouts (the default is {cfg.rollouts}; --rollouts sets another number)")
    if cfg.expert_rollouts > change.get("rollouts", cfg.rollouts):
        change["expert_rollouts"] = change.get("rollouts", cfg.rollouts)
        notes.append(f"{change['expert_rollouts']} expert rollouts")
    if cfg.open_loop_points > M:
        change["open_loop_points"] = M
        what = "--open-loop-points " if "open_loop_points" in given else "the default "
        notes.append(f"{M} open-loop points ({what}{cfg.open_loop_points} is more than it holds)")
    if not change:
        return cfg
    log(f"note: {args.data} holds {M} test points: evaluating {', '.join(notes)}")
    with option_errors(EVAL_FIELDS, flags=EVAL_FLAGS):
        return dataclasses.replace(cfg, **change)


def config_from_args(args):
    """The :class:`~seqampc.evaluation.EvalConfig` of the ``seqampc evaluate`` options (only those given; the
    rest are the dataclass defaults); ``--expert-rollouts`` is capped at ``--rollouts``. One line naming the
    option on a bad value."""
    from seqampc.evaluation.evaluate import EvalConfig

    given = field_values(args, EVAL_CONFIG, EVAL_FIELDS, flags=EVAL_FLAGS)  # parsed by the field types
    given["expert_rollouts"] = min(given.get("expert_rollouts", EvalConfig.expert_rollouts),
                                   given.get("rollouts", EvalConfig.rollouts))  # a prefix of the rollouts
    with option_errors(EVAL_FIELDS, flags=EVAL_FLAGS):
        return EvalConfig(progress=not args.quiet, **given)


def cmd_report(args) -> int:
    from seqampc.evaluation.report import build_report
    from seqampc.utils.io import check_writable

    check_writable(args.out, "--out", kind="file")
    print(f"wrote {build_report(args.evals, args.out).path}")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("evaluate", help="open-loop and closed-loop evaluation of a trained policy -> metrics.json")
    p.add_argument("--run", required=True, metavar="RUN", help="run folder of seqampc train")
    p.add_argument("--data", required=True, metavar="TEST", help="test dataset (seqampc generate --split test)")
    p.add_argument("--out", required=True, metavar="EVAL", help="output folder (metrics.json, figures)")
    add_field_options(p, EVAL_CONFIG, EVAL_FIELDS, flags=EVAL_FLAGS,
                      metavars={"rollouts": "R", "open_loop_points": "M", "duration": "S", "disturbance_bound": "EPS",
                                "expert_rollouts": "K", "seed": "S"},
                      helps={"expert_rollouts": " (at most --rollouts)"})
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of this process (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="evaluate on a test set whose `seqampc generate` has not finished (refused otherwise)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("report", help="paper-style tables (with the paper's numbers) from evaluation folders")
    p.add_argument("evals", nargs="+", metavar="EVAL", help="folders written by seqampc evaluate")
    p.add_argument("--out", required=True, metavar="REPORT.md")
    p.set_defaults(func=cmd_report)
