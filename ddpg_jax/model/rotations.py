"""Rotation helpers written once over an array namespace (``numpy`` or ``jax.numpy``).

The environment backends on the device (jnp) and on the CPU (numpy, C MuJoCo) build
observations with these same functions.
"""

from __future__ import annotations


def quaternion_from_matrix(rot, xp):
    """Unit quaternion (w, x, y, z) with w >= 0 of rotation matrices (..., 3, 3) (Shepperd's method)."""
    m = rot
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = xp.stack(
        [
            xp.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            xp.stack(
                [m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1
            ),
            xp.stack(
                [m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1
            ),
            xp.stack(
                [m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1
            ),
        ],
        axis=-2,
    )
    pivots = xp.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = xp.argmax(pivots, axis=-1)
    quat = xp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    quat = quat / xp.linalg.norm(quat, axis=-1, keepdims=True)
    return quat * xp.where(quat[..., :1] < 0, -1.0, 1.0)


def rotvec_from_matrix(rot, xp):
    """Rotation vector (unit axis times angle in [0, pi]) of rotation matrices (..., 3, 3)."""
    quat = quaternion_from_matrix(rot, xp)
    w, v = quat[..., 0], quat[..., 1:]
    sin_half = xp.linalg.norm(v, axis=-1)
    angle = 2.0 * xp.arctan2(sin_half, w)
    small = sin_half <= 1e-7
    safe = xp.where(small, 1.0, sin_half)
    # angle / sin(angle / 2), whose limit at angle -> 0 is 2 / w.
    scale = xp.where(small, 2.0 / xp.maximum(w, 1e-12), angle / safe)
    return v * scale[..., None]


def orientation_error(rot_goal, rot, xp):
    """Rotation vector of ``R_goal R^T`` (base frame), (..., 3); its norm is the angle between them."""
    return rotvec_from_matrix(rot_goal @ xp.swapaxes(rot, -1, -2), xp)


def rotvec_from_matrix_smooth(rot, xp):
    """:func:`rotvec_from_matrix` with a finite gradient everywhere, the identity included (the norm of the
    quaternion's vector part is taken with a 1e-30 floor under the square root): for losses through a rotation."""
    quat = quaternion_from_matrix(rot, xp)
    w, v = quat[..., 0], quat[..., 1:]
    sin_half = xp.sqrt(xp.sum(v * v, axis=-1) + 1e-30)
    return v * (2.0 * xp.arctan2(sin_half, w) / sin_half)[..., None]


def matrix_from_rotvec(rotvec, xp):
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), by Rodrigues' formula (the inverse of
    :func:`rotvec_from_matrix`)."""
    angle = xp.sqrt(xp.sum(rotvec * rotvec, axis=-1))
    small = angle < 1e-12
    axis = rotvec / xp.where(small, 1.0, angle)[..., None]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = xp.zeros_like(x)
    skew = xp.stack([xp.stack([zero, -z, y], -1), xp.stack([z, zero, -x], -1), xp.stack([-y, x, zero], -1)], -2)
    s, c = xp.sin(angle)[..., None, None], (1.0 - xp.cos(angle))[..., None, None]
    return xp.eye(3, dtype=rotvec.dtype) + s * skew + c * (skew @ skew)
