"""The paper's study as one resumable pipeline: generate -> train (AMPC, Seq-AMPC) -> evaluate -> report.

``seqampc study --preset NAME --out DIR`` runs a committed preset (:data:`PRESETS`); ``seqampc demo`` is the
``demo`` preset. Every stage is skipped when its output is already complete, so a killed study continues where
it stopped, and ``DIR/stages.json`` records the machine and wall time of every stage.

The names are loaded on first use: the presets validate their stage configs on construction (which imports
torch and CasADi), and importing ``seqampc.study.command`` (the CLI's parser) must not.
"""

_WHERE = {"PRESETS": "presets", "StudyConfig": "presets", "StudyResult": "runner", "SystemStudy": "presets",
          "plan_stages": "runner", "run_study": "runner"}

__all__ = ["PRESETS", "StudyConfig", "StudyResult", "SystemStudy", "plan_stages", "run_study"]


def __getattr__(name: str):
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"seqampc.study.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'seqampc.study' has no attribute {name!r}")
