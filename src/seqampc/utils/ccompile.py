"""C compilation of CasADi functions into cached shared libraries.

Used by the compiled safety filter (:func:`seqampc.deploy.compile_filter`), the repair step
(:class:`seqampc.safety.repair.Repairer`) and the expert's compiled model step
(:func:`seqampc.expert.codegen.compiled_step`). A library is named by the SHA-256 of its generated source, the
flags and the compiler, so a changed function gives a new library and an existing one is loaded, not rebuilt;
one process compiles a given library at a time (file lock) and publishes it atomically, with the SHA-256 of its
bytes beside it (``<library>.sha256``): a cached library whose bytes no longer match (truncated, overwritten, copied
half-way) is rebuilt before anything loads it. (Loading a truncated shared library is not an error but a crash:
the loader maps it and the process dies of SIGBUS on the missing pages.)
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from seqampc.errors import SeqampcError

__all__ = ["IEEE_FLAGS", "cache_error", "compile_library", "find_compiler", "load_library"]

IEEE_FLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-fno-fast-math")
"""Flags of the safety step's libraries (the compiled filter, the repair): no fast-math, IEEE NaN/inf semantics
are needed."""


def find_compiler() -> str | None:
    """``$CC``, ``gcc`` or ``cc`` (whichever is found first), or None."""
    for cand in (os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    return None


def _intact(so: Path) -> bool:
    """Whether ``so`` matches the SHA-256 recorded beside it when it was built (False without a record)."""
    try:
        return Path(str(so) + ".sha256").read_text().strip() == hashlib.sha256(so.read_bytes()).hexdigest()
    except OSError:
        return False


def compile_library(functions: Sequence, directory: Path, name: str, compiler: str, flags: Sequence[str],
                    fallback: str) -> Path:
    """Generate C for the CasADi ``functions`` (one source ``<name>.c``) and compile it into
    ``directory/<name>-<key>.so``, ``key`` the hash of source, flags and compiler; returns the library's path
    (an existing library of the same key is returned as is when its bytes match their recorded SHA-256, else it
    is rebuilt). ``flags`` must make a shared library
    (``-fPIC -shared``). A failed compilation raises :class:`SeqampcError` with the compiler's output and
    ``fallback`` (what to do instead)."""
    import casadi as ca

    try:
        directory.mkdir(parents=True, exist_ok=True)
        tmp_dir = tempfile.TemporaryDirectory(dir=directory)
    except OSError as exc:
        raise cache_error(directory, exc, fallback) from None
    with tmp_dir as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for fn in functions:
            gen.add(fn)
        gen.generate(str(tmp) + os.sep)  # the prefix is the output directory
        src = Path(tmp) / f"{name}.c"
        key = hashlib.sha256(src.read_bytes() + b"\0" + " ".join([*flags, compiler]).encode()).hexdigest()[:16]
        so = directory / f"{name}-{key}.so"
        with open(str(so) + ".lock", "a") as lock:
            with contextlib.suppress(ImportError):  # one compiler per library; others wait and load it
                import fcntl

                fcntl.flock(lock, fcntl.LOCK_EX)
            if not (so.exists() and _intact(so)):
                out = Path(tmp) / so.name
                proc = subprocess.run([compiler, *flags, str(src), "-o", str(out), "-lm"], check=False,
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SeqampcError(f"compiling {src.name} with {compiler} failed ({fallback}):\n"
                                       f"{proc.stderr[-2000:]}")
                digest = hashlib.sha256(out.read_bytes()).hexdigest()
                os.replace(out, so)  # atomic: a process that has the old file loaded keeps its own copy
                side = Path(tmp) / (so.name + ".sha256")
                side.write_text(digest + "\n")
                os.replace(side, Path(str(so) + ".sha256"))
    return so


def cache_error(directory: Path, exc: BaseException, fallback: str) -> SeqampcError:
    """The one line for a cache folder that cannot be written (``exc`` an :class:`OSError`)."""
    why = getattr(exc, "strerror", None) or str(exc)
    return SeqampcError(f"cannot write the compiled-code cache {directory} ({why}); set SEQAMPC_CACHE to a writable "
                        f"folder, or {fallback}")


def load_library(functions: Sequence, directory: Path, name: str, compiler: str, flags: Sequence[str], fallback: str,
                 load):
    """:func:`compile_library`, then ``load(path)`` (e.g. ``casadi.external``); a cached library that fails to load
    (truncated, overwritten, built elsewhere) is deleted and built once more, and a second failure is one
    :class:`SeqampcError` line naming the library in the cache. Returns what ``load`` returns."""
    for attempt in (1, 2):
        so = compile_library(functions, directory, name, compiler, flags, fallback)
        try:
            return load(so)
        except (RuntimeError, OSError) as exc:
            if attempt == 2:
                msg = " ".join(str(exc).split())[:160]
                raise SeqampcError(f"the compiled library {so} does not load even after it was rebuilt ({msg}); "
                                   f"delete {directory} and rerun, or {fallback}") from None
            with contextlib.suppress(OSError):
                so.unlink()
