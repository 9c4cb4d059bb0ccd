"""Evaluation: open-loop feasibility, lock-step closed loops (naive, wrapped, expert), metrics, figures, report.

* :func:`evaluate` (``seqampc evaluate``) -- one trained run on a test dataset -> ``EVAL/metrics.json`` + figures
  (returns an :class:`EvalResult`).
* :func:`simulate` -- batched closed loop of any proposal function under the safety filter.
* :func:`open_loop` -- the paper's open-loop feasibility protocol.
* ``records.read_record`` -- an ``EVAL/metrics.json`` read once into a typed, frozen ``EvalRecord`` (older layouts
  migrated in one place).
* ``report.build_report`` (``seqampc report``) -- the paper's tables side by side with its numbers.

The names are loaded on first use, so that importing ``seqampc.evaluation.command`` (the CLI's parser) does
not import the safety filter, the design or CasADi.
"""

import sys
import types

_WHERE = {"ClosedLoopResult": "closed_loop", "ExpertProposer": "closed_loop", "simulate": "closed_loop",
          "EvalConfig": "evaluate", "EvalResult": "evaluate", "evaluate": "evaluate",
          "evaluation_identity": "evaluate", "open_loop": "open_loop", "ReportResult": "report",
          "time_steps": "step_timing"}

__all__ = ["ClosedLoopResult", "EvalConfig", "EvalResult", "ExpertProposer", "ReportResult", "evaluate",
           "evaluation_identity", "open_loop", "simulate", "time_steps"]


def __getattr__(name: str):
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"seqampc.evaluation.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'seqampc.evaluation' has no attribute {name!r}")


class _Package(types.ModuleType):
    """The functions ``evaluate`` and ``open_loop`` stay this package's attributes when their submodules of the
    same name are imported (the import system binds a loaded submodule on its parent), as with eager imports."""

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _WHERE.get(name) == name:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
