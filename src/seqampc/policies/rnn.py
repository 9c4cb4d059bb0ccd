"""Seq-AMPC: a stack of simple RNN cells unrolled over the ``N`` horizon steps with a shared output head.

Architecture (defaults: ``hidden = 256``, ``layers = 3``, ``encoder_hidden = 256``, tanh everywhere)::

    z = [x, p] (normalised)                      policy input, n_in = nx + n_p
    h^1_0 .. h^L_0 = tanh(W2 tanh(W1 z))         input encoder: initial hidden state of every layer
    for k = 0 .. N-1:
        a_k = step input (config ``step_input``)
        h^1_k+1 = RNNCell_1(a_k, h^1_k);  h^l_k+1 = RNNCell_l(h^(l-1)_k+1, h^l_k)
        y_k = head(h^L_k+1)                      shared Linear(hidden, nu): one step of the target

Step inputs ``a_k`` (what the first cell receives at step ``k``):

* ``"state"`` (default): ``z`` repeated at every step;
* ``"prev_input"``: the previous predicted step ``y_(k-1)`` (normalised; zeros at ``k = 0``);
* ``"rollout"``: ``[x_k, p]`` normalised, where ``x_k`` is the state predicted by rolling the known
  model (``system.step_torch``) forward from ``x`` with the inputs generated so far (``u_j = K_delta x_j + v_j``
  for target ``v``) — the paper's Proposition 2. With ``rollout_grad = False`` (default) the predicted states
  are treated as inputs (no gradient through the model), which is cheaper; normalised states are clipped to
  ``+-state_clip`` so an untrained network cannot feed the cell a diverging rollout.

Parameter count (quadcopter, ``n_in = 10``, ``nu = 3``; ``step_input = "state"`` or ``"rollout"``)::

    encoder  W1: 10*256 + 256 = 2,816     W2: 256*768 + 768 = 197,376
    cell 1   256*10 + 256*256 + 2*256 = 68,608
    cells 2, 3   2 * (256*256 + 256*256 + 2*256) = 263,168
    head     256*3 + 3 = 771                                   total 532,739 (~0.53M)

None of it depends on ``N`` (Proposition 1): the same cells and head are reused at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from seqampc.errors import SeqampcError
from seqampc.policies.base import TARGETS, PolicyNet, check_choice

__all__ = ["STEP_INPUTS", "RNNConfig", "RNNPolicy"]

STEP_INPUTS = ("state", "prev_input", "rollout")


@dataclass(frozen=True)
class RNNConfig:
    """Config of :class:`RNNPolicy`."""

    hidden: int = 256
    """Hidden size of every RNN cell."""
    layers: int = 3
    """Number of stacked ``nn.RNNCell`` cells."""
    encoder_hidden: int = 256
    """Width of the encoder's hidden layer (0: a single linear layer z -> initial hidden states)."""
    step_input: str = "state"
    """What the first cell receives at each step: state | prev_input | rollout (see the module docstring).
    Default "state": lowest validation loss in ``benchmarks/results/step_input.md`` (kinematic vehicle, 400
    samples, 40 epochs: state 0.264, prev_input 0.294, rollout 0.297) and ~9x cheaper than "rollout" on the
    dynamic vehicle (``benchmarks/results/training.md``)."""
    target: str = "v"
    """What the network predicts: "v" (u - K_delta x, default) or "u" (see :mod:`seqampc.policies.base`)."""
    rollout_grad: bool = False
    """For step_input "rollout": back-propagate through the model rollout (slower) instead of detaching it."""
    state_clip: float = 10.0
    """For step_input "rollout": clip normalised predicted states to +-state_clip."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, "rnn ")  # types of every field; state_clip: finite
        for name in ("hidden", "layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SeqampcError(f"rnn {name} must be a positive integer; got {v!r}")
        if isinstance(self.encoder_hidden, bool) or not isinstance(self.encoder_hidden, int) or self.encoder_hidden < 0:
            raise SeqampcError(f"rnn encoder_hidden must be a non-negative integer; got {self.encoder_hidden!r}")
        check_choice("step_input", self.step_input, STEP_INPUTS)
        check_choice("target", self.target, TARGETS)
        if not self.state_clip > 0:
            raise SeqampcError(f"rnn state_clip must be positive; got {self.state_clip!r}")


class RNNPolicy(PolicyNet):
    kind = "rnn"

    def __init__(self, system, config: RNNConfig) -> None:
        super().__init__(system, config)
        H, L = config.hidden, config.layers
        out = H * L
        if config.encoder_hidden:
            self.encoder = nn.Sequential(nn.Linear(self.n_in, config.encoder_hidden), nn.Tanh(),
                                         nn.Linear(config.encoder_hidden, out), nn.Tanh())
        else:
            self.encoder = nn.Sequential(nn.Linear(self.n_in, out), nn.Tanh())
        step_dim = self.nu if config.step_input == "prev_input" else self.n_in
        self.cells = nn.ModuleList([nn.RNNCell(step_dim if l == 0 else H, H) for l in range(L)])
        self.head = nn.Linear(H, self.nu)

    def forward(self, x: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
        cfg = self.config
        z = self.policy_input(x, p)
        h = list(self.encoder(z).reshape(*z.shape[:-1], cfg.layers, cfg.hidden).unbind(-2))
        prev = z.new_zeros(*z.shape[:-1], self.nu)
        xk = x
        ys = []
        for k in range(self.N):
            if cfg.step_input == "state":
                a = z
            elif cfg.step_input == "prev_input":
                a = prev
            else:
                a = self.policy_input(xk, p).clamp(-cfg.state_clip, cfg.state_clip)
            for l, cell in enumerate(self.cells):
                h[l] = cell(a if l == 0 else h[l - 1], h[l])
            y = self.head(h[-1])
            ys.append(y)
            prev = y
            if cfg.step_input == "rollout" and k + 1 < self.N:
                t = self.denormalize(y)
                u = xk @ self.K_delta.T + t if cfg.target == "v" else t
                xk = self.system.step_torch(xk, u, p)
                xk = torch.nan_to_num(xk, nan=0.0, posinf=1e6, neginf=-1e6)
                if not cfg.rollout_grad:
                    xk = xk.detach()
        return torch.stack(ys, dim=-2)
