"""Shared scenario definition of the two single-track vehicle benchmarks.

Both vehicles drive in a rectangular arena from a start window to a target, avoiding ``n_obs`` circular
obstacles. The paper leaves ``v_max``, ``p_min``, ``p_max``, ``r_safe`` and ``n_obs`` open (written ``<...>``);
our choices, and why:

* **Arena** ``p_x in [-0.5, 5.2] m``, ``p_y in [-0.5, 3.6] m``: the paper's trajectory figure shows a
  5.2 m x 3.6 m area starting on its lower-left border; the 0.5 m margin keeps the start window inside the
  (tightened) arena. Separate x/y bounds generalise the paper's single ``[p_min, p_max]``.
* **Obstacles** ``n_obs = 2``, ``r_safe = 1.0 m``: the figure's two obstacles have radii 1.0 m and 1.05 m.
  Centres are *scenario parameters* ``p``; an inactive obstacle sits at ``inactive_obstacle``, far outside.
* **Target** ``(3, 2)`` at rest, heading ``0``; it is a scenario parameter too.
* **Speed** ``v in [v_min, v_max]`` with ``v_max = 3 m/s``: the terminal set is a *safe stop* (``v = 0``), which
  the car must be able to reach within the horizon from any admissible speed; braking at 6 m/s^2 from 3 m/s
  takes 0.5 s, a quarter of the default 2 s horizon. ``v_min = -0.05 m/s`` instead of the paper's 0: under the
  input disturbance the true speed may drift below the nominal one by the tube's extent in ``v``; the tightened
  lower bound must stay <= 0 for the stopped terminal state to be admissible, so the original bound has to allow
  some creep. The nominal plan may use that bound too, and on the default task it does: the kinematic expert
  backs up at ``v_min`` in 64% of its steps (40 test starts, 8 s; the dynamic one in 63%), in every such step
  with the target behind the car (median 158 deg off its heading; ``benchmarks/results/vehicle_task.md``).
  Within any horizon here a forward plan towards a target behind ends farther from it than backing up (a U-turn
  takes ``pi / delta_max = 7.2 s`` in the kinematic model), whatever the heading weight or the horizon (on 40
  other starts: 52% at the bound, 55% with ``q_psi = 0``, 52% with a 4 s horizon). The fix is in the task and the
  cost: ``reverse_weight`` prices reversing, and the ``reach`` task (:data:`seqampc.systems.REACH`) starts
  heading for the target; there neither expert reaches the bound, and both reverse only within 0.09 m of the
  target.
* **Horizon**: defaults ``Ts = 0.05 s``, ``N = 40`` (2 s). With the paper's ``Ts = 0.01 s``, ``N = 40`` (0.4 s,
  preset ``"paper"``) the car cannot see past the first obstacle and stalls in front of it; see
  ``benchmarks/vehicle_horizon.py`` for the measured feasible fractions and closed-loop target rates.

Scenario vector ``p = [o_1x, o_1y, ..., o_nx, o_ny, target_x, target_y]`` (``n_p = 2 n_obs + 2``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import OMIT_DEFAULT_FIELD, SAMPLING_FIELD
from seqampc.systems.settings import AnchorProtocol, EvaluationSettings

SAMPLE_REGIONS = ("arena", "start", "toward_target")
"""Values of ``sample_region`` (where dataset initial states are drawn; see the field)."""
_ANCHOR = AnchorProtocol(preset="anchor", first_candidate="proposal", check_kinds=("input",), batch_size=1000)


@dataclass(frozen=True)
class VehicleScenarioMixin:
    """Arena, obstacle, target and speed fields shared by both vehicle systems (a mixin of dataclass fields)."""

    arena: tuple[float, float, float, float] = (-0.5, 5.2, -0.5, 3.6)
    """Operating region ``(x_min, x_max, y_min, y_max)`` [m]."""
    n_obs: int = 2
    """Number of circular obstacles (each may be inactive in a scenario)."""
    r_safe: float = 1.0
    """Safety radius of every obstacle [m] (vehicle clearance included)."""
    inactive_obstacle: tuple[float, float] = (20.0, 20.0)
    """Centre [m] at which an inactive obstacle is parked (outside the arena)."""
    default_obstacles: tuple[tuple[float, float], ...] = ((2.6, 3.46), (1.7, 0.9))
    """Obstacle centres of the representative scenario (the paper's trajectory figure)."""
    target: tuple[float, float] = (3.0, 2.0)
    """Default target position [m] (the paper's figure)."""
    target_heading: float = 0.0
    """Heading reference at the target [rad]."""
    v_max: float = 3.0
    """Upper speed bound [m/s]."""
    v_min: float = -0.05
    """Lower speed bound [m/s] (see module docstring for why it is not exactly 0)."""
    reverse_weight: float = field(default=0.0, metadata=OMIT_DEFAULT_FIELD)
    """Stage-cost weight [1 / (m/s)^2] on reversing: ``l(x, u) + reverse_weight * min(v, 0)^2``. ``v_min < 0``
    exists for the tube (module docstring), not as a way to drive; without this term the nominal plan uses it
    whenever backing up lowers the cost within the horizon, i.e. whenever the target is behind the car (a U-turn
    of the kinematic model takes pi / delta_max = 7.2 s, longer than any horizon here). 0 (default, the ``arena``
    task as it always was; not part of the config at 0, so its hash is unchanged); see
    :data:`seqampc.systems.REACH` for the ``reach`` task's value and ``benchmarks/results/vehicle_task.md``."""
    a_min: float = -6.0
    a_max: float = 3.2
    """Longitudinal acceleration bounds [m/s^2] (paper)."""
    delta_max: float = float(np.deg2rad(25.0))
    """Steering bound [rad] (paper: 25 deg)."""
    start: tuple[float, float, float, float] = (0.0, 0.2, 1.1, 0.5)
    """Centre of the initial-state window ``(p_x, p_y, psi, v)`` (the paper's figure starts at (0, 0.2))."""
    start_window: tuple[float, float, float, float] = (0.2, 0.2, 0.3, 0.5)
    """Half-widths ``(gamma_px, gamma_py, gamma_psi, gamma_v)`` of the initial-state window."""
    disturbance: float = 5e-3
    """Input disturbance bound epsilon, ``||d||_inf <= epsilon`` (same as the quadcopter)."""
    sample_region: str = "arena"
    """Where dataset initial states are drawn: ``"arena"`` (default) -- position uniform over the arena shrunk
    by ``sample_margin`` and outside every obstacle, heading uniform in ``[-pi, pi)``, speed uniform in
    ``[0, v_max]`` --, ``"start"``, the start window ``start +- start_window``, or ``"toward_target"`` (system
    preset ``reach``), position and speed from the start window and the heading within ``+- start_window[2]``
    of the bearing from the drawn position to the target (the paper's code draws the heading of its dynamic
    vehicle as that bearing plus N(0, 20 deg)). The paper samples "around the start state" with open window
    sizes; a learned policy must have seen the states its own closed loop visits (all the way to the target),
    and a 0.2 m start window covers none of them: policies trained on it leave the data within a second
    (measured: 100% of naive rollouts left the arena). Hence the arena for the default task; the ``reach`` task
    samples around the start pose because there an expert can finish every start (``benchmarks/
    vehicle_task.py``), a start anywhere with any heading cannot be finished in any fixed time (a U-turn of the
    kinematic model takes pi / delta_max = 7.2 s)."""
    eval_duration: float = field(default=8.0, metadata=SAMPLING_FIELD)
    """Closed-loop evaluation length [s] (``evaluation.duration``: ``seqampc evaluate`` without ``--duration``):
    part of the task, not of the model, so, like the sampling fields, not part of the system hash (a policy evaluates the same on a task
    that differs only in it). Default 8 s (the default task: the expert reaches the target in ~3.5-5.5 s when
    it gets there, in 16% of rollouts); the ``reach`` preset's 6 s is twice the measured time after which the
    expert is at the target from 90% of the feasible test starts on the nominal plant (:data:`seqampc.systems.
    REACH`, ``benchmarks/results/vehicle_task.md``)."""
    sample_margin: float = 0.1
    """``sample_region = "arena"``: distance [m] of sampled positions from the arena border."""

    def _validate_scenario(self) -> None:
        n = self.name  # type: ignore[attr-defined]
        x0, x1, y0, y1 = self.arena
        if not (x0 < x1 and y0 < y1):
            raise SeqampcError(f"{n}: arena must be (x_min, x_max, y_min, y_max) with min < max; got {self.arena}")
        if not isinstance(self.n_obs, int) or self.n_obs < 0:
            raise SeqampcError(f"{n}: n_obs must be a non-negative integer; got {self.n_obs!r}")
        if not self.r_safe > 0:
            raise SeqampcError(f"{n}: r_safe must be > 0 m; got {self.r_safe!r}")
        if not (self.v_min <= 0 < self.v_max):
            raise SeqampcError(f"{n}: need v_min <= 0 < v_max (the terminal set is a stop); got "
                               f"[{self.v_min}, {self.v_max}]")
        if not (self.a_min < 0 < self.a_max):
            raise SeqampcError(f"{n}: need a_min < 0 < a_max; got [{self.a_min}, {self.a_max}]")
        if not 0 < self.delta_max < np.pi / 2:
            raise SeqampcError(f"{n}: delta_max must be in (0, pi/2) rad; got {self.delta_max!r}")
        ix, iy = self.inactive_obstacle
        if x0 - self.r_safe <= ix <= x1 + self.r_safe and y0 - self.r_safe <= iy <= y1 + self.r_safe:
            raise SeqampcError(f"{n}: inactive_obstacle {self.inactive_obstacle} must lie outside the arena "
                               f"by more than r_safe")
        if len(self.start) != 4 or len(self.start_window) != 4 or min(self.start_window) < 0:
            raise SeqampcError(f"{n}: start and start_window need 4 entries (p_x, p_y, psi, v), windows >= 0")
        if not (0 <= self.disturbance < 1):
            raise SeqampcError(f"{n}: disturbance must be in [0, 1); got {self.disturbance!r}")
        if self.sample_region not in SAMPLE_REGIONS:
            raise SeqampcError(f"{n}: sample_region must be one of {', '.join(SAMPLE_REGIONS)}; got "
                               f"{self.sample_region!r}")
        if not (isinstance(self.eval_duration, (int, float)) and np.isfinite(self.eval_duration)
                and self.eval_duration > 0):
            raise SeqampcError(f"{n}: eval_duration must be a positive number of seconds; got "
                               f"{self.eval_duration!r}")
        if not (0 <= self.sample_margin < min(x1 - x0, y1 - y0) / 2):
            raise SeqampcError(f"{n}: sample_margin must be >= 0 m and leave part of the arena; got "
                               f"{self.sample_margin!r}")
        if not (isinstance(self.reverse_weight, (int, float)) and np.isfinite(self.reverse_weight)
                and self.reverse_weight >= 0):
            raise SeqampcError(f"{n}: reverse_weight must be a number >= 0; got {self.reverse_weight!r}")
        if not (0 <= self.obstacle_active_prob <= 1) or self.obstacle_clearance < 0:
            raise SeqampcError(f"{n}: need 0 <= obstacle_active_prob <= 1 and obstacle_clearance >= 0")
        oc = self.obstacle_counts
        if oc and (len(oc) != self.n_obs + 1 or min(oc) < 0 or abs(sum(oc) - 1) > 1e-9):
            raise SeqampcError(f"{n}: obstacle_counts must be empty or n_obs + 1 = {self.n_obs + 1} probabilities "
                               f">= 0 (of 0..{self.n_obs} active obstacles) summing to 1; got {oc!r}")
        stop_time = self.stop_time()
        horizon = self.N * self.Ts  # type: ignore[attr-defined]
        if stop_time >= horizon:
            raise SeqampcError(f"{n}: braking from v_max={self.v_max} m/s at a_min={self.a_min} m/s^2 takes "
                               f"{stop_time:.2f} s, longer than the horizon N*Ts={horizon:.2f} s; lower v_max "
                               f"or lengthen the horizon")

    def _stage_cost(self, x, u, p, ops):
        """The quadratic tracking cost about the target (``Q``, ``R``) plus ``reverse_weight * min(v, 0)^2``
        (``v = x[3]``; the term is left out at ``reverse_weight = 0``)."""
        cost = super()._stage_cost(x, u, p, ops)  # type: ignore[misc]
        if self.reverse_weight:
            back = ops.fmin(x[3], 0.0)
            cost = cost + self.reverse_weight * back * back
        return cost

    def stop_time(self) -> float:
        """Time [s] to brake from ``v_max`` to the stopped state (must be shorter than the horizon)."""
        return self.v_max / -self.a_min

    def contraction_rates(self):
        # At standstill the lateral position cannot be influenced (non-holonomic), so no contraction rate < 1
        # exists over an operating region containing v = 0 (LMIs for lambda = 0.5, 1, 2 1/s are infeasible).
        return ()

    def structured_grid(self):
        """Headings on a 16-point circle x {v_min, v_max} x the corners of the other dependence coordinates."""
        import itertools

        xlo, xhi, ulo, uhi = self.operating_box()
        lo, hi = np.concatenate([xlo, ulo]), np.concatenate([xhi, uhi])
        mid = 0.5 * (lo + hi)
        others = [i for i in (self.jacobian_dependence() or ()) if i not in (2, 3)]
        pts = []
        for psi in np.linspace(-np.pi, np.pi, 16, endpoint=False):
            for v in (lo[3], hi[3]):
                for bits in itertools.product([0, 1], repeat=len(others)):
                    z = mid.copy()
                    z[2], z[3] = psi, v
                    for b, i in zip(bits, others):
                        z[i] = hi[i] if b else lo[i]
                    pts.append(z)
        return np.array(pts)

    # what the design and the evaluation need (System declarations; the subclasses set stop_states)
    position_indices: ClassVar[tuple[int, ...]] = (0, 1)
    """``(p_x, p_y)``: a stopped car held by the terminal controller must not move (its heading may turn)."""
    no_contraction_reason: ClassVar[str] = "at standstill the lateral position cannot be influenced"

    @property
    def evaluation(self) -> EvaluationSettings:
        """The vehicles' :class:`~seqampc.systems.settings.EvaluationSettings`: closed loops of the task's
        ``eval_duration`` [s] (a config field, so presets and ``--set`` choose it; it stays a flat field under
        that key, outside the hash); the target is reached with the position within 0.2 m of it (a fifth of the
        obstacle radius; :meth:`target_error` [m]). The anchor implementation's check of the vehicles has no
        state or obstacle rows (obstacles exist only in its solver): input bounds and the terminal set; its
        evaluation starts from the network's own proposal, on test scenarios with 0 / 1 / 2 obstacles in 20 /
        40 / 40 % (``obstacle_counts``, system preset ``anchor``), and trains Seq-AMPC at batch 1,000."""
        return EvaluationSettings(duration=self.eval_duration, target_tolerance=0.2, target_unit="m",
                                  anchor=_ANCHOR)

    def constraint_scales(self) -> np.ndarray:
        """The set-point slacks of ``System.constraint_scales``, except for the obstacles (the last
        ``n_obs`` constraints): ``r_safe`` [m], since their distance from the target depends on the scenario."""
        scale = super().constraint_scales()  # type: ignore[misc]
        scale[self.n_g - self.n_obs:] = self.r_safe
        return scale

    def default_initial_state(self, p=None) -> np.ndarray:
        """The start window's centre ``start`` (``p_x, p_y, psi, v``), every other state 0."""
        x0 = np.zeros(self.nx)  # type: ignore[attr-defined]
        x0[:4] = self.start
        return x0

    def _position_box(self):
        x0, x1, y0, y1 = self.arena
        return [x0, y0, -np.pi], [x1, y1, np.pi]

    # --- scenario parameters ---------------------------------------------------------------------------
    @property
    def param_labels(self) -> tuple[str, ...]:
        labels = []
        for i in range(self.n_obs):
            labels += [f"o{i + 1}x", f"o{i + 1}y"]
        return tuple(labels) + ("target_x", "target_y")

    def default_params(self) -> np.ndarray:
        obs = list(self.default_obstacles)[: self.n_obs]
        obs += [self.inactive_obstacle] * (self.n_obs - len(obs))
        return np.array([c for o in obs for c in o] + list(self.target), dtype=float)

    obstacle_active_prob: float = 0.8
    """Probability that each obstacle is active (placed in the arena) in a sampled scenario (used when
    ``obstacle_counts`` is empty)."""
    obstacle_counts: tuple[float, ...] = field(default=(), metadata=SAMPLING_FIELD)
    """Distribution of the number of active obstacles in a sampled scenario: ``n_obs + 1`` probabilities of 0, 1,
    ..., ``n_obs`` obstacles (summing to 1; which ones are active is drawn uniformly), e.g. ``(0.2, 0.4, 0.4)``,
    the anchor implementation's (system preset ``anchor``). Empty (default): each obstacle active independently
    with ``obstacle_active_prob``. Changes only the sampling: not part of the system hash."""
    obstacle_clearance: float = 0.3
    """Sampled obstacles keep r_safe + this clearance [m] from the start window and the target."""

    def sample_scenarios(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` scenarios ``[n, n_p]``: obstacle centres uniform in the arena, each active with
        ``obstacle_active_prob`` (or as many active as a draw from ``obstacle_counts``) and rejected (redrawn)
        if it covers the start window or the target; inactive obstacles at ``inactive_obstacle``; the target
        fixed at ``target``."""
        x0, x1, y0, y1 = self.arena
        sx, sy = self.start[0], self.start[1]
        wx, wy = self.start_window[0], self.start_window[1]
        tx, ty = self.target
        keep = self.r_safe + self.obstacle_clearance
        out = np.empty((n, self.n_p))
        for i in range(n):
            row = []
            active = self._active_obstacles(rng)  # None: drawn one by one below (the default, as always)
            for j in range(self.n_obs):
                if not (rng.uniform() < self.obstacle_active_prob if active is None else active[j]):
                    row += list(self.inactive_obstacle)
                    continue
                for _attempt in range(1000):
                    o = rng.uniform([x0, y0], [x1, y1])
                    # distance from the start window (a box) and from the target
                    dxs = max(abs(o[0] - sx) - wx, 0.0)
                    dys = max(abs(o[1] - sy) - wy, 0.0)
                    if np.hypot(dxs, dys) > keep and np.hypot(o[0] - tx, o[1] - ty) > keep:
                        break
                else:  # pragma: no cover - only with an arena too small for the obstacles
                    o = np.array(self.inactive_obstacle)
                row += list(o)
            out[i] = row + [tx, ty]
        return out

    def _active_obstacles(self, rng: np.random.Generator) -> list[bool] | None:
        """Which obstacles of one scenario are active with ``obstacle_counts``: a count ``k`` drawn from it and
        ``k`` obstacles chosen uniformly; None without it (each obstacle is then drawn active with
        ``obstacle_active_prob`` just before its centre, the stream every dataset so far was drawn from)."""
        if not self.obstacle_counts:
            return None
        k = int(rng.choice(self.n_obs + 1, p=np.asarray(self.obstacle_counts, dtype=float)))
        on = set(rng.choice(self.n_obs, size=k, replace=False).tolist()) if k else set()
        return [j in on for j in range(self.n_obs)]

    def sample_initial_states(self, rng: np.random.Generator, n: int, p: np.ndarray | None = None) -> np.ndarray:
        """``n`` initial states ``[n, nx]`` by ``sample_region``: uniform over the arena (outside the obstacles of
        scenario(s) ``p [n_p]`` or ``[n, n_p]``, heading in ``[-pi, pi)``, speed in ``[0, v_max]``), uniform in
        the start window ``start +- start_window`` (speed clipped to ``[0, v_max]``) or, ``"toward_target"``, the
        same window with the heading ``bearing to the target of p + U(-start_window[2], start_window[2])``. The
        remaining states of the dynamic model start consistently at rest values (r = beta = vdot = delta = 0)."""
        x = np.zeros((n, self.nx))
        if self.sample_region in ("start", "toward_target"):
            c, w = np.array(self.start), np.array(self.start_window)
            x[:, :4] = rng.uniform(c - w, c + w, size=(n, 4))
            x[:, 3] = np.clip(x[:, 3], 0.0, self.v_max)
            if self.sample_region == "toward_target":  # the window's heading offset about the bearing to the target
                pp = np.broadcast_to(np.asarray(self.default_params() if p is None else p, dtype=float),
                                     (n, self.n_p))
                t = self.target_position(pp)
                bearing = np.arctan2(t[:, 1] - x[:, 1], t[:, 0] - x[:, 0])
                x[:, 2] = bearing + (x[:, 2] - c[2])
            return x
        x0, x1, y0, y1 = self.arena
        m = self.sample_margin
        pp = np.broadcast_to(np.asarray(self.default_params() if p is None else p, dtype=float), (n, self.n_p))
        todo = np.arange(n)
        for _ in range(1000):
            k = todo.size
            x[todo, 0] = rng.uniform(x0 + m, x1 - m, k)
            x[todo, 1] = rng.uniform(y0 + m, y1 - m, k)
            clear = self.obstacle_distance(x[todo], pp[todo]) > 0
            todo = todo[~clear]
            if todo.size == 0:
                break
        x[:, 2] = rng.uniform(-np.pi, np.pi, n)
        x[:, 3] = rng.uniform(0.0, self.v_max, n)
        return x

    def _obstacles(self, p):
        return [(p[2 * i], p[2 * i + 1]) for i in range(self.n_obs)]

    def _target(self, p):
        return p[2 * self.n_obs], p[2 * self.n_obs + 1]

    def obstacle_centres(self, p) -> np.ndarray:
        """Obstacle centres ``[..., n_obs, 2]`` [m] of scenarios ``p [..., n_p]`` (an inactive obstacle is parked
        at ``inactive_obstacle``); no validation, NaN propagates."""
        p = np.asarray(p, dtype=float)
        return np.stack([p[..., 0:2 * self.n_obs:2], p[..., 1:2 * self.n_obs:2]], axis=-1)

    def target_position(self, p) -> np.ndarray:
        """Target position ``(p_x, p_y)`` ``[..., 2]`` [m] of scenarios ``p [..., n_p]``; no validation."""
        p = np.asarray(p, dtype=float)
        return p[..., 2 * self.n_obs:2 * self.n_obs + 2]

    # --- shared constraint pieces (values g <= 0) -----------------------------------------------------
    def _position_constraints(self, px, py, p, ops) -> list:
        x0, x1, y0, y1 = self.arena
        g = [px - x1, x0 - px, py - y1, y0 - py]
        for ox, oy in self._obstacles(p):
            # distance form: its gradient in (p_x, p_y) has unit norm, so the tube tightening is exact.
            g.append(self.r_safe - ops.sqrt((px - ox) ** 2 + (py - oy) ** 2 + 1e-12))
        return g

    def _arena_bounds(self) -> tuple:
        """The arena rows of :meth:`_position_constraints` as declared state bounds on ``p_x``, ``p_y``."""
        from seqampc.systems.bounds import box

        x0, x1, y0, y1 = self.arena
        return (*box("x", 0, x0, x1, ("px<=max", "px>=min")), *box("x", 1, y0, y1, ("py<=max", "py>=min")))

    def _position_labels(self) -> tuple[str, ...]:
        return ("px<=max", "px>=min", "py<=max", "py>=min") + tuple(f"obstacle{i + 1}" for i in range(self.n_obs))

    def target_error(self, x, p=None) -> np.ndarray:
        """Distance [m] of the position ``(p_x, p_y)`` from the target ``[...]``."""
        x = np.asarray(x, dtype=float)
        p = np.asarray(self.default_params() if p is None else p, dtype=float)
        return np.hypot(x[..., 0] - p[..., 2 * self.n_obs], x[..., 1] - p[..., 2 * self.n_obs + 1])

    def obstacle_distance(self, X, p) -> np.ndarray:
        """Signed clearance to the nearest obstacle boundary ``[...]`` [m] (negative = collision)."""
        X = np.asarray(X, dtype=float)
        p = np.asarray(p, dtype=float)
        px, py = X[..., 0], X[..., 1]
        d = np.full(px.shape, np.inf)
        for i in range(self.n_obs):
            ox, oy = p[..., 2 * i], p[..., 2 * i + 1]
            d = np.minimum(d, np.hypot(px - ox, py - oy) - self.r_safe)
        return d
