"""Training throughput (samples/s, seconds/epoch) of AMPC and Seq-AMPC per system, and parameter counts vs N.

    python benchmarks/training.py [--batch-size 256] [--budget 2.0] [--epoch-samples 10000] [--systems ...]

Throughput is one Adam step (forward, MSE in normalised units, backward, update) on a batch of states drawn
from the system's sampler (the timing does not depend on the targets' values), single thread on CPU (or
``--device cuda``), repeated for about ``--budget`` seconds after one warm-up step. Seconds/epoch are
``--epoch-samples / (samples/s)``. RNN rows: ``step_input`` rollout (the default; runs the PyTorch model inside
the unroll), state and prev_input. Writes benchmarks/results/training.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np
import torch

from seqampc import policies, systems

VARIANTS = [("mlp", {}), ("rnn", {"step_input": "rollout"}), ("rnn", {"step_input": "state"}),
            ("rnn", {"step_input": "prev_input"})]
N_SWEEP = {"quadcopter": (5, 10, 20, 40), "kinematic_vehicle": (20, 40, 80), "dynamic_vehicle": (20, 40, 80)}


def throughput(s, kind, cfg, batch, budget, device):
    rng = np.random.default_rng(0)
    P = s.sample_scenarios(rng, batch).reshape(batch, s.n_p)
    X = s.sample_initial_states(rng, batch, P if s.n_p else None)
    x = torch.as_tensor(X, dtype=torch.float32, device=device)
    p = torch.as_tensor(P, dtype=torch.float32, device=device) if s.n_p else None
    y = torch.randn(batch, s.N, s.nu, device=device)
    torch.manual_seed(0)
    net = policies.make(kind, s, K_delta=np.zeros((s.nu, s.nx)), **cfg).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)

    def step():
        loss = (net(x, p) - y).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()
    n, t0 = 0, time.perf_counter()
    while True:
        step()
        n += 1
        if device.type == "cuda":
            torch.cuda.synchronize()
        if time.perf_counter() - t0 >= budget:
            break
    dt = (time.perf_counter() - t0) / n
    return {"params": net.n_parameters(), "samples_per_s": batch / dt, "step_ms": 1e3 * dt, "steps_timed": n}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--systems", nargs="*", default=["quadcopter", "kinematic_vehicle", "dynamic_vehicle"])
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--budget", type=float, default=2.0, help="seconds of timed steps per row")
    ap.add_argument("--epoch-samples", type=int, default=10000)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.device == "cpu":
        torch.set_num_threads(1)
    device = torch.device(args.device)
    rows, counts = [], {}
    for name in args.systems:
        s = systems.make(name)
        for kind, cfg in VARIANTS:
            r = throughput(s, kind, cfg, args.batch_size, args.budget, device)
            r.update(system=name, policy=kind, step_input=cfg.get("step_input", "-"), N=s.N,
                     seconds_per_epoch=args.epoch_samples / r["samples_per_s"])
            rows.append(r)
            print(f"{name:18s} {kind} {r['step_input']:10s} {r['params']:>9,d} params  {r['samples_per_s']:9.0f} "
                  f"samples/s  {r['seconds_per_epoch']:8.2f} s/epoch", flush=True)
        counts[name] = [{"N": N, "mlp": policies.make("mlp", systems.make(name, N=N)).n_parameters(),
                         "rnn": policies.make("rnn", systems.make(name, N=N)).n_parameters()} for N in N_SWEEP[name]]
    md = [(f"Device: {args.device} ({'1 thread' if args.device == 'cpu' else 'GPU'}), batch {args.batch_size}, "
          f"seconds/epoch for {args.epoch_samples} samples.\n"),
          "| system | N | policy | step input | parameters | samples/s | ms/step | s/epoch |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['system']} | {r['N']} | {r['policy']} | {r['step_input']} | {r['params']:,} | "
                  f"{r['samples_per_s']:.0f} | {r['step_ms']:.1f} | {r['seconds_per_epoch']:.2f} |")
    md += ["", "Parameter counts vs horizon N (RNN: independent of N, Proposition 1; MLP: + 201·nu per step):", "",
           "| system | N | mlp | rnn |", "|---|---|---|---|"]
    for name, cs in counts.items():
        md += [f"| {name} | {c['N']} | {c['mlp']:,} | {c['rnn']:,} |" for c in cs]
    write_results("training", "\n".join(md), {"args": vars(args), "throughput": rows, "param_counts": counts})


if __name__ == "__main__":
    main()
