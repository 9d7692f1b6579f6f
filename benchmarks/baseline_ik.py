"""Classical baseline: damped-least-squares IK plus joint-space interpolation, on the same simulator.

    python benchmarks/baseline_ik.py                              # 1000 fixed goals, UR5e reach
    python benchmarks/baseline_ik.py --task track --episodes 200  # moving goals: IK every control step
    python benchmarks/baseline_ik.py --task pose --episodes 200   # fixed goal poses: position and orientation
    python benchmarks/baseline_ik.py --episodes 20 --sample-fraction 0.25 --profile cubic

The route the source document contrasts learning with ("a static goal can be solved with inverse
kinematics and interpolation; a moving goal means solving again"):

* **fixed goals** (``reach`` / ``pose``): at the first control step the planner reads the goal from
  the observation (TCP position from the joint angles, minus the observed TCP error), solves
  :func:`ddpg_jax.model.kinematics.solve_ik` from the current configuration and ``--restarts - 1``
  random ones, moves each joint of each solution by whole turns to its equivalent nearest the
  start (the UR5e's joints span +-2 pi), keeps the converged solution *nearest the start* (least
  time at the joint velocity limits), and interpolates in joint space from start to solution within the velocity
  limits (``--profile linear``: synchronised constant speed; ``cubic``: smoothstep, zero speed at
  both ends; ``--speed-fraction`` of the limit);
* **moving goals** (``track``): every control step it solves IK again for the goal's current
  position, warm-started from the previous solution, and steps towards it; the solve's wall-clock
  per control step is reported (batched over the episodes, per arm, and for one arm alone). The
  track figures (:func:`ddpg_jax.evaluate.evaluation.track_metrics`: RMS and p95 distance over the last
  100 control steps of a 300-step episode, the fraction of episodes under 2 cm RMS) are reported
  at each of ``--goal-speeds`` (default 0.05 / 0.1 / 0.2 m/s), on the same loops
  (:func:`ddpg_jax.evaluate.evaluation.eval_goal_paths`, the JAX evaluator's) at every speed.

Each plan is executed as the env's normalised actions, ``a = clip((w_next - q) / max_step, -1, 1)``
(``w_next`` the next waypoint, ``max_step`` = velocity limit x control period), through the same
action rule and PD servo on the same C MuJoCo twin, on the same start/goal pairs
(:func:`ddpg_jax.evaluate.evaluation.eval_set`, seed 12345) and with the same evaluator and metrics
(:func:`ddpg_jax.evaluate.evaluation.evaluate_cpu`) as the learned policies, so its figures sit beside theirs
(the pose task adds success at 2 cm and 10 degrees and the median angle error). Also reported: time to goal
(first step within the success radius), TCP and joint path length over the episode, the path's
ratio to the straight line, jitter (mean sum over joints of |a_t - a_{t-1}|), the IK's convergence
and cost. Results: ``<out-dir>/baseline_ik[_<task>]-<device>.json`` (no suffix for reach); for
track, ``by_goal_speed`` holds each speed's figures and the top level the task's own speed's.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent.parent

import numpy as np  # noqa: E402

from benchmarks import _common  # noqa: E402

PROFILES = ("linear", "cubic")
NAME = "baseline_ik"


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Settings of the IK planner."""

    restarts: int = 8
    """IK starts per goal: the current configuration and restarts - 1 uniform in the sampling range."""
    profile: str = "linear"
    """Joint-space interpolation: linear (constant synchronised speed) or cubic (smoothstep)."""
    speed_fraction: float = 1.0
    """Fraction of each joint's velocity limit the interpolation may use, in (0, 1]."""
    accept_tol: float = 1e-3
    """A solution counts as a solution when its position error is below this [m] (and, for the
    pose task, its orientation error below 10 x this [rad])."""
    max_iters: int = 300
    """DLS iterations of a solve from scratch (fixed goals, and the first step of moving ones)."""
    track_iters: int = 30
    """DLS iterations of a warm-started solve at each control step (moving goals)."""
    seed: int = 0
    """Seed of the random restarts."""
    single_arm_timing: bool = True
    """Moving goals: also time one arm's solve alone every step (the real-time cost for one robot)."""

    def validate(self) -> "IKConfig":
        from ddpg_jax.core import checks

        def bad(field, allowed):  # the flag's name and what is allowed (ddpg_jax.core.checks.FLAG)
            checks.fail(self, field, allowed)

        for field in ("restarts", "max_iters", "track_iters"):
            v = getattr(self, field)
            if not checks.is_int(v) or v < 1:
                bad(field, "a positive integer")
        if self.profile not in PROFILES:
            bad("profile", f"one of {list(PROFILES)}")
        if not 0 < self.speed_fraction <= 1:
            bad("speed_fraction", "in (0, 1]")
        if not (self.accept_tol > 0 and math.isfinite(self.accept_tol)):
            bad("accept_tol", "a positive distance [m]")
        return self


def _rotation_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (Rodrigues)."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    axis = v / np.where(angle > 1e-12, angle, 1.0)
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    s, c = np.sin(angle)[..., None], np.cos(angle)[..., None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def interpolate(q_start: np.ndarray, q_goal: np.ndarray, max_step: np.ndarray, profile: str = "linear", speed_fraction: float = 1.0):
    """Joint-space waypoints from ``q_start`` to ``q_goal`` (N, 6) within the velocity limits.

    Returns ``(waypoints (N, K + 1, 6), steps (N,))``: ``waypoints[:, k]`` is where each arm should
    be after k control steps (held at the goal after its own ``steps``), K = max(steps). Every
    joint moves at most ``speed_fraction * max_step`` per step: ``linear`` takes
    ceil(max_j |dq_j| / (f max_step_j)) steps at constant speed, ``cubic`` (3 s^2 - 2 s^3, peak
    speed 1.5x the mean) 1.5x as many.
    """
    q_start, q_goal = np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64)
    dq = q_goal - q_start
    peak = 1.5 if profile == "cubic" else 1.0
    steps = np.maximum(1, np.ceil(np.max(np.abs(dq) / (speed_fraction * max_step), axis=-1) * peak - 1e-9)).astype(int)
    k = np.arange(int(steps.max()) + 1)
    s = np.clip(k[None, :] / steps[:, None], 0.0, 1.0)
    if profile == "cubic":
        s = s * s * (3.0 - 2.0 * s)
    return q_start[:, None, :] + dq[:, None, :] * s[..., None], steps


def nearest_turn(q, q_ref, q_min, q_max, xp=None):
    """Each joint of ``q`` moved by whole turns (2 pi k, |k| <= 2) to the value within the limits
    nearest ``q_ref``: the same pose (revolute joints), the shortest joint travel. Shapes broadcast."""
    if xp is None:
        import jax.numpy as xp
    turns = 2.0 * math.pi * xp.arange(-2, 3, dtype=q.dtype)
    cand = q[..., None] + turns
    inside = (cand >= q_min[..., None]) & (cand <= q_max[..., None])
    gap = xp.where(inside, xp.abs(cand - q_ref[..., None]), xp.inf)
    best = xp.take_along_axis(cand, xp.argmin(gap, axis=-1)[..., None], axis=-1)[..., 0]
    return xp.where(xp.any(inside, axis=-1), best, q)


class IKPlanner:
    """The IK planner as a batched policy ``obs (N, 24) -> actions (N, 6)`` for one evaluation.

    Called once per control step, in order, for all N episodes (the contract of
    :func:`ddpg_jax.evaluate.evaluation.evaluate_cpu`). It sees only observations: joint angles (``q / pi``)
    and the TCP's error to the goal, from which it recovers the goal's position by forward
    kinematics. Records what it saw (``q_history``) and what its solves cost.
    """

    def __init__(self, robot, env_config, config: IKConfig = IKConfig()):
        import jax
        import jax.numpy as jnp

        from ddpg_jax.envs import task
        from ddpg_jax.model import kinematics

        self.config = config.validate()
        self.env_config = env_config
        self.moving = env_config.goal_mode == "moving"
        self.with_rot = bool(env_config.pose_task)
        self.q_min = np.asarray(robot.q_min, np.float64)
        self.q_max = np.asarray(robot.q_max, np.float64)
        self.vel_max = np.asarray(robot.vel_max, np.float64)
        self.max_step = np.asarray(task.max_step(self.vel_max, env_config), np.float64)
        self.sample_lo, self.sample_hi = task.sample_range(self.q_min, self.q_max, env_config)
        f32 = jnp.float32
        dh = jax.tree.map(lambda x: jnp.asarray(x, f32), robot.dh)
        q_min_j, q_max_j, vel_j = (jnp.asarray(x, f32) for x in (self.q_min, self.q_max, self.vel_max))
        accept, rot_accept, restarts, with_rot = (config.accept_tol, 10 * config.accept_tol, config.restarts, self.with_rot)

        def nearest(rand, target_pos, target_rot, q_start):
            """Solve from q_start and the random starts ``rand`` (restarts - 1, N, 6); the accepted
            solution nearest q_start."""
            n = target_pos.shape[0]
            starts = jnp.concatenate([q_start[None], rand], axis=0)
            tp = jnp.broadcast_to(target_pos, (restarts, n, 3))
            tr = jnp.broadcast_to(target_rot, (restarts, n, 3, 3)) if with_rot else None
            res = kinematics.solve_ik(dh, q_min_j, q_max_j, tp, tr, starts, max_iters=config.max_iters)
            ok = (res.pos_err < accept) & (res.rot_err < rot_accept)
            res = res._replace(q=nearest_turn(res.q, q_start[None], q_min_j, q_max_j))
            travel = jnp.max(jnp.abs(res.q - q_start[None]) / vel_j, axis=-1)  # seconds at the velocity limits
            cost = jnp.where(ok, travel, jnp.inf)
            pick = jnp.where(jnp.any(ok, axis=0), jnp.argmin(cost, axis=0), jnp.argmin(res.pos_err + res.rot_err, axis=0))
            take = lambda x: jnp.take_along_axis(x, pick.reshape((1, n) + (1,) * (x.ndim - 2)), axis=0)[0]  # noqa: E731
            return take(res.q), take(res.pos_err), take(res.rot_err), jnp.any(ok, axis=0)

        def track(target_pos, target_rot, q_warm):
            res = kinematics.solve_ik(
                dh, q_min_j, q_max_j, target_pos, target_rot if with_rot else None, q_warm, max_iters=config.track_iters
            )
            return res.q, res.pos_err, res.rot_err

        self._nearest = jax.jit(nearest)
        self._track = jax.jit(track)
        self._tcp_pose = jax.jit(lambda q: kinematics.tcp_pose(dh, q))
        self._rng = np.random.default_rng(config.seed)  # restarts, uniform in the task's sampling range
        self.compile_s = 0.0
        self.reset()

    # ------------------------------------------------------------------ helpers
    def _block(self, x):
        import jax

        return jax.block_until_ready(x)

    def compile(self, num_episodes: int) -> float:
        """Compile every solve for a batch of ``num_episodes`` ahead of the evaluation; returns seconds."""
        import jax.numpy as jnp

        t0 = time.perf_counter()
        q = jnp.asarray(np.broadcast_to(0.5 * (self.q_min + self.q_max), (num_episodes, 6)), jnp.float32)
        pos, rot = self._tcp_pose(q)
        self._block(self._nearest(self._restarts(num_episodes), pos, rot, q))
        if self.moving:
            self._block(self._track(pos, rot, q))
            if self.config.single_arm_timing:
                self._block(self._track(pos[:1], rot[:1], q[:1]))
        self.compile_s += time.perf_counter() - t0
        return self.compile_s

    def _restarts(self, n: int) -> np.ndarray:
        """(restarts - 1, n, 6) float32 random IK starts, uniform in the task's sampling range."""
        return self._rng.uniform(self.sample_lo, self.sample_hi, (self.config.restarts - 1, n, 6)).astype(np.float32)

    def reset(self):
        """Forget the episode batch (a new evaluation starts with the next call)."""
        self.t = 0
        self.q_history: list[np.ndarray] = []
        self.plan_s = None
        self.solve_s: list[float] = []
        self.single_solve_s: list[float] = []
        self.track_pos_err: list[np.ndarray] = []
        self.solution = self.first_solution = None
        self.waypoints = self.plan_steps = None
        self.converged = self.pos_err = self.rot_err = None

    def goal_from_obs(self, obs: np.ndarray, q: np.ndarray):
        """The goal's position (N, 3) and rotation (N, 3, 3) as the observation gives them."""
        from ddpg_jax.envs.task import OBS_LAYOUT

        starts = np.cumsum([0] + [size for _, size, _, _ in OBS_LAYOUT])
        parts = {name: obs[:, starts[i] : starts[i + 1]] / scale for i, (name, _, scale, _) in enumerate(OBS_LAYOUT)}
        tcp_pos, tcp_rot = (np.asarray(x, np.float64) for x in self._tcp_pose(q.astype(np.float32)))
        goal_pos = tcp_pos - parts["tcp_pos_error"]
        # tcp_rot_error = rotvec(R_goal R_tcp^T), so R_goal = exp(rotvec) R_tcp.
        goal_rot = _rotation_from_rotvec(parts["tcp_rot_error"].astype(np.float64)) @ tcp_rot
        return goal_pos.astype(np.float32), goal_rot.astype(np.float32)

    # ------------------------------------------------------------------ the policy
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        q = obs[:, :6].astype(np.float64) * math.pi
        self.q_history.append(q)
        goal_pos, goal_rot = self.goal_from_obs(obs, q)
        if self.t == 0:
            rand = self._restarts(len(q))
            t0 = time.perf_counter()
            sol, pe, re, ok = self._block(self._nearest(rand, goal_pos, goal_rot, q.astype(np.float32)))
            self.plan_s = time.perf_counter() - t0
            self.solution = self.first_solution = np.asarray(sol, np.float64)
            self.converged, self.pos_err, self.rot_err = np.asarray(ok), np.asarray(pe), np.asarray(re)
            if not self.moving:
                self.waypoints, self.plan_steps = interpolate(
                    q, self.solution, self.max_step, self.config.profile, self.config.speed_fraction
                )
        elif self.moving:
            warm = self.solution.astype(np.float32)
            t0 = time.perf_counter()
            sol, pe, _ = self._block(self._track(goal_pos, goal_rot, warm))
            self.solve_s.append(time.perf_counter() - t0)
            if self.config.single_arm_timing:
                t0 = time.perf_counter()
                self._block(self._track(goal_pos[:1], goal_rot[:1], warm[:1]))
                self.single_solve_s.append(time.perf_counter() - t0)
            self.solution = np.asarray(sol, np.float64)
            self.track_pos_err.append(np.asarray(pe))
        if self.moving:
            target = self.solution
        else:
            k = min(self.t + 1, self.waypoints.shape[1] - 1)
            target = self.waypoints[:, k]
        self.t += 1
        return np.clip((target - q) / self.max_step, -1.0, 1.0).astype(np.float32)


def eval_pairs(robot, env_config, num_episodes: int, seed: int):
    """(q0, goal_q) (N, 6) float64: ddpg_jax's evaluation pairs (``eval_set`` on the kinematic twin).

    ``eval_set`` draws them with JAX's RNG and the task's sampling rule, so every evaluator (the
    trainer's, the baselines', on any backend) gets the same pairs for the same seed and task.
    """
    import jax

    from ddpg_jax.evaluate import evaluation

    probe = evaluation.eval_env(robot, env_config, "kinematic")
    _, q0, goal_q = evaluation.eval_set(probe, num_episodes, seed)
    q0, goal_q = jax.device_get((q0, goal_q))
    return np.asarray(q0, np.float64), np.asarray(goal_q, np.float64)


def eval_paths(robot, env_config, num_episodes: int, seed: int):
    """(path_end, path_side) (N, 6) float64: the moving goals' loops of :func:`eval_pairs`'s episodes,
    as the JAX evaluator draws them (:func:`ddpg_jax.evaluate.evaluation.eval_goal_paths`)."""
    import jax

    from ddpg_jax.evaluate import evaluation

    probe = evaluation.eval_env(robot, env_config, "kinematic")
    keys, _, goal_q = evaluation.eval_set(probe, num_episodes, seed)
    ends, sides = jax.device_get(evaluation.eval_goal_paths(probe, keys, goal_q))
    return np.asarray(ends, np.float64), np.asarray(sides, np.float64)


def _ms_stats(seconds: list[float]) -> dict[str, float] | None:
    if not seconds:
        return None
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "calls": int(ms.size)}


def run(robot, env_config, q0, goal_q, config: IKConfig = IKConfig(), horizon: int | None = None, paths=None) -> dict[str, Any]:
    """Plan and execute on the C MuJoCo twin for every pair (q0, goal_q) (N, 6); returns the summary.

    The metrics are ddpg_jax's evaluator's (``success_rate``, ``final_err``, ``avg_err``, ``jitter``,
    ``first_reach_step``, ..., the track or pose figures) plus the planner's (time to goal, path
    lengths, IK convergence and cost). ``horizon`` and ``paths`` (moving goals' loops, :func:`eval_paths`)
    as :func:`ddpg_jax.evaluate.evaluation.evaluate_cpu`'s. ``per_episode`` holds the per-episode arrays.
    """
    import jax

    from ddpg_jax.envs.cpu import CpuReachEnv
    from ddpg_jax.envs.task import eval_env_config
    from ddpg_jax.evaluate import evaluation

    eval_cfg = eval_env_config(env_config)
    q0, goal_q = np.asarray(q0, np.float64), np.asarray(goal_q, np.float64)
    planner = IKPlanner(robot, eval_cfg, config)
    planner.compile(len(q0))
    t0 = time.perf_counter()
    per_episode = evaluation.evaluate_cpu(robot, eval_cfg, planner, q0, goal_q, horizon=horizon, paths=paths)
    seconds = time.perf_counter() - t0
    summary = evaluation.summarize(per_episode)
    horizon = len(planner.q_history)  # one call per control step

    dt = eval_cfg.control_dt
    first = np.asarray(per_episode["first_reach_step"])
    reached = first < horizon
    time_to_goal = (first + 1) * dt  # dist[t] is measured after control step t (0-based)
    qh = np.stack(planner.q_history, axis=1)  # (N, T, 6): the joint angles the planner saw at each step
    fk = CpuReachEnv(robot, eval_cfg)  # MuJoCo's forward kinematics of the TCP site (no compilation)
    tcp = np.array([[fk.tcp_pose(q)[0] for q in episode] for episode in qh])
    tcp_path = np.sum(np.linalg.norm(np.diff(tcp, axis=1), axis=-1), axis=-1)
    joint_path = np.sum(np.linalg.norm(np.diff(qh, axis=1), axis=-1), axis=-1)
    straight = np.linalg.norm(tcp[:, -1] - tcp[:, 0], axis=-1)
    per_episode = {
        **{k: np.asarray(v) for k, v in per_episode.items()},
        "tcp_path_length": tcp_path,
        "joint_path_length": joint_path,
        "ik_converged": planner.converged,
        "ik_pos_err": planner.pos_err,
        "ik_solution": planner.first_solution,
    }
    out = {
        **summary,
        "backend": "cpu",
        "goal_mode": eval_cfg.goal_mode,
        "goal_speed": eval_cfg.goal_speed if planner.moving else None,
        "horizon": horizon,
        "config": dataclasses.asdict(planner.config),
        "reached_fraction": float(np.mean(reached)),
        "time_to_goal_s_mean": float(np.mean(time_to_goal[reached])) if reached.any() else None,
        "time_to_goal_s_median": float(np.median(time_to_goal[reached])) if reached.any() else None,
        "tcp_path_length_m": float(np.mean(tcp_path)),
        "joint_path_length_rad": float(np.mean(joint_path)),
        "path_over_straight_line": float(np.mean(tcp_path[straight > 1e-3] / straight[straight > 1e-3]))
        if np.any(straight > 1e-3)
        else None,
        "ik_converged_fraction": float(np.mean(planner.converged)),
        "ik_pos_err_mean_m": float(np.mean(planner.pos_err)),
        "ik_device": jax.default_backend(),
        "compile_s": planner.compile_s,
        "plan_s": planner.plan_s,
        "plan_ms_per_arm": planner.plan_s * 1e3 / len(q0),
        "seconds": seconds,
        "control_period_ms": dt * 1e3,
        "notes": [
            "metrics from ddpg_jax.evaluation.evaluate_cpu (C MuJoCo, fixed horizon, no early stop) on the given pairs",
            "time_to_goal: (first step within the success radius + 1) x control period, over the episodes that got there",
            "path lengths: over the joint angles the planner observed at control steps 0..T-1 (the last step's motion is not included)",
            "plan_s: the batched IK with restarts for all N episodes at the first step (compilation excluded: compile_s)",
        ],
    }
    if planner.moving:
        batched = _ms_stats(planner.solve_s)
        out["solve_per_step_batched"] = batched
        out["solve_per_step_per_arm_ms"] = batched["median_ms"] / len(q0) if batched else None
        out["solve_per_step_single_arm"] = _ms_stats(planner.single_solve_s)
        out["track_pos_err_mean_m"] = float(np.mean(planner.track_pos_err)) if planner.track_pos_err else None
        single = out["solve_per_step_single_arm"]
        out["single_arm_fits_control_period"] = bool(single["p99_ms"] < dt * 1e3) if single else None
        out["notes"].append(
            "moving goals: a warm-started DLS solve (track_iters) every control step after the first; "
            "solve_per_step_batched times it for all N arms at once, solve_per_step_single_arm for one arm alone"
        )
    else:
        out["planned_duration_s_mean"] = float(np.mean(planner.plan_steps) * dt)
    out["per_episode"] = per_episode
    return out


TASK_ROWS = ("track_rms", "track_p95", "track_success_rate", "pose_success_rate", "final_err_median", "final_rot_err_median_deg")
"""The task figures :func:`render` adds where a result has them."""


def render(result: dict) -> str:
    rows = [
        {"metric": k, "value": result.get(k)}
        for k in (
            "episodes",
            "success_rate",
            *TASK_ROWS,
            "final_err",
            "avg_err",
            "jitter",
            "reached_fraction",
            "time_to_goal_s_mean",
            "tcp_path_length_m",
            "joint_path_length_rad",
            "path_over_straight_line",
            "ik_converged_fraction",
            "plan_ms_per_arm",
            "planned_duration_s_mean",
            "solve_per_step_per_arm_ms",
        )
    ]
    if result.get("solve_per_step_single_arm"):
        s = result["solve_per_step_single_arm"]
        rows.append({"metric": "single-arm solve per step p50 / p99 [ms]", "value": f"{s['median_ms']:.3g} / {s['p99_ms']:.3g}"})
    return _common.markdown_table([r for r in rows if r["value"] is not None], ["metric", "value"])


def render_speeds(by_speed: dict[str, dict]) -> str:
    """The track figures side by side, one row per goal speed."""
    rows = [
        {
            "goal speed [m/s]": speed,
            **{k: r.get(k) for k in ("track_rms", "track_p95", "track_success_rate", "track_rms_median", "solve_per_step_per_arm_ms")},
        }
        for speed, r in by_speed.items()
    ]
    return _common.markdown_table(
        rows, ["goal speed [m/s]", "track_rms", "track_p95", "track_success_rate", "track_rms_median", "solve_per_step_per_arm_ms"]
    )


def parse_args(argv: list[str] | None = None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--robot", default="ur5e")
    p.add_argument("--task", default="reach", help="reach, track (moving goals) or pose")
    p.add_argument("--episodes", type=int, default=1000, help="start/goal pairs (ddpg_jax's evaluation set)")
    p.add_argument("--eval-seed", type=int, default=12345)
    p.add_argument("--sample-fraction", type=float, default=1.0)
    p.add_argument(
        "--goal-speeds",
        type=float,
        nargs="+",
        default=None,
        help="track: goal speeds [m/s] to report (default: ddpg_jax.evaluation.TRACK_GOAL_SPEEDS, 0.05 0.1 0.2)",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="control steps per episode (default: ddpg_jax.evaluation.eval_horizon: 300 for track, the task's 150 otherwise)",
    )
    defaults = IKConfig()
    for field in dataclasses.fields(IKConfig):
        value = getattr(defaults, field.name)
        flag = "--" + field.name.replace("_", "-")
        if isinstance(value, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=value)
        else:
            p.add_argument(flag, type=type(value), default=value)
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR)
    args = p.parse_args(argv)
    from ddpg_jax.envs import TASKS

    if args.task not in TASKS:
        p.error(f"--task={args.task!r} is not allowed: one of {sorted(TASKS)}")
    if args.episodes < 1:
        p.error(f"--episodes={args.episodes} is not allowed: a positive integer")
    if not 0 < args.sample_fraction <= 1:
        p.error(f"--sample-fraction={args.sample_fraction} is not allowed: in (0, 1]")
    if args.goal_speeds is not None and (args.task != "track" or not all(math.isfinite(v) and v > 0 for v in args.goal_speeds)):
        p.error(f"--goal-speeds={args.goal_speeds} is not allowed: positive speeds [m/s], with --task track only")
    if args.horizon is not None and args.horizon < 1:
        p.error(f"--horizon={args.horizon} is not allowed: a positive integer")
    return _common.config_from_args(p, IKConfig, args), args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    config, args = parse_args(argv)
    from ddpg_jax.envs import make_config
    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.model.robot import load_robot

    robot = load_robot(args.robot)
    env_cfg = make_config(args.task, sample_fraction=args.sample_fraction)
    q0, goal_q = eval_pairs(robot, env_cfg, args.episodes, args.eval_seed)
    if env_cfg.goal_mode == "moving":  # the same episodes (starts, goals, loops) at every speed
        paths = eval_paths(robot, env_cfg, args.episodes, args.eval_seed)
        speeds = list(args.goal_speeds or evaluation.TRACK_GOAL_SPEEDS)
        by_speed = {}
        for speed in speeds:
            r = run(robot, dataclasses.replace(env_cfg, goal_speed=speed), q0, goal_q, config, args.horizon, paths)
            by_speed[f"{speed:g}"] = {k: v for k, v in r.items() if k != "per_episode"}
            print(f"goal speed {speed:g} m/s:\n{render(r)}")
        own = f"{env_cfg.goal_speed:g}"
        payload = dict(by_speed.get(own, by_speed[f"{speeds[0]:g}"]), by_goal_speed=by_speed)
    else:
        result = run(robot, env_cfg, q0, goal_q, config, args.horizon)
        payload = {k: v for k, v in result.items() if k != "per_episode"}
        print(render(result))
    payload.update(robot=args.robot, task=args.task, eval_seed=args.eval_seed, sample_fraction=args.sample_fraction)
    name = NAME if args.task == "reach" else f"{NAME}_{args.task}"
    path = _common.save_results(name, payload, args.out_dir, info=_common.device_info())
    if env_cfg.goal_mode == "moving":
        print(render_speeds(payload["by_goal_speed"]))
    print(f"saved {path}")
    return {**payload, "path": str(path)}


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main()
    sys.exit(0)
