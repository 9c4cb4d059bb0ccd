"""Committed study configurations (frozen dataclasses, validated on construction).

Sizes are what fits the named machine in the stated time; ``full`` is what this repository's ``results/`` were
produced with (see ``results/REPORT.md`` for the measured wall times). The paper's sizes are 9.6M (quadcopter),
55K (kinematic) and 116K (dynamic vehicle) training samples.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from seqampc.errors import SeqampcError
from seqampc.policies.kinds import KIND_NAMES, RNN

__all__ = ["PRESETS", "StudyConfig", "SystemStudy"]


_PER_RUN = {"train": ("policy", "fraction", "seed", "device", "progress"),
            "evaluate": ("seed", "progress", "protocol"), "dagger": ("seed", "workers", "progress")}
"""Fields the study sets for every run itself (the run's policy, fraction and seed; the device of the command;
the protocol: ``anchor_protocol``; the DAgger rounds' workers: ``StudyConfig.workers``)."""
_IMPROVED_EVAL = ("gate", "gamma")
"""The EvalConfig fields of :attr:`SystemStudy.improved` (the rest are TrainConfig fields and ``"dagger"``)."""
DAGGER = "dagger"
"""The key of :attr:`SystemStudy.improved` whose value (AggregateConfig fields) adds DAgger rounds."""
STUDY_EVAL_DEFAULTS = {"disturbance": True}
"""EvalConfig fields where a study differs from ``seqampc evaluate``: it also runs the disturbed plant."""


@dataclass(frozen=True)
class SystemStudy:
    """One benchmark of a study: data sizes, and the stage configs as overrides of their dataclasses
    (:class:`~seqampc.training.TrainConfig`, :class:`~seqampc.evaluation.EvalConfig`,
    :class:`~seqampc.expert.ExpertConfig`); :meth:`train_config`, :meth:`eval_config` and :meth:`expert_config`
    are the configs the study runs with. Every override is checked against its dataclass on construction."""

    system: str
    n_train: int
    n_val: int
    n_test: int
    train: dict = field(default_factory=dict)
    """TrainConfig fields of every training run (e.g. ``{"epochs": 200, "patience": 30}``; the rest: its
    defaults). ``checkpoint_every`` defaults to ``max(1, min(10, epochs // 10))``."""
    rnn: dict = field(default_factory=dict)
    """TrainConfig fields of the Seq-AMPC runs on top of ``train`` (e.g. ``{"epochs": 50}``: an RNN epoch costs
    ~10x an MLP epoch on a CPU)."""
    evaluate: dict = field(default_factory=dict)
    """EvalConfig fields of every evaluation, over :data:`STUDY_EVAL_DEFAULTS`; ``open_loop_points`` is capped at
    ``n_test`` and ``expert_rollouts`` at ``rollouts``."""
    expert: dict = field(default_factory=dict)
    """ExpertConfig fields of the data generation (e.g. ``{"max_iter": 36}``: accepted solves need few iterations,
    infeasible attempts run to the limit; see the ExpertConfig.max_iter docstring)."""
    fractions: tuple[float, ...] = (1.0,)
    """Training fractions for Seq-AMPC (the data-scaling table); AMPC always trains on the full set."""
    seeds: tuple[int, ...] | None = None
    """Training seeds of this system (None: the study's)."""
    disturbance_seeds: tuple[int, ...] | None = None
    """Seeds whose evaluation also runs the disturbed plant (None: all; only with ``disturbance``)."""
    preset: str | None = None
    """System preset (``seqampc.systems.make(..., preset=)``), e.g. "compact"."""
    overrides: dict = field(default_factory=dict)
    """System config fields."""
    anchor_protocol: bool = False
    """Also evaluate every run under the anchor implementation's protocol (``EvalConfig.protocol = "anchor"``;
    README "Evaluation protocols") into ``eval/<system>/<run>_anchor``: on the test scenarios of the system's
    anchor preset (a ``test_anchor`` set the study generates where that preset changes the sampling, the
    vehicles' 0/1/2 obstacles in 20/40/40 %; else the test set), with the protocol's own cost gate (a ``gate`` of
    ``evaluate`` or ``improved`` applies to the paper-protocol evaluations only). Off: the paper protocol only."""
    improved: dict = field(default_factory=dict)
    """The improved Seq-AMPC, not the paper's method: trained as ``rnn_improved_s<seed>`` for every seed with these
    TrainConfig fields on top of ``train`` and ``rnn`` (the levers, e.g. ``{"feasibility_weight": 1.0}``) and
    evaluated like the other runs, nominal and disturbed (and under the anchor protocol with
    ``anchor_protocol``), its paper-protocol evaluations with the safety wrapper's cost gate given here
    (``"gate"``, ``"gamma"``: EvalConfig's). ``"dagger"``: a dict of
    :class:`~seqampc.aggregation.AggregateConfig` fields (e.g. ``{"rounds": 2, "rollouts": 32, "max_states": 500,
    "epochs": 10}``; seed, workers and progress are the study's) adds DAgger rounds (``seqampc aggregate``) to
    every seed, started from ``rnn_improved_s<seed>`` (trained first; not evaluated) or, with no training levers,
    from ``rnn_s<seed>`` (not trained twice), into ``runs/<system>/rnn_improved_dagger_s<seed>``, whose last
    round's policy is the improved run evaluated as ``eval/<system>/rnn_improved_dagger_s<seed>``. Empty: no
    improved runs. Margin-expert data (``stage_margin``, ``terminal_eta``) is refused: the study does not generate
    a second dataset yet."""

    repair: tuple[int, ...] = ()
    """Repair budgets ``k`` (``EvalConfig.repair``, issue #28) at which the study also evaluates Seq-AMPC on the full
    set (``rnn_s<seed>``) and the improved controller (with its gate), paper protocol, into
    ``eval/<system>/<run>_repair<k>``, nominal and disturbed like the run's own evaluation, with
    ``repair_timing`` rollouts of each timed one state at a time (``EvalConfig.step_timing``). Empty: none."""
    repair_timing: int = 5
    """``EvalConfig.step_timing`` of the repair evaluations (0: not timed)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "repair", tuple(self.repair))
        if any(isinstance(k, bool) or not (isinstance(k, int) and k >= 1) for k in self.repair) \
                or len(set(self.repair)) != len(self.repair):
            raise SeqampcError(f"study {self.system}: repair must be distinct integers >= 1 (repair iterations of "
                               f"the extra evaluations); got {self.repair!r}")
        if isinstance(self.repair_timing, bool) or not (isinstance(self.repair_timing, int) and self.repair_timing >= 0):
            raise SeqampcError(f"study {self.system}: repair_timing must be an integer >= 0; got {self.repair_timing!r}")
        for f in ("n_train", "n_val", "n_test"):
            v = getattr(self, f)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise SeqampcError(f"study {self.system}: {f} must be a positive integer; got {v!r}")
        if not self.fractions or any(not (0 < f <= 1) for f in self.fractions):
            raise SeqampcError(f"study {self.system}: fractions must lie in (0, 1]; got {self.fractions}")
        for name in ("train", "rnn", "evaluate", "expert", "overrides", "improved"):
            object.__setattr__(self, name, dict(getattr(self, name)))
        self._check_improved()
        from seqampc.evaluation.evaluate import EvalConfig

        rollouts = self._eval_fields().get("rollouts", EvalConfig.rollouts)  # the test set must hold them
        if isinstance(rollouts, int) and rollouts > self.n_test:
            raise SeqampcError(f"study {self.system}: rollouts ({rollouts}) > n_test ({self.n_test})")
        for kind in KIND_NAMES:  # validates every config the study will build
            self.train_config(kind)
        self.eval_config(), self.expert_config()
        if self.improved:
            self.train_config(RNN, improved=True), self.eval_config(improved=True)
        if self.anchor_protocol:
            self.eval_config(protocol="anchor"), self.eval_config(protocol="anchor", improved=bool(self.improved))
        for k in self.repair:
            self.eval_config(repair=k), self.eval_config(repair=k, improved=bool(self.improved))

    def _check(self, what: str, cls, given: dict, per_run=()):
        """``given`` as keyword arguments of ``cls``: unknown or per-run fields raise, naming ``what``."""
        valid = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(given) - valid) or sorted(set(given) & set(per_run))
        if bad:
            why = "set per run by the study" if set(bad) <= set(per_run) else f"not a field of {cls.__name__}"
            raise SeqampcError(f"study {self.system}: {what} {', '.join(map(repr, bad))}: {why}")

    def _check_improved(self) -> None:
        """``improved`` holds TrainConfig fields and the cost gate, nothing the study sets itself."""
        from seqampc.expert.nmpc import ExpertConfig

        margin = sorted(set(self.improved) & set(ExpertConfig.MARGIN_FIELDS))
        if margin:
            raise SeqampcError(f"study {self.system}: improved {', '.join(map(repr, margin))}: margin-expert data is "
                               f"not generated by the study; drop it, or train on a margin dataset with "
                               f"`seqampc generate --stage-margin ...` and `seqampc train`")
        if "policy" in self.improved:
            raise SeqampcError(f"study {self.system}: improved 'policy': the improved controller is Seq-AMPC (rnn); "
                               f"drop the key")
        if DAGGER in self.improved:
            if isinstance(self.improved[DAGGER], dict):  # a copy (frozen: the caller's dict may change)
                object.__setattr__(self, "improved", {**self.improved, DAGGER: dict(self.improved[DAGGER])})
            self.dagger_config()  # validates

    @property
    def dagger(self) -> bool:
        """Whether the improved Seq-AMPC runs DAgger rounds (``improved["dagger"]``)."""
        return DAGGER in self.improved

    @property
    def improved_trains(self) -> bool:
        """Whether :attr:`improved` has training levers (else a DAgger start is the plain ``rnn_s<seed>`` run)."""
        return bool(self._improved_parts()[0])

    def dagger_config(self, seed: int = 0, workers: int | None = None, progress: bool = True):
        """The :class:`~seqampc.aggregation.AggregateConfig` of the DAgger rounds of seed ``seed`` (None without
        ``improved["dagger"]``); unknown or per-run fields and bad values raise in one line."""
        from seqampc.aggregation import AggregateConfig

        if DAGGER not in self.improved:
            return None
        given = self.improved[DAGGER]
        if not isinstance(given, dict) or not given:
            raise SeqampcError(f"study {self.system}: improved 'dagger' must be a non-empty dict of AggregateConfig "
                               f"fields, e.g. {{'rounds': 2, 'rollouts': 32}}; got {given!r}")
        self._check("improved dagger", AggregateConfig, given, _PER_RUN["dagger"])
        return self._make("improved dagger", AggregateConfig, dict(given, seed=seed, workers=workers,
                                                                    progress=progress))

    def _improved_parts(self) -> tuple[dict, dict]:
        """``improved`` split into its TrainConfig fields and its EvalConfig fields (the gate); ``"dagger"`` is in
        neither (:meth:`dagger_config`)."""
        ev = {k: v for k, v in self.improved.items() if k in _IMPROVED_EVAL}
        return {k: v for k, v in self.improved.items() if k not in _IMPROVED_EVAL and k != DAGGER}, ev

    def _eval_fields(self) -> dict:
        from seqampc.evaluation.evaluate import EvalConfig

        merged = {**STUDY_EVAL_DEFAULTS, **self.evaluate}
        self._check("evaluate", EvalConfig, self.evaluate, _PER_RUN["evaluate"])
        return merged

    def _make(self, what: str, cls, kw: dict):
        try:
            return cls(**kw)
        except SeqampcError as exc:
            raise SeqampcError(f"study {self.system}: {what}: {exc}") from None

    def train_config(self, policy: str, fraction: float = 1.0, seed: int = 0, device: str = "auto",
                     progress: bool = True, improved: bool = False):
        """The :class:`~seqampc.training.TrainConfig` of the run ``policy`` / ``fraction`` / ``seed``
        (``improved``: of the improved Seq-AMPC run, with the TrainConfig fields of :attr:`improved`)."""
        from seqampc.training.loop import TrainConfig

        self._check("train", TrainConfig, self.train, _PER_RUN["train"])
        self._check("rnn", TrainConfig, self.rnn, _PER_RUN["train"])
        levers = self._improved_parts()[0] if improved else {}
        self._check("improved", TrainConfig, levers, _PER_RUN["train"])
        epochs = self.train.get("epochs", TrainConfig.epochs)
        kw = {"checkpoint_every": max(1, min(10, epochs // 10)) if isinstance(epochs, int) else 1, **self.train,
              **(self.rnn if policy == RNN else {}), **levers}
        return self._make("train", TrainConfig, dict(kw, policy=policy, fraction=fraction, seed=seed, device=device,
                                                     progress=progress))

    def eval_config(self, seed: int = 0, progress: bool = True, protocol: str = "paper", improved: bool = False,
                    repair: int = 0):
        """The :class:`~seqampc.evaluation.EvalConfig` of the evaluation of a run trained with ``seed``, under
        ``protocol`` (``"anchor"``: the anchor protocol with its own gate); ``improved``: of an improved run (its
        paper-protocol evaluation takes the gate of :attr:`improved`); ``repair``: with the repair step of ``k``
        iterations and :attr:`repair_timing` timed rollouts (:attr:`repair`; paper protocol only)."""
        from seqampc.evaluation.evaluate import EvalConfig

        kw = self._eval_fields()
        if protocol == "anchor":
            kw = {k: v for k, v in kw.items() if k not in _IMPROVED_EVAL} | {"protocol": "anchor"}
        elif improved:
            kw |= self._improved_parts()[1]
        kw["disturbance"] = bool(kw["disturbance"]) and (self.disturbance_seeds is None
                                                         or seed in self.disturbance_seeds)
        kw["open_loop_points"] = min(kw.get("open_loop_points", EvalConfig.open_loop_points), self.n_test)
        kw["expert_rollouts"] = min(kw.get("expert_rollouts", EvalConfig.expert_rollouts),
                                    kw.get("rollouts", EvalConfig.rollouts))
        what = "improved" if improved and protocol != "anchor" and self.improved else "evaluate"
        if repair:
            if protocol != "paper":
                raise SeqampcError(f"study {self.system}: the repair evaluations use the paper protocol")
            kw |= {"repair": repair, "step_timing": min(self.repair_timing, kw.get("rollouts", EvalConfig.rollouts))}
            what = f"repair {repair}"
        return self._make(what, EvalConfig, dict(kw, seed=seed, progress=progress))

    def expert_config(self):
        """The :class:`~seqampc.expert.ExpertConfig` of the data generation."""
        from seqampc.expert.nmpc import ExpertConfig

        self._check("expert", ExpertConfig, self.expert)
        return self._make("expert", ExpertConfig, self.expert)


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


_FEASIBILITY_LOSS = {"feasibility_weight": 1.0, "terminal_weight": 1.0, "feasibility_margin": 0.05}
"""The feasibility-aware loss at the ablation's settings (studies/ablation.py BUDGET; results/ABLATION.md)."""
_DAGGER = {"rounds": 2, "rollouts": 32, "max_states": 500, "epochs": 10}
"""The DAgger rounds at the ablation's settings (studies/ablation.py BUDGET ``dagger``; ``seqampc aggregate``)."""
_REPAIR = (1, 2)
"""The repair budgets of the second edition's repair evaluations (issue #28), the ablation over ``k`` on the
trained policies: one iteration, whose worst repaired step fits a quarter of the expert's median warm solve on
the quadcopter and the kinematic vehicle (``benchmarks/results/repair_closed_loop_<system>.md``: 19% and 15%),
and two, which the kinematic vehicle's DAgger-improved Seq-AMPC needs (seed 0, 200 rollouts: 76% of the steps
intervened at k = 1, 10% at k = 2) at about 32% of its expert's solve."""
_STACKED = {"policy_config": {"topology": "stacked"}}
"""The Seq-AMPC the committed ``results/`` were trained with (``RNNConfig`` topology "stacked", the default before
the paper's network was; the run identities are those of the runs in ``results/``)."""


def _paper_rnn(system: str) -> dict:
    """The paper's Seq-AMPC as ``SystemStudy.rnn`` fields: its network (``RNNConfig`` topology "paper") and its
    training recipe (:func:`seqampc.training.paper_recipe`: MAE, constant learning rate 1e-3, early stopping on the
    validation loss with the best weights restored) except two fields that only make sense with the paper's
    epoch counts, which stay the preset's:

    * the patience (the paper's 1,000 epochs are beyond every epoch limit here);
    * the minibatch (the preset's 256, AMPC's too): the paper's 6,250 (quadcopter) / 1,000 (vehicles) go with its
      9.6M quadcopter samples and 1,000-epoch patience. At this preset's sizes and epoch limits they would leave
      ``ceil(96,000 / 6,250) * 30 = 480`` Adam steps for the quadcopter (the paper: 1,536 per epoch) and
      ``55 * 50 = 2,750`` for the kinematic vehicle, against 11,250 and 10,750 at 256; a larger batch is not
      faster per sample on a CPU either (1.0-1.1x, ``benchmarks/results/seq_topology.md``). The recipe is
      available whole as ``training.recipe("paper", system)``."""
    from seqampc.training.loop import paper_recipe

    fields = {k: v for k, v in paper_recipe(system).items() if k not in ("patience", "batch_size")}
    return {"policy_config": {"topology": "paper"}, **fields}


PRESETS: dict[str, StudyConfig] = {
    # README's run command: kinematic vehicle, small, ~3.5 min on 2 cores (measured: README "Quick start")
    "demo": StudyConfig(
        name="demo",
        description="kinematic vehicle only, small data and short training (the README's run command)",
        systems=(SystemStudy("kinematic_vehicle", n_train=2000, n_val=300, n_test=300,
                             train={"epochs": 60, "patience": 20},
                             evaluate={"rollouts": 200, "open_loop_points": 300, "expert_rollouts": 8,
                                       "disturbance": True}),),
    ),
    # CI: every stage on every system, tiny sizes (minutes on 2 cores), the default (paper) Seq-AMPC; its metrics are
    # the committed fixture tests/data/ci_study_metrics.json (regenerated with the design fix of issue #21)
    "ci": StudyConfig(
        name="ci",
        description="all three systems end to end with tiny sizes (CI's smoke test of the study)",
        systems=(
            SystemStudy("quadcopter", n_train=120, n_val=30, n_test=30, train={"epochs": 3, "patience": 3},
                        fractions=(1.0, 0.25),
                        evaluate={"rollouts": 20, "open_loop_points": 30, "expert_rollouts": 2},
                        preset="compact", expert={"max_iter": 80}),
            SystemStudy("kinematic_vehicle", n_train=120, n_val=30, n_test=30, train={"epochs": 3, "patience": 3},
                        evaluate={"rollouts": 20, "open_loop_points": 30, "expert_rollouts": 2}),
            SystemStudy("dynamic_vehicle", n_train=24, n_val=8, n_test=8, train={"epochs": 2, "patience": 2},
                        evaluate={"rollouts": 4, "open_loop_points": 8, "expert_rollouts": 0},
                        expert={"max_iter": 60}),
        ),
    ),
    # the committed results/: about five hours on a 2-core CPU machine (results/REPORT.md has the wall
    # time of every stage); a GPU and a cluster take the same preset to the paper's sizes by changing n_train
    "full": StudyConfig(
        name="full",
        description="the committed results: about five hours on a 2-core CPU machine without a GPU",
        seeds=(0, 1, 2),
        systems=(
            SystemStudy("quadcopter", n_train=96000, n_val=1000, n_test=1000, train={"epochs": 30, "patience": 10},
                        rnn={"epochs": 20, **_STACKED}, fractions=(1.0, 0.25, 0.1),
                        evaluate={"rollouts": 1000, "open_loop_points": 1000, "expert_rollouts": 10},
                        preset="compact", seeds=(0, 1), expert={"max_iter": 36}),
            SystemStudy("kinematic_vehicle", n_train=3000, n_val=400, n_test=1000,
                        train={"epochs": 200, "patience": 30}, rnn={"epochs": 50, **_STACKED},
                        evaluate={"rollouts": 1000, "open_loop_points": 1000, "expert_rollouts": 10}),
            SystemStudy("dynamic_vehicle", n_train=800, n_val=200, n_test=1000, train={"epochs": 200, "patience": 30},
                        rnn={"epochs": 50, **_STACKED},
                        evaluate={"rollouts": 1000, "open_loop_points": 1000, "expert_rollouts": 2},
                        disturbance_seeds=(0,), expert={"max_iter": 60}),
        ),
    ),
    # issue #15's second edition: the paper's vehicle data sizes, three seeds of both policies everywhere, the same
    # epoch limit for both policies within a benchmark, both protocols, the improved controller. Wall time on the
    # 2-core CPU machine of results/ (`python studies/estimate_wall.py second`, scaled from results/stages.json):
    # see the description; not run here
    "second": StudyConfig(
        name="second",
        description=("issue #15's second edition (paper-sized vehicle data, seeds 0-2 for both policies, one epoch "
                     "limit per benchmark, paper and anchor protocols, the paper's Seq-AMPC network and training "
                     "recipe, the improved Seq-AMPC): about 10 h on the 2-core CPU machine of results/ (3.5 h of "
                     "it training, 2.8 h generation, 3.5 h evaluation; 35 h without the expert's measured speed-up; "
                     "`python studies/estimate_wall.py second`); a GPU shortens the training part"),
        seeds=(0, 1, 2),
        systems=(
            SystemStudy("quadcopter", n_train=96000, n_val=1000, n_test=1000, train={"epochs": 30, "patience": 10},
                        rnn=_paper_rnn("quadcopter"), fractions=(1.0, 0.25, 0.1), preset="compact",
                        expert={"max_iter": 36},
                        evaluate={"rollouts": 1000, "open_loop_points": 1000, "expert_rollouts": 10},
                        anchor_protocol=True,
                        # the ablation's best (results/ABLATION.md): DAgger (its rounds, rollouts, states and
                        # warm-started epochs per round) from rnn_s<seed> + the decrease gate, gamma 0.1 (32%
                        # intervention steps in the ablation, against 45% with the gate alone); no training levers
                        # (they all raised the intervention steps with the gate)
                        improved={"dagger": dict(_DAGGER), "gate": "decrease", "gamma": 0.1}, repair=_REPAIR),
            # the vehicles on the task the expert finishes (system preset "reach", issue #23; the default task
            # stays available as preset "arena"): the ablation's levers were chosen on the arena task
            SystemStudy("kinematic_vehicle", n_train=55000, n_val=2000, n_test=1000, preset="reach",
                        train={"epochs": 50, "patience": 30}, rnn=_paper_rnn("kinematic_vehicle"),
                        evaluate={"rollouts": 1000, "open_loop_points": 1000, "expert_rollouts": 10},
                        anchor_protocol=True,
                        # DAgger from rnn_s<seed> (its rounds held out a share of their states for early
                        # stopping), strict gate: measured on the reach task at the ablation's budget
                        # (benchmarks/results/vehicle_task.md, part 3) it raised the naive closed loop's safety
                        # from 6 / 48 / 0% (seeds 0-2) to 90.5 / 92 / 90%, while the feasibility-aware loss, the
                        # ablation's choice on the arena task (results/ABLATION.md), left it at 0 / 57 / 0%; the
                        # decrease gate is not valid on the braking terminal set
                        improved={"dagger": dict(_DAGGER)}, repair=_REPAIR),
            SystemStudy("dynamic_vehicle", n_train=116000, n_val=2000, n_test=1000, preset="reach",
                        train={"epochs": 20, "patience": 10}, rnn=_paper_rnn("dynamic_vehicle"),
                        evaluate={"rollouts": 1000, "open_loop_points": 1000, "expert_rollouts": 2},
                        disturbance_seeds=(0,), expert={"max_iter": 60}, anchor_protocol=True,
                        # DAgger, strict gate, as on the kinematic vehicle: on the reach task (vehicle_task.md,
                        # part 3, seed 0) the naive closed loop's safety 86 -> 95%, the wrapped one's target
                        # reached 75 -> 90%, safety-driven interventions 90.5 -> 1.7% of the intervention steps;
                        # on the arena task the ablation's rule found no lever (results/ABLATION.md)
                        improved={"dagger": dict(_DAGGER)}, repair=_REPAIR),
        ),
    ),
}
