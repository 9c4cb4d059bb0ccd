"""The stages' one progress / message convention.

Every stage function (``design.get``, ``design.compute_design``, ``data.generate``, ``training.train``,
``evaluation.evaluate``, ``study.run_study``) takes ``log: Callable[[str], None] | None`` (keyword-only, default
None: silent), which receives one-line messages, and switches its tqdm bars with a bool ``progress`` (a keyword,
or the config field ``TrainConfig.progress`` / ``EvalConfig.progress``). The command line passes ``print``.

The keywords these functions had before (``report=`` / ``say=``, and ``progress=`` for the closed-loop callbacks,
now ``on_step=``) were removed after their deprecation (docs/changelog.md).
"""

from __future__ import annotations

import sys

__all__ = ["to_stderr"]


def to_stderr(message: str) -> None:
    """The command line's ``log``: one message per line on standard error, flushed (stdout keeps the result)."""
    print(message, file=sys.stderr, flush=True)
