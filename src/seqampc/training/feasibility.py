"""The feasibility-aware part of the training loss: hinge penalties on the nominal rollout of the predicted
decisions through the one robust OCP, :class:`seqampc.design.tube.TubeProblem`, on PyTorch tensors
(:class:`~seqampc.design.tube.TorchAlgebra`), so the penalty is differentiable and uses the same formulas as the
expert and the admissibility check.

For a batch of states ``x_0``, scenarios ``p`` and predictions ``T`` (physical units; decisions ``V`` or, for a
policy with target ``"u"``, the applied inputs themselves), the rollout (:meth:`TubeProblem.rollout`: ``u_k =
K_delta x_k + v_k``, ``x_{k+1} = f(x_k, u_k, p)``) gives, from the problem's row groups (:meth:`TubeProblem.hinge`
of each hard group's :meth:`~TubeProblem.violation`; ``s_j``: the system's ``constraint_scales()``, ``m``:
``feasibility_margin``):

* **stage** ``mean_{b,k,j} relu((g_j(x_k, u_k, p) + t_kj) / s_j + m)``: the tightened stage constraints,
  relative to each constraint's size, with a margin of ``m`` scales (with input-rate rows, those too, relative
  to ``Delta``; soft rows enter the cost instead);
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


class _ConstAlgebra(TorchAlgebra):
    """:class:`TorchAlgebra` whose problem constants (the row groups' right-hand sides and scales) are converted
    to tensors once per dtype and device."""

    def __init__(self, system) -> None:
        super().__init__(system)
        self._cache: dict = {}

    def const(self, a, like):
        if not isinstance(a, np.ndarray):
            return super().const(a, like)
        key = (a.__array_interface__["data"][0], a.shape, a.strides, like.dtype, str(like.device))
        if key not in self._cache:
            self._cache[key] = (a, super().const(a, like))  # keeps ``a`` alive: its address stays its own
        return self._cache[key][1]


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
        self.la = _ConstAlgebra(system)
        self.tol = CONSTRAINT_TOL
        self.bounds = self.tp.input_bounds() if project else None

    def _p(self, x0, p):
        return p if self.system.n_p else x0.new_zeros(x0.shape[:-1] + (0,))

    def rollout(self, x0, T, p, bounds=None):
        """Nominal rollout of the predictions ``T [B, N, nu]`` (physical units) from ``x0 [B, nx]`` -> ``(xs
        [N+1], us [N])`` lists of ``[B, nx]`` / ``[B, nu]`` tensors (:meth:`TubeProblem.rollout` with this
        policy's target; with ``bounds``, the inputs clipped to them stage by stage)."""
        return self.tp.rollout(self.la, x0, [T[..., k, :] for k in range(self.tp.N)], self._p(x0, p), bounds,
                               self.target)

    def _stage(self, xs, us, p, u_prev=None):
        """The hard stage groups' ``(hinge, violation)`` ``[B, N, n]`` and the soft groups' penalties (a list)."""
        tp, la = self.tp, self.la
        prev = tp.previous_inputs(us, u_prev) if tp.has_rate else [None] * len(us)
        hinges, viols, pens = [], [], []
        for k, (x, u) in enumerate(zip(xs[:-1], us)):
            hk, vk = [], []
            for grp, expr in tp.stage_rows(la, x, u, p, prev[k]):
                v = tp.violation(la, grp, expr, k)
                if grp.soft:
                    pens.append(tp.penalty(la, grp, v))
                    continue
                hk.append(tp.hinge(la, grp, expr, v, self.margin))
                vk.append(v)
            hinges.append(hk[0] if len(hk) == 1 else la.cat(hk))
            viols.append(vk[0] if len(vk) == 1 else la.cat(vk))
        import torch

        return torch.stack(hinges, dim=-2), torch.stack(viols, dim=-2), pens

    def _cost(self, xs, us, p, u_prev=None):
        tp, la = self.tp, self.la
        pens = self._stage(xs, us, p, u_prev)[2] if any(g.soft for g in tp.stage_groups) else ()
        return tp.cost([tp.stage_cost(la, x, u, p) for x, u in zip(xs[:-1], us)], tp.terminal_value(la, xs[-1], p),
                       pens)

    def _terminal(self, xN, p):
        """``(hinge [B, n], ok [B])`` of the terminal groups at ``xN`` (the rows of a group stacked in order)."""
        import torch

        tp, la = self.tp, self.la
        hinge = {g.name: [] for g in tp.terminal_groups}
        ok = None
        for grp, expr, _ in tp.terminal_rows(la, xN, p):
            v = tp.violation(la, grp, expr)
            hinge[grp.name].append(tp.hinge(la, grp, expr, v, self.margin))
            if v.dim() > 1 and v.shape[-1] == 0:
                continue  # no rows (a stop set without rest equalities)
            good = (v <= self.tol * grp.tol_scale) if v.dim() == 1 else (v.amax(dim=-1) <= self.tol * grp.tol_scale)
            ok = good if ok is None else ok & good
        parts = [torch.stack(h, dim=-2).flatten(1) if h[0].dim() > 1 else h[0][..., None]
                 for h in hinge.values() if h and h[0].shape[-1:] != (0,)]
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0], ok

    def parts(self, x0, T, p, label=None, u_prev=None) -> dict:
        """``{"stage", "terminal", "cost"}`` (scalar tensors, differentiable in ``T``; "cost" only with ``label``,
        the expert's stored target ``[B, N, nu]``) and ``"feasible"`` (``[B]`` bool, no gradient). ``u_prev
        [B, nu]``: the previously applied inputs of the rate rows (None: no rate row at stage 0)."""
        import torch

        p = self._p(x0, p)
        xs, us = self.rollout(x0, T, p)
        hinge, _, _ = self._stage(xs, us, p, u_prev)
        t_hinge, _ = self._terminal(xs[-1], p)
        out = {"stage": hinge.mean(), "terminal": t_hinge.mean()}
        if label is not None:
            with torch.no_grad():
                J_label = self._cost(*self.rollout(x0, label, p), p, u_prev)
            out["cost"] = ((self._cost(xs, us, p, u_prev) - J_label) / J_label.clamp_min(1e-12)).mean()
        with torch.no_grad():
            if self.bounds is not None:
                xs, us = self.rollout(x0, T, p, self.bounds)
            g = self._stage(xs, us, p, u_prev)[1]
            t_ok = self._terminal(xs[-1], p)[1]
            g = torch.where(torch.isnan(g), torch.full_like(g, float("inf")), g)
            ok = (g.flatten(1).amax(dim=-1) <= self.tol) & t_ok
            out["feasible"] = ok & torch.isfinite(xs[-1]).all(dim=-1)
        return out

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
