"""A user-defined system with a safe-stop terminal set: a point mass on a rail that must come to rest at a target.

The counterpart of ``double_integrator.py`` (ellipsoid terminal set) for ``terminal = "stop"``, the terminal set
the vehicles use; it declares the members a stop-type system needs and nothing else is special about it (its
constraint labels are its own: the design and the evaluation read declarations, never labels or names)::

    seqampc --module examples/point_mass_stop.py design --system point_mass_stop
    seqampc --module examples/point_mass_stop.py solve --system point_mass_stop --steps 30

Model (position ``p`` [m], velocity ``v`` [m/s], acceleration input ``a`` [m/s^2]), RK4, exact for this model::

    dp/dt = v,   dv/dt = a

Constraints ``|p| <= p_max``, ``v_min <= v <= v_max``, ``|a| <= a_max``. One scenario parameter, the target
position ``p_target`` [m]; the set point is the target at rest. Terminal set: states from which the terminal
controller ``a = -v / Ts`` (exact: ``v+ = v + Ts a = 0``) stops the mass in one step (``brake_steps = 1``) with
the tightened constraints satisfied; a stopped mass (``v = 0``) is then held (``a = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from seqampc import systems
from seqampc.errors import SeqampcError


@dataclass(frozen=True)
class PointMassStop(systems.System):
    """Point mass on a rail with a safe-stop terminal set and the target position as scenario parameter."""

    name: ClassVar[str] = "point_mass_stop"
    state_labels: ClassVar[tuple[str, ...]] = ("p", "v")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m/s")
    input_labels: ClassVar[tuple[str, ...]] = ("a",)
    input_units: ClassVar[tuple[str, ...]] = ("m/s^2",)
    terminal: ClassVar[str] = "stop"  # safe stop: needs _terminal_equalities, _hold_input and stop_states
    integrator: ClassVar[str] = "rk4"
    # --- declarations other stages read (System defaults in brackets) ----------------------------------------
    stop_states: ClassVar[tuple[int, ...]] = (1,)  # v = 0 when stopped (project_stopped zeroes it)
    position_indices: ClassVar[tuple[int, ...]] = (0,)  # a held stopped state keeps p [(): every state]
    # closed loops of 3 s [5.0]; target_error [m] at the end that counts as reached 0.05 [0.1], shown in m [None]
    evaluation: ClassVar[systems.EvaluationSettings] = systems.EvaluationSettings(
        duration=3.0, target_tolerance=0.05, target_unit="m")

    N: int = 10
    """Prediction horizon [steps]."""
    Ts: float = 0.1
    """Sampling time [s]."""
    substeps: int = 1
    """RK4 sub-intervals per sampling period."""
    p_max: float = 1.0
    """Position bound |p| <= p_max [m]."""
    v_max: float = 1.0
    """Upper velocity bound [m/s]."""
    v_min: float = -1.0
    """Lower velocity bound [m/s] (<= 0: the stopped state must be admissible)."""
    a_max: float = 2.0
    """Input bound |a| <= a_max [m/s^2]."""
    target: float = 0.0
    """Target position of the default scenario [m]."""
    target_range: float = 0.5
    """Sampled scenarios draw the target uniformly from [-target_range, target_range] [m]."""
    brake_steps: int = 1
    """Steps in which the terminal controller brings the mass to rest (0: the terminal set is v_N = 0)."""
    q_diag: tuple[float, ...] = (4.0, 0.5)
    r_diag: tuple[float, ...] = (0.1,)
    disturbance: float = 0.01
    """Input disturbance bound epsilon [m/s^2]."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.p_max > 0 and self.a_max > 0 and self.v_min <= 0 < self.v_max):
            raise SeqampcError("point_mass_stop: need p_max > 0, a_max > 0 and v_min <= 0 < v_max")
        if not (abs(self.target) < self.p_max and 0 <= self.target_range < self.p_max):
            raise SeqampcError("point_mass_stop: target and target_range must lie inside (-p_max, p_max)")
        if self.brake_steps not in (0, 1) or not 0 <= self.disturbance < self.a_max:
            raise SeqampcError("point_mass_stop: brake_steps must be 0 or 1 and disturbance in [0, a_max)")
        if len(self.q_diag) != 2 or len(self.r_diag) != 1 or min(self.q_diag) < 0 or min(self.r_diag) <= 0:
            raise SeqampcError("point_mass_stop: q_diag needs 2 entries >= 0 and r_diag 1 entry > 0")

    @property
    def param_labels(self) -> tuple[str, ...]:
        return ("p_target",)

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)

    def _rhs(self, x, u, p, ops):
        return [x[1], u[0]]

    @property
    def constraint_labels(self) -> tuple[str, ...]:
        return ("pos<=max", "pos>=-max", "speed<=max", "speed>=min", "acc<=max", "acc>=-max")

    def _constraints(self, x, u, p, ops):
        pos, vel = x
        (acc,) = u
        return [pos - self.p_max, -pos - self.p_max, vel - self.v_max, self.v_min - vel,
                acc - self.a_max, -acc - self.a_max]

    def bounds(self):
        return (*systems.box("x", 0, -self.p_max, self.p_max, ("pos<=max", "pos>=-max")),
                *systems.box("x", 1, self.v_min, self.v_max, ("speed<=max", "speed>=min")),
                *systems.box("u", 0, -self.a_max, self.a_max, ("acc<=max", "acc>=-max")))

    def _reference(self, p, ops):
        return [p[0], 0.0], [0.0]

    def _terminal_equalities(self, x, p, ops):
        return [x[1]]

    def _hold_input(self, x, p, ops):
        if self.brake_steps == 0:
            return [0.0 * x[1]]
        return [-x[1] / self.Ts]

    def operating_box(self):
        return (np.array([-self.p_max, self.v_min]), np.array([self.p_max, self.v_max]),
                np.array([-self.a_max]), np.array([self.a_max]))

    def default_params(self) -> np.ndarray:
        return np.array([self.target])

    def sample_scenarios(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(-self.target_range, self.target_range, size=(n, 1))

    def sample_initial_states(self, rng: np.random.Generator, n: int, p: np.ndarray | None = None) -> np.ndarray:
        """Position uniform in ``0.8 [-p_max, p_max]``, velocity in ``0.5 [v_min, v_max]`` (some infeasible)."""
        return rng.uniform([-0.8 * self.p_max, 0.5 * self.v_min], [0.8 * self.p_max, 0.5 * self.v_max],
                           size=(n, self.nx))

    def target_error(self, x, p=None) -> np.ndarray:
        """Distance [m] of the position from the target ``[...]``."""
        x = np.asarray(x, dtype=float)
        pt = np.asarray(self.default_params() if p is None else p, dtype=float)[..., 0]
        return np.abs(x[..., 0] - pt)


systems.register(PointMassStop.name, PointMassStop)
