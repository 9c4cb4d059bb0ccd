"""Names, dtypes and shapes of the on-disk dataset format (:mod:`seqampc.data.storage` describes the layout), shared
by its reader (:mod:`seqampc.data.storage`) and its writer (:mod:`seqampc.data.writer`).

The attributes that make a dataset's identity and manifest are its record's (:mod:`seqampc.artefacts.dataset`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from seqampc.artefacts import dataset as record
from seqampc.errors import SeqampcError
from seqampc.utils.identity import design_content_hash

__all__ = ["FORMAT", "FORMAT_VERSION", "IDENTITY_KEYS", "MANIFEST_KEYS", "OPTIONAL_ARRAYS", "OPTIONAL_IDENTITY_KEYS",
           "REJECTED_ARRAYS", "SAMPLE_ARRAYS", "design_hash", "trailing_shapes"]

FORMAT = record.FORMAT
FORMAT_VERSION = record.SCHEMA
SAMPLE_ARRAYS = ("x0", "p", "U", "V", "X", "cost", "status", "iterations", "solve_time")
REJECTED_ARRAYS = ("x0", "p", "status", "iterations", "solve_time")
OPTIONAL_ARRAYS = ("round", "origin", "stage")
"""Per-sample arrays a dataset may have (named in ``attrs["optional_arrays"]``): ``round`` [M] int16; ``origin`` [M]
int32 and ``stage`` [M] int16 (augmented datasets)."""
_DTYPES = {"status": "int8", "iterations": "int32", "round": "int16", "origin": "int32", "stage": "int16"}
IDENTITY_KEYS = record.IDENTITY_KEYS
"""Attributes that define a dataset's content: a rerun must match all of them to continue it
(:data:`seqampc.artefacts.dataset.IDENTITY_KEYS`)."""
MANIFEST_KEYS = record.MANIFEST_KEYS
"""Attributes a dataset's manifest (:meth:`Dataset.manifest`) copies, with ``n_samples``, into its hash."""
OPTIONAL_IDENTITY_KEYS = record.OPTIONAL_KEYS
"""Identity attributes only some datasets have (``labels``: datasets of given states; ``augment``: tube-augmented
datasets); a dataset without one is compared as None, and its manifest (and so its hash) leaves the key out
(:data:`seqampc.artefacts.dataset.OPTIONAL_KEYS`)."""


design_hash = design_content_hash
"""Hash of a design dict (``RobustDesign.to_dict()``) without its timings (16 hex digits): the ``design_hash``
of a dataset (:func:`seqampc.utils.identity.design_content_hash`)."""


def trailing_shapes(nx: int, nu: int, n_p: int, N: int) -> dict[str, tuple[int, ...]]:
    """Per-sample shape of every sample array."""
    return {"x0": (nx,), "p": (n_p,), "U": (N, nu), "V": (N, nu), "X": (N + 1, nx), "cost": (), "status": (),
            "iterations": (), "solve_time": (), "round": (), "origin": (), "stage": ()}


def _rows_per_chunk(shapes: dict) -> int:
    """Zarr chunk length along samples: about 1 MiB of the largest array (``X``), between 256 and 16384 rows."""
    row = 8 * int(np.prod(shapes["X"]))
    return int(np.clip(2**20 // max(row, 1), 256, 16384))


def _one_line(exc: BaseException, limit: int = 200) -> str:
    """``Type: message`` of an exception on one line (whitespace collapsed, cut at ``limit`` characters)."""
    msg = " ".join(f"{type(exc).__name__}: {exc}".split())
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


def _open_group(path: Path, mode: str):
    import zarr

    try:
        return zarr.open_group(str(path), mode=mode)
    except Exception as exc:  # noqa: BLE001 -- any failure to parse the group metadata is a bad file
        raise SeqampcError(f"{path}/zarr.json is not a readable seqampc dataset ({_one_line(exc)}); delete {path} "
                           f"and rerun the `seqampc generate` command that created it") from None
