"""The reach environment on C MuJoCo, in numpy: the CPU twin of :class:`~ddpg_jax.envs.reach.ReachEnv`.

One arm, stateful, for CPU consumers (the real-time runner, the gymnasium wrapper, evaluation
without a GPU). It builds the same MJCF as the MJX backend and runs the task code of
:mod:`ddpg_jax.envs.task` with ``xp=numpy`` in the same order as ``ReachEnv.step``, so for the same
state it returns the same observation, reward and flags (``tests/test_env_parity.py``). The TCP
pose comes from MuJoCo's site ``tcp`` (equal to the D-H forward kinematics), its speed from
``mj_jacSite``. ``step`` is numpy + MuJoCo only (no jax); there is no auto-reset: after
``terminated or truncated`` the caller calls :meth:`CpuReachEnv.reset`.

Where C MuJoCo and MJX differ (measured in ``tests/test_env_parity.py``): while no servo
saturates, trajectories agree to ~1e-6 rad over 20 control steps (float32 vs float64). A servo
whose force is clamped at its effort limit is integrated differently: C MuJoCo's implicitfast
drops its kv from the implicit damping, MJX keeps it, and trajectories part by ~1e-2 rad over 20
steps of random actions. With a payload, MJX's first substep of an episode applies the weight
without its moment (its data starts without kinematics); this env starts from the real pose.

    env = CpuReachEnv(load_robot("ur5e"), ReachConfig(), seed=0)
    obs = env.reset()
    obs, reward, terminated, truncated, info = env.step(action)
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ddpg_jax.envs import task
from ddpg_jax.envs.task import ReachConfig
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import Robot

# C MuJoCo resets an unstable state itself (to qpos0) and counts one of these warnings; the JAX
# backends see NaN instead. Either way the step is reported as non-finite.
_BAD_STATE_WARNINGS = (int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL), int(mujoco.mjtWarning.mjWARN_BADQACC))


def _vector(name: str, value, size: int) -> np.ndarray:
    """``value`` as a finite float64 vector of ``size`` values; raises ``ValueError`` naming it."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}={value!r} is not a numeric array of shape ({size},)") from err
    if arr.shape != (size,):
        raise ValueError(f"{name} has shape {arr.shape}; expected ({size},), got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}={arr.tolist()} has non-finite values")
    return arr


class CpuReachEnv:
    """Reach (and track) a goal with one arm on C MuJoCo; numpy in, numpy out.

    Attributes: ``model`` / ``data`` (``mujoco.MjModel`` / ``MjData``), ``robot``, ``config``;
    properties ``q``, ``qdot`` (6,), ``tcp_pos`` (3,), ``tcp_rot`` (3, 3), ``tcp_speed``, ``goal_pos`` (3,),
    ``goal_rot`` (3, 3), ``prev_action`` (6,) float32, ``t`` (control steps this episode),
    ``path_end`` (6,), ``path_side`` (6,), ``path_angle``, ``path_rate`` (the moving goal's loop),
    ``payload_mass`` [kg], ``reached`` (success already counted), ``episode_return``.
    """

    # The metric names are the JAX env's (they depend on the config only).
    def metric_names(self) -> list[str]:
        return task.metric_names(self.config)

    def __init__(self, robot: Robot, config: ReachConfig = ReachConfig(), *, seed: int | np.random.Generator | None = None):
        self.robot = robot
        self.config = config.validate()
        self.model = mjcf.load_model(robot, timestep=config.physics_dt, actuator=config.action_mode)
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # forward kinematics of goal configurations
        self.tcp_site = self.model.site(mjcf.TCP_SITE).id
        self.tcp_body = int(self.model.site_bodyid[self.tcp_site])
        self.q_min = np.asarray(robot.q_min, np.float64)
        self.q_max = np.asarray(robot.q_max, np.float64)
        self.vel_max = np.asarray(robot.vel_max, np.float64)
        self.effort_max = np.asarray(robot.effort_max, np.float64)
        self.reach = float(abs(robot.dh.a).sum() + abs(robot.dh.d).sum())
        self.rng = np.random.default_rng(seed)
        self._jacp = np.zeros((3, self.model.nv))
        self._goal_jacp = np.zeros((3, self.model.nv))
        # Views into MjData (stable for the data's lifetime).
        self._qpos, self._qvel, self._ctrl = self.data.qpos, self.data.qvel, self.data.ctrl
        self._xfrc = self.data.xfrc_applied
        self._warnings = [self.data.warning[w] for w in _BAD_STATE_WARNINGS]
        self.reset_to(0.5 * (self.q_min + self.q_max), 0.5 * (self.q_min + self.q_max), payload_mass=0.0)

    # ---------------------------------------------------------------- sizes
    @property
    def observation_size(self) -> int:
        return task.OBS_SIZE

    @property
    def action_size(self) -> int:
        return task.ACTION_SIZE

    # ---------------------------------------------------------------- state
    @property
    def q(self) -> np.ndarray:
        return self._qpos.copy()

    @property
    def qdot(self) -> np.ndarray:
        return self._qvel.copy()

    @property
    def tcp_pos(self) -> np.ndarray:
        return self._tcp_pos.copy()

    @property
    def tcp_rot(self) -> np.ndarray:
        return self._tcp_rot.copy()

    @property
    def tcp_speed(self) -> float:
        """TCP linear speed [m/s]: |J_linear(q) qdot| by ``mj_jacSite``."""
        return self._tcp_speed

    @property
    def goal_pos(self) -> np.ndarray:
        return self._goal_pos.copy()

    @property
    def goal_rot(self) -> np.ndarray:
        return self._goal_rot.copy()

    @property
    def prev_action(self) -> np.ndarray:
        return self._prev_action.copy()

    @property
    def t(self) -> int:
        return self._t

    @property
    def path_end(self) -> np.ndarray:
        """Joint configuration of a moving goal at loop angle pi (the goal's configuration when fixed)."""
        return self._path_end.copy()

    @property
    def path_side(self) -> np.ndarray:
        """The moving goal's loop's sin(angle) amplitude per joint [rad] (zero for fixed goals)."""
        return self._path_side.copy()

    @property
    def path_angle(self) -> float:
        """The moving goal's loop angle [rad] (``task.goal_loop``; 0 for fixed goals)."""
        return self._path_angle

    @property
    def path_rate(self) -> float:
        """TCP speed per unit loop angle at ``path_angle`` [m/rad] (0 for fixed goals)."""
        return self._path_rate

    @property
    def payload_mass(self) -> float:
        return self._payload_mass

    @property
    def reached(self) -> bool:
        return bool(self._reached)

    @property
    def episode_return(self) -> float:
        return self._episode_return

    # ---------------------------------------------------------------- kinematics
    def tcp_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and rotation (3, 3) of joint configuration ``q`` (6,), by MuJoCo."""
        d = self._scratch
        d.qpos[:] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.tcp_site].copy(), d.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def _pose_rate(self, q, dq):
        """TCP pose of configuration ``q`` and its TCP speed per unit of ``dq`` by ``mj_jacSite``
        (``task.advance_goal``'s kinematics)."""
        m, d = self.model, self._scratch
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._goal_jacp, None, self.tcp_site)
        rate = float(task.goal_path_rate(self._goal_jacp, np.asarray(dq, np.float64), np))
        return d.site_xpos[self.tcp_site].copy(), d.site_xmat[self.tcp_site].reshape(3, 3).copy(), rate

    def _update_kinematics(self):
        """TCP pose and speed of the current ``data.qpos`` / ``qvel`` (kinematics + com positions)."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, None, self.tcp_site)
        self._tcp_pos = d.site_xpos[self.tcp_site].copy()
        self._tcp_rot = d.site_xmat[self.tcp_site].reshape(3, 3).copy()
        v = self._jacp @ self._qvel
        self._tcp_speed = math.sqrt(float(np.dot(v, v)))

    def observation(self) -> np.ndarray:
        """The (24,) float32 observation of the current state, in :data:`task.OBS_LAYOUT` order."""
        return task.observe(self.q, self.qdot, self._tcp_pos, self._tcp_rot, self._goal_pos, self._goal_rot, self._prev_action, np)

    # ---------------------------------------------------------------- sampling
    def sample_start_goal(self, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A random in-limit start configuration and a goal configuration whose TCPs are at least
        ``min_goal_distance`` apart (the first of ``goal_candidates`` tries that is, else the
        farthest): the rule of ``ReachEnv.sample_start_goal``, with numpy's RNG."""
        rng = self.rng if rng is None else rng
        lo, hi = task.sample_range(self.q_min, self.q_max, self.config)
        q0 = rng.uniform(lo, hi)
        cands = rng.uniform(lo, hi, (self.config.goal_candidates, 6))
        start_pos, _ = self.tcp_pose(q0)
        gap = np.array([np.linalg.norm(self.tcp_pose(c)[0] - start_pos) for c in cands])
        ok = gap >= self.config.min_goal_distance
        pick = int(np.argmax(ok)) if np.any(ok) else int(np.argmax(gap))
        return q0, cands[pick]

    # ---------------------------------------------------------------- reset
    def reset(self, seed: int | np.random.Generator | None = None) -> np.ndarray:
        """A new episode from a random start and goal; returns the (24,) float32 observation.

        ``seed``: an int re-seeds the env's generator, a ``np.random.Generator`` becomes it, None
        continues the current one.
        """
        if isinstance(seed, np.random.Generator):
            self.rng = seed
        elif seed is not None:
            self.rng = np.random.default_rng(seed)
        q0, goal_q = self.sample_start_goal(self.rng)
        return self.reset_to(q0, goal_q)

    def reset_to(self, q0, goal_q, path_end=None, path_side=None, payload_mass=None) -> np.ndarray:
        """A new episode from joint configuration ``q0`` (6,) at rest, goal = TCP pose of ``goal_q`` (6,).

        Moving goals (``goal_mode="moving"``) run at ``goal_speed`` around the closed joint-space
        loop through ``goal_q`` and ``path_end`` with sideways amplitude ``path_side`` (``task.goal_loop``;
        defaults: the JAX env's rule, path_end uniform in ``task.sample_range``, path_side uniform
        within ``task.goal_side_limit``). ``payload_mass`` [kg] defaults to uniform in
        [0, payload_mass_max]. Returns the observation.
        """
        cfg = self.config
        q0 = _vector("q0", q0, 6)
        goal_q = _vector("goal_q", goal_q, 6)
        if cfg.goal_mode == "moving":
            lo, hi = task.sample_range(self.q_min, self.q_max, cfg)
            path_end = self.rng.uniform(lo, hi) if path_end is None else _vector("path_end", path_end, 6)
            if path_side is None:
                path_side = self.rng.uniform(-1.0, 1.0, 6) * task.goal_side_limit(goal_q, path_end, lo, hi, np)
            path_side = _vector("path_side", path_side, 6)
            limit = task.goal_side_limit(goal_q, path_end, self.q_min, self.q_max, np)
            if np.any(np.abs(path_side) > limit + 1e-6):
                raise ValueError(
                    f"path_side={path_side.tolist()} takes the goal loop outside the joint limits; "
                    f"allowed: |path_side| <= {np.round(limit, 6).tolist()} per joint (task.goal_side_limit)"
                )
            path_rate = self._pose_rate(*task.goal_loop(goal_q, path_end, path_side, 0.0, np))[2]
        else:
            if path_end is not None or path_side is not None:
                raise ValueError(
                    f"path_end={path_end!r}, path_side={path_side!r}: a goal loop needs goal_mode='moving' "
                    f"(this env's goal_mode is {cfg.goal_mode!r})"
                )
            path_end, path_side, path_rate = goal_q, np.zeros(6), 0.0
        if payload_mass is None:
            payload_mass = float(self.rng.uniform(0.0, cfg.payload_mass_max)) if cfg.payload_mass_max > 0 else 0.0
        payload_mass = float(payload_mass)
        if not (math.isfinite(payload_mass) and payload_mass >= 0):
            raise ValueError(f"payload_mass={payload_mass!r}; it must be a finite mass >= 0 kg")

        self._goal_pos, self._goal_rot = self.tcp_pose(goal_q)
        self._path_start, self._path_end, self._path_side = goal_q, path_end, path_side
        self._path_angle, self._path_rate = 0.0, float(path_rate)
        self._goal_moves = cfg.goal_mode == "moving"
        self._prev_action = np.zeros(6, np.float32)
        self._t = 0
        self._payload_mass = payload_mass
        self._episode_return = 0.0
        self._reached = np.bool_(False)

        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q0
        d.ctrl[:] = q0 if cfg.action_mode == "position" else 0.0
        mujoco.mj_forward(m, d)
        self._update_kinematics()
        return self.observation()

    def set_state(self, q, qdot, prev_action=None, t: int | None = None) -> np.ndarray:
        """Put the arm at joint angles ``q`` (6,) and velocities ``qdot`` (6,) within the episode
        (goal, payload and ``reached`` kept); optionally the previous action and step count.
        Returns the observation."""
        q, qdot = _vector("q", q, 6), _vector("qdot", qdot, 6)
        if prev_action is not None:
            self._prev_action = _vector("prev_action", prev_action, 6).astype(np.float32)
        if t is not None:
            if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or t < 0:
                raise ValueError(f"t={t!r}; it must be an integer >= 0 (control steps taken)")
            self._t = int(t)
        self._qpos[:] = q
        self._qvel[:] = qdot
        if self.config.action_mode == "position":
            self._ctrl[:] = q
        self._update_kinematics()
        return self.observation()

    def set_goal(self, goal_pos, goal_rot=None) -> np.ndarray:
        """Set the goal to position ``goal_pos`` (3,) [m] and rotation ``goal_rot`` (3, 3) (default:
        keep the current one), e.g. for an external goal sequence. With ``goal_mode="moving"`` the
        episode's path stops: the goal stays where it is set. Returns the observation."""
        pos = _vector("goal_pos", goal_pos, 3)
        if goal_rot is None:
            rot = self._goal_rot
        else:
            try:
                rot = np.asarray(goal_rot, np.float64)
            except (TypeError, ValueError) as err:
                raise ValueError(f"goal_rot={goal_rot!r} is not a (3, 3) rotation matrix") from err
            if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
                raise ValueError(f"goal_rot={goal_rot!r} is not a finite (3, 3) matrix")
            if not (np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) and np.linalg.det(rot) > 0):
                raise ValueError(f"goal_rot={rot.tolist()} is not a rotation matrix (R R^T = I, det R = 1)")
        self._goal_pos, self._goal_rot = pos.copy(), rot.copy()
        self._goal_moves = False
        return self.observation()

    # ---------------------------------------------------------------- step
    def _check_action(self, action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError) as err:
            raise ValueError(f"action={action!r} is not a numeric array of shape (6,)") from err
        if a.shape != (task.ACTION_SIZE,):
            raise ValueError(f"action has shape {a.shape}; expected ({task.ACTION_SIZE},), got {action!r}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action={a.tolist()} has non-finite values")
        return a

    def step(self, action):
        """One control step: action rule, ``decimation`` MuJoCo steps, reward and flags, in the
        order of ``ReachEnv.step``. Returns ``(obs, reward, terminated, truncated, info)``.

        ``info``: ``metrics`` (the JAX env's metric names, floats), ``dist``, ``rot_err``,
        ``tcp_speed``, ``tcp_pos``, ``goal_pos``, ``is_success``, ``nonfinite``, ``t``.
        """
        cfg, m, d = self.config, self.model, self.data
        action = np.clip(self._check_action(action), -1.0, 1.0)
        q = self._qpos.copy()
        self._ctrl[:] = task.control(q, action, self.q_min, self.q_max, self.vel_max, self.effort_max, cfg, np)
        for w in self._warnings:
            w.number = 0
        mass = self._payload_mass
        for _ in range(cfg.decimation):
            if mass > 0:
                task.payload_wrench(self._xfrc, d.site_xpos[self.tcp_site], d.xipos[self.tcp_body], self.tcp_body, np.float64(mass), np)
            mujoco.mj_step(m, d)
        finite = not any(w.number for w in self._warnings)
        finite = finite and bool(np.all(np.isfinite(self._qpos)) and np.all(np.isfinite(self._qvel)))
        if not finite:  # back to the last finite joint state, at rest (the episode ends here)
            self._qpos[:] = q
            self._qvel[:] = 0.0
            for w in self._warnings:
                w.number = 0
        q1, qd1 = self._qpos.copy(), self._qvel.copy()

        t = self._t + 1
        if self._goal_moves:
            self._path_angle, self._goal_pos, self._goal_rot, self._path_rate = task.advance_goal(
                self._path_angle, self._path_rate, self._path_start, self._path_end, self._path_side, self._pose_rate, cfg, np
            )
            self._path_angle = float(self._path_angle)
        goal_pos, goal_rot = self._goal_pos, self._goal_rot

        self._update_kinematics()
        tcp_pos, tcp_rot, tcp_speed = self._tcp_pos, self._tcp_rot, self._tcp_speed
        tcp, goal = (tcp_pos, tcp_rot, tcp_speed), (goal_pos, goal_rot)
        out = task.transition(q1, qd1, finite, tcp, goal, action, self._prev_action, t, self._reached, self._episode_return, self, cfg, np)
        self._prev_action = action
        self._t = t
        self._reached = out["reached"]
        self._episode_return = out["episode_return"]
        obs, reward, terminated, truncated = out["obs"], out["reward"], out["terminated"], out["truncated"]
        dist, rot_err, success_now, metrics = out["dist"], out["rot_err"], out["success"], out["metrics"]
        info = {
            "metrics": metrics,
            "dist": dist,
            "rot_err": rot_err,
            "tcp_speed": tcp_speed,
            "tcp_pos": tcp_pos.copy(),
            "goal_pos": goal_pos.copy(),
            "is_success": bool(success_now),
            "nonfinite": not finite,
            "t": t,
        }
        return obs, reward, terminated, truncated, info
