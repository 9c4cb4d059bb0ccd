"""Expert labels for given states: the generation machinery (workers, verification, Zarr, resume) on a fixed list.

:func:`label` solves the robust NMPC at each of ``n`` given states ``x0 [n, nx]`` (with scenarios ``p [n, n_p]``,
e.g. the obstacles of the rollout a state came from) and writes a dataset in the format of ``seqampc generate``
(:mod:`seqampc.data.storage`) plus a per-row ``round`` array (the DAgger round, ``>= 1``). Chunk ``i`` holds the
states ``[i * chunk_size, (i + 1) * chunk_size)`` (the last one may be shorter); each chunk is solved by the same
workers (:mod:`seqampc.data.executors`: process pool or Ray; the states travel in the task), re-verified by the
parent (:func:`seqampc.data.verify.verify_samples`), and committed strictly in order, a chunk that finished early
waiting in ``DIR/pending/``. A state the expert cannot solve, or whose solution fails the check, is recorded in
``rejected/`` with its status, as generation records it; nothing is dropped as surplus (every state is labelled
once).

The dataset's identity is the expert's (:func:`seqampc.data.dataset_identity`, ``split = "train"``) plus
``labels = {"states_hash", "n_states", "round"}``: a rerun with the same states continues where it stopped
(finished chunks are never solved again); other states are refused in one line.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable

import numpy as np

from seqampc.artefacts.dataset import labelled_identity
from seqampc.data.generate import (DEFAULT_CHUNK_SIZE, GenerationSummary, _concat, _describe, _expert_config,
                                   _positive_int, _split_chunk)
from seqampc.data.storage import DatasetWriter, trailing_shapes
from seqampc.utils.lock import folder_lock
from seqampc.data.verify import expert_problem
from seqampc.errors import SeqampcError
from seqampc.utils.identity import stable_hash

__all__ = ["label", "label_identity", "states_hash"]


def states_hash(x0: np.ndarray, p: np.ndarray) -> str:
    """16 hex digits of SHA-256 over the float64 bytes of ``x0`` and ``p`` (and their shapes)."""
    h = hashlib.sha256()
    for a in (x0, p):
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _states(system, x0, p) -> tuple[np.ndarray, np.ndarray]:
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != system.nx or x0.shape[0] == 0:
        raise SeqampcError(f"states to label must be a non-empty array [n, {system.nx}]; got shape {x0.shape}")
    n = x0.shape[0]
    p = np.zeros((n, 0)) if p is None and system.n_p == 0 else np.asarray(p, dtype=float)
    if p.shape != (n, system.n_p):
        raise SeqampcError(f"scenarios of the states to label must have shape ({n}, {system.n_p}); got {p.shape}")
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(p))):
        raise SeqampcError("states to label must be finite (drop NaN/inf rows first)")
    return x0, p


def label_identity(system, design, expert_config, x0, p, *, round: int, seed: int = 0,  # noqa: A002
                   chunk_size: int = DEFAULT_CHUNK_SIZE) -> dict:
    """The identity of the dataset :func:`label` writes for these arguments (``design`` resolved, not None)."""
    x0, p = _states(system, x0, p)
    _, identity, _ = _describe(system, design, expert_config, seed, "train", chunk_size)
    return labelled_identity(identity, states_hash(x0, p), x0.shape[0], round)


def label(system, x0, p, out, *, round: int = 1, seed: int = 0, chunk_size: int = DEFAULT_CHUNK_SIZE,  # noqa: A002
          workers: int | None = None, executor: str = "local", ray_address: str | None = None, expert_config=None,
          design=None, progress: bool = True,
          log: Callable[[str], None] | None = None) -> GenerationSummary:
    """Label the states ``x0 [n, nx]`` (scenarios ``p [n, n_p]``, None without) with the expert into ``out``.

    Args:
        round: stored in every row's ``round`` (``>= 1``; 0 is reserved for data of sampled starts).
        seed: recorded as the dataset's ``seed`` (the content depends on the states only).
        chunk_size, workers, executor, ray_address, expert_config, design, progress, log: as in
            :func:`seqampc.data.generate`.

    Returns a :class:`GenerationSummary` (``split`` "train"; ``samples`` accepted, ``rejected`` by status).
    """
    from seqampc.data.executors import make_executor

    x0, p = _states(system, x0, p)
    if isinstance(round, bool) or not isinstance(round, (int, np.integer)) or round < 1:
        raise SeqampcError(f"round must be an integer >= 1; got {round!r}")
    chunk_size = _positive_int("--chunk-size", chunk_size)
    say = log or (lambda m: None)
    d, identity, meta = _describe(system, design, expert_config, seed, "train", chunk_size)
    identity = labelled_identity(identity, states_hash(x0, p), x0.shape[0], round)
    meta["optional_arrays"] = ["round"]
    n_chunks = -(-x0.shape[0] // chunk_size)
    t0 = time.perf_counter()
    old = DatasetWriter.existing(out, identity)
    todo = old is None or int(old["committed_chunks"]) < n_chunks
    with folder_lock(out, "--out"):  # one writer per folder, as generate: a second labeller gets one line
        ex = make_executor(executor, workers, ray_address) if todo else None
        bar = None
        try:
            writer = DatasetWriter(out, identity, meta, trailing_shapes(system.nx, system.nu, system.n_p, system.N))
            start_n = writer.n_samples
            if writer.committed_chunks < n_chunks:
                from tqdm import tqdm

                bar = tqdm(total=n_chunks, initial=writer.committed_chunks, unit="chunk", desc=f"{system.name}/label",
                           disable=not progress, dynamic_ncols=True)
                _run(writer, ex, x0, p, identity, meta, d, system, int(round), n_chunks, bar, say,
                     _expert_config(expert_config))
            writer.set_attrs(complete=writer.committed_chunks >= n_chunks, target_samples=int(x0.shape[0]))
            writer.finish()
        finally:
            if bar is not None:
                bar.close()
            if ex is not None:
                ex.close()
        return GenerationSummary.of(writer, out, system, "train", start_n, t0, ex, executor)


def _run(writer, ex, x0, p, identity, meta, design, system, rnd: int, n_chunks: int, bar, say, expert) -> None:
    """Solve chunks ``committed_chunks .. n_chunks - 1`` (pending ones from disk first) and commit them in order."""
    C = identity["chunk_size"]

    def rows(i: int) -> slice:
        return slice(i * C, min(x0.shape[0], (i + 1) * C))

    def size(i: int) -> int:
        s = rows(i)
        return s.stop - s.start

    def matches(res: dict) -> bool:
        s = rows(int(res["index"]))
        return np.array_equal(res["x0"], x0[s]) and np.array_equal(res["p"], p[s])

    pending = {i: r for i, r in writer.load_pending(size, log=say).items() if i < n_chunks}
    for i in [i for i, r in pending.items() if not matches(r)]:
        say(f"pending chunk {i} holds other states than chunk {i} of the given ones (corrupt); labelling it again")
        writer.delete_pending(i)
        del pending[i]
    key = f"{stable_hash(identity['expert'], 8)}-{stable_hash(identity['system_config'], 8)}"  # as in generate
    base = {"key": f"{identity['system_hash']}-{identity['design_hash']}-{key}", "system_config": identity[
        "system_config"], "design": meta["design"], "expert": identity["expert"],
            "expert_config": expert, "seed": identity["seed"],
            "split": "train", "system_modules": meta["system_modules"]}
    problem = expert_problem(system, design, identity["expert"])
    inflight: dict = {}
    nxt = writer.committed_chunks
    try:
        while writer.committed_chunks < n_chunks:
            _commit_ready(writer, pending, n_chunks, system, design, problem, rnd)
            bar.update(writer.committed_chunks - bar.n)
            if writer.committed_chunks >= n_chunks:
                break
            while len(inflight) < 2 * max(1, ex.workers) and nxt < n_chunks:
                if nxt not in pending:
                    s = rows(nxt)
                    h = ex.submit({**base, "index": nxt, "size": size(nxt), "x0": x0[s].tolist(), "p": p[s].tolist()})
                    inflight[h] = nxt
                nxt += 1
            if not inflight:  # pragma: no cover - every chunk is committed, pending or in flight
                raise RuntimeError("labelling stalled")
            for h, res in ex.wait(set(inflight)):
                i = inflight.pop(h)
                if not matches(res):
                    raise SeqampcError(f"a worker returned chunk {i} with other states than it was given; run the "
                                       f"same seqampc version on every worker")
                pending[i] = res
                if i != writer.committed_chunks:
                    writer.save_pending(res)  # finished early: keep it safe until its turn
    finally:
        ex.cancel(list(inflight))


def _commit_ready(writer, pending: dict, n_chunks: int, system, design, problem, rnd: int) -> None:
    """Verify and commit the consecutive chunks from the commit point that are ready (all accepted rows kept)."""
    parts_a, parts_r, recs = [], [], []
    while writer.committed_chunks + len(recs) in pending:
        res = pending.pop(writer.committed_chunks + len(recs))
        a, r, rec = _split_chunk(system, design, res, int(res["x0"].shape[0]), problem)
        a["round"] = np.full(a["x0"].shape[0], rnd, dtype=np.int16)
        parts_a.append(a)
        parts_r.append(r)
        recs.append(rec)
    if not recs:
        return
    writer.commit(_concat(parts_a), _concat(parts_r), recs, {})
    for rec in recs:
        writer.delete_pending(rec["index"])
