"""DAgger rounds (``seqampc aggregate``): roll out the policy, label the states it visits, retrain warm-started.

Round ``k = 1 .. K`` of :func:`aggregate` on ``DIR``:

1. **rollouts**: ``rollouts`` starts drawn from the training data ``D`` (several datasets are read as one; rows
   seeded by ``(seed, k)``; each starts, as in ``seqampc evaluate``, from the post-action state of its stored
   expert solution with the shifted plan as the safe candidate) are simulated with the current policy (round 1:
   ``--run``; round ``k``: ``DIR/round_<k-1>/run``), naive and wrapped (:class:`seqampc.safety.SafetyFilter`,
   default gate), on the nominal plant and with the bounded input disturbance
   (:func:`seqampc.evaluation.closed_loop.simulate`). With ``beta > 0`` the naive loop applies
   ``(1 - beta) * policy + beta * expert`` decisions (Hose's mixture; one expert solve per rollout and step), the
   wrapped loop the policy alone.
2. **collect**: the visited states ``x_t`` (``t >= 1``, every ``stride``-th step) of every loop, up to the first
   step that violates a constraint, finite, inside the operating box and not yet at the target; deduplicated on a
   grid of ``dedup`` times the box size; at most ``max_states`` of them (seeded subset). Written to
   ``DIR/round_<k>/states.npz`` (with the scenario ``p`` of each state's rollout) before labelling starts.
3. **label**: :func:`seqampc.data.label.label` with the expert config of ``D`` (its first dataset) into
   ``DIR/round_<k>/data`` (rows marked ``round = k``; states the expert cannot solve are its ``rejected/`` rows).
   With ``val_share > 0`` a seeded share of the round's states is labelled apart into ``DIR/round_<k>/val``:
   the rounds' held-out states.
4. **train**: the source run's training config (``lr`` if given), ``epochs`` epochs, warm-started from the
   previous policy (``TrainConfig.init_from``), on ``D + round_1/data + ... + round_k/data`` (multi-dataset
   training), early stopping on ``--val + round_1/val + ... + round_k/val``, into ``DIR/round_<k>/run``. The
   held-out states matter: ``--val`` holds states of the sampled starts only, and a round's training, which
   fits the states the policy visits, can leave its loss there unchanged or slightly worse, so early stopping
   on ``--val`` alone restored the warm start in most rounds (``val_share`` 0; measured on the kinematic
   vehicle's ``reach`` task: 3 of 4 rounds of two seeds kept epoch 0, ``benchmarks/results/vehicle_task.md``).
5. **metrics**: ``DIR/round_<k>/metrics.json`` (rollout statistics of the policy rolled out, counts of states
   visited / collected / labelled / accepted, the training result and, with ``evaluate``, the same rollouts with
   the new policy); ``DIR/rounds.csv`` one row per finished round.

Resume: ``DIR/aggregate.json`` holds the identity (config without ``rounds``/``workers``/``progress``, the source
run's identity hash, the datasets' hashes); a rerun with the same identity skips finished rounds (their
``metrics.json``), reuses ``states.npz``, and lets the labeller and the trainer continue what they had finished
(their own resume); a larger ``--rounds`` adds rounds. Another identity is refused in one line.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.utils.io import atomic_open, atomic_write_text

__all__ = ["AggregateConfig", "AggregateResult", "RoundResult", "aggregate", "collect_states", "held_out_split",
           "is_finished"]

_NOT_IDENTITY = ("rounds", "workers", "progress")
"""AggregateConfig fields that may change when ``DIR`` is resumed."""


@dataclass(frozen=True)
class AggregateConfig:
    """What ``seqampc aggregate`` does per DAgger round (each field's docstring is also its ``--option`` help)."""

    rounds: int = 1
    """DAgger rounds K (rerun with a larger K to add rounds)."""
    rollouts: int = 32
    """Closed-loop rollouts per round and loop (naive and wrapped, nominal and disturbed)."""
    steps: int = 0
    """Closed-loop steps per rollout (0: the system's evaluation duration / Ts)."""
    beta: float = 0.0
    """Expert share of the naive rollouts' decisions, in [0, 1) (0: the policy alone, no expert solve in the
    rollouts)."""
    disturbed: bool = True
    """Also roll out with the bounded input disturbance the design assumes."""
    stride: int = 1
    """Keep every stride-th visited state."""
    max_states: int = 0
    """Label at most this many states per round (a seeded subset; 0: all collected)."""
    dedup: float = 1e-3
    """Deduplication grid, as a fraction of the operating box (states in one cell count once)."""
    epochs: int = 50
    """Training epochs per round (warm-started from the previous round's policy)."""
    val_share: float = 0.2
    """Share in [0, 1) of each round's states held out (labelled apart) for early stopping, with ``--val`` and
    the earlier rounds' held-out states (0: early stopping on ``--val`` alone, as before this field)."""
    lr: float = 0.0
    """Initial learning rate of each round's training (0: the source run's); a warm start usually wants less."""
    evaluate: bool = True
    """Also roll out the retrained policy from the same starts (the round's after-statistics)."""
    chunk_size: int = 32
    """States per labelling chunk (the resume granularity)."""
    seed: int = 0
    """Seeds the rollout starts, the disturbance and the state subset."""
    workers: int | None = None
    """Expert worker processes (None: all cores; 1 runs in-process)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self)
        for name in ("rounds", "rollouts", "stride", "epochs", "chunk_size"):
            if getattr(self, name) < 1:
                raise SeqampcError(f"{name} must be an integer >= 1; got {getattr(self, name)!r}")
        for name in ("steps", "max_states", "seed"):
            if getattr(self, name) < 0:
                raise SeqampcError(f"{name} must be an integer >= 0; got {getattr(self, name)!r}")
        if self.workers is not None and self.workers < 1:
            raise SeqampcError(f"workers must be an integer >= 1; got {self.workers!r}")
        if not 0 <= self.beta < 1:
            raise SeqampcError(f"beta must be in [0, 1); got {self.beta!r}")
        if self.lr < 0:
            raise SeqampcError(f"lr must be >= 0; got {self.lr!r}")
        if not 0 <= self.val_share < 1:
            raise SeqampcError(f"val_share must be in [0, 1); got {self.val_share!r}")
        if not 0 < self.dedup < 1:
            raise SeqampcError(f"dedup must be in (0, 1); got {self.dedup!r}")

    def identity(self) -> dict:
        out = {k: v for k, v in dataclasses.asdict(self).items() if k not in _NOT_IDENTITY}
        if out["val_share"] == 0:  # rounds from before the field: their identity stays what it was
            out.pop("val_share")
        return out


@dataclass(frozen=True)
class RoundResult:
    """One finished round: its folder and ``metrics.json`` content."""

    round: int
    """The round ``k`` (1-based)."""
    path: str
    """``DIR/round_<k>``."""
    metrics: dict
    """What ``metrics.json`` holds (module docstring, step 5)."""

    def line(self) -> str:
        m, r = self.metrics, self.metrics["rollouts"]
        return (f"round {self.round}: {m['states']['labelled']} states labelled ({m['states']['accepted']} accepted) "
                f"from {m['states']['visited']} visited; rolled-out policy: wrapped safe {r['wrapped_safe_pct']:.1f}%, "
                f"interventions {r['intervention_steps_pct']:.1f}% of steps; best val loss "
                f"{m['train']['best_val_loss']:.4g} -> {self.path}/run")


@dataclass(frozen=True)
class AggregateResult:
    """What :func:`aggregate` returns: every round of ``DIR`` up to ``rounds``, finished earlier or now."""

    out_dir: str
    """The rounds folder ``DIR``."""
    rounds: tuple
    """One :class:`RoundResult` per round, in order."""

    @property
    def run_dir(self) -> str:
        """The last round's training run (the policy to evaluate or deploy)."""
        return str(Path(self.rounds[-1].path) / "run")

    def line(self) -> str:
        return "\n".join(r.line() for r in self.rounds)


# ---------------------------------------------------------------------------------------------------------------
# rollouts and state collection
# ---------------------------------------------------------------------------------------------------------------
def _starts(ds, n: int, seed: int, k: int):
    """``(x1, V1, p)`` of ``n`` training rows seeded by ``(seed, k)`` (post-action state, shifted expert plan)."""
    from seqampc.safety import initial_candidate

    s = ds.system
    idx = np.sort(np.random.default_rng([seed, k, 0xDA]).choice(len(ds), size=min(n, len(ds)), replace=False))
    p = np.asarray(ds.p[idx]) if s.n_p else None
    x1, V1 = initial_candidate(s, ds.design, np.asarray(ds.X[idx]), np.asarray(ds.V[idx]), p)
    return x1, V1, p


def _proposer(policy, beta: float, expert):
    """The naive loop's decisions: the policy's, mixed with the expert's (NaN expert solves: the policy's)."""
    if beta == 0:
        return policy.decisions

    def propose(x, p):
        V = policy.decisions(x, p)
        Ve = expert(x, p)
        return np.where(np.isfinite(Ve), (1 - beta) * V + beta * Ve, V)

    return propose


def _rollouts(cfg: AggregateConfig, policy, ds, k: int, starts, expert) -> dict:
    """``{"nominal": {...}, "disturbed": {...}}`` of :func:`simulate` results (naive and wrapped)."""
    from seqampc.evaluation.closed_loop import disturbance_sequence, simulate
    from seqampc.safety import SafetyFilter

    s = ds.system
    x1, V1, p = starts
    steps = cfg.steps or int(round(float(s.evaluation.duration) / s.Ts))
    filt = SafetyFilter(s, ds.design)
    out = {}
    plants = [("nominal", None)] + ([("disturbed", float(s.disturbance))] if cfg.disturbed else [])
    for name, eps in plants:
        D = None if eps is None else disturbance_sequence(s, x1.shape[0], steps, eps, cfg.seed * 7919 + k)
        naive = simulate(filt, _proposer(policy, cfg.beta, expert), x1, V1, p, steps, disturbance=D, wrapped=False)
        wrapped = simulate(filt, policy.decisions, x1, V1, p, steps, disturbance=D, naive=False)
        out[name] = {"naive": naive["naive"], "wrapped": wrapped["wrapped"]}
    return out


def _stats(s, res: dict, p) -> dict:
    """Safe shares, intervention share and target rates of :func:`_rollouts` results (percent)."""
    out = {}
    for plant, loops in res.items():
        tag = "" if plant == "nominal" else "_disturbed"
        for mode, r in loops.items():
            x_end = r.X[:, -1]
            with np.errstate(all="ignore"):
                reached = s.target_error(x_end, p if s.n_p else None) <= float(s.evaluation.target_tolerance)
            out[f"{mode}_safe_pct{tag}"] = 100.0 * float(r.safe.mean())
            out[f"{mode}_target_reached_pct{tag}"] = 100.0 * float((reached & r.safe).mean())
            if mode == "wrapped":
                out[f"intervention_steps_pct{tag}"] = 100.0 * float(1.0 - r.flags["accepted"].mean())
    out["n"] = int(next(iter(res.values()))["naive"].X.shape[0])
    return out


def collect_states(s, results, p, *, stride: int = 1, dedup: float = 1e-3) -> tuple[np.ndarray, np.ndarray, int]:
    """The states worth labelling from closed-loop results (module docstring, step 2) -> ``(x [n, nx], p [n, n_p],
    visited)``: ``visited`` counts every finite state ``x_t, t >= 1``, reached before a rollout's first
    violation."""
    x_lo, x_hi, _, _ = s.operating_box()
    xs, ps, visited = [], [], 0
    for r in results:
        B, T1, _ = r.X.shape
        pb = np.zeros((B, 0)) if not s.n_p else np.broadcast_to(np.asarray(p, dtype=float), (B, s.n_p))
        safe_so_far = np.cumprod(r.g_max <= r.tol, axis=1).astype(bool)  # [B, T]: steps 0..t all safe
        keep = safe_so_far & np.isfinite(r.X[:, 1:]).all(axis=-1)  # x_{t+1}, t = 0..T-1
        visited += int(keep.sum())
        keep &= (np.arange(T1 - 1) % stride == 0)[None, :]
        b, t = np.nonzero(keep)
        x, pp = r.X[b, t + 1], pb[b]
        inside = np.all((x >= x_lo) & (x <= x_hi), axis=-1)
        with np.errstate(all="ignore"):
            at_target = s.target_error(x, pp if s.n_p else None) <= float(s.evaluation.target_tolerance)
        xs.append(x[inside & ~at_target])
        ps.append(pp[inside & ~at_target])
    x = np.concatenate(xs) if xs else np.zeros((0, s.nx))
    pp = np.concatenate(ps) if ps else np.zeros((0, s.n_p))
    cell = np.floor((x - x_lo) / (dedup * (x_hi - x_lo))).astype(np.int64)
    key = np.concatenate([cell, np.ascontiguousarray(pp).view(np.int64)], axis=1) if s.n_p else cell
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    return x[first], pp[first], visited


# ---------------------------------------------------------------------------------------------------------------
# the rounds
# ---------------------------------------------------------------------------------------------------------------
def _open_dir(out: Path, identity: dict) -> None:
    """Create ``out`` with ``aggregate.json``, or check that the one there has ``identity`` (one line if not)."""
    from seqampc.artefacts.aggregation import AggregationArtefact, payload

    if AggregationArtefact.meta_file(out).exists():
        AggregationArtefact.open(out).require(identity, f"--out {out}", f"choose another --out or delete {out}")
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SeqampcError(f"--out {out} exists and is not a `seqampc aggregate` folder; choose another --out or "
                           f"delete it")
    out.mkdir(parents=True, exist_ok=True)
    from seqampc.utils.provenance import provenance

    atomic_write_text(AggregationArtefact.meta_file(out),
                      json.dumps(payload(identity, provenance(identity["config"]["seed"])), indent=1))


def is_finished(out, run_dir, data_dir, val_dir, cfg: AggregateConfig) -> bool:
    """True iff :func:`aggregate` with these arguments would change nothing in ``out``: its ``aggregate.json``
    holds this identity and rounds ``1 .. cfg.rounds`` have their ``metrics.json`` (the currency test of
    :class:`seqampc.artefacts.AggregationArtefact`; never raises: a missing, foreign or unreadable folder is not
    finished, and :func:`aggregate` itself says what is wrong)."""
    from seqampc.artefacts.aggregation import AggregationArtefact, aggregation_identity

    return AggregationArtefact.is_current(out, lambda: aggregation_identity(cfg, Path(run_dir), data_dir, val_dir),
                                          rounds=cfg.rounds)


def _collect(cfg: AggregateConfig, k: int, policy, ds, starts, rd: Path, expert, say) -> tuple[dict, dict]:
    """Step 1-2 of round ``k`` (or ``states.npz`` of an interrupted attempt): ``({"x0", "p"}, counts/stats)``."""
    f = rd / "states.npz"
    if f.exists():
        with open(f, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            st = {k2: z[k2] for k2 in z.files}
        return {"x0": st["x0"], "p": st["p"]}, json.loads(str(st["info"]))
    s = ds.system
    t0 = time.perf_counter()
    res = _rollouts(cfg, policy, ds, k, starts, expert)
    x, p, visited = collect_states(s, [r for loops in res.values() for r in loops.values()], starts[2],
                                   stride=cfg.stride, dedup=cfg.dedup)
    collected = int(x.shape[0])
    if cfg.max_states and x.shape[0] > cfg.max_states:
        j = np.sort(np.random.default_rng([cfg.seed, k, 0x5A]).choice(x.shape[0], cfg.max_states, replace=False))
        x, p = x[j], p[j]
    info = {"rollouts": _stats(s, res, starts[2]), "states": {"visited": visited, "collected": collected,
                                                              "labelled": int(x.shape[0])},
            "rollout_s": time.perf_counter() - t0}
    rd.mkdir(parents=True, exist_ok=True)
    with atomic_open(f, "wb") as fh:
        np.savez(fh, x0=x, p=p, info=np.array(json.dumps(info)))
    say(f"round {k}: {visited} states visited, {collected} collected, {x.shape[0]} to label")
    return {"x0": x, "p": p}, info


def _round(cfg: AggregateConfig, k: int, out: Path, data_dir, val_dir, ds, train_cfg, prev: Path, say,
           expert_factory) -> RoundResult:
    """Round ``k`` (module docstring): rollouts of ``prev``'s policy, labels, warm-started training, metrics."""
    from seqampc import policies
    from seqampc.data.label import label
    from seqampc.training import train

    rd = out / f"round_{k}"
    policy = policies.load(prev, ds.system)
    starts = _starts(ds, cfg.rollouts, cfg.seed, k)
    states, info = _collect(cfg, k, policy, ds, starts, rd, expert_factory() if cfg.beta else None, say)
    t0 = time.perf_counter()
    fit, held = held_out_split(states["x0"].shape[0], cfg.val_share, cfg.seed, k)
    accepted = {}
    for name, rows in (("data", fit), ("val", held)):
        n_acc, lab_line = 0, "no states to label"
        if rows.size:
            summ = label(ds.system, states["x0"][rows], states["p"][rows] if ds.system.n_p else None, rd / name,
                         round=k, seed=cfg.seed, chunk_size=cfg.chunk_size, workers=cfg.workers, design=ds.design,
                         expert_config=_expert_config(ds), progress=cfg.progress, log=say)
            n_acc, lab_line = summ.samples, summ.line()
        accepted[name] = n_acc
        if name == "data" or rows.size:
            say(f"round {k}{' (held out)' if name == 'val' else ''}: {lab_line}")
    label_s = time.perf_counter() - t0
    from seqampc.data.union import as_paths

    parts = [Path(q) for q in as_paths(data_dir)] + [out / f"round_{j}" / "data" for j in range(1, k + 1)
                                                      if _nonempty(out / f"round_{j}" / "data")]
    vals = [Path(q) for q in as_paths(val_dir)] + [out / f"round_{j}" / "val" for j in range(1, k + 1)
                                                    if _nonempty(out / f"round_{j}" / "val")]
    tcfg = dataclasses.replace(train_cfg, init_from=str(prev), epochs=cfg.epochs, progress=cfg.progress,
                               lr=cfg.lr or train_cfg.lr)
    one = lambda qs: [str(q) for q in qs] if len(qs) > 1 else str(qs[0])  # noqa: E731
    tres = train(tcfg, one(parts), one(vals), rd / "run", log=say)
    states_info = {**info["states"], "accepted": accepted["data"]}
    if cfg.val_share:
        states_info |= {"held_out": int(held.size), "held_out_accepted": accepted["val"]}
    metrics = {"round": k, "rollouts": info["rollouts"], "states": states_info,
               "train": {"run": str(rd / "run"), "init_from": str(prev), "datasets": [str(q) for q in parts],
                         "val_datasets": [str(q) for q in vals],
                         "n_train": tres.n_train, "best_epoch": tres.best_epoch, "best_val_loss": tres.best_val_loss,
                         "initial_val_loss": tres.curve[0]["val_loss"], "epochs_run": tres.epochs_run},
               "timing_s": {"rollouts": info["rollout_s"], "label": label_s, "train": tres.wall_time}}
    if cfg.evaluate:
        after = _rollouts(cfg, policies.load(rd / "run", ds.system), ds, k, starts, None)
        metrics["rollouts_after"] = _stats(ds.system, after, starts[2])
    atomic_write_text(rd / "metrics.json", json.dumps(metrics, indent=1))
    return RoundResult(round=k, path=str(rd), metrics=metrics)


def held_out_split(n: int, share: float, seed: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(fit, held)``: sorted row indices of round ``k``'s ``n`` states to train on and to hold out for early
    stopping: a seeded ``round(share * n)`` of them held out (none with ``share`` 0 or fewer than 2 states, so the
    training part is never empty); the same split on every resume."""
    n_held = int(round(share * n)) if n >= 2 else 0
    perm = np.random.default_rng([seed, k, 0x7A1]).permutation(n)
    return np.sort(perm[n_held:]), np.sort(perm[:n_held])


def _nonempty(path: Path) -> bool:
    from seqampc import data

    return (path / "zarr.json").exists() and len(data.open_dataset(path)) > 0


def _expert_config(ds):
    from seqampc.expert import ExpertConfig

    return ExpertConfig.from_identity(ds.attrs["expert"])


def _write_csv(out: Path, results: list[RoundResult]) -> None:
    cols = ["round", "visited", "collected", "labelled", "accepted", "naive_safe_pct", "wrapped_safe_pct",
            "intervention_steps_pct", "wrapped_safe_pct_disturbed", "intervention_steps_pct_disturbed",
            "wrapped_target_reached_pct", "n_train", "best_val_loss", "after_intervention_steps_pct",
            "after_wrapped_target_reached_pct"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in results:
        m = r.metrics
        row = {"round": r.round, **m["states"], **m["rollouts"], "n_train": m["train"]["n_train"],
               "best_val_loss": m["train"]["best_val_loss"]}
        for key in ("intervention_steps_pct", "wrapped_target_reached_pct"):
            row[f"after_{key}"] = m.get("rollouts_after", {}).get(key, "")
        w.writerow({c: (f"{v:.6g}" if isinstance(v, float) else v) for c, v in row.items()})
    atomic_write_text(out / "rounds.csv", buf.getvalue())


def aggregate(run_dir, data_dir, val_dir, out, cfg: AggregateConfig | None = None, *,
              log: Callable[[str], None] | None = None) -> AggregateResult:
    """Run (or resume) ``cfg.rounds`` DAgger rounds from the trained policy ``run_dir`` on the training dataset
    ``data_dir`` (a path, or several compatible ones read as one: their rows give the rollout starts, the first
    one's expert config labels) with validation data ``val_dir`` (a path or several); writes
    ``out`` (module docstring); ``log(message)`` receives one-line progress messages (None: silent). Returns an
    :class:`AggregateResult` (one :class:`RoundResult` per round, finished earlier or now)."""
    from seqampc import data
    from seqampc.artefacts.aggregation import aggregation_identity
    from seqampc.artefacts.run import source_dir, stored_train_config
    from seqampc.expert import RobustNMPC
    from seqampc.policies.checkpoint import read_meta
    from seqampc.training import TrainConfig

    cfg = cfg or AggregateConfig()
    say = log or (lambda m: None)
    run = source_dir(run_dir, "--run")
    ds, val = data.open_union(data_dir, "--data"), data.open_union(val_dir, "--val")  # one line if missing
    data.check_compatible(ds, val)
    tc = stored_train_config(read_meta(run))  # (a run from before RNNConfig.topology: the stacked network)
    train_cfg = TrainConfig(**{k: v for k, v in tc.items() if k in {f.name for f in dataclasses.fields(TrainConfig)}})
    out = Path(out)
    _open_dir(out, aggregation_identity(cfg, run, ds, val))
    results, prev = [], run
    for k in range(1, cfg.rounds + 1):
        rd = out / f"round_{k}"
        if (rd / "metrics.json").exists():
            results.append(RoundResult(round=k, path=str(rd), metrics=json.loads((rd / "metrics.json").read_text())))
            say(f"round {k}: already finished")
        else:
            results.append(_round(cfg, k, out, data_dir, val_dir, ds, train_cfg, prev, say,
                                  lambda: _expert_proposer(RobustNMPC, ds)))
            say(results[-1].line())
        _write_csv(out, results)
        prev = rd / "run"
    return AggregateResult(out_dir=str(out), rounds=tuple(results))


def _expert_proposer(cls, ds):
    from seqampc.evaluation.closed_loop import ExpertProposer

    return ExpertProposer(cls(ds.system, ds.design, _expert_config(ds)))
