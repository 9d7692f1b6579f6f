"""The rigid-body twin: the generated arm's joint-space dynamics in ``jax.numpy``, fast on a CPU.

A serial chain of six hinged bodies with the compiled MuJoCo model's masses, inertias, armature and
position servos, integrated as MuJoCo's ``implicitfast`` does (the servo's damping implicit in
velocity, semi-implicit Euler): per physics step

    f = clip(kp (ctrl - q) - kv qdot, -effort, effort)
    (M(q) + h diag(kv)) qacc = f - c(q, qdot) + J_flange^T F_payload
    qdot += h qacc;  q += h qdot

with M the joint-space mass matrix (composite of every body's mass and rotational inertia through
its Jacobian, plus armature) and c the Coriolis and centrifugal forces (from M by Lagrange's
equations: dM/dt qdot - 1/2 d(qdot^T M qdot)/dq). Gravity is compensated on every body
(``gravcomp="1"`` in the generated model), contacts are off and the joint ranges are never reached
by the servo targets, so nothing else acts. It follows the C MuJoCo and MJX arm far closer than the
kinematic twin's ideal servo (docs/task.md, backends), at a fraction of MJX's cost on a CPU.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ddpg_jax.envs.task import GRAVITY, ReachConfig
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import Robot


class RigidModel(NamedTuple):
    """The chain's constants, read from the compiled MuJoCo model (float32 arrays)."""

    body_pos: jax.Array  # (6, 3) each body's origin in its parent's frame
    body_rot: jax.Array  # (6, 3, 3) each body's rotation in its parent's frame (before its joint)
    com: jax.Array  # (6, 3) centre of mass in the body frame
    inertia: jax.Array  # (6, 3, 3) rotational inertia about the centre of mass, body frame
    mass: jax.Array  # (6,)
    armature: jax.Array  # (6,)
    kp: jax.Array  # (6,) servo stiffness [N m / rad]
    kv: jax.Array  # (6,) servo damping [N m s / rad]
    force_min: jax.Array  # (6,)
    force_max: jax.Array  # (6,)
    flange: jax.Array  # (3,) the TCP site in the last body's frame


def _quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid_model(mj_model, tcp_site: int) -> RigidModel:
    """The :class:`RigidModel` of a compiled generated arm (bodies 1-6 are the links, in order)."""
    if mj_model.nbody != 7 or mj_model.nv != 6:
        raise ValueError(f"the rigid twin models a chain of 6 hinged links; this model has {mj_model.nbody - 1} bodies, {mj_model.nv} dofs")
    links = range(1, 7)
    rot = [_quat_to_matrix(mj_model.body_quat[b]) for b in links]
    irot = [_quat_to_matrix(mj_model.body_iquat[b]) for b in links]
    inertia = [r @ np.diag(mj_model.body_inertia[b]) @ r.T for b, r in zip(links, irot)]
    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    force = np.where(mj_model.actuator_forcelimited[:, None] > 0, mj_model.actuator_forcerange, [[-np.inf, np.inf]])
    return RigidModel(
        body_pos=f32(mj_model.body_pos[1:7]),
        body_rot=f32(rot),
        com=f32(mj_model.body_ipos[1:7]),
        inertia=f32(inertia),
        mass=f32(mj_model.body_mass[1:7]),
        armature=f32(mj_model.dof_armature),
        kp=f32(mj_model.actuator_gainprm[:, 0]),
        kv=f32(-mj_model.actuator_biasprm[:, 2]),
        force_min=f32(force[:, 0]),
        force_max=f32(force[:, 1]),
        flange=f32(mj_model.site_pos[tcp_site]),
    )


def _rot_z(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])


def frames(model: RigidModel, q):
    """World rotation (6, 3, 3) and origin (6, 3) of every link body (its joint axis is the rotation's z)."""
    rot, pos = jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype)
    rots, origins = [], []
    for i in range(6):
        pos = pos + rot @ model.body_pos[i]
        rot = rot @ model.body_rot[i] @ _rot_z(q[i])
        rots.append(rot)
        origins.append(pos)
    return jnp.stack(rots), jnp.stack(origins)


def _point_jacobian(axes, origins, point, upto: int):
    """(3, 6) linear Jacobian of a point moving with body ``upto``: z_j x (point - p_j) for j <= upto."""
    cols = jnp.cross(axes, point[None, :] - origins)  # (6, 3)
    mask = (jnp.arange(6) <= upto)[:, None]
    return jnp.where(mask, cols, 0.0).T


def mass_matrix(model: RigidModel, q):
    """The (6, 6) joint-space mass matrix at ``q``, armature included."""
    rots, origins = frames(model, q)
    axes = rots[:, :, 2]
    m = jnp.diag(model.armature)
    for k in range(6):
        com = origins[k] + rots[k] @ model.com[k]
        jp = _point_jacobian(axes, origins, com, k)
        jr = jnp.where((jnp.arange(6) <= k)[None, :], axes.T, 0.0)
        inertia = rots[k] @ model.inertia[k] @ rots[k].T
        m = m + model.mass[k] * jp.T @ jp + jr.T @ inertia @ jr
    return m


def bias_forces_lagrange(model: RigidModel, q, qdot):
    """Coriolis and centrifugal forces (6,) by Lagrange's equations, dM/dt qdot - 1/2 d(qdot^T M qdot)/dq
    (the reference :func:`bias_forces` is checked against)."""
    m_dot = jax.jvp(lambda x: mass_matrix(model, x), (q,), (qdot,))[1]
    energy_grad = jax.grad(lambda x: qdot @ mass_matrix(model, x) @ qdot)(q)
    return m_dot @ qdot - 0.5 * energy_grad


def bias_forces(model: RigidModel, q, qdot):
    """Coriolis and centrifugal forces (6,) by recursive Newton-Euler at zero joint acceleration and
    no gravity (world frame: angular velocity and acceleration outwards, forces and moments inwards)."""
    rots, origins = frames(model, q)
    axes = rots[:, :, 2]
    omega, alpha, acc = jnp.zeros(3, q.dtype), jnp.zeros(3, q.dtype), jnp.zeros(3, q.dtype)
    prev = jnp.zeros(3, q.dtype)
    forces, moments, arms = [], [], []
    for i in range(6):
        step = origins[i] - prev
        acc = acc + jnp.cross(alpha, step) + jnp.cross(omega, jnp.cross(omega, step))  # of the joint origin
        spin = axes[i] * qdot[i]
        alpha = alpha + jnp.cross(omega, spin)
        omega = omega + spin
        arm = rots[i] @ model.com[i]
        acc_com = acc + jnp.cross(alpha, arm) + jnp.cross(omega, jnp.cross(omega, arm))
        inertia = rots[i] @ model.inertia[i] @ rots[i].T
        forces.append(model.mass[i] * acc_com)
        moments.append(inertia @ alpha + jnp.cross(omega, inertia @ omega))
        arms.append(arm)
        prev = origins[i]
    tau = []
    f_out, n_out = jnp.zeros(3, q.dtype), jnp.zeros(3, q.dtype)
    for i in reversed(range(6)):
        reach = origins[i + 1] - origins[i] if i < 5 else jnp.zeros(3, q.dtype)
        n_out = moments[i] + n_out + jnp.cross(arms[i], forces[i]) + jnp.cross(reach, f_out)
        f_out = forces[i] + f_out
        tau.append(axes[i] @ n_out)
    return jnp.stack(tau[::-1])


def flange_jacobian(model: RigidModel, q):
    """(3, 6) linear Jacobian of the flange (the TCP site)."""
    rots, origins = frames(model, q)
    point = origins[5] + rots[5] @ model.flange
    return _point_jacobian(rots[:, :, 2], origins, point, 5)


@struct.dataclass
class RigidPhysicsState:
    q: jax.Array  # (6,) joint angles [rad]
    qdot: jax.Array  # (6,) joint velocities [rad/s]


class RigidPhysics:
    """The rigid-body twin as a backend of :class:`~ddpg_jax.envs.reach.ReachEnv`: position servos
    (the generated model's gains) through ``decimation`` implicit physics steps per control step."""

    name = "rigid"

    def __init__(self, robot: Robot, config: ReachConfig):
        if config.action_mode != "position":
            raise ValueError(
                f"the rigid backend supports action_mode='position' only, got {config.action_mode!r}; "
                "use backend='mjx' or 'cpu' for torque control"
            )
        mj_model = mjcf.load_model(robot, timestep=config.physics_dt, actuator="position")
        self.model = rigid_model(mj_model, mj_model.site(mjcf.TCP_SITE).id)
        self.dt = float(config.physics_dt)
        self.q_min = jnp.asarray(robot.q_min, jnp.float32)
        self.q_max = jnp.asarray(robot.q_max, jnp.float32)
        self.decimation = config.decimation

    def init(self, q0):
        return RigidPhysicsState(q=q0, qdot=jnp.zeros_like(q0))

    def substep(self, phys: RigidPhysicsState, ctrl, payload_mass):
        """One physics step of the servo-driven chain."""
        model, h = self.model, self.dt
        q, qdot = phys.q, phys.qdot
        raw = model.kp * (ctrl - q) - model.kv * qdot
        force = jnp.clip(raw, model.force_min, model.force_max)
        # MuJoCo's implicit damping: the servo's d(force)/d(qdot) = -kv, zero where the force is clamped
        damping = jnp.where((raw > model.force_min) & (raw < model.force_max), model.kv, 0.0)
        weight = jnp.stack([jnp.zeros_like(payload_mass), jnp.zeros_like(payload_mass), -GRAVITY * payload_mass])
        force = force - bias_forces(model, q, qdot) + flange_jacobian(model, q).T @ weight
        qacc = jnp.linalg.solve(mass_matrix(model, q) + h * jnp.diag(damping), force)
        qdot = qdot + h * qacc
        q = q + h * qdot
        # a joint that passes its limit stops there (MuJoCo's soft limit constraint, simplified)
        out = (q < self.q_min) | (q > self.q_max)
        return RigidPhysicsState(q=jnp.clip(q, self.q_min, self.q_max), qdot=jnp.where(out, 0.0, qdot))

    def step(self, phys, ctrl, payload_mass):
        def body(p, _):
            return self.substep(p, ctrl, payload_mass), None

        phys, _ = jax.lax.scan(body, phys, None, length=self.decimation)
        return phys

    def joints(self, phys):
        return phys.q, phys.qdot
