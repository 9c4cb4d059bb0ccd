"""Command-line option values checked in one line: the helpers every ``seqampc`` subcommand shares.

A module of its own (imports nothing but :mod:`seqampc.errors`), so that the stage CLIs
(``seqampc.evaluation.command`` and friends) need not import :mod:`seqampc.cli`, which imports them.
"""

from __future__ import annotations

import math

from seqampc.errors import SeqampcError

__all__ = ["float_option", "int_option"]


def int_option(name: str, v, minimum: int = 1) -> int:
    """``v`` as an integer >= ``minimum``; else :class:`SeqampcError` naming the option ``name``."""
    try:
        n = int(v)
    except (TypeError, ValueError):
        raise SeqampcError(f"{name} expects an integer, got {v!r}") from None
    if n < minimum:
        raise SeqampcError(f"{name} must be {'positive' if minimum == 1 else f'>= {minimum}'}; got {n}")
    return n


def float_option(name: str, v) -> float:
    """``v`` as a finite float; else :class:`SeqampcError` naming the option ``name`` (NaN and inf refused)."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise SeqampcError(f"{name} expects a number, got {v!r}") from None
    if not math.isfinite(x):
        raise SeqampcError(f"{name} must be a finite number; got {v!r}")
    return x
