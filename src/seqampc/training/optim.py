"""Adam without the ~1 s import of ``torch._dynamo``: :func:`adam`.

PyTorch 2.13 imports ``torch._dynamo`` (and sympy, about as long as importing torch itself) the first time an
optimizer is used, although nothing is compiled: ``Optimizer.add_param_group``, ``zero_grad``, ``state_dict``
and ``load_state_dict`` are wrapped by ``torch._disable_dynamo``, which imports it on the first call, and
``step`` by ``_use_grad_for_differentiable``, which imports it on every call to insert graph breaks for
``torch.compile``. seqampc never compiles, so :func:`adam` returns a ``torch.optim.Adam`` whose methods run the
undecorated functions: the same arithmetic, step for step (tested bitwise against ``torch.optim.Adam``), without
the import. If ``torch._dynamo`` is already loaded (something compiles in this process) or torch's wrappers
are not the ones this was written for, :func:`adam` is plain ``torch.optim.Adam``.
"""

from __future__ import annotations

import sys

__all__ = ["adam"]

_DECORATED = ("add_param_group", "zero_grad", "state_dict", "load_state_dict")


def _eager_adam_class():
    """A ``torch.optim.Adam`` subclass without the dynamo wrappers, or ``None`` where torch differs."""
    import torch

    Adam = torch.optim.Adam
    raw_step = getattr(Adam.step, "__wrapped__", None)
    if raw_step is None or Adam.step.__code__.co_name != "_use_grad":
        return None
    undecorated = {}
    for name in _DECORATED:
        wrapper = getattr(torch.optim.Optimizer, name)
        fn = getattr(wrapper, "__wrapped__", None)
        if fn is None or not wrapper.__code__.co_filename.endswith("_compile.py"):
            return None
        undecorated[name] = fn

    class EagerAdam(Adam):
        """``torch.optim.Adam`` with its undecorated methods (no ``torch._dynamo`` import; never compiled)."""

        def step(self, closure=None):
            if self.defaults.get("differentiable"):
                return Adam.step(self, closure)
            with torch.no_grad():
                return raw_step(self, closure)

    for name, fn in undecorated.items():
        setattr(EagerAdam, name, fn)
    return EagerAdam


def adam(params, **kwargs):
    """``torch.optim.Adam(params, **kwargs)``, without importing ``torch._dynamo`` where that is possible."""
    import torch

    cls = None if "torch._dynamo" in sys.modules else _eager_adam_class()
    return (cls or torch.optim.Adam)(params, **kwargs)
