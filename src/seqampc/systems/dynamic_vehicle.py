"""Dynamic single-track vehicle (8 states, 2 inputs): CommonRoad's "ST" model with actuator states.

State ``x = [p_x, p_y, psi, v, r, beta, vdot, delta]`` ([m], [m], [rad], [m/s], [rad/s], [rad], [m/s^2],
[rad]); input ``u = [delta_dot, a]`` (steering rate [rad/s], commanded longitudinal acceleration [m/s^2]).
Continuous-time dynamics::

    p_x' = v cos(psi + beta),  p_y' = v sin(psi + beta),  psi' = r,  v' = vdot,
    vdot' = (a - vdot) / tau_a,  delta' = delta_dot,
    beta', r': the CommonRoad single-track model (``vehiclemodels/vehicle_dynamics_st.py``), linear tyres with
               load-dependent cornering stiffness, longitudinal acceleration in the load transfer = ``vdot``.

Parameters: ``l_f = 1.35 m``, ``l_r = 1.21 m`` (paper); ``m``, ``I_z``, ``mu``, ``C_Sf``, ``C_Sr``, ``h_cg`` from
CommonRoad vehicle 2 (BMW 320i). Note that CommonRoad's own ST code uses its sprung-mass height ``h_s = 0.614 m``
for the load transfer; we use the total-mass height ``h_cg = 0.575 m`` (the ST model's lumped mass is the total).

**Low speed.** The ST model divides by ``v`` and its lateral eigenvalues are about ``-215/v`` 1/s. We blend it
smoothly into a kinematic relaxation (weight ``w(v) = smoothstep((v - v_blend[0]) / (v_blend[1] - v_blend[0]))``)::

    beta' = w beta'_ST(v_d) + (1 - w) (beta_kin - beta) / tau_kin,
    r'    = w r'_ST(v_d)    + (1 - w) (r_kin - r) / tau_kin,        v_d = max(v, v_blend[0]),
    beta_kin = atan(tan(delta) l_r / (l_f + l_r)),  r_kin = v cos(beta_kin) tan(delta) / (l_f + l_r).

Measured numbers behind the defaults are in the field docstrings (``v_blend``, ``substeps``) and
``tests/test_dynamic_vehicle.py``. Cost ``Q = diag(10, 10, 0.5, 0.5, 0.2, 5, 1, 5)`` (the paper's order equals
the state order), ``R = diag(2, 4)``; terminal set: states from which the terminal controller
``K_f(x) = (0, k_v v + k_a vdot)`` stops the car (``v = vdot = 0``) in two steps with the tightened constraints
satisfied along the way (``brake_steps = 2``). ``(v, vdot)`` obey the linear lag ``v' = vdot``,
``vdot' = (a - vdot) / tau_a`` independently of the other states, so the gains are the deadbeat gains of that
subsystem's exact discrete map under the model's own integrator (computed from :meth:`step`); a stopped car is
then held (``K_f = 0``). ``brake_steps = 0`` gives the exact stop ``v_N = vdot_N = 0`` (a set without volume). Scenario fields are documented in :mod:`seqampc.systems.vehicle`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import System
from seqampc.systems.bounds import box
from seqampc.systems.settings import SolverHints
from seqampc.systems.vehicle import VehicleScenarioMixin

G = 9.81  # [m/s^2]


@dataclass(frozen=True)
class DynamicVehicle(VehicleScenarioMixin, System):
    """Dynamic single-track vehicle (CommonRoad ST, BMW 320i parameters) with circular obstacles."""

    name: ClassVar[str] = "dynamic_vehicle"
    state_labels: ClassVar[tuple[str, ...]] = ("p_x", "p_y", "psi", "v", "r", "beta", "vdot", "delta")
    state_units: ClassVar[tuple[str, ...]] = ("m", "m", "rad", "m/s", "rad/s", "rad", "m/s^2", "rad")
    input_labels: ClassVar[tuple[str, ...]] = ("delta_dot", "a")
    input_units: ClassVar[tuple[str, ...]] = ("rad/s", "m/s^2")
    terminal: ClassVar[str] = "stop"
    integrator: ClassVar[str] = "rk4"
    stop_states: ClassVar[tuple[int, ...]] = (3, 6)
    solver_hints: ClassVar[SolverHints] = SolverHints(backend="ipopt", hessian="gauss_newton", tol=1e-6)
    """Measured in ``benchmarks/results/expert_speed.md``. Back-end IPOPT: the same verified rate (99%), median
    414 ms / p90 575 ms against fatrop's 425 / 673 ms (the exact Hessian of the 8-substep RK4 dominates both;
    IPOPT needs fewer iterations). Hessian without the RK4's second derivatives (the same optima). Tolerance
    1e-6 (a scaled NLP error; 17 instead of 20 iterations per accepted state, the same verified states, optima
    within 6e-9 relative of the 1e-8 exact-Hessian ones)."""

    N: int = 40
    """Prediction horizon [steps] (paper: 40)."""
    Ts: float = 0.05
    """Sampling time [s] (paper: 0.01; see :mod:`seqampc.systems.vehicle` and the ``paper`` preset)."""
    substeps: int = 8
    """RK4 sub-steps per period (zero-order-held input). Default 8 (h = 6.25 ms at Ts = 0.05 s). Measured: the
    largest eigenvalue magnitude of the blended model's Jacobian over v in [-0.05, 3] m/s (random r, beta,
    vdot, delta, u) is 143 1/s (at v = 1.88 m/s, v_blend = (1, 2)), so h |lambda| <= 0.89, well inside RK4's
    real stability interval (2.79). One-step error against solve_ivp (rtol 1e-11, atol 1e-12) over 50 random
    states (r in +-0.6 rad/s, beta in +-0.25 rad, the rest over their bounds): substeps 3: 8.8e-3,
    4: 1.4e-3, 6: 2.0e-4, 8: 5.5e-5. The error comes from the fast decay of r and beta onto their
    quasi-steady values; for states already on that slow manifold (as along any trajectory) 4 sub-steps give
    2.6e-5 and 8 give 9e-7. At Ts = 0.01 s (preset ``paper``) 4 sub-steps give 3.1e-5 (2: 6.7e-4)."""
    l_f: float = 1.35
    """Centre of gravity to front axle [m] (paper)."""
    l_r: float = 1.21
    """Centre of gravity to rear axle [m] (paper)."""
    m: float = 1093.3
    """Vehicle mass [kg] (CommonRoad vehicle 2, BMW 320i)."""
    I_z: float = 1791.6
    """Yaw moment of inertia [kg m^2] (CommonRoad vehicle 2)."""
    mu: float = 1.0489
    """Friction coefficient [-] (CommonRoad vehicle 2)."""
    C_Sf: float = 20.89
    """Front cornering stiffness coefficient [1/rad] (CommonRoad vehicle 2; axle stiffness = mu C_Sf F_zf)."""
    C_Sr: float = 20.89
    """Rear cornering stiffness coefficient [1/rad] (CommonRoad vehicle 2)."""
    h_cg: float = 0.575
    """Centre-of-gravity height [m] for the longitudinal load transfer (CommonRoad vehicle 2)."""
    tau_a: float = 0.1
    """Time constant of the first-order acceleration actuator [s] (a typical drivetrain/brake lag)."""
    tau_kin: float = 0.05
    """Time constant [s] with which beta and r relax to their kinematic values below v_blend[1]. 1/tau_kin =
    20 1/s is far below 215/v_blend[0] = 215 1/s, so the blend never makes the model stiffer."""
    v_blend: tuple[float, float] = (1.0, 2.0)
    """Speeds [m/s] between which the ST model (w = 1 above v_blend[1]) is blended into the kinematic
    relaxation (w = 0 below v_blend[0]). Measured largest eigenvalue magnitude over v in [-0.05, 3] m/s:
    (1, 2): 143 1/s; (0.5, 2): 149; (1, 1.5): 187; (0.5, 1.5): 194 (i.e. ~35% more RK4 sub-steps for the same
    accuracy). A blend that ends below v_max = 3 m/s keeps the ST model fully active on [2, 3] m/s, and at 1 m/s the ST lateral
    time constant (v/215 = 5 ms) is already far shorter than one sampling period, so the slip states are
    quasi-static there and the kinematic relaxation loses nothing the planner can use."""
    delta_dot_max: float = 1.0
    """Steering-rate bound [rad/s]."""
    q_diag: tuple[float, ...] = (10.0, 10.0, 0.5, 0.5, 0.2, 5.0, 1.0, 5.0)
    """State weights, in state order [p_x, p_y, psi, v, r, beta, vdot, delta] (paper)."""
    r_diag: tuple[float, ...] = (2.0, 4.0)
    """Input weights [delta_dot, a] (paper)."""
    brake_steps: int = 2
    """Steps in which the terminal controller brings the car to rest: 2 (deadbeat on ``(v, vdot)``; gives the
    terminal set volume) or 0 (terminal set ``v_N = vdot_N = 0``)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._validate_scenario()
        n = self.name
        for fld in ("l_f", "l_r", "m", "I_z", "mu", "C_Sf", "C_Sr", "tau_a", "tau_kin", "delta_dot_max"):
            val = getattr(self, fld)
            if not (isinstance(val, (int, float)) and np.isfinite(val) and val > 0):
                raise SeqampcError(f"{n}: {fld} must be a positive number; got {val!r}")
        if not (isinstance(self.h_cg, (int, float)) and np.isfinite(self.h_cg) and self.h_cg >= 0):
            raise SeqampcError(f"{n}: h_cg must be a number >= 0 m; got {self.h_cg!r}")
        if self.brake_steps not in (0, 2):
            raise SeqampcError(f"{n}: brake_steps must be 0 or 2; got {self.brake_steps!r}")
        if len(self.v_blend) != 2 or not (0 < self.v_blend[0] < self.v_blend[1]):
            raise SeqampcError(f"{n}: v_blend must be (v_lo, v_hi) with 0 < v_lo < v_hi m/s; got {self.v_blend!r}")
        if len(self.q_diag) != 8 or len(self.r_diag) != 2 or min(self.q_diag) < 0 or min(self.r_diag) <= 0:
            raise SeqampcError(f"{n}: q_diag needs 8 entries >= 0 and r_diag 2 entries > 0")
        # the rear/front axle loads must stay positive over the admissible accelerations (else the tyre model
        # reverses the sign of its stiffness)
        for a in (self.a_min, self.a_max):
            if G * self.l_r - a * self.h_cg <= 0 or G * self.l_f + a * self.h_cg <= 0:
                raise SeqampcError(f"{n}: an axle load turns negative at acceleration {a} m/s^2; lower h_cg or "
                                   f"narrow [a_min, a_max]")

    def stop_time(self) -> float:
        # braking at a_min plus the actuator lag (a first-order lag costs ~1.5 tau_a to build up and release)
        return self.v_max / -self.a_min + 1.5 * self.tau_a

    def operating_box(self):
        lo, hi = self._position_box()
        r_max = 1.5 * self.v_max * np.tan(self.delta_max) / (self.l_f + self.l_r)
        beta_max = 0.3
        return (np.array(lo + [self.v_min, -r_max, -beta_max, self.a_min, -self.delta_max]),
                np.array(hi + [self.v_max, r_max, beta_max, self.a_max, self.delta_max]),
                np.array([-self.delta_dot_max, self.a_min]), np.array([self.delta_dot_max, self.a_max]))

    def jacobian_dependence(self):
        return (2, 3, 5, 7)  # psi, v, beta, delta

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)

    # --- model -------------------------------------------------------------------------------------------
    def _blend_weight(self, v, ops):
        v0, v1 = self.v_blend
        s = ops.clip((v - v0) / (v1 - v0), 0.0, 1.0)
        return s * s * (3.0 - 2.0 * s)

    def _st_lateral(self, v, r, beta, a_long, delta):
        """(beta', r') of CommonRoad's ST model at speed ``v`` (must be > 0)."""
        lf, lr, lwb, h, mu, m, I = self.l_f, self.l_r, self.l_f + self.l_r, self.h_cg, self.mu, self.m, self.I_z
        Fzf = G * lr - a_long * h  # front axle load / (m / lwb)
        Fzr = G * lf + a_long * h  # rear axle load / (m / lwb)
        cf = self.C_Sf * Fzf
        cr = self.C_Sr * Fzr
        r_dot = (-mu * m / (v * I * lwb) * (lf ** 2 * cf + lr ** 2 * cr) * r
                 + mu * m / (I * lwb) * (lr * cr - lf * cf) * beta
                 + mu * m / (I * lwb) * lf * cf * delta)
        beta_dot = ((mu / (v * v * lwb) * (cr * lr - cf * lf) - 1.0) * r
                    - mu / (v * lwb) * (cr + cf) * beta
                    + mu / (v * lwb) * cf * delta)
        return beta_dot, r_dot

    def _rhs(self, x, u, p, ops):
        _, _, psi, v, r, beta, vdot, delta = x
        delta_dot, a = u
        lwb = self.l_f + self.l_r
        w = self._blend_weight(v, ops)
        v_d = ops.fmax(v, self.v_blend[0])
        beta_dyn, r_dyn = self._st_lateral(v_d, r, beta, vdot, delta)
        tan_d = ops.tan(delta)
        beta_kin = ops.atan(tan_d * (self.l_r / lwb))
        r_kin = v * ops.cos(beta_kin) * tan_d / lwb
        beta_dot = w * beta_dyn + (1.0 - w) * (beta_kin - beta) / self.tau_kin
        r_dot = w * r_dyn + (1.0 - w) * (r_kin - r) / self.tau_kin
        return [
            v * ops.cos(psi + beta),
            v * ops.sin(psi + beta),
            r,
            vdot,
            r_dot,
            beta_dot,
            (a - vdot) / self.tau_a,
            delta_dot,
        ]

    # --- constraints, cost, terminal set -----------------------------------------------------------------
    @property
    def constraint_labels(self) -> tuple[str, ...]:
        return ("delta_dot<=max", "delta_dot>=-max", "a<=max", "a>=min", "delta<=max", "delta>=-max",
                "v<=max", "v>=min") + self._position_labels()

    def bounds(self) -> tuple:
        """The inputs, the steering angle, the speed and the arena (the obstacle rows are not bounds)."""
        return (*box("u", 0, -self.delta_dot_max, self.delta_dot_max, ("delta_dot<=max", "delta_dot>=-max")),
                *box("u", 1, self.a_min, self.a_max, ("a<=max", "a>=min")),
                *box("x", 7, -self.delta_max, self.delta_max, ("delta<=max", "delta>=-max")),
                *box("x", 3, self.v_min, self.v_max, ("v<=max", "v>=min")), *self._arena_bounds())

    def _constraints(self, x, u, p, ops):
        px, py, _, v, _, _, _, delta = x
        delta_dot, a = u
        return [
            delta_dot - self.delta_dot_max, -delta_dot - self.delta_dot_max,
            a - self.a_max, self.a_min - a,
            delta - self.delta_max, -delta - self.delta_max,
            v - self.v_max, self.v_min - v,
        ] + self._position_constraints(px, py, p, ops)

    def _reference(self, p, ops):
        tx, ty = self._target(p)
        return [tx, ty, self.target_heading, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0]

    def _terminal_equalities(self, x, p, ops):
        return [x[3], x[6]]

    def brake_gains(self) -> tuple[float, float]:
        """Deadbeat gains ``(k_v, k_a)``: ``a = k_v v + k_a vdot`` brings ``(v, vdot)`` to 0 in two steps of
        the discretised model (Ackermann's formula on the exact discrete map of the linear lag subsystem)."""
        cached = self.__dict__.get("_cached_brake_gains")
        if cached is not None:
            return cached
        # columns of the (v, vdot) map: v' and vdot' do not depend on the other states
        z = np.zeros((3, self.nx))
        z[0, 3] = 1.0
        z[1, 6] = 1.0
        u = np.zeros((3, self.nu))
        u[2, 1] = 1.0
        xn = self.step(z, u, np.broadcast_to(self.default_params(), (3, self.n_p)))
        Phi = xn[:2][:, [3, 6]].T
        Gam = xn[2, [3, 6]].reshape(2, 1)
        C = np.hstack([Gam, Phi @ Gam])
        K = -np.array([[0.0, 1.0]]) @ np.linalg.solve(C, Phi @ Phi)
        gains = (float(K[0, 0]), float(K[0, 1]))
        object.__setattr__(self, "_cached_brake_gains", gains)
        return gains

    def _hold_input(self, x, p, ops):
        if self.brake_steps == 0:
            return [0.0, 0.0]
        kv, ka = self.brake_gains()
        return [0.0 * x[3], kv * x[3] + ka * x[6]]
