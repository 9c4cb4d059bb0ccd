"""Warm start (``TrainConfig.init_from``): initialise a network from another run's best weights.

The source is a finished training run folder (``seqampc train --out RUN``; its ``policy.safetensors`` may be named
instead). Its whole state dict is loaded (:func:`seqampc.policies.checkpoint.load_policy`: safetensors, nothing is
unpickled): the weights *and* the source's input/target normalisation and ``K_delta``. Reusing the source's
normalisation (rather than recomputing it from the new training data) is deliberate: the warm-started network then
predicts exactly what the source predicts at epoch 0, and the first gradient steps refine the source rather than
re-learn a rescaled input. A DAgger round's data (``seqampc aggregate``) are the original data plus states near
them, whose moments differ little.

The source must have the same policy kind and config, the same system config and the same robust design (design
hash) as the new run; anything else is refused in one line. The run identity records
:func:`source_identity` (:mod:`seqampc.artefacts.run`, which owns a run's identity): the source's run identity
hash and the hash of its weights file, so a source retrained with more epochs (same identity, other weights) is a
different warm start.
"""

from __future__ import annotations

import dataclasses

from seqampc.artefacts.run import source_dir, source_identity
from seqampc.artefacts.run import source_meta as _source_meta
from seqampc.errors import SeqampcError

__all__ = ["source_dir", "source_identity", "warm_start"]


def warm_start(net, cfg, system, design) -> dict:
    """Load the best weights and normalisation of run ``cfg.init_from`` into ``net`` (built for ``cfg.policy``,
    ``cfg.policy_config``, ``system`` and ``design``); returns the source's ``policy.json``. A source of another
    policy kind or config, system config or design raises a one-line :class:`SeqampcError`."""
    from seqampc import policies
    from seqampc.data.storage import design_hash
    from seqampc.policies.checkpoint import load_policy, stored_policy_config
    from seqampc.utils.identity import require_same

    p = source_dir(cfg.init_from)
    meta = _source_meta(p)
    if meta.get("kind") == policies.RNN and "topology" not in meta.get("policy_config", {"topology": None}):
        # a source from before RNNConfig.topology: a stacked network; compared with all of today's fields
        meta = {**meta, "policy_config": dataclasses.asdict(policies.make_config(policies.RNN, **stored_policy_config(meta)))}
    want = {"kind": cfg.policy,
            "policy_config": dataclasses.asdict(policies.make_config(cfg.policy, **cfg.policy_config)),
            "design_hash": design_hash(design.to_dict())}
    require_same("warm start", want, meta, f"--init-from {p}",
                 "warm-start from a run of the same policy, policy config and robust design, or drop --init-from")
    try:
        src, _, _ = load_policy(p, system)
    except SeqampcError as exc:
        raise SeqampcError(f"--init-from: {exc}") from None
    net.load_state_dict(src.state_dict(), strict=True)
    return meta
