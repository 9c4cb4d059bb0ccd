"""The feasibility-aware part of the training loss: hinge penalties on the nominal rollout of the predicted
decisions through the one robust OCP, :class:`seqampc.design.tube.TubeProblem`, on PyTorch tensors
(:class:`~seqampc.design.tube.TorchAlgebra`), so the penalty is differentiable and uses the same formulas as the
expert and the admissibility check.

For a batch of states ``x_0``, scenarios ``p`` and predictions ``T`` (physical units; decisions ``V`` or, for a
policy with target ``"u"``, applied inputs ``U``, turned into decisions along the rollout with
:meth:`TubeProblem.decision`), the rollout ``u_k = K_delta x_k + v_k``, ``x_{k+1} = f(x_k, u_k, p)`` gives
(``s_j``: the system's ``constraint_scales()``, ``m``: ``feasibility_margin``):

* **stage** ``mean_{b,k,j} relu((g_j(x_k, u_k, p) + t_kj) / s_j + m)``: the tightened stage constraints,
  relative to each constraint's size, with a margin of ``m`` scales;
* **terminal**, ellipsoid: ``mean_b relu(V_f(x_N) / level - (1 - m))`` (``V_f = ||x_N - x_ref||_P^2``, level the
  tightened terminal level); safe stop: ``mean_{b,j,i} relu((g_i(z_j, K_f(z_j), p) + t_term,i) / s_i + m)`` over
  the braking rollout ``z_0 = x_N .. z_M`` plus ``mean |h(z_M)|`` (the rest equalities, in their own units);
* **cost** ``mean_b (J(T) - J(label)) / J(label)``: the MPC cost of the proposal relative to that of the expert's
  label, both rolled out the same way (value-aware; the label's cost carries no gradient).

The training loss is ``imitation + feasibility_weight * stage + terminal_weight * terminal + cost_weight *
cost`` (:mod:`seqampc.training.loop`). A non-finite rollout gives a non-finite penalty (as it would an infinite
check value): keep the learning rate small enough for the network's proposals to stay finite.

:meth:`FeasibilityPenalty.parts` also returns, without gradient, which proposals' nominal rollouts satisfy the
tightened stage constraints and the terminal set within :data:`~seqampc.expert.feasibility.CONSTRAINT_TOL`
(margin 0; with ``project``, the default, after clipping the inputs to the tightened input box as the safety
wrapper and the open-loop evaluation do): the admissibility check's verdict in the training dtype, reported per
epoch on the validation split. (The penalties themselves use the unclipped rollout, so that an input beyond
its bound has a gradient.)
"""

from __future__ import annotations

import numpy as np

from seqampc.design.tube import TorchAlgebra, TubeProblem

__all__ = ["PARTS", "FeasibilityPenalty"]

PARTS = ("stage", "terminal", "cost")
"""The penalty components, in the order of their weights (``feasibility_weight``, ``terminal_weight``,
``cost_weight``)."""


class FeasibilityPenalty:
    """The penalty of ``system`` and ``design`` for a policy predicting ``target`` ("v" or "u").

    Args:
        weights: ``(feasibility_weight, terminal_weight, cost_weight)``, each ``>= 0``.
        margin: ``feasibility_margin`` in ``[0, 1)``.
        problem: the :class:`TubeProblem` (default: the design's own, :meth:`TubeProblem.default`).
        project: judge the ``"feasible"`` proxy on the rollout with inputs clipped to the tightened box.
    """

    def __init__(self, system, design, target: str, weights, margin: float = 0.0,
                 problem: TubeProblem | None = None, project: bool = True) -> None:
        from seqampc.expert.feasibility import CONSTRAINT_TOL

        self.tp = problem if problem is not None else TubeProblem.default(system, design)
        self.system, self.target = system, target
        self.weights = dict(zip(PARTS, (float(w) for w in weights)))
        self.margin = float(margin)
        self.la = TorchAlgebra(system)
        self.scales = np.asarray(system.constraint_scales(), dtype=float)
        self.tol = CONSTRAINT_TOL
        self.bounds = self.tp.input_bounds() if project else None
        self._cache: dict = {}

    def _consts(self, like):
        """The problem's arrays as tensors on ``like``'s dtype and device (cached)."""
        import torch

        key = (like.dtype, like.device)
        if key not in self._cache:
            t = lambda a: torch.as_tensor(np.array(a, dtype=float), dtype=like.dtype, device=like.device)
            self._cache[key] = (t(self.tp.stage_tightening), t(self.tp.terminal_tightening), t(self.scales))
        return self._cache[key]

    def _p(self, x0, p):
        return p if self.system.n_p else x0.new_zeros(x0.shape[:-1] + (0,))

    def rollout(self, x0, T, p, bounds=None):
        """Nominal rollout of the predictions ``T [B, N, nu]`` (physical units) from ``x0 [B, nx]`` -> ``(xs
        [N+1], us [N])`` lists of ``[B, nx]`` / ``[B, nu]`` tensors (:meth:`TubeProblem.applied_input`; with
        ``bounds``, the inputs clipped to them stage by stage)."""
        la, tp = self.la, self.tp
        p = self._p(x0, p)
        xs, us = [x0], []
        for k in range(tp.N):
            v = T[..., k, :] if self.target == "v" else tp.decision(la, xs[-1], T[..., k, :])
            us.append(tp.applied_input(la, xs[-1], v, k, bounds))
            xs.append(la.step(xs[-1], us[-1], p))
        return xs, us

    def _cost(self, xs, us, p):
        tp, la = self.tp, self.la
        return tp.cost([tp.stage_cost(la, x, u, p) for x, u in zip(xs[:-1], us)], tp.terminal_value(la, xs[-1], p))

    def _terminal(self, xN, p, term, scales):
        """``(hinge [B, ...], violation [B])`` of the terminal set at ``xN``."""
        import torch

        tp, la = self.tp, self.la
        if tp.terminal == "ellipsoid":
            val = tp.terminal_value(la, xN, p)
            return torch.relu(val / tp.terminal_level - (1 - self.margin)), \
                val - tp.terminal_level - self.tol * max(1.0, tp.terminal_level)
        zs, uzs = tp.braking(la, xN, p)
        gz = torch.stack([la.g(z, uz, p) + term for z, uz in zip(zs, uzs)], dim=-2)  # [B, M+1, n_g]
        hinge = torch.relu(gz / scales + self.margin).flatten(1)
        viol = gz.flatten(1).amax(dim=-1) - self.tol
        hz = la.h(zs[-1], p)
        if hz.shape[-1]:
            hinge = torch.cat([hinge, hz.abs()], dim=-1)
            viol = torch.maximum(viol, hz.abs().amax(dim=-1) - self.tol)
        return hinge, viol

    def parts(self, x0, T, p, label=None) -> dict:
        """``{"stage", "terminal", "cost"}`` (scalar tensors, differentiable in ``T``; "cost" only with ``label``,
        the expert's stored target ``[B, N, nu]``) and ``"feasible"`` (``[B]`` bool, no gradient)."""
        import torch

        tight, term, scales = self._consts(x0)
        p = self._p(x0, p)
        xs, us = self.rollout(x0, T, p)
        g = self._stage(xs, us, p, tight)
        t_hinge, t_viol = self._terminal(xs[-1], p, term, scales)
        out = {"stage": torch.relu(g / scales + self.margin).mean(), "terminal": t_hinge.mean()}
        if label is not None:
            with torch.no_grad():
                J_label = self._cost(*self.rollout(x0, label, p), p)
            out["cost"] = ((self._cost(xs, us, p) - J_label) / J_label.clamp_min(1e-12)).mean()
        with torch.no_grad():
            if self.bounds is not None:
                xs, us = self.rollout(x0, T, p, self.bounds)
                g, t_viol = self._stage(xs, us, p, tight), self._terminal(xs[-1], p, term, scales)[1]
            g = torch.where(torch.isnan(g), torch.full_like(g, float("inf")), g)
            ok = (g.flatten(1).amax(dim=-1) <= self.tol) & (t_viol <= 0)
            out["feasible"] = ok & torch.isfinite(xs[-1]).all(dim=-1)
        return out

    def _stage(self, xs, us, p, tight):
        """Tightened stage constraint values ``g(x_k, u_k, p) + t_k`` ``[B, N, n_g]``."""
        import torch

        return torch.stack([self.la.g(x, u, p) for x, u in zip(xs[:-1], us)], dim=-2) + tight

    def loss(self, parts: dict):
        """``sum_c weight_c * parts[c]`` over the components with a positive weight."""
        total = 0.0
        for name, w in self.weights.items():
            if w > 0:
                total = total + w * parts[name]
        return total

    @property
    def needs_cost(self) -> bool:
        return self.weights["cost"] > 0
