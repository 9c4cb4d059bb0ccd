"""Threads per process for PyTorch (``seqampc train``, ``evaluate``, ``study``, ``demo``).

PyTorch's CPU kernels use a pool of ``os.cpu_count()`` intra-op threads by default. The policies' batches here
are small (a closed-loop step evaluates one batch of a few hundred states, then NumPy and the safety check run),
and the pool's threads wait for each other at every kernel, so on a machine whose cores are also busy with
solver workers or other jobs every kernel waits for a descheduled thread. Measured on a 2-core machine
(``benchmarks/results/threads.md``): ``seqampc evaluate`` of 200 MLP rollouts takes several times longer with
the default two threads than with one. Every command therefore runs with **one** thread unless told otherwise:

* ``--threads N`` on ``train``, ``evaluate``, ``study`` and ``demo``, or
* the environment variable ``SEQAMPC_THREADS=N`` (the option wins).

The setting is applied with ``torch.set_num_threads`` (and ``torch.set_num_interop_threads``, which PyTorch
accepts only once per process and only before its first parallel work; later calls keep the first value).
Generation workers set their own threads (:mod:`seqampc.data.executors`).
"""

from __future__ import annotations

import contextlib
import os

from seqampc.errors import SeqampcError

__all__ = ["DEFAULT_THREADS", "ENV_VAR", "limit_threads", "resolve_threads"]

ENV_VAR = "SEQAMPC_THREADS"
DEFAULT_THREADS = 1
"""Intra-op threads of a command when neither ``--threads`` nor ``$SEQAMPC_THREADS`` is given."""


def _parse(value, where: str) -> int:
    try:
        n = int(str(value).strip())
    except ValueError:
        raise SeqampcError(f"{where} expects a positive integer (threads per process), got {value!r}") from None
    if n < 1:
        raise SeqampcError(f"{where} must be a positive integer (threads per process); got {n}")
    return n


def resolve_threads(option=None, default: int = DEFAULT_THREADS) -> int:
    """Threads for this process: ``option`` (the ``--threads`` value, a string or int, or ``None``), else
    ``$SEQAMPC_THREADS``, else ``default``. A value that is not a positive integer raises :class:`SeqampcError`."""
    if option is not None:
        return _parse(option, "--threads")
    env = os.environ.get(ENV_VAR)
    if env is not None and env.strip():
        return _parse(env, f"${ENV_VAR}")
    return default


_interop_done = False


@contextlib.contextmanager
def limit_threads(n: int):
    """Run the block with ``n`` PyTorch intra-op threads (restored afterwards); the first call in a process also
    sets the inter-op pool to ``n`` if PyTorch still allows it."""
    global _interop_done
    import torch

    n = _parse(n, "threads")
    previous = torch.get_num_threads()
    if not _interop_done:
        _interop_done = True
        with contextlib.suppress(RuntimeError):  # parallel work already started, or set earlier
            torch.set_num_interop_threads(n)
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(previous)
