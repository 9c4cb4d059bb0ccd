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
lists of scalars with any math namespace). Nothing outside ``systems/`` calls the ``_``-prefixed members.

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
from seqampc.utils.config import check_fields

__all__ = ["CASADI", "CONSTRAINT_KINDS", "NUMPY", "OMIT_DEFAULT_FIELD", "SAMPLING_FIELD", "TORCH", "CasadiOps",
           "ComponentModel", "NumpyModel", "Ops", "System"]

CONSTRAINT_KINDS = ("input", "state", "scenario")
"""The kinds of constraint rows (:attr:`System.constraint_kinds`)."""
OMIT_DEFAULT_FIELD = {"omit_default": True}
"""``dataclasses.field(metadata=OMIT_DEFAULT_FIELD)``: a model field added after artefacts were made with the field
absent. It is left out of :meth:`System.config_dict` (and so of :meth:`System.config_hash`) at its default, so
every config that leaves it there keeps its hash and its cached designs and datasets; any other value is part of
both."""
SAMPLING_FIELD = {"sampling": True}
"""``dataclasses.field(metadata=SAMPLING_FIELD)``: a config field that only changes how datasets draw states or
scenarios (not the model, the constraints or the design). It is left out of :meth:`System.config_hash`, and out
of :meth:`System.config_dict` at its default."""


# --------------------------------------------------------------------------------------------------------------
# math namespaces
# --------------------------------------------------------------------------------------------------------------
class Ops:
    """A math namespace: the functions a model definition may use. One instance per back-end."""

    name: str = "abstract"

    def __getattr__(self, item: str) -> Any:  # pragma: no cover - only hit by a typo in a model
        raise AttributeError(f"ops.{item} is not available to model definitions; use one of {self.available}")

    available = ("sin", "cos", "tan", "atan", "atan2", "sqrt", "exp", "tanh", "fmin", "fmax", "clip", "square")


class _NumpyOps(Ops):
    name = "numpy"
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)
    atan = staticmethod(np.arctan)
    atan2 = staticmethod(np.arctan2)
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    tanh = staticmethod(np.tanh)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)
    square = staticmethod(np.square)

    @staticmethod
    def clip(a, lo, hi):
        return np.minimum(np.maximum(a, lo), hi)


class _CasadiOps(Ops):
    name = "casadi"
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    tan = staticmethod(ca.tan)
    atan = staticmethod(ca.atan)
    atan2 = staticmethod(ca.atan2)
    sqrt = staticmethod(ca.sqrt)
    exp = staticmethod(ca.exp)
    tanh = staticmethod(ca.tanh)
    fmin = staticmethod(ca.fmin)
    fmax = staticmethod(ca.fmax)

    @staticmethod
    def square(a):
        return a * a

    @staticmethod
    def clip(a, lo, hi):
        return ca.fmin(ca.fmax(a, lo), hi)


class _TorchOps(Ops):
    """PyTorch functions; imported lazily so the core works without touching torch."""

    name = "torch"

    def __init__(self) -> None:
        self._torch = None

    @property
    def t(self):
        if self._torch is None:
            import torch

            self._torch = torch
        return self._torch

    def _as(self, a, like=None):
        torch = self.t
        if isinstance(a, torch.Tensor):
            return a
        dtype = like.dtype if isinstance(like, torch.Tensor) else torch.get_default_dtype()
        device = like.device if isinstance(like, torch.Tensor) else None
        return torch.as_tensor(a, dtype=dtype, device=device)

    def sin(self, a):
        return self.t.sin(self._as(a))

    def cos(self, a):
        return self.t.cos(self._as(a))

    def tan(self, a):
        return self.t.tan(self._as(a))

    def atan(self, a):
        return self.t.atan(self._as(a))

    def atan2(self, a, b):
        a = self._as(a, b)
        return self.t.atan2(a, self._as(b, a))

    def sqrt(self, a):
        return self.t.sqrt(self._as(a))

    def exp(self, a):
        return self.t.exp(self._as(a))

    def tanh(self, a):
        return self.t.tanh(self._as(a))

    def square(self, a):
        return a * a

    def fmin(self, a, b):
        a = self._as(a, b)
        return self.t.minimum(a, self._as(b, a))

    def fmax(self, a, b):
        a = self._as(a, b)
        return self.t.maximum(a, self._as(b, a))

    def clip(self, a, lo, hi):
        return self.fmin(self.fmax(a, lo), hi)


CasadiOps = _CasadiOps
"""The CasADi math namespace's class (public so a caller can derive a variant, e.g. a NaN-propagating one)."""

NUMPY = _NumpyOps()
CASADI = _CasadiOps()
TORCH = _TorchOps()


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
    :attr:`eval_duration`, :attr:`target_tolerance`, :meth:`target_error`, :meth:`constraint_scales`,
    :meth:`default_initial_state`, :meth:`default_params`, :meth:`contraction_rates`.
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
    preferred_backend: ClassVar[str] = "fatrop"  # expert back-end for ExpertConfig(backend="auto")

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
    eval_duration: ClassVar[float] = 5.0
    """Closed-loop evaluation length [s] when ``seqampc evaluate`` gets no ``--duration``."""
    target_tolerance: ClassVar[float] = 0.1
    """Evaluations count the target as reached when :meth:`target_error` at the end of a rollout is at most
    this (units of :meth:`target_error`, e.g. [m] for a position error)."""

    # --- the anchor implementation's evaluation protocol (``seqampc evaluate --protocol anchor``) -----------
    anchor_check_kinds: ClassVar[tuple[str, ...]] = CONSTRAINT_KINDS
    """The :attr:`constraint_kinds` whose rows the anchor implementation's safety check tests (README
    "Evaluation protocols"); default all of them."""
    anchor_first_candidate: ClassVar[str] = "unshifted"
    """The anchor implementation's first candidate of a wrapped rollout: ``"unshifted"`` (the dataset's expert
    solution at ``x_0``, compared with the proposal at ``t = 0``) or ``"proposal"`` (the network's own proposal)."""
    anchor_preset: ClassVar[str] = ""
    """The system preset (:data:`seqampc.systems.PRESETS`) of the anchor implementation's test scenarios ("":
    the system's own config)."""
    anchor_batch_size: ClassVar[int] = 1000
    """Minibatch of the anchor implementation's Seq-AMPC training for this system (the paper's code: 1,000 for
    the vehicles; ``seqampc.training.paper_recipe``)."""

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
        so adding such a field changes no existing config."""
        d = {"system": self.name, "model_version": self.version}
        for f in dataclasses.fields(self):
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


class ComponentModel:
    """The component functions of a :class:`System` with one math namespace ``ops``: lists of scalar components
    in (``x`` ``nx`` entries, ``u`` ``nu``, ``p`` ``n_p``; CasADi symbols, arrays or tensors), lists out. This is
    the form every evaluator (:attr:`System.casadi`, :attr:`System.numpy`, the PyTorch functions) is built from;
    a caller with its own namespace (e.g. a NaN-propagating CasADi one) evaluates the same model through it."""

    def __init__(self, system: System, ops: Ops) -> None:
        self.system, self.ops = system, ops

    def step(self, x: Sequence, u: Sequence, p: Sequence) -> list:
        """One sampling period, input held: ``nx`` components."""
        return self.system._step(x, u, p, self.ops)

    def rhs(self, x: Sequence, u: Sequence, p: Sequence) -> list:
        """``dx/dt``: ``nx`` components."""
        return self.system._rhs(x, u, p, self.ops)

    def constraints(self, x: Sequence, u: Sequence, p: Sequence) -> list:
        """Untightened ``g(x, u, p)``: ``n_g`` components (``<= 0`` satisfied)."""
        return self.system._constraints(x, u, p, self.ops)

    def stage_cost(self, x: Sequence, u: Sequence, p: Sequence) -> Any:
        """Stage cost ``l(x, u, p)``: one scalar."""
        return self.system._stage_cost(x, u, p, self.ops)

    def reference(self, p: Sequence) -> tuple[list, list]:
        """Set point ``(x_ref, u_ref)``: ``nx`` and ``nu`` components."""
        return self.system._reference(p, self.ops)

    def terminal_equalities(self, x: Sequence, p: Sequence) -> list:
        """``h(x)`` of the safe-stop terminal set (empty list for an ellipsoid)."""
        return self.system._terminal_equalities(x, p, self.ops)

    def hold_input(self, x: Sequence, p: Sequence) -> list:
        """Terminal controller of a safe-stop system: ``nu`` components."""
        return self.system._hold_input(x, p, self.ops)


class NumpyModel:
    """NumPy evaluators of a :class:`System` **without input validation** (``system.numpy``).

    Same functions and shapes as the checked ``system.step``, ``constraints``, ... (batched over the broadcast
    leading dims: ``x [..., nx]``, ``u [..., nu]``, ``p [..., n_p]``, ``p=None`` for ``n_p == 0``), and the same
    values bit for bit on valid input, but nothing is checked or converted: NaN and inf propagate (NaN in -> NaN
    out) instead of raising, and a wrong shape fails wherever NumPy notices it. For the admissibility checks,
    plant simulation and evaluation of proposals that may be non-finite. Floating-point warnings are the caller's
    (the checks wrap calls in ``np.errstate(all="ignore")``).
    """

    def __init__(self, system: System) -> None:
        self.system = system

    # shared by the checked evaluators (which validate first) and the unchecked methods below
    @staticmethod
    def _split(a: np.ndarray) -> list:
        return [a[..., i] for i in range(a.shape[-1])]

    @staticmethod
    def _stack(comps: list, batch: tuple) -> np.ndarray:
        if not comps:
            return np.zeros(batch + (0,))
        return np.stack([np.broadcast_to(np.asarray(c, dtype=float), batch) for c in comps], axis=-1)

    def _stacked(self, fn, batch: tuple, *arrays) -> np.ndarray:
        return self._stack(fn(*[self._split(a) for a in arrays], NUMPY), batch)

    def _scalar(self, fn, batch: tuple, *arrays) -> np.ndarray:
        c = fn(*[self._split(a) for a in arrays], NUMPY)
        return np.broadcast_to(np.asarray(c, dtype=float), batch).copy()

    def _args(self, x, u, p) -> tuple:
        """Arrays as given (no dtype conversion), ``p`` empty when None, and the broadcast batch shape."""
        arrays = [np.asarray(x)] + ([] if u is None else [np.asarray(u)])
        pa = np.zeros(arrays[0].shape[:-1] + (0,)) if p is None else np.asarray(p)
        return arrays + [pa], np.broadcast_shapes(*(a.shape[:-1] for a in arrays + [pa]))

    def step(self, x, u, p=None) -> np.ndarray:
        """One sampling period of the nominal model ``[..., nx]``."""
        arrays, batch = self._args(x, u, p)
        return self._stacked(self.system._step, batch, *arrays)

    def rhs(self, x, u, p=None) -> np.ndarray:
        """Continuous-time right-hand side ``dx/dt`` ``[..., nx]``."""
        arrays, batch = self._args(x, u, p)
        return self._stacked(self.system._rhs, batch, *arrays)

    def constraints(self, x, u, p=None) -> np.ndarray:
        """Untightened constraint values ``g(x, u, p) [..., n_g]`` (NaN where an input is NaN)."""
        arrays, batch = self._args(x, u, p)
        return self._stacked(self.system._constraints, batch, *arrays)

    def stage_cost(self, x, u, p=None) -> np.ndarray:
        """Stage cost ``l(x, u, p) [...]``."""
        arrays, batch = self._args(x, u, p)
        return self._scalar(self.system._stage_cost, batch, *arrays)

    def reference(self, p=None) -> tuple[np.ndarray, np.ndarray]:
        """Set point ``(x_ref [..., nx], u_ref [..., nu])`` for scenario ``p [..., n_p]``."""
        pa = np.zeros((0,)) if p is None else np.asarray(p)
        xr, ur = self.system._reference(self._split(pa), NUMPY)
        return self._stack(xr, pa.shape[:-1]), self._stack(ur, pa.shape[:-1])

    def terminal_equalities(self, x, p=None) -> np.ndarray:
        """``h(x) [..., n_h]`` of the safe-stop terminal set (``[..., 0]`` for an ellipsoid)."""
        arrays, batch = self._args(x, None, p)
        return self._stacked(self.system._terminal_equalities, batch, *arrays)

    def hold_input(self, x, p=None) -> np.ndarray:
        """Terminal controller ``K_f(x)`` of a safe-stop system ``[..., nu]``."""
        arrays, batch = self._args(x, None, p)
        return self._stacked(self.system._hold_input, batch, *arrays)

    def rollout(self, x0, U, p=None) -> np.ndarray:
        """Open-loop simulation ``x0 [..., nx]``, ``U [..., T, nu]`` -> ``X [..., T+1, nx]`` (``p`` broadcast to
        the batch of ``x0``)."""
        U = np.asarray(U)
        xs = [np.asarray(x0)]
        for k in range(U.shape[-2]):
            xs.append(self.step(xs[-1], U[..., k, :], p))
        return np.stack(xs, axis=-2)


class CasadiModel:
    """CasADi functions of a :class:`System`: ``step(x,u,p)``, ``rhs``, ``g``, ``cost``, ``ref``, ``h``, ``hold``.

    Every function takes column vectors ``x (nx)``, ``u (nu)``, ``p (n_p)`` (``p`` is empty for ``n_p == 0``).
    """

    def __init__(self, system: System) -> None:
        s = system
        x = ca.SX.sym("x", s.nx)
        u = ca.SX.sym("u", s.nu)
        p = ca.SX.sym("p", s.n_p)
        xs, us, ps = ca.vertsplit(x), ca.vertsplit(u), ca.vertsplit(p) if s.n_p else []
        vc = lambda comps: ca.vertcat(*[ca.SX(c) if not isinstance(c, ca.SX) else c for c in comps])
        self.x, self.u, self.p = x, u, p
        self.step = ca.Function("step", [x, u, p], [vc(s._step(xs, us, ps, CASADI))], ["x", "u", "p"], ["x_next"])
        self.rhs = ca.Function("rhs", [x, u, p], [vc(s._rhs(xs, us, ps, CASADI))], ["x", "u", "p"], ["xdot"])
        self.g = ca.Function("g", [x, u, p], [vc(s._constraints(xs, us, ps, CASADI))], ["x", "u", "p"], ["g"])
        self.cost = ca.Function("cost", [x, u, p], [s._stage_cost(xs, us, ps, CASADI)], ["x", "u", "p"], ["l"])
        xr, ur = s._reference(ps, CASADI)
        self.ref = ca.Function("ref", [p], [vc(xr), vc(ur)], ["p"], ["x_ref", "u_ref"])
        h = s._terminal_equalities(xs, ps, CASADI)
        self.h = ca.Function("h", [x, p], [vc(h) if h else ca.SX(0, 1)], ["x", "p"], ["h"])
        if s.terminal == "stop":
            self.hold = ca.Function("hold", [x, p], [vc(s._hold_input(xs, ps, CASADI))], ["x", "p"], ["u"])
        else:
            self.hold = None
        self.A = ca.Function("A", [x, u, p], [ca.jacobian(self.step(x, u, p), x)], ["x", "u", "p"], ["A"])
        self.B = ca.Function("B", [x, u, p], [ca.jacobian(self.step(x, u, p), u)], ["x", "u", "p"], ["B"])
        self.dg = ca.Function(
            "dg", [x, u, p], [ca.jacobian(self.g(x, u, p), x), ca.jacobian(self.g(x, u, p), u)], ["x", "u", "p"],
            ["dg_dx", "dg_du"],
        )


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
