"""The configuration-level identities of every stage of every study preset, pinned (``tests/data/identity_pins.json``).

A running study (the second edition runs over several sessions) must never see an artefact it already produced
change identity: a changed system config, expert, training or evaluation identity makes the study regenerate or
retrain that stage. These identities need no computed artefact (no design, no dataset), so they are the same on
every machine; ``tests/test_identity_pins.py`` compares them with the committed file.

    python tests/identity_pins.py --write   # only when a change of identity is intended (never mid-run): say so
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PINS = Path(__file__).parent / "data" / "identity_pins.json"


def compute() -> dict:
    """``{preset: {system: {what: stable_hash}}}`` over the study presets' systems, experts, designs, training
    runs and evaluations (paper and anchor protocol, improved gates), for the seeds the preset runs."""
    from seqampc.design import identity as design_identity
    from seqampc.evaluation.evaluate import evaluation_identity
    from seqampc.study.presets import PRESETS
    from seqampc.study.runner import _system
    from seqampc.utils.identity import stable_hash

    out: dict = {}
    for name, cfg in sorted(PRESETS.items()):
        per: dict = {}
        for st in cfg.systems:
            system = _system(st)
            h = {"system_config": stable_hash(system.config_dict()), "system_hash": system.config_hash(),
                 "design": stable_hash(design_identity(system)), "expert": stable_hash(st.expert_config().identity())}
            for seed in (st.seeds or cfg.seeds):
                for pol, frac, imp in ([(p, 1.0, False) for p in ("mlp", "rnn")]
                                       + [("rnn", f, False) for f in st.fractions if f != 1.0]
                                       + ([("rnn", 1.0, True)] if st.improved else [])):
                    tc = st.train_config(pol, frac, seed, device="auto", progress=False, improved=imp)
                    h[f"train {pol} f{frac:g} s{seed}{' improved' if imp else ''}"] = stable_hash(tc.identity())
                for protocol, imp in (("paper", False), ("paper", True), ("anchor", False)):
                    ec = st.eval_config(seed, progress=False, protocol=protocol, improved=imp)
                    key = f"evaluate s{seed} {protocol}{' improved' if imp else ''}"
                    h[key] = stable_hash(evaluation_identity(ec, Path("/nonexistent"))["eval_config"])
                for k in st.repair:  # the repair evaluations (issue #28), plain and improved Seq-AMPC
                    for imp in (False, True):
                        ec = st.eval_config(seed, progress=False, improved=imp, repair=k)
                        key = f"evaluate s{seed} paper{' improved' if imp else ''} repair{k}"
                        h[key] = stable_hash(evaluation_identity(ec, Path("/nonexistent"))["eval_config"])
            per[st.system] = h
        out[name] = per
    return out


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/identity_pins.py --write  (rewrites the pins: only for an intended change)")
    PINS.write_text(json.dumps(compute(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {PINS}")
