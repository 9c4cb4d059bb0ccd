"""Several compatible datasets read as one: what ``seqampc train --data D1 --data D2`` trains on.

>>> from seqampc import data
>>> u = data.open_union(["runs/kin-train", "runs/kin-train-aug"])     # doctest: +SKIP
>>> len(u), u.U[:3].shape, [m["hash"] for m in u.manifest()["parts"]]  # doctest: +SKIP

Rows are the concatenation in the order given (rows of the first dataset, then the second, ...). The parts must
come from the same system config and the same robust design (so the same horizon and tube); their experts may
differ (a margin expert's dataset next to the design's own: each part's manifest keeps its ``expert`` dict with
the margins). A union of one dataset is that dataset: :func:`open_union` of one path returns the
:class:`~seqampc.data.storage.Dataset` itself, so a single-dataset run is unchanged in every byte.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from seqampc.data.storage import SAMPLE_ARRAYS, Dataset, check_compatible, open_dataset
from seqampc.errors import SeqampcError
from seqampc.utils.identity import dataset_manifest_hash

__all__ = ["ConcatRows", "DatasetUnion", "as_paths", "open_union"]


def as_paths(paths) -> list:
    """``paths`` as a list: one ``str``/``PathLike`` becomes ``[path]``; a sequence is listed (not empty)."""
    if isinstance(paths, (str, os.PathLike)):
        return [paths]
    if not isinstance(paths, Sequence) or not len(paths):
        raise SeqampcError(f"expected a dataset path or a non-empty list of them; got {paths!r}")
    return list(paths)


class ConcatRows:
    """The rows of several :class:`~seqampc.data.storage.Rows` views one after another (``len``, ``shape``,
    ``dtype``, slices, integer and boolean index arrays, ``np.asarray``), read lazily from each part."""

    def __init__(self, parts: list) -> None:
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(r) for r in parts])
        self.n = int(self.offsets[-1])

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.n,) + tuple(self.parts[0].shape[1:])

    @property
    def dtype(self):
        return self.parts[0].dtype

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key):
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        if isinstance(first, slice):
            idx = np.arange(self.n)[first]
        elif np.ndim(first) == 0 and not isinstance(first, (np.ndarray, list)):
            i = int(first)
            if not -self.n <= i < self.n:
                raise IndexError(f"index {i} out of range for {self.n} rows")
            return self._take(np.array([i % self.n]), rest)[0]
        else:
            idx = np.asarray(first)
            idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(np.int64)
            if idx.size and (idx.min() < -self.n or idx.max() >= self.n):
                raise IndexError(f"index out of range for {self.n} rows")
            idx = idx % self.n if idx.size else idx
        return self._take(idx, rest)

    def _take(self, idx: np.ndarray, rest: tuple):
        """Rows ``idx`` (in that order) of every part: one contiguous slice per part where the indices are a
        run, an index array otherwise."""
        part = np.searchsorted(self.offsets, idx, side="right") - 1
        pieces, where = [], []
        for j in np.unique(part):
            sel = np.flatnonzero(part == j)
            local = idx[sel] - self.offsets[j]
            contiguous = local.size and np.all(np.diff(local) == 1)
            key = slice(int(local[0]), int(local[-1]) + 1) if contiguous else local
            pieces.append(np.asarray(self.parts[j][(key,) + rest]))
            where.append(sel)
        if not pieces:
            return np.asarray(self.parts[0][(slice(0, 0),) + rest])
        out = np.concatenate(pieces, axis=0)
        order = np.concatenate(where)
        if np.any(np.diff(order) < 0):
            back = np.empty_like(order)
            back[order] = np.arange(order.size)
            out = out[back]
        return out

    def __array__(self, dtype=None, copy=None):
        a = self[:]
        return a.astype(dtype) if dtype is not None else a

    def __repr__(self) -> str:
        return f"ConcatRows(shape={self.shape}, dtype={self.dtype}, parts={len(self.parts)})"


class DatasetUnion:
    """Two or more compatible :class:`~seqampc.data.storage.Dataset` objects read as one (rows concatenated).

    Has what training reads of a dataset: the sample arrays (:class:`ConcatRows`), ``len``, ``system``,
    ``design``, ``attrs`` (the first part's), ``path`` (the first part's; ``paths`` all of them),
    :meth:`manifest`, :meth:`check_integrity` and :meth:`rounds`.
    """

    def __init__(self, datasets: list[Dataset]) -> None:
        if len(datasets) < 2:
            raise ValueError("a DatasetUnion needs at least two datasets")
        self.parts = list(datasets)
        first = self.parts[0]
        seen: dict[Path, int] = {}
        for i, ds in enumerate(self.parts):
            where = ds.path.resolve()
            if where in seen:
                raise SeqampcError(f"dataset {ds.path} is given twice (positions {seen[where] + 1} and {i + 1}); "
                                   f"pass each dataset once")
            seen[where] = i
            check_compatible(first, ds)
        self.path = first.path
        self.paths = [ds.path for ds in self.parts]
        self.attrs = first.attrs
        self.system = first.system
        self.design = first.design
        for name in SAMPLE_ARRAYS:
            setattr(self, name, ConcatRows([getattr(ds, name) for ds in self.parts]))
        self.n_samples = len(self.x0)

    def __len__(self) -> int:
        return self.n_samples

    def content_record(self) -> list[dict]:
        """The parts' :meth:`Dataset.content_record` entries, in order."""
        return [r for ds in self.parts for r in ds.content_record()]

    def check_integrity(self) -> None:
        for ds in self.parts:
            ds.check_integrity()

    def rounds(self) -> np.ndarray:
        """The DAgger round of every row ``[M]`` (int16; :meth:`seqampc.data.Dataset.rounds` of each part, in
        order: 0 for rows of sampled starts)."""
        return np.concatenate([ds.rounds() for ds in self.parts])

    def manifest(self) -> dict:
        """``{"system", "system_hash", "design_hash", "format_version", "n_samples", "parts", "hash", "path"}``:
        ``parts`` the parts' own manifests in order (each with its hash and ``expert`` dict, margins included),
        ``hash`` the manifest hash of the list of the parts' hashes and the common fields, ``path`` the list of
        the parts' paths (not hashed)."""
        parts = [ds.manifest() for ds in self.parts]
        m = {k: self.attrs.get(k) for k in ("system", "system_hash", "design_hash", "format_version")}
        m["n_samples"] = len(self)
        m["parts"] = [p["hash"] for p in parts]
        m["hash"] = dataset_manifest_hash(m)
        m["parts"] = parts
        m["path"] = [p["path"] for p in parts]
        return m


def open_union(paths, what: str = "data"):
    """Open ``paths`` (one path or a sequence): one dataset is returned as the :class:`Dataset` itself, several
    as a :class:`DatasetUnion` (compatibility checked: same system config and design, no path twice; one line
    naming the dataset that differs otherwise). ``what`` names the option in the errors (``--data``)."""
    paths = as_paths(paths)
    for path in paths:
        if not Path(path).exists():
            raise SeqampcError(f"{what} dataset {path} does not exist; create it with `seqampc generate`")
    datasets = [open_dataset(p) for p in paths]
    return datasets[0] if len(datasets) == 1 else DatasetUnion(datasets)
