"""Interval estimates used by every reported number (percentages with Wilson intervals, means with t-ish CIs)
and the two-level (seeds, test points) bootstrap of a difference between two policies."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["binary_outcomes", "bootstrap_difference", "mean_ci", "pct", "put_pct", "wilson"]


def wilson(k: int, n: int, z: float = 1.959964) -> list[float]:
    """Wilson score interval ``[lo, hi]`` in percent for ``k`` successes out of ``n`` (``[0, 100]`` for n = 0)."""
    if n <= 0:
        return [0.0, 100.0]
    ph = k / n
    den = 1 + z * z / n
    mid = (ph + z * z / (2 * n)) / den
    half = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else 100 * max(0.0, mid - half)
    hi = 100.0 if k == n else 100 * min(1.0, mid + half)
    return [min(lo, 100.0 * ph), max(hi, 100.0 * ph)]


def pct(mask) -> tuple[float, list[float]]:
    """``(percentage, wilson_ci95)`` of the true entries of a boolean array (nan for an empty one)."""
    m = np.asarray(mask, dtype=bool).ravel()
    n, k = m.size, int(m.sum())
    return (100.0 * k / n if n else float("nan")), wilson(k, n)


def put_pct(out: dict, key: str, mask) -> None:
    """``out[key], out[key + '_ci95'] = pct(mask)``."""
    out[key], out[key + "_ci95"] = pct(mask)


def mean_ci(values) -> dict:
    """``{"n", "mean", "mean_ci95", "median"}`` of the finite entries (normal approximation of the mean's CI)."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": float("nan"), "mean_ci95": [float("nan"), float("nan")], "median": float("nan")}
    m = float(v.mean())
    half = 1.959964 * float(v.std(ddof=1)) / math.sqrt(v.size) if v.size > 1 else float("nan")
    return {"n": int(v.size), "mean": m, "mean_ci95": [m - half, m + half], "median": float(np.median(v))}


def binary_outcomes(percent: float, n: int) -> np.ndarray:
    """The per-point outcomes behind a stored percentage: ``k = round(percent * n / 100)`` true entries out of
    ``n`` (their order does not matter to :func:`bootstrap_difference`)."""
    n = int(n)
    k = int(round(float(percent) * n / 100.0))
    if not (n >= 0 and 0 <= k <= n):
        raise ValueError(f"percentage {percent!r} of n = {n} is not a share of n outcomes")
    return np.arange(n) < k


def _seed_means(outcomes) -> list[tuple[np.ndarray, bool]]:
    """Per seed its finite outcomes and whether they are binary; seeds without any are dropped."""
    out = []
    for o in outcomes:
        a = np.asarray(o).ravel()
        binary = a.dtype == bool
        a = a.astype(float)
        a = a[np.isfinite(a)]
        if a.size:
            out.append((a, binary))
    return out


def _replicates(seeds: list[tuple[np.ndarray, bool]], n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``n_boot`` two-level bootstrap replicates of the seed mean of one policy (see :func:`bootstrap_difference`)."""
    k = len(seeds)
    pick = rng.integers(0, k, size=(n_boot, k))  # level 1: k seeds drawn with replacement, per replicate
    total = np.zeros(n_boot)
    for slot in range(k):  # level 2: each drawn seed's outcomes resampled, independently per slot
        for i, (a, binary) in enumerate(seeds):
            rows = np.flatnonzero(pick[:, slot] == i)
            if not rows.size:
                continue
            if binary:  # the mean of n resampled 0/1 outcomes is Binomial(n, k/n) / n: drawn as such
                m = rng.binomial(a.size, float(a.mean()), size=rows.size) / a.size
            else:
                m = np.empty(rows.size)
                for c in range(0, rows.size, 256):  # chunks keep the index array small
                    idx = rng.integers(0, a.size, size=(min(256, rows.size - c), a.size))
                    m[c:c + idx.shape[0]] = a[idx].mean(axis=1)
            total[rows] += m
    return total / k


def bootstrap_difference(a, b, *, n_boot: int = 2000, seed: int = 0, scale: float = 100.0) -> dict:
    """Difference ``b - a`` of a per-point metric between two policies, with a 95% interval over training seeds
    AND test points (two-level, "hierarchical", bootstrap).

    ``a``, ``b``: per policy one array per training seed, the per-point outcomes of that seed's evaluation (bool:
    a percentage metric, e.g. naive-safe per rollout; float: a mean metric, e.g. the cost ratio per rollout, NaN
    entries left out; a seed without finite entries is left out). A policy's estimate is the mean over its seeds
    of each seed's mean outcome (every seed weighs the same, as the report's mean over seeds), times ``scale``
    (100: percent).

    Interval: the 2.5 / 97.5 % percentiles of ``n_boot`` replicates of the difference. A replicate draws, for
    each policy independently, (1) as many seeds as it has, with replacement, and (2) for each drawn seed (each
    draw separately, so a seed drawn twice gets two resamples) as many of its outcomes as it has, with
    replacement; the replicate's estimate is the mean over the drawn seeds of their resampled means. Level 1
    carries the variation between training seeds, level 2 that between test points (rollouts). For 0/1 outcomes
    level 2 is drawn as ``Binomial(n, k/n) / n``, the same distribution as the mean of ``n`` resampled outcomes.
    With one seed level 1 does nothing: the interval then covers test points only (``n_seeds`` says so). The two
    policies are resampled independently even where they share test points (same evaluation seed), which can
    only widen the interval. Deterministic for a given ``seed`` (``numpy.random.default_rng``).

    Returns ``{"a", "b", "diff", "ci95": [lo, hi], "n_seeds": [k_a, k_b], "n": [pooled outcomes of a, of b],
    "n_boot", "seed"}`` (NaN values and ``[nan, nan]`` where a policy has no outcomes).
    """
    if not (isinstance(n_boot, int) and n_boot >= 100):
        raise ValueError(f"n_boot must be an integer >= 100; got {n_boot!r}")
    sa, sb = _seed_means(a), _seed_means(b)
    out = {"n_seeds": [len(sa), len(sb)], "n": [int(sum(x.size for x, _ in sa)), int(sum(x.size for x, _ in sb))],
           "n_boot": n_boot, "seed": seed}
    if not sa or not sb:
        nan = float("nan")
        return {"a": nan, "b": nan, "diff": nan, "ci95": [nan, nan]} | out
    ea = scale * float(np.mean([x.mean() for x, _ in sa]))
    eb = scale * float(np.mean([x.mean() for x, _ in sb]))
    rng = np.random.default_rng(seed)
    d = scale * (_replicates(sb, n_boot, rng) - _replicates(sa, n_boot, rng))
    lo, hi = np.percentile(d, [2.5, 97.5])
    return {"a": ea, "b": eb, "diff": eb - ea, "ci95": [float(lo), float(hi)]} | out
