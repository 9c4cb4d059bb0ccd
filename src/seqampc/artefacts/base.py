"""What every artefact record has in common, and the one currency test (:meth:`Artefact.is_current`).

A record is read from its artefact's own metadata file only (the design JSON, the dataset's ``zarr.json``,
``run.json``, ``metrics.json``, ``aggregate.json``): opening one never imports a stage, takes no lock and reads no
data, so a folder another process is writing can be asked about at any time.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

from seqampc.errors import SeqampcError
from seqampc.utils.identity import differing_fields, require_same
from seqampc.utils.io import read_json

__all__ = ["Artefact", "NOT_CURRENT"]

NOT_CURRENT = (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError, SeqampcError)
"""What the currency test treats as "not current" instead of raising: a missing, unreadable, foreign or damaged
artefact, or an identity that cannot be computed (e.g. its datasets are missing); the stage itself then says in one
line what is wrong."""


class Artefact:
    """One artefact on disk, as its metadata file describes it (subclasses: one per kind).

    ``raw`` is the stored dict migrated to the current layout (:meth:`migrate`; the file itself is never rewritten);
    :attr:`identity` the identity it records; :meth:`finished` whether its producer completed it. Subclasses set
    the class attributes below and override :meth:`_read`, :attr:`identity` and, where they need more than "same
    identity fields", :meth:`differs` and :meth:`finished`.
    """

    kind: ClassVar[str] = ""
    """The stage name (``design``, ``dataset``, ``run``, ``evaluation``, ``aggregation``)."""
    label: ClassVar[str] = ""
    """What the one-line errors call it ("training run", "DAgger folder", ...)."""
    format: ClassVar[str | None] = None
    """The ``format`` tag of the metadata file (None: the file has none)."""
    schema: ClassVar[int] = 1
    """The layout version this code writes; older layouts are migrated on reading, newer ones refused."""
    optional: ClassVar[tuple[str, ...]] = ()
    """Identity fields an older artefact may lack (compared only where it has them)."""
    needs: ClassVar[tuple[str, ...]] = ()
    """The keywords :meth:`finished` takes (what "finished" asks of this kind beyond the identity)."""
    fix: ClassVar[str] = "rerun the stage that wrote it"
    """What to do about a damaged or foreign artefact (``{path}`` is the artefact's path)."""

    def __init__(self, path: str | Path, raw: dict) -> None:
        self.path = Path(path)
        self.raw = raw

    # --- reading ----------------------------------------------------------------------------------------------
    @classmethod
    def meta_file(cls, path: Path) -> Path:
        """The metadata file of the artefact at ``path``."""
        raise NotImplementedError

    @classmethod
    def _read(cls, path: Path) -> dict:
        """The stored dict (one-line :class:`SeqampcError` for a missing or unreadable file)."""
        f = cls.meta_file(path)
        if not f.is_file():
            raise SeqampcError(f"{path} is not a {cls.kind} artefact (no {f.name}); {cls.fix.format(path=path)}")
        return read_json(f, cls.fix.format(path=path))

    @classmethod
    def version_of(cls, raw: dict) -> int:
        """The layout version of a stored dict (its ``schema`` field where it has one, else :attr:`schema`)."""
        v = raw.get("schema", cls.schema)
        return v if isinstance(v, int) and not isinstance(v, bool) else -1

    @classmethod
    def migrate(cls, raw: dict, version: int) -> dict:
        """``raw`` of layout ``version`` as the current layout reads (default: unchanged)."""
        return raw

    @classmethod
    def open(cls, path: str | Path):
        """The record of the artefact at ``path``; a missing, unreadable or foreign one, or one written by a newer
        seqampc, raises one :class:`SeqampcError` line naming it and what to do."""
        path = Path(path)
        raw = cls._read(path)
        if cls.format is not None and raw.get("format", cls.format) != cls.format:
            raise SeqampcError(f"{cls.meta_file(path)} is not a seqampc {cls.kind} (format {raw.get('format')!r}); "
                               f"{cls.fix.format(path=path)}")
        version = cls.version_of(raw)
        if version > cls.schema:
            raise SeqampcError(f"{cls.meta_file(path)} has {cls.kind} layout version {version}; this seqampc reads "
                               f"up to {cls.schema}: upgrade seqampc")
        if version < 1:
            raise SeqampcError(f"{cls.meta_file(path)} has no valid {cls.kind} layout version ({version!r}); "
                               f"{cls.fix.format(path=path)}")
        return cls(path, cls.migrate(dict(raw), version))

    # --- identity ---------------------------------------------------------------------------------------------
    @property
    def identity(self) -> dict:
        """The identity the artefact records."""
        raise NotImplementedError

    def wanted(self, identity: dict) -> dict:
        """The requested ``identity`` as this artefact's layout compares it (default: unchanged; e.g. a run
        written before a config field existed is compared without that field where it is at its default)."""
        return identity

    def differs(self, identity: dict) -> list[str]:
        """The fields of the requested ``identity`` that the artefact's differs in (``a.b`` for nested ones;
        :func:`seqampc.utils.identity.differing_fields`)."""
        return differing_fields(self.wanted(identity), self.identity, self.optional)

    def matches(self, identity: dict) -> bool:
        """Whether the artefact has the requested ``identity``."""
        return not self.differs(identity)

    def require(self, identity: dict, where: str, fix: str | None = None) -> None:
        """Refuse (one :class:`SeqampcError` line naming the differing fields and ``fix``, what to do) unless
        :meth:`matches`."""
        require_same(self.label or self.kind, self.wanted(identity), self.identity, where, fix, self.optional)

    def finished(self) -> bool:
        """Whether the artefact's producer completed it (default: its metadata file exists)."""
        return True

    # --- the currency test ------------------------------------------------------------------------------------
    @classmethod
    def is_current(cls, path, identity: dict | Callable[[], dict], **need) -> bool:
        """True iff ``path`` holds a finished artefact of ``identity``: rerunning its stage would change nothing.

        ``identity`` may be a function computing it (called only for a finished artefact, so a stage whose inputs
        are missing costs nothing and is simply not current); ``need``: what "finished" also asks of this kind
        (a dataset's ``samples``, an aggregation's ``rounds``). Never raises for a missing, unreadable, foreign
        or damaged artefact (:data:`NOT_CURRENT`): it is not current, and the stage itself says what is wrong.
        """
        if set(need) - set(cls.needs):
            raise ValueError(f"is_current of a {cls.kind} takes {', '.join(cls.needs) or 'no keyword'}; got "
                             f"{', '.join(sorted(need))}")
        try:
            rec = cls.open(path)
            if not rec.finished(**need):
                return False
            return rec.matches(identity() if callable(identity) else identity)
        except NOT_CURRENT:
            return False
