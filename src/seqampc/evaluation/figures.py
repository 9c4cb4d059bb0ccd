"""Paper-style figures of an evaluation: learning curves and a naive-vs-safe closed-loop trajectory.

Both functions draw with matplotlib's Agg canvas on a private :class:`~matplotlib.figure.Figure` (no pyplot
state, no display needed) and return the path of the written PNG.

* :func:`learning_curves`: train (dashed) and validation (solid) loss of several policies on one log-y axes,
  the best epoch of each marked (the paper's learning-curve figure).
* :func:`trajectory_figure`: one example rollout of ``rollouts.npz`` (written by ``seqampc evaluate``). Vehicles:
  left the arena with the active obstacles (safety radius), start, target, the naive trajectory (orange) and the
  safe, wrapped one (blue) with a red cross at the naive's first constraint violation; right, over time, the
  clearance to the nearest obstacle boundary (zero line), the steering and the acceleration (the paper's
  vehicle figure). Quadcopter (no obstacles): positions ``x1..x3`` over time and, on the right, the largest
  constraint value ``max_i g_i(x_k, u_k)`` (zero line) and the inputs. Time steps in which the wrapper applied
  the safe candidate instead of the proposal are shaded grey.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from seqampc.errors import SeqampcError

__all__ = ["NAIVE_COLOR", "SAFE_COLOR", "learning_curves", "load_rollouts", "trajectory_figure"]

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
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[-1].set_xlabel("time $t$ [s]")


def _vehicle_figure(system, ex: dict, title: str):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Rectangle

    t = ex["t"]
    nX, wX = ex["naive_X"], ex["wrapped_X"]
    nU, wU = ex["naive_U"], ex["wrapped_U"]
    p = np.asarray(ex.get("p", system.default_params()), dtype=float)
    vstep = ex["violation"]

    fig = _figure((9.0, 4.6))
    gs = fig.add_gridspec(3, 2, width_ratios=(1.55, 1.0), wspace=0.28, hspace=0.12)
    ax = fig.add_subplot(gs[:, 0])

    # arena, obstacles (active ones only), start, target
    x0, x1, y0, y1 = system.arena
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.4", lw=0.8, ls="--"))
    ix, iy = system.inactive_obstacle
    for ox, oy in system._obstacles(p):
        ox, oy = float(ox), float(oy)
        if np.isclose(ox, ix) and np.isclose(oy, iy):
            continue
        if not (x0 - system.r_safe <= ox <= x1 + system.r_safe and y0 - system.r_safe <= oy <= y1 + system.r_safe):
            continue
        ax.add_patch(Circle((ox, oy), system.r_safe, fc="lightsteelblue", ec="steelblue", lw=0.8, alpha=0.8))
        ax.plot([ox], [oy], "+", color="steelblue", ms=4, mew=0.8)
    tx, ty = (float(v) for v in system._target(p))
    ax.plot([tx], [ty], marker="*", ms=12, color="gold", mec="k", mew=0.6, ls="none", zorder=5)
    ax.plot([wX[0, 0]], [wX[0, 1]], "o", ms=5, color="k", zorder=5)

    # naive: solid until its first violation, faint afterwards
    if vstep is None or vstep >= len(nX) - 1:
        ax.plot(nX[:, 0], nX[:, 1], color=NAIVE_COLOR, lw=1.6)
    else:
        ax.plot(nX[: vstep + 1, 0], nX[: vstep + 1, 1], color=NAIVE_COLOR, lw=1.6)
        ax.plot(nX[vstep:, 0], nX[vstep:, 1], color=NAIVE_COLOR, lw=1.0, ls=":", alpha=0.5)
    ax.plot(wX[:, 0], wX[:, 1], color=SAFE_COLOR, lw=1.6)
    if vstep is not None:
        ax.plot([nX[vstep, 0]], [nX[vstep, 1]], "x", color=VIOLATION_COLOR, ms=10, mew=2.2, zorder=6)
    pad = 0.15
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ [m]")
    ax.set_ylabel("$p_y$ [m]")
    ax.grid(True, alpha=0.25)
    handles = [Line2D([], [], color=NAIVE_COLOR, lw=1.6, label="naive"),
               Line2D([], [], color=SAFE_COLOR, lw=1.6, label="safe (wrapped)"),
               Patch(fc="lightsteelblue", ec="steelblue", label=f"obstacle ($r_{{safe}}$ = {system.r_safe:g} m)"),
               Line2D([], [], marker="*", color="gold", mec="k", ls="none", ms=10, label="target"),
               Line2D([], [], marker="o", color="k", ls="none", ms=5, label="start")]
    if vstep is not None:
        handles.append(Line2D([], [], marker="x", color=VIOLATION_COLOR, mew=2, ls="none", ms=8,
                              label="naive: first violation"))
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, frameon=False)

    # right column: clearance, steering, acceleration
    axes = [fig.add_subplot(gs[i, 1]) for i in range(3)]
    nd = ex.get("naive_clearance")
    wd = ex.get("wrapped_clearance")
    nd = system.obstacle_distance(nX, p) if nd is None else np.asarray(nd, dtype=float)
    wd = system.obstacle_distance(wX, p) if wd is None else np.asarray(wd, dtype=float)
    shaded = _candidate_spans(axes[0], t, ex.get("wrapped_accepted"))
    for a in axes[1:]:
        _candidate_spans(a, t, ex.get("wrapped_accepted"))
    axes[0].axhline(0.0, color="k", lw=0.8)
    _plot_naive(axes[0], t, nd, vstep, lw=1.3)
    axes[0].plot(t[: len(wd)], wd, color=SAFE_COLOR, lw=1.3)
    if vstep is not None and vstep < len(nd):
        axes[0].plot([t[vstep]], [nd[vstep]], "x", color=VIOLATION_COLOR, ms=8, mew=2)
    axes[0].set_ylabel("clearance [m]", fontsize=8)

    sl, il = tuple(system.state_labels), tuple(system.input_labels)
    su, iu = tuple(getattr(system, "state_units", ())), tuple(getattr(system, "input_units", ()))
    if "delta" in sl:  # steering angle is a state (dynamic vehicle): sampled at t_0..t_T
        j = sl.index("delta")
        _plot_naive(axes[1], t, nX[:, j], vstep, lw=1.3)
        axes[1].plot(t, wX[:, j], color=SAFE_COLOR, lw=1.3)
        axes[1].set_ylabel(f"steering {_label('delta')} [{_unit(su, j)}]", fontsize=8)
    elif "delta" in il:  # steering is an input (kinematic vehicle): piecewise constant
        j = il.index("delta")
        _plot_naive(axes[1], t, nU[:, j], vstep, step_plot=True, lw=1.3)
        axes[1].step(t[: len(wU)], wU[:, j], where="post", color=SAFE_COLOR, lw=1.3)
        axes[1].set_ylabel(f"steering {_label('delta')} [{_unit(iu, j)}]", fontsize=8)
    ja = il.index("a") if "a" in il else len(il) - 1
    _plot_naive(axes[2], t, nU[:, ja], vstep, step_plot=True, lw=1.3)
    axes[2].step(t[: len(wU)], wU[:, ja], where="post", color=SAFE_COLOR, lw=1.3)
    axes[2].set_ylabel(f"accel. {_label(il[ja])} [{_unit(iu, ja)}]", fontsize=8)
    for a in axes:
        a.tick_params(labelsize=7)
    _finish_time_axes(axes, t)
    if shaded:
        axes[0].legend(handles=[Patch(**{k: v for k, v in _CANDIDATE_SHADE.items() if k != "lw"},
                                      label="safe candidate applied")], fontsize=6, loc="upper right",
                       framealpha=0.85)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def _quadcopter_figure(system, ex: dict, title: str):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    t = ex["t"]
    nX, wX = ex["naive_X"], ex["wrapped_X"]
    nU, wU = ex["naive_U"], ex["wrapped_U"]
    vstep = ex["violation"]
    sl, su = tuple(system.state_labels), tuple(getattr(system, "state_units", ()))
    il, iu = tuple(system.input_labels), tuple(getattr(system, "input_units", ()))
    p = ex.get("p")
    p = None if p is None or np.size(p) == 0 else np.asarray(p, dtype=float)

    fig = _figure((9.0, 4.6))
    gs = fig.add_gridspec(3, 2, wspace=0.3, hspace=0.12)
    left = [fig.add_subplot(gs[i, 0]) for i in range(3)]
    right = [fig.add_subplot(gs[i, 1]) for i in range(3)]
    acc = ex.get("wrapped_accepted")
    shaded = False
    for a in left + right:
        shaded = _candidate_spans(a, t, acc) or shaded

    npos = min(3, nX.shape[-1])
    for i in range(npos):
        a = left[i]
        _plot_naive(a, t, nX[:, i], vstep, lw=1.3)
        a.plot(t, wX[:, i], color=SAFE_COLOR, lw=1.3)
        if vstep is not None:
            a.plot([t[vstep]], [nX[vstep, i]], "x", color=VIOLATION_COLOR, ms=8, mew=2)
        a.set_ylabel(f"{_label(sl[i])} [{_unit(su, i)}]", fontsize=8)

    # largest constraint value g_max(x_k, u_k), k = 0..T-1 (g <= 0 satisfied)
    T = min(len(nU), len(wU))
    gn = np.max(system.constraints(nX[:T], nU[:T], p if p is None else np.broadcast_to(p, (T, p.size))), axis=-1)
    gw = np.max(system.constraints(wX[:T], wU[:T], p if p is None else np.broadcast_to(p, (T, p.size))), axis=-1)
    right[0].axhline(0.0, color="k", lw=0.8)
    _plot_naive(right[0], t, gn, vstep, lw=1.3)
    right[0].plot(t[:T], gw, color=SAFE_COLOR, lw=1.3)
    if vstep is not None and vstep < T:
        right[0].plot([t[vstep]], [gn[vstep]], "x", color=VIOLATION_COLOR, ms=8, mew=2)
    right[0].set_ylabel(r"$\max_i g_i(x_k, u_k)$", fontsize=8)

    # inputs: the first two (attitude references) together, the last (thrust) alone
    styles = ("-", "--")
    for j in range(min(2, len(il) - 1)):
        _plot_naive(right[1], t, nU[:, j], vstep, step_plot=True, lw=1.1, ls=styles[j])
        right[1].step(t[: len(wU)], wU[:, j], where="post", color=SAFE_COLOR, lw=1.1, ls=styles[j])
    right[1].set_ylabel(f"{', '.join(_label(n) for n in il[:2])} [{_unit(iu, 0)}]", fontsize=8)
    if len(il) > 2:
        right[1].legend(handles=[Line2D([], [], color="0.3", ls=s, label=_label(il[j])) for j, s in enumerate(styles)],
                        fontsize=6, loc="upper right", ncol=2, framealpha=0.85)
    j = len(il) - 1
    _plot_naive(right[2], t, nU[:, j], vstep, step_plot=True, lw=1.3)
    right[2].step(t[: len(wU)], wU[:, j], where="post", color=SAFE_COLOR, lw=1.3)
    right[2].set_ylabel(f"{_label(il[j])} [{_unit(iu, j)}]", fontsize=8)
    for a in left + right:
        a.tick_params(labelsize=7)
    _finish_time_axes(left, t)
    _finish_time_axes(right, t)
    handles = [Line2D([], [], color=NAIVE_COLOR, lw=1.4, label="naive"),
               Line2D([], [], color=SAFE_COLOR, lw=1.4, label="safe (wrapped)")]
    if vstep is not None:
        handles.append(Line2D([], [], marker="x", color=VIOLATION_COLOR, mew=2, ls="none", label="naive: first violation"))
    if shaded:
        handles.append(Patch(color=_CANDIDATE_SHADE["color"], alpha=_CANDIDATE_SHADE["alpha"],
                             label="safe candidate applied"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, -0.04))
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def trajectory_figure(system, rollouts, out_png, index: int = 0, title: str = "") -> Path:
    """Naive vs safe (wrapped) closed-loop trajectory of one example rollout.

    Args:
        system: the :class:`~seqampc.systems.System` the rollouts belong to (or its ``config_dict()``, e.g.
            ``metrics["system_config"]``).
        rollouts: path of a ``rollouts.npz`` written by ``seqampc evaluate`` or the loaded mapping of its arrays.
        out_png: output path (parent folders are created).
        index: which example rollout (0, the default, is the preferred one: naive collides, wrapped safe).
        title: figure title.

    Returns:
        ``out_png`` as a :class:`~pathlib.Path`.
    """
    if isinstance(system, dict):
        from seqampc.systems import from_config

        system = from_config(system)
    ex = _example(load_rollouts(rollouts), index)
    if ex["naive_X"].ndim != 2 or ex["naive_X"].shape[-1] != system.nx:
        raise SeqampcError(f"rollouts have state dimension {ex['naive_X'].shape[-1:]} but {system.name} has "
                           f"nx = {system.nx}; pass the system of the evaluation that wrote them")
    if hasattr(system, "obstacle_distance") and hasattr(system, "arena"):
        fig = _vehicle_figure(system, ex, title)
    else:
        fig = _quadcopter_figure(system, ex, title)
    return _save(fig, out_png)
