"""Policies: AMPC (a horizon-wide MLP) and Seq-AMPC (an RNN unrolled over the horizon), one interface.

>>> from seqampc import policies, systems
>>> s = systems.make("quadcopter")
>>> net = policies.make("mlp", s)                  # untrained torch.nn.Module
>>> net.n_parameters(), policies.make("rnn", s).n_parameters()
(1010430, 543619)
>>> pol = policies.load("runs/quad-rnn")           # doctest: +SKIP
>>> pol.predict(x, p=None).shape                   # doctest: +SKIP
(..., 10, 3)

Kinds by name (``"mlp"``, ``"rnn"``, their labels; no torch import): :mod:`seqampc.policies.kinds`. Networks:
:mod:`seqampc.policies.mlp`, :mod:`seqampc.policies.rnn`; normalisation: :mod:`seqampc.policies.normalize`;
files: :mod:`seqampc.policies.checkpoint`; the target choice: :mod:`seqampc.policies.base`. Importing this
package imports no torch: the networks and their configs are imported when first used.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import TYPE_CHECKING

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.policies.kinds import KIND_NAMES, POLICY_LABELS, MLP, REGISTRY, RNN, PolicyKind, check_kind
from seqampc.policies.normalize import Normalization

if TYPE_CHECKING:  # imported on first use (module __getattr__ below): `import seqampc.policies` costs no torch
    from seqampc.policies.base import TARGETS, PolicyNet
    from seqampc.policies.mlp import MLPConfig, MLPPolicy
    from seqampc.policies.rnn import STEP_INPUTS, TOPOLOGIES, RNNConfig, RNNPolicy

__all__ = [
    "KINDS",
    "KIND_NAMES",
    "POLICY_LABELS",
    "MLP",
    "REGISTRY",
    "RNN",
    "STEP_INPUTS",
    "TARGETS",
    "TOPOLOGIES",
    "MLPConfig",
    "MLPPolicy",
    "Normalization",
    "Policy",
    "PolicyKind",
    "PolicyNet",
    "RNNConfig",
    "RNNPolicy",
    "check_kind",
    "load",
    "make",
    "make_config",
]

_LAZY = {"TARGETS": "base", "PolicyNet": "base", "MLPConfig": "mlp", "MLPPolicy": "mlp", "STEP_INPUTS": "rnn",
         "TOPOLOGIES": "rnn", "RNNConfig": "rnn", "RNNPolicy": "rnn"}
"""The names that need torch, by the submodule that defines them (imported when first asked for)."""


def __getattr__(name: str):
    """The torch-backed names, imported on first use: the networks and their configs, and ``KINDS``
    (``{kind: (config class, network class)}``, from :data:`REGISTRY`)."""
    if name in _LAZY:
        value = getattr(importlib.import_module(f"seqampc.policies.{_LAZY[name]}"), name)
    elif name == "KINDS":
        value = {k: kind.classes() for k, kind in REGISTRY.items()}
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def make_config(kind: str, **config):
    """The validated config dataclass of policy ``kind`` (unknown fields raise :class:`SeqampcError`)."""
    cls = REGISTRY[check_kind(kind)].classes()[0]
    valid = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(config) - valid)
    if bad:
        raise SeqampcError(f"{kind} policy has no config field(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}")
    if "widths" in config and config["widths"] is not None:
        config = {**config, "widths": tuple(config["widths"])}
    return cls(**config)


def make(kind: str, system, K_delta=None, **config) -> PolicyNet:
    """An untrained policy network (a ``torch.nn.Module``) for ``system``.

    Args:
        kind: ``"mlp"`` (AMPC) or ``"rnn"`` (Seq-AMPC).
        system: a :class:`seqampc.systems.System` (sizes ``nx, nu, n_p, N`` and, for the RNN's rollout step
            input, the PyTorch model ``step_torch``).
        K_delta: the design's pre-stabilising gain ``[nu, nx]`` (used inside the RNN's model rollout; the
            trainer sets it from the dataset's design; default zeros).
        **config: fields of :class:`MLPConfig` / :class:`RNNConfig`.
    """
    cfg = make_config(kind, **config)
    net = REGISTRY[kind].classes()[1](system, cfg)
    if K_delta is not None:
        net.set_K_delta(K_delta)
    return net


class Policy:
    """A trained policy: ``predict(x, p=None) -> U`` (NumPy, batched), whichever network it holds.

    ``net`` predicts the target (``v`` or ``u``). For target ``v`` the applied inputs are obtained by rolling
    out ``u_k = K_delta x_k + v_k``, ``x_(k+1) = f(x_k, u_k, p)`` on the nominal model from ``x_0 = x``: the
    pre-stabilising feedback acts on the *predicted* states along the rollout (it is part of the tube
    controller the expert optimised ``v`` for), so ``K_delta x_0`` alone would not reproduce the expert's
    ``u_k`` for ``k > 0``. The returned ``U`` therefore satisfies ``U = K_delta X + V`` along its own nominal
    rollout ``X``, exactly like the stored expert data.
    """

    def __init__(self, net: PolicyNet, system, K_delta, meta: dict | None = None) -> None:
        self.net = net.eval()
        self.system = system
        self.K_delta = np.asarray(K_delta, dtype=float)
        self.meta = meta or {}
        self.kind = net.kind
        self.target = net.config.target

    @property
    def device(self):
        return next(self.net.parameters()).device

    def _inputs(self, x, p):
        s = self.system
        x = np.asarray(x, dtype=float)
        if x.ndim == 0 or x.shape[-1] != s.nx:
            raise SeqampcError(f"x must have shape (..., {s.nx}); got {x.shape}")
        lead = x.shape[:-1]
        if s.n_p:
            if p is None:
                raise SeqampcError(f"{s.name} policies need scenario parameters p of shape (..., {s.n_p})")
            p = np.asarray(p, dtype=float)
            if p.shape[-1:] != (s.n_p,):
                raise SeqampcError(f"p must have shape (..., {s.n_p}); got {p.shape}")
            p = np.broadcast_to(p, lead + (s.n_p,))
        else:
            p = None
        return x, p, lead

    def predict_target(self, x, p=None) -> np.ndarray:
        """The network's raw output in physical units (``V`` or ``U`` per ``target``): ``[..., N, nu]``."""
        import torch

        x, p, lead = self._inputs(x, p)
        dev = self.device
        xt = torch.as_tensor(np.array(x.reshape(-1, self.system.nx), dtype=np.float32), device=dev)
        pt = None if p is None else torch.as_tensor(np.array(p.reshape(-1, self.system.n_p), dtype=np.float32),
                                                    device=dev)
        with torch.no_grad():
            out = self.net.target(xt, pt).double().cpu().numpy()
        return out.reshape(lead + (self.system.N, self.system.nu))

    def predict_rollout(self, x, p=None) -> dict:
        """``{"U", "V", "X"}``: applied inputs, decision inputs and the nominal rollout ``[..., N+1, nx]``
        (:meth:`seqampc.design.tube.TubeProblem.gain_rollout` of the network's target; non-finite values
        propagate)."""
        from seqampc.design.tube import NumpyAlgebra, TubeProblem

        x, p, lead = self._inputs(x, p)
        T = self.predict_target(x, p)
        la, K = NumpyAlgebra(self.system), self.K_delta
        with np.errstate(all="ignore"):
            xs, us = TubeProblem.gain_rollout(la, K, x, [T[..., k, :] for k in range(self.system.N)], p,
                                              target=self.target)
            V = T if self.target == "v" else np.stack(
                [TubeProblem.gain_decision(la, K, xk, uk) for xk, uk in zip(xs, us)], axis=-2)
        return {"U": np.stack(us, axis=-2), "V": V, "X": np.stack(xs, axis=-2)}

    def decisions(self, x, p=None) -> np.ndarray:
        """Decision sequences ``V [..., N, nu]`` (the safety wrapper's coordinates), whatever the target."""
        if self.target == "v":
            return self.predict_target(x, p)
        return self.predict_rollout(x, p)["V"]

    def predict(self, x, p=None) -> np.ndarray:
        """Applied input sequences ``U [..., N, nu]`` for states ``x [..., nx]`` (and scenarios ``p [..., n_p]``)."""
        if self.target == "u":
            return self.predict_target(x, p)
        return self.predict_rollout(x, p)["U"]

    def __repr__(self) -> str:
        return (f"Policy({self.kind}, {self.system.name}, target={self.target}, "
                f"{self.net.n_parameters()} parameters)")


def load(run_dir, system=None, device: str = "cpu") -> Policy:
    """The trained policy in ``run_dir`` (``seqampc train --out RUN``).

    With ``system`` given, refuse a checkpoint trained for another system config; otherwise the system is
    rebuilt from the config stored in the checkpoint.
    """
    from seqampc.policies.checkpoint import load_policy

    net, meta, system = load_policy(run_dir, system)
    return Policy(net.to(device), system, np.asarray(meta["K_delta"], dtype=float), meta)
