"""Typed evaluation records: an ``EVAL/metrics.json`` read once into frozen dataclasses.

:func:`read_record` reads the ``metrics.json`` written by ``seqampc evaluate`` (format: the module docstring of
:mod:`seqampc.evaluation.evaluate`) into an :class:`EvalRecord`; :func:`record_from_dict` builds one from the
parsed dict. The record's attributes are named as the metrics keys they come from
(``record.closed_loop.naive_safe_pct``), with their types checked: a number is a ``float`` (NaN where nothing
was measured), a count an ``int``, a percentage a :class:`Measure` (value in %, its 95 % interval and the count
it is over), and a key the file does not have is ``None`` (an optional block or a number written before seqampc
recorded it). Bad input raises one line of :class:`~seqampc.errors.SeqampcError` naming the file.

**Format version and layouts.** Every ``metrics.json`` carries ``"schema": 1`` (:data:`METRICS_SCHEMA`); a file
of another schema is refused. Within schema 1 the layout grew keys over time, and the migrations of the older
layouts are here, in :data:`MIGRATIONS`, applied in order to a copy of the parsed dict before the record is
built; the record names the ones it needed (:attr:`EvalRecord.migrations`):

* ``protocol`` -- files written before the evaluation protocols have no ``protocol`` block: they measured with
  the paper's protocol (gate: ``eval_config.gate``, else ``strict``; tolerance and rows checked not recorded);
* ``fraction`` -- files written before data scaling have no ``training.fraction``: the full training set (1.0);
* ``plant`` -- closed-loop blocks without ``plant`` / ``disturbance``: ``nominal`` (``closed_loop``) or
  ``disturbed`` (``closed_loop_disturbed``), disturbance 0;
* ``policy_label`` -- files without ``policy_label``: :data:`seqampc.policies.POLICY_LABELS` of the kind;
* ``command`` -- the command line as a top-level ``command`` or ``provenance.argv`` (a list): moved to
  ``provenance.command`` (a string).

Keys added later without a value to migrate to stay ``None`` (the safety-driven / cost-only split of the
interventions, ``content``, ``training.dagger_rounds`` -> 0).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path

from seqampc.artefacts.evaluation import SCHEMA as _EVALUATION_SCHEMA
from seqampc.errors import SeqampcError
from seqampc.policies.kinds import POLICY_LABELS

__all__ = ["LEVER_FIELDS", "METRICS_SCHEMA", "MIGRATIONS", "ClosedLoop", "Content", "CostRatio", "EvalRecord",
           "Expert", "Measure", "OpenLoop", "PieceTime", "Protocol", "Provenance", "Reasons", "StepTiming",
           "Training", "migrate", "read_record", "record_from_dict"]

METRICS_SCHEMA = _EVALUATION_SCHEMA
"""The ``schema`` of the ``metrics.json`` files this version reads (and ``seqampc evaluate`` writes)."""

LEVER_FIELDS = ("loss", "feasibility_weight", "terminal_weight", "feasibility_margin", "cost_weight")
"""TrainConfig fields of the issue-#12 levers: a run's identity records them only when they are not the paper's
training (MSE, no penalties), so a run with any of them is a variant (:attr:`EvalRecord.levers`)."""


class _Malformed(ValueError):
    """A value of the wrong type; :func:`record_from_dict` turns it into one :class:`SeqampcError` line."""


# ----------------------------------------------------------------------------------------------------------------
# the record
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Measure:
    """One measured number: a percentage (``value`` in %), a mean or a median."""

    value: float
    """The number (NaN where nothing was measured, e.g. a rate over no samples)."""
    ci95: tuple[float, float] | None = None
    """Its 95 % interval ``(low, high)`` in the same unit (Wilson for a percentage), None if not recorded."""
    n: int | None = None
    """The count it is over (test points, rollouts, intervention steps), None if not recorded."""


@dataclass(frozen=True)
class OpenLoop:
    """``metrics["open_loop"]``: feasibility of the naive policy's predicted sequences (Table 1)."""

    n: int | None
    """Test points."""
    feasible_pct: Measure | None
    """% of test points whose prediction at the test state is feasible."""
    successor_feasible_pct: Measure | None
    """% feasible at the successor state (the paper's protocol)."""
    state_fail_pct: Measure | None
    """% violating the state/input constraints."""
    terminal_fail_pct: Measure | None
    """% missing the terminal set."""


@dataclass(frozen=True)
class Reasons:
    """``reasons_pct`` / ``reasons_rollouts_pct`` of a closed-loop block: why the safe candidate was applied."""

    n: int | None
    """Intervention steps (``reasons_pct``) or rollouts with an intervention (``reasons_rollouts_pct``)."""
    state: Measure | None
    """% in which the proposal failed the state/input check."""
    terminal: Measure | None
    """% in which its X_N was outside the terminal set."""
    cost: Measure | None
    """% in which it did not decrease the cost against the candidate."""


@dataclass(frozen=True)
class CostRatio:
    """``cost_ratio`` of a closed-loop block: the wrapped policy's closed-loop cost over the expert's."""

    n: int | None
    """Rollouts counted (both the wrapped policy and the expert stayed safe)."""
    mean: Measure | None
    """Mean ratio with its 95 % interval (``n`` as above)."""
    median: Measure | None
    """Median ratio (no interval)."""


@dataclass(frozen=True)
class Expert:
    """``expert`` of a closed-loop block: the robust NMPC's own closed loop on the first rollouts."""

    n: int | None
    """Expert rollouts."""
    safe_pct: Measure | None
    target_reached_pct: Measure | None


@dataclass(frozen=True)
class ClosedLoop:
    """``metrics["closed_loop"]`` (nominal plant) or ``metrics["closed_loop_disturbed"]`` (Tables 2, 2b, 4, 5)."""

    plant: str
    """``nominal`` or ``disturbed``."""
    disturbance: float
    """The disturbance bound eps (``||d||_inf <= eps``), 0 on the nominal plant."""
    n: int | None
    """Rollouts."""
    duration_s: float | None
    """Closed-loop length in seconds."""
    naive_safe_pct: Measure | None
    wrapped_safe_pct: Measure | None
    intervention_rollouts_pct: Measure | None
    intervention_steps_pct: Measure | None
    target_reached_pct: Measure | None
    naive_target_reached_pct: Measure | None
    safety_intervention_steps_pct: Measure | None
    """% of all steps with a safety-driven intervention (State or Term. failed); None before it was recorded."""
    cost_only_intervention_steps_pct: Measure | None
    safety_intervention_rollouts_pct: Measure | None
    cost_only_intervention_rollouts_pct: Measure | None
    reasons_pct: Reasons | None
    reasons_rollouts_pct: Reasons | None
    cost_ratio: CostRatio | None
    expert: Expert | None
    naive_violations_pct: Mapping[str, float]
    """Constraint -> % of naive rollouts that violated it (empty if not recorded)."""
    wrapped_violations_pct: Mapping[str, float]


@dataclass(frozen=True)
class PieceTime:
    """One timed piece of ``metrics["step_timing"]`` (:mod:`seqampc.evaluation.step_timing`), milliseconds."""

    n: int | None
    median_ms: float | None
    p99_ms: float | None
    max_ms: float | None
    max_min_ms: float | None
    """The largest over the calls of the fastest of the repeats."""
    median_min_ms: float | None = None
    """The median over the calls of the fastest of the repeats."""


@dataclass(frozen=True)
class StepTiming:
    """``metrics["step_timing"]``: the deployed controller's control steps timed one state at a time."""

    rollouts: int | None
    steps: int | None
    repeats: int | None
    compiled: bool | None
    accepted_pct: float | None
    """% of the timed steps whose proposal was applied (the timed loop's own closed loop, nominal plant)."""
    pieces: Mapping[str, PieceTime]
    """``step``, ``policy``, ``safe_step``, ``check``, ``rti``, ``expert_warm`` (those recorded)."""
    worst_safe_step_of_expert_median_pct: float | None
    """``safe_step.max_min_ms`` over ``expert_warm.median_min_ms``, in %: the worst safe step against the expert's
    median warm solve, both the fastest of their repeats."""


@dataclass(frozen=True)
class Protocol:
    """``metrics["protocol"]``: what the evaluation measured with (:func:`seqampc.evaluation.protocol_settings`);
    a field is None where the file does not record it."""

    name: str
    """``paper`` or ``anchor``."""
    gate: str | None
    tol: float | None
    check: str | None
    check_kinds: tuple[str, ...] | None
    """The constraint kinds checked; None: all of them (files written before it was recorded)."""
    first_candidate: str | None
    intervention: str | None
    """The closed-loop key of the headline intervention rate."""
    test_preset: str | None


@dataclass(frozen=True)
class Training:
    """``metrics["training"]``: how the evaluated run was trained."""

    epochs: int | None
    best_epoch: int | None
    n_train: int | None
    """Training samples."""
    fraction: float
    """Fraction of the full training set (1.0 for files written before data scaling)."""
    dagger_rounds: int
    """DAgger rounds of the training data (``seqampc aggregate``), 0 for none."""


@dataclass(frozen=True)
class Provenance:
    """``metrics["provenance"]``: where and when the evaluation ran."""

    git_commit: str | None
    date: str | None
    machine: str | None
    versions: Mapping[str, str]
    command: str | None
    """The command line (None if not recorded)."""


@dataclass(frozen=True)
class Content:
    """``metrics["content"]``: the content identity of the evaluation's design and data (evaluations since #25)."""

    design_hash: str | None
    test: tuple[str | None, ...]
    """Content hash of each test-set part."""
    train: tuple[str | None, ...]
    """Content hash of each training-set part of the run (empty for runs trained before it was recorded)."""


@dataclass(frozen=True)
class EvalRecord:
    """One ``EVAL/metrics.json``, typed; build it with :func:`read_record` or :func:`record_from_dict`."""

    path: Path
    """The metrics file."""
    schema: int
    """Its format version (:data:`METRICS_SCHEMA`)."""
    system: str
    system_config: Mapping | None
    """The system's config (``System.config_dict()``), None if not recorded."""
    policy: str
    """The policy kind (``mlp``, ``rnn``)."""
    policy_label: str
    seed: int
    """The training seed."""
    run: str | None
    data: str | None
    """The test dataset's path."""
    levers: tuple[tuple[str, object], ...]
    """``(field, value)`` of the :data:`LEVER_FIELDS` the run identity records, in that order."""
    training: Training
    open_loop: OpenLoop | None
    closed_loop: ClosedLoop | None
    closed_loop_disturbed: ClosedLoop | None
    protocol: Protocol
    eval_config: Mapping | None
    """The evaluation's ``EvalConfig`` fields as written."""
    gamma: float | None
    """The cost gate's gamma (``eval_config.gamma``)."""
    repair: int
    """Repair iterations ``k`` of the wrapper (``eval_config.repair``; 0: none, also for files before it)."""
    step_timing: StepTiming | None
    """The timed control steps (``metrics["step_timing"]``; None where not timed)."""
    trajectory_figure: str | None
    """File name of the trajectory figure beside the metrics (``figures.trajectory``)."""
    provenance: Provenance
    content: Content | None
    migrations: tuple[str, ...] = field(default=(), compare=False)
    """The :data:`MIGRATIONS` this file needed (its layout is older than the current one by these)."""

    @property
    def dir(self) -> Path:
        """The EVAL directory (its ``curves.json``, ``rollouts.npz``, ``outcomes.npz`` lie beside the metrics)."""
        return self.path.parent

    def block(self, name: str) -> OpenLoop | ClosedLoop | None:
        """The block ``open_loop``, ``closed_loop`` or ``closed_loop_disturbed`` (None if not evaluated)."""
        if name not in ("open_loop", "closed_loop", "closed_loop_disturbed"):
            raise KeyError(name)
        return getattr(self, name)

    def measure(self, block: str, key: str):
        """``block``'s field ``key`` (a metrics key, e.g. ``("closed_loop", "naive_safe_pct")``); None where the
        block was not evaluated."""
        sec = self.block(block)
        return None if sec is None else getattr(sec, key)


# ----------------------------------------------------------------------------------------------------------------
# migrations of the older layouts (schema 1)
# ----------------------------------------------------------------------------------------------------------------
def _protocol(m: dict) -> bool:
    pr = m.get("protocol")
    if isinstance(pr, dict) and pr.get("gate"):
        return False
    ev = m.get("eval_config") if isinstance(m.get("eval_config"), dict) else {}
    gate = ev.get("gate") or "strict"  # the gate was an EvalConfig field before the protocol recorded it
    if isinstance(pr, dict) and pr:
        m["protocol"] = dict(pr, gate=gate)
    else:
        m["protocol"] = {"name": "paper", "gate": gate, "tol": None, "check": "tightened", "check_kinds": None,
                         "first_candidate": "shifted", "intervention": "intervention_rollouts_pct",
                         "test_preset": None}
    return True


def _fraction(m: dict) -> bool:
    tr = m.get("training")
    if isinstance(tr, dict) and "fraction" in tr:
        return False
    m["training"] = dict(tr or {}, fraction=1.0)
    return True


def _plant(m: dict) -> bool:
    done = False
    for key, plant in (("closed_loop", "nominal"), ("closed_loop_disturbed", "disturbed")):
        sec = m.get(key)
        if isinstance(sec, dict) and ("plant" not in sec or sec.get("disturbance") is None):
            m[key] = dict(sec, plant=sec.get("plant", plant), disturbance=sec.get("disturbance") or 0.0)
            done = True
    return done


def _policy_label(m: dict) -> bool:
    if m.get("policy_label"):
        return False
    m["policy_label"] = POLICY_LABELS.get(str(m["policy"]), str(m["policy"]))
    return True


def _command(m: dict) -> bool:
    prov = m.get("provenance") if isinstance(m.get("provenance"), dict) else {}
    if "command" not in m and "argv" not in prov and not isinstance(prov.get("command"), list):
        return False
    cmd = m.pop("command", None) or prov.get("command") or prov.get("argv")  # the order the report read them in
    if isinstance(cmd, list):
        cmd = " ".join(str(c) for c in cmd)
    m["provenance"] = {k: v for k, v in prov.items() if k != "argv"} | {"command": cmd or None}
    return True


MIGRATIONS: tuple[tuple[str, Callable[[dict], bool]], ...] = (
    ("protocol", _protocol), ("fraction", _fraction), ("plant", _plant), ("policy_label", _policy_label),
    ("command", _command))
"""``(name, migrate)`` in order: ``migrate(metrics)`` brings one older layout's keys to the current layout in
place and says whether it had to (the module docstring lists them)."""


def migrate(metrics: dict) -> tuple[dict, tuple[str, ...]]:
    """``(metrics in the current layout, names of the migrations applied)``; ``metrics`` (a parsed schema-1
    ``metrics.json`` with ``system``, ``policy`` and ``seed``) is left unchanged."""
    m = copy.deepcopy(metrics)
    return m, tuple(name for name, step in MIGRATIONS if step(m))


# ----------------------------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------------------------
def _number(v, where: str) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _Malformed(f"{where} is {v!r}, not a number")
    return float(v)


def _count(v, where: str) -> int | None:
    x = _number(v, where)
    if x is None or not math.isfinite(x):
        return None
    if x != int(x):
        raise _Malformed(f"{where} is {v!r}, not a whole number")
    return int(x)


def _text(v, where: str) -> str | None:
    if v is None:
        return None
    if not isinstance(v, str):
        raise _Malformed(f"{where} is {v!r}, not a string")
    return v


def _dict(v, where: str) -> dict | None:
    if v is None:
        return None
    if not isinstance(v, dict):
        raise _Malformed(f"{where} is {type(v).__name__}, not an object")
    return v


def _ci(v, where: str) -> tuple[float, float] | None:
    if v is None:
        return None
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise _Malformed(f"{where} is {v!r}, not an interval [low, high]")
    return _number(v[0], where), _number(v[1], where)


def _measure(sec: dict, key: str, where: str, n: int | None) -> Measure | None:
    """``Measure(sec[key], sec[key + "_ci95"], n)``, None where ``sec`` lacks the key (or holds null)."""
    if sec.get(key) is None:
        return None
    return Measure(_number(sec[key], f"{where}.{key}"), _ci(sec.get(f"{key}_ci95"), f"{where}.{key}_ci95"), n)


def _reasons(v, where: str) -> Reasons | None:
    sec = _dict(v, where)
    if sec is None:
        return None
    n = _count(sec.get("n"), f"{where}.n")
    return Reasons(n, *(_measure(sec, k, where, n) for k in ("state", "terminal", "cost")))


def _violations(v, where: str) -> dict[str, float]:
    sec = _dict(v, where) or {}
    return {str(k): _number(x, f"{where}.{k}") for k, x in sec.items()}


_CL_RATES = tuple(f.name for f in fields(ClosedLoop) if f.name.endswith("_pct") and "violations" not in f.name
                  and not f.name.startswith("reasons"))


def _closed_loop(v, where: str) -> ClosedLoop | None:
    sec = _dict(v, where)
    if sec is None:
        return None
    n = _count(sec.get("n"), f"{where}.n")
    cr = _dict(sec.get("cost_ratio"), f"{where}.cost_ratio")
    cost = None
    if cr is not None:
        cn = _count(cr.get("n"), f"{where}.cost_ratio.n")
        cost = CostRatio(cn, _measure(cr, "mean", f"{where}.cost_ratio", cn),
                         _measure(cr, "median", f"{where}.cost_ratio", cn))
    ex = _dict(sec.get("expert"), f"{where}.expert")
    expert = None
    if ex is not None:
        en = _count(ex.get("n"), f"{where}.expert.n")
        expert = Expert(en, _measure(ex, "safe_pct", f"{where}.expert", en),
                        _measure(ex, "target_reached_pct", f"{where}.expert", en))
    rates = {k: _measure(sec, k, where, n) for k in _CL_RATES}
    return ClosedLoop(
        plant=str(sec["plant"]), disturbance=_number(sec["disturbance"], f"{where}.disturbance"), n=n,
        duration_s=_number(sec.get("duration_s"), f"{where}.duration_s"), **rates,
        reasons_pct=_reasons(sec.get("reasons_pct"), f"{where}.reasons_pct"),
        reasons_rollouts_pct=_reasons(sec.get("reasons_rollouts_pct"), f"{where}.reasons_rollouts_pct"),
        cost_ratio=cost, expert=expert,
        naive_violations_pct=_violations(sec.get("naive_violations_pct"), f"{where}.naive_violations_pct"),
        wrapped_violations_pct=_violations(sec.get("wrapped_violations_pct"), f"{where}.wrapped_violations_pct"))


def _step_timing(v) -> StepTiming | None:
    sec = _dict(v, "step_timing")
    if sec is None:
        return None
    pieces = {}
    for name, piece in sec.items():
        if not isinstance(piece, dict) or "n" not in piece:
            continue
        where = f"step_timing.{name}"
        pieces[name] = PieceTime(_count(piece.get("n"), f"{where}.n"),
                                 *(_number(piece.get(k), f"{where}.{k}")
                                   for k in ("median_ms", "p99_ms", "max_ms", "max_min_ms", "median_min_ms")))
    compiled = sec.get("compiled")
    return StepTiming(rollouts=_count(sec.get("rollouts"), "step_timing.rollouts"),
                      steps=_count(sec.get("steps"), "step_timing.steps"),
                      repeats=_count(sec.get("repeats"), "step_timing.repeats"),
                      compiled=None if compiled is None else bool(compiled),
                      accepted_pct=_number(sec.get("accepted_pct"), "step_timing.accepted_pct"), pieces=pieces,
                      worst_safe_step_of_expert_median_pct=_number(sec.get("worst_safe_step_of_expert_median_pct"),
                                                                   "step_timing.worst_safe_step_of_expert_median_pct"))


def _open_loop(v) -> OpenLoop | None:
    sec = _dict(v, "open_loop")
    if sec is None:
        return None
    n = _count(sec.get("n"), "open_loop.n")
    return OpenLoop(n, *(_measure(sec, k, "open_loop", n) for k in ("feasible_pct", "successor_feasible_pct",
                                                                       "state_fail_pct", "terminal_fail_pct")))


def _protocol_record(pr: dict) -> Protocol:
    kinds = pr.get("check_kinds")
    if kinds is not None:
        kinds = (kinds,) if isinstance(kinds, str) else tuple(str(k) for k in kinds)
    return Protocol(name=str(pr.get("name", "paper")), gate=_text(pr.get("gate"), "protocol.gate"),
                    tol=_number(pr.get("tol"), "protocol.tol"), check=_text(pr.get("check"), "protocol.check"),
                    check_kinds=kinds, first_candidate=_text(pr.get("first_candidate"), "protocol.first_candidate"),
                    intervention=_text(pr.get("intervention"), "protocol.intervention"),
                    test_preset=_text(pr.get("test_preset"), "protocol.test_preset"))


def _content(v) -> Content | None:
    c = _dict(v, "content")
    if c is None:
        return None

    def hashes(recs, where):
        return tuple(None if r.get("content_hash") is None else str(r["content_hash"])
                     for r in (recs or []) if _dict(r, where) is not None)

    return Content(design_hash=None if c.get("design_hash") is None else str(c["design_hash"]),
                   test=hashes(c.get("test"), "content.test"),
                   train=hashes((_dict(c.get("run"), "content.run") or {}).get("train"), "content.run.train"))


def record_from_dict(metrics: dict, path) -> EvalRecord:
    """The :class:`EvalRecord` of a parsed ``metrics.json`` ``metrics`` read from ``path`` (older layouts are
    migrated, :func:`migrate`).

    Raises:
        SeqampcError: one line naming ``path``: not schema :data:`METRICS_SCHEMA`, ``system``/``policy``/``seed``
            missing, or a value of the wrong type.
    """
    path = Path(path)
    m = metrics
    if not isinstance(m, dict) or m.get("schema") != METRICS_SCHEMA:
        got = m.get("schema") if isinstance(m, dict) else type(m).__name__
        raise SeqampcError(f"{path}: metrics schema {got!r} is not supported (expected {METRICS_SCHEMA}); re-run "
                           f"`seqampc evaluate` with this version of seqampc")
    missing = [k for k in ("system", "policy", "seed") if k not in m]
    if missing:
        raise SeqampcError(f"{path}: metrics lack {', '.join(missing)}; re-run `seqampc evaluate`")
    try:
        m, applied = migrate(m)
        tr = _dict(m["training"], "training")
        rid = _dict(m.get("run_identity"), "run_identity") or {}
        cfg = _dict(rid.get("config"), "run_identity.config") or {}
        prov = _dict(m.get("provenance"), "provenance") or {}
        ev = _dict(m.get("eval_config"), "eval_config")
        return EvalRecord(
            path=path, schema=METRICS_SCHEMA, system=str(m["system"]),
            system_config=_dict(m.get("system_config"), "system_config"), policy=str(m["policy"]),
            policy_label=str(m["policy_label"]), seed=int(m["seed"]), run=_text(m.get("run"), "run"),
            data=_text(m.get("data"), "data"), levers=tuple((k, cfg[k]) for k in LEVER_FIELDS if k in cfg),
            training=Training(epochs=_count(tr.get("epochs"), "training.epochs"),
                              best_epoch=_count(tr.get("best_epoch"), "training.best_epoch"),
                              n_train=_count(tr.get("n_train"), "training.n_train"),
                              fraction=float(tr["fraction"]),
                              dagger_rounds=_count(tr.get("dagger_rounds"), "training.dagger_rounds") or 0),
            open_loop=_open_loop(m.get("open_loop")),
            closed_loop=_closed_loop(m.get("closed_loop"), "closed_loop"),
            closed_loop_disturbed=_closed_loop(m.get("closed_loop_disturbed"), "closed_loop_disturbed"),
            protocol=_protocol_record(m["protocol"]), eval_config=ev,
            gamma=_number((ev or {}).get("gamma"), "eval_config.gamma"),
            repair=_count((ev or {}).get("repair"), "eval_config.repair") or 0,
            step_timing=_step_timing(m.get("step_timing")),
            trajectory_figure=_text((_dict(m.get("figures"), "figures") or {}).get("trajectory"),
                                    "figures.trajectory"),
            provenance=Provenance(git_commit=_text(prov.get("git_commit"), "provenance.git_commit"),
                                  date=_text(prov.get("date"), "provenance.date"),
                                  machine=_text(prov.get("machine"), "provenance.machine"),
                                  versions=_dict(prov.get("versions"), "provenance.versions") or {},
                                  command=_text(prov.get("command"), "provenance.command")),
            content=_content(m.get("content")), migrations=applied)
    except (_Malformed, TypeError, ValueError, KeyError) as exc:
        raise SeqampcError(f"{path}: malformed metrics ({exc}); re-run `seqampc evaluate`") from None


def read_record(eval_dir) -> EvalRecord:
    """The :class:`EvalRecord` of ``EVAL/metrics.json`` (``eval_dir`` may also be the metrics file itself).

    Raises:
        SeqampcError: one line naming the directory or file: no ``metrics.json`` there, unreadable or not JSON,
            or not a metrics file of this version (:func:`record_from_dict`).
    """
    d = Path(eval_dir)
    if d.is_file() and d.name == "metrics.json":
        d = d.parent
    path = d / "metrics.json"
    if not path.is_file():
        raise SeqampcError(f"{d}: no metrics.json there; pass the EVAL directory written by `seqampc evaluate` "
                           f"(run `seqampc evaluate` on the training run first)")
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SeqampcError(f"{path}: unreadable metrics file ({exc}); re-run `seqampc evaluate`") from None
    return record_from_dict(m, path)
