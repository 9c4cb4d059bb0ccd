"""The deployed safe controller: an exported policy runner plus the compiled single-state safety step."""

from __future__ import annotations

from seqampc.deploy.filter import CompiledFilter
from seqampc.safety.wrapper import SafeController

__all__ = ["DeployedController"]


class DeployedController(SafeController):
    """``reset(V_init)`` with a safe candidate, then ``u = ctrl(x, p)`` every sampling period.

    :class:`seqampc.safety.SafeController`'s loop (the same arguments, in the same order) on the deployment path:
    ``filt`` is a :class:`~seqampc.deploy.CompiledFilter` (one state; it keeps the candidate and the cost gate's
    memory) and ``propose(x, p) -> V [N, nu]`` a runner (:class:`~seqampc.deploy.OnnxPolicy`,
    :class:`~seqampc.deploy.TorchScriptPolicy`, or any callable). A runner that raises or returns the wrong shape
    proposes NaN (inadmissible). ``candidate`` is the filter's candidate, ``accepted`` whether the last proposal
    was applied, and ``last`` the last :class:`~seqampc.safety.FilterStep`.
    """

    _filter_types = (CompiledFilter,)
    _filter_hint = "a CompiledFilter (deploy.compile_filter)"
