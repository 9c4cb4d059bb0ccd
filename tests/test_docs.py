"""The documentation site builds with warnings as errors, its examples run, and the README stays a front page.

Runnable examples are the ``pycon`` code blocks (``>>>`` prompts) of the pages under ``docs/``: each page's blocks
run in order in one namespace, as doctests (``python`` blocks are sketches of an interface and are not run).
"""

from __future__ import annotations

import doctest
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import solver_warnings_ignored

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md"))
PYCON = re.compile(r"^```pycon[^\n]*\n(.*?)^```", re.S | re.M)


def _need_mkdocs():
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None:
        if os.environ.get("CI"):
            pytest.fail("mkdocs is not installed in CI: the Makefile installs the [docs] extra")
        pytest.skip("mkdocs not installed (pip install -e '.[docs]')")


def test_docs_build_with_warnings_as_errors(tmp_path):
    _need_mkdocs()
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "-d", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    site = tmp_path / "site"
    for page in ("index.html", "cli/index.html", "api/index.html", "results/REPORT/index.html",
                 "changelog/index.html", "guide/design/index.html"):
        assert (site / page).exists(), page
    api = (site / "api" / "index.html").read_text()
    assert "DesignConfig" in api and "terminal_backoff" in api  # rendered from the docstrings
    cli = (site / "cli" / "index.html").read_text()
    assert "seqampc generate" in cli and "--out" in cli


def test_the_cli_reference_has_every_command():
    sys.path.insert(0, str(DOCS / "hooks"))
    try:
        import generated
    finally:
        sys.path.pop(0)
    from seqampc.cli import build_parser

    text = generated.cli_reference()
    import argparse

    subs = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name in subs.choices:
        assert f"### `seqampc {name}`" in text, name


@pytest.mark.parametrize("page", [p for p in PAGES if PYCON.search(p.read_text())],
                         ids=lambda p: str(p.relative_to(DOCS)))
def test_the_examples_of_a_page_run(page, design_cache, monkeypatch):
    monkeypatch.chdir(ROOT)
    text = "\n".join(PYCON.findall(page.read_text()))
    test = doctest.DocTestParser().get_doctest(text, {}, page.name, str(page), 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    with solver_warnings_ignored():
        runner.run(test)
    res = runner.summarize(verbose=False)
    assert res.attempted > 0 and res.failed == 0, f"{res.failed} of {res.attempted} examples of {page} failed"


def test_the_readme_is_a_front_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) < 200
    for must in ("make run", "make test", "docs/"):
        assert must in readme, must
    for link in re.findall(r"\]\((docs/[^)#]+)", readme):  # every link into the docs names a page that exists
        assert (ROOT / link).exists(), link
