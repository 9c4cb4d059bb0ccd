"""Committed study configurations (frozen dataclasses, validated on construction).

Sizes are what fits the named machine in the stated time; ``full`` is what this repository's ``results/`` were
produced with (see ``results/REPORT.md`` for the measured wall times). The paper's sizes are 9.6M (quadcopter),
55K (kinematic) and 116K (dynamic vehicle) training samples.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from seqampc.errors import SeqampcError

__all__ = ["PRESETS", "StudyConfig", "SystemStudy"]


@dataclass(frozen=True)
class SystemStudy:
    """One benchmark of a study: data sizes, training budget and evaluation sizes."""

    system: str
    n_train: int
    n_val: int
    n_test: int
    epochs: int = 200
    patience: int = 40
    batch_size: int = 256
    lr: float = 1e-3
    fractions: tuple[float, ...] = (1.0,)
    """Training fractions for Seq-AMPC (the data-scaling table); AMPC always trains on the full set."""
    rollouts: int = 1000
    open_loop_points: int = 1000
    expert_rollouts: int = 20
    disturbance: bool = True
    rnn_epochs: int | None = None
    """Epoch limit of Seq-AMPC (None: ``epochs``); an RNN epoch costs ~10x an MLP epoch on a CPU."""
    seeds: tuple[int, ...] | None = None
    """Training seeds of this system (None: the study's)."""
    disturbance_seeds: tuple[int, ...] | None = None
    """Seeds whose evaluation also runs the disturbed plant (None: all; only with ``disturbance``)."""
    expert_max_iter: int | None = None
    """Generation: the expert's iteration limit (None: ExpertConfig's 300). Accepted solves need few iterations
    (measured over datasets: quadcopter median 19, 99.9th percentile 34, max 37 of 1500; dynamic vehicle max 18);
    infeasible attempts run to the limit, so a lower one cuts their cost (dynamic vehicle: median 3.8 s per
    rejected attempt at 300; quadcopter: 61 ms at 80, 29 ms at 40)."""
    preset: str | None = None
    overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for f in ("n_train", "n_val", "n_test", "epochs", "patience", "batch_size", "rollouts", "open_loop_points"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise SeqampcError(f"study {self.system}: {f} must be a positive integer; got {v!r}")
        if self.rollouts > self.n_test:
            raise SeqampcError(f"study {self.system}: rollouts ({self.rollouts}) > n_test ({self.n_test})")
        if not self.fractions or any(not (0 < f <= 1) for f in self.fractions):
            raise SeqampcError(f"study {self.system}: fractions must lie in (0, 1]; got {self.fractions}")


@dataclass(frozen=True)
class StudyConfig:
    """A whole study: systems, seeds and the machine budget it was sized for."""

    name: str
    systems: tuple[SystemStudy, ...]
    seeds: tuple[int, ...] = (0,)
    workers: int | None = None
    """Generation processes (None: all cores)."""
    description: str = ""

    def __post_init__(self) -> None:
        if not self.systems:
            raise SeqampcError(f"study {self.name}: no systems")
        if not self.seeds or any((not isinstance(s, int)) or s < 0 for s in self.seeds):
            raise SeqampcError(f"study {self.name}: seeds must be non-negative integers")

    def select(self, systems: list[str] | None = None, seeds: list[int] | None = None) -> StudyConfig:
        """A copy restricted to some systems and/or with other seeds (unknown systems raise)."""
        sys_ = self.systems
        if systems:
            known = {s.system for s in self.systems}
            bad = [s for s in systems if s not in known]
            if bad:
                raise SeqampcError(f"study {self.name} has no system {bad[0]!r}; choose from {', '.join(sorted(known))}")
            sys_ = tuple(s for s in self.systems if s.system in systems)
        return dataclasses.replace(self, systems=sys_, seeds=tuple(seeds) if seeds else self.seeds)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS: dict[str, StudyConfig] = {
    # README's run command: kinematic vehicle, small, <= 10 min on 2 cores
    "demo": StudyConfig(
        name="demo",
        description="kinematic vehicle only, small data and short training (the README's run command)",
        systems=(SystemStudy("kinematic_vehicle", n_train=2000, n_val=300, n_test=300, epochs=60, patience=20,
                             rollouts=200, open_loop_points=300, expert_rollouts=8, disturbance=True),),
    ),
    # CI: every stage on every system, tiny sizes (minutes on 2 cores)
    "ci": StudyConfig(
        name="ci",
        description="all three systems end to end with tiny sizes (CI's smoke test of the study)",
        systems=(
            SystemStudy("quadcopter", n_train=120, n_val=30, n_test=30, epochs=3, patience=3, fractions=(1.0, 0.25),
                        rollouts=20, open_loop_points=30, expert_rollouts=2, preset="compact", expert_max_iter=80),
            SystemStudy("kinematic_vehicle", n_train=120, n_val=30, n_test=30, epochs=3, patience=3, rollouts=20,
                        open_loop_points=30, expert_rollouts=2),
            SystemStudy("dynamic_vehicle", n_train=24, n_val=8, n_test=8, epochs=2, patience=2, rollouts=4,
                        open_loop_points=8, expert_rollouts=0, expert_max_iter=60),
        ),
    ),
    # the committed results/: about five hours on a 2-core CPU machine (results/REPORT.md has the wall
    # time of every stage); a GPU and a cluster take the same preset to the paper's sizes by changing n_train
    "full": StudyConfig(
        name="full",
        description="the committed results: about five hours on a 2-core CPU machine without a GPU",
        seeds=(0, 1, 2),
        systems=(
            SystemStudy("quadcopter", n_train=96000, n_val=1000, n_test=1000, epochs=30, patience=10,
                        rnn_epochs=20, fractions=(1.0, 0.25, 0.1), rollouts=1000, open_loop_points=1000,
                        expert_rollouts=10, preset="compact", seeds=(0, 1), expert_max_iter=36),
            SystemStudy("kinematic_vehicle", n_train=3000, n_val=400, n_test=1000, epochs=200, patience=30,
                        rnn_epochs=50, rollouts=1000, open_loop_points=1000, expert_rollouts=10),
            SystemStudy("dynamic_vehicle", n_train=800, n_val=200, n_test=1000, epochs=200, patience=30,
                        rnn_epochs=50, rollouts=1000, open_loop_points=1000, expert_rollouts=2,
                        disturbance_seeds=(0,), expert_max_iter=60),
        ),
    ),
}
