"""Training of AMPC / Seq-AMPC policies on expert datasets: :func:`train` with a :class:`TrainConfig`.

>>> from seqampc.training import TrainConfig, train
>>> r = train(TrainConfig(policy="rnn", epochs=200, patience=20), "data/quad-train", "data/quad-val",
...           "runs/quad-rnn")                                   # doctest: +SKIP
>>> r.best_epoch, r.best_val_loss                                # doctest: +SKIP

The loop: :mod:`seqampc.training.loop`; the ``seqampc train`` command: :mod:`seqampc.training.command`.
"""

from seqampc.training.loop import (
                                   LR_SCHEDULES,
                                   TrainConfig,
                                   TrainResult,
                                   dataset_manifest,
                                   plot_curves,
                                   run_identity,
                                   train,
)

__all__ = ["LR_SCHEDULES", "TrainConfig", "TrainResult", "dataset_manifest", "plot_curves", "run_identity", "train"]
