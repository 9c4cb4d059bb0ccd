"""Shared helpers of the benchmark scripts: single-thread setup, result files with provenance."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def single_thread() -> None:
    """Pin BLAS/OpenMP to one thread (timings are per core)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def write_results(name: str, table: str, data: dict) -> tuple[Path, Path]:
    """Write ``results/<name>.md`` (table + provenance) and ``results/<name>.json``."""
    from seqampc.utils.provenance import provenance

    RESULTS.mkdir(parents=True, exist_ok=True)
    prov = provenance()
    cmd = "python " + " ".join([os.path.relpath(sys.argv[0], Path.cwd())] + sys.argv[1:])
    md = RESULTS / f"{name}.md"
    js = RESULTS / f"{name}.json"
    header = (f"# {name}\n\ncommand: `{cmd}`  \ndate: {prov['date']}  \nmachine: {prov['machine']}  \n"
              f"git commit: {prov['git_commit']}  \nversions: {json.dumps(prov['versions'])}\n\n")
    md.write_text(header + table + "\n")
    js.write_text(json.dumps({"command": cmd, "provenance": prov, **data}, indent=1, default=float))
    return md, js
