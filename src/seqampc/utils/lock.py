"""One writer per output folder: an advisory lock (``fcntl.flock``) on ``DIR/.seqampc.lock``.

``seqampc generate`` (and ``augment``) hold it while they write a dataset, so a second writer of the same folder,
started at the same time or later, gets one line naming the first instead of a Zarr traceback or the work done
twice. The lock is released when the process ends, however it ends (the kernel drops it), so a killed writer
never leaves a stale lock. The file stays in the folder (removing it while others may have it open would let
two processes lock two different files); it holds the owner's pid, host and start time for the message, and
readers of the folder ignore it. Without ``fcntl`` (Windows) nothing is locked.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import platform
from pathlib import Path

from seqampc.errors import SeqampcError

__all__ = ["LOCK_NAME", "folder_lock", "is_locked", "only_lock_left"]

LOCK_NAME = ".seqampc.lock"
"""The lock file's name inside the locked folder."""


def only_lock_left(path: str | os.PathLike) -> bool:
    """True iff ``path`` is a folder holding nothing but (at most) the lock file."""
    p = Path(path)
    return p.is_dir() and all(c.name == LOCK_NAME for c in p.iterdir())


@contextlib.contextmanager
def folder_lock(path: str | os.PathLike, option: str = "--out"):
    """Hold the lock of folder ``path`` (created if missing) for the ``with`` block, or raise one
    :class:`SeqampcError` line naming the process that holds it. A folder this call created and that holds
    nothing but the lock file afterwards (the work failed before writing anything) is removed again."""
    p = Path(path)
    created = not p.exists()
    try:
        p.mkdir(parents=True, exist_ok=True)
        fh = open(p / LOCK_NAME, "a+")  # noqa: SIM115 -- held open for the whole block
    except OSError as exc:
        raise SeqampcError(f"{option} {p}: cannot create its lock file ({exc.strerror or exc}); choose a writable "
                           f"{option}") from None
    try:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - no advisory locks on this platform
            fcntl = None
        if fcntl is not None:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.seek(0)
                owner = fh.read().strip() or "owner unknown"
                raise SeqampcError(f"{option} {p} is being written by another seqampc process ({owner}); wait for "
                                   f"it to finish (a rerun then continues or finds nothing to do), or choose another "
                                   f"{option}") from None
        fh.seek(0)
        fh.truncate()
        stamp = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        fh.write(f"pid {os.getpid()} on {platform.node()} since {stamp}\n")
        fh.flush()
        try:
            yield p
        finally:
            with contextlib.suppress(OSError):
                fh.seek(0)
                fh.truncate()
    finally:
        fh.close()  # releases the lock
        if created and only_lock_left(p):
            with contextlib.suppress(OSError):
                (p / LOCK_NAME).unlink(missing_ok=True)
                p.rmdir()


def is_locked(path: str | os.PathLike) -> bool:
    """Whether another process holds the lock of folder ``path`` now (False without a lock file or ``fcntl``)."""
    f = Path(path) / LOCK_NAME
    if not f.is_file():
        return False
    try:
        import fcntl
    except ImportError:  # pragma: no cover
        return False
    with open(f, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False
