"""Online cost of one control step on ONE core: expert NMPC solve vs policy forward + safety check.

    python benchmarks/online_step.py [--systems ...] [--repeats 1000] [--starts 3] [--steps 10] [--quick]

States: for each system, ``--starts`` feasible initial states (quadcopter: uniform in the operating box scaled by
``--quad-scale``, kept when the expert solves them feasibly; vehicles: the start window with sampled obstacle
scenarios), each followed for ``--steps`` steps of the expert's nominal closed loop with warm starts. The expert
time is the warm-started solver call (``ExpertResult.solve_time``: the NLP solve alone, without building the
guess or the NumPy verification). At every visited state the safe policy step uses the shifted previous expert
solution as its candidate.

Policies: UNTRAINED networks of the default architectures (AMPC ``mlp`` ~1M parameters, Seq-AMPC ``rnn``
~0.54M: the paper's topology, input projection hoisted out of the recurrence; ``rnn-stacked``, the stacked
topology, ~0.53M): the timing does not depend on the weights, and the safety step costs the same whether it accepts or
rejects. Variants of the safe policy step (proposal + Algorithm 1):

* ``eager``: ``Policy.decisions`` (eager PyTorch) + NumPy ``SafetyFilter`` (``SafeController``);
* ``torchscript``: traced TorchScript + the compiled safety step (``seqampc.deploy``);
* ``onnx``: ONNX Runtime (1 intra-op thread) + the compiled safety step (when onnxruntime is installed).

Pieces: ``forward`` (proposal alone), ``check`` (safety step alone, given the proposal), ``step`` (both, through
the stateful controller). Median and p99 per call; speed-up = median expert solve / median safe step. Every timed
measurement stops after ``--repeats`` calls or ``--max-seconds``, whichever comes first (the eager NumPy filter
takes ~0.1-0.3 s per call on the dynamic vehicle). Writes benchmarks/results/online_step.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import single_thread, write_results

single_thread()

import numpy as np
import torch

from seqampc import deploy, design, policies, systems
from seqampc.expert import RobustNMPC
from seqampc.policies import Policy
from seqampc.safety import SafeController, SafetyFilter

SYSTEMS = ("quadcopter", "kinematic_vehicle", "dynamic_vehicle")
POLICIES = {"mlp": ("mlp", {}), "rnn": ("rnn", {"topology": "paper"}), "rnn-stacked": ("rnn", {"topology": "stacked"})}
"""``--policies`` names -> (policy kind, config)."""
GOAL_SPEEDUP = 100.0
GOAL_QUAD_MS = 0.2


# --------------------------------------------------------------------------------------------------------------
# states along the expert's closed loop
# --------------------------------------------------------------------------------------------------------------
def expert_states(s, d, starts, steps, seed, quad_scale, max_tries=200, with_solution=False):
    """-> (visits [(x, p, V_candidate)], warm solve times [s], cold solve times [s], tries); ``with_solution``:
    each visit also holds the expert's warm solve at ``x`` (an ``ExpertResult``), ``(x, p, V_candidate, r)``."""
    mpc = RobustNMPC(s, d)
    rng = np.random.default_rng(seed)
    filt = SafetyFilter(s, d)
    visits, warm_t, cold_t = [], [], []
    found = tries = 0
    while found < starts and tries < max_tries:
        tries += 1
        p = s.sample_scenarios(rng, 1)[0] if s.n_p else None
        if s.name == "quadcopter":
            lo, hi, _, _ = s.operating_box()
            x0 = quad_scale * rng.uniform(lo, hi)
        else:
            x0 = s.sample_initial_states(rng, 1, p)[0]
        r = mpc.solve(x0, p)
        if not r.feasible:
            continue
        found += 1
        cold_t.append(r.solve_time)
        for _ in range(steps):
            x, Vc = r.X[1], filt.shift(r.X, r.V, p)
            r = mpc.solve(x, p, warm_start=mpc.shift(r))
            visits.append((x, p, Vc, r) if with_solution else (x, p, Vc))
            warm_t.append(r.solve_time)
            if not r.feasible:
                break
    if not visits:
        raise SystemExit(f"{s.name}: no feasible start in {tries} tries")
    return visits, np.array(warm_t), np.array(cold_t), tries


# --------------------------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------------------------
def timed(fn, visits, repeats, max_seconds, warmup=3):
    """Per-call wall times [s] of ``fn(i, visit)`` cycling through the visits."""
    n = len(visits)
    for i in range(min(warmup, repeats)):
        fn(i, visits[i % n])
    out = []
    t_end = time.perf_counter() + max_seconds
    for i in range(repeats):
        v = visits[i % n]
        t0 = time.perf_counter_ns()
        fn(i, v)
        out.append(time.perf_counter_ns() - t0)
        if time.perf_counter() > t_end and len(out) >= 5:
            break
    return np.array(out) * 1e-9


def stats(t):
    return {"n": int(t.size), "median_ms": float(np.median(t) * 1e3), "p99_ms": float(np.percentile(t, 99) * 1e3)}


def bench_variant(propose, step_filter, controller, visits, repeats, max_seconds):
    """forward / check / step timings of one (runner, filter) pair."""
    props = [np.asarray(propose(x, p), dtype=float) for x, p, _ in visits]
    controller.reset(visits[0][2])  # an episode; each timed step then sets the candidate stored at its state

    def forward(i, v):
        propose(v[0], v[1])

    def check(i, v):
        step_filter(v[0], v[2], props[i % len(visits)], v[1])

    def step(i, v):
        controller.candidate = v[2]  # the filter's candidate at this state (reset() would copy and validate)
        controller(v[0], v[1])

    return {"forward": stats(timed(forward, visits, repeats, max_seconds)),
            "check": stats(timed(check, visits, repeats, max_seconds)),
            "step": stats(timed(step, visits, repeats, max_seconds))}


def run_system(name, args, workdir):
    s = systems.make(name)
    d = design.get(s, log=lambda m: print(f"  design: {m}", flush=True))
    t0 = time.time()
    visits, warm_t, cold_t, tries = expert_states(s, d, args.starts, args.steps, args.seed, args.quad_scale)
    print(f"  {name}: {len(visits)} closed-loop states from {len(cold_t)} feasible starts ({tries} tried), "
          f"{time.time() - t0:.1f} s", flush=True)
    t0 = time.time()
    cf = deploy.compile_filter(s, d, codegen=not args.no_codegen)
    compile_s = time.time() - t0
    print(f"  {name}: {cf} ready in {compile_s:.1f} s", flush=True)
    np_filter = SafetyFilter(s, d)
    out = {"expert_warm": stats(warm_t), "expert_cold": stats(cold_t), "n_states": len(visits),
           "filter": "C (gcc -O2)" if cf.compiled else "SX virtual machine", "filter_build_s": compile_s,
           "policies": {}}
    for kind in args.policies:
        torch.manual_seed(0)
        net_kind, config = POLICIES[kind]
        pol = Policy(policies.make(net_kind, s, K_delta=d.K_delta, **config), s, d.K_delta)
        res = {"n_parameters": pol.net.n_parameters()}
        eager_ctrl = SafeController(SafetyFilter(s, d), pol.decisions)  # a filter of its own: it keeps an episode
        res["eager"] = bench_variant(pol.decisions, np_filter.select, eager_ctrl, visits, args.repeats,
                                     args.max_seconds)
        ts = deploy.TorchScriptPolicy(deploy.export_torchscript(pol, workdir / f"{name}-{kind}.pt"), system=s)
        res["torchscript"] = bench_variant(ts, cf.raw, deploy.DeployedController(cf, ts), visits, args.repeats,
                                           args.max_seconds)
        if deploy.onnx_available():
            ox = deploy.OnnxPolicy(deploy.export_onnx(pol, workdir / f"{name}-{kind}.onnx"), system=s, threads=1)
            res["onnx"] = bench_variant(ox, cf.raw, deploy.DeployedController(cf, ox), visits, args.repeats,
                                        args.max_seconds)
        exp_med = out["expert_warm"]["median_ms"]
        for v in ("eager", "torchscript", "onnx"):
            if v in res:
                res[v]["speedup_vs_expert_median"] = exp_med / res[v]["step"]["median_ms"]
        out["policies"][kind] = res
        print(f"  {name}/{kind}: " + ", ".join(f"{v} {res[v]['step']['median_ms']:.3f} ms"
                                              for v in ("eager", "torchscript", "onnx") if v in res), flush=True)
    return out


def table(results, quick):
    lines = []
    if quick:
        lines.append("**QUICK SMOKE TEST (--quick): few repeats, not a measurement.**\n")
    lines += [("| system | expert solve, warm [ms] median / p99 | policy | variant | forward [ms] median / p99 | "
               "check [ms] median / p99 | safe step [ms] median / p99 | speed-up vs expert (median) | goals |"),
              "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        e = r["expert_warm"]
        for kind, res in r["policies"].items():
            for v in ("eager", "torchscript", "onnx"):
                if v not in res:
                    continue
                q = res[v]
                sp = q["speedup_vs_expert_median"]
                goals = [f"x100: {'yes' if sp >= GOAL_SPEEDUP else 'no'}"]
                if name == "quadcopter":
                    goals.append(f"<=0.2 ms: {'yes' if q['step']['median_ms'] <= GOAL_QUAD_MS else 'no'}")
                lines.append(
                    f"| {name} | {e['median_ms']:.2f} / {e['p99_ms']:.2f} | {kind} | {v} | "
                    f"{q['forward']['median_ms']:.3f} / {q['forward']['p99_ms']:.3f} | "
                    f"{q['check']['median_ms']:.3f} / {q['check']['p99_ms']:.3f} | "
                    f"{q['step']['median_ms']:.3f} / {q['step']['p99_ms']:.3f} | {sp:.{0 if sp >= 10 else 2}f}x | "
                    f"{', '.join(goals)} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="*", default=list(SYSTEMS), choices=SYSTEMS)
    ap.add_argument("--policies", nargs="*", default=list(POLICIES), choices=list(POLICIES))
    ap.add_argument("--repeats", type=int, default=1000, help="timed calls per measurement (at most)")
    ap.add_argument("--max-seconds", type=float, default=3.0, help="time cap per measurement (at least 5 calls)")
    ap.add_argument("--starts", type=int, default=3, help="feasible initial states per system")
    ap.add_argument("--steps", type=int, default=10, help="expert closed-loop steps per start")
    ap.add_argument("--quad-scale", type=float, default=0.3,
                    help="quadcopter: sample starts from the operating box scaled by this factor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-codegen", action="store_true", help="use the SX virtual machine instead of C code")
    ap.add_argument("--quick", action="store_true", help="smoke test: 1 start, 3 steps, 20 repeats, 0.5 s caps")
    args = ap.parse_args()
    if args.quick:
        args.starts, args.steps, args.repeats, args.max_seconds = 1, 3, 20, 0.5
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    t0 = time.time()
    results = {}
    with tempfile.TemporaryDirectory(prefix="seqampc-online-") as tmp:
        for name in args.systems:
            results[name] = run_system(name, args, Path(tmp))
    extra = []
    for name, r in results.items():
        extra.append(f"{name}: {r['n_states']} states, safety step {r['filter']} (built in {r['filter_build_s']:.1f} s; "
                     f"cached afterwards), cold expert solve median {r['expert_cold']['median_ms']:.2f} ms.")
    try:
        import onnxruntime

        ort = f"onnxruntime {onnxruntime.__version__}"
    except ImportError:
        ort = "onnxruntime not installed (no onnx rows)"
    runtime = {"onnxruntime": ort, "c_compiler": deploy.find_compiler(), "torch_threads": torch.get_num_threads()}
    text = (table(results, args.quick) + "\n\n" + "\n".join(f"- {e}" for e in extra) +
            f"\n\nUntrained networks of the default architectures (timing only; rnn: the paper's Seq-AMPC, "
            f"rnn-stacked: the stacked one). One thread everywhere "
            f"(torch.set_num_threads(1), {ort} with 1 intra-op thread, BLAS pinned). Expert: warm-started solver "
            f"call along its closed loop; speed-up = median warm expert solve / median safe step. Goals of the "
            f"issue: safe step >= {GOAL_SPEEDUP:.0f}x faster than the expert, <= {GOAL_QUAD_MS} ms on the "
            f"quadcopter. Wall time {time.time() - t0:.0f} s, seed {args.seed}.\n")
    print(text)
    md, js = write_results("online_step", text, {"results": results, "quick": args.quick, "seed": args.seed,
                                                 "args": vars(args), "runtime": runtime})
    print(f"wrote {md} and {js}")


if __name__ == "__main__":
    main()
