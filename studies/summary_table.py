"""Print the README's one-table summary of a results folder (mean ± std over seeds, the paper's number in brackets).

    python studies/summary_table.py results/
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from seqampc.evaluation.report import PAPER, POLICY_LABELS

ORDER = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")


def _cell(vals, paper=None, digits=1):
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    txt = f"{vals[0]:.{digits}f}" if len(vals) == 1 else f"{np.mean(vals):.{digits}f} ± {np.std(vals, ddof=1):.{digits}f}"
    return txt if paper is None else f"{txt} ({paper:g})"


def main(root: str) -> int:
    groups = defaultdict(list)
    for f in sorted(Path(root).glob("eval/*/*/metrics.json")):
        m = json.loads(f.read_text())
        groups[(m["system"], m["policy"], m["training"]["fraction"])].append(m)
    t1 = PAPER["table1_open_loop"]["rows"]
    t2 = PAPER["table2_closed_loop"]["rows"]
    print("| system | policy | data | seeds | feas. successor [%] (paper) | naive safe [%] (paper) | wrapped safe [%] "
          "nominal / disturbed | interv. rollouts [%] (paper) | interv. steps [%] | target reached wrapped / expert [%] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    key = lambda k: (ORDER.index(k[0]) if k[0] in ORDER else 9, k[1], -k[2])
    for (system, pol, frac) in sorted(groups, key=key):
        ms = groups[(system, pol, frac)]
        full = frac == 1.0
        p1 = t1.get(system, {}).get(pol, {}).get("feasible_pct") if full else None
        p2 = t2.get(system, {}).get(pol, {}) if full else {}
        cl = [m["closed_loop"] for m in ms]
        dist = [m["closed_loop_disturbed"]["wrapped_safe_pct"] for m in ms if m.get("closed_loop_disturbed")]
        print(f"| {system} | {POLICY_LABELS.get(pol, pol)} | {ms[0]['training']['n_train']} | {len(ms)} | "
              f"{_cell([m['open_loop']['successor_feasible_pct'] for m in ms], p1)} | "
              f"{_cell([c['naive_safe_pct'] for c in cl], p2.get('safe_pct'))} | "
              f"{_cell([c['wrapped_safe_pct'] for c in cl])} / {_cell(dist)} | "
              f"{_cell([c['intervention_rollouts_pct'] for c in cl], p2.get('interv_pct'))} | "
              f"{_cell([c['intervention_steps_pct'] for c in cl])} | "
              f"{_cell([c['target_reached_pct'] for c in cl])} / "
              f"{_cell([c['expert']['target_reached_pct'] for c in cl if c.get('expert')])} |")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
