"""Warm start (TrainConfig.init_from), labelling given states (seqampc.data.label) and DAgger (seqampc aggregate)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from seqampc import data, systems
from seqampc.errors import SeqampcError

MLP_SMALL = {"widths": (16, 16)}
FAST = {"batch_size": 8, "progress": False, "device": "cpu"}


@pytest.fixture(scope="module")
def kin(get_design, tmp_path_factory):
    """Tiny kinematic-vehicle train / val datasets (16 / 8 samples)."""
    get_design("kinematic_vehicle")
    root = tmp_path_factory.mktemp("kin_dagger")
    s = systems.make("kinematic_vehicle")
    for split, n in (("train", 16), ("val", 8)):
        data.generate(s, n, root / split, split=split, workers=1, chunk_size=8, progress=False)
    return root / "train", root / "val"


@pytest.fixture(scope="module")
def source_run(kin, tmp_path_factory):
    from seqampc.training import TrainConfig, train

    tr, va = kin
    out = tmp_path_factory.mktemp("src_run") / "run"
    cfg = TrainConfig(policy="mlp", policy_config=MLP_SMALL, epochs=3, patience=100, **FAST)
    return cfg, train(cfg, tr, va, out)


# ---- warm start ----------------------------------------------------------------------------------------------
def test_warm_start_reproduces_the_source_predictions_at_epoch_0(kin, source_run, tmp_path):
    import dataclasses

    import torch

    from seqampc import policies
    from seqampc.training import TrainConfig, train
    from seqampc.training.warm import warm_start

    tr, va = kin
    cfg, res = source_run
    src = policies.load(res.run_dir)
    warm_cfg = dataclasses.replace(cfg, init_from=res.run_dir, epochs=1, seed=7)
    ds = data.open_dataset(tr)
    net = policies.make("mlp", ds.system, K_delta=ds.design.K_delta, **MLP_SMALL)
    torch.manual_seed(123)
    warm_start(net, warm_cfg, ds.system, ds.design)
    x, p = np.asarray(ds.x0[:]), np.asarray(ds.p[:])
    with torch.no_grad():
        a = net(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(p, dtype=torch.float32)).numpy()
        b = src.net(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(p, dtype=torch.float32)).numpy()
    np.testing.assert_array_equal(a, b)
    # the trainer's epoch 0 is the source's best network: the same validation loss, on another seed
    r = train(warm_cfg, tr, va, tmp_path / "warm")
    assert r.curve[0]["val_loss"] == pytest.approx(res.best_val_loss, rel=1e-12)
    cold = train(dataclasses.replace(warm_cfg, init_from=""), tr, va, tmp_path / "cold")
    assert cold.curve[0]["val_loss"] != pytest.approx(res.best_val_loss, rel=1e-3)
    ident = json.loads((tmp_path / "warm" / "run.json").read_text())["identity"]["config"]
    assert set(ident["init_from"]) == {"run_identity_hash", "weights_hash"}
    assert "init_from" not in json.loads((tmp_path / "cold" / "run.json").read_text())["identity"]["config"]


def test_warm_start_refuses_another_policy_config_or_a_missing_run(kin, source_run, tmp_path):
    from seqampc.training import TrainConfig, train

    tr, va = kin
    _, res = source_run
    bad = TrainConfig(policy="mlp", policy_config={"widths": (8,)}, epochs=1, init_from=res.run_dir, **FAST)
    with pytest.raises(SeqampcError, match=r"warm start with other settings \(different policy_config"):
        train(bad, tr, va, tmp_path / "a")
    with pytest.raises(SeqampcError, match="--init-from .* does not exist"):
        TrainConfig(policy="mlp", init_from=str(tmp_path / "nope"), **FAST).identity()


# ---- labelling given states ----------------------------------------------------------------------------------
def test_labelled_states_equal_a_direct_expert_solve_and_carry_their_round(kin, tmp_path, capsys):
    from seqampc.data.label import label
    from seqampc.expert import ExpertConfig, RobustNMPC

    tr, _ = kin
    ds = data.open_dataset(tr)
    s, d = ds.system, ds.design
    rng = np.random.default_rng(0)
    x0 = np.asarray(ds.X[:5, 3]) + 0.01 * rng.standard_normal((5, s.nx))  # states near the demonstrations
    x0[4] = x0[4] + 50.0  # far outside the arena: the expert cannot solve it
    p = np.asarray(ds.p[:5])
    out = tmp_path / "lab"
    summ = label(s, x0, p, out, round=2, chunk_size=2, workers=1, design=d, progress=False)
    lab = data.open_dataset(out)
    mpc = RobustNMPC(s, d, ExpertConfig(**ds.attrs["expert"]))
    direct = [mpc.solve(x0[i], p[i]) for i in range(5)]
    ok = [i for i in range(5) if direct[i].feasible]
    assert 4 not in ok and len(ok) >= 3
    assert summ.samples == len(lab) == len(ok) and summ.attempts == 5
    np.testing.assert_array_equal(np.asarray(lab.x0[:]), x0[ok])
    np.testing.assert_allclose(np.asarray(lab.V[:]), np.stack([direct[i].V for i in ok]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(lab.cost[:]), [direct[i].cost for i in ok], rtol=1e-9)
    assert lab.rounds().tolist() == [2] * len(ok) and ds.rounds().tolist() == [0] * len(ds)
    assert lab.n_rejected == 5 - len(ok) and np.asarray(lab.rejected.x0[:])[-1].tolist() == x0[4].tolist()
    assert lab.verify().all()
    lab.check_integrity()
    assert lab.manifest()["labels"]["round"] == 2 and "labels" not in ds.manifest()
    data.check_compatible(ds, lab)
    from seqampc.cli import main

    assert main(["inspect", str(out), "--n", "2"]) == 0
    assert f"labelled states: round 2, 5 given (states hash {lab.attrs['labels']['states_hash']})" in \
        capsys.readouterr().out
    # rerun: nothing to do; other states: refused in one line
    again = label(s, x0, p, out, round=2, chunk_size=2, workers=1, design=d, progress=False)
    assert again.new_samples == 0 and again.workers == 0
    with pytest.raises(SeqampcError, match="different labels"):
        label(s, x0[:4], p[:4], out, round=2, chunk_size=2, workers=1, design=d, progress=False)


def test_collect_states_keeps_safe_in_box_states_not_at_the_target_once():
    from seqampc.aggregation import collect_states
    from seqampc.evaluation.closed_loop import ClosedLoopResult

    s = systems.make("quadcopter")  # no scenario parameters; target = the origin
    x_lo, x_hi, _, _ = s.operating_box()
    B, T = 3, 4
    X = np.full((B, T + 1, s.nx), 0.1)
    X[:, :, 0] = np.linspace(0.2, 0.9, T + 1)[None, :]  # distinct states along each rollout
    X[1] = X[0]  # rollout 1 repeats rollout 0: deduplicated
    X[2, :, 1] = 0.3  # rollout 2: other states
    X[2, 2, 0] = x_hi[0] + 1.0  # outside the box
    X[2, 3] = 0.0  # at the target
    g = np.zeros((B, T))
    g[0, 2] = 1.0  # rollout 0 violates at step 2 (x_2, u_2): x_3 and x_4 are not kept
    r = ClosedLoopResult(X=X, U=np.zeros((B, T, s.nu)), g_max=g, tol=1e-6)
    x, p, visited = collect_states(s, [r], None)
    assert visited == 2 + 4 + 4 and p.shape == (x.shape[0], 0)
    want = [X[0, 1], X[0, 2], X[1, 3], X[1, 4], X[2, 1], X[2, 4]]  # rollout 1 adds only x_3, x_4
    np.testing.assert_array_equal(x, np.array(want))
    x2, _, _ = collect_states(s, [r], None, stride=2)  # x_1, x_3 of each rollout
    np.testing.assert_array_equal(x2, np.array([X[0, 1], X[1, 3], X[2, 1]]))


# ---- DAgger rounds -------------------------------------------------------------------------------------------
TINY = {"rounds": 1, "rollouts": 3, "steps": 4, "max_states": 6, "epochs": 2, "chunk_size": 1, "workers": 1,
        "progress": False}


@pytest.fixture(scope="module")
def dagger_once(kin, source_run, tmp_path_factory):
    """One uninterrupted round of TINY: ``(out, RoundResult)``."""
    from seqampc.aggregation import AggregateConfig, aggregate

    from seqampc.utils.threads import limit_threads, resolve_threads

    tr, va = kin
    out = tmp_path_factory.mktemp("dagger_once") / "dagger"
    # with the PyTorch threads `seqampc aggregate` uses (its default: one): a matrix product's last bits depend on
    # the thread count (the paper topology's recurrence: 7e-10 apart at two threads), and the resume test below
    # compares the CLI's run with this one exactly
    with limit_threads(resolve_threads(None)):
        res = aggregate(source_run[1].run_dir, tr, va, out, AggregateConfig(**TINY))
    assert res.out_dir == str(out) and res.run_dir == str(out / "round_1" / "run")
    (r1,) = res.rounds
    return out, r1


def test_aggregate_one_round_writes_labelled_data_a_warm_started_run_and_metrics(kin, source_run, dagger_once):
    import csv

    from seqampc.aggregation import AggregateConfig, aggregate
    from seqampc.training.warm import source_identity

    tr, va = kin
    _, res = source_run
    out, r1 = dagger_once
    m = json.loads((out / "round_1" / "metrics.json").read_text())
    assert m == r1.metrics and m["round"] == 1
    st = m["states"]
    assert st["visited"] >= st["collected"] >= st["labelled"] == 6 >= st["accepted"] >= 1
    lab = data.open_dataset(out / "round_1" / "data")
    held = data.open_dataset(out / "round_1" / "val")  # val_share 0.2 of the 6 states: 1 held out
    assert st["held_out"] == 1 and len(held) == st["held_out_accepted"] <= 1 and held.rounds().tolist() == [1] * len(held)
    assert len(lab) == st["accepted"] and lab.rounds().tolist() == [1] * len(lab) and lab.verify().all()
    assert lab.n_rejected == 5 - len(lab)
    with np.load(out / "round_1" / "states.npz") as z:
        saved = z["x0"]
    both = np.concatenate([np.asarray(d.x0[:]).reshape(-1, saved.shape[1]) for d in (lab, lab.rejected, held, held.rejected)])
    assert sorted(map(tuple, both)) == sorted(map(tuple, saved))  # every collected state labelled once
    run = json.loads((out / "round_1" / "run" / "run.json").read_text())
    assert run["identity"]["config"]["init_from"] == source_identity(res.run_dir)
    # early stopping on --val and the held-out states (when any were accepted), not on --val alone
    assert m["train"]["val_datasets"] == [str(va)] + ([str(out / "round_1" / "val")] if len(held) else [])
    assert m["train"]["n_train"] == 16 + len(lab) and run["status"] == "done"
    for key in ("naive_safe_pct", "wrapped_safe_pct", "intervention_steps_pct", "wrapped_safe_pct_disturbed"):
        assert 0.0 <= m["rollouts"][key] <= 100.0 and 0.0 <= m["rollouts_after"][key] <= 100.0
    assert m["rollouts"]["wrapped_safe_pct"] == 100.0 == m["rollouts"]["wrapped_safe_pct_disturbed"]
    u = data.open_union([tr, out / "round_1" / "data"])  # merged data keep the round of every row
    assert u.rounds().tolist() == [0] * 16 + [1] * len(lab)
    with open(out / "rounds.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["round"] for r in rows] == ["1"] and int(rows[0]["accepted"]) == len(lab)
    # another config on the same folder: one line
    from seqampc.aggregation import AggregateConfig as C

    with pytest.raises(SeqampcError, match="DAgger folder with other settings"):
        aggregate(res.run_dir, tr, va, out, C(**{**TINY, "rollouts": 4}))


def _committed_chunks(path) -> int:
    try:
        return int(json.loads((path / "zarr.json").read_text())["attributes"]["committed_chunks"])
    except (OSError, ValueError, KeyError):
        return 0


def test_aggregate_resumes_after_a_kill_without_recomputing_finished_work(kin, source_run, dagger_once, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from seqampc.cli import main

    tr, va = kin
    _, res = source_run
    ref_out, ref = dagger_once
    out = tmp_path / "dagger"
    argv = ["aggregate", "--run", res.run_dir, "--data", str(tr), "--val", str(va), "--out", str(out),
            "--rounds", "1", "--rollouts", "3", "--steps", "4", "--max-states", "6", "--epochs", "2",
            "--chunk-size", "1", "--workers", "1", "--quiet"]
    lab = out / "round_1" / "data"
    proc = subprocess.Popen([sys.executable, "-m", "seqampc.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=os.environ.copy())
    try:
        t0 = time.monotonic()
        while _committed_chunks(lab) < 1 and proc.poll() is None and time.monotonic() - t0 < 300:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    done = _committed_chunks(lab)
    assert 1 <= done < 6, "the kill must land while round 1 is being labelled"
    before = data.open_dataset(lab)
    first = {k: np.asarray(getattr(before, k)[:]) for k in ("x0", "solve_time", "iterations")}
    assert not (out / "round_1" / "run").exists() and not (out / "round_1" / "metrics.json").exists()
    assert main(argv) == 0
    after, want = data.open_dataset(lab), data.open_dataset(ref_out / "round_1" / "data")
    n = len(first["x0"])
    for k, v in first.items():  # the rows committed before the kill were not solved again (same timings)
        np.testing.assert_array_equal(np.asarray(getattr(after, k)[:n]), v)
    for k in ("x0", "p", "V", "X", "U", "cost", "round"):
        np.testing.assert_array_equal(np.asarray(getattr(after, k)[:]), np.asarray(getattr(want, k)[:]))
    assert after.manifest()["hash"] == want.manifest()["hash"] and after.attrs["counts"]["attempts"] == 5  # +1 held out
    run_id = [json.loads((o / "round_1" / "run" / "run.json").read_text())["identity"] for o in (out, ref_out)]
    assert run_id[0] == run_id[1]
    m = json.loads((out / "round_1" / "metrics.json").read_text())
    assert m["states"] == ref.metrics["states"] and m["rollouts"] == ref.metrics["rollouts"]
    assert m["train"]["best_val_loss"] == ref.metrics["train"]["best_val_loss"]
    # finished rounds are not redone: a rerun only reads them
    mtime = (out / "round_1" / "metrics.json").stat().st_mtime_ns
    assert main(argv) == 0 and (out / "round_1" / "metrics.json").stat().st_mtime_ns == mtime
    # a larger --rounds adds a round, warm-started from round 1's policy, on D + both rounds' data
    from seqampc.training.warm import source_identity

    argv[argv.index("--rounds") + 1] = "2"
    assert main(argv) == 0 and (out / "round_1" / "metrics.json").stat().st_mtime_ns == mtime
    m2 = json.loads((out / "round_2" / "metrics.json").read_text())
    run2 = json.loads((out / "round_2" / "run" / "run.json").read_text())
    assert run2["identity"]["config"]["init_from"] == source_identity(out / "round_1" / "run")
    n2 = len(data.open_dataset(out / "round_2" / "data")) if (out / "round_2" / "data").exists() else 0
    assert m2["train"]["n_train"] == 16 + len(after) + n2 and m2["states"]["accepted"] == n2
    assert len(m2["train"]["datasets"]) == 2 + (n2 > 0)
    with open(out / "rounds.csv") as f:
        assert [line.split(",")[0] for line in f.read().splitlines()] == ["round", "1", "2"]


def test_train_refuses_a_missing_init_from_run_in_one_line_before_reading_data(kin, tmp_path, capsys):
    from seqampc.cli import main

    tr, va = kin
    rc = main(["train", "--data", str(tr), "--val", str(va), "--policy", "mlp", "--out", str(tmp_path / "r"),
               "--init-from", str(tmp_path / "nowhere"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "--init-from" in err and "does not exist" in err
    assert not (tmp_path / "r").exists()


def test_beta_mixes_the_naive_decisions_with_the_expert_and_falls_back_where_it_fails():
    from seqampc.aggregation.loop import _proposer

    class Pol:
        @staticmethod
        def decisions(x, p):
            return np.ones((x.shape[0], 3, 2))

    def expert(x, p):
        V = np.full((x.shape[0], 3, 2), 3.0)
        V[1] = np.nan  # a failed solve
        return V

    assert _proposer(Pol, 0.0, None) is Pol.decisions
    V = _proposer(Pol, 0.25, expert)(np.zeros((2, 4)), None)
    np.testing.assert_allclose(V[0], 0.75 * 1 + 0.25 * 3)
    np.testing.assert_array_equal(V[1], 1.0)


def test_aggregate_on_several_datasets_starts_from_and_retrains_on_all_of_them(kin, source_run, dagger_once,
                                                                                tmp_path):
    from seqampc.aggregation import AggregateConfig, aggregate

    tr, va = kin
    ref_out, _ = dagger_once
    prior = ref_out / "round_1" / "data"  # a labelled dataset as a second training dataset
    n_prior = len(data.open_dataset(prior))
    res = aggregate(source_run[1].run_dir, [tr, prior], va, tmp_path / "d", AggregateConfig(**TINY))
    m = res.rounds[0].metrics
    n_new = m["states"]["accepted"]
    assert m["train"]["datasets"] == [str(tr), str(prior), str(tmp_path / "d" / "round_1" / "data")]
    assert m["train"]["n_train"] == 16 + n_prior + n_new
    ident = json.loads((tmp_path / "d" / "aggregate.json").read_text())["identity"]
    assert ident["data"] == data.open_union([tr, prior]).manifest()["hash"]
    with pytest.raises(SeqampcError, match="--data dataset .*nowhere does not exist"):
        aggregate(source_run[1].run_dir, [tr, tmp_path / "nowhere"], va, tmp_path / "e", AggregateConfig(**TINY))


def test_aggregate_names_its_own_option_for_a_missing_run(kin, tmp_path, capsys):
    from seqampc.cli import main

    tr, va = kin
    rc = main(["aggregate", "--run", str(tmp_path / "nowhere"), "--data", str(tr), "--val", str(va),
               "--out", str(tmp_path / "g"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and err.startswith("error: --run ") and "does not exist" in err
    assert "--init-from" not in err


def test_is_finished_holds_exactly_for_a_complete_folder_of_the_same_identity(kin, source_run, dagger_once,
                                                                              tmp_path):
    from seqampc.aggregation import AggregateConfig, is_finished

    tr, va = kin
    run = source_run[1].run_dir
    out, _ = dagger_once
    assert is_finished(out, run, tr, va, AggregateConfig(**TINY))
    assert is_finished(out, run, tr, va, AggregateConfig(**{**TINY, "workers": 2}))  # not of the identity
    assert not is_finished(out, run, tr, va, AggregateConfig(**{**TINY, "rounds": 2}))  # round 2 missing
    assert not is_finished(out, run, tr, va, AggregateConfig(**{**TINY, "epochs": 3}))  # other settings
    assert not is_finished(out, run, va, va, AggregateConfig(**TINY))  # other data
    assert not is_finished(tmp_path / "none", run, tr, va, AggregateConfig(**TINY))  # no folder: never raises


def test_warm_start_and_dagger_from_a_stacked_rnn_run_from_before_the_topology_field(kin, tmp_path):
    """A Seq-AMPC run trained before ``RNNConfig.topology`` (its policy.json and train_config name no topology: a
    stacked network) warm-starts a stacked run, and ``aggregate`` retrains it as stacked (not the new default)."""
    import dataclasses

    from seqampc import policies
    from seqampc.aggregation.loop import aggregate
    from seqampc.training import TrainConfig, train

    tr, va = kin
    small = {"hidden": 8, "layers": 1}  # without a topology: the paper's network today
    cfg = TrainConfig(policy="rnn", policy_config={**small, "topology": "stacked"}, epochs=1, patience=100, **FAST)
    res = train(cfg, tr, va, tmp_path / "old")
    meta_path = tmp_path / "old" / "policy.json"
    meta = json.loads(meta_path.read_text())
    meta["policy_config"] = {k: v for k, v in meta["policy_config"].items() if k not in ("topology", "encoder_widths")}
    meta["train_config"]["policy_config"] = small
    meta_path.write_text(json.dumps(meta))  # as the old RNNConfig and TrainConfig wrote it
    warm = dataclasses.replace(cfg, policy_config={**small, "topology": "stacked"}, init_from=res.run_dir, seed=3)
    r = train(warm, tr, va, tmp_path / "warm")
    assert r.curve[0]["val_loss"] == pytest.approx(res.best_val_loss, rel=1e-12)
    paper = dataclasses.replace(warm, policy_config=small)
    with pytest.raises(SeqampcError, match=r"warm start with other settings \(different policy_config"):
        train(paper, tr, va, tmp_path / "paper")
    from seqampc.aggregation import AggregateConfig

    out = aggregate(tmp_path / "old", tr, va, tmp_path / "dagger", AggregateConfig(**TINY))
    assert policies.load(out.run_dir).net.config.topology == "stacked"


def test_held_out_split_is_seeded_disjoint_and_leaves_something_to_train_on():
    from seqampc.aggregation import AggregateConfig
    from seqampc.aggregation.loop import held_out_split

    fit, held = held_out_split(500, 0.2, 0, 1)
    assert held.size == 100 and fit.size == 400 and not set(fit) & set(held) and sorted([*fit, *held]) == list(range(500))
    again = held_out_split(500, 0.2, 0, 1)
    assert np.array_equal(fit, again[0]) and np.array_equal(held, again[1])  # a resumed round splits the same way
    assert not np.array_equal(held, held_out_split(500, 0.2, 0, 2)[1])  # each round its own draw
    assert held_out_split(500, 0.0, 0, 1)[1].size == 0 and held_out_split(1, 0.5, 0, 1)[0].size == 1
    # share 0 is the behaviour from before the field, with its identity; another share is another identity
    assert "val_share" not in AggregateConfig(val_share=0.0).identity()
    assert AggregateConfig().identity()["val_share"] == 0.2
    with pytest.raises(SeqampcError, match="val_share must be in"):
        AggregateConfig(val_share=1.0)
