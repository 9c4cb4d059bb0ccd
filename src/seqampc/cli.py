"""The ``seqampc`` command.

    seqampc systems                         list systems, their sizes and config fields
    seqampc design --system NAME            compute (or load), verify and print the robust design
    seqampc solve  --system NAME            a few closed-loop steps of the robust NMPC expert
    seqampc run                             the main job on a small default: design + closed loop for every system

Config overrides: ``--set FIELD=VALUE`` (repeatable; values are Python literals such as ``2.5`` or
``(0.0, 1.0)``, parsed with ``ast.literal_eval``, never ``eval``). ``--preset paper`` selects the paper's literal
sampling times and horizons. User mistakes print one line ``error: ...`` and exit with status 2.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time

import numpy as np

from seqampc.errors import SeqampcError


def _parse_sets(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SeqampcError(f"--set expects FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = ast.literal_eval(v.strip())
        except (ValueError, SyntaxError):
            out[k.strip()] = v.strip()
    return out


def _system(args):
    from seqampc import systems

    return systems.make(args.system, preset=args.preset, **_parse_sets(args.set))


def _design(system, args, quiet=False):
    from seqampc import design

    say = (lambda m: None) if quiet else (lambda m: print(f"  {m}", flush=True))
    path = design.artefact_path(system)
    cached = path.exists() and not getattr(args, "recompute", False)
    if not quiet:
        print(f"{system.name}: {'loading cached' if cached else 'computing'} robust design ({path})", flush=True)
    return design.get(system, recompute=getattr(args, "recompute", False), progress=say), path


def _sample_start(system, rng):
    """A start state: the vehicles' start window centre, or a small quadcopter offset from hover."""
    if system.name == "quadcopter":
        x0 = np.zeros(system.nx)
        x0[:3] = [-0.4, 0.3, -0.3]
        return x0, None
    x0 = np.zeros(system.nx)
    x0[:4] = system.start
    return x0, system.default_params()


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
    x0, p = _sample_start(s, np.random.default_rng(0))
    bar = tqdm(total=steps, desc=f"{s.name} ({backend})", unit="step", disable=quiet, leave=False)
    results = mpc.closed_loop(x0, p, steps=steps, progress=lambda t, r: bar.update(1))
    bar.close()
    return x0, p, results


def _summary_row(s, x0, p, results):
    times = np.array([r.solve_time for r in results]) * 1e3
    feas = sum(r.feasible for r in results)
    xr, _ = s.reference(p)
    last = results[-1]
    x_end = last.X[1] if last.feasible else last.x0
    dist0 = float(np.linalg.norm((x0 - xr)[:3 if s.name == "quadcopter" else 2]))
    dist1 = float(np.linalg.norm((x_end - xr)[:3 if s.name == "quadcopter" else 2]))
    return (f"{s.name:<18s} {len(results):>5d} {feas:>8d} {np.median(times):>10.2f} {times.max():>9.2f} "
            f"{results[0].cost:>11.3f} {dist0:>8.3f} -> {dist1:<8.3f} {results[-1].status}")


HEADER = (f"{'system':<18s} {'steps':>5s} {'feasible':>8s} {'median ms':>10s} {'max ms':>9s} {'first cost':>11s} "
          f"{'dist. to target [m]':>20s} last status")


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
    rows = []
    for name in args.systems or systems.names():
        s = systems.make(name, preset=args.preset)
        d, _ = _design(s, args)
        x0, p, results = _closed_loop(s, d, args.backend, args.steps)
        rows.append(_summary_row(s, x0, p, results))
        print(f"  {name}: rho={d.rho:.4f}, w_bar={d.w_bar:.2e}, max tightening c*s_N={float(np.max(d.c * d.s[-1])):.3e}",
              flush=True)
    print()
    print(f"robust NMPC expert, backend {args.backend}, {args.steps} closed-loop steps per system (nominal model):")
    print(HEADER)
    for r in rows:
        print(r)
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from seqampc import __version__

    ap = argparse.ArgumentParser(prog="seqampc", description="Safe learning-based nonlinear MPC.")
    ap.add_argument("--version", action="version", version=f"seqampc {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    def add_system(p, required=True):
        p.add_argument("--system", required=required, help="quadcopter | kinematic_vehicle | dynamic_vehicle")
        p.add_argument("--preset", default=None, help="named preset, e.g. 'paper' (the paper's Ts and N)")
        p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a system config field")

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
    p.add_argument("--backend", default="fatrop", choices=["fatrop", "ipopt"])
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("run", help="main job (small default): design + expert closed loop for every system")
    p.add_argument("--systems", nargs="*", default=None, help="subset of systems (default: all)")
    p.add_argument("--preset", default=None)
    p.add_argument("--steps", type=_positive_int, default=10)
    p.add_argument("--backend", default="fatrop", choices=["fatrop", "ipopt"])
    p.set_defaults(func=cmd_run, set=None)
    return ap


def _positive_int(v: str) -> int:
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}")
    return n


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SeqampcError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
