"""The design's LMIs hold with positive slack, checked exactly and independently, and the design does not hinge on
the solver's last digits (issue #21: on some machines Clarabel returned an ``optimal_inaccurate`` terminal LMI
whose decrease condition was violated by 0.12 at the set point, and the quadcopter could not be designed).

Every benchmark system, every preset with its own design and both examples design and verify with positive
margins; a design still verifies when the problem is perturbed at the solver-tolerance level (Jacobians perturbed
by 1e-6 relative, Clarabel's tolerances loosened to 1e-6), as on another machine; a terminal LMI whose certificate
fails on every rung of the ladder is one line that names the LMI, what each rung returned and the knob.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_error_line, solver_warnings_ignored

from seqampc import design, systems
from seqampc.design import DesignConfig, robust
from seqampc.errors import SeqampcError, VerificationError

pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate:UserWarning")

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _example(name: str):
    systems.load_modules([str(EXAMPLES / f"{name}.py")])
    return systems.make(name)


def _jac(s, x, u):
    n = x.shape[0]
    p = np.repeat(s.default_params()[None], n, axis=0)
    A = np.asarray(s.casadi.A.map(n)(x.T, u.T, p.T)).reshape(s.nx, n, s.nx).transpose(1, 0, 2)
    B = np.asarray(s.casadi.B.map(n)(x.T, u.T, p.T)).reshape(s.nx, n, s.nu).transpose(1, 0, 2)
    return A, B


def _decrease_slack(s, d, A, B) -> float:
    """Independent: the largest ``t`` with ``P - A_cl' P A_cl - Q - K' R K >= t * (Q + K' R K)`` over ``A, B``
    (a generalised eigenvalue problem, solved by scipy rather than the design's own code)."""
    import scipy.linalg

    W = s.Q + d.K_f.T @ s.R @ d.K_f
    worst = np.inf
    for Ai, Bi in zip(A, B):
        Acl = Ai + Bi @ d.K_f
        D = d.P - Acl.T @ d.P @ Acl
        worst = min(worst, float(scipy.linalg.eigh(0.5 * (D + D.T), 0.5 * (W + W.T), eigvals_only=True).min()) - 1)
    return worst


# every benchmark system, every preset that changes its design, and both examples
CASES = sorted({(name, pre) for name in ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
                for pre in (None, *systems.PRESETS) if pre is None or name in systems.PRESETS[pre]},
               key=lambda c: (c[0], c[1] or ""))


def _distinct(cases):
    seen, out = set(), []
    for name, pre in cases:
        h = systems.make(name, preset=pre).config_hash()
        if (name, h) not in seen:
            seen.add((name, h))
            out.append((name, pre))
    return out


@pytest.mark.parametrize("name,preset", _distinct(CASES) + [("double_integrator", "example"),
                                                            ("point_mass_stop", "example")])
def test_every_benchmark_preset_and_example_designs_with_positive_margins(name, preset, design_cache):
    s = _example(name) if preset == "example" else systems.make(name, preset=preset)
    with solver_warnings_ignored():
        d = design.get(s)
    v, thr, cfg = d.verification, d.margin_thresholds(), DesignConfig()
    for k, t in thr.items():
        assert v[k] >= t, (name, preset, k, v[k])
    if s.terminal == "ellipsoid":
        assert v["terminal_decrease_margin"] >= cfg.min_margin > 0
        assert v["terminal_constraint_margin"] >= cfg.min_margin
        assert v["terminal_lmi_certificate"] >= cfg.min_certificate
        assert v["terminal_lmi_status"] in ("optimal", "optimal_inaccurate") and v["terminal_lmi_iterations"] > 0
        # the certificate, recomputed independently at the design's terminal grid and at the set point
        xt, ut = robust._terminal_grid(s, extent=v["terminal_lmi_grid_extent"])
        assert _decrease_slack(s, d, *_jac(s, xt, ut)) >= cfg.min_certificate
    else:
        assert v["stop_set_constraint_margin"] >= cfg.min_margin


def test_the_terminal_certificate_has_the_back_off_as_slack(designs):
    """With the stage cost backed off by epsilon the decrease holds with about epsilon times the stage cost to
    spare at the set point (independent generalised eigenvalues), far above any solver tolerance."""
    s, d = systems.make("quadcopter"), designs["quadcopter"]
    xr, ur = s.reference(None)
    slack = _decrease_slack(s, d, *_jac(s, xr[None], ur[None]))
    assert d.verification["terminal_lmi_backoff"] == DesignConfig().terminal_backoff == 0.2
    assert 0.1 <= slack, slack
    assert d.verification["terminal_lmi_certificate"] == pytest.approx(slack, abs=0.05)


def test_a_design_survives_solver_tolerance_level_perturbations(designs, tmp_path, monkeypatch):
    """Another machine, simulated: Jacobians perturbed by 1e-6 relative, and Clarabel's tolerances loosened to
    1e-6. The quadcopter still designs and verifies with positive margins, and its numbers stay close."""
    s, d0 = systems.make("quadcopter"), designs["quadcopter"]
    jac = robust._jacobians
    rng = np.random.default_rng(7)

    def perturbed(system, x, u, p):
        A, B = jac(system, x, u, p)
        return A * (1 + 1e-6 * rng.standard_normal(A.shape)), B * (1 + 1e-6 * rng.standard_normal(B.shape))

    for label, cfg, patch in (("jacobians 1e-6", DesignConfig(), True), ("lmi_tol 1e-6", DesignConfig(lmi_tol=1e-6),
                                                                         False)):
        with monkeypatch.context() as mp:
            if patch:
                mp.setattr(robust, "_jacobians", perturbed)
            with solver_warnings_ignored():
                d = robust.compute_design(s, cfg)
        for k, t in d.margin_thresholds().items():
            assert d.verification[k] >= t, (label, k, d.verification[k])
        assert d.verification["terminal_decrease_margin"] >= 1e-6, label
        assert d.verification["terminal_lmi_certificate"] >= 0.1, label
        assert d.rho == pytest.approx(d0.rho, rel=1e-3), label
        assert d.alpha == pytest.approx(d0.alpha, rel=0.05), label
        np.testing.assert_allclose(d.P, d0.P, rtol=0.02, atol=1e-3 * np.abs(d0.P).max())


def test_a_failing_terminal_certificate_climbs_the_ladder_then_is_one_line(tmp_path, monkeypatch, capsys):
    """A terminal LMI whose returned numbers violate the decrease (what an inaccurate solve gave on one machine)
    is retried on every rung of DesignConfig.terminal_ladder, then refused in one line naming the LMI, each rung's
    status and certificate, and the knobs; nothing is cached, and the CLI prints the same line with exit 2."""
    s = _example("double_integrator")
    rungs = []
    real = robust._terminal_lmi

    def spy(system, cfg, A, B, backoff, scaling):
        rungs.append((backoff, scaling, A.shape[0]))
        return real(system, cfg, A, B, backoff, scaling)

    monkeypatch.setattr(robust, "_terminal_lmi", spy)
    monkeypatch.setattr(robust, "_terminal_certificate", lambda *a: -0.12)
    with solver_warnings_ignored(), pytest.raises(VerificationError) as ei:
        design.get(s, directory=tmp_path)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith("double_integrator: terminal (decrease) LMI")
    assert msg.count("certificate -0.12 < 0.001") == len(DesignConfig().terminal_ladder) == len(rungs)
    assert "optimal" in msg and "terminal_backoff" in msg and "Q/R" in msg
    assert [r[:2] for r in rungs] == [(m * 0.2, sc) for m, sc, _ in DesignConfig().terminal_ladder]
    assert not list(tmp_path.glob("*.json"))
    line = cli_error_line(capsys, "--module", EXAMPLES / "double_integrator.py", "design", "--system",
                          "double_integrator", "--recompute")
    assert "terminal (decrease) LMI" in line and "terminal_backoff" in line


def test_a_later_rung_is_used_and_recorded(tmp_path, monkeypatch):
    """When the first rung's certificate fails, the next rung that verifies is the design, and the artefact
    records which rung it was."""
    s = _example("double_integrator")
    real = robust._terminal_certificate
    calls = []

    def first_fails(*a):
        calls.append(1)
        return -1.0 if len(calls) == 1 else real(*a)

    monkeypatch.setattr(robust, "_terminal_certificate", first_fails)
    with solver_warnings_ignored():
        d = design.get(s, directory=tmp_path)
    v = d.verification
    assert v["terminal_lmi_attempts"] == 2 and v["terminal_lmi_backoff"] == pytest.approx(0.5)
    assert v["terminal_lmi_certificate"] >= DesignConfig().min_certificate


@pytest.mark.parametrize("bad", [{"terminal_backoff": 0.0}, {"lmi_slack": -1.0}, {"min_margin": 0.0},
                                 {"terminal_ladder": ((1.0, "diag", 1.0),)}, {"terminal_ladder": ((1.0, "lqr", 0.0),)},
                                 {"terminal_ladder": ()}, {"tube_scaling": "lqr"}, {"alpha_backoff": 1.0}])
def test_design_config_refuses_unsafe_values_in_one_line(bad):
    with pytest.raises(SeqampcError) as ei:
        DesignConfig(**bad)
    assert "\n" not in str(ei.value) and str(ei.value).startswith("design: ")


# ----------------------------------------------------------------------------------------------------------
# the design file's checksum (issue #25, item 1)
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("edit", ["rho", "K_delta", "alpha"])
def test_an_edited_design_file_is_refused_by_load_and_recomputed_by_get(edit, tmp_path):
    s = _example("double_integrator")
    with solver_warnings_ignored():
        d = design.get(s, directory=tmp_path)
    path = design.artefact_path(s, directory=tmp_path)
    payload = json.loads(path.read_text())
    if edit == "K_delta":
        payload["design"]["K_delta"][0][0] *= 100
    else:
        payload["design"][edit] *= 100
    path.write_text(json.dumps(payload))  # valid JSON, valid shapes: only the checksum can tell
    with pytest.raises(SeqampcError) as ei:
        design.load(path, s)
    assert "\n" not in str(ei.value) and "checksum" in str(ei.value) and "seqampc design" in str(ei.value)
    said = []
    with solver_warnings_ignored():
        d2 = design.get(s, directory=tmp_path, log=said.append)
    assert any("recomputing the design" in m and "checksum" in m for m in said)
    assert d2.identity()["content_hash"] == d.identity()["content_hash"]
    assert design.load(path, s).rho == d.rho  # the file was rewritten with the verified design


def test_a_design_file_of_the_old_format_is_stale(tmp_path):
    s = _example("double_integrator")
    with solver_warnings_ignored():
        design.get(s, directory=tmp_path)
    path = design.artefact_path(s, directory=tmp_path)
    payload = json.loads(path.read_text())
    payload["format_version"] = 1
    del payload["content_hash"]
    path.write_text(json.dumps(payload))
    with pytest.raises(SeqampcError, match="format version 1") as ei:
        design.load(path, s)
    assert "\n" not in str(ei.value)
    with solver_warnings_ignored():
        design.get(s, directory=tmp_path)
    assert json.loads(path.read_text())["format_version"] == design.FORMAT_VERSION


def test_an_unwritable_design_cache_is_one_line(tmp_path):
    s = _example("double_integrator")
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")  # the cache folder's path is a file: mkdir fails even as root
    with solver_warnings_ignored(), pytest.raises(SeqampcError) as ei:
        design.get(s, directory=blocker / "designs")
    assert "\n" not in str(ei.value) and "SEQAMPC_CACHE" in str(ei.value)
