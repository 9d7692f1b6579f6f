"""The goal over a real-time run (:class:`GoalPlan`): fixed, a sequence of random reachable goals, or
a circle / figure-eight planned by position-only IK (reachability, joint speeds, the orientation
along the path)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ddpg_jax.deploy.realtime.arm import RealtimeArm
from ddpg_jax.deploy.realtime.config import PATH_MODES, PLANES, GoalConfig, RealtimeError
from ddpg_jax.envs import task

PATH_SAMPLES = 256
"""Points per lap at which a circle / figure-eight is solved by inverse kinematics (reachability,
joint speeds, and the goal orientation along the path)."""
IK_TOLERANCE = 1e-3
"""A path point is reachable when position-only IK gets the TCP within this distance [m]."""
PATH_SPEED_MARGIN = 0.8
"""A path may need at most this fraction of each joint's speed limit (the policy needs headroom)."""
FLOOR_CLEARANCE = 0.05
"""Default paths (no --center) keep the goal this far above the floor plane z = 0 [m]."""


class GoalPlan:
    """The goal over the run. ``goal_pos`` / ``goal_rot`` are arrays updated in place by
    :meth:`update` (called once per cycle with the sim time at the end of the cycle).

    Fixed and random goals are the TCP poses of joint configurations (as in training), so they are
    reachable by construction; a given fixed position and every point of a path are solved by
    position-only IK at set-up, and a path also has to stay within ``PATH_SPEED_MARGIN`` of the joint
    speed limits; its goal orientation is the IK solution's along the path.
    """

    def __init__(self, arm: RealtimeArm, config: GoalConfig):
        self.config = config = config.validate()
        self.arm = arm
        self.rng = np.random.default_rng(config.seed)
        self.mode = config.mode
        self.segment = 0
        """Goal number (a new one when the goal changes; path modes: a new one every training horizon)."""
        self.goal_pos = np.zeros(3)
        self.goal_rot = np.eye(3)
        self.events: list[dict] = []
        """Per goal: {"segment", "t_start", "goal", "reached", "t_reached", "time_to_reach_s", ...}."""
        self.changed = False
        lo, hi = task.sample_range(arm.q_min, arm.q_max, arm.env_config)
        self._lo, self._hi = lo, hi
        if config.start is not None:
            q0 = np.asarray(config.start, np.float64)
            if np.any(q0 < arm.q_min) or np.any(q0 > arm.q_max):
                raise RealtimeError(f"--start {q0.tolist()} is outside the joint limits {arm.q_min.tolist()} .. {arm.q_max.tolist()}")
        else:
            q0 = None
        self.details: dict[str, Any] = {"mode": self.mode, "training_range": task.training_range(arm.q_min, arm.q_max, arm.env_config)}
        self.warnings: list[str] = []
        """One line each: a start, goal or path outside the joint range the actor was trained on."""
        if q0 is not None and self._outside(q0):
            self.warnings.append(
                f"--start lies outside the training range ({self.range_text}): joints {self._outside(q0)}; the actor never started there"
            )
        if self.mode in PATH_MODES:
            self._plan_path(q0)
        else:
            self.q0 = q0 if q0 is not None else self.rng.uniform(lo, hi)
            if self.mode == "fixed" and config.goal is not None:
                q_goal, err = arm.position_ik(config.goal, self.q0)
                if err > IK_TOLERANCE:
                    q_goal, err = self._ik_restarts(config.goal, err)
                if err > IK_TOLERANCE:
                    raise RealtimeError(
                        f"--goal {list(config.goal)} is out of reach: the nearest TCP position is {err:.3f} m away; choose a goal inside the workspace"
                    )
                if self._outside(q_goal):
                    q_goal = self._in_range(config.goal, q_goal)
                if self._outside(q_goal):
                    self.warnings.append(
                        f"--goal {list(config.goal)} lies outside the training range ({self.range_text}): no IK solution "
                        f"found within it (joints {self._outside(q_goal)} outside); the actor was never trained there"
                    )
                pos, rot = arm.tcp_pose(q_goal)
                self._set_goal(np.asarray(config.goal, np.float64), rot)
            else:
                self._set_goal(*self._random_goal(arm.tcp_pose(self.q0)[0]))
            self._new_event(0.0)
        self.details["start_q"] = self.q0.tolist()

    # ---------------------------------------------------------------- the training range
    @property
    def range_text(self) -> str:
        """The joint range the actor was trained on, in words."""
        return task.range_text(self.arm.env_config)

    def _outside(self, q) -> list[int]:
        """The joints of ``q`` outside the training range (``task.outside_range``)."""
        return task.outside_range(q, self.arm.q_min, self.arm.q_max, self.arm.env_config)

    def _in_range(self, target, q_best, tries: int = 20) -> np.ndarray:
        """An IK solution of ``target`` within the training range (seeded from it), else ``q_best``."""
        for _ in range(tries):
            q, err = self.arm.position_ik(target, self.rng.uniform(self._lo, self._hi))
            if err <= IK_TOLERANCE and not self._outside(q):
                return q
        return q_best

    # ---------------------------------------------------------------- fixed / random
    def _random_goal(self, from_pos) -> tuple[np.ndarray, np.ndarray]:
        """The TCP pose of a random configuration at least min_goal_distance from ``from_pos`` (training's rule)."""
        cfg = self.arm.env_config
        cands = self.rng.uniform(self._lo, self._hi, (cfg.goal_candidates, 6))
        poses = [self.arm.tcp_pose(c) for c in cands]
        gaps = np.array([np.linalg.norm(p - from_pos) for p, _ in poses])
        ok = gaps >= cfg.min_goal_distance
        pick = int(np.argmax(ok)) if np.any(ok) else int(np.argmax(gaps))
        return poses[pick]

    def _ik_restarts(self, target, best_err, tries: int = 20) -> tuple[np.ndarray, float]:
        best_q = None
        for _ in range(tries):
            q, err = self.arm.position_ik(target, self.rng.uniform(self.arm.q_min, self.arm.q_max))
            if err < best_err:
                best_q, best_err = q, err
            if err <= IK_TOLERANCE:
                break
        return best_q, best_err

    def _set_goal(self, pos, rot) -> None:
        self.goal_pos[:] = pos
        self.goal_rot[:] = rot

    def _new_event(self, t: float) -> None:
        self.events.append(
            {
                "segment": self.segment,
                "t_start": t,
                "goal": self.goal_pos.tolist(),
                "reached": False,
                "t_reached": None,
                "time_to_reach_s": None,
                "min_dist_m": math.inf,
            }
        )

    # ---------------------------------------------------------------- paths
    def _path_points(self, center, n: int) -> tuple[np.ndarray, float]:
        """(n, 3) points of one lap from phase 0, and the lap time [s] at the configured mean speed."""
        cfg = self.config
        i, j = PLANES[cfg.plane]
        theta = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        pts = np.tile(np.asarray(center, np.float64), (n, 1))
        if self.mode == "circle":
            pts[:, i] += cfg.radius * np.cos(theta)
            pts[:, j] += cfg.radius * np.sin(theta)
            length = 2 * np.pi * cfg.radius
        else:  # figure-eight (lemniscate of Gerono): x = r sin t, y = r sin t cos t
            pts[:, i] += cfg.radius * np.sin(theta)
            pts[:, j] += cfg.radius * np.sin(theta) * np.cos(theta)
            fine = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
            length = float(np.mean(np.hypot(np.cos(fine), np.cos(2 * fine)))) * 2 * np.pi * cfg.radius
        return pts, length / cfg.speed

    def path_point(self, t: float) -> np.ndarray:
        """Goal position (3,) at sim time ``t`` [s] along the planned path."""
        cfg = self.config
        i, j = PLANES[cfg.plane]
        theta = self._omega * t
        p = self._center.copy()
        if self.mode == "circle":
            p[i] += cfg.radius * math.cos(theta)
            p[j] += cfg.radius * math.sin(theta)
        else:
            p[i] += cfg.radius * math.sin(theta)
            p[j] += cfg.radius * math.sin(theta) * math.cos(theta)
        return p

    def _solve_path(self, center, q_center) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """IK of every path point, warm-started along the path; (qs, rots, "") or (None, None, why)."""
        arm = self.arm
        pts, lap_s = self._path_points(center, PATH_SAMPLES)
        qs, rots = np.zeros((PATH_SAMPLES, 6)), np.zeros((PATH_SAMPLES, 3, 3))
        q = q_center
        for k, p in enumerate(pts):
            q, err = arm.position_ik(p, q)
            if err > IK_TOLERANCE:
                return None, None, f"point {np.round(p, 3).tolist()} is out of reach (nearest TCP {err:.3f} m away)"
            qs[k], rots[k] = q, arm.tcp_pose(q)[1]
        closing = np.abs(qs[0] - qs[-1])  # the lap must close without a jump of the IK branch
        dq = np.abs(np.diff(np.vstack([qs, qs[:1]]), axis=0)) / (lap_s / PATH_SAMPLES)
        ratio = float(np.max(dq / arm.env.vel_max))
        if ratio > PATH_SPEED_MARGIN or float(np.max(closing)) > 0.5:
            return (
                None,
                None,
                (
                    f"the path needs joint speeds up to {ratio:.0%} of the limits (at most {PATH_SPEED_MARGIN:.0%}): "
                    "lower --speed or --radius, or move --center"
                ),
            )
        return qs, rots, ""

    def _plan_path(self, q0) -> None:
        cfg, arm = self.config, self.arm
        if cfg.center is not None:
            center = np.asarray(cfg.center, np.float64)
            q_seed = q0 if q0 is not None else self.rng.uniform(self._lo, self._hi)
            q_center, err = arm.position_ik(center, q_seed)
            if err > IK_TOLERANCE:
                q_center, err = self._ik_restarts(center, err)
            if err > IK_TOLERANCE:
                raise RealtimeError(f"--center {list(cfg.center)} is out of reach (nearest TCP {err:.3f} m away)")
            qs, rots, why = self._solve_path(center, q_center)
            if qs is None:
                raise RealtimeError(
                    f"the {cfg.mode} of radius {cfg.radius} m around {list(cfg.center)} in the {cfg.plane} plane cannot be followed: {why}"
                )
        else:
            why, found = "", None
            for _ in range(100):  # the first path within the training range, else the first one found
                q_center = self.rng.uniform(self._lo, self._hi)
                center = arm.tcp_pose(q_center)[0]
                if center[2] - cfg.radius < FLOOR_CLEARANCE:
                    why = f"the path around {np.round(center, 3).tolist()} would dip below z = {FLOOR_CLEARANCE} m"
                    continue
                qs, rots, why = self._solve_path(center, q_center)
                if qs is not None:
                    found = found or (center, q_center, qs, rots)
                    if not any(self._outside(q) for q in qs):
                        found = (center, q_center, qs, rots)
                        break
            if found is None:
                raise RealtimeError(
                    f"no reachable {cfg.mode} of radius {cfg.radius} m at {cfg.speed} m/s was found around 100 random "
                    f"configurations (last: {why}); lower --radius or --speed, or give --center"
                )
            center, q_center, qs, rots = found
        outside = sum(bool(self._outside(q)) for q in qs)
        if outside:
            self.warnings.append(
                f"the {cfg.mode} leaves the training range ({self.range_text}) at {outside} of its {len(qs)} points; "
                "the actor was never trained there"
            )
        self._center = center
        _, lap_s = self._path_points(center, 8)
        self.lap_s = lap_s
        self._omega = 2 * np.pi / lap_s
        self._rots = rots
        self.q0 = q0 if q0 is not None else q_center
        self._set_goal(self.path_point(0.0), rots[0])
        self.details.update(
            center=center.tolist(),
            radius=cfg.radius,
            speed=cfg.speed,
            plane=cfg.plane,
            lap_s=lap_s,
            max_joint_speed_fraction=float(np.max(np.abs(np.diff(qs, axis=0)) / (lap_s / PATH_SAMPLES) / arm.env.vel_max)),
        )
        self._horizon_steps = arm.env_config.horizon
        self._new_event(0.0)

    # ---------------------------------------------------------------- per cycle
    def move_to(self, t: float) -> None:
        """Path modes: the goal pose at sim time ``t`` (position on the path, the IK solution's orientation)."""
        self.goal_pos[:] = self.path_point(t)
        theta = (self._omega * t) % (2 * np.pi)
        self.goal_rot[:] = self._rots[int(theta / (2 * np.pi) * PATH_SAMPLES) % PATH_SAMPLES]

    def update(self, k: int, t: float, dist: float, tcp_speed: float, rot_err: float = 0.0) -> bool:
        """Advance to sim time ``t`` after cycle ``k`` whose end state is ``dist`` [m] from the goal
        valid at ``t``, ``rot_err`` [rad] from its orientation (read by a pose task's success test
        only) and moves at ``tcp_speed``. A goal is reached by the task's success test
        (:func:`ddpg_jax.envs.task.is_success`). Returns True when the next cycle gets a new goal
        (``goal_pos`` / ``goal_rot`` / ``segment`` already changed)."""
        ev = self.events[-1]
        if dist < ev["min_dist_m"]:
            ev["min_dist_m"] = dist
        success = bool(task.is_success(dist, rot_err, tcp_speed, self.arm.env_config, np))
        if self.mode in PATH_MODES:
            if (k + 1) % self._horizon_steps == 0:  # training's episode length, for online learning
                self.segment += 1
                return True
            return False
        if success and not ev["reached"]:
            ev.update(reached=True, t_reached=t, time_to_reach_s=t - ev["t_start"])
        if self.mode == "random":
            held = ev["reached"] and t - ev["t_reached"] >= self.config.hold_s
            if held or (not ev["reached"] and t - ev["t_start"] >= self.config.timeout_s):
                ev["t_end"] = t
                self.segment += 1
                self._set_goal(*self._random_goal(self.goal_pos))
                self._new_event(t)
                return True
        return False

    def summary(self, t_end: float) -> dict:
        """Goals reached / total and per-goal times (fixed and random modes); laps (path modes)."""
        out = dict(self.details)
        if self.mode in PATH_MODES:
            out.update(laps=t_end / self.lap_s, goals_reached=None, goals_total=None)
            return out
        # A goal chosen by the very last cycle was never driven to: it is not part of the run.
        events = [dict(e, min_dist_m=float(e["min_dist_m"])) for e in self.events if e["t_start"] < t_end or e is self.events[0]]
        out.update(goals_reached=sum(e["reached"] for e in events), goals_total=len(events), per_goal=events)
        return out
