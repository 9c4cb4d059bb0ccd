"""Kinematic single-track vehicle (4 states, 2 inputs), exactly the paper's forward-Euler model.

State ``x = [p_x, p_y, psi, v]`` ([m], [m], [rad], [m/s]); input ``u = [delta, a]`` where ``delta`` enters
the heading directly as a rate (``psi_{k+1} = psi_k + Ts * delta``, as written in the paper) and ``a`` is the
longitudinal acceleration [m/s^2]::

    p_x+ = p_x + Ts v cos(psi),  p_y+ = p_y + Ts v sin(psi),  psi+ = psi + Ts delta,  v+ = v + Ts a

Cost weights ``Q = diag(10, 10, 0.2, 5)``, ``R = diag(2, 4)`` about the target at rest. Terminal set: states
from which the terminal controller ``K_f(x) = (0, -v / Ts)`` stops the car in one step (``brake_steps = 1``)
with the tightened constraints satisfied before and after (so ``|v| <= Ts (|a_min| - tightening)``, about
0.29 m/s); a stopped car is then held (``K_f = 0`` at ``v = 0``). ``brake_steps = 0`` gives the exact stop
``v_N = 0``, a set without volume that no learned proposal can hit.
Scenario fields are documented in :mod:`seqampc.systems.vehicle`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System
from seqampc.systems.bounds import box
from seqampc.systems.vehicle import VehicleScenarioMixin


@dataclass(frozen=True)
class KinematicVehicle(VehicleScenarioMixin, System):
    """Kinematic single-track vehicle with circular obstacles."""

    name: ClassVar[str] = "kinematic_vehicle"
    state_labels: ClassVar[tuple[str, ...]] = ("p_x", "p_y", "psi", "v")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad", "m/s")
    input_labels: ClassVar[tuple[str, ...]] = ("delta", "a")
    input_units: ClassVar[tuple[str, ...]] = ("rad/s", "m/s^2")
    terminal: ClassVar[str] = "stop"
    integrator: ClassVar[str] = "euler"
    stop_states: ClassVar[tuple[int, ...]] = (3,)

    N: int = 40
    """Prediction horizon [steps] (paper: 40)."""
    Ts: float = 0.05
    """Sampling time [s] (paper: 0.01; see :mod:`seqampc.systems.vehicle` and the ``paper`` preset)."""
    substeps: int = 1
    """Euler steps per period; 1 is the paper's model."""
    q_diag: tuple[float, ...] = (10.0, 10.0, 0.2, 5.0)
    r_diag: tuple[float, ...] = (2.0, 4.0)
    brake_steps: int = 1
    """Steps in which the terminal controller brings the car to rest: 1 (``a = -v / Ts``, exact for the
    Euler model; gives the terminal set volume) or 0 (terminal set ``v_N = 0``)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._validate_scenario()
        if self.brake_steps not in (0, 1):
            raise SeqampcError(f"kinematic_vehicle: brake_steps must be 0 or 1; got {self.brake_steps!r}")
        if len(self.q_diag) != 4 or len(self.r_diag) != 2 or min(self.q_diag) < 0 or min(self.r_diag) <= 0:
            raise SeqampcError("kinematic_vehicle: q_diag needs 4 entries >= 0 and r_diag 2 entries > 0")

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)

    def operating_box(self):
        lo, hi = self._position_box()
        return (np.array(lo + [self.v_min]), np.array(hi + [self.v_max]),
                np.array([-self.delta_max, self.a_min]), np.array([self.delta_max, self.a_max]))

    def jacobian_dependence(self):
        return (2, 3)  # psi, v

    def _rhs(self, x, u, p, ops):
        _, _, psi, v = x
        delta, a = u
        return [v * ops.cos(psi), v * ops.sin(psi), delta, a]

    @property
    def constraint_labels(self) -> tuple[str, ...]:
        return ("delta<=max", "delta>=-max", "a<=max", "a>=min", "v<=max", "v>=min") + self._position_labels()

    def bounds(self) -> tuple:
        """The inputs, the speed and the arena (the obstacle rows are not bounds)."""
        return (*box("u", 0, -self.delta_max, self.delta_max, ("delta<=max", "delta>=-max")),
                *box("u", 1, self.a_min, self.a_max, ("a<=max", "a>=min")),
                *box("x", 3, self.v_min, self.v_max, ("v<=max", "v>=min")), *self._arena_bounds())

    def _constraints(self, x, u, p, ops):
        px, py, _, v = x
        delta, a = u
        return [
            delta - self.delta_max, -delta - self.delta_max,
            a - self.a_max, self.a_min - a,
            v - self.v_max, self.v_min - v,
        ] + self._position_constraints(px, py, p, ops)

    def _reference(self, p, ops):
        tx, ty = self._target(p)
        return [tx, ty, self.target_heading, 0.0], [0.0, 0.0]

    def _terminal_equalities(self, x, p, ops):
        return [x[3]]

    def _hold_input(self, x, p, ops):
        if self.brake_steps == 0:
            return [0.0, 0.0]
        # v+ = v + Ts a exactly (v' = a is integrated exactly by any number of Euler sub-steps)
        return [0.0 * x[3], -x[3] / self.Ts]
