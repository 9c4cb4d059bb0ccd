"""Evaluation: open-loop feasibility, lock-step closed loops (naive, wrapped, expert), metrics, figures, report.

* :func:`evaluate` (``seqampc evaluate``) -- one trained run on a test dataset -> ``EVAL/metrics.json`` + figures.
* :func:`simulate` -- batched closed loop of any proposal function under the safety filter.
* :func:`open_loop` -- the paper's open-loop feasibility protocol.
* ``report.build_report`` (``seqampc report``) -- the paper's tables side by side with its numbers.
"""

from seqampc.evaluation.closed_loop import ClosedLoopResult, ExpertProposer, simulate
from seqampc.evaluation.evaluate import EvalConfig, evaluate
from seqampc.evaluation.open_loop import open_loop

__all__ = ["ClosedLoopResult", "EvalConfig", "ExpertProposer", "evaluate", "open_loop", "simulate"]
