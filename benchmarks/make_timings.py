"""Wall time of the README's two commands on a fresh clone: ``make test`` (venv install included) and ``make run``.

    python benchmarks/make_timings.py [--commit HEAD] [--keep DIR] [--only test|run]

Clones the repository at ``--commit`` into a temporary folder (a fresh clone: no venv, no build outputs) with an
empty ``SEQAMPC_CACHE``, runs ``make test`` and then ``make run`` there exactly as a new user would (``make run``
after ``make test``, so its venv is already installed; its design and expert compilation are its own, from an
empty cache), and records each command's wall time, exit status, the test count pytest printed, and the machine
load at the start (a shared machine's numbers are not an idle machine's: the load is in the table). Results go
to ``benchmarks/results/make_timings.{md,json}``; the README points there instead of quoting timings in prose.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _timed(cmd: list[str], cwd: Path, env: dict, log: Path) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with log.open("w") as fh:
        rc = subprocess.run(cmd, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - t0
    tail = log.read_text()[-20000:]
    m = re.findall(r"^=*\s*((?:\d+ \w+(?:, )?)+) in [\d.]+s", tail, re.M)
    return {"command": " ".join(cmd), "rc": rc, "wall_s": round(wall, 1), "load_at_start": round(load, 2),
            "pytest_summary": m[-1] if m else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commit", default="HEAD")
    ap.add_argument("--keep", default=None, help="clone into this folder and keep it (default: a temporary one)")
    ap.add_argument("--only", choices=("test", "run"), default=None)
    args = ap.parse_args(argv)
    commit = subprocess.run(["git", "rev-parse", args.commit], cwd=ROOT, capture_output=True, text=True,
                            check=True).stdout.strip()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="seqampc_fresh_"))
    clone = work / "seqampc"
    if clone.exists():
        shutil.rmtree(clone)
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    subprocess.run(["git", "checkout", "-q", commit], cwd=clone, check=True)
    if (ROOT.parent / "shared").exists() and not (work / "shared").exists():
        (work / "shared").symlink_to(ROOT.parent / "shared")  # as CI lays it: shared/ beside the clone
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SEQAMPC_", "VIRTUAL_ENV"))}
    env["SEQAMPC_CACHE"] = str(work / "cache")  # empty: the designs and compiled experts are built as new
    rows = {}
    for target in ("test", "run"):
        if args.only and args.only != target:
            continue
        rows[target] = _timed(["make", target], clone, env, work / f"make_{target}.log")
        print(f"make {target}: rc {rows[target]['rc']}, {rows[target]['wall_s']:.0f} s "
              f"({rows[target]['pytest_summary'] or ''})", flush=True)
    table = ["| command | wall time | exit | tests | load at start |", "|---|---|---|---|---|"]
    for target, r in rows.items():
        table.append(f"| `make {target}` | {r['wall_s'] / 60:.1f} min | {r['rc']} | {r['pytest_summary'] or '-'} | "
                     f"{r['load_at_start']} |")
    table.append("")
    table.append(f"Fresh clone of commit {commit[:10]} with an empty `SEQAMPC_CACHE`; `make test` includes the venv "
                 f"install (pinned versions, `constraints.txt`); `make run` ran right after it (venv installed, "
                 f"its own design and expert compilation). On a 2-core machine the load says whether it was shared.")
    write_results("make_timings", "\n".join(table), {"commit": commit, "rows": rows})
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r["rc"] == 0 for r in rows.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
