"""Export parity: a run's exported actor.pt, driven in C MuJoCo by a consumer built from its
metadata alone, against the JAX evaluation of the run's checkpoint, on the same start/goal pairs.

1. JAX side: the checkpointed actor (``ddpg_jax.runs.rundir.load_actor_params``) on the evaluation's
   fixed pairs (the run's ``eval_seed``) with the evaluator ``ddpg_jax.evaluate.evaluation.make_evaluator``
   uses for the backend: ``evaluation.make_jax_evaluator`` (mjx, kinematic) or
   ``evaluation.evaluate_cpu`` (cpu: the C MuJoCo twin); the per-episode figures are kept.
2. Consumer: ``realtime.load_actor(actor.pt)`` and ``realtime.RealtimeArm(metadata)``, unpaced, one
   episode after another on the same pairs for the evaluation horizon: observation -> TorchScript
   (one thread, batch 1) -> ``arm.act``; distance and orientation error from the arm's own state,
   scored by ``evaluation.task_metrics`` (success = final distance under the success radius; pose
   runs also within the angle tolerance), as the JAX evaluator scores them.
3. Both success rates and their difference in points (the check: within 1 point), final_err median
   and p90 of both, per-episode agreement (success, max |final_err difference|), wall times; saved
   to ``<out-dir>/export_parity_<backend>-<device>.json`` with the per-episode figures.

The default backend is the run's own (``ddpg_jax.evaluate.evaluation.backend_for``: MJX on a CPU-only
machine becomes cpu), so a kinematic or MJX run measures the sim-to-sim gap to C MuJoCo physics;
``--backend cpu`` puts both sides on the same physics and measures the export alone. Track runs:
the consumer's goal moves along the JAX evaluation's loops (``goal_sequences``), and the check is
the median tracking RMS of both sides within 10% (``TRACK_TOLERANCE``).

    python scripts/export.py runs/ur5e                                     # writes runs/ur5e/actor.pt
    python benchmarks/export_parity.py runs/ur5e                           # 1000 pairs, the run's backend
    python benchmarks/export_parity.py runs/ur5e --backend cpu             # both sides on C MuJoCo
    python benchmarks/export_parity.py runs/ur5e --actor out/actor.pt --episodes 200 --out-dir /tmp/parity
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks import _common

BACKENDS = ("mjx", "kinematic", "rigid", "cpu")
TOLERANCE_POINTS = 1.0
"""The check: the two success rates differ by at most this many percentage points."""
TRACK_TOLERANCE = 0.10
"""The check of a track run: the two median tracking RMS distances differ by at most this fraction."""
SCORED_FIELDS = (
    "horizon",
    "success_radius",
    "pose_task",
    "orientation_tolerance_deg",
    "goal_mode",
    "physics_dt",
    "decimation",
    "action_mode",
)
"""Task fields both sides must share (the run's config.json and the actor's metadata)."""


class Refused(Exception):
    """Bad input: main prints ``error: <message>`` on one line and exits 2."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "run_dir", type=Path, help="a training run directory (config.json, checkpoints/); one seed's seed_<n>/ of a multi-seed run"
    )
    p.add_argument("--actor", type=Path, default=None, help="the exported actor (default RUN_DIR/actor.pt)")
    p.add_argument("--episodes", type=int, default=1000, help="start/goal pairs (default 1000)")
    p.add_argument("--backend", default=None, help="JAX side: mjx, kinematic or cpu (default: the run's own, as final_evaluation)")
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR, help="where the JSON goes (default benchmarks/results)")
    return p.parse_args(argv)


def _check_inputs(args: argparse.Namespace) -> dict[str, Any]:
    """Everything that can be refused without touching a device: returns the run's config.json and the actor's metadata."""
    from ddpg_jax.evaluate.rollout import RolloutError, read_actor_metadata
    from ddpg_jax.runs.rundir import RunDirError, read_run_config, seed_dirs, several_runs_error

    if args.episodes < 1:
        raise Refused(f"--episodes={args.episodes}: it must be an integer >= 1")
    if args.backend is not None and args.backend not in BACKENDS:
        raise Refused(f"--backend={args.backend!r}; allowed: {', '.join(BACKENDS)}")
    if not args.run_dir.is_dir():
        raise Refused(f"{args.run_dir}: no such run directory")
    try:
        run_config = read_run_config(args.run_dir)
        if seed_dirs(args.run_dir):
            raise several_runs_error(args.run_dir, "compare")
    except RunDirError as err:
        raise Refused(str(err)) from None
    actor = args.actor if args.actor is not None else args.run_dir / "actor.pt"
    if not actor.is_file():
        out = "" if args.actor is None else f" --out {actor}"
        raise Refused(f"{actor}: no such file; export the run first: python scripts/export.py {args.run_dir}{out}")
    try:
        meta = read_actor_metadata(actor)
    except RolloutError as err:
        raise Refused(str(err)) from None
    exported = (meta.get("run") or {}).get("run_id")
    if exported != run_config.get("run_id"):
        raise Refused(
            f"{actor} is an export of run {exported!r}, {args.run_dir} is run {run_config.get('run_id')!r}: "
            f"re-export it with python scripts/export.py {args.run_dir}"
        )
    env_meta, env_run = meta.get("env_config") or {}, run_config.get("env") or {}
    differ = [k for k in SCORED_FIELDS if env_meta.get(k) != env_run.get(k)]
    if differ:
        raise Refused(f"{actor}'s task differs from {args.run_dir}'s in {', '.join(differ)}: re-export it with scripts/export.py")
    return {"actor": actor, "run_config": run_config, "metadata": meta}


def jax_side(robot, env_cfg, policy, params, backend: str, episodes: int, seed: int):
    """(per-episode metrics, q0, goal_q, paths) of the JAX evaluation on ``backend``
    (``evaluation.evaluate_episodes``), the pairs it ran (``rollout.start_goal_pairs``) and, for
    moving goals, their loops ((path_end, path_side), ``evaluation.eval_goal_paths``; else None)."""
    import jax
    import numpy as np

    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.evaluate.rollout import start_goal_pairs

    per_episode = evaluation.evaluate_episodes(robot, env_cfg, policy, params, episodes, seed, backend)
    q0, goal_q = start_goal_pairs(robot, env_cfg, episodes, seed)
    paths = None
    if env_cfg.goal_mode == "moving":
        probe = evaluation.pair_probe(robot, env_cfg)
        keys, _, probe_goal = evaluation.eval_set(probe, episodes, seed)
        paths = tuple(np.asarray(x) for x in jax.device_get(evaluation.eval_goal_paths(probe, keys, probe_goal)))
    return {k: np.asarray(v) for k, v in per_episode.items()}, q0, goal_q, paths


def goal_sequences(robot, env_config, q0, goal_q, paths, horizon: int):
    """Each episode's goal after every control step, (N, horizon + 1, 3) positions and (N, horizon + 1,
    3, 3) rotations (index 0: the start), as the task moves it along its loop (``CpuReachEnv``: the
    goal's motion depends on its loop alone, not on the arm)."""

    import numpy as np

    from ddpg_jax.envs.cpu import CpuReachEnv

    cfg = dataclasses.replace(env_config, terminate_on_success=False, horizon=horizon, payload_mass_max=0.0)
    env = CpuReachEnv(robot, cfg, seed=0)
    pos = np.zeros((len(q0), horizon + 1, 3))
    rot = np.zeros((len(q0), horizon + 1, 3, 3))
    for i in range(len(q0)):
        env.reset_to(q0[i], goal_q[i], path_end=paths[0][i], path_side=paths[1][i])
        pos[i, 0], rot[i, 0] = env.goal_pos, env.goal_rot
        for t in range(horizon):
            env.step(np.zeros(6))
            pos[i, t + 1], rot[i, t + 1] = env.goal_pos, env.goal_rot
    return pos, rot


def consumer_side(actor, arm, q0, goal_q, goals=None) -> dict[str, Any]:
    """The exported actor on ``arm`` (a ``RealtimeArm`` of its metadata) from each (q0[i], goal_q[i]),
    unpaced, batch 1 on one torch thread: per-episode metrics (``evaluation.task_metrics``) of the
    distances and orientation errors of the arm's own state after each control step. ``goals``:
    moving goals' :func:`goal_sequences` (the goal the arm sees and is scored against at each step)."""
    import numpy as np
    import torch

    from ddpg_jax.evaluate import evaluation

    env_cfg = arm.env_config
    horizon = evaluation.eval_horizon(env_cfg)
    n = len(q0)
    dist, rot = np.zeros((n, horizon)), np.zeros((n, horizon))
    final_speed = np.zeros(n)
    rot_slice, rot_scale = next((sl, s) for name, sl, s in arm.layout if name == "tcp_rot_error")
    obs_t = torch.from_numpy(arm.obs.reshape(1, -1))  # shares the arm's observation buffer
    module = actor.module
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode():
            for i in range(n):
                goal_pos, goal_rot = arm.tcp_pose(goal_q[i]) if goals is None else (goals[0][i, 0], goals[1][i, 0])
                arm.reset(q0[i])
                prev = np.zeros(6, np.float32)
                arm.observe(goal_pos, goal_rot, prev)
                for t in range(horizon):
                    action = np.clip(module(obs_t)[0].numpy(), -1.0, 1.0)
                    arm.act(action)
                    prev = action
                    if goals is not None:  # the goal has moved on by this step
                        goal_pos, goal_rot = goals[0][i, t + 1], goals[1][i, t + 1]
                    obs = arm.observe(goal_pos, goal_rot, prev)  # the next step's observation
                    d = arm.tcp_pos - goal_pos
                    r = obs[rot_slice].astype(np.float64) / rot_scale
                    dist[i, t], rot[i, t] = math.sqrt(float(d @ d)), math.sqrt(float(r @ r))
                final_speed[i] = arm.tcp_speed
    finally:
        torch.set_num_threads(threads)
    metrics = evaluation.task_metrics(dist, rot, env_cfg, np)
    metrics["final_tcp_speed"] = final_speed
    return metrics


def compare(jax_ep: dict, con_ep: dict, pose: bool, track: bool = False) -> dict[str, Any]:
    """Rates, differences and per-episode agreement of the two sides' per-episode metrics; for track
    runs also the median tracking RMS of each side and their relative difference (the check: within
    ``TRACK_TOLERANCE``)."""
    import numpy as np

    out: dict[str, Any] = {}
    for key in ("success", "pose_success") if pose else ("success",):
        a, b = np.asarray(jax_ep[key]) > 0, np.asarray(con_ep[key]) > 0
        out[f"jax_{key}_rate"], out[f"consumer_{key}_rate"] = float(a.mean()), float(b.mean())
        out[f"{key}_diff_points"] = 100.0 * (float(b.mean()) - float(a.mean()))
        out[f"{key}_agreement"] = float(np.mean(a == b))
        out[f"{key}_disagreeing_episodes"] = int(np.sum(a != b))
    diff = np.abs(np.asarray(con_ep["final_err"], np.float64) - np.asarray(jax_ep["final_err"], np.float64))
    out["final_err_abs_diff_max"] = float(diff.max())
    out["final_err_abs_diff_median"] = float(np.median(diff))
    if pose:  # the final orientation error [deg] (pose_metrics)
        rot = np.abs(np.asarray(con_ep["final_rot_err_deg"], np.float64) - np.asarray(jax_ep["final_rot_err_deg"], np.float64))
        out["final_rot_err_deg_abs_diff_max"] = float(rot.max())
    if track:
        a, b = np.median(np.asarray(jax_ep["track_rms"], np.float64)), np.median(np.asarray(con_ep["track_rms"], np.float64))
        out["jax_track_rms_median"], out["consumer_track_rms_median"] = float(a), float(b)
        out["track_rms_relative_diff"] = float((b - a) / max(a, 1e-12))
        out["jax_track_success_rate"] = float(np.mean(np.asarray(jax_ep["track_success"]) > 0))
        out["consumer_track_success_rate"] = float(np.mean(np.asarray(con_ep["track_success"]) > 0))
        out["within_tolerance"] = abs(out["track_rms_relative_diff"]) <= TRACK_TOLERANCE
        return out
    out["within_tolerance"] = abs(out["success_diff_points"]) <= TOLERANCE_POINTS and (
        not pose or abs(out["pose_success_diff_points"]) <= TOLERANCE_POINTS
    )
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the saved payload with ``"path"`` (the JSON file) added.
    Bad input prints one ``error:`` line and raises ``SystemExit(2)`` before any compile."""
    args = parse_args(argv)
    try:
        checked = _check_inputs(args)
    except Refused as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    from ddpg_jax.core import utils

    utils.enable_compilation_cache()
    import numpy as np

    from ddpg_jax.deploy import realtime
    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.runs.checkpoint import CheckpointError
    from ddpg_jax.runs.rundir import RunDirError, load_actor_params

    actor_path, meta = checked["actor"], checked["metadata"]
    try:
        params, config, step = load_actor_params(args.run_dir)
        if meta["run"].get("checkpoint_step") != step:
            raise Refused(
                f"{actor_path} holds checkpoint {meta['run'].get('checkpoint_step')}, the run's latest is {step}: "
                f"re-export it with python scripts/export.py {args.run_dir} --overwrite"
            )
        actor = realtime.load_actor(actor_path)
        arm = realtime.RealtimeArm(actor.metadata)
    except (RunDirError, CheckpointError, realtime.RealtimeError, Refused) as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    robot, env_cfg, policy = evaluation.parts_of(config)  # as scripts/evaluate.py: no trainer
    backend = evaluation.backend_for(config.backend, args.backend)
    seed = config.eval_seed
    pose = bool(env_cfg.pose_task)
    track = env_cfg.goal_mode == "moving"
    info = _common.device_info()

    t0 = time.perf_counter()
    jax_ep, q0, goal_q, paths = jax_side(robot, env_cfg, policy, params, backend, args.episodes, seed)
    jax_s = time.perf_counter() - t0
    horizon = evaluation.eval_horizon(arm.env_config)
    t0 = time.perf_counter()
    goals = goal_sequences(robot, env_cfg, q0, goal_q, paths, horizon) if track else None
    con_ep = consumer_side(actor, arm, q0, goal_q, goals)
    consumer_s = time.perf_counter() - t0

    jax_sum, con_sum = evaluation.summarize(jax_ep), evaluation.summarize(con_ep)
    result = compare(jax_ep, con_ep, pose, track)
    keys = ("success_rate", "final_err_median", "final_err_p90", *(("pose_success_rate", "final_rot_err_median_deg") if pose else ()))
    keys += ("track_rms_median", "track_success_rate") if track else ()
    rows = [
        {"side": f"JAX ({backend})", **{k: jax_sum[k] for k in keys}, "wall_s": jax_s},
        {"side": "actor.pt on RealtimeArm (C MuJoCo)", **{k: con_sum[k] for k in keys}, "wall_s": consumer_s},
    ]
    notes = [
        "JAX side: the checkpoint's plain actor with final_evaluation's evaluator for the backend (wall time includes compiling).",
        "Consumer: realtime.load_actor + realtime.RealtimeArm(metadata), unpaced, TorchScript batch 1 on one torch thread; "
        "success scored by evaluation.task_metrics from the arm's own state at the last of the evaluation horizon's steps.",
    ]
    if env_cfg.payload_mass_max > 0:
        notes.append(f"the JAX side draws payloads up to {env_cfg.payload_mass_max} kg; RealtimeArm carries none")
    payload = {
        "config": {
            "run_dir": _common.shown_path(args.run_dir),
            "actor": _common.shown_path(actor_path),
            "run_id": checked["run_config"].get("run_id"),
            "checkpoint_step": step,
            "task": config.task,
            "trained_backend": config.backend,
            "jax_backend": backend,
            "consumer": "realtime.RealtimeArm (C MuJoCo), TorchScript batch 1, 1 torch thread",
            "episodes": args.episodes,
            "eval_seed": seed,
            "horizon": horizon,
            "success_radius": arm.env_config.success_radius,
            "tolerance_points": TOLERANCE_POINTS,
        },
        "results": rows,
        **result,
        "jax": {k: jax_sum[k] for k in evaluation.summary_keys(env_cfg) if k in jax_sum},
        "consumer": {k: con_sum[k] for k in (*evaluation.summary_keys(arm.env_config), "final_tcp_speed") if k in con_sum},
        "wall_s": {"jax": jax_s, "consumer": consumer_s, "consumer_per_step_us": 1e6 * consumer_s / (args.episodes * horizon)},
        "per_episode": {
            "jax_final_err": jax_ep["final_err"],
            "consumer_final_err": con_ep["final_err"],
            "jax_success": jax_ep["success"],
            "consumer_success": con_ep["success"],
        },
        "notes": notes,
    }
    path = _common.save_results(f"export_parity_{backend}", payload, args.out_dir, info)
    print(_common.markdown_table(rows, ["side", *keys, "wall_s"]))
    verdict = "within" if result["within_tolerance"] else "NOT within"
    if track:
        print(
            f"\ntracking RMS, median: JAX {result['jax_track_rms_median'] * 1e3:.2f} mm, consumer "
            f"{result['consumer_track_rms_median'] * 1e3:.2f} mm: {result['track_rms_relative_diff']:+.1%} "
            f"({verdict} {TRACK_TOLERANCE:.0%})"
        )
    checked_success = "" if track else f" ({verdict} {TOLERANCE_POINTS:g})"
    print(
        f"\nsuccess difference {result['success_diff_points']:+.2f} points{checked_success}; "
        f"episodes agreeing on success {result['success_agreement']:.4f} ({result['success_disagreeing_episodes']} differ); "
        f"max |final_err difference| {result['final_err_abs_diff_max']:.3g} m"
    )
    if pose:
        print(
            f"pose success difference {result['pose_success_diff_points']:+.2f} points, agreement {result['pose_success_agreement']:.4f}; "
            f"max |final angle difference| {result['final_rot_err_deg_abs_diff_max']:.3g} deg"
        )
    print(f"{args.episodes} pairs, seed {seed}, horizon {horizon}; saved {path}")
    payload["path"] = str(path)
    payload["per_episode"] = {k: np.asarray(v) for k, v in payload["per_episode"].items()}
    return payload


if __name__ == "__main__":
    main()
    sys.exit(0)
