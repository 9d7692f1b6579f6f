"""The MJCF generator: shipped models are its output, layout rules, held targets stay still."""

import mujoco
import numpy as np
import pytest

from ddpg_jax.model.mjcf import generate_mjcf, load_model, shipped_mjcf_path


def test_shipped_models_are_the_generator_output(shipped_robot):
    path = shipped_mjcf_path(shipped_robot)
    assert path.read_text() == generate_mjcf(shipped_robot), (
        f"{path} is stale: regenerate it with `python scripts/make_robot.py {shipped_robot.name} --overwrite`"
    )


def test_layout_has_one_body_per_link_and_no_jointless_bodies(shipped_robot):
    model = load_model(shipped_robot)
    assert model.nbody == 7  # world + 6 links
    assert model.njnt == 6 and model.nu == 6
    for body in range(1, model.nbody):
        assert model.body_jntnum[body] == 1, f"body {body} has {model.body_jntnum[body]} joints"
        jnt = model.body_jntadr[body]
        np.testing.assert_array_equal(model.jnt_axis[jnt], [0, 0, 1])
        assert model.body_gravcomp[body] == 1.0
    np.testing.assert_allclose(model.body_mass[1:], shipped_robot.mass, rtol=1e-12)
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert [model.joint(i).name for i in range(6)] == list(shipped_robot.joint_names)
    np.testing.assert_allclose(model.jnt_range, np.stack([shipped_robot.q_min, shipped_robot.q_max], 1))
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], shipped_robot.kp)
    np.testing.assert_allclose(model.actuator_biasprm[:, 2], -shipped_robot.kd)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], shipped_robot.effort_max)
    assert model.site("tcp").bodyid[0] == 6


def test_held_target_stays_still(shipped_robot):
    """With gravity compensation a servo holding its current angles does not drift (2 s)."""
    model = load_model(shipped_robot)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    lo, hi = shipped_robot.q_min, shipped_robot.q_max
    q0 = rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi))
    data.qpos[:] = q0
    data.ctrl[:] = q0
    for _ in range(480):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos, q0, atol=1e-4)
    assert np.max(np.abs(data.qvel)) < 1e-3


def test_servo_reaches_a_step_target(ur5e):
    """An absolute 0.05 rad step settles within 2 s (the gains are light on damping: the env's
    re-based targets use the servo as a speed controller, see robots/ur5e/ur5e.toml)."""
    model = load_model(ur5e)
    data = mujoco.MjData(model)
    target = np.full(6, 0.05)
    data.ctrl[:] = target
    for _ in range(480):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos, target, atol=1e-3)
    assert np.max(np.abs(data.qvel)) < 1e-2


def test_servo_follows_the_action_rule(ur5e):
    """Full actions re-based on the measured q every control step move each joint at >= 75% of
    its speed limit once under way (the old kd = 150 gains crawled at 23%); a full-step error asks for
    at most the rated torque (kp = effort / max_step), so moving one way the servo never clips."""
    from ddpg_jax.envs.task import ReachConfig, max_step, servo_target

    cfg = ReachConfig()
    model = load_model(ur5e, timestep=cfg.physics_dt)
    data = mujoco.MjData(model)
    step = max_step(ur5e.vel_max, cfg)
    action = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    moved = []
    for _ in range(30):
        q = data.qpos.copy()
        data.ctrl[:] = servo_target(q, action, ur5e.q_min, ur5e.q_max, ur5e.vel_max, cfg, np)
        for _ in range(cfg.decimation):
            mujoco.mj_step(model, data)
            assert np.all(np.abs(data.actuator_force) <= ur5e.effort_max * (1 + 1e-9))
        moved.append((data.qpos - q) / (action * step))
    assert np.min(moved[10:]) > 0.75, np.min(moved[10:])


def test_variants_compile(ur5e):
    torque = load_model(ur5e, actuator="torque")
    np.testing.assert_allclose(torque.actuator_ctrlrange[:, 1], ur5e.effort_max)
    payload = load_model(ur5e, payload=True, payload_mass=2.0)
    assert payload.nbody == 8 and payload.body("payload").mass[0] == pytest.approx(2.0)
    assert payload.body_gravcomp[payload.body("payload").id] == 0.0
    assert load_model(ur5e, timestep=0.002).opt.timestep == 0.002
    with pytest.raises(ValueError, match=r"actuator='velocity'; allowed"):
        generate_mjcf(ur5e, actuator="velocity")
