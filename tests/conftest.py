"""Shared fixtures: an isolated design cache and lazily computed robust designs (one per system per session)."""

from __future__ import annotations

import contextlib
import os
import warnings

import pytest

# The expert's NLP functions are compiled on first use per problem (tens of seconds, cached under the session's
# $SEQAMPC_CACHE); tests run on CasADi's SX VM (same results) except those that opt in with codegen=True.
os.environ.setdefault("SEQAMPC_EXPERT_CODEGEN", "0")

SYSTEM_NAMES = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")


@contextlib.contextmanager
def solver_warnings_ignored():
    """Silence CVXPY's "Solution may be inaccurate" UserWarning.

    The design checks the certificate of every LMI solution exactly, ``optimal_inaccurate`` ones included (and
    verifies the result on the nonlinear model), but CVXPY warns about those, and ``pyproject.toml`` turns
    warnings into errors.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
        yield


@pytest.fixture(scope="session")
def design_cache(tmp_path_factory):
    """Point ``$SEQAMPC_CACHE`` at a fresh session directory (restored afterwards); returns that directory."""
    root = tmp_path_factory.mktemp("seqampc_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SEQAMPC_CACHE", str(root))
        yield root


class _LazyDesigns(dict):
    """``name -> RobustDesign``; each design is computed (or loaded from the session cache) on first access."""

    def __missing__(self, name: str):
        from seqampc import design, systems

        with solver_warnings_ignored():
            d = design.get(systems.make(name))
        self[name] = d
        return d


@pytest.fixture(scope="session")
def designs(design_cache):
    """Lazy dict of the default designs of the benchmark systems, shared by the whole session."""
    return _LazyDesigns()


@pytest.fixture(scope="session")
def get_design(designs):
    """``get_design(name)`` -> the session's (cached) default :class:`RobustDesign` of system ``name``."""

    def _get(name: str):
        return designs[name]

    return _get


SLOW_FIXTURES = frozenset({"ci_study"})
"""Fixtures that take minutes (the CI study in tests/test_study.py is most of the suite's time): every test that
uses one is marked ``slow`` here, so ``pytest -m "not slow"`` (``make test-fast``) skips them and the fixture."""


@pytest.hookimpl(tryfirst=True)  # before -m deselects
def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def cli_error_line(capsys, *argv) -> str:
    """Run the CLI; assert exit status 2 and exactly one ``error: ...`` line on stderr; return that line."""
    from seqampc import cli

    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), (rc, err)
    return lines[0]
