"""On-policy data aggregation (DAgger): :func:`aggregate` with an :class:`AggregateConfig`.

>>> from seqampc.aggregation import AggregateConfig, aggregate
>>> res = aggregate("runs/kin-mlp", "data/kin-train", "data/kin-val", "runs/kin-dagger",
...                    AggregateConfig(rounds=2, rollouts=64, max_states=500))   # doctest: +SKIP
>>> res.rounds[-1].metrics["rollouts_after"]["intervention_steps_pct"]            # doctest: +SKIP

The rounds: :mod:`seqampc.aggregation.loop`; labelling given states: :mod:`seqampc.data.label`; the warm start:
:mod:`seqampc.training.warm`; the ``seqampc aggregate`` command: :mod:`seqampc.aggregation.command`;
:func:`is_finished` tells whether a rounds folder is complete for a config (the currency test of its record,
:class:`seqampc.artefacts.AggregationArtefact`, which the study asks too).
"""

from seqampc.aggregation.loop import (AggregateConfig, AggregateResult, RoundResult, aggregate, collect_states,
                                      is_finished)

__all__ = ["AggregateConfig", "AggregateResult", "RoundResult", "aggregate", "collect_states", "is_finished"]
