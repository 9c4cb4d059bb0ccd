"""``seqampc generate``: verified expert demonstrations, in parallel, resumable, deterministic.

The dataset of ``(seed, split, chunk_size)`` is the first ``M`` verified-feasible samples in chunk order, where
chunk ``i`` holds the ``chunk_size`` attempts drawn from its own stream (:mod:`seqampc.data.sampling`); the
accepted surplus of the last chunk is dropped (and counted). Workers (:mod:`seqampc.data.executors`) solve
chunks in any order; the parent

1. re-draws the chunk's ``x0, p`` from its seed and compares them (a chunk from another version is refused),
2. re-verifies every expert-feasible sample (:func:`seqampc.data.verify.verify_samples`); a failure moves it to
   ``rejected/`` with status ``failed_check``,
3. appends chunks strictly in order; a chunk that finished early waits as ``DIR/pending/chunk_<i>.npz``
   (atomic write) and is picked up again after a crash.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqampc.data.executors import STATUS_NAMES, make_executor
from seqampc.data.sampling import check_seed, check_split, sample_chunk
from seqampc.artefacts.dataset import DEFAULT_CHUNK_SIZE, DatasetArtefact, dataset_identity
from seqampc.data.storage import REJECTED_ARRAYS, SAMPLE_ARRAYS, Dataset, DatasetWriter, trailing_shapes
from seqampc.data.verify import expert_problem, verify_samples
from seqampc.errors import SeqampcError
from seqampc.utils.identity import require_same, stable_hash
from seqampc.utils.lock import LOCK_NAME, folder_lock

__all__ = ["DEFAULT_CHUNK_SIZE", "AttemptBudget", "GenerationSummary", "dataset_identity", "generate", "is_current"]

@dataclass(frozen=True)
class AttemptBudget:
    """When :func:`generate` gives up on settings for which (almost) no attempt is feasible (``seqampc generate
    --min-acceptance F --check-after K``). Not part of the dataset's identity: it decides when to stop, not which
    samples a dataset holds. The check runs after every committed chunk, in chunk order, on the dataset's counts
    (resumes included), so where a run stops does not depend on the number of workers."""

    min_acceptance: float = 0.002
    """Least share of accepted attempts (surplus included) once check_after attempts are committed; below it
    generation stops with one line, keeping the committed samples (0 never stops)."""
    check_after: int = 2000
    """Committed attempts after which the acceptance is checked (the lowest acceptance measured, the quadcopter's
    default box, is 1.7%: 34 expected of 2000 attempts against the 4 the default demands)."""

    def __post_init__(self) -> None:
        v = self.min_acceptance
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            raise SeqampcError(f"min_acceptance must be a share in [0, 1]; got {v!r}")
        if isinstance(self.check_after, bool) or not isinstance(self.check_after, int) or self.check_after < 1:
            raise SeqampcError(f"check_after must be a positive integer; got {self.check_after!r}")

    def exhausted(self, attempts: int, accepted: int) -> bool:
        """Whether ``accepted`` of ``attempts`` committed attempts is too few to go on."""
        return self.min_acceptance > 0 and attempts >= self.check_after and accepted < self.min_acceptance * attempts


class _BudgetExhausted(Exception):
    """Raised inside :func:`_run` at the chunk whose commit exhausts the :class:`AttemptBudget`."""


@dataclass(frozen=True)
class GenerationSummary:
    """What :func:`generate` returns: the dataset's counts after this call (also in its ``counts`` attribute)."""

    path: str
    """The dataset folder."""
    system: str
    """The system's name."""
    split: str
    """``train``, ``val`` or ``test``."""
    samples: int
    """Verified samples the dataset holds."""
    attempts: int
    """Expert solves attempted for it in all (across resumes)."""
    rejected: dict
    """``{status name: count}`` of the rejected attempts."""
    surplus: int
    """Accepted samples of the last chunk dropped beyond ``samples``."""
    new_samples: int
    """Samples added by this call."""
    wall_time: float
    """This call's wall time [s]."""
    workers: int
    """Worker processes (or Ray CPUs) used."""
    executor: str
    """``local`` or ``ray``."""
    regenerated_corrupt: int = 0
    """Pending chunks found corrupt and solved again."""

    @classmethod
    def of(cls, writer: DatasetWriter, out, system, split: str, start_n: int, t0: float, ex, executor: str,
           **extra) -> GenerationSummary:
        """The summary of a finished call from its writer's counts (``start_n`` samples before the call, ``t0``
        its ``time.perf_counter()`` start, ``ex`` its executor or None)."""
        c = writer.counts
        return cls(path=str(out), system=system.name, split=split, samples=writer.n_samples,
                   attempts=c["attempts"], rejected=dict(c["rejected"]), surplus=c["surplus"],
                   new_samples=writer.n_samples - start_n, wall_time=time.perf_counter() - t0,
                   workers=getattr(ex, "workers", 0) if ex else 0, executor=executor, **extra)

    @property
    def acceptance(self) -> float:
        """Accepted share of the attempts (surplus excluded)."""
        return self.samples / max(1, self.attempts - self.surplus)

    @property
    def rate(self) -> float:
        """New samples per second of this call."""
        return self.new_samples / self.wall_time if self.wall_time > 0 else float("nan")

    def line(self) -> str:
        rej = sum(self.rejected.values())
        by = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v)
        return (f"{self.samples} verified samples ({self.system}, {self.split}) from {self.attempts} attempts "
                f"(acceptance {100 * self.acceptance:.1f}%, {rej} rejected{': ' + by if by else ''}; surplus "
                f"{self.surplus}); {self.new_samples} new in {self.wall_time:.1f} s = {self.rate:.2f} samples/s "
                f"({self.executor}, {self.workers} workers) -> {self.path}")


def _positive_int(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise SeqampcError(f"{name} must be a positive integer; got {v!r}")
    return int(v)


def is_current(path, samples: int, identity: dict) -> bool:
    """True iff ``path`` holds a complete dataset of ``identity`` (:func:`dataset_identity`) with at least
    ``samples`` samples: :func:`generate` with those arguments would have nothing to add. Never raises: a missing,
    unreadable or foreign folder, or a dataset of another identity, is simply not current (``generate`` then
    says in one line what is wrong). The same test as ``seqampc.artefacts.is_current("dataset", ...)``."""
    return DatasetArtefact.is_current(path, identity, samples=samples)


def _check_arguments(samples, chunk_size, seed, split, executor, workers):
    """``(samples, chunk_size, seed, workers)`` validated (one-line :class:`SeqampcError` naming the option)."""
    samples = _positive_int("--samples", samples)
    chunk_size = _positive_int("--chunk-size", chunk_size)
    seed = check_seed(seed)
    check_split(split)
    if executor not in ("local", "ray"):
        raise SeqampcError(f"unknown executor {executor!r}; choose local or ray")
    if workers is not None:
        workers = _positive_int("--workers", workers)
    return samples, chunk_size, seed, workers


def _drawn_here(system, seed: int, split: str, chunk_size: int, res: dict, from_disk: bool) -> bool:
    """Whether a chunk result holds the initial states (and parameters) this process draws for its index. A
    mismatching chunk from disk is corrupt (False); one from a worker means another seqampc version (raises)."""
    x0, p = sample_chunk(system, seed, split, int(res["index"]), chunk_size)
    if np.array_equal(res["x0"], x0) and np.array_equal(res["p"], p):
        return True
    if from_disk:
        return False
    raise SeqampcError(f"a worker returned chunk {int(res['index'])} with other initial states than this "
                       f"process draws; run the same seqampc version on every worker")


def _expert_config(expert_config):
    """The expert config of a generation (default ``ExpertConfig()``): the object the workers build their expert
    from (never rebuilt from its identity dict)."""
    from seqampc.expert import ExpertConfig

    return expert_config or ExpertConfig()


def _describe(system, design, expert_config, seed: int, split: str, chunk_size: int):
    """``(design, identity, meta)`` of the dataset: the design (default ``seqampc.design.get(system)``, refused
    if it belongs to another system config), :func:`dataset_identity` and the attributes stored beside it."""
    from seqampc import design as design_mod
    from seqampc.systems import modules_for
    from seqampc.utils.provenance import provenance

    cfg = _expert_config(expert_config)
    d = design if design is not None else design_mod.get(system)
    require_same("robust design", {"system": system.name, "system_hash": system.config_hash()}, d.identity(),
                 "the design", "pass the design of this system config")
    identity = dataset_identity(system, d, cfg, seed=seed, split=split, chunk_size=chunk_size)
    modules = modules_for(system)  # workers import these before rebuilding the system; recorded for readers
    meta = {"system": system.name, "system_modules": modules, "design": d.to_dict(),
            "status_names": list(STATUS_NAMES),
            "sizes": {"nx": system.nx, "nu": system.nu, "n_p": system.n_p, "N": system.N},
            "provenance": provenance(seed)}
    return d, identity, meta


def generate(system, samples: int, out, *, seed: int = 0, split: str = "train", chunk_size: int = DEFAULT_CHUNK_SIZE,
             workers: int | None = None, executor: str = "local", ray_address: str | None = None,
             expert_config=None, design=None, progress: bool = True,
             log: Callable[[str], None] | None = None, budget: AttemptBudget | None = None) -> GenerationSummary:
    """Generate (or continue) the dataset in ``out``; returns a :class:`GenerationSummary`.

    ``progress`` switches the tqdm bar; ``log(message)`` receives one-line messages (a corrupt pending chunk
    regenerated; None: silent; the CLI prints them to stderr).

    Args:
        system: a :class:`seqampc.systems.System`.
        samples: number ``M`` of verified-feasible samples wanted (the dataset grows to exactly ``M``).
        out: dataset directory (created; an existing dataset of the same config is continued).
        seed, split, chunk_size: define the content (with the system config, design and expert config).
        workers: processes (local; default ``os.cpu_count()``, ``1`` runs in-process) or local Ray CPUs.
        executor: ``"local"`` or ``"ray"`` (``ray_address``: a running cluster; default a local instance).
        expert_config: :class:`seqampc.expert.ExpertConfig` (default fatrop).
        design: the :class:`RobustDesign` (default ``seqampc.design.get(system)``).
        budget: the :class:`AttemptBudget` (default ``AttemptBudget()``): when the acceptance stays below its
            ``min_acceptance`` after ``check_after`` committed attempts, generation stops with a one-line
            :class:`SeqampcError`; the committed samples are kept (the dataset stays incomplete).
    """
    samples, chunk_size, seed, workers = _check_arguments(samples, chunk_size, seed, split, executor, workers)
    budget = AttemptBudget() if budget is None else budget
    if not isinstance(budget, AttemptBudget):
        raise SeqampcError(f"budget must be an AttemptBudget; got {type(budget).__name__}")
    say = log or (lambda m: None)
    d, identity, meta = _describe(system, design, expert_config, seed, split, chunk_size)
    t0 = time.perf_counter()
    created = not Path(out).exists()
    DatasetWriter.existing(out, identity)  # a foreign folder or another dataset: refused before a lock file is made
    with folder_lock(out, "--out"):  # one writer per folder: a second one gets one line naming the first
        try:
            return _generate(system, samples, out, seed, split, chunk_size, workers, executor, ray_address, progress,
                             budget, say, d, identity, meta, t0, _expert_config(expert_config))
        except BaseException:
            if created:
                _remove_if_empty(out)  # a call that failed before committing anything leaves no folder behind
            raise


def _remove_if_empty(out) -> None:
    """Remove the dataset folder ``out`` if it holds no committed row and no pending chunk (only metadata)."""
    out = Path(out)
    try:
        attrs = json.loads((out / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        attrs = None
    pending = out / "pending"
    if attrs is not None and (attrs.get("n_samples") or attrs.get("n_rejected") or attrs.get("committed_chunks")
                              or (pending.is_dir() and any(pending.iterdir()))):
        return
    if attrs is None and any(c.name != LOCK_NAME for c in out.iterdir()):
        return  # not a dataset this call started: leave it
    for child in out.iterdir():
        if child.name != LOCK_NAME:
            shutil.rmtree(child) if child.is_dir() else child.unlink()


def _generate(system, samples, out, seed, split, chunk_size, workers, executor, ray_address, progress, budget, say,
              d, identity, meta, t0, expert) -> GenerationSummary:
    """:func:`generate` with the folder's lock held."""
    ddict, modules = meta["design"], meta["system_modules"]
    shapes = trailing_shapes(system.nx, system.nu, system.n_p, system.N)
    old = DatasetWriter.existing(out, identity)
    have = 0 if old is None else int(old["n_samples"])
    if have > samples:
        raise SeqampcError(f"{out} already holds {have} samples, more than --samples {samples}; pass "
                           f"--samples {have} or more, or choose another --out")
    if old is not None and have < samples and (have or old.get("n_rejected")):
        Dataset(out).check_integrity()  # continuing rewrites the last chunk: refuse damaged committed data first
    ex = make_executor(executor, workers, ray_address) if have < samples else None
    bar = None
    try:
        writer = DatasetWriter(out, identity, meta, shapes)
        start_n = writer.n_samples
        if writer.n_samples < samples and writer.counts["surplus"] > 0:
            writer.rollback_last_chunk()  # its dropped surplus belongs to the larger dataset: redo that chunk
        pending = writer.load_pending(chunk_size, log=say) if writer.n_samples < samples else {}
        corrupt = writer.n_corrupt

        def check_result(res: dict, from_disk: bool) -> bool:
            return _drawn_here(system, seed, split, chunk_size, res, from_disk)

        for i in sorted(pending):
            if not check_result(pending[i], True):
                say(f"pending chunk {i} does not match its seed (corrupt); regenerating it")
                writer.delete_pending(i)
                corrupt += 1
                del pending[i]

        # the worker's expert cache key: the system config too (sampling fields are not in the system hash)
        key = f"{stable_hash(identity['expert'], 8)}-{stable_hash(identity['system_config'], 8)}"
        task_base = {"key": f"{identity['system_hash']}-{identity['design_hash']}-{key}",
                     "system_config": identity["system_config"], "design": ddict, "expert": identity["expert"],
                     "expert_config": expert, "seed": seed, "split": split, "size": chunk_size,
                     "system_modules": modules}
        if writer.n_samples < samples:
            from tqdm import tqdm

            bar = tqdm(total=samples, initial=writer.n_samples, unit="sample", desc=f"{system.name}/{split}",
                       disable=not progress, dynamic_ncols=True, smoothing=0.1)
            if writer.attrs.get("complete") or writer.attrs.get("target_samples") != samples:
                writer.set_attrs(complete=False, target_samples=samples)  # readers see it is being extended
            try:
                _run(writer, ex, pending, samples, task_base, system, d, bar, check_result, budget)
            except _BudgetExhausted:
                raise SeqampcError(_budget_line(writer, budget, out)) from None
        writer.set_attrs(complete=writer.n_samples >= samples, target_samples=samples)
        writer.finish()
    finally:
        if bar is not None:
            bar.close()
        if ex is not None:
            ex.close()
    return GenerationSummary.of(writer, out, system, split, start_n, t0, ex, executor, regenerated_corrupt=corrupt)


def _budget_line(writer: DatasetWriter, budget: AttemptBudget, out) -> str:
    """The one line of a generation stopped by its :class:`AttemptBudget`."""
    c = writer.counts
    ok = c["accepted"] + c["surplus"]
    rej = ", ".join(f"{k} {v}" for k, v in sorted(c["rejected"].items(), key=lambda kv: -kv[1]) if v) or "none"
    return (f"generation stopped: {ok} of {c['attempts']} attempts accepted ({100 * ok / max(1, c['attempts']):.2f}% "
            f"< --min-acceptance {budget.min_acceptance:g} after {budget.check_after} attempts; rejected: {rej}): "
            f"the expert finds (almost) no feasible solution for these settings; check the --set values and the "
            f"design (`seqampc design`), or pass --min-acceptance 0 to go on; the {writer.n_samples} samples so far "
            f"are kept in {out} (incomplete)")


def _split_chunk(system, design, res: dict, need: int, problem=None):
    """Verify one chunk result (against ``problem``, the expert's :class:`TubeProblem`); -> (accepted rows dict,
    rejected rows dict, record) taking at most ``need``."""
    feas = res["feasible"].astype(bool)
    ok = np.zeros_like(feas)
    if feas.any():
        j = np.flatnonzero(feas)
        ok[j] = verify_samples(system, design, res["x0"][j], res["p"][j], res["X"][j], res["U"][j], res["V"][j],
                               res["cost"][j], problem=problem)
    status = res["status"].astype(np.int8).copy()
    status[feas & ~ok] = STATUS_NAMES.index("failed_check")
    acc = np.flatnonzero(ok)
    taken, surplus = acc[:need], acc[need:]
    rej = np.flatnonzero(~ok)
    accepted = {k: res[k][taken] for k in SAMPLE_ARRAYS if k != "status"}
    accepted["status"] = status[taken]
    rejected = {k: res[k][rej] for k in REJECTED_ARRAYS if k != "status"}
    rejected["status"] = status[rej]
    by = {}
    for code in status[rej]:
        by[STATUS_NAMES[code]] = by.get(STATUS_NAMES[code], 0) + 1
    rec = {"index": int(res["index"]), "accepted": int(taken.size), "rejected": int(rej.size),
           "surplus": int(surplus.size), "rejected_by_status": by}
    return accepted, rejected, rec


def _concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _run(writer: DatasetWriter, ex, pending: dict, samples: int, task_base: dict, system, design, bar, check_result,
         budget: AttemptBudget):
    inflight: dict = {}  # handle -> chunk index
    in_flight_idx: set = set()
    next_submit = writer.committed_chunks
    max_inflight = 2 * max(1, ex.workers)
    t_rate = {"attempts": 0, "accepted": 0}
    problem = expert_problem(system, design, task_base["expert"])  # the expert's (possibly tighter) problem

    def commit_ready():
        parts_a, parts_r, recs = [], [], []
        n = writer.n_samples
        attempts = writer.counts["attempts"]
        accepted = writer.counts["accepted"] + writer.counts["surplus"]
        stop = budget.exhausted(attempts, accepted)  # a resumed dataset that already stopped: stop again
        while not stop and writer.committed_chunks + len(recs) in pending and n < samples:
            i = writer.committed_chunks + len(recs)
            res = pending.pop(i)
            a, r, rec = _split_chunk(system, design, res, samples - n, problem)
            t_rate["attempts"] += int(res["x0"].shape[0])
            t_rate["accepted"] += rec["accepted"] + rec["surplus"]
            n += rec["accepted"]
            attempts += rec["accepted"] + rec["rejected"] + rec["surplus"]
            accepted += rec["accepted"] + rec["surplus"]
            parts_a.append(a)
            parts_r.append(r)
            recs.append(rec)
            stop = n < samples and budget.exhausted(attempts, accepted)  # in chunk order: the same stop point
        if not recs:
            if stop:
                raise _BudgetExhausted
            return
        writer.commit(_concat(parts_a), _concat(parts_r), recs, {"target_samples": samples})
        for rec in recs:
            writer.delete_pending(rec["index"])
        c = writer.counts
        bar.set_postfix(accepted=c["accepted"], rejected=sum(c["rejected"].values()), chunks=writer.committed_chunks,
                        refresh=False)
        bar.update(writer.n_samples - bar.n)
        if stop:
            raise _BudgetExhausted

    def expected_accepted() -> float:
        rate = t_rate["accepted"] / t_rate["attempts"] if t_rate["attempts"] else 0.0
        in_pending = sum(int(r["feasible"].sum()) for r in pending.values())
        return writer.n_samples + in_pending + rate * task_base["size"] * len(inflight)

    try:
        while True:
            commit_ready()
            if writer.n_samples >= samples:
                break
            while len(inflight) < max_inflight and (not inflight or expected_accepted() < samples):
                while next_submit in pending or next_submit in in_flight_idx:
                    next_submit += 1
                h = ex.submit({**task_base, "index": next_submit})
                inflight[h] = next_submit
                in_flight_idx.add(next_submit)
                next_submit += 1
            if not inflight:  # pragma: no cover - nothing to wait for would be a logic error
                raise RuntimeError("generation stalled")
            for h, res in ex.wait(set(inflight)):
                i = inflight.pop(h)
                in_flight_idx.discard(i)
                check_result(res, False)
                res = {k: v for k, v in res.items()}
                pending[i] = res
                if i != writer.committed_chunks:
                    writer.save_pending(res)  # finished early: keep it safe until its turn
    finally:
        ex.cancel(list(inflight))
