"""AMPC: a horizon-wide MLP ``z = [x, p] -> [N, nu]``.

Default widths 200-400-600-600-400-200 with tanh (the AMPC code the paper compares against); the output layer
has ``N * nu`` units, reshaped to ``N x nu``. For the quadcopter (``n_in = 10``, ``N = 10``, ``nu = 3``) that is
1,010,430 trainable parameters; the count grows linearly in ``N`` (``(200 + 1) * nu`` per horizon step).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from seqampc.errors import SeqampcError
from seqampc.policies.base import TARGETS, PolicyNet, check_choice

__all__ = ["MLPConfig", "MLPPolicy"]

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


@dataclass(frozen=True)
class MLPConfig:
    """Config of :class:`MLPPolicy`."""

    widths: tuple[int, ...] = (200, 400, 600, 600, 400, 200)
    """Hidden layer widths."""
    activation: str = "tanh"
    """Hidden activation: tanh | relu | elu."""
    target: str = "v"
    """What the network predicts: "v" (u - K_delta x, default) or "u" (see :mod:`seqampc.policies.base`)."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, "mlp ")  # types of every field (widths: integers, stored as a tuple)
        if not self.widths or any(w < 1 for w in self.widths):
            raise SeqampcError(f"mlp widths must be positive integers; got {self.widths}")
        check_choice("mlp activation", self.activation, tuple(_ACTIVATIONS))
        check_choice("target", self.target, TARGETS)


class MLPPolicy(PolicyNet):
    kind = "mlp"

    def __init__(self, system, config: MLPConfig) -> None:
        super().__init__(system, config)
        layers: list[nn.Module] = []
        width = self.n_in
        for w in config.widths:
            layers += [nn.Linear(width, w), _ACTIVATIONS[config.activation]()]
            width = w
        layers.append(nn.Linear(width, self.N * self.nu))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
        y = self.net(self.policy_input(x, p))
        return y.reshape(*y.shape[:-1], self.N, self.nu)
