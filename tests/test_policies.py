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


# --- Seq-AMPC topologies: the paper's network (hoisted) and the stacked one -------------------------------------
@pytest.mark.parametrize("name,cfg", [("quadcopter", {}), ("kinematic_vehicle", {}),
                                      ("quadcopter", {"layers": 2, "encoder_widths": (32, 48), "hidden": 24})])
def test_paper_topology_hoisted_equals_stepwise(name, cfg):
    """The hoisted recurrence (W_ih e once, one addmm per step, the head once) is the step-by-step nn.RNNCell
    unroll: outputs to 1e-6 and every parameter's gradient to 1e-6 relative (float32)."""
    s = systems.make(name)
    net, _ = _trained_like("rnn", s, **cfg)
    assert net.config.topology == "paper" and net.config.step_input == "encoding"
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.standard_normal((7, s.nx)), dtype=torch.float32)
    p = torch.as_tensor(s.sample_scenarios(rng, 7), dtype=torch.float32) if s.n_p else None
    y = torch.as_tensor(rng.standard_normal((7, s.N, s.nu)), dtype=torch.float32)
    grads = []
    for fwd in (net.forward, net.forward_stepwise):
        net.zero_grad()
        out = fwd(x, p)
        (out - y).square().mean().backward()
        grads.append((out.detach(), {k: v.grad.clone() for k, v in net.named_parameters()}))
    (o1, g1), (o2, g2) = grads
    assert o1.shape == (7, s.N, s.nu)
    np.testing.assert_allclose(o1.numpy(), o2.numpy(), rtol=0, atol=1e-6)
    assert g1.keys() == g2.keys() and len(g1) == 2 * len(cfg.get("encoder_widths", (0, 0, 0))) + 4 * net.config.layers + 2
    for k in g1:
        scale = float(g2[k].abs().max())
        assert scale > 0, k
        np.testing.assert_allclose(g1[k].numpy(), g2[k].numpy(), rtol=0, atol=1e-6 * max(1.0, scale), err_msg=k)
    # leading batch dimensions and a single state
    xb = x.reshape(7, 1, s.nx).expand(7, 2, s.nx)
    pb = None if p is None else p.reshape(7, 1, s.n_p).expand(7, 2, s.n_p)
    np.testing.assert_allclose(net(xb, pb)[:, 1].detach().numpy(), o1.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(net(x[0], None if p is None else p[0]).detach().numpy(), o1[0].numpy(), rtol=0,
                               atol=1e-6)


def test_paper_topology_parameters_and_config():
    q = systems.make("quadcopter")
    net = policies.make("rnn", q)
    # 10*200+200 + 200*400+400 + 400*600+600 (encoder) + 600*256+256*256+2*256 (cell) + 256*3+3 (head)
    assert net.n_parameters() == 323_200 + 219_648 + 771
    assert [type(m).__name__ for m in net.encoder] == ["Linear", "Tanh"] * 3 and len(net.cells) == 1
    assert (net.cells[0].input_size, net.cells[0].hidden_size) == (600, 256)
    c = policies.RNNConfig()
    assert (c.topology, c.layers, c.encoder_widths, c.encoder_hidden, c.step_input) == \
        ("paper", 1, (200, 400, 600), None, "encoding")
    st = policies.RNNConfig(topology="stacked")
    assert (st.layers, st.encoder_hidden, st.step_input, st.encoder_widths) == (3, 256, "state", None)
    assert policies.RNNConfig(step_input="rollout").topology == "stacked"  # a stacked-only field names its topology
    assert policies.RNNConfig(encoder_hidden=32, layers=2).topology == "stacked"
    assert policies.RNNConfig(encoder_widths=[64, 32]).encoder_widths == (64, 32)
    for cfg, match in [({"topology": "paper", "step_input": "state"}, "needs topology=stacked"),
                       ({"topology": "paper", "encoder_hidden": 128}, "field of the stacked topology"),
                       ({"encoder_hidden": 128, "encoder_widths": (8,)}, "field of the paper topology"),
                       ({"topology": "stacked", "encoder_widths": (8,)}, "field of the paper topology"),
                       ({"topology": "stacked", "step_input": "encoding"}, "must be one of state"),
                       ({"topology": "deep"}, "topology must be one of paper, stacked"),
                       ({"encoder_widths": ()}, "encoder_widths must be positive")]:
        with pytest.raises(SeqampcError, match=match) as e:
            policies.make("rnn", q, **cfg)
        assert "\n" not in str(e.value)


def test_stacked_checkpoint_from_before_topology_loads(tmp_path):
    """A policy.json written before RNNConfig.topology existed (no topology / encoder_widths fields) holds a
    stacked network and loads as one, with identical outputs; a config that does not build is one line naming it."""
    import json

    s = systems.make("quadcopter")
    net, K = _trained_like("rnn", s, topology="stacked")
    _save(tmp_path, net, s, K)
    meta = json.loads((tmp_path / "policy.json").read_text())
    old = {k: v for k, v in meta["policy_config"].items() if k not in ("topology", "encoder_widths")}
    assert old == {"hidden": 256, "layers": 3, "encoder_hidden": 256, "step_input": "state", "target": "v",
                   "rollout_grad": False, "state_clip": 10.0}  # the fields of the old RNNConfig
    (tmp_path / "policy.json").write_text(json.dumps({**meta, "policy_config": old}))
    pol = policies.load(tmp_path)
    assert pol.net.config.topology == "stacked" and pol.net.n_parameters() == 532_739
    x = np.random.default_rng(0).standard_normal((4, s.nx))
    np.testing.assert_array_equal(pol.predict(x), policies.Policy(net, s, K).predict(x))
    # weights of the other topology under a config: one line naming the config
    (tmp_path / "policy.json").write_text(json.dumps({**meta, "policy_config": {"topology": "paper"}}))
    with pytest.raises(SeqampcError, match=r"does not match its policy.json \(a rnn network of config "
                                           r"\{'topology': 'paper'\}") as e:
        policies.load(tmp_path)
    assert "\n" not in str(e.value)
    (tmp_path / "policy.json").write_text(json.dumps({**meta, "policy_config": {**old, "step_input": "encoding"}}))
    with pytest.raises(SeqampcError, match=r"its rnn config \{.*'topology': 'stacked'\} does not build") as e:
        policies.load(tmp_path)
    assert "\n" not in str(e.value)


def test_the_package_loads_the_networks_on_first_use():
    """``import seqampc.policies`` needs no PyTorch (the report and the CLI read :data:`POLICY_LABELS`); the
    networks and :data:`KINDS` load on first use, once, with the same keys as the labels."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys; from seqampc import policies as p; print('torch' in sys.modules, sorted(p.POLICY_LABELS)); "
            "k = p.KINDS; print('torch' in sys.modules, k is p.KINDS, sorted(k), p.RNNConfig is k['rnn'][0])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.splitlines() == ["False ['mlp', 'rnn']", "True True ['mlp', 'rnn'] True"], out.stderr
    from seqampc.policies.mlp import MLPConfig

    assert policies.MLPConfig is MLPConfig and policies.KINDS["mlp"] == (MLPConfig, policies.MLPPolicy)
    with pytest.raises(AttributeError, match="no attribute 'CONFIGS'"):
        policies.CONFIGS  # noqa: B018 (removed: policies.KINDS[kind][0])
