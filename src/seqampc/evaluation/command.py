"""CLI of the evaluation stage: ``seqampc evaluate`` and ``seqampc report``.

    seqampc evaluate --run RUN --data TEST --out EVAL [--rollouts R] [--open-loop-points M] [--disturbance]
                     [--duration S] [--expert-rollouts K] [--seed S] [--gate G] [--gamma F]
                     [--protocol paper|anchor] [--first-candidate C] [--no-figures] [--threads N] [--quiet]
    seqampc report EVAL [EVAL ...] --out REPORT.md
"""

from __future__ import annotations

from seqampc.utils.cli_fields import add_field_options, field_values, option_errors

EVAL_CONFIG = "seqampc.evaluation.evaluate:EvalConfig"
EVAL_FIELDS = ("rollouts", "open_loop_points", "duration", "disturbance", "disturbance_bound", "expert_rollouts",
               "seed", "naive_saturation", "project_inputs", "gate", "gamma", "protocol", "first_candidate", "figures")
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
    with limit_threads(threads):
        res = evaluate(args.run, args.data, args.out, cfg, log=print)
    ol = res.open_loop
    print(f"open loop ({ol['n']} points): feasible {ol['feasible_pct']:.1f}% at the test state, "
          f"{ol['successor_feasible_pct']:.1f}% at the successor")
    print(f"wrote {args.out}/metrics.json" + "".join(f", {args.out}/{f}" for f in res.figures.values()))
    return 0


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
