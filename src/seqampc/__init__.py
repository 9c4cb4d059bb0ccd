"""seqampc: safe learning-based nonlinear MPC.

Pipeline: ``systems`` -> ``design`` -> ``expert`` -> data -> policies -> training -> safety -> evaluation.
"""

__version__ = "0.1.0"

from seqampc import systems  # noqa: E402,F401
from seqampc.errors import SeqampcError  # noqa: E402,F401
