"""Benchmark systems: one definition each, evaluated in CasADi, NumPy and PyTorch.

>>> from seqampc import systems
>>> s = systems.make("quadcopter")
>>> s.nx, s.nu, s.n_p, s.N, s.Ts
(10, 3, 0, 10, 0.1)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from seqampc.errors import SeqampcError
from seqampc.systems.base import CASADI, NUMPY, TORCH, System
from seqampc.systems.dynamic_vehicle import DynamicVehicle
from seqampc.systems.kinematic_vehicle import KinematicVehicle
from seqampc.systems.quadcopter import Quadcopter

__all__ = [
    "CASADI",
    "NUMPY",
    "PRESETS",
    "TORCH",
    "DynamicVehicle",
    "KinematicVehicle",
    "Quadcopter",
    "System",
    "make",
    "names",
    "register",
]

_REGISTRY: dict[str, Callable[..., System]] = {}

PRESETS: dict[str, dict[str, dict]] = {
    # the paper's literal sampling time and horizon for the vehicles (0.4 s horizon); v_max lowered so that a
    # stop fits in the horizon (6 m/s^2 * 0.4 s = 2.4 m/s, with margin; the dynamic vehicle's 0.1 s
    # acceleration lag lowers that to about 1.46 m/s).
    "paper": {
        "quadcopter": {},
        "kinematic_vehicle": {"Ts": 0.01, "N": 40, "v_max": 2.0},
        "dynamic_vehicle": {"Ts": 0.01, "N": 40, "v_max": 1.4, "substeps": 4},
    },
    "wall": {"quadcopter": {"wall": 0.145}},
    # Hose et al.'s box is only ~1-2.5% feasible for this NMPC (large |omega| tips the attitude past 20 deg, and
    # distant states cannot reach the terminal set in 1 s), so rejection sampling there costs ~50 solves per
    # sample. This box (positions and velocities halved, |omega| <= pi) was measured 27% feasible (60 states).
    "compact": {"quadcopter": {"sample_box": (
        (-1.25, 0.5), (-1.25, 1.25), (-1.5, 1.25), (-1.5, 1.5), (-1.5, 1.5), (-2.5, 2.5),
        (-math.pi / 9, math.pi / 9), (-math.pi, math.pi), (-math.pi / 9, math.pi / 9), (-math.pi, math.pi))}},
}


def register(name: str, factory: Callable[..., System]) -> None:
    """Register a user system under ``name`` so ``make(name)`` and the CLI can build it."""
    if not name.isidentifier():
        raise SeqampcError(f"system name {name!r} must be a valid identifier (letters, digits, _)")
    _REGISTRY[name] = factory


def names() -> list[str]:
    """Registered system names."""
    return sorted(_REGISTRY)


def make(name: str, preset: str | None = None, **overrides) -> System:
    """Build a registered system, optionally from a named preset, with config overrides.

    Args:
        name: ``"quadcopter"``, ``"kinematic_vehicle"``, ``"dynamic_vehicle"`` or a registered user system.
        preset: ``None`` (our defaults) or a key of :data:`PRESETS` (e.g. ``"paper"``).
        **overrides: config fields of the system's dataclass.
    """
    if name not in _REGISTRY:
        raise SeqampcError(f"unknown system {name!r}; choose one of {', '.join(names())}")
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
        return factory(**kwargs)
    except TypeError as exc:
        raise SeqampcError(f"{name}: invalid config: {exc}") from None


def from_config(config: dict) -> System:
    """Rebuild a system from :meth:`System.config_dict` output (e.g. stored in a dataset or design file)."""
    cfg = dict(config)
    name = cfg.pop("system", None)
    cfg.pop("model_version", None)
    if name is None:
        raise SeqampcError("config has no 'system' entry; it was not written by seqampc")
    fields = {}
    for k, v in cfg.items():
        fields[k] = _tupleize(v)
    return make(name, **fields)


def _tupleize(v):
    if isinstance(v, list):
        return tuple(_tupleize(a) for a in v)
    return v


register("quadcopter", Quadcopter)
register("kinematic_vehicle", KinematicVehicle)
register("dynamic_vehicle", DynamicVehicle)
