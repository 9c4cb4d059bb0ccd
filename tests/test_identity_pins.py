"""The study presets' configuration identities are the committed ones (``tests/identity_pins.py``): a refactor
that changes what a running study's finished stages are keyed by fails here, naming the stage."""

import json

from identity_pins import PINS, compute


def test_stage_identities_are_pinned():
    want, got = json.loads(PINS.read_text()), compute()
    assert sorted(got) == sorted(want), "study presets added or removed: python tests/identity_pins.py --write"
    changed = [f"{p}/{s}/{k}" for p in want for s in want[p] for k in want[p][s]
               if got[p].get(s, {}).get(k) != want[p][s][k]]
    extra = [f"{p}/{s}/{k}" for p in got for s in got[p] for k in got[p][s] if k not in want.get(p, {}).get(s, {})]
    assert not changed and not extra, (
        f"identities changed: {changed[:8]} (+{len(changed) - 8 if len(changed) > 8 else 0}); new: {extra[:8]}. "
        "A running study would redo these stages; rewrite the pins only for an intended change")
