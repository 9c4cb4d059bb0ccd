"""Safety wrapper (Algorithm 1 of the paper): whatever a policy proposes, the applied inputs are safe.

* :class:`SafetyFilter` -- the batched check-and-select step on decision sequences ``V`` (NumPy); it keeps its
  episode's candidate and cost-gate memory (``reset`` / ``step``).
* :class:`SafeController` -- the controller loop around a filter and a proposal function (``reset`` /
  ``__call__``); the deployed controller and the evaluation's closed loop run it too.
* :mod:`seqampc.safety.gates` -- the cost gates (:class:`Gate`, :data:`GATES`, :func:`make_gate`,
  :func:`register_gate`), each written once for the NumPy and the compiled filter.
* :mod:`seqampc.safety.repair` -- the repair step before the check (:class:`RepairConfig`: ``k`` Gauss-Newton
  iterations on the tightened OCP from the proposal; ``SafetyFilter(..., repair=)``, ``compile_filter(...,
  repair=)``).
"""

from seqampc.safety.gates import GATES, Gate, make_gate, register_gate
from seqampc.safety.repair import RepairConfig
from seqampc.safety.wrapper import FilterStep, SafeController, SafetyFilter, initial_candidate

__all__ = ["GATES", "FilterStep", "Gate", "RepairConfig", "SafeController", "SafetyFilter", "initial_candidate",
           "make_gate", "register_gate"]
