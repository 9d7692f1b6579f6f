"""Reading the training log for the document's three curve shapes (:func:`analyze_curves`)."""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ddpg_jax.evaluate.diagnostics.config import CURVE_HINTS, DiagnosticsConfig

# ------------------------------------------------------------------------------------------------
# Training curves
# ------------------------------------------------------------------------------------------------


def _series(records: Sequence[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Finite (x, y) of one logged key, sorted by transitions (row index where missing)."""
    xs, ys = [], []
    for i, row in enumerate(records):
        try:
            y = float(row.get(key))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
        if not math.isfinite(y):
            continue
        try:
            x = float(row.get("transitions", i))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            x = float(i)
        xs.append(x if math.isfinite(x) else float(i))
        ys.append(y)
    x, y = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    return x[order], y[order]


def _noise_sigma(y: np.ndarray) -> float:
    """Robust noise std from step-to-step differences (insensitive to a slow trend)."""
    if len(y) < 2:
        return 0.0
    return float(np.median(np.abs(np.diff(y))) / (0.6745 * math.sqrt(2.0)))


def _change(y: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    """Median of the last third minus median of the first third of ``y``, scaled and tested."""
    m = max(len(y) // 3, 1)
    a, b = float(np.median(y[:m])), float(np.median(y[-m:]))
    delta = b - a
    scale = max(abs(a), abs(b), 1e-12)
    # Std of a median of m iid samples ~ 1.2533 sigma / sqrt(m); of the difference, sqrt 2 of that.
    se = 1.2533 * math.sqrt(2.0) * _noise_sigma(y) / math.sqrt(m)
    return {
        "first": a,
        "last": b,
        "delta": delta,
        "relative": delta / scale,
        "std_error": se,
        "significant": bool(abs(delta) > config.curve_sigmas * se),
        "points": int(len(y)),
    }


def _falls(ch: dict, config: DiagnosticsConfig) -> bool:
    return ch["significant"] and ch["relative"] <= -config.curve_change


def _rises(ch: dict, config: DiagnosticsConfig) -> bool:
    return ch["significant"] and ch["relative"] >= config.curve_change


def _improves(ch: dict, config: DiagnosticsConfig) -> bool:
    return ch["significant"] and ch["relative"] >= config.curve_flat and ch["delta"] > 0


def _flat(ch: dict, config: DiagnosticsConfig) -> bool:
    return (not ch["significant"]) or abs(ch["relative"]) < config.curve_flat


def _late(y: np.ndarray, config: DiagnosticsConfig) -> np.ndarray:
    n = len(y)
    k = max(int(round(n * config.curve_late_fraction)), min(n, config.curve_min_points))
    return y[n - k :]


def _collapse(x: np.ndarray, y: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    n = len(y)
    w = max(3, n // 10)
    if n < max(config.curve_min_points, w + 3):
        return {"decided": False}
    smooth = np.convolve(y, np.ones(w) / w, mode="valid")  # smooth[i] covers y[i : i + w]
    centre = np.arange(len(smooth)) + (w - 1) / 2.0
    late_n = max(3, int(round(config.collapse_window * n)))
    late_start = n - late_n
    before = centre + (w - 1) / 2.0 < late_start  # windows entirely before the late window
    if not before.any():
        return {"decided": False}
    best_i = int(np.argmax(np.where(before, smooth, -np.inf)))
    best = float(smooth[best_i])
    start = float(smooth[0])
    gain = best - start
    late_mean = float(np.mean(y[late_start:]))
    noise = _noise_sigma(y)
    band = config.plateau_band * gain
    plateau_pts = int(np.sum(before & (smooth >= best - band)))
    plateau_need = max(3, int(math.ceil(config.plateau_min_fraction * n)))
    drop = best - late_mean
    detected = (
        gain > config.curve_sigmas * noise  # a real gain, not a noise excursion
        and plateau_pts >= plateau_need
        and drop > config.collapse_fraction * gain
    )
    return {
        "decided": True,
        "detected": bool(detected),
        "best_smoothed": best,
        "best_at_transitions": float(x[int(round(centre[best_i]))]),
        "start_smoothed": start,
        "gain": gain,
        "late_mean": late_mean,
        "drop_fraction_of_gain": drop / gain if gain > 0 else None,
        "plateau_points": plateau_pts,
        "plateau_points_needed": plateau_need,
        "late_from_transitions": float(x[late_start]),
    }


def analyze_curves(records: Sequence[dict], config: DiagnosticsConfig | None = None) -> dict[str, Any]:
    """Read the training log for the document's three curve shapes.

    ``records``: one dict per logging interval with (at least) ``transitions``, ``episode_return``,
    ``critic_loss``, ``actor_loss``, ``success_rate``; missing keys and NaN values are skipped.

    * ``reward_scale_too_small``: over the whole run the critic loss falls (>= ``curve_change``,
      significantly) while the return is flat (and the success rate did not rise);
    * ``q_overestimation``: over the last ``curve_late_fraction`` of the run the actor loss falls
      while the critic loss rises, and the return does not improve meanwhile (a rising critic
      loss with a falling actor loss -Q also accompanies genuine improvement; over-estimation is
      Q rising without the return);
    * ``late_collapse``: the late-window mean return is far below its best smoothed value after
      the smoothed return had plateaued (the success rate is used when no return is logged).

    Returns ``patterns`` (name -> {detected, decided, hint, evidence}), ``detected`` (names) and
    ``verdict`` (``"healthy"`` or ``"problems"``; ``"undecided"`` when nothing could be read).
    """
    config = config or DiagnosticsConfig()
    records = list(records or [])
    series = {k: _series(records, k) for k in ("episode_return", "critic_loss", "actor_loss", "success_rate")}
    enough = {k: len(v[1]) >= config.curve_min_points for k, v in series.items()}
    patterns: dict[str, dict[str, Any]] = {}

    # 1. Critic loss falls while the reward stays flat (whole run).
    ev: dict[str, Any] = {}
    decided = enough["episode_return"] and enough["critic_loss"]
    detected = False
    if decided:
        ev["critic_loss"] = _change(series["critic_loss"][1], config)
        ev["episode_return"] = _change(series["episode_return"][1], config)
        detected = _falls(ev["critic_loss"], config) and _flat(ev["episode_return"], config)
        if enough["success_rate"]:
            ev["success_rate"] = _change(series["success_rate"][1], config)
            s = ev["success_rate"]
            detected = detected and not (s["significant"] and s["delta"] >= config.curve_success_gain)
    patterns["reward_scale_too_small"] = {"detected": bool(detected), "decided": bool(decided), "evidence": ev}

    # 2. Actor loss falls while critic loss rises (late part of the run).
    ev = {}
    decided = enough["critic_loss"] and enough["actor_loss"]
    detected = False
    if decided:
        ev["critic_loss"] = _change(_late(series["critic_loss"][1], config), config)
        ev["actor_loss"] = _change(_late(series["actor_loss"][1], config), config)
        detected = _rises(ev["critic_loss"], config) and _falls(ev["actor_loss"], config)
        if enough["episode_return"]:
            ev["episode_return"] = _change(_late(series["episode_return"][1], config), config)
            detected = detected and not _improves(ev["episode_return"], config)
    patterns["q_overestimation"] = {"detected": bool(detected), "decided": bool(decided), "evidence": ev}

    # 3. Late collapse of the reward after it had stabilised.
    key = "episode_return" if enough["episode_return"] else "success_rate"
    col = _collapse(*series[key], config) if enough[key] else {"decided": False}
    decided = col.pop("decided")
    detected = bool(col.pop("detected", False))
    ev = {"series": key, **col} if decided else {}
    if decided and key == "episode_return" and enough["success_rate"]:
        sc = _collapse(*series["success_rate"], config)
        if sc.get("decided"):
            ev["success_rate_collapse"] = bool(sc["detected"])
    patterns["late_collapse"] = {"detected": detected, "decided": bool(decided), "evidence": ev}

    for name, p in patterns.items():
        p["hint"] = CURVE_HINTS[name]
    found = [name for name, p in patterns.items() if p["detected"]]
    if found:
        verdict = "problems"
    elif any(p["decided"] for p in patterns.values()):
        verdict = "healthy"
    else:
        verdict = "undecided"
    return {"patterns": patterns, "detected": found, "verdict": verdict, "points": len(records)}
