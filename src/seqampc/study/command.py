"""CLI of the study: ``seqampc study`` and ``seqampc demo``.

    seqampc study --preset demo|ci|full|second --out DIR [--systems ...] [--seeds 0 1 2] [--device auto|cpu|cuda]
                  [--threads N]
    seqampc demo [--out DIR] [--threads N]        the ``demo`` preset (the README's run command)
"""

from __future__ import annotations

import time

from seqampc.errors import SeqampcError


def _preset(name):
    from seqampc.study import PRESETS

    if name not in PRESETS:
        raise SeqampcError(f"unknown study preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def _seeds(items):
    try:
        return [int(s) for s in items] if items else None
    except ValueError:
        raise SeqampcError(f"--seeds expects integers, got {items}") from None


def _run(cfg, out, device, quiet, threads=None) -> int:
    from pathlib import Path

    from seqampc.study import run_study
    from seqampc.utils.io import check_writable
    from seqampc.utils.threads import resolve_threads

    if device not in ("auto", "cpu", "cuda"):
        raise SeqampcError(f"--device must be auto, cpu or cuda; got {device!r}")
    check_writable(out, "--out")
    threads = resolve_threads(threads)
    t0 = time.perf_counter()
    rep = run_study(cfg, out, device=device, progress=not quiet, log=print, threads=threads).report
    dt = time.perf_counter() - t0
    out = Path(out)
    print(f"\nstudy {cfg.name!r} finished in {dt / 60:.1f} min")
    print(f"  report:   {rep}")
    print(f"  figures:  {out / 'figures'}")
    print(f"  metrics:  {out / 'eval'}/<system>/<run>/metrics.json")
    print(f"  stages:   {out / 'stages.json'} (wall time of every stage)")
    return 0


def cmd_study(args) -> int:
    cfg = _preset(args.preset).select(args.systems, _seeds(args.seeds))
    return _run(cfg, args.out or f"study_{cfg.name}", args.device, args.quiet, args.threads)


def cmd_demo(args) -> int:
    return _run(_preset("demo"), args.out, args.device, args.quiet, args.threads)


def add_parsers(sub) -> None:
    p = sub.add_parser("study", help="the paper's study (generate, train, evaluate, report) from a preset")
    p.add_argument("--preset", required=True, help="demo | ci | full | second")
    p.add_argument("--out", default=None, metavar="DIR", help="study folder (rerun to continue; default study_PRESET)")
    p.add_argument("--systems", nargs="*", default=None, help="subset of the preset's systems")
    p.add_argument("--seeds", nargs="*", default=None, help="training seeds (default: the preset's)")
    p.add_argument("--device", default="auto", help="training device auto | cpu | cuda")
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of training and evaluation (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("demo", help="small end-to-end demo on the kinematic vehicle (~3.5 min on 2 cores)")
    p.add_argument("--out", default="demo", metavar="DIR", help="output folder (default ./demo)")
    p.add_argument("--device", default="auto", help="training device auto | cpu | cuda")
    p.add_argument("--threads", default=None, metavar="N",
                   help="PyTorch threads of training and evaluation (default $SEQAMPC_THREADS or 1; see README)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_demo)
