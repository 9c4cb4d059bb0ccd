"""Typed artefact records: every stage's artefact owns its identity, its ``open`` and its ``is_current``.

* ``design`` -- :class:`DesignArtefact`: the design JSON (schema 2); identity :func:`seqampc.design.identity`.
* ``dataset`` -- :class:`DatasetArtefact`: ``DIR/zarr.json`` (schema 1, the ``format_version``); identity
  :func:`seqampc.data.dataset_identity`.
* ``run`` -- :class:`RunArtefact`: ``RUN/run.json`` (schema 2); identity :func:`seqampc.training.run_identity`.
* ``evaluation`` -- :class:`EvaluationArtefact`: ``EVAL/metrics.json`` (schema 1); identity
  :func:`seqampc.evaluation.evaluation_identity`.
* ``aggregation`` -- :class:`AggregationArtefact`: ``DIR/aggregate.json`` (schema 1); identity
  :func:`seqampc.artefacts.aggregation.aggregation_identity`.

Each record module (``artefacts/<kind>.py``) holds, in one place, the layout its producer writes (schema version),
the migrations of older layouts (applied on reading; files are never rewritten), the function that computes the
identity a stage would give its artefact, and what "finished" means. :func:`is_current` is the one currency test:
``seqampc study``, ``studies/ablation.py`` and ``seqampc aggregate`` skip a stage exactly when it says so.

Records read only their metadata file: no lock, no Zarr, no stage is imported, so a folder another process is
writing can be asked about at any time. The primitives (stable hashes, the same-config check) are
:mod:`seqampc.utils.identity`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from seqampc.artefacts.aggregation import AggregationArtefact
from seqampc.artefacts.base import Artefact
from seqampc.artefacts.dataset import DatasetArtefact
from seqampc.artefacts.design import DesignArtefact
from seqampc.artefacts.evaluation import EvaluationArtefact
from seqampc.artefacts.run import RunArtefact

__all__ = ["KINDS", "STAGES", "AggregationArtefact", "Artefact", "DatasetArtefact", "DesignArtefact",
           "EvaluationArtefact", "RunArtefact", "is_current", "open_artefact"]

KINDS: dict[str, type[Artefact]] = {c.kind: c for c in (DesignArtefact, DatasetArtefact, RunArtefact,
                                                          EvaluationArtefact, AggregationArtefact)}
"""``kind -> record class``."""
STAGES = tuple(KINDS)
"""The kinds :func:`is_current` knows."""


def _record(kind: str) -> type[Artefact]:
    if kind not in KINDS:
        raise ValueError(f"unknown stage {kind!r}; one of {', '.join(STAGES)}")
    return KINDS[kind]


def open_artefact(kind: str, path: str | Path) -> Artefact:
    """The record of the ``kind`` artefact at ``path`` (one :class:`~seqampc.errors.SeqampcError` line for a
    missing, unreadable or foreign one)."""
    return _record(kind).open(path)


def is_current(kind: str, path: str | Path, identity: dict | Callable[[], dict], **need) -> bool:
    """True iff ``path`` holds a finished ``kind`` artefact of ``identity``: rerunning its stage would change
    nothing (:meth:`Artefact.is_current`). ``identity`` may be a function computing it (called only for a finished
    artefact; if it fails, e.g. because the stage's inputs are missing, the artefact is not current). ``need``:
    ``samples=n`` for a dataset (at least ``n`` samples), ``rounds=K`` for an aggregation (rounds ``1 .. K``).
    Never raises for a missing, unreadable, foreign or damaged artefact: it is not current, and the stage itself
    says what is wrong.

    ``path`` is the design file, or the folder of a dataset, run, evaluation or DAgger rounds; ``identity`` what
    ``seqampc.design.identity(system, config)``, ``seqampc.data.dataset_identity(...)``,
    ``seqampc.training.run_identity(cfg, train, val)``, ``seqampc.evaluation.evaluation_identity(cfg, run)`` or
    ``seqampc.artefacts.aggregation.aggregation_identity(cfg, run, data, val)`` return.
    """
    return _record(kind).is_current(path, identity, **need)
