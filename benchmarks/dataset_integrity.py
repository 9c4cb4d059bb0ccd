"""Cost of opening a dataset and of its integrity check (``Dataset.check_integrity``) on a realistic size.

    python benchmarks/dataset_integrity.py [--system quadcopter] [--rows 100000] [--repeats 3] [--seed 0]

Fabricates a dataset of ``--rows`` rows with the project's writer (``DatasetWriter``, the same arrays, chunking
and codecs as ``seqampc generate``; accepted rows only): initial states drawn from the system's sampler, a nominal
rollout of small random inputs, ``U = K_delta X + V``. The values are not expert solutions, but they are
full-precision doubles like the solver's, so they compress (hardly at all) like real data. Then it times, as
the median of ``--repeats`` runs (the files are in the page cache: they were just written): ``open_dataset``
(metadata validation), ``check_integrity`` (decodes every chunk) with its peak traced memory, and, for
comparison, reading ``x0, p, V`` into memory as training does. Writes benchmarks/results/dataset_integrity.{md,json}.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np

from seqampc import data, design, systems
from seqampc.data.executors import STATUS_NAMES
from seqampc.data.sampling import sample_chunk
from seqampc.data.storage import DatasetWriter, trailing_shapes


def fabricate(s, d, rows: int, out: Path, seed: int, block: int = 10_000) -> float:
    """Write ``rows`` plausible rows of system ``s`` with the dataset writer; returns the write time [s]."""
    identity = data.dataset_identity(s, d, seed=seed, split="train", chunk_size=block)
    meta = {"system": s.name, "design": d.to_dict(), "status_names": list(STATUS_NAMES),
            "sizes": {"nx": s.nx, "nu": s.nu, "n_p": s.n_p, "N": s.N}, "provenance": {"note": "fabricated"}}
    w = DatasetWriter(out, identity, meta, trailing_shapes(s.nx, s.nu, s.n_p, s.N))
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for i, start in enumerate(range(0, rows, block)):
        k = min(block, rows - start)
        x0, p = sample_chunk(s, seed, "train", i, k)
        V = 0.05 * rng.standard_normal((k, s.N, s.nu))
        X = np.empty((k, s.N + 1, s.nx))
        U = np.empty((k, s.N, s.nu))
        X[:, 0] = x0
        for j in range(s.N):
            U[:, j] = X[:, j] @ d.K_delta.T + V[:, j]
            X[:, j + 1] = s.step(X[:, j], U[:, j], p if s.n_p else None)
        acc = {"x0": x0, "p": p, "U": U, "V": V, "X": X, "cost": rng.uniform(1, 100, k),
               "status": np.zeros(k, np.int8), "iterations": rng.integers(5, 40, k).astype(np.int32),
               "solve_time": rng.uniform(0.002, 0.02, k)}
        rej = {"x0": x0[:0], "p": p[:0], "status": np.zeros(0, np.int8), "iterations": np.zeros(0, np.int32),
               "solve_time": np.zeros(0)}
        w.commit(acc, rej, [{"index": i, "accepted": k, "rejected": 0, "surplus": 0, "rejected_by_status": {}}], {})
    w.set_attrs(complete=True, target_samples=rows)
    return time.perf_counter() - t0


def _median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="quadcopter")
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    s = systems.make(args.system)
    d = design.get(s)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        t_write = fabricate(s, d, args.rows, out, args.seed)
        disk = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        ds = data.open_dataset(out)
        raw = sum(np.dtype(a.dtype).itemsize * int(np.prod(a.shape)) for a in
                  (ds.x0, ds.p, ds.U, ds.V, ds.X, ds.cost, ds.status, ds.iterations, ds.solve_time))
        t_open = _median_time(lambda: data.open_dataset(out), args.repeats)
        t_check = _median_time(ds.check_integrity, args.repeats)
        tracemalloc.start()
        ds.check_integrity()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        t_read = _median_time(lambda: [np.asarray(a[:]) for a in (ds.x0, ds.p, ds.V)], args.repeats)
    res = {"system": s.name, "rows": args.rows, "sizes": ds.attrs["sizes"], "chunk_rows": int(ds.X.zarr.chunks[0]),
           "raw_bytes": int(raw), "disk_bytes": int(disk), "write_s": t_write, "open_s": t_open,
           "check_integrity_s": t_check, "check_peak_traced_bytes": int(peak), "read_x0_p_V_s": t_read,
           "repeats": args.repeats, "load_average_1min": os.getloadavg()[0]}
    mb = 2**20
    table = (f"{s.name}, {args.rows} rows (nx={s.nx}, nu={s.nu}, n_p={s.n_p}, N={s.N}; Zarr chunks of "
             f"{res['chunk_rows']} rows): {raw / mb:.0f} MiB of arrays, {disk / mb:.0f} MiB on disk. Median of "
             f"{args.repeats} runs, files in the page cache; 1-min load average "
             f"{res['load_average_1min']:.1f} (other jobs on the machine).\n\n"
             "| step | time [s] | note |\n|---|---|---|\n"
             f"| `open_dataset` (metadata validation) | {t_open:.4f} | no chunk read |\n"
             f"| `check_integrity()` (decode every chunk) | {t_check:.3f} | peak traced memory "
             f"{peak / mb:.0f} MiB |\n"
             f"| read `x0, p, V` into memory (what training loads) | {t_read:.3f} | for comparison |\n"
             f"| writing the dataset (`DatasetWriter.commit`, blocks of 10000 rows) | {t_write:.2f} | for comparison |\n")
    md, _ = write_results("dataset_integrity", table, res)
    print(table)
    print(f"wrote {md}")


if __name__ == "__main__":
    main()
