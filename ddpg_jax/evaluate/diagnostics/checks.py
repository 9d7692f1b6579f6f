"""The per-episode checks of a recorded rollout (the source document's section 5) and their verdict.

Every check is NumPy on recorded arrays except :func:`kinematic_quality`, which calls the project's
JAX kinematics. Step indices follow the conventions in :mod:`ddpg_jax.evaluate.diagnostics`.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.envs import task
from ddpg_jax.evaluate.diagnostics.config import (
    REMEDIES,
    VERDICT_FLAWED,
    VERDICT_NOT_CONVERGED,
    VERDICT_OK,
    VERDICT_POOR,
    DiagnosticsConfig,
)
from ddpg_jax.model import kinematics


class KinematicQuality(NamedTuple):
    """Per-step quality of a joint trajectory, each (T,) float64."""

    manipulability: np.ndarray
    """Yoshikawa's manipulability ``sqrt(det(J J^T))`` of the geometric Jacobian (0 = singular)."""
    cond: np.ndarray
    """Condition number of the geometric Jacobian (inf = singular)."""


@functools.cache
def _quality_fn():
    """The jitted (dh, q (N, n)) -> (manipulability (N,), cond (N,)), built on first use."""

    def quality(dh, q):
        jac = kinematics.geometric_jacobian(dh, q)
        return kinematics.manipulability(jac), kinematics.condition_number(jac)

    return jax.jit(quality)


def kinematic_quality(dh, q) -> KinematicQuality:
    """Manipulability and condition number along a joint trajectory ``q`` of shape (T, n).

    Uses :func:`ddpg_jax.model.kinematics.geometric_jacobian`, :func:`~ddpg_jax.model.kinematics.manipulability`
    and :func:`~ddpg_jax.model.kinematics.condition_number`, in float64 so values near a singularity
    keep their digits. Jitted, with the rows padded to a power of two (at least 256) so that
    trajectories of different lengths share a few compiled programs (cheaper than running the
    same maths op by op for every new length).
    """

    q = np.asarray(q, dtype=np.float64)
    n = len(q)
    rows = max(256, 1 << max(n - 1, 0).bit_length())
    padded = np.zeros((rows,) + q.shape[1:])
    padded[:n] = q
    with jax.enable_x64(True):
        dh64 = type(dh)(*(jnp.asarray(x, jnp.float64) for x in dh))
        m, c = _quality_fn()(dh64, jnp.asarray(padded, jnp.float64))
        m = np.asarray(m, dtype=np.float64)[:n]
        c = np.asarray(c, dtype=np.float64)[:n]
    c = np.where(np.isfinite(c), c, np.inf)
    return KinematicQuality(manipulability=m, cond=c)


# ------------------------------------------------------------------------------------------------
# Episode checks
# ------------------------------------------------------------------------------------------------


def _ints(idx) -> list[int]:
    return [int(i) for i in np.asarray(idx).ravel()]


def check_jitter(actions: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    """Action-jitter check: the document's 5x-typical rule plus persistent chatter."""
    a = np.asarray(actions, dtype=np.float64)
    t_len, n_joints = a.shape
    diff = np.diff(a, axis=0)  # row k is the change into step k + 1
    change = np.abs(diff).sum(axis=1)
    median = float(np.median(change)) if change.size else 0.0
    typical = max(median, config.typical_action_floor)
    threshold = max(config.jitter_factor * typical, config.jitter_min_change)
    events = []
    for k in np.flatnonzero(change > threshold):
        t = int(k) + 1
        per_joint = np.abs(diff[k])
        joints = np.flatnonzero(per_joint > threshold / n_joints)
        # "spike": a responsible joint's change is undone by a neighbouring step (out and back);
        # "step": an abrupt change that is not reversed.
        spike = False
        for j in joints:
            for kk in (k - 1, k + 1):
                if 0 <= kk < len(diff) and diff[kk, j] * diff[k, j] < 0 and abs(diff[kk, j]) >= 0.5 * per_joint[j]:
                    spike = True
        events.append(
            {
                "step": t,
                "change": float(change[k]),
                "joints": _ints(joints),
                "joint_changes": [float(diff[k, j]) for j in joints],
                "kind": "spike" if spike else "step",
            }
        )
    # Persistent chatter: sign reversals of each joint's action change.
    big = np.abs(diff) > config.chatter_min_change
    reversals = (diff[1:] * diff[:-1] < 0) & big[1:] & big[:-1]
    rate = reversals.sum(axis=0) / max(t_len - 2, 1)
    chatter_joints = np.flatnonzero(rate > config.chatter_rate)
    spikes = [e["step"] for e in events if e["kind"] == "spike"]
    flagged = len(spikes) >= config.jitter_min_steps or chatter_joints.size > 0
    return {
        "flagged": bool(flagged),
        "typical_change": typical,
        "median_change": median,
        "threshold": threshold,
        "max_change": float(change.max()) if change.size else 0.0,
        "steps": spikes,
        "abrupt_steps": [e["step"] for e in events if e["kind"] == "step"],
        "events": events,
        "n_flagged": len(spikes),
        "chatter_joints": _ints(chatter_joints),
        "reversal_rate": [float(r) for r in rate],
    }


def _near_singular_mask(manip, cond, config: DiagnosticsConfig) -> np.ndarray | None:
    if manip is None and cond is None:
        return None
    mask = None
    if manip is not None:
        mask = np.asarray(manip, dtype=np.float64) < config.singular_manipulability
    if cond is not None:
        c = np.asarray(cond, dtype=np.float64)
        cm = ~(c <= config.singular_cond)  # NaN and inf count as singular
        mask = cm if mask is None else (mask | cm)
    return mask


def check_jumps(tcp_pos, manip, cond, config: DiagnosticsConfig) -> dict[str, Any]:
    """TCP-jump check; each jump carries the manipulability / condition number around it."""
    p = np.asarray(tcp_pos, dtype=np.float64)
    t_len = len(p)
    disp = np.linalg.norm(np.diff(p, axis=0), axis=1)  # disp[k]: step k -> k + 1
    is_moving = disp > config.tcp_still_tol
    moving = disp[is_moving]
    typical = float(np.median(moving)) if moving.size else 0.0
    n = len(disp)
    local = np.zeros(n)
    for k in range(n):
        lo, hi = max(k - config.jump_window, 0), min(k + config.jump_window + 1, n)
        idx = np.arange(lo, hi)
        idx = idx[(np.abs(idx - k) > config.jump_exclude) & is_moving[lo:hi]]
        local[k] = float(np.median(disp[idx])) if idx.size else 0.0
    thresholds = np.maximum(config.jump_factor * local, config.jump_min)
    near = _near_singular_mask(manip, cond, config)
    m = None if manip is None else np.asarray(manip, dtype=np.float64)
    c = None if cond is None else np.asarray(cond, dtype=np.float64)
    events = []
    for k in np.flatnonzero(disp > thresholds):
        t = int(k) + 1
        lo, hi = max(t - 1 - config.singular_window, 0), min(t + config.singular_window, t_len - 1)
        ev: dict[str, Any] = {
            "step": t,
            "displacement": float(disp[k]),
            "local_typical": float(local[k]),
            "threshold": float(thresholds[k]),
        }
        ev["manipulability"] = None if m is None else float(np.min(m[lo : hi + 1]))
        ev["cond"] = None if c is None else float(np.max(c[lo : hi + 1]))
        ev["near_singular"] = None if near is None else bool(np.any(near[lo : hi + 1]))
        events.append(ev)
    return {
        "flagged": bool(events),
        "typical_displacement": typical,
        "min_threshold": float(thresholds.min()) if n else config.jump_min,
        "max_ratio": float(np.max(disp / thresholds)) if n else 0.0,
        "max_displacement": float(disp.max()) if disp.size else 0.0,
        "steps": [e["step"] for e in events],
        "events": events,
        "near_singular_steps": [e["step"] for e in events if e["near_singular"]],
    }


def check_singularity(manip, cond, config: DiagnosticsConfig) -> dict[str, Any]:
    """Where the trajectory is near a singular configuration (a warning, not a failure)."""
    near = _near_singular_mask(manip, cond, config)
    if near is None:
        return {"flagged": False, "available": False}
    steps = np.flatnonzero(near)
    out: dict[str, Any] = {"flagged": bool(steps.size), "available": True, "steps": _ints(steps)}
    out["fraction"] = float(near.mean()) if near.size else 0.0
    out["min_manipulability"] = None if manip is None else float(np.min(manip))
    out["max_cond"] = None if cond is None else float(np.max(cond))
    return out


def _schmitt_flips(s: np.ndarray, band: float) -> list[int]:
    """Indices where a hysteresis comparator on ``s`` (thresholds +-band) changes state."""
    state, flips = 0, []
    for i, v in enumerate(s):
        new = 1 if v > band else (-1 if v < -band else state)
        if state != 0 and new != state:
            flips.append(i)
        state = new
    return flips


def _turning_points(x: np.ndarray, band: float) -> list[int]:
    """Turning points of ``x`` with hysteresis ``band`` (a classic zig-zag filter).

    A maximum (minimum) is confirmed once the series has fallen (risen) ``band`` below (above)
    it after having risen (fallen) into it; the start of the series is not a turning point.
    """
    n = len(x)
    if n < 3:
        return []
    turns: list[int] = []
    trend = 0  # +1 rising, -1 falling, 0 unknown
    hi_i = lo_i = 0
    for i in range(1, n):
        if x[i] > x[hi_i]:
            hi_i = i
        if x[i] < x[lo_i]:
            lo_i = i
        if trend >= 0 and x[hi_i] - x[i] >= band:
            if trend == 1:
                turns.append(hi_i)
            trend, lo_i = -1, i
        elif trend <= 0 and x[i] - x[lo_i] >= band:
            if trend == -1:
                turns.append(lo_i)
            trend, hi_i = 1, i
    return turns


def check_oscillation(tcp_pos, goal_pos, config: DiagnosticsConfig) -> dict[str, Any]:
    """Back-and-forth crossings around the goal within ``oscillation_radius``."""
    e = np.asarray(tcp_pos, dtype=np.float64) - np.asarray(goal_pos, dtype=np.float64)
    dist = np.linalg.norm(e, axis=1)
    inside = np.flatnonzero(dist < config.oscillation_radius)
    out: dict[str, Any] = {"steps_in_radius": int(inside.size)}
    if inside.size < 3:
        out.update(
            flagged=False, crossings=0, axis_crossings=0, radial_reversals=0, crossing_steps=[], turn_steps=[], principal_direction=None
        )
        return out
    ei = e[inside]
    # Principal direction of the goal-relative displacement (uncentred: the goal is the origin).
    _, _, vt = np.linalg.svd(ei, full_matrices=False)
    u = vt[0]
    s = ei @ u
    flips = _schmitt_flips(s, config.oscillation_deadband)
    turns = _turning_points(dist[inside], config.oscillation_deadband)
    crossings = max(len(flips), len(turns) // 2)
    out.update(
        flagged=bool(crossings >= config.oscillation_min_crossings),
        crossings=int(crossings),
        axis_crossings=len(flips),
        radial_reversals=len(turns),
        crossing_steps=_ints(inside[flips]) if flips else [],
        turn_steps=_ints(inside[turns]) if turns else [],
        principal_direction=[float(x) for x in u],
    )
    return out


def check_joint_limits(q, q_min, q_max, config: DiagnosticsConfig) -> dict[str, Any]:
    """Steps and joints within ``joint_limit_margin`` of the range of a limit."""
    q = np.asarray(q, dtype=np.float64)
    q_min = np.asarray(q_min, dtype=np.float64)
    q_max = np.asarray(q_max, dtype=np.float64)
    span = q_max - q_min
    margin = config.joint_limit_margin * span
    low = q - q_min < margin
    high = q_max - q < margin
    near = low | high
    hits = []
    for j in range(q.shape[1]):
        for side, mask in (("lower", low[:, j]), ("upper", high[:, j])):
            steps = np.flatnonzero(mask)
            if steps.size:
                hits.append({"joint": j, "side": side, "steps": _ints(steps)})
    clearance = np.minimum(q - q_min, q_max - q) / span
    return {
        "flagged": bool(near.any()),
        "steps": _ints(np.flatnonzero(near.any(axis=1))),
        "joints": _ints(np.flatnonzero(near.any(axis=0))),
        "hits": hits,
        "min_clearance_fraction": [float(x) for x in clearance.min(axis=0)],
    }


def _episode_metrics(dist: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    """The evaluation's figures of one episode (:func:`ddpg_jax.envs.task.episode_metrics`: its success
    test, at the task's radius), with the closest and the initial distance."""
    ev = task.episode_metrics(dist, np.zeros_like(dist), config.success_radius, np)
    return {
        "final_err": float(ev["final_err"]),
        "avg_err": float(ev["avg_err"]),
        "min_err": float(dist.min()),
        "initial_err": float(dist[0]),
        "success": bool(ev["success"]),
        "first_reach_step": int(ev["first_reach_step"]),
        "steps": int(len(dist)),
    }


def check_detour(tcp_pos, metrics: dict, config: DiagnosticsConfig) -> dict[str, Any]:
    """Path length over straight-line distance, start to first reach (or the last step)."""
    p = np.asarray(tcp_pos, dtype=np.float64)
    end = min(metrics["first_reach_step"], len(p) - 1)
    path = float(np.linalg.norm(np.diff(p[: end + 1], axis=0), axis=1).sum())
    straight = float(np.linalg.norm(p[end] - p[0]))
    judged = straight >= config.min_judged_distance
    ratio = path / straight if straight > 0 else None
    return {
        "flagged": bool(judged and ratio is not None and ratio > config.detour_ratio),
        "ratio": ratio,
        "judged": bool(judged),
        "path_length": path,
        "straight_line": straight,
        "end_step": int(end),
        "threshold": config.detour_ratio,
    }


def check_sprint(metrics: dict, config: DiagnosticsConfig) -> dict[str, Any]:
    """final_err within the success radius but avg_err large (a last-moment sprint or detour)."""
    reasons = []
    judged = metrics["initial_err"] >= config.min_judged_distance
    if judged and metrics["final_err"] < config.success_radius:
        if metrics["avg_err"] > config.sprint_avg_fraction * metrics["initial_err"]:
            reasons.append(f"avg_err > {config.sprint_avg_fraction:g} * initial distance")
        if config.sprint_avg_err_abs is not None and metrics["avg_err"] > config.sprint_avg_err_abs:
            reasons.append(f"avg_err > {config.sprint_avg_err_abs:g} m")
    ratio = metrics["avg_err"] / metrics["initial_err"] if metrics["initial_err"] > 0 else None
    return {
        "flagged": bool(reasons),
        "judged": bool(judged),
        "reasons": reasons,
        "avg_over_initial": ratio,
        "first_reach_fraction": metrics["first_reach_step"] / max(metrics["steps"], 1),
    }


def analyze_episode(
    actions, tcp_pos, goal_pos, q, q_min, q_max, manipulability=None, cond=None, config: DiagnosticsConfig | None = None
) -> dict[str, Any]:
    """Check one recorded episode; returns every check's verdict and details plus the verdict.

    Args:
        actions: (T, n) policy actions in [-1, 1].
        tcp_pos: (T, 3) TCP positions [m].
        goal_pos: (T, 3) goal positions (moving goal) or (3,) [m].
        q: (T, n) joint coordinates [rad]; q_min, q_max: (n,) joint limits.
        manipulability, cond: (T,) from :func:`kinematic_quality`, or None to skip the
            singularity classification.
        config: thresholds (default :class:`DiagnosticsConfig`).

    Returns a dict with ``metrics`` (final_err, avg_err, min_err, initial_err, success,
    first_reach_step), ``checks`` (jitter, jump, oscillation, joint_limits, singularity, detour,
    sprint, each with ``flagged``), ``failures`` and ``warnings`` (check names), ``verdict`` (one
    of :data:`VERDICTS`) and ``remedies`` (failure/warning name -> the document's remedy).
    """
    config = (config or DiagnosticsConfig()).for_task()  # a radius given, else the task's default
    actions = np.asarray(actions, dtype=np.float64)
    tcp = np.asarray(tcp_pos, dtype=np.float64)
    t_len = len(tcp)
    goal = np.broadcast_to(np.asarray(goal_pos, dtype=np.float64), tcp.shape)
    q = np.asarray(q, dtype=np.float64)
    if actions.ndim != 2 or tcp.shape != (t_len, 3) or q.shape[0] != t_len or len(actions) != t_len:
        raise ValueError(
            f"analyze_episode: expected actions (T, n), tcp_pos (T, 3), q (T, n) with one T; got {actions.shape}, {tcp.shape}, {q.shape}"
        )
    for name, arr in (("manipulability", manipulability), ("cond", cond)):
        if arr is not None and np.shape(arr) != (t_len,):
            raise ValueError(f"analyze_episode: {name} must have shape ({t_len},), got {np.shape(arr)}")
    if t_len < 2:
        raise ValueError("analyze_episode: need at least 2 steps")

    dist = np.linalg.norm(tcp - goal, axis=1)
    metrics = _episode_metrics(dist, config)
    checks = {
        "jitter": check_jitter(actions, config),
        "jump": check_jumps(tcp, manipulability, cond, config),
        "oscillation": check_oscillation(tcp, goal, config),
        "joint_limits": check_joint_limits(q, q_min, q_max, config),
        "singularity": check_singularity(manipulability, cond, config),
        "detour": check_detour(tcp, metrics, config),
        "sprint": check_sprint(metrics, config),
    }

    failures, warnings, remedies = [], [], {}
    if metrics["min_err"] >= config.converge_radius:
        verdict = VERDICT_NOT_CONVERGED
        failures.append("did_not_converge")
        remedies["did_not_converge"] = REMEDIES["did_not_converge"]
    for name in ("jitter", "oscillation", "detour", "sprint"):
        if checks[name]["flagged"]:
            failures.append(name)
            remedies[name] = REMEDIES[name]
    if checks["jump"]["flagged"]:
        failures.append("jump")
        if checks["jump"]["near_singular_steps"]:
            remedies["jump"] = REMEDIES["jump_singular"]
        else:
            remedies["jump"] = REMEDIES["jump"]
    if metrics["min_err"] < config.converge_radius and not metrics["success"]:
        failures.append("not_held")
        remedies["not_held"] = REMEDIES["not_held"]
    if checks["joint_limits"]["flagged"]:
        warnings.append("joint_limits")
        remedies["joint_limits"] = REMEDIES["joint_limits"]
    if checks["singularity"]["flagged"]:
        warnings.append("near_singular")
        remedies["near_singular"] = REMEDIES["near_singular"]
    if "did_not_converge" not in failures:  # ends off the goal: poor; on it with a failed check: flawed
        verdict = VERDICT_POOR if not metrics["success"] else VERDICT_FLAWED if failures else VERDICT_OK
    return {"verdict": verdict, "failures": failures, "warnings": warnings, "remedies": remedies, "metrics": metrics, "checks": checks}
