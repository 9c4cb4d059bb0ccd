"""Zarr cost of one dataset commit: the landed append against ``DatasetWriter._append`` (interleaved).

    python benchmarks/zarr_commit.py [--commits 40] [--rows 10] [--repeats 5]

"landed": per commit, every sample array is opened, resized to the new row count and written, one after the
other. "new" (:meth:`seqampc.data.storage.DatasetWriter._append`): arrays grow geometrically in whole Zarr chunks,
handles are opened once, and the arrays of a commit are written concurrently. Shapes are the quadcopter's
(N = 50, nx = 10, nu = 4), in the writer's chunking. Writes benchmarks/results/zarr_commit.{md,json}.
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
import zarr

from seqampc.data import storage

SHAPES = {"x0": (10,), "p": (0,), "U": (50, 4), "V": (50, 4), "X": (51, 10), "cost": (), "status": (),
          "iterations": (), "solve_time": ()}


def landed(grp, names, n0, data):
    k = len(data[names[0]])
    for name in names:
        arr = grp[name]
        arr.resize((n0 + k,) + tuple(arr.shape[1:]))
        arr[n0: n0 + k] = np.asarray(data[name], dtype=arr.dtype)


def run(append, commits, k, rng):
    with tempfile.TemporaryDirectory() as tmp:
        g = zarr.open_group(tmp, mode="w")
        rows = storage._rows_per_chunk(SHAPES)
        for name in storage.SAMPLE_ARRAYS:
            tr = SHAPES[name]
            g.create_array(name, shape=(0,) + tr, chunks=(rows,) + tuple(max(1, t) for t in tr),
                           dtype=storage._DTYPES.get(name, "float64"), fill_value=0)
        batches = [{n: rng.random((k, *SHAPES[n])) for n in storage.SAMPLE_ARRAYS} for _ in range(commits)]
        t0 = time.perf_counter()
        for c, batch in enumerate(batches):
            append(g, storage.SAMPLE_ARRAYS, c * k, batch)
        dt = (time.perf_counter() - t0) / commits
        g2 = zarr.open_group(tmp, mode="r")  # what was written is what a reader sees
        for n in storage.SAMPLE_ARRAYS:
            want = np.concatenate([b[n] for b in batches]).astype(g2[n].dtype)
            np.testing.assert_array_equal(g2[n][: commits * k], want)
        return dt


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commits", type=int, default=40)
    ap.add_argument("--rows", type=int, default=10, help="accepted samples per commit")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    t = {"landed": [], "new": []}
    for _ in range(args.repeats):
        t["landed"].append(run(landed, args.commits, args.rows, rng))
        t["new"].append(run(storage.DatasetWriter._append, args.commits, args.rows, rng))
    med = {k: float(np.median(v) * 1e3) for k, v in t.items()}
    table = ("| path | median ms per commit | runs [ms] |\n|---|---|---|\n"
             + "\n".join(f"| {k} | {med[k]:.1f} | {', '.join(f'{x * 1e3:.1f}' for x in v)} |" for k, v in t.items())
             + f"\n\nspeed-up {med['landed'] / med['new']:.2f}x; {args.commits} commits of {args.rows} rows per run, "
             f"{args.repeats} alternating runs, quadcopter shapes, local disk; the machine was shared with other "
             f"jobs.\n")
    print(table)
    md, js = write_results("zarr_commit", table, {"ms_per_commit": t, "median_ms": med, "commits": args.commits,
                                                  "rows": args.rows})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
