"""MkDocs hook: pages generated at build time, so they cannot go stale.

* ``cli.md`` gets, after its hand-written part, the help of ``seqampc`` and of every subcommand, taken from the
  parser (``seqampc.cli.build_parser``) at build time.
* ``results/REPORT.md`` and ``results/ABLATION.md`` are the committed reports under ``results/``, served as pages
  (links to figures outside the site are left as text).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
REPORTS = {"results/REPORT.md": ROOT / "results" / "REPORT.md", "results/ABLATION.md": ROOT / "results" / "ABLATION.md"}


def cli_reference() -> str:
    """Markdown of ``seqampc --help`` and ``seqampc <command> --help`` for every subcommand, in parser order."""
    import os

    os.environ.setdefault("COLUMNS", "100")  # argparse's wrapping width: the same page on every terminal
    from seqampc.cli import build_parser

    parser = build_parser()
    parser.prog = "seqampc"
    out = ["## Generated reference", "", "The help of every command, as `seqampc COMMAND --help` prints it.", ""]
    out += ["### `seqampc`", "", "```text", parser.format_help().rstrip(), "```", ""]
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subs.choices.items():
        out += [f"### `seqampc {name}`", "", "```text", sub.format_help().rstrip(), "```", ""]
    return "\n".join(out)


def _report_page(text: str) -> str:
    # images and links into the repository (figures/, ../benchmarks/...) are not part of the site: keep their text
    text = re.sub(r"!\[([^\]]*)\]\([^)]*\)", r"*(figure: \1; see the repository's results/ folder)*", text)
    return re.sub(r"(?<!!)\[([^\]]+)\]\((?!https?:|#)[^)]*\)", r"\1", text)


def on_files(files, config):
    for uri, path in REPORTS.items():
        if path.exists():
            files.append(File.generated(config, uri, content=_report_page(path.read_text())))
    return files


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "cli.md":
        return markdown.rstrip() + "\n\n" + cli_reference() + "\n"
    return markdown
