"""``seqampc systems``, ``design``, ``solve`` and ``run``: the systems, their robust designs and the expert."""

from __future__ import annotations

import json
import time

import numpy as np

from seqampc.cli.common import _design, _positive_int, _sample_start, _system
from seqampc.errors import SeqampcError


def cmd_systems(args) -> int:
    from seqampc import systems

    for name in systems.names():
        s = systems.make(name)
        print(f"{name}: nx={s.nx} nu={s.nu} n_p={s.n_p} N={s.N} Ts={s.Ts} terminal={s.terminal}")
        print(f"  states: {', '.join(f'{a} [{b}]' for a, b in zip(s.state_labels, s.state_units))}")
        print(f"  inputs: {', '.join(f'{a} [{b}]' for a, b in zip(s.input_labels, s.input_units))}")
        print(f"  config hash {s.config_hash()}; fields: {', '.join(k for k in s.config_dict() if k not in ('system', 'model_version'))}")
    return 0


def cmd_design(args) -> int:
    s = _system(args)
    d, path = _design(s, args)
    print(d.summary())
    print(f"artefact: {path}")
    if args.json:
        print(json.dumps(d.to_dict(), indent=1))
    return 0


def _closed_loop(s, d, backend, steps, quiet=False):
    from tqdm import tqdm

    from seqampc.expert import ExpertConfig, RobustNMPC

    mpc = RobustNMPC(s, d, ExpertConfig(backend=backend))
    x0, p = _sample_start(s)
    bar = tqdm(total=steps, desc=f"{s.name} ({backend})", unit="step", disable=quiet, leave=False)
    results = mpc.closed_loop(x0, p, steps=steps, on_step=lambda t, r: bar.update(1))
    bar.close()
    return x0, p, results


def _target_unit(s) -> str:
    """The unit of ``s.target_error``: the system's ``evaluation.target_unit`` if it declares one (``m`` for the
    benchmarks' position error); ``||x-x_ref||`` (no single unit) for the default error; "" for a system's own
    error without a declared unit."""
    from seqampc.systems.base import System

    declared = s.evaluation.target_unit
    if declared is not None:
        return declared
    return "||x-x_ref||" if type(s).target_error is System.target_error else ""


def _summary_row(s, x0, p, results):
    times = np.array([r.solve_time for r in results]) * 1e3
    feas = sum(r.feasible for r in results)
    last = results[-1]
    x_end = last.X[1] if last.feasible else last.x0
    dist0, dist1 = (float(s.target_error(x, p)) for x in (x0, x_end))  # position error, or ||x - x_ref||
    unit = _target_unit(s)
    return (f"{s.name:<18s} {len(results):>5d} {feas:>8d} {np.median(times):>10.2f} {times.max():>9.2f} "
            f"{results[0].cost:>11.3f} {dist0:>8.3f} -> {dist1:<8.3f} {unit:<11s} {results[-1].status}")


HEADER = (f"{'system':<18s} {'steps':>5s} {'feasible':>8s} {'median ms':>10s} {'max ms':>9s} {'first cost':>11s} "
          f"{'dist. to target':>20s} {'unit':<11s} last status")


def cmd_solve(args) -> int:
    s = _system(args)
    d, _ = _design(s, args)
    x0, p, results = _closed_loop(s, d, args.backend, args.steps)
    print(HEADER)
    print(_summary_row(s, x0, p, results))
    return 0 if all(r.feasible for r in results) else 1


def cmd_run(args) -> int:
    from seqampc import systems

    t0 = time.perf_counter()
    rows, failed = [], []
    for name in args.systems or systems.names():
        try:  # one system's failure is its row: the others are still tried
            s = systems.make(name, preset=args.preset)
            d, _ = _design(s, args)
            x0, p, results = _closed_loop(s, d, args.backend, args.steps)
        except SeqampcError as exc:
            failed.append(name)
            rows.append(f"{name:<18s} FAILED: {exc}")
            print(f"  {name}: failed ({exc})", flush=True)
            continue
        rows.append(_summary_row(s, x0, p, results))
        print(f"  {name}: rho={d.rho:.4f}, w_bar={d.w_bar:.2e}, max tightening c*s_N={float(np.max(d.c * d.s[-1])):.3e}",
              flush=True)
    print()
    print(f"robust NMPC expert, backend {args.backend}, {args.steps} closed-loop steps per system (nominal model):")
    print(HEADER)
    for r in rows:
        print(r)
    print(f"total {time.perf_counter() - t0:.1f} s")
    if failed:
        raise SeqampcError(f"{len(failed)} of {len(rows)} systems failed: {', '.join(failed)} (their rows say why)")
    return 0


def add_parsers(sub, add_system) -> None:
    """Register ``systems``, ``design``, ``solve`` and ``run``."""
    p = sub.add_parser("systems", help="list the registered systems")
    p.set_defaults(func=cmd_systems)

    p = sub.add_parser("design", help="compute, verify and print the robust design of a system")
    add_system(p)
    p.add_argument("--recompute", action="store_true", help="ignore the cached artefact")
    p.add_argument("--json", action="store_true", help="also print the artefact as JSON")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("solve", help="run the robust NMPC expert in closed loop for a few steps")
    add_system(p)
    p.add_argument("--steps", type=_positive_int, default=20)
    p.add_argument("--backend", default="auto", choices=["auto", "fatrop", "ipopt"])
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("run", help="main job (small default): design + expert closed loop for every system")
    p.add_argument("--systems", nargs="*", default=None, help="subset of systems (default: all)")
    p.add_argument("--preset", default=None)
    p.add_argument("--steps", type=_positive_int, default=10)
    p.add_argument("--backend", default="auto", choices=["auto", "fatrop", "ipopt"])
    p.set_defaults(func=cmd_run, set=None)
