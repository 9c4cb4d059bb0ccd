"""Seq-AMPC: simple RNN cells unrolled over the ``N`` horizon steps with a shared output head, in two topologies.

**"paper"** (default): the network of the paper and its code (``clementlarisa/seq-ampc``, ``RNN_rollout.py``;
``../shared/REFERENCE.md`` section 4)::

    z = [x, p] (normalised)                       policy input, n_in = nx + n_p
    e = tanh(W3 tanh(W2 tanh(W1 z)))              dense encoder 200-400-600 (``encoder_widths``), e [B, 600]
    h_0 = 0
    for k = 0 .. N-1:
        h_k+1 = tanh(W_ih e + b_ih + W_hh h_k + b_hh)   one nn.RNNCell(600, 256); the step input is e at every step
        y_k = head(h_k+1)                          shared Linear(hidden, nu): one step of the target

The step input does not change over the horizon, so the input projection ``a = W_ih e + b_ih + b_hh [B, hidden]``
is computed **once** per forward pass (hoisted); each of the ``N`` steps then costs one ``hidden x hidden``
product (``h_k+1 = tanh(a + h_k W_hh^T)``, one ``addmm``), and the head runs once on all ``N`` hidden states.
:meth:`RNNPolicy.forward_stepwise` is the literal step-by-step form (``nn.RNNCell`` on ``e`` at every step): same
outputs and gradients (tests), ~3x more work per step. With ``layers > 1`` cell ``l > 1`` receives cell ``l-1``'s
hidden states; its input projection is one product over all ``N`` steps, again outside the recurrence.

**"stacked"**: this project's first Seq-AMPC (kept for comparison and for the checkpoints trained with it; a
``policy.json`` without ``topology`` is one of these)::

    h^1_0 .. h^L_0 = tanh(W2 tanh(W1 z))          input encoder (``encoder_hidden``): initial hidden state of every layer
    for k = 0 .. N-1:
        a_k = step input (config ``step_input``)
        h^1_k+1 = RNNCell_1(a_k, h^1_k);  h^l_k+1 = RNNCell_l(h^(l-1)_k+1, h^l_k)     L = 3 cells by default
        y_k = head(h^L_k+1)

Its step inputs ``a_k`` (what the first cell receives at step ``k``):

* ``"state"`` (default): ``z`` repeated at every step;
* ``"prev_input"``: the previous predicted step ``y_(k-1)`` (normalised; zeros at ``k = 0``);
* ``"rollout"``: ``[x_k, p]`` normalised, where ``x_k`` is the state predicted by rolling the known
  model (``system.step_torch``) forward from ``x`` with the inputs generated so far (``u_j = K_delta x_j + v_j``
  for target ``v``) — the paper's Proposition 2. With ``rollout_grad = False`` (default) the predicted states
  are treated as inputs (no gradient through the model), which is cheaper; normalised states are clipped to
  ``+-state_clip`` so an untrained network cannot feed the cell a diverging rollout.

Parameter counts (quadcopter, ``n_in = 10``, ``nu = 3``)::

    paper     encoder 10*200+200 + 200*400+400 + 400*600+600 = 323,200
              cell    600*256 + 256*256 + 2*256 = 219,648      head 256*3 + 3 = 771     total 543,619 (~0.54M)
    stacked   encoder 10*256+256 + 256*768+768 = 200,192
              cell 1  256*10 + 256*256 + 2*256 = 68,608;  cells 2, 3  2 * (2*256*256 + 2*256) = 263,168
              head    771                                                               total 532,739 (~0.53M)

(the paper's Keras ``SimpleRNNCell`` has one bias where ``nn.RNNCell`` has two: 256 parameters more here.) Work
per step and sample: paper ``256*256`` multiply-adds, stacked ``256*10 + 5*256*256`` (about 5x). None of it
depends on ``N`` (Proposition 1): the same cells and head are reused at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from seqampc.design.tube import TorchAlgebra, TubeProblem
from seqampc.errors import SeqampcError
from seqampc.policies.base import TARGETS, PolicyNet, check_choice

__all__ = ["LEGACY_TOPOLOGY", "STEP_INPUTS", "TOPOLOGIES", "RNNConfig", "RNNPolicy"]

TOPOLOGIES = ("paper", "stacked")
"""Seq-AMPC topologies (``RNNConfig.topology``; module docstring)."""
LEGACY_TOPOLOGY = "stacked"
"""The topology of a stored RNN config without a ``topology`` field (checkpoints and run identities written before
the field existed)."""
STEP_INPUTS = ("encoding", "state", "prev_input", "rollout")
"""Step inputs: "encoding" for the paper topology; "state", "prev_input", "rollout" for the stacked one."""
_DEFAULTS = {"paper": {"layers": 1, "encoder_widths": (200, 400, 600), "encoder_hidden": None,
                       "step_input": "encoding"},
             "stacked": {"layers": 3, "encoder_widths": None, "encoder_hidden": 256, "step_input": "state"}}
"""What a ``None`` field means per topology."""


@dataclass(frozen=True)
class RNNConfig:
    """Config of :class:`RNNPolicy`. Fields left ``None`` take the topology's value (``_DEFAULTS``), so
    ``RNNConfig()`` is the paper's network and ``RNNConfig(topology="stacked")`` (or a field only it has) the
    first project variant."""

    topology: str | None = None
    """"paper" (dense encoder, one cell fed the encoding at every step, h_0 = 0; the paper's network) or "stacked"
    (encoder -> initial hidden states of three stacked cells fed ``step_input``); see the module docstring. None:
    "stacked" if a field only it has is set (``encoder_hidden``, or ``step_input`` state, prev_input or rollout),
    else "paper" — the network the paper reports, and about 3x cheaper to train at batch 256
    (``benchmarks/results/seq_topology.md``)."""
    hidden: int = 256
    """Hidden size of every RNN cell."""
    layers: int | None = None
    """Number of RNN cells (None: 1 for "paper", 3 for "stacked")."""
    encoder_widths: tuple[int, ...] | None = None
    """"paper": widths of the dense tanh encoder; the last is the step input's size (None: (200, 400, 600))."""
    encoder_hidden: int | None = None
    """"stacked": width of the encoder's hidden layer (0: a single linear layer z -> initial hidden states; None:
    256)."""
    step_input: str | None = None
    """What the first cell receives at each step: "encoding" ("paper", the only choice there); state | prev_input |
    rollout ("stacked", see the module docstring; None: "state", the lowest validation loss in
    ``benchmarks/results/step_input.md`` and ~9x cheaper than "rollout" on the dynamic vehicle)."""
    target: str = "v"
    """What the network predicts: "v" (u - K_delta x, default) or "u" (see :mod:`seqampc.policies.base`)."""
    rollout_grad: bool = False
    """For step_input "rollout": back-propagate through the model rollout (slower) instead of detaching it."""
    state_clip: float = 10.0
    """For step_input "rollout": clip normalised predicted states to +-state_clip."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, "rnn ")  # types of every field (encoder_widths stored as a tuple); state_clip: finite
        if self.topology is None:  # a field only the stacked topology has names it; else the paper's
            stacked = self.step_input in STEP_INPUTS[1:] or self.encoder_hidden is not None
            object.__setattr__(self, "topology", "stacked" if stacked else "paper")
        check_choice("rnn topology", self.topology, TOPOLOGIES)
        other = "stacked" if self.topology == "paper" else "paper"
        for name, value in _DEFAULTS[self.topology].items():
            given = getattr(self, name)
            if given is None:
                object.__setattr__(self, name, value)
            elif value is None:
                raise SeqampcError(f"rnn {name} is a field of the {other} topology; drop it or set topology={other}")
        for name in ("hidden", "layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SeqampcError(f"rnn {name} must be a positive integer; got {v!r}")
        if self.topology == "paper":
            if not self.encoder_widths or any(w < 1 for w in self.encoder_widths):
                raise SeqampcError(f"rnn encoder_widths must be positive integers; got {self.encoder_widths!r}")
            if self.step_input != "encoding":
                raise SeqampcError(f"rnn step_input {self.step_input!r} needs topology=stacked; the paper topology "
                                   f"feeds the encoding at every step")
        else:
            if self.encoder_hidden < 0:
                raise SeqampcError(f"rnn encoder_hidden must be a non-negative integer; got {self.encoder_hidden!r}")
            check_choice("rnn step_input (topology stacked)", self.step_input, STEP_INPUTS[1:])
        check_choice("target", self.target, TARGETS)
        if not self.state_clip > 0:
            raise SeqampcError(f"rnn state_clip must be positive; got {self.state_clip!r}")


class RNNPolicy(PolicyNet):
    """Seq-AMPC: ``forward(x [B, nx], p [B, n_p] | None) -> [B, N, nu]`` (normalised target units)."""

    kind = "rnn"

    def __init__(self, system, config: RNNConfig) -> None:
        super().__init__(system, config)
        H, L = config.hidden, config.layers
        if config.topology == "paper":
            layers: list[nn.Module] = []
            width = self.n_in
            for w in config.encoder_widths:
                layers += [nn.Linear(width, w), nn.Tanh()]
                width = w
            self.encoder = nn.Sequential(*layers)
            self.cells = nn.ModuleList([nn.RNNCell(width if l == 0 else H, H) for l in range(L)])
        else:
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
        """Predicted target sequence ``[..., N, nu]`` (normalised) for ``x [..., nx]``, ``p [..., n_p]``."""
        if self.config.topology == "paper":
            return self._forward_hoisted(x, p)
        return self._forward_stacked(x, p)

    # --- paper topology ---------------------------------------------------------------------------------------
    def _forward_hoisted(self, x, p):
        z = self.policy_input(x, p)
        lead = z.shape[:-1]
        e = self.encoder(z.reshape(-1, self.n_in))  # [B, encoder_widths[-1]]
        c0 = self.cells[0]
        # the step input is e at every step: its projection (and both biases) once, outside the recurrence
        a = torch.addmm(c0.bias_ih + c0.bias_hh, e, c0.weight_ih.t())  # [B, H]
        hs = self._recur(a, c0.weight_hh, None)  # [B, N, H]
        for cell in self.cells[1:]:  # deeper cells: their input projection over all N steps is one product
            proj = torch.matmul(hs, cell.weight_ih.t()) + (cell.bias_ih + cell.bias_hh)
            hs = self._recur(None, cell.weight_hh, proj)
        return self.head(hs).reshape(*lead, self.N, self.nu)

    def _recur(self, a, W_hh, proj):
        """Hidden states ``[B, N, H]`` of ``h_k+1 = tanh(a_k + h_k W_hh^T)``, ``h_0 = 0``: ``a_k = a [B, H]`` at every
        step, or ``proj[:, k] [B, N, H]``."""
        Wt = W_hh.t()
        h = torch.tanh(a if proj is None else proj[:, 0])  # h_0 = 0: no product at the first step
        hs = [h]
        for k in range(1, self.N):
            h = torch.tanh(torch.addmm(a if proj is None else proj[:, k], h, Wt))
            hs.append(h)
        return torch.stack(hs, dim=1)

    def forward_stepwise(self, x: torch.Tensor, p: torch.Tensor | None = None) -> torch.Tensor:
        """The step-by-step form of :meth:`forward` (each cell called with its input at every step, the head at
        every step): the reference the hoisted form is tested against (same outputs, same gradients)."""
        if self.config.topology != "paper":
            return self._forward_stacked(x, p)
        z = self.policy_input(x, p)
        e = self.encoder(z)
        h = [e.new_zeros(*e.shape[:-1], self.config.hidden) for _ in self.cells]
        ys = []
        for _ in range(self.N):
            inp = e
            for l, cell in enumerate(self.cells):
                h[l] = cell(inp, h[l])
                inp = h[l]
            ys.append(self.head(h[-1]))
        return torch.stack(ys, dim=-2)

    # --- stacked topology --------------------------------------------------------------------------------------
    def _forward_stacked(self, x, p):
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
                u = TubeProblem.apply_gain(TorchAlgebra, self.K_delta, xk, t) if cfg.target == "v" else t
                xk = self.system.step_torch(xk, u, p)
                xk = torch.nan_to_num(xk, nan=0.0, posinf=1e6, neginf=-1e6)
                if not cfg.rollout_grad:
                    xk = xk.detach()
        return torch.stack(ys, dim=-2)
