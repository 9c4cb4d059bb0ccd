"""On-disk dataset format: one Zarr v3 group per dataset, appendable, chunked along samples, read lazily.

Layout of ``DIR`` (``M`` = committed samples, ``R`` = rejected attempts kept)::

    DIR/zarr.json           group metadata; attrs below
    DIR/x0 [M, nx]          initial states                          float64
    DIR/p  [M, n_p]         scenario parameters (n_p may be 0)      float64
    DIR/U  [M, N, nu]       applied inputs, U = K_delta X + V       float64
    DIR/V  [M, N, nu]       decision inputs                         float64
    DIR/X  [M, N+1, nx]     nominal rollout, X[:, 0] = x0           float64
    DIR/cost [M]            V(x0, U): stage costs + terminal cost   float64
    DIR/status [M]          code into attrs["status_names"]         int8
    DIR/iterations [M]      solver iterations                       int32
    DIR/solve_time [M]      solver wall time per sample [s]         float64
    DIR/rejected/{x0, p, status, iterations, solve_time} [R, ...]   every failed or refused attempt
    DIR/pending/chunk_<i>.npz   chunks finished out of order (not part of the Zarr hierarchy; removed when done)

Visibility rule: only rows ``< attrs["n_samples"]`` (``< attrs["n_rejected"]`` in ``rejected/``) exist; the writer
appends whole chunks in chunk order and updates the attrs after the arrays (Zarr's local store writes every
file atomically), so a crash at any point leaves a consistent prefix of the dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zipfile
from functools import cached_property
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.utils.io import atomic_open

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "REJECTED_ARRAYS",
    "SAMPLE_ARRAYS",
    "Dataset",
    "DatasetWriter",
    "check_compatible",
    "design_hash",
    "open_dataset",
]

FORMAT = "seqampc-dataset"
FORMAT_VERSION = 1
SAMPLE_ARRAYS = ("x0", "p", "U", "V", "X", "cost", "status", "iterations", "solve_time")
REJECTED_ARRAYS = ("x0", "p", "status", "iterations", "solve_time")
_DTYPES = {"status": "int8", "iterations": "int32"}
IDENTITY_KEYS = ("format_version", "system_config", "system_hash", "design_hash", "expert", "seed", "split",
                 "chunk_size")
"""Attributes that define a dataset's content: a rerun must match all of them to continue it."""


def design_hash(design: dict) -> str:
    """Hash of a design dict (``RobustDesign.to_dict()``) without its timings (16 hex digits)."""
    d = {k: v for k, v in design.items() if k != "timings"}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def trailing_shapes(nx: int, nu: int, n_p: int, N: int) -> dict[str, tuple[int, ...]]:
    """Per-sample shape of every sample array."""
    return {"x0": (nx,), "p": (n_p,), "U": (N, nu), "V": (N, nu), "X": (N + 1, nx), "cost": (), "status": (),
            "iterations": (), "solve_time": ()}


def _rows_per_chunk(shapes: dict) -> int:
    """Zarr chunk length along samples: about 1 MiB of the largest array (``X``), between 256 and 16384 rows."""
    row = 8 * int(np.prod(shapes["X"]))
    return int(np.clip(2**20 // max(row, 1), 256, 16384))


class Rows:
    """A lazy view of the first ``n`` rows of a Zarr array: ``len``, ``shape``, ``dtype``, indexing, ``np.asarray``."""

    def __init__(self, array, n: int) -> None:
        self.zarr = array
        self.n = int(n)

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.n,) + tuple(self.zarr.shape[1:])

    @property
    def dtype(self):
        return self.zarr.dtype

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key):
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        if isinstance(first, slice):
            first = slice(*first.indices(self.n))
            return self.zarr[(first,) + rest]
        if np.ndim(first) == 0 and not isinstance(first, (np.ndarray, list)):
            i = int(first)
            if not -self.n <= i < self.n:
                raise IndexError(f"index {i} out of range for {self.n} rows")
            return self.zarr[(i % self.n,) + rest]
        idx = np.asarray(first)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < -self.n or idx.max() >= self.n):
            raise IndexError(f"index out of range for {self.n} rows")
        idx = idx % self.n if idx.size else idx
        full = (idx,) + tuple(rest) + (slice(None),) * (self.zarr.ndim - 1 - len(rest))
        return self.zarr.oindex[full]

    def __array__(self, dtype=None, copy=None):
        a = self[:]
        return a.astype(dtype) if dtype is not None else a

    def __repr__(self) -> str:
        return f"Rows(shape={self.shape}, dtype={self.dtype})"


def _open_group(path: Path, mode: str):
    import zarr

    try:
        return zarr.open_group(str(path), mode=mode)
    except (FileNotFoundError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise SeqampcError(f"{path} is not a readable seqampc dataset ({type(exc).__name__}: {exc})") from None


class Dataset:
    """A dataset opened for reading. Sample arrays are lazy :class:`Rows` views (nothing is loaded until indexed).

    Attributes: ``x0, p, U, V, X, cost, status, iterations, solve_time`` and ``rejected`` (an object with
    ``x0, p, status, iterations, solve_time``); ``attrs`` (dict), ``system``, ``design``, ``status_names``.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not (self.path / "zarr.json").exists():
            raise SeqampcError(f"{self.path} is not a seqampc dataset (no zarr.json); create one with `seqampc generate`")
        self._group = _open_group(self.path, "r")
        self.attrs = dict(self._group.attrs)
        if self.attrs.get("format") != FORMAT:
            raise SeqampcError(f"{self.path} is a Zarr group but not a seqampc dataset (format "
                               f"{self.attrs.get('format')!r})")
        if int(self.attrs.get("format_version", -1)) > FORMAT_VERSION:
            raise SeqampcError(f"{self.path} has dataset format version {self.attrs.get('format_version')}; this "
                               f"seqampc reads up to {FORMAT_VERSION}: upgrade seqampc")
        self.n_samples = int(self.attrs.get("n_samples", 0))
        self.n_rejected = int(self.attrs.get("n_rejected", 0))
        self.status_names = tuple(self.attrs["status_names"])
        try:
            for name in SAMPLE_ARRAYS:
                setattr(self, name, Rows(self._group[name], self.n_samples))
            rej = self._group["rejected"]
            self.rejected = type("Rejected", (), {})()
            for name in REJECTED_ARRAYS:
                setattr(self.rejected, name, Rows(rej[name], self.n_rejected))
        except KeyError as exc:
            raise SeqampcError(f"{self.path} is an incomplete dataset (array {exc} missing); rerun the "
                               f"`seqampc generate` command that created it") from None

    def __len__(self) -> int:
        return self.n_samples

    @cached_property
    def system(self):
        from seqampc import systems

        try:
            return systems.from_config(self.attrs["system_config"], self.attrs.get("system_modules") or ())
        except SeqampcError as exc:
            raise SeqampcError(f"{self.path}: {exc}") from None

    @cached_property
    def design(self):
        from seqampc.design import RobustDesign

        return RobustDesign.from_dict(self.attrs["design"])

    def status_counts(self, rejected: bool = False) -> dict[str, int]:
        codes = np.asarray((self.rejected if rejected else self).status[:])
        return {self.status_names[c]: int(n) for c, n in zip(*np.unique(codes, return_counts=True))}

    def verify(self, indices=None, batch: int = 4096) -> np.ndarray:
        """Re-verify samples (all, or ``indices``) with :func:`seqampc.data.verify.verify_samples` -> bool ``[n]``."""
        from seqampc.data.verify import verify_samples

        idx = np.arange(self.n_samples) if indices is None else np.asarray(indices, dtype=np.int64)
        out = np.zeros(idx.size, dtype=bool)
        for s in range(0, idx.size, batch):
            j = idx[s: s + batch]
            out[s: s + batch] = verify_samples(self.system, self.design, self.x0[j], self.p[j], self.X[j],
                                               self.U[j], self.V[j], self.cost[j])
        return out


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Open ``DIR`` written by ``seqampc generate`` (lazy; only committed rows are visible)."""
    return Dataset(path)


def check_compatible(a: Dataset, b: Dataset) -> None:
    """Raise :class:`SeqampcError` unless ``a`` and ``b`` come from the same system config and design."""
    if a.attrs["system_hash"] != b.attrs["system_hash"]:
        raise SeqampcError(f"datasets {a.path} and {b.path} come from different {a.attrs['system']}/"
                           f"{b.attrs['system']} system configs ({a.attrs['system_hash']} != {b.attrs['system_hash']}); "
                           f"regenerate one with the other's config")
    if a.attrs["design_hash"] != b.attrs["design_hash"]:
        raise SeqampcError(f"datasets {a.path} and {b.path} come from different robust designs "
                           f"({a.attrs['design_hash']} != {b.attrs['design_hash']}); regenerate one with the other's design")


# --------------------------------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------------------------------
def _empty_counts(names) -> dict:
    return {"attempts": 0, "accepted": 0, "surplus": 0, "rejected": {n: 0 for n in names}}


class DatasetWriter:
    """Creates or continues a dataset in ``path``; appends committed chunks (strictly in chunk order)."""

    @staticmethod
    def existing(path: str | os.PathLike, identity: dict) -> dict | None:
        """The attrs of the dataset already in ``path`` (None if there is none); refuse a foreign folder or a
        dataset of another configuration with a one-line error. Creates nothing."""
        path = Path(path)
        if not (path / "zarr.json").exists():
            if path.exists() and (not path.is_dir() or any(path.iterdir())):
                raise SeqampcError(f"--out {path} exists and is not a seqampc dataset; choose another --out or "
                                   f"delete it")
            return None
        attrs = dict(_open_group(path, "r").attrs)
        if attrs.get("format") != FORMAT:
            raise SeqampcError(f"--out {path} holds a Zarr group that is not a seqampc dataset; choose another "
                               f"--out or delete it")
        diff = [k for k in IDENTITY_KEYS if _canon(attrs.get(k)) != _canon(identity[k])]
        if diff:
            raise SeqampcError(f"--out {path} holds a dataset of another configuration (different "
                               f"{', '.join(diff)}); choose another --out or delete {path}")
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
                     "counts": _empty_counts(meta["status_names"]), "last_chunk": None, "complete": False}
            attrs = _jsonable(attrs)
            self.group = zarr.open_group(str(self.path), mode="w-", attributes=attrs)
        else:
            self.group = _open_group(self.path, "r+")
        self.attrs = attrs
        rows = _rows_per_chunk(shapes)
        rej = self.group.require_group("rejected")
        for grp, names in ((self.group, SAMPLE_ARRAYS), (rej, REJECTED_ARRAYS)):
            for name in names:
                if name not in grp:
                    tr = shapes[name]
                    grp.create_array(name, shape=(0,) + tr, chunks=(rows,) + tuple(max(1, t) for t in tr),
                                     dtype=_DTYPES.get(name, "float64"), fill_value=0)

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
        k = len(data[names[0]])
        if k == 0:
            return
        for name in names:
            arr = grp[name]
            arr.resize((n0 + k,) + tuple(arr.shape[1:]))
            arr[n0: n0 + k] = np.asarray(data[name], dtype=arr.dtype)

    def commit(self, accepted: dict, rejected: dict, chunk_records: list[dict], extra_attrs: dict) -> None:
        """Append the accepted rows and rejected rows of consecutive chunks, then publish them via the attrs.

        ``chunk_records``: per chunk ``{"index", "accepted", "rejected", "surplus", "rejected_by_status"}``.
        """
        n, r = self.n_samples, int(self.attrs["n_rejected"])
        self._append(self.group, SAMPLE_ARRAYS, n, accepted)
        self._append(self.group["rejected"], REJECTED_ARRAYS, r, rejected)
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
        return hashlib.sha256(json.dumps(_jsonable(self.identity), sort_keys=True).encode()).hexdigest()[:16]

    def load_pending(self, chunk_size: int, report=print) -> dict[int, dict]:
        """Valid pending chunks ``index -> result`` at or after the commit point; corrupt ones are reported and
        deleted (they are regenerated), stale ones (already committed) deleted."""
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
                res = self._read_chunk(f, index, chunk_size)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
                report(f"pending chunk {f.name} is corrupt or truncated ({type(exc).__name__}: {exc}); regenerating it")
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


def _canon(v):
    return json.dumps(_jsonable(v), sort_keys=True)


def _jsonable(v):
    """Plain JSON types (tuples -> lists, NumPy scalars -> Python); NaN/inf are refused by Zarr's encoder."""
    return json.loads(json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
