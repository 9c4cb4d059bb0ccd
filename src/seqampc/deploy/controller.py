"""The deployed safe controller: an exported policy runner plus the compiled single-state safety step."""

from __future__ import annotations

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.safety.wrapper import FilterStep

__all__ = ["DeployedController"]


class DeployedController:
    """``reset(V_init)`` with a safe candidate, then ``u = ctrl(x, p)`` every sampling period.

    Like :class:`seqampc.safety.SafeController` (the same arguments, in the same order), on the deployment path:
    ``filt`` is a :class:`~seqampc.deploy.CompiledFilter` and ``propose(x, p) -> V [N, nu]`` a runner
    (:class:`~seqampc.deploy.OnnxPolicy`, :class:`~seqampc.deploy.TorchScriptPolicy`, or any callable). A runner
    that raises or returns the wrong shape proposes NaN (inadmissible). The candidate is kept between calls
    (``candidate``); ``accepted`` tells whether the last proposal was applied, and :attr:`last` rebuilds the full
    :class:`~seqampc.safety.FilterStep` on demand.
    """

    def __init__(self, filt, propose) -> None:
        if not hasattr(filt, "raw"):
            raise SeqampcError(f"DeployedController(filt, propose): filt must be a CompiledFilter "
                               f"(deploy.compile_filter), got {type(filt).__name__}; the filter comes first, then "
                               f"the policy runner, as in SafeController")
        self.filter, self.propose = filt, propose
        s = filt.system
        self.N, self.nu, self.nx = filt.N, s.nu, s.nx
        self.candidate: np.ndarray | None = None
        self.accepted: bool | None = None
        self._last_raw: list | None = None
        self._nan = np.full((self.N, self.nu), np.nan)

    def reset(self, V_init) -> None:
        V_init = np.asarray(V_init, dtype=float)
        if V_init.shape != (self.N, self.nu):
            raise SeqampcError(f"the initial candidate must have shape ({self.N}, {self.nu}); got {V_init.shape}")
        self.candidate = np.array(V_init)
        self.accepted, self._last_raw = None, None

    def __call__(self, x, p=None) -> np.ndarray:
        if self.candidate is None:
            raise SeqampcError("DeployedController needs a safe initial candidate: call reset(V_init) first "
                               "(e.g. an expert solution at the initial state)")
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nx,):
            raise SeqampcError(f"x must have shape ({self.nx},); got {x.shape}")
        try:
            proposal = np.asarray(self.propose(x, p), dtype=float)
            if proposal.shape != (self.N, self.nu):
                proposal = self._nan
        except Exception:  # noqa: BLE001 - a crashing policy is just an inadmissible proposal
            proposal = self._nan
        bound = self.filter.cost_bound(None if self._last_raw is None else self.last)
        out = self.filter.raw(x, self.candidate, proposal, p, bound)
        self._last_raw = [np.array(o) for o in out]
        self.candidate = self._last_raw[1]
        self.accepted = bool(self._last_raw[2].item() != 0)
        return self._last_raw[0].reshape(self.nu)

    @property
    def last(self) -> FilterStep | None:
        """The last step as a :class:`~seqampc.safety.FilterStep` (None before the first call)."""
        if self._last_raw is None:
            return None
        from seqampc.deploy.filter import step_from_raw

        return step_from_raw(self._last_raw, self.nu)
