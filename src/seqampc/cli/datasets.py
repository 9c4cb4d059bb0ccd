"""``seqampc generate``, ``augment`` and ``inspect``: datasets of expert solutions, their augmentation, and what a
dataset, run or evaluation folder holds."""

from __future__ import annotations

import json
import sys

import numpy as np

from seqampc.cli.common import DEFAULT_CHUNK_SIZE, _int_arg, _system
from seqampc.utils.log import to_stderr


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


def add_generate_parser(sub, add_system) -> None:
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


def add_augment_parser(sub) -> None:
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


def add_inspect_parser(sub) -> None:
    """Register ``inspect``."""
    p = sub.add_parser("inspect", help="summarise a dataset and re-verify a random subset of its samples; of a "
                                       "run or evaluation folder: the design and datasets (content hashes) it was "
                                       "made from")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--all", action="store_true", help="re-verify every sample")
    p.add_argument("--n", default="100", help="size of the random subset to re-verify (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random subset")
    p.set_defaults(func=cmd_inspect)
