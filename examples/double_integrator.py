"""A user-defined system: the double integrator (2 states, 1 input), the reference example for your own system.

Use it from the command line by naming this file (or its dotted module name) with ``--module``::

    seqampc --module examples/double_integrator.py design --system double_integrator
    seqampc --module examples/double_integrator.py generate --system double_integrator --samples 200 --out di-train

or from Python: ``import double_integrator`` (which calls :func:`seqampc.systems.register`), then
``seqampc.systems.make("double_integrator")``. The README section "Bring your own system" lists every member a
system must or may define; this file defines all the required ones and says which optional ones it leaves at
their defaults.

Model (position ``p`` [m], velocity ``v`` [m/s], acceleration input ``a`` [m/s^2])::

    dp/dt = v,   dv/dt = a - damping * v

held constant over each sampling period and integrated with RK4 (exact for this linear model up to
round-off when ``damping = 0``). Constraints: ``|p| <= p_max``, ``|v| <= v_max``, ``|a| <= a_max``. The set point
is the origin at rest; the terminal set is an ellipsoid around it (computed by the robust design).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from seqampc import systems
from seqampc.errors import SeqampcError


@dataclass(frozen=True)  # frozen: a system is an immutable config; its fields enter the config hash
class DoubleIntegrator(systems.System):
    """Double integrator with box constraints. Every dataclass field is a config value (``--set FIELD=VALUE``)."""

    # --- class-level description (not config; ClassVar so they are not dataclass fields) ---------------------
    name: ClassVar[str] = "double_integrator"  # the registered name; stored in datasets, designs and runs
    version: ClassVar[int] = 1  # bump when the equations change: it enters the config hash (caches invalidate)
    state_labels: ClassVar[tuple[str, ...]] = ("p", "v")  # their number is nx
    state_units: ClassVar[tuple[str, ...]] = ("m", "m/s")  # used by figures and reports
    input_labels: ClassVar[tuple[str, ...]] = ("a",)  # their number is nu
    input_units: ClassVar[tuple[str, ...]] = ("m/s^2",)
    terminal: ClassVar[str] = "ellipsoid"  # terminal set {(x - x_ref)^T P (x - x_ref) <= alpha} from the design
    integrator: ClassVar[str] = "rk4"  # _rhs is dx/dt; "euler" would use x+ = x + Ts * _rhs (the paper's vehicles)
    # solver_hints: ClassVar[systems.SolverHints] = systems.SolverHints(backend="fatrop")  (the default: fatrop,
    # exact Hessian, tolerance 1e-8; "ipopt" is the other expert back-end)

    # --- config fields (the base class requires N, Ts, substeps) -------------------------------------------
    N: int = 10
    """Prediction horizon [steps]."""
    Ts: float = 0.1
    """Sampling time [s]."""
    substeps: int = 1
    """RK4 sub-intervals per sampling period."""
    damping: float = 0.0
    """Linear friction coefficient [1/s] (0: the pure double integrator)."""
    p_max: float = 1.0
    """Position bound |p| <= p_max [m]."""
    v_max: float = 1.0
    """Velocity bound |v| <= v_max [m/s]."""
    a_max: float = 1.0
    """Input bound |a| <= a_max [m/s^2]."""
    q_diag: tuple[float, ...] = (1.0, 0.1)
    """Diagonal of the state weight Q."""
    r_diag: tuple[float, ...] = (0.1,)
    """Diagonal of the input weight R."""
    disturbance: float = 0.01
    """Input disturbance bound epsilon, ``||d||_inf <= epsilon`` [m/s^2] (required: the design's tube uses it)."""
    sample_fraction: float = 0.8
    """Initial states are drawn uniformly from this fraction of the constraint box (some are infeasible)."""

    def __post_init__(self) -> None:
        super().__post_init__()  # validates N, Ts, substeps
        for f in ("p_max", "v_max", "a_max"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise SeqampcError(f"double_integrator: {f} must be a positive finite number; got {v!r}")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise SeqampcError(f"double_integrator: damping must be >= 0; got {self.damping!r}")
        if len(self.q_diag) != 2 or len(self.r_diag) != 1 or min(self.q_diag) < 0 or min(self.r_diag) <= 0:
            raise SeqampcError("double_integrator: q_diag needs 2 entries >= 0 and r_diag 1 entry > 0")
        if not (0 <= self.disturbance < self.a_max):
            raise SeqampcError(f"double_integrator: disturbance must be in [0, a_max); got {self.disturbance!r}")
        if not (0 < self.sample_fraction <= 1):
            raise SeqampcError(f"double_integrator: sample_fraction must be in (0, 1]; got {self.sample_fraction!r}")

    # --- cost: l(x, u) = (x - x_ref)^T Q (x - x_ref) + (u - u_ref)^T R (u - u_ref) ---------------------------
    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)

    # --- the model, written once over component lists with the `ops` math namespace ----------------------
    # x, u, p are lists of scalars (CasADi symbols, NumPy arrays or torch tensors); use ops.sin etc., never
    # np.sin, so the same code builds the solver's model, the NumPy checks and the PyTorch training model.
    def _rhs(self, x, u, p, ops):
        pos, vel = x
        (acc,) = u
        return [vel, acc - self.damping * vel]

    @property
    def constraint_labels(self) -> tuple[str, ...]:
        """One label per entry of ``_constraints`` (shown in the design summary and the reports)."""
        return ("p<=max", "p>=-max", "v<=max", "v>=-max", "a<=max", "a>=-max")

    def _constraints(self, x, u, p, ops):
        """``g(x, u, p) <= 0`` means satisfied (untightened; the design adds the tube tightening)."""
        pos, vel = x
        (acc,) = u
        return [pos - self.p_max, -pos - self.p_max,
                vel - self.v_max, -vel - self.v_max,
                acc - self.a_max, -acc - self.a_max]

    def bounds(self):
        """Every row is a simple bound (optional member; declared so that proposals are clipped to the tightened
        input box): ``box(variable, index, lo, hi, (upper row label, lower row label))``."""
        return (*systems.box("x", 0, -self.p_max, self.p_max, ("p<=max", "p>=-max")),
                *systems.box("x", 1, -self.v_max, self.v_max, ("v<=max", "v>=-max")),
                *systems.box("u", 0, -self.a_max, self.a_max, ("a<=max", "a>=-max")))

    def _reference(self, p, ops):
        """Set point ``(x_ref, u_ref)``: at rest at the origin (an equilibrium: step(x_ref, u_ref) = x_ref)."""
        return [0.0, 0.0], [0.0]

    # --- regions used offline -------------------------------------------------------------------------------
    def operating_box(self):
        """``(x_lo, x_hi, u_lo, u_hi)``: where the design linearises and verifies (the constraint box)."""
        return (np.array([-self.p_max, -self.v_max]), np.array([self.p_max, self.v_max]),
                np.array([-self.a_max]), np.array([self.a_max]))

    def sample_initial_states(self, rng: np.random.Generator, n: int, p: np.ndarray | None = None) -> np.ndarray:
        """``n`` candidate initial states ``[n, 2]`` for datasets and evaluations (feasibility is checked later)."""
        hi = self.sample_fraction * np.array([self.p_max, self.v_max])
        return rng.uniform(-hi, hi, size=(n, self.nx))

    # Optional members left at the System defaults: param_labels / sample_scenarios / default_params (no
    # scenario parameters, n_p = 0), target_error (||x - x_ref||), jacobian_dependence (None: the model is
    # linear, random grid points suffice), structured_grid (None), contraction_rates (None: DesignConfig.rates),
    # constraint_scales (the slacks at the set point), evaluation (EvaluationSettings(): 5 s closed loops,
    # target tolerance 0.1), obstacle_distance (None: no obstacles), default_initial_state (halfway from a sampled
    # state to the set point), position_indices (()).


systems.register(DoubleIntegrator.name, DoubleIntegrator)
