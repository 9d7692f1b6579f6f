"""The arm's own kinematics in the actor's loss: what an action's commanded step does, differentiably.

The observation holds the joints ``q`` and the TCP's position and orientation errors, so the goal is
``FK(q) - error`` (a moving goal: the same from the stored next observation, which holds where the
goal went during the step). The action rule's target ``q' = servo_target(q, a)`` is where the
position servo settles the arm (gravity is compensated): the kinematic twin's ideal servo, with
``qdot' = (q' - q) / control_dt``. Through the D-H kinematics (:func:`kinematics.tcp_pose_fused`) the
TCP after that step, its distance to the goal, the task's reward of the step and the next
observation are all differentiable in the action. :class:`KinematicModel` gives the two forms the
learner adds to the actor's loss (``LearnerConfig.kin_guide`` and ``kin_value``):

* the **kinematic guide**: a precision-shaped penalty ``k(d')`` of the distance ``d'`` after the step
  (``log(d' + eps)``, or the kernel term's shape); for tasks that score the orientation, of the pose
  error ``d' + L angle'`` (the orientation error as a length, :data:`ROTATION_LENGTH`);
* the **one-step value**: ``r(s, a) + gamma Q(s', mu(s'))`` with ``s'`` and ``r`` predicted (SVG(1)).

Nothing here is used outside training: the exported actor and the action rule are unchanged.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ddpg_jax.envs import task
from ddpg_jax.envs.task import ReachConfig
from ddpg_jax.learn.learner import GUIDE_SHAPES
from ddpg_jax.model import kinematics, rotations
from ddpg_jax.model.robot import Robot

ROTATION_LENGTH = 0.1
"""Lever arm [m] that turns an orientation error into a length for the guide's pose error d + L angle: 10 degrees
weigh as 17 mm (the pose task's tolerances, 2 cm and 10 degrees, about alike). One shape of the summed error,
not a sum of two shapes: a log barrier on the position alone would hold the TCP in place while the orientation
is still wrong."""


def _split(obs):
    """(q [rad], TCP position error [m], orientation error [rad], previous action) of observations."""
    parts = {}
    for name in ("q", "tcp_pos_error", "tcp_rot_error", "prev_action"):
        where, scale = task.obs_slice(name)
        parts[name] = obs[..., where] / scale if scale != 1.0 else obs[..., where]
    return parts["q"], parts["tcp_pos_error"], parts["tcp_rot_error"], parts["prev_action"]


class KinematicModel:
    """The ideal servo's control step of a robot's arm under a task, over batches of observations.

    ``robot``: the arm (its D-H table, joint limits and speeds); ``config``: the training task (which
    terms exist, the moving goal, the orientation); per-call ``weights`` are a run's own task weights
    (``TrainingState.hparams``), as the env's step takes them."""

    def __init__(self, robot: Robot, config: ReachConfig, guide_shape: str = "log", eps: float = 1e-3):
        if config.action_mode != "position":
            raise ValueError(f"the kinematic model needs action_mode='position' (the servo's target), got {config.action_mode!r}")
        if guide_shape not in GUIDE_SHAPES:
            raise ValueError(f"guide_shape={guide_shape!r}; allowed: {list(GUIDE_SHAPES)}")
        f32 = jnp.float32
        self.config = config
        self.dh = jax.tree.map(lambda x: jnp.asarray(x, f32), robot.dh)
        self.q_min = jnp.asarray(robot.q_min, f32)
        self.q_max = jnp.asarray(robot.q_max, f32)
        self.vel_max = jnp.asarray(robot.vel_max, f32)
        self.reach = float(abs(robot.dh.a).sum() + abs(robot.dh.d).sum())
        self.guide_shape, self.eps = guide_shape, float(eps)
        self.moving = config.goal_mode == "moving"
        self.orientation = bool(config.pose_task) or task.enabled(config.w_orientation)

    def task_config(self, weights=None) -> ReachConfig:
        """The task with a run's own weights (traced values) in place of the config's."""
        return self.config if not weights else dataclasses.replace(self.config, **weights)

    # ---------------------------------------------------------------- pieces
    def goal(self, obs, next_obs1):
        """Goal position (B, 3) and rotation (B, 3, 3) at the end of the step: from the observation, or
        for a moving goal from the next one (constants: no gradient)."""
        q, pos_err, rot_err, _ = _split(next_obs1 if self.moving else obs)
        tcp, rot = kinematics.tcp_pose_fused(self.dh, q)
        goal_rot = rotations.matrix_from_rotvec(rot_err, jnp) @ rot
        return jax.lax.stop_gradient(tcp - pos_err), jax.lax.stop_gradient(goal_rot)

    def target(self, q, action, cfg: ReachConfig):
        """The action rule's joint target (where the servo settles the arm)."""
        return task.servo_target(q, action, self.q_min, self.q_max, self.vel_max, cfg, jnp)

    def step(self, obs, action, next_obs1, weights=None):
        """The predicted step: a dict of the joints ``q1``, TCP ``tcp1`` / ``rot1`` after it, the goal
        ``goal_pos`` / ``goal_rot``, the distance ``dist`` and orientation error ``rot_err`` [rad] after
        it, and the joints ``q`` and TCP ``tcp`` before it."""
        cfg = self.task_config(weights)
        q, _, _, _ = _split(obs)
        goal_pos, goal_rot = self.goal(obs, next_obs1)
        q1 = self.target(q, action, cfg)
        tcp1, rot1 = kinematics.tcp_pose_fused(self.dh, q1)
        dist = jnp.sqrt(jnp.sum((tcp1 - goal_pos) ** 2, axis=-1) + 1e-18)
        rot_vec = rotations.rotvec_from_matrix_smooth(goal_rot @ jnp.swapaxes(rot1, -1, -2), jnp)
        rot_err = jnp.sqrt(jnp.sum(rot_vec**2, axis=-1) + 1e-18)
        return {"q": q, "q1": q1, "tcp1": tcp1, "rot1": rot1, "goal_pos": goal_pos, "goal_rot": goal_rot, "dist": dist, "rot_err": rot_err}

    def shape(self, dist, shape: str | None = None):
        """The guide's precision-shaped penalty of a distance [m]: log(d + eps), or minus the kernel
        term's sum of kernels (the task's scales); ``shape``: that one instead of the model's."""
        if (shape or self.guide_shape) == "log":
            return jnp.log(dist + self.eps)
        return -task.kernel_term(dist, dataclasses.replace(self.config, w_kernel=1.0), jnp)

    # ---------------------------------------------------------------- the two forms
    def guide_error(self, obs, action, next_obs1, weights=None):
        """(B,) the error the guide shapes [m]: the distance after the step, or where the task has an
        orientation the pose error, the distance plus the orientation error as a length
        (:data:`ROTATION_LENGTH`)."""
        s = self.step(obs, action, next_obs1, weights)
        return s["dist"] + ROTATION_LENGTH * s["rot_err"] if self.orientation else s["dist"]

    def guide(self, obs, action, next_obs1, weights=None):
        """(B,) the kinematic guide's penalty of each action: the shape of :meth:`guide_error`."""
        return self.shape(self.guide_error(obs, action, next_obs1, weights))

    def value_step(self, obs, action, next_obs1, weights=None, reward_scale=1.0):
        """(reward (B,), next observation (B, 24)) of the predicted step: the task's own reward terms
        (no success or time-out events) times ``reward_scale``, and the observation the kinematic twin
        would give after it."""
        cfg = self.task_config(weights)
        s = self.step(obs, action, next_obs1, weights)
        _, _, _, prev_action = _split(obs)
        a = jnp.clip(action, -1.0, 1.0)
        q, q1 = s["q"], s["q1"]
        qdot1 = (q1 - q) / cfg.control_dt
        tcp0, _ = kinematics.tcp_pose_fused(self.dh, q)
        tcp_speed = jnp.sqrt(jnp.sum((s["tcp1"] - jax.lax.stop_gradient(tcp0)) ** 2, axis=-1) + 1e-18) / cfg.control_dt
        zero = jnp.zeros_like(s["dist"])
        terms = task.reward_terms(
            s["dist"], s["rot_err"], a, prev_action, q1, self.q_min, self.q_max, self.reach, zero, zero, tcp_speed, cfg, jnp
        )
        reward = sum(terms.values()) * reward_scale
        parts = {
            "q": q1,
            "qdot": qdot1,
            "tcp_pos_error": s["tcp1"] - s["goal_pos"],
            "tcp_rot_error": rotations.rotvec_from_matrix_smooth(s["goal_rot"] @ jnp.swapaxes(s["rot1"], -1, -2), jnp),
            "prev_action": a,
        }
        next_obs = jnp.concatenate([parts[name] * scale for name, _, scale, _ in task.OBS_LAYOUT], axis=-1)
        return reward, next_obs.astype(jnp.float32)
