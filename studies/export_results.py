"""Copy a finished study into the committed ``results/`` folder (everything except datasets and weights).

    python studies/export_results.py STUDY_DIR results/
    python studies/export_results.py --report-only results/
    python studies/export_results.py --progress STUDY_DIR results/second/

Copies: ``study.json`` (config + provenance), ``stages.json`` (wall time and machine of every stage), every
``eval/<system>/<run>/{metrics.json,curves.json,rollouts.npz,*.png}``, every run's ``run.json``/``curves.csv``,
the DAgger rounds of the improved runs (``runs/<system>/<run>/{aggregate.json,rounds.csv,round_<k>/metrics.json}``
and each round's run files), the dataset manifests (``data/<system>/<split>/manifest.json``: the Zarr group
attributes without the arrays), then rebuilds ``REPORT.md`` and ``figures/`` from the copied metrics (so the
report's paths point inside results/), adds the "Improved controller (ablation's best configuration)" section from
``results/ablation/`` when the ablation (``studies/ablation.py``) has run, and appends
``studies/discussion_<preset>.md`` when it exists.

``--progress STUDY_DIR DST`` is for a study still running (the second edition runs over several sessions): it
copies what is finished the same way, renders no report, and writes ``DST/PROGRESS.md`` (stages done of the
planned ones, ``seqampc.study.plan_stages``; measured hours per system; the stages still to run), so the
finished work is committed before a session stops.

``--report-only RESULTS`` copies nothing: it re-renders ``RESULTS/REPORT.md`` and ``RESULTS/figures/`` in place
from the metrics already there, through the same code (``render_report``) as the export, so a change to the report
code or the discussion regenerates the committed report with one command.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path


def render_report(dst: Path, evals: list[Path] | None = None) -> tuple[Path, int]:
    """Rebuild ``dst/REPORT.md`` (and ``dst/figures/``) from the EVAL folders ``evals`` (default: every
    ``dst/eval/<system>/<run>/`` with a ``metrics.json``) and append ``studies/discussion_<preset>.md`` (preset:
    ``dst/study.json``'s name) when it exists.

    Returns:
        The report's path and the number of evaluations it covers.
    """
    from seqampc.evaluation.report import build_report

    if evals is None:
        evals = sorted(m.parent for m in dst.glob("eval/*/*/metrics.json"))
    name = json.loads((dst / "study.json").read_text())["config"]["name"]
    rep = build_report(evals, dst / "REPORT.md", title=f"seqampc study `{name}`").path
    section = _ablation_section(dst)
    if section:  # the ablation's improved controller beside (not replacing) the paper-protocol tables
        rep.write_text(rep.read_text() + "\n" + section)
    disc = Path(__file__).resolve().parent / f"discussion_{name}.md"
    if disc.exists():  # the hand-written reading of these numbers (studies/discussion_<preset>.md)
        rep.write_text(rep.read_text() + "\n" + disc.read_text())
    return rep, len(evals)


def _ablation_section(dst: Path) -> str:
    """``studies/ablation.py``'s "Improved controller" section from ``dst/ablation/`` ('' without it)."""
    import importlib.util

    if not (dst / "ablation").is_dir():
        return ""
    spec = importlib.util.spec_from_file_location("seqampc_ablation_study", Path(__file__).resolve().parent /
                                                  "ablation.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look the module up
    try:
        spec.loader.exec_module(mod)
        return mod.report_section(dst)
    finally:
        sys.modules.pop(spec.name, None)


def report_only(dst: str) -> int:
    """``--report-only``: re-render the report of an exported results folder in place (nothing is copied)."""
    dst_p = Path(dst)
    if not (dst_p / "study.json").exists():
        print(f"error: {dst_p} is not an exported results folder (no study.json); export a study into it first",
              file=sys.stderr)
        return 2
    if not any(dst_p.glob("eval/*/*/metrics.json")):
        print(f"error: no eval/<system>/<run>/metrics.json under {dst_p}; nothing to report", file=sys.stderr)
        return 2
    rep, n = render_report(dst_p)
    print(f"re-rendered the report of {n} evaluations in place: {rep}")
    return 0


def progress(src: Path, dst: Path) -> str:
    """``PROGRESS.md`` of the study in ``src``: stages done of planned, measured hours, per system (Markdown)."""
    import time

    from seqampc.study import PRESETS, plan_stages

    name = json.loads((src / "study.json").read_text())["config"]["name"]
    plan = plan_stages(PRESETS[name])
    rows = {r["stage"]: r for r in json.loads((src / "stages.json").read_text())} if (
        src / "stages.json").exists() else {}
    # a design found in the cache is skipped without a row: done once a later stage of its system has run
    started = {n.split(":")[0] for n in rows if ":" in n}
    done = [n for n in plan if rows.get(n, {}).get("status") == "done"
            or (n.endswith(": design") and n.split(":")[0] in started)]
    hours = sum(r["wall_s"] + r.get("interrupted_s", 0.0) for r in rows.values()) / 3600
    lines = [f"# Progress of the study `{name}`", "",
             f"Snapshot {time.strftime('%Y-%m-%d %H:%M %Z')}: **{len(done)} of {len(plan)} stages done**, "
             f"{hours:.2f} h measured (stage wall times, interrupted attempts included). The run resumes where it "
             f"stopped (`PRESET={name} studies/paper.sh`); finished artefacts are copied here by "
             f"`python studies/export_results.py --progress {src} {dst}`.", "",
             "| system | stages done | planned | measured [h] |", "|---|---|---|---|"]
    for system in dict.fromkeys(n.split(":")[0] for n in plan if ":" in n):
        mine = [n for n in plan if n.startswith(f"{system}: ")]
        h = sum(rows[n]["wall_s"] + rows[n].get("interrupted_s", 0.0) for n in mine if n in rows) / 3600
        lines.append(f"| {system} | {sum(n in done for n in mine)} | {len(mine)} | {h:.2f} |")
    todo = [n for n in plan if n not in done]
    for n in todo:  # a dataset being generated: how far it is (its committed samples)
        m = re.match(r"^(\w+): generate (\S+) \((\d+)\)$", n)
        z = src / "data" / m.group(1) / m.group(2) / "zarr.json" if m else None
        if z is not None and z.exists():
            try:
                a = json.loads(z.read_text())["attributes"]
                lines += ["", f"In progress: `{n}`, {int(a['n_samples']):,} of {int(m.group(3)):,} samples committed "
                          f"({int(a['counts']['attempts']):,} attempts)."]
            except (ValueError, KeyError, TypeError):
                pass
    lines += ["", f"Next stages ({len(todo)} to run): " + ", ".join(f"`{n}`" for n in todo[:8])
              + (", ..." if len(todo) > 8 else "")]
    return "\n".join(lines) + "\n"


def main(src: str, dst: str, partial: bool = False) -> int:
    from seqampc import data

    src_p, dst_p = Path(src), Path(dst)
    if not (src_p / "study.json").exists():
        print(f"error: {src_p} is not a study folder (no study.json); run `seqampc study` first", file=sys.stderr)
        return 2
    if dst_p.resolve() == src_p.resolve():
        print(f"error: {src_p} is both source and destination; to re-render its report in place run "
              f"`python studies/export_results.py --report-only {dst}`", file=sys.stderr)
        return 2
    dst_p.mkdir(parents=True, exist_ok=True)
    for name in ("study.json", "stages.json"):
        if (src_p / name).exists():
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
    for a in sorted(src_p.glob("runs/*/*/aggregate.json")):  # DAgger rounds (seqampc aggregate): not their data
        files = [a, a.parent / "rounds.csv", *a.parent.glob("round_*/metrics.json"),
                 *(r / n for r in a.parent.glob("round_*/run") for n in ("run.json", "curves.csv", "policy.json"))]
        for f in (f for f in files if f.is_file()):
            out = dst_p / f.relative_to(src_p)
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, out)
    for z in sorted(src_p.glob("data/*/*/zarr.json")):
        try:
            ds = data.open_dataset(z.parent)
        except Exception as exc:  # noqa: BLE001 - a dataset still being written (a running study): next time
            if partial:
                continue
            raise exc
        out = dst_p / z.parent.relative_to(src_p)
        out.mkdir(parents=True, exist_ok=True)
        attrs = dict(ds.attrs)
        attrs.pop("design", None)  # the full design artefact is large; its hash stays in design_hash
        (out / "manifest.json").write_text(json.dumps(attrs, indent=1, default=str))
    if partial:
        (dst_p / "PROGRESS.md").write_text(progress(src_p, dst_p))
        print(f"copied {len(evals)} finished evaluations to {dst_p}; progress {dst_p / 'PROGRESS.md'}")
        return 0
    rep, _n = render_report(dst_p, evals)  # the evaluations just copied
    print(f"exported {len(evals)} evaluations to {dst_p}; report {rep}")
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 2 and args[0] == "--report-only":
        sys.exit(report_only(args[1]))
    if len(args) == 3 and args[0] == "--progress":
        sys.exit(main(args[1], args[2], partial=True))
    if len(args) != 2 or any(a.startswith("-") for a in args):
        print(__doc__)
        sys.exit(2)
    sys.exit(main(args[0], args[1]))
