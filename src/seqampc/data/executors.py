"""Where chunks are solved: in-process, a local process pool, or Ray tasks. All run :func:`solve_chunk`.

A *task* is a JSON-able dict (system config, design dict, expert config, seed, split, chunk index and size; for
labelled states (:mod:`seqampc.data.label`) also the chunk's own ``x0`` and ``p`` as nested lists); nothing
user-defined is pickled. Each worker process builds its :class:`~seqampc.expert.RobustNMPC` once per
(system hash, design hash, expert config) and reuses it for every chunk (module-level cache).

A chunk *result* is a dict of NumPy arrays (``C`` = chunk size, the attempts of that chunk, in order)::

    index [] int64, x0 [C, nx], p [C, n_p], X [C, N+1, nx], U [C, N, nu], V [C, N, nu], cost [C],
    status [C] int8 (codes of seqampc.data.STATUS_NAMES), feasible [C] bool (the expert's own check),
    iterations [C] int32, solve_time [C] float64 [s], wall [] float64 [s]

Failed attempts carry NaN in ``X``, ``U``, ``V`` and ``inf`` cost.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["STATUS_NAMES", "InlineExecutor", "LocalExecutor", "RayExecutor", "make_executor", "solve_chunk"]

STATUS_NAMES: tuple[str, ...] = ("success", "acceptable", "max_iter", "infeasible", "failed", "invalid_input",
                                 "unverified", "failed_check")
"""Stored status codes: ``status == i`` means ``STATUS_NAMES[i]``. The first six are the expert's
:data:`seqampc.expert.STATUSES` (the solver's normalised status); ``unverified``: the solver converged
(success/acceptable) but the expert's NumPy check refused it; ``failed_check``: the dataset writer's
re-verification refused it."""

_EXPERTS: dict[str, Any] = {}


def _expert(task: dict):
    key = task["key"]
    hit = _EXPERTS.get(key)
    if hit is None:
        from seqampc import systems

        systems.load_modules(task.get("system_modules", ()))  # user systems register when imported
        from seqampc.design import RobustDesign
        from seqampc.expert import RobustNMPC

        system = systems.from_config(task["system_config"])
        design = RobustDesign.from_dict(task["design"])
        hit = (system, RobustNMPC(system, design, task["expert_config"]))  # the config object, not its identity
        _EXPERTS.clear()  # one expert per process at a time
        _EXPERTS[key] = hit
    return hit


def solve_chunk(task: dict) -> dict:
    """Draw chunk ``task["index"]``'s attempts from its seeded stream (or take the task's given ``x0``, ``p``) and
    solve each with the expert (cold start)."""
    from seqampc.data.sampling import sample_chunk

    t0 = time.perf_counter()
    system, mpc = _expert(task)
    C = int(task["size"])
    if "x0" in task:  # given states (seqampc.data.label)
        x0 = np.asarray(task["x0"], dtype=float).reshape(C, system.nx)
        p = np.asarray(task["p"], dtype=float).reshape(C, system.n_p)
    else:
        x0, p = sample_chunk(system, task["seed"], task["split"], task["index"], C)
    N, nx, nu = system.N, system.nx, system.nu
    out = {
        "index": np.int64(task["index"]), "x0": x0, "p": p,
        "X": np.full((C, N + 1, nx), np.nan), "U": np.full((C, N, nu), np.nan), "V": np.full((C, N, nu), np.nan),
        "cost": np.full(C, np.inf), "status": np.zeros(C, np.int8), "feasible": np.zeros(C, bool),
        "iterations": np.zeros(C, np.int32), "solve_time": np.zeros(C),
    }
    unverified = STATUS_NAMES.index("unverified")
    for i in range(C):
        r = mpc.solve(x0[i], p[i] if system.n_p else None)
        out["feasible"][i] = r.feasible
        code = STATUS_NAMES.index(r.status) if r.status in STATUS_NAMES[:6] else STATUS_NAMES.index("failed")
        if not r.feasible and r.status in ("success", "acceptable"):
            code = unverified  # converged, refused by the check (a max_iter iterate stays max_iter: the cap)
        out["status"][i] = code
        out["iterations"][i] = r.iterations
        out["solve_time"][i] = r.solve_time
        if r.feasible:
            out["X"][i], out["U"][i], out["V"][i], out["cost"][i] = r.X, r.U, r.V, r.cost
    out["wall"] = np.float64(time.perf_counter() - t0)
    return out


# --------------------------------------------------------------------------------------------------------------
# worker processes: one thread each, and gone when their parent is
# --------------------------------------------------------------------------------------------------------------
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
"""Thread-count variables set to 1 in worker processes (read by BLAS and OpenMP runtimes when they load)."""

_PR_SET_PDEATHSIG = 1


def limit_threads() -> None:
    """One intra-op thread in this process: the variables of :data:`THREAD_ENV` (for libraries loaded later)
    and PyTorch if it is loaded. Worker processes run in parallel already; more threads only oversubscribe."""
    for k in THREAD_ENV:
        os.environ[k] = "1"
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _die_with_parent(parent: int, poll_s: float = 1.0) -> None:
    """Exit this process when process ``parent`` dies (also by ``kill -9``): Linux's parent-death signal, and a
    watchdog thread polling ``os.getppid()`` (portable; also covers a parent thread that exits first)."""
    import signal
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the watchdog alone
            pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)  # nothing to save: the parent stores every result

    threading.Thread(target=watch, name="seqampc-parent-watchdog", daemon=True).start()


def _solve_chunk_in_worker(task: dict) -> dict:
    """:func:`solve_chunk` as a Ray task: one intra-op thread (the task's process is one of many workers)."""
    limit_threads()
    return solve_chunk(task)


def _init_worker(parent: int, modules: tuple[str, ...]) -> None:
    """Pool initializer: exit with the parent, one thread, and the user modules imported (their systems
    registered) before any chunk arrives."""
    _die_with_parent(parent)
    limit_threads()
    if modules:
        from seqampc import systems

        systems.load_modules(modules)


class _OneThreadSpawnProcess(mp.context.SpawnProcess):
    """A ``spawn`` process started with :data:`THREAD_ENV` = 1, so BLAS/OpenMP pools start with one thread
    (NumPy's BLAS is loaded before any initializer runs)."""

    _lock = threading.Lock()

    @staticmethod
    def _Popen(process_obj):
        with _OneThreadSpawnProcess._lock:
            saved = {k: os.environ.get(k) for k in THREAD_ENV}
            os.environ.update({k: "1" for k in THREAD_ENV})
            try:
                return mp.context.SpawnProcess._Popen(process_obj)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v


class _OneThreadSpawnContext(mp.context.SpawnContext):
    Process = _OneThreadSpawnProcess


# --------------------------------------------------------------------------------------------------------------
# executors: submit(task) -> handle; wait(handles) -> iterator of (handle, result) as they complete
# --------------------------------------------------------------------------------------------------------------
class InlineExecutor:
    """Runs each chunk in this process when it is waited for (``--workers 1``); deterministic order."""

    workers = 1
    name = "inline"

    def __init__(self) -> None:
        self._queue: list[dict] = []

    def submit(self, task: dict):
        self._queue.append(task)
        return task["index"]

    def wait(self, handles: set) -> Iterator[tuple[Any, dict]]:
        task = self._queue.pop(0)
        yield task["index"], solve_chunk(task)

    def cancel(self, handles) -> None:
        self._queue.clear()

    def close(self) -> None:
        self._queue.clear()


class LocalExecutor:
    """A process pool over this machine's cores (``spawn`` context: no inherited solver or thread state).

    Each worker runs one intra-op thread, imports the user modules ``modules`` (default: those loaded here)
    before its first chunk, and exits when this process dies, even by ``kill -9``.
    """

    name = "local"

    def __init__(self, workers: int, modules: tuple[str, ...] | None = None) -> None:
        from seqampc.systems import user_modules

        self.workers = workers
        mods = tuple(user_modules() if modules is None else modules)
        self._pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=_OneThreadSpawnContext(),
                                            initializer=_init_worker, initargs=(os.getpid(), mods))

    def submit(self, task: dict):
        return self._pool.submit(solve_chunk, task)

    def wait(self, handles: set) -> Iterator[tuple[Any, dict]]:
        done, _ = cf.wait(handles, return_when=cf.FIRST_COMPLETED)
        for f in done:
            try:
                yield f, f.result()
            except cf.process.BrokenProcessPool:
                raise SeqampcError("a worker process died (killed or out of memory); finished chunks are saved, "
                                   "rerun the same command to resume") from None

    def cancel(self, handles) -> None:
        for f in handles:
            f.cancel()

    def close(self) -> None:
        procs = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:  # do not wait for chunks nobody needs any more
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)


def _check_reachable(address: str) -> None:
    """Fail fast (one line) when a Ray head ``host:port`` does not accept connections."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    try:
        port_n = int(port)
    except ValueError:
        raise SeqampcError(f"Ray address {address!r} must look like HOST:PORT (or ray://HOST:PORT, or auto)") from None
    try:
        with socket.create_connection((host or "127.0.0.1", port_n), timeout=5):
            pass
    except OSError as exc:
        raise SeqampcError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); start it with "
                           f"`ray start --head` or pass the right --ray-address") from None


class RayExecutor:
    """The same chunks as Ray tasks: a running cluster (``address``) or a local instance with ``workers`` CPUs."""

    name = "ray"

    def __init__(self, workers: int | None, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise SeqampcError("the ray executor needs Ray, which is not installed: pip install seqampc[ray]") from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            if address is not None:
                _check_reachable(address)
                try:
                    ray.init(address=address, log_to_driver=False, include_dashboard=False)
                except Exception as exc:  # noqa: BLE001 - Ray raises many types for a bad cluster
                    raise SeqampcError(f"cannot connect to the Ray cluster at {address}: "
                                       f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
            else:
                ray.init(num_cpus=workers or os.cpu_count(), log_to_driver=False, include_dashboard=False)
            self._started = True
        self.workers = int(ray.cluster_resources().get("CPU", workers or 1))
        self._remote = ray.remote(num_cpus=1, max_retries=2)(_solve_chunk_in_worker)

    def submit(self, task: dict):
        return self._remote.remote(task)

    def wait(self, handles: set) -> Iterator[tuple[Any, dict]]:
        ray = self._ray
        done, _ = ray.wait(list(handles), num_returns=1)
        for ref in done:
            try:
                yield ref, ray.get(ref)
            except ray.exceptions.RayError as exc:
                raise SeqampcError(f"a Ray task failed ({type(exc).__name__}); finished chunks are saved, rerun the "
                                   f"same command to resume") from None

    def cancel(self, handles) -> None:
        for ref in handles:
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001, S110 - already finished or gone
                pass

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


def make_executor(kind: str, workers: int | None, ray_address: str | None = None):
    """``"local"`` (``workers == 1`` runs in-process) or ``"ray"``."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise SeqampcError(f"--workers must be a positive integer; got {workers!r}")
    if kind == "local":
        if ray_address is not None:
            raise SeqampcError("--ray-address needs --executor ray")
        n = workers or os.cpu_count() or 1
        return InlineExecutor() if n == 1 else LocalExecutor(n)
    if kind == "ray":
        return RayExecutor(workers, ray_address)
    raise SeqampcError(f"unknown executor {kind!r}; choose local or ray")
