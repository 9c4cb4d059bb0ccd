"""The design's verification of its terminal ingredients on the robust OCP they make: a
:class:`~seqampc.design.tube.TubeProblem` built from the ingredients known while designing (no draft design),
whose terminal input, cost, terminal rows and braking rollout are the formulas the expert solves and the check
verifies (:mod:`seqampc.design.robust` calls these; margins ``[...]`` are the worst over the samples).
"""

from __future__ import annotations

import numpy as np

from seqampc.design.lmi import _sample_ellipsoid
from seqampc.design.tube import TubeIngredients, TubeProblem
from seqampc.errors import DesignInfeasibleError
from seqampc.systems.base import System

__all__ = ["STOP_SET_TOL"]

STOP_SET_TOL = 1e-9
"""Allowed round-off of the stop set's *equalities* (the hold input keeps a stopped state exactly): the equality
and motion margins are ``-max |h|`` and ``-max |moved|``, zero when exact, so they are accepted ``>= -STOP_SET_TOL``;
every other verification margin must be positive (``DesignConfig.min_margin``)."""


def _problem(system: System, tube: dict, P: np.ndarray, K_f: np.ndarray) -> TubeProblem:
    """The :class:`TubeProblem` built from the ingredients known while the design is computed (its tube and the
    terminal ``P``, ``K_f``; no terminal level yet): the terminal checks below evaluate the problem's own terminal
    input, cost, braking rollout and terminal rows on NumPy, the formulas the expert, the check and the filter
    use."""
    return TubeProblem(system, TubeIngredients(K_delta=tube["K"], c=tube["c"], s=tube["s"], s_inf=tube["s_inf"],
                                               P=P, K_f=K_f, P_delta=tube["P_delta"]))


def _verify_terminal(problem: TubeProblem, alpha: float, rng, n: int) -> tuple[float, float]:
    """Worst sampled margins of the ellipsoid ``{V_f(x) <= alpha}`` under the terminal input ``K_f(x)``: the
    relative decrease ``-(V_f(f(x, K_f(x))) - V_f(x) + l(x, K_f(x))) / V_f(x)`` (scale-free: the fraction of
    ``V_f`` the decrease has to spare; it tends to the LMI certificate's slack times ``l / V_f`` at the set
    point) and the constraint margin ``-(g(x, K_f(x)) + terminal tightening)`` (``V_f = ||x - x_ref||_P^2``),
    each required ``>= DesignConfig.min_margin``."""
    la = problem.numpy
    xr, _ = la.ref(None)
    x = xr + _sample_ellipsoid(rng, problem.P, alpha, n)
    u = problem.terminal_input(la, x, None)
    Vf = problem.terminal_value(la, x, None)
    Vn = problem.terminal_value(la, la.step(x, u, None), None)
    dec = -(Vn - Vf + problem.stage_cost(la, x, u, None))  # > 0 required
    g, rhs = problem.terminal_path_rows(la, x, None)
    return float((dec / np.maximum(Vf, 1e-12 * alpha)).min()), float((-(g - rhs)).min())


def _verify_stop(problem: TubeProblem, rng, n: int) -> tuple[float, float]:
    """Stopped states stay stopped and in place (``System.position_indices``; every state if it is empty) under
    the terminal (hold) input, and the problem's braking rollout brings any state of the operating box to rest
    -> ``(equality margin, motion margin)``, each required ``>= -STOP_SET_TOL``."""
    system, la = problem.system, problem.numpy
    xlo, xhi, _, _ = system.operating_box()
    # project onto the stop set by the system's own rule (default: zero System.stop_states)
    x = system.project_stopped(rng.uniform(xlo, xhi, size=(n, system.nx)))
    p = np.repeat(system.default_params()[None], n, axis=0)
    xn = la.step(x, problem.terminal_input(la, x, p), p)
    h = la.h(xn, p)
    held = list(system.position_indices) or list(range(system.nx))
    moved = np.abs(xn[:, held] - x[:, held]).max()
    # the hold input brings any state of the operating box to rest in terminal_brake_steps steps (the rest rows
    # of the problem's braking rollout)
    rest = [problem.violation(la, grp, expr) for grp, expr, _ in problem.terminal_rows(
        la, rng.uniform(xlo, xhi, size=(n, system.nx)), p) if grp.kind == "rest"]
    h_brake = rest[0].max() if problem.brake_steps else 0.0
    return float(-max(np.abs(h).max(), h_brake)), float(-moved)


def _check_stopped_set_point(problem: TubeProblem, p0, min_margin: float) -> float:
    """The stop set's constraint margin ``min_j -(g_j + terminal tightening_j)`` at the stopped set point
    (``project_stopped(x_ref)`` under the terminal (hold) input); refuses a design where it is below
    ``min_margin``: no terminal state near the target is then admissible (e.g. a lower speed bound tightened
    above 0)."""
    system, la = problem.system, problem.numpy
    xr, _ = la.ref(p0)
    expr, rhs = problem.terminal_path_rows(la, system.project_stopped(xr), p0)
    g = np.asarray(expr - rhs, dtype=float)
    bad = [f"{lab} ({v:.3e} > -{min_margin:g})" for lab, v in zip(system.constraint_labels, g) if v > -min_margin]
    if bad:
        raise DesignInfeasibleError(
            f"{system.name}: the stopped set point violates the tightened constraints {', '.join(bad)}, so the "
            f"stopped terminal state is inadmissible; loosen these bounds or lower the disturbance bound")
    return float(-g.max())
