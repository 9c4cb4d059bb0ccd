"""The math namespaces a model definition is written against (``ops.sin``, ``ops.sqrt``, ...).

A :class:`~seqampc.systems.base.System` writes its model once over lists of scalar components and one of these
namespaces; :data:`NUMPY` evaluates it batched over arrays, :data:`CASADI` symbolically (``SX``/``MX``) and
:data:`TORCH` batched and differentiable (torch is imported on first use, so the core runs without it).
``Ops.available`` lists the functions a model may use.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["CASADI", "NUMPY", "TORCH", "CasadiOps", "Ops"]


class Ops:
    """A math namespace: the functions a model definition may use. One instance per back-end."""

    name: str = "abstract"

    def __getattr__(self, item: str) -> Any:  # pragma: no cover - only hit by a typo in a model
        raise AttributeError(f"ops.{item} is not available to model definitions; use one of {self.available}")

    available = ("sin", "cos", "tan", "atan", "atan2", "sqrt", "exp", "tanh", "fmin", "fmax", "clip", "square")


class _NumpyOps(Ops):
    name = "numpy"
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    atan = staticmethod(np.arctan)
    atan2 = staticmethod(np.arctan2)
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    tanh = staticmethod(np.tanh)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)
    square = staticmethod(np.square)

    @staticmethod
    def clip(a, lo, hi):
        return np.minimum(np.maximum(a, lo), hi)


class _CasadiOps(Ops):
    name = "casadi"
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    tan = staticmethod(ca.tan)
    atan = staticmethod(ca.atan)
    atan2 = staticmethod(ca.atan2)
    sqrt = staticmethod(ca.sqrt)
    exp = staticmethod(ca.exp)
    tanh = staticmethod(ca.tanh)
    fmin = staticmethod(ca.fmin)
    fmax = staticmethod(ca.fmax)

    @staticmethod
    def square(a):
        return a * a

    @staticmethod
    def clip(a, lo, hi):
        return ca.fmin(ca.fmax(a, lo), hi)


class _TorchOps(Ops):
    """PyTorch functions; imported lazily so the core works without touching torch."""

    name = "torch"

    def __init__(self) -> None:
        self._torch = None

    @property
    def t(self):
        if self._torch is None:
            import torch

            self._torch = torch
        return self._torch

    def _as(self, a, like=None):
        torch = self.t
        if isinstance(a, torch.Tensor):
            return a
        dtype = like.dtype if isinstance(like, torch.Tensor) else torch.get_default_dtype()
        device = like.device if isinstance(like, torch.Tensor) else None
        return torch.as_tensor(a, dtype=dtype, device=device)

    def sin(self, a):
        return self.t.sin(self._as(a))

    def cos(self, a):
        return self.t.cos(self._as(a))

    def tan(self, a):
        return self.t.tan(self._as(a))

    def atan(self, a):
        return self.t.atan(self._as(a))

    def atan2(self, a, b):
        a = self._as(a, b)
        return self.t.atan2(a, self._as(b, a))

    def sqrt(self, a):
        return self.t.sqrt(self._as(a))

    def exp(self, a):
        return self.t.exp(self._as(a))

    def tanh(self, a):
        return self.t.tanh(self._as(a))

    def square(self, a):
        return a * a

    def fmin(self, a, b):
        a = self._as(a, b)
        return self.t.minimum(a, self._as(b, a))

    def fmax(self, a, b):
        a = self._as(a, b)
        return self.t.maximum(a, self._as(b, a))

    def clip(self, a, lo, hi):
        return self.fmin(self.fmax(a, lo), hi)


CasadiOps = _CasadiOps
"""The CasADi math namespace's class (public so a caller can derive a variant, e.g. a NaN-propagating one)."""

NUMPY = _NumpyOps()
CASADI = _CasadiOps()
TORCH = _TorchOps()
