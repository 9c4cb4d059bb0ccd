"""The stages' one progress / message convention.

Every stage function (``design.get``, ``design.compute_design``, ``data.generate``, ``training.train``,
``evaluation.evaluate``, ``study.run_study``) takes ``log: Callable[[str], None] | None`` (keyword-only, default
None: silent), which receives one-line messages, and switches its tqdm bars with a bool ``progress`` (a keyword,
or the config field ``TrainConfig.progress`` / ``EvalConfig.progress``). The command line passes ``print``.

:func:`renamed_keywords` keeps the keywords these functions had before (``report=`` / ``say=``) working, with a
``DeprecationWarning``, so that code written against them keeps running until it is updated.
"""

from __future__ import annotations

import functools
import sys
import warnings

__all__ = ["renamed_keywords", "to_stderr"]


def to_stderr(message: str) -> None:
    """The command line's ``log``: one message per line on standard error, flushed (stdout keeps the result)."""
    print(message, file=sys.stderr, flush=True)


def renamed_keywords(**renames: str):
    """Decorator: a call with a keyword ``old=`` of ``renames`` is passed on as ``renames[old]=``, with a
    ``DeprecationWarning`` naming the new keyword; giving both is a ``TypeError``. The signature (what
    :func:`inspect.signature` shows) stays the function's own."""

    def wrap(fn):
        @functools.wraps(fn)
        def call(*args, **kwargs):
            for old, new in renames.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{fn.__qualname__}() got both {old}= (deprecated) and {new}=")
                    warnings.warn(f"{fn.__qualname__}({old}=...) is deprecated; pass {new}=...", DeprecationWarning,
                                  stacklevel=2)
                    kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return call

    return wrap
