"""The metadata's arm on C MuJoCo: its state to the observation (the metadata's layout), the action
rule and the physics steps, and position-only IK for setting goals up."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from ddpg_jax.core import checks
from ddpg_jax.deploy.realtime.actor import check_metadata
from ddpg_jax.deploy.realtime.config import RealtimeError
from ddpg_jax.envs import task
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import Robot, RobotTableError, robot_from_table

OBS_PARTS = {"q": 6, "qdot": 6, "tcp_pos_error": 3, "tcp_rot_error": 3, "prev_action": 6}
"""Observation parts this runner can build from MuJoCo's state, with their sizes."""


class RealtimeArm:
    """The metadata's arm on :class:`CpuReachEnv`'s model, with the observation and action rule read
    from the metadata. ``observe`` / ``act`` touch preallocated buffers only.

    Attributes: ``env`` (the CpuReachEnv), ``model`` / ``data``, ``robot``, ``env_config`` (the
    trained task's), ``control_dt``, ``decimation``, ``max_step``, ``q_min`` / ``q_max`` (6,).
    """

    def __init__(self, meta: dict, seed: int = 0):
        check_metadata(meta)
        try:
            robot = robot_from_table(dict(meta["robot"]["table"]))
        except (RobotTableError, KeyError, TypeError, ValueError) as err:
            raise RealtimeError(f"the actor's robot table is unusable ({err}); re-export the run") from err
        try:
            env_config = task.ReachConfig(**meta["env_config"]).validate()
        except (TypeError, ValueError) as err:
            raise RealtimeError(f"the actor's env_config is not a task config of this version ({err}); re-export the run") from err
        if abs(meta["physics_dt"] - env_config.physics_dt) > 1e-15 or meta["decimation"] != env_config.decimation:
            raise RealtimeError(
                "the actor's physics_dt / decimation disagree with its env_config: the metadata is corrupt; re-export the run"
            )
        expected = mjcf.generate_mjcf(robot, timestep=env_config.physics_dt, actuator=env_config.action_mode)
        if expected != meta["mjcf"]:
            raise RealtimeError(
                "the MJCF in the actor's metadata differs from the one this version generates from the same D-H table "
                "(the generator or the table changed since the export): re-export the run with this version"
            )
        self.robot: Robot = robot
        self.env_config = env_config
        # The runner sets goals itself and carries no payload; the physics is the trained one.
        self.env = CpuReachEnv(
            robot, dataclasses.replace(env_config, goal_mode="fixed", payload_mass_max=0.0, terminate_on_success=False), seed=seed
        )
        self.model, self.data = self.env.model, self.env.data
        self.site = self.model.site(meta["tcp_site"]).id
        self.control_dt = float(meta["control_dt"])
        self.decimation = int(meta["decimation"])
        self.mode = meta["action"]["mode"]
        if self.mode not in task.ACTION_MODES:
            raise RealtimeError(f"the actor's action mode {self.mode!r} is unknown; allowed: {list(task.ACTION_MODES)}")
        self.max_step = self._joint_vector(meta["action"]["max_step"], "action.max_step")
        self.exponent = float(meta["action"].get("exponent", 1.0))  # exports before the exponent: the linear rule
        if self.exponent != env_config.action_exponent:
            raise RealtimeError(
                f"the actor's action exponent {self.exponent!r} disagrees with its env_config's "
                f"{env_config.action_exponent!r}: the metadata is corrupt; re-export the run"
            )
        self.q_min = self._joint_vector(meta["joint_limits"]["q_min"], "joint_limits.q_min")
        self.q_max = self._joint_vector(meta["joint_limits"]["q_max"], "joint_limits.q_max")
        self.effort_max = self._joint_vector(meta["joint_limits"]["effort_max"], "joint_limits.effort_max")
        if not np.allclose(self.max_step, task.max_step(self.env.vel_max, env_config), rtol=1e-9, atol=0):
            raise RealtimeError("the actor's max_step disagrees with its robot's speed limits x control period: re-export the run")
        if meta["orientation_error_convention"] != task.ORIENTATION_ERROR_CONVENTION:
            raise RealtimeError(
                f"the actor's orientation error is {meta['orientation_error_convention']!r}; this runner builds "
                f"{task.ORIENTATION_ERROR_CONVENTION!r}: re-export the run"
            )
        self.layout = self._read_layout(meta["observation"])
        self.obs_size = int(meta["observation"]["size"])
        self._obs64 = np.zeros(self.obs_size)
        self.obs = np.zeros(self.obs_size, np.float32)
        """The observation buffer ``observe`` fills (its torch view is what the actor reads)."""
        self._rerr = np.zeros((3, 3))
        self._quat = np.zeros(4)
        self._rot_part = np.zeros(3)
        self._ctrl = np.zeros(6)
        self._jacp = np.zeros((3, self.model.nv))
        self._ik_data = mujoco.MjData(self.model)
        self.tcp_speed = 0.0

    @staticmethod
    def _joint_vector(values, name) -> np.ndarray:
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise RealtimeError(f"the actor's metadata {name} is {values!r}; expected six finite numbers")
        return arr

    @staticmethod
    def _read_layout(observation: dict) -> list[tuple[str, slice, float]]:
        rows, stop = [], 0
        for row in observation["layout"]:
            name, size, scale = row.get("name"), row.get("size"), row.get("scale")
            if name not in OBS_PARTS:
                raise RealtimeError(f"the actor's observation has a part {name!r} this runner cannot build; known: {sorted(OBS_PARTS)}")
            if size != OBS_PARTS[name] or not checks.is_number(scale) or row.get("start") != stop:
                raise RealtimeError(f"the actor's observation part {row!r} is inconsistent (size {OBS_PARTS[name]} expected, contiguous)")
            rows.append((name, slice(stop, stop + size), float(scale)))
            stop += size
        if stop != observation["size"]:
            raise RealtimeError(f"the actor's observation layout covers {stop} values; its size is {observation['size']}")
        return rows

    # ---------------------------------------------------------------- state
    def reset(self, q0) -> None:
        """The arm at rest at joint angles ``q0`` (6,), servo target ``q0`` (``CpuReachEnv.reset_to``)."""
        q0 = np.asarray(q0, np.float64)
        self.env.reset_to(q0, q0)
        self._update_kinematics()

    def set_state(self, q, qdot) -> None:
        """Joint angles and speeds (for tests and tools); site poses and TCP speed follow."""
        self.data.qpos[:] = q
        self.data.qvel[:] = qdot
        self._update_kinematics()

    @property
    def tcp_pos(self) -> np.ndarray:
        """TCP position (3,) of the current state (a view: copy it to keep it)."""
        return self.data.site_xpos[self.site]

    def tcp_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation of joint configuration ``q`` (MuJoCo, not the live state)."""
        return self.env.tcp_pose(q)

    def rot_error(self, goal_rot: np.ndarray) -> float:
        """The angle [rad] of ``goal_rot @ R_tcp.T`` for the current state (the task's ``rot_err``, through
        MuJoCo's ``mju_mat2Quat`` as :meth:`observe`)."""
        mujoco.mju_mulMatMatT(self._rerr, goal_rot, self.data.site_xmat[self.site].reshape(3, 3))
        mujoco.mju_mat2Quat(self._quat, self._rerr.reshape(9))
        w, x, y, z = self._quat
        return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))

    def _update_kinematics(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, None, self.site)
        v = self._jacp @ d.qvel
        self.tcp_speed = math.sqrt(float(v @ v))

    # ---------------------------------------------------------------- observation
    def observe(self, goal_pos: np.ndarray, goal_rot: np.ndarray, prev_action: np.ndarray) -> np.ndarray:
        """Fill and return :attr:`obs` (float32) for the current state, in the metadata's layout."""
        d = self.data
        tcp_pos = d.site_xpos[self.site]
        mujoco.mju_mulMatMatT(self._rerr, goal_rot, d.site_xmat[self.site].reshape(3, 3))
        mujoco.mju_mat2Quat(self._quat, self._rerr.reshape(9))
        w, x, y, z = self._quat
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        sin_half = math.sqrt(x * x + y * y + z * z)
        # rotvec = axis * angle, angle = 2 atan2(sin_half, w); its limit at 0 is 2 v / w (as task.observe).
        scale = 2.0 * math.atan2(sin_half, w) / sin_half if sin_half > 1e-7 else 2.0 / max(w, 1e-12)
        rot = self._rot_part
        rot[0], rot[1], rot[2] = x * scale, y * scale, z * scale
        out = self._obs64
        for name, sl, s in self.layout:
            if name == "q":
                np.multiply(d.qpos, s, out=out[sl])
            elif name == "qdot":
                np.multiply(d.qvel, s, out=out[sl])
            elif name == "tcp_pos_error":
                np.subtract(tcp_pos, goal_pos, out=out[sl])
                if s != 1.0:
                    out[sl] *= s
            elif name == "tcp_rot_error":
                np.multiply(rot, s, out=out[sl])
            else:  # prev_action
                np.multiply(prev_action, s, out=out[sl])
        self.obs[:] = out
        return self.obs

    # ---------------------------------------------------------------- action
    def act(self, action: np.ndarray) -> None:
        """The metadata's action rule for ``action`` (6,) (clipped to [-1, 1] here), then
        ``decimation`` physics steps; site poses and TCP speed of the new state follow."""
        m, d = self.model, self.data
        a = np.clip(action, -1.0, 1.0)
        if self.mode == "position":
            if self.exponent != 1.0:
                a = np.sign(a) * np.abs(a) ** self.exponent
            np.multiply(a, self.max_step, out=self._ctrl)
            self._ctrl += d.qpos
            np.clip(self._ctrl, self.q_min, self.q_max, out=self._ctrl)
        else:
            np.multiply(a, self.effort_max, out=self._ctrl)
        d.ctrl[:] = self._ctrl
        for _ in range(self.decimation):
            mujoco.mj_step(m, d)
        self._update_kinematics()

    # ---------------------------------------------------------------- inverse kinematics (set-up only)
    def position_ik(self, target, q_init, iters: int = 200, damping: float = 0.02) -> tuple[np.ndarray, float]:
        """Joint angles (6,) within the limits whose TCP is nearest ``target`` (3,) by damped least
        squares from ``q_init``, and the remaining distance [m]. For set-up, not the loop."""
        m, d = self.model, self._ik_data
        q = np.clip(np.asarray(q_init, np.float64).copy(), self.q_min, self.q_max)
        target = np.asarray(target, np.float64)
        jac = np.zeros((3, m.nv))
        err_norm = math.inf
        for _ in range(iters):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err = target - d.site_xpos[self.site]
            err_norm = float(np.linalg.norm(err))
            if err_norm < 1e-5:
                break
            mujoco.mj_jacSite(m, d, jac, None, self.site)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(3), err)
            biggest = float(np.max(np.abs(dq)))
            if biggest > 0.2:
                dq *= 0.2 / biggest
            q = np.clip(q + dq, self.q_min, self.q_max)
        return q, err_norm
