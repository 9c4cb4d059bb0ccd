"""The dataset's record: the attributes of its Zarr group (``DIR/zarr.json``), read as JSON (no Zarr, no lock).

Layout: ``format`` = :data:`FORMAT`, ``format_version`` = :data:`SCHEMA` (part of the identity: a dataset of
another format version is another dataset), the identity fields :data:`IDENTITY_KEYS` (+ :data:`OPTIONAL_KEYS`
where they apply) and the writer's bookkeeping (``n_samples``, ``counts``, ``complete``, ...;
:mod:`seqampc.data.storage`). Older layouts of version 1, read as they were written (nothing is rewritten):

* no ``complete`` (written before it was recorded): :attr:`DatasetArtefact.complete` is None. It is not
  current (``generate`` then checks it and records it complete), but training accepts it
  (``require_complete``);
* no ``chunks_stored`` (written before every chunk was stored): chunks of the all-zero arrays may be absent
  (:attr:`DatasetArtefact.chunks_stored` False; ``Dataset.check_integrity``);
* no ``labels`` / ``augment`` (datasets of sampled starts): compared as None.

Identity: :func:`dataset_identity` (generated), :func:`labelled_identity` (states labelled by ``seqampc
aggregate``), :func:`augmented_identity` (``seqampc augment``). Finished: complete with at least the samples asked
for. The manifest (:func:`manifest`) is what runs and evaluations record about a dataset, hashed.
"""

from __future__ import annotations

from pathlib import Path

from seqampc.artefacts.base import Artefact
from seqampc.errors import SeqampcError
from seqampc.utils.identity import dataset_manifest_hash, design_content_hash

__all__ = ["DEFAULT_CHUNK_SIZE", "FORMAT", "IDENTITY_KEYS", "MANIFEST_KEYS", "OPTIONAL_KEYS", "SCHEMA",
           "DatasetArtefact", "augmented_identity", "dataset_identity", "labelled_identity", "manifest"]

FORMAT = "seqampc-dataset"
"""The ``format`` attribute of a dataset's Zarr group."""
SCHEMA = 1
"""The ``format_version`` this code writes (and the highest it reads)."""
IDENTITY_KEYS = ("format_version", "system_config", "system_hash", "design_hash", "expert", "seed", "split",
                 "chunk_size")
"""Attributes that define a dataset's content: a rerun must match all of them to continue it."""
OPTIONAL_KEYS = ("labels", "augment")
"""Identity attributes only some datasets have (``labels``: datasets of given states; ``augment``: tube-augmented
datasets); a dataset without one is compared as None, and its manifest (and so its hash) leaves the key out."""
MANIFEST_KEYS = ("system", "system_hash", "design_hash", "expert", "seed", "split", "chunk_size", "format_version")
"""Attributes a dataset's manifest (:func:`manifest`) copies, with ``n_samples``, into its hash."""
DEFAULT_CHUNK_SIZE = 32
"""Attempts per chunk (part of the dataset's identity: changing it changes which samples are drawn)."""


def dataset_identity(system, design, expert_config=None, *, seed: int = 0, split: str = "train",
                     chunk_size: int = DEFAULT_CHUNK_SIZE) -> dict:
    """The fields that define the content of the dataset ``seqampc generate`` writes for these arguments (stored in
    its attrs; :data:`IDENTITY_KEYS`): two datasets with the same identity hold the same samples in the same order,
    so one can extend the other. ``design`` is a ``RobustDesign``; ``expert_config`` an ``ExpertConfig`` (None:
    the default)."""
    from seqampc.data.sampling import check_seed, check_split
    from seqampc.expert import ExpertConfig

    check_split(split)
    return {"format_version": SCHEMA, "system_config": system.config_dict(),
            "system_hash": system.config_hash(), "design_hash": design_content_hash(design.to_dict()),
            "expert": (expert_config or ExpertConfig()).identity(), "seed": check_seed(seed),
            "split": split, "chunk_size": chunk_size}


def labelled_identity(identity: dict, states_hash: str, n_states: int, round: int) -> dict:  # noqa: A002
    """The identity of the dataset of ``n_states`` given states (hash ``states_hash``) labelled in DAgger round
    ``round`` by the expert of the generated-dataset ``identity`` (split "train"): ``identity`` + ``labels``."""
    return {**identity, "labels": {"states_hash": states_hash, "n_states": int(n_states), "round": int(round)}}


def augmented_identity(source, cfg) -> dict:
    """The identity of the tube-augmented dataset of the opened dataset ``source`` under the ``AugmentConfig``
    ``cfg``: the source's (system, design, split), the expert the kept samples satisfy (``check == "design"``: the
    source expert without its problem fields, ``ProblemConfig.PROBLEM_FIELDS``), the augmentation's seed and
    ``chunk_rows``, and ``augment``."""
    a = source.attrs
    identity = {k: a.get(k) for k in IDENTITY_KEYS}
    expert = dict(a["expert"])
    if cfg.check == "design":  # the samples keep the design's problem: none of the expert's problem fields
        from seqampc.design.tube import ProblemConfig

        expert = {k: v for k, v in expert.items() if k not in ProblemConfig.PROBLEM_FIELDS}
    identity.update(expert=expert, seed=int(cfg.seed), chunk_size=int(cfg.chunk_rows))
    identity["augment"] = {"source": source.manifest()["hash"], "copies": int(cfg.copies),
                           "tube_scale": float(cfg.tube_scale), "stages": cfg.stages, "check": cfg.check,
                           "source_expert": a["expert"]}
    return identity


def manifest(attrs: dict, n_samples: int) -> dict:
    """What a training run and an evaluation record about the dataset of ``attrs`` holding ``n_samples`` rows:
    :data:`MANIFEST_KEYS`, the optional identity keys it has, ``n_samples`` and their ``hash``
    (:func:`~seqampc.utils.identity.dataset_manifest_hash`; it enters the run identity)."""
    m = {k: attrs.get(k) for k in MANIFEST_KEYS}
    m.update({k: attrs[k] for k in OPTIONAL_KEYS if k in attrs})  # labelled states: which, which round
    m["n_samples"] = int(n_samples)
    m["hash"] = dataset_manifest_hash(m)
    return m


class DatasetArtefact(Artefact):
    """A dataset folder, as its group attributes describe it."""

    kind, label, format, schema = "dataset", "dataset", FORMAT, SCHEMA
    needs = ("samples",)
    fix = "delete {path} and rerun the `seqampc generate` command that created it"

    @classmethod
    def meta_file(cls, path: Path) -> Path:
        return Path(path) / "zarr.json"

    @classmethod
    def _read(cls, path: Path) -> dict:
        attrs = super()._read(path).get("attributes")
        if not isinstance(attrs, dict):
            raise SeqampcError(f"{cls.meta_file(path)} holds no group attributes; {cls.fix.format(path=path)}")
        if attrs.get("format") != FORMAT:  # a Zarr group of something else (the format tag is not optional here)
            raise SeqampcError(f"{path} is a Zarr group but not a seqampc dataset (format {attrs.get('format')!r})")
        return attrs

    @classmethod
    def version_of(cls, raw: dict) -> int:
        v = raw.get("format_version")
        return v if isinstance(v, int) and not isinstance(v, bool) else -1

    @property
    def attrs(self) -> dict:
        """The group attributes."""
        return self.raw

    @property
    def identity(self) -> dict:
        """:data:`IDENTITY_KEYS` and the optional keys the dataset has (what :func:`dataset_identity` returned for
        the arguments that generated it)."""
        out = {k: self.raw.get(k) for k in IDENTITY_KEYS}
        out.update({k: self.raw[k] for k in OPTIONAL_KEYS if k in self.raw})
        return out

    def wanted(self, identity: dict) -> dict:
        """:data:`IDENTITY_KEYS` and :data:`OPTIONAL_KEYS` of ``identity`` (an absent optional key: None)."""
        return {k: identity.get(k) for k in IDENTITY_KEYS + OPTIONAL_KEYS}

    @property
    def n_samples(self) -> int:
        """Committed samples."""
        return int(self.raw.get("n_samples", 0))

    @property
    def complete(self) -> bool | None:
        """Whether its writer finished it (None: written before this was recorded)."""
        c = self.raw.get("complete")
        return None if c is None else bool(c)

    @property
    def chunks_stored(self) -> bool:
        """Whether every chunk is stored, all-zero ones included (False: written before that was done)."""
        return self.raw.get("chunks_stored") == "all"

    def finished(self, samples: int = 0) -> bool:
        """Complete, with at least ``samples`` samples (``generate`` with as many would have nothing to add)."""
        return bool(self.complete) and self.n_samples >= samples
