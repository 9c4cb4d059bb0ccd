"""Policy checkpoints: weights in ``safetensors``, everything else in a JSON file next to them.

A run folder holds (written atomically: temporary file + fsync + rename)::

    policy.safetensors   the network's state dict (parameters and buffers: normalisation, K_delta), float32
    policy.json          format, kind, policy config, normalisation, K_delta (float64), system config + hash,
                         design hash, dataset manifest + hash, seed, training config, best epoch, provenance
                         (versions, git commit)
    last.pt              resume state (see seqampc.training.loop); loaded with torch.load(weights_only=True)

:func:`load_policy` refuses a checkpoint whose system config differs from the system it is used with. An RNN
``policy.json`` written before ``RNNConfig.topology`` existed holds a "stacked" network and loads as one
(:func:`stored_policy_config`).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.policies.kinds import RNN

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "META",
    "WEIGHTS",
    "atomic_path",
    "load_policy",
    "load_torch_state",
    "read_meta",
    "save_policy",
    "save_torch_state",
    "stored_policy_config",
]

FORMAT = "seqampc-policy"
FORMAT_VERSION = 1
WEIGHTS = "policy.safetensors"
META = "policy.json"


class atomic_path:
    """``with atomic_path(p) as tmp: write(tmp)`` -> ``tmp`` is fsynced and renamed to ``p`` on success."""

    def __init__(self, path) -> None:
        self.path = Path(path)

    def __enter__(self) -> str:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        os.close(fd)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            with open(self.tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(self.tmp, self.path)
        elif os.path.exists(self.tmp):
            os.unlink(self.tmp)


def _state_tensors(net) -> dict:
    return {k: v.detach().cpu().contiguous().clone() for k, v in net.state_dict().items()}


def save_policy(run_dir, net, meta: dict) -> None:
    """Write ``policy.safetensors`` and ``policy.json`` (``meta`` plus format, kind, config, normalisation)."""
    import dataclasses

    from safetensors.torch import save_file

    run_dir = Path(run_dir)
    full = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": net.kind,
            "policy_config": dataclasses.asdict(net.config), "normalization": net.normalization().to_dict(),
            "n_parameters": net.n_parameters(), **meta}
    with atomic_path(run_dir / WEIGHTS) as tmp:
        save_file(_state_tensors(net), tmp, metadata={"format": FORMAT, "kind": net.kind})
    with atomic_path(run_dir / META) as tmp:
        Path(tmp).write_text(json.dumps(full, indent=1, allow_nan=False))


def read_meta(run_dir) -> dict:
    path = Path(run_dir) / META
    if not path.exists():
        raise SeqampcError(f"{run_dir} holds no trained policy ({META} missing); train one with `seqampc train`")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SeqampcError(f"{path} is corrupt ({exc}); retrain or restore the run folder") from None
    if meta.get("format") != FORMAT:
        raise SeqampcError(f"{path} is not a seqampc policy checkpoint")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise SeqampcError(f"{path} has policy format version {meta.get('format_version')}; this seqampc reads "
                           f"up to {FORMAT_VERSION}: upgrade seqampc")
    return meta


def _trained_for(meta: dict) -> dict:
    return {"system": meta["system_config"].get("system"), "system_hash": meta["system_hash"]}


def check_system(meta: dict, system, where) -> None:
    """Refuse (one line) a policy whose recorded system hash is not ``system``'s."""
    from seqampc.utils.identity import require_same

    require_same("policy", {"system": system.name, "system_hash": system.config_hash()}, _trained_for(meta),
                 str(where), "use the system config it was trained for or retrain")


def stored_policy_config(meta: dict) -> dict:
    """The policy config fields of a ``policy.json`` as this version reads them: an RNN config without
    ``topology`` (written before the paper topology existed) is ``topology="stacked"``
    (:data:`seqampc.policies.rnn.LEGACY_TOPOLOGY`), the network it was trained as."""
    from seqampc.policies.rnn import LEGACY_TOPOLOGY

    pc = dict(meta["policy_config"])
    if meta.get("kind") == RNN and "topology" not in pc:
        pc["topology"] = LEGACY_TOPOLOGY
    return pc


def load_policy(run_dir, system=None):
    """-> ``(net, meta, system)``: the network with the checkpoint's weights, its metadata and system."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from seqampc import systems
    from seqampc.policies import make

    meta = read_meta(run_dir)
    if system is None:
        system = systems.from_config(meta["system_config"], meta.get("system_modules") or ())
        from seqampc.utils.identity import require_same

        require_same("policy", {"system": system.name, "system_hash": system.config_hash()}, _trained_for(meta),
                     str(run_dir), f"it was trained with another version of the {system.name} model: retrain")
    else:
        check_system(meta, system, run_dir)
    pc = stored_policy_config(meta)
    try:
        net = make(meta["kind"], system, **pc)
    except SeqampcError as exc:
        raise SeqampcError(f"{run_dir}/{META}: its {meta['kind']} config {pc} does not build with this seqampc "
                           f"({exc}); retrain") from None
    try:
        state = load_file(str(Path(run_dir) / WEIGHTS))
    except (FileNotFoundError, SafetensorError, OSError) as exc:
        raise SeqampcError(f"{run_dir}/{WEIGHTS} is missing or corrupt ({exc}); retrain") from None
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise SeqampcError(f"{run_dir}/{WEIGHTS} does not match its {META} (a {meta['kind']} network of config "
                           f"{pc}: {str(exc).splitlines()[0]})") from None
    net.eval()
    return net, meta, system


def save_torch_state(path, state: dict) -> None:
    """``torch.save`` of plain containers of tensors/numbers/strings (atomic)."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_torch_state(path) -> dict:
    """Load a :func:`save_torch_state` file with ``weights_only=True`` (no arbitrary code from pickles)."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError) as exc:
        raise SeqampcError(f"resume state {path} is corrupt ({type(exc).__name__}); delete it to start over") from None

