"""The training run's record: ``RUN/run.json`` (beside ``policy.safetensors``, ``policy.json``, ``last.pt``,
``curves.*``; :mod:`seqampc.training.loop`).

Layout (``schema`` :data:`SCHEMA`): ``format`` = :data:`FORMAT`, ``system``, ``identity`` (:func:`run_identity`),
``train_config``, ``datasets`` (manifests), ``content`` (:func:`content_identity`), sizes, device, provenance,
``status`` (``running`` / ``done``) and, once done, ``stopped``, ``best_epoch``, ``best_val_loss``, ``epochs_run``,
``wall_time``. Older layouts, migrated on reading:

* 1 (no ``schema``, no ``content``: the committed ``results/`` runs): ``content`` None (not recorded);
* a ``run.json`` without ``system`` (the first runs): the system is not compared;
* an identity whose ``config`` lacks a :class:`~seqampc.training.TrainConfig` field (a run trained before the
  field existed trained with its default): compared as equal where the requested value is that default
  (:meth:`RunArtefact.wanted`).

Finished: ``status`` is ``done``. Other artefacts name a finished run by :func:`source_identity` (a warm start, the
DAgger rounds).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from seqampc.artefacts.base import Artefact
from seqampc.errors import SeqampcError
from seqampc.policies.kinds import RNN
from seqampc.utils.identity import require_same

__all__ = ["FORMAT", "RUN_FILE", "SCHEMA", "RunArtefact", "content_identity", "describe", "open_for_training",
           "run_identity", "source_dir", "source_identity", "stored_train_config", "train_defaults"]

FORMAT = "seqampc-run"
SCHEMA = 2
"""The layout of ``run.json`` this code writes: 2 records ``content`` and ``schema``."""
RUN_FILE = "run.json"
TRAIN_CONFIG = "seqampc.training.loop:TrainConfig"
"""Where :class:`~seqampc.training.TrainConfig` is declared (its defaults are read from the source: this module
imports no training code)."""


def train_defaults() -> dict:
    """``{field: default}`` of the :class:`~seqampc.training.TrainConfig` fields with a literal default."""
    from seqampc.utils.cli_fields import _NO_DEFAULT, config_fields

    return {k: f.default for k, f in config_fields(TRAIN_CONFIG).items() if f.default is not _NO_DEFAULT}


def describe(cfg, data_dir, val_dir):
    """``(train dataset, val dataset, manifests, identity)`` of a run of the ``TrainConfig`` ``cfg`` on these
    datasets (each a path or a sequence of paths read as one; opened and every chunk decoded:
    :func:`seqampc.training.sources.open_split`). The identity: ``config`` (``cfg.identity()``), ``system_hash``,
    the ``train`` and ``val`` manifest hashes and, for several datasets, every part's (``train_parts``,
    ``val_parts``)."""
    from seqampc.data.storage import check_compatible
    from seqampc.training.sources import open_split

    tr_ds, va_ds = open_split(data_dir, "data"), open_split(val_dir, "val")
    check_compatible(tr_ds, va_ds)
    system, design = tr_ds.system, tr_ds.design
    require_same("robust design", {"system": system.name, "system_hash": system.config_hash()}, design.identity(),
                 f"the design of {tr_ds.path}", "regenerate the dataset")
    manifests = {"train": tr_ds.manifest(), "val": va_ds.manifest()}
    identity = {"config": cfg.identity(), "system_hash": system.config_hash(),
                "train": manifests["train"]["hash"], "val": manifests["val"]["hash"]}
    for split in ("train", "val"):  # several datasets: every part's hash too (one dataset: no such key)
        if "parts" in manifests[split]:
            identity[f"{split}_parts"] = [m["hash"] for m in manifests[split]["parts"]]
    return tr_ds, va_ds, manifests, json.loads(json.dumps(identity))


def run_identity(cfg, data_dir, val_dir) -> dict:
    """What a run of ``cfg`` on these datasets records as ``run.json["identity"]`` (a resumable run must match)."""
    return describe(cfg, data_dir, val_dir)[3]


def content_identity(tr_ds, va_ds) -> dict:
    """What ``run.json["content"]`` records (provenance, not part of the run identity, so the identities of
    existing runs stay valid): ``design_hash`` (the content hash of the robust design the data was generated with)
    and per split the :meth:`~seqampc.data.Dataset.content_record` entries (path, manifest hash, content hash of
    the arrays, size) of its datasets."""
    from seqampc.utils.identity import design_content_hash

    return {"design_hash": design_content_hash(tr_ds.design.to_dict()), "train": tr_ds.content_record(),
            "val": va_ds.content_record()}


def source_dir(init_from, option: str = "--init-from") -> Path:
    """The run folder ``init_from`` names (the folder itself, or the folder of its ``policy.safetensors`` /
    ``policy.json``); refuses a path that holds no finished run with a one-line error naming ``option`` (the
    command-line option the path came from)."""
    from seqampc.policies.checkpoint import META, WEIGHTS

    p = Path(init_from)
    if p.is_file() and p.name in (WEIGHTS, META):
        p = p.parent
    if not p.is_dir():
        raise SeqampcError(f"{option} {init_from} does not exist; pass the --out folder of a finished "
                           f"`seqampc train` run")
    if not (p / META).is_file() or not (p / WEIGHTS).is_file():
        raise SeqampcError(f"{option} {init_from} holds no trained policy ({META} and {WEIGHTS}); pass the --out "
                           f"folder of a finished `seqampc train` run")
    return p


def source_meta(p: Path) -> dict:
    """The ``policy.json`` of the finished run ``p`` (errors say ``--init-from``)."""
    from seqampc.policies.checkpoint import read_meta

    try:
        return read_meta(p)
    except SeqampcError as exc:
        raise SeqampcError(f"--init-from: {exc}") from None


def source_identity(init_from) -> dict:
    """What a warm-started run (and a DAgger folder) records about its source run: ``{"run_identity_hash",
    "weights_hash"}`` (16 hex digits each: :func:`seqampc.utils.identity.stable_hash` of the source's run identity,
    SHA-256 of its weights file)."""
    from seqampc.policies.checkpoint import WEIGHTS
    from seqampc.utils.identity import stable_hash

    p = source_dir(init_from)
    meta = source_meta(p)
    h = hashlib.sha256((p / WEIGHTS).read_bytes()).hexdigest()[:16]
    return {"run_identity_hash": stable_hash(meta.get("run_identity"), 16), "weights_hash": h}


def stored_train_config(meta: dict) -> dict:
    """The ``TrainConfig`` fields a run's ``policy.json`` recorded (``train_config``), as this version reads them:
    an RNN run from before ``RNNConfig.topology`` trained the stacked network (its run identity: unchanged)."""
    from seqampc.policies.rnn import LEGACY_TOPOLOGY

    tc = dict(meta.get("train_config") or {})
    if meta.get("kind") == RNN and "topology" not in meta.get("policy_config", {}):
        tc["policy_config"] = {**(tc.get("policy_config") or {}), "topology": LEGACY_TOPOLOGY}
    return tc


class RunArtefact(Artefact):
    """A training run folder, as its ``run.json`` describes it."""

    kind, label, format, schema = "run", "training run", FORMAT, SCHEMA
    optional = ("system",)
    fix = "delete {path} to train it afresh (or restore its run.json)"

    @classmethod
    def meta_file(cls, path: Path) -> Path:
        return Path(path) / RUN_FILE

    @classmethod
    def version_of(cls, raw: dict) -> int:
        if "schema" in raw:
            return super().version_of(raw)
        return 2 if "content" in raw else 1

    @classmethod
    def migrate(cls, raw: dict, version: int) -> dict:
        if version < 2:
            raw.setdefault("content", None)
        return raw

    @property
    def identity(self) -> dict:
        """``run.json["identity"]``, with the run's ``system`` where it records one."""
        return {k: self.raw[k] for k in ("system",) if k in self.raw} | (self.raw.get("identity") or {})

    @property
    def status(self) -> str | None:
        """``running`` or ``done``."""
        return self.raw.get("status")

    @property
    def content(self) -> dict | None:
        """What the run was trained on (:func:`content_identity`; None for runs from before it was recorded)."""
        return self.raw.get("content")

    def wanted(self, identity: dict) -> dict:
        have = (self.raw.get("identity") or {}).get("config")
        if not isinstance(have, dict) or not isinstance(identity.get("config"), dict):
            return identity
        defaults = train_defaults()
        missing = object()
        cfg = {k: v for k, v in identity["config"].items() if k in have or defaults.get(k, missing) != v}
        return {**identity, "config": cfg}

    def finished(self) -> bool:
        return self.status == "done"


def open_for_training(out, system, identity: dict, content: dict | None = None):
    """The run folder ``out`` and its resume state (None for a new run); refuses a folder of another run or of
    something else, and a run that recorded other data content than ``content`` (:func:`content_identity`: the
    same settings, regenerated by other code), which resuming would mix in and misrecord."""
    from seqampc.policies.checkpoint import load_torch_state

    run = Path(out)
    state = None
    if (run / RUN_FILE).exists():
        rec = RunArtefact.open(run)
        rec.require({"system": system.name, **identity}, f"--out {run}", f"choose another --out or delete {run}")
        was = rec.content
        if content is not None and isinstance(was, dict):
            hashes = {split: [r.get("content_hash") for r in (was.get(split) or [])] for split in ("train", "val")}
            now = {split: [r["content_hash"] for r in content[split]] for split in ("train", "val")}
            diff = [split for split in ("train", "val") if hashes[split] != now[split]]
            if diff:
                raise SeqampcError(f"--out {run} was trained on other {' and '.join(diff)} data than given now (same "
                                   f"settings, other content: {hashes[diff[0]]} != {now[diff[0]]}, e.g. regenerated "
                                   f"by other code); choose another --out or delete {run}")
        if (run / "last.pt").exists():
            state = load_torch_state(run / "last.pt")
    elif run.exists() and (not run.is_dir() or any(run.iterdir())):
        raise SeqampcError(f"--out {run} exists and is not a training run; choose another --out or delete it")
    run.mkdir(parents=True, exist_ok=True)
    return run, state
