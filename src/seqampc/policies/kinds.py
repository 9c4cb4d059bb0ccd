"""The policy kinds by name: the one registry the stages above :mod:`seqampc.policies` name a policy from.

A kind's ``name`` (``"mlp"``, ``"rnn"``) is what configs, run names, checkpoints and identities store; its
``label`` is the paper's name of the method (AMPC, Seq-AMPC). The config and network classes are named as
``"module:Class"`` and imported only when a network is built, so importing this module (and naming kinds in the
CLI, the study plan or a training config) costs no torch import.

>>> from seqampc.policies.kinds import KIND_NAMES, POLICY_LABELS
>>> KIND_NAMES, POLICY_LABELS["rnn"]
(('mlp', 'rnn'), 'Seq-AMPC')
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from seqampc.errors import SeqampcError

__all__ = ["KIND_NAMES", "POLICY_LABELS", "MLP", "REGISTRY", "RNN", "PolicyKind", "check_kind"]


@dataclass(frozen=True)
class PolicyKind:
    """One policy kind."""

    name: str
    """Its name in configs, run names, checkpoints and identities (``TrainConfig.policy``)."""
    label: str
    """The method's name in tables and reports (the paper's)."""
    config: str
    """``"module:Class"`` of its config dataclass (read without importing torch by :mod:`seqampc.utils.cli_fields`)."""
    network: str
    """``"module:Class"`` of its network (a :class:`~seqampc.policies.base.PolicyNet`)."""

    def classes(self) -> tuple[type, type]:
        """``(config class, network class)``, imported (this imports torch)."""
        out = []
        for spec in (self.config, self.network):
            module, name = spec.split(":")
            out.append(getattr(importlib.import_module(module), name))
        return out[0], out[1]


MLP = "mlp"
"""AMPC: one MLP predicts the whole input sequence."""
RNN = "rnn"
"""Seq-AMPC: an RNN unrolled over the horizon."""
REGISTRY: dict[str, PolicyKind] = {
    MLP: PolicyKind(MLP, "AMPC", "seqampc.policies.mlp:MLPConfig", "seqampc.policies.mlp:MLPPolicy"),
    RNN: PolicyKind(RNN, "Seq-AMPC", "seqampc.policies.rnn:RNNConfig", "seqampc.policies.rnn:RNNPolicy"),
}
"""Every kind by name, in the order the study trains them."""
KIND_NAMES: tuple[str, ...] = tuple(REGISTRY)
"""The kinds' names, ``("mlp", "rnn")``."""
POLICY_LABELS: dict[str, str] = {k: v.label for k, v in REGISTRY.items()}
"""``{name: label}``: ``{"mlp": "AMPC", "rnn": "Seq-AMPC"}``."""


def check_kind(kind) -> str:
    """``kind`` if it names a policy kind, else one :class:`SeqampcError` line listing them."""
    if kind not in REGISTRY:
        raise SeqampcError(f"unknown policy {kind!r}; choose one of {', '.join(KIND_NAMES)}")
    return kind
