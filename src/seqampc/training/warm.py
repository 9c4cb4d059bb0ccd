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
:func:`source_identity`: the source's run identity hash and the hash of its weights file, so a source retrained
with more epochs (same identity, other weights) is a different warm start.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

from seqampc.errors import SeqampcError

__all__ = ["source_dir", "source_identity", "warm_start"]


def source_dir(init_from, option: str = "--init-from") -> Path:
    """The run folder ``init_from`` names (the folder itself, or the folder of its ``policy.safetensors`` /
    ``policy.json``); refuses a path that holds no finished run with a one-line error naming ``option`` (the
    command-line option the path came from)."""
    from seqampc.policies.checkpoint import META, WEIGHTS

    p = Path(init_from)
    if p.is_file() and p.name in (WEIGHTS, META):
        p = p.parent
    if not p.is_dir():
        raise SeqampcError(f"{option} {init_from} does not exist; pass the --out folder of a finished "
                           f"`seqampc train` run")
    if not (p / META).is_file() or not (p / WEIGHTS).is_file():
        raise SeqampcError(f"{option} {init_from} holds no trained policy ({META} and {WEIGHTS}); pass the --out "
                           f"folder of a finished `seqampc train` run")
    return p


def source_identity(init_from) -> dict:
    """What a warm-started run records about its source: ``{"run_identity_hash", "weights_hash"}`` (16 hex digits
    each: :func:`seqampc.utils.identity.stable_hash` of the source's run identity, SHA-256 of its weights file)."""
    from seqampc.policies.checkpoint import WEIGHTS, read_meta
    from seqampc.utils.identity import stable_hash

    p = source_dir(init_from)
    meta = _meta(p, read_meta)
    h = hashlib.sha256((p / WEIGHTS).read_bytes()).hexdigest()[:16]
    return {"run_identity_hash": stable_hash(meta.get("run_identity"), 16), "weights_hash": h}


def _meta(p: Path, read_meta) -> dict:
    try:
        return read_meta(p)
    except SeqampcError as exc:
        raise SeqampcError(f"--init-from: {exc}") from None


def warm_start(net, cfg, system, design) -> dict:
    """Load the best weights and normalisation of run ``cfg.init_from`` into ``net`` (built for ``cfg.policy``,
    ``cfg.policy_config``, ``system`` and ``design``); returns the source's ``policy.json``. A source of another
    policy kind or config, system config or design raises a one-line :class:`SeqampcError`."""
    from seqampc import policies
    from seqampc.data.storage import design_hash
    from seqampc.policies.checkpoint import load_policy, read_meta, stored_policy_config
    from seqampc.utils.identity import require_same

    p = source_dir(cfg.init_from)
    meta = _meta(p, read_meta)
    if meta.get("kind") == policies.RNN and "topology" not in meta.get("policy_config", {"topology": None}):
        # a source from before RNNConfig.topology: a stacked network; compared with all of today's fields
        meta = {**meta, "policy_config": dataclasses.asdict(policies.make_config(policies.RNN,
                                                                                 **stored_policy_config(meta)))}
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
