"""jnp kinematics against C MuJoCo, finite differences, and the IK solver's honesty."""

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ddpg_jax.model import kinematics
from ddpg_jax.model.mjcf import load_model


def _mujoco_site_poses(robot, qs):
    model = load_model(robot)
    data = mujoco.MjData(model)
    site = model.site("tcp").id
    pos, rot = [], []
    for q in qs:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pos.append(data.site_xpos[site].copy())
        rot.append(data.site_xmat[site].reshape(3, 3).copy())
    return np.array(pos), np.array(rot)


def _random_q(robot, n, seed):
    return np.random.default_rng(seed).uniform(robot.q_min, robot.q_max, size=(n, 6))


def test_fk_matches_mujoco_float64(shipped_robot):
    qs = _random_q(shipped_robot, 200, 0)
    ref_pos, ref_rot = _mujoco_site_poses(shipped_robot, qs)
    with jax.enable_x64(True):
        pos, rot = kinematics.tcp_pose(shipped_robot.dh, jnp.asarray(qs, jnp.float64))
        assert pos.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(pos), ref_pos, atol=1e-9)
        np.testing.assert_allclose(np.asarray(rot), ref_rot, atol=1e-9)


def test_fk_matches_mujoco_float32_and_batches(shipped_robot):
    qs = _random_q(shipped_robot, 200, 1)
    ref_pos, ref_rot = _mujoco_site_poses(shipped_robot, qs)
    q32 = jnp.asarray(qs, jnp.float32).reshape(10, 20, 6)
    pos, rot = kinematics.tcp_pose(shipped_robot.dh, q32)
    chex.assert_shape(pos, (10, 20, 3))
    chex.assert_shape(rot, (10, 20, 3, 3))
    chex.assert_type([pos, rot], jnp.float32)
    np.testing.assert_allclose(np.asarray(pos).reshape(-1, 3), ref_pos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot).reshape(-1, 3, 3), ref_rot, atol=1e-5)


def test_mjcf_qpos_is_dh_angle_minus_offset(aubo_i5):
    """The sign convention, once: MuJoCo qpos = theta - theta_offset (AUBO has non-zero offsets)."""
    theta = np.radians([10.0, 100.0, -30.0, -60.0, 20.0, 5.0])
    qpos = theta - aubo_i5.dh.theta_offset
    ref_pos, _ = _mujoco_site_poses(aubo_i5, [qpos])
    with jax.enable_x64(True):
        pose = np.eye(4)
        for i in range(6):
            pose = pose @ np.asarray(kinematics.dh_transform(theta[i], aubo_i5.dh.d[i], aubo_i5.dh.a[i], aubo_i5.dh.alpha[i]))
    np.testing.assert_allclose(pose[:3, 3], ref_pos[0], atol=1e-12)


def test_fk_compiles_once_under_jit(ur5e):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def fk(q):
        return kinematics.forward_kinematics(ur5e.dh, q)

    for seed in range(3):
        fk(jnp.asarray(_random_q(ur5e, 8, seed), jnp.float32))


def test_jacobian_matches_central_differences(shipped_robot):
    with jax.enable_x64(True):
        qs = _random_q(shipped_robot, 10, 2)
        h = 1e-6
        for q in qs:
            jac = np.asarray(kinematics.geometric_jacobian(shipped_robot.dh, q))
            num = np.zeros((6, 6))
            for i in range(6):
                dq = np.zeros(6)
                dq[i] = h
                p1, r1 = kinematics.tcp_pose(shipped_robot.dh, q + dq)
                p0, r0 = kinematics.tcp_pose(shipped_robot.dh, q - dq)
                num[:3, i] = (np.asarray(p1) - np.asarray(p0)) / (2 * h)
                num[3:, i] = np.asarray(kinematics.rotvec_from_matrix(r1 @ r0.T)) / (2 * h)
            np.testing.assert_allclose(jac, num, atol=1e-7)


def test_jacobian_matches_mujoco(ur5e):
    model = load_model(ur5e)
    data = mujoco.MjData(model)
    q = _random_q(ur5e, 1, 3)[0]
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    jacp, jacr = np.zeros((3, 6)), np.zeros((3, 6))
    mujoco.mj_jacSite(model, data, jacp, jacr, model.site("tcp").id)
    with jax.enable_x64(True):
        jac = np.asarray(kinematics.geometric_jacobian(ur5e.dh, q))
    np.testing.assert_allclose(jac, np.vstack([jacp, jacr]), atol=1e-10)


def test_autodiff_through_fk_matches_closed_form_jacobian(ur5e):
    with jax.enable_x64(True):
        q = jnp.asarray(_random_q(ur5e, 1, 4)[0])
        auto = jax.jacfwd(lambda x: kinematics.tcp_pose(ur5e.dh, x)[0])(q)
        np.testing.assert_allclose(auto, kinematics.geometric_jacobian(ur5e.dh, q)[:3], atol=1e-12)


def test_manipulability_and_condition_number(ur5e):
    with jax.enable_x64(True):
        regular = jnp.array([0.3, -1.2, 1.5, -0.8, 1.1, 0.2])
        wrist_singular = regular.at[4].set(0.0)  # UR wrist singularity: q5 = 0 aligns axes 4 and 6
        j_reg = kinematics.geometric_jacobian(ur5e.dh, regular)
        j_sing = kinematics.geometric_jacobian(ur5e.dh, wrist_singular)
        m_reg = kinematics.manipulability(j_reg)
        np.testing.assert_allclose(m_reg, np.sqrt(np.linalg.det(np.asarray(j_reg @ j_reg.T))), rtol=1e-9)
        assert m_reg > 1e-3
        assert kinematics.manipulability(j_sing) < 1e-9
        assert kinematics.condition_number(j_sing) > 1e6
        assert kinematics.condition_number(j_reg) < 1e3


def test_rotvec_and_orientation_error():
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        for angle in [0.0, 1e-9, 0.5, 2.0, np.pi - 1e-6, np.pi]:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            rot = np.zeros((3, 3))
            mujoco.mju_axisAngle2Quat(quat := np.zeros(4), axis, angle)
            mujoco.mju_quat2Mat(rot.reshape(9), quat)
            rv = np.asarray(kinematics.rotvec_from_matrix(jnp.asarray(rot)))
            np.testing.assert_allclose(np.linalg.norm(rv), angle, atol=1e-7)
            if 1e-6 < angle < np.pi - 1e-3:
                np.testing.assert_allclose(rv / angle, axis, atol=1e-7)
        err = kinematics.orientation_error(jnp.asarray(rot), jnp.eye(3))
        np.testing.assert_allclose(np.linalg.norm(err), np.pi, atol=1e-6)


@pytest.fixture(scope="module")
def ik_problem(ur5e):
    rng = np.random.default_rng(6)
    q_goal = _random_q(ur5e, 64, 7)
    q_start = rng.uniform(ur5e.q_min, ur5e.q_max, size=(64, 6))
    pos, rot = kinematics.tcp_pose(ur5e.dh, jnp.asarray(q_goal, jnp.float32))
    return q_start, pos, rot


def test_ik_reaches_reachable_poses_and_is_honest(ur5e, ik_problem):
    q_start, pos, rot = ik_problem
    solve = jax.jit(lambda p, r, q0: kinematics.solve_ik(ur5e.dh, ur5e.q_min, ur5e.q_max, p, r, q0))
    res = solve(pos, rot, jnp.asarray(q_start, jnp.float32))
    chex.assert_shape(res.q, (64, 6))
    check_pos, check_rot = kinematics.tcp_pose(ur5e.dh, res.q)
    real_pos_err = np.linalg.norm(np.asarray(check_pos - pos), axis=-1)
    real_rot_err = np.linalg.norm(np.asarray(kinematics.orientation_error(rot, check_rot)), axis=-1)
    converged = np.asarray(res.converged)
    # One random start over the full joint range: DLS falls into local minima for ~40% of poses.
    assert converged.mean() >= 0.5, f"only {converged.mean():.0%} of reachable poses solved"
    assert np.all(real_pos_err[converged] < 1e-4 + 1e-6)
    assert np.all(real_rot_err[converged] < 1e-3 + 1e-5)
    # Honest reports: the claimed errors are the real ones, and failures say so.
    np.testing.assert_allclose(np.asarray(res.pos_err), real_pos_err, atol=1e-6)
    assert np.all((real_pos_err[~converged] >= 1e-4) | (real_rot_err[~converged] >= 1e-3))
    assert np.all((np.asarray(res.q) >= ur5e.q_min - 1e-6) & (np.asarray(res.q) <= ur5e.q_max + 1e-6))


def test_ik_restarts_solve_nearly_all(ur5e, ik_problem):
    _, pos, rot = ik_problem
    res = jax.jit(lambda k, p, r: kinematics.solve_ik_restarts(k, ur5e.dh, ur5e.q_min, ur5e.q_max, p, r, num_restarts=8))(
        jax.random.key(0), pos, rot
    )
    assert np.asarray(res.converged).mean() >= 0.95


def test_ik_reports_unreachable_target(ur5e):
    far = jnp.array([[2.0, 0.0, 0.5], [0.0, 0.0, 3.0]], jnp.float32)
    res = kinematics.solve_ik(ur5e.dh, ur5e.q_min, ur5e.q_max, far)
    assert not np.any(np.asarray(res.converged))
    assert np.all(np.asarray(res.pos_err) > 0.5)
