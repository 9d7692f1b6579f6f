"""The rigid-body twin (ddpg_jax/envs/rigid.py) against C MuJoCo on the same generated model: the
mass matrix, the Coriolis forces (recursive Newton-Euler and Lagrange's equations), and whole
episodes of the reach env driven by the same actions, with and without a payload, for both arms."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ddpg_jax.envs import make_config, make_env, rigid
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import load_robot

ARMS = ("ur5e", "aubo_i5")


def _mujoco_mass_matrix(m, d) -> np.ndarray:
    full = np.zeros((m.nv, m.nv))
    for j in range(m.nv):
        e, out = np.zeros(m.nv), np.zeros(m.nv)
        e[j] = 1.0
        mujoco.mj_mulM(m, d, out, e)
        full[:, j] = out
    return full


@pytest.mark.parametrize("arm", ARMS)
def test_mass_matrix_and_bias_forces_are_mujocos(arm):
    robot = load_robot(arm)
    m = mjcf.load_model(robot, timestep=1 / 240, actuator="position")
    d = mujoco.MjData(m)
    model = rigid.rigid_model(m, m.site(mjcf.TCP_SITE).id)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, v = rng.uniform(-3, 3, 6), rng.uniform(-3, 3, 6)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        qj, vj = jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)
        full = _mujoco_mass_matrix(m, d)
        np.testing.assert_allclose(np.asarray(rigid.mass_matrix(model, qj)), full, atol=1e-5 * np.abs(full).max())
        bias = d.qfrc_bias - d.qfrc_gravcomp  # gravity is compensated on every body
        scale = max(np.abs(bias).max(), 1.0)
        np.testing.assert_allclose(np.asarray(rigid.bias_forces(model, qj, vj)), bias, atol=1e-5 * scale)
        np.testing.assert_allclose(np.asarray(rigid.bias_forces_lagrange(model, qj, vj)), bias, atol=1e-5 * scale)
        jac = np.zeros((3, 6))
        mujoco.mj_jacSite(m, d, jac, None, m.site(mjcf.TCP_SITE).id)
        np.testing.assert_allclose(np.asarray(rigid.flange_jacobian(model, qj)), jac, atol=1e-5)


def _episode(arm, actions, payload):
    """The same actions through the rigid reach env and CpuReachEnv: their joint angles (T, 6) each."""
    cfg = dataclasses.replace(make_config("reach", horizon=len(actions)), terminate_on_success=False, payload_mass_max=2.0)
    env = make_env(f"{arm}-reach", backend="rigid", config=cfg, autoreset=False)
    cpu = CpuReachEnv(env.robot, cfg, seed=0)
    rng = np.random.default_rng(3)
    q0, goal = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)
    state = env.reset_to(jax.random.PRNGKey(0), q0, goal)
    state = state.replace(task=state.task.replace(payload_mass=jnp.float32(payload)))
    cpu.reset_to(q0, goal, payload_mass=payload)
    step = jax.jit(env.step)
    ours, theirs = [], []
    for a in actions:
        state = step(state, jnp.asarray(a, jnp.float32))
        cpu.step(a)
        ours.append(np.asarray(state.physics.q))
        theirs.append(cpu.q.copy())
    return np.asarray(ours), np.asarray(theirs)


@pytest.mark.parametrize("arm", ARMS)
def test_episodes_follow_c_mujoco(arm):
    """150 control steps of smooth actions, then of random ones (servos saturating): the joints stay
    within 1e-5 rad of C MuJoCo's. With 1.5 kg at the flange within 2e-3 rad: C MuJoCo (as MJX)
    takes the weight's lever arm from the kinematics of the substep before, the twin from the
    current pose."""
    rng = np.random.default_rng(1)
    t = np.arange(150)[:, None]
    smooth = 0.6 * np.sin(0.05 * t + np.arange(6))
    rough = rng.uniform(-1, 1, (150, 6))
    for actions, payload, tol in ((smooth, 0.0, 1e-5), (rough, 0.0, 1e-5), (smooth, 1.5, 2e-3)):
        ours, theirs = _episode(arm, actions, payload)
        assert np.abs(theirs - theirs[0]).max() > 0.3  # the arm moved
        np.testing.assert_allclose(ours, theirs, atol=tol)
