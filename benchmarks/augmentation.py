"""Tube-guided augmentation (``seqampc augment``): kept share and time per 1,000 source samples.

For the quadcopter and the kinematic vehicle, a source dataset of ``--samples`` expert solutions (generated once
into ``--work``, resumable) is augmented with ``--copies`` perturbed states per sample for every tube scale ``S``
in ``--scales`` and both stage modes (``0``: around ``x_0``; ``all``: a random stage of the nominal trajectory,
shifted decisions), checked against the source expert's problem (the design's own). Reported: the share of
perturbed states that pass the dataset check, the median ``||delta||_{P_delta}`` of the kept ones relative to the
stage's tube size, and the wall time of the augmentation (NumPy, one process) per 1,000 source samples. With
``--margin F`` (default 0.05) also a kinematic-vehicle source of a margin expert (``stage_margin F``), perturbed at
stage 0 and checked against the design's own problem (``--check design``): the margin is the slack the labels leave.

    python benchmarks/augmentation.py [--samples 1000] [--copies 4] [--scales 0.25,0.5,1] [--work DIR]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
from _common import single_thread, write_results


PRESETS = {"quadcopter": "compact"}
"""System presets of the sources (the quadcopter's full box is ~1% feasible for the default expert; the studies
use "compact")."""


def _source(name: str, samples: int, work: Path, workers: int, margin: float = 0.0) -> Path:
    from seqampc import data, systems
    from seqampc.expert import ExpertConfig

    out = work / name / ("train" if not margin else f"train_margin{margin:g}")
    data.generate(systems.make(name, preset=PRESETS.get(name)), samples, out, workers=workers, progress=False,
                  expert_config=ExpertConfig(stage_margin=margin))
    return out


def _row(name, src, scale, stages, copies, work: Path, check: str = "expert") -> dict:
    from seqampc import data
    from seqampc.data.augment import tube_radii

    out = work / name / f"aug_{src.name}_{stages}_{scale:g}_{check}"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    res = data.augment(src, out, copies=copies, tube_scale=scale, stages=stages, seed=0, check=check)
    wall = time.perf_counter() - t0
    aug, source = data.open_dataset(out), data.open_dataset(src)
    o, k = np.asarray(aug.origin), np.asarray(aug.stage)
    L = np.linalg.cholesky(source.design.P_delta)
    rel = (np.linalg.norm((np.asarray(aug.x0) - np.asarray(source.X)[o, k]) @ L, axis=1)
           / (scale * tube_radii(source.design)[k])) if len(aug) and scale > 0 else np.zeros(0)
    return {"system": name, "source_margin": source.attrs["expert"].get("stage_margin", 0.0), "check": check,
            "stages": stages, "scale": scale, "copies": copies, "source": len(source),
            "tried": res.tried, "kept": res.kept, "kept_share": res.kept_share,
            "median_rel_size": float(np.median(rel)) if rel.size else float("nan"),
            "wall_s": wall, "s_per_1000": 1000 * wall / len(source)}


def main() -> None:
    single_thread()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--scales", default="0.25,0.5,1")
    ap.add_argument("--systems", default="quadcopter,kinematic_vehicle")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", default="/tmp/seqampc_bench_augmentation")
    ap.add_argument("--margin", type=float, default=0.05,
                    help="also augment a margin expert's kinematic-vehicle dataset (stage_margin), checked "
                         "against the design's own problem (0: skip)")
    args = ap.parse_args()
    work = Path(args.work)
    scales = [float(s) for s in args.scales.split(",")]
    rows = []
    for name in args.systems.split(","):
        src = _source(name, args.samples, work, args.workers)
        for stages in ("0", "all"):
            for scale in scales:
                rows.append(_row(name, src, scale, stages, args.copies, work))
                r = rows[-1]
                print(f"{name} stages={stages} S={scale:g}: kept {r['kept']}/{r['tried']} "
                      f"({100 * r['kept_share']:.1f}%), {r['s_per_1000']:.2f} s per 1000 source samples", flush=True)
    if args.margin:
        name = "kinematic_vehicle"
        src = _source(name, args.samples, work, args.workers, args.margin)
        for scale in scales:
            rows.append(_row(name, src, scale, "0", args.copies, work, check="design"))
            print(f"{name} margin {args.margin:g} stages=0 S={scale:g} check=design: kept {rows[-1]['kept']}/"
                  f"{rows[-1]['tried']}", flush=True)
    lines = ["| system | source expert | checked against | stages | S | kept / tried | kept share | "
             "median size / (S r_k) | s per 1,000 source samples |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        src = f"stage_margin {r['source_margin']:g}" if r["source_margin"] else "design's problem"
        chk = "the design's problem" if r["check"] == "design" or not r["source_margin"] else "the margin problem"
        lines.append(f"| {r['system']} | {src} | {chk} | {r['stages']} | {r['scale']:g} | {r['kept']} / {r['tried']} | "
                     f"{100 * r['kept_share']:.1f}% | {r['median_rel_size']:.2f} | {r['s_per_1000']:.2f} |")
    note = (f"\n{args.copies} copies per source sample; source: {args.samples} expert samples per system "
            f"(`seqampc generate` defaults; quadcopter preset `compact`); "
            f"one process, NumPy, machine shared with other jobs.\n")
    write_results("augmentation", "\n".join(lines) + "\n" + note, {"rows": rows, "args": vars(args)})


if __name__ == "__main__":
    main()
