"""One notion of artefact identity: stable hashes, the cache root, "same config?" and "is this stage current?".

Every artefact of the pipeline (design, dataset, training run, evaluation) has an *identity*: a small JSON dict of
the settings that determine its content. Two artefacts with equal identities are interchangeable; a rerun
continues or skips an artefact only if its identity matches (:func:`require_same`, :func:`is_current`).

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

__all__ = ["CACHE_KINDS", "DATASET_FORMAT", "DATASET_IDENTITY_KEYS", "DATASET_OPTIONAL_IDENTITY_KEYS", "STAGES",
           "canonical", "cache_root", "dataset_manifest_hash", "design_artefact_hash", "design_config_hash",
           "design_content_hash", "design_identity", "differing_fields", "is_current", "require_same",
           "stable_hash"]

CACHE_KINDS = ("designs", "deploy", "expert", "expert_closed_loop")
"""Folders under the cache root: robust designs, compiled safety filters, compiled expert NLPs, expert
closed-loop rollouts of the evaluation."""

STAGES = ("design", "dataset", "run", "evaluation")
"""The stages :func:`is_current` knows (one artefact kind each)."""

DATASET_FORMAT = "seqampc-dataset"
"""The ``format`` attribute of a dataset's Zarr group (``seqampc.data.FORMAT``)."""
DATASET_IDENTITY_KEYS = ("format_version", "system_config", "system_hash", "design_hash", "expert", "seed", "split",
                         "chunk_size")
"""Attributes that define a dataset's content: a rerun must match all of them to continue it."""
DATASET_OPTIONAL_IDENTITY_KEYS = ("labels", "augment")
"""Identity attributes only some datasets have (``labels``: datasets of given states; ``augment``: tube-augmented
datasets); a dataset without one is compared as None, and its manifest (and so its hash) leaves the key out."""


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


def _same(a, b) -> bool:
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


def design_identity(design: dict) -> dict:
    """``{"system", "system_hash", "config_hash", "content_hash"}`` of a design artefact dict
    (``RobustDesign.to_dict()``, what the design file holds under ``"design"``): ``config_hash`` of its recorded
    design config (None without one), ``content_hash`` :func:`design_content_hash`."""
    cfg = design["config"].get("design") if isinstance(design.get("config"), dict) else None
    return {"system": design["system"], "system_hash": design["system_hash"],
            "config_hash": design_config_hash(cfg) if isinstance(cfg, dict) else None,
            "content_hash": design_content_hash(design)}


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
        elif not _same(v, w):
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


# --- "is this stage current?" ------------------------------------------------------------------------------------
def is_current(stage: str, path, identity: dict, *, samples: int | None = None) -> bool:
    """True iff ``path`` holds a finished ``stage`` artefact whose identity matches ``identity``: rerunning the
    stage would change nothing. Never raises for a missing, unreadable or foreign artefact (it is not current;
    the stage itself then reports what is wrong).

    Stages and identities:

    - ``"design"``: the artefact file; ``seqampc.design.identity(system, config)``.
    - ``"dataset"``: the dataset folder; ``seqampc.data.dataset_identity(...)``, with ``samples`` the size wanted.
    - ``"run"``: the run folder; ``seqampc.training.run_identity(...)`` (``run.json`` says ``done``).
    - ``"evaluation"``: the evaluation folder; ``seqampc.evaluation.evaluation_identity(config, run)``.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; one of {', '.join(STAGES)}")
    if (stage == "dataset") != (samples is not None):
        raise ValueError("is_current: samples= is given for the 'dataset' stage, and only there")
    path = Path(path)
    try:
        if stage == "design":
            return not differing_fields(identity, design_identity(json.loads(path.read_text())["design"]))
        if stage == "dataset":  # the Zarr group's attributes (zarr.json), as the dataset writer checks them
            attrs = json.loads((path / "zarr.json").read_text())["attributes"]
            want = {k: identity.get(k) for k in DATASET_IDENTITY_KEYS + DATASET_OPTIONAL_IDENTITY_KEYS}
            return (attrs.get("format") == DATASET_FORMAT and not differing_fields(want, attrs)
                    and bool(attrs.get("complete")) and int(attrs.get("n_samples", 0)) >= samples)
        if stage == "run":
            info = json.loads((path / "run.json").read_text())
            return info.get("status") == "done" and not differing_fields(identity, info.get("identity") or {})
        metrics = json.loads((path / "metrics.json").read_text())
        return _evaluation_current(metrics, identity)
    except (OSError, ValueError, KeyError, TypeError, AttributeError, SeqampcError):
        return False  # missing, unreadable or not of this kind: not current


EVAL_OMITTED_DEFAULTS = {"protocol": "paper", "first_candidate": "auto"}
"""Evaluation settings added after evaluations were first stored: ``evaluation_identity`` leaves them out at these
values (a paper-protocol evaluation keeps the identity it always had), and :func:`is_current` compares them with
these where the request or the stored metrics lack them."""


def _evaluation_current(metrics: dict, identity: dict) -> bool:
    """Requested settings equal the stored ones (fields the request leaves at None are resolved by evaluate() and
    not compared) and the evaluated run is the run as it is now: its ``run.json`` identity, or for metrics written
    before ``run_identity`` was recorded, its ``n_train`` and ``best_val_loss``."""
    # metrics written before the cost gate (the protocol, the first candidate) was recorded used the strict gate
    # (the paper protocol, its first candidate)
    old = {"gate": "strict", "gamma": 1.0, **EVAL_OMITTED_DEFAULTS, **metrics.get("eval_config", {})}
    if differing_fields({**EVAL_OMITTED_DEFAULTS, **identity["eval_config"]}, old):
        return False
    run = identity["run"]
    if run is None:
        return False
    if "run_identity" in metrics:
        return _same(metrics["run_identity"], run.get("identity"))
    tr = metrics.get("training", {})
    return tr.get("n_train") == run.get("n_train") and tr.get("best_val_loss") == run.get("best_val_loss")
