"""Offline robust design: ``K_delta``, ``rho``, tightening, ``P``, ``K_f``, ``alpha`` from LMIs, verified.

>>> from seqampc import systems, design
>>> d = design.get(systems.make("quadcopter"))      # computed once, then loaded from the cache
>>> d.K_delta.shape, d.rho < 1
((3, 10), True)

The artefact is a JSON file named ``<system>-<system hash>-<design config hash>.json`` in ``cache_root("designs")``
(``$SEQAMPC_CACHE/designs``, default ``~/.cache/seqampc/designs``; :mod:`seqampc.utils.identity`), holding every
matrix, the verification margins, the full system and design config, timings and package versions
(``format_version`` :data:`FORMAT_VERSION`). Its identity (:func:`identity`, :meth:`RobustDesign.identity`) is the
system name, system hash and design config hash; the file's layout and its currency test are its record's
(:class:`seqampc.artefacts.DesignArtefact`).

The file also stores its ``content_hash`` (the design's content identity, the ``design_hash`` datasets record),
checked on every load: a design edited by hand or damaged in a copy (``rho``, ``K_delta`` or ``alpha`` changed in
valid JSON) no longer matches it. :func:`load` then stops with one line; :func:`get` recomputes the design (and
says so through ``log``) instead of generating data against a terminal set that was never verified. A file of an
older format (no checksum; designs before the LMI back-off) is stale the same way.

The robust OCP the design enables is :class:`TubeProblem` (:mod:`seqampc.design.tube`), the one definition that
the expert, the admissibility check, the safety wrapper and the compiled filter evaluate.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from seqampc.artefacts import design as record
from seqampc.design.robust import DesignConfig, RobustDesign, compute_design
from seqampc.design.tube import TubeProblem
from seqampc.errors import SeqampcError
from seqampc.systems.base import System
from seqampc.utils.identity import cache_root, require_same
from seqampc.utils.io import atomic_write_text
from seqampc.utils.provenance import provenance

__all__ = ["FORMAT_VERSION", "DesignConfig", "RobustDesign", "TubeProblem", "artefact_path", "cache_dir",
           "compute_design", "get", "identity", "load"]

FORMAT_VERSION = record.SCHEMA
"""Version of the design file: 2 adds the ``content_hash`` checked on load (and the designs of the LMI back-off);
files of version 1 are recomputed by :func:`get` and refused by :func:`load`."""


def cache_dir() -> Path:
    """Directory of cached design artefacts: ``cache_root("designs")`` (``$SEQAMPC_CACHE/designs``)."""
    return cache_root("designs")


def identity(system: System, config: DesignConfig | None = None) -> dict:
    """The identity of the design of ``system`` under ``config``: ``{"system", "system_hash", "config_hash"}``
    (what :meth:`RobustDesign.identity` of that design returns, less its ``content_hash``)."""
    return record.identity_for(system, config or DesignConfig())


def artefact_path(system: System, config: DesignConfig | None = None, directory: Path | None = None) -> Path:
    """``<directory>/<system>-<system hash>-<design config hash>.json`` (default directory :func:`cache_dir`)."""
    d = Path(directory) if directory is not None else cache_dir()
    return d / record.file_name(identity(system, config))


def load(path: str | os.PathLike, system: System | None = None) -> RobustDesign:
    """Load an artefact, checking its content against the checksum it stores; with ``system`` given, refuse one
    computed for another system config. Any failure is one :class:`SeqampcError` line."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
        design = RobustDesign.from_dict(data["design"])
        version, stored = data.get("format_version"), data.get("content_hash")
    except FileNotFoundError:
        raise SeqampcError(f"design file {p} does not exist; run `seqampc design --system NAME` first") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SeqampcError(f"design file {p} cannot be read ({exc}); check the path and its permissions") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise SeqampcError(f"design file {p} is corrupt or not a seqampc design ({exc}); delete it and rerun "
                           f"`seqampc design`") from None
    if version != FORMAT_VERSION:
        raise SeqampcError(f"design file {p} has format version {version!r}, not {FORMAT_VERSION} (written by another "
                           f"seqampc, without the content checksum); recompute it with `seqampc design`")
    try:
        actual = design.identity()["content_hash"]
    except (TypeError, ValueError) as exc:
        raise SeqampcError(f"design file {p} is corrupt ({exc}); delete it and rerun `seqampc design`") from None
    if stored != actual:
        raise SeqampcError(f"design file {p} does not match its checksum (content hash {actual}, stored {stored}): "
                           f"it was edited or damaged, so its terminal set is not the verified one; recompute it "
                           f"with `seqampc design --recompute` (or delete the file)")
    if system is not None:
        require_same("design", {"system": system.name, "system_hash": system.config_hash()}, design.identity(),
                     f"design file {p}", "recompute it for this config (`seqampc design`)")
    return design


def get(system: System, config: DesignConfig | None = None, *, directory: Path | None = None, recompute: bool = False,
        log: Callable[[str], None] | None = None) -> RobustDesign:
    """The verified design of ``system`` (its result: a frozen :class:`RobustDesign`): loaded from the cache, or
    computed, verified and cached.

    ``log(message)`` receives one-line progress messages while a design is computed (None: silent)."""
    cfg = config or DesignConfig()
    path = artefact_path(system, cfg, directory)
    if path.exists() and not recompute:
        try:
            return load(path, system)
        except SeqampcError as exc:  # damaged, edited or stale cache entry: recompute and overwrite
            if log is not None:
                log(f"recomputing the design: {exc}")
    design = compute_design(system, cfg, log=log)
    payload = record.payload(design.to_dict(), provenance())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(payload, indent=1, allow_nan=False))
    except OSError as exc:
        raise SeqampcError(f"cannot write the design to {path} ({exc.strerror or exc}); make the folder writable "
                           f"or point SEQAMPC_CACHE at a writable folder") from None
    return design
