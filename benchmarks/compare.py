"""ddpg_jax against the document's own design and against classical IK, in one run on one machine.

    python benchmarks/compare.py                                   # GPU: 1024 envs, 180 s; baseline 60 s
    python benchmarks/compare.py --budget-s 300 --baseline-curve benchmarks/experiments/2026-12-13-baseline-document-long/baseline_document_long-cpu-amd-epyc.json
    python benchmarks/compare.py --num-envs 8 --backend kinematic --budget-s 20 --baseline-budget-s 5 \\
        --eval-episodes 8 --baseline-eval-episodes 4 --final-eval-episodes 8       # tiny, on a CPU

1. **ddpg_jax** at ``--num-envs`` (exactly 1024 by default) with the default preset: trains for
   ``--budget-s`` seconds of training wall-clock (compilation included, evaluation excluded),
   evaluating every ``--eval-every`` chunks on ``--eval-episodes`` fixed pairs on its own backend;
   stops early at ``--target`` success.
2. **The document's baseline** (``benchmarks/baseline_document.py``: one C MuJoCo env, eager
   PyTorch, deque replay) for ``--baseline-budget-s`` seconds on the same machine (its GPU when
   torch sees one), evaluating every ``--baseline-eval-every`` transitions on a small fixed set.
   Its steps to 95% are far beyond a short run: ``--baseline-curve`` takes the JSON of a long run
   (``baseline_document.py --tag long``, e.g. on a CPU machine) whose transitions to the target (or
   best success) are converted to this machine's wall-clock with the rate measured here; the
   report says which figure came from where.
3. **IK** (``benchmarks/baseline_ik.py``): DLS IK + joint interpolation on the final pairs.

Reported: (1) training env transitions/s of both and their ratio; (2) transitions and training
wall-clock to ``--target`` success (or the best reached within the budget, stated as "not reached");
(3) final ``success_rate``, ``final_err``, ``avg_err``, ``jitter`` of all three on the same
``--final-eval-episodes`` pairs (seed 12345) on the same C MuJoCo evaluator, with the IK's time to
goal, path length and cost. Saves ``<out-dir>/compare-<device>.json`` and a PNG of success
against training wall-clock and against transitions.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent.parent

import numpy as np  # noqa: E402

from benchmarks import _common  # noqa: E402

DEFAULT_LONG_RUN_GLOB = "benchmarks/experiments/*/baseline_document_long-*.json"


# ------------------------------------------------------------------------------------ arguments
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    g = p.add_argument_group("ddpg_jax")
    g.add_argument("--num-envs", type=int, default=1024, help="parallel envs (default exactly 1024)")
    g.add_argument("--backend", default="mjx", choices=["mjx", "rigid", "kinematic"])
    g.add_argument("--robot", default="ur5e")
    g.add_argument("--budget-s", type=float, default=180.0, help="training wall-clock budget [s] (compile included, evaluation excluded)")
    g.add_argument("--eval-every", type=int, default=10, help="evaluate every this many chunks")
    g.add_argument("--eval-episodes", type=int, default=1000, help="pairs of ddpg_jax's periodic evaluation (its own backend)")
    g.add_argument(
        "--ddpg-overrides", type=_common.json_object, default={}, help="JSON object of TrainConfig fields over the default preset"
    )
    b = p.add_argument_group("document baseline")
    b.add_argument("--baseline-budget-s", type=float, default=60.0, help="training wall-clock of the baseline here [s]")
    b.add_argument("--baseline-eval-every", type=int, default=5000, help="evaluate every this many transitions")
    b.add_argument("--baseline-eval-episodes", type=int, default=50, help="pairs of its periodic evaluation")
    b.add_argument("--baseline-device", default="auto", help="torch device: auto, cpu, cuda[:N]")
    b.add_argument("--baseline-overrides", type=_common.json_object, default={}, help="JSON object of BaselineConfig fields")
    b.add_argument(
        "--baseline-curve",
        default="auto",
        help=f"JSON of a long baseline run for its steps to the target; 'auto' = newest {DEFAULT_LONG_RUN_GLOB}, 'none' = skip",
    )
    i = p.add_argument_group("IK baseline")
    i.add_argument("--ik-restarts", type=int, default=8)
    c = p.add_argument_group("common")
    c.add_argument("--target", type=float, default=0.95, help="success rate to reach")
    c.add_argument("--final-eval-episodes", type=int, default=200, help="pairs of the final C MuJoCo evaluation of all three")
    c.add_argument("--skip-baseline", action="store_true", help="no document-baseline training here (a --baseline-curve is still read)")
    c.add_argument("--skip-ik", action="store_true")
    c.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR)
    args = p.parse_args(argv)
    for name in ("num_envs", "eval_every", "eval_episodes", "baseline_eval_episodes", "final_eval_episodes", "ik_restarts"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)} is not allowed: a positive integer")
    if args.baseline_eval_every < 0:
        p.error(f"--baseline-eval-every={args.baseline_eval_every} is not allowed: an integer >= 0")
    for name in ("budget_s", "baseline_budget_s"):
        v = getattr(args, name)
        if not (v > 0 and math.isfinite(v)):
            p.error(f"--{name.replace('_', '-')}={v} is not allowed: a positive number of seconds")
    if not 0 < args.target <= 1:
        p.error(f"--target={args.target} is not allowed: a success rate in (0, 1]")
    if args.baseline_curve not in ("auto", "none") and not Path(args.baseline_curve).is_file():
        p.error(f"--baseline-curve={args.baseline_curve!r}: no such file; give a baseline_document JSON, 'auto' or 'none'")
    args.long_run = load_long_run(args.baseline_curve, p.error)
    # Build (and so validate) both configs before anything is compiled or trained.
    try:
        args.ddpg_config = ddpg_config(args)
        args.baseline_config = baseline_config(args)
    except (TypeError, ValueError) as err:
        p.error(str(err))
    return args


def load_long_run(spec: str, error=None) -> dict | None:
    """The long baseline run's record: ``spec`` a path, 'auto' (newest match of the default glob) or 'none'."""
    if spec == "none":
        return None
    if spec == "auto":
        paths = sorted(glob.glob(str(_REPO / DEFAULT_LONG_RUN_GLOB)), key=os.path.getmtime)
        if not paths:
            return None
        spec = paths[-1]
    try:
        record = json.loads(Path(spec).read_text())
    except (OSError, json.JSONDecodeError) as err:
        (error or _raise)(f"--baseline-curve={spec!r} could not be read: {err}")
    if not str(record.get("benchmark", "")).startswith("baseline_document"):
        (error or _raise)(f"--baseline-curve={spec!r} is a {record.get('benchmark')!r} record, not a baseline_document one")
    record["path"] = _common.shown_path(spec)
    return record


def _raise(msg):
    raise ValueError(msg)


def ddpg_config(args):
    """ddpg_jax's TrainConfig: the default preset at ``--num-envs`` with the overrides (validated)."""
    from ddpg_jax.learn.config import preset_config

    try:
        overrides = _common.config_fields(args.ddpg_overrides)
    except ValueError as err:
        raise ValueError(f"--ddpg-overrides: {err}") from None
    preset = overrides.pop("preset", "default")
    base = {"num_envs": args.num_envs, "backend": args.backend, "robot": args.robot, "eval_episodes": args.eval_episodes}
    return preset_config(preset, **{**base, **overrides}).resolved().validate()


def baseline_config(args):
    """The document baseline's config for the run here (validated); the task's sampling as ddpg_jax's."""
    from benchmarks.baseline_document import BaselineConfig

    fields = {f.name for f in dataclasses.fields(BaselineConfig)}
    bad = set(args.baseline_overrides) - fields
    if bad:
        raise ValueError(f"--baseline-overrides: unknown BaselineConfig field(s) {sorted(bad)}; allowed: {sorted(fields)}")
    base = {
        "robot": args.robot,
        "task": args.ddpg_config.task,
        "sample_fraction": args.ddpg_config.env.sample_fraction,
        "budget_s": args.baseline_budget_s,
        "eval_every": args.baseline_eval_every,
        "eval_episodes": args.baseline_eval_episodes,
        "final_eval_episodes": 0,
        "target": args.target,
        "device": args.baseline_device,
    }
    return BaselineConfig(**{**base, **args.baseline_overrides}).validate()


# ------------------------------------------------------------------------------------ ddpg_jax
def train_ddpg_jax(config, budget_s: float, target: float, eval_every: int, log=print) -> dict[str, Any]:
    """Train ``config`` for ``budget_s`` of training wall-clock; the curve, rates and final params.

    ``train_s`` counts from just before the trainer is built (so compilation is in it) and leaves
    out evaluation; ``transitions_per_s`` is the steady rate of the chunks after the first (which
    compiles), as in ``train_throughput.py``.
    """
    import jax

    from ddpg_jax.evaluate.evaluation import make_evaluator, summarize
    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.training.loop import run_chunks

    t_start = time.perf_counter()
    trainer = Trainer(config)
    # the training actor (learner layout) on the evaluation's pairs
    evaluate = make_evaluator(
        trainer.env.robot, trainer.env_config, trainer.learner.policy, config.eval_episodes, config.eval_seed, config.backend
    )
    state = trainer.init()
    per_chunk = config.chunk_steps * config.num_envs
    eval_s, chunk_times, curve, reached = 0.0, [], [], None
    chunk, stop = 0, "total_steps"
    first_chunk_s = None
    for step in run_chunks(trainer, state):  # the training loop's own (metrics fetched: it waits for each chunk)
        state, m, dt, chunk = step.state, step.metrics, step.seconds, step.index
        if chunk == 1:
            first_chunk_s = dt
        else:
            chunk_times.append(dt)
        train_s = time.perf_counter() - t_start - eval_s
        last = chunk == config.num_chunks or train_s >= budget_s
        if chunk % eval_every == 0 or last:
            t1 = time.perf_counter()
            ev = summarize(jax.device_get(evaluate(trainer.policy_actor(state))))
            eval_s += time.perf_counter() - t1
            point = {
                "chunk": chunk,
                "transitions": chunk * per_chunk,
                "train_s": train_s,
                "wall_s": time.perf_counter() - t_start,
                "eval_s": eval_s,
                "updates": int(m["updates"]),
                "train_success_rate": float(m["success_rate"]),
                **{k: ev[k] for k in ("success_rate", "final_err", "avg_err", "jitter")},
            }
            curve.append(point)
            log(
                f"ddpg_jax chunk {chunk}: {point['transitions']:,} transitions, {train_s:.1f} s training, "
                f"success {point['success_rate']:.1%}, final_err {point['final_err']:.3f} m"
            )
            if point["success_rate"] >= target:
                reached, stop = point, "target"
                break
        if train_s >= budget_s:
            stop = "budget"
            break
    steady = sum(chunk_times)
    rate = len(chunk_times) * per_chunk / steady if chunk_times else None
    return {
        "config": config.flat(),
        "trainer": trainer,
        "params": trainer.policy_actor(state),
        "stop_reason": stop,
        "chunks": chunk,
        "transitions": chunk * per_chunk,
        "train_s": time.perf_counter() - t_start - eval_s,
        "eval_s": eval_s,
        "first_chunk_s": first_chunk_s,
        "transitions_per_s": rate,
        "rate_from_chunks": len(chunk_times),
        "updates": int(m["updates"]),
        "target": target,
        "reached": reached,
        "best_success": max((p["success_rate"] for p in curve), default=None),
        "curve": curve,
    }


# ------------------------------------------------------------------------------------ reading results
def to_target(record: dict | None, target: float, rate_here: float | None = None, source: str = "") -> dict | None:
    """Transitions and training wall-clock to ``target`` success from a run record's curve; honest either way.

    Reached: the first evaluation at or above the target. Not reached: the whole run's transitions
    and training time ("not reached within ..."), with the best success and where it was seen.
    With ``rate_here`` (transitions/s measured in this run) the wall-clock is also derived as
    transitions / rate_here, for a record measured on another machine.
    """
    if record is None:
        return None
    curve = record.get("curve") or []
    hit = next((p for p in curve if p["success_rate"] >= target), None)
    best = max(curve, key=lambda p: (p["success_rate"], -p["final_err"]), default=None)
    out: dict[str, Any] = {"source": source, "target": target, "reached": hit is not None}
    if best is None:
        out["note"] = "no evaluation in the record"
        return out
    if hit:
        out.update(transitions=hit["transitions"], train_s=hit["train_s"], success_rate=hit["success_rate"], final_err=hit["final_err"])
    else:
        last = curve[-1]
        out.update(
            transitions=record.get("transitions", last["transitions"]),
            train_s=record.get("train_s", last["train_s"]),
            success_rate=best["success_rate"],
            final_err=last["final_err"],
            best_at_transitions=best["transitions"],
            note=f"not reached within {record.get('transitions', last['transitions']):,} transitions: best {best['success_rate']:.1%} "
            f"at {best['transitions']:,}",
        )
    if rate_here:
        out["derived_train_s"] = out["transitions"] / rate_here
    return out


def long_run_mismatch(long_run: dict, ddpg_config) -> list[str]:
    """How the long baseline run's task differs from ddpg_jax's here (its curve is then not comparable)."""
    cfg = long_run.get("config") or {}
    out = []
    for key in ("robot", "task", "sample_fraction", "eval_seed"):
        if key in cfg and cfg[key] != ddpg_config.get(key):
            out.append(f"the long baseline run ({long_run['path']}) has {key}={cfg[key]!r}, ddpg_jax here {ddpg_config.get(key)!r}")
    return out


def ratio(a, b):
    return a / b if a is not None and b not in (None, 0) else None


def summarize_comparison(ddpg: dict, base: dict | None, long_run: dict | None, finals: dict, ik: dict | None, target: float) -> dict:
    """The three answers (rates, time to target, final quality) with their ratios and sources."""
    base_rate = base["transitions_per_s"] if base else None
    long_rate = long_run.get("transitions_per_s") if long_run else None
    rate_for_derivation = base_rate or long_rate
    t_ddpg = to_target(ddpg, target, source="ddpg_jax, measured in this run")
    t_base = to_target(base, target, source="document baseline, measured in this run") if base else None
    t_long = None
    if long_run:
        dev = long_run.get("device", {}).get("device_kind", "?")
        how = "this run's measured baseline rate" if base_rate else f"its own rate ({dev})"
        t_long = to_target(
            long_run,
            target,
            rate_for_derivation,
            source=f"document baseline, long run {long_run['path']} on {dev}; wall-clock derived from {how}",
        )
    # The baseline's figure to quote: reached here > reached in the long run > best of the long run > best here.
    candidates = [t for t in (t_base, t_long) if t]
    quote = next((t for t in candidates if t.get("reached")), None) or (t_long or t_base)
    base_time = None
    if quote:
        base_time = quote.get("derived_train_s") if quote is t_long else quote.get("train_s")
    time_ratio, time_note = None, None
    if t_ddpg and t_ddpg.get("reached") and quote and quote.get("reached"):
        time_ratio = ratio(base_time, t_ddpg["train_s"])
        time_note = "both reached the target"
    elif t_ddpg and t_ddpg.get("reached") and quote and base_time:
        time_ratio = ratio(base_time, t_ddpg["train_s"])
        time_note = "ddpg_jax reached the target; the baseline did not within its run: the ratio is a lower bound"
    elif t_ddpg:
        time_note = "ddpg_jax did not reach the target within its budget: no time ratio"
    return {
        "transitions_per_s": {
            "ddpg_jax": ddpg["transitions_per_s"],
            "baseline": base_rate,
            "baseline_long_run": long_rate,
            "ratio": ratio(ddpg["transitions_per_s"], base_rate),
        },
        "to_target": {
            "ddpg_jax": t_ddpg,
            "baseline_here": t_base,
            "baseline_long_run": t_long,
            "baseline_quoted": quote,
            "baseline_quoted_train_s": base_time,
            "wall_clock_ratio": time_ratio,
            "note": time_note,
            "transitions_ratio": ratio(quote.get("transitions"), t_ddpg.get("transitions"))
            if quote and t_ddpg and t_ddpg.get("reached") and quote.get("reached")
            else None,
        },
        "final": finals,
        "ik": {k: v for k, v in ik.items() if k != "per_episode"} if ik else None,
    }


# ------------------------------------------------------------------------------------ output
FINAL_KEYS = ("episodes", "success_rate", "final_err", "avg_err", "jitter", "first_reach_step", "hold_fraction")


def render(summary: dict) -> str:
    r = summary["transitions_per_s"]
    lines = ["## (1) training env transitions/s", ""]
    lines.append(
        _common.markdown_table(
            [
                {"method": "ddpg_jax", "tps": r["ddpg_jax"]},
                {"method": "document baseline (this machine)", "tps": r["baseline"]},
                {"method": "document baseline (long run's machine)", "tps": r["baseline_long_run"]},
            ],
            [("method", "method"), ("transitions/s", "tps")],
        )
    )
    lines.append(f"\nratio ddpg_jax / baseline: {_fmt_ratio(r['ratio'])}")
    t = summary["to_target"]
    lines += ["", f"## (2) to {_target(summary):.0%} success", ""]
    rows = []
    for key, label in (
        ("ddpg_jax", "ddpg_jax"),
        ("baseline_here", "document baseline (this run)"),
        ("baseline_long_run", "document baseline (long run)"),
    ):
        v = t.get(key)
        if v:
            rows.append(
                {
                    "method": label,
                    "reached": v.get("reached"),
                    "transitions": v.get("transitions"),
                    "train_s": v.get("train_s"),
                    "derived_s": v.get("derived_train_s"),
                    "success": v.get("success_rate"),
                    "final_err": v.get("final_err"),
                    "source": v.get("source"),
                }
            )
    lines.append(
        _common.markdown_table(
            rows,
            [
                ("method", "method"),
                ("reached", "reached"),
                ("transitions (to target, else run total)", "transitions"),
                ("training s measured", "train_s"),
                ("training s derived", "derived_s"),
                ("success (best if not reached)", "success"),
                ("final_err [m] (last eval)", "final_err"),
                ("source", "source"),
            ],
        )
    )
    lines.append(f"\nwall-clock ratio baseline / ddpg_jax: {_fmt_ratio(t['wall_clock_ratio'])} ({t['note']})")
    lines += ["", "## (3) final evaluation (same pairs, C MuJoCo)", ""]
    rows = [{"method": k, **v} for k, v in summary["final"].items() if v]
    lines.append(_common.markdown_table(rows, ["method", *FINAL_KEYS]))
    if summary.get("ik"):
        ik = summary["ik"]
        lines.append(
            f"\nIK: time to goal {_num(ik.get('time_to_goal_s_mean'))} s, TCP path {_num(ik.get('tcp_path_length_m'))} m "
            f"({_num(ik.get('path_over_straight_line'))} x the straight line), plan {_num(ik.get('plan_ms_per_arm'))} ms per arm "
            f"on {ik.get('ik_device')}, IK converged {_num(ik.get('ik_converged_fraction'))}"
        )
    return "\n".join(lines)


def _target(summary):
    t = summary["to_target"].get("ddpg_jax") or {}
    return t.get("target", 0.95)


def _num(x):
    return "-" if x is None else f"{x:.3g}"


def _fmt_ratio(x):
    return "-" if x is None else f"{x:,.1f}x"


def plot(
    path: Path,
    ddpg: dict,
    base: dict | None,
    long_run: dict | None,
    ik: dict | None,
    target: float,
    rate_here: float | None,
    title: str = "",
) -> Path:
    """Success (top) and final_err (bottom) against training wall-clock (left) and transitions (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex="col")
    series = [("ddpg_jax", ddpg["curve"], "train_s", "-", "C0")]
    if base:
        series.append(("document baseline (this run)", base["curve"], "train_s", "-", "C1"))
    if long_run and long_run.get("curve"):
        dev = long_run.get("device", {}).get("device_kind", "?")
        if rate_here:
            pts = [{**p, "derived_s": p["transitions"] / rate_here} for p in long_run["curve"]]
            series.append((f"document baseline, long run ({dev}), wall-clock at this run's rate", pts, "derived_s", "--", "C1"))
        else:
            series.append((f"document baseline, long run ({dev}), its own wall-clock", long_run["curve"], "train_s", "--", "C1"))
    for row, metric in enumerate(("success_rate", "final_err")):
        for col, xkey in enumerate((None, "transitions")):
            ax = axes[row, col]
            for label, curve, tkey, ls, color in series:
                if curve:
                    xs = [max(p[xkey or tkey], 1e-3) for p in curve]
                    ax.plot(xs, [p[metric] for p in curve], ls, color=color, marker="o", ms=3, label=label)
            if metric == "success_rate":
                ax.axhline(target, color="gray", ls=":", lw=1, label=f"target {target:.0%}")
                ax.set_ylim(-0.02, 1.02)
            if ik:
                ax.axhline(ik[metric], color="C2", ls="-.", lw=1.2, label=f"IK + interpolation (no training): {ik[metric]:.3g}")
            ax.set_xscale("log")
            ax.set_ylabel({"success_rate": "evaluation success rate", "final_err": "evaluation final_err [m]"}[metric])
            ax.grid(alpha=0.3)
    axes[1, 0].set_xlabel("training wall-clock [s] (evaluation excluded)")
    axes[1, 1].set_xlabel("env transitions")
    axes[0, 1].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the comparison; returns the saved payload with ``"path"`` and ``"png"`` added."""
    args = parse_args(argv)
    from benchmarks import baseline_document, baseline_ik
    from ddpg_jax.core import utils

    utils.enable_compilation_cache()
    import jax

    info = _common.device_info()
    print(f"device: {info['device_kind']} ({info['backend']}), jax {info['versions']['jax']}", flush=True)
    cfg = args.ddpg_config

    print(f"ddpg_jax: {cfg.num_envs} envs, preset {cfg.preset}, backend {cfg.backend}, budget {args.budget_s:g} s", flush=True)
    ddpg = train_ddpg_jax(cfg, args.budget_s, args.target, args.eval_every)
    trainer, params = ddpg.pop("trainer"), ddpg.pop("params")

    base = None
    if not args.skip_baseline:
        bcfg = args.baseline_config
        print(f"document baseline: {bcfg.device} torch, budget {bcfg.budget_s:g} s", flush=True)
        base = baseline_document.train(bcfg, log=lambda m: print("baseline " + m, flush=True))
        agent = base.pop("agent")

    robot, env_cfg = trainer.env.robot, trainer.env_config
    q0, goal_q = baseline_ik.eval_pairs(robot, env_cfg, args.final_eval_episodes, cfg.eval_seed)
    policy = jax.jit(trainer.learner.policy)
    finals: dict[str, Any] = {}
    t0 = time.perf_counter()
    finals["ddpg_jax"] = baseline_document.evaluate_policy(robot, env_cfg, lambda o: np.asarray(policy(params, o)), q0, goal_q)
    finals["ddpg_jax"]["seconds"] = time.perf_counter() - t0
    if base is not None:
        t0 = time.perf_counter()
        finals["document baseline (this run)"] = baseline_document.evaluate_policy(robot, env_cfg, agent.act_batch, q0, goal_q)
        finals["document baseline (this run)"]["seconds"] = time.perf_counter() - t0
        base["final_eval"] = finals["document baseline (this run)"]
    long_run = args.long_run
    if long_run and long_run.get("final_eval"):
        fe = long_run["final_eval"]
        finals[f"document baseline (long run, {fe.get('episodes')} pairs)"] = {k: fe.get(k) for k in FINAL_KEYS}
    ik = None
    if not args.skip_ik:
        ik = baseline_ik.run(robot, env_cfg, q0, goal_q, baseline_ik.IKConfig(restarts=args.ik_restarts))
        finals["IK + interpolation"] = {k: ik.get(k) for k in FINAL_KEYS}
    for v in finals.values():
        for k in list(v):
            if k not in FINAL_KEYS and k != "seconds":
                v.pop(k)

    summary = summarize_comparison(ddpg, base, long_run, finals, ik, args.target)
    warnings = long_run_mismatch(long_run, cfg) if long_run else []
    for w in warnings:
        print(f"warning: {w}", flush=True)
    payload = {
        "config": {
            "ddpg_jax": ddpg["config"],
            "baseline": base["config"] if base else None,
            "baseline_curve": long_run["path"] if long_run else None,
            "target": args.target,
            "final_eval_episodes": args.final_eval_episodes,
            "eval_seed": cfg.eval_seed,
            "budget_s": args.budget_s,
            "baseline_budget_s": args.baseline_budget_s,
        },
        "summary": summary,
        "warnings": warnings,
        "ddpg_jax": ddpg,
        "baseline": base,
        "baseline_long_run": {
            k: long_run.get(k)
            for k in (
                "path",
                "date_utc",
                "device",
                "transitions",
                "train_s",
                "transitions_per_s",
                "reached",
                "best_success",
                "curve",
                "final_eval",
                "note",
            )
        }
        if long_run
        else None,
        "notes": [
            "train_s: training wall-clock, evaluation excluded; ddpg_jax's includes the trainer's construction and compilation.",
            "transitions_per_s: ddpg_jax's steady rate over the chunks after the first (compiling) one; the baseline's over its whole loop.",
            "final: every method on the same final_eval_episodes pairs (eval_seed) on ddpg_jax's C MuJoCo evaluator; "
            "the long run's row is its own final evaluation (its pair count).",
            "to_target.baseline_long_run: transitions from the long run's curve; derived_train_s = those transitions / "
            "this run's measured baseline rate (the baseline is one env: its wall-clock is transitions / rate).",
        ],
    }
    path = _common.save_results("compare", payload, args.out_dir, info=info)
    title = f"{cfg.robot} {cfg.task}, {info['device_kind']}: ddpg_jax {cfg.num_envs} envs ({cfg.backend}) vs the document's design vs IK"
    png = plot(path.with_suffix(".png"), ddpg, base, long_run, ik, args.target, summary["transitions_per_s"]["baseline"], title)
    print()
    print(render(summary))
    print(f"\nsaved {path} and {png}")
    return {**payload, "path": str(path), "png": str(png)}


if __name__ == "__main__":
    main()
    sys.exit(0)
