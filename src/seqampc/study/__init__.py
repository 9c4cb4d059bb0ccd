"""The paper's study as one resumable pipeline: generate -> train (AMPC, Seq-AMPC) -> evaluate -> report.

``seqampc study --preset NAME --out DIR`` runs a committed preset (:data:`PRESETS`); ``seqampc demo`` is the
``demo`` preset. Every stage is skipped when its output is already complete, so a killed study continues where
it stopped, and ``DIR/stages.json`` records the machine and wall time of every stage.
"""

from seqampc.study.presets import PRESETS, StudyConfig, SystemStudy
from seqampc.study.runner import run_study

__all__ = ["PRESETS", "StudyConfig", "SystemStudy", "run_study"]
