"""The robust design's record: ``$SEQAMPC_CACHE/designs/<system>-<system hash>-<design config hash>.json``.

Layout (``format_version`` :data:`SCHEMA`): ``{"format": "seqampc-design", "format_version", "design":
RobustDesign.to_dict(), "content_hash", "provenance"}``. Version 1 (no ``content_hash``; designs before the LMI
back-off) cannot be migrated: such a file is stale, and ``seqampc.design.get`` recomputes it.

Identity: ``{"system", "system_hash", "config_hash"}`` (:func:`identity_for`); the file records these and its
``content_hash`` (:func:`design_identity`), the ``design_hash`` every dataset and policy of the design stores.
Finished: the file is of the current layout and its design matches the checksum it stores (an edited or damaged
file is not current: ``design.get`` would recompute it).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from seqampc.artefacts.base import Artefact
from seqampc.utils.identity import design_config_hash, design_content_hash

__all__ = ["FORMAT", "SCHEMA", "DesignArtefact", "design_identity", "file_name", "identity_for", "payload"]

FORMAT = "seqampc-design"
SCHEMA = 2
"""The design file's ``format_version``: 2 adds the ``content_hash`` checked on load (and the designs of the LMI
back-off)."""


def identity_for(system, config) -> dict:
    """The identity of the design of ``system`` under ``config`` (a ``DesignConfig`` or its ``asdict`` dict):
    ``{"system", "system_hash", "config_hash"}``."""
    cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    return {"system": system.name, "system_hash": system.config_hash(), "config_hash": design_config_hash(cfg)}


def file_name(identity: dict) -> str:
    """``<system>-<system hash>-<design config hash>.json`` of an :func:`identity_for` dict."""
    return f"{identity['system']}-{identity['system_hash']}-{identity['config_hash']}.json"


def design_identity(design: dict) -> dict:
    """``{"system", "system_hash", "config_hash", "content_hash"}`` of a design dict (``RobustDesign.to_dict()``,
    what the design file holds under ``"design"``): ``config_hash`` of its recorded design config (None without
    one), ``content_hash`` :func:`~seqampc.utils.identity.design_content_hash`."""
    cfg = design["config"].get("design") if isinstance(design.get("config"), dict) else None
    return {"system": design["system"], "system_hash": design["system_hash"],
            "config_hash": design_config_hash(cfg) if isinstance(cfg, dict) else None,
            "content_hash": design_content_hash(design)}


def payload(design: dict, provenance: dict) -> dict:
    """What the design file holds for the design dict ``design`` (``RobustDesign.to_dict()``)."""
    return {"format": FORMAT, "format_version": SCHEMA, "design": design,
            "content_hash": design_content_hash(design), "provenance": provenance}


class DesignArtefact(Artefact):
    """A design file (``path`` is the file itself)."""

    kind, label, format, schema = "design", "design", FORMAT, SCHEMA
    fix = "delete {path} and rerun `seqampc design`"

    @classmethod
    def meta_file(cls, path: Path) -> Path:
        return Path(path)

    @classmethod
    def version_of(cls, raw: dict) -> int:
        v = raw.get("format_version")
        return v if isinstance(v, int) and not isinstance(v, bool) else -1

    @property
    def version(self) -> int:
        """The file's ``format_version`` (1: stale, recomputed by ``design.get``)."""
        return self.version_of(self.raw)

    @property
    def identity(self) -> dict:
        return design_identity(self.raw["design"])

    @property
    def checksum(self) -> tuple[str, str | None]:
        """``(content hash of the stored design, the checksum the file stores)``: equal unless it was edited."""
        return design_content_hash(self.raw["design"]), self.raw.get("content_hash")

    def finished(self) -> bool:
        actual, stored = self.checksum
        return self.version == SCHEMA and actual == stored
