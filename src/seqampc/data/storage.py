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
    DIR/round [M]           optional: the DAgger round that labelled the row (1, 2, ...)  int16
    DIR/rejected/{x0, p, status, iterations, solve_time} [R, ...]   every failed or refused attempt
    DIR/pending/chunk_<i>.npz   chunks finished out of order (not part of the Zarr hierarchy; removed when done)

``round`` exists only in datasets of labelled states (:func:`seqampc.data.label.label`, ``seqampc aggregate``; listed
in ``attrs["optional_arrays"]``, with ``attrs["labels"]`` = ``{"states_hash", "n_states", "round"}`` in their
identity and manifest); a dataset without it is round 0 (expert data from sampled starts): :meth:`Dataset.rounds`.
``origin`` and ``stage`` (int32, int16) exist only in tube-augmented datasets (:func:`seqampc.data.augment.augment`,
``seqampc augment``): the source row and the stage ``k`` of its nominal trajectory each row was perturbed from,
with ``attrs["augment"]`` = ``{"source", "copies", "tube_scale", "stages", "check", "source_expert"}`` in the
identity and manifest.

Visibility rule: only rows ``< attrs["n_samples"]`` (``< attrs["n_rejected"]`` in ``rejected/``) exist; the writer
appends whole chunks in chunk order and updates the attrs after the arrays (Zarr's local store writes every
file atomically), so a crash at any point leaves a consistent prefix of the dataset.

Integrity: :class:`Dataset` validates the attributes and every array's metadata when it opens a dataset;
:meth:`Dataset.check_integrity` decodes every chunk of the visible rows. Both raise :class:`SeqampcError` with
one line naming the damaged file.
"""

from __future__ import annotations

import hashlib
import os
from functools import cached_property
from pathlib import Path

import numpy as np

from seqampc.artefacts import dataset as record
from seqampc.data.layout import (  # noqa: F401 -- the format's names, importable from here as before
    _DTYPES,
    FORMAT,
    FORMAT_VERSION,
    IDENTITY_KEYS,
    MANIFEST_KEYS,
    OPTIONAL_ARRAYS,
    OPTIONAL_IDENTITY_KEYS,
    REJECTED_ARRAYS,
    SAMPLE_ARRAYS,
    _one_line,
    _open_group,
    _rows_per_chunk,
    design_hash,
    trailing_shapes,
)
from seqampc.data.writer import DatasetWriter  # noqa: F401 -- importable from here as before
from seqampc.errors import SeqampcError
from seqampc.utils.identity import require_same, stable_hash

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
    "require_complete",
]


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


_REQUIRED_ATTRS: dict[str, type | tuple[type, ...]] = {
    "format_version": int, "system": str, "system_config": dict, "system_hash": str, "design": dict,
    "design_hash": str, "expert": dict, "seed": int, "split": str, "chunk_size": int, "sizes": dict,
    "status_names": list, "n_samples": int, "n_rejected": int, "committed_chunks": int, "counts": dict}
"""Group attributes every reader relies on, with their JSON types (``bool`` does not count as ``int``)."""

_MAY_LACK_CHUNKS = frozenset({"status", "iterations", "rejected/iterations", "rejected/solve_time", "origin", "stage"})
"""Arrays whose chunks may legitimately be absent below ``n_samples`` in a dataset written before every chunk was
stored (no ``attrs["chunks_stored"] == "all"``): Zarr then did not store a chunk that holds only the fill value 0,
and 0 is real content there (status ``success``, 0 iterations, 0 s for a refusal without a solve). Every other
array holds continuous data that is never all zero over a whole chunk: a missing chunk is lost data. Datasets
written now store every chunk, so there every array's missing chunk is detected."""


def _type_ok(v, t) -> bool:
    return isinstance(v, t) and not (isinstance(v, bool) and t is not bool)


class Dataset:
    """A dataset opened for reading. Sample arrays are lazy :class:`Rows` views (nothing is loaded until indexed).

    Attributes: ``x0, p, U, V, X, cost, status, iterations, solve_time`` and ``rejected`` (an object with
    ``x0, p, status, iterations, solve_time``); ``attrs`` (dict), ``system``, ``design``, ``status_names``.

    Opening validates the metadata (cheap, no chunk is read): the group attributes the readers use (present, of
    the right JSON type, ``sizes`` consistent with the design's ``K_delta``) and every array the dataset claims
    (present, readable ``zarr.json``, dtype and trailing shape from ``sizes``, at least ``n_samples`` /
    ``n_rejected`` rows). Any problem raises :class:`SeqampcError` naming the file and what to do.
    :meth:`check_integrity` also decodes every chunk of data.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not (self.path / "zarr.json").exists():
            raise SeqampcError(f"{self.path} is not a seqampc dataset (no zarr.json); create one with `seqampc generate`")
        self._group = _open_group(self.path, "r")
        self.attrs = dict(self._group.attrs)
        self.record = record.DatasetArtefact(self.path, self.attrs)
        """The dataset's record (:class:`seqampc.artefacts.DatasetArtefact`): identity, completeness, layout."""
        if self.attrs.get("format") != FORMAT:
            raise SeqampcError(f"{self.path} is a Zarr group but not a seqampc dataset (format "
                               f"{self.attrs.get('format')!r}); pass the folder written by `seqampc generate`")
        fv = self.attrs.get("format_version")
        if _type_ok(fv, int) and fv > FORMAT_VERSION:
            raise SeqampcError(f"{self.path} has dataset format version {fv}; this seqampc reads up to "
                               f"{FORMAT_VERSION}: upgrade seqampc")
        self._validate_attrs()
        self.n_samples = int(self.attrs["n_samples"])
        self.n_rejected = int(self.attrs["n_rejected"])
        self.status_names = tuple(self.attrs["status_names"])
        self._arrays: dict[str, object] = {}
        shapes = trailing_shapes(**{k: self.attrs["sizes"][k] for k in ("nx", "nu", "n_p", "N")})
        for prefix, names, n in (("", SAMPLE_ARRAYS, self.n_samples), ("rejected/", REJECTED_ARRAYS, self.n_rejected)):
            for name in names:
                self._arrays[prefix + name] = self._open_array(prefix + name, shapes[name], n)
        self.optional_arrays = tuple(n for n in OPTIONAL_ARRAYS if n in (self.attrs.get("optional_arrays") or ()))
        for name in self.optional_arrays:
            self._arrays[name] = self._open_array(name, shapes[name], self.n_samples)
        for name in SAMPLE_ARRAYS + self.optional_arrays:
            setattr(self, name, Rows(self._arrays[name], self.n_samples))
        self.rejected = type("Rejected", (), {})()
        for name in REJECTED_ARRAYS:
            setattr(self.rejected, name, Rows(self._arrays["rejected/" + name], self.n_rejected))

    # --- validation -----------------------------------------------------------------------------------------
    def _bad(self, what: str, rerun_repairs: bool = False) -> SeqampcError:
        """The error for a damaged dataset. Committed data cannot be rewritten by a rerun of ``generate`` (it
        continues after the last committed row), so the remedy is to delete and regenerate, unless nothing was
        committed yet and the writer recreates what is missing (``rerun_repairs``)."""
        if rerun_repairs and self.n_samples == 0 and self.n_rejected == 0:
            return SeqampcError(f"{what}; rerun the `seqampc generate` command that created it (nothing was "
                                f"committed yet)")
        return SeqampcError(f"{what}; committed data cannot be repaired in place: delete {self.path} and rerun the "
                            f"`seqampc generate` command that created it")

    def _validate_attrs(self) -> None:
        a, meta = self.attrs, self.path / "zarr.json"
        missing = [k for k in _REQUIRED_ATTRS if k not in a]
        if missing:
            raise self._bad(f"{meta} lacks the dataset attribute{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)} (not written by a complete `seqampc generate`)")
        wrong = [k for k, t in _REQUIRED_ATTRS.items() if not _type_ok(a[k], t)]
        sizes = a["sizes"]
        if "sizes" not in wrong and not all(_type_ok(sizes.get(k), int) and sizes[k] >= (0 if k == "n_p" else 1)
                                            for k in ("nx", "nu", "n_p", "N")):
            wrong.append("sizes")
        for k in ("n_samples", "n_rejected", "committed_chunks"):
            if k not in wrong and a[k] < 0:
                wrong.append(k)
        counts = a["counts"]
        if "counts" not in wrong and not (all(_type_ok(counts.get(k), int) for k in ("attempts", "accepted", "surplus"))
                                          and isinstance(counts.get("rejected"), dict)):
            wrong.append("counts")
        if "expert" not in wrong and not isinstance(a["expert"].get("backend"), str):
            wrong.append("expert")
        if "status_names" not in wrong and not all(isinstance(s, str) for s in a["status_names"]):
            wrong.append("status_names")
        if not wrong:
            from seqampc.design import RobustDesign

            try:
                d = RobustDesign.from_dict(a["design"])
                bad_design = d.K_delta.shape != (sizes["nu"], sizes["nx"]) or not all(
                    isinstance(getattr(d, k), (int, float)) for k in ("rho", "w_bar", "alpha"))
            except Exception:  # noqa: BLE001 -- any malformed design dict
                bad_design = True
            if bad_design:
                wrong.append("design")
            else:
                self.__dict__["design"] = d  # the cached property
        if wrong:
            raise self._bad(f"{meta} has malformed dataset attribute{'s' if len(wrong) > 1 else ''} "
                            f"{', '.join(wrong)}")

    def _open_array(self, name: str, trailing: tuple[int, ...], n: int):
        import zarr

        meta = self.path / name / "zarr.json"
        try:
            arr = self._group[name]
        except KeyError:
            raise self._bad(f"{self.path}: array {name} is missing (no {meta})", rerun_repairs=True) from None
        except Exception as exc:  # noqa: BLE001 -- unparsable or invalid array metadata
            raise self._bad(f"{meta} is corrupt ({_one_line(exc)})") from None
        if not isinstance(arr, zarr.Array):
            raise self._bad(f"{self.path}: {name} is a group, not an array (see {meta})")
        want = np.dtype(_DTYPES.get(name.rsplit("/", 1)[-1], "float64"))
        if tuple(arr.shape[1:]) != tuple(trailing) or arr.dtype != want or arr.shape[0] < n:
            raise self._bad(f"{meta} describes a {arr.dtype} array of shape {tuple(arr.shape)}; the dataset attributes "
                            f"need {want} with shape (>= {n},) + {tuple(trailing)}")
        return arr

    def check_integrity(self, block_bytes: int = 32 * 2**20) -> None:
        """Decode every stored chunk that holds rows ``< n_samples`` (``< n_rejected`` in ``rejected/``), in blocks
        of about ``block_bytes`` (the dataset is never held in memory at once); rows beyond are not data and are
        not read. Returns None; a missing, truncated or undecodable chunk raises :class:`SeqampcError` naming the
        array, the chunk file, its rows and what to do.

        Not detected: bit flips that still decode (Zarr's zstd codec stores no checksum); :meth:`verify`
        re-checks the content of the samples.
        """
        digests = {}
        for prefix, names, n in (("", SAMPLE_ARRAYS + self.optional_arrays, self.n_samples),
                                 ("rejected/", REJECTED_ARRAYS, self.n_rejected)):
            for name in names:
                h = hashlib.sha256() if not prefix else None
                self._check_array(prefix + name, self._arrays[prefix + name], n, block_bytes, h)
                if h is not None:
                    arr = self._arrays[name]
                    digests[name] = [str(arr.dtype), [n, *arr.shape[1:]], h.hexdigest()]
        self._content_hash = stable_hash(digests, 16)

    def content_hash(self) -> str:
        """16 hex digits of SHA-256 over what the dataset holds: every sample array's rows ``< n_samples``
        (:data:`SAMPLE_ARRAYS` and its optional arrays; name, dtype, shape and bytes), not the rejected attempts.
        Unlike the manifest hash (the settings that generated it, and its size), it tells apart two datasets
        generated with the same settings by different code; runs and evaluations record it (``content`` in
        ``run.json`` and ``metrics.json``; ``seqampc inspect``). Computed by :meth:`check_integrity` (which
        decodes every chunk anyway), or here if it has not run."""
        if getattr(self, "_content_hash", None) is None:
            self.check_integrity()
        return self._content_hash

    def content_record(self) -> list[dict]:
        """``[{"path", "hash", "content_hash", "n_samples"}]``: the dataset's manifest hash, content hash
        (:meth:`content_hash`) and size, as runs and evaluations record them (one entry; a union lists its
        parts)."""
        return [{"path": str(self.path.resolve()), "hash": self.manifest()["hash"], "content_hash": self.content_hash(),
                 "n_samples": len(self)}]

    def _check_array(self, name: str, arr, n: int, block_bytes: int, digest=None) -> None:
        import itertools
        import math

        if n == 0 or 0 in arr.shape[1:]:
            return  # nothing stored (e.g. p of a system without scenario parameters)
        grid = tuple(arr.shards or arr.chunks)  # the grid of stored objects (shards hold several chunks)
        rows = grid[0]
        n_obj = math.ceil(n / rows)

        def where(j: int, t: tuple[int, ...] = ()) -> str:
            key = arr.metadata.encode_chunk_key((j,) + (t or (0,) * (len(grid) - 1)))
            last = min(n, (j + 1) * rows) - 1
            return f"{self.path}: array {name}, chunk file {self.path / name / key} (rows {j * rows}-{last})"

        if name not in _MAY_LACK_CHUNKS or self.record.chunks_stored:
            tails = list(itertools.product(*(range(math.ceil(s / g)) for s, g in zip(arr.shape[1:], grid[1:]))))
            for j in range(n_obj):
                for t in tails:
                    if not (self.path / name / arr.metadata.encode_chunk_key((j,) + t)).is_file():
                        raise self._bad(f"{where(j, t)} is missing")
        row_bytes = arr.dtype.itemsize * math.prod(arr.shape[1:])
        step = max(1, block_bytes // max(1, rows * row_bytes)) * rows
        for s in range(0, n, step):
            try:
                block = arr[s: min(n, s + step)]
                if digest is not None:
                    digest.update(np.ascontiguousarray(block).tobytes())
                continue
            except Exception:  # noqa: BLE001 -- find the chunk that fails and report it
                pass
            for j in range(s // rows, math.ceil(min(n, s + step) / rows)):
                try:
                    arr[j * rows: min(n, (j + 1) * rows)]
                except Exception as exc:  # noqa: BLE001 -- a truncated or corrupt chunk
                    raise self._bad(f"{where(j)} is truncated or corrupt ({_one_line(exc, 120)})") from None
            raise self._bad(f"{self.path}: array {name}, rows {s}-{min(n, s + step) - 1} cannot be read")

    def __len__(self) -> int:
        return self.n_samples

    @property
    def identity(self) -> dict:
        """The fields that define the content (``IDENTITY_KEYS``; what ``seqampc.data.dataset_identity`` returns for
        the arguments that generated it): two datasets of one identity hold the same samples in the same order."""
        return self.record.identity

    def rounds(self) -> np.ndarray:
        """The DAgger round of every row ``[M]`` (int16): the stored ``round`` array, or zeros for a dataset of
        sampled starts (``seqampc generate``)."""
        if "round" in self.optional_arrays:
            return np.asarray(self.round[:], dtype=np.int16)
        return np.zeros(self.n_samples, dtype=np.int16)

    def manifest(self) -> dict:
        """What a training run and an evaluation record about this dataset: system, hashes, expert, seed, split,
        chunk size, format version, ``n_samples``, their ``hash`` (``identity.dataset_manifest_hash``; it enters
        the run identity) and the resolved ``path`` (not hashed)."""
        return record.manifest(self.attrs, len(self)) | {"path": str(self.path.resolve())}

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
        """Re-verify samples (all, or ``indices``) with :func:`seqampc.data.verify.verify_samples` -> bool ``[n]``,
        against the problem the expert solved (the design's own, or the tighter one of the identity's expert
        ``stage_margin``/``terminal_eta``: :func:`seqampc.data.verify.expert_problem`)."""
        from seqampc.data.verify import expert_problem, verify_samples

        problem = expert_problem(self.system, self.design, self.attrs.get("expert"))

        idx = np.arange(self.n_samples) if indices is None else np.asarray(indices, dtype=np.int64)
        out = np.zeros(idx.size, dtype=bool)
        for s in range(0, idx.size, batch):
            j = idx[s: s + batch]
            out[s: s + batch] = verify_samples(self.system, self.design, self.x0[j], self.p[j], self.X[j],
                                               self.U[j], self.V[j], self.cost[j], problem=problem)
        return out


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Open ``DIR`` written by ``seqampc generate`` (lazy; only committed rows are visible)."""
    return Dataset(path)


def require_complete(path: str | os.PathLike, option: str, allow: bool = False) -> None:
    """Refuse (one :class:`SeqampcError` line) a dataset whose writer has not finished it: ``attrs["complete"]`` is
    False (a ``seqampc generate`` still running, stopped by its attempt budget, interrupted or failed) or another
    process holds its writer's lock (:mod:`seqampc.utils.lock`). ``allow`` (``--allow-incomplete``) lets it
    through. Datasets written before ``complete`` was recorded pass; an unreadable one is left to the reader
    (which names the damage)."""
    from seqampc.utils.lock import is_locked

    if allow:
        return
    p = Path(path)
    try:
        rec = record.DatasetArtefact.open(p)
    except SeqampcError:
        return  # unreadable or not a dataset: the reader names what is wrong
    writing = is_locked(p)
    if rec.complete is not False and not writing:  # None: written before `complete` was recorded
        return
    attrs = rec.attrs
    n, target = attrs.get("n_samples", "?"), attrs.get("target_samples", "?")
    why = "being written by another process now" if writing else "its `seqampc generate` stopped before the end"
    raise SeqampcError(f"{option} {p} is incomplete ({n} of {target} samples; {why}): finish it by rerunning that "
                       f"`seqampc generate` command, or pass --allow-incomplete to use the {n} samples it holds")


def check_compatible(a: Dataset, b: Dataset) -> None:
    """Raise :class:`SeqampcError` unless ``a`` and ``b`` come from the same system config and design."""
    want = {k: a.attrs.get(k) for k in ("system", "system_hash", "design_hash")}
    if a.attrs.get("system_hash") != b.attrs.get("system_hash"):
        want["system_config"] = a.attrs.get("system_config")  # so the one line names the differing fields
    require_same("dataset", want, b.attrs, f"dataset {b.path}", f"regenerate it or {a.path} with the other's system "
                 f"config and robust design")
