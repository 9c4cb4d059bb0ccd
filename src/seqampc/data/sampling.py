"""Seeded sampling of generation chunks: which scenarios and initial states chunk ``i`` of a run attempts.

Work is split into chunks of ``chunk_size`` *attempts*. Chunk ``i`` of split ``split`` draws from its own
stream ``np.random.default_rng(SeedSequence(seed, spawn_key=(SPLITS[split], i)))``, so its content depends only
on ``(seed, split, i, chunk_size)`` and the system config, never on how many workers run or in which order
chunks finish. Different splits use different spawn keys, so train/val/test streams are independent (disjoint
with probability one: the samplers draw continuous values).

Samplers are the system's own (``System.sample_scenarios`` and ``System.sample_initial_states``): the
quadcopter's uniform box of Hose et al. (``sample_box``), the vehicles' start window ``start +- start_window``
with obstacle centres uniform in the arena (each active with ``obstacle_active_prob``, or as many as a draw from
``obstacle_counts``; inactive ones parked outside) and the target.
"""

from __future__ import annotations

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System

__all__ = ["SPLITS", "check_seed", "check_split", "chunk_rng", "sample_chunk"]

SPLITS = {"train": 0, "val": 1, "test": 2}
"""Split name -> first spawn-key entry of its streams."""


def check_split(split: str) -> int:
    if split not in SPLITS:
        raise SeqampcError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return SPLITS[split]


def check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SeqampcError(f"seed must be a non-negative integer; got {seed!r}")
    return int(seed)


def chunk_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The generator of chunk ``index`` of ``split`` in a run with ``seed``."""
    ss = np.random.SeedSequence(check_seed(seed), spawn_key=(check_split(split), int(index)))
    return np.random.default_rng(ss)


def sample_chunk(system: System, seed: int, split: str, index: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The attempts of one chunk: ``x0 [size, nx]`` and scenarios ``p [size, n_p]`` (``n_p`` may be 0).

    Scenarios are drawn first, then initial states (which may depend on the scenario), from the chunk's stream.
    """
    rng = chunk_rng(seed, split, index)
    p = np.asarray(system.sample_scenarios(rng, size), dtype=float).reshape(size, system.n_p)
    x0 = np.asarray(system.sample_initial_states(rng, size, p if system.n_p else None), dtype=float)
    return x0.reshape(size, system.nx), p
