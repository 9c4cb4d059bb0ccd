"""seqampc: safe learning-based nonlinear MPC.

Pipeline: ``systems`` -> ``design`` -> ``expert`` -> data -> policies -> training -> safety -> evaluation.
"""

__version__ = "0.1.0"

from seqampc import systems  # noqa: F401
from seqampc.errors import SeqampcError  # noqa: F401
