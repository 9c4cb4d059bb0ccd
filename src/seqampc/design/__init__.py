"""Offline robust design: ``K_delta``, ``rho``, tightening, ``P``, ``K_f``, ``alpha`` from LMIs, verified.

>>> from seqampc import systems, design
>>> d = design.get(systems.make("quadcopter"))      # computed once, then loaded from the cache
>>> d.K_delta.shape, d.rho < 1
((3, 10), True)

The artefact is a JSON file named ``<system>-<system hash>-<design config hash>.json`` in ``cache_root("designs")``
(``$SEQAMPC_CACHE/designs``, default ``~/.cache/seqampc/designs``; :mod:`seqampc.utils.identity`), holding every
matrix, the verification margins, the full system and design config, timings and package versions. Its identity
(:func:`identity`, :meth:`RobustDesign.identity`) is the system name, system hash and design config hash.

The robust OCP the design enables is :class:`TubeProblem` (:mod:`seqampc.design.tube`), the one definition that
the expert, the admissibility check, the safety wrapper and the compiled filter evaluate.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from seqampc.design.robust import DesignConfig, RobustDesign, compute_design
from seqampc.design.tube import TubeProblem
from seqampc.errors import SeqampcError
from seqampc.systems.base import System
from seqampc.utils.identity import cache_root, design_config_hash, require_same
from seqampc.utils.io import atomic_write_text
from seqampc.utils.log import renamed_keywords
from seqampc.utils.provenance import provenance

__all__ = ["DesignConfig", "RobustDesign", "TubeProblem", "artefact_path", "cache_dir", "compute_design", "get",
           "identity", "load"]


def cache_dir() -> Path:
    """Directory of cached design artefacts: ``cache_root("designs")`` (``$SEQAMPC_CACHE/designs``)."""
    return cache_root("designs")


def identity(system: System, config: DesignConfig | None = None) -> dict:
    """The identity of the design of ``system`` under ``config``: ``{"system", "system_hash", "config_hash"}``
    (what :meth:`RobustDesign.identity` of that design returns, less its ``content_hash``)."""
    return {"system": system.name, "system_hash": system.config_hash(),
            "config_hash": design_config_hash(config or DesignConfig())}


def artefact_path(system: System, config: DesignConfig | None = None, directory: Path | None = None) -> Path:
    """``<directory>/<system>-<system hash>-<design config hash>.json`` (default directory :func:`cache_dir`)."""
    ident = identity(system, config)
    d = Path(directory) if directory is not None else cache_dir()
    return d / f"{system.name}-{ident['system_hash']}-{ident['config_hash']}.json"


def load(path: str | os.PathLike, system: System | None = None) -> RobustDesign:
    """Load an artefact; with ``system`` given, refuse one computed for another system config."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
        design = RobustDesign.from_dict(data["design"])
    except FileNotFoundError:
        raise SeqampcError(f"design file {p} does not exist; run `seqampc design --system NAME` first") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise SeqampcError(f"design file {p} is corrupt or not a seqampc design ({exc}); delete it and rerun "
                           f"`seqampc design`") from None
    if system is not None:
        require_same("design", {"system": system.name, "system_hash": system.config_hash()}, design.identity(),
                     f"design file {p}", "recompute it for this config (`seqampc design`)")
    return design


@renamed_keywords(report="log")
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
        except SeqampcError:
            pass  # corrupt cache entry: recompute and overwrite
    design = compute_design(system, cfg, log=log)
    payload = {"format": "seqampc-design", "format_version": 1, "design": design.to_dict(),
               "provenance": provenance()}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(payload, indent=1, allow_nan=False))
    return design
