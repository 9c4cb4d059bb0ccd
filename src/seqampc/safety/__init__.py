"""Safety wrapper (Algorithm 1 of the paper): whatever a policy proposes, the applied inputs are safe.

* :class:`SafetyFilter` -- the batched check-and-select step on decision sequences ``V`` (NumPy).
* :class:`SafeController` -- a stateful single-system controller for deployment (``reset`` / ``__call__``).
"""

from seqampc.safety.wrapper import FilterStep, SafeController, SafetyFilter, initial_candidate

__all__ = ["FilterStep", "SafeController", "SafetyFilter", "initial_candidate"]
