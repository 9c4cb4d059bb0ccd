"""User-facing error type.

Every mistake a user can make at a boundary (CLI argument, config value, array shape, file) raises
:class:`SeqampcError` with one line that says what was wrong and what to do. The CLI prints it without a
traceback; library users can catch it.
"""

from __future__ import annotations


class SeqampcError(ValueError):
    """A user-facing error: the message is one line saying what is wrong and how to fix it."""


class DesignInfeasibleError(SeqampcError):
    """The offline robust design (an LMI) has no solution for the requested settings."""


class VerificationError(SeqampcError):
    """A computed artefact failed its independent check on the nonlinear model."""
