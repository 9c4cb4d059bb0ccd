"""The two evaluation protocols side by side on one small trained policy (README "Evaluation protocols").

Kinematic vehicle: 400 train / 100 val samples, an MLP trained 150 epochs (seed 0), 200 test points of our
scenarios and 200 of the anchor preset's (0 / 1 / 2 obstacles in 20 / 40 / 40 %); evaluated with
``--protocol paper`` on both test sets, ``--protocol anchor`` (its first candidate, the policy's own proposal)
and ``--protocol anchor --first-candidate shifted``. Nominal plant, no expert rollouts. What it shows is how
much the protocol alone moves the numbers of one policy; the policy is small, not the study's.

    python benchmarks/protocols.py [--out DIR]      # 40 s on the 2-core machine; writes results/protocols.{md,json}
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import single_thread, write_results

ROWS = (("paper", "test", ()), ("paper", "test_anchor", ()), ("anchor", "test_anchor", ()),
        ("anchor", "test_anchor", ("--first-candidate", "shifted")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="working folder (default: a temporary one)")
    args = ap.parse_args()
    single_thread()
    from seqampc import cli

    root = Path(args.out or tempfile.mkdtemp(prefix="protocols_"))
    gen = [("train", 400, "train", ()), ("val", 100, "val", ()), ("test", 200, "test", ()),
           ("test_anchor", 200, "test", ("--preset", "anchor"))]
    for name, n, split, extra in gen:
        assert cli.main(["generate", "--system", "kinematic_vehicle", "--samples", str(n), "--out", str(root / name),
                         "--split", split, "--workers", "1", "--quiet", *extra]) == 0
    run = root / "run"
    assert cli.main(["train", "--data", str(root / "train"), "--val", str(root / "val"), "--policy", "mlp", "--out",
                     str(run), "--epochs", "150", "--device", "cpu", "--seed", "0", "--quiet"]) == 0
    lines = ["| protocol | test scenarios | first candidate | open-loop feasible % | successor % | naive safe % | "
             "wrapped safe % | interv. rollouts % | interv. steps % | reasons state / term. / cost % | "
             "target % | headline |", "|" + "---|" * 12]
    rows = []
    for i, (proto, test, extra) in enumerate(ROWS):
        ev = root / f"eval_{i}"
        assert cli.main(["evaluate", "--run", str(run), "--data", str(root / test), "--out", str(ev), "--rollouts",
                         "200", "--open-loop-points", "200", "--expert-rollouts", "0", "--no-figures", "--quiet",
                         "--protocol", proto, *extra]) == 0
        m = json.loads((ev / "metrics.json").read_text())
        ol, cl, pr = m["open_loop"], m["closed_loop"], m["protocol"]
        r = cl["reasons_pct"]
        rows.append({"protocol": pr, "test": test, "open_loop": ol, "closed_loop": cl})
        scen = "ours (0.8 each)" if test == "test" else "anchor (20/40/40 %)"
        lines.append(f"| {proto} | {scen} | {pr['first_candidate']} | {ol['feasible_pct']:.1f} | "
                     f"{ol['successor_feasible_pct']:.1f} | {cl['naive_safe_pct']:.1f} | {cl['wrapped_safe_pct']:.1f} | "
                     f"{cl['intervention_rollouts_pct']:.1f} | {cl['intervention_steps_pct']:.1f} | "
                     f"{r['state']:.1f} / {r['terminal']:.1f} / {r['cost']:.1f} | {cl['target_reached_pct']:.1f} | "
                     f"{cl['headline_intervention']} |")
    note = ("\nn = 200 test points and 200 rollouts of 8 s (160 steps) each; intervals in the JSON file. The anchor "
            "check of the vehicles tests only the input bounds and the terminal set, so its wrapped rollouts can "
            "violate the state and obstacle constraints (wrapped safe < 100 %), which are still what safety is "
            "measured against.\n")
    md, js = write_results("protocols", "\n".join(lines) + "\n" + note, {"rows": rows})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
