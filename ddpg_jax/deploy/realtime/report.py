"""What a real-time run recorded (:class:`RealtimeResult`), its report (cycle times, deadlines,
tracking error, goals, process settings) and the report's files: ``realtime.json``, ``realtime.png``
and ``realtime_trace.npz``."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from ddpg_jax.core import utils
from ddpg_jax.core.utils import folder_problem
from ddpg_jax.deploy.realtime.arm import RealtimeArm
from ddpg_jax.deploy.realtime.config import PATH_MODES, RealtimeError
from ddpg_jax.deploy.realtime.goals import GoalPlan

TRACE_FILE = "realtime_trace.npz"
REPORT_FILE = "realtime.json"
PLOT_FILE = "realtime.png"


@dataclasses.dataclass
class RealtimeResult:
    """What a run recorded: per-cycle trace arrays (seconds relative to the first deadline) and the report."""

    trace: dict[str, np.ndarray]
    """``scheduled``, ``start``, ``end``, ``infer`` (s) (n,); ``qpos`` (n, 6) and ``goal_pos`` (n, 3) at the end of
    each cycle; ``dist`` (n,) their distance [m]; ``action`` (n, 6); ``tcp_speed`` (n,); ``segment`` (n,);
    ``swap`` (n,) 1 where new actor weights were swapped in at the cycle's start."""
    report: dict
    arm: RealtimeArm
    goals: GoalPlan


def _percentiles(x: np.ndarray, scale: float = 1e3) -> dict[str, float | None]:
    if x.size == 0:
        return {k: None for k in ("p50", "p90", "p99", "p99_9", "max", "mean")}
    v = np.asarray(x, np.float64) * scale
    p50, p90, p99, p999 = np.percentile(v, [50, 90, 99, 99.9])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "p99_9": float(p999), "max": float(v.max()), "mean": float(v.mean())}


def missed_deadlines(scheduled: np.ndarray, end: np.ndarray, period: float) -> np.ndarray:
    """Per cycle: True when its work ended after the next cycle was due (``end > scheduled + period``)."""
    return np.asarray(end) > np.asarray(scheduled) + period


def tracking_figures(dist: np.ndarray) -> dict[str, float | None]:
    """RMS and 95th percentile [m] of per-cycle distances to the goal (None for no cycles)."""
    dist = np.asarray(dist, np.float64)
    if dist.size == 0:
        return {"rms": None, "p95": None}
    return {"rms": float(np.sqrt(np.mean(dist**2))), "p95": float(np.percentile(dist, 95))}


SETTLE_WINDOW_S = 1.0
"""The last stretch of a goal not reached that :func:`why_not_reached` reads [s]."""
FLIP_RATE = 0.5
"""A joint whose action changes sign on more than this share of cycles is buzzing."""


def why_not_reached(dist, tcp_speed, action, period: float, env_config) -> dict:
    """Why a goal was not reached, from its cycles' distance [m], TCP speed [m/s] and actions (n, 6):
    the figures of its last :data:`SETTLE_WINDOW_S` (final and closest distance, median speed, the
    share of cycles each joint's action changed sign, the share within the success radius) and a
    sentence. The task's success test needs the TCP within ``success_radius`` and slower than
    ``settle_speed`` (a pose task: oriented too)."""
    dist, speed, action = np.asarray(dist, float), np.asarray(tcp_speed, float), np.asarray(action, float)
    window = slice(max(0, dist.size - max(2, int(round(SETTLE_WINDOW_S / period)))), None)
    signs = np.sign(action[window])
    flips = np.mean(signs[1:] * signs[:-1] < 0, axis=0) if len(signs) > 1 else np.zeros(action.shape[1])
    radius, settle = env_config.success_radius, env_config.settle_speed
    out = {
        "final_dist_m": float(dist[-1]),
        "min_dist_m": float(dist.min()),
        "tcp_speed_m_s": float(np.median(speed[window])),
        "within_radius_fraction": float(np.mean(dist[window] < radius)),
        "sign_flip_fraction": [float(f) for f in flips],
        "window_s": float(len(dist[window]) * period),
    }
    worst = int(np.argmax(flips))
    buzz = f", joint {worst}'s action flipping sign on {flips[worst]:.0%} of cycles" if flips[worst] > FLIP_RATE else ""
    final, closest, v = out["final_dist_m"] * 1e3, out["min_dist_m"] * 1e3, out["tcp_speed_m_s"]
    if out["within_radius_fraction"] > 0.5 and v >= settle:
        why = f"at the goal ({final:.0f} mm) but not settled: TCP {v:.2f} m/s, above the {settle:g} m/s settle limit{buzz}"
    elif out["within_radius_fraction"] > 0.5:
        why = f"at the goal ({final:.0f} mm) and settled ({v:.2f} m/s), the orientation outside its tolerance"
    elif closest < radius * 1e3:
        why = f"came within {closest:.0f} mm but left: {final:.0f} mm at the end, TCP {v:.2f} m/s{buzz}"
    else:
        motion = "parked" if v < settle else f"still moving at {v:.2f} m/s"
        why = f"never within {radius * 1e3:g} mm: closest {closest:.0f} mm, {final:.0f} mm at the end, {motion}{buzz}"
    return {**out, "why": why}


def build_report(
    actor, arm, plan, config, applied, trace, period, notes, gc_times, garbage, swaps, reanchors, skipped, stopped_early, learner
) -> dict:
    meta = actor.metadata
    cycles = trace["end"] - trace["start"]
    n = int(cycles.size)
    missed = missed_deadlines(trace["scheduled"], trace["end"], period)
    dist = trace["dist"]
    t_sim = np.arange(1, n + 1) * period
    radius = arm.env_config.success_radius
    settled = t_sim >= min(1.0, 0.5 * t_sim[-1]) if n else np.zeros(0, bool)
    report = {
        "actor": str(actor.path),
        "run_id": meta.get("run", {}).get("run_id"),
        "robot": meta["robot"].get("name"),
        "control_rate_hz": 1.0 / period,
        "period_ms": period * 1e3,
        "physics_dt": float(meta["physics_dt"]),
        "decimation": int(meta["decimation"]),
        "config": dataclasses.asdict(config),
        "applied": applied,
        "paced": config.paced,
        "cycles": n,
        "cycles_planned": int(round(config.duration_s / period)),
        "stopped_early": stopped_early,
        "wall_s": float(trace["end"][-1]) if n else 0.0,
        "sim_s": n * period,
        "cycle_ms": _percentiles(cycles),
        "wakeup_latency_ms": _percentiles(trace["start"] - trace["scheduled"]) if config.paced else None,
        "inference_ms": _percentiles(trace["infer"]),
        "missed_deadlines": int(missed.sum()) if config.paced else None,
        "missed_fraction": float(missed.mean()) if config.paced and n else None,
        "reanchors": reanchors,
        "skipped_periods": skipped,
        "tracking_error_m": {
            **{k: v for k, v in _percentiles(dist, 1.0).items() if k in ("p50", "p90", "p99", "max", "mean")},
            **tracking_figures(dist),
            "final": float(dist[-1]) if n else None,
            "within_success_radius": float(np.mean(dist < radius)) if n else None,
            "mean_after_settling": float(np.mean(dist[settled])) if n and settled.any() else None,
            **{f"{k}_after_settling": v for k, v in tracking_figures(dist[settled]).items()},
            "settling_s": float(min(1.0, 0.5 * t_sim[-1])) if n else None,
            "success_radius_m": radius,
            "definition": "distance from the TCP (MuJoCo site, = D-H FK of qpos) at the end of each cycle to the goal valid then",
        },
        "goals": plan.summary(n * period),
        "gc": {
            "mode": config.gc_mode,
            "collections_in_loop": len(gc_times),
            "collect_ms": _percentiles(np.asarray(gc_times)),
            "garbage_after_loop": garbage,
        },
        "notes": notes,
    }
    if plan.mode in ("fixed", "random"):
        report["goals_reached"] = report["goals"]["goals_reached"]
        report["goals_total"] = report["goals"]["goals_total"]
        for ev in report["goals"]["per_goal"]:
            mine = trace["segment"] == ev["segment"]
            if not ev["reached"] and mine.any():
                ev["not_reached"] = why_not_reached(
                    trace["dist"][mine], trace["tcp_speed"][mine], trace["action"][mine], period, arm.env_config
                )
                ev["timed_out"] = ev.get("t_end") is not None
    if learner is not None:
        report["learning"] = {**learner.stats(), "weight_swaps": swaps}
    return report


def default_out_dir(actor_path: str | os.PathLike) -> Path:
    """Where a run's report goes by default: ``realtime/`` beside the actor (``runs/x/realtime/`` for ``runs/x/actor.pt``)."""
    return Path(actor_path).parent / "realtime"


def check_out_dir(out: str | os.PathLike, overwrite: bool = True) -> Path:
    """The report folder: created if missing (its parent must exist), writable, and, without
    ``overwrite``, holding no earlier report; raises :class:`RealtimeError`."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RealtimeError(f"--out {out} exists and is not a folder; choose another --out")
    if not out.exists() and not out.parent.is_dir():
        raise RealtimeError(f"--out {out}: its parent folder {out.parent} does not exist")
    problem = folder_problem(out)
    if problem:
        raise RealtimeError(f"--out {out}: {problem}; choose a writable --out")
    earlier = [name for name in (REPORT_FILE, PLOT_FILE, TRACE_FILE) if (out / name).exists()]
    if earlier and not overwrite:
        raise RealtimeError(
            f"--out {out} already holds a real-time report ({', '.join(earlier)}): pass --overwrite to replace it, or choose another --out"
        )
    return out


def save_report(result: RealtimeResult, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``realtime.json`` (the report), ``realtime.png`` (plots) and ``realtime_trace.npz``
    (every per-cycle array) into ``out_dir``; returns their paths."""
    out = check_out_dir(out_dir)
    out.mkdir(exist_ok=True)
    paths = {"report": out / REPORT_FILE, "plot": out / PLOT_FILE, "trace": out / TRACE_FILE}
    np.savez(paths["trace"], period=result.arm.control_dt, **result.trace)
    report = dict(result.report, files={k: p.name for k, p in paths.items()})
    paths["report"].write_text(json.dumps(utils.json_safe(report), indent=2) + "\n")
    plot_report(result, paths["plot"])
    return paths


def plot_report(result: RealtimeResult, path: str | os.PathLike) -> Path:
    """PNG: cycle time and wake-up latency over time (deadline misses marked), their histogram,
    and the tracking error over time (goal changes and reaches marked)."""
    # matplotlib (~0.5 s to import) only where a report is plotted, not before the loop
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tr, rep = result.trace, result.report
    period_ms = rep["period_ms"]
    t = tr["end"]
    cyc = (tr["end"] - tr["start"]) * 1e3
    fig = Figure(figsize=(10, 8.5), dpi=110)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 3)
    ax = fig.add_subplot(grid[0, :2])
    ax.plot(t, cyc, lw=0.6, color="tab:blue", label="cycle work")
    if rep["paced"]:
        late = np.maximum((tr["start"] - tr["scheduled"]) * 1e3, 1e-3)  # floored at 1 us for the log axis
        ax.plot(t, late, lw=0.6, color="tab:orange", alpha=0.8, label="wake-up latency (>= 1 us)")
        missed = missed_deadlines(tr["scheduled"], tr["end"], period_ms / 1e3)
        if missed.any():
            ax.scatter(t[missed], cyc[missed], color="red", s=14, zorder=3, label=f"missed ({int(missed.sum())})")
        ax.axhline(period_ms, color="black", lw=0.8, ls="--", label=f"period {period_ms:.2f} ms")
    swaps = tr["swap"] > 0
    if swaps.any():
        ax.scatter(t[swaps], cyc[swaps], color="tab:purple", s=8, marker="^", zorder=3, label=f"weight swaps ({int(swaps.sum())})")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("ms")
    c = rep["cycle_ms"]
    ax.set_title(
        f"{rep['control_rate_hz']:.0f} Hz, {rep['cycles']} cycles: cycle p50 {c['p50']:.3f} / p99 {c['p99']:.3f} / max {c['max']:.3f} ms"
        + (f", missed {rep['missed_deadlines']}" if rep["paced"] else " (unpaced)"),
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="upper right")
    ax = fig.add_subplot(grid[0, 2])
    ax.hist(cyc, bins=60, color="tab:blue", alpha=0.8, label="cycle")
    ax.hist(tr["infer"] * 1e3, bins=60, color="tab:green", alpha=0.6, label="inference")
    ax.set_yscale("log")
    ax.set_xlabel("ms")
    ax.legend(fontsize=7)
    ax.set_title("distribution", fontsize=9)
    ax = fig.add_subplot(grid[1:, :])
    t_sim = (np.arange(t.size) + 1) * period_ms / 1e3
    ax.plot(t_sim, tr["dist"], color="tab:blue", lw=1.0, label="distance to goal")
    radius = rep["tracking_error_m"]["success_radius_m"]
    ax.axhline(radius, color="tab:green", ls="--", lw=0.8, label=f"success radius {radius * 100:.0f} cm")
    seg = tr["segment"]
    changes = np.nonzero(np.diff(seg))[0] + 1
    if result.goals.mode not in PATH_MODES:
        for i in changes:
            ax.axvline(t_sim[i - 1], color="grey", lw=0.6, alpha=0.6)
        reached = [e["t_reached"] for e in result.goals.events if e["reached"]]
        if reached:
            ax.scatter(reached, [radius] * len(reached), marker="v", color="tab:green", zorder=3, label=f"reached ({len(reached)})")
    ax.set_yscale("log")
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("m")
    tr_err = rep["tracking_error_m"]
    goals = rep["goals"]
    what = (
        f"goals reached {goals['goals_reached']}/{goals['goals_total']}"
        if goals.get("goals_total") is not None
        else f"{goals['mode']}, r {goals['radius']} m at {goals['speed']} m/s, {goals['laps']:.2f} laps"
    )
    settled = (
        ""
        if tr_err.get("rms_after_settling") is None
        else f" (after {tr_err['settling_s']:g} s: RMS {tr_err['rms_after_settling']:.3f}, p95 {tr_err['p95_after_settling']:.3f})"
    )
    ax.set_title(
        f"tracking error: RMS {tr_err['rms']:.3f} m, p95 {tr_err['p95']:.3f} m{settled}, mean {tr_err['mean']:.3f} m, "
        f"within radius {tr_err['within_success_radius']:.0%}\n({what})",
        fontsize=9,
    )
    if result.goals.mode in PATH_MODES:
        ax.axhline(tr_err["rms"], color="tab:red", ls=":", lw=0.8, label=f"RMS {tr_err['rms']:.3f} m")
        ax.axhline(tr_err["p95"], color="tab:purple", ls=":", lw=0.8, label=f"p95 {tr_err['p95']:.3f} m")
    ax.legend(fontsize=7)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path
