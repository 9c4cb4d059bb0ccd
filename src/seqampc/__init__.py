"""seqampc: safe learning-based nonlinear MPC.

Pipeline: ``systems`` -> ``design`` -> ``expert`` -> data -> policies -> training (-> ``aggregation``: DAgger
rounds) -> safety -> evaluation.

The subpackages are imported on first use (``seqampc.systems`` works after ``import seqampc``), so that
``seqampc --help`` and argument errors do not pay for CasADi, cvxpy or PyTorch.
"""

__version__ = "0.1.0"

from seqampc.errors import SeqampcError  # noqa: F401

_SUBPACKAGES = ("systems", "design", "expert", "data", "policies", "training", "aggregation", "safety", "evaluation",
                "study", "deploy", "utils")


def __getattr__(name: str):
    if name in _SUBPACKAGES:
        import importlib

        return importlib.import_module(f"seqampc.{name}")
    raise AttributeError(f"module 'seqampc' has no attribute {name!r}")
