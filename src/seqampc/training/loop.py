"""The training loop: :func:`train`, a short driver over one helper per step (run folder, data splits, model, resume
state, epoch, record, checkpoint, best policy).

Per epoch: shuffle (a generator seeded by ``(seed, epoch)``, so a resumed run draws the same batches), Adam steps
on the imitation loss in normalised target units (``loss``: MSE by default, or MAE) plus, when a weight is set,
the feasibility-aware penalty of :mod:`seqampc.training.feasibility`, a validation pass (the same imitation loss:
early stopping and the best weights follow it, not the penalty), the learning-rate schedule, one curve row
``(epoch, train_loss, val_loss, lr, wall_time)`` written to ``curves.csv``/``curves.json`` (with a penalty on, also
the components per split, ``train_total`` and the validation share of feasible nominal rollouts
``val_feasible``; ``train_loss`` stays the imitation loss), a resume checkpoint
``last.pt`` every ``checkpoint_every`` epochs, and early stopping when the validation loss has not improved for
``patience`` epochs. At the end the best weights are restored and written as ``policy.safetensors`` +
``policy.json`` (:mod:`seqampc.policies.checkpoint`), and the curves are plotted to ``curves.png``.

Row 0 of the curve is the untrained network (train and validation loss before the first step).

Run folder ``RUN``: ``run.json`` (identity and status), ``policy.*``, ``last.pt``, ``curves.{csv,json,png}``.
Calling :func:`train` again with the same settings on the same ``RUN`` resumes from ``last.pt`` (after a crash or
to train further with a larger ``epochs``) and continues the same curve; other settings are refused.

Data: ``data_dir`` (and ``val_dir``) may name several compatible datasets, read as one concatenation
(:class:`seqampc.data.DatasetUnion`). The training subset (``fraction``) is the first ``ceil(fraction * M)`` indices
of a permutation seeded by ``seed`` over all ``M`` rows (of the union: not per dataset), so smaller fractions are
nested in larger ones. If it fits in ``memory_limit_gb`` it is loaded once
(on the GPU when training there); otherwise it is streamed from Zarr in blocks of ``stream_block`` rows (a whole number of minibatches; block
order and rows within a block shuffled per epoch). Either way an epoch is one pass over the training subset,
whatever ``batch_size`` (its last minibatch is the remainder), so ``epochs``, ``patience`` and
``checkpoint_every`` count passes, not Adam steps. :data:`RECIPES` holds named sets of fields, e.g. the paper's
training (:func:`paper_recipe`: MAE, constant lr 1e-3, batch 6,250 / 1,000, patience 1,000).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seqampc.artefacts.run import FORMAT as RUN_FORMAT
from seqampc.artefacts.run import RUN_FILE as _RUN
from seqampc.artefacts.run import SCHEMA as RUN_SCHEMA
from seqampc.artefacts.run import content_identity, describe, open_for_training, run_identity
from seqampc.errors import SeqampcError
from seqampc.policies.kinds import RNN
from seqampc.training.curves import plot_curves
from seqampc.training.curves import write_curves as _write_curves
from seqampc.training.sources import Source as _Source
from seqampc.training.sources import imitation_loss, subset_indices  # noqa: F401 -- importable from here as before
from seqampc.training.sources import mean_loss as _evaluate
from seqampc.training.sources import splits as _splits

__all__ = ["LOSSES", "LR_SCHEDULES", "RECIPES", "TrainConfig", "TrainResult", "dataset_manifest", "paper_batch",
           "paper_recipe", "recipe", "resolve_device", "run_identity", "train"]

LR_SCHEDULES = ("plateau", "cosine", "constant")
LOSSES = ("mse", "mae")
"""Imitation losses (``TrainConfig.loss``)."""
_PENALTY_WEIGHTS = ("feasibility_weight", "terminal_weight", "cost_weight")
_OFF = {"loss": "mse", "feasibility_weight": 0.0, "terminal_weight": 0.0, "feasibility_margin": 0.0,
        "cost_weight": 0.0}
"""The loss fields' defaults, left out of the run identity when unchanged."""
_STATE = "last.pt"
_NOT_IDENTITY = ("epochs", "device", "progress", "checkpoint_every", "memory_limit_gb")
"""TrainConfig fields that may change when a run is resumed."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (validated on construction)."""

    policy: str = "rnn"  # a literal (seqampc.utils.cli_fields reads defaults from the source): policies.kinds.RNN
    """Policy kind: "mlp" (AMPC) or "rnn" (Seq-AMPC)."""
    policy_config: dict = field(default_factory=dict)
    """Fields of MLPConfig / RNNConfig (e.g. {"step_input": "rollout", "target": "v"})."""
    epochs: int = 1000
    """Maximum number of epochs."""
    patience: int = 100
    """Early stopping: stop after this many epochs without a new best validation loss (the paper: 1000)."""
    min_delta: float = 0.0
    """A validation loss counts as a new best only if it is below best * (1 - min_delta)."""
    batch_size: int = 256
    """Minibatch size."""
    lr: float = 1e-3
    """Initial Adam learning rate."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    lr_schedule: str = "plateau"
    """"plateau" (multiply by lr_factor after lr_patience epochs without improvement), "cosine" (to min_lr over
    ``epochs``) or "constant"."""
    lr_factor: float = 0.5
    """Plateau schedule: factor applied to the learning rate."""
    lr_patience: int = 20
    """Plateau schedule: epochs without improvement before the learning rate is reduced."""
    min_lr: float = 1e-5
    """Lower bound of the learning rate (plateau and cosine)."""
    grad_clip: float = 0.0
    """Clip the global gradient norm to this value (0: off)."""
    loss: str = "mse"
    """Imitation loss in normalised target units: "mse" (mean squared error) or "mae" (mean absolute error, what
    the anchor implementations train with). The validation loss (early stopping, best weights) is the same kind."""
    feasibility_weight: float = 0.0
    """Weight of the stage penalty: mean hinge of the tightened stage constraints along the proposal's nominal
    rollout, relative to each constraint's scale (:mod:`seqampc.training.feasibility`; 0: off)."""
    terminal_weight: float = 0.0
    """Weight of the terminal penalty: the proposal's terminal state outside the terminal set (ellipsoid level, or
    the safe stop's braking rollout; 0: off)."""
    feasibility_margin: float = 0.0
    """Margin in [0, 1) of the penalties: stage hinges start at -margin constraint scales, the terminal hinge at
    (1 - margin) of the terminal level."""
    cost_weight: float = 0.0
    """Weight of the value-aware term: the proposal's MPC cost relative to the expert label's, (J - J_label) /
    J_label (0: off)."""
    fraction: float = 1.0
    """Fraction in (0, 1] of the training split to use (reproducible, nested subsets)."""
    seed: int = 0
    """Seed of the initialisation, the subset and the per-epoch shuffling."""
    init_from: str = ""
    """Warm start: a finished training run folder (or its policy.safetensors) whose best weights and normalisation
    initialise the network ("" = a seeded random start). Its policy kind and config, system config and robust
    design must be this run's; the run identity records the source's identity hash and weights hash."""
    device: str = "auto"
    """"auto" (CUDA when available), "cpu" or "cuda"."""
    checkpoint_every: int = 1
    """Write the resume checkpoint every this many epochs (and at the end)."""
    memory_limit_gb: float = 4.0
    """Load the datasets into memory if their float32 arrays take at most this much; stream from Zarr otherwise."""
    stream_block: int = 65536
    """Streaming: rows read from Zarr at a time (the shuffle buffer), rounded down to a whole number of minibatches
    (at least one), so a large ``batch_size`` is never cut at a block border."""
    progress: bool = True
    """Show a tqdm progress bar (epoch, losses, best epoch)."""

    def __post_init__(self) -> None:
        from seqampc import policies
        from seqampc.utils.config import check_fields

        check_fields(self)  # types of every field; NaN and inf refused
        policies.check_kind(self.policy)
        object.__setattr__(self, "policy_config", dict(self.policy_config))
        policies.make_config(self.policy, **self.policy_config)  # validates the fields
        for name in ("epochs", "patience", "batch_size", "lr_patience", "checkpoint_every", "stream_block"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise SeqampcError(f"{name} must be a positive integer; got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise SeqampcError(f"seed must be a non-negative integer; got {self.seed!r}")
        if not (isinstance(self.fraction, (int, float)) and 0 < self.fraction <= 1):
            raise SeqampcError(f"fraction must be in (0, 1]; got {self.fraction!r}")
        for name in ("lr", "memory_limit_gb"):
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) > 0):
                raise SeqampcError(f"{name} must be positive; got {getattr(self, name)!r}")
        for name in ("weight_decay", "min_delta", "grad_clip", "min_lr") + _PENALTY_WEIGHTS:
            if not (isinstance(getattr(self, name), (int, float)) and getattr(self, name) >= 0):
                raise SeqampcError(f"{name} must be >= 0; got {getattr(self, name)!r}")
        if not 0 < self.lr_factor < 1:
            raise SeqampcError(f"lr_factor must be in (0, 1); got {self.lr_factor!r}")
        if self.loss not in LOSSES:
            raise SeqampcError(f"loss must be one of {', '.join(LOSSES)}; got {self.loss!r}")
        if not (isinstance(self.feasibility_margin, (int, float)) and 0 <= self.feasibility_margin < 1):
            raise SeqampcError(f"feasibility_margin must be in [0, 1); got {self.feasibility_margin!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise SeqampcError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}; got {self.lr_schedule!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise SeqampcError(f"device must be auto, cpu or cuda; got {self.device!r}")

    def identity(self) -> dict:
        d = dataclasses.asdict(self)
        out = {k: v for k, v in d.items() if k not in _NOT_IDENTITY}
        out.pop("init_from")  # not its path (which may move) but what it holds; absent without a warm start
        for k, off in _OFF.items():  # the loss options at their defaults: absent (runs before them resume)
            if out[k] == off:
                out.pop(k)
        if self.policy == RNN:  # the topology, which the field's default no longer names (stacked: as before it)
            from seqampc.policies.rnn import LEGACY_TOPOLOGY, RNNConfig

            pc = dict(out["policy_config"])
            topology = RNNConfig(**pc).topology
            pc.pop("topology", None)
            out["policy_config"] = pc if topology == LEGACY_TOPOLOGY else {**pc, "topology": topology}
        if self.init_from:
            from seqampc.artefacts.run import source_identity

            out["init_from"] = source_identity(self.init_from)
        return out


def paper_batch(system: str) -> int:
    """Minibatch size of the paper's code for ``system`` (``../shared/REFERENCE.md`` section 4): the system's
    ``evaluation.anchor.batch_size`` (6,250 for the quadcopter, 1,000 for the vehicles and by default)."""
    from seqampc import systems

    return int(systems.make(system).evaluation.anchor.batch_size)


def paper_recipe(system: str) -> dict:
    """TrainConfig fields of the paper's training (its code, ``RNN_rollout.py``; ``../shared/REFERENCE.md``
    section 4): MAE imitation loss, Adam at a constant learning rate 1e-3, minibatch 6,250 (quadcopter) or 1,000
    (vehicles, any other system), early stopping after 1,000 epochs without a new best validation loss. The best
    weights are restored at the end, as :func:`train` always does; ``epochs`` is the caller's budget.

    An epoch stays one pass over the training subset whatever the batch (the last minibatch of a pass is the
    remainder; streamed blocks hold a whole number of minibatches), so ``epochs``, ``patience`` and
    ``checkpoint_every`` count passes. Note what a large batch means on a small dataset: ``ceil(n_train /
    batch)`` Adam steps per epoch (2 for 9,600 quadcopter samples at 6,250; the paper trained on 9.6M)."""
    return {"loss": "mae", "lr": 1e-3, "lr_schedule": "constant", "batch_size": paper_batch(system),
            "patience": 1000}


RECIPES = {"paper": paper_recipe}
"""Named training recipes: ``name -> (system name -> TrainConfig fields)``."""


def recipe(name: str, system: str, **fields) -> TrainConfig:
    """The :class:`TrainConfig` of recipe ``name`` (:data:`RECIPES`) for ``system``, ``fields`` on top (e.g.
    ``recipe("paper", "quadcopter", policy="rnn", epochs=200)``)."""
    if name not in RECIPES:
        raise SeqampcError(f"unknown training recipe {name!r}; choose one of {', '.join(RECIPES)}")
    return TrainConfig(**{**RECIPES[name](system), **fields})


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns: the finished run (also in ``run_dir/run.json`` and ``curves.json``)."""

    run_dir: str
    """The run folder (``policy.safetensors``, ``policy.json``, ``run.json``, ``curves.*``, ``last.pt``)."""
    policy: str
    """The policy kind, ``"mlp"`` or ``"rnn"``."""
    n_parameters: int
    """Trainable parameters of the network."""
    best_epoch: int
    """The epoch of the lowest validation loss, whose weights the run keeps."""
    best_val_loss: float
    """That validation loss (normalised units)."""
    epochs_run: int
    """Epochs trained in all (across resumes)."""
    stopped: str
    """"early_stopping" or "max_epochs"."""
    n_train: int
    """Training samples used (after ``fraction``)."""
    n_val: int
    """Validation samples."""
    wall_time: float
    """Training wall time [s] (across resumes)."""
    curve: list = field(repr=False, default_factory=list)
    """One row per epoch (``epoch``, ``train_loss``, ``val_loss``, ``lr``, ``wall_time``, ...; row 0: untrained)."""

    @property
    def initial_train_loss(self) -> float:
        """The untrained network's training loss (row 0 of :attr:`curve`)."""
        return self.curve[0]["train_loss"]

    def line(self) -> str:
        return (f"{self.policy}: {self.n_parameters} parameters, {self.n_train} train / {self.n_val} val samples, "
                f"{self.epochs_run} epochs ({self.stopped.replace('_', ' ')}), best val loss {self.best_val_loss:.4g} "
                f"at epoch {self.best_epoch} (untrained {self.curve[0]['val_loss']:.4g}), {self.wall_time:.1f} s "
                f"-> {self.run_dir}")


# ----------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------
def resolve_device(device: str):
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise SeqampcError("--device cuda requested but no CUDA device is available; use --device cpu or auto")
    return torch.device(device)


def dataset_manifest(ds) -> dict:
    """``ds.manifest()`` (:meth:`seqampc.data.Dataset.manifest`): what identifies a dataset's content, its hash."""
    return ds.manifest()


def _lr_at(cfg: TrainConfig, epoch: int) -> float:
    """Cosine / constant schedules: learning rate of epoch ``epoch`` (1-based)."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    t = min(1.0, (epoch - 1) / max(1, cfg.epochs - 1))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * t))


# ----------------------------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class _Progress:
    """What a resume checkpoint saves besides the weights: counters, the curve and the best weights so far."""

    rows: list[dict]
    """Curve rows ``{"epoch", "train_loss", "val_loss", "lr", "wall_time"}``, row 0 the untrained network."""
    epoch: int
    """Epochs finished."""
    best: dict
    """``{"epoch", "val_loss", "bad_epochs"}`` of the best validation loss so far."""
    best_state: dict
    """CPU copy of the weights at ``best["epoch"]``."""
    wall: float
    """Training wall time so far [s] (carried across resumes)."""
    stopped: str | None = None
    """None while running, then "early_stopping" or "max_epochs"."""


def _model(cfg: TrainConfig, system, design, train_src: _Source, device):
    """``(net, opt, plateau)``: the policy (seeded by ``cfg.seed``, normalised by the training split's moments) on
    ``device``, its Adam optimiser and the ReduceLROnPlateau scheduler (None for the other schedules)."""
    import torch

    from seqampc import policies
    from seqampc.policies.normalize import Normalization
    from seqampc.training.optim import adam

    torch.manual_seed(cfg.seed)
    net = policies.make(cfg.policy, system, K_delta=design.K_delta, **cfg.policy_config)
    net.set_normalization(Normalization.from_moments(*train_src.moments()))
    if cfg.init_from:  # the source's weights and its normalisation replace the seeded start
        from seqampc.training.warm import warm_start

        warm_start(net, cfg, system, design)
    net.to(device)
    opt = adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)  # torch.optim.Adam, no dynamo import
    plateau = (torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=cfg.lr_factor, patience=cfg.lr_patience,
                                                          min_lr=cfg.min_lr) if cfg.lr_schedule == "plateau" else None)
    return net, opt, plateau


def _weights(net) -> dict:
    return {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}


def _penalty(cfg: TrainConfig, system, design):
    """The feasibility penalty of ``cfg`` (:class:`~seqampc.training.feasibility.FeasibilityPenalty`), None when
    every penalty weight is 0."""
    if not any(getattr(cfg, k) > 0 for k in _PENALTY_WEIGHTS):
        return None
    from seqampc import policies
    from seqampc.training.feasibility import FeasibilityPenalty

    target = policies.make_config(cfg.policy, **cfg.policy_config).target
    return FeasibilityPenalty(system, design, target, [getattr(cfg, k) for k in _PENALTY_WEIGHTS],
                              cfg.feasibility_margin)


def _part_columns(split: str, loss: float, parts: dict, penalty) -> dict:
    """Curve columns ``{split}_{stage,terminal,cost,feasible}`` (and ``train_total``, the objective: imitation
    plus the weighted penalties) of one split; none without a penalty."""
    if penalty is None:
        return {}
    cols = {f"{split}_{k}": float(v) for k, v in parts.items()}
    if split == "train":
        cols["train_total"] = loss + sum(w * parts[k] for k, w in penalty.weights.items() if w > 0)
    return cols


def _start(cfg: TrainConfig, state, net, opt, plateau, train_src: _Source, val_src: _Source, run: Path,
           say, penalty=None) -> _Progress:
    """Resume from ``state`` (weights, optimiser, schedule, counters and curve of the last checkpoint), or start a
    new run with curve row 0 (the untrained network); ``stopped`` says whether any epoch is left to run."""
    if state is not None:
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        if plateau is not None:
            plateau.load_state_dict(state["plateau"])
        prog = _Progress(rows=state["rows"], epoch=int(state["epoch"]), best=dict(state["best"]),
                         best_state=state["best_model"], wall=float(state["wall_time"]), stopped=state.get("stopped"))
        if prog.stopped == "early_stopping" or prog.epoch >= cfg.epochs:
            damage = _policy_damage(run, prog.best_state)
            if damage is None:
                say(f"{run}: already finished at epoch {prog.epoch}; nothing to do")
            else:  # the policy is written again below: say so, never silently
                say(f"{run}: already finished at epoch {prog.epoch}, but {damage}; rewriting the policy from the best "
                    f"weights of its resume checkpoint {run / _STATE} (epoch {prog.best['epoch']})")
        else:
            say(f"{run}: resuming after epoch {prog.epoch}")
    else:
        t_init = time.perf_counter()
        (l_tr, p_tr), (l_va, p_va) = (_evaluate(net, src, cfg.batch_size, cfg.loss, penalty)
                                      for src in (train_src, val_src))
        row0 = {"epoch": 0, "train_loss": l_tr, "val_loss": l_va, "lr": cfg.lr, "wall_time": 0.0}
        row0 |= _part_columns("train", l_tr, p_tr, penalty) | _part_columns("val", l_va, p_va, penalty)
        prog = _Progress(rows=[row0],
                         epoch=0, best={"epoch": 0, "val_loss": l_va, "bad_epochs": 0}, best_state=_weights(net),
                         wall=time.perf_counter() - t_init)
    if prog.stopped != "early_stopping" and prog.epoch >= cfg.epochs:
        prog.stopped = "max_epochs"
    elif prog.stopped == "max_epochs":
        prog.stopped = None  # more epochs were asked for: continue
    return prog


def _policy_damage(run: Path, best_state: dict) -> str | None:
    """Why the finished run's ``policy.json`` / ``policy.safetensors`` are not the resume checkpoint's best weights
    (missing, unreadable or other values), or None when they are."""
    import torch
    from safetensors.torch import load_file

    from seqampc.policies.checkpoint import META, WEIGHTS, read_meta

    try:
        read_meta(run)
        stored = load_file(str(run / WEIGHTS))
    except Exception as exc:  # noqa: BLE001 -- any unreadable file is damage to report
        return f"its policy files ({WEIGHTS}, {META}) cannot be read ({' '.join(str(exc).split())[:120]})"
    if set(stored) != set(best_state) or not all(torch.equal(stored[k], best_state[k].to(stored[k].dtype))
                                                 for k in stored):
        return f"{run / WEIGHTS} holds other weights than the checkpoint's best ones"
    return None


def _train_epoch(cfg: TrainConfig, net, opt, plateau, train_src: _Source, epoch: int,
                 penalty=None) -> tuple[float, float, dict]:
    """Set epoch ``epoch``'s learning rate (cosine/constant schedules), run one pass of Adam steps over the
    training subset shuffled by a generator seeded by ``(seed, epoch)`` on the imitation loss (plus the
    ``penalty``'s weighted components, if any); returns ``(mean train imitation loss, lr, curve columns of the
    penalty components)``."""
    import torch

    if plateau is None:
        for g in opt.param_groups:
            g["lr"] = _lr_at(cfg, epoch)
    lr = opt.param_groups[0]["lr"]
    net.train()
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
    tot, n, sums = 0.0, 0, {}
    for x, p, y in train_src.batches(cfg.batch_size, gen):
        out = net(x, p)
        err = out - net.normalize_target(y)
        loss = err.square().mean() if cfg.loss == "mse" else err.abs().mean()
        objective = loss
        if penalty is not None:
            parts = penalty.parts(x, net.denormalize(out), p, label=y)
            objective = loss + penalty.loss(parts)
            for k, v in parts.items():
                add = float(v.double().sum()) if k == "feasible" else float(v.detach()) * x.shape[0]
                sums[k] = sums.get(k, 0.0) + add
        opt.zero_grad(set_to_none=True)
        objective.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        tot += float(loss.detach()) * x.shape[0]
        n += x.shape[0]
    parts = {k: v / max(n, 1) for k, v in sums.items()}
    return tot / max(n, 1), lr, _part_columns("train", tot / max(n, 1), parts, penalty)


def _record(cfg: TrainConfig, prog: _Progress, net, train_loss: float, val_loss: float, lr: float,
            wall: float, parts: dict | None = None) -> None:
    """Append epoch ``prog.epoch``'s curve row (plus the penalty columns ``parts``), update the best weights and
    set ``prog.stopped`` (patience exhausted: "early_stopping"; ``epochs`` reached: "max_epochs")."""
    if val_loss < prog.best["val_loss"] * (1 - cfg.min_delta):
        prog.best = {"epoch": prog.epoch, "val_loss": val_loss, "bad_epochs": 0}
        prog.best_state = _weights(net)
    else:
        prog.best["bad_epochs"] += 1
    prog.wall = wall
    prog.rows.append({"epoch": prog.epoch, "train_loss": train_loss, "val_loss": val_loss, "lr": lr,
                      "wall_time": wall} | (parts or {}))
    if prog.best["bad_epochs"] >= cfg.patience:
        prog.stopped = "early_stopping"
    elif prog.epoch >= cfg.epochs:
        prog.stopped = "max_epochs"


def _checkpoint(run: Path, prog: _Progress, net, opt, plateau) -> None:
    """Write the resume checkpoint ``last.pt``."""
    from seqampc.policies.checkpoint import save_torch_state

    save_torch_state(run / _STATE, {
        "epoch": prog.epoch, "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "optimizer": opt.state_dict(), "plateau": plateau.state_dict() if plateau is not None else {},
        "best": prog.best, "best_model": prog.best_state, "rows": prog.rows, "wall_time": prog.wall,
        "stopped": prog.stopped})


def _save_best(cfg: TrainConfig, run: Path, net, prog: _Progress, tr_ds, manifests: dict, identity: dict,
               n_train: int) -> None:
    """Restore the best weights into ``net`` (moved to the CPU) and write ``policy.*`` and ``curves.png``."""
    from seqampc import data
    from seqampc.policies.checkpoint import save_policy
    from seqampc.systems import modules_for
    from seqampc.utils.provenance import provenance

    system, design = tr_ds.system, tr_ds.design
    net.load_state_dict(prog.best_state)
    net.to("cpu")
    save_policy(run, net, {
        "system": system.name, "system_config": system.config_dict(), "system_hash": system.config_hash(),
        "system_modules": modules_for(system), "design_hash": data.design_hash(design.to_dict()),
        "K_delta": np.asarray(design.K_delta).tolist(),
        "datasets": manifests, "dataset_manifest_hash": manifests["train"]["hash"], "run_identity": identity,
        "seed": cfg.seed,
        "fraction": cfg.fraction, "n_train": n_train, "train_config": dataclasses.asdict(cfg),
        "best_epoch": prog.best["epoch"], "best_val_loss": prog.best["val_loss"], "epochs_run": prog.epoch,
        "stopped": prog.stopped, "provenance": provenance(cfg.seed)})
    plot_curves(run, prog.rows, prog.best["epoch"], f"{cfg.policy} on {system.name}: {n_train} samples, best epoch "
                                                    f"{prog.best['epoch']}", loss=cfg.loss)


def train(cfg: TrainConfig, data_dir, val_dir, out, *, on_epoch_end: Callable[[dict], None] | None = None,
          log: Callable[[str], None] | None = None) -> TrainResult:
    """Train (or resume training) a policy on ``data_dir``, early-stopping on ``val_dir``; writes ``out``.

    ``data_dir`` and ``val_dir`` are each a path or a sequence of paths of compatible datasets (same system
    config and design) read as one, rows concatenated in the order given (:func:`seqampc.data.open_union`); the
    run identity then also lists every part's manifest hash (``train_parts``/``val_parts``).

    ``log(message)`` receives one-line progress messages (the CLI prints them; None: silent); ``cfg.progress``
    switches the per-epoch tqdm bar. ``on_epoch_end(row)`` is called after each epoch's row is recorded (an
    exception there aborts the run as a crash would; the run resumes from its last checkpoint).
    """
    from tqdm import tqdm

    from seqampc.utils.io import atomic_write_text
    from seqampc.utils.provenance import provenance

    say = log or (lambda m: None)
    device = resolve_device(cfg.device)
    tr_ds, va_ds, manifests, identity = describe(cfg, data_dir, val_dir)
    system, design = tr_ds.system, tr_ds.design
    content = content_identity(tr_ds, va_ds)
    run, state = open_for_training(out, system, identity, content)
    train_src, val_src, in_memory = _splits(cfg, tr_ds, va_ds, device)
    say(f"{system.name}: {train_src.n} train / {val_src.n} val samples "
        f"({'in memory' if in_memory else 'streamed from Zarr'}, {device})")
    net, opt, plateau = _model(cfg, system, design, train_src, device)
    penalty = _penalty(cfg, system, design)
    prog = _start(cfg, state, net, opt, plateau, train_src, val_src, run, say, penalty)

    meta_run = {"format": RUN_FORMAT, "schema": RUN_SCHEMA, "system": system.name, "identity": identity,
                "train_config": dataclasses.asdict(cfg), "datasets": manifests, "n_train": train_src.n,
                "n_val": val_src.n, "in_memory": in_memory, "device": str(device), "provenance": provenance(cfg.seed),
                "content": content}

    def write_run(status: str, **kw) -> None:
        atomic_write_text(run / _RUN, json.dumps({**meta_run, "status": status, **kw}, indent=1, default=str))

    write_run("running")
    _write_curves(run, prog.rows)
    t_start = time.perf_counter() - prog.wall
    bar = tqdm(total=cfg.epochs, initial=prog.epoch, desc=f"{cfg.policy}/{system.name}", unit="epoch",
               disable=not cfg.progress or prog.stopped is not None, dynamic_ncols=True, leave=False)
    try:
        while prog.stopped is None:
            prog.epoch += 1
            train_loss, lr, parts = _train_epoch(cfg, net, opt, plateau, train_src, prog.epoch, penalty)
            val_loss, val_parts = _evaluate(net, val_src, cfg.batch_size, cfg.loss, penalty)
            if not math.isfinite(val_loss):
                val_loss = float("inf")
            if plateau is not None:
                plateau.step(val_loss)
            _record(cfg, prog, net, train_loss, val_loss, lr, time.perf_counter() - t_start,
                    parts | _part_columns("val", val_loss, val_parts, penalty))
            _write_curves(run, prog.rows)
            if prog.stopped is not None or prog.epoch % cfg.checkpoint_every == 0:
                _checkpoint(run, prog, net, opt, plateau)
            bar.update(1)
            bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}", best=prog.best["epoch"], refresh=False)
            if on_epoch_end is not None:
                on_epoch_end(prog.rows[-1])
    finally:
        bar.close()

    _save_best(cfg, run, net, prog, tr_ds, manifests, identity, train_src.n)
    best = prog.best
    write_run("done", stopped=prog.stopped, best_epoch=best["epoch"], best_val_loss=best["val_loss"],
              epochs_run=prog.epoch, wall_time=prog.wall)
    return TrainResult(run_dir=str(run), policy=cfg.policy, n_parameters=net.n_parameters(), best_epoch=best["epoch"],
                       best_val_loss=best["val_loss"], epochs_run=prog.epoch, stopped=prog.stopped,
                       n_train=train_src.n, n_val=val_src.n, wall_time=prog.wall, curve=prog.rows)
