"""Where the expert's and the policies' terminal states sit relative to the terminal set (the "Term." check).

For each test state ``x0`` of a study's test split, the ratio ``r = V_f(x_N) / level`` of the terminal value to
the tightened terminal level (``RobustDesign.terminal_level``) is computed for the expert's stored solution and
for every trained policy's proposal (inputs clipped to the tightened box, as the safety wrapper and the
open-loop evaluation do). ``r <= 1`` passes the terminal check. ``|x_N - x_N*|_P / sqrt(level)`` is the
proposal's terminal error relative to the expert's, in units of the terminal set's radius.

    python benchmarks/terminal_margin.py --study results-folder-of-a-study --system quadcopter

It needs the study folder with its ``data/`` and ``runs/`` (not the exported ``results/``: that holds no
checkpoints or datasets). Prints a table and writes ``benchmarks/results/terminal_margin_<system>.md`` / ``.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

QUANTILES = (0.1, 0.5, 0.9)


def _ratio_stats(r: np.ndarray) -> dict:
    r = np.where(np.isfinite(r), r, np.inf)
    return {
        "n": int(r.size),
        "quantiles": {str(q): float(np.quantile(r, q)) for q in QUANTILES},
        "inside_pct": float(100 * np.mean(r <= 1 + 1e-6)),
        "on_boundary_pct": float(100 * np.mean(np.abs(r - 1) <= 1e-3)),
        "within_1pct_outside_pct": float(100 * np.mean((r > 1 + 1e-6) & (r <= 1.01))),
        "beyond_10pct_pct": float(100 * np.mean(r > 1.1)),
    }


def measure(study: Path, system_name: str, points: int) -> dict:
    from seqampc import policies
    from seqampc.data import open_dataset
    from seqampc.expert.feasibility import check_decisions

    test = study / "data" / system_name / "test"
    if not (test / "zarr.json").exists():
        raise SystemExit(f"error: no test dataset at {test}; pass the folder given to `seqampc study --out`")
    ds = open_dataset(test)
    system, design = ds.system, ds.design
    if system.terminal != "ellipsoid":
        raise SystemExit(f"error: {system_name} has a {system.terminal} terminal set; this benchmark measures "
                         "ellipsoidal terminal sets (the quadcopter)")
    n = min(points, len(ds))
    x0 = np.asarray(ds.x0[:n])
    p = np.asarray(ds.p[:n]) if system.n_p else None
    level = design.terminal_level
    exp = check_decisions(system, design, x0, np.asarray(ds.V[:n]), p)
    xN_exp = exp.X[:, -1]
    rows = {"expert": {**_ratio_stats((exp.terminal_violation + level) / level), "terminal_error": None}}
    runs = sorted(d for d in (study / "runs" / system_name).glob("*") if (d / "run.json").exists())
    if not runs:
        raise SystemExit(f"error: no trained runs under {study / 'runs' / system_name}")
    for run in runs:
        pol = policies.load(run, system)
        chk = check_decisions(system, design, x0, pol.decisions(x0, p), p, project=True)
        d = chk.X[:, -1] - xN_exp
        err = np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", d, design.P, d), 0.0)) / np.sqrt(level)
        err = np.where(np.isfinite(err), err, np.inf)
        rows[run.name] = {**_ratio_stats((chk.terminal_violation + level) / level),
                          "terminal_error": {str(q): float(np.quantile(err, q)) for q in QUANTILES}}
    return {"system": system_name, "n_points": n, "terminal_level": level, "alpha": design.alpha, "rows": rows}


def table(res: dict) -> str:
    q = [str(v) for v in QUANTILES]
    head = ("| source | r p10 / p50 / p90 | inside (r ≤ 1) [%] | on boundary (\\|r−1\\| ≤ 1e-3) [%] | "
            "outside by ≤ 1% [%] | outside by > 10% [%] | terminal error p10 / p50 / p90 |\n"
            "|---|---|---|---|---|---|---|\n")
    lines = []
    for name, s in res["rows"].items():
        te = s["terminal_error"]
        rq = " / ".join(f"{s['quantiles'][k]:.3f}" for k in q)
        tq = "—" if te is None else " / ".join(f"{te[k]:.3f}" for k in q)
        lines.append(f"| {name} | {rq} | {s['inside_pct']:.1f} | {s['on_boundary_pct']:.1f} | "
                     f"{s['within_1pct_outside_pct']:.1f} | {s['beyond_10pct_pct']:.1f} | {tq} |")
    return (f"{res['system']}, {res['n_points']} test states, tightened terminal level {res['terminal_level']:.4f} "
            f"(alpha {res['alpha']:.4f}); r = V_f(x_N) / level.\n\n" + head + "\n".join(lines))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", required=True, type=Path, help="the folder given to `seqampc study --out`")
    ap.add_argument("--system", default="quadcopter")
    ap.add_argument("--points", type=int, default=1000, help="test states to use (default 1000)")
    args = ap.parse_args()
    if args.points < 1:
        ap.error("--points must be a positive integer")
    single_thread()
    from seqampc.errors import SeqampcError

    try:
        res = measure(args.study, args.system, args.points)
    except SeqampcError as exc:  # e.g. a run trained for another system config, an unreadable dataset
        raise SystemExit(f"error: {exc}") from None
    t = table(res)
    print(t)
    write_results(f"terminal_margin_{args.system}", t, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
