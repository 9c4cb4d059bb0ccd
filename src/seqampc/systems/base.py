"""The shared :class:`System` definition: one model, three evaluators.

A system is written **once**, as functions over *lists of scalar components* and a small math namespace
``ops`` (``sin``, ``cos``, ``tan``, ``sqrt``, ...). The same function is then evaluated

* in **CasADi** (symbolic, for the solver and for Jacobians): components are scalar ``SX``/``MX`` entries,
* in **NumPy** (batched over any leading dimensions, for simulation and checks): components are arrays
  ``x[..., i]``,
* in **PyTorch** (batched and differentiable, for training): components are tensors ``x[..., i]``.

Because all three evaluate the same Python expression tree, they agree to floating-point round-off.

Public evaluators of a system ``s``: ``s.step``/``s.constraints``/... (NumPy, inputs validated: shapes, finite
values), ``s.numpy.step``/... (:class:`NumpyModel`: the same NumPy evaluation without validation, NaN in -> NaN
out, for the checks that must let non-finite proposals through), ``s.casadi`` (:class:`CasadiModel`),
``s.step_torch``/... (PyTorch) and ``s.components(ops)`` (:class:`ComponentModel`: the component functions on
lists of scalars with any math namespace). Nothing outside ``systems/`` calls the ``_``-prefixed members. The
math namespaces live in :mod:`seqampc.systems.ops`, the evaluator classes in :mod:`seqampc.systems.models` and
what a system declares for evaluation and the expert in :mod:`seqampc.systems.settings` (all re-exported here).

Conventions (acados-like names):

* ``nx``, ``nu``, ``n_p``: state, input and scenario-parameter sizes; ``N`` horizon, ``Ts`` sampling time [s].
* Constraints are ``g(x, u, p) <= 0`` (a vector of ``n_g`` values), untightened; robust tightening adds
  ``c_j * s_k`` to ``g_j`` (see :mod:`seqampc.design`).
* Stage cost ``l(x, u, p) = (x - x_ref)^T Q (x - x_ref) + (u - u_ref)^T R (u - u_ref)``.
* ``terminal`` is ``"ellipsoid"`` (``X_f = {(x - x_ref)^T P (x - x_ref) <= alpha}`` with controller
  ``u = u_ref + K_f (x - x_ref)``) or ``"stop"`` (a safe-stop set: the equalities
  :meth:`System._terminal_equalities` hold, the tightened path constraints hold at the stopped state, and the
  terminal controller :meth:`System._hold_input` keeps the state where it is).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.models import CasadiModel, ComponentModel, NumpyModel
from seqampc.systems.ops import CASADI, NUMPY, TORCH, CasadiOps, Ops
from seqampc.systems.settings import CONSTRAINT_KINDS, EvaluationSettings, SolverHints
from seqampc.utils.config import check_fields

__all__ = ["CASADI", "CONSTRAINT_KINDS", "FORMER_SYSTEM_FIELDS", "NUMPY", "OMIT_DEFAULT_FIELD", "SAMPLING_FIELD",
           "TORCH", "CasadiModel", "CasadiOps", "ComponentModel", "NumpyModel", "Ops", "System"]

OMIT_DEFAULT_FIELD = {"omit_default": True}
"""``dataclasses.field(metadata=OMIT_DEFAULT_FIELD)``: a model field added after artefacts were made with the field
absent. It is left out of :meth:`System.config_dict` (and so of :meth:`System.config_hash`) at its default, so
every config that leaves it there keeps its hash and its cached designs and datasets; any other value is part of
both."""
SAMPLING_FIELD = {"sampling": True}
"""``dataclasses.field(metadata=SAMPLING_FIELD)``: a config field that only changes how datasets draw states or
scenarios (not the model, the constraints or the design). It is left out of :meth:`System.config_hash`, and out
of :meth:`System.config_dict` at its default."""


FORMER_SYSTEM_FIELDS = ("eval_duration",)
"""Config fields named after a class attribute that :class:`System` declared until its evaluation settings moved
to :mod:`seqampc.systems.settings`. Such a field (the vehicles' ``eval_duration``) took the place of that
declaration in the dataclass field order, first of all; :meth:`System.config_dict` keeps it there."""


# --------------------------------------------------------------------------------------------------------------
# the System definition
# --------------------------------------------------------------------------------------------------------------
def _as_float_array(name: str, a: Any, last: int) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SeqampcError(f"{name} must be a numeric array with last dimension {last}: {exc}") from None
    if last == 0:
        return arr if arr.ndim else arr.reshape(0)
    if arr.ndim == 0 or arr.shape[-1] != last:
        raise SeqampcError(f"{name} must have shape (..., {last}); got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise SeqampcError(f"{name} contains NaN or inf; pass finite values")
    return arr


@dataclass(frozen=True)
class System:
    """Abstract base of a benchmark system. Subclasses are frozen dataclasses whose fields are the config.

    Subclasses set the class attributes below and implement the ``_``-prefixed component functions. Everything
    public (NumPy, CasADi and PyTorch evaluators, rollouts, hashing) is derived here.

    What the design, the expert, the evaluation and the CLI need to know of a system beyond its model is declared
    here with defaults, never inferred from its name or its constraint labels: :attr:`position_indices`,
    :attr:`stop_states` and :meth:`project_stopped` (safe-stop sets), :attr:`no_contraction_reason`,
    :meth:`target_error`, :meth:`obstacle_distance`, :meth:`constraint_scales`, :meth:`default_initial_state`,
    :meth:`default_params`, :meth:`contraction_rates`; how it is evaluated in :attr:`evaluation` and how its
    expert is solved in :attr:`solver_hints` (:mod:`seqampc.systems.settings`).
    """

    # --- class-level description (set by subclasses) -------------------------------------------------------
    name: ClassVar[str] = "abstract"
    version: ClassVar[int] = 1  # bump when the model equations change: it enters the config hash
    state_labels: ClassVar[tuple[str, ...]] = ()
    state_units: ClassVar[tuple[str, ...]] = ()
    input_labels: ClassVar[tuple[str, ...]] = ()
    input_units: ClassVar[tuple[str, ...]] = ()
    terminal: ClassVar[str] = "ellipsoid"  # "ellipsoid" | "stop"
    integrator: ClassVar[str] = "rk4"  # "rk4" (continuous-time _rhs) | "euler" (paper's forward Euler)

    # --- what the other stages need to know about the system (defaults suit any system) -------------------
    # The design, the expert, the evaluation and the CLI read these declarations and never a system's name or
    # a constraint's label; a benchmark or user system overrides what differs.
    position_indices: ClassVar[tuple[int, ...]] = ()
    """State indices of the position (e.g. ``(0, 1)``: a planar vehicle's ``p_x, p_y``). The safe-stop
    verification requires that a stopped state held by the terminal controller keeps them exactly; empty
    (default): every state must stay where it is."""
    stop_states: ClassVar[tuple[int, ...]] = ()
    """``terminal == "stop"``: state indices that are zero in a stopped state (e.g. the speed);
    :meth:`project_stopped` zeroes them. A stop set of another form overrides :meth:`project_stopped`."""
    no_contraction_reason: ClassVar[str] = ""
    """Why no contraction rate < 1 exists (quoted in the design's note when it falls back to a growing tube)."""
    evaluation: ClassVar[EvaluationSettings] = EvaluationSettings()
    """How rollouts of this system are evaluated: length, target tolerance and unit, the anchor implementation's
    protocol. A system whose evaluation length is a config field (the vehicles' ``eval_duration``) defines this
    as a property that reads it. Not part of :meth:`config_dict` (:mod:`seqampc.systems.settings`)."""
    solver_hints: ClassVar[SolverHints] = SolverHints()
    """The expert's back-end, Hessian and tolerance where ``ExpertConfig`` says ``"auto"``/None. Not part of
    :meth:`config_dict`."""

    # --- sizes ----------------------------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.state_labels)

    @property
    def nu(self) -> int:
        return len(self.input_labels)

    @property
    def n_p(self) -> int:
        return len(self.param_labels)

    @property
    def param_labels(self) -> tuple[str, ...]:
        return ()

    @property
    def constraint_labels(self) -> tuple[str, ...]:
        """One label per entry of ``g``; subclasses override."""
        raise NotImplementedError

    @property
    def n_g(self) -> int:
        return len(self.constraint_labels)

    # The fields ``N``, ``Ts`` and ``substeps`` are defined by every subclass as dataclass fields.
    N: int = 10
    Ts: float = 0.1
    substeps: int = 1

    # --- model definition: subclasses implement these on component lists ----------------------------------
    def _rhs(self, x: Sequence, u: Sequence, p: Sequence, ops: Ops) -> list:
        """Continuous-time right-hand side dx/dt (``integrator == "rk4"``) or the Euler increment rate."""
        raise NotImplementedError

    def _constraints(self, x: Sequence, u: Sequence, p: Sequence, ops: Ops) -> list:
        """Constraint values ``g(x, u, p)``; ``g <= 0`` is satisfied. Units follow ``constraint_labels``."""
        raise NotImplementedError

    def _reference(self, p: Sequence, ops: Ops) -> tuple[list, list]:
        """Set point ``(x_ref, u_ref)`` as component lists (may depend on the scenario ``p``)."""
        raise NotImplementedError

    def _terminal_equalities(self, x: Sequence, p: Sequence, ops: Ops) -> list:
        """For ``terminal == "stop"``: equalities ``h(x) = 0`` that define the stopped state."""
        return []

    def _hold_input(self, x: Sequence, p: Sequence, ops: Ops) -> list:
        """For ``terminal == "stop"``: the terminal controller ``K_f(x)``. It must keep a stopped state where it
        is, and bring any state to the stopped set in exactly :attr:`terminal_brake_steps` steps (0: the
        terminal set is the stopped set itself)."""
        raise NotImplementedError

    @property
    def terminal_brake_steps(self) -> int:
        """For ``terminal == "stop"``: steps ``M`` in which the terminal controller brings a state to rest. The
        terminal set is ``{x : the M-step K_f rollout from x satisfies the terminally tightened constraints and
        ends stopped}`` (``M = 0``: ``h(x) = 0``)."""
        return int(getattr(self, "brake_steps", 0))

    @property
    def Q(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def R(self) -> np.ndarray:
        raise NotImplementedError

    # --- validation and identity ---------------------------------------------------------------------------
    def __post_init__(self) -> None:
        # every field against its annotation (float: finite, int -> float; tuples; X | None), one line naming it
        check_fields(self, f"{self.name}: ")
        if not isinstance(self.N, (int, np.integer)) or isinstance(self.N, bool) or self.N < 1:
            raise SeqampcError(f"{self.name}: N must be a positive integer; got {self.N!r}")
        if not (isinstance(self.Ts, (int, float)) and np.isfinite(self.Ts) and self.Ts > 0):
            raise SeqampcError(f"{self.name}: Ts must be a positive number of seconds; got {self.Ts!r}")
        if not isinstance(self.substeps, (int, np.integer)) or self.substeps < 1:
            raise SeqampcError(f"{self.name}: substeps must be a positive integer; got {self.substeps!r}")

    def config_dict(self) -> dict:
        """The full resolved config, JSON-serialisable, including the system name and model version. A field
        declared with ``metadata={"sampling": True}`` (:data:`SAMPLING_FIELD`) is left out at its default value,
        so adding such a field changes no existing config.

        Its keys are the flat config fields in their declaration order, except that a field in
        :data:`FORMER_SYSTEM_FIELDS` comes first: the evaluation settings now live in :attr:`evaluation`
        (not part of the config), while a config field that feeds them (the vehicles' ``eval_duration``) keeps
        its flat key and its place, so every stored config (datasets, designs, runs) is reproduced key for key."""
        d = {"system": self.name, "model_version": self.version}
        for f in sorted(dataclasses.fields(self), key=lambda f: f.name not in FORMER_SYSTEM_FIELDS):  # stable
            v = getattr(self, f.name)
            if (f.metadata.get("sampling") or f.metadata.get("omit_default")) and v == f.default:
                continue
            if isinstance(v, (int, np.integer)) and not isinstance(v, bool) and str(f.type).startswith("float"):
                v = float(v)  # Ts=1 and Ts=1.0 are the same config
            d[f.name] = _plain(v)
        return d

    def config_hash(self) -> str:
        """A stable 16-hex-digit hash of :meth:`config_dict` (names cached designs, datasets, checkpoints),
        without the :data:`SAMPLING_FIELD` fields: they change only how datasets draw scenarios, not the model,
        the constraints or the design, so a system that differs in them has the same design and policies trained
        for one evaluate on test data of the other (a dataset records them in its ``system_config``)."""
        from seqampc.utils.identity import stable_hash

        sampling = {f.name for f in dataclasses.fields(self) if f.metadata.get("sampling")}
        return stable_hash({k: v for k, v in self.config_dict().items() if k not in sampling}, 16)

    def replace(self, **overrides) -> System:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **overrides)

    def __getstate__(self):  # drop cached CasADi functions when pickled into worker processes
        state = dict(self.__dict__)
        for key in [k for k in state if k.startswith("_cached_") or k in _CACHED_PROPS]:
            state.pop(key)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    # --- generic discretisation on components ---------------------------------------------------------------
    def _step(self, x: Sequence, u: Sequence, p: Sequence, ops: Ops) -> list:
        """One sampling period, input held constant (zero-order hold)."""
        h = self.Ts / self.substeps
        xs = list(x)
        for _ in range(self.substeps):
            if self.integrator == "euler":
                k1 = self._rhs(xs, u, p, ops)
                xs = [a + h * b for a, b in zip(xs, k1)]
            else:
                k1 = self._rhs(xs, u, p, ops)
                k2 = self._rhs([a + 0.5 * h * b for a, b in zip(xs, k1)], u, p, ops)
                k3 = self._rhs([a + 0.5 * h * b for a, b in zip(xs, k2)], u, p, ops)
                k4 = self._rhs([a + h * b for a, b in zip(xs, k3)], u, p, ops)
                xs = [a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(xs, k1, k2, k3, k4)]
        return xs

    def _stage_cost(self, x, u, p, ops) -> Any:
        xr, ur = self._reference(p, ops)
        Q, R = self.Q, self.R
        dx = [a - b for a, b in zip(x, xr)]
        du = [a - b for a, b in zip(u, ur)]
        return _quad(dx, Q) + _quad(du, R)

    # --- NumPy evaluators (batched over leading dims) -------------------------------------------------------
    def _np_args(self, x, u=None, p=None):
        xa = _as_float_array("x", x, self.nx)
        ua = None if u is None else _as_float_array("u", u, self.nu)
        if self.n_p:
            if p is None:
                raise SeqampcError(f"{self.name} needs scenario parameters p of shape (..., {self.n_p}); use "
                                   f"system.default_params() or a scenario sampler")
            pa = _as_float_array("p", p, self.n_p)
        else:
            pa = np.zeros(xa.shape[:-1] + (0,))
        shapes = [xa.shape[:-1], pa.shape[:-1]] + ([] if ua is None else [ua.shape[:-1]])
        try:
            batch = np.broadcast_shapes(*shapes)
        except ValueError:
            raise SeqampcError(f"batch shapes of x {xa.shape}, u {None if ua is None else ua.shape} and p {pa.shape} "
                               f"do not broadcast; give them the same leading dimensions") from None
        return xa, ua, pa, batch

    @staticmethod
    def _split(a: np.ndarray) -> list:
        return [a[..., i] for i in range(a.shape[-1])]

    @staticmethod
    def _np_stack(comps: list, batch: tuple) -> np.ndarray:
        return np.stack([np.broadcast_to(np.asarray(c, dtype=float), batch) for c in comps], axis=-1)

    def step(self, x, u, p=None) -> np.ndarray:
        """One sampling period of the nominal model. ``x [..., nx]``, ``u [..., nu]``, ``p [..., n_p]`` -> ``[..., nx]``."""
        xa, ua, pa, batch = self._np_args(x, u, p)
        return self.numpy._stacked(self._step, batch, xa, ua, pa)

    def rhs(self, x, u, p=None) -> np.ndarray:
        """Continuous-time right-hand side ``dx/dt`` (NumPy, batched)."""
        xa, ua, pa, batch = self._np_args(x, u, p)
        return self.numpy._stacked(self._rhs, batch, xa, ua, pa)

    def constraints(self, x, u, p=None) -> np.ndarray:
        """Untightened constraint values ``g(x, u, p) [..., n_g]``; ``g <= 0`` means satisfied."""
        xa, ua, pa, batch = self._np_args(x, u, p)
        return self.numpy._stacked(self._constraints, batch, xa, ua, pa)

    def stage_cost(self, x, u, p=None) -> np.ndarray:
        """Stage cost ``l(x, u, p) [...]``."""
        xa, ua, pa, batch = self._np_args(x, u, p)
        return self.numpy._scalar(self._stage_cost, batch, xa, ua, pa)

    def reference(self, p=None) -> tuple[np.ndarray, np.ndarray]:
        """Set point ``(x_ref [..., nx], u_ref [..., nu])`` for scenario ``p``."""
        if self.n_p:
            pa = _as_float_array("p", p, self.n_p)
        else:
            pa = np.zeros((0,))
        return self.numpy.reference(pa)

    def terminal_equalities(self, x, p=None) -> np.ndarray:
        """``h(x) [..., n_h]`` of the safe-stop terminal set (empty for ellipsoidal terminal sets)."""
        xa, _, pa, batch = self._np_args(x, None, p)
        return self.numpy._stacked(self._terminal_equalities, batch, xa, pa)

    def hold_input(self, x, p=None) -> np.ndarray:
        """Terminal controller ``K_f(x)`` of a safe-stop system ``[..., nu]`` (brakes to rest, then holds)."""
        xa, _, pa, batch = self._np_args(x, None, p)
        return self.numpy._stacked(self._hold_input, batch, xa, pa)

    def target_error(self, x, p=None) -> np.ndarray:
        """Distance to the set point ``[...]`` used for "target reached" in evaluations: ``||x - x_ref||_2``
        by default; the benchmarks override it with the position error [m]."""
        x = np.asarray(x, dtype=float)
        xr, _ = self.reference(p if self.n_p else None)
        return np.linalg.norm(x - xr, axis=-1)

    def obstacle_distance(self, X, p) -> np.ndarray | None:
        """Signed clearance [m] of states ``X [..., nx]`` to the nearest obstacle of scenarios ``p [..., n_p]``
        (broadcast; negative: a collision), which evaluations store with their example rollouts; None (default)
        for a system without obstacles. The vehicles override it."""
        return None

    def project_stopped(self, x) -> np.ndarray:
        """``terminal == "stop"``: states ``x [..., nx]`` moved onto the stopped set, here by zeroing
        :attr:`stop_states` (a copy). The design verifies the terminal controller on states projected this way,
        and checks that the stopped set point satisfies the terminally tightened constraints."""
        x = np.array(x, dtype=float, copy=True)
        x[..., list(self.stop_states)] = 0.0
        return x

    @property
    def constraint_kinds(self) -> tuple[str, ...]:
        """What each constraint row is, one of :data:`CONSTRAINT_KINDS` per entry of ``g``: ``"input"`` (depends on
        the input only), ``"state"`` (on the state, not on the scenario) or ``"scenario"`` (on the scenario
        parameters too, e.g. an obstacle). Default: read from the structural dependence of the CasADi ``g``;
        a system whose rows are of another kind than their dependence says overrides it."""
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        p = ca.SX.sym("p", self.n_p)
        g = ca.vertcat(*self._constraints(ca.vertsplit(x), ca.vertsplit(u), ca.vertsplit(p) if self.n_p else [],
                                          CASADI))
        dep = {w: np.asarray(ca.DM(ca.jacobian(g, s).sparsity(), 1)).reshape(g.shape[0], -1).any(axis=1)
               for w, s in (("x", x), ("p", p))}
        return tuple("scenario" if dep["p"][j] else "state" if dep["x"][j] else "input" for j in range(g.shape[0]))

    def constraint_scales(self) -> np.ndarray:
        """Size of each constraint ``[n_g]`` (units of ``g_j``, > 0): the design scores a tube by its worst
        relative tightening ``c_j s / scale_j`` and normalises the LMI's constraint rows by it. Default: the
        slack ``-g_j`` at the set point (at least 1e-3). A constraint whose set-point slack says nothing about
        its size overrides it (the vehicles' obstacles, whose distance from the target depends on the scenario:
        ``r_safe``)."""
        p0 = self.default_params() if self.n_p else None
        xr, ur = self.reference(p0)
        return np.maximum(-self.constraints(xr, ur, p0), 1e-3)

    def default_initial_state(self, p=None) -> np.ndarray:
        """A representative start state ``[nx]`` for ``seqampc solve``/``run`` in scenario ``p [n_p]`` (None for
        ``n_p == 0``). Default: the first draw of :meth:`sample_initial_states` (seed 0) moved halfway towards
        the set point."""
        xr, _ = self.reference(p if self.n_p else None)
        return 0.5 * (xr + self.sample_initial_states(np.random.default_rng(0), 1, p)[0])

    def rollout(self, x0, U, p=None) -> np.ndarray:
        """Open-loop simulation: ``x0 [..., nx]``, ``U [..., T, nu]`` -> ``X [..., T+1, nx]``."""
        Ua = _as_float_array("U", U, self.nu)
        if Ua.ndim < 2:
            raise SeqampcError(f"U must have shape (..., T, {self.nu}); got {Ua.shape}")
        x = _as_float_array("x0", x0, self.nx)
        out = [np.broadcast_to(x, np.broadcast_shapes(x.shape, Ua.shape[:-2] + (self.nx,)))]
        for k in range(Ua.shape[-2]):
            out.append(self.step(out[-1], Ua[..., k, :], p))
        return np.stack(out, axis=-2)

    def operating_box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(x_lo, x_hi, u_lo, u_hi)``: the region the offline design covers (grid and verification samples)."""
        raise NotImplementedError

    def bounds(self) -> tuple:
        """The constraint rows that are simple bounds on one input or state, declared
        (:class:`seqampc.systems.bounds.Bound`, e.g. ``box("u", 0, -a_max, a_max, ("a<=max", "a>=-max"))``) and
        checked exactly against ``g`` (:func:`seqampc.systems.bounds.resolve`). The robust OCP clips proposals to
        the tightened input bounds. Default: none (nothing is clipped)."""
        return ()

    def jacobian_dependence(self) -> tuple[int, ...] | None:
        """Indices into ``[x; u]`` the Jacobians mainly depend on; their box corners join the LMI grid."""
        return None

    def sample_initial_states(self, rng: np.random.Generator, n: int, p: np.ndarray | None = None) -> np.ndarray:
        """``n`` candidate initial states ``[n, nx]`` from the system's sampling region (feasibility unchecked)."""
        raise NotImplementedError

    def sample_scenarios(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` scenario parameter vectors ``[n, n_p]`` (empty rows when ``n_p == 0``)."""
        return np.zeros((n, self.n_p))

    def structured_grid(self) -> np.ndarray | None:
        """Extra linearisation points ``[n, nx + nu]`` for the design grid (e.g. a circle of headings), or None."""
        return None

    def contraction_rates(self) -> tuple[float, ...] | None:
        """Contraction rates [1/s] worth trying for this system (None: the design config's default); an
        empty tuple says no contraction rate < 1 exists and the design goes straight to a non-expansive metric."""
        return None

    def default_params(self) -> np.ndarray:
        """A representative scenario ``p [n_p]`` (the paper's figure for the vehicles; empty otherwise)."""
        return np.zeros(self.n_p)

    # --- PyTorch evaluators (batched, differentiable) --------------------------------------------------------
    def _torch_stack(self, comps, like):
        torch = TORCH.t
        ts = [TORCH._as(c, like) for c in comps]
        ts = torch.broadcast_tensors(*ts, like[..., 0])[:-1]
        return torch.stack(list(ts), dim=-1)

    def _torch_p(self, x, p):
        if self.n_p == 0:
            return []
        if p is None:
            raise SeqampcError(f"{self.name} needs scenario parameters p of shape (..., {self.n_p})")
        return [p[..., i] for i in range(p.shape[-1])]

    def step_torch(self, x, u, p=None):
        """:meth:`step` in PyTorch: tensors ``[..., nx]``, ``[..., nu]``, ``[..., n_p]`` -> ``[..., nx]``."""
        comps = self._step(self._split(x), self._split(u), self._torch_p(x, p), TORCH)
        return self._torch_stack(comps, x)

    def constraints_torch(self, x, u, p=None):
        """:meth:`constraints` in PyTorch."""
        comps = self._constraints(self._split(x), self._split(u), self._torch_p(x, p), TORCH)
        return self._torch_stack(comps, x)

    def stage_cost_torch(self, x, u, p=None):
        """:meth:`stage_cost` in PyTorch."""
        c = self._stage_cost(self._split(x), self._split(u), self._torch_p(x, p), TORCH)
        return TORCH._as(c, x).expand(x.shape[:-1]) if not hasattr(c, "shape") or c.shape != x.shape[:-1] else c

    def rollout_torch(self, x0, U, p=None):
        """:meth:`rollout` in PyTorch: ``x0 [..., nx]``, ``U [..., T, nu]`` -> ``X [..., T+1, nx]``."""
        torch = TORCH.t
        xs = [x0]
        for k in range(U.shape[-2]):
            xs.append(self.step_torch(xs[-1], U[..., k, :], p))
        return torch.stack(xs, dim=-2)

    # --- unchecked NumPy, component and CasADi evaluators ---------------------------------------------------
    @cached_property
    def numpy(self) -> NumpyModel:
        """The NumPy evaluators without input validation (NaN/inf propagate), the twin of :attr:`casadi`."""
        return NumpyModel(self)

    def components(self, ops: Ops) -> ComponentModel:
        """The model's component functions evaluated with the math namespace ``ops`` on component lists."""
        return ComponentModel(self, ops)

    @cached_property
    def casadi(self) -> CasadiModel:
        """Symbolic ``casadi.Function`` objects built from the same definition (cached per instance)."""
        return CasadiModel(self)


_CACHED_PROPS = ("casadi", "numpy")


def _quad(d: list, W: np.ndarray):
    total = 0.0
    n = len(d)
    for i in range(n):
        for j in range(n):
            w = float(W[i, j])
            if w != 0.0:
                total = total + w * d[i] * d[j]
    return total


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(a) for a in v]
    if isinstance(v, np.generic):
        return v.item()
    return v
