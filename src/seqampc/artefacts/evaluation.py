"""The evaluation's record: ``EVAL/metrics.json`` (written last, so its presence means the evaluation finished;
:mod:`seqampc.evaluation.evaluate` lists its keys).

Layout ``schema`` :data:`SCHEMA`. Its identity fields are ``eval_config`` (the settings, resolved) and
``run_identity`` (the ``run.json`` identity of the run evaluated). Older layouts of schema 1, migrated on reading
(:attr:`EvaluationArtefact.eval_config`; :attr:`~EvaluationArtefact.metrics` stays what the file holds):

* no ``gate`` / ``gamma`` (before the cost gate was recorded): the strict gate, ``gamma = 1``;
* no ``protocol`` / ``first_candidate`` (before the anchor protocol), ``repair`` (before the repair step) or
  ``step_timing`` (before the deployed step was timed): :data:`OMITTED_DEFAULTS`, the paper protocol, its first
  candidate, no repair and no timing (which :func:`evaluation_identity` leaves out too, so such an evaluation
  keeps the identity it always had). An evaluation with a repair also records its resolved settings,
  ``repair_settings`` (:meth:`seqampc.safety.repair.RepairConfig.to_dict`), which are part of its identity;
* no ``run_identity`` (before it was recorded): the evaluated run is recognised by its ``n_train`` and
  ``best_val_loss`` (``metrics["training"]`` against ``run.json``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from seqampc.artefacts.base import Artefact
from seqampc.utils.identity import differing_fields, same_json

__all__ = ["OMITTED_DEFAULTS", "SCHEMA", "EvaluationArtefact", "evaluation_identity"]

SCHEMA = 1
"""``metrics.json["schema"]`` (``seqampc.evaluation.records.METRICS_SCHEMA`` is this constant: the typed reading of the
metrics that the report uses, ``records.read_record``, builds on this record's layer)."""
OMITTED_DEFAULTS = {"protocol": "paper", "first_candidate": "auto", "repair": 0, "step_timing": 0}
"""Evaluation settings added after evaluations were first stored: :func:`evaluation_identity` leaves them out at
these values, and the record reads metrics without them as these."""
_LEGACY_GATE = {"gate": "strict", "gamma": 1.0}
"""What metrics written before the cost gate was recorded used."""


def evaluation_identity(cfg, run_dir) -> dict:
    """What an evaluation of ``run_dir`` under the ``EvalConfig`` ``cfg`` must match to be current:
    ``eval_config``, the settings ``cfg`` fixes (fields left at None are resolved by ``evaluate`` and stored
    resolved in ``metrics.json["eval_config"]``; progress is not a setting; :data:`OMITTED_DEFAULTS` left out at
    their values), and ``run``, the run's ``run.json`` as it is now (None before it is trained): its ``identity``
    must equal ``metrics.json["run_identity"]``, so a retrained run is evaluated again."""
    rj = Path(run_dir) / "run.json"
    try:
        run = json.loads(rj.read_text())
    except (OSError, ValueError):
        run = None
    want = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "progress" and v is not None
            and not (k in OMITTED_DEFAULTS and v == OMITTED_DEFAULTS[k])}
    if cfg.repair:  # the repair's other settings are RepairConfig defaults: a changed default is another method
        from seqampc.safety.repair import RepairConfig

        want["repair_settings"] = RepairConfig(iterations=cfg.repair).to_dict()
    return {"eval_config": want, "run": run}


class EvaluationArtefact(Artefact):
    """An evaluation folder, as its ``metrics.json`` describes it."""

    kind, label, format, schema = "evaluation", "evaluation", None, SCHEMA
    fix = "rerun the `seqampc evaluate` command that wrote {path}"

    @classmethod
    def meta_file(cls, path: Path) -> Path:
        return Path(path) / "metrics.json"

    @property
    def metrics(self) -> dict:
        """What ``metrics.json`` holds, as stored."""
        return self.raw

    @property
    def eval_config(self) -> dict:
        """The stored evaluation settings with what older layouts left implicit (module docstring)."""
        return {**_LEGACY_GATE, **OMITTED_DEFAULTS, **(self.raw.get("eval_config") or {})}

    @property
    def run_identity(self) -> dict | None:
        """The identity of the run it evaluated (None: written before it was recorded)."""
        return self.raw.get("run_identity")

    @property
    def identity(self) -> dict:
        return {"eval_config": self.eval_config, "run_identity": self.run_identity}

    def differs(self, identity: dict) -> list[str]:
        """Requested settings that differ from the stored ones (fields the request leaves at None are resolved
        by ``evaluate`` and not compared) and ``run`` unless the evaluated run is the run as it is now."""
        diff = ["eval_config." + k for k in differing_fields({**OMITTED_DEFAULTS, **identity["eval_config"]},
                                                              self.eval_config)]
        run = identity["run"]
        if run is None:
            return diff + ["run"]
        if "run_identity" in self.raw:
            same = same_json(self.raw["run_identity"], run.get("identity"))
        else:
            tr = self.raw.get("training", {})
            same = tr.get("n_train") == run.get("n_train") and tr.get("best_val_loss") == run.get("best_val_loss")
        return diff if same else diff + ["run"]
