"""PNG plots of rolled out episodes and training curves.

Every function draws on its own ``matplotlib.figure.Figure`` with the Agg canvas, chosen inside the
function: nothing is set at import, pyplot's global state (and whatever backend a notebook uses) is
left alone, and the functions are safe to call from the trainer's background thread. Each saves a
PNG (parent folders created) and returns its path.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

_JOINT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def _figure(figsize, projection_3d: bool = False):
    # matplotlib (~0.5 s to import) on the first figure: the modules that plot import this one at their top
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if projection_3d:
        import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)
    fig = Figure(figsize=figsize, dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def _idx(flagged_idx, n: int) -> np.ndarray:
    if flagged_idx is None:
        return np.zeros(0, dtype=int)
    idx = np.asarray(list(flagged_idx), dtype=int).ravel()
    return idx[(idx >= 0) & (idx < n)]


def plot_tcp_path_3d(tcp_pos, goal_pos, flagged_idx, path, *, title: str = "TCP path") -> Path:
    """TCP path in 3D with its start, the goal (a point, or the moving goal's path) and the
    flagged steps (e.g. TCP jumps or jitter) in red (:func:`tcp_path_figure`)."""
    return _save(tcp_path_figure(tcp_pos, goal_pos, flagged_idx, title=title), path)


def tcp_path_figure(tcp_pos, goal_pos, flagged_idx, *, title: str = "TCP path"):
    """The figure of :func:`plot_tcp_path_3d`: tcp_pos (T, 3), goal_pos (T, 3) or (3,); the goal is
    drawn last, over the flagged crosses."""
    p = np.asarray(tcp_pos, dtype=float)
    g = np.asarray(goal_pos, dtype=float)
    fig = _figure((6.4, 5.6), projection_3d=True)
    ax = fig.add_subplot(projection="3d", computed_zorder=False)  # drawn in order: the goal last, on top
    ax.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:blue", lw=1.5, label="TCP", zorder=1)
    idx = _idx(flagged_idx, len(p))
    if idx.size:
        ax.scatter(p[idx, 0], p[idx, 1], p[idx, 2], color="red", s=28, marker="x", label=f"flagged ({idx.size})", zorder=2)
    ax.scatter(*p[0], color="black", s=30, marker="o", label="start", zorder=3)
    ax.scatter(*p[-1], color="tab:blue", s=30, marker="s", label="end", zorder=3)
    star = dict(color="tab:green", marker="*", edgecolors="black", linewidths=0.6, depthshade=False, zorder=4)
    if g.ndim == 2 and np.ptp(g, axis=0).max() > 1e-6:
        ax.plot(g[:, 0], g[:, 1], g[:, 2], color="tab:green", lw=1.0, ls="--", label="goal path", zorder=1)
        ax.scatter(*g[-1], s=160, label="final goal", **star)
    else:
        ax.scatter(*g.reshape(-1, 3)[0], s=220, label="goal", **star)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    # Equal scale on the three axes, so a detour looks like one.
    pts = np.concatenate([p, g.reshape(-1, 3)])
    centre, half = pts.mean(axis=0), max(np.ptp(pts, axis=0).max() / 2.0, 1e-3)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return fig


def plot_distance(dist, success_radius, path, *, flagged_idx=None, title: str = "Distance to the goal") -> Path:
    """Distance to the goal per step, with the success radius and optional flagged steps."""
    d = np.asarray(dist, dtype=float)
    fig = _figure((7.0, 3.6))
    ax = fig.add_subplot()
    ax.plot(np.arange(len(d)), d, color="tab:blue", lw=1.5, label="distance")
    ax.axhline(success_radius, color="tab:green", ls="--", lw=1.0, label=f"success radius {success_radius:g} m")
    idx = _idx(flagged_idx, len(d))
    if idx.size:
        ax.scatter(idx, d[idx], color="red", marker="x", s=25, zorder=3, label="flagged")
    ax.set_xlabel("control step")
    ax.set_ylabel("distance [m]")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_actions(actions, path, flagged_idx=None, *, threshold: float | None = None, title: str = "Actions") -> Path:
    """Per-joint actions (top) and the per-step action change sum_j |a_t - a_t-1| (bottom), with
    the flagged steps marked and, when given, the jitter threshold."""
    a = np.asarray(actions, dtype=float)
    steps = np.arange(len(a))
    fig = _figure((7.5, 5.4))
    top = fig.add_subplot(2, 1, 1)
    for j in range(a.shape[1]):
        top.plot(steps, a[:, j], lw=1.2, color=_JOINT_COLOURS[j % 6], label=f"joint {j}")
    top.set_ylabel("action")
    top.set_title(title)
    top.grid(alpha=0.3)
    top.legend(ncol=min(a.shape[1], 6), fontsize=7, loc="upper right")
    bottom = fig.add_subplot(2, 1, 2, sharex=top)
    change = np.concatenate([[np.nan], np.abs(np.diff(a, axis=0)).sum(axis=1)])
    bottom.plot(steps, change, color="black", lw=1.0, label="sum |a_t - a_t-1|")
    if threshold is not None:
        bottom.axhline(threshold, color="tab:orange", ls="--", lw=1.0, label=f"threshold {threshold:.3g}")
    idx = _idx(flagged_idx, len(a))
    for k in idx:
        top.axvline(k, color="red", alpha=0.25, lw=1.0)
    if idx.size:
        bottom.scatter(idx, change[idx], color="red", marker="x", s=25, zorder=3, label="flagged")
    bottom.set_xlabel("control step")
    bottom.set_ylabel("action change")
    bottom.grid(alpha=0.3)
    bottom.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


def plot_manipulability(m, path, *, cond=None, threshold: float | None = None, flagged_idx=None, title: str = "Manipulability") -> Path:
    """Manipulability per step on a log axis (and the condition number on a second axis if given)."""
    m = np.asarray(m, dtype=float)
    steps = np.arange(len(m))
    fig = _figure((7.0, 3.6))
    ax = fig.add_subplot()
    ax.semilogy(steps, np.maximum(m, 1e-12), color="tab:blue", lw=1.5, label="manipulability")
    if threshold is not None:
        ax.axhline(threshold, color="tab:red", ls="--", lw=1.0, label=f"near-singular below {threshold:g}")
    idx = _idx(flagged_idx, len(m))
    if idx.size:
        ax.scatter(idx, np.maximum(m[idx], 1e-12), color="red", marker="x", s=25, zorder=3, label="flagged")
    ax.set_xlabel("control step")
    ax.set_ylabel("manipulability")
    ax.grid(alpha=0.3, which="both")
    handles, labels = ax.get_legend_handles_labels()
    if cond is not None:
        c = np.asarray(cond, dtype=float)
        ax2 = ax.twinx()
        ax2.semilogy(steps, np.where(np.isfinite(c), c, np.nan), color="tab:gray", lw=1.0, ls=":", label="condition number")
        ax2.set_ylabel("condition number")
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, fontsize=8, loc="lower right")
    ax.set_title(title)
    return _save(fig, path)


def _curve(records: Sequence[dict], key: str):
    xs, ys = [], []
    for i, row in enumerate(records):
        try:
            y = float(row.get(key))
        except (TypeError, ValueError):
            continue
        try:
            x = float(row.get("transitions", i))
        except (TypeError, ValueError):
            x = float(i)
        if math.isfinite(y):
            xs.append(x if math.isfinite(x) else float(i))
            ys.append(y)
    order = np.argsort(xs, kind="stable")
    return np.asarray(xs)[order], np.asarray(ys)[order]


def moving_average(y, window: int) -> np.ndarray:
    """The trailing mean of ``y`` (n,) over ``window`` points, over those there are at the start:
    ``out[i] = mean(y[max(0, i - window + 1) : i + 1])``, so it begins at ``y[0]`` (no jump)."""
    y = np.asarray(y, dtype=float)
    total = np.concatenate([[0.0], np.cumsum(y)])
    end = np.arange(1, len(y) + 1)
    start = np.maximum(0, end - window)
    return (total[end] - total[start]) / (end - start)


def plot_training_curves(records: Sequence[dict], path, *, title: str = "Training curves") -> Path:
    """Four panels against transitions: episode return (cumulative reward), critic loss, actor loss
    and success rate. Missing keys and NaN values are skipped (an empty panel says so); a dashed
    moving average is drawn over noisy series."""
    records = list(records or [])
    panels = (
        ("episode_return", "episode return (cumulative reward)", "tab:blue"),
        ("critic_loss", "critic loss", "tab:red"),
        ("actor_loss", "actor loss", "tab:purple"),
        ("success_rate", "success rate", "tab:green"),
    )
    fig = _figure((10.0, 6.8))
    for k, (key, label, colour) in enumerate(panels):
        ax = fig.add_subplot(2, 2, k + 1)
        x, y = _curve(records, key)
        if len(y):
            ax.plot(x, y, color=colour, lw=1.0, alpha=0.6 if len(y) >= 10 else 1.0, marker="." if len(y) < 30 else None)
            if len(y) >= 10:
                w = max(3, len(y) // 20)
                ax.plot(x, moving_average(y, w), color=colour, lw=2.0, ls="--", label=f"mean of the last {w}")
                ax.legend(fontsize=7)
            if key == "critic_loss" and np.all(y > 0) and y.max() / max(y.min(), 1e-300) > 100:
                ax.set_yscale("log")
            if key == "success_rate":
                ax.set_ylim(-0.02, 1.02)
        else:
            ax.text(0.5, 0.5, f"no '{key}' logged", ha="center", va="center", transform=ax.transAxes, color="gray")
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("transitions")
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    fig.suptitle(title)
    return _save(fig, path)
