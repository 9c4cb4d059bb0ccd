"""The robust optimal control problem, described once: :class:`TubeProblem`.

The tube MPC problem of a system (paper, eq. (1)-(4)) is, for decisions ``v_0..v_{N-1}`` from ``x_0``:

* **rollout** ``u_k = K_delta x_k + v_k`` (optionally clipped to the tightened input box of stage ``k``, from the
  system's declared bounds, :meth:`System.bounds <seqampc.systems.System.bounds>`), ``x_{k+1} = f(x_k, u_k, p)``;
* **row groups** (:class:`RowGroup`), each ``expr <= rhs`` with ``rhs = bound - tightening``:

  - stage ``"path"``: ``g(x_k, u_k, p) <= -t_k``, ``t_k = c s_k + stage_margin`` (``stage_tightening [N, n_g]``);
  - stage ``"input_rate"`` (off by default, :class:`ProblemConfig`): ``+-(u_k - u_{k-1}) <= Delta - c_u (s_k +
    s_{k-1})``, ``u_{-1}`` the previously applied input (a parameter; when it is not given the row of stage 0
    is ``u_0 - u_0 = 0``), hard or soft with the penalty ``z_l sum s + Z_l sum s^2`` of its slack ``s``;
  - terminal ``"terminal_set"`` (ellipsoid): ``||x_N - x_ref||_P^2 <= terminal_level`` (the design's
    ``(sqrt(alpha) - alpha_s s_N)^2`` times ``1 - terminal_eta``);
  - terminal ``"braking"`` and ``"rest"`` (safe stop): the ``M``-step braking rollout of the hold controller
    from ``x_N`` (:meth:`TubeProblem.braking`) keeps ``g + terminal_tightening <= 0`` and ends at rest
    (``h(z_M) = 0``; imposed by the solver only for ``M = 0``, checked always);

* **terminal input** ``K_f(x_N)`` (ellipsoid: ``u_ref + K_f (x_N - x_ref)``; safe stop: the hold input) and the
  **shift** ``[v_1..v_{N-1}, K_f(x_N) - K_delta x_N]``;
* **cost** ``sum_k l(x_k, u_k, p) + ||x_N - x_ref||_P^2`` plus the penalties of soft rows.

The problem is built from its ingredients (:class:`TubeIngredients`: ``K_delta``, the tube ``c``, ``s``, ``P``,
``K_f``, the terminal level), from a finished design (``TubeProblem(system, design)``) or from the parts known
while the design is being verified, and from its own :class:`ProblemConfig` (margins, input rate), whose
:meth:`~ProblemConfig.identity` is part of every expert identity.

The formulas are methods that take an *algebra* ``la`` (:mod:`seqampc.design.algebra`): NumPy (the check), CasADi
(the expert's NLP), PyTorch (the training loss) and the NaN-faithful SX algebra of :mod:`seqampc.deploy.filter`
(the compiled filter). The consumers are thin: the NLP adds each group's rows (:meth:`TubeProblem.stage_rows`,
:meth:`TubeProblem.terminal_rows`), the check takes the largest :meth:`~TubeProblem.violation`, the filter ANDs
the per-row verdicts, the loss sums :meth:`~TubeProblem.hinge`. How each compares the values with its tolerance
(solver back-off, check tolerance) stays with the evaluator; what is constrained, by how much, and what is
applied lives here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from seqampc.design.algebra import CasadiAlgebra, NumpyAlgebra, TorchAlgebra
from seqampc.design.ingredients import ROW_KINDS, RowGroup, TubeIngredients
from seqampc.errors import SeqampcError
from seqampc.systems.base import System

__all__ = ["ROW_KINDS", "CasadiAlgebra", "NumpyAlgebra", "ProblemConfig", "RowGroup", "TorchAlgebra",
           "TubeIngredients", "TubeProblem", "braking_rollout"]


@dataclass(frozen=True)
class ProblemConfig:
    """The robust OCP's own settings beyond the design: margins and the input-rate rows. Every field at its
    default is the design's problem; :meth:`identity` leaves fields at their default out (so the identities of
    artefacts of the design's problem do not depend on fields added later)."""

    stage_margin: float = 0.0
    """Extra tightening of every stage (and stop-set) constraint, relative to the constraint's scale
    (``System.constraint_scales()``): ``g_j + c_j s_k + stage_margin * scale_j <= 0``, so solutions keep that
    much slack against the design's own tightened set (slack a learned policy's error can spend). In ``[0, 1)``."""
    terminal_eta: float = 0.0
    """Shrinks the terminal level to ``(1 - terminal_eta)`` times the design's (ellipsoid systems; the stop-set
    systems take the stage margin instead). In ``[0, 1)``."""
    input_rate: tuple[float, ...] = ()
    """``Delta``: the input-rate rows ``|u_k - u_{k-1}| <= Delta`` (units of each input per step; one value for
    every input, or one per input), tightened by the tube. Empty: no rate rows (the default)."""
    input_rate_soft: bool = False
    """Soft rate rows: a violation is allowed and priced in the cost (acados' ``idxsh``, do-mpc's
    ``soft_constraint=True``) instead of making a sequence inadmissible."""
    input_rate_weight: float = 100.0
    """Linear penalty ``z_l`` per unit of rate-row violation (soft rows; cost units per input unit)."""
    input_rate_weight_quad: float = 0.0
    """Quadratic penalty ``Z_l`` per squared unit of rate-row violation (soft rows)."""

    PROBLEM_FIELDS = ("stage_margin", "terminal_eta", "input_rate", "input_rate_soft", "input_rate_weight",
                      "input_rate_weight_quad")
    """The fields of this config (a subclass such as :class:`~seqampc.expert.ExpertConfig` adds its own)."""
    MARGIN_FIELDS = ("stage_margin", "terminal_eta")
    _PREFIX = "problem "

    def __post_init__(self) -> None:
        from seqampc.utils.config import check_fields

        check_fields(self, self._PREFIX)  # types of every field; NaN and inf refused
        pre = self._PREFIX
        if not (0 <= self.stage_margin < 1):
            raise SeqampcError(f"{pre}stage_margin must be in [0, 1) (a fraction of each constraint's scale); "
                               f"got {self.stage_margin!r}")
        if not (0 <= self.terminal_eta < 1):
            raise SeqampcError(f"{pre}terminal_eta must be in [0, 1); got {self.terminal_eta!r}")
        if any(not d > 0 for d in self.input_rate):
            raise SeqampcError(f"{pre}input_rate must hold positive rates (one, or one per input); "
                               f"got {self.input_rate!r}")
        if self.input_rate_weight < 0 or self.input_rate_weight_quad < 0:
            raise SeqampcError(f"{pre}input_rate_weight and input_rate_weight_quad must be >= 0")
        if self.input_rate_soft and not self.input_rate:
            raise SeqampcError(f"{pre}input_rate_soft needs input_rate (the rates to soften)")
        if self.input_rate_soft and not (self.input_rate_weight > 0 or self.input_rate_weight_quad > 0):
            raise SeqampcError(f"{pre}soft rate rows need a positive input_rate_weight or input_rate_weight_quad")

    def problem_config(self) -> ProblemConfig:
        """This config's problem fields as a plain :class:`ProblemConfig` (itself when it is one)."""
        if type(self) is ProblemConfig:
            return self
        return ProblemConfig(**{k: getattr(self, k) for k in ProblemConfig.PROBLEM_FIELDS})

    @property
    def problem_is_default(self) -> bool:
        """Every problem field at its default: the design's own problem."""
        return all(getattr(self, f.name) == f.default for f in dataclasses.fields(ProblemConfig))

    @property
    def has_margins(self) -> bool:
        """True iff ``stage_margin`` or ``terminal_eta`` tighten the design's problem."""
        return bool(self.stage_margin or self.terminal_eta)

    def identity(self) -> dict:
        """The problem fields that differ from their default (``{}`` for the design's problem)."""
        return {f.name: v for f in dataclasses.fields(ProblemConfig)
                if (v := dataclasses.asdict(self)[f.name]) != f.default}

    @classmethod
    def from_identity(cls, identity: dict | None) -> ProblemConfig:
        """The problem config recorded in an identity dict (e.g. a dataset's ``expert``; other keys ignored)."""
        d = identity or {}
        return ProblemConfig(**{k: d[k] for k in ProblemConfig.PROBLEM_FIELDS if k in d})

    def problem(self, system: System, design) -> TubeProblem:
        """The robust OCP of this config: the design's own (:meth:`TubeProblem.default`) when every field is at
        its default, else ``TubeProblem(system, design, self)``."""
        if self.problem_is_default:
            return TubeProblem.default(system, design)
        return TubeProblem(system, design, self)


def braking_rollout(la, brake_steps: int, x, p) -> tuple[list, list]:
    """The safe stop's braking rollout ``z_0 = x``, ``z_{j+1} = f(z_j, K_f(z_j))`` (``K_f``: the hold input) ->
    ``(zs [M+1], us [M+1])`` with ``us[j] = K_f(z_j)``, ``M = brake_steps`` (:meth:`TubeProblem.braking`)."""
    zs, us = [x], []
    for j in range(brake_steps + 1):
        us.append(la.hold(zs[-1], p))
        if j < brake_steps:
            zs.append(la.step(zs[-1], us[-1], p))
    return zs, us


class TubeProblem:
    """The robust OCP of ``system`` from ``source`` (a finished design or :class:`TubeIngredients`) and
    ``config`` (:class:`ProblemConfig`, or a config that extends it such as
    :class:`~seqampc.expert.ExpertConfig`; default: the design's problem). See the module docstring.

    Args:
        tightened: False gives the *untightened* problem: no stage or terminal tightening (``c s_k`` and the
            stop set's ``c s_inf`` are 0) and the full terminal level ``alpha`` (ellipsoid) instead of
            ``(sqrt(alpha) - alpha_s s_N)^2``; the config must then be the default. A check against it, not a
            problem for the expert (the anchor implementation's check, :meth:`anchor`).
        check_kinds: which constraint rows the checks test, by :attr:`System.constraint_kinds` (None: all); the
            rows of other kinds are left out of the stage check and of the stop set's braking rollout. The
            expert always imposes every row.

    Attributes (arrays, read only): ``K_delta [nu, nx]``, ``K_f [nu, nx]``, ``P [nx, nx]``,
    ``stage_tightening [N, n_g]``, ``terminal_tightening [n_g]``, ``terminal_level`` (float), ``N``,
    ``terminal`` ("ellipsoid" or "stop"), ``brake_steps`` (``M``), ``tightened``, ``check_rows``, ``config``,
    ``design`` (the source design, None for bare ingredients), ``stage_groups`` and ``terminal_groups``
    (:class:`RowGroup`).
    """

    def __init__(self, system: System, source, config: ProblemConfig | None = None, *, tightened: bool = True,
                 check_kinds: tuple[str, ...] | None = None) -> None:
        ing = source if isinstance(source, TubeIngredients) else TubeIngredients.of(source)
        N = ing.N
        if N != system.N:
            raise SeqampcError(f"design horizon {N} != system horizon {system.N}; recompute the design")
        if config is not None and not isinstance(config, ProblemConfig):
            raise SeqampcError(f"config must be a ProblemConfig (or an ExpertConfig); got {type(config).__name__}")
        cfg = (config or ProblemConfig()).problem_config()
        if not isinstance(tightened, bool) or (not tightened and not cfg.problem_is_default):
            raise SeqampcError(f"tightened must be True or False, and False (the untightened check) takes no "
                               f"margins or rate rows; got tightened={tightened!r} with {cfg.identity()}")
        self.check_rows = self._check_rows(system, check_kinds)
        self.system, self.config, self.tightened = system, cfg, tightened
        self.design = None if isinstance(source, TubeIngredients) else source
        self.ingredients = ing
        self.N, self.terminal = N, system.terminal
        self.brake_steps = system.terminal_brake_steps if system.terminal == "stop" else 0
        self.scales = np.asarray(system.constraint_scales(), dtype=float)
        margin = np.asarray(cfg.stage_margin * self.scales if cfg.stage_margin else 0.0, dtype=float)
        self.stage_margin, self.terminal_scale = margin, 1.0 - cfg.terminal_eta
        self.K_delta = np.asarray(ing.K_delta, dtype=float)
        self.K_f = None if ing.K_f is None else np.asarray(ing.K_f, dtype=float)
        self.P = np.asarray(ing.P, dtype=float)
        tight, term = ing.stage_tightening, ing.terminal_tightening
        if np.any(margin):
            tight, term = tight + margin, term + margin
        level = ing.terminal_level
        if not tightened:
            tight, term, level = np.zeros_like(tight), np.zeros_like(term), float(ing.alpha)
        self.stage_tightening, self.terminal_tightening = tight, term
        self.terminal_level = float(level * self.terminal_scale) if self.terminal_scale != 1 else level
        for a in (self.stage_tightening, self.terminal_tightening, self.K_delta, self.P):
            a.setflags(write=False)
        self._bounds = None
        self.numpy = NumpyAlgebra(system)
        """The NumPy algebra of this problem's system (batched, NaN-faithful)."""
        self.stage_groups = self._stage_groups(system, cfg, ing, check_kinds)
        self.terminal_groups = self._terminal_groups(system)

    # --- construction -------------------------------------------------------------------------------------------
    @staticmethod
    def _check_rows(system: System, check_kinds) -> tuple[int, ...]:
        from seqampc.systems.base import CONSTRAINT_KINDS

        if check_kinds is None:
            return tuple(range(system.n_g))
        if isinstance(check_kinds, str) or not all(k in CONSTRAINT_KINDS for k in check_kinds):
            raise SeqampcError(f"check_kinds must be a tuple of constraint kinds ({', '.join(CONSTRAINT_KINDS)}); "
                               f"got {check_kinds!r}")
        return tuple(j for j, k in enumerate(system.constraint_kinds) if k in check_kinds)

    def _stage_groups(self, system: System, cfg: ProblemConfig, ing: TubeIngredients, check_kinds) -> tuple:
        groups = [RowGroup("path", "path", tuple(system.constraint_labels), -self.stage_tightening,
                           self.check_rows, self.scales)]
        if cfg.input_rate:
            nu = system.nu
            rate = np.asarray(cfg.input_rate, dtype=float)
            if rate.size not in (1, nu):
                raise SeqampcError(f"input_rate needs 1 or {nu} rates for {system.name} (one per input); "
                                   f"got {len(cfg.input_rate)}")
            rate = np.broadcast_to(rate, (nu,))
            s = np.asarray(ing.s, dtype=float)
            grow = s[:-1] + np.concatenate([[0.0], s[:-2]])  # s_k + s_{k-1}, s_{-1} = 0 (u_{-1} is known)
            t = (ing.input_tube()[None] * grow[:, None]) if self.tightened else np.zeros((self.N, nu))
            t2 = np.concatenate([t, t], axis=1)
            labels = tuple(f"d{lab}<=rate" for lab in system.input_labels) + tuple(
                f"d{lab}>=-rate" for lab in system.input_labels)
            checked = () if check_kinds is not None and "input" not in check_kinds else tuple(range(2 * nu))
            # the two rows of an input cannot both be violated (Delta - t > 0): one slack |u_k - u_{k-1}| - Delta
            groups.append(RowGroup("input_rate", "rate", labels, np.concatenate([rate, rate])[None] - t2, checked,
                                   np.concatenate([rate, rate]), soft=cfg.input_rate_soft,
                                   weights=(cfg.input_rate_weight, cfg.input_rate_weight_quad),
                                   slacks=tuple(range(nu)) * 2))
        for g in groups:
            np.asarray(g.rhs).setflags(write=False)
        return tuple(groups)

    def _terminal_groups(self, system: System) -> tuple:
        if self.terminal == "ellipsoid":
            lvl = self.terminal_level
            return (RowGroup("terminal_set", "ellipsoid", ("V_f<=level",), lvl, (0,), lvl, max(1.0, lvl),
                             relative_backoff=1e-6),)
        n_h = int(system.casadi.h.size1_out(0))
        return (RowGroup("braking", "braking", tuple(system.constraint_labels), -self.terminal_tightening,
                         self.check_rows, self.scales),
                RowGroup("rest", "rest", tuple(f"h{i}" for i in range(n_h)), 0.0, tuple(range(n_h)),
                         in_solver=self.brake_steps == 0))

    @classmethod
    def anchor(cls, system: System, design) -> TubeProblem:
        """The anchor implementation's check (REFERENCE §4, README "Evaluation protocols"): the untightened
        constraints and the full terminal set (``tightened=False``), of the rows
        ``system.evaluation.anchor.check_kinds`` declares (the vehicles: input bounds only). Candidates and proposals still come from the tightened
        expert; the shift and the terminal controller are the design's."""
        return cls(system, design, tightened=False, check_kinds=tuple(system.evaluation.anchor.check_kinds))

    @classmethod
    def default(cls, system: System, design) -> TubeProblem:
        """The paper's problem (no extra margins) of ``system`` and ``design``, cached on the design."""
        cached = design.__dict__.get("_tube_problem")
        if cached is not None and cached.system is system:
            return cached
        tp = cls(system, design)
        design.__dict__["_tube_problem"] = tp  # per-design cache (not a dataclass field)
        return tp

    @property
    def is_default(self) -> bool:
        """No extra margins or rows, tightened, every row checked (the paper's problem)."""
        return self.config.problem_is_default and self.tightened and len(self.check_rows) == self.system.n_g

    @property
    def has_rate(self) -> bool:
        """Whether the problem has input-rate rows (and so takes the previous input ``u_prev``)."""
        return any(g.kind == "rate" for g in self.stage_groups)

    def identity(self) -> dict:
        """The margins (what distinguishes this problem from the design's default one); ``tightened``,
        ``check_rows`` and the rate rows' settings only where they differ from it."""
        out = {"stage_margin": self.stage_margin.tolist(), "terminal_scale": self.terminal_scale}
        if not self.tightened:
            out["tightened"] = False
        if len(self.check_rows) != self.system.n_g:
            out["check_rows"] = list(self.check_rows)
        out.update({k: v for k, v in self.config.identity().items() if k.startswith("input_rate")})
        return out

    # --- rollout, terminal controller, shift ------------------------------------------------------------------
    def applied_input(self, la, x, v, k: int | None = None, bounds=None):
        """``u = K_delta x + v``; with ``bounds = (u_lo, u_hi)`` (``[N, nu]``) clipped to row ``k``."""
        return self.apply_gain(la, self.K_delta, x, v, None if bounds is None else (bounds[0][k], bounds[1][k]))

    @staticmethod
    def apply_gain(la, K, x, v, box=None):
        """``u = K x + v`` (clipped to ``box = (lo, hi)``): the tube controller with the gain ``K`` as given (a
        network's ``K_delta`` buffer: the policies' model rollout)."""
        u = la.add(la.matvec(K, x), v)
        return u if box is None else la.clip(u, box[0], box[1])

    def decision(self, la, x, u):
        """The decision that applies ``u`` at ``x``: ``v = u - K_delta x``."""
        return self.gain_decision(la, self.K_delta, x, u)

    @staticmethod
    def gain_decision(la, K, x, u):
        """``v = u - K x`` with the gain ``K`` as given (:meth:`apply_gain`'s inverse)."""
        return la.sub(u, la.matvec(K, x))

    def rollout(self, la, x0, ts, p, bounds=None, target: str = "v") -> tuple[list, list]:
        """Nominal rollout of ``N`` predictions ``ts`` from ``x0`` -> ``(xs [N+1], us [N])``. ``target="v"``: the
        predictions are decisions, ``u_k = K_delta x_k + v_k``; ``"u"``: they are the applied inputs themselves.
        With ``bounds = (u_lo, u_hi)`` (``[N, nu]``, :meth:`input_bounds`) each input is clipped to its stage's
        box. Non-finite values propagate (the algebra's model is unchecked)."""
        return self.gain_rollout(la, self.K_delta, x0, ts, p, bounds, target)

    @staticmethod
    def gain_rollout(la, K, x0, ts, p, bounds=None, target: str = "v") -> tuple[list, list]:
        """:meth:`rollout` with the gain ``K`` as given: the rollout of a policy, which holds ``K_delta`` but no
        problem (:meth:`seqampc.policies.Policy.predict_rollout`, the exported runners)."""
        if target not in ("v", "u"):
            raise SeqampcError(f"target must be 'v' (decisions) or 'u' (applied inputs); got {target!r}")
        xs, us = [x0], []
        for k, t in enumerate(ts):
            box = None if bounds is None else (bounds[0][k], bounds[1][k])
            if target == "v":
                u = TubeProblem.apply_gain(la, K, xs[-1], t, box)
            else:
                u = t if box is None else la.clip(t, box[0], box[1])
            us.append(u)
            xs.append(la.step(xs[-1], u, p))
        return xs, us

    def terminal_input(self, la, xN, p):
        """The terminal controller ``K_f(x_N)`` (ellipsoid: ``u_ref + K_f (x_N - x_ref)``; stop: hold input)."""
        if self.terminal == "stop":
            return la.hold(xN, p)
        xr, ur = la.ref(p)
        return la.add(ur, la.matvec(self.K_f, la.sub(xN, xr)))

    def shift_input(self, la, xN, p):
        """The decision appended by the shift, ``K_f(x_N) - K_delta x_N`` (NaN where ``x_N`` is not finite)."""
        xz, finite = la.finite_or_zero(xN)
        return la.nan_unless(finite, self.decision(la, xz, self.terminal_input(la, xz, p)))

    def shift(self, la, vs, xN, p, xs=None):
        """The shifted sequence ``[v_1..v_{N-1}, K_f(x_N) - K_delta x_N]`` of decisions ``vs`` (a list) whose
        prediction ends in ``x_N``; with the prediction ``xs`` (a list, ``x_N = xs[-1]``) also the shifted states
        ``[x_1..x_N, f(x_N, K_f(x_N))]`` -> ``vs'`` or ``(xs', vs')``."""
        vs2 = list(vs[1:]) + [self.shift_input(la, xN, p)]
        if xs is None:
            return vs2
        return list(xs[1:]) + [la.step(xN, self.terminal_input(la, xN, p), p)], vs2

    def continuation(self, la, xN, p, steps: int) -> list:
        """The decisions of the terminal controller along its nominal continuation from ``x_N`` (the shift applied
        ``steps`` times) -> ``steps`` decision vectors."""
        z, out = xN, []
        for _ in range(steps):
            u = self.terminal_input(la, z, p)
            out.append(self.decision(la, z, u))
            z = la.step(z, u, p)
        return out

    def initial_guess(self, la, x0, p) -> tuple[list, list]:
        """A cold-start guess ``(xs [N+1], vs [N])``: the reference input (the hold input for stop sets) held
        along a rollout, ``v = u - K_delta x``, keeping the last finite state where the rollout leaves the reals."""
        _, ur = la.ref(p)
        x, xs, vs = x0, [], []
        for _ in range(self.N):
            u = la.hold(x, p) if self.terminal == "stop" else ur
            xs.append(x)
            vs.append(self.decision(la, x, u))
            x = la.keep_finite(la.step(x, u, p), x)
        return xs + [x], vs

    def braking(self, la, xN, p) -> tuple[list, list]:
        """Safe stop: the braking rollout ``z_0 = x_N``, ``z_{j+1} = f(z_j, K_f(z_j))`` -> ``(zs [M+1], us
        [M+1])`` with ``us[j] = K_f(z_j)``. Stop-set systems only."""
        if self.terminal != "stop":
            raise SeqampcError(f"{self.system.name} has an ellipsoidal terminal set: no braking rollout")
        return braking_rollout(la, self.brake_steps, xN, p)

    # --- rows --------------------------------------------------------------------------------------------------
    def previous_inputs(self, us: list, u_prev=None) -> list:
        """``[u_{-1}, u_0, .., u_{N-2}]`` for the rate rows (``u_{-1} = u_prev``; ``u_0`` when it is not given,
        so the row of stage 0 is ``0``)."""
        return [us[0] if u_prev is None else u_prev] + list(us[:-1])

    def stage_rows(self, la, x, u, p, u_prev=None) -> list:
        """``[(group, expr), ...]`` of one stage (or of stacked stages, NumPy/PyTorch ``[..., N, n]``):
        ``g(x, u, p)`` for ``"path"``, ``(u - u_prev, u_prev - u)`` for ``"rate"`` (``u_prev``: the previous
        input, :meth:`previous_inputs`)."""
        out = []
        for grp in self.stage_groups:
            if grp.kind == "path":
                out.append((grp, la.g(x, u, p)))
            else:
                du = la.sub(u, u_prev)
                out.append((grp, la.cat([du, la.sub(u_prev, u)])))
        return out

    def stage(self, la, x, v, p, k: int, u_prev=None) -> tuple:
        """One stage of the problem at ``(x_k, v_k)``: ``(u_k, x_{k+1}, [(group, violation), ...], l_k)`` (the
        applied input, the next state, every stage group's :meth:`violation` at stage ``k``, the stage cost);
        ``u_prev``: the rate rows' previous input (:meth:`previous_inputs`). What a stage-wise consumer (the
        repair step's Riccati pass) linearises."""
        u = self.applied_input(la, x, v)
        rows = [(grp, self.violation(la, grp, expr, k)) for grp, expr in self.stage_rows(la, x, u, p, u_prev)]
        return u, la.step(x, u, p), rows, self.stage_cost(la, x, u, p)

    def terminal_rows(self, la, xN, p, error=None) -> list:
        """``[(group, expr, through_step), ...]`` of the terminal constraint at ``x_N``, in the order the solver
        adds them: the ellipsoid's ``V_f(x_N)`` (``error``: the :meth:`terminal_error` already computed), or the
        braking rollout's ``g(z_j, K_f(z_j))`` (``through_step``: ``j >= 1``, the rows that contain a model step)
        with the rest equalities ``h(z_M)`` (first for ``M = 0``, last otherwise)."""
        if self.terminal == "ellipsoid":
            return [(self.terminal_groups[0], self.terminal_value(la, xN, p, error), False)]
        brake, rest = self.terminal_groups
        zs, uzs = self.braking(la, xN, p)
        out = []
        for j, (z, uz) in enumerate(zip(zs, uzs)):
            if j == self.brake_steps == 0:
                out.append((rest, la.h(z, p), False))
            out.append((brake, la.g(z, uz, p), j > 0))
        if self.brake_steps:
            out.append((rest, la.h(zs[-1], p), True))
        return out

    def terminal_path_rows(self, la, x, p):
        """``g(x, K_f(x), p)`` with its right-hand side ``-terminal_tightening``: the path rows under the terminal
        controller (what the braking rollout keeps, and what the design verifies over the ellipsoid) ->
        ``(expr, rhs)``."""
        return la.g(x, self.terminal_input(la, x, p), p), -self.terminal_tightening

    @staticmethod
    def violation(la, group: RowGroup, expr, k=None):
        """``expr - rhs`` (``> 0``: violated): ``|h|`` for the rest equalities."""
        if group.kind == "rest":
            return la.absolute(expr)
        return la.sub(expr, la.const(group.rhs_at(k), expr))

    @staticmethod
    def hinge(la, group: RowGroup, expr, viol, margin: float):
        """The training penalty of the rows: ``relu(viol / scale + margin)`` (the ellipsoid: ``relu(V_f / level -
        (1 - margin))``; the rest equalities: ``|h|``, in their own units)."""
        if group.kind == "ellipsoid":
            return la.relu(expr / group.rhs - (1 - margin))
        if group.kind == "rest":
            return viol
        return la.relu(viol / la.const(group.scale, viol) + margin)

    @staticmethod
    def penalty(la, group: RowGroup, viol):
        """A soft group's cost ``z_l sum relu(viol) + Z_l sum relu(viol)^2`` (``[...]``)."""
        excess = la.relu(viol)
        zl, Zl = group.weights
        out = la.total(excess) * zl if zl else None
        if Zl:
            q = la.total(excess * excess) * Zl
            out = q if out is None else out + q
        return out

    # --- cost ------------------------------------------------------------------------------------------------------
    def terminal_value(self, la, xN, p, error=None):
        """``||x_N - x_ref||_P^2``: the terminal cost and the ellipsoid's constraint function (``error``: the
        :meth:`terminal_error` if already computed, so that symbolic callers share one expression)."""
        return la.quad(self.terminal_error(la, xN, p) if error is None else error, self.P)

    @staticmethod
    def terminal_error(la, xN, p):
        """``x_N - x_ref``."""
        xr, _ = la.ref(p)
        return la.sub(xN, xr)

    @staticmethod
    def cost(stage_costs, terminal_value, penalties=()):
        """``V = sum_k l_k + V_f (+ sum of the soft rows' penalties)``: the stage costs ``l_k``
        (:meth:`stage_cost`) summed in stage order plus the terminal cost ``V_f = ||x_N - x_ref||_P^2``
        (:meth:`terminal_value`)."""
        total = stage_costs[0]
        for lk in stage_costs[1:]:
            total = total + lk
        total = total + terminal_value
        for pen in penalties:
            total = total + pen
        return total

    @staticmethod
    def stage_cost(la, x, u, p):
        """The system's stage cost ``l(x, u, p)``."""
        return la.stage_cost(x, u, p)

    # --- derived data ----------------------------------------------------------------------------------------
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Tightened input box ``(u_lo, u_hi)`` ``[N, nu]`` per stage: the system's declared input bounds
        (:meth:`System.bounds <seqampc.systems.System.bounds>`), each tightened by ``stage_tightening[k, j]`` of
        its row ``j``; ``-inf``/``inf`` for inputs without a declared bound. The bound values are rounded to 12
        decimals (at most 5e-13 from the declared value, 5e-7 of the check's tolerance): the box the checks,
        filters and datasets of earlier versions clipped to (read off the constraint Jacobians, rounded so), so
        their decisions and clipped sequences stay bit for bit."""
        if self._bounds is not None:
            return self._bounds
        from seqampc.systems.bounds import input_rows

        lo, hi = np.full((self.N, self.system.nu), -np.inf), np.full((self.N, self.system.nu), np.inf)
        for j, b in input_rows(self.system):
            tight, value = self.stage_tightening[:, j], round(b.value, 12)
            if b.upper:
                hi[:, b.index] = np.minimum(hi[:, b.index], value - tight)
            else:
                lo[:, b.index] = np.maximum(lo[:, b.index], value + tight)
        self._bounds = (lo, hi)
        return lo, hi
