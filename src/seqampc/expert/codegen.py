"""Compiled NLP functions for the expert: CasADi ``jit`` through a caching compiler wrapper.

fatrop's structure detection needs the symbolic problem (``Opti`` in stage order), so the expert keeps building
its solver from the expressions and asks CasADi to JIT-compile the NLP functions it derives (objective,
gradient, constraint Jacobian, Lagrangian Hessian; fatrop's per-stage functions). CasADi's ``shell`` compiler
runs ``<compiler> <flags> -c <source> -o <object>`` and then links the object. The compiler it runs here is
:func:`compiler_wrapper`: a small script that keys the object by the SHA-256 of the generated C source, the
flags and the real compiler, keeps it under ``$SEQAMPC_CACHE/expert/<problem>/`` and copies it back instead
of compiling when the key is known. The generated source contains every constant of the problem (system
parameters, design, back-off, terminal level), so an object is never reused for another config, and a changed
problem (or a changed CasADi code generator) gives a new source and a new object. ``<problem>`` is
``<system>-<system hash>-<design hash>-<expert hash>``, which keeps each problem's objects together.

Without a C compiler (:func:`seqampc.deploy.filter.find_compiler` finds none) or with
``SEQAMPC_EXPERT_CODEGEN=0`` the expert runs on CasADi's SX virtual machine, with the same results.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import stat
import sys
import tempfile
import threading
import time
from pathlib import Path

from seqampc.errors import SeqampcError

__all__ = ["CFLAGS", "FALLBACK", "build_cached", "building", "codegen_enabled", "compiled_step", "compiler_wrapper",
           "expert_cache_dir", "jit_options", "jit_options_in", "problem_key", "remove_sources"]

FALLBACK = "set SEQAMPC_EXPERT_CODEGEN=0 to run the expert on the SX VM (same results, slower)"
"""What a cache or compiler failure's one line offers instead."""

CFLAGS = ("-O1",)
"""Optimisation flags of the compiled NLP functions. Measured on the quadcopter (compact box): ``-O1`` compiles
in ~17-36 s (machine load) and solves ~2.2x faster than the SX VM; other levels were not measured, except -O0 on
the dynamic vehicle (slower than the VM)."""

_WRAPPER = '''#!{python}
"""seqampc expert compiler wrapper (generated): a cache of compiled objects keyed by source, flags, compiler."""
import hashlib, os, shutil, subprocess, sys
REAL, CACHE = {real!r}, {cache!r}
args = sys.argv[1:]
if "-c" not in args or "-o" not in args:  # not a compile step (linking): the real compiler, its output logged
    proc = subprocess.run([REAL] + args, capture_output=True, text=True)
    if proc.returncode != 0:  # e.g. a damaged cached object: seqampc rebuilds once, then names this log
        with open(os.path.join(os.path.dirname(CACHE), "link_error.log"), "w") as fh:
            fh.write(" ".join([REAL] + args) + "\\n" + proc.stdout + proc.stderr)
    sys.exit(proc.returncode)
src, obj = args[args.index("-c") + 1], args[args.index("-o") + 1]
flags = [a for a in args if a not in (src, obj)]
with open(src, "rb") as fh:
    key = hashlib.sha256(" ".join(flags + [REAL]).encode() + b"\\0" + fh.read()).hexdigest()[:20]
cached = os.path.join(CACHE, key + ".o")
os.makedirs(CACHE, exist_ok=True)
with open(cached + ".lock", "a") as lock:
    try:  # one compiler per object: concurrent workers wait for it instead of compiling the same source
        import fcntl
        fcntl.flock(lock, fcntl.LOCK_EX)
    except ImportError:
        pass
    if not os.path.exists(cached):
        tmp = "%s.%d.tmp" % (cached, os.getpid())
        rc = subprocess.call([REAL] + [tmp if a == obj else a for a in args])
        if rc != 0:
            sys.exit(rc)
        os.replace(tmp, cached)  # atomic
shutil.copyfile(cached, obj)
'''


def codegen_enabled(codegen: bool | None) -> str | None:
    """The real compiler to use, or None for the SX VM. ``codegen=None``: on unless ``SEQAMPC_EXPERT_CODEGEN=0``."""
    from seqampc.deploy.filter import find_compiler

    if codegen is None:
        codegen = os.environ.get("SEQAMPC_EXPERT_CODEGEN", "1").strip().lower() not in ("0", "false", "no", "off")
    return find_compiler() if codegen else None


def expert_cache_dir() -> Path:
    """``cache_root("expert")``: ``$SEQAMPC_CACHE/expert`` (next to ``deploy``; default ``~/.cache/seqampc/expert``)."""
    from seqampc.utils.identity import cache_root

    return cache_root("expert")


def problem_key(system, design, config, problem=None) -> str:
    """``<system>-<system hash>-<design artefact hash>-<expert config hash>``: one directory per problem (the
    hash also covers the margins of a non-default :class:`~seqampc.design.tube.TubeProblem`)."""
    from seqampc.utils.identity import design_artefact_hash, stable_hash

    fields = config.identity()  # the margin fields at 0 are left out: the keys of earlier builds stay valid
    if problem is not None and not problem.is_default:
        fields["tube_problem"] = problem.identity()
    return f"{system.name}-{system.config_hash()}-{design_artefact_hash(design)}-{stable_hash(fields, 10, default=str)}"


def compiler_wrapper(directory: Path, compiler: str) -> Path:
    """Write (once) the caching wrapper of ``compiler`` for objects in ``directory``; returns its path."""
    directory.mkdir(parents=True, exist_ok=True)
    text = _WRAPPER.format(python=sys.executable, real=compiler, cache=str(directory / "objects"))
    name = "cc-" + hashlib.sha256(text.encode()).hexdigest()[:10]
    path = directory / name
    if not path.exists():
        tmp = directory / f".{name}.{os.getpid()}.tmp"
        tmp.write_text(text)
        tmp.chmod(tmp.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        os.replace(tmp, path)
    return path


def _temporary_directory(directory: Path) -> Path:
    """A fresh ``directory/tmp/<unique>`` for one build (removed by :func:`remove_sources` once the libraries are
    loaded; leftovers of killed builds older than an hour are removed here)."""
    root = directory / "tmp"
    root.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for old in root.iterdir():
        with contextlib.suppress(OSError):
            if now - old.stat().st_mtime > 3600:
                shutil.rmtree(old)
    return Path(tempfile.mkdtemp(dir=root))


def jit_options(system, design, config, compiler: str, problem=None) -> dict:
    """CasADi Function options that JIT-compile through the caching wrapper, with temporary files in a fresh
    directory per build (the source name is fixed, so that the generated source, whose symbol prefix is derived
    from it, is the same in every build of the problem)."""
    return jit_options_in(expert_cache_dir() / problem_key(system, design, config, problem), compiler)


def jit_options_in(directory: Path, compiler: str) -> dict:
    """:func:`jit_options` with objects cached in ``directory`` (a folder that cannot be written: one
    :class:`SeqampcError` line)."""
    from seqampc.utils.ccompile import cache_error

    try:
        wrapper = compiler_wrapper(directory, compiler)
        tmp = _temporary_directory(directory)
    except OSError as exc:
        raise cache_error(directory, exc, FALLBACK) from None
    return {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_name": "seqampc_expert",
            "jit_temp_suffix": False,
            "jit_options": {"compiler": str(wrapper), "linker": str(wrapper), "flags": list(CFLAGS),
                            "directory": str(tmp) + os.sep, "verbose": False, "cleanup": False}}


@contextlib.contextmanager
def building(options: dict):
    """Context of a build with ``options``: CasADi writes the JIT source under its ``jit_name`` relative to the
    working directory, so the build runs in its temporary directory (process-wide, under a lock), which is
    removed afterwards (:func:`remove_sources`). Without options (SX VM) it does nothing."""
    if not options:
        yield
        return
    with _CWD_LOCK:
        cwd = os.getcwd()
        os.chdir(options["jit_options"]["directory"])
        try:
            yield
        finally:
            os.chdir(cwd)
            remove_sources(options)


_CWD_LOCK = threading.Lock()


def build_cached(options: dict, build, compiler: str | None = None):
    """``build(options)`` inside :func:`building` ``(options)``; returns its result. With compiled objects (``options``
    from :func:`jit_options`), a build that fails (a cached object truncated, overwritten or built elsewhere
    makes CasADi's link or load fail) is retried once with this problem's cached objects removed, so they are
    compiled afresh with ``compiler`` (the real one); a second failure is one :class:`SeqampcError` line naming
    the cache folder (and the linker's log ``link_error.log`` there)."""
    if not options:
        return build(options)
    directory = Path(options["jit_options"]["compiler"]).parent  # the problem's folder (wrapper, objects/)
    for attempt in (1, 2):
        try:
            with building(options):
                return build(options)
        except RuntimeError as exc:
            if attempt == 2 or compiler is None:
                log = directory / "link_error.log"
                msg = " ".join(str(exc).split())[-120:]
                raise SeqampcError(f"the expert's compiled NLP functions in the cache {directory} fail to build "
                                   f"even after their objects were compiled afresh (...{msg}"
                                   f"{'; linker output in ' + str(log) if log.is_file() else ''}); delete {directory} "
                                   f"and rerun, or {FALLBACK}") from None
            shutil.rmtree(directory / "objects", ignore_errors=True)
            (directory / "link_error.log").unlink(missing_ok=True)
            options = jit_options_in(directory, compiler)  # a fresh build directory
    raise AssertionError("unreachable")  # pragma: no cover


def remove_sources(options: dict) -> None:
    """Remove the temporary directory of a finished build: generated sources, objects and the linked libraries
    (already loaded; a loaded library stays mapped after its file is removed)."""
    shutil.rmtree(options["jit_options"]["directory"], ignore_errors=True)


def compiled_step(system, compiler: str, directory: Path | None = None):
    """The system's one-period model step ``step(x, u, p) -> x_next`` and its Jacobian ``jac_step``, compiled
    into one shared library (cached by the SHA-256 of the generated source, flags and compiler under
    ``$SEQAMPC_CACHE/expert/<system>-<system hash>-step/``) and loaded as ``casadi.external``: the expert of a
    problem too large to compile as a whole (:data:`seqampc.expert.nmpc.CODEGEN_MAX_INSTRUCTIONS`) calls it once
    per stage (``RobustNMPC._build_lifted``) instead of flattening the RK4 of every stage into one expression."""
    import casadi as ca

    from seqampc.utils.ccompile import load_library

    fn = system.casadi.step
    directory = directory or expert_cache_dir() / f"{system.name}-{system.config_hash()}-step"
    return load_library([fn, fn.jacobian()], directory, "step", compiler, [*CFLAGS, "-fPIC", "-shared"],
                        FALLBACK, lambda so: ca.external("step", str(so)))
