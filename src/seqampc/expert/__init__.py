"""The robust NMPC expert and the independent feasibility check.

>>> from seqampc import systems, design, expert
>>> s = systems.make("quadcopter")
>>> mpc = expert.RobustNMPC(s, design.get(s))             # backend "fatrop" (default) or "ipopt"
>>> r = mpc.solve(x0)                                     # doctest: +SKIP
>>> r.X.shape, r.U.shape, r.status, r.feasible            # doctest: +SKIP
"""

from seqampc.expert.feasibility import CONSTRAINT_TOL, SequenceCheck, check_sequences, sequence_cost
from seqampc.expert.nmpc import BACKENDS, STATUSES, ExpertConfig, ExpertResult, RobustNMPC

__all__ = [
           "BACKENDS",
           "CONSTRAINT_TOL",
           "STATUSES",
           "ExpertConfig",
           "ExpertResult",
           "RobustNMPC",
           "SequenceCheck",
           "check_sequences",
           "sequence_cost",
]
