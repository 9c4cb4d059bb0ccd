"""Datasets of verified expert demonstrations: seeded sampling, parallel generation, Zarr storage, loading.

>>> from seqampc import data, systems
>>> s = systems.make("kinematic_vehicle")
>>> data.generate(s, 100, "runs/kin-train", workers=2)            # doctest: +SKIP
>>> ds = data.open_dataset("runs/kin-train")                      # doctest: +SKIP
>>> ds.U[:10].shape, ds.system.name, ds.attrs["split"]            # doctest: +SKIP
((10, 40, 2), 'kinematic_vehicle', 'train')
>>> data.check_compatible(ds, data.open_dataset("runs/kin-val"))  # doctest: +SKIP

Format: :mod:`seqampc.data.storage`; determinism: :mod:`seqampc.data.sampling`; process model:
:mod:`seqampc.data.executors`; the generation loop: :mod:`seqampc.data.generate`.
"""

from seqampc.data.augment import AugmentConfig, AugmentSummary, augment
from seqampc.data.executors import STATUS_NAMES, make_executor, solve_chunk
from seqampc.data.generate import (
    DEFAULT_CHUNK_SIZE,
    AttemptBudget,
    GenerationSummary,
    dataset_identity,
    generate,
    is_current,
)
from seqampc.data.sampling import SPLITS, chunk_rng, sample_chunk
from seqampc.data.storage import FORMAT, FORMAT_VERSION, Dataset, check_compatible, design_hash, open_dataset
from seqampc.data.union import DatasetUnion, open_union
from seqampc.data.verify import verify_samples

__all__ = [
           "AttemptBudget",
           "AugmentConfig",
           "AugmentSummary",
           "DEFAULT_CHUNK_SIZE",
           "FORMAT",
           "FORMAT_VERSION",
           "SPLITS",
           "STATUS_NAMES",
           "Dataset",
           "DatasetUnion",
           "GenerationSummary",
           "augment",
           "check_compatible",
           "chunk_rng",
           "dataset_identity",
           "design_hash",
           "generate",
           "is_current",
           "make_executor",
           "open_dataset",
           "open_union",
           "sample_chunk",
           "solve_chunk",
           "verify_samples",
]
