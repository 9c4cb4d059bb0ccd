"""Print the README's one-table summary of a results folder (mean ± std over seeds, the paper's number in brackets).

    python studies/summary_table.py results/
"""

from __future__ import annotations

import sys
from pathlib import Path

from seqampc.evaluation.report import summary_table

if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__)
        sys.exit(2)
    evals = sorted(p.parent for p in Path(sys.argv[1]).glob("eval/*/*/metrics.json"))
    if not evals:
        print(f"error: no eval/<system>/<run>/metrics.json under {sys.argv[1]}", file=sys.stderr)
        sys.exit(2)
    print(summary_table(evals), end="")
