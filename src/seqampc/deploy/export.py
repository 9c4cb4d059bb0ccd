"""Policy export (TorchScript, ONNX) and single-state runners with preallocated buffers.

* :func:`export_torchscript` traces the network's physical-unit output ``net.target(x, p) [1, N, nu]`` and saves
  it with the metadata a runner needs (``_extra_files["seqampc.json"]``); :class:`TorchScriptPolicy` runs it.
* :func:`export_onnx` exports the same graph to ONNX (metadata in the model's ``metadata_props``) and
  :class:`OnnxPolicy` runs it with ONNX Runtime on one intra-op thread, through an I/O binding on preallocated
  float32 arrays. Needs the ``deploy`` extra (``onnx`` for the export, ``onnxruntime`` for the runner). The
  default exporter is PyTorch's TorchScript-based one (``dynamo=False``: only needs ``onnx``); ``dynamo=True``
  uses the ``torch.export``-based exporter, which additionally needs ``onnxscript``.

Every runner maps ONE state to the decision sequence ``V [N, nu]`` (float64), exactly what
:meth:`seqampc.policies.Policy.decisions` returns for it (to float32 round-off): for target ``"v"`` the network
output itself, for target ``"u"`` the ``V`` of the nominal rollout ``u_k = K_delta x_k + v_k``.

Both exports trace :meth:`seqampc.policies.RNNPolicy.forward`, so a Seq-AMPC of the paper topology is exported in
its hoisted form: the encoder and the input projection ``W_ih e`` once, then one ``hidden x hidden`` product per
horizon step, the head once over all steps (``benchmarks/results/online_step.md``, rows ``rnn`` and
``rnn-stacked``).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["EagerPolicy", "OnnxPolicy", "TorchScriptPolicy", "export_onnx", "export_torchscript", "onnx_available"]

_META_KEY = "seqampc"


def onnx_available() -> bool:
    """Whether ``onnx`` (export) and ``onnxruntime`` (runner) are importable."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def _metadata(policy) -> dict:
    s = policy.system
    return {"format": "seqampc-policy-export", "format_version": 1, "kind": policy.kind, "target": policy.target,
            "system": s.name, "system_hash": s.config_hash(), "system_config": s.config_dict(), "nx": s.nx,
            "nu": s.nu, "n_p": s.n_p, "N": s.N, "K_delta": np.asarray(policy.K_delta, dtype=float).tolist()}


def _module(policy):
    """``(x [1, nx], p [1, n_p]) -> net.target(x, p) [1, N, nu]`` (only ``x`` for systems without scenarios)."""
    import torch

    net = policy.net

    class _Target(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, x, p):
            return self.net.target(x, p)

    class _TargetNoP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, x):
            return self.net.target(x, None)

    mod = _Target() if policy.system.n_p else _TargetNoP()
    return mod.eval()


def _example(policy):
    import torch

    s = policy.system
    dev = policy.device
    x = torch.zeros(1, s.nx, device=dev)
    return (x, torch.zeros(1, s.n_p, device=dev)) if s.n_p else (x,)


def export_torchscript(policy, path) -> Path:
    """Trace ``policy`` (a :class:`seqampc.policies.Policy`) for one state and save it to ``path`` (``.pt``)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mod = _module(policy)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.trace is deprecated in favour of export
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # model constants (torch.as_tensor) are constants
        with torch.no_grad():
            traced = torch.jit.trace(mod, _example(policy), check_trace=False)
        torch.jit.save(traced, str(path), _extra_files={f"{_META_KEY}.json": json.dumps(_metadata(policy))})
    return path


def export_onnx(policy, path, dynamo: bool = False, opset: int = 17) -> Path:
    """Export ``policy`` for one state (batch 1, float32) to ONNX at ``path``.

    ``dynamo=False`` (default) uses PyTorch's TorchScript-based exporter (needs ``onnx``); ``dynamo=True`` the
    ``torch.export``-based one (needs ``onnxscript`` too). The runner metadata goes into ``metadata_props``.
    """
    import torch

    try:
        import onnx
    except ImportError:
        raise SeqampcError("ONNX export needs the `onnx` package: pip install 'seqampc[deploy]'") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mod = _module(policy)
    names = ["x", "p"] if policy.system.n_p else ["x"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript-based exporter is deprecated
        warnings.simplefilter("ignore", UserWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        with torch.no_grad():
            if dynamo:
                try:
                    import onnxscript  # noqa: F401
                except ImportError:
                    raise SeqampcError("dynamo=True needs the `onnxscript` package") from None
                prog = torch.onnx.export(mod, _example(policy), dynamo=True, input_names=names,
                                         output_names=["V"], verbose=False)
                prog.save(str(path))
            else:
                torch.onnx.export(mod, _example(policy), str(path), dynamo=False, input_names=names,
                                  output_names=["V"], opset_version=opset)
    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = _META_KEY, json.dumps(_metadata(policy))
    onnx.save(model, str(path))
    return path


# --------------------------------------------------------------------------------------------------------------
# runners
# --------------------------------------------------------------------------------------------------------------
class _Runner:
    """Shared part of the single-state runners: metadata, scenario handling and the target-``u`` conversion."""

    def __init__(self, meta: dict, system=None) -> None:
        if meta.get("format") != "seqampc-policy-export":
            raise SeqampcError("not a seqampc policy export (no seqampc metadata)")
        self.meta = meta
        self.kind, self.target = meta["kind"], meta["target"]
        self.nx, self.nu, self.n_p, self.N = meta["nx"], meta["nu"], meta["n_p"], meta["N"]
        self.K_delta = np.asarray(meta["K_delta"], dtype=float)
        if system is not None:
            from seqampc.utils.identity import require_same

            require_same("policy export", {"system": system.name, "system_hash": system.config_hash()},
                         {"system": meta["system"], "system_hash": meta["system_hash"]}, "the exported policy",
                         "load it with the system config it was exported for")
        self.system = system
        if self.target == "u" and system is None:
            from seqampc import systems

            self.system = systems.from_config(meta["system_config"])
        self._x = np.zeros((1, self.nx), dtype=np.float32)
        self._p = np.zeros((1, self.n_p), dtype=np.float32)

    def _load_inputs(self, x, p) -> None:
        self._x[0] = x
        if self.n_p:
            if p is None:
                raise SeqampcError(f"this policy needs scenario parameters p of shape ({self.n_p},)")
            self._p[0] = p

    def _decisions(self, T: np.ndarray, x, p) -> np.ndarray:
        """``V [N, nu]`` (float64) from the network output ``T [N, nu]`` (for target ``"u"`` along the nominal
        rollout, :meth:`seqampc.design.tube.TubeProblem.gain_rollout`, as :meth:`Policy.predict_rollout`)."""
        if self.target == "v":
            return T.astype(np.float64)
        from seqampc.design.tube import NumpyAlgebra, TubeProblem

        la, K = NumpyAlgebra(self.system), self.K_delta
        pp = np.asarray(p, dtype=float) if self.n_p else None
        with np.errstate(all="ignore"):
            xs, us = TubeProblem.gain_rollout(la, K, np.asarray(x, dtype=float), list(T.astype(np.float64)), pp,
                                              target="u")
            return np.stack([TubeProblem.gain_decision(la, K, xk, uk) for xk, uk in zip(xs, us)])


class TorchScriptPolicy(_Runner):
    """Runs a :func:`export_torchscript` file: ``runner(x [nx], p [n_p] | None) -> V [N, nu]`` (float64).

    Call ``torch.set_num_threads(1)`` yourself for single-core timings.
    """

    def __init__(self, path, system=None) -> None:
        import torch

        extra = {f"{_META_KEY}.json": ""}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
        self.module.eval()
        super().__init__(json.loads(extra[f"{_META_KEY}.json"]), system)
        self._torch = torch
        self._xt = torch.from_numpy(self._x)  # share memory with the float32 input buffers
        self._pt = torch.from_numpy(self._p)
        self._args = (self._xt, self._pt) if self.n_p else (self._xt,)

    def __call__(self, x, p=None) -> np.ndarray:
        self._load_inputs(x, p)
        with self._torch.inference_mode():
            out = self.module(*self._args)
        return self._decisions(out.numpy()[0], x, p)


class OnnxPolicy(_Runner):
    """Runs a :func:`export_onnx` file with ONNX Runtime (CPU, ``threads`` intra-op threads, default 1):
    ``runner(x [nx], p [n_p] | None) -> V [N, nu]`` (float64), bound to preallocated float32 buffers."""

    def __init__(self, path, system=None, threads: int = 1) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise SeqampcError("OnnxPolicy needs onnxruntime: pip install 'seqampc[deploy]'") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        if int(threads) == 1:
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(os.fspath(path), opts, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map.get(_META_KEY)
        if meta is None:
            raise SeqampcError(f"{path} has no seqampc metadata; export it with seqampc.deploy.export_onnx")
        super().__init__(json.loads(meta), system)
        self._out = np.zeros((1, self.N, self.nu), dtype=np.float32)
        self._binding = self.session.io_binding()
        ov = ort.OrtValue.ortvalue_from_numpy
        self._ort_values = [ov(self._x), ov(self._p), ov(self._out)]  # keep alive: they share the arrays' memory
        self._binding.bind_ortvalue_input("x", self._ort_values[0])
        if self.n_p:
            self._binding.bind_ortvalue_input("p", self._ort_values[1])
        self._binding.bind_ortvalue_output("V", self._ort_values[2])

    def __call__(self, x, p=None) -> np.ndarray:
        self._load_inputs(x, p)
        self.session.run_with_iobinding(self._binding)
        return self._decisions(self._out[0], x, p)


class EagerPolicy:
    """The reference path: ``policy.decisions(x, p)`` (eager PyTorch through :class:`seqampc.policies.Policy`)."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.N, self.nu = policy.system.N, policy.system.nu

    def __call__(self, x, p=None) -> np.ndarray:
        return self.policy.decisions(x, p)
