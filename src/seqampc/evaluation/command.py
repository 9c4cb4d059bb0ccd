"""CLI of the evaluation stage: ``seqampc evaluate`` and ``seqampc report``.

    seqampc evaluate --run RUN --data TEST --out EVAL [--rollouts R] [--open-loop-points M] [--disturbance]
                     [--duration S] [--expert-rollouts K] [--seed S] [--no-figures] [--threads N] [--quiet]
    seqampc report EVAL [EVAL ...] --out REPORT.md
"""

from __future__ import annotations

from seqampc.utils.options import float_option as _float
from seqampc.utils.options import int_option as _int


def cmd_evaluate(args) -> int:
    from seqampc.utils.threads import limit_threads, resolve_threads

    threads = resolve_threads(args.threads)  # before the heavy imports below

    from seqampc.evaluation import EvalConfig, evaluate
    from seqampc.utils.io import check_writable

    check_writable(args.out, "--out")  # a file or an unwritable place: one line now, not after the work
    cfg = EvalConfig(
        rollouts=_int("--rollouts", args.rollouts, 1), open_loop_points=_int("--open-loop-points", args.open_loop_points, 1),
        duration=None if args.duration is None else _float("--duration", args.duration), disturbance=args.disturbance,
        disturbance_bound=None if args.eps is None else _float("--eps", args.eps),
        expert_rollouts=min(_int("--expert-rollouts", args.expert_rollouts, 0), _int("--rollouts", args.rollouts, 1)),
        seed=_int("--seed", args.seed, 0), figures=not args.no_figures, progress=not args.quiet,
        naive_saturation=not args.no_saturation, project_inputs=not args.no_projection)
    with limit_threads(threads):
        m = evaluate(args.run, args.data, args.out, cfg)
    ol = m["open_loop"]
    print(f"open loop ({ol['n']} points): feasible {ol['feasible_pct']:.1f}% at the test state, "
          f"{ol['successor_feasible_pct']:.1f}% at the successor")
    print(f"wrote {args.out}/metrics.json" + "".join(f", {args.out}/{f}" for f in m.get("figures", {}).values()))
    return 0


def cmd_report(args) -> int:
    from seqampc.evaluation.report import build_report
    from seqampc.utils.io import check_writable

    check_writable(args.out, "--out", kind="file")
    path = build_report(args.evals, args.out)
    print(f"wrote {path}")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("evaluate", help="open-loop and closed-loop evaluation of a trained policy -> metrics.json")
    p.add_argument("--run", required=True, metavar="RUN", help="run folder of seqampc train")
    p.add_argument("--data", required=True, metavar="TEST", help="test dataset (seqampc generate --split test)")
    p.add_argument("--out", required=True, metavar="EVAL", help="output folder (metrics.json, figures)")
    p.add_argument("--rollouts", default="1000", metavar="R", help="closed-loop rollouts (default 1000)")
    p.add_argument("--open-loop-points", default="1000", metavar="M", help="open-loop test points (default 1000)")
    p.add_argument("--duration", default=None, metavar="S", help="closed-loop length [s] (default per system)")
    p.add_argument("--disturbance", action="store_true", help="also run the plant with the bounded input disturbance")
    p.add_argument("--eps", default=None, metavar="EPS", help="disturbance bound (default: the system's)")
    p.add_argument("--expert-rollouts", default="20", metavar="K",
                   help="rollouts also run with the expert (cost ratio; default 20)")
    p.add_argument("--seed", default="0", metavar="S", help="selects test points and disturbances")
    p.add_argument("--no-saturation", action="store_true",
                   help="apply the naive policy's input without clipping it to the actuator limits")
    p.add_argument("--no-projection", action="store_true",
                   help="check proposals as they are, without clipping them to the tightened input box")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of this process (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("report", help="paper-style tables (with the paper's numbers) from evaluation folders")
    p.add_argument("evals", nargs="+", metavar="EVAL", help="folders written by seqampc evaluate")
    p.add_argument("--out", required=True, metavar="REPORT.md")
    p.set_defaults(func=cmd_report)
