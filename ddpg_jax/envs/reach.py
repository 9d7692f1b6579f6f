"""The reach environment in JAX: functional ``reset(key)`` / ``step(state, action)``.

Three physics backends share the task code: MJX (the product, vmapped over thousands of arms), the
rigid-body twin (:mod:`ddpg_jax.envs.rigid`: the same arm's joint-space dynamics and servos in jnp,
fast on a CPU) and a kinematic twin whose joints follow the servo target ideally (for fast CPU tests
and tutorials). All compute the TCP from the jnp D-H kinematics, so for the same joint state they return the
same observation, reward and flags. Functions are unbatched: ``jax.vmap`` them over envs (the
leading axis of every batched leaf is the env axis, ready to shard over devices).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ddpg_jax.core import utils
from ddpg_jax.envs import task
from ddpg_jax.envs.rigid import RigidPhysics
from ddpg_jax.envs.task import ReachConfig, payload_wrench
from ddpg_jax.model import kinematics, mjcf
from ddpg_jax.model.robot import Robot


@struct.dataclass
class TaskState:
    """Per-env task variables carried between steps."""

    goal_pos: jax.Array  # (3,) goal TCP position [m]
    goal_rot: jax.Array  # (3, 3) goal TCP orientation
    path_start: jax.Array  # (6,) joint configuration of the goal at loop angle 0 (task.goal_loop)
    path_end: jax.Array  # (6,) joint configuration at loop angle pi (== start for fixed goals)
    path_side: jax.Array  # (6,) the loop's sin(angle) amplitude [rad] (zero for fixed goals)
    path_angle: jax.Array  # () the goal's loop angle [rad]
    path_rate: jax.Array  # () TCP speed per unit loop angle at path_angle [m/rad] (zero for fixed goals)
    prev_action: jax.Array  # (6,) previous normalised action
    t: jax.Array  # () int32 control steps taken in this episode
    payload_mass: jax.Array  # () payload at the flange [kg]
    key: jax.Array  # PRNG key for the next auto-reset
    episode_return: jax.Array  # () reward summed over the episode so far
    reached: jax.Array  # () bool: success already counted this episode


@struct.dataclass
class EnvState:
    """State of one environment (batched: every leaf gains a leading env axis)."""

    physics: Any  # backend physics state: mjx.Data or KinematicPhysicsState
    task: TaskState
    obs: jax.Array  # (24,) float32 observation after the step (after auto-reset: the new episode's)
    reward: jax.Array  # () float32
    terminated: jax.Array  # () float32, 1 = terminal (do not bootstrap)
    truncated: jax.Array  # () float32, 1 = time limit without terminal outcome (bootstrap)
    metrics: dict  # named float32 scalars: reward terms, distance, success, ...
    info: dict  # "final_obs": (24,) observation before auto-reset (the bootstrap target);
    #             "achieved": (3,) TCP position of that observation [m] (hindsight goals)


@struct.dataclass
class KinematicPhysicsState:
    q: jax.Array  # (6,) joint angles [rad]
    qdot: jax.Array  # (6,) joint velocities [rad/s]


class KinematicPhysics:
    """Ideal servo: the joints reach the target within one control step, qdot = (q' - q) / dt."""

    name = "kinematic"

    def __init__(self, robot: Robot, config: ReachConfig):
        if config.action_mode != "position":
            raise ValueError(
                f"the kinematic backend supports action_mode='position' only, got {config.action_mode!r}; "
                "use backend='mjx' or 'cpu' for torque control"
            )
        self.control_dt = config.control_dt

    def init(self, q0):
        return KinematicPhysicsState(q=q0, qdot=jnp.zeros_like(q0))

    def step(self, phys, ctrl, payload_mass):
        del payload_mass  # an ideal servo carries any payload
        return KinematicPhysicsState(q=ctrl, qdot=(ctrl - phys.q) / self.control_dt)

    def joints(self, phys):
        return phys.q, phys.qdot


MJX_DISABLED = {"full": (), "no_limits": ("LIMIT",), "lean": ("LIMIT", "GRAVITY", "SPRING", "DAMPER")}
"""``mujoco.mjtDisableBit`` names (without ``mjDSBL_``) each :data:`~ddpg_jax.envs.task.MJX_VARIANTS` entry sets on
the MJX model: work this arm never needs (contacts are off in every variant)."""


def mjx_model(robot: Robot, config: ReachConfig):
    """The ``mujoco.MjModel`` the MJX backend steps: the generated arm with the disable flags of ``config.mjx_physics``'s
    variant (:data:`MJX_DISABLED`); raises ``ValueError`` where a flag would change this model's physics (a link
    without gravity compensation, a joint spring or damper)."""
    import mujoco  # here only: MuJoCo picks its GL backend at import (mjcf.load_model imports it too)

    model = mjcf.load_model(robot, timestep=config.physics_dt, actuator=config.action_mode)
    variant = task.mjx_parts(config.mjx_physics)[1]
    names = MJX_DISABLED[variant]
    if "GRAVITY" in names and not (model.body_gravcomp[1:] == 1).all():
        raise ValueError(f"mjx_physics={config.mjx_physics!r} drops gravity, but not every link of this model is gravity-compensated")
    if ("SPRING" in names or "DAMPER" in names) and (model.jnt_stiffness.any() or model.dof_damping.any()):
        raise ValueError(f"mjx_physics={config.mjx_physics!r} drops springs and dampers, but this model has joint stiffness or damping")
    for name in names:
        model.opt.disableflags |= int(getattr(mujoco.mjtDisableBit, f"mjDSBL_{name}"))
    return model


class MJXPhysics:
    """MuJoCo MJX physics of the generated model, ``decimation`` substeps per control step.

    ``config.mjx_physics`` picks the model's work (:func:`mjx_model`; ``full``: the generated model as it is) and MJX's
    implementation (``jax``; ``warp:<variant>``: MuJoCo Warp, which needs ``warp-lang``)."""

    name = "mjx"

    def __init__(self, robot: Robot, config: ReachConfig):
        mjx = utils.quiet_mjx_import()
        self._mjx = mjx
        self.impl, self.variant = task.mjx_parts(config.mjx_physics)
        self.mj_model = mjx_model(robot, config)
        self._template = None
        if self.impl == "warp":
            if not warp_available():
                raise ValueError(
                    f"mjx_physics={config.mjx_physics!r} needs the warp-lang package (pip install warp-lang); mjx_physics={self.variant!r} runs without it"
                )
            self.model = mjx.put_model(self.mj_model, impl="warp")
            self._template = mjx.make_data(self.mj_model, impl="warp")  # Warp builds its data from the MjModel only
        else:
            self.model = mjx.put_model(self.mj_model)
        self.decimation = config.decimation
        self.position_mode = config.action_mode == "position"
        self.tcp_site = self.mj_model.site(mjcf.TCP_SITE).id
        self.tcp_body = int(self.mj_model.site_bodyid[self.tcp_site])
        self.with_payload = config.payload_mass_max > 0

    def init(self, q0):
        data = self._mjx.make_data(self.model) if self._template is None else self._template
        ctrl = q0 if self.position_mode else jnp.zeros_like(q0)
        data = data.replace(qpos=q0.astype(data.qpos.dtype), ctrl=ctrl.astype(data.ctrl.dtype))
        if self.with_payload:  # the payload wrench of the first substep needs the flange pose
            data = self._mjx.kinematics(self.model, data)
        return data

    def step(self, data, ctrl, payload_mass):
        data = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))

        def substep(d, _):
            if self.with_payload:
                d = d.replace(
                    xfrc_applied=payload_wrench(
                        d.xfrc_applied, d.site_xpos[self.tcp_site], d.xipos[self.tcp_body], self.tcp_body, payload_mass, jnp
                    )
                )
            return self._mjx.step(self.model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=self.decimation)
        return data

    def joints(self, data):
        return data.qpos, data.qvel


def warp_available() -> bool:
    """Whether MJX's Warp implementation can run here (the ``warp-lang`` package imports)."""
    utils.quiet_mjx_import()
    from mujoco.mjx import warp as mjx_warp  # mujoco.mjx's own check of the warp import

    return bool(mjx_warp.WARP_INSTALLED)


PHYSICS = {"mjx": MJXPhysics, "kinematic": KinematicPhysics, "rigid": RigidPhysics}


class ReachEnv:
    """Reach (and track) a goal pose with a six-axis arm; the task of :mod:`ddpg_jax.envs.task`.

    Static things (the robot's arrays, the compiled model) live on the object; the state is an
    :class:`EnvState` pytree. ``reset`` / ``step`` are pure and unbatched.
    """

    def __init__(self, robot: Robot, config: ReachConfig = ReachConfig(), backend: str = "mjx", autoreset: bool = True):
        if backend not in PHYSICS:
            raise ValueError(f"backend={backend!r}; allowed: {sorted(PHYSICS)} (and 'cpu' via make_env)")
        self.robot = robot
        self.config = config.validate()
        self.backend = backend
        self.autoreset = autoreset
        self.physics = PHYSICS[backend](robot, config)
        f32 = jnp.float32
        self.q_min = jnp.asarray(robot.q_min, f32)
        self.q_max = jnp.asarray(robot.q_max, f32)
        self.vel_max = jnp.asarray(robot.vel_max, f32)
        self.effort_max = jnp.asarray(robot.effort_max, f32)
        self.dh = jax.tree.map(lambda x: jnp.asarray(x, f32), robot.dh)
        self.reach = float(abs(robot.dh.a).sum() + abs(robot.dh.d).sum())

    # ---------------------------------------------------------------- sizes
    @property
    def observation_size(self) -> int:
        return int(jax.eval_shape(self.reset, jax.random.key(0)).obs.shape[-1])

    @property
    def action_size(self) -> int:
        return task.ACTION_SIZE

    # ---------------------------------------------------------------- sampling
    def sample_start_goal(self, key):
        """A random start configuration and goal configuration (within ``task.sample_range``) whose TCPs are at least
        ``min_goal_distance`` apart (the first of ``goal_candidates`` tries that is, else the farthest)."""
        k_start, k_goal = jax.random.split(key)
        lo, hi = task.sample_range(self.q_min, self.q_max, self.config)
        q0 = jax.random.uniform(k_start, (6,), jnp.float32, lo, hi)
        cands = jax.random.uniform(k_goal, (self.config.goal_candidates, 6), jnp.float32, lo, hi)
        start_pos, _ = kinematics.tcp_pose(self.dh, q0)
        cand_pos, _ = kinematics.tcp_pose(self.dh, cands)
        gap = jnp.linalg.norm(cand_pos - start_pos, axis=-1)
        ok = gap >= self.config.min_goal_distance
        pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(gap))
        return q0, cands[pick]

    # ---------------------------------------------------------------- reset
    def reset(self, key) -> EnvState:
        """A new episode from a random start and goal."""
        key, k_pair = jax.random.split(key)
        q0, goal_q = self.sample_start_goal(k_pair)
        return self.reset_to(key, q0, goal_q)

    def goal_path(self, key, goal_q):
        """(path_end, path_side) of the moving goal's loop that ``reset_to(key, q0, goal_q)`` draws:
        path_end uniform in ``task.sample_range``, path_side uniform within ``task.goal_side_limit``."""
        k_end, k_side = jax.random.split(jax.random.split(key, 3)[1])
        lo, hi = task.sample_range(self.q_min, self.q_max, self.config)
        goal_q = jnp.asarray(goal_q, jnp.float32)
        path_end = jax.random.uniform(k_end, (6,), jnp.float32, lo, hi)
        side = jax.random.uniform(k_side, (6,), jnp.float32, -1.0, 1.0) * task.goal_side_limit(goal_q, path_end, lo, hi, jnp)
        return path_end, side

    def _pose_rate(self, q, dq):
        """TCP pose of configuration ``q`` and its TCP speed per unit of ``dq`` (``task.advance_goal``'s kinematics)."""
        pos, rot = kinematics.tcp_pose(self.dh, q)
        return pos, rot, task.goal_path_rate(kinematics.geometric_jacobian(self.dh, q)[..., :3, :], dq, jnp)

    def reset_to(self, key, q0, goal_q, path_end=None, path_side=None) -> EnvState:
        """A new episode from the given start and goal joint configurations (evaluation sets); moving
        goals run around the loop of ``path_end`` / ``path_side`` (default: :meth:`goal_path`'s)."""
        q0 = jnp.asarray(q0, jnp.float32)
        goal_q = jnp.asarray(goal_q, jnp.float32)
        zero = jnp.zeros((), jnp.float32)
        if self.config.goal_mode == "moving":
            drawn_end, drawn_side = self.goal_path(key, goal_q)
            path_end = drawn_end if path_end is None else jnp.asarray(path_end, jnp.float32)
            path_side = drawn_side if path_side is None else jnp.asarray(path_side, jnp.float32)
            path_rate = self._pose_rate(*task.goal_loop(goal_q, path_end, path_side, zero, jnp))[2]
        elif path_end is not None or path_side is not None:
            raise ValueError(
                f"path_end / path_side: a goal loop needs goal_mode='moving' (this env's goal_mode is {self.config.goal_mode!r})"
            )
        else:
            path_end, path_side, path_rate = goal_q, jnp.zeros(6, jnp.float32), zero
        key, _, k_payload = jax.random.split(key, 3)
        payload = jax.random.uniform(k_payload, (), jnp.float32, 0.0, self.config.payload_mass_max)
        goal_pos, goal_rot = kinematics.tcp_pose(self.dh, goal_q)
        ts = TaskState(
            goal_pos=goal_pos,
            goal_rot=goal_rot,
            path_start=goal_q,
            path_end=path_end,
            path_side=path_side,
            path_angle=zero,
            path_rate=jnp.asarray(path_rate, jnp.float32),
            prev_action=jnp.zeros(6, jnp.float32),
            t=jnp.zeros((), jnp.int32),
            payload_mass=payload,
            key=key,
            episode_return=jnp.zeros((), jnp.float32),
            reached=jnp.zeros((), bool),
        )
        phys = self.physics.init(q0)
        q, qdot = self.physics.joints(phys)
        tcp_pos, tcp_rot = kinematics.tcp_pose(self.dh, q)
        obs = task.observe(q, qdot, tcp_pos, tcp_rot, ts.goal_pos, ts.goal_rot, ts.prev_action, jnp)
        zero = jnp.zeros((), jnp.float32)
        metrics = {name: zero for name in self.metric_names()}
        return EnvState(phys, ts, obs, zero, zero, zero, metrics, {"final_obs": obs, "achieved": tcp_pos})

    # ---------------------------------------------------------------- step
    def metric_names(self) -> list[str]:
        return task.metric_names(self.config)

    def step(self, state: EnvState, action, weights=None) -> EnvState:
        """One control step: action rule, ``decimation`` physics steps, reward, flags, auto-reset.

        ``weights``: ReachConfig reward fields (weights, bonuses, ``terminate_on_success``) given as
        traced values, which replace the config's for this step (a vmapped run's own); only terms the
        config switches on may be given."""
        cfg = self.config if not weights else dataclasses.replace(self.config, **weights)
        ts = state.task
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        q, _ = self.physics.joints(state.physics)
        ctrl = task.control(q, action, self.q_min, self.q_max, self.vel_max, self.effort_max, cfg, jnp)
        with jax.named_scope("physics"):  # the profile's labels (benchmarks/profile_train.py)
            phys = self.physics.step(state.physics, ctrl, ts.payload_mass)
        q1, qd1 = self.physics.joints(phys)
        finite = jnp.all(jnp.isfinite(q1)) & jnp.all(jnp.isfinite(qd1))
        q1 = jnp.where(finite, q1, q)
        qd1 = jnp.where(finite, qd1, 0.0)

        t = ts.t + 1
        if cfg.goal_mode == "moving":
            angle, goal_pos, goal_rot, rate = task.advance_goal(
                ts.path_angle, ts.path_rate, ts.path_start, ts.path_end, ts.path_side, self._pose_rate, cfg, jnp
            )
            ts = ts.replace(path_angle=angle, path_rate=rate)
        else:
            goal_pos, goal_rot = ts.goal_pos, ts.goal_rot

        with jax.named_scope("transition"):
            tcp_pos, tcp_rot = kinematics.tcp_pose(self.dh, q1)
            tcp_speed = jnp.linalg.norm(kinematics.geometric_jacobian(self.dh, q1)[:3] @ qd1)
            tcp, goal = (tcp_pos, tcp_rot, tcp_speed), (goal_pos, goal_rot)
            out = task.transition(q1, qd1, finite, tcp, goal, action, ts.prev_action, t, ts.reached, ts.episode_return, self, cfg, jnp)
        ts = ts.replace(
            goal_pos=goal_pos, goal_rot=goal_rot, prev_action=action, t=t, reached=out["reached"], episode_return=out["episode_return"]
        )
        obs, done = out["obs"], out["done"]
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        new = EnvState(
            phys,
            ts,
            obs,
            out["reward"],
            f32(out["terminated"]),
            f32(out["truncated"]),
            out["metrics"],
            {"final_obs": obs, "achieved": tcp_pos},
        )
        if not self.autoreset:
            return new
        key, k_reset = jax.random.split(ts.key)
        with jax.named_scope("reset"):
            fresh = self.reset(k_reset)
        new = new.replace(task=new.task.replace(key=key))
        pick = lambda a, b: jnp.where(done, a, b)  # noqa: E731
        return new.replace(
            physics=jax.tree.map(pick, fresh.physics, new.physics), task=jax.tree.map(pick, fresh.task, new.task), obs=pick(fresh.obs, obs)
        )
