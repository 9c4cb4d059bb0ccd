"""The vehicle tasks (issue #23): the ``reach`` preset (4 s horizons, starts around the start pose heading for the
target, 0/1/2 obstacles in 20/40/40 %, the paper's code's r_safe), the ``arena`` preset (today's task by name),
the task's evaluation duration, the task names the report prints, and the expert finishing ``reach`` starts
without creeping backwards."""

from __future__ import annotations

import numpy as np
import pytest

from seqampc import systems
from seqampc.errors import SeqampcError
from seqampc.evaluation.evaluate import default_duration

VEHICLES = ("kinematic_vehicle", "dynamic_vehicle")


@pytest.mark.parametrize("name, N, Ts, r_safe", [("kinematic_vehicle", 25, 0.16, 0.5),
                                                  ("dynamic_vehicle", 40, 0.1, 1.2)])
def test_reach_preset_is_the_paper_codes_task(name, N, Ts, r_safe):
    s = systems.make(name, preset="reach")
    assert (s.N, s.Ts, s.r_safe, s.obstacle_counts) == (N, Ts, r_safe, (0.2, 0.4, 0.4))
    assert s.N * s.Ts == pytest.approx(4.0)
    assert s.sample_region == "toward_target"
    # the start heading is the bearing from the start to the target
    tx, ty = s.target
    assert s.start[2] == pytest.approx(np.arctan2(ty - s.start[1], tx - s.start[0]), abs=5e-3)
    assert systems.task_preset(s) == "reach"


@pytest.mark.parametrize("name", VEHICLES)
def test_arena_preset_is_todays_task(name):
    """``arena`` names the defaults: same config, same hash (committed datasets and designs stay current)."""
    a, d = systems.make(name, preset="arena"), systems.make(name)
    assert a.config_dict() == d.config_dict() and a.config_hash() == d.config_hash()
    assert (a.N * a.Ts, a.r_safe, a.sample_region, a.eval_duration) == (2.0, 1.0, "arena", 8.0)
    assert systems.task_preset(d) == "arena"


def test_task_names():
    kin = systems.make("kinematic_vehicle")
    assert systems.task_preset(systems.make("quadcopter")) == "default"
    assert systems.task_preset(systems.make("quadcopter", preset="compact")) == "compact"
    assert systems.task_preset(kin.replace(r_safe=0.7)) == "custom"
    assert systems.task_preset(systems.make("kinematic_vehicle", preset="anchor")) == "anchor"
    assert systems.task_preset(systems.make("kinematic_vehicle", preset="paper")) == "paper"


@pytest.mark.parametrize("name", VEHICLES)
def test_reach_sampling_obstacle_counts_and_start_window(name):
    """20 / 40 / 40 % scenarios with 0 / 1 / 2 obstacles (5000 draws, within 2 points); every start inside the
    window, heading within +- start_window[2] of its bearing to the target, clear of every obstacle."""
    s = systems.make(name, preset="reach")
    rng = np.random.default_rng(0)
    P = s.sample_scenarios(rng, 5000)
    inactive = np.all(np.isclose(s.obstacle_centres(P), s.inactive_obstacle), axis=-1)  # [n, n_obs]
    counts = np.bincount(s.n_obs - inactive.sum(axis=1), minlength=s.n_obs + 1) / len(P)
    assert counts == pytest.approx([0.2, 0.4, 0.4], abs=0.02)
    X = s.sample_initial_states(rng, 5000, P)
    c, w = np.array(s.start), np.array(s.start_window)
    assert np.all(np.abs(X[:, :2] - c[:2]) <= w[:2] + 1e-12)
    assert np.all((X[:, 3] >= 0) & (X[:, 3] <= c[3] + w[3] + 1e-12))
    t = s.target_position(P)
    bearing = np.arctan2(t[:, 1] - X[:, 1], t[:, 0] - X[:, 0])
    off = np.angle(np.exp(1j * (X[:, 2] - bearing)))
    assert np.all(np.abs(off) <= w[2] + 1e-12) and np.ptp(off) > 1.8 * w[2]  # the whole spread is used
    assert np.all(s.obstacle_distance(X, P) > 0)
    if s.nx > 4:
        assert np.all(X[:, 4:] == 0)  # r, beta, vdot, delta at rest


def test_eval_duration_is_a_task_field_outside_the_hash():
    s = systems.make("kinematic_vehicle", preset="reach")
    assert default_duration(s) == s.eval_duration == systems.REACH["kinematic_vehicle"]["eval_duration"]
    longer = s.replace(eval_duration=20.0)
    assert default_duration(longer) == 20.0
    assert longer.config_hash() == s.config_hash()  # a policy of one evaluates on the test data of the other
    assert longer.config_dict()["eval_duration"] == 20.0  # recorded with datasets, runs and metrics
    assert systems.from_config(longer.config_dict()).eval_duration == 20.0
    with pytest.raises(SeqampcError, match="eval_duration must be a positive number"):
        s.replace(eval_duration=0.0)
    with pytest.raises(SeqampcError, match="sample_region must be one of arena, start, toward_target"):
        s.replace(sample_region="everywhere")


def test_the_expert_finishes_reach_starts_without_creeping_backwards(design_cache):
    """The wrapped expert (as the evaluation runs it) from four feasible ``reach`` starts of the kinematic
    vehicle: every rollout safe and within 0.2 m of the target at the end of the evaluation duration; it reverses
    only within the target tolerance of the target (the last centimetres of the stop), never at its bound."""
    from seqampc import design
    from seqampc.evaluation.closed_loop import ExpertProposer, simulate
    from seqampc.expert import RobustNMPC
    from seqampc.safety.wrapper import SafetyFilter, initial_candidate

    s = systems.make("kinematic_vehicle", preset="reach")
    d = design.get(s)
    mpc = RobustNMPC(s, d)
    rng = np.random.default_rng(3)
    P = s.sample_scenarios(rng, 8)
    X0 = s.sample_initial_states(rng, 8, P)
    sols = [(i, mpc.solve(X0[i], P[i])) for i in range(8)]
    keep = [(i, r) for i, r in sols if r.feasible][:4]
    assert len(keep) == 4
    idx = [i for i, _ in keep]
    x1, V1 = initial_candidate(s, d, np.stack([r.X for _, r in keep]), np.stack([r.V for _, r in keep]), P[idx])
    steps = int(round(s.eval_duration / s.Ts))
    res = simulate(SafetyFilter(s, d), ExpertProposer(mpc), x1, V1, P[idx], steps, naive=False)["wrapped"]
    assert res.safe.all()
    err = s.target_error(res.X, P[idx][:, None])
    assert np.all(err[:, -1] <= s.evaluation.target_tolerance)
    v = res.X[:, :-1, 3]
    assert np.all(err[:, :-1][v < -1e-3] <= s.evaluation.target_tolerance)  # reverses only at the target
    assert v.min() > s.v_min + 0.01  # never at its reverse bound


def test_the_second_study_runs_the_reach_task():
    from seqampc.study import PRESETS

    tasks = {st.system: st.preset for st in PRESETS["second"].systems}
    assert tasks == {"quadcopter": "compact", "kinematic_vehicle": "reach", "dynamic_vehicle": "reach"}
    for name in VEHICLES:
        assert systems.task_preset(systems.make(name, preset=tasks[name])) == "reach"


def test_report_names_the_task_and_the_duration(tmp_path):
    """The closed-loop tables name each row's task preset and closed-loop duration."""
    import json

    from seqampc.evaluation.report import build_report

    def section(plant, eps, duration):
        sec = {"plant": plant, "disturbance": eps, "n": 10, "steps": int(duration / 0.16), "duration_s": duration,
               "cost_ratio": {"n": 5, "mean": 1.1, "mean_ci95": [1.0, 1.2], "median": 1.1},
               "expert": {"n": 5, "target_reached_pct": 100.0, "target_reached_pct_ci95": [60.0, 100.0]}}
        for k in ("naive_safe_pct", "wrapped_safe_pct", "intervention_rollouts_pct", "intervention_steps_pct",
                  "target_reached_pct", "naive_target_reached_pct"):
            sec[k], sec[k + "_ci95"] = 50.0, [40.0, 60.0]
        return sec

    dirs = []
    for name, s, dur in (("reach", systems.make("kinematic_vehicle", preset="reach"), 6.0),
                         ("arena", systems.make("dynamic_vehicle"), 8.0)):
        d = tmp_path / name
        d.mkdir()
        m = {"schema": 1, "system": s.name, "system_config": s.config_dict(), "policy": "rnn", "seed": 0,
             "training": {"epochs": 3, "n_train": 100, "fraction": 1.0},
             "open_loop": {"n": 10, "feasible_pct": 50.0, "feasible_pct_ci95": [40.0, 60.0]},
             "closed_loop": section("nominal", 0.0, dur), "closed_loop_disturbed": section("disturbed", 0.005, dur),
             "provenance": {"date": "2026-01-01", "machine": "test", "git_commit": "abc"}}
        (d / "metrics.json").write_text(json.dumps(m))
        dirs.append(d)
    text = build_report(dirs, tmp_path / "report.md").path.read_text()
    for title in ("## Table 2: closed loop, nominal plant", "## Table 2b: closed loop, disturbed plant"):
        table = text.split(title)[1].split("\n## ")[0]
        assert "Task, duration [s]" in table
        rows = [ln for ln in table.splitlines() if ln.startswith("| ST-Vehicle")]
        assert any("| reach, 6 |" in r and "Kinematic" in r for r in rows), rows
        assert any("| arena, 8 |" in r and "Dynamic" in r for r in rows), rows


@pytest.mark.parametrize("name", VEHICLES)
def test_reverse_weight_prices_reversing_only(name):
    """``reverse_weight * min(v, 0)^2`` on top of the tracking cost, the same in NumPy, CasADi and Torch; at 0 (the
    default) the config and its hash are those the field did not exist for."""
    import torch

    s = systems.make(name)
    assert "reverse_weight" not in s.config_dict()
    assert s.config_hash() == systems.make(name, preset="arena").config_hash()
    w = s.replace(reverse_weight=250.0)
    assert w.config_dict()["reverse_weight"] == 250.0 and w.config_hash() != s.config_hash()
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (6, s.nx))
    x[:, 3] = [-0.05, -0.01, 0.0, 0.01, 0.3, -0.2]
    u = rng.uniform(-1, 1, (6, s.nu))
    p = np.broadcast_to(s.default_params(), (6, s.n_p))
    extra = w.stage_cost(x, u, p) - s.stage_cost(x, u, p)
    assert extra == pytest.approx(250.0 * np.minimum(x[:, 3], 0.0) ** 2, abs=1e-12)
    t = lambda a: torch.tensor(np.ascontiguousarray(a))  # noqa: E731
    assert w.stage_cost_torch(t(x), t(u), t(p)).numpy() == pytest.approx(w.stage_cost(x, u, p), abs=1e-10)
    f = w.casadi.cost
    assert [float(f(x[i], u[i], p[i])) for i in range(6)] == pytest.approx(w.stage_cost(x, u, p), abs=1e-10)
    with pytest.raises(SeqampcError, match="reverse_weight must be a number >= 0"):
        s.replace(reverse_weight=-1.0)
