"""The policy kinds' display names, importable without PyTorch.

:data:`POLICY_LABELS` maps a policy kind (a key of :data:`seqampc.policies.KINDS`, ``policy.kind``) to the name
the paper gives it. It is the one definition: ``seqampc evaluate`` writes it into ``metrics.json``
(``policy_label``) and the report labels its rows with it. This module imports nothing heavy, so the report
and the CLI read it without loading the networks.
"""

from __future__ import annotations

__all__ = ["POLICY_LABELS"]

POLICY_LABELS = {"mlp": "AMPC", "rnn": "Seq-AMPC"}
"""Policy kind -> the paper's name: ``mlp`` (a horizon-wide MLP) is AMPC, ``rnn`` (an RNN unrolled over the
horizon) is Seq-AMPC."""
