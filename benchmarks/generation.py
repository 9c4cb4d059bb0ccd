"""Dataset generation throughput: verified samples/s per system with 1 and 2 local workers and Ray (same machine).

    python benchmarks/generation.py [--samples quadcopter=5 kinematic_vehicle=400 dynamic_vehicle=16]
                                    [--chunk-sizes quadcopter=4 kinematic_vehicle=8 dynamic_vehicle=1]
                                    [--ray-cpus 2] [--seed 0] [--before-after]

Every run generates a fresh dataset with ``seqampc.data.generate`` (designs come from the cache), so the wall
time includes starting the workers (spawned processes or a local Ray instance), the parent's re-verification and
the Zarr writes. "steady" rates exclude the start-up: attempts committed after the first ``workers`` commits
(by then every worker has delivered a chunk) divided by the time since then (times the acceptance rate for
samples/s); chunk sizes are chosen so that every worker solves many chunks. Projections for the paper's dataset sizes use the steady per-worker rate, times the measured 1 -> 2
worker efficiency, for 2 cores and for a 100-core cluster (Ray). Writes benchmarks/results/generation.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np

from seqampc import data, design, systems

PAPER_SIZES = {"quadcopter": 9_600_000, "kinematic_vehicle": 55_000, "dynamic_vehicle": 116_000}
DEFAULT_SAMPLES = {"quadcopter": 5, "kinematic_vehicle": 400, "dynamic_vehicle": 16}
DEFAULT_CHUNKS = {"quadcopter": 4, "kinematic_vehicle": 8, "dynamic_vehicle": 1}


class _Probe:
    """Wraps the dataset writer's commit to timestamp every commit (for steady-state rates)."""

    def __init__(self):
        from seqampc.data import storage

        self.events = []
        self._orig = storage.DatasetWriter.commit
        probe = self

        def commit(w, accepted, rejected, recs, extra):
            self._orig(w, accepted, rejected, recs, extra)
            probe.events.append((time.perf_counter(), w.n_samples, w.counts["attempts"]))

        storage.DatasetWriter.commit = commit

    def reset(self):
        self.events = []


def one_run(probe, s, d, n, chunk, seed, executor, workers):
    with tempfile.TemporaryDirectory() as tmp:
        probe.reset()
        t0 = time.perf_counter()
        cpu0 = _parent_cpu_s()
        summ = data.generate(s, n, Path(tmp) / "ds", seed=seed, chunk_size=chunk, workers=workers, executor=executor,
                             design=d, progress=False)
        wall = time.perf_counter() - t0
        parent_cpu = _parent_cpu_s() - cpu0
        ev = probe.events
        first = ev[min(len(ev) - 1, max(1, workers) - 1)]
        if ev[-1][0] > first[0]:
            steady_att = (ev[-1][2] - first[2]) / (ev[-1][0] - first[0])
        else:
            steady_att = float("nan")
        # attempts/s x acceptance: stable even when a run has only a few accepted samples (quadcopter)
        steady = steady_att * summ.acceptance
        ds = data.open_dataset(Path(tmp) / "ds")
        verified = bool(ds.verify().all())
        return {"executor": executor, "workers": workers, "samples": summ.samples, "attempts": summ.attempts,
                "acceptance": summ.acceptance, "wall_s": wall, "samples_per_s": summ.samples / wall,
                "startup_s": ev[0][0] - t0, "chunk_size": chunk, "steady_samples_per_s": steady, "steady_attempts_per_s": steady_att,
                "rejected": summ.rejected, "all_verified": verified, "commits": len(ev),
                # pool/Ray runs only: the parent's own CPU (re-verification, Zarr writes, bookkeeping; the
                # workers are other processes); in-process runs (workers=1) solve in the parent too
                "parent_cpu_s": parent_cpu if (executor == "ray" or workers > 1) else float("nan")}


def _parent_cpu_s() -> float:
    """User + system CPU seconds of this process (all its threads; not its child processes)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _pairs(items) -> dict[str, int]:
    """``["quadcopter=96", ...]`` -> ``{"quadcopter": 96, ...}`` (the ``--samples`` / ``--chunk-sizes`` values)."""
    return {kv.split("=")[0]: int(kv.split("=")[1]) for kv in items}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", nargs="*", default=[f"{k}={v}" for k, v in DEFAULT_SAMPLES.items()])
    ap.add_argument("--chunk-sizes", nargs="*", default=[f"{k}={v}" for k, v in DEFAULT_CHUNKS.items()])
    ap.add_argument("--ray-cpus", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default=None, help="system preset, e.g. 'compact' (a quadcopter box that is ~27%% "
                    "feasible instead of Hose et al.'s ~1-2.5%%)")
    ap.add_argument("--render-only", action="store_true", help="rewrite the .md from the committed .json")
    ap.add_argument("--before-after", action="store_true",
                    help="one local worker per system with the landed expert (max_iter 300, exact Hessian, SX VM) "
                         "and with the default one; writes results/generation_before_after.{md,json}")
    ap.add_argument("--repeats", type=int, default=2, help="--before-after: alternating runs per path")
    args = ap.parse_args()
    if args.before_after:
        return before_after(args)
    if args.render_only:
        import json

        from _common import RESULTS

        js = json.loads((RESULTS / "generation.json").read_text())
        print(render(js["results"], js["chunk_sizes"], js["seed"], js.get("wall_s", float("nan")), js.get("preset")))
        return
    todo, chunks = _pairs(args.samples), _pairs(args.chunk_sizes)
    probe = _Probe()
    t_all = time.time()
    results = {}
    for name, n in todo.items():
        s = systems.make(name, preset=args.preset)
        d = design.get(s, log=lambda m: print(f"  design: {m}", flush=True))
        runs = []
        configs = [("local", 1), ("local", 2)] + ([] if args.no_ray else [("ray", args.ray_cpus)])
        for ex, w in configs:
            print(f"{name}: {n} samples, {ex} x{w} ...", flush=True)
            r = one_run(probe, s, d, n, chunks.get(name, 8), args.seed, ex, w)
            print(f"  {r['samples_per_s']:.3f} samples/s overall, {r['steady_samples_per_s']:.3f} steady, "
                  f"start-up {r['startup_s']:.1f} s, acceptance {100 * r['acceptance']:.1f}%", flush=True)
            runs.append(r)
        one, two = runs[0], runs[1]
        speedup = two["steady_samples_per_s"] / one["steady_samples_per_s"]
        entry = {"n": n, "runs": runs, "speedup_1_to_2": speedup,
                 "speedup_1_to_2_overall": two["samples_per_s"] / one["samples_per_s"]}
        if not args.no_ray:
            ray = runs[2]
            entry["ray_vs_local_steady"] = ray["steady_samples_per_s"] / two["steady_samples_per_s"]
            entry["ray_vs_local_overall"] = ray["samples_per_s"] / two["samples_per_s"]
        per_worker = one["steady_samples_per_s"]
        eff = min(1.0, speedup / 2)
        M = PAPER_SIZES[name]
        entry["paper_size"] = M
        entry["projection_2_cores_h"] = M / two["steady_samples_per_s"] / 3600
        entry["projection_100_cores_h"] = M / (per_worker * 100 * eff) / 3600
        results[name] = entry

    table = render(results, chunks, args.seed, time.time() - t_all, args.preset)
    print(table)
    md, js = write_results("generation", table, {"results": results, "seed": args.seed, "chunk_sizes": chunks,
                                                         "wall_s": time.time() - t_all, "preset": args.preset})
    print(f"wrote {md} and {js}")


def before_after(args) -> None:
    """Verified samples/s of one worker with the landed and the current expert, per system, and projections."""
    import os

    from seqampc.expert import ExpertConfig

    todo, chunks = _pairs(args.samples), _pairs(args.chunk_sizes)
    paths = {"landed": (ExpertConfig(max_iter=300, hessian="exact", tol=1e-8), "0"), "new": (ExpertConfig(), "1")}
    probe = _Probe()
    t_all = time.time()
    results = {}
    for name, n in todo.items():
        s = systems.make(name, preset=args.preset)
        d = design.get(s, log=lambda m: print(f"  design: {m}", flush=True))
        entry = {label: None for label in paths}
        from seqampc.expert import RobustNMPC

        os.environ["SEQAMPC_EXPERT_CODEGEN"] = "1"
        RobustNMPC(s, d, paths["new"][0])  # compile (or load) once before timing, as any later run finds it cached
        for rep in range(args.repeats):  # alternate the two paths; keep each one's fastest run (least disturbed)
            for label, (cfg, codegen) in paths.items():
                os.environ["SEQAMPC_EXPERT_CODEGEN"] = codegen
                print(f"{name}: {n} samples, {label} expert, run {rep + 1} ...", flush=True)
                r = _one_run_config(probe, s, d, n, chunks.get(name, 8), args.seed, cfg)
                print(f"  {r['steady_samples_per_s']:.3f} samples/s steady, acceptance "
                      f"{100 * r['acceptance']:.1f}%", flush=True)
                best = entry[label]
                r["runs_samples_per_s"] = (best["runs_samples_per_s"] if best else []) + [r["steady_samples_per_s"]]
                if best is None or r["steady_samples_per_s"] > best["steady_samples_per_s"]:
                    entry[label] = r
                else:
                    best["runs_samples_per_s"] = r["runs_samples_per_s"]
        M = PAPER_SIZES[name]
        entry["paper_size"] = M
        entry["speedup"] = entry["new"]["steady_samples_per_s"] / entry["landed"]["steady_samples_per_s"]
        for label in paths:
            rate = entry[label]["steady_samples_per_s"]
            entry[label]["projection_2_cores_h"] = M / (2 * rate) / 3600
            entry[label]["projection_100_cores_h"] = M / (100 * rate) / 3600
        results[name] = entry
    lines = ["| system | n | acceptance landed / new [%] | verified samples/s per worker landed / new | speed-up | "
             "paper size | projected 2 cores landed / new | projected 100 cores landed / new | all verified |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, e in results.items():
        a, b = e["landed"], e["new"]
        lines.append(f"| {name} | {b['samples']} | {100 * a['acceptance']:.1f} / {100 * b['acceptance']:.1f} | "
                     f"{a['steady_samples_per_s']:.3f} / {b['steady_samples_per_s']:.3f} | {e['speedup']:.2f}x | "
                     f"{e['paper_size']:,} | {_fmt_h(a['projection_2_cores_h'])} / "
                     f"{_fmt_h(b['projection_2_cores_h'])} | "
                     f"{_fmt_h(a['projection_100_cores_h'])} / {_fmt_h(b['projection_100_cores_h'])} | "
                     f"{a['all_verified'] and b['all_verified']} |")
    table = "\n".join(lines) + (
        f"\n\nOne local worker (in-process), the faster of {args.repeats} alternating runs per path, chunk sizes "
        f"{chunks}, seed {args.seed}, system preset "
        f"{args.preset or 'none'}, cold starts, one BLAS thread; landed = ExpertConfig(max_iter=300, "
        f"hessian='exact') on the SX VM, new = ExpertConfig() with compiled functions (compiled before the run). "
        f"Steady rates exclude the start-up (see generation.md). Projections: paper size / (cores x the 1-worker "
        f"rate), i.e. perfect scaling -- an optimistic bound (generation.md measures 1.3-1.7x from 1 to 2 "
        f"workers on this 2-core machine). The machine was shared with other jobs. Wall time "
        f"{time.time() - t_all:.0f} s.\n")
    print(table)
    md, js = write_results("generation_before_after", table, {"results": results, "seed": args.seed,
                                                              "chunk_sizes": chunks, "preset": args.preset})
    print(f"wrote {md} and {js}")


def _one_run_config(probe, s, d, n, chunk, seed, expert_config):
    with tempfile.TemporaryDirectory() as tmp:
        probe.reset()
        t0 = time.perf_counter()
        summ = data.generate(s, n, Path(tmp) / "ds", seed=seed, chunk_size=chunk, workers=1, executor="local",
                             design=d, progress=False, expert_config=expert_config)
        wall = time.perf_counter() - t0
        ev = probe.events
        steady_att = (ev[-1][2] - ev[0][2]) / (ev[-1][0] - ev[0][0]) if len(ev) > 1 else float("nan")
        verified = bool(data.open_dataset(Path(tmp) / "ds").verify().all())
        return {"samples": summ.samples, "attempts": summ.attempts, "acceptance": summ.acceptance, "wall_s": wall,
                "steady_samples_per_s": steady_att * summ.acceptance, "steady_attempts_per_s": steady_att,
                "commits": len(ev), "all_verified": verified}


def render(results: dict, chunks: dict, seed: int, wall: float, preset: str | None = None) -> str:
    """The Markdown tables of a run (also used by ``--render-only`` on the committed JSON)."""
    lines = [("| system | n | executor | workers | attempts | acceptance [%] | wall [s] | start-up [s] | samples/s (overall) "
             "| samples/s (steady) | attempts/s (steady) | commits | parent CPU per commit / per sample [ms] | all verified |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, e in results.items():
        for r in e["runs"]:
            lines.append(f"| {name} | {r['samples']} | {r['executor']} | {r['workers']} | {r['attempts']} | "
                         f"{100 * r['acceptance']:.1f} | {r['wall_s']:.1f} | {r['startup_s']:.1f} | "
                         f"{r['samples_per_s']:.3f} | {r['steady_samples_per_s']:.3f} | {r['steady_attempts_per_s']:.2f} | "
                         f"{r['commits']} | {_parent_ms(r)} | {r['all_verified']} |")
    lines += ["", ("| system | speed-up 1 -> 2 workers (steady / overall) | Ray / local, 2 CPUs (steady / overall) | "
              "paper size | projected wall time, 2 cores | projected wall time, 100 cores |"), "|---|---|---|---|---|---|"]
    for name, e in results.items():
        ray = (f"{e['ray_vs_local_steady']:.2f} / {e['ray_vs_local_overall']:.2f}" if "ray_vs_local_steady" in e else "-")
        lines.append(f"| {name} | {e['speedup_1_to_2']:.2f}x / {e['speedup_1_to_2_overall']:.2f}x | {ray} | "
                     f"{e['paper_size']:,} | {_fmt_h(e['projection_2_cores_h'])} | {_fmt_h(e['projection_100_cores_h'])} |")
    preset_txt = preset or "none (quadcopter: the full sampling box of Hose et al.)"
    table = "\n".join(lines) + (
        f"\n\nchunk sizes {chunks}, seed {seed}, system preset {preset_txt}, default expert config, cold starts, "
        f"one BLAS thread per worker; wall time {wall:.0f} s. "
        "Start-up = time to the first commit (spawning workers or a local Ray instance, building the solver, the first "
        "chunk). "
        "Projections: paper size / steady rate (2 cores: the measured 2-worker rate; 100 cores: the 1-worker rate "
        "x 100 x the measured 1 -> 2 efficiency, capped at 1), assuming the acceptance rate measured here and a parent "
        "process (re-verification + Zarr append) that keeps up. Parent CPU: the generating process's own CPU time "
        "(re-verification, Zarr writes, pending files, bookkeeping and its share of start-up; not the workers') in the "
        "2-worker and Ray runs, per commit and per accepted sample; in short runs start-up weighs more (the dynamic "
        "vehicle's 16 samples). Most of it is per commit (the Zarr writes of every array and the attributes), "
        "and a commit takes every consecutive finished chunk at once, so with many workers a lagging parent commits "
        "larger batches and pays less per sample; how far that carries is not measured beyond 2 workers.\n")
    return table


def _parent_ms(r: dict) -> str:
    c = r.get("parent_cpu_s", float("nan"))
    if not np.isfinite(c) or not r["samples"] or not r["commits"]:
        return "-"
    return f"{1000 * c / r['commits']:.0f} / {1000 * c / r['samples']:.1f}"


def _fmt_h(h: float) -> str:
    if not np.isfinite(h):
        return "-"
    if h < 1 / 60:
        return f"{h * 3600:.0f} s"
    if h < 1:
        return f"{h * 60:.0f} min"
    if h < 48:
        return f"{h:.1f} h"
    return f"{h / 24:.1f} days"


if __name__ == "__main__":
    main()
