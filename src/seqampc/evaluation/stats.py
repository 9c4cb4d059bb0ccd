"""Interval estimates used by every reported number (percentages with Wilson intervals, means with t-ish CIs)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["mean_ci", "pct", "put_pct", "wilson"]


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
