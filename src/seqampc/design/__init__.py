"""Offline robust design: ``K_delta``, ``rho``, tightening, ``P``, ``K_f``, ``alpha`` from LMIs, verified.

>>> from seqampc import systems, design
>>> d = design.get(systems.make("quadcopter"))      # computed once, then loaded from the cache
>>> d.K_delta.shape, d.rho < 1
((3, 10), True)

The artefact is a JSON file named ``<system>-<system hash>-<design hash>.json`` in the cache directory
(``$SEQAMPC_CACHE`` or ``~/.cache/seqampc``), holding every matrix, the verification margins, the full system
and design config, timings and package versions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

from seqampc.design.robust import DesignConfig, RobustDesign, compute_design
from seqampc.errors import SeqampcError
from seqampc.systems.base import System
from seqampc.utils.io import atomic_write_text
from seqampc.utils.provenance import provenance

__all__ = ["DesignConfig", "RobustDesign", "artefact_path", "cache_dir", "compute_design", "get", "load"]


def cache_dir() -> Path:
    """Directory of cached design artefacts: ``$SEQAMPC_CACHE/designs`` or ``~/.cache/seqampc/designs``."""
    root = os.environ.get("SEQAMPC_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "seqampc")
    return Path(root) / "designs"


def _design_hash(config: DesignConfig) -> str:
    blob = json.dumps(dataclasses.asdict(config), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


def artefact_path(system: System, config: DesignConfig | None = None, directory: Path | None = None) -> Path:
    cfg = config or DesignConfig()
    d = Path(directory) if directory is not None else cache_dir()
    return d / f"{system.name}-{system.config_hash()}-{_design_hash(cfg)}.json"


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
    if system is not None and design.system_hash != system.config_hash():
        raise SeqampcError(f"design file {p} was computed for another {design.system} config "
                           f"({design.system_hash} != {system.config_hash()}); recompute it for this config")
    return design


def get(system: System, config: DesignConfig | None = None, *, directory: Path | None = None, recompute: bool = False,
        progress=None) -> RobustDesign:
    """The verified design of ``system``: loaded from the cache, or computed, verified and cached."""
    cfg = config or DesignConfig()
    path = artefact_path(system, cfg, directory)
    if path.exists() and not recompute:
        try:
            return load(path, system)
        except SeqampcError:
            pass  # corrupt cache entry: recompute and overwrite
    design = compute_design(system, cfg, progress=progress)
    payload = {"format": "seqampc-design", "format_version": 1, "design": design.to_dict(),
               "provenance": provenance()}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(payload, indent=1, allow_nan=False))
    return design
