"""What a system declares for the stages after the model: how it is evaluated, and how its expert is solved.

Two small frozen dataclasses, validated on construction (one :class:`~seqampc.errors.SeqampcError` line naming
the field), read from a system as :attr:`System.evaluation <seqampc.systems.base.System.evaluation>` and
:attr:`System.solver_hints <seqampc.systems.base.System.solver_hints>`:

* :class:`EvaluationSettings` -- the closed-loop evaluation's length, the target tolerance and its unit, and
  the anchor implementation's protocol (:class:`AnchorProtocol`, ``seqampc evaluate --protocol anchor``);
* :class:`SolverHints` -- the expert's back-end, Hessian and tolerance when ``ExpertConfig`` says ``"auto"``.

A system sets them as class attributes; one whose evaluation length is part of its task config (the vehicles'
``eval_duration`` field) returns its settings from a property instead::

    @dataclass(frozen=True)
    class MySystem(System):
        evaluation: ClassVar[EvaluationSettings] = EvaluationSettings(duration=3.0, target_tolerance=0.05)
        solver_hints: ClassVar[SolverHints] = SolverHints(backend="ipopt")

**Identity.** None of these settings is part of :meth:`System.config_dict` or :meth:`System.config_hash`: they
were class attributes (``eval_duration``, ``target_tolerance``, ``anchor_*``, ``preferred_*``) that no identity
ever contained, and moving them here changes no hash of any design, dataset, run or evaluation. A config field
that feeds them (the vehicles' ``eval_duration``) stays a flat field of the system, under the key it always had,
so presets, ``make(..., eval_duration=6.0)``, ``--set eval_duration=6`` and stored configs keep working.
Evaluations record what they resolved from these settings (``metrics.json``: ``protocol``, ``eval_config``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from seqampc.errors import SeqampcError
from seqampc.utils.config import check_fields

__all__ = ["ANCHOR_FIRST_CANDIDATES", "CONSTRAINT_KINDS", "EXPERT_BACKENDS", "EXPERT_HESSIANS", "MOVED",
           "AnchorProtocol", "EvaluationSettings", "SolverHints"]

CONSTRAINT_KINDS = ("input", "state", "scenario")
"""The kinds of constraint rows (:attr:`System.constraint_kinds <seqampc.systems.base.System.constraint_kinds>`)."""
ANCHOR_FIRST_CANDIDATES = ("shifted", "unshifted", "proposal")
"""Values of :attr:`AnchorProtocol.first_candidate` (``seqampc.evaluation.evaluate.FIRST_CANDIDATES`` less
``auto``)."""
EXPERT_BACKENDS = ("fatrop", "ipopt")
"""The expert's NLP back-ends (``seqampc.expert.nmpc.BACKENDS``; ``ExpertConfig.backend`` also takes ``auto``)."""
EXPERT_HESSIANS = ("exact", "gauss_newton")
"""The expert's Hessians (``seqampc.expert.nmpc.HESSIANS``; ``ExpertConfig.hessian`` also takes ``auto``)."""


def _positive(where: str, name: str, value, unit: str = "") -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
        raise SeqampcError(f"{where}: {name} must be a positive finite number{unit}; got {value!r}")


def _one_of(where: str, name: str, value, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise SeqampcError(f"{where}: {name} must be one of {', '.join(choices)}; got {value!r}")


@dataclass(frozen=True)
class AnchorProtocol:
    """The anchor implementation's conventions for one system (``seqampc evaluate --protocol anchor``, the
    guide's "Evaluation protocols"; ``seqampc.training.paper_recipe`` for the batch size)."""

    preset: str = ""
    """The system preset (:data:`seqampc.systems.PRESETS`) of its test scenarios ("": the system's own config)."""
    first_candidate: str = "unshifted"
    """First candidate of a wrapped rollout: ``"unshifted"`` (the dataset's expert solution at ``x_0``, compared
    with the proposal at ``t = 0``), ``"proposal"`` (the network's own proposal) or ``"shifted"``."""
    check_kinds: tuple[str, ...] = CONSTRAINT_KINDS
    """The :data:`CONSTRAINT_KINDS` whose rows its safety check tests (default all of them)."""
    batch_size: int = 1000
    """Minibatch of its Seq-AMPC training (the paper's code: 1,000 for the vehicles, 6,250 for the quadcopter)."""

    def __post_init__(self) -> None:
        where = "AnchorProtocol"
        check_fields(self, f"{where}: ")
        _one_of(where, "first_candidate", self.first_candidate, ANCHOR_FIRST_CANDIDATES)
        if not all(k in CONSTRAINT_KINDS for k in self.check_kinds):
            raise SeqampcError(f"{where}: check_kinds must be a tuple of {', '.join(CONSTRAINT_KINDS)}; got "
                               f"{self.check_kinds!r}")
        if self.batch_size < 1:
            raise SeqampcError(f"{where}: batch_size must be a positive integer; got {self.batch_size!r}")


@dataclass(frozen=True)
class EvaluationSettings:
    """How rollouts of a system are evaluated (``seqampc evaluate``, ``seqampc aggregate``, the study)."""

    duration: float = 5.0
    """Closed-loop evaluation length [s] when ``seqampc evaluate`` gets no ``--duration``."""
    target_tolerance: float = 0.1
    """A rollout reached the target when :meth:`System.target_error` at its end is at most this (units of
    ``target_error``, e.g. [m] for a position error)."""
    target_unit: str | None = None
    """The unit of :meth:`System.target_error` shown next to it (e.g. ``"m"``); None: ``"||x-x_ref||"`` for the
    default error, "" for a system's own error."""
    anchor: AnchorProtocol = field(default_factory=AnchorProtocol)
    """The anchor implementation's protocol for this system."""

    def __post_init__(self) -> None:
        where = "EvaluationSettings"
        check_fields(self, f"{where}: ")
        _positive(where, "duration", self.duration, " [s]")
        _positive(where, "target_tolerance", self.target_tolerance)
        if not isinstance(self.anchor, AnchorProtocol):
            raise SeqampcError(f"{where}: anchor must be an AnchorProtocol; got {type(self.anchor).__name__}")


@dataclass(frozen=True)
class SolverHints:
    """The expert's solver settings for this system where ``ExpertConfig`` leaves them at ``"auto"``/None."""

    backend: str = "fatrop"
    """Back-end for ``ExpertConfig(backend="auto")``: ``"fatrop"`` or ``"ipopt"`` (chosen per system by speed x
    verified success in ``benchmarks/expert_speed.py``)."""
    hessian: str = "exact"
    """Hessian for ``ExpertConfig(hessian="auto")`` with IPOPT: ``"exact"`` or ``"gauss_newton"`` (fatrop always
    uses its own, exact)."""
    tol: float = 1e-8
    """Optimality tolerance for ``ExpertConfig(tol=None)``, in (0, 1)."""

    def __post_init__(self) -> None:
        where = "SolverHints"
        check_fields(self, f"{where}: ")
        _one_of(where, "backend", self.backend, EXPERT_BACKENDS)
        _one_of(where, "hessian", self.hessian, EXPERT_HESSIANS)
        if not 0 < self.tol < 1:
            raise SeqampcError(f"{where}: tol must be in (0, 1); got {self.tol!r}")


MOVED = {
    "eval_duration": "evaluation = EvaluationSettings(duration=...)",
    "target_tolerance": "evaluation = EvaluationSettings(target_tolerance=...)",
    "target_error_unit": "evaluation = EvaluationSettings(target_unit=...)",
    "anchor_preset": "evaluation = EvaluationSettings(anchor=AnchorProtocol(preset=...))",
    "anchor_first_candidate": "evaluation = EvaluationSettings(anchor=AnchorProtocol(first_candidate=...))",
    "anchor_check_kinds": "evaluation = EvaluationSettings(anchor=AnchorProtocol(check_kinds=...))",
    "anchor_batch_size": "evaluation = EvaluationSettings(anchor=AnchorProtocol(batch_size=...))",
    "preferred_backend": "solver_hints = SolverHints(backend=...)",
    "preferred_hessian": "solver_hints = SolverHints(hessian=...)",
    "preferred_tol": "solver_hints = SolverHints(tol=...)",
}
"""Class attributes a system used to declare, and where each lives now (``seqampc.systems.register`` refuses a
system that still declares one, naming its new place; a *config field* ``eval_duration`` is allowed, see the
module docstring)."""
