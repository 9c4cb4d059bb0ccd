"""Trajectory figures laid out from the system's own labels, units and constraints: the panels a 2-state,
1-input user system gets, the constraint bounds drawn, the violated constraint named at the red cross, legends
off the axes. Fabricated rollouts, no solver."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from seqampc import systems
from seqampc.evaluation.figures import build_trajectory_figure, single_variable_bounds, trajectory_caption

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "double_integrator.py"


@pytest.fixture(scope="module")
def di():
    """The README's user-system example (registers ``double_integrator``), loaded as ``--module`` does."""
    systems.load_modules([str(EXAMPLE)])
    return systems.make("double_integrator")


def di_rollouts(s, T=30):
    """Naive: full throttle a = a_max from v = 0.5 -> exceeds v_max = 1 at t ~ 0.5 s. Wrapped: gentle braking."""
    x0 = np.array([0.0, 0.5])
    nU = np.full((T, 1), s.a_max)
    wU = np.full((T, 1), -0.2)
    nX, wX = s.rollout(x0, nU), s.rollout(x0, wU)
    g = s.constraints(nX[:-1], nU)
    viol = int(np.argmax(g.max(axis=1) > 1e-9))
    acc = np.ones(T, dtype=bool)
    acc[3:8] = False
    return {"t": np.arange(T + 1) * s.Ts, "p": np.zeros((1, 0)), "naive_X": nX[None], "naive_U": nU[None],
            "wrapped_X": wX[None], "wrapped_U": wU[None], "naive_violation_step": np.array([viol]),
            "wrapped_accepted": acc[None]}, viol


def _drawn(fig):
    fig.canvas.draw()
    return fig


def _crosses(ax):
    return [ln for ln in ax.lines if ln.get_marker() == "x"]


def _hlines(ax):
    """y of the horizontal lines spanning the axes (axhline: x data [0, 1] in axes coordinates)."""
    return sorted(float(ln.get_ydata()[0]) for ln in ax.lines
                  if list(ln.get_xdata()) == [0, 1] and len(set(ln.get_ydata())) == 1)


def test_two_state_one_input_system_gets_exactly_its_panels(di):
    r, k = di_rollouts(di)
    assert k > 0 and r["naive_X"][0, k, 1] > di.v_max  # the fabricated naive really violates v <= v_max at k
    fig = _drawn(build_trajectory_figure(di, r, title="double integrator"))
    labels = [ax.get_ylabel() for ax in fig.axes]
    # p, v (one panel per unit), max g, the one input: no empty panel, no duplicate, no vehicle labels
    assert labels == ["$p$ [m]", "$v$ [m/s]", r"$\max_i g_i(x_k, u_k)$", "$a$ [m/s$^2$]"]
    assert all(ax.lines for ax in fig.axes)
    by = dict(zip(labels, fig.axes))
    # bounds: |p| <= 1, |v| <= 1 and the input bound |a| <= 1 drawn on their panels, the zero line on max g
    assert _hlines(by["$p$ [m]"]) == pytest.approx([-1.0, 1.0])
    assert _hlines(by["$v$ [m/s]"]) == pytest.approx([-1.0, 1.0])
    assert _hlines(by["$a$ [m/s$^2$]"]) == pytest.approx([-di.a_max, di.a_max])
    assert _hlines(by[r"$\max_i g_i(x_k, u_k)$"]) == pytest.approx([0.0])
    # the violated constraint is named at the red cross, on the panel of the quantity it bounds (the speed)
    (cross,) = _crosses(by["$v$ [m/s]"])
    assert cross.get_xdata()[0] == pytest.approx(r["t"][k])
    assert cross.get_ydata()[0] == pytest.approx(r["naive_X"][0, k, 1])
    assert [t.get_text() for t in by["$v$ [m/s]"].texts] == ["v<=max"]
    assert [t.get_text() for t in by[r"$\max_i g_i(x_k, u_k)$"].texts] == ["v<=max"]
    assert not _crosses(by["$p$ [m]"]) and not _crosses(by["$a$ [m/s$^2$]"])
    # the legend is the figure's, below every panel: it cannot cover a marker
    (leg,) = fig.legends
    texts = [t.get_text() for t in leg.get_texts()]
    assert "naive: first violation (v<=max)" in texts and "safe candidate applied" in texts
    assert all(ax.get_legend() is None for ax in fig.axes)
    lb = leg.get_window_extent()
    assert all(lb.y1 <= ax.get_window_extent().y0 for ax in fig.axes)
    assert "states over time" in trajectory_caption(di)


def test_no_violation_no_cross(di):
    r, _k = di_rollouts(di)
    r["naive_violation_step"] = np.array([-1])
    fig = _drawn(build_trajectory_figure(di, r))
    assert not any(_crosses(ax) for ax in fig.axes) and not any(ax.texts for ax in fig.axes)
    assert not any("first violation" in t.get_text() for t in fig.legends[0].get_texts())


def test_single_variable_bounds_read_from_the_constraints(di):
    b = single_variable_bounds(di, [0.1, -0.2], [0.3])
    # g = (p - p_max, -p - p_max, v - v_max, -v - v_max, a - a_max, -a - a_max): z = [p, v, a]
    assert b == {0: (0, pytest.approx(1.0), "upper"), 1: (0, pytest.approx(-1.0), "lower"),
                 2: (1, pytest.approx(1.0), "upper"), 3: (1, pytest.approx(-1.0), "lower"),
                 4: (2, pytest.approx(1.0), "upper"), 5: (2, pytest.approx(-1.0), "lower")}
    kin = systems.make("kinematic_vehicle")
    p = kin.default_params()
    bk = single_variable_bounds(kin, [1.0, 1.0, 0.3, 1.0], [0.1, 0.2], p)
    labels = kin.constraint_labels
    named = {labels[i]: v for i, v in bk.items()}
    assert named["v>=min"] == (3, pytest.approx(kin.v_min), "lower")
    assert named["a<=max"] == (kin.nx + 1, pytest.approx(kin.a_max), "upper")
    assert not any(lab.startswith("obstacle") for lab in named)  # a circle bounds p_x and p_y together


def test_vehicle_names_the_violated_constraint_and_plots_what_it_bounds(tmp_path):
    kin = systems.make("kinematic_vehicle")
    p = kin.default_params()
    T = 30
    x0 = np.array([2.5, 2.0, 0.0, 0.3])  # between the obstacles, far from the arena walls
    nU = np.tile([0.0, kin.a_min], (T, 1))  # brakes hard into reverse: v < v_min after a few steps
    wU = np.tile([0.0, -0.3], (T, 1))
    nX, wX = kin.rollout(x0, nU, p), kin.rollout(x0, wU, p)
    wX[:, 3] = np.maximum(wX[:, 3], 0.0)
    k = int(np.argmax(nX[:-1, 3] < kin.v_min))
    assert k > 0
    r = {"t": np.arange(T + 1) * kin.Ts, "p": p[None], "naive_X": nX[None], "naive_U": nU[None],
         "wrapped_X": wX[None], "wrapped_U": wU[None], "naive_violation_step": np.array([k])}
    fig = _drawn(build_trajectory_figure(kin, r))
    labels = [ax.get_ylabel() for ax in fig.axes]
    # arena (p_y over p_x), clearance, the bounded speed, one panel per input, from the system's labels
    assert labels == ["$p_{y}$ [m]", "clearance [m]", "$v$ [m/s]", r"$\delta$ [rad/s]", "$a$ [m/s$^2$]"]
    by = dict(zip(labels, fig.axes))
    assert [t.get_text() for t in by["$v$ [m/s]"].texts] == ["v>=min"]
    assert _hlines(by["$v$ [m/s]"]) == pytest.approx([kin.v_min, kin.v_max])
    assert _hlines(by[r"$\delta$ [rad/s]"]) == pytest.approx([-kin.delta_max, kin.delta_max])
    assert _hlines(by["$a$ [m/s$^2$]"]) == pytest.approx([kin.a_min, kin.a_max])
    assert not by["clearance [m]"].texts  # a speed violation is not marked on the clearance
    assert len(_crosses(fig.axes[0])) == 1 and not fig.axes[0].texts  # arena: where, named on the speed panel
    assert "naive: first violation (v>=min)" in [t.get_text() for t in fig.legends[0].get_texts()]


def test_vehicle_obstacle_violation_is_marked_on_the_clearance():
    kin = systems.make("kinematic_vehicle")
    p = kin.default_params()
    T = 40
    x0 = np.array([0.0, 0.2, 0.5, 1.0])
    nU = np.tile([0.0, 0.5], (T, 1))  # straight into obstacle 2
    nX = kin.rollout(x0, nU, p)
    nd = kin.obstacle_distance(nX, p)
    k = int(np.argmax(nd < 0))
    assert k > 0 and nX[k, 3] <= kin.v_max
    r = {"t": np.arange(T + 1) * kin.Ts, "p": p[None], "naive_X": nX[None], "naive_U": nU[None],
         "wrapped_X": nX[None] * 0 + x0, "wrapped_U": nU[None] * 0, "naive_violation_step": np.array([k])}
    fig = _drawn(build_trajectory_figure(kin, r))
    clear = next(ax for ax in fig.axes if ax.get_ylabel() == "clearance [m]")
    (cross,) = _crosses(clear)
    assert cross.get_ydata()[0] == pytest.approx(nd[k]) and cross.get_ydata()[0] < 0
    assert [t.get_text() for t in clear.texts] == ["obstacle2"]
    assert [t.get_text() for t in fig.axes[0].texts] == ["obstacle2"]  # and in the arena, where it hit


def test_quadcopter_panels_by_unit():
    quad = systems.make("quadcopter")
    T = 20
    X = np.zeros((T + 1, quad.nx))
    X[:, 6] = np.linspace(0.0, 0.5, T + 1)  # phi1 ramps past phi_max
    U = np.tile([0.0, 0.0, quad.u_hover], (T, 1))
    k = int(np.argmax(X[:, 6] > quad.phi_max))
    r = {"t": np.arange(T + 1) * quad.Ts, "p": np.zeros((1, 0)), "naive_X": X[None], "naive_U": U[None],
         "wrapped_X": X[None] * 0.5, "wrapped_U": U[None], "naive_violation_step": np.array([k])}
    fig = _drawn(build_trajectory_figure(quad, r))
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["$x_1$, $x_2$, $x_3$ [m]", "$v_1$, $v_2$, $v_3$ [m/s]", r"$\phi_1$, $\phi_2$ [rad]",
                      r"$\omega_1$, $\omega_2$ [rad/s]", r"$\max_i g_i(x_k, u_k)$", "$u_1$, $u_2$ [rad]",
                      "$u_3$ [m/s$^2$]"]
    phi = fig.axes[2]
    assert [t.get_text() for t in phi.texts] == ["phi1<=max"]
    assert _hlines(phi) == pytest.approx([-quad.phi_max, -quad.phi_max, quad.phi_max, quad.phi_max])
    # a panel of several variables names them in a legend beside the axes (anchored right of it)
    leg = phi.get_legend()
    assert [t.get_text() for t in leg.get_texts()] == [r"$\phi_1$", r"$\phi_2$"]
    assert leg.get_window_extent().x0 >= phi.get_window_extent().x1 - 1
