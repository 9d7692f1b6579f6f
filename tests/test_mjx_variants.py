"""The MJX backend's physics options (``ReachConfig.mjx_physics``: a model variant, on MJX's JAX or Warp implementation)
against the full model and C MuJoCo.

One program per variant (8 vmapped UR5e arms, 100 control steps of the env's action rule through
``MJXPhysics.step``), shared by the module. The lanes: 3 of smooth actions and 3 of random (saturating) ones
from the central half of each joint's range, where C MuJoCo never makes a constraint row; 2 with joint 1 next
to its upper limit and pushed up, so that the underdamped servo carries it past the limit.

Found (the 2-core CPU, float32 MJX against float64 C MuJoCo):

* within the range ``no_limits`` is ``full`` to the bit (no limit row is active, so the solver adds nothing),
  and ``lean`` within 5e-6 rad of it (gravity and its compensation no longer cancel in float32 rounding);
  all three follow C MuJoCo to 1e-5 rad on the smooth lanes (measured 5e-6), and part from it alike where
  the servos saturate (MJX keeps a clamped servo's damping implicit, docs/task.md);
* past a limit ``full`` follows C MuJoCo's soft limit and ``no_limits`` does not: the joint overshoots further
  (3.4 mrad past it against C MuJoCo's 2.2) before the servo, whose target stays clipped to the range, brings
  it back.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ddpg_jax.envs import reach, task
from ddpg_jax.envs.reach import ReachEnv
from ddpg_jax.envs.task import ReachConfig
from ddpg_jax.model import mjcf

T = 100
SMOOTH, RANDOM, LIMIT = slice(0, 3), slice(3, 6), slice(6, 8)
CONFIG = ReachConfig()


def _lanes(robot):
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(robot.q_min), np.asarray(robot.q_max)
    mid, quarter = (lo + hi) / 2, (hi - lo) / 4
    q0 = rng.uniform(mid - quarter, mid + quarter, (8, 6))
    actions = np.zeros((8, T, 6))
    actions[SMOOTH] = 0.6 * np.sin(0.05 * np.arange(T)[None, :, None] + rng.uniform(0, 2 * np.pi, (3, 1, 6)))
    actions[RANDOM] = rng.uniform(-1, 1, (3, T, 6))
    q0[LIMIT, 0] = hi[0] - 0.01
    actions[LIMIT] = 0.3 * np.sin(0.05 * np.arange(T)[None, :, None] + rng.uniform(0, 2 * np.pi, (2, 1, 6)))
    actions[LIMIT, :, 0] = 1.0
    return q0.astype(np.float32), actions.astype(np.float32)


def _c_mujoco(robot, q0, actions):
    m = mjcf.load_model(robot, timestep=CONFIG.physics_dt, actuator="position")
    d = mujoco.MjData(m)
    lo, hi, vel = (np.asarray(x, np.float64) for x in (robot.q_min, robot.q_max, robot.vel_max))
    out, rows = np.zeros(actions.shape), np.zeros(len(q0), int)
    for i in range(len(q0)):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = d.ctrl[:] = q0[i]
        for k in range(T):
            d.ctrl[:] = task.servo_target(d.qpos, actions[i, k], lo, hi, vel, CONFIG, np)
            for _ in range(CONFIG.decimation):
                mujoco.mj_step(m, d)
                rows[i] += d.nefc
            out[i, k] = d.qpos
    return out, rows


def _mjx(robot, variant, q0, actions):
    env = ReachEnv(robot, dataclasses.replace(CONFIG, mjx_physics=variant), backend="mjx", autoreset=False)
    physics = env.physics

    def run(q, acts):
        def body(s, a):
            q_now, _ = physics.joints(s)
            ctrl = task.control(q_now, a, env.q_min, env.q_max, env.vel_max, env.effort_max, CONFIG, jnp)
            s = physics.step(s, ctrl, jnp.zeros((), jnp.float32))
            return s, physics.joints(s)[0]

        return jax.lax.scan(body, physics.init(q), acts)[1]

    return np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(q0), jnp.asarray(actions)))


@pytest.fixture(scope="module")
def runs(ur5e):
    q0, actions = _lanes(ur5e)
    ref, rows = _c_mujoco(ur5e, q0, actions)
    return {"c": ref, "rows": rows, "q_max": float(ur5e.q_max[0]), **{v: _mjx(ur5e, v, q0, actions) for v in task.MJX_VARIANTS}}


def test_variant_flags_and_validation(ur5e):
    """Each variant's MJX model carries exactly its disable flags; full is the generated model; bad names are refused."""
    bit = lambda name: int(getattr(mujoco.mjtDisableBit, f"mjDSBL_{name}"))  # noqa: E731
    base = mjcf.load_model(ur5e, timestep=CONFIG.physics_dt, actuator="position").opt.disableflags
    for variant in task.MJX_VARIANTS:
        m = reach.mjx_model(ur5e, dataclasses.replace(CONFIG, mjx_physics=variant))
        assert m.opt.disableflags == base | sum(bit(n) for n in reach.MJX_DISABLED[variant])
        assert reach.mjx_model(ur5e, dataclasses.replace(CONFIG, mjx_physics=f"warp:{variant}")).opt.disableflags == m.opt.disableflags
        assert task.mjx_parts(variant) == ("jax", variant) and task.mjx_parts(f"warp:{variant}") == ("warp", variant)
    assert ReachConfig().mjx_physics == "full"
    for bad in ("fast", "jax:full", "warp:"):
        with pytest.raises(ValueError, match="--mjx-physics="):
            ReachConfig(mjx_physics=bad).validate()


def test_variants_equal_full_within_the_range(runs):
    """While no joint reaches a limit (C MuJoCo made no constraint row): no_limits is full to the bit, lean within
    rounding, and all follow C MuJoCo as the full model does."""
    within = slice(0, 6)
    assert (runs["rows"][within] == 0).all()
    assert np.abs(runs["c"][RANDOM] - runs["c"][RANDOM][:, :1]).max() > 0.3  # the arms moved
    np.testing.assert_array_equal(runs["no_limits"][within], runs["full"][within])
    np.testing.assert_allclose(runs["lean"][within], runs["full"][within], atol=2e-5)
    for variant in task.MJX_VARIANTS:
        np.testing.assert_allclose(runs[variant][SMOOTH], runs["c"][SMOOTH], atol=1e-5)
        np.testing.assert_allclose(runs[variant][RANDOM], runs["c"][RANDOM], atol=0.05)  # saturating servos (docs/task.md)


def test_no_limits_lets_a_driven_joint_pass_its_limit(runs):
    """Pushed against its limit, the full model follows C MuJoCo's soft limit; without limit rows the joint
    overshoots further (what no_limits gives up)."""
    assert (runs["rows"][LIMIT] > 0).all()
    over = lambda q: (q[LIMIT, :, 0] - runs["q_max"]).max()  # noqa: E731
    np.testing.assert_allclose(runs["full"][LIMIT], runs["c"][LIMIT], atol=1e-4)
    assert over(runs["c"]) > 0 and over(runs["no_limits"]) > over(runs["c"]) + 5e-4  # measured 3.4 against 2.2 mrad


@pytest.mark.skipif(
    not reach.warp_available(),
    reason="warp-lang is not installed (a 150 MB wheel; benchmarks/physics_speed.py measures MJX's Warp implementation where it is)",
)
def test_warp_follows_jax(ur5e):
    """MJX's Warp implementation steps the same arm as its JAX one (20 control steps, the smooth lanes)."""
    q0, actions = _lanes(ur5e)
    q0, actions = q0[SMOOTH], actions[SMOOTH, :20]
    envs = {
        mjx: ReachEnv(ur5e, dataclasses.replace(CONFIG, mjx_physics=mjx), backend="mjx", autoreset=False) for mjx in ("full", "warp:full")
    }
    out = {}
    for mjx, env in envs.items():
        physics = env.physics

        def run(q, acts, env=env, physics=physics):
            def body(s, a):
                ctrl = task.control(physics.joints(s)[0], a, env.q_min, env.q_max, env.vel_max, env.effort_max, CONFIG, jnp)
                s = physics.step(s, ctrl, jnp.zeros((), jnp.float32))
                return s, physics.joints(s)[0]

            return jax.lax.scan(body, physics.init(q), acts)[1]

        out[mjx] = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(q0), jnp.asarray(actions)))
    np.testing.assert_allclose(out["warp:full"], out["full"], atol=1e-4)
