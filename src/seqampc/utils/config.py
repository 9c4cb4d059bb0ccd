"""Typed config fields: validation of dataclass configs and parsing of ``--set FIELD=VALUE`` strings.

Every config of the package (a system, ``ExpertConfig``, ``DesignConfig``, ``TrainConfig``, ``EvalConfig``) is a
dataclass whose field annotations say what a value must be. :func:`check_fields` enforces them at construction
(from Python, a config file or the command line alike) and :func:`parse_field` turns a command-line string into
such a value, so both refuse the same things with one line that names the field:

* ``float``: a real number (an ``int`` is converted: ``2`` and ``2.0`` are the same config), finite — NaN and
  +-inf are refused; ``int``: an integer (not a bool, not ``2.0``); ``bool``; ``str``;
* ``X | None``: ``None`` or an ``X``; ``tuple[X, Y]`` (that many entries) and ``tuple[X, ...]`` (any number),
  nested, from a tuple, list or 1-d array (stored as a tuple);
* anything else (``dict``, ``Any``, classes) is left to the config's own checks.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import numbers
import sys
import types
import typing
from functools import lru_cache

from seqampc.errors import SeqampcError

__all__ = ["check_fields", "describe", "field_types", "parse_field"]

_MISSING = object()


@lru_cache(maxsize=None)
def field_types(cls) -> dict:
    """``{field name: resolved annotation}`` of a dataclass (``{}`` if its annotations cannot be resolved)."""
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - resolve field by field: one annotation we cannot evaluate is not checked
        hints = {}
        for klass in reversed(cls.__mro__):
            ns = vars(sys.modules.get(klass.__module__, None) or types.SimpleNamespace())
            for name, ann in vars(klass).get("__annotations__", {}).items():
                try:
                    hints[name] = eval(ann, dict(ns)) if isinstance(ann, str) else ann  # noqa: S307 - own source
                except Exception:  # noqa: BLE001
                    hints.pop(name, None)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.name in hints}


def _optional(tp):
    """``X`` for ``X | None`` / ``Optional[X]``, else ``None``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _tuple_args(tp):
    """``(element types, variadic)`` for ``tuple[...]`` annotations, else ``None``."""
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return (args[0],), True
        return args, False
    return None


def describe(tp, example=_MISSING) -> str:
    """What a value of annotation ``tp`` looks like, e.g. ``"a float (e.g. 2.5)"`` (``example``: the default)."""
    if example is _MISSING or example is None:
        example = _EXAMPLES.get(_optional(tp) or tp, _MISSING)
        ta = _tuple_args(_optional(tp) or tp)
        if ta is not None and ta[0][0] is float:
            example = (0.0, 1.0) if ta[1] else tuple(float(i) for i in range(len(ta[0])))
    return _what(tp) + ("" if example is _MISSING else f" (e.g. {_show(example)})")


_EXAMPLES = {float: 2.5, int: 10}


def _what(tp) -> str:
    inner = _optional(tp)
    if inner is not None:
        return f"{_what(inner)} or none"
    ta = _tuple_args(tp)
    if ta is not None:
        args, variadic = ta
        if variadic:
            return f"a tuple of {_plural(args[0])}"
        if len(set(args)) == 1:
            return f"a tuple of {len(args)} {_plural(args[0])}"
        return f"a tuple ({', '.join(_plural(a, one=True) for a in args)})"
    return {float: "a float", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


def _plural(tp, one=False) -> str:
    names = {float: ("float", "floats"), int: ("integer", "integers"), bool: ("bool", "bools"),
             str: ("string", "strings")}
    if tp in names:
        return names[tp][0 if one else 1]
    ta = _tuple_args(tp)
    if ta is not None:
        return "tuple" if one else "tuples"
    return str(tp)


def _show(v) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(_show(a) for a in v) + ("," if len(v) == 1 else "") + ")"
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, str) else str(v)


def _coerce(name: str, value, tp):
    """``value`` checked against ``tp`` (converted where harmless: int -> float, list -> tuple)."""
    inner = _optional(tp)
    if inner is not None:
        return None if value is None else _coerce(name, value, inner)
    ta = _tuple_args(tp)
    if ta is not None:
        args, variadic = ta
        if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
            value = value.tolist()  # a NumPy array
        if not isinstance(value, (tuple, list)):
            raise SeqampcError(f"{name} must be {_what(tp)}; got {value!r}")
        if not variadic and len(value) != len(args):
            raise SeqampcError(f"{name} must be {_what(tp)}; got {len(value)} entries: {value!r}")
        types_ = args * len(value) if variadic else args
        return tuple(_coerce(f"{name}[{i}]", v, t) for i, (v, t) in enumerate(zip(value, types_)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise SeqampcError(f"{name} must be a number; got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise SeqampcError(f"{name} must be a finite number; got {value}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise SeqampcError(f"{name} must be an integer; got {value!r}")
        return int(value)
    if tp is bool:
        if type(value).__name__ not in ("bool", "bool_"):
            raise SeqampcError(f"{name} must be true or false; got {value!r}")
        return bool(value)
    if tp is str:
        if not isinstance(value, str):
            raise SeqampcError(f"{name} must be a string; got {value!r}")
        return value
    return value  # dict, Any, classes: the config's own checks


def check_fields(obj, where: str = "") -> None:
    """Check every annotated field of the dataclass instance ``obj`` (see the module docstring) and store the
    converted values on it (also for frozen dataclasses). Raises :class:`SeqampcError` naming the field, prefixed
    by ``where`` (e.g. ``"kinematic_vehicle: "``)."""
    for name, tp in field_types(type(obj)).items():
        value = getattr(obj, name)
        try:
            new = _coerce(name, value, tp)
        except SeqampcError as exc:
            raise SeqampcError(f"{where}{exc}") from None
        if new is not value:
            object.__setattr__(obj, name, new)


# ---------------------------------------------------------------------------------------------------------------
# command-line strings
# ---------------------------------------------------------------------------------------------------------------
_NONFINITE = {"nan": math.nan, "inf": math.inf, "infinity": math.inf}
_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _literal(node):
    """A restricted ``ast.literal_eval`` that also reads ``nan``/``inf``/``Infinity`` (refused later, by name)."""
    if isinstance(node, ast.Expression):
        return _literal(node.body)
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_literal(e) for e in node.elts)
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name):
        key = node.id.lower()
        if key in _NONFINITE:
            return _NONFINITE[key]
        if key in ("none", "null"):
            return None
        if key in ("true", "false"):
            return key == "true"
        return node.id  # a bare word: a string
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _literal(node.operand)
        if isinstance(v, numbers.Real) and not isinstance(v, bool):
            return -v if isinstance(node.op, ast.USub) else +v
    raise ValueError("not a literal")


def _scalar(text: str, tp):
    """One scalar from its text, or raise ``ValueError``."""
    t = text.strip()
    if tp is float:
        return float(t)  # "2", "2.5", "1e-3", and also "nan", "inf", "-Infinity" (refused by name later); not "abc"
    if tp is int:
        return int(t)
    if tp is bool:
        if t.lower() in _TRUE:
            return True
        if t.lower() in _FALSE:
            return False
        raise ValueError(t)
    if tp is str:
        if len(t) >= 2 and t[0] == t[-1] and t[0] in "'\"":
            return t[1:-1]
        return t
    raise ValueError(t)


def _from_literal(v, tp):
    """A parsed literal (:func:`_literal`) as a value of ``tp`` (int -> float; a scalar for ``tuple[X, ...]`` is a
    1-tuple), or raise ``ValueError``; NaN/inf pass here and are refused by :func:`_coerce` with the field's name."""
    inner = _optional(tp)
    if inner is not None:
        return None if v is None else _from_literal(v, inner)
    ta = _tuple_args(tp)
    if ta is not None:
        args, variadic = ta
        if not isinstance(v, tuple):
            v = (v,) if variadic else v
        if not isinstance(v, tuple) or (not variadic and len(v) != len(args)):
            raise ValueError(v)
        return tuple(_from_literal(a, t) for a, t in zip(v, args * len(v) if variadic else args))
    if tp is float and isinstance(v, numbers.Real) and not isinstance(v, bool):
        return float(v)
    if tp is int and isinstance(v, int) and not isinstance(v, bool):
        return v
    if tp is bool and isinstance(v, bool):
        return v
    if tp is str and isinstance(v, str):
        return v
    raise ValueError(v)


def parse_field(name: str, text: str, tp, default=_MISSING):
    """The value of field ``name`` (annotation ``tp``) written as ``text`` on the command line.

    Scalars are read by their type (``float("2")`` is ``2.0``; ``true/false``; a string as is); tuples as Python
    literals (``(0.0, 1.0)``, ``0,1``); ``none`` for ``X | None``. Never ``eval``. Raises :class:`SeqampcError`
    ``"FIELD expects a float (e.g. 2.5), got 'abc'"``, or, for NaN and +-inf, ``"FIELD must be a finite number"``.
    """
    t = text.strip()
    try:
        inner = _optional(tp)
        if inner is not None and t.lower() in ("none", "null"):
            value = None
        elif (inner or tp) in (float, int, bool, str):
            value = _scalar(t, inner or tp)
        elif _tuple_args(inner or tp) is not None:
            value = _from_literal(_literal(ast.parse(t, mode="eval")), tp)
        else:  # an annotation we do not know: a Python literal, else the text
            try:
                return ast.literal_eval(t)
            except (ValueError, SyntaxError):
                return t
    except (ValueError, SyntaxError, TypeError, RecursionError):
        raise SeqampcError(f"{name} expects {describe(tp, default)}, got {text!r}") from None
    return _coerce(name, value, tp)
