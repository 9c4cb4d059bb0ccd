"""Can the expert finish the vehicle task, and what do the learned policies do on it (issue #23)?

    python benchmarks/vehicle_task.py [--systems kinematic_vehicle dynamic_vehicle] [--presets arena reach]
                                      [--out /tmp/vehicle_task] [--expert-starts 40] [--expert-time 12]
                                      [--seeds 0 1 2] [--dynamic-seeds 0] [--dynamic-train 3000]
                                      [--configs baseline dagger feasibility]

For each vehicle and system preset (``arena``: today's task, the defaults; ``reach``: the task of
``seqampc.systems.REACH``):

1. **The expert** (no training): the wrapped expert's closed loop exactly as ``seqampc evaluate`` runs it (from the
   post-action state of the stored test solution with the shifted solution as the first candidate, strict cost
   gate), from the first ``--expert-starts`` feasible starts of the test set, on the nominal and the disturbed
   plant, for ``--expert-time`` seconds: the share of rollouts within ``evaluation.target_tolerance`` (0.2 m) of
   the target at every second, the shortest duration after which at least 90% are there on the nominal plant (what the
   ``reach`` preset's ``eval_duration`` is set from), the share at the preset's ``eval_duration``, and the
   expert's reversing: steps with ``v < -1e-3 m/s`` (and how far from the target they are) and steps at the
   reverse bound ``v <= v_min + 2e-3``.
2. **The learned policies**: the ablation's baseline configuration (``studies/ablation.py`` BUDGET: Seq-AMPC,
   its data sizes, training and evaluation settings; evaluation seed 0) trained and evaluated on the preset's
   data, per training seed: the expert's, the wrapped and the naive policy's target reached, the cost ratio
   (wrapped policy / wrapped expert), the intervention steps and rollouts, safety; nominal and disturbed plant,
   each over the preset's ``eval_duration``. The dynamic vehicle runs ``--dynamic-seeds`` and ``--dynamic-train``
   training samples (its expert costs ~10x the kinematic one's; stated in the result).
3. **The levers on the task** (``--configs``, the ablation's single levers by name, e.g. ``dagger``,
   ``feasibility``; default only ``baseline``, which is part 2): each trained and evaluated like part 2, reported
   with the reasons of the interventions (state / terminal / cost rows failed, safety-driven and cost-only steps):
   whether a lever chosen on the ``arena`` task (``results/ABLATION.md``) still helps on ``reach``.

Every stage is skipped when its artefact in ``--out`` is current (the ablation's stage logic), so a rerun after a
crash continues. Writes ``benchmarks/results/vehicle_task.{md,json}`` from every part finished so far.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "studies"))
from _common import single_thread, write_results

single_thread()

import numpy as np

REVERSE = 1e-3
"""A step reverses when its speed is below ``-REVERSE`` [m/s]."""
AT_BOUND = 2e-3
"""A step is at the reverse bound when its speed is within this of ``v_min`` [m/s]."""
REACH_SHARE = 90.0
"""The share [%] of feasible test starts the expert must finish within the evaluation duration (nominal plant)."""


def _ablation(system: str, preset: str, out: Path, seeds, n_train: int | None):
    from ablation import BUDGET, Ablation

    b = dataclasses.replace(BUDGET[system], preset=preset, seeds=tuple(seeds),
                            **({"n_train": n_train} if n_train else {}))
    if not b.dagger:  # the dynamic vehicle's ablation leaves DAgger out (its expert's cost): part 3 measures it at
        # the kinematic vehicle's DAgger settings (the levers named in a budget limit the ablation, not this)
        b = dataclasses.replace(b, dagger=dict(BUDGET["kinematic_vehicle"].dagger),
                                levers=None if b.levers is None else (*b.levers, "dagger"))
    return Ablation(b, out / preset, out / preset / "results", say=lambda m: print(m, flush=True)), b


def expert_part(ab, n_starts: int, horizon_s: float) -> dict:
    """Part 1 for one system and preset (see the module docstring)."""
    from seqampc.evaluation.closed_loop import ExpertProposer, disturbance_sequence, simulate
    from seqampc.expert import RobustNMPC
    from seqampc import data as sdata
    from seqampc.safety.wrapper import SafetyFilter, initial_candidate

    s, d = ab.system, ab.design
    ds = sdata.open_dataset(ab.dataset("test", ab.b.n_test, False))
    n = min(n_starts, len(ds))
    X, V, P = np.asarray(ds.X[:n]), np.asarray(ds.V[:n]), np.asarray(ds.p[:n])
    x1, V1 = initial_candidate(s, d, X, V, P)
    steps = int(round(horizon_s / s.Ts))
    filt, mpc = SafetyFilter(s, d), RobustNMPC(s, d)
    out = {"n": int(n), "Ts": s.Ts, "N": s.N, "horizon_s": s.N * s.Ts, "eval_duration_s": float(s.eval_duration),
           "expert_time_s": horizon_s, "v_min": s.v_min, "tolerance_m": float(s.evaluation.target_tolerance)}
    for label, eps in (("nominal", 0.0), ("disturbed", float(s.disturbance))):
        t0 = time.perf_counter()
        D = disturbance_sequence(s, n, steps, eps, 1)  # the evaluation's disturbance seed (EvalConfig.seed + 1)
        r = simulate(filt, ExpertProposer(mpc), x1, V1, P, steps, disturbance=D, naive=False)["wrapped"]
        err = s.target_error(r.X, P[:, None])  # [n, steps + 1]
        tol = s.evaluation.target_tolerance
        at = err <= tol
        v = r.X[:, :-1, 3]
        rev, bound = v < -REVERSE, v <= s.v_min + AT_BOUND
        t = s.target_position(P)[:, None]  # where the target is seen from the car: behind means > 90 deg off
        off = np.abs(np.angle(np.exp(1j * (np.arctan2(t[..., 1] - r.X[:, :-1, 1], t[..., 0] - r.X[:, :-1, 0])
                                           - r.X[:, :-1, 2]))))
        k_eval = int(round(s.eval_duration / s.Ts))
        curve = {f"{t:g}": 100.0 * float(at[:, int(round(t / s.Ts))].mean())
                 for t in np.arange(1.0, horizon_s + 1e-9, 1.0)}
        ok = [float(t) for t, share in curve.items() if share >= REACH_SHARE]
        # the shortest duration (to one step) after which the share at the last step stays >= REACH_SHARE
        shares = 100.0 * at.mean(axis=0)
        good = np.flatnonzero(shares >= REACH_SHARE)
        out[label] = {
            "safe_pct": 100.0 * float(r.safe.mean()),
            "reached_at_s_pct": curve,
            "first_s_with_90pct": (float(good[0] * s.Ts) if good.size else None),
            "first_whole_s_with_90pct": (min(ok) if ok else None),
            "reached_at_eval_duration_pct": (100.0 * float(at[:, k_eval].mean()) if k_eval <= steps else None),
            "reverse_steps_pct": 100.0 * float(rev[:, :k_eval].mean()),
            "reverse_steps_far_pct": 100.0 * float((rev & (err[:, :-1] > tol))[:, :k_eval].mean()),
            "reverse_max_distance_m": float(err[:, :-1][rev].max()) if rev.any() else None,
            "at_bound_steps_pct": 100.0 * float(bound[:, :k_eval].mean()),
            "at_bound_target_behind_pct": (100.0 * float((off[:, :k_eval] > np.pi / 2)[bound[:, :k_eval]].mean())
                                           if bound[:, :k_eval].any() else None),
            "at_bound_median_target_off_deg": (float(np.degrees(np.median(off[:, :k_eval][bound[:, :k_eval]])))
                                               if bound[:, :k_eval].any() else None),
            "min_speed": float(v.min()),
            "wall_s": time.perf_counter() - t0,
        }
        print(f"{s.name}/{ab.b.preset} expert {label}: {json.dumps(out[label])}", flush=True)
    return out


_KEYS = (("expert", "expert", "target_reached_pct"), ("wrapped", "target_reached_pct"),
         ("naive", "naive_target_reached_pct"), ("cost_ratio", "cost_ratio", "mean"),
         ("interv_steps", "intervention_steps_pct"), ("interv_rollouts", "intervention_rollouts_pct"),
         ("wrapped_safe", "wrapped_safe_pct"), ("naive_safe", "naive_safe_pct"), ("duration_s", "duration_s"),
         ("n", "n"), ("n_expert", "expert", "n"), ("reason_state", "reasons_pct", "state"),
         ("reason_terminal", "reasons_pct", "terminal"), ("reason_cost", "reasons_pct", "cost"),
         ("cost_only_steps", "cost_only_intervention_steps_pct"))


def policy_part(ab, seed: int, config: str = "baseline") -> dict:
    """Part 2 (part 3 for another ``config``) for one system, preset and training seed: the ablation's single
    lever ``config`` (its runs, DAgger rounds and evaluation through the ablation's stages)."""
    from ablation import single_levers

    cfgs = {c.name: c for c in single_levers(ab.b)}
    if config not in cfgs:
        raise SystemExit(f"--configs: unknown configuration {config!r}; choose from {', '.join(cfgs)}")
    cfg = cfgs[config]
    run = ab.run(cfg, seed)
    m = ab.evaluate(cfg, seed, run)
    rec = {"seed": seed, "run": str(run)}
    for block in ("closed_loop", "closed_loop_disturbed"):
        if block in m:
            rec[block] = _pick(m[block])
    rec["open_loop_feasible_pct"] = m["open_loop"].get("feasible_pct")
    return rec


def committed_policy_part(system: str, results: Path) -> list[dict]:
    """Part 2 of the ``arena`` task from the committed ablation (``RESULTS/ablation/<system>/baseline/seed*.json``:
    the same configuration and budget on the same task, measured by ``studies/ablation.py``), in
    :func:`policy_part`'s form with the commit and date it was measured at."""
    recs = []
    for f in sorted((results / "ablation" / system / "baseline").glob("seed*.json")):
        d = json.loads(f.read_text())
        rec = {"seed": int(d["seed"]), "source": str(f.relative_to(ROOT) if f.is_relative_to(ROOT) else f),
               "git_commit": d["provenance"].get("git_commit"), "date": d["provenance"].get("date")}
        for block in ("closed_loop", "closed_loop_disturbed"):
            if block in d["metrics"]:
                rec[block] = _pick(d["metrics"][block])
        rec["open_loop_feasible_pct"] = d["metrics"]["open_loop"].get("feasible_pct")
        recs.append(rec)
    return recs


def _pick(section: dict) -> dict:
    row = {}
    for name, *path in _KEYS:
        v = section
        for k in path:
            v = v.get(k) if isinstance(v, dict) else None
        row[name] = v
    return row


def _mean(vals):
    vals = [v for v in vals if isinstance(v, (int, float))]
    if not vals:
        return "-"
    m = float(np.mean(vals))
    return f"{m:.1f}" if len(vals) == 1 else f"{m:.1f} +- {float(np.std(vals, ddof=1)):.1f}"


def render(rows: dict) -> str:
    lines = ["## The expert", "",
             "Wrapped expert from the first feasible test starts (the evaluation's start and first candidate), "
             "0.2 m target tolerance. *90% at*: the first time at which at least 90% of the rollouts are within it.",
             "", "| system | preset | horizon | plant | n | reached at 2 / 4 / 6 / 8 / 12 s [%] | 90% at [s] | "
             "reached at eval_duration [%] | reverse steps [%] (far from target) | at reverse bound [%] (of them with "
             "the target behind) | safe [%] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in sorted(rows.items()):
        e = r.get("expert")
        if not e:
            continue
        sysname, preset = key.split("/")
        for plant in ("nominal", "disturbed"):
            p = e[plant]
            c = p["reached_at_s_pct"]
            curve = " / ".join(f"{c[t]:.0f}" if t in c else "-" for t in ("2", "4", "6", "8", "12"))
            t90 = "-" if p["first_s_with_90pct"] is None else f"{p['first_s_with_90pct']:.2f}"
            at_eval = "-" if p["reached_at_eval_duration_pct"] is None else f"{p['reached_at_eval_duration_pct']:.1f}"
            behind = "" if p.get("at_bound_target_behind_pct") is None else (
                f" ({p['at_bound_target_behind_pct']:.0f}%, median {p['at_bound_median_target_off_deg']:.0f} deg)")
            lines.append(f"| {sysname} | {preset} | N {e['N']}, Ts {e['Ts']} ({e['horizon_s']:.1f} s) | {plant} | "
                         f"{e['n']} | {curve} | {t90} | {at_eval} ({e['eval_duration_s']:g} s) | "
                         f"{p['reverse_steps_pct']:.1f} ({p['reverse_steps_far_pct']:.1f}) | "
                         f"{p['at_bound_steps_pct']:.1f}{behind} | {p['safe_pct']:.1f} |")
    lines += ["", "## The learned policies (the ablation's baseline configuration, Seq-AMPC)", "",
              "Mean +- standard deviation over the training seeds; each evaluation over the preset's eval_duration.",
              "", "| system | preset | plant | seeds | duration [s] | expert reached [%] | wrapped reached [%] | "
              "naive reached [%] | cost ratio | intervention steps [%] | intervention rollouts [%] | "
              "wrapped safe [%] | naive safe [%] |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in sorted(rows.items()):
        recs = r.get("policies") or []
        if not recs:
            continue
        sysname, preset = key.split("/")
        for block, plant in (("closed_loop", "nominal"), ("closed_loop_disturbed", "disturbed")):
            rs = [x[block] for x in recs if block in x]
            if not rs:
                continue
            col = lambda k: _mean([x[k] for x in rs])  # noqa: E731
            seeds = ",".join(str(x["seed"]) for x in recs if block in x) + (" (committed ablation)" if any(
                "source" in x for x in recs) else "")
            lines.append(f"| {sysname} | {preset} | {plant} | {seeds} | {rs[0]['duration_s']:g} | {col('expert')} | "
                         f"{col('wrapped')} | {col('naive')} | {col('cost_ratio')} | {col('interv_steps')} | "
                         f"{col('interv_rollouts')} | {col('wrapped_safe')} | {col('naive_safe')} |")
    levers = [(k, r) for k, r in sorted(rows.items()) if r.get("levers")]
    if levers:
        lines += ["", "## The levers on the task (the ablation's single levers, nominal plant)", "",
                  "Mean +- standard deviation over the training seeds. *State*, *terminal*, *cost*: share of the "
                  "intervention steps whose proposal failed that test (a step may fail several); *cost-only*: share "
                  "of all steps where only the cost test failed.", "",
                  "| system | preset | configuration | seeds | open-loop feasible [%] | naive safe [%] | "
                  "wrapped reached [%] | intervention steps [%] | state [%] | terminal [%] | cost [%] | "
                  "cost-only steps [%] |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for key, r in levers:
            sysname, preset = key.split("/")
            for name, recs in r["levers"].items():
                rs = [x["closed_loop"] for x in recs if "closed_loop" in x]
                col = lambda k: _mean([x[k] for x in rs])  # noqa: E731
                ol = _mean([x.get("open_loop_feasible_pct") for x in recs])
                lines.append(f"| {sysname} | {preset} | {name} | {','.join(str(x['seed']) for x in recs)} | {ol} | "
                             f"{col('naive_safe')} | {col('wrapped')} | {col('interv_steps')} | "
                             f"{col('reason_state')} | {col('reason_terminal')} | {col('reason_cost')} | "
                             f"{col('cost_only_steps')} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="*", default=["kinematic_vehicle", "dynamic_vehicle"])
    ap.add_argument("--presets", nargs="*", default=["reach", "arena"])
    ap.add_argument("--out", default="/tmp/vehicle_task", help="datasets, runs, evaluations (not committed)")
    ap.add_argument("--expert-starts", type=int, default=40, help="test starts of part 1 (kinematic vehicle)")
    ap.add_argument("--dynamic-expert-starts", type=int, default=16)
    ap.add_argument("--expert-time", type=float, default=12.0, help="length of part 1's closed loops [s]")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2], help="training seeds (kinematic)")
    ap.add_argument("--dynamic-seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--dynamic-train", type=int, default=None, help="training samples of the dynamic vehicle "
                    "(default: the ablation's)")
    ap.add_argument("--parts", nargs="*", default=["expert", "policies"], choices=["expert", "policies"])
    ap.add_argument("--configs", nargs="*", default=["baseline"], help="part 3: the ablation's single levers "
                    "to train and evaluate on each task besides the baseline (e.g. dagger feasibility)")
    ap.add_argument("--arena-expert-time", type=float, default=8.0, help="part 1's length on the arena task [s] "
                    "(its eval_duration; longer closed loops of it: issue #23's table)")
    ap.add_argument("--arena-from-ablation", metavar="RESULTS", default=None,
                    help="take part 2 of the arena task from the committed ablation in RESULTS (its baseline "
                         "configuration at the same budget) instead of training it again")
    args = ap.parse_args()
    out = Path(args.out)
    state = out / "rows"  # what finished so far, one file per system and preset (several invocations may share OUT)
    state.mkdir(parents=True, exist_ok=True)
    rows = {f.stem.replace("__", "/"): json.loads(f.read_text()) for f in sorted(state.glob("*.json"))}
    cmd = "python " + " ".join([str(Path(sys.argv[0]).resolve().relative_to(ROOT))] + sys.argv[1:])

    def save(key: str) -> None:
        (state / f"{key.replace('/', '__')}.json").write_text(json.dumps(rows[key], indent=1))

    from ablation import single_levers

    from seqampc.data import design_hash

    t0 = time.time()
    for system in args.systems:
        dyn = system == "dynamic_vehicle"
        seeds = args.dynamic_seeds if dyn else args.seeds
        for preset in args.presets:
            ab, b = _ablation(system, preset, out, seeds, args.dynamic_train if dyn else None)
            key = f"{system}/{preset}"
            row = rows.setdefault(key, {})
            row["commands"] = list(dict.fromkeys(row.get("commands", [row["command"]] if "command" in row else [])
                                                 + [cmd]))  # every invocation that wrote a part of this row
            row.pop("command", None)
            row["budget"] = {"n_train": b.n_train, "n_val": b.n_val, "n_test": b.n_test, "seeds": list(seeds),
                             "train": b.train, "evaluate": b.evaluate, "dagger": b.dagger,
                             "system_hash": ab.system.config_hash(),
                             "design_hash": design_hash(ab.design.to_dict())}
            if "expert" in args.parts:
                row["expert"] = expert_part(ab, args.dynamic_expert_starts if dyn else args.expert_starts,
                                            args.arena_expert_time if preset == "arena" else args.expert_time)
                save(key)
            if "policies" in args.parts and preset == "arena" and args.arena_from_ablation:
                row["policies"] = committed_policy_part(system, Path(args.arena_from_ablation).resolve())
                save(key)
            elif "policies" in args.parts:
                done = {r["seed"]: r for r in row.get("policies", [])}
                for seed in seeds:
                    done[seed] = policy_part(ab, seed)
                    row["policies"] = [done[k] for k in sorted(done)]
                    save(key)
                for config in args.configs:
                    if config not in {c.name for c in single_levers(b)}:
                        print(f"{key}: {config} is not among this system's ablation levers; skipped", flush=True)
                        continue
                    done = {r["seed"]: r for r in row.setdefault("levers", {}).get(config, [])}
                    for seed in seeds:
                        done[seed] = dict(row["policies"][[r["seed"] for r in row["policies"]].index(seed)]) \
                            if config == "baseline" else policy_part(ab, seed, config)
                        row["levers"][config] = [done[k] for k in sorted(done)]
                        save(key)
    rows = {f.stem.replace("__", "/"): json.loads(f.read_text()) for f in sorted(state.glob("*.json"))}
    budgets = "; ".join(f"{k}: n_train {r['budget']['n_train']}, seeds {r['budget']['seeds']}"
                        for k, r in sorted(rows.items()) if "budget" in r)
    commands = "\n".join(sorted({f"- `{c}`" for r in rows.values() for c in r.get("commands", [])}))
    table = render(rows) + (f"\nBudget: studies/ablation.py BUDGET, baseline configuration ({budgets}); the dynamic "
                            f"vehicle with fewer training seeds and expert starts than the kinematic one (its expert "
                            f"costs ~10x per solve). The rows "
                            f"come from these invocations (one --out; the last one's wall time "
                            f"{time.time() - t0:.0f} s, a 2-core machine shared with other jobs):\n\n{commands}\n")
    print(table)
    md, js = write_results("vehicle_task", table, {"rows": rows, "reach_share_pct": REACH_SHARE})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
