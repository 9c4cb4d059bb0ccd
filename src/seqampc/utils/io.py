"""Crash-safe file writes: write to a temporary file in the same directory, fsync, then rename."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w"):
    """Open a temporary file next to ``path`` for writing; on success it replaces ``path`` atomically.

    Readers see either the old file or the complete new one; on an exception the temporary file is removed.
    ``mode`` is ``"w"`` (text) or ``"wb"`` (binary).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "w") as f:
        f.write(text)


def check_writable(path: str | os.PathLike, option: str = "--out", kind: str = "dir") -> Path:
    """Refuse an output location that cannot work, before any work starts; creates nothing.

    ``kind="dir"``: ``path`` must be a folder or not exist yet; ``kind="file"``: it must not be a folder. Either
    way its nearest existing ancestor must be a writable folder. Raises :class:`~seqampc.errors.SeqampcError`
    (one line naming ``option``); returns ``Path(path)``.
    """
    from seqampc.errors import SeqampcError

    p = Path(path)
    if kind == "dir" and p.exists() and not p.is_dir():
        raise SeqampcError(f"{option} {p} is a file; pass a folder (a new one, or the one to continue)")
    if kind == "file" and p.is_dir():
        raise SeqampcError(f"{option} {p} is a folder; pass a file name (e.g. {p / 'REPORT.md'})")
    anc = p if (kind == "dir" and p.is_dir()) else p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise SeqampcError(f"{option} {p}: {anc} is a file, not a folder; choose another {option}")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise SeqampcError(f"{option} {p}: {anc} is not writable; choose another {option}")
    return p


def read_json(path: str | os.PathLike, fix: str) -> dict:
    """The JSON object stored in ``path``; a file that cannot be read, does not parse (truncated, edited) or holds
    no JSON object raises :class:`~seqampc.errors.SeqampcError` with one line naming it, the error and ``fix``
    (what to do)."""
    import json

    from seqampc.errors import SeqampcError

    p = Path(path)
    try:
        obj = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        why = " ".join(f"{type(exc).__name__}: {exc}".split())[:120]
        raise SeqampcError(f"{p} is damaged ({why}); {fix}") from None
    if not isinstance(obj, dict):
        raise SeqampcError(f"{p} is damaged (holds a JSON {type(obj).__name__}, not an object); {fix}")
    return obj
