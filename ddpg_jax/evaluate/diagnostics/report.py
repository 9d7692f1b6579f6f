"""The overall verdict of a rollout's episodes (:func:`summarize`) and its ``report.md`` / ``report.json``."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ddpg_jax.evaluate.diagnostics.config import (
    CURVE_HINTS,
    REMEDY_FLAGS_NOTE,
    VERDICT_FLAWED,
    VERDICT_NOT_CONVERGED,
    VERDICT_OK,
    VERDICT_POOR,
    VERDICTS,
    DiagnosticsConfig,
)

# ------------------------------------------------------------------------------------------------
# Summary and report
# ------------------------------------------------------------------------------------------------


def summarize(episodes: Sequence[dict], curves: dict | None = None, config: DiagnosticsConfig | None = None) -> dict[str, Any]:
    """Overall verdict of a set of analysed episodes (and optionally the curves).

    ``"ok"`` when at least ``overall_ok_fraction`` of the episodes are ok and no curve pattern is
    detected; else "reaches, with flaws" when that many end on the goal (ok or flawed); otherwise the
    more frequent of the two failure verdicts (ties: "did not converge").
    """
    config = config or DiagnosticsConfig()
    counts = {v: 0 for v in VERDICTS}
    failure_counts: dict[str, int] = {}
    remedies: dict[str, str] = {}
    for ep in episodes:
        counts[ep["verdict"]] += 1
        for name in list(ep.get("failures", [])) + list(ep.get("warnings", [])):
            failure_counts[name] = failure_counts.get(name, 0) + 1
        remedies.update(ep.get("remedies", {}))
    n = len(episodes)
    curve_problems = list(curves["detected"]) if curves else []
    if n and counts[VERDICT_OK] >= config.overall_ok_fraction * n and not curve_problems:
        verdict = VERDICT_OK
    elif n and counts[VERDICT_OK] >= config.overall_ok_fraction * n:
        verdict = "ok (training curves show problems)"
    elif n and counts[VERDICT_OK] + counts[VERDICT_FLAWED] >= config.overall_ok_fraction * n:
        verdict = VERDICT_FLAWED + (" (training curves show problems)" if curve_problems else "")
    elif not n:
        verdict = "problems in the training curves" if curve_problems else "no episodes"
    elif counts[VERDICT_NOT_CONVERGED] >= counts[VERDICT_POOR]:
        verdict = VERDICT_NOT_CONVERGED
    else:
        verdict = VERDICT_POOR
    for name in curve_problems:
        remedies[name] = CURVE_HINTS[name]
    return {
        "verdict": verdict,
        "episodes": n,
        "verdict_counts": counts,
        "failure_counts": dict(sorted(failure_counts.items(), key=lambda kv: -kv[1])),
        "curve_patterns": curve_problems,
        "remedies": remedies,
        "success_rate": float(np.mean([ep["metrics"]["success"] for ep in episodes])) if n else None,
    }


def to_plain(obj: Any) -> Any:
    """Recursively convert numpy scalars/arrays and tuples to JSON-plain Python; NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_plain(dataclasses.asdict(obj))
    if hasattr(obj, "item"):  # 0-d jax / numpy-like arrays
        return to_plain(obj.item())
    return str(obj)


def _normalise_result(result: Any) -> dict[str, Any]:
    if isinstance(result, dict) and "verdict" in result and "checks" in result:
        result = {"episodes": [result]}
    elif isinstance(result, (list, tuple)):
        result = {"episodes": list(result)}
    elif not isinstance(result, dict):
        raise TypeError("write_report: pass an analyze_episode dict, a list of them, or {'episodes': [...], 'curves': ...}")
    out = dict(result)
    out.setdefault("episodes", [])
    if "overall" not in out:
        out["overall"] = summarize(out["episodes"], out.get("curves"))
    return out


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _steps(steps: Sequence[int], limit: int = 20) -> str:
    steps = list(steps)
    if not steps:
        return "-"
    text = ", ".join(str(s) for s in steps[:limit])
    return text + (f", ... ({len(steps)} in all)" if len(steps) > limit else "")


def _episode_markdown(i: int, ep: dict, out_dir: Path) -> list[str]:
    m, c = ep["metrics"], ep["checks"]
    name = ep.get("name", f"episode {i}")
    lines = [f"### {name}: {ep['verdict']}", ""]
    lines.append(
        f"final_err {_fmt(m['final_err'])} m, avg_err {_fmt(m['avg_err'])} m, min_err {_fmt(m['min_err'])} m, "
        f"initial {_fmt(m['initial_err'])} m, first within the success radius at step {m['first_reach_step']} "
        f"of {m['steps']}, success {m['success']}."
    )
    lines += ["", "| check | flagged | details |", "|---|---|---|"]
    j = c["jitter"]
    jd = f"threshold {_fmt(j['threshold'])} (typical {_fmt(j['typical_change'])}), max {_fmt(j['max_change'])}"
    if j["events"]:
        spikes = [f"{e['step']} (joints {e['joints']}, spike)" for e in j["events"] if e["kind"] == "spike"]
        if spikes:
            jd += "; jitter at steps " + _steps(spikes, 10)
    if j["abrupt_steps"]:
        jd += "; abrupt (not undone, not failing) at steps " + _steps(j["abrupt_steps"], 10)
    if j["chatter_joints"]:
        jd += f"; persistent chatter on joints {j['chatter_joints']}"
    lines.append(f"| action jitter | {j['flagged']} | {jd} |")
    jp = c["jump"]
    jpd = f"typical {_fmt(jp['typical_displacement'])} m/step, max {_fmt(jp['max_displacement'])} m"
    if jp["events"]:
        jpd += "; " + _steps(
            [
                f"step {e['step']} ({_fmt(e['displacement'])} m, manip {_fmt(e['manipulability'])}, "
                f"cond {_fmt(e['cond'])}, near singular {e['near_singular']})"
                for e in jp["events"]
            ],
            10,
        )
    lines.append(f"| TCP jumps | {jp['flagged']} | {jpd} |")
    o = c["oscillation"]
    lines.append(
        f"| oscillation at the goal | {o['flagged']} | {o['crossings']} crossings ({o['axis_crossings']} through the "
        f"goal, {o['radial_reversals']} radial reversals) in {o['steps_in_radius']} steps within the radius; "
        f"crossing steps {_steps(o['crossing_steps'])} |"
    )
    jl = c["joint_limits"]
    jld = ", ".join(f"joint {h['joint']} {h['side']} at steps {_steps(h['steps'], 8)}" for h in jl["hits"]) or "-"
    lines.append(f"| joint limits (warning) | {jl['flagged']} | {jld} |")
    s = c["singularity"]
    sd = (
        f"{len(s['steps'])} steps near singular, min manip {_fmt(s['min_manipulability'])}, max cond {_fmt(s['max_cond'])}"
        if s.get("available")
        else "no manipulability recorded"
    )
    lines.append(f"| near singular (warning) | {s['flagged']} | {sd} |")
    d = c["detour"]
    lines.append(
        f"| detour | {d['flagged']} | ratio {_fmt(d['ratio'])} (path {_fmt(d['path_length'])} m / straight "
        f"{_fmt(d['straight_line'])} m, to step {d['end_step']}; threshold {_fmt(d['threshold'])}) |"
    )
    sp = c["sprint"]
    lines.append(
        f"| last-moment sprint | {sp['flagged']} | avg_err / initial {_fmt(sp['avg_over_initial'])}"
        f"{'; ' + '; '.join(sp['reasons']) if sp['reasons'] else ''} |"
    )
    if ep["remedies"]:
        lines += ["", "Remedies:", ""]
        lines += [f"- **{k}**: {v}" for k, v in ep["remedies"].items()]
    if ep.get("plots"):
        lines += [""] + [_image(p, out_dir) for p in ep["plots"]]
    lines.append("")
    return lines


def _image(path: Any, out_dir: Path) -> str:
    """A Markdown image link to ``path``, relative to ``out_dir`` when it lies inside it."""
    rel = Path(path)
    try:
        rel = rel.resolve().relative_to(out_dir.resolve())
    except ValueError:
        pass
    return f"![{rel.name}]({rel.as_posix()})"


def _summary_table(episodes: Sequence[dict]) -> list[str]:
    lines = ["| episode | verdict | final_err [m] | avg_err [m] | first reach | failures | warnings |", "|---|---|---|---|---|---|---|"]
    for i, ep in enumerate(episodes):
        m = ep["metrics"]
        lines.append(
            f"| {ep.get('name', f'episode {i}')} | {ep['verdict']} | {_fmt(m['final_err'])} | {_fmt(m['avg_err'])} | "
            f"{m['first_reach_step']} | {', '.join(ep['failures']) or '-'} | {', '.join(ep['warnings']) or '-'} |"
        )
    return lines + [""]


def _key_values(title: str, values: dict) -> list[str]:
    lines = [f"## {title}", "", "| | |", "|---|---|"]
    for k, v in values.items():
        if isinstance(v, (dict, list)):
            v = json.dumps(v)
        lines.append(f"| {k} | {_fmt(v)} |")
    return lines + [""]


def write_report(result: Any, out_dir: str | Path) -> dict[str, Path]:
    """Write ``report.md`` and ``report.json`` into ``out_dir``; returns their paths.

    ``result`` is an :func:`analyze_episode` dict, a list of them, or a dict with ``episodes``
    (list), optionally ``curves`` (:func:`analyze_curves`), ``overall`` (:func:`summarize`, computed
    when absent), ``plots`` (list of PNG paths, linked from the Markdown), ``rollout`` and
    ``evaluation`` (flat dicts shown as key/value tables) and any plain metadata. Episodes may
    carry a ``name`` and ``plots`` (PNG paths shown under the episode). The Markdown opens with the
    overall verdict and a one-row-per-episode summary table. The JSON is plain (numpy types
    converted, NaN/inf -> null).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = _normalise_result(result)
    plain = to_plain(res)
    json_path = out_dir / "report.json"
    json_path.write_text(json.dumps(plain, indent=2, allow_nan=False) + "\n")

    ov = plain["overall"]
    lines = ["# Frozen-policy rollout report", "", f"**Overall verdict: {ov['verdict']}**", ""]
    counts = ", ".join(f"{v}: {n}" for v, n in ov["verdict_counts"].items())
    lines.append(f"{ov['episodes']} episodes ({counts}); success rate {_fmt(ov['success_rate'])}.")
    if ov["failure_counts"]:
        lines.append("Failures and warnings: " + ", ".join(f"{k} x{n}" for k, n in ov["failure_counts"].items()) + ".")
    lines.append("")
    if plain["episodes"]:
        lines += _summary_table(plain["episodes"])
    if isinstance(plain.get("rollout"), dict):
        lines += _key_values("Rollout", plain["rollout"])
    if isinstance(plain.get("evaluation"), dict):
        lines += _key_values("Evaluation (means over the episodes)", plain["evaluation"])
    if ov["remedies"]:
        lines += ["## Remedies", "", REMEDY_FLAGS_NOTE, ""] + [f"- **{k}**: {v}" for k, v in ov["remedies"].items()] + [""]
    curves = plain.get("curves")
    if curves:
        lines += ["## Training curves", "", f"Verdict: {curves['verdict']}.", "", "| pattern | detected | hint |", "|---|---|---|"]
        for name, p in curves["patterns"].items():
            det = p["detected"] if p["decided"] else "undecided"
            lines.append(f"| {name} | {det} | {p['hint'] if p['detected'] else '-'} |")
        lines.append("")
    if plain["episodes"]:
        lines += ["## Episodes", ""]
        for i, ep in enumerate(plain["episodes"]):
            lines += _episode_markdown(i, ep, out_dir)
    plots = plain.get("plots")
    if plots:
        lines += ["## Plots", ""] + [_image(p, out_dir) for p in plots] + [""]
    md_path = out_dir / "report.md"
    md_path.write_text("\n".join(lines))
    return {"markdown": md_path, "json": json_path}
