"""Benchmark systems: one definition each, evaluated in CasADi, NumPy and PyTorch.

>>> from seqampc import systems
>>> s = systems.make("quadcopter")
>>> s.nx, s.nu, s.n_p, s.N, s.Ts
(10, 3, 0, 10, 0.1)
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.systems.base import CASADI, CONSTRAINT_KINDS, FORMER_SYSTEM_FIELDS, NUMPY, TORCH, System  # noqa: F401
from seqampc.systems.bounds import Bound, box, resolve as _resolve_bounds
from seqampc.systems.dynamic_vehicle import DynamicVehicle
from seqampc.systems.kinematic_vehicle import KinematicVehicle
from seqampc.systems.quadcopter import Quadcopter
from seqampc.systems.settings import MOVED, AnchorProtocol, EvaluationSettings, SolverHints

__all__ = [
    "CASADI",
    "ARENA",
    "Bound",
    "ENTRY_POINT_GROUP",
    "AnchorProtocol",
    "EvaluationSettings",
    "NUMPY",
    "PRESETS",
    "REACH",
    "TORCH",
    "DynamicVehicle",
    "KinematicVehicle",
    "Quadcopter",
    "MODULES_ENV",
    "SolverHints",
    "System",
    "box",
    "check_contract",
    "from_config",
    "load_modules",
    "make",
    "modules_for",
    "names",
    "register",
    "task_preset",
    "user_modules",
]

_REGISTRY: dict[str, Callable[..., System]] = {}

ARENA: dict = {"N": 40, "Ts": 0.05, "r_safe": 1.0, "obstacle_counts": (), "obstacle_active_prob": 0.8,
               "sample_region": "arena", "eval_duration": 8.0}
"""The vehicle task of system preset ``arena``: the defaults of both vehicles (today's task)."""

REACH: dict[str, dict] = {
    "kinematic_vehicle": {"N": 25, "Ts": 0.16, "r_safe": 0.5, "obstacle_counts": (0.2, 0.4, 0.4),
                          "sample_region": "toward_target", "start": (0.0, 0.2, 0.54, 0.5),
                          "start_window": (0.3, 0.3, 0.35, 0.5), "reverse_weight": 1000.0, "eval_duration": 6.0},
    "dynamic_vehicle": {"N": 40, "Ts": 0.1, "r_safe": 1.2, "obstacle_counts": (0.2, 0.4, 0.4),
                        "sample_region": "toward_target", "start": (0.0, 0.2, 0.54, 0.5),
                        "start_window": (0.3, 0.3, 0.35, 0.5), "obstacle_clearance": 0.8,
                        "reverse_weight": 1000.0, "eval_duration": 6.0},
}
"""The vehicle task of system preset ``reach`` (issue #23): a task the expert finishes. Where the paper's text is
silent or contradicts itself it follows the paper's code (REFERENCE.md section 4); each choice and why:

* **Horizon 4 s**: kinematic ``N = 25``, ``Ts = 0.16 s``; dynamic ``N = 40``, ``Ts = 0.1 s`` (the paper's code;
  its text says ``Ts = 0.01 s``, ``N = 40``, a 0.4 s horizon in which no car sees past an obstacle, preset
  ``paper``). The yaw rate is capped (kinematic: ``delta_max = 25 deg/s``), so the heading a plan can change is
  ``4 s * 0.436 rad/s = 100 deg`` against 50 deg with our 2 s default. The dynamic vehicle keeps 8 RK4
  sub-steps: h = 12.5 ms, h |lambda|max = 1.8, inside RK4's stability interval (2.79; ``substeps``).
* **Starts around the start pose** (the paper's text: "sampled from p_x, p_y windows around the start"):
  position ``(0, 0.2) +- 0.3 m`` (the paper's figure starts at (0, 0.2)), speed ``0.5 +- 0.5 m/s``, heading
  within ``+- 0.35 rad`` (20 deg) of the bearing to the target (``sample_region = "toward_target"``; the paper's
  code draws its dynamic vehicle's heading as that bearing + N(0, 20 deg)). ``start[2] = 0.54 rad`` is the
  bearing from (0, 0.2) to the target (3, 2) (``default_initial_state``).
* **Obstacles**: 0 / 1 / 2 active in 20 / 40 / 40 % of scenarios (``obstacle_counts``, the paper's code and the
  ``anchor`` preset), centres uniform in the arena clear of the start window and the target (ours: the paper's
  code places them along the start-goal line in a +-20 m arena; in our 5.7 m x 4.1 m arena an obstacle of
  r_safe 1.2 m cannot sit between the start window and the target with the clearance every obstacle keeps).
* **r_safe** 0.5 m (kinematic), 1.2 m (dynamic): the paper's code's ``r_safe_value`` (its text leaves it open).
* **Obstacle clearance** (dynamic: ``obstacle_clearance = 0.8`` m, so centres keep r_safe + 0.8 = 2 m from the
  start window and the target; kinematic: the default 0.3 m): the car's turning radius at full steer is
  ``(l_f + l_r) / tan(25 deg) = 5.5 m``, so an obstacle of 1.2 m close to the start traps it: with 0.3 m, 3 of 16
  expert rollouts stopped 0.12-0.14 m in front of an obstacle within 0.8 m of the start and never reached the
  target (81% reached); with 0.8 m, 16 of 16 by 3 s. (The paper's code keeps obstacles 3 m from the start.)
* **reverse_weight = 1000** [1/(m/s)^2]: reversing priced in the stage cost (the field's docstring). Without it
  the dynamic expert overshoots the target by ~0.12 m (the 0.1 s acceleration lag) and backs up at ``v_min`` (9%
  of its steps); with it, it settles at less than 0.004 m/s within 0.08 m of the target and never reaches the
  bound; the kinematic expert reverses in 9% instead of 27% of its steps, all within 0.09 m of the target.
* **Evaluation duration** ``eval_duration = 6 s`` for both: twice the time after which the expert is within the
  target tolerance (0.2 m) from 90% of the feasible test starts on the nominal plant (kinematic 2.9 s, dynamic
  2.6 s), rounded up to a second, so that a policy half as fast as the expert still counts (the kinematic
  vehicle's 6 s are 38 steps of 0.16 s, 6.08 s); the expert itself is there from 100% of them
  (``benchmarks/results/vehicle_task.md``).
* Kept from the default task: the arena, the target (3, 2) at rest, ``v_max``, the cost weights (the paper's),
  the safe-stop terminal set, the input disturbance.
"""

PRESETS: dict[str, dict[str, dict]] = {
    # the paper's literal sampling time and horizon for the vehicles (0.4 s horizon); v_max lowered so that a
    # stop fits in the horizon (6 m/s^2 * 0.4 s = 2.4 m/s, with margin; the dynamic vehicle's 0.1 s
    # acceleration lag lowers that to about 1.46 m/s).
    "paper": {
        "quadcopter": {},
        "kinematic_vehicle": {"Ts": 0.01, "N": 40, "v_max": 2.0},
        "dynamic_vehicle": {"Ts": 0.01, "N": 40, "v_max": 1.4, "substeps": 4},
    },
    # today's vehicle task by name (the defaults, spelt out so that the name keeps meaning this task): starts
    # anywhere in the arena with any heading, 2 s horizons, r_safe 1 m, each obstacle active with probability 0.8,
    # 8 s evaluations (the expert finishes 16% of them; benchmarks/results/vehicle_task.md)
    "arena": {name: dict(ARENA) for name in ("kinematic_vehicle", "dynamic_vehicle")},
    # a vehicle task the expert can finish (issue #23; the choices and why: REACH below)
    "reach": {name: dict(REACH[name]) for name in ("kinematic_vehicle", "dynamic_vehicle")},
    "wall": {"quadcopter": {"wall": 0.145}},
    # the anchor implementation's test scenarios (`seqampc evaluate --protocol anchor`): 0 / 1 / 2 obstacles in
    # 20 / 40 / 40 %; the obstacle-count distribution is a sampling field, so the system hash (and the design)
    # stay those of the default config
    "anchor": {"quadcopter": {}, "kinematic_vehicle": {"obstacle_counts": (0.2, 0.4, 0.4)},
               "dynamic_vehicle": {"obstacle_counts": (0.2, 0.4, 0.4)}},
    # Hose et al.'s box is only ~1-2.5% feasible for this NMPC (large |omega| tips the attitude past 20 deg, and
    # distant states cannot reach the terminal set in 1 s), so rejection sampling there costs ~50 solves per
    # sample. This box (positions and velocities halved, |omega| <= pi) was measured 27% feasible (60 states).
    "compact": {"quadcopter": {"sample_box": (
        (-1.25, 0.5), (-1.25, 1.25), (-1.5, 1.25), (-1.5, 1.5), (-1.5, 1.5), (-2.5, 2.5),
        (-math.pi / 9, math.pi / 9), (-math.pi, math.pi), (-math.pi / 9, math.pi / 9), (-math.pi, math.pi))}},
}


def register(name: str, factory: Callable[..., System]) -> None:
    """Register a user system under ``name`` so ``make(name)`` and the CLI can build it.

    ``factory`` is normally the system's class (a frozen dataclass subclass of :class:`System`); it is checked
    against the system contract here (README, "Bring your own system"), so a missing member is one line at
    import time rather than an ``AttributeError`` deep inside the design or the expert.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise SeqampcError(f"system name {name!r} must be a valid identifier (letters, digits, _)")
    if isinstance(factory, type) and issubclass(factory, System):
        check_contract(factory)
    elif not callable(factory):
        raise SeqampcError(f"register({name!r}, ...): the factory must be a System subclass or a callable")
    _REGISTRY[name] = factory


_REQUIRED = {
    "_rhs": "the model: dx/dt (integrator 'rk4') or the Euler rate (integrator 'euler') over component lists",
    "_constraints": "the constraint values g(x, u, p) <= 0",
    "constraint_labels": "one label per constraint value",
    "_reference": "the set point (x_ref, u_ref)",
    "Q": "the state weight [nx, nx]",
    "R": "the input weight [nu, nu]",
    "operating_box": "(x_lo, x_hi, u_lo, u_hi), the region the design covers",
    "sample_initial_states": "the sampler of initial states for datasets and evaluations",
}
_REQUIRED_STOP = {
    "_terminal_equalities": "h(x) = 0 of the stopped state",
    "_hold_input": "the terminal controller that brakes to rest and holds",
}


def check_contract(cls: type) -> None:
    """Refuse (one :class:`SeqampcError` line naming what is missing) a System subclass that does not define
    every member the design, the expert and the datasets use."""
    n = getattr(cls, "name", cls.__name__)
    if "__dataclass_fields__" not in cls.__dict__ or not cls.__dataclass_params__.frozen:
        raise SeqampcError(f"system {n}: decorate the class with @dataclass(frozen=True) (its fields are the config)")
    missing = [f"{k} ({why})" for k, why in _REQUIRED.items() if getattr(cls, k, None) is getattr(System, k, None)]
    if getattr(cls, "terminal", None) == "stop":
        missing += [f"{k} ({why})" for k, why in _REQUIRED_STOP.items() if getattr(cls, k) is getattr(System, k)]
        if not getattr(cls, "stop_states", ()) and cls.project_stopped is System.project_stopped:
            missing.append("stop_states or project_stopped (the states that are zero in a stopped state, or the "
                           "projection onto the stopped set; the design verifies the stop set with it)")
    if "disturbance" not in {f.name for f in dataclasses.fields(cls)} and not hasattr(cls, "disturbance"):
        missing.append("disturbance (the input disturbance bound epsilon, a float config field)")
    if missing:
        raise SeqampcError(f"system {n} does not define {'; '.join(missing)}")
    if getattr(cls, "terminal", None) not in ("ellipsoid", "stop"):
        raise SeqampcError(f"system {n}: terminal must be 'ellipsoid' or 'stop'; got {cls.terminal!r}")
    if getattr(cls, "integrator", None) not in ("rk4", "euler"):
        raise SeqampcError(f"system {n}: integrator must be 'rk4' or 'euler'; got {cls.integrator!r}")
    for what in ("state", "input"):
        labels, units = getattr(cls, f"{what}_labels", ()), getattr(cls, f"{what}_units", ())
        if not labels or not all(isinstance(a, str) for a in labels):
            raise SeqampcError(f"system {n}: {what}_labels must be a non-empty tuple of names (their number is "
                               f"{'nx' if what == 'state' else 'nu'})")
        if units and len(units) != len(labels):
            raise SeqampcError(f"system {n}: {what}_units needs one unit per entry of {what}_labels")
    nx = len(cls.state_labels)
    for what in ("position_indices", "stop_states"):
        idx = getattr(cls, what, ())
        if not isinstance(idx, tuple) or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < nx
                                                 for i in idx):
            raise SeqampcError(f"system {n}: {what} must be a tuple of state indices in [0, {nx}); got {idx!r}")
    fields = {f.name for f in dataclasses.fields(cls)}
    for old, where in MOVED.items():  # a declaration of before the settings objects would be silently ignored
        if old in FORMER_SYSTEM_FIELDS and old in fields:
            continue  # a config field (the vehicles' eval_duration) that the evaluation property reads
        if old in fields or any(old in vars(k) for k in cls.__mro__):
            raise SeqampcError(f"system {n}: {old} is no longer read; declare {where} (seqampc.systems.settings)")
    for what, kind in (("evaluation", EvaluationSettings), ("solver_hints", SolverHints)):
        v = getattr(cls, what, None)
        if what in fields or not (isinstance(v, kind) or isinstance(v, property)):
            raise SeqampcError(f"system {n}: {what} must be a class attribute {kind.__name__}(...) (ClassVar, not a "
                               f"config field) or a property returning one; got {v!r}")
    if "eval_duration" in fields and not isinstance(cls.evaluation, property):
        raise SeqampcError(f"system {n}: the config field eval_duration is not read; define evaluation as a "
                           f"property returning EvaluationSettings(duration=self.eval_duration, ...)")


def _check_instance(s: System) -> None:
    """Sizes that only an instance can tell: Q, R, the operating box and g against the labels."""
    nx, nu = s.nx, s.nu
    if np.shape(s.Q) != (nx, nx) or np.shape(s.R) != (nu, nu):
        raise SeqampcError(f"system {s.name}: Q must be [{nx}, {nx}] and R [{nu}, {nu}]; got {np.shape(s.Q)} and "
                           f"{np.shape(s.R)}")
    box = s.operating_box()
    if len(box) != 4 or [np.shape(b) for b in box] != [(nx,), (nx,), (nu,), (nu,)]:
        raise SeqampcError(f"system {s.name}: operating_box() must return (x_lo [{nx}], x_hi [{nx}], u_lo [{nu}], "
                           f"u_hi [{nu}])")
    for what, kind in (("evaluation", EvaluationSettings), ("solver_hints", SolverHints)):
        if not isinstance(getattr(s, what), kind):
            raise SeqampcError(f"system {s.name}: {what} must be a {kind.__name__}; got "
                               f"{type(getattr(s, what)).__name__}")
    if s.terminal == "ellipsoid" and s.n_p:
        raise SeqampcError(f"system {s.name}: an ellipsoid terminal set is designed around one set point and needs "
                           f"n_p = 0; use terminal = 'stop' with scenario parameters")
    p = s.default_params() if s.n_p else None
    xr, ur = s.reference(p)
    g = s.constraints(xr, ur, p)
    if g.shape != (s.n_g,):
        raise SeqampcError(f"system {s.name}: _constraints returns {g.shape[-1]} values but constraint_labels "
                           f"has {s.n_g}; give one label per constraint")
    _resolve_bounds(s)  # the declared bounds match their rows exactly


def names() -> list[str]:
    """Registered system names (including those of installed packages' ``seqampc.systems`` entry points)."""
    _discover()
    return sorted(_REGISTRY)


ENTRY_POINT_GROUP = "seqampc.systems"
"""Installed packages register systems with an entry point in this group, e.g. in their pyproject.toml
``[project.entry-points."seqampc.systems"] my_system = "mypkg.systems:MySystem"`` (a System subclass or factory,
registered under the entry point's name) or ``= "mypkg.systems"`` (a module that registers when imported)."""

_DISCOVERED = False


def _discover() -> None:
    """Load the ``seqampc.systems`` entry points once per process (on first need, so startup does not pay)."""
    global _DISCOVERED
    if _DISCOVERED:
        return
    _DISCOVERED = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:
            continue
        try:
            obj = ep.load()
        except Exception as exc:  # noqa: BLE001 - a plugin may raise anything
            first = (str(exc).strip().splitlines() or [""])[0]
            raise SeqampcError(f"the {ENTRY_POINT_GROUP} entry point {ep.name} = {ep.value!r} failed to load: "
                               f"{type(exc).__name__}{': ' + first if first else ''}") from None
        if ep.name not in _REGISTRY and not isinstance(obj, type(sys)):
            register(ep.name, obj)


def make(name: str, preset: str | None = None, **overrides) -> System:
    """Build a registered system, optionally from a named preset, with config overrides.

    Args:
        name: ``"quadcopter"``, ``"kinematic_vehicle"``, ``"dynamic_vehicle"`` or a registered user system.
        preset: ``None`` (our defaults) or a key of :data:`PRESETS` (e.g. ``"paper"``).
        **overrides: config fields of the system's dataclass.
    """
    if name not in _REGISTRY:
        _discover()
    if name not in _REGISTRY:
        raise SeqampcError(f"unknown system {name!r}; choose one of {', '.join(names())} (a user system is "
                           f"registered by its module: pass --module MODULE or set {MODULES_ENV})")
    kwargs: dict = {}
    if preset is not None:
        if preset not in PRESETS:
            raise SeqampcError(f"unknown preset {preset!r}; choose one of {', '.join(sorted(PRESETS))}")
        kwargs.update(PRESETS[preset].get(name, {}))
    kwargs.update(overrides)
    factory = _REGISTRY[name]
    if dataclasses.is_dataclass(factory):
        valid = {f.name for f in dataclasses.fields(factory)}
        bad = sorted(set(kwargs) - valid)
        if bad:
            raise SeqampcError(f"{name} has no config field(s) {', '.join(bad)}; valid fields: {', '.join(sorted(valid))}")
    try:
        system = factory(**kwargs)
    except TypeError as exc:
        raise SeqampcError(f"{name}: invalid config: {exc}") from None
    if isinstance(system, System):
        _check_instance(system)
    return system


def task_preset(system: System) -> str:
    """The task ``system`` poses, by name: the :data:`PRESETS` entry that sets fields for ``system.name`` and
    builds exactly its config (e.g. ``"reach"``, ``"arena"`` for the vehicles' defaults, ``"compact"``), else
    ``"default"`` (our defaults of a system no preset names) or ``"custom"`` (any other config). Evaluation reports
    name the task of every row with it."""
    cfg = system.config_dict()
    if system.name not in _REGISTRY:
        return "custom"
    found = []
    for preset in sorted(PRESETS):
        fields = PRESETS[preset].get(system.name)
        if fields and make(system.name, preset=preset).config_dict() == cfg:
            found.append(preset)
    if found:
        return "/".join(found)
    try:
        default = make(system.name).config_dict()
    except SeqampcError:
        return "custom"
    return "default" if default == cfg else "custom"


def from_config(config: dict, modules: Iterable[str] = ()) -> System:
    """Rebuild a system from :meth:`System.config_dict` output (e.g. stored in a dataset or design file).

    ``modules`` are the user modules recorded with the artefact (:func:`modules_for`); they are named in the
    error when the system is not registered, never imported from here (a file must not run code by itself).
    """
    cfg = dict(config)
    name = cfg.pop("system", None)
    cfg.pop("model_version", None)
    if name is None:
        raise SeqampcError("config has no 'system' entry; it was not written by seqampc")
    if name not in _REGISTRY:
        _discover()
    if name not in _REGISTRY:
        recorded = [m for m in modules if isinstance(m, str) and m]
        hint = (f"pass --module {' --module '.join(recorded)} (recorded with it)" if recorded
                else "pass --module MODULE, the module that calls seqampc.systems.register")
        raise SeqampcError(f"system {name!r} is not registered; {hint}, or set {MODULES_ENV}")
    fields = {}
    for k, v in cfg.items():
        fields[k] = _tupleize(v)
    return make(name, **fields)


# --------------------------------------------------------------------------------------------------------------
# user modules: imported before a command runs (CLI --module, $SEQAMPC_MODULES) and in every worker process
# --------------------------------------------------------------------------------------------------------------
MODULES_ENV = "SEQAMPC_MODULES"
"""Environment variable naming user modules to import, separated by ``os.pathsep`` (``:`` on Linux)."""

_LOADED: dict[str, str] = {}  # spec (absolute .py path or dotted name) -> the module's name in sys.modules


def _is_path(spec: str) -> bool:
    return spec.endswith(".py") or os.sep in spec or (os.altsep is not None and os.altsep in spec)


def _normalise(spec: str) -> str:
    return str(Path(spec).expanduser().resolve()) if _is_path(spec) else spec


def _import_file(path: str) -> str:
    import importlib.util

    p = Path(path)
    if not p.is_file():
        raise SeqampcError(f"--module {path}: no such file (give a path to a .py file or a dotted module name)")
    import hashlib

    tag = hashlib.sha256(path.encode()).hexdigest()[:8]
    name = p.stem if p.stem.isidentifier() and p.stem not in sys.modules else f"_seqampc_user_{p.stem}_{tag}"
    spec = importlib.util.spec_from_file_location(name, p)
    if spec is None or spec.loader is None:
        raise SeqampcError(f"--module {path}: not a Python source file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class body runs
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return name


def _import_name(name: str) -> str:
    import importlib

    if not all(part.isidentifier() for part in name.split(".")):
        raise SeqampcError(f"--module {name!r} is neither a dotted module name nor a path to a .py file")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())  # like `python -m`: modules in the current directory are found
    importlib.import_module(name)
    return name


def load_modules(specs: Iterable[str]) -> tuple[str, ...]:
    """Import user modules (each calls :func:`register` for its systems); returns their normalised specs.

    Each spec is a dotted module name (importable from ``sys.path`` or the current directory) or a path to a
    ``.py`` file. A module already loaded is not imported again. Any failure (missing module or file, an
    exception while the module runs) is one :class:`SeqampcError` line naming the spec.
    """
    done = []
    for raw in specs:
        spec = str(raw).strip()
        if not spec:
            continue
        key = _normalise(spec)
        if key not in _LOADED:
            try:
                _LOADED[key] = _import_file(key) if _is_path(spec) else _import_name(key)
            except SeqampcError:
                raise
            except ModuleNotFoundError as exc:
                raise SeqampcError(f"--module {spec}: no module named {exc.name!r} (searched sys.path and the "
                                   f"current directory); give a dotted module name or a path to a .py file") from None
            except BaseException as exc:  # noqa: BLE001 - a user module may raise anything, even SystemExit
                if isinstance(exc, KeyboardInterrupt):
                    raise
                first = (str(exc).strip().splitlines() or [""])[0]
                raise SeqampcError(f"--module {spec}: importing it raised {type(exc).__name__}"
                                   + (f": {first}" if first else "")) from None
        done.append(key)
    return tuple(done)


def env_modules() -> list[str]:
    """The specs in ``$SEQAMPC_MODULES`` (``os.pathsep``-separated; empty entries ignored)."""
    return [s for s in os.environ.get(MODULES_ENV, "").split(os.pathsep) if s.strip()]


def user_modules() -> tuple[str, ...]:
    """Specs of the user modules loaded in this process, in load order (absolute paths for files)."""
    return tuple(_LOADED)


def modules_for(system: System) -> list[str]:
    """What another process must :func:`load_modules` to rebuild ``system``: the loaded user modules, plus the
    module defining its class when that is an importable user module (not ``__main__``, not seqampc's own)."""
    out = list(_LOADED)
    mod = type(system).__module__
    if mod not in _LOADED.values() and mod not in ("__main__", "__mp_main__") and mod.split(".")[0] != "seqampc":
        out.append(mod)
    return out


def _tupleize(v):
    if isinstance(v, list):
        return tuple(_tupleize(a) for a in v)
    return v


register("quadcopter", Quadcopter)
register("kinematic_vehicle", KinematicVehicle)
register("dynamic_vehicle", DynamicVehicle)
