"""Deployment path of one safe control step: compiled safety filter, exported policy, deployed controller.

>>> from seqampc import systems, design, policies, deploy
>>> s = systems.make("quadcopter"); d = design.get(s)                       # doctest: +SKIP
>>> filt = deploy.compile_filter(s, d)              # C code via gcc, cached; SX VM without a compiler
>>> pol = policies.load("runs/quad-rnn")                                    # doctest: +SKIP
>>> deploy.export_onnx(pol, "quad-rnn.onnx")                                # doctest: +SKIP
>>> ctrl = deploy.DeployedController(filt, deploy.OnnxPolicy("quad-rnn.onnx"))   # doctest: +SKIP
>>> ctrl.reset(V_init); u = ctrl(x)                                         # doctest: +SKIP

* :mod:`seqampc.deploy.filter` -- :func:`compile_filter`, :class:`CompiledFilter` (``reset`` / ``step``; it keeps
  the candidate and the cost gate's memory), :func:`build_safe_step` (``safe_step(x, p, V_candidate, V_proposal,
  memory) -> (u, V_next, accepted, state_ok, terminal_ok, cheaper, candidate_ok, X, proposal_cost, candidate_cost,
  cost, stage_cost, memory_next)``, the same decisions as :class:`seqampc.safety.SafetyFilter`).
* :mod:`seqampc.deploy.export` -- :func:`export_torchscript` / :class:`TorchScriptPolicy`, :func:`export_onnx` /
  :class:`OnnxPolicy` (``pip install 'seqampc[deploy]'``).
* :mod:`seqampc.deploy.controller` -- :class:`DeployedController` (``reset`` / ``__call__``:
  :class:`seqampc.safety.SafeController`'s loop on the compiled filter).
"""

from seqampc.deploy.controller import DeployedController
from seqampc.deploy.export import (
    EagerPolicy,
    OnnxPolicy,
    TorchScriptPolicy,
    export_onnx,
    export_torchscript,
    onnx_available,
)
from seqampc.deploy.filter import (
    OUTPUTS,
    CompiledFilter,
    build_safe_step,
    compile_filter,
    deploy_cache_dir,
    find_compiler,
)

__all__ = ["OUTPUTS", "CompiledFilter", "DeployedController", "EagerPolicy", "OnnxPolicy", "TorchScriptPolicy",
           "build_safe_step", "compile_filter", "deploy_cache_dir", "export_onnx", "export_torchscript",
           "find_compiler", "onnx_available"]
