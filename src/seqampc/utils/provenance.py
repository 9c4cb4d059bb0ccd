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


@lru_cache(maxsize=1)
def git_diff_hash() -> str | None:
    """16 hex digits of SHA-256 of ``git diff HEAD`` (the local changes to tracked files) when the source tree is
    dirty, else None: two runs at ``<commit>+dirty`` with the same value ran the same code."""
    import hashlib

    here = Path(__file__).resolve().parent
    try:
        diff = subprocess.run(["git", "diff", "HEAD", "--no-color", "--no-ext-diff"], cwd=here, capture_output=True,
                              timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    if diff.returncode != 0 or not diff.stdout.strip():
        return None
    return hashlib.sha256(diff.stdout).hexdigest()[:16]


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
    """A provenance record: date, machine, versions, git commit (with ``git_diff_hash`` when the tree is dirty),
    and seed if given."""
    rec = {
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "versions": versions(),
        "git_commit": git_commit(),
    }
    if rec["git_commit"].endswith("+dirty"):
        rec["git_diff_hash"] = git_diff_hash()  # which local changes (absent at a clean commit)
    if seed is not None:
        rec["seed"] = seed
    return rec
