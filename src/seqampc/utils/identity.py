"""The primitives of artefact identity: stable hashes, JSON canonicalisation, "same config?" and the cache root.

What each artefact's identity *is* (its fields, its layout versions and migrations, "is it current?") is its record's
business: :mod:`seqampc.artefacts`. This module is what those records, and every stage, compare and hash with.

Hashes (all :func:`stable_hash`: SHA-256 of canonical JSON, sorted keys, truncated to a fixed number of hex
digits; the values name existing cache files and are stored in committed results, so they never change):

=============================  ======  ===========================================================================
function                       digits  what it hashes, where the value lives
=============================  ======  ===========================================================================
``System.config_hash()``       16      the system's :meth:`config_dict` (without sampling-only fields, e.g. the
                                       vehicles' ``obstacle_counts``); ``system_hash`` in every artefact
:func:`design_config_hash`     10      the :class:`DesignConfig` fields; names ``designs/<sys>-<syshash>-<h>.json``
:func:`design_content_hash`    16      ``RobustDesign.to_dict()`` without timings; ``design_hash`` of datasets and
                                       policies (two computations of one design agree)
:func:`design_artefact_hash`   10      the whole ``to_dict()`` (timings included); names compiled filter and
                                       expert libraries under ``deploy/`` and ``expert/``
:func:`dataset_manifest_hash`  16      a dataset's manifest (identity + size); ``train``/``val`` of a run identity
=============================  ======  ===========================================================================

The cache root is ``$SEQAMPC_CACHE`` (default ``~/.cache/seqampc``) with one folder per kind (:data:`CACHE_KINDS`).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["CACHE_KINDS", "canonical", "cache_root", "dataset_manifest_hash", "design_artefact_hash",
           "design_config_hash", "design_content_hash", "differing_fields", "require_same", "same_json",
           "stable_hash"]

CACHE_KINDS = ("designs", "deploy", "expert", "expert_closed_loop")
"""Folders under the cache root: robust designs, compiled safety filters, compiled expert NLPs, expert
closed-loop rollouts of the evaluation."""

def _default(o):
    """JSON for NumPy values (arrays as lists, scalars as Python numbers) and paths; anything else is refused."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def stable_hash(obj, length: int = 16, *, default=_default) -> str:
    """The first ``length`` hex digits of SHA-256 of ``json.dumps(obj, sort_keys=True)``.

    Independent of dict order, the process and the platform (Python's ``hash`` is salted per process).
    ``default`` converts values JSON does not know (NumPy by default; ``str`` where an existing hash used it).
    """
    if not (isinstance(length, int) and 1 <= length <= 64):
        raise ValueError(f"hash length must be 1..64 hex digits; got {length!r}")
    blob = json.dumps(obj, sort_keys=True, default=default)
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


def canonical(obj):
    """``obj`` as plain JSON values (tuples -> lists, NumPy -> Python), the form identities are stored in."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def same_json(a, b) -> bool:
    """Equal as canonical JSON text: ``1`` and ``1.0``, ``True`` and ``1`` differ (as their hashes do)."""
    return json.dumps(canonical(a), sort_keys=True) == json.dumps(canonical(b), sort_keys=True)


# --- the hashes, one name per meaning ----------------------------------------------------------------------------
def design_config_hash(config) -> str:
    """10 hex digits of a :class:`~seqampc.design.DesignConfig` (or its ``asdict`` dict): names design files."""
    import dataclasses

    d = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    return stable_hash(d, 10)


def design_content_hash(design: dict) -> str:
    """16 hex digits of ``RobustDesign.to_dict()`` without ``timings``: the ``design_hash`` of datasets/policies."""
    return stable_hash({k: v for k, v in design.items() if k != "timings"}, 16)


def design_artefact_hash(design) -> str:
    """10 hex digits of the whole ``RobustDesign.to_dict()`` (timings included): names compiled libraries."""
    d = design if isinstance(design, dict) else design.to_dict()
    return stable_hash(d, 10, default=str)


def dataset_manifest_hash(manifest: dict) -> str:
    """16 hex digits of a dataset manifest (``Dataset.manifest()`` without ``hash`` and ``path``)."""
    return stable_hash(manifest, 16, default=str)


# --- the cache ---------------------------------------------------------------------------------------------------
def cache_root(kind: str | None = None) -> Path:
    """``$SEQAMPC_CACHE/<kind>`` (default root ``~/.cache/seqampc``); the root itself with ``kind=None``."""
    root = Path(os.environ.get("SEQAMPC_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "seqampc"))
    if kind is None:
        return root
    if kind not in CACHE_KINDS:
        raise ValueError(f"unknown cache kind {kind!r}; one of {', '.join(CACHE_KINDS)}")
    return root / kind


# --- "same config?" ----------------------------------------------------------------------------------------------
def differing_fields(expected: dict, found: dict, optional: tuple[str, ...] = ()) -> list[str]:
    """Keys of ``expected`` whose value differs in ``found`` (compared as canonical JSON text), in order; a key
    in ``optional`` that ``found`` lacks (an artefact written before it was recorded) counts as equal. Keys only
    ``found`` has are not compared (an artefact records more than its identity). Nested dicts are compared on
    the keys of both and reported as ``outer.inner``."""
    diff = []
    for k, v in expected.items():
        if k not in found and k in optional:
            continue
        w = found.get(k)
        if isinstance(v, dict) and isinstance(w, dict):
            extra = {f: None for f in w if f not in v}  # a field only the artefact has differs too
            diff += [f"{k}.{f}" for f in differing_fields({**v, **extra}, w)]
        elif not same_json(v, w):
            diff.append(k)
    return diff


def require_same(kind: str, expected: dict, found: dict, where: str, fix: str | None = None,
                 optional: tuple[str, ...] = ()) -> None:
    """Raise one :class:`SeqampcError` line unless ``found`` (what ``where`` holds) matches ``expected``.

    A differing ``system_hash`` is named as "for another system config (found != expected: different f, g)"
    (with the system names where the dicts have ``system``, and the differing config fields where both have
    ``system_config``); other differences as "with other settings (different a, b.c)".
    ``fix`` says what to do (default: choose another --out or delete ``where``).
    """
    diff = differing_fields(expected, found, optional)
    if not diff:
        return
    fix = fix or f"choose another --out or delete {where}"
    if "system_hash" in diff:
        def name(d):
            sys_name = d.get("system") or (d.get("system_config") or {}).get("system")
            return f"{sys_name} {d.get('system_hash')}" if sys_name else str(d.get("system_hash"))

        fields = [d.split(".", 1)[1] for d in diff if d.startswith("system_config.")]  # where both have it
        if "system" in fields:  # another system altogether: its name says it, not a list of all its fields
            fields = []
        more = f" and {len(fields) - 6} more" if len(fields) > 6 else ""
        which = f": different {', '.join(fields[:6])}{more}" if fields else ""
        raise SeqampcError(f"{where} is a {kind} for another system config ({name(found)} != {name(expected)}"
                           f"{which}); {fix}")
    raise SeqampcError(f"{where} is a {kind} with other settings (different {', '.join(diff)}); {fix}")
