"""What both policy networks share: the policy input, normalisation buffers, ``K_delta``, the target.

A network maps the policy input ``z = [x, p]`` (state, plus the scenario parameters for the vehicles) to a
sequence ``[B, N, nu]``. ``forward`` works in *normalised* target units (the imitation loss is measured there);
:meth:`PolicyNet.target` returns physical units.

**Target** (config field ``target``): ``"v"`` (default) predicts the decision inputs ``v = u - K_delta x`` stored
as ``V`` in the datasets; ``"u"`` predicts the applied inputs ``U``. ``v`` is the default because the tube-based
expert optimises ``v`` around the pre-stabilising feedback ``u = K_delta x + v``: ``v`` is smoother and smaller
than ``u``, and an error in ``v`` is damped by the feedback along the rollout instead of accumulating. The
safety check needs applied inputs, so :class:`seqampc.policies.Policy` turns ``v`` into ``u`` by rolling
``u_k = K_delta x_k + v_k`` out on the nominal model (see there).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from seqampc.errors import SeqampcError
from seqampc.policies.normalize import Normalization

__all__ = ["TARGETS", "PolicyNet", "check_choice"]

TARGETS = ("v", "u")


def check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise SeqampcError(f"{name} must be one of {', '.join(map(str, choices))}; got {value!r}")


class PolicyNet(nn.Module):
    """Base class: buffers ``in_mean, in_std [n_in]``, ``out_mean, out_std [nu]``, ``K_delta [nu, nx]``."""

    kind = "abstract"

    def __init__(self, system, config) -> None:
        super().__init__()
        self.system = system
        self.config = config
        self.nx, self.nu, self.n_p, self.N = system.nx, system.nu, system.n_p, system.N
        self.n_in = self.nx + self.n_p
        self.register_buffer("in_mean", torch.zeros(self.n_in))
        self.register_buffer("in_std", torch.ones(self.n_in))
        self.register_buffer("out_mean", torch.zeros(self.nu))
        self.register_buffer("out_std", torch.ones(self.nu))
        self.register_buffer("K_delta", torch.zeros(self.nu, self.nx))

    # --- setup ----------------------------------------------------------------------------------------------
    def set_normalization(self, norm: Normalization) -> None:
        for k in ("in_mean", "in_std", "out_mean", "out_std"):
            buf = getattr(self, k)
            buf.copy_(torch.as_tensor(np.asarray(getattr(norm, k)), dtype=buf.dtype))

    def normalization(self) -> Normalization:
        return Normalization(*(getattr(self, k).detach().cpu().double().numpy()
                               for k in ("in_mean", "in_std", "out_mean", "out_std")))

    def set_K_delta(self, K) -> None:
        K = np.asarray(K, dtype=float)
        if K.shape != (self.nu, self.nx):
            raise SeqampcError(f"K_delta must have shape ({self.nu}, {self.nx}); got {K.shape}")
        self.K_delta.copy_(torch.as_tensor(K, dtype=self.K_delta.dtype))

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # --- helpers ----------------------------------------------------------------------------------------------
    def policy_input(self, x: torch.Tensor, p: torch.Tensor | None) -> torch.Tensor:
        """Normalised ``z = [x, p]`` ``[B, n_in]``."""
        z = x if self.n_p == 0 else torch.cat([x, p], dim=-1)
        return (z - self.in_mean) / self.in_std

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.out_std + self.out_mean

    def normalize_target(self, Y: torch.Tensor) -> torch.Tensor:
        return (Y - self.out_mean) / self.out_std

    def forward(self, x: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def target(self, x: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
        """The predicted target (``v`` or ``u``, per ``config.target``) in physical units ``[B, N, nu]``."""
        return self.denormalize(self(x, p))
