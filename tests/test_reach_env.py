"""The JAX reach env (MJX and kinematic backends): batching, auto-reset, flags, registry, NaN reset."""

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.envs import OBS_SIZE, make_config, make_env, registered_names


def test_registry_names_and_unknown_name_error():
    names = registered_names()
    assert {"ur5e-reach", "aubo_i5-reach", "ur5e-track", "ur5e-pose"} <= set(names)
    with pytest.raises(ValueError, match=r"unknown environment 'ur10-reach'; known: \[.*'ur5e-reach'"):
        make_env("ur10-reach", backend="kinematic")
    with pytest.raises(ValueError, match=r"backend='gpu'; allowed"):
        make_env("ur5e-reach", backend="gpu")
    with pytest.raises(ValueError, match=r"unknown ReachConfig field\(s\) \['horizn'\]"):
        make_config("reach", horizn=10)
    with pytest.raises(ValueError, match=r"--decimation=0 is not allowed: an integer >= 1"):
        make_config("reach", decimation=0)


def test_defaults_are_the_documents():
    cfg = make_config("reach")
    assert cfg.physics_dt == pytest.approx(1 / 240) and cfg.decimation == 4 and cfg.horizon == 150
    assert cfg.control_dt == pytest.approx(1 / 60)
    assert (cfg.w_distance, cfg.w_action_change, cfg.success_bonus, cfg.timeout_penalty) == (3.0, 0.05, 100.0, 50.0)
    assert cfg.success_radius == 0.02 and cfg.settle_speed == 0.05 and cfg.min_goal_distance == 0.15


@pytest.fixture(scope="module")
def kin_env():
    cfg = make_config("reach", horizon=5)
    return make_env("ur5e-reach", backend="kinematic", config=cfg)


def test_batched_shapes_and_observation_size(kin_env):
    assert kin_env.observation_size == OBS_SIZE == 24
    state = jax.jit(jax.vmap(kin_env.reset))(jax.random.split(jax.random.PRNGKey(0), 8))
    chex.assert_shape(state.obs, (8, 24))
    chex.assert_type(state.obs, jnp.float32)
    chex.assert_shape([state.reward, state.terminated, state.truncated], (8,))
    # Every batched leaf has the env axis first (ready to shard along it).
    for leaf in jax.tree.leaves(state):
        assert leaf.shape[0] == 8


def test_goals_are_far_enough_and_reachable(kin_env):
    from ddpg_jax.model import kinematics

    q0, goal_q = jax.jit(jax.vmap(kin_env.sample_start_goal))(jax.random.split(jax.random.PRNGKey(1), 256))
    p0, _ = kinematics.tcp_pose(kin_env.dh, q0)
    pg, _ = kinematics.tcp_pose(kin_env.dh, goal_q)
    assert np.mean(np.linalg.norm(np.asarray(pg - p0), axis=-1) >= 0.15) >= 0.99
    assert np.all((np.asarray(goal_q) >= kin_env.robot.q_min) & (np.asarray(goal_q) <= kin_env.robot.q_max))


def test_autoreset_keeps_the_final_observation_and_truncation_path():
    """Penalty off: the time-out is a truncation; final_obs is the pre-reset observation."""
    cfg = make_config("reach", horizon=3, timeout_penalty=0.0)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg)
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(2))
    action = jnp.full(6, 0.5)
    for _ in range(2):
        state = step(state, action)
        assert float(state.truncated) == 0 and float(state.terminated) == 0
    before = state
    state = step(state, action)
    assert float(state.truncated) == 1 and float(state.terminated) == 0
    # The final observation is the one the time-out step produced (the arm moved), the new obs a fresh start.
    expected_q = np.clip(np.asarray(before.obs[:6]) * np.pi + 0.5 * np.asarray(env.vel_max) / 60.0, env.robot.q_min, env.robot.q_max)
    np.testing.assert_allclose(np.asarray(state.info["final_obs"][:6]) * np.pi, expected_q, atol=1e-5)
    assert not np.allclose(state.info["final_obs"], state.obs)
    np.testing.assert_array_equal(np.asarray(state.obs[18:]), 0.0)  # new episode: previous action zero
    assert int(state.task.t) == 0
    assert float(state.metrics["episode_done"]) == 1.0


def test_timeout_with_penalty_is_terminal_and_penalised():
    cfg = make_config("reach", horizon=2)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg)
    state = env.reset(jax.random.PRNGKey(3))
    state = env.step(state, jnp.zeros(6))
    state = env.step(state, jnp.zeros(6))
    assert float(state.terminated) == 1 and float(state.truncated) == 0
    assert float(state.metrics["reward/timeout"]) == -50.0
    np.testing.assert_allclose(
        float(state.reward), sum(float(state.metrics[k]) for k in state.metrics if k.startswith("reward/")), rtol=1e-6
    )


def test_success_terminates_with_bonus_once():
    env = make_env("ur5e-reach", backend="kinematic", config=make_config("reach"))
    state = env.reset(jax.random.PRNGKey(4))
    # Put the goal at the current TCP: the first (zero) action succeeds (at rest, in radius).
    state = state.replace(
        task=state.task.replace(goal_pos=state.info["final_obs"][12:15] * 0 + _tcp(env, state), goal_rot=_rot(env, state))
    )
    state = env.step(state, jnp.zeros(6))
    assert float(state.terminated) == 1 and float(state.metrics["reward/success"]) == 100.0
    assert float(state.metrics["episode_success"]) == 1.0


def test_hold_bonus_is_paid_on_every_settled_step_and_the_success_bonus_once():
    """Episodes that do not end on success: the success bonus once, the hold bonus on every step
    reached and settled (so the reward depends on the step alone), none once the arm has left."""
    cfg = dataclasses.replace(make_config("reach", horizon=10), terminate_on_success=False, hold_bonus=3.0)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg, autoreset=False)
    assert "reward/hold" in env.metric_names()
    state = env.reset(jax.random.PRNGKey(4))
    state = state.replace(task=state.task.replace(goal_pos=_tcp(env, state), goal_rot=_rot(env, state)))
    paid = []
    for action in [jnp.zeros(6)] * 3 + [jnp.ones(6)]:
        state = env.step(state, action)
        assert float(state.terminated) == 0
        paid.append((float(state.metrics["reward/success"]), float(state.metrics["reward/hold"])))
        np.testing.assert_allclose(
            float(state.reward), sum(float(state.metrics[k]) for k in state.metrics if k.startswith("reward/")), rtol=1e-6
        )
    assert paid == [(100.0, 3.0), (0.0, 3.0), (0.0, 3.0), (0.0, 0.0)]  # a full step away: neither
    assert "reward/hold" not in make_env("ur5e-reach", backend="kinematic").metric_names()  # off by default
    with pytest.raises(ValueError, match="--hold-bonus=-1.0 is not allowed"):
        dataclasses.replace(make_config("reach"), hold_bonus=-1.0).validate()


def _tcp(env, state):
    from ddpg_jax.model import kinematics

    return kinematics.tcp_pose(env.dh, state.physics.q)[0]


def _rot(env, state):
    from ddpg_jax.model import kinematics

    return kinematics.tcp_pose(env.dh, state.physics.q)[1]


def test_evaluation_mode_runs_the_full_horizon():
    cfg = dataclasses.replace(make_config("reach", horizon=4), terminate_on_success=False)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg, autoreset=False)
    state = env.reset(jax.random.PRNGKey(5))
    state = state.replace(task=state.task.replace(goal_pos=_tcp(env, state), goal_rot=_rot(env, state)))
    for _ in range(3):
        state = env.step(state, jnp.zeros(6))
        assert float(state.terminated) == 0  # success does not end an evaluation episode
        assert float(state.metrics["is_success"]) == 1.0


def test_evaluation_summary_says_where_the_misses_lie():
    from ddpg_jax.envs import task
    from ddpg_jax.evaluate.evaluation import summarize

    dist = np.array(
        [
            [0.10, 0.03, 0.01, 0.01, 0.01],  # success
            [0.05, 0.01, 0.03, 0.04, 0.04],  # reached, then left: a near miss
            [0.50, 0.40, 0.30, 0.20, 0.10],  # never reached, far
            [0.20, 0.10, 0.06, 0.05, 0.03],  # never reached, a near miss
        ]
    )
    s = summarize(task.episode_metrics(dist, np.zeros_like(dist), 0.02, np))
    assert s["episodes"] == 4 and s["success_rate"] == 0.25
    assert s["reached_rate"] == 0.5 and s["left_rate"] == 0.25 and s["near_miss_rate"] == 0.5
    assert s["final_err_median"] == pytest.approx(0.035) and s["final_err_p90"] == pytest.approx(0.04 + 0.7 * 0.06)
    assert s["hold_fraction"] == pytest.approx((1.0 + 1.0 / 4.0) / 4.0)


def test_moving_goal_moves_at_goal_speed():
    env = make_env("ur5e-track", backend="kinematic")
    state = env.reset(jax.random.PRNGKey(6))
    goals = [np.asarray(state.task.goal_pos)]
    step = jax.jit(env.step)
    for _ in range(10):
        state = step(state, jnp.zeros(6))
        goals.append(np.asarray(state.task.goal_pos))
    speed = np.linalg.norm(np.diff(goals, axis=0), axis=-1) / env.config.control_dt
    np.testing.assert_allclose(speed, 0.1, rtol=1e-3)  # from the first step on


def test_mjx_nonfinite_state_resets_only_that_env_and_is_counted():
    env = make_env("ur5e-reach", backend="mjx", config=make_config("reach"))
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(7), 8))
    bad_qvel = state.physics.qvel.at[3].set(jnp.nan)
    state = state.replace(physics=state.physics.replace(qvel=bad_qvel))
    before = state.obs
    state = step(state, jnp.zeros((8, 6)))
    np.testing.assert_array_equal(np.asarray(state.metrics["nonfinite"]), [0, 0, 0, 1, 0, 0, 0, 0])
    assert float(state.terminated[3]) == 1.0 and float(state.reward[3]) == 0.0
    assert np.all(np.isfinite(np.asarray(state.obs))) and np.all(np.isfinite(np.asarray(state.physics.qvel)))
    assert int(state.task.t[3]) == 0 and np.all(np.asarray(state.task.t)[[0, 1, 2, 4, 5, 6, 7]] == 1)
    assert not np.allclose(np.asarray(state.obs[3]), np.asarray(before[3]))  # a fresh episode
    # The held arms (zero action) barely move under the servo with gravity compensation.
    np.testing.assert_allclose(np.asarray(state.obs[0, :6]), np.asarray(before[0, :6]), atol=1e-4)


def test_kernel_term_values_and_its_stable_form():
    """w_kernel * sum_k 1 / (exp(a_k d) + b + exp(-a_k d)): hand values at the goal, 1 mm, 2 cm and
    far away, the same over numpy and jnp, finite where exp(a d) itself overflows float32."""
    from ddpg_jax.envs import task

    cfg = dataclasses.replace(make_config("reach"), w_kernel=2.0)

    def direct(d):
        return 2.0 * sum(1.0 / (math.exp(a * d) + task.KERNEL_OFFSET + math.exp(-a * d)) for a in task.KERNEL_SCALES)

    for d in (0.0, 1e-4, 1e-3, 0.02):
        assert task.kernel_term(np.float64(d), cfg, np) == pytest.approx(direct(d), rel=1e-12)
        assert float(task.kernel_term(jnp.float32(d), cfg, jnp)) == pytest.approx(direct(d), rel=1e-5)
    assert task.kernel_term(0.0, cfg, np) == pytest.approx(3.0 * 2.0 / (2.0 + 1e-4))
    far = float(task.kernel_term(jnp.float32(1.0), cfg, jnp))  # exp(5000) overflows: the stable form does not
    assert math.isfinite(far) and 0.0 < far < 1e-20
    assert "reward/kernel" in make_env("ur5e-reach", backend="kinematic", config=cfg).metric_names()
    with pytest.raises(ValueError, match="--w-kernel=-1.0 is not allowed"):
        dataclasses.replace(cfg, w_kernel=-1.0).validate()


def test_action_exponent_moves_each_joint_by_max_step_times_signed_power():
    """The ideal servo lands on clip(q + sign(a) |a|^p max_step); the C MuJoCo twin's servo target
    is the same; p = 1 is the document's rule, and p outside [1, 5] is refused by name."""
    from ddpg_jax.envs import task
    from ddpg_jax.envs.cpu import CpuReachEnv
    from ddpg_jax.model.robot import load_robot

    cfg = dataclasses.replace(make_config("reach", horizon=10), terminate_on_success=False, action_exponent=3.0)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg, autoreset=False)
    state = env.reset(jax.random.PRNGKey(1))
    action = jnp.asarray([-1.0, -0.5, 0.0, 0.2, 0.7, 1.0])
    q0 = np.asarray(state.physics.q)
    after = env.step(state, action)
    step = np.asarray(task.max_step(env.vel_max, cfg))
    np.testing.assert_allclose(np.asarray(after.physics.q) - q0, np.sign(action) * np.abs(action) ** 3 * step, atol=1e-6)
    cpu = CpuReachEnv(load_robot("ur5e"), cfg, seed=0)
    cpu.reset_to(q0, q0)
    cpu.step(np.asarray(action))
    np.testing.assert_allclose(cpu.data.ctrl, np.clip(q0 + np.sign(action) * np.abs(action) ** 3 * step, cpu.q_min, cpu.q_max), atol=1e-6)
    linear = dataclasses.replace(cfg, action_exponent=1.0)
    np.testing.assert_array_equal(task.shaped_action(np.asarray(action), linear, np), np.asarray(action))
    with pytest.raises(ValueError, match=r"--action-exponent=0.5 is not allowed: a number in \[1, 5\]"):
        dataclasses.replace(cfg, action_exponent=0.5).validate()


def test_action_magnitude_term_charges_the_squared_action():
    cfg = dataclasses.replace(make_config("reach", horizon=10), terminate_on_success=False, w_action=0.5)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg, autoreset=False)
    state = env.step(env.reset(jax.random.PRNGKey(2)), jnp.asarray([0.2, -0.4, 0.0, 0.0, 1.0, 0.0]))
    assert float(state.metrics["reward/action"]) == pytest.approx(-0.5 * (0.04 + 0.16 + 1.0), rel=1e-6)
    assert "reward/action" not in make_env("ur5e-reach", backend="kinematic").metric_names()  # off by default
    with pytest.raises(ValueError, match="--w-action=-0.1 is not allowed"):
        dataclasses.replace(cfg, w_action=-0.1).validate()
