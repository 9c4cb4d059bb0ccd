"""The safety step of Algorithm 1 for ONE state as a single CasADi SX function, optionally compiled to C.

:func:`build_safe_step` writes :meth:`seqampc.safety.SafetyFilter.select` (for one state) as one SX expression
graph::

    safe_step(x [nx], p [n_p], V_candidate [N, nu], V_proposal [N, nu], memory [m] (, u_prev [nu]))
        -> (u [nu], V_next [N, nu], accepted, state_ok, terminal_ok, cheaper, candidate_ok,
            X [N+1, nx], proposal_cost, candidate_cost, cost, stage_cost, memory_next [m])

``cheaper`` is the cost gate's verdict and ``memory`` / ``memory_next`` its memory before and after the step
(``gate=``, ``gamma=``: a :class:`seqampc.safety.gates.Gate` of the registry, evaluated by the same ``accept`` /
``update`` as in :class:`seqampc.safety.SafetyFilter`, on SX; ``m = Gate.memory_size``: 0 for ``strict`` /
``leq``, 1 for ``decrease``, whose memory is the bound ``J_{t-1} - gamma l_{t-1}``, NaN at the first step).
``cost`` / ``stage_cost`` are the applied cost and ``l(x, u)``. :class:`CompiledFilter` keeps the candidate and
the memory between steps (``reset`` / ``step``), like the NumPy filter. ``u_prev`` is an input only when the
problem has input-rate rows (:attr:`TubeProblem.has_rate`): the previously applied input, NaN for none (no rate
row at stage 0); :class:`CompiledFilter` fills the optional input by name and its ``step`` remembers the input
it applied.

``state_ok`` / ``terminal_ok`` are the proposal's checks (the ``FilterStep`` fields ``state_fail`` /
``terminal_fail`` are their negations, ``cost_fail = not cheaper``); the flags are 0/1 doubles. With ``project``
(default, as in ``SafetyFilter``) the applied inputs are clipped to the tightened input box before the check, so
a finite overshoot becomes its bound; a proposal with any NaN or inf entry is inadmissible.

The rollout, tightening, terminal check, shift and cost are the formulas of
:class:`seqampc.design.tube.TubeProblem` (``problem=``), evaluated on a NaN-faithful SX algebra (component lists).

**Exactly the same decisions as the NumPy check** (:func:`seqampc.expert.check_decisions`), NaN and inf included.
Plain CasADi differs from NumPy in three places that matter for non-finite inputs, and the graph is built so that
none of them changes a decision:

* C's ``fmax``/``fmin`` *ignore* NaN (``fmax(NaN, 1) = 1``), NumPy's ``maximum``/``minimum`` propagate it. The
  model is therefore evaluated with a NaN-propagating CasADi namespace (:data:`NAN_FAITHFUL`) on the system's own
  model definition (``system.components(NAN_FAITHFUL)``: the component functions that ``system.casadi`` is
  built from), so a NaN reaches the checks exactly where it reaches NumPy's.
* SX drops products with a structural zero (``0 * x -> 0``), NumPy's ``0 * inf`` is NaN: products with ``K_delta``
  poison the entries NumPy would make NaN, and the cost is finite only if every predicted state and input is
  (that is when NumPy's full quadratic forms are finite).
* Comparisons never use ``fmax``: a check is ``g <= tol`` per entry (false for NaN, like NumPy's NaN -> inf), and
  "finite" is ``|a| <= DBL_MAX`` (SX simplifies ``a == a`` to 1 and ``a - a`` to 0, so those cannot be used).

One stage of the rollout and check, the terminal check and the terminal controller are SX functions embedded as
call nodes (``never_inline``): the generated C holds each piece once instead of ``2 N`` times (the dynamic
vehicle's flat graph would be ~260k instructions; gcc compiles this one in ~10 s).

:func:`compile_filter` generates C code for the function, compiles it with ``gcc``/``cc`` (``-O2``, no fast-math:
IEEE NaN/inf semantics are needed) into a shared library cached under ``$SEQAMPC_CACHE/deploy`` (or
``~/.cache/seqampc/deploy``; keyed by system hash, design artefact hash and the hash of the generated source;
:mod:`seqampc.utils.identity`), and loads it
with ``casadi.external``. :class:`CompiledFilter` calls the library through ``ctypes`` with preallocated
buffers (a few microseconds of overhead) and falls back to the SX virtual machine without a compiler.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

import casadi as ca
import numpy as np

from seqampc.deploy.sx import NAN_FAITHFUL, _CALL, _SXAlgebra, _all, _finite, _model_calls, _syms  # noqa: F401 -- the filter's SX pieces
from seqampc.design.robust import RobustDesign
from seqampc.errors import SeqampcError
from seqampc.design.tube import TubeProblem
from seqampc.expert.feasibility import CONSTRAINT_TOL
from seqampc.safety.gates import SX_OPS, make_gate
from seqampc.safety.repair import RepairConfig, build_repair
from seqampc.safety.wrapper import FilterStep
from seqampc.systems.base import System
from seqampc.utils.ccompile import IEEE_FLAGS, find_compiler, load_library
from seqampc.utils.identity import cache_root, design_artefact_hash, require_same

__all__ = [
    "INPUTS",
    "NAN_FAITHFUL",
    "OUTPUTS",
    "CompiledFilter",
    "build_safe_step",
    "compile_filter",
    "deploy_cache_dir",
    "find_compiler",
]

INPUTS = ("x", "p", "V_candidate", "V_proposal", "memory")
"""Input names of ``safe_step``, in order; a problem with input-rate rows appends ``"u_prev"``."""
OUTPUTS = ("u", "V_next", "accepted", "state_ok", "terminal_ok", "cheaper", "candidate_ok", "X", "proposal_cost",
           "candidate_cost", "cost", "stage_cost", "memory_next")
"""Output names of ``safe_step``, in order."""

_CFLAGS = IEEE_FLAGS
_FORMAT = 2  # bump when the meaning of the generated function changes (it also enters the cache key)


def _terminal_function(tp: TubeProblem, tol: float) -> ca.Function:
    """``terminal(x_N, p) -> (ok, V_f, finite)``: every terminal row group of the problem within ``tol`` times its
    ``tol_scale`` (false if ``x_N`` is not finite), the terminal cost ``||x_N - x_ref||_P^2`` at the raw ``x_N``,
    and whether ``x_N`` is finite."""
    x, p, xs, ps = _syms(tp.system)
    la = _SXAlgebra(tp.system)
    xN_safe, finite_N = la.finite_or_zero(xs)
    flags = []
    for grp, expr, _ in tp.terminal_rows(la, xN_safe, ps):
        viol = tp.violation(la, grp, expr)
        bound = tol * grp.tol_scale
        flags += [viol <= bound] if grp.kind == "ellipsoid" else [viol[j] <= bound for j in grp.rows]
    vf = tp.terminal_value(la, xs, ps)
    return ca.Function("terminal", [x, p], [ca.logic_and(_all(flags), finite_N), vf, finite_N], ["x", "p"],
                       ["ok", "V_f", "finite"], _CALL)


def _shift_function(tp: TubeProblem) -> ca.Function:
    """``shift(V [N, nu], x_N, p) -> V_next [N, nu]``: :meth:`TubeProblem.shift` (``[v_1..v_{N-1}, K_f(x_N) -
    K_delta x_N]``, as in :meth:`SafetyFilter.shift`; the appended decision NaN if ``x_N`` is not finite)."""
    x, p, xs, ps = _syms(tp.system)
    V = ca.SX.sym("V", tp.N, tp.system.nu)
    vs = tp.shift(_SXAlgebra(tp.system), [ca.vertsplit(V[k, :].T) for k in range(tp.N)], xs, ps)
    return ca.Function("shift", [V, x, p], [ca.vertcat(*[ca.horzcat(*v) for v in vs])], ["V", "x", "p"],
                       ["V_next"], _CALL)


def _check(tp: TubeProblem, fns, bounds, x0: ca.SX, p: ca.SX, V: ca.SX, tol: float, project: bool, u_prev=None):
    """Rollout (:meth:`TubeProblem.rollout`) and check of one decision sequence: every hard stage row group's
    rows ``<= tol``, the terminal groups (``fns``: the model calls and the terminal function) ->
    ``(X, U, V_applied, state_ok, terminal_ok, cost, l_0)`` (cost inf if not finite, soft rows' penalties
    included; ``l_0`` the first stage cost). ``u_prev``: the rate rows' previous input (component list)."""
    calls, terminal = fns
    la = _SXAlgebra(tp.system, calls)
    ps = ca.vertsplit(p) if tp.system.n_p else []
    xs, us = tp.rollout(la, ca.vertsplit(x0), [ca.vertsplit(V[k, :].T) for k in range(tp.N)], ps,
                        bounds if project else None)
    if tp.has_rate:  # a non-finite previous input is none: the row of stage 0 is u_0 - u_0
        prev = tp.previous_inputs(us, None if u_prev is None else
                                  [ca.if_else(_finite(a), a, b) for a, b in zip(u_prev, us[0])])
    else:
        prev = [None] * tp.N
    oks, fins, ls, pens, Va = [], [], [ca.SX(0)], [], []
    for k in range(tp.N):
        for grp, expr in tp.stage_rows(la, xs[k], us[k], ps, prev[k]):
            viol = tp.violation(la, grp, expr, k)
            if grp.soft:
                pens.append(tp.penalty(la, grp, viol))
            else:  # the rows the problem checks (default: all)
                oks.append(_all([viol[j] <= tol for j in grp.rows]))
        ls.append(tp.stage_cost(la, xs[k], us[k], ps))
        fins.append(_all([_finite(a) for a in xs[k] + us[k]]))
        Va.append(ca.horzcat(*(tp.decision(la, xs[k], us[k]) if project else ca.vertsplit(V[k, :].T))))
    X = [ca.vertcat(*xk) for xk in xs]
    term_ok, vf, fin_N = terminal(X[-1], p)
    total = tp.cost(ls, vf, pens)
    # NaN/inf anywhere in the rollout -> inf (that is when NumPy's full quadratic forms are not finite)
    cost_finite = _all([_finite(total), fin_N] + fins)
    cost = ca.if_else(cost_finite, total, ca.inf)
    state_ok = ca.logic_and(_all(oks), cost_finite)
    return X, [ca.vertcat(*u) for u in us], ca.vertcat(*Va), state_ok, term_ok, cost, ls[1]


def build_safe_step(system: System, design: RobustDesign, tol: float = CONSTRAINT_TOL, project: bool = True,
                    name: str = "safe_step", *, problem: TubeProblem | None = None, gate: str = "strict",
                    gamma: float = 1.0, repair: RepairConfig | None = None) -> ca.Function:
    """The single-state safety step as one SX :class:`casadi.Function` (see the module docstring).

    ``tol`` and ``project`` as in :class:`seqampc.safety.SafetyFilter`: with ``project`` both sequences' applied
    inputs are clipped to the tightened input box of each stage (:func:`seqampc.expert.feasibility.input_bounds`)
    before the check, and the chosen sequence is shifted in its applied decisions ``U - K_delta X``. ``problem``:
    the robust OCP (:class:`seqampc.design.tube.TubeProblem`; default the design's own) whose formulas the graph
    evaluates on the NaN-faithful SX algebra. ``gate``, ``gamma``: the cost gate (module docstring), a name of
    :data:`seqampc.safety.gates.GATES` (one-line error otherwise).

    The model pieces (one stage of the rollout and check, the terminal check, the terminal controller) are SX
    functions embedded as call nodes, so the generated C holds each once instead of ``2 N`` times.

    ``repair`` (:class:`seqampc.safety.repair.RepairConfig`, active): the step first repairs the proposal
    (:func:`seqampc.safety.repair.build_repair`) and checks the repaired one, as :class:`SafetyFilter` does: one
    function does policy output -> repair -> check -> select (an MX graph around the SX step).
    """
    if repair is not None and repair.active:
        core = build_safe_step(system, design, tol, project, f"{name}_check", problem=problem, gate=gate,
                               gamma=gamma)
        tp = problem if problem is not None else TubeProblem.default(system, design)
        fix = build_repair(tp, repair, tol, f"{name}_repair")
        ins = [ca.MX.sym(core.name_in(i), core.sparsity_in(i)) for i in range(core.n_in())]
        args = dict(zip(core.name_in(), ins))
        rep_args = [args["x"], args["p"], args["V_proposal"]] + ([args["u_prev"]] if "u_prev" in args else [])
        args["V_proposal"] = fix(*rep_args)[0]
        outs = core(*[args[n] for n in core.name_in()])
        return ca.Function(name, ins, outs if isinstance(outs, (list, tuple)) else [outs], core.name_in(),
                           core.name_out())
    _check_match(system, design)
    gate = make_gate(gate, gamma)  # one-line error for an unknown gate or a bad gamma
    s = system
    N, nu, nx = s.N, s.nu, s.nx
    x = ca.SX.sym("x", nx)
    p = ca.SX.sym("p", s.n_p)
    Vc = ca.SX.sym("V_candidate", N, nu)
    Vp = ca.SX.sym("V_proposal", N, nu)
    tp = problem if problem is not None else TubeProblem.default(system, design)
    if tp.system is not system or tp.design is not design:
        raise SeqampcError("build_safe_step: the TubeProblem belongs to another system or design")
    fns = (_model_calls(s), _terminal_function(tp, tol))
    bounds = tp.input_bounds()
    shift = _shift_function(tp)
    # the rate rows' previous input (an input only with rate rows; NaN: none, no rate row at stage 0)
    u_prev = ca.SX.sym("u_prev", nu) if tp.has_rate else None
    prev = None if u_prev is None else ca.vertsplit(u_prev)
    Xc, Uc, Vc_a, state_c, term_c, cost_c, lc = _check(tp, fns, bounds, x, p, Vc, tol, project, prev)
    Xp, Up, Vp_a, state_p, term_p, cost_p, lp = _check(tp, fns, bounds, x, p, Vp, tol, project, prev)
    cand_ok = ca.logic_and(state_c, term_c)
    # a proposal with any NaN/inf entry is inadmissible as such (as in SafetyFilter; not repaired by projection)
    fin_p = _all([_finite(Vp[i, j]) for i in range(N) for j in range(nu)])
    state_p, term_p = ca.logic_and(state_p, fin_p), ca.logic_and(term_p, fin_p)
    admissible = ca.logic_and(state_p, term_p)
    # the cost gate: the registry's accept / update, the same definition the NumPy filter evaluates
    memory = ca.SX.sym("memory", gate.memory_size)
    mem = tuple(ca.vertsplit(memory)) if gate.memory_size else ()
    cheaper = gate.accept(SX_OPS, cost_p, cost_c, mem)
    accepted = ca.logic_and(admissible, ca.logic_or(cheaper, ca.logic_not(cand_ok)))
    V = ca.if_else(accepted, Vp_a, Vc_a)
    Xmat = ca.if_else(accepted, ca.horzcat(*Xp).T, ca.horzcat(*Xc).T)  # [N+1, nx]
    u = ca.if_else(accepted, Up[0], Uc[0])
    V_next = shift(V, Xmat[N, :].T, p)
    cost, l0 = ca.if_else(accepted, cost_p, cost_c), ca.if_else(accepted, lp, lc)
    memory_next = ca.vertcat(*gate.update(SX_OPS, mem, cost, l0)) if gate.memory_size else ca.SX(0, 1)
    ins, names = [x, p, Vc, Vp, memory], list(INPUTS)
    if u_prev is not None:  # an input only of a problem with rate rows
        ins, names = ins + [u_prev], names + ["u_prev"]
    outs = [u, V_next, accepted, state_p, term_p, cheaper, cand_ok, Xmat, cost_p, cost_c, cost, l0, memory_next]
    return ca.Function(name, ins, outs, names, list(OUTPUTS))


def _check_match(system: System, design: RobustDesign) -> None:
    require_same("robust design", {"system": system.name, "system_hash": system.config_hash()},
                 {"system": design.system, "system_hash": design.system_hash}, "the design",
                 "compute the design of this system config")


# --------------------------------------------------------------------------------------------------------------
# code generation and the compiled filter
# --------------------------------------------------------------------------------------------------------------
def deploy_cache_dir() -> Path:
    """``cache_root("deploy")``: ``$SEQAMPC_CACHE/deploy`` or ``~/.cache/seqampc/deploy``."""
    return cache_root("deploy")


def _compile(fn: ca.Function, directory: Path, compiler: str) -> Path:
    """Generate C for ``fn`` and compile it into ``directory`` (the cached library when it exists). A cached
    library that does not load (truncated, overwritten, built elsewhere) is rebuilt once; a second failure is one
    line naming it (:func:`seqampc.utils.ccompile.load_library`)."""

    def load(so: Path) -> Path:
        try:
            ca.external(fn.name(), str(so))
            _CtypesCall(so, fn.name(), fn)
        except AttributeError as exc:  # a library without the function's symbols
            raise OSError(str(exc)) from None
        return so

    return load_library([fn], directory, fn.name(), compiler, _CFLAGS,
                        "compile_filter(..., codegen=False) uses the SX virtual machine instead", load)


class _CtypesCall:
    """Direct call of a CasADi-generated C function: ``f(const double** arg, double** res, long long* iw,
    double* w, int mem)`` with preallocated argument/result/work buffers."""

    def __init__(self, so: Path, name: str, fn: ca.Function) -> None:
        self.lib = ctypes.CDLL(str(so))
        self.f = getattr(self.lib, name)
        self.f.restype = ctypes.c_int
        work = getattr(self.lib, f"{name}_work")
        sz = [ctypes.c_longlong() for _ in range(4)]
        work(*[ctypes.byref(v) for v in sz])
        n_arg, n_res, n_iw, n_w = (max(int(v.value), 1) for v in sz)
        # inputs / outputs as dense column-major buffers (CasADi's storage order)
        self.ins = [np.zeros(fn.sparsity_in(i).shape, order="F") for i in range(fn.n_in())]
        self.outs = [np.zeros(fn.sparsity_out(i).shape, order="F") for i in range(fn.n_out())]
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise SeqampcError("safe_step inputs must be dense")
        for i in range(fn.n_out()):
            if not fn.sparsity_out(i).is_dense():
                raise SeqampcError("safe_step outputs must be dense")
        P = ctypes.POINTER(ctypes.c_double)
        self._arg = (P * n_arg)(*[a.ctypes.data_as(P) for a in self.ins], *([None] * (n_arg - len(self.ins))))
        self._res = (P * n_res)(*[a.ctypes.data_as(P) for a in self.outs], *([None] * (n_res - len(self.outs))))
        self._iw = (ctypes.c_longlong * n_iw)()
        self._w = (ctypes.c_double * n_w)()
        self.f.argtypes = [type(self._arg), type(self._res), type(self._iw), type(self._w), ctypes.c_int]

    def __call__(self) -> None:
        if self.f(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise SeqampcError("the compiled safety step returned an error")


class CompiledFilter:
    """The single-state safety step of :func:`build_safe_step`, compiled or on the SX virtual machine, keeping its
    episode's state like :class:`seqampc.safety.SafetyFilter`: ``reset(V_init)``, then ``step(x, proposal, p)``
    once per period (the candidate and the cost gate's memory stay inside; :attr:`candidate`, :attr:`memory`,
    :attr:`last`). :meth:`select` and :meth:`raw` are the step on an explicit state (low level).

    Attributes:
        function: the :class:`casadi.Function` (``casadi.external`` of the compiled library, or the SX function).
        sx_function: the SX function it was generated from.
        compiled: True when the C library is used; ``library``: its path (or None).
        cost_gate: the cost gate (:class:`seqampc.safety.gates.Gate`); ``gate``, ``gamma``: its options.
    """

    def __init__(self, system: System, design: RobustDesign, sx_function: ca.Function, library: Path | None,
                 tol: float, project: bool, gate: str = "strict", gamma: float = 1.0) -> None:
        self.system, self.design, self.tol, self.project = system, design, tol, project
        self.cost_gate = make_gate(gate, gamma)
        self.gate, self.gamma = gate, float(gamma)
        self.N = system.N
        self.sx_function = sx_function
        self.library = library
        self.compiled = library is not None
        if library is not None:
            self.function = ca.external(sx_function.name(), str(library))
            self._fast = _CtypesCall(library, sx_function.name(), sx_function)
        else:
            self.function = sx_function
            self._fast = None
        self._p_empty = np.zeros(0)
        self._memory0 = np.array(self.cost_gate.initial_memory(), dtype=float)
        names = sx_function.name_in()
        self.has_rate = "u_prev" in names
        """Whether the step has input-rate rows (its function takes ``u_prev``)."""
        self._u_prev_slot = names.index("u_prev") if self.has_rate else None
        self._no_prev = np.full(system.nu, np.nan)
        self.u_prev: np.ndarray | None = None
        """The previously applied input ``[nu]`` the next step's rate rows see (None: none; rate rows only)."""
        self._x_shape = (system.nx,)
        self.candidate: np.ndarray | None = None
        """The safe candidate ``[N, nu]`` of the next step (None before :meth:`reset`)."""
        self.memory: np.ndarray = self._memory0.copy()
        """The cost gate's memory ``[m]`` for the next step."""
        self._last_raw: list | None = None
        self._last: FilterStep | None = None

    def _p(self, p) -> np.ndarray:
        s = self.system
        if not s.n_p:
            return self._p_empty
        if p is None:
            raise SeqampcError(f"{s.name} needs scenario parameters p of shape ({s.n_p},)")
        p = np.asarray(p, dtype=float)
        if p.shape != (s.n_p,):
            raise SeqampcError(f"p must have shape ({s.n_p},); got {p.shape}")
        return p

    # ---- the episode: reset, then step -------------------------------------------------------------------
    def reset(self, V_init, u_prev=None) -> None:
        """Start an episode from the safe candidate ``V_init [N, nu]``; the gate's memory starts empty.
        ``u_prev [nu]``: the input applied before the episode, for the rate rows' stage 0 (None: none)."""
        V_init = np.asarray(V_init, dtype=float)
        if V_init.shape != (self.N, self.system.nu):
            raise SeqampcError(f"the initial candidate must have shape ({self.N}, {self.system.nu}); got "
                               f"{V_init.shape}")
        self.candidate, self.memory = np.array(V_init), self._memory0.copy()
        self.u_prev = None if u_prev is None else self._previous(u_prev)
        self._last_raw, self._last = None, None

    def step(self, x, proposal, p=None) -> FilterStep:
        """One step of Algorithm 1 from ``x [nx]`` with the policy's ``proposal [N, nu]``; uses and advances the
        episode's candidate, gate memory and (rate rows) previous input. Returns the step (also :attr:`last`)."""
        self.apply(x, proposal, p)
        return self.last

    def apply(self, x, proposal, p=None) -> np.ndarray:
        """:meth:`step`, returning only the applied input ``u [nu]``; the :class:`~seqampc.safety.FilterStep` is
        built when :attr:`last` is read (the deployed controller's call: a few microseconds less per step)."""
        if self.candidate is None:
            raise SeqampcError("CompiledFilter.step needs a safe initial candidate: call reset(V_init) first (e.g. "
                               "safety.initial_candidate of an expert solution)")
        x, Vp = np.asarray(x, dtype=float), np.asarray(proposal, dtype=float)
        if x.shape != self._x_shape or Vp.shape != self.candidate.shape:
            self._checked(x, self.candidate, Vp)  # the one-line error
        out = [np.array(o) for o in self.raw(x, self.candidate, Vp, p, self.memory, self.u_prev)]
        self._last_raw, self._last = out, None
        self.candidate, self.memory = out[1], out[12].reshape(-1)
        u = out[0].reshape(self.system.nu)
        if self.has_rate:
            self.u_prev = u
        return u

    @property
    def last(self) -> FilterStep | None:
        """The episode's last step as a :class:`~seqampc.safety.FilterStep` (None before the first)."""
        if self._last is None and self._last_raw is not None:
            self._last = step_from_raw(self._last_raw, self.system.nu, copy=False)
        return self._last

    # ---- the step on an explicit state (low level) --------------------------------------------------------
    def raw(self, x, V_candidate, V_proposal, p=None, memory=None, u_prev=None) -> list[np.ndarray]:
        """The function's outputs (see :data:`OUTPUTS`) as arrays; fast path, no shape checks beyond NumPy's.
        ``memory``: the gate's memory ``[m]`` (None: the initial memory, no last step). ``u_prev [nu]``: the
        previously applied input of a problem with rate rows (None or NaN: none, no rate row at stage 0; ignored
        without rate rows).

        Low level (the deployed step's timing in ``benchmarks/online_step.py``; :meth:`step` calls it). With the
        compiled library the returned arrays are the internal result buffers (overwritten by the next call):
        copy what you keep.
        """
        pv = self._p(p)
        mem = self._memory0 if memory is None else memory
        if self.has_rate:
            up = self._no_prev if u_prev is None else np.asarray(u_prev, dtype=float)
        if self._fast is not None:
            ins = self._fast.ins
            ins[0][:, 0] = x
            if pv.size:
                ins[1][:, 0] = pv
            ins[2][...] = V_candidate
            ins[3][...] = V_proposal
            if self._memory0.size:
                ins[4][:, 0] = mem
            if self.has_rate:  # the optional input, by name (INPUTS + ("u_prev",))
                ins[self._u_prev_slot][:, 0] = up
            self._fast()
            return self._fast.outs
        args = [np.asarray(x, dtype=float), pv, np.asarray(V_candidate, dtype=float),
                np.asarray(V_proposal, dtype=float), np.asarray(mem, dtype=float).reshape(-1)]
        if self.has_rate:
            args.append(up.reshape(-1))
        res = self.function(*args)
        return [np.asarray(r) for r in res]

    def _checked(self, x, V_candidate, V_proposal):
        s = self.system
        x = np.asarray(x, dtype=float)
        Vc = np.asarray(V_candidate, dtype=float)
        Vp = np.asarray(V_proposal, dtype=float)
        if x.shape != (s.nx,):
            raise SeqampcError(f"x must have shape ({s.nx},); got {x.shape}")
        for name, V in (("V_candidate", Vc), ("V_proposal", Vp)):
            if V.shape != (self.N, s.nu):
                raise SeqampcError(f"{name} must have shape ({self.N}, {s.nu}); got {V.shape}")
        return x, Vc, Vp

    def _previous(self, u_prev) -> np.ndarray:
        u_prev = np.asarray(u_prev, dtype=float)
        if u_prev.shape != (self.system.nu,):
            raise SeqampcError(f"u_prev must have shape ({self.system.nu},) (the previously applied input); got "
                               f"{u_prev.shape}")
        return u_prev

    def select(self, x, V_candidate, V_proposal, p=None, memory=None, u_prev=None) -> FilterStep:
        """One step of Algorithm 1 from a single state ``x [nx]`` on an explicit state, without touching the
        episode's (same fields as :meth:`seqampc.safety.SafetyFilter.select`; ``memory [m]`` and ``u_prev [nu]``
        as there: None for the initial memory and for no previous input). Low level, like :meth:`raw`."""
        x, Vc, Vp = self._checked(x, V_candidate, V_proposal)
        m = self.cost_gate.memory_size
        if memory is not None:
            memory = np.asarray(memory, dtype=float)
            if memory.shape != (m,) and not (m == 1 and memory.shape == ()):
                raise SeqampcError(f"the {self.gate} gate's memory must have shape ({m},); got {memory.shape}")
        if u_prev is not None:
            u_prev = self._previous(u_prev)
        return step_from_raw(self.raw(x, Vc, Vp, p, memory, u_prev), self.system.nu)

    def __repr__(self) -> str:
        how = f"compiled {self.library.name}" if self.compiled else "SX virtual machine"
        return f"CompiledFilter({self.system.name}, {self.cost_gate!r}, {how})"


def step_from_raw(out, nu: int, copy: bool = True) -> FilterStep:
    """A :class:`~seqampc.safety.FilterStep` from the outputs of ``safe_step`` (copied unless ``copy=False``)."""
    arr = np.array if copy else np.asarray
    u, V_next, acc, st, te, ch, cok, X, cp, cc, cost, l0, mem = out
    return FilterStep(u=arr(u).reshape(nu), V_next=arr(V_next), X=arr(X),
                      accepted=np.bool_(acc.item() != 0), state_fail=np.bool_(st.item() == 0),
                      terminal_fail=np.bool_(te.item() == 0), cost_fail=np.bool_(ch.item() == 0),
                      candidate_ok=np.bool_(cok.item() != 0), proposal_cost=np.float64(cp.item()),
                      candidate_cost=np.float64(cc.item()), cost=np.float64(cost.item()),
                      stage_cost=np.float64(l0.item()), memory=arr(mem).reshape(-1))


def _cached_library(fn: ca.Function, system: System, design: RobustDesign,
                     directory: str | os.PathLike | None = None) -> Path | None:
    """Generate C for the safe step ``fn`` and compile it into ``directory`` (default :func:`deploy_cache_dir`):
    ``<system>-<system hash>-<design artefact hash>-v<format>``; None without a C compiler."""
    compiler = find_compiler()
    if compiler is None:
        return None
    root = Path(directory) if directory is not None else deploy_cache_dir()
    return _compile(fn, root / f"{system.name}-{system.config_hash()}-{design_artefact_hash(design)}-v{_FORMAT}",
                    compiler)


def compile_filter(system: System, design: RobustDesign, codegen: bool = True, tol: float = CONSTRAINT_TOL,
                   project: bool = True, directory: str | os.PathLike | None = None, *,
                   problem: TubeProblem | None = None, gate: str = "strict", gamma: float = 1.0,
                   repair: RepairConfig | None = None) -> CompiledFilter:
    """The single-state safety step of ``system`` with its verified ``design``, ready to call.

    Args:
        codegen: generate and compile C code (when a C compiler is found; otherwise, or with False, the SX
            virtual machine evaluates the same function).
        tol, project: as in :class:`seqampc.safety.SafetyFilter` (same defaults).
        directory: where compiled libraries are cached (default :func:`deploy_cache_dir`); a sub-directory
            ``<system>-<system hash>-<design artefact hash>-v<format>`` holds one library per generated source.
        problem: the robust OCP (:class:`seqampc.design.tube.TubeProblem`; default the design's own); its
            margins are constants of the generated source, so they enter the library's name.
        gate, gamma: the cost gate, as in :class:`seqampc.safety.SafetyFilter` (default ``"strict"``); the gate is
            part of the generated source (and so of the library's name).
        repair: the repair step before the check, as in :class:`seqampc.safety.SafetyFilter` (None: off); part
            of the generated function.
    """
    fn = build_safe_step(system, design, tol, project, problem=problem, gate=gate, gamma=gamma, repair=repair)
    library = _cached_library(fn, system, design, directory) if codegen else None
    return CompiledFilter(system, design, fn, library, tol, project, gate, gamma)
