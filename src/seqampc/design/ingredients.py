"""What the robust OCP (:class:`seqampc.design.tube.TubeProblem`) is built from, besides the system: its own
settings (:class:`ProblemConfig`: margins, input-rate rows), the design's ingredients (:class:`TubeIngredients`:
``K_delta``, the tube, the terminal set) and the record of one named group of its rows (:class:`RowGroup`).

Split from :mod:`seqampc.design.tube` (every name stays importable from there); like it, this module imports no
design, so :mod:`seqampc.design.verification` can build a problem while the design is being verified.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System

if TYPE_CHECKING:
    from seqampc.design.tube import TubeProblem

__all__ = ["ROW_KINDS", "ProblemConfig", "RowGroup", "TubeIngredients"]

ROW_KINDS = ("path", "rate", "ellipsoid", "braking", "rest")
"""What a :class:`RowGroup` constrains: the system's constraints ``g`` at a stage, the input rate, the terminal
ellipsoid, ``g`` along the braking rollout, the rest equalities ``h``."""


@dataclass(frozen=True)
class ProblemConfig:
    """The robust OCP's own settings beyond the design: margins and the input-rate rows. Every field at its
    default is the design's problem; :meth:`identity` leaves fields at their default out (so the identities of
    artefacts of the design's problem do not depend on fields added later)."""

    stage_margin: float = 0.0
    """Extra tightening of every stage (and stop-set) constraint, relative to the constraint's scale
    (``System.constraint_scales()``): ``g_j + c_j s_k + stage_margin * scale_j <= 0``, so solutions keep that
    much slack against the design's own tightened set (slack a learned policy's error can spend). In ``[0, 1)``."""
    terminal_eta: float = 0.0
    """Shrinks the terminal level to ``(1 - terminal_eta)`` times the design's (ellipsoid systems; the stop-set
    systems take the stage margin instead). In ``[0, 1)``."""
    input_rate: tuple[float, ...] = ()
    """``Delta``: the input-rate rows ``|u_k - u_{k-1}| <= Delta`` (units of each input per step; one value for
    every input, or one per input), tightened by the tube. Empty: no rate rows (the default)."""
    input_rate_soft: bool = False
    """Soft rate rows: a violation is allowed and priced in the cost (acados' ``idxsh``, do-mpc's
    ``soft_constraint=True``) instead of making a sequence inadmissible."""
    input_rate_weight: float = 100.0
    """Linear penalty ``z_l`` per unit of rate-row violation (soft rows; cost units per input unit)."""
    input_rate_weight_quad: float = 0.0
    """Quadratic penalty ``Z_l`` per squared unit of rate-row violation (soft rows)."""

    PROBLEM_FIELDS = ("stage_margin", "terminal_eta", "input_rate", "input_rate_soft", "input_rate_weight",
                      "input_rate_weight_quad")
    """The fields of this config (a subclass such as :class:`~seqampc.expert.ExpertConfig` adds its own)."""
    MARGIN_FIELDS = ("stage_margin", "terminal_eta")
    _PREFIX = "problem "

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, self._PREFIX)  # types of every field; NaN and inf refused
        pre = self._PREFIX
        if not (0 <= self.stage_margin < 1):
            raise SeqampcError(f"{pre}stage_margin must be in [0, 1) (a fraction of each constraint's scale); "
                               f"got {self.stage_margin!r}")
        if not (0 <= self.terminal_eta < 1):
            raise SeqampcError(f"{pre}terminal_eta must be in [0, 1); got {self.terminal_eta!r}")
        if any(not d > 0 for d in self.input_rate):
            raise SeqampcError(f"{pre}input_rate must hold positive rates (one, or one per input); "
                               f"got {self.input_rate!r}")
        if self.input_rate_weight < 0 or self.input_rate_weight_quad < 0:
            raise SeqampcError(f"{pre}input_rate_weight and input_rate_weight_quad must be >= 0")
        if self.input_rate_soft and not self.input_rate:
            raise SeqampcError(f"{pre}input_rate_soft needs input_rate (the rates to soften)")
        if self.input_rate_soft and not (self.input_rate_weight > 0 or self.input_rate_weight_quad > 0):
            raise SeqampcError(f"{pre}soft rate rows need a positive input_rate_weight or input_rate_weight_quad")

    def problem_config(self) -> ProblemConfig:
        """This config's problem fields as a plain :class:`ProblemConfig` (itself when it is one)."""
        if type(self) is ProblemConfig:
            return self
        return ProblemConfig(**{k: getattr(self, k) for k in ProblemConfig.PROBLEM_FIELDS})

    @property
    def problem_is_default(self) -> bool:
        """Every problem field at its default: the design's own problem."""
        return all(getattr(self, f.name) == f.default for f in dataclasses.fields(ProblemConfig))

    @property
    def has_margins(self) -> bool:
        """True iff ``stage_margin`` or ``terminal_eta`` tighten the design's problem."""
        return bool(self.stage_margin or self.terminal_eta)

    def identity(self) -> dict:
        """The problem fields that differ from their default (``{}`` for the design's problem)."""
        return {f.name: v for f in dataclasses.fields(ProblemConfig)
                if (v := dataclasses.asdict(self)[f.name]) != f.default}

    @classmethod
    def from_identity(cls, identity: dict | None) -> ProblemConfig:
        """The problem config recorded in an identity dict (e.g. a dataset's ``expert``; other keys ignored)."""
        d = identity or {}
        return ProblemConfig(**{k: d[k] for k in ProblemConfig.PROBLEM_FIELDS if k in d})

    def problem(self, system: System, design) -> TubeProblem:
        """The robust OCP of this config: the design's own (:meth:`~seqampc.design.tube.TubeProblem.default`) when every field is at
        its default, else ``TubeProblem(system, design, self)``."""
        from seqampc.design.tube import TubeProblem

        if self.problem_is_default:
            return TubeProblem.default(system, design)
        return TubeProblem(system, design, self)


@dataclass(frozen=True)
class TubeIngredients:
    """What the robust OCP is built from (shapes: ``K_delta [nu, nx]``, ``c [n_g]``, ``s [N+1]``, ``P [nx, nx]``,
    ``K_f [nu, nx]`` or None, ``P_delta [nx, nx]`` or None): the design's result (:meth:`of`), or the parts of it
    known while the design verifies its terminal controller (``alpha = 0``: no terminal level yet)."""

    K_delta: np.ndarray
    c: np.ndarray
    s: np.ndarray
    s_inf: float
    P: np.ndarray
    K_f: np.ndarray | None = None
    alpha: float = 0.0
    alpha_s: float = 0.0
    P_delta: np.ndarray | None = None

    @classmethod
    def of(cls, design) -> TubeIngredients:
        """The ingredients of a finished design (a :class:`~seqampc.design.RobustDesign`)."""
        return cls(K_delta=design.K_delta, c=design.c, s=design.s, s_inf=design.s_inf, P=design.P, K_f=design.K_f,
                   alpha=design.alpha, alpha_s=design.alpha_s, P_delta=design.P_delta)

    @property
    def N(self) -> int:
        return len(self.s) - 1

    @property
    def stage_tightening(self) -> np.ndarray:
        """``c_j s_k`` ``[N, n_g]``."""
        return self.c * self.s[:-1, None]

    @property
    def terminal_tightening(self) -> np.ndarray:
        """``c_j s_inf`` (``c_j s_N`` for a tube that does not contract) ``[n_g]``."""
        return self.c * (self.s_inf if np.isfinite(self.s_inf) else self.s[-1])

    @property
    def terminal_level(self) -> float:
        """``(sqrt(alpha) - alpha_s s_N)^2``: the tightened terminal level (ellipsoid)."""
        return float(max(np.sqrt(self.alpha) - self.alpha_s * self.s[-1], 0.0) ** 2)

    def input_tube(self) -> np.ndarray:
        """``c_u,i = ||P_delta^-1/2 K_delta,i||`` ``[nu]``: the bound on ``|K_delta (x - z)|_i`` per unit of tube
        size (what an input row's tightening is made of)."""
        if self.P_delta is None:
            raise SeqampcError("the input-rate rows need the tube metric P_delta among the ingredients")
        w, Q = np.linalg.eigh(0.5 * (self.P_delta + self.P_delta.T))
        Phi = (Q / np.sqrt(np.clip(w, 1e-300, None))) @ Q.T
        return np.linalg.norm(np.asarray(self.K_delta) @ Phi, axis=-1)


@dataclass(frozen=True)
class RowGroup:
    """One named group of the OCP's constraint rows, ``expr <= rhs`` per row (``expr`` from
    :meth:`~seqampc.design.tube.TubeProblem.stage_rows` / :meth:`~seqampc.design.tube.TubeProblem.terminal_rows`).

    ``rhs``: ``[N, n]`` for a stage group, ``[n]`` or a float for a terminal one (``bound - tightening``).
    ``rows``: the rows the checks test (the solver imposes all). ``scale [n]`` (or a float): what the training
    hinge divides the violation by. ``tol_scale``: the check accepts ``violation <= tol * tol_scale``.
    ``soft``: no admissibility condition; ``weights = (z_l, Z_l)`` price the violation in the cost.
    ``in_solver``: whether the expert imposes it (the rest equalities of a braking rollout with ``M > 0`` hold by
    construction). ``relative_backoff``: the solver's extra back-off as a fraction of ``rhs``. ``slacks``: the
    solver's slack of each row of a soft group (rows that cannot be violated together share one; None: one per
    row)."""

    name: str
    kind: str
    labels: tuple[str, ...]
    rhs: Any
    rows: tuple[int, ...]
    scale: Any = 1.0
    tol_scale: float = 1.0
    soft: bool = False
    weights: tuple[float, float] = (0.0, 0.0)
    in_solver: bool = True
    relative_backoff: float = 0.0
    slacks: tuple[int, ...] | None = None

    @property
    def n(self) -> int:
        return len(self.labels)

    @property
    def n_slacks(self) -> int:
        """The solver's slack variables per stage of a soft group (0 for a hard one)."""
        if not self.soft:
            return 0
        return self.n if self.slacks is None else max(self.slacks) + 1

    def rhs_at(self, k=None):
        """``rhs`` of stage ``k`` (an index, or a slice over stacked stages); terminal groups ignore ``k``."""
        return self.rhs if k is None else self.rhs[k]
