"""Input and output normalisation, fitted on the training split and stored in the checkpoint.

* input ``z = [x, p]`` (``n_in = nx + n_p``): per-component mean and standard deviation;
* output (the target, ``v`` or ``u``): per input component (``nu``), pooled over the ``N`` horizon steps, so the
  same statistics serve the MLP (which outputs all steps at once) and the RNN (whose shared head outputs one
  step at a time).

A component with (near) zero spread in the training data (e.g. a scenario parameter that never changes) gets
``std = 1`` so it is centred but not blown up. Statistics are accumulated in float64 (streamable in chunks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Normalization", "RunningMoments"]

_MIN_STD = 1e-9


class RunningMoments:
    """Streaming per-component mean/variance in float64 (sums; exact enough for datasets up to ~1e9 rows)."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.s1 = np.zeros(dim)
        self.s2 = np.zeros(dim)

    def update(self, a: np.ndarray) -> None:
        a = np.asarray(a, dtype=np.float64).reshape(-1, self.s1.size)
        self.n += a.shape[0]
        self.s1 += a.sum(0)
        self.s2 += np.square(a).sum(0)

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        n = max(self.n, 1)
        mean = self.s1 / n
        var = np.maximum(self.s2 / n - mean**2, 0.0)
        std = np.sqrt(var)
        return mean, np.where(std < _MIN_STD * np.maximum(1.0, np.abs(mean)), 1.0, std)


@dataclass(frozen=True)
class Normalization:
    """``in_mean, in_std [n_in]`` and ``out_mean, out_std [nu]`` (NumPy float64)."""

    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray

    @staticmethod
    def identity(n_in: int, nu: int) -> Normalization:
        return Normalization(np.zeros(n_in), np.ones(n_in), np.zeros(nu), np.ones(nu))

    @staticmethod
    def fit(z: np.ndarray, Y: np.ndarray) -> Normalization:
        """Fit on inputs ``z [M, n_in]`` and targets ``Y [M, N, nu]``."""
        mi, mo = RunningMoments(z.shape[-1]), RunningMoments(Y.shape[-1])
        mi.update(z)
        mo.update(Y)
        return Normalization.from_moments(mi, mo)

    @staticmethod
    def from_moments(mi: RunningMoments, mo: RunningMoments) -> Normalization:
        a, b = mi.mean_std()
        c, d = mo.mean_std()
        return Normalization(a, b, c, d)

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k), dtype=float).tolist() for k in ("in_mean", "in_std", "out_mean", "out_std")}

    @staticmethod
    def from_dict(d: dict) -> Normalization:
        return Normalization(*(np.asarray(d[k], dtype=float) for k in ("in_mean", "in_std", "out_mean", "out_std")))
