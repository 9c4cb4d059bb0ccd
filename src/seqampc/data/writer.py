"""The dataset writer: :class:`DatasetWriter` creates or continues a dataset and appends committed chunks, strictly
in chunk order, publishing them through the group attributes after the arrays (the visibility rule of
:mod:`seqampc.data.storage`: a crash at any point leaves a consistent prefix).
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import zipfile
from functools import cached_property
from pathlib import Path

import numpy as np

from seqampc.artefacts import dataset as record
from seqampc.data.layout import (
    _DTYPES,
    FORMAT,
    OPTIONAL_ARRAYS,
    REJECTED_ARRAYS,
    SAMPLE_ARRAYS,
    _open_group,
    _rows_per_chunk,
)
from seqampc.errors import SeqampcError
from seqampc.utils.identity import stable_hash
from seqampc.utils.io import atomic_open
from seqampc.utils.lock import only_lock_left

__all__ = ["DatasetWriter"]


def _empty_counts(names) -> dict:
    return {"attempts": 0, "accepted": 0, "surplus": 0, "rejected": {n: 0 for n in names}}


_STORE_ALL = {"write_empty_chunks": True}
"""Zarr array config of the writer: every chunk is stored, all-zero ones included, so that a missing chunk file
is always lost data (``attrs["chunks_stored"] == "all"``; :meth:`Dataset.check_integrity`)."""


def _array(grp, name):
    """``grp[name]``, opened once per group object (opening reads its metadata: ~0.5 ms per array); arrays with
    the writer's config (:data:`_STORE_ALL`)."""
    import zarr

    cache = grp.__dict__.setdefault("_seqampc_arrays", {})
    if name not in cache:
        obj = grp[name]
        cache[name] = obj.with_config(_STORE_ALL) if isinstance(obj, zarr.Array) else obj
    return cache[name]


@functools.cache
def _writer_pool():
    """Threads that write a commit's arrays concurrently (Zarr I/O and compression release the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=4, thread_name_prefix="seqampc-zarr")


class DatasetWriter:
    """Creates or continues a dataset in ``path``; appends committed chunks (strictly in chunk order)."""

    @staticmethod
    def existing(path: str | os.PathLike, identity: dict) -> dict | None:
        """The attrs of the dataset already in ``path`` (None if there is none); refuse a foreign folder or a
        dataset of another configuration with a one-line error. Creates nothing."""
        path = Path(path)
        if not (path / "zarr.json").exists():
            if path.exists() and (not path.is_dir() or not only_lock_left(path)):
                raise SeqampcError(f"--out {path} exists and is not a seqampc dataset; choose another --out or "
                                   f"delete it")
            return None
        attrs = dict(_open_group(path, "r").attrs)
        if attrs.get("format") != FORMAT:
            raise SeqampcError(f"--out {path} holds a Zarr group that is not a seqampc dataset; choose another "
                               f"--out or delete it")
        record.DatasetArtefact(path, attrs).require(identity, f"--out {path}", f"choose another --out or delete {path}")
        return attrs

    def __init__(self, path: str | os.PathLike, identity: dict, meta: dict, shapes: dict) -> None:
        import zarr

        self.path = Path(path)
        self.identity = identity
        self.shapes = shapes
        self.pending_dir = self.path / "pending"
        self.n_corrupt = 0
        attrs = self.existing(self.path, identity)
        if attrs is None:
            self.path.mkdir(parents=True, exist_ok=True)
            attrs = {"format": FORMAT, **identity, **meta, "n_samples": 0, "n_rejected": 0, "committed_chunks": 0,
                     "counts": _empty_counts(meta["status_names"]), "last_chunk": None, "complete": False,
                     "chunks_stored": "all"}
            attrs = _jsonable(attrs)
            # "a", not "w-": the folder may hold its writer's lock file (seqampc.utils.lock), and existing() has
            # just found no group in it
            self.group = zarr.open_group(str(self.path), mode="a", attributes=attrs)
        else:
            self.group = _open_group(self.path, "r+")
        self.attrs = attrs
        rows = _rows_per_chunk(shapes)
        rej = self.group.require_group("rejected")
        self.sample_arrays = SAMPLE_ARRAYS + tuple(n for n in OPTIONAL_ARRAYS if n in (attrs.get("optional_arrays")
                                                                                      or ()))
        for grp, names in ((self.group, self.sample_arrays), (rej, REJECTED_ARRAYS)):
            for name in names:
                if name not in grp:
                    tr = shapes[name]
                    grp.create_array(name, shape=(0,) + tr, chunks=(rows,) + tuple(max(1, t) for t in tr),
                                     dtype=_DTYPES.get(name, "float64"), fill_value=0, config=_STORE_ALL)

    # --- state ------------------------------------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        return int(self.attrs["n_samples"])

    @property
    def committed_chunks(self) -> int:
        return int(self.attrs["committed_chunks"])

    @property
    def counts(self) -> dict:
        return self.attrs["counts"]

    def _set_attrs(self, **kw) -> None:
        self.attrs.update(kw)
        self.group.attrs.update(_jsonable(kw))

    # --- appending ---------------------------------------------------------------------------------------
    @staticmethod
    def _append(grp, names, n0: int, data: dict) -> None:
        """Write rows ``n0 .. n0 + k`` of every array in ``names``, concurrently. Arrays grow geometrically (to at
        least twice their length, in whole Zarr chunks), so most commits write data without a metadata update;
        rows at and beyond the published count (``n_samples`` / ``n_rejected``) are not data, and readers use only
        the rows below it (:class:`Rows`)."""
        k = len(data[names[0]])
        if k == 0:
            return

        def write(name):
            arr = _array(grp, name)
            if arr.shape[0] < n0 + k:
                step = arr.chunks[0]
                rows = -(-max(n0 + k, 2 * arr.shape[0]) // step) * step
                arr.resize((rows,) + tuple(arr.shape[1:]))
            arr[n0: n0 + k] = np.asarray(data[name], dtype=arr.dtype)

        list(_writer_pool().map(write, names))  # list(): re-raise the first error

    def commit(self, accepted: dict, rejected: dict, chunk_records: list[dict], extra_attrs: dict) -> None:
        """Append the accepted rows and rejected rows of consecutive chunks, then publish them via the attrs.

        ``chunk_records``: per chunk ``{"index", "accepted", "rejected", "surplus", "rejected_by_status"}``.
        """
        n, r = self.n_samples, int(self.attrs["n_rejected"])
        self._append(self.group, self.sample_arrays, n, accepted)
        self._append(_array(self.group, "rejected"), REJECTED_ARRAYS, r, rejected)
        counts = json.loads(json.dumps(self.counts))
        for rec in chunk_records:
            counts["attempts"] += rec["accepted"] + rec["rejected"] + rec["surplus"]
            counts["accepted"] += rec["accepted"]
            counts["surplus"] += rec["surplus"]
            for s, c in rec["rejected_by_status"].items():
                counts["rejected"][s] = counts["rejected"].get(s, 0) + c
        expected = self.committed_chunks + len(chunk_records)
        assert chunk_records[-1]["index"] == expected - 1, "chunks must be committed in order"
        self._set_attrs(n_samples=n + len(accepted["x0"]), n_rejected=r + len(rejected["x0"]),
                        committed_chunks=expected, counts=counts, last_chunk=chunk_records[-1], **extra_attrs)

    def rollback_last_chunk(self) -> bool:
        """Un-publish the last committed chunk (to re-add the surplus it dropped when the dataset grows)."""
        rec = self.attrs.get("last_chunk")
        if not rec or rec["index"] != self.committed_chunks - 1:
            return False
        counts = json.loads(json.dumps(self.counts))
        counts["attempts"] -= rec["accepted"] + rec["rejected"] + rec["surplus"]
        counts["accepted"] -= rec["accepted"]
        counts["surplus"] -= rec["surplus"]
        for s, c in rec["rejected_by_status"].items():
            counts["rejected"][s] -= c
        self._set_attrs(n_samples=self.n_samples - rec["accepted"], n_rejected=int(self.attrs["n_rejected"]) - rec["rejected"],
                        committed_chunks=self.committed_chunks - 1, counts=counts, last_chunk=None, complete=False)
        return True

    def set_attrs(self, **kw) -> None:
        self._set_attrs(**kw)

    # --- pending chunks (finished out of order) -----------------------------------------------------------
    def pending_path(self, index: int) -> Path:
        return self.pending_dir / f"chunk_{index:08d}.npz"

    def save_pending(self, result: dict) -> None:
        """Atomically write a chunk result (tmp file + fsync + ``os.replace``)."""
        self.pending_dir.mkdir(exist_ok=True)
        path = self.pending_path(int(result["index"]))
        with atomic_open(path, "wb") as f:
            np.savez(f, fingerprint=np.array(self.fingerprint), **result)

    @cached_property
    def fingerprint(self) -> str:
        return stable_hash(_jsonable(self.identity), 16)

    def load_pending(self, chunk_size, log=None) -> dict[int, dict]:
        """Valid pending chunks ``index -> result`` at or after the commit point; corrupt ones are reported (one
        line to ``log``) and deleted (they are regenerated), stale ones (already committed) deleted.
        ``chunk_size``: the attempts per chunk, or a function ``index -> attempts`` (labelled states: the last
        chunk may be shorter)."""
        out: dict[int, dict] = {}
        self.n_corrupt = 0
        if not self.pending_dir.is_dir():
            return out
        for f in sorted(self.pending_dir.iterdir()):
            if f.name.startswith(".") and f.name.endswith(".tmp"):
                f.unlink(missing_ok=True)  # an interrupted write
                continue
            if not (f.name.startswith("chunk_") and f.name.endswith(".npz")):
                continue
            try:
                index = int(f.name[6:-4])
            except ValueError:
                continue
            if index < self.committed_chunks:
                f.unlink(missing_ok=True)
                continue
            try:
                res = self._read_chunk(f, index, chunk_size(index) if callable(chunk_size) else chunk_size)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
                if log is not None:
                    log(f"pending chunk {f.name} is corrupt or truncated ({type(exc).__name__}: {exc}); "
                        f"regenerating it")
                f.unlink(missing_ok=True)
                self.n_corrupt += 1
                continue
            out[index] = res
        return out

    def _read_chunk(self, f: Path, index: int, C: int) -> dict:
        with open(f, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            res = {k: z[k] for k in z.files}
        if str(res.pop("fingerprint")) != self.fingerprint:
            raise ValueError("written for another dataset configuration")
        if int(res["index"]) != index:
            raise ValueError(f"holds chunk {int(res['index'])}")
        sh = self.shapes
        for name in ("x0", "p", "X", "U", "V", "cost", "status", "iterations", "solve_time", "feasible"):
            want = (C,) + sh.get(name, ())
            if res[name].shape != want:
                raise ValueError(f"{name} has shape {res[name].shape}, expected {want}")
        return res

    def delete_pending(self, index: int) -> None:
        self.pending_path(index).unlink(missing_ok=True)

    def finish(self) -> None:
        """Remove the pending folder once the dataset is complete (keeps the Zarr hierarchy clean)."""
        if self.pending_dir.is_dir():
            shutil.rmtree(self.pending_dir, ignore_errors=True)


def _jsonable(v):
    """Plain JSON types (tuples -> lists, NumPy scalars -> Python); NaN/inf are refused by Zarr's encoder."""
    return json.loads(json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
