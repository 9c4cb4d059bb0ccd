"""``seqampc evaluate``: open-loop and closed-loop studies of one trained policy on a test dataset.

Writes to ``EVAL/``:

* ``metrics.json`` -- every number with its sample count and 95% interval (schema below), the configs, the
  provenance (date, machine, versions, git commit, seed) and the wall time of each stage;
* ``curves.json`` -- the run's training curves (copied, so the directory is self-contained);
* ``rollouts.npz`` -- a few example rollouts (naive and wrapped, same start) for the figures (plain arrays);
* ``outcomes.npz`` -- the per-point outcomes behind the percentages (plain arrays, for the report's intervals
  over seeds and test points, :func:`seqampc.evaluation.stats.bootstrap_difference`): ``open_loop__index`` /
  ``closed_loop__index`` (the test points used), ``open_loop__feasible`` and ``open_loop__successor_feasible``
  per test point; per closed-loop block (``closed_loop__`` / ``closed_loop_disturbed__``) per rollout
  ``naive_safe``, ``wrapped_safe``, ``intervention_rollouts`` (any intervention), ``intervention_steps`` (the
  share of its steps with one), ``target_reached``, ``naive_target_reached``, and ``cost_ratio`` per expert
  rollout (NaN where it is not counted);
* ``learning_curve.png``, ``trajectory.png``.

``metrics.json`` keys (percentages have a ``<key>_ci95 = [low, high]`` Wilson twin): ``system``,
``system_config``, ``policy`` (``mlp``/``rnn``), ``policy_label``, ``seed``, ``training`` {``epochs``,
``best_epoch``, ``n_train``, ``fraction``, ``best_val_loss``, ``stopped``, ``wall_s``; ``dagger_rounds`` only for a
policy trained on DAgger-labelled data}, ``open_loop`` {``n``,
``feasible_pct``, ``successor_feasible_pct``, ``state_fail_pct``, ``terminal_fail_pct``}, ``closed_loop`` (and
``closed_loop_disturbed`` with ``--disturbance``) {``plant``, ``disturbance``, ``n``, ``steps``, ``duration_s``,
``naive_safe_pct``, ``wrapped_safe_pct``, ``intervention_rollouts_pct``, ``intervention_steps_pct``,
``target_reached_pct``, ``naive_target_reached_pct``, ``candidate_ok_steps_pct``, ``safety_intervention_steps_pct``
and ``cost_only_intervention_steps_pct`` (% of all steps with an intervention whose proposal failed State or Term.,
resp. passed both and failed only the cost test), ``safety_intervention_rollouts_pct`` (rollouts with a
safety-driven intervention) and ``cost_only_intervention_rollouts_pct`` (rollouts with interventions, all of them
cost-only), ``reasons_pct`` {``n`` =
intervention steps, ``state``, ``terminal``, ``cost``}, ``reasons_rollouts_pct`` {``n`` = rollouts with an
intervention; share of them in which the reason occurred}, ``cost_ratio`` {``n``, ``mean``, ``mean_ci95``,
``median``} (wrapped policy's closed-loop cost over the expert's from the same start and disturbance),
``expert`` {``n``, ``safe_pct``, ``target_reached_pct``}, ``headline_intervention`` (the name of the
intervention key the protocol reports: ``intervention_rollouts_pct`` for ``paper``, ``intervention_steps_pct``,
the per-step rate, for ``anchor``)}, ``protocol`` {``name`` (``paper``/``anchor``), ``gate``, ``tol``, ``check``
(``tightened``/``untightened``), ``check_kinds``, ``first_candidate``, ``intervention``, ``test_preset``}
(:func:`protocol_settings`; a metrics file without it is ``paper``), ``content`` {``design_hash``, ``test`` (the test
set's ``Dataset.content_record()``: path, manifest hash, content hash, size), ``run`` (the run's ``run.json``
``content``: its design and training/validation data, None for runs trained before it was recorded)}; with
``step_timing`` > 0 ``step_timing`` {``rollouts``, ``steps``, ``repeats``, ``compiled``, ``threads``,
``accepted_pct``, per piece ``step`` / ``policy`` / ``safe_step`` / ``check`` / ``rti`` / ``expert_warm`` {``n``,
``median_ms``, ``p99_ms``, ``max_ms``, ``max_min_ms``, ``median_min_ms``},
``worst_safe_step_of_expert_median_pct``} (:mod:`seqampc.evaluation.step_timing`); with ``repair`` > 0
``eval_config.repair_settings`` (the resolved :class:`~seqampc.safety.repair.RepairConfig`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.artefacts.evaluation import evaluation_identity  # noqa: F401 -- importable from here as before
from seqampc.evaluation.records import METRICS_SCHEMA
from seqampc.utils.identity import cache_root, require_same
from seqampc.evaluation.closed_loop import ExpertProposer, disturbance_sequence, simulate
from seqampc.evaluation.closed_loop_metrics import closed_loop_block as _closed_loop_block
from seqampc.evaluation.closed_loop_metrics import examples as _examples
from seqampc.evaluation.closed_loop_metrics import summary_line as _summary_line
from seqampc.evaluation.open_loop import open_loop
from seqampc.safety import SafetyFilter, initial_candidate
from seqampc.safety.repair import RepairConfig
from seqampc.safety.wrapper import GATES, check_gate
from seqampc.design.tube import TubeProblem
from seqampc.expert.feasibility import CONSTRAINT_TOL
from seqampc.policies.kinds import POLICY_LABELS
from seqampc.systems.base import CONSTRAINT_KINDS
from seqampc.utils.io import atomic_write_text, read_json
from seqampc.utils.provenance import provenance

__all__ = ["ANCHOR_TOL", "FIRST_CANDIDATES", "POLICY_LABELS", "PROTOCOLS", "EvalConfig", "EvalResult",
           "default_duration", "default_target_tolerance", "evaluate", "evaluation_identity", "protocol_settings"]

PROTOCOLS = ("paper", "anchor")
"""Evaluation protocols (``EvalConfig.protocol``; README "Evaluation protocols"): ``paper``, this code base's
measurement (the paper's text), and ``anchor``, the anchor implementation's conventions (REFERENCE §4)."""
FIRST_CANDIDATES = ("auto", "shifted", "unshifted", "proposal")
"""How a wrapped rollout starts (``EvalConfig.first_candidate``): ``shifted`` -- at the post-action state
``x_1`` of the stored expert solution with that solution shifted (the paper's protocol); ``unshifted`` -- at the
test state ``x_0`` with the stored expert solution itself, compared with the proposal at ``t = 0``; ``proposal``
-- at ``x_0`` with the policy's own first proposal as the candidate (applied at ``t = 0`` either way); ``auto``
-- the protocol's: ``shifted`` for ``paper``, the system's ``evaluation.anchor.first_candidate`` for ``anchor``."""
ANCHOR_TOL = 1e-4
"""The anchor implementation's tolerance on the (untightened) constraint values of its check."""


def default_duration(system) -> float:
    """Closed-loop length [s]: the system's ``evaluation.duration`` (6 s for the quadcopter, 8 s for the
    vehicles' default task, 5 s by default)."""
    return float(system.evaluation.duration)


def default_target_tolerance(system) -> float:
    """``system.target_error`` below which the target counts as reached at the end of a rollout: the system's
    ``evaluation.target_tolerance`` (0.1 m for the quadcopter's position, 0.2 m for a vehicle's, 0.1 by
    default)."""
    return float(system.evaluation.target_tolerance)


@dataclass(frozen=True)
class EvalConfig:
    """What ``seqampc evaluate`` measures (each field's docstring is also its ``--option`` help)."""

    open_loop_points: int = 1000
    """Test points for the open-loop study (all points if the data has fewer)."""
    rollouts: int = 1000
    """Closed-loop rollouts (random test points; the data must hold at least this many)."""
    duration: float | None = None
    """Closed-loop length [s] (None: :func:`default_duration`, per system)."""
    disturbance: bool = False
    """Also run the closed loop with the bounded input disturbance ``||d||_inf <= eps``."""
    disturbance_bound: float | None = None
    """The disturbance bound ``eps`` (None: the system's ``disturbance`` field, which the design assumes)."""
    expert_rollouts: int = 20
    """Rollouts (a prefix of the closed-loop ones) also run with the expert, for the cost ratio and the expert's
    target rate (each costs ``steps`` NMPC solves)."""
    target_tolerance: float | None = None
    """Distance to the target that counts as reached (None: :func:`default_target_tolerance`)."""
    examples: int = 4
    """Example rollouts stored in ``rollouts.npz`` for the figures."""
    seed: int = 0
    """Selects the test points and the disturbance sequences."""
    naive_saturation: bool = True
    """Clip the naive policy's inputs to the actuator limits (see :mod:`seqampc.evaluation.closed_loop`)."""
    project_inputs: bool = True
    """Clip proposals to the tightened input box before the safety wrapper (and the open-loop check) checks them
    (:class:`seqampc.safety.SafetyFilter`)."""
    gate: str = "auto"
    """Cost gate of the safety wrapper: auto (the protocol's: strict under paper, leq under anchor), strict (the
    paper's J(proposal) < J(candidate)), leq (<=) or decrease (J(proposal) <= last applied cost - gamma * last
    stage cost; see README "Safety wrapper"). Stored resolved (auto becomes strict or leq)."""
    gamma: float = 1.0
    """Fraction of the last stage cost the decrease gate demands, in (0, 1] (only used with --gate decrease)."""
    protocol: str = "paper"
    """Measurement conventions: paper (this code base's) or anchor (the anchor implementation's: leq cost gate,
    check of the system's declared rows against the untightened constraints with tolerance 1e-4 and the full
    terminal set, its first candidate, the per-step intervention rate as headline; needs test data of the
    system's anchor preset; README "Evaluation protocols"). Under anchor the gate is leq (--gate auto, the
    default, resolves to it; an explicit strict or decrease is refused)."""
    repair: int = 0
    """Repair iterations k of the safety wrapper: k Gauss-Newton iterations on the tightened OCP from each proposal
    before the check (seqampc.safety.repair; 0: off, the paper's wrapper). The check and the gate decide on the
    repaired proposal, so safety is unchanged."""
    step_timing: int = 0
    """Rollouts (a prefix of the closed-loop ones, nominal plant) rerun one state at a time through the deployed
    controller to time each control step (seqampc.evaluation.step_timing: policy forward, the compiled safe step
    with its repair, the check alone, one real-time iteration and the expert's warm solve; median, p99, max);
    0: not timed."""
    first_candidate: str = "auto"
    """First candidate of a wrapped rollout: auto (the protocol's), shifted (post-action state of the stored
    expert solution, shifted), unshifted (the test state with the stored solution itself) or proposal (the test
    state with the policy's own first proposal)."""
    figures: bool = True
    """Render the PNG figures."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self)  # types of every field; NaN and inf refused
        for f in ("open_loop_points", "rollouts"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise SeqampcError(f"{f} must be an integer >= 1; got {v!r}")
        if not (isinstance(self.expert_rollouts, int) and 0 <= self.expert_rollouts <= self.rollouts):
            raise SeqampcError(f"expert_rollouts must be an integer in [0, rollouts={self.rollouts}]; got "
                               f"{self.expert_rollouts!r}")
        if self.duration is not None and not (isinstance(self.duration, (int, float)) and self.duration > 0):
            raise SeqampcError(f"duration must be > 0 s; got {self.duration!r}")
        if self.disturbance_bound is not None and not (0 <= self.disturbance_bound < 1):
            raise SeqampcError(f"disturbance_bound must be in [0, 1); got {self.disturbance_bound!r}")
        if self.target_tolerance is not None and not self.target_tolerance > 0:
            raise SeqampcError(f"target_tolerance must be > 0; got {self.target_tolerance!r}")
        if self.protocol not in PROTOCOLS:
            raise SeqampcError(f"protocol must be one of {', '.join(PROTOCOLS)}; got {self.protocol!r}")
        if self.first_candidate not in FIRST_CANDIDATES:
            raise SeqampcError(f"first_candidate must be one of {', '.join(FIRST_CANDIDATES)}; got "
                               f"{self.first_candidate!r}")
        if self.gate not in ("auto", *GATES):  # named before the protocol's check below
            raise SeqampcError(f"gate must be one of auto, {', '.join(GATES)} (the safety wrapper's cost gate); got "
                               f"{self.gate!r}")
        if self.protocol == "anchor" and (self.gate not in ("auto", "leq") or self.gamma != 1.0):
            gate_wrong = self.gate not in ("auto", "leq")
            what = f"--gate {self.gate}" if gate_wrong else f"--gamma {self.gamma:g}"
            raise SeqampcError(f"protocol anchor uses the anchor implementation's cost gate (leq), not {what}; drop "
                               f"{what}{' (or pass --gate leq)' if gate_wrong else ''}, or use --protocol paper")
        if self.gate == "auto":  # the protocol's gate, stored resolved: the config (and its identity) says what runs
            object.__setattr__(self, "gate", "leq" if self.protocol == "anchor" else "strict")
        check_gate(self.gate, self.gamma)
        if isinstance(self.repair, bool) or not (isinstance(self.repair, int) and self.repair >= 0):
            raise SeqampcError(f"repair must be an integer >= 0 (Gauss-Newton iterations; 0: off); got {self.repair!r}")
        if isinstance(self.step_timing, bool) or not (isinstance(self.step_timing, int)
                                                      and 0 <= self.step_timing <= self.rollouts):
            raise SeqampcError(f"step_timing must be an integer in [0, rollouts={self.rollouts}] (rollouts timed one "
                               f"state at a time; 0: off); got {self.step_timing!r}")
        for f in ("examples", "seed"):  # a seed seeds numpy's generators, which refuse negative ones
            if not (isinstance(getattr(self, f), int) and getattr(self, f) >= 0):
                raise SeqampcError(f"{f} must be an integer >= 0; got {getattr(self, f)!r}")


def protocol_settings(cfg: EvalConfig, system) -> dict:
    """What ``cfg.protocol`` (and ``cfg.first_candidate``) make the evaluation of ``system`` do, resolved:
    ``{"name", "gate", "tol", "check", "check_kinds", "first_candidate", "intervention", "test_preset"}``
    (``check``: ``"tightened"`` or ``"untightened"``; ``intervention``: the closed-loop key of the headline
    intervention rate). Stored as ``metrics.json["protocol"]``."""
    anchor = cfg.protocol == "anchor"
    conventions = system.evaluation.anchor
    fc = cfg.first_candidate
    if fc == "auto":
        fc = conventions.first_candidate if anchor else "shifted"
    kinds = conventions.check_kinds if anchor else CONSTRAINT_KINDS
    kinds = [k for k in CONSTRAINT_KINDS if k in kinds and k in system.constraint_kinds]  # the kinds checked
    return {"name": cfg.protocol, "gate": cfg.gate, "tol": ANCHOR_TOL if anchor else CONSTRAINT_TOL,
            "check": "untightened" if anchor else "tightened", "check_kinds": kinds, "first_candidate": fc,
            "intervention": "intervention_steps_pct" if anchor else "intervention_rollouts_pct",
            "test_preset": (conventions.preset or None) if anchor else None}


def _check_protocol_data(cfg: EvalConfig, system, ds, data_dir) -> None:
    """The anchor protocol evaluates on test scenarios of the system's ``evaluation.anchor.preset``: one line
    unless the test data was generated with it."""
    from seqampc.systems import PRESETS

    preset = system.evaluation.anchor.preset if cfg.protocol == "anchor" else ""
    if not preset:
        return
    want = PRESETS.get(preset, {}).get(system.name, {})
    got = ds.system
    if got.replace(**want).config_dict() != got.config_dict():
        sets = ", ".join(f"{k}={v!r}" for k, v in want.items())
        raise SeqampcError(f"--protocol anchor evaluates {system.name} on the test scenarios of system preset "
                           f"{preset!r} ({sets}); {data_dir} was not generated with it: generate a test set with "
                           f"`seqampc generate --system {system.name} --preset {preset} --split test ...`")


def _load(run_dir, data_dir):
    from seqampc import data as sdata
    from seqampc import policies

    run_dir, data_dir = Path(run_dir), Path(data_dir)
    if not run_dir.is_dir():
        raise SeqampcError(f"run {run_dir} does not exist; pass the --out folder of `seqampc train`")
    if (run_dir / "run.json").exists():  # read again for metrics.json: a damaged one fails now, not after the work
        read_json(run_dir / "run.json", f"retrain {run_dir} (or restore its run.json)")
    policy = policies.load(run_dir)
    ds = sdata.open_dataset(data_dir)
    s = policy.system
    want = {"system": s.name, "system_hash": s.config_hash(),  # the policy's; design_hash where it records one
            "system_config": s.config_dict()}  # compared so that a mismatch names the differing fields
    found = {"system": ds.system.name, "system_hash": ds.system.config_hash(),
             "design_hash": sdata.design_hash(ds.attrs["design"]), "system_config": ds.system.config_dict()}
    if want["system_hash"] == found["system_hash"]:
        del want["system_config"]  # sampling-only fields (outside the hash) may differ: not a mismatch
    require_same("test dataset", want, found, str(data_dir), f"{run_dir} was trained for {s.name}: evaluate on "
                 f"test data of the same system config")
    if policy.meta.get("design_hash") is not None:
        require_same("test dataset", {"design_hash": policy.meta["design_hash"]}, found, str(data_dir),
                     f"use test data generated with the robust design of {run_dir}'s training data")
    if len(ds) == 0:
        raise SeqampcError(f"{data_dir} has no samples; generate test data first")
    ds.check_integrity()  # the whole test set decodes (a damaged chunk is one line naming the file)
    return policy, ds


@dataclass(frozen=True)
class EvalResult:
    """What :func:`evaluate` returns: the folder it wrote and the metrics it wrote there."""

    out_dir: str
    """The EVAL folder (``metrics.json``, ``curves.json``, ``rollouts.npz``, figures)."""
    metrics: dict = dataclasses.field(repr=False)
    """The content of ``out_dir/metrics.json`` (keys: the module docstring)."""

    @property
    def metrics_path(self) -> Path:
        """``out_dir/metrics.json``."""
        return Path(self.out_dir) / "metrics.json"

    @property
    def open_loop(self) -> dict:
        """``metrics["open_loop"]``: the open-loop feasibility shares (Table 1)."""
        return self.metrics["open_loop"]

    @property
    def closed_loop(self) -> dict:
        """``metrics["closed_loop"]``: the nominal closed-loop study (Table 2)."""
        return self.metrics["closed_loop"]

    @property
    def closed_loop_disturbed(self) -> dict | None:
        """``metrics["closed_loop_disturbed"]`` (with ``EvalConfig.disturbance``), else None."""
        return self.metrics.get("closed_loop_disturbed")

    @property
    def figures(self) -> dict:
        """``{figure name: file name in out_dir}`` of the figures written."""
        return self.metrics.get("figures", {})


def evaluate(run_dir, data_dir, out_dir, cfg: EvalConfig | None = None, *,
             log: Callable[[str], None] | None = None) -> EvalResult:
    """Evaluate the policy in ``run_dir`` on the test data ``data_dir``; write ``out_dir`` (see module doc).

    ``log(message)`` receives one-line messages (a summary per closed loop; None: silent); ``cfg.progress``
    switches the tqdm bars. Returns an :class:`EvalResult` (``.metrics`` is what ``metrics.json`` holds).
    """
    from seqampc.utils.io import check_writable

    cfg = cfg or EvalConfig()
    say = log or (lambda m: None)
    check_writable(out_dir, "out_dir")  # before the policy and the data are loaded
    t0 = time.perf_counter()
    timings: dict = {}
    policy, ds = _load(run_dir, data_dir)
    s, design = policy.system, ds.design
    M = len(ds)
    if M < cfg.rollouts:
        raise SeqampcError(f"{data_dir} has {M} test points, fewer than the {cfg.rollouts} rollouts requested; "
                           f"generate more test data or lower --rollouts")
    _check_protocol_data(cfg, s, ds, data_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    proto = protocol_settings(cfg, s)
    problem = TubeProblem.anchor(s, design) if cfg.protocol == "anchor" else None  # None: the design's own
    filt = SafetyFilter(s, design, tol=proto["tol"], project=cfg.project_inputs, problem=problem,
                        gate=proto["gate"], gamma=cfg.gamma, repair=repair_config(cfg))
    rng = np.random.default_rng(cfg.seed)
    perm = rng.permutation(M)
    n_ol = min(cfg.open_loop_points, M)
    ol_idx = np.sort(perm[:n_ol])
    cl_idx = np.sort(rng.permutation(M)[:cfg.rollouts])

    def propose(x, p):
        return policy.decisions(x, p)

    # ---- open loop
    say(f"open loop: {n_ol} test points")
    x0 = np.asarray(ds.x0[ol_idx])
    p0 = np.asarray(ds.p[ol_idx]) if s.n_p else None
    ol = open_loop(s, design, propose, x0, p0, project=cfg.project_inputs, problem=problem, tol=proto["tol"])
    outcomes = {"open_loop__index": ol_idx, "closed_loop__index": cl_idx}
    outcomes |= {f"open_loop__{k}": v for k, v in ol.pop("_masks").items()}
    timings["open_loop_s"] = time.perf_counter() - t0

    # ---- closed loop: from the stored expert solutions, started as the protocol's first candidate says
    p = np.asarray(ds.p[cl_idx]) if s.n_p else None
    x1, V1 = _first_candidates(proto["first_candidate"], s, design, np.asarray(ds.X[cl_idx]),
                               np.asarray(ds.V[cl_idx]), p)
    steps = int(round((cfg.duration or default_duration(s)) / s.Ts))  # noqa: RUF046 -- numpy floats round to floats
    tol = cfg.target_tolerance or default_target_tolerance(s)
    eps = s.disturbance if cfg.disturbance_bound is None else cfg.disturbance_bound
    metrics_cl, examples = _closed_loops(cfg, filt, propose, x1, V1, p, steps, tol, eps, timings, say, outcomes)
    step_times = _step_timing(cfg, policy, filt, x1, V1, p, steps, timings, say) if cfg.step_timing else None

    # ---- files
    for block in metrics_cl.values():
        block["headline_intervention"] = proto["intervention"]  # a key name, not a number
    metrics = _metrics(cfg, policy, run_dir, data_dir, ds, ol, metrics_cl, steps, tol, eps) | {"protocol": proto} \
        | ({"step_timing": step_times} if step_times is not None else {})
    curves = Path(run_dir) / "curves.json"
    rows = json.loads(curves.read_text()) if curves.exists() else []
    atomic_write_text(out / "curves.json", json.dumps(rows, indent=0))
    for name, arrays in (("rollouts", examples), ("outcomes", outcomes)):  # before metrics.json, the last file
        if arrays is not None:
            tmp = out / f"{name}.tmp.npz"
            np.savez_compressed(tmp, **arrays)
            tmp.replace(out / f"{name}.npz")
    figs = {}
    if cfg.figures:
        t2 = time.perf_counter()
        figs = _figures(s, out, rows, metrics, examples, say)
        timings["figures_s"] = time.perf_counter() - t2
    metrics["figures"] = figs
    timings["total_s"] = time.perf_counter() - t0
    metrics["timings_s"] = timings
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1, default=_json_default))
    return EvalResult(out_dir=str(out), metrics=metrics)


def repair_config(cfg: EvalConfig) -> RepairConfig | None:
    """The wrapper's repair step of ``cfg`` (``RepairConfig(iterations=cfg.repair)``, the other fields at their
    defaults; None with ``repair = 0``)."""
    return RepairConfig(iterations=cfg.repair) if cfg.repair else None


def repair_settings(cfg: EvalConfig) -> dict | None:
    """The resolved settings of :func:`repair_config` (:meth:`RepairConfig.to_dict`), as stored in
    ``metrics.json["eval_config"]["repair_settings"]`` and in the evaluation's identity (None without repair)."""
    rc = repair_config(cfg)
    return None if rc is None else rc.to_dict()


def _step_timing(cfg: EvalConfig, policy, filt: SafetyFilter, x1, V1, p, steps: int, timings: dict, say) -> dict:
    """``metrics["step_timing"]``: the first ``cfg.step_timing`` wrapped rollouts timed one state at a time
    (:func:`seqampc.evaluation.step_timing.time_steps`; the expert's warm solves from the same starts); its wall
    time goes into ``timings``."""
    from seqampc import expert as sexpert
    from seqampc.evaluation.step_timing import time_steps

    t0 = time.perf_counter()
    R = cfg.step_timing
    say(f"step timing: {R} rollouts one state at a time (compiling the deployed step)")
    out = time_steps(policy, filt.design, x1[:R], None if V1 is None else V1[:R], None if p is None else p[:R],
                     steps, tol=filt.tol, project=filt.project,
                     problem=filt.problem, gate=filt.gate, gamma=filt.gamma,
                     repair=repair_config(cfg), expert=sexpert.RobustNMPC(filt.system, filt.design))
    ss, ex = out["safe_step"], out["expert_warm"]
    if ex.get("n"):  # both sides as the fastest of their repeats: the compute times, without scheduling noise
        out["worst_safe_step_of_expert_median_pct"] = 100 * ss["max_min_ms"] / ex["median_min_ms"]
    say(f"step timing: safe step median {ss['median_ms']:.3f} ms, max {ss['max_ms']:.3f} ms (fastest of "
        f"{out['repeats']}: {ss['max_min_ms']:.3f} ms), expert warm solve median "
        f"{ex.get('median_min_ms', math.nan):.3f} ms")
    timings["step_timing_s"] = time.perf_counter() - t0
    return out


def _first_candidates(mode: str, s, design, X, V, p):
    """Start states ``[B, nx]`` and first candidates ``[B, N, nu]`` (None: the policy's first proposal) of the
    wrapped rollouts from stored expert solutions ``X [B, N+1, nx]``, ``V [B, N, nu]`` (:data:`FIRST_CANDIDATES`)."""
    if mode == "shifted":
        return initial_candidate(s, design, X, V, p)
    return np.array(X[:, 0]), (np.array(V) if mode == "unshifted" else None)


def _closed_loops(cfg: EvalConfig, filt: SafetyFilter, propose, x1, V1, p, steps: int, tol: float, eps: float,
                  timings: dict, say, outcomes: dict) -> tuple[dict, dict | None]:
    """The closed-loop study from the post-action states ``x1 [B, nx]`` with candidates ``V1 [B, N, nu]``: the
    naive and wrapped policy (and, on the first ``expert_rollouts``, the wrapped expert) for ``steps`` steps on
    the nominal plant and, with ``cfg.disturbance``, under the input disturbance ``||d||_inf <= eps``.

    Returns ``({"closed_loop": block[, "closed_loop_disturbed": block]}, nominal example rollouts)``; each
    plant's wall time goes into ``timings``, its per-rollout outcomes into ``outcomes`` (``<block>__<name>``)."""
    from tqdm.auto import tqdm

    from seqampc import expert as sexpert

    s, design = filt.system, filt.design
    plants = [("nominal", 0.0)] + ([("disturbed", float(eps))] if cfg.disturbance else [])
    mpc = sexpert.RobustNMPC(s, design) if cfg.expert_rollouts else None
    metrics_cl, examples = {}, None
    for label, e in plants:
        t1 = time.perf_counter()
        D = disturbance_sequence(s, cfg.rollouts, steps, e, cfg.seed + 1)
        with tqdm(total=steps, desc=f"closed loop ({label}, {cfg.rollouts} rollouts)", unit="step",
                  disable=not cfg.progress, leave=False) as bar:
            res = simulate(filt, propose, x1, V1, p, steps, disturbance=D, saturate=cfg.naive_saturation,
                           on_step=lambda t: bar.update(1))
        ex_res = None
        if mpc is not None:
            ne = cfg.expert_rollouts
            pe = None if p is None else p[:ne]
            ex_res = _cached_expert(mpc, filt, x1[:ne], None if V1 is None else V1[:ne], pe, steps, D[:, :ne],
                                    cfg.progress, label)
        key = "closed_loop" if label == "nominal" else "closed_loop_disturbed"
        metrics_cl[key] = _closed_loop_block(s, res, ex_res, p, tol, steps, e, label)
        outcomes |= {f"{key}__{k}": v for k, v in metrics_cl[key].pop("_outcomes").items()}
        timings[f"{key}_s"] = time.perf_counter() - t1
        if label == "nominal":
            examples = _examples(s, res, p, cfg.examples, tol)
        say(_summary_line(key, metrics_cl[key]))
    return metrics_cl, examples


def _metrics(cfg: EvalConfig, policy, run_dir, data_dir, ds, ol: dict, metrics_cl: dict, steps: int, tol: float,
             eps: float) -> dict:
    """``metrics.json`` without ``figures`` and ``timings_s`` (see the module docstring for the keys)."""
    s = policy.system
    meta = policy.meta
    run_json = Path(run_dir) / "run.json"
    run_info = read_json(run_json, f"retrain {run_dir} (or restore its run.json)") if run_json.exists() else {}
    return {
        "schema": METRICS_SCHEMA, "system": s.name, "system_config": s.config_dict(), "system_hash": s.config_hash(),
        "policy": policy.kind, "policy_label": POLICY_LABELS.get(policy.kind, policy.kind),
        "seed": int(meta.get("seed", 0)), "eval_seed": cfg.seed, "run": str(run_dir), "data": str(data_dir),
        "run_identity": run_info.get("identity"), "n_parameters": int(policy.net.n_parameters()),
        "training": {"epochs": int(meta.get("epochs_run", 0)), "best_epoch": int(meta.get("best_epoch", 0)),
                     "n_train": int(meta.get("n_train", 0)), "fraction": float(meta.get("fraction", 1.0)),
                     "best_val_loss": float(meta.get("best_val_loss", math.nan)), "stopped": meta.get("stopped"),
                     "wall_s": float(run_info.get("wall_time", math.nan)),
                     "device": run_info.get("device"), **_dagger_rounds(meta)},
        "test_data": {"n": int(len(ds)), "manifest": _manifest(ds)},
        "content": {"design_hash": ds.manifest()["design_hash"], "test": ds.content_record(),
                    "run": run_info.get("content")},
        "open_loop": ol, **metrics_cl,
        "eval_config": dataclasses.asdict(cfg) | {"steps": steps, "target_tolerance": tol,
                                                  "disturbance_bound": float(eps)}
        | ({"repair_settings": repair_settings(cfg)} if cfg.repair else {}),
        "provenance": provenance(cfg.seed) | {"command": " ".join(["seqampc"] + sys.argv[1:])
                                              if Path(sys.argv[0]).name == "seqampc" else " ".join(sys.argv)},
    }


def _dagger_rounds(meta: dict) -> dict:
    """``{"dagger_rounds": k}`` for a policy trained on DAgger-labelled data (``seqampc aggregate``: the highest
    ``labels.round`` among its training datasets' manifests), ``{}`` otherwise (metrics.json unchanged)."""
    train = (meta.get("datasets") or {}).get("train") or {}
    rounds = [int((m.get("labels") or {}).get("round") or 0) for m in (train.get("parts") or [train])
              if isinstance(m, dict)]
    return {"dagger_rounds": max(rounds)} if rounds and max(rounds) > 0 else {}


def _cached_expert(mpc, filt, x1, V1, p, steps, D, progress, label) -> dict:
    """The expert's wrapped closed loop from ``x1`` (cached on disk: identical for every policy evaluated on the
    same test points, so a study solves it once per system, seed and plant)."""
    import hashlib

    from tqdm.auto import tqdm

    from seqampc.evaluation.closed_loop import ClosedLoopResult

    s = mpc.system
    h = hashlib.sha256()
    key = [s.config_hash(), filt.design.to_dict(), mpc.config.identity(), steps]  # margins at 0 left out
    if filt.gate != "strict":  # the gate decides what the wrapped expert applies (strict: the key it always had)
        key.append([filt.gate, filt.gamma])
    if not filt.problem.is_default or filt.tol != CONSTRAINT_TOL:  # so do the check and its tolerance
        key.append([filt.problem.identity(), filt.tol, V1 is None])
    h.update(json.dumps(key, sort_keys=True, default=str).encode())
    for a in (x1, np.zeros(0) if V1 is None else V1, p if p is not None else np.zeros(0), D):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    path = cache_root("expert_closed_loop") / f"{s.name}-{h.hexdigest()[:20]}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            flags = {k[5:]: z[k] for k in z.files if k.startswith("flag_")}
            return {"wrapped": ClosedLoopResult(X=z["X"], U=z["U"], g_max=z["g_max"], tol=filt.tol, flags=flags)}
    ne = x1.shape[0]
    with tqdm(total=ne * steps, desc=f"expert closed loop ({label}, {ne} rollouts)", unit="solve",
              disable=not progress, leave=False) as bar:
        prop = ExpertProposer(mpc, on_solve=lambda: bar.update(1))
        res = simulate(filt, prop, x1, V1, p, steps, disturbance=D, naive=False)
    r = res["wrapped"]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, X=r.X, U=r.U, g_max=r.g_max, **{f"flag_{k}": v for k, v in r.flags.items()})
    tmp.replace(path)
    return res


def _manifest(ds) -> dict:
    return ds.manifest()


def _figures(s, out: Path, rows, metrics, examples, say) -> dict:
    from seqampc.evaluation import figures

    figs = {}
    label = metrics["policy_label"]
    if rows:
        figures.learning_curves([(label, rows)], out / "learning_curve.png",
                                title=f"{label} on {s.name} ({metrics['training']['n_train']} samples)")
        figs["learning_curve"] = "learning_curve.png"
    if examples is not None and len(examples["index"]):
        figures.trajectory_figure(s, examples, out / "trajectory.png", title=f"{label} on {s.name}")
        figs["trajectory"] = "trajectory.png"
    return figs


def _json_default(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)
