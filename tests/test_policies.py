"""Policies: parameter counts and their N-dependence, shapes, config validation, predict() semantics, checkpoint
round-trip and the system check on load. No datasets or designs needed (a few seconds)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqampc import policies, systems
from seqampc.errors import SeqampcError
from seqampc.policies.checkpoint import save_policy
from seqampc.policies.normalize import Normalization


def test_parameter_counts_at_defaults():
    q = systems.make("quadcopter")
    assert policies.make("mlp", q).n_parameters() == 1_010_430  # ~1.0M (AMPC widths 200-400-600-600-400-200)
    assert policies.make("rnn", q).n_parameters() == 543_619  # ~0.54M: the paper topology (rnn module docstring)
    assert abs(policies.make("rnn", q).n_parameters() / 0.54e6 - 1) < 0.02  # the paper's "about 0.54M"
    assert policies.make("rnn", q, topology="stacked").n_parameters() == 532_739  # ~0.53M
    for name in ("kinematic_vehicle", "dynamic_vehicle"):
        s = systems.make(name)
        assert 1.0e6 < policies.make("mlp", s).n_parameters() < 1.05e6
        for topology in policies.TOPOLOGIES:
            assert 0.5e6 < policies.make("rnn", s, topology=topology).n_parameters() < 0.55e6


@pytest.mark.parametrize("name", ["quadcopter", "kinematic_vehicle"])
def test_rnn_count_independent_of_N_mlp_linear(name):
    Ns = (5, 10, 20, 40) if name == "quadcopter" else (12, 20, 40, 60)  # the vehicles must stop within N*Ts
    mlp = [policies.make("mlp", systems.make(name, N=N)).n_parameters() for N in Ns]
    for step_input in policies.STEP_INPUTS:
        rnn = {policies.make("rnn", systems.make(name, N=N), step_input=step_input).n_parameters() for N in Ns}
        assert len(rnn) == 1  # Proposition 1: shared cells and head
    nu = systems.make(name).nu
    per_step = (200 + 1) * nu  # last hidden width 200 -> nu more outputs (weights + biases) per horizon step
    assert [m - mlp[0] for m in mlp] == [(N - Ns[0]) * per_step for N in Ns]


@pytest.mark.parametrize("kind,cfg", [("mlp", {}), ("rnn", {"step_input": "state"}),
                                      ("rnn", {"step_input": "prev_input"}), ("rnn", {"step_input": "rollout"}),
                                      ("rnn", {"step_input": "rollout", "target": "u", "rollout_grad": True})])
def test_forward_shapes_and_gradients(kind, cfg):
    s = systems.make("kinematic_vehicle", N=12)
    torch.manual_seed(0)
    net = policies.make(kind, s, K_delta=np.full((s.nu, s.nx), 0.01), **cfg)
    x = torch.as_tensor(s.sample_initial_states(np.random.default_rng(0), 5, s.sample_scenarios(np.random.default_rng(1), 5)),
                        dtype=torch.float32)
    p = torch.as_tensor(s.sample_scenarios(np.random.default_rng(1), 5), dtype=torch.float32)
    y = net(x, p)
    assert y.shape == (5, s.N, s.nu) and torch.isfinite(y).all()
    y.square().sum().backward()
    assert all(q.grad is not None for q in net.parameters())


def test_bad_configs_are_one_line_errors():
    s = systems.make("quadcopter")
    for kind, cfg in [("cnn", {}), ("rnn", {"step_input": "future"}), ("rnn", {"hidden": 0}), ("mlp", {"target": "x"}),
                      ("mlp", {"depth": 3}), ("mlp", {"widths": ()})]:
        with pytest.raises(SeqampcError) as e:
            policies.make(kind, s, **cfg)
        assert "\n" not in str(e.value)


def _trained_like(kind, s, seed=0, **cfg):
    """A network with non-trivial normalisation and K_delta, as a trained one would have."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    K = 0.05 * rng.standard_normal((s.nu, s.nx))
    net = policies.make(kind, s, K_delta=K, **cfg)
    n_in = s.nx + s.n_p
    net.set_normalization(Normalization(rng.standard_normal(n_in), 1 + rng.random(n_in), 0.1 * rng.standard_normal(s.nu),
                                        0.5 + rng.random(s.nu)))
    return net, K


def _save(tmp_path, net, s, K):
    save_policy(tmp_path, net, {"system": s.name, "system_config": s.config_dict(), "system_hash": s.config_hash(),
                                "design_hash": "test", "K_delta": K.tolist(), "seed": 0})


@pytest.mark.parametrize("kind,cfg", [("mlp", {}), ("rnn", {"step_input": "rollout"}), ("rnn", {"target": "u"})])
def test_checkpoint_round_trip_and_predict(tmp_path, kind, cfg):
    s = systems.make("kinematic_vehicle", N=12)
    net, K = _trained_like(kind, s, **cfg)
    _save(tmp_path, net, s, K)
    pol = policies.load(tmp_path)
    ref = policies.Policy(net, s, K)
    rng = np.random.default_rng(3)
    P = s.sample_scenarios(rng, 6).reshape(2, 3, s.n_p)
    X0 = s.sample_initial_states(rng, 6, P.reshape(6, -1)).reshape(2, 3, s.nx)
    U = pol.predict(X0, P)
    assert U.shape == (2, 3, s.N, s.nu)
    np.testing.assert_array_equal(U, ref.predict(X0, P))  # identical after save/load
    # U satisfies U = K_delta X + V along its own nominal rollout, like the expert data
    R = pol.predict_rollout(X0, P)
    np.testing.assert_array_equal(R["U"], U)
    np.testing.assert_allclose(R["X"], s.rollout(X0, U, P), rtol=0, atol=1e-12)
    np.testing.assert_allclose(U, R["X"][..., :-1, :] @ K.T + R["V"], rtol=0, atol=1e-12)
    if pol.target == "v":
        np.testing.assert_allclose(R["V"], pol.predict_target(X0, P), rtol=0, atol=1e-12)
    # a single state and a broadcast scenario
    assert pol.predict(X0[0, 0], P[0, 0]).shape == (s.N, s.nu)
    assert pol.predict(X0, P[0, 0]).shape == (2, 3, s.N, s.nu)
    with pytest.raises(SeqampcError, match="scenario parameters"):
        pol.predict(X0)
    with pytest.raises(SeqampcError, match="shape"):
        pol.predict(np.zeros((3, s.nx + 1)), P[0, 0])


def test_load_refuses_other_system_config(tmp_path):
    s = systems.make("quadcopter")
    net, K = _trained_like("mlp", s)
    _save(tmp_path, net, s, K)
    assert policies.load(tmp_path, system=systems.make("quadcopter")).predict(np.zeros(s.nx)).shape == (s.N, s.nu)
    with pytest.raises(SeqampcError, match=r"is a policy for another system config \(quadcopter "):
        policies.load(tmp_path, system=systems.make("quadcopter", wall=0.145))
    with pytest.raises(SeqampcError, match="no trained policy"):
        policies.load(tmp_path / "nothing")
