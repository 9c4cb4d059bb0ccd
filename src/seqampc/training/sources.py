"""The data side of training: the splits a run reads (:func:`open_split`), the training subset
(:func:`subset_indices`), minibatches in memory or streamed from Zarr (:class:`Source`, :func:`splits`) and the
imitation loss over a split (:func:`mean_loss`).

The training subset (``fraction``) is the first ``ceil(fraction * M)`` indices of a permutation seeded by ``seed``
over all ``M`` rows (of a union: not per dataset), so smaller fractions are nested in larger ones. If both splits fit
in ``memory_limit_gb`` (float32 rows) they are loaded once (on the GPU when training there); otherwise they are
streamed from Zarr in blocks of ``stream_block`` rows rounded down to a whole number of minibatches (block order and
rows within a block shuffled per epoch). Either way an epoch is one pass over the subset.
"""

from __future__ import annotations

import math

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["Source", "imitation_loss", "mean_loss", "open_split", "splits", "subset_indices"]


def open_split(path, what: str):
    """The dataset ``path`` (a path, or a sequence of paths read as one: :func:`seqampc.data.open_union`), each
    part non-empty and every chunk of its rows decodable (a damaged file fails here, not mid-training)."""
    from seqampc.data.union import as_paths, open_union

    if path is None:
        raise SeqampcError(f"{what} dataset missing; pass --{what} DIR")
    ds = open_union(path, what)
    for part, p in zip(getattr(ds, "parts", [ds]), as_paths(path)):
        if len(part) == 0:
            raise SeqampcError(f"{what} dataset {p} is empty; (re)run `seqampc generate` for it")
    ds.check_integrity()
    return ds


def subset_indices(M: int, fraction: float, seed: int) -> np.ndarray:
    """Sorted indices of the ``fraction`` subset: a prefix of a seeded permutation (nested across fractions)."""
    n = max(1, math.ceil(fraction * M - 1e-9))
    if n >= M:
        return np.arange(M)
    return np.sort(np.random.default_rng([seed, 0x5EB]).permutation(M)[:n])


class Source:
    """Minibatches ``(x, p, y)`` of one split (float32 tensors on ``device``), in memory or streamed."""

    def __init__(self, ds, idx: np.ndarray, target: str, device, in_memory: bool, block: int) -> None:
        self.ds, self.idx, self.key, self.device, self.in_memory, self.block = ds, idx, target, device, in_memory, block
        self.n = int(idx.size)
        self.n_p = ds.p.shape[1]
        if in_memory:
            self.tensors = self._read(idx)

    def _read(self, idx: np.ndarray):
        import torch

        full = idx.size == len(self.ds) and idx.size and idx[0] == 0 and idx[-1] == idx.size - 1
        sel = slice(None) if full else idx
        arrs = [np.asarray(self.ds.x0[sel]), np.asarray(self.ds.p[sel]), np.asarray(getattr(self.ds, self.key)[sel])]
        return [torch.as_tensor(a, dtype=torch.float32).to(self.device) for a in arrs]

    def _blocks(self, gen):
        import torch

        if self.in_memory:
            yield self.tensors
            return
        starts = list(range(0, self.n, self.block))
        if gen is not None:
            starts = [starts[i] for i in torch.randperm(len(starts), generator=gen).tolist()]
        for s in starts:
            yield self._read(self.idx[s: s + self.block])

    def batches(self, batch_size: int, gen=None):
        """Yield ``(x, p or None, y)``; shuffled with ``gen`` (a CPU torch.Generator), in order without."""
        import torch

        for x, p, y in self._blocks(gen):
            n = x.shape[0]
            order = torch.randperm(n, generator=gen).to(x.device) if gen is not None else None
            for s in range(0, n, batch_size):
                j = order[s: s + batch_size] if order is not None else slice(s, s + batch_size)
                yield x[j], (p[j] if self.n_p else None), y[j]

    def moments(self):
        """Streaming input/target moments of this split (for the normalisation; float64)."""
        import torch

        from seqampc.policies.normalize import RunningMoments

        mi = RunningMoments(self.ds.x0.shape[1] + self.n_p)
        mo = RunningMoments(self.ds.U.shape[2])
        for x, p, y in self._blocks(None):
            z = x if not self.n_p else torch.cat([x, p], dim=1)
            mi.update(z.double().cpu().numpy())
            mo.update(y.double().cpu().numpy())
        return mi, mo


def imitation_loss(err, kind: str = "mse"):
    """The imitation loss of errors ``err [B, N, nu]`` (normalised target units) per sample ``[B]``: the mean
    over stages and inputs of ``err^2`` ("mse") or ``|err|`` ("mae")."""
    return (err.square() if kind == "mse" else err.abs()).mean(dim=(-1, -2))


def mean_loss(net, source: Source, batch_size: int, kind: str = "mse", penalty=None) -> tuple[float, dict]:
    """``(mean imitation loss, parts)`` of ``net`` on ``source`` (no gradient); ``parts`` (only with a
    ``penalty``): the mean penalty components and the share of proposals whose nominal rollout is feasible
    (``"feasible"``, :meth:`seqampc.training.feasibility.FeasibilityPenalty.parts`)."""
    import torch

    net.eval()
    total, n, sums = 0.0, 0, {}
    with torch.no_grad():
        for x, p, y in source.batches(max(batch_size, 4096)):
            out = net(x, p)
            total += float(imitation_loss((out - net.normalize_target(y)).double(), kind).sum())
            n += x.shape[0]
            if penalty is not None:
                parts = penalty.parts(x, net.denormalize(out), p, label=y)
                for k, v in parts.items():  # "feasible" is per sample, the components are batch means
                    add = float(v.double().sum()) if k == "feasible" else float(v) * x.shape[0]
                    sums[k] = sums.get(k, 0.0) + add
    return total / max(n, 1), {k: v / max(n, 1) for k, v in sums.items()}


def splits(cfg, tr_ds, va_ds, device):
    """``(train_src, val_src, in_memory)``: the ``fraction`` subset of ``tr_ds`` and all of ``va_ds``, in memory if
    both fit in ``memory_limit_gb`` (float32 rows), streamed from Zarr otherwise."""
    from seqampc import policies

    system = tr_ds.system
    key = policies.make_config(cfg.policy, **cfg.policy_config).target.upper()  # "V" or "U"
    idx_tr = subset_indices(len(tr_ds), cfg.fraction, cfg.seed)
    idx_va = np.arange(len(va_ds))
    row_bytes = 4 * (system.nx + system.n_p + system.N * system.nu)
    in_memory = (idx_tr.size + idx_va.size) * row_bytes <= cfg.memory_limit_gb * 2**30
    # streamed: blocks of a whole number of minibatches (at least one), so a large batch is never cut at a block
    # border; either way an epoch is one pass over the subset
    block = max(1, cfg.stream_block // cfg.batch_size) * cfg.batch_size
    train_src = Source(tr_ds, idx_tr, key, device, in_memory, block)
    val_src = Source(va_ds, idx_va, key, device, in_memory, block)
    return train_src, val_src, in_memory
