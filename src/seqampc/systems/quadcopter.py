"""Quadcopter (10 states, 3 inputs): the model of Hose et al. used in the paper's first benchmark.

State ``x = [x1, x2, x3, v1, v2, v3, phi1, omega1, phi2, omega2]`` (positions [m], velocities [m/s], angles
[rad], angular-rate-like states [rad/s]); input ``u = [u1, u2, u3]`` (two attitude commands [rad], thrust
command [m/s^2-equivalent]). Continuous-time dynamics (paper, section "Quadcopter Model")::

    dx_i = v_i (i = 1,2,3),   dv_i = g tan(phi_i) (i = 1,2),   dv_3 = -g + kT/m * u3,
    dphi_i = -d1 phi_i + omega_i,   domega_i = -d0 phi_i + n0 u_i   (i = 1,2)

Discretisation: the paper does not name one. We hold the input constant over each period (zero-order hold)
and integrate with classical RK4 on ``substeps`` sub-intervals (default 6, h = 16.7 ms); the one-step error
against a tight-tolerance ODE solution is below 1e-4 over the sampling box (``tests/test_systems.py`` prints
it; 4 sub-intervals gave 1.3e-4, 8 gave 7e-6), almost all of it in the omega states.

The set point is hover at the origin, ``u_ref = [0, 0, g m / kT]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System
from seqampc.systems.bounds import Bound, box
from seqampc.systems.settings import AnchorProtocol, EvaluationSettings


@dataclass(frozen=True)
class Quadcopter(System):
    """Quadcopter benchmark. Every field is a config value; defaults are the paper's."""

    name: ClassVar[str] = "quadcopter"
    state_labels: ClassVar[tuple[str, ...]] = ("x1", "x2", "x3", "v1", "v2", "v3", "phi1", "omega1", "phi2", "omega2")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad/s", "rad", "rad/s")
    input_labels: ClassVar[tuple[str, ...]] = ("u1", "u2", "u3")
    input_units: ClassVar[tuple[str, ...]] = ("rad", "rad", "m/s^2")
    terminal: ClassVar[str] = "ellipsoid"
    integrator: ClassVar[str] = "rk4"
    position_indices: ClassVar[tuple[int, ...]] = (0, 1, 2)  # x1, x2, x3 [m]
    evaluation: ClassVar[EvaluationSettings] = EvaluationSettings(
        duration=6.0, target_tolerance=0.1, target_unit="m", anchor=AnchorProtocol(batch_size=6250))
    """Closed loops of 6 s (the expert settles within ~4 s from the sampling box); the target is reached with the
    position within 0.1 m of the set point (the origin; :meth:`target_error` is the position error [m]); the
    paper's code trains the quadcopter's Seq-AMPC at batch 6,250."""

    N: int = 10
    """Prediction horizon [steps] (paper: 10)."""
    Ts: float = 0.1
    """Sampling time [s] (paper: 0.1)."""
    substeps: int = 6
    """RK4 sub-intervals per sampling period (6: one-step error ~2.5e-5 over the sampling box; 4 gave 1.3e-4)."""
    d0: float = 80.0
    d1: float = 8.0
    n0: float = 40.0
    kT: float = 0.91
    m: float = 1.3
    """Mass [kg]."""
    g: float = 9.81
    """Gravity [m/s^2]."""
    u12_max: float = float(np.pi / 4)
    """|u1|, |u2| bound [rad] (paper: pi/4)."""
    u3_min: float = 0.0
    u3_max: float = 2 * 9.81
    """Thrust input bounds (paper: [0, 2g])."""
    phi_max: float = float(np.pi / 9)
    """|phi1|, |phi2| bound [rad] (paper: pi/9 = 20 deg)."""
    wall: float | None = None
    """Optional one-sided position wall ``x1 <= wall`` [m] (Hose et al. use 0.145); ``None`` disables it."""
    q_diag: tuple[float, ...] = (20.0, 1.0, 3.0, 1.0, 3.0, 0.01, 1.0, 4.0, 1.0, 4.0)
    """Diagonal of Q (paper)."""
    r_diag: tuple[float, ...] = (8.0, 8.0, 0.8)
    """Diagonal of R (paper)."""
    disturbance: float = 5e-3
    """Input disturbance bound epsilon, ``||d||_inf <= epsilon`` (Hose et al.: 5e-3)."""
    sample_box: tuple[tuple[float, float], ...] = (
        (-2.5, 1.0), (-2.5, 2.5), (-3.0, 2.5), (-3.0, 3.0), (-3.0, 3.0), (-5.0, 5.0),
        (-float(np.pi / 9), float(np.pi / 9)), (-3 * float(np.pi), 3 * float(np.pi)),
        (-float(np.pi / 9), float(np.pi / 9)), (-3 * float(np.pi), 3 * float(np.pi)),
    )
    """Initial-state sampling box, one (low, high) per state (Hose et al.)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("d0", "d1", "n0", "kT", "m", "g", "u12_max", "phi_max"):
            v = getattr(self, f)
            if not (np.isfinite(v) and v > 0):
                raise SeqampcError(f"quadcopter: {f} must be a positive finite number; got {v!r}")
        if not self.u3_min < self.g * self.m / self.kT < self.u3_max:
            raise SeqampcError("quadcopter: hover thrust g*m/kT must lie strictly inside [u3_min, u3_max]; "
                               "widen the thrust bounds")
        if len(self.q_diag) != 10 or len(self.r_diag) != 3:
            raise SeqampcError("quadcopter: q_diag needs 10 entries and r_diag 3")
        if min(self.q_diag) < 0 or min(self.r_diag) <= 0:
            raise SeqampcError("quadcopter: q_diag must be >= 0 and r_diag > 0")
        if not (0 <= self.disturbance < 1):
            raise SeqampcError(f"quadcopter: disturbance must be in [0, 1); got {self.disturbance!r}")
        if len(self.sample_box) != 10 or any(lo >= hi for lo, hi in self.sample_box):
            raise SeqampcError("quadcopter: sample_box needs 10 (low, high) pairs with low < high")
        if self.wall is not None and not np.isfinite(self.wall):
            raise SeqampcError("quadcopter: wall must be a finite number or None")

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)

    @property
    def u_hover(self) -> float:
        return self.g * self.m / self.kT

    def operating_box(self):
        box = np.array(self.sample_box, dtype=float)
        lo, hi = box[:, 0].copy(), box[:, 1].copy()
        for i in (6, 8):
            lo[i], hi[i] = max(lo[i], -self.phi_max), min(hi[i], self.phi_max)
        ulo = np.array([-self.u12_max, -self.u12_max, self.u3_min])
        uhi = np.array([self.u12_max, self.u12_max, self.u3_max])
        return lo, hi, ulo, uhi

    def sample_initial_states(self, rng, n, p=None):
        """Uniform in ``sample_box`` (Hose et al.'s box); most such states are infeasible for the NMPC."""
        box = np.array(self.sample_box, dtype=float)
        return rng.uniform(box[:, 0], box[:, 1], size=(n, self.nx))

    def jacobian_dependence(self):
        # tan(phi) is the only nonlinearity, but within one RK4 step phi moves with omega and u: phi1, phi2,
        # u1, u2 (corners in the LMI grid), then omega1, omega2 (corners in the verification samples too)
        return (6, 8, 10, 11, 7, 9)

    def _rhs(self, x, u, p, ops):
        _, _, _, v1, v2, v3, ph1, om1, ph2, om2 = x
        u1, u2, u3 = u
        return [
            v1, v2, v3,
            self.g * ops.tan(ph1),
            self.g * ops.tan(ph2),
            -self.g + self.kT / self.m * u3,
            -self.d1 * ph1 + om1,
            -self.d0 * ph1 + self.n0 * u1,
            -self.d1 * ph2 + om2,
            -self.d0 * ph2 + self.n0 * u2,
        ]

    @property
    def constraint_labels(self) -> tuple[str, ...]:
        labels = ("u1<=max", "u1>=-max", "u2<=max", "u2>=-max", "u3<=max", "u3>=min",
                  "phi1<=max", "phi1>=-max", "phi2<=max", "phi2>=-max")
        return labels + (("x1<=wall",) if self.wall is not None else ())

    def bounds(self) -> tuple:
        """Every row is a simple bound: the inputs, the roll/pitch angles and the optional wall."""
        m, phi = self.u12_max, self.phi_max
        wall = (Bound("x1<=wall", "x", 0, True, self.wall),) if self.wall is not None else ()
        return (*box("u", 0, -m, m, ("u1<=max", "u1>=-max")), *box("u", 1, -m, m, ("u2<=max", "u2>=-max")),
                *box("u", 2, self.u3_min, self.u3_max, ("u3<=max", "u3>=min")),
                *box("x", 6, -phi, phi, ("phi1<=max", "phi1>=-max")),
                *box("x", 8, -phi, phi, ("phi2<=max", "phi2>=-max")), *wall)

    def _constraints(self, x, u, p, ops):
        u1, u2, u3 = u
        ph1, ph2 = x[6], x[8]
        g = [
            u1 - self.u12_max, -u1 - self.u12_max,
            u2 - self.u12_max, -u2 - self.u12_max,
            u3 - self.u3_max, self.u3_min - u3,
            ph1 - self.phi_max, -ph1 - self.phi_max,
            ph2 - self.phi_max, -ph2 - self.phi_max,
        ]
        if self.wall is not None:
            g.append(x[0] - self.wall)
        return g

    def _reference(self, p, ops):
        return [0.0] * 10, [0.0, 0.0, self.u_hover]

    def default_initial_state(self, p=None) -> np.ndarray:
        """``[-0.4, 0.3, -0.3, 0, ...]``: the position offset [m] from the set point, velocities and angles 0."""
        x0 = np.zeros(self.nx)
        x0[:3] = [-0.4, 0.3, -0.3]
        return x0

    def target_error(self, x, p=None) -> np.ndarray:
        """Distance [m] of the position ``(x1, x2, x3)`` from the set point (the origin) ``[...]``."""
        x = np.asarray(x, dtype=float)
        return np.linalg.norm(x[..., :3], axis=-1)
