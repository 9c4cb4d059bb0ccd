"""The ``seqampc`` command (README "Command line" lists every command with its main options).

    seqampc [--module MOD ...] COMMAND ...   import user modules that register systems first (or $SEQAMPC_MODULES)
    seqampc systems                         list systems, their sizes and config fields
    seqampc design --system NAME            compute (or load), verify and print the robust design
    seqampc solve  --system NAME            a few closed-loop steps of the robust NMPC expert
    seqampc run                             the main job on a small default: design + closed loop for every system
    seqampc generate --system NAME --samples M --out DIR   a verified, resumable dataset of expert solutions
    seqampc inspect DIR                     size, config, acceptance, solve times; re-verifies samples (a run or
                                            evaluation folder: the design and datasets it was made from)
    seqampc augment --data DIR --out DIR2 [--copies K --tube-scale S --stages 0|all]   tube-guided augmentation
    seqampc train --data DIR [--data DIR2] --val DIR --policy mlp|rnn --out RUN   train AMPC / Seq-AMPC
    seqampc aggregate --run RUN --data D --val V --out DIR [--rounds K]   DAgger: label visited states, retrain
    seqampc evaluate --run RUN --data TEST --out EVAL   open/closed-loop studies -> metrics.json + figures
    seqampc report EVAL... --out REPORT.md   the paper's tables side by side with its numbers
    seqampc study --preset demo|ci|full --out DIR   the whole study (resumable)
    seqampc demo                            the README's run command: the demo study on the kinematic vehicle

Config overrides (design, solve, generate): ``--set FIELD=VALUE`` (repeatable). VALUE is parsed by the type of
the system dataclass's field (:func:`seqampc.utils.config.parse_field`: ``v_max=2`` is the float ``2.0``,
tuples as literals such as ``(0.0, 1.0)``, ``none`` for optional fields; never ``eval``); unknown fields,
unparsable values, NaN and inf are refused with the field's name. ``--preset paper`` selects the paper's literal
sampling times and horizons. User mistakes print one line ``error: ...`` and exit with status 2.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import os
import sys
import time

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.utils.log import to_stderr
from seqampc.utils.options import int_option


def _parse_sets(items: list[str] | None, target=None, what: str = "config") -> dict:
    """``--set FIELD=VALUE`` items -> ``{field: value}``, each VALUE parsed by the type of ``target``'s field
    (a dataclass; :func:`seqampc.utils.config.parse_field`): unknown fields, unparsable values, NaN and inf
    are refused with one line naming the field. Without a dataclass ``target``: Python literals, else the text."""
    import dataclasses

    from seqampc.utils.config import field_types, parse_field

    typed = target is not None and dataclasses.is_dataclass(target)
    fields = {f.name: f for f in dataclasses.fields(target)} if typed else {}
    types = field_types(target) if typed else {}
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SeqampcError(f"--set expects FIELD=VALUE, got {item!r}")
        k, v = (a.strip() for a in item.split("=", 1))
        if typed and k not in fields:
            raise SeqampcError(f"{what} has no config field {k!r}; valid fields: {', '.join(sorted(fields))}")
        if k in types:
            f = fields[k]
            default = f.default if f.default is not dataclasses.MISSING else None
            try:
                out[k] = parse_field(k, v, types[k], default)
            except SeqampcError as exc:
                raise SeqampcError(f"{what}: {exc}") from None
            continue
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def _system(args):
    from seqampc import systems

    factory = systems._REGISTRY.get(args.system)  # None: make() says the name is unknown and lists the valid ones
    sets = _parse_sets(args.set, factory, args.system) if factory is not None else {}
    return systems.make(args.system, preset=args.preset, **sets)


def _design(system, args, quiet=False):
    from seqampc import design

    say = (lambda m: None) if quiet else (lambda m: print(f"  {m}", flush=True))
    path = design.artefact_path(system)
    cached = path.exists() and not getattr(args, "recompute", False)
    if not quiet:
        print(f"{system.name}: {'loading cached' if cached else 'computing'} robust design ({path})", flush=True)
    return design.get(system, recompute=getattr(args, "recompute", False), log=say), path


def _sample_start(system):
    """The start state ``System.default_initial_state(p)`` in the system's default scenario ``p``."""
    p = system.default_params() if system.n_p else None
    return np.asarray(system.default_initial_state(p), dtype=float), p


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
    """The unit of ``s.target_error``: the system's ``target_error_unit`` if it declares one; ``m`` for the
    benchmarks (their position error); ``||x-x_ref||`` (no single unit) for the default error of a user system;
    "" for a user system's own error without a declared unit."""
    from seqampc.systems.base import System

    declared = getattr(s, "target_error_unit", None)
    if isinstance(declared, str):
        return declared
    if type(s).target_error is System.target_error:
        return "||x-x_ref||"
    return "m" if type(s).__module__.startswith("seqampc.systems") else ""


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


def cmd_generate(args) -> int:
    from seqampc import data

    from seqampc.utils.io import check_writable

    samples = _int_arg("--samples", args.samples)
    check_writable(args.out, "--out")  # a file, or below one: one line before any design is computed
    expert = _expert_config(args)  # bad solver options fail here, before any design is computed
    budget = _attempt_budget(args)
    s = _system(args)
    from seqampc import design

    if not design.artefact_path(s).exists():
        print(f"{s.name}: computing the robust design (cached for later runs) ...", file=sys.stderr, flush=True)
    d = design.get(s)
    summary = data.generate(s, samples, args.out, seed=_int_arg("--seed", args.seed, minimum=0), split=args.split,
                            chunk_size=_int_arg("--chunk-size", args.chunk_size),
                            workers=None if args.workers is None else _int_arg("--workers", args.workers),
                            executor=args.executor, ray_address=args.ray_address,
                            expert_config=expert, design=d, progress=not args.quiet,
                            log=to_stderr, budget=budget)
    print(summary.line())
    return 0


BUDGET_CONFIG = "seqampc.data.generate:AttemptBudget"
BUDGET_FIELDS = ("min_acceptance", "check_after")
"""The :class:`seqampc.data.AttemptBudget` fields ``seqampc generate`` takes as options."""


def _attempt_budget(args):
    from seqampc.data.generate import AttemptBudget
    from seqampc.utils.cli_fields import field_values, option_errors

    given = field_values(args, BUDGET_CONFIG, BUDGET_FIELDS)
    with option_errors(BUDGET_FIELDS):
        return AttemptBudget(**given)


EXPERT_CONFIG = "seqampc.expert.nmpc:ExpertConfig"
EXPERT_FIELDS = ("backend", "max_iter", "hessian", "fallback", "tol", "stage_margin", "terminal_eta")
"""The ExpertConfig fields ``seqampc generate`` takes as options (flag, type, default and help from the
dataclass: :mod:`seqampc.utils.cli_fields`)."""


def _expert_config(args):
    from seqampc.expert import ExpertConfig
    from seqampc.utils.cli_fields import field_values, option_errors

    given = field_values(args, EXPERT_CONFIG, EXPERT_FIELDS)  # types checked, errors name the option
    with option_errors(EXPERT_FIELDS):
        return ExpertConfig(**given)


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


AUGMENT_FIELDS = ("copies", "tube_scale", "seed", "stages", "check", "chunk_rows")
"""The :class:`seqampc.data.augment.AugmentConfig` fields ``seqampc augment`` takes as options."""


def cmd_augment(args) -> int:
    from seqampc.utils.cli_fields import field_values, option_errors
    from seqampc.utils.io import check_writable

    fields = field_values(args, "seqampc.data.augment:AugmentConfig", AUGMENT_FIELDS)
    check_writable(args.out, "--out")
    from seqampc.data.augment import AugmentConfig, augment

    with option_errors(AUGMENT_FIELDS):
        cfg = AugmentConfig(**fields)
    res = augment(args.data, args.out, cfg, progress=not args.quiet,
                  log=to_stderr)
    print(res.line())
    return 0


def _add_generate_parser(sub, add_system) -> None:
    """Register ``generate`` (the expert's and the attempt budget's options from their dataclasses)."""
    from seqampc.utils.cli_fields import add_field_options

    p = sub.add_parser("generate", help="generate a verified dataset of expert solutions (parallel, resumable)")
    add_system(p)
    p.add_argument("--samples", required=True, metavar="M", help="number of verified-feasible samples")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory (Zarr v3 group)")
    p.add_argument("--workers", default=None, metavar="K", help="worker processes / Ray CPUs (default: all cores)")
    p.add_argument("--executor", default="local", choices=["local", "ray"])
    p.add_argument("--ray-address", default=None, metavar="ADDR", help="running Ray cluster (HOST:PORT or auto)")
    p.add_argument("--seed", default="0", metavar="S")
    p.add_argument("--split", default="train", choices=["train", "val", "test"])
    p.add_argument("--chunk-size", default=str(DEFAULT_CHUNK_SIZE), metavar="C", help="attempts per chunk")
    add_field_options(p, EXPERT_CONFIG, EXPERT_FIELDS, metavars={"backend": "auto|fatrop|ipopt", "max_iter": "I",
                                                                 "hessian": "auto|exact|gauss_newton",
                                                                 "fallback": "none|fatrop|ipopt", "tol": "TOL",
                                                                 "stage_margin": "F", "terminal_eta": "ETA"},
                      helps={"max_iter": "; infeasible attempts run to it, so a limit just above what accepted "
                                         "solves need (see `seqampc inspect`) cuts their cost"})
    add_field_options(p, BUDGET_CONFIG, BUDGET_FIELDS, metavars={"min_acceptance": "F", "check_after": "K"})
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_generate)


def _add_augment_parser(sub) -> None:
    """Register ``augment`` (options from :class:`seqampc.data.augment.AugmentConfig`, read without importing it)."""
    from seqampc.utils.cli_fields import add_field_options

    p = sub.add_parser("augment", help="tube-guided augmentation: perturbed states inside the tube around a "
                                       "dataset's trajectories, labelled with the same decisions and verified")
    p.add_argument("--data", required=True, metavar="DIR", help="source dataset (seqampc generate)")
    p.add_argument("--out", required=True, metavar="DIR", help="augmented dataset (new samples only; rerun to "
                                                               "continue; train with --data DIR --data OUT)")
    add_field_options(p, "seqampc.data.augment:AugmentConfig", AUGMENT_FIELDS,
                      metavars={"copies": "K", "tube_scale": "S", "seed": "N", "stages": "0|all",
                                "check": "expert|design", "chunk_rows": "C"})
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_augment)


def _content_lines(content: dict | None, indent: str = "  ") -> list[str]:
    """The ``content`` record of a run or evaluation (design hash, datasets' manifest and content hashes)."""
    if not content:
        return [f"{indent}content identity: not recorded (written before seqampc recorded it; retrain or "
                f"re-evaluate to record it)"]
    out = [f"{indent}design {content.get('design_hash')}"]
    for split in ("train", "val", "test"):
        for rec in content.get(split) or ():
            out.append(f"{indent}{split} data {rec.get('path')}: {rec.get('n_samples')} samples, manifest "
                       f"{rec.get('hash')}, content {rec.get('content_hash')}")
    return out


def _inspect_record(path) -> int:
    """``seqampc inspect`` of a run folder (``run.json``) or an evaluation folder (``metrics.json``): what it was
    made from (design, datasets with their content hashes) and the code that made it."""
    from pathlib import Path

    from seqampc.utils.io import read_json

    path = Path(path)
    if (path / "run.json").is_file():
        r = read_json(path / "run.json", f"retrain {path} (or restore its run.json)")
        prov = r.get("provenance") or {}
        print(f"{path}: training run, {r.get('system')}, policy {(r.get('train_config') or {}).get('policy')}, "
              f"status {r.get('status')}, best epoch {r.get('best_epoch', '?')} of {r.get('epochs_run', '?')}")
        lines = _content_lines(r.get("content"))
    else:
        m = read_json(path / "metrics.json", f"rerun the `seqampc evaluate` command that wrote {path}")
        prov = m.get("provenance") or {}
        print(f"{path}: evaluation of {m.get('run')} ({m.get('system')}, {m.get('policy_label')}) on {m.get('data')}")
        c = m.get("content")
        lines = _content_lines(c) if c else _content_lines(None)
        if c:
            lines += ["  the run was trained on:"] + _content_lines(c.get("run"), "    ")
    for ln in lines:
        print(ln)
    print(f"  created {prov.get('date', '?')} on {prov.get('machine', '?')}, git {prov.get('git_commit', '?')}"
          + (f" (local changes {prov['git_diff_hash']})" if prov.get("git_diff_hash") else ""))
    return 0


def cmd_inspect(args) -> int:
    from pathlib import Path

    from seqampc import data

    d = Path(args.dir)
    if not (d / "zarr.json").exists() and ((d / "run.json").is_file() or (d / "metrics.json").is_file()):
        return _inspect_record(d)
    ds = data.open_dataset(args.dir)
    ds.check_integrity()  # every chunk of every array decodes (a missing or truncated file is one line, exit 2)
    a = ds.attrs
    c = a["counts"]
    n = len(ds)
    print(f"{ds.path}: {a['format']} v{a['format_version']}, {a['system']} ({a['system_hash']}), split {a['split']}, "
          f"seed {a['seed']}, chunk size {a['chunk_size']}, expert {a['expert']['backend']}"
          + "".join(f", {k} {a['expert'][k]:g}" for k in ("stage_margin", "terminal_eta") if a["expert"].get(k)))
    print(f"  samples {n} (target {a.get('target_samples', '?')}, {'complete' if a.get('complete') else 'INCOMPLETE: rerun generate'}), "
          f"{a['committed_chunks']} chunks, {c['attempts']} attempts, acceptance "
          f"{100 * n / max(1, c['attempts'] - c['surplus']):.1f}%, surplus dropped {c['surplus']}")
    rej = {k: v for k, v in c["rejected"].items() if v}
    print(f"  rejected {ds.n_rejected}: {', '.join(f'{k} {v}' for k, v in rej.items()) or 'none'}")
    sizes = a["sizes"]
    print(f"  arrays: x0 {ds.x0.shape}, p {ds.p.shape}, U {ds.U.shape}, V {ds.V.shape}, X {ds.X.shape} "
          f"(nx={sizes['nx']}, nu={sizes['nu']}, n_p={sizes['n_p']}, N={sizes['N']})")
    if "labels" in a:  # labelled states (seqampc.data.label, seqampc aggregate): rows carry their round
        lab = a["labels"]
        print(f"  labelled states: round {lab['round']}, {lab['n_states']} given (states hash {lab['states_hash']})")
    if "augment" in a:  # tube-guided augmentation (seqampc augment): rows carry origin and stage
        g = a["augment"]
        print(f"  augmented from dataset {g['source']}: {g['copies']} copies, tube scale {g['tube_scale']:g}, stages "
              f"{g['stages']}, checked against the {g['check']}'s problem")
    cfg = {k: v for k, v in a["system_config"].items()}
    print(f"  system config: {json.dumps(cfg, separators=(',', ':'))}")
    dz = a["design"]
    print(f"  design {a['design_hash']}: rho={dz['rho']:.6f}, w_bar={dz['w_bar']:.3e}, alpha={dz['alpha']:.4e}")
    prov = a.get("provenance", {})
    print(f"  created {prov.get('date', '?')} on {prov.get('machine', '?')}, git {prov.get('git_commit', '?')}")
    print(f"  content {ds.content_hash()} (SHA-256 of the {n} samples' arrays; runs and evaluations record it), "
          f"manifest {ds.manifest()['hash']}")
    if n:
        t = np.asarray(ds.solve_time[:]) * 1e3
        it = np.asarray(ds.iterations[:])
        cost = np.asarray(ds.cost[:])
        print(f"  solve time [ms] accepted: median {_pct(t, 50):.2f}, p90 {_pct(t, 90):.2f}, p99 {_pct(t, 99):.2f}, "
              f"max {t.max():.2f}; iterations median {_pct(it, 50):.0f}, max {it.max()}; cost median "
              f"{_pct(cost, 50):.4g}, max {cost.max():.4g}")
        print(f"  accepted statuses: {', '.join(f'{k} {v}' for k, v in ds.status_counts().items())}")
    if ds.n_rejected:
        tr = np.asarray(ds.rejected.solve_time[:]) * 1e3
        print(f"  solve time [ms] rejected: median {_pct(tr, 50):.2f}, p90 {_pct(tr, 90):.2f}, max {tr.max():.2f}")
    if n == 0:
        return 0
    if args.all:
        idx = np.arange(n)
    else:
        k = min(_int_arg("--n", args.n), n)
        idx = np.sort(np.random.default_rng(args.seed).choice(n, size=k, replace=False))
    ok = ds.verify(idx)
    bad = idx[~ok]
    print(f"  re-verified {idx.size} {'(all)' if args.all else 'random'} samples: {int(ok.sum())} pass"
          + (f", {bad.size} FAIL (first indices {bad[:10].tolist()})" if bad.size else ""))
    return 0 if ok.all() else 1


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line ``error: ...`` (exit status 2) like every other user error."""

    def error(self, message):
        raise SeqampcError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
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

    _add_generate_parser(sub, add_system)
    _add_augment_parser(sub)

    from seqampc.aggregation.command import add_parser as add_aggregate_parser
    from seqampc.training.command import add_parser as add_train_parser

    add_train_parser(sub)
    add_aggregate_parser(sub)

    from seqampc.evaluation.command import add_parsers as add_eval_parsers
    from seqampc.study.command import add_parsers as add_study_parsers

    add_eval_parsers(sub)
    add_study_parsers(sub)

    p = sub.add_parser("inspect", help="summarise a dataset and re-verify a random subset of its samples; of a "
                                       "run or evaluation folder: the design and datasets (content hashes) it was "
                                       "made from")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--all", action="store_true", help="re-verify every sample")
    p.add_argument("--n", default="100", help="size of the random subset to re-verify (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random subset")
    p.set_defaults(func=cmd_inspect)
    for p in sub.choices.values():  # also accepted after the subcommand: seqampc generate --module MOD ...
        p.add_argument("--module", action="append", dest="modules_after", default=argparse.SUPPRESS, metavar="MOD",
                       help=_MODULE_HELP)
    return ap


_MODULE_HELP = ("import a user module that registers systems (seqampc.systems.register) before the command runs: "
                "a dotted module name or a path to a .py file; repeatable; also $SEQAMPC_MODULES (':'-separated)")


def load_user_modules(args) -> None:
    """Import the modules of ``$SEQAMPC_MODULES`` and ``--module`` (in that order); one line on failure."""
    import os

    env = [m for m in os.environ.get("SEQAMPC_MODULES", "").split(os.pathsep) if m.strip()]
    specs = env + list(getattr(args, "modules", None) or []) + list(getattr(args, "modules_after", []))
    if specs:  # seqampc.systems (CasADi) is imported only when there is something to register
        from seqampc import systems

        systems.load_modules(specs)


DEFAULT_CHUNK_SIZE = 32  # keep equal to seqampc.data.DEFAULT_CHUNK_SIZE (not imported: the CLI starts fast)


_int_arg = int_option  # seqampc.utils.options: shared with the stage CLIs without importing this module


def _positive_int(v: str) -> int:
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}")
    return n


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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
