"""Training of AMPC / Seq-AMPC policies on expert datasets: :func:`train` with a :class:`TrainConfig`.

>>> from seqampc.training import TrainConfig, recipe, train
>>> r = train(TrainConfig(policy="rnn", epochs=200, patience=20), "data/quad-train", "data/quad-val",
...           "runs/quad-rnn")                                   # doctest: +SKIP
>>> r.best_epoch, r.best_val_loss                                # doctest: +SKIP
>>> recipe("paper", "quadcopter", epochs=200).batch_size          # the paper's recipe: MAE, lr 1e-3, batch
6250

The loop: :mod:`seqampc.training.loop` (its data: :mod:`seqampc.training.sources`; curves:
:mod:`seqampc.training.curves`; the run's record and identity: :mod:`seqampc.artefacts.run`); the ``seqampc train``
command: :mod:`seqampc.training.command`.
"""

from seqampc.training.loop import (
                                   LR_SCHEDULES,
                                   paper_batch,
                                   RECIPES,
                                   TrainConfig,
                                   TrainResult,
                                   dataset_manifest,
                                   paper_recipe,
                                   plot_curves,
                                   recipe,
                                   run_identity,
                                   train,
)

__all__ = ["LR_SCHEDULES", "RECIPES", "TrainConfig", "TrainResult", "dataset_manifest", "paper_batch",
           "paper_recipe", "plot_curves", "recipe", "run_identity", "train"]
