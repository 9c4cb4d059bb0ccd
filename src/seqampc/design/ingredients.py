"""What the robust OCP (:class:`seqampc.design.tube.TubeProblem`) is built from, besides the system and its own
settings (:class:`seqampc.design.tube.ProblemConfig`): the design's ingredients (:class:`TubeIngredients`:
``K_delta``, the tube, the terminal set) and the record of one named group of its rows (:class:`RowGroup`).

Split from :mod:`seqampc.design.tube` (every name stays importable from there); like it, this module imports no
design, so :mod:`seqampc.design.verification` can build a problem while the design is being verified.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["ROW_KINDS", "RowGroup", "TubeIngredients"]

ROW_KINDS = ("path", "rate", "ellipsoid", "braking", "rest")
"""What a :class:`RowGroup` constrains: the system's constraints ``g`` at a stage, the input rate, the terminal
ellipsoid, ``g`` along the braking rollout, the rest equalities ``h``."""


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
