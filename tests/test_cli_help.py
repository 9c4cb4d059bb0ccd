"""The ``--help`` of ``seqampc`` and of every subcommand, pinned (``tests/data/cli_help.json``).

The command line is one package of command-group modules (:mod:`seqampc.cli`); moving code between them must not
change a single byte of what a user reads. The pin was written before the package replaced the 621-line
``cli.py`` (with the help of ``generate --backend/--hessian/--tol`` naming the system's ``solver_hints`` instead
of its former ``preferred_*`` attributes, a change on purpose). argparse wraps to ``$COLUMNS``; the pin is taken
at 100 columns, and is compared only under the Python minor version that wrote it (argparse's layout changes
between versions).

    python tests/test_cli_help.py --write   # only when a help text is changed on purpose: say so in the commit
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PIN = Path(__file__).parent / "data" / "cli_help.json"
COLUMNS = "100"


def helps() -> dict[str, str]:
    """``{"seqampc <command> ...": format_help()}`` for the parser and every subparser, recursively."""
    from seqampc.cli import build_parser

    out = {}

    def walk(parser, path):
        out[" ".join(path)] = parser.format_help()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, path + [name])

    walk(build_parser(), ["seqampc"])
    return out


def _pinned() -> dict:
    pin = json.loads(PIN.read_text())
    if pin["python"] != f"{sys.version_info[0]}.{sys.version_info[1]}":
        pytest.skip(f"the help was pinned under Python {pin['python']} (argparse's layout differs between versions)")
    return pin


def test_the_help_of_every_command_is_unchanged(monkeypatch):
    monkeypatch.setenv("COLUMNS", COLUMNS)
    pin = _pinned()
    now = helps()
    assert sorted(now) == sorted(pin["help"]), "a command was added or removed: rewrite the pin on purpose"
    for command, text in pin["help"].items():
        assert now[command] == text, f"`{command} --help` changed"


def test_the_entry_points_print_the_pinned_help():
    """``python -m seqampc.cli`` (the package's ``__main__``) and ``seqampc.cli:main`` (the console script)."""
    pin = _pinned()["help"]
    env = {**os.environ, "COLUMNS": COLUMNS}
    for argv, key in ((["--help"], "seqampc"), (["train", "--help"], "seqampc train")):
        out = subprocess.run([sys.executable, "-m", "seqampc.cli", *argv], capture_output=True, text=True, env=env,
                             timeout=120)
        assert out.returncode == 0 and out.stdout == pin[key], out.stderr
    code = "import sys; from seqampc.cli import main; sys.exit(main(['study', '--help']))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0 and out.stdout == pin["seqampc study"], out.stderr


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_cli_help.py --write  (rewrites the pin: only for an intended change)")
    os.environ["COLUMNS"] = COLUMNS
    PIN.write_text(json.dumps({"python": f"{sys.version_info[0]}.{sys.version_info[1]}", "columns": int(COLUMNS),
                               "help": helps()}, indent=1) + "\n")
    print(f"wrote {PIN}")
