"""The DAgger rounds' record: ``DIR/aggregate.json`` (beside ``round_<k>/``; :mod:`seqampc.aggregation.loop`).

Layout (``schema`` :data:`SCHEMA`; files without it are schema 1): ``{"format": "seqampc-aggregate", "schema",
"identity", "provenance"}``. Identity (:func:`aggregation_identity`): ``config`` (``AggregateConfig.identity()``:
without ``rounds``/``workers``/``progress``), ``run`` (the source run's :func:`~seqampc.artefacts.run.source_identity`),
``data`` and ``val`` (manifest hashes). Finished for ``rounds = K``: rounds ``1 .. K`` have their ``metrics.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

from seqampc.artefacts.base import Artefact

__all__ = ["FORMAT", "SCHEMA", "AggregationArtefact", "aggregation_identity", "payload"]

FORMAT = "seqampc-aggregate"
SCHEMA = 1


def aggregation_identity(cfg, run, data, val) -> dict:
    """The identity of the DAgger folder of the ``AggregateConfig`` ``cfg`` from the finished run ``run`` on the
    training data ``data`` (several datasets read as one) and the validation data ``val``: opened datasets, or
    their paths (opened here: :func:`seqampc.data.open_union`)."""
    from seqampc.artefacts.run import source_identity
    from seqampc.data.union import open_union

    data = data if hasattr(data, "manifest") else open_union(data, "--data")
    val = val if hasattr(val, "manifest") else open_union(val, "--val")
    return json.loads(json.dumps({"config": cfg.identity(), "run": source_identity(run),
                                  "data": data.manifest()["hash"], "val": val.manifest()["hash"]}))


def payload(identity: dict, provenance: dict) -> dict:
    """What ``aggregate.json`` holds."""
    return {"format": FORMAT, "schema": SCHEMA, "identity": identity, "provenance": provenance}


class AggregationArtefact(Artefact):
    """A DAgger rounds folder, as its ``aggregate.json`` describes it."""

    kind, label, format, schema = "aggregation", "DAgger folder", FORMAT, SCHEMA
    needs = ("rounds",)
    fix = "delete {path} to start over"

    @classmethod
    def meta_file(cls, path: Path) -> Path:
        return Path(path) / "aggregate.json"

    @property
    def identity(self) -> dict:
        return self.raw.get("identity") or {}

    def finished(self, rounds: int = 1) -> bool:
        """Rounds ``1 .. rounds`` have their ``metrics.json``."""
        return all((self.path / f"round_{k}" / "metrics.json").is_file() for k in range(1, rounds + 1))
