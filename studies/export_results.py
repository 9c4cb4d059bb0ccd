"""Copy a finished study into the committed ``results/`` folder (everything except datasets and weights).

    python studies/export_results.py STUDY_DIR results/

Copies: ``study.json`` (config + provenance), ``stages.json`` (wall time and machine of every stage), every
``eval/<system>/<run>/{metrics.json,curves.json,rollouts.npz,*.png}``, every run's ``run.json``/``curves.csv``, the
dataset manifests (``data/<system>/<split>/manifest.json``: the Zarr group attributes without the arrays), then
rebuilds ``REPORT.md`` and ``figures/`` from the copied metrics (so the report's paths point inside results/) and
appends ``studies/discussion_<preset>.md`` when it exists.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path


def main(src: str, dst: str) -> int:
    from seqampc import data
    from seqampc.evaluation.report import build_report

    src_p, dst_p = Path(src), Path(dst)
    if not (src_p / "study.json").exists():
        print(f"error: {src_p} is not a study folder (no study.json); run `seqampc study` first", file=sys.stderr)
        return 2
    dst_p.mkdir(parents=True, exist_ok=True)
    for name in ("study.json", "stages.json"):
        shutil.copy2(src_p / name, dst_p / name)
    evals = []
    for m in sorted(src_p.glob("eval/*/*/metrics.json")):
        rel = m.parent.relative_to(src_p)
        out = dst_p / rel
        out.mkdir(parents=True, exist_ok=True)
        for f in m.parent.iterdir():
            if f.suffix in (".json", ".npz", ".png"):
                shutil.copy2(f, out / f.name)
        evals.append(out)
    for r in sorted(src_p.glob("runs/*/*/run.json")):
        out = dst_p / r.parent.relative_to(src_p)
        out.mkdir(parents=True, exist_ok=True)
        for name in ("run.json", "curves.csv", "policy.json"):
            if (r.parent / name).exists():
                shutil.copy2(r.parent / name, out / name)
    for z in sorted(src_p.glob("data/*/*/zarr.json")):
        ds = data.open_dataset(z.parent)
        out = dst_p / z.parent.relative_to(src_p)
        out.mkdir(parents=True, exist_ok=True)
        attrs = dict(ds.attrs)
        attrs.pop("design", None)  # the full design artefact is large; its hash stays in design_hash
        (out / "manifest.json").write_text(json.dumps(attrs, indent=1, default=str))
    study = json.loads((src_p / "study.json").read_text())
    name = study["config"]["name"]
    rep = build_report(evals, dst_p / "REPORT.md", title=f"seqampc study `{name}`")
    disc = Path(__file__).resolve().parent / f"discussion_{name}.md"
    if disc.exists():  # the hand-written reading of these numbers (studies/discussion_<preset>.md)
        rep.write_text(rep.read_text() + "\n" + disc.read_text())
    print(f"exported {len(evals)} evaluations to {dst_p}; report {rep}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__)
        sys.exit(2)
    sys.exit(main(sys.argv[1], sys.argv[2]))
