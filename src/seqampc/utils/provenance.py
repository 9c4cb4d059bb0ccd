"""What produced a file: package versions, git commit, machine, date."""

from __future__ import annotations

import datetime as _dt
import platform
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path

_PACKAGES = ("seqampc", "numpy", "scipy", "casadi", "cvxpy", "clarabel", "torch", "zarr")


@lru_cache(maxsize=1)
def git_commit() -> str:
    """The commit of the source tree seqampc runs from (``+dirty`` when it has local changes), or "unknown"."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=False)
        if sha.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5, check=False)
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict:
    out = {"python": platform.python_version()}
    for p in _PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def machine() -> str:
    import os

    return f"{platform.node()} {platform.machine()} {platform.system()} {os.cpu_count()} cores"


def provenance(seed: int | None = None) -> dict:
    """A provenance record: date, machine, versions, git commit (and seed if given)."""
    rec = {
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "versions": versions(),
        "git_commit": git_commit(),
    }
    if seed is not None:
        rec["seed"] = seed
    return rec
