"""The paper's published numbers the report sets beside ours (LaTeX source of the paper: Tables tab:open_loop,
tab:closed_loop, tab:quad_scaling_closedloop, tab:veh_reason_closed_loop), and which systems are its benchmarks.

Percentages in %, epochs in 10^3. Part of :mod:`seqampc.evaluation.report` (which re-exports :data:`PAPER`,
:data:`PAPER_COMPARISONS` and :data:`PAPER_ROW_NAMES`).
"""

from __future__ import annotations

import math

__all__ = ["PAPER", "PAPER_COMPARISONS", "PAPER_ROW_NAMES", "has_paper_system", "is_paper_system", "paper_row"]

PAPER_ROW_NAMES = {"quadcopter": "Quadcopter", "kinematic_vehicle": "ST-Vehicle Kinematic",
                   "dynamic_vehicle": "ST-Vehicle Dynamic"}
"""Our system name -> the row label of the paper's tables."""

PAPER: dict = {
    "table1_open_loop": {
        "source": "Table 1 (tab:open_loop): open loop, 1,000 test points; Epochs [10^3] until early stopping "
                  "(patience 1,000) or termination; Feas. [%] at the successor state reached by applying the "
                  "naive policy's first input at the feasible test state",
        "rows": {
            "quadcopter": {"paper_row": "Quadcopter",
                           "mlp": {"epochs_k": 100.0, "feasible_pct": 72.0},
                           "rnn": {"epochs_k": 2.75, "feasible_pct": 83.6}},
            "kinematic_vehicle": {"paper_row": "ST-Vehicle Kinematic",
                                  "mlp": {"epochs_k": 7.9, "feasible_pct": 35.3},
                                  "rnn": {"epochs_k": 4.1, "feasible_pct": 36.4}},
            "dynamic_vehicle": {"paper_row": "ST-Vehicle Dynamic",
                                "mlp": {"epochs_k": 3.7, "feasible_pct": 35.6},
                                "rnn": {"epochs_k": 7.9, "feasible_pct": 39.5}},
        },
    },
    "table2_closed_loop": {
        "source": "Table 2 (tab:closed_loop): closed loop from 1,000 random feasible initial states; Safe [%] = "
                  "rollouts of the naive NN satisfying all constraints; Interv. [%] = rollouts in which the safe "
                  "candidate was applied",
        "rows": {
            "quadcopter": {"paper_row": "Quadcopter",
                           "mlp": {"safe_pct": 84.8, "interv_pct": 8.2},
                           "rnn": {"safe_pct": 89.1, "interv_pct": 78.8}},
            "kinematic_vehicle": {"paper_row": "ST-Vehicle Kinematic",
                                  "mlp": {"safe_pct": 92.2, "interv_pct": 90.6},
                                  "rnn": {"safe_pct": 92.9, "interv_pct": 90.0}},
            "dynamic_vehicle": {"paper_row": "ST-Vehicle Dynamic",
                                "mlp": {"safe_pct": 54.1, "interv_pct": 94.4},
                                "rnn": {"safe_pct": 58.7, "interv_pct": 95.6}},
        },
    },
    "table3_quad_scaling": {
        "source": "Table 3 (tab:quad_scaling_closedloop): quadcopter Seq-AMPC (RNN) with fewer training samples; "
                  "Epochs [10^3], Feas. [%] (open loop), Safe [%] and Interv. [%] (closed loop)",
        "system": "quadcopter", "policy": "rnn",
        "rows": {
            1.0: {"paper_row": "1x", "epochs_k": 2.75, "feasible_pct": 83.6, "safe_pct": 89.1, "interv_pct": 78.8},
            0.25: {"paper_row": "1/4x", "epochs_k": 4.92, "feasible_pct": 83.5, "safe_pct": 87.5, "interv_pct": 78.4},
            0.1: {"paper_row": "1/10x", "epochs_k": 6.59, "feasible_pct": 79.9, "safe_pct": 82.8, "interv_pct": 78.2},
        },
    },
    "table4_reasons": {
        "source": "Table 4 (tab:veh_reason_closed_loop): reasons for applying the safe candidate (several may "
                  "apply): State (predicted state/input infeasible), Term. (X_N outside the terminal set), Cost "
                  "(no cost decrease vs. the shifted candidate). The caption says % over rollouts where the "
                  "candidate is applied, the text says over time steps where it is applied",
        "rows": {
            "quadcopter": {"paper_row": "Quadcopter",
                           "mlp": {"state": 72.5, "terminal": 2.6, "cost": 40.6},
                           "rnn": {"state": 9.2, "terminal": 98.5, "cost": 44.5}},
            "kinematic_vehicle": {"paper_row": "ST-Vehicle Kinematic",
                                  "mlp": {"state": 0.0, "terminal": 90.5, "cost": 57.7},
                                  "rnn": {"state": 0.0, "terminal": 89.5, "cost": 64.0}},
            "dynamic_vehicle": {"paper_row": "ST-Vehicle Dynamic",
                                "mlp": {"state": 0.0, "terminal": 90.0, "cost": 79.6},
                                "rnn": {"state": 0.0, "terminal": 90.0, "cost": 71.6}},
        },
    },
}
"""The paper's published numbers, by table: ``rows[system][policy][metric]`` (Table 3: ``rows[fraction]``)."""


PAPER_COMPARISONS: dict = {
    "source": "root_arxiv.tex of the paper (in ../shared/paper/000_414a7de3279f3be2.txt, where root_arxiv.tex "
              "line L is line L + 1); nominal plant only, full training data",
    "rows": {
        "quadcopter": {
            "successor_feasible_pct": {"mlp": 72.0, "rnn": 83.6, "tex": "root_arxiv.tex:404 (tab:open_loop, Feas.)"},
            "naive_safe_pct": {"mlp": 84.8, "rnn": 89.1, "tex": "root_arxiv.tex:426 (tab:closed_loop, Safe)"},
            "intervention_rollouts_pct": {"mlp": 8.2, "rnn": 78.8,
                                          "tex": "root_arxiv.tex:426 (tab:closed_loop, Interv.)"}},
        "kinematic_vehicle": {
            "successor_feasible_pct": {"mlp": 35.3, "rnn": 36.4, "tex": "root_arxiv.tex:405 (tab:open_loop, Feas.)"},
            "naive_safe_pct": {"mlp": 92.2, "rnn": 92.9, "tex": "root_arxiv.tex:427 (tab:closed_loop, Safe)"},
            "intervention_rollouts_pct": {"mlp": 90.6, "rnn": 90.0,
                                          "tex": "root_arxiv.tex:427 (tab:closed_loop, Interv.)"}},
        "dynamic_vehicle": {
            "successor_feasible_pct": {"mlp": 35.6, "rnn": 39.5, "tex": "root_arxiv.tex:406 (tab:open_loop, Feas.)"},
            "naive_safe_pct": {"mlp": 54.1, "rnn": 58.7, "tex": "root_arxiv.tex:428 (tab:closed_loop, Safe)"},
            "intervention_rollouts_pct": {"mlp": 94.4, "rnn": 95.6,
                                          "tex": "root_arxiv.tex:428 (tab:closed_loop, Interv.)"}},
    },
}
"""The paper's AMPC and Seq-AMPC numbers of each "Seq-AMPC vs AMPC" comparison it publishes, with the LaTeX line
they stand on: ``rows[system][metric] = {"mlp", "rnn", "tex"}`` (the same numbers as :data:`PAPER`)."""


def paper_row(table: str, system: str, policy: str, fraction: float) -> dict:
    """``PAPER[table]["rows"][system][policy]`` (``{}`` where the paper has none, and for a training fraction
    other than 1: the paper's Tables 1, 2 and 4 are on the full training set)."""
    if not math.isclose(fraction, 1.0):
        return {}
    return PAPER[table]["rows"].get(system, {}).get(policy, {})


def is_paper_system(system: str) -> bool:
    """Whether ``system`` is one of the paper's benchmarks (a key of :data:`PAPER_ROW_NAMES`)."""
    return system in PAPER_ROW_NAMES


def has_paper_system(groups) -> bool:
    """Whether any system of ``groups`` (keys ``(system, policy, fraction)``) is one of the paper's benchmarks
    (else the tables have no paper columns)."""
    return any(is_paper_system(s) for (s, _p, _f) in groups)
