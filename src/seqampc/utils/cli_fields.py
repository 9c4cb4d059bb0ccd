"""Command-line options derived from the fields of a config dataclass (``TrainConfig``, ``EvalConfig``, ...).

Convention: every documented config field carries an attribute docstring, the string literal right below it::

    epochs: int = 1000
    '''Maximum number of epochs.'''

:func:`add_field_options` turns chosen fields into ``argparse`` options: the flag from the field name
(``batch_size`` -> ``--batch-size``), the help from the docstring's first sentence plus the real default
(``"Minibatch size (default 256)"``), and ``default=None``, which means "the dataclass default", so only what the
user typed reaches the config. A ``bool`` field becomes a switch (``--disturbance`` sets True; a field that
defaults to True needs a flag such as ``--no-figures``, which sets False). :func:`field_values` parses what was
given by the field's annotation (:func:`seqampc.utils.config.parse_field`: errors name the option, NaN and inf
are refused), and :func:`option_errors` renames the field to its option in the config's own one-line errors.

The fields are read from the module's source with :mod:`ast`, without importing it: building the parser costs no
torch or CasADi import (``seqampc --help`` stays fast), and neither does parsing the values.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import importlib.util
import re
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from seqampc.errors import SeqampcError

__all__ = ["FieldInfo", "add_field_options", "config_fields", "field_values", "option_errors", "option_name"]

_NO_DEFAULT = object()
_TYPES = {"int": int, "float": float, "str": str, "bool": bool, "tuple": tuple, "None": None, "dict": dict}


@dataclass(frozen=True)
class FieldInfo:
    """One field of a config dataclass as its source declares it."""

    name: str
    annotation: object
    """The resolved annotation (``int``, ``float | None``, ``tuple[float, ...]``; ``object`` if not a simple one)."""
    default: object
    """The default when it is a literal (else the module's ``_NO_DEFAULT``: e.g. a ``default_factory``)."""
    doc: str
    """The attribute docstring ("" if none)."""

    @property
    def help(self) -> str:
        """The docstring's first sentence (without its full stop and reST markup)."""
        text = re.sub(r":\w+:`~?([^`]+)`", r"\1", " ".join(self.doc.split())).replace("``", "")  # reST roles
        m = re.match(r"(.+?[^.\s]{2})\.(\s|$)", text)  # a full stop after a word, not "e.g." nor "1e-3."
        return (m.group(1) if m else text.rstrip(".")).strip()


def option_name(field: str) -> str:
    """``batch_size`` -> ``--batch-size``."""
    return "--" + field.replace("_", "-")


def _module_file(module: str) -> Path:
    """The source file of ``module`` without importing it (nor its packages)."""
    mod = sys.modules.get(module)
    if mod is not None and getattr(mod, "__file__", None):
        return Path(mod.__file__)
    top, *rest = module.split(".")
    spec = importlib.util.find_spec(top)
    if spec is None or not spec.submodule_search_locations:
        raise SeqampcError(f"cannot find the source of {module}")
    base = Path(next(iter(spec.submodule_search_locations))).joinpath(*rest)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    raise SeqampcError(f"cannot find the source of {module}")


def _annotation(node) -> object:
    """An annotation node evaluated over builtin names only (``object`` for anything else)."""
    try:
        return eval(compile(ast.Expression(node), "<annotation>", "eval"), {"__builtins__": {}}, _TYPES)  # noqa: S307
    except Exception:  # noqa: BLE001 - a class or a name of the module: not a command-line type
        return object


def _base_spec(tree, module: str, name: str) -> str | None:
    """``"package.module:Name"`` of a base class named ``name`` in ``module``'s source (defined there or imported
    with ``from ... import``), None for one of neither kind."""
    for n in tree.body:
        if isinstance(n, ast.ClassDef) and n.name == name:
            return f"{module}:{name}"
        if isinstance(n, ast.ImportFrom) and n.module and not n.level:
            for a in n.names:
                if (a.asname or a.name) == name:
                    return f"{n.module}:{a.name}"
    return None


@lru_cache(maxsize=None)
def config_fields(spec: str) -> dict[str, FieldInfo]:
    """``{field: FieldInfo}`` of the dataclass ``spec`` = ``"package.module:ClassName"``, read from its source (the
    fields of its base classes first, as ``dataclasses`` orders them)."""
    module, _, cls = spec.partition(":")
    tree = ast.parse(_module_file(module).read_text())
    node = next((n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls), None)
    if node is None:
        raise SeqampcError(f"{module} defines no class {cls}")
    out: dict[str, FieldInfo] = {}
    for base in node.bases:
        base_spec = _base_spec(tree, module, base.id) if isinstance(base, ast.Name) else None
        if base_spec is not None:
            out.update(config_fields(base_spec))
    body = node.body
    for i, stmt in enumerate(body):
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        default = _NO_DEFAULT
        if stmt.value is not None:
            try:
                default = ast.literal_eval(stmt.value)
            except ValueError:
                pass
        nxt = body[i + 1] if i + 1 < len(body) else None
        doc = (nxt.value.value if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
               and isinstance(nxt.value.value, str) else "")
        out[stmt.target.id] = FieldInfo(stmt.target.id, _annotation(stmt.annotation), default, doc)
    return out


def _show(v) -> str:
    return {True: "true", False: "false", None: "none"}.get(v, str(v)) if isinstance(v, (bool, type(None))) else str(v)


def add_field_options(parser: argparse.ArgumentParser, spec: str, fields, *, flags: dict | None = None,
                      metavars: dict | None = None, helps: dict | None = None) -> None:
    """Add one option per field of ``fields`` of the config ``spec`` (see :func:`config_fields`) to ``parser``.

    ``flags``: another flag for a field (``{"disturbance_bound": "--eps"}``; required for a bool field that
    defaults to True, e.g. ``{"figures": "--no-figures"}``); ``metavars``: the value's placeholder (default: the
    field name in capitals); ``helps``: text appended to the docstring's help (with its own leading space or
    ``;``). Every option has ``dest`` = the field name and ``default=None``."""
    info = config_fields(spec)
    flags, metavars, helps = flags or {}, metavars or {}, helps or {}
    helps = {k: v.replace("%", "%%") for k, v in helps.items()}
    for name in fields:
        if name not in info:
            raise SeqampcError(f"{spec} has no field {name!r}")  # a programming error, said in one line
        f = info[name]
        text = (f.help or name.replace("_", " ")).replace("%", "%%")  # argparse formats help with %
        flag = flags.get(name, option_name(name))
        if f.annotation is bool:
            if f.default is True and flag == option_name(name):
                raise SeqampcError(f"{spec}.{name} defaults to True: give it a switch such as --no-{name}")
            what = f"turn off: {text} (on by default)" if f.default is True else text
            parser.add_argument(flag, dest=name, action="store_const", const=not f.default, default=None,
                                help="".join(b for b in (what, helps.get(name)) if b))
            continue
        shown = "" if f.default is _NO_DEFAULT or (f.default is None and "None" in f.doc) else \
            f" (default {_show(f.default)})"  # "(None: what it means)" in the docstring says it already
        parser.add_argument(flag, dest=name, default=None, metavar=metavars.get(name, name.upper()),
                            help="".join(b for b in (text + shown, helps.get(name)) if b))


def field_values(args, spec: str, fields, *, flags: dict | None = None) -> dict:
    """``{field: value}`` of the options of ``fields`` given on the command line (``None``: not given), each
    parsed by its annotation with :func:`seqampc.utils.config.parse_field`; errors name the option."""
    from seqampc.utils.config import parse_field

    info, flags = config_fields(spec), flags or {}
    out = {}
    for name in fields:
        v = getattr(args, name, None)
        if v is None:
            continue
        f = info[name]
        if isinstance(v, str) and f.annotation is not object:
            default = None if f.default is _NO_DEFAULT else f.default
            v = parse_field(flags.get(name, option_name(name)), v, f.annotation, default)
        out[name] = v
    return out


@contextlib.contextmanager
def option_errors(fields, *, flags: dict | None = None):
    """Inside: a :class:`SeqampcError` of a config that starts with one of ``fields`` (after an optional word
    such as ``expert``) names the option instead (``"rollouts must be ..."`` -> ``"--rollouts must be ..."``)."""
    flags = flags or {}
    try:
        yield
    except SeqampcError as exc:
        msg = str(exc)
        for name in sorted(fields, key=len, reverse=True):
            m = re.match(rf"^(?:\w+ )?{re.escape(name)}(?=[\s:;,=])", msg)
            if m:
                raise SeqampcError(flags.get(name, option_name(name)) + msg[m.end():]) from None
        raise
