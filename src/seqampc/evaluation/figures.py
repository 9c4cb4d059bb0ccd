"""Paper-style figures of an evaluation: learning curves and a naive-vs-safe closed-loop trajectory.

Both functions draw with matplotlib's Agg canvas on a private :class:`~matplotlib.figure.Figure` (no pyplot
state, no display needed) and return the path of the written PNG.

* :func:`learning_curves`: train (dashed) and validation (solid) loss of several policies on one log-y axes,
  the best epoch of each marked (the paper's learning-curve figure).
* :func:`trajectory_figure`: one example rollout of ``rollouts.npz`` (written by ``seqampc evaluate``), laid out
  from the system's own labels, units, sizes and constraints (no per-system code). Any system: on the left the
  states over time, one panel per unit; on the right the largest constraint value ``max_i g_i(x_k, u_k)``
  (zero line) and the inputs, one panel per unit. Systems with an ``arena`` and obstacles (the vehicles): the
  arena on the left (obstacles with their safety radius, start, target, both paths), on the right the
  clearance to the nearest obstacle, every bounded state other than the position, and every input. The naive
  rollout is orange (faint after its first violation), the safe, wrapped one blue; each constraint that bounds a
  single variable (found by :func:`single_variable_bounds` from ``g`` itself) is a grey dashed line on that
  variable's panel; the red cross at the naive's first violation is named by the violated constraint's label
  and sits on the panel of the quantity it bounds (a constraint on several variables: the clearance or the
  ``max g`` panel). Time steps in which the wrapper applied the safe candidate are shaded grey; the legend
  sits below the panels.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["NAIVE_COLOR", "SAFE_COLOR", "build_trajectory_figure", "learning_curves", "load_rollouts",
           "single_variable_bounds", "trajectory_caption", "trajectory_figure"]

NAIVE_COLOR = "tab:orange"
SAFE_COLOR = "tab:blue"
VIOLATION_COLOR = "red"
_CANDIDATE_SHADE = {"color": "0.85", "alpha": 0.6, "lw": 0}

_ROLLOUT_KEYS = ("t", "naive_X", "naive_U", "wrapped_X", "wrapped_U")


def _figure(figsize, dpi=150):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out_png) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    return out


# --------------------------------------------------------------------------------------------------------------
# learning curves
# --------------------------------------------------------------------------------------------------------------
def _best_epoch(rows: list[dict]) -> int | None:
    vals = [(r["val_loss"], r["epoch"]) for r in rows if np.isfinite(r.get("val_loss", np.nan))]
    return min(vals)[1] if vals else None


def learning_curves(curve_sets: list[tuple[str, list[dict]]], out_png, title: str = "", *,
                    best_epochs: list[int | None] | None = None) -> Path:
    """Train and validation loss over epochs of several policies on one log-y axes.

    Args:
        curve_sets: ``[(label, rows), ...]``; ``rows`` as in a run's ``curves.json`` (dicts with ``epoch``,
            ``train_loss``, ``val_loss``, ...). One colour per set: validation solid, training dashed.
        out_png: output path (parent folders are created).
        title: axes title.
        best_epochs: the best (restored) epoch of each set, e.g. ``training.best_epoch`` of ``metrics.json``;
            ``None`` (or a ``None`` entry) marks the epoch of the smallest validation loss.

    Returns:
        ``out_png`` as a :class:`~pathlib.Path`.
    """
    if not curve_sets:
        raise SeqampcError("learning_curves needs at least one (label, rows) curve set")
    if best_epochs is not None and len(best_epochs) != len(curve_sets):
        raise SeqampcError(f"best_epochs has {len(best_epochs)} entries for {len(curve_sets)} curve sets")
    fig = _figure((5.2, 3.4))
    ax = fig.add_subplot(1, 1, 1)
    for i, (label, rows) in enumerate(curve_sets):
        if not rows:
            raise SeqampcError(f"learning curve {label!r} has no rows; is its curves.json empty?")
        try:
            ep = np.array([r["epoch"] for r in rows], dtype=float)
            tr = np.array([r["train_loss"] for r in rows], dtype=float)
            va = np.array([r["val_loss"] for r in rows], dtype=float)
        except KeyError as exc:
            raise SeqampcError(f"learning curve {label!r}: rows need 'epoch', 'train_loss' and 'val_loss' "
                               f"(missing {exc}); pass the rows of a run's curves.json") from None
        c = f"C{i}"
        ax.semilogy(ep, va, color=c, lw=1.4, label=f"{label} validation")
        ax.semilogy(ep, tr, color=c, lw=1.0, ls="--", alpha=0.8, label=f"{label} train")
        best = best_epochs[i] if best_epochs is not None else None
        if best is None:
            best = _best_epoch(rows)
        if best is not None and ep.size and ep.min() <= best <= ep.max():
            ax.axvline(best, color=c, lw=0.7, ls=":")
            j = np.flatnonzero(ep == best)
            if j.size:
                ax.plot([best], [va[j[0]]], "o", color=c, ms=5, mfc="white", mew=1.3,
                        label=f"{label} best (epoch {best})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE loss (normalised target)")
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return _save(fig, out_png)


# --------------------------------------------------------------------------------------------------------------
# trajectories
# --------------------------------------------------------------------------------------------------------------
def load_rollouts(rollouts) -> dict:
    """``rollouts.npz`` (path) or an already loaded mapping -> ``{name: array}``, checked for the needed keys."""
    if isinstance(rollouts, (str, os.PathLike)):
        path = Path(rollouts)
        if not path.is_file():
            raise SeqampcError(f"{path}: no such rollouts file; run `seqampc evaluate` to write rollouts.npz")
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise SeqampcError(f"{path}: not a readable .npz file ({exc}); re-run `seqampc evaluate`") from None
        where = str(path)
    else:
        out = {k: np.asarray(v) for k, v in dict(rollouts).items()}
        where = "rollouts"
    missing = [k for k in _ROLLOUT_KEYS if k not in out]
    if missing:
        raise SeqampcError(f"{where} lacks {', '.join(missing)}; it must be the rollouts.npz of `seqampc evaluate`")
    return out


def _example(r: dict, index: int) -> dict:
    k = r["naive_X"].shape[0]
    if not -k <= index < k:
        raise SeqampcError(f"rollout index {index} out of range: the file holds {k} example rollouts")
    ex = {name: np.asarray(a[index]) for name, a in r.items() if name != "t" and np.ndim(a) >= 1 and len(a) == k}
    ex["t"] = np.asarray(r["t"], dtype=float)
    vs = ex.get("naive_violation_step")
    ex["violation"] = int(vs) if vs is not None and int(vs) >= 0 else None
    return ex


def _candidate_spans(ax, t: np.ndarray, accepted) -> bool:
    """Shade the sampling periods in which the safe candidate was applied; True if any."""
    if accepted is None:
        return False
    applied = ~np.asarray(accepted, dtype=bool)
    any_ = False
    k = 0
    while k < applied.size:
        if applied[k]:
            j = k
            while j + 1 < applied.size and applied[j + 1]:
                j += 1
            ax.axvspan(t[k], t[min(j + 1, t.size - 1)], **_CANDIDATE_SHADE)
            any_ = True
            k = j + 1
        else:
            k += 1
    return any_


def _plot_naive(ax, t, y, step, step_plot=False, **kw):
    """Naive series: solid up to its first violation, faint dotted afterwards."""
    draw = (lambda tt, yy, **k: ax.step(tt, yy, where="post", **k)) if step_plot else ax.plot
    if step is None or step >= len(y) - 1:
        draw(t[: len(y)], y, color=NAIVE_COLOR, **kw)
        return
    draw(t[: step + 1], y[: step + 1], color=NAIVE_COLOR, **kw)
    kw.pop("label", None)
    kw.setdefault("ls", ":")
    draw(t[step: len(y)], y[step:], color=NAIVE_COLOR, alpha=0.45, **kw)


def _unit(units, i):
    u = units[i] if i < len(units) and units[i] else "-"
    return u.replace("^2", "$^2$")


def _label(name: str) -> str:
    greek = {"delta": r"\delta", "psi": r"\psi", "beta": r"\beta", "omega1": r"\omega_1", "omega2": r"\omega_2",
             "phi1": r"\phi_1", "phi2": r"\phi_2", "delta_dot": r"\dot\delta", "vdot": r"\dot v"}
    if name in greek:
        return f"${greek[name]}$"
    if "_" in name:
        a, b = name.split("_", 1)
        return f"${a}_{{{b}}}$"
    if len(name) == 2 and name[1].isdigit():
        return f"${name[0]}_{name[1]}$"
    return f"${name}$"


def _finish_time_axes(axes, t):
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.set_xlim(t[0], t[-1])
        ax.tick_params(labelsize=7)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("time $t$ [s]")


# --------------------------------------------------------------------------------------------------------------
# what the system's constraints bound (read from g itself: no per-system knowledge)
# --------------------------------------------------------------------------------------------------------------
def _p_rows(system, p, n: int):
    if system.n_p == 0:
        return None
    p = np.asarray(system.default_params() if p is None or np.size(p) == 0 else p, dtype=float)
    return np.broadcast_to(p, (n, system.n_p))


def single_variable_bounds(system, x, u, p=None) -> dict[int, tuple[int, float | None, str]]:
    """The constraints ``g_i(x, u) <= 0`` that depend on one variable of ``z = [x; u]`` only, found by
    perturbing each variable around ``(x, u, p)``.

    Args:
        system: the :class:`~seqampc.systems.System`.
        x, u: a finite state ``[nx]`` and input ``[nu]`` to probe around; p: its scenario ``[n_p]`` (or None).

    Returns:
        ``{i: (j, bound, side)}``: constraint ``i`` bounds ``z_j`` (``j < nx``: state ``j``, else input
        ``j - nx``); ``bound`` is the value of ``z_j`` where ``g_i = 0`` if ``g_i`` is affine in ``z_j`` (else
        None) and ``side`` is ``"upper"`` or ``"lower"``.
    """
    z0 = np.concatenate([np.asarray(x, dtype=float).ravel(), np.asarray(u, dtype=float).ravel()])
    nz = z0.size
    if not np.all(np.isfinite(z0)):
        return {}
    steps = (0.05, 0.1)
    Z = np.repeat(z0[None], 1 + 2 * nz, axis=0)
    for j in range(nz):
        Z[1 + 2 * j, j] += steps[0]
        Z[2 + 2 * j, j] += steps[1]
    with np.errstate(all="ignore"):
        G = np.asarray(system.constraints(Z[:, :system.nx], Z[:, system.nx:], _p_rows(system, p, len(Z))),
                       dtype=float)
    g0 = G[0]
    out = {}
    for i in range(G.shape[1]):
        d1 = G[1::2, i] - g0[i]
        d2 = G[2::2, i] - g0[i]
        dep = np.flatnonzero(np.abs(d1) > 1e-9 * max(1.0, abs(g0[i])))
        if dep.size != 1 or not np.isfinite(g0[i]):
            continue
        j = int(dep[0])
        slope = d1[j] / steps[0]
        affine = abs(d2[j] - 2 * d1[j]) <= 1e-6 * max(1.0, abs(d2[j]))
        bound = float(z0[j] - g0[i] / slope) if affine else None
        out[i] = (j, bound, "upper" if slope > 0 else "lower")
    return out


def _violation(system, ex: dict) -> dict | None:
    """The naive rollout's first violation: step, constraint index and label, and what it bounds."""
    k = ex["violation"]
    if k is None:
        return None
    nX, nU = ex["naive_X"], ex["naive_U"]
    k = min(k, len(nU) - 1)
    x, u = nX[k], nU[k]
    out = {"step": k, "index": None, "label": "non-finite state", "var": None}
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return out
    with np.errstate(all="ignore"):
        g = np.asarray(system.constraints(x[None], u[None], _p_rows(system, ex.get("p"), 1)), dtype=float)[0]
    i = int(np.nanargmax(np.where(np.isfinite(g), g, np.inf)))
    labels = tuple(system.constraint_labels)
    out["index"], out["label"] = i, (labels[i] if i < len(labels) else f"g{i + 1}")
    b = single_variable_bounds(system, x, u, ex.get("p")).get(i)
    if b is not None:
        out["var"] = b[0]
    return out


def _variable_bounds(system, ex: dict) -> dict[int, list[float]]:
    """``{j: [bound, ...]}`` of every variable ``z_j = [x; u]_j`` with an affine single-variable constraint,
    probed at the wrapped rollout's first state and input."""
    out: dict[int, list[float]] = {}
    wX, wU = ex["wrapped_X"], ex["wrapped_U"]
    for j, bound, _side in single_variable_bounds(system, wX[0], wU[0], ex.get("p")).values():
        if bound is not None and np.isfinite(bound):
            out.setdefault(j, []).append(bound)
    return out


def _unit_groups(labels, units) -> list[list[int]]:
    """Indices grouped by unit, in order of first appearance (one panel per group)."""
    groups: dict[str, list[int]] = {}
    for i in range(len(labels)):
        groups.setdefault(units[i] if i < len(units) else "", []).append(i)
    return list(groups.values())


_STYLES = ("-", "--", "-.", (0, (1, 1)), (0, (5, 1, 1, 1)))


def _mark(ax, t: float, y: float, text: str | None = None) -> None:
    """The red cross of the naive's first violation, named by its constraint."""
    if not np.isfinite(y):
        return
    ax.plot([t], [y], "x", color=VIOLATION_COLOR, ms=8, mew=2, zorder=6)
    if text:  # call after the panel's data are drawn: the name goes to the side of the cross facing the middle
        lo, hi = ax.get_ylim()
        up = y < 0.5 * (lo + hi)
        ax.annotate(text, (t, y), xytext=(7, 5 if up else -5), textcoords="offset points", fontsize=7,
                    color=VIOLATION_COLOR, va="bottom" if up else "top", zorder=7)


def _variable_panel(ax, ex: dict, system, idx: list[int], bounds: dict, viol: dict | None) -> None:
    """Naive and wrapped series of the variables ``idx`` into ``z = [x; u]`` (states over t_0..t_T, inputs
    piecewise constant), their constraint bounds as grey dashed lines and the violation cross."""
    from matplotlib.lines import Line2D

    t = ex["t"]
    nx = system.nx
    labels = tuple(system.state_labels) + tuple(system.input_labels)
    units = tuple(system.state_units) + tuple(system.input_units)
    vstep = ex["violation"]
    mark = None
    for n, j in enumerate(idx):
        ls = _STYLES[n % len(_STYLES)] if len(idx) > 1 else "-"
        is_input = j >= nx
        nser = ex["naive_U"][:, j - nx] if is_input else ex["naive_X"][:, j]
        wser = ex["wrapped_U"][:, j - nx] if is_input else ex["wrapped_X"][:, j]
        if is_input and 0 < len(wser) < len(t):  # u_{T-1} holds over the last period: draw it to t_T
            nser, wser = np.append(nser, nser[-1]), np.append(wser, wser[-1])
        style = {"ls": ls} if len(idx) > 1 else {}  # one variable: the naive turns dotted after its violation
        _plot_naive(ax, t, nser, vstep, step_plot=is_input, lw=1.2, **style)
        if is_input:
            ax.step(t[: len(wser)], wser, where="post", color=SAFE_COLOR, lw=1.2, ls=ls)
        else:
            ax.plot(t[: len(wser)], wser, color=SAFE_COLOR, lw=1.2, ls=ls)
        for b in bounds.get(j, ()):
            ax.axhline(b, color="0.35", lw=0.8, ls="--", zorder=1)
        if viol is not None and viol["var"] == j and viol["step"] < len(nser):
            mark = (t[viol["step"]], float(nser[viol["step"]]), viol["label"])
    if mark is not None:
        _mark(ax, *mark)
    unit = _unit(units, idx[0]) if idx else "-"
    ax.set_ylabel(f"{', '.join(_label(labels[j]) for j in idx)} [{unit}]", fontsize=8)
    if len(idx) > 1:  # which line is which: a legend beside the panel, away from the data and the markers
        ax.legend(handles=[Line2D([], [], color="0.3", ls=_STYLES[n % len(_STYLES)], label=_label(labels[j]))
                           for n, j in enumerate(idx)], fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0),
                  frameon=False, handlelength=2.2)


def _legend(fig, vstep_label: str | None, shaded: bool, bounds: bool, extra=()) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=NAIVE_COLOR, lw=1.4, label="naive"),
               Line2D([], [], color=SAFE_COLOR, lw=1.4, label="safe (wrapped)"), *extra]
    if bounds:
        handles.append(Line2D([], [], color="0.35", lw=0.8, ls="--", label="constraint bound"))
    if vstep_label is not None:
        handles.append(Line2D([], [], marker="x", color=VIOLATION_COLOR, mew=2, ls="none",
                              label=f"naive: first violation ({vstep_label})"))
    if shaded:
        handles.append(Patch(color=_CANDIDATE_SHADE["color"], alpha=_CANDIDATE_SHADE["alpha"],
                             label="safe candidate applied"))
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 4), fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, 0.0))


def _arena_figure(system, ex: dict, title: str):
    """Systems with an ``arena`` and obstacles (positions are the states 0 and 1): the arena on the left; on
    the right the clearance, every other bounded state and every input over time."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Rectangle

    t = ex["t"]
    nX, wX = ex["naive_X"], ex["wrapped_X"]
    p = np.asarray(ex.get("p", system.default_params()), dtype=float)
    vstep = ex["violation"]
    viol = _violation(system, ex)
    bounds = _variable_bounds(system, ex)
    sl, su = tuple(system.state_labels), tuple(system.state_units)
    # right column: clearance, then the bounded states other than the position, then the inputs
    panels = [[j] for j in range(2, system.nx) if j in bounds or (viol is not None and viol["var"] == j)]
    panels += [[system.nx + j] for j in range(system.nu)]
    rows = 1 + len(panels)

    fig = _figure((9.4, max(4.6, 1.25 * rows + 0.6)))
    gs = fig.add_gridspec(rows, 2, width_ratios=(1.55, 1.0), wspace=0.3, hspace=0.14)
    ax = fig.add_subplot(gs[:, 0])

    # arena, obstacles (active ones only), start, target
    x0, x1, y0, y1 = system.arena
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.4", lw=0.8, ls="--"))
    ix, iy = system.inactive_obstacle
    for ox, oy in system.obstacle_centres(p):
        ox, oy = float(ox), float(oy)
        if np.isclose(ox, ix) and np.isclose(oy, iy):
            continue
        if not (x0 - system.r_safe <= ox <= x1 + system.r_safe and y0 - system.r_safe <= oy <= y1 + system.r_safe):
            continue
        ax.add_patch(Circle((ox, oy), system.r_safe, fc="lightsteelblue", ec="steelblue", lw=0.8, alpha=0.8))
        ax.plot([ox], [oy], "+", color="steelblue", ms=4, mew=0.8)
    tx, ty = (float(v) for v in system.target_position(p))
    ax.plot([tx], [ty], marker="*", ms=12, color="gold", mec="k", mew=0.6, ls="none", zorder=5)
    ax.plot([wX[0, 0]], [wX[0, 1]], "o", ms=5, color="k", zorder=5)
    if vstep is None or vstep >= len(nX) - 1:
        ax.plot(nX[:, 0], nX[:, 1], color=NAIVE_COLOR, lw=1.6)
    else:
        ax.plot(nX[: vstep + 1, 0], nX[: vstep + 1, 1], color=NAIVE_COLOR, lw=1.6)
        ax.plot(nX[vstep:, 0], nX[vstep:, 1], color=NAIVE_COLOR, lw=1.0, ls=":", alpha=0.5)
    ax.plot(wX[:, 0], wX[:, 1], color=SAFE_COLOR, lw=1.6)
    if viol is not None:  # named here when it bounds the position, else on its own panel
        _mark(ax, float(nX[viol["step"], 0]), float(nX[viol["step"], 1]),
              viol["label"] if viol["var"] in (None, 0, 1) else None)
    pad = 0.15
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel(f"{_label(sl[0])} [{_unit(su, 0)}]")
    ax.set_ylabel(f"{_label(sl[1])} [{_unit(su, 1)}]")
    ax.grid(True, alpha=0.25)

    axes = [fig.add_subplot(gs[i, 1]) for i in range(rows)]
    shaded = False
    for a in axes:
        shaded = _candidate_spans(a, t, ex.get("wrapped_accepted")) or shaded
    nd, wd = ex.get("naive_clearance"), ex.get("wrapped_clearance")
    nd = system.obstacle_distance(nX, p) if nd is None else np.asarray(nd, dtype=float)
    wd = system.obstacle_distance(wX, p) if wd is None else np.asarray(wd, dtype=float)
    axes[0].axhline(0.0, color="0.35", lw=0.8, ls="--")
    _plot_naive(axes[0], t, nd, vstep, lw=1.3)
    axes[0].plot(t[: len(wd)], wd, color=SAFE_COLOR, lw=1.3)
    if viol is not None and viol["var"] is None and viol["step"] < len(nd):
        _mark(axes[0], t[viol["step"]], float(nd[viol["step"]]), viol["label"])  # an obstacle (not one variable)
    axes[0].set_ylabel(f"clearance [{_unit(su, 0)}]", fontsize=8)
    for a, idx in zip(axes[1:], panels):
        _variable_panel(a, ex, system, idx, bounds, viol)
    _finish_time_axes(axes, t)
    r_unit = su[0] if su else ""
    extra = [Patch(fc="lightsteelblue", ec="steelblue", label=f"obstacle ($r_{{safe}}$ = {system.r_safe:g} {r_unit})"),
             Line2D([], [], marker="*", color="gold", mec="k", ls="none", ms=10, label="target"),
             Line2D([], [], marker="o", color="k", ls="none", ms=5, label="start")]
    _legend(fig, None if viol is None else viol["label"], shaded, bool(bounds), extra)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def _generic_figure(system, ex: dict, title: str):
    """Any system: on the left the states over time, one panel per unit; on the right the largest constraint
    value ``max_i g_i(x_k, u_k)`` and the inputs, one panel per unit; every single-variable constraint bound
    drawn on its variable's panel."""
    t = ex["t"]
    nX, wX = ex["naive_X"], ex["wrapped_X"]
    nU, wU = ex["naive_U"], ex["wrapped_U"]
    vstep = ex["violation"]
    viol = _violation(system, ex)
    bounds = _variable_bounds(system, ex)
    nx = system.nx
    left = _unit_groups(system.state_labels, system.state_units)
    right = [[nx + j for j in g] for g in _unit_groups(system.input_labels, system.input_units)]

    rows = max(len(left), len(right) + 1)
    fig = _figure((9.4, max(3.6, 1.25 * rows + 0.6)))
    outer = fig.add_gridspec(1, 2, wspace=0.42)
    gl = outer[0, 0].subgridspec(len(left), 1, hspace=0.14)
    gr = outer[0, 1].subgridspec(len(right) + 1, 1, hspace=0.14)
    lax = [fig.add_subplot(gl[i, 0]) for i in range(len(left))]
    rax = [fig.add_subplot(gr[i, 0]) for i in range(len(right) + 1)]
    shaded = False
    for a in lax + rax:
        shaded = _candidate_spans(a, t, ex.get("wrapped_accepted")) or shaded
    for a, idx in zip(lax, left):
        _variable_panel(a, ex, system, idx, bounds, viol)

    # largest constraint value g_max(x_k, u_k), k = 0..T-1 (g <= 0 satisfied)
    T = min(len(nU), len(wU))
    with np.errstate(all="ignore"):
        gn = np.max(system.constraints(nX[:T], nU[:T], _p_rows(system, ex.get("p"), T)), axis=-1)
        gw = np.max(system.constraints(wX[:T], wU[:T], _p_rows(system, ex.get("p"), T)), axis=-1)
    g_ax = rax[0]
    g_ax.axhline(0.0, color="0.35", lw=0.8, ls="--")
    _plot_naive(g_ax, t, gn, vstep, lw=1.3)
    g_ax.plot(t[:T], gw, color=SAFE_COLOR, lw=1.3)
    if viol is not None and viol["step"] < T:
        _mark(g_ax, t[viol["step"]], float(gn[viol["step"]]), viol["label"])
    g_ax.set_ylabel(r"$\max_i g_i(x_k, u_k)$", fontsize=8)
    for a, idx in zip(rax[1:], right):
        _variable_panel(a, ex, system, idx, bounds, viol)
    _finish_time_axes(lax, t)
    _finish_time_axes(rax, t)
    _legend(fig, None if viol is None else viol["label"], shaded, bool(bounds))
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def _has_arena(system) -> bool:
    """A planar arena with circular obstacles to draw (the vehicles' ``arena``, ``r_safe``, ``obstacle_centres``
    and ``target_position``; the clearance panel reads :meth:`System.obstacle_distance`)."""
    return all(hasattr(system, a) for a in ("arena", "r_safe", "obstacle_centres", "target_position"))


def trajectory_caption(system) -> str:
    """What :func:`trajectory_figure` draws for ``system``, for a figure caption."""
    if _has_arena(system):
        return ("left the arena with the obstacles (safety radius), the naive (orange) and safe wrapped (blue) "
                "trajectories; right over time the clearance to the nearest obstacle, the bounded states and the "
                "inputs, grey dashed lines at their constraint bounds; red cross at the naive's first constraint "
                "violation, named by its constraint")
    return ("left the states over time (one panel per unit), right the largest constraint value (violated above "
            "0) and the inputs, grey dashed lines at the constraint bounds; naive orange, safe wrapped blue, red "
            "cross at the naive's first violation, named by its constraint")


def build_trajectory_figure(system, rollouts, index: int = 0, title: str = ""):
    """The :class:`~matplotlib.figure.Figure` of :func:`trajectory_figure` (same arguments, nothing written)."""
    if isinstance(system, dict):
        from seqampc.systems import from_config

        system = from_config(system)
    ex = _example(load_rollouts(rollouts), index)
    if ex["naive_X"].ndim != 2 or ex["naive_X"].shape[-1] != system.nx:
        raise SeqampcError(f"rollouts have state dimension {ex['naive_X'].shape[-1:]} but {system.name} has "
                           f"nx = {system.nx}; pass the system of the evaluation that wrote them")
    if ex["naive_U"].ndim != 2 or ex["naive_U"].shape[-1] != system.nu:
        raise SeqampcError(f"rollouts have input dimension {ex['naive_U'].shape[-1:]} but {system.name} has "
                           f"nu = {system.nu}; pass the system of the evaluation that wrote them")
    return _arena_figure(system, ex, title) if _has_arena(system) else _generic_figure(system, ex, title)


def trajectory_figure(system, rollouts, out_png, index: int = 0, title: str = "") -> Path:
    """Naive vs safe (wrapped) closed-loop trajectory of one example rollout.

    Args:
        system: the :class:`~seqampc.systems.System` the rollouts belong to (or its ``config_dict()``, e.g.
            ``metrics["system_config"]``). Its labels, units and sizes lay out the panels, its constraints give
            the bounds drawn and the name of the violated one.
        rollouts: path of a ``rollouts.npz`` written by ``seqampc evaluate`` or the loaded mapping of its arrays.
        out_png: output path (parent folders are created).
        index: which example rollout (0, the default, is the preferred one: naive collides, wrapped safe).
        title: figure title.

    Returns:
        ``out_png`` as a :class:`~pathlib.Path`.
    """
    return _save(build_trajectory_figure(system, rollouts, index, title), out_png)
