"""The cost gates of Algorithm 1, written once: :class:`Gate` objects and their registry.

A *cost gate* is the safety wrapper's **Cost** check: given the proposal's cost ``J(x, V^)``, the candidate's
cost ``J(x, V~)`` and the gate's *memory* of the earlier steps, it decides whether the (admissible) proposal is
applied instead of the candidate (``accept``), and after the step it turns the applied cost ``J_t`` and stage cost
``l_t`` into the memory of the next step (``update``). Built in:

* :class:`Strict` (``"strict"``, the paper's rule): ``J(x, V^) < J(x, V~)``; no memory;
* :class:`Leq` (``"leq"``, the anchor implementation's): ``J(x, V^) <= J(x, V~)``; no memory;
* :class:`Decrease` (``"decrease"``, fraction ``gamma in (0, 1]``): ``J(x_t, V^) <= b`` with the memory
  ``b = J_{t-1} - gamma l_{t-1}``; without a last step (``b`` NaN, the initial memory) it is ``leq``.

**One definition, two back-ends.** ``accept`` and ``update`` are written over an *ops* namespace (the way
:class:`~seqampc.design.tube.TubeProblem` writes the OCP over an algebra): the arithmetic and comparison
operators of the arguments themselves, plus :data:`NUMPY_OPS` / :data:`SX_OPS`' ``where``, ``isnan``,
``logical_and``, ``logical_or``, ``logical_not``. :class:`seqampc.safety.SafetyFilter` evaluates them on batched
NumPy arrays ``[...]``, the compiled filter (:func:`seqampc.deploy.build_safe_step`) on CasADi SX scalars inside
its graph; neither has a branch per gate.

**The registry.** :func:`register_gate` adds a gate class after checking that both back-ends evaluate it and agree
exactly (the same decisions, the same memory bits) on a probe set with ties, ``+-inf`` and NaN costs and memory:
a gate written with a primitive one back-end lacks (``np.where`` instead of ``ops.where``, Python ``and``) or with
one that SX simplifies differently (``a != a`` for NaN) is refused in one line, so it cannot silently behave as
another gate. :data:`GATES` is the live sequence of registered names; :func:`make_gate` is the boundary that turns
``(gate, gamma)`` (the names and fields of :class:`seqampc.evaluation.EvalConfig`) into a gate object, with a
one-line :class:`~seqampc.errors.SeqampcError` for an unknown name or a bad ``gamma``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import ClassVar

import casadi as ca
import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["GATES", "NUMPY_OPS", "SX_OPS", "Decrease", "Gate", "Leq", "Strict", "check_gate", "gate_names",
           "make_gate", "register_gate"]

_DBL_MAX = float(np.finfo(float).max)


# --------------------------------------------------------------------------------------------------------------
# the two back-ends' primitives
# --------------------------------------------------------------------------------------------------------------
class _NumpyOps:
    """Batched NumPy arrays ``[...]`` (comparisons of NaN are false, as IEEE says)."""

    where = staticmethod(np.where)
    isnan = staticmethod(np.isnan)
    logical_and = staticmethod(np.logical_and)
    logical_or = staticmethod(np.logical_or)
    logical_not = staticmethod(np.logical_not)


class _SXOps:
    """CasADi SX scalars. ``isnan`` is written so that SX cannot simplify it away (``a != a`` would become 0)."""

    @staticmethod
    def where(c, a, b):
        return ca.if_else(c, a, b)  # c ? a : 0 + !c ? b : 0, so a NaN or inf in the branch not taken stays out

    @staticmethod
    def isnan(a):
        return ca.logic_not(ca.logic_or(a <= _DBL_MAX, a > _DBL_MAX))

    logical_and = staticmethod(ca.logic_and)
    logical_or = staticmethod(ca.logic_or)
    logical_not = staticmethod(ca.logic_not)


NUMPY_OPS = _NumpyOps()
"""The gates' primitives on NumPy arrays (:class:`seqampc.safety.SafetyFilter`)."""
SX_OPS = _SXOps()
"""The gates' primitives on CasADi SX (:func:`seqampc.deploy.build_safe_step`)."""


# --------------------------------------------------------------------------------------------------------------
# gates
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Gate:
    """A cost gate (module docstring). Subclasses are frozen dataclasses whose fields are the gate's parameters;
    they set :attr:`name` and :attr:`memory_size` and write :meth:`accept` (and :meth:`update` if they have
    memory) over ``ops`` only, then :func:`register_gate` them.

    Arguments of :meth:`accept` / :meth:`update` are of one back-end: NumPy arrays of one shape ``[...]`` or SX
    scalars; ``memory`` is a tuple of :attr:`memory_size` of them.
    """

    name: ClassVar[str] = ""
    """The gate's name (``gate=`` of the filters, ``--gate`` of ``seqampc evaluate``)."""
    memory_size: ClassVar[int] = 0
    """Number of memory values per system carried from one step to the next."""

    @classmethod
    def from_options(cls, gamma: float) -> Gate:
        """The gate for the boundary's options (``gamma`` validated by :func:`check_gate`; gates without a
        fraction ignore it)."""
        return cls()

    def identity(self) -> dict:
        """``{"gate": name, <parameter>: value, ...}``: what the gate is, as it is named in configs."""
        return {"gate": self.name} | {f.name: getattr(self, f.name) for f in fields(self)}

    def initial_memory(self) -> tuple[float, ...]:
        """The memory before the first step of an episode (NaN: no last step)."""
        return (float("nan"),) * self.memory_size

    def accept(self, ops, proposal_cost, candidate_cost, memory: tuple):
        """The Cost check: does the proposal's cost pass (a boolean of the back-end, ``[...]``)?"""
        raise NotImplementedError

    def update(self, ops, memory: tuple, cost, stage_cost) -> tuple:
        """The memory after a step that applied a sequence of cost ``cost`` (``J_t``) whose first input has
        stage cost ``stage_cost`` (``l_t``); a tuple of :attr:`memory_size` values ``[...]``."""
        return ()


@dataclass(frozen=True)
class Strict(Gate):
    """``J(x, V^) < J(x, V~)``: the paper's rule (the default)."""

    name: ClassVar[str] = "strict"

    def accept(self, ops, proposal_cost, candidate_cost, memory):
        return proposal_cost < candidate_cost


@dataclass(frozen=True)
class Leq(Gate):
    """``J(x, V^) <= J(x, V~)``: the anchor implementation's rule (ties go to the proposal)."""

    name: ClassVar[str] = "leq"

    def accept(self, ops, proposal_cost, candidate_cost, memory):
        return proposal_cost <= candidate_cost


@dataclass(frozen=True)
class Decrease(Gate):
    """``J(x_t, V^) <= J_{t-1} - gamma l_{t-1}``; memory ``(bound,)``, NaN without a last step (then ``leq``).

    An applied proposal thus lowers the applied cost by at least ``gamma l_{t-1}`` by construction (module
    docstring of :mod:`seqampc.safety.wrapper` for when the candidate meets the bound too).
    """

    gamma: float = 1.0
    """Fraction of the last stage cost the applied cost must drop by, in ``(0, 1]``."""
    name: ClassVar[str] = "decrease"
    memory_size: ClassVar[int] = 1

    @classmethod
    def from_options(cls, gamma: float) -> Gate:
        return cls(float(gamma))

    def accept(self, ops, proposal_cost, candidate_cost, memory):
        (bound,) = memory
        return proposal_cost <= ops.where(ops.isnan(bound), candidate_cost, bound)

    def update(self, ops, memory, cost, stage_cost):
        return (cost - self.gamma * stage_cost,)


# --------------------------------------------------------------------------------------------------------------
# the registry
# --------------------------------------------------------------------------------------------------------------
_REGISTRY: dict[str, type[Gate]] = {}

_PROBE_VALUES = (-np.inf, -1.0, 0.0, 0.5, 1.0, 1.0 + 2.0 ** -52, 2.0, 1e300, np.inf, np.nan)
"""Costs, memory values and stage costs the registration check combines (ties, neighbours, +-inf, NaN)."""
_PROBE_GAMMAS = (1.0, 0.5, 0.1)


def _probe(memory_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(proposal_cost, candidate_cost, memory [m, n], cost, stage_cost)``: every combination of two probe values
    for the costs, each with the memory equal to either and to a third value, plus random combinations."""
    v = np.array(_PROBE_VALUES)
    a, b = (g.ravel() for g in np.meshgrid(v, v, indexing="ij"))
    rng = np.random.default_rng(0)
    n_rand = 2000
    cp = np.concatenate([a, a, a, rng.choice(v, n_rand)])
    cc = np.concatenate([b, b, b, rng.choice(v, n_rand)])
    third = rng.choice(v, a.size)
    mem = np.stack([np.concatenate([a, b, third, rng.choice(v, n_rand)]) for _ in range(memory_size)]) \
        if memory_size else np.zeros((0, cp.size))
    return cp, cc, mem, rng.choice(v, cp.size), rng.choice(v, cp.size)


def _conformance(gate: Gate) -> None:
    """Evaluate ``gate`` in both back-ends on the probe set; one-line :class:`SeqampcError` unless both run and
    agree exactly (decisions, and memory bit for bit with NaN equal to NaN)."""
    m = gate.memory_size
    cp, cc, mem, cost, l0 = _probe(m)
    n = cp.size
    what = f"gate {gate.name!r} ({type(gate).__name__})"
    hint = ("write accept/update with the arguments' operators and the ops primitives (ops.where, ops.isnan, "
            "ops.logical_and/or/not) only")
    try:
        with np.errstate(all="ignore"):
            acc_np = np.broadcast_to(np.asarray(gate.accept(NUMPY_OPS, cp, cc, tuple(mem))), (n,))
            upd_np = gate.update(NUMPY_OPS, tuple(mem), cost, l0)
            upd_np = np.stack([np.broadcast_to(np.asarray(u, dtype=float), (n,)) for u in upd_np]) \
                if len(upd_np) else np.zeros((0, n))
    except Exception as exc:  # noqa: BLE001 -- any failure of the back-end is the gate's fault
        raise SeqampcError(f"{what} cannot be evaluated on NumPy arrays ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''}); {hint}") from None
    if acc_np.dtype != bool or upd_np.shape != (m, n):
        raise SeqampcError(f"{what}: on NumPy, accept must give booleans and update {m} memory value(s); got "
                           f"{acc_np.dtype} and {upd_np.shape[0]}; {hint}")
    try:
        s = [ca.SX.sym(k) for k in ("proposal_cost", "candidate_cost", "cost", "stage_cost")]
        ms = [ca.SX.sym(f"memory_{i}") for i in range(m)]
        acc_sx = gate.accept(SX_OPS, s[0], s[1], tuple(ms))
        upd_sx = gate.update(SX_OPS, tuple(ms), s[2], s[3])
        if len(upd_sx) != m:
            raise SeqampcError(f"update gave {len(upd_sx)} memory value(s), not {m}")
        outs = [ca.SX(acc_sx)] + [ca.SX(u) for u in upd_sx]
        if any(o.shape != (1, 1) for o in outs):
            raise SeqampcError("accept/update must give one scalar each per system")
        fn = ca.Function("gate_probe", s + ms, outs).map(n)
        res = fn(cp[None], cc[None], cost[None], l0[None], *[mem[i][None] for i in range(m)])
        res = [res] if m == 0 and not isinstance(res, (list, tuple)) else list(res)
        acc_s = np.asarray(res[0]).ravel() != 0
        upd_s = np.stack([np.asarray(r).ravel() for r in res[1:]]) if m else np.zeros((0, n))
    except Exception as exc:  # noqa: BLE001
        raise SeqampcError(f"{what} cannot be evaluated on CasADi SX, the compiled filter's back-end "
                           f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); {hint}") from None
    bad = np.flatnonzero(acc_s != acc_np)
    if bad.size:
        i = bad[0]
        raise SeqampcError(f"{what}: NumPy and CasADi SX disagree on accept at proposal cost {float(cp[i])!r}, "
                           f"candidate cost {float(cc[i])!r}, memory {tuple(mem[:, i].tolist())} (NumPy "
                           f"{bool(acc_np[i])}, SX {bool(acc_s[i])}); {hint}")
    same = (upd_s == upd_np) | (np.isnan(upd_s) & np.isnan(upd_np))
    if not same.all():
        i = int(np.flatnonzero(~same.all(axis=0))[0])
        raise SeqampcError(f"{what}: NumPy and CasADi SX disagree on update at memory {tuple(mem[:, i].tolist())}, "
                           f"cost {float(cost[i])!r}, stage cost {float(l0[i])!r} (NumPy {upd_np[:, i].tolist()}, SX "
                           f"{upd_s[:, i].tolist()}); {hint}")


def register_gate(cls: type[Gate]) -> type[Gate]:
    """Add the gate class ``cls`` to the registry (usable as a class decorator; returns ``cls``).

    One-line :class:`SeqampcError` if ``cls`` is not a :class:`Gate` subclass with a new lower-case name, or if
    its ``accept`` / ``update`` do not evaluate, or do not agree exactly, in both back-ends (NumPy and CasADi SX)
    on the probe set, for ``gamma`` in ``(1, 0.5, 0.1)``; the registry is then unchanged.
    """
    if not (isinstance(cls, type) and issubclass(cls, Gate)) or cls is Gate:
        raise SeqampcError(f"register_gate takes a subclass of seqampc.safety.gates.Gate; got {cls!r}")
    name = cls.name
    if not isinstance(name, str) or not name.isidentifier() or name != name.lower() or name == "auto":
        raise SeqampcError(f"a gate's name must be a lower-case identifier other than 'auto' (the protocol's "
                           f"gate in EvalConfig); {cls.__name__} has {name!r}")
    if name in _REGISTRY:
        raise SeqampcError(f"a gate named {name!r} is registered already ({_REGISTRY[name].__name__}); give "
                           f"{cls.__name__} another name")
    if not isinstance(cls.memory_size, int) or cls.memory_size < 0:
        raise SeqampcError(f"{cls.__name__}.memory_size must be a non-negative int; got {cls.memory_size!r}")
    for gamma in _PROBE_GAMMAS:
        _conformance(cls.from_options(gamma))
    _REGISTRY[name] = cls
    return cls


class _GateNames(Sequence):
    """The registered gates' names in registration order (a live, read-only view of the registry)."""

    def __getitem__(self, i):
        return tuple(_REGISTRY)[i]

    def __len__(self) -> int:
        return len(_REGISTRY)

    def __contains__(self, name) -> bool:
        return isinstance(name, str) and name in _REGISTRY

    def __repr__(self) -> str:
        return repr(tuple(_REGISTRY))


GATES: Sequence[str] = _GateNames()
"""The registered cost gates' names, ``("strict", "leq", "decrease")`` plus any :func:`register_gate` added."""


def gate_names() -> tuple[str, ...]:
    """The registered gates' names, in registration order."""
    return tuple(_REGISTRY)


def check_gate(gate, gamma) -> None:
    """One-line :class:`SeqampcError` unless ``gate`` is a registered gate's name and ``gamma`` is in ``(0, 1]``."""
    if not isinstance(gate, str) or gate not in _REGISTRY:
        raise SeqampcError(f"gate must be one of {', '.join(_REGISTRY)} (the safety wrapper's cost gate); got "
                           f"{gate!r}")
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.floating, np.integer)) \
            or not 0.0 < float(gamma) <= 1.0:
        raise SeqampcError(f"gamma must be a number in (0, 1] (the decrease gate's fraction of the stage cost); "
                           f"got {gamma!r}")


def make_gate(gate: str = "strict", gamma: float = 1.0) -> Gate:
    """The gate object for the boundary's ``(gate, gamma)`` (validated by :func:`check_gate`)."""
    check_gate(gate, gamma)
    return _REGISTRY[gate].from_options(float(gamma))


for _cls in (Strict, Leq, Decrease):
    register_gate(_cls)
del _cls
