"""What the ``seqampc`` commands share: ``--set`` parsing, building the system and its design, the argparse
subclass whose usage errors are one line, and small option parsers."""

from __future__ import annotations

import argparse
import ast

import numpy as np

from seqampc.errors import SeqampcError
from seqampc.utils.options import int_option


def _parse_sets(items: list[str] | None, target=None, what: str = "config") -> dict:
    """``--set FIELD=VALUE`` items -> ``{field: value}``, each VALUE parsed by the type of ``target``'s field
    (a dataclass; :func:`seqampc.utils.config.parse_field`): unknown fields, unparsable values, NaN and inf
    are refused with one line naming the field. Without a dataclass ``target``: Python literals, else the text."""
    import dataclasses

    from seqampc.utils.config import field_types, parse_field

    typed = target is not None and dataclasses.is_dataclass(target)
    fields = {f.name: f for f in dataclasses.fields(target)} if typed else {}
    types = field_types(target) if typed else {}
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SeqampcError(f"--set expects FIELD=VALUE, got {item!r}")
        k, v = (a.strip() for a in item.split("=", 1))
        if typed and k not in fields:
            raise SeqampcError(f"{what} has no config field {k!r}; valid fields: {', '.join(sorted(fields))}")
        if k in types:
            f = fields[k]
            default = f.default if f.default is not dataclasses.MISSING else None
            try:
                out[k] = parse_field(k, v, types[k], default)
            except SeqampcError as exc:
                raise SeqampcError(f"{what}: {exc}") from None
            continue
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def _system(args):
    from seqampc import systems

    factory = systems._REGISTRY.get(args.system)  # None: make() says the name is unknown and lists the valid ones
    sets = _parse_sets(args.set, factory, args.system) if factory is not None else {}
    return systems.make(args.system, preset=args.preset, **sets)


def _design(system, args, quiet=False):
    from seqampc import design

    say = (lambda m: None) if quiet else (lambda m: print(f"  {m}", flush=True))
    path = design.artefact_path(system)
    cached = path.exists() and not getattr(args, "recompute", False)
    if not quiet:
        print(f"{system.name}: {'loading cached' if cached else 'computing'} robust design ({path})", flush=True)
    return design.get(system, recompute=getattr(args, "recompute", False), log=say), path


def _sample_start(system):
    """The start state ``System.default_initial_state(p)`` in the system's default scenario ``p``."""
    p = system.default_params() if system.n_p else None
    return np.asarray(system.default_initial_state(p), dtype=float), p


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line ``error: ...`` (exit status 2) like every other user error."""

    def error(self, message):
        raise SeqampcError(f"{self.prog}: {message}")


_MODULE_HELP = ("import a user module that registers systems (seqampc.systems.register) before the command runs: "
                "a dotted module name or a path to a .py file; repeatable; also $SEQAMPC_MODULES (':'-separated)")


def load_user_modules(args) -> None:
    """Import the modules of ``$SEQAMPC_MODULES`` and ``--module`` (in that order); one line on failure."""
    import os

    env = [m for m in os.environ.get("SEQAMPC_MODULES", "").split(os.pathsep) if m.strip()]
    specs = env + list(getattr(args, "modules", None) or []) + list(getattr(args, "modules_after", []))
    if specs:  # seqampc.systems (CasADi) is imported only when there is something to register
        from seqampc import systems

        systems.load_modules(specs)


DEFAULT_CHUNK_SIZE = 32  # keep equal to seqampc.data.DEFAULT_CHUNK_SIZE (not imported: the CLI starts fast)


_int_arg = int_option  # seqampc.utils.options: shared with the stage CLIs without importing this module


def _positive_int(v: str) -> int:
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v!r}")
    return n
