"""Differentiable kinematics of D-H chains in ``jax.numpy``.

Every function takes joint coordinates ``q`` of shape ``(..., n)`` (any batch shape; the D-H
angle is ``q + theta_offset``, see :mod:`ddpg_jax.model.robot`) and is safe under ``jit``, ``vmap``
and ``grad``. Frames are 4x4 homogeneous matrices; positions in metres.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ddpg_jax.model import rotations
from ddpg_jax.model.robot import DHParams


def dh_transform(theta, d, a, alpha):
    """Standard D-H link transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``; broadcasts to (..., 4, 4)."""
    theta, d, a, alpha = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (theta, d, a, alpha)))
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(theta), jnp.ones_like(theta)
    rows = [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [zero, sa, ca, d], [zero, zero, zero, one]]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def link_frames(dh: DHParams, q):
    """Frames 0..n of the chain in the base frame, shape (..., n + 1, 4, 4); frame n is the flange."""
    q = jnp.asarray(q)
    dtype = q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32
    n = q.shape[-1]
    frame = jnp.broadcast_to(jnp.eye(4, dtype=dtype), q.shape[:-1] + (4, 4))
    frames = [frame]
    for i in range(n):
        step = dh_transform(
            q[..., i] + jnp.asarray(dh.theta_offset[i], dtype),
            jnp.asarray(dh.d[i], dtype),
            jnp.asarray(dh.a[i], dtype),
            jnp.asarray(dh.alpha[i], dtype),
        )
        frame = frame @ step
        frames.append(frame)
    return jnp.stack(frames, axis=-3)


def forward_kinematics(dh: DHParams, q):
    """Flange pose in the base frame, shape (..., 4, 4)."""
    return link_frames(dh, q)[..., -1, :, :]


def tcp_pose(dh: DHParams, q):
    """Flange position (..., 3) and rotation matrix (..., 3, 3)."""
    pose = forward_kinematics(dh, q)
    return pose[..., :3, 3], pose[..., :3, :3]


def tcp_pose_fused(dh: DHParams, q):
    """:func:`tcp_pose` as elementwise arithmetic over the batch: the same flange position (..., 3) and
    rotation (..., 3, 3) to float rounding, built from per-entry products instead of stacked 4x4 matrix
    products, so XLA fuses the chain and its gradient into a few loops (the learner's minibatches)."""
    q = jnp.asarray(q)
    dtype = q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32
    zero = jnp.zeros(q.shape[:-1], dtype)
    one = zero + 1.0
    rot = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]
    pos = [zero, zero, zero]
    for i in range(q.shape[-1]):
        theta = q[..., i] + jnp.asarray(dh.theta_offset[i], dtype)
        ct, st = jnp.cos(theta), jnp.sin(theta)
        ca, sa = jnp.cos(jnp.asarray(dh.alpha[i], dtype)), jnp.sin(jnp.asarray(dh.alpha[i], dtype))
        a, d = jnp.asarray(dh.a[i], dtype), jnp.asarray(dh.d[i], dtype)
        # The link's Rz(theta) Tz(d) Tx(a) Rx(alpha): rotation rows and translation.
        link = [[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [zero, zero + sa, zero + ca]]
        step = [a * ct, a * st, zero + d]
        pos = [pos[r] + rot[r][0] * step[0] + rot[r][1] * step[1] + rot[r][2] * step[2] for r in range(3)]
        rot = [[rot[r][0] * link[0][c] + rot[r][1] * link[1][c] + rot[r][2] * link[2][c] for c in range(3)] for r in range(3)]
    return jnp.stack(pos, axis=-1), jnp.stack([jnp.stack(row, axis=-1) for row in rot], axis=-2)


def geometric_jacobian(dh: DHParams, q):
    """Geometric Jacobian of the flange, shape (..., 6, n): rows 0-2 linear, 3-5 angular velocity.

    Closed form for revolute joints: column i is ``[z_{i-1} x (p_n - p_{i-1}); z_{i-1}]`` with
    ``z_{i-1}``, ``p_{i-1}`` the axis and origin of frame i-1 (the joint i axis).
    """
    frames = link_frames(dh, q)
    z = frames[..., :-1, :3, 2]  # (..., n, 3)
    p = frames[..., :-1, :3, 3]
    p_end = frames[..., -1:, :3, 3]
    linear = jnp.cross(z, p_end - p)
    return jnp.concatenate([jnp.swapaxes(linear, -1, -2), jnp.swapaxes(z, -1, -2)], axis=-2)


def manipulability(jacobian):
    """Yoshikawa's manipulability ``sqrt(det(J J^T))`` of (..., 6, n) Jacobians; 0 at singularities."""
    s = jnp.linalg.svd(jacobian, compute_uv=False)
    return jnp.prod(s, axis=-1)


def condition_number(jacobian):
    """Ratio of largest to smallest singular value of (..., 6, n) Jacobians (inf when singular)."""
    s = jnp.linalg.svd(jacobian, compute_uv=False)
    return s[..., 0] / s[..., -1]


def quaternion_from_matrix(rot):
    """Unit quaternion (w, x, y, z) with w >= 0 of rotation matrices (..., 3, 3)."""
    return rotations.quaternion_from_matrix(jnp.asarray(rot), jnp)


def rotvec_from_matrix(rot):
    """Rotation vector (axis times angle in [0, pi]) of rotation matrices (..., 3, 3)."""
    return rotations.rotvec_from_matrix(jnp.asarray(rot), jnp)


def orientation_error(rot_goal, rot):
    """Orientation error as the rotation vector of ``R_goal R^T`` (base frame), shape (..., 3).

    Its norm is the angle between the two orientations; rotating ``rot`` about it by that angle
    gives ``rot_goal``.
    """
    return rotations.orientation_error(jnp.asarray(rot_goal), jnp.asarray(rot), jnp)


class IKResult(NamedTuple):
    """Result of :func:`solve_ik`; leading dimensions are the targets' batch shape."""

    q: jax.Array
    """Joint coordinates of the best iterate, (..., n), within the joint limits."""
    pos_err: jax.Array
    """Flange position error at ``q`` [m], (...)."""
    rot_err: jax.Array
    """Flange orientation error at ``q`` [rad], (...); 0 for position-only targets."""
    converged: jax.Array
    """True where both errors are under their tolerances, (...)."""
    iterations: jax.Array
    """Iterations spent, (...)."""


def solve_ik(
    dh: DHParams,
    q_min,
    q_max,
    target_pos,
    target_rot=None,
    q0=None,
    *,
    max_iters: int = 300,
    damping: float = 0.05,
    max_step: float = 0.6,
    pos_tol: float = 1e-4,
    rot_tol: float = 1e-3,
    rot_weight: float = 0.5,
):
    """Damped-least-squares inverse kinematics, batched over the leading dimensions of the target.

    Iterates ``dq = J^T (J J^T + lambda^2 I)^-1 e`` (step norm capped at ``max_step`` rad) from
    ``q0`` (default: mid-range), clipping to ``[q_min, q_max]``; ``lambda`` starts at ``damping``
    and adapts Levenberg-Marquardt style (halved after a step that lowers the error, tripled and
    the step rejected otherwise). It stops when the errors fall under
    ``pos_tol`` [m] / ``rot_tol`` [rad] or ``max_iters``. With ``target_rot=None`` only the
    position is solved. ``converged`` is reported honestly: a target out of reach or a start that
    stalls in a local minimum comes back with ``converged=False`` and its best iterate.
    """
    target_pos = jnp.asarray(target_pos)
    batch = target_pos.shape[:-1]
    dtype = target_pos.dtype if jnp.issubdtype(target_pos.dtype, jnp.floating) else jnp.float32
    q_min = jnp.asarray(q_min, dtype)
    q_max = jnp.asarray(q_max, dtype)
    if q0 is None:
        q0 = 0.5 * (q_min + q_max)
    q0 = jnp.broadcast_to(jnp.asarray(q0, dtype), batch + q_min.shape)
    with_rot = target_rot is not None
    if with_rot:
        target_rot = jnp.broadcast_to(jnp.asarray(target_rot, dtype), batch + (3, 3))
    else:
        target_rot = jnp.broadcast_to(jnp.eye(3, dtype=dtype), batch + (3, 3))

    def solve_one(tp, tr, q_start):
        def errors(q):
            pos, rot = tcp_pose(dh, q)
            e_pos = tp - pos
            e_rot = orientation_error(tr, rot) if with_rot else jnp.zeros(3, dtype)
            return e_pos, e_rot

        def residual(q):
            e_pos, e_rot = errors(q)
            return jnp.concatenate([e_pos, rot_weight * e_rot]) if with_rot else e_pos

        def done(pos_e, rot_e):
            return (pos_e < pos_tol) & (rot_e < rot_tol)

        def body(carry):
            q, e, lam, it, _ = carry
            jac = geometric_jacobian(dh, q)
            jac = jnp.concatenate([jac[:3], rot_weight * jac[3:]]) if with_rot else jac[:3]
            jjt = jac @ jac.T + lam**2 * jnp.eye(jac.shape[0], dtype=dtype)
            dq = jac.T @ jnp.linalg.solve(jjt, e)
            norm = jnp.linalg.norm(dq)
            dq = dq * jnp.minimum(1.0, max_step / jnp.maximum(norm, 1e-12))
            q_new = jnp.clip(q + dq, q_min, q_max)
            e_new = residual(q_new)
            # Levenberg-Marquardt: accept improving steps and trust the model more, else back off.
            better = jnp.sum(e_new**2) < jnp.sum(e**2)
            q = jnp.where(better, q_new, q)
            e = jnp.where(better, e_new, e)
            lam = jnp.clip(jnp.where(better, lam * 0.5, lam * 3.0), 1e-4, 10.0)
            pe = jnp.linalg.norm(e[:3])
            re = jnp.linalg.norm(e[3:]) / rot_weight if with_rot else jnp.zeros((), dtype)
            return q, e, lam, it + 1, done(pe, re)

        def cond(carry):
            return (carry[3] < max_iters) & ~carry[4]

        e0 = residual(q_start)
        init = (q_start, e0, jnp.asarray(damping, dtype), jnp.int32(0), jnp.zeros((), bool))
        q, _, _, iters, _ = jax.lax.while_loop(cond, body, init)
        e_pos, e_rot = errors(q)
        pe, re = jnp.linalg.norm(e_pos), jnp.linalg.norm(e_rot)
        return IKResult(q, pe, re, done(pe, re), iters)

    flat = math.prod(batch)
    out = jax.vmap(solve_one)(target_pos.reshape(flat, 3), target_rot.reshape(flat, 3, 3), q0.reshape(flat, -1))
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), out)


def solve_ik_restarts(key, dh: DHParams, q_min, q_max, target_pos, target_rot=None, q0=None, *, num_restarts: int = 8, **kwargs):
    """:func:`solve_ik` from ``q0`` and ``num_restarts - 1`` uniform random starts; keeps the best.

    Targets are (..., 3); returns an :class:`IKResult` with the targets' batch shape.
    """
    target_pos = jnp.asarray(target_pos)
    batch = target_pos.shape[:-1]
    q_min = jnp.asarray(q_min, target_pos.dtype)
    q_max = jnp.asarray(q_max, target_pos.dtype)
    starts = jax.random.uniform(key, (num_restarts,) + batch + q_min.shape, target_pos.dtype, q_min, q_max)
    if q0 is not None:
        starts = starts.at[0].set(jnp.broadcast_to(q0, batch + q_min.shape))
    results = jax.vmap(lambda s: solve_ik(dh, q_min, q_max, target_pos, target_rot, s, **kwargs))(starts)
    cost = results.pos_err + results.rot_err * kwargs.get("rot_weight", 0.5)
    best = jnp.argmin(cost, axis=0)
    return jax.tree.map(
        lambda x: jnp.take_along_axis(x, best.reshape((1,) + best.shape + (1,) * (x.ndim - 1 - best.ndim)), axis=0)[0], results
    )
