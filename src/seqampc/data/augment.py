"""Tube-guided data augmentation (Tagliabue & How): extra training states inside the tube around each stored
nominal trajectory, labelled with the stored decisions, kept only where the independent check passes.

For each stored sample ``(x_0, p, X = z_0..z_N, V = v_0..v_{N-1})`` of a source dataset and each of ``copies``
copies, :func:`augment` draws a stage ``k`` (``stages="0"``: ``k = 0``; ``"all"``: uniform over ``0..N-1``) and a
perturbation ``delta`` uniformly in the scaled tube ``{delta : ||delta||_{P_delta} <= S r_k}`` of the design
(``P_delta`` the incremental metric, ``r_k = s_k`` the tube size of stage ``k`` for ``k >= 1`` and ``r_0 = s_1 =
w_bar``, the one-step tube: ``s_0 = 0``), and labels the state ``z_k + delta`` with the decisions
``v_k..v_{N-1}`` followed by ``k`` decisions of the terminal controller along the nominal continuation from
``z_N`` (``K_f(z) - K_delta z``, the :class:`~seqampc.design.tube.TubeProblem`'s shift applied ``k`` times). The
decisions are the label: the applied inputs ``u = K_delta x + v`` of the new rollout differ from the stored ones by
the feedback on the perturbation, so ``U``, ``X`` and ``cost`` are recomputed from the rollout. A perturbed sample
is kept only if it passes :func:`seqampc.data.verify.verify_samples` for the problem the source's expert solved
(its ``stage_margin``/``terminal_eta`` included, what :meth:`Dataset.verify` checks: ``check="expert"``) or for
the design's own problem (``check="design"``; the new dataset then records the expert without its margins).
For ``k >= 1`` the tube guarantees feasibility up to ``S = 1`` to first order (the tightening of stage ``k + j``
covers ``s_k`` contracted ``j`` times); for ``k = 0`` only the slack of the stored solution does, so
the kept share measures how much room the labels leave.

The output is a dataset in the format of ``seqampc generate`` (:mod:`seqampc.data.storage`) holding only the new
samples (train on ``--data SOURCE --data AUGMENTED``). Its identity is the source's (system, design, expert,
split) with ``seed`` and ``chunk_size`` of the augmentation and ``augment = {"source", "copies", "tube_scale",
"stages", "check", "source_expert"}`` (``source``: the source's manifest hash); two optional per-row arrays say
where each row came from: ``origin`` (the source row) and ``stage`` (``k``). ``status``, ``iterations`` and
``solve_time`` are those of the source row's expert solve. Every perturbed state that fails the check is kept in
``rejected/`` with status ``failed_check``, so ``counts`` says how many were tried and kept. Chunk ``i`` (source
rows ``[i C, (i + 1) C)``, ``C = chunk_rows``) draws from its own generator seeded by ``(seed, i)`` and is
committed whole, so a killed run continues after its last committed chunk with the same result.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.utils.lock import folder_lock

__all__ = ["STAGES", "AugmentConfig", "AugmentSummary", "augment", "augment_chunk", "augment_identity", "tube_radii"]

STAGES = ("0", "all")
CHECKS = ("expert", "design")


@dataclass(frozen=True)
class AugmentConfig:
    """What defines an augmented dataset besides its source (validated on construction)."""

    copies: int = 4
    """Perturbed states drawn per stored sample (each kept only if it passes the check)."""
    tube_scale: float = 0.5
    """Scale S in [0, 1] of the tube the perturbations are drawn from (0 reproduces the stored samples)."""
    seed: int = 0
    """Seed of the perturbations (one generator per chunk of source rows)."""
    stages: str = "0"
    """Where along the nominal trajectory: "0" (around x_0) or "all" (a stage k uniform in 0..N-1 per copy,
    labelled with the shifted decisions)."""
    check: str = "expert"
    """Problem the kept samples must satisfy: "expert" (the source expert's, margins included) or "design"."""
    chunk_rows: int = 1024
    """Source rows per committed chunk (part of the identity: it fixes which generator draws which row)."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self)
        for name, low in (("copies", 1), ("chunk_rows", 1), ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise SeqampcError(f"{name} must be an integer >= {low}; got {v!r}")
        if not (isinstance(self.tube_scale, (int, float)) and 0 <= self.tube_scale <= 1):
            raise SeqampcError(f"tube_scale must be in [0, 1]; got {self.tube_scale!r}")
        if self.stages not in STAGES:
            raise SeqampcError(f"stages must be one of {', '.join(STAGES)}; got {self.stages!r}")
        if self.check not in CHECKS:
            raise SeqampcError(f"check must be one of {', '.join(CHECKS)}; got {self.check!r}")


@dataclass(frozen=True)
class AugmentSummary:
    """What :func:`augment` returns (the counts are also the dataset's ``counts`` attribute)."""

    path: str
    """The augmented dataset."""
    source: str
    """The source dataset."""
    tried: int
    """Perturbed states drawn (``copies`` per source row)."""
    kept: int
    """Those that passed the check: the augmented dataset's rows."""
    new: int
    """Rows added by this call (0 when the dataset was already complete)."""
    wall_time: float
    """This call's wall time [s]."""

    @property
    def kept_share(self) -> float:
        return self.kept / max(1, self.tried)

    def line(self) -> str:
        return (f"{self.kept} augmented samples kept of {self.tried} perturbed states ({100 * self.kept_share:.1f}%) "
                f"from {self.source}; {self.new} new in {self.wall_time:.1f} s -> {self.path}")


def tube_radii(design) -> np.ndarray:
    """``r_k`` for ``k = 0..N-1``: the tube size ``s_k`` of stage ``k``, with ``r_0 = s_1`` (``s_0 = 0``)."""
    s = np.asarray(design.s, dtype=float)
    r = s[:-1].copy()
    r[0] = s[1]
    return r


def _terminal_continuation(tp, X, p, steps: int) -> np.ndarray:
    """Decisions ``[n, steps, nu]`` of the terminal controller along the nominal continuation from ``X[:, N]``."""
    with np.errstate(all="ignore"):
        out = tp.continuation(tp.numpy, X[:, -1, :], p, steps)
    return np.stack(out, axis=1) if out else np.zeros(X.shape[:1] + (0, tp.K_delta.shape[0]))


def augment_chunk(system, design, problem, cfg: AugmentConfig, index: int, rows: dict, first_row: int):
    """Perturb source rows ``rows`` (dict of ``x0, p, X, V, status, iterations, solve_time`` arrays; global row
    ``first_row`` first) with chunk ``index``'s generator -> ``(accepted, rejected, record)`` for
    :meth:`~seqampc.data.storage.DatasetWriter.commit`."""
    from seqampc.data.executors import STATUS_NAMES
    from seqampc.data.verify import verify_samples
    from seqampc.expert.feasibility import check_decisions

    rng = np.random.default_rng([cfg.seed, index, 0xA06])
    X, V, p = rows["X"], rows["V"], rows["p"]
    n, N, nx = X.shape[0], system.N, system.nx
    src = np.repeat(np.arange(n), cfg.copies)
    k = np.zeros(src.size, dtype=np.int64) if cfg.stages == "0" else rng.integers(0, N, size=src.size)
    y = rng.standard_normal((src.size, nx))
    y *= (cfg.tube_scale * tube_radii(design)[k] * rng.random(src.size) ** (1.0 / nx)
          / np.maximum(np.linalg.norm(y, axis=1), 1e-300))[:, None]
    L = np.linalg.cholesky(np.asarray(design.P_delta, dtype=float))  # ||d||_P = ||L^T d||: d = L^-T y
    delta = np.linalg.solve(L.T, y.T).T
    x0 = X[src, k] + delta
    if cfg.stages == "0":
        Vn = V[src]
    else:
        ext = np.concatenate([V, _terminal_continuation(problem, X, p, N - 1)], axis=1)  # [n, 2N-1, nu]
        Vn = ext[src[:, None], k[:, None] + np.arange(N)]
    pn = p[src]
    chk = check_decisions(system, design, x0, Vn, pn if system.n_p else None, problem=problem)
    ok = chk.feasible & verify_samples(system, design, x0, pn, chk.X, chk.U, Vn, chk.cost, problem=problem)
    keep = np.flatnonzero(ok)
    accepted = {"x0": x0[keep], "p": pn[keep], "U": chk.U[keep], "V": Vn[keep], "X": chk.X[keep],
                "cost": chk.cost[keep], "status": rows["status"][src[keep]],
                "iterations": rows["iterations"][src[keep]], "solve_time": rows["solve_time"][src[keep]],
                "origin": (first_row + src[keep]).astype(np.int32), "stage": k[keep].astype(np.int16)}
    bad = np.flatnonzero(~ok)
    rejected = {"x0": x0[bad], "p": pn[bad], "status": np.full(bad.size, STATUS_NAMES.index("failed_check"), np.int8),
                "iterations": np.zeros(bad.size, np.int32), "solve_time": np.zeros(bad.size)}
    record = {"index": int(index), "accepted": int(keep.size), "rejected": int(bad.size), "surplus": 0,
              "rejected_by_status": {"failed_check": int(bad.size)}}
    return accepted, rejected, record


def _describe(ds, cfg: AugmentConfig):
    """``(identity, meta)`` of the augmented dataset of source ``ds`` (see the module docstring)."""
    from seqampc.artefacts.dataset import augmented_identity
    from seqampc.utils.provenance import provenance

    a = ds.attrs
    identity = augmented_identity(ds, cfg)
    meta = {k: a[k] for k in ("system", "design", "status_names", "sizes")}
    meta.update(system_modules=a.get("system_modules") or [], optional_arrays=["origin", "stage"],
                provenance=provenance(cfg.seed), source_path=str(ds.path.resolve()))
    return identity, meta


def augment_identity(source, config: AugmentConfig | None = None, **fields) -> dict:
    """The identity of the dataset :func:`augment` writes from the dataset folder ``source`` (what its currency
    test, ``seqampc.artefacts.is_current("dataset", out, ...)``, compares)."""
    from seqampc.artefacts.dataset import augmented_identity
    from seqampc.data.storage import open_dataset

    return augmented_identity(open_dataset(source), config or AugmentConfig(**fields))


def augment(source, out, config: AugmentConfig | None = None, *, progress: bool = False,
            log: Callable[[str], None] | None = None, **fields) -> AugmentSummary:
    """Write (or continue) the tube-augmented dataset of ``source`` into ``out``; returns an
    :class:`AugmentSummary`. ``config`` (an :class:`AugmentConfig`) or its fields as keywords (``copies=4,
    tube_scale=0.5, seed=0, stages="0", check="expert"``); ``progress`` switches a tqdm bar over chunks; ``log``
    receives one-line messages (None: silent)."""
    from seqampc.data.storage import DatasetWriter, open_dataset
    from seqampc.data.verify import expert_problem

    if config is not None and fields:
        raise TypeError("pass an AugmentConfig or its fields, not both")
    cfg = config or AugmentConfig(**fields)
    say = log or (lambda m: None)
    t0 = time.perf_counter()
    if not Path(source).exists():
        raise SeqampcError(f"--data {source} does not exist; create it with `seqampc generate`")
    ds = open_dataset(source)
    if not ds.attrs.get("complete") or len(ds) == 0:
        raise SeqampcError(f"--data {source} is {'empty' if not len(ds) else 'incomplete'}; finish the "
                           f"`seqampc generate` command that creates it first")
    if Path(out).resolve() == ds.path.resolve():
        raise SeqampcError(f"--out {out} is the source dataset; choose another --out")
    ds.check_integrity()
    system, design = ds.system, ds.design
    identity, meta = _describe(ds, cfg)
    problem = expert_problem(system, design, identity["expert"])
    DatasetWriter.existing(out, identity)  # a foreign folder or another dataset: refused before a lock file is made
    with folder_lock(out, "--out"):  # one writer per folder (seqampc.utils.lock)
        return _augment(ds, out, source, cfg, identity, meta, problem, say, progress, t0)


def _augment(ds, out, source, cfg: AugmentConfig, identity: dict, meta: dict, problem, say, progress: bool,
             t0: float) -> AugmentSummary:
    """:func:`augment` with the lock of ``out`` held."""
    from tqdm import tqdm

    from seqampc.data.storage import DatasetWriter, trailing_shapes

    system, design = ds.system, ds.design
    writer = DatasetWriter(out, identity, meta, trailing_shapes(system.nx, system.nu, system.n_p, system.N))
    start = writer.n_samples
    C, M = cfg.chunk_rows, len(ds)
    n_chunks = -(-M // C)
    if writer.committed_chunks:
        say(f"{out}: continuing after chunk {writer.committed_chunks} of {n_chunks}")
    with tqdm(total=n_chunks, initial=writer.committed_chunks, unit="chunk", desc=f"{system.name}/augment",
              disable=not progress, dynamic_ncols=True) as bar:
        for i in range(writer.committed_chunks, n_chunks):
            s = slice(i * C, min(M, (i + 1) * C))
            rows = {k: np.asarray(getattr(ds, k)[s]) for k in ("x0", "p", "X", "V", "status", "iterations",
                                                                "solve_time")}
            accepted, rejected, record = augment_chunk(system, design, problem, cfg, i, rows, s.start)
            writer.commit(accepted, rejected, [record], {})
            bar.update(1)
    c = writer.counts
    writer.set_attrs(complete=True, target_samples=int(c["accepted"]))
    writer.finish()
    return AugmentSummary(path=str(out), source=str(source), tried=int(c["attempts"]), kept=int(c["accepted"]),
                          new=writer.n_samples - start, wall_time=time.perf_counter() - t0)
