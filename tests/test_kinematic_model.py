"""The kinematic terms of the actor's loss: the fused FK, the model's step against the kinematic twin,
the guide's gradient against finite differences, the terms at weight 0, and a guide that finds the goal."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ddpg_jax.envs import make_env, task
from ddpg_jax.learn.config import preset_config
from ddpg_jax.learn.kinematic import KinematicModel
from ddpg_jax.learn.learner import Learner, LearnerConfig
from ddpg_jax.learn.trainer import hparams_of, learner_hparams, make_learner
from ddpg_jax.model import kinematics, rotations

N = 32


def test_fused_fk_is_tcp_pose_with_its_gradient(shipped_robot):
    dh = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), shipped_robot.dh)
    q = jax.random.uniform(jax.random.PRNGKey(0), (N, 6), jnp.float32, -np.pi, np.pi)
    pos, rot = kinematics.tcp_pose(dh, q)
    pos_f, rot_f = kinematics.tcp_pose_fused(dh, q)
    np.testing.assert_allclose(pos_f, pos, atol=2e-6)
    np.testing.assert_allclose(rot_f, rot, atol=2e-6)
    grad = jax.grad(lambda x: jnp.sum(kinematics.tcp_pose(dh, x)[0] ** 2))(q)
    grad_f = jax.grad(lambda x: jnp.sum(kinematics.tcp_pose_fused(dh, x)[0] ** 2))(q)
    np.testing.assert_allclose(grad_f, grad, atol=1e-5)
    assert kinematics.tcp_pose_fused(dh, q[0])[0].shape == (3,)  # unbatched too


def test_rotation_helpers_invert_each_other_with_finite_gradients():
    v = jax.random.normal(jax.random.PRNGKey(1), (N, 3))
    v = v / jnp.linalg.norm(v, axis=-1, keepdims=True) * jnp.linspace(0.0, 3.0, N)[:, None]  # angles in [0, 3] rad
    rot = rotations.matrix_from_rotvec(v, jnp)
    np.testing.assert_allclose(rot @ jnp.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), (N, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(rotations.rotvec_from_matrix(rot, jnp), v, atol=1e-5)
    np.testing.assert_allclose(rotations.rotvec_from_matrix_smooth(rot, jnp), v, atol=1e-5)
    # At the identity the plain one's gradient is not finite; the smooth one's is (the learner's losses use it).
    grad = jax.grad(lambda r: jnp.sum(rotations.rotvec_from_matrix_smooth(r, jnp) ** 2))(jnp.eye(3))
    assert np.all(np.isfinite(grad))


@functools.cache
def _twin(task_name):
    """(kinematic twin env, model, a state batch, actions, the state after the step, weights, config) of a task."""
    config = preset_config("cpu", task=task_name, w_action=0.1, w_joint_range=0.5)
    env_config = config.env_config()
    env = make_env("ur5e-" + task_name, backend="kinematic", config=env_config)
    model = KinematicModel(env.robot, env_config)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), N))
    states = jax.vmap(lambda s, a: env.step(s, a))(states, jax.random.uniform(jax.random.PRNGKey(3), (N, 6), minval=-1, maxval=1))
    action = jax.random.uniform(jax.random.PRNGKey(4), (N, 6), minval=-0.95, maxval=0.95)
    after = jax.vmap(lambda s, a: env.step(s, a))(states, action)
    weights = learner_hparams(make_learner(config.replace(kin_guide=1.0), env.robot), hparams_of(config))["model"]
    return env, model, states, action, after, weights, config


@pytest.fixture(params=["reach", "pose", "track"])
def twin(request):
    return _twin(request.param)


def test_the_model_predicts_the_kinematic_twins_step(twin):
    env, model, states, action, after, weights, _ = twin
    weights = dict(weights)
    scale = weights.pop("reward_scale")
    reward, next_obs = model.value_step(states.obs, action, after.info["final_obs"], weights, scale)
    np.testing.assert_allclose(next_obs, after.info["final_obs"], atol=2e-5)
    np.testing.assert_allclose(reward, after.reward, rtol=1e-4, atol=1e-4)
    step = model.step(states.obs, action, after.info["final_obs"], weights)
    np.testing.assert_allclose(step["dist"], after.metrics["dist"], atol=2e-6)
    np.testing.assert_allclose(step["rot_err"], after.metrics["rot_err"], atol=2e-5)


def test_the_guides_gradient_is_that_of_the_kinematics(twin):
    _, model, states, action, after, weights, _ = twin
    weights = {k: v for k, v in weights.items() if k != "reward_scale"}
    obs, nxt = states.obs, after.info["final_obs"]
    with jax.enable_x64(True):  # central differences of the D-H kinematics in float64
        o64, n64, a64 = (jnp.asarray(np.asarray(x), jnp.float64) for x in (obs, nxt, action))
        grad = np.asarray(jax.grad(lambda a: jnp.sum(model.guide(o64, a, n64, weights)))(a64))
        eps = 1e-6
        fd = np.zeros_like(grad)
        for j in range(6):
            e = jnp.zeros_like(a64).at[:, j].set(eps)
            fd[:, j] = (np.asarray(model.guide(o64, a64 + e, n64, weights)) - np.asarray(model.guide(o64, a64 - e, n64, weights))) / (
                2 * eps
            )
    assert np.abs(grad).max() > 1e-2
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6 * np.abs(grad).max())
    # In float32, as training runs it, the same gradient.
    grad32 = jax.grad(lambda a: jnp.sum(model.guide(obs, a, nxt, weights)))(action)
    np.testing.assert_allclose(grad32, grad, atol=1e-3 * np.abs(grad).max())
    # The guide of the log shape is log(d' + eps); for the pose task of the pose error d' + 0.1 m x angle'.
    step = model.step(obs, action, nxt, weights)
    error = np.asarray(step["dist"]) + (0.1 * np.asarray(step["rot_err"]) if model.orientation else 0.0)
    expected = np.log(error + model.eps)
    np.testing.assert_allclose(model.guide(obs, action, nxt, weights), expected, rtol=1e-5)
    # The kernel shape: minus the reward's kernel term (weight 1) of the same error.
    kernel = -task.kernel_term(error, dataclasses.replace(model.config, w_kernel=1.0), np)
    np.testing.assert_allclose(model.shape(model.guide_error(obs, action, nxt, weights), "kernel"), kernel, rtol=1e-5, atol=1e-12)


def _train_batch(model, env, states, after, action):
    return {
        "obs": states.obs,
        "action": action,
        "reward": after.reward,
        "next_obs": after.info["final_obs"],
        "next_obs1": after.info["final_obs"],
        "terminated": after.terminated,
    }


def test_the_terms_at_weight_zero_change_no_update_bit_for_bit():
    env, model, states, action, after, weights, config = _twin("reach")
    batch = _train_batch(model, env, states, after, action)
    plain = Learner(LearnerConfig(), task.OBS_SIZE, task.ACTION_SIZE, hidden=(32, 32))
    terms = LearnerConfig(kin_guide=1.0, kin_guide_kernel=1.0, kin_value=0.5)
    with_terms = Learner(terms, task.OBS_SIZE, task.ACTION_SIZE, hidden=(32, 32), model=model)
    state = plain.init(jax.random.PRNGKey(5))
    hp = {"kin_guide": jnp.float32(0.0), "kin_guide_kernel": jnp.float32(0.0), "kin_value": jnp.float32(0.0), "model": weights}
    a, _ = jax.jit(plain.update)(state, batch, jax.random.PRNGKey(6))
    b, _ = jax.jit(with_terms.update)(state, batch, jax.random.PRNGKey(6), hp=hp)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    # On, they move the actor and leave the critic's update alone.
    on = {**hp, "kin_guide": jnp.float32(1.0), "kin_value": jnp.float32(0.5)}
    c, _ = jax.jit(with_terms.update)(state, batch, jax.random.PRNGKey(6), hp=on)
    assert not np.allclose(c.actor["Dense_0"]["kernel"], a.actor["Dense_0"]["kernel"])
    # The kernel-shaped guide pulls within centimetres only: on goals 1 cm away it moves the actor.
    pos, _ = task.obs_slice("tcp_pos_error")
    near = {**batch, "obs": batch["obs"].at[:, pos].set(0.01 * jax.random.normal(jax.random.PRNGKey(7), (N, 3)))}
    off, _ = jax.jit(with_terms.update)(state, near, jax.random.PRNGKey(6), hp=hp)
    k, _ = jax.jit(with_terms.update)(state, near, jax.random.PRNGKey(6), hp={**hp, "kin_guide_kernel": jnp.float32(1.0)})
    assert not np.allclose(k.actor["Dense_0"]["kernel"], off.actor["Dense_0"]["kernel"])
    np.testing.assert_array_equal(c.critic["Vmap_QNetwork_0"]["Dense_0"]["kernel"], a.critic["Vmap_QNetwork_0"]["Dense_0"]["kernel"])
    with pytest.raises(ValueError, match="need the kinematic model"):
        Learner(LearnerConfig(kin_guide=1.0), task.OBS_SIZE, task.ACTION_SIZE)


def fit_to_the_guide(model, obs, weights, steps=1500):
    """(learner, initial and fitted actor parameters) of an actor fitted to the kinematic guide alone on
    ``obs``, the critic held flat (Q = 0 everywhere); ``weights``: the model's task weights."""
    learner = Learner(LearnerConfig(kin_guide=1.0, actor_lr=1e-3), task.OBS_SIZE, task.ACTION_SIZE, hidden=(64, 64), model=model)
    ls = learner.init(jax.random.PRNGKey(8))
    flat = jax.tree.map(jnp.zeros_like, ls.critic)  # Q = 0 everywhere: only the guide remains
    hp = {"kin_guide": jnp.float32(1.0), "model": weights}
    tx = optax.adam(1e-3)

    @jax.jit
    def fit(params, opt):
        def body(carry, _):
            p, o = carry
            g = jax.grad(learner.actor_loss)(p, flat, obs, obs, hp)
            u, o = tx.update(g, o, p)
            return (optax.apply_updates(p, u), o), None

        return jax.lax.scan(body, (params, opt), None, length=steps)[0]

    return learner, ls.actor, fit(ls.actor, tx.init(ls.actor))[0]


def test_the_guide_alone_steers_the_actor_onto_the_goal():
    """A known answer: with the critic's value flat, minimising the guide is reaching the goal in one
    ideal servo step, which the goals within one step's reach allow (the IK step's distance: ~0)."""
    env, model, states, _, after, weights, config = _twin("reach")
    # States whose goal lies within reach of one step: goals moved near the TCP.
    pos, _ = task.obs_slice("tcp_pos_error")
    obs = states.obs.at[:, pos].set(0.01 * jax.random.normal(jax.random.PRNGKey(7), (N, 3)))
    weights = {k: v for k, v in weights.items() if k != "reward_scale"}
    learner, initial, params = fit_to_the_guide(model, obs, weights)
    before = model.step(obs, learner.policy(initial, obs), obs, weights)["dist"]
    dist = model.step(obs, learner.policy(params, obs), obs, weights)["dist"]
    assert float(jnp.median(before)) > 5e-3
    assert float(jnp.median(dist)) < 1e-3, float(jnp.median(dist))


def test_bad_kinematic_settings_are_refused_by_name():
    with pytest.raises(ValueError, match=r"--kin-value=1\.5 is not allowed: a number in \[0, 1\]"):
        LearnerConfig(kin_value=1.5).validate()
    with pytest.raises(ValueError, match=r"--kin-guide=-1\.0 is not allowed"):
        LearnerConfig(kin_guide=-1.0).validate()
    with pytest.raises(ValueError, match=r"--kin-guide-kernel=nan is not allowed: a number >= 0"):
        LearnerConfig(kin_guide_kernel=float("nan")).validate()
    with pytest.raises(ValueError, match=r"--kin-guide-shape='cubic' is not allowed: one of \['log', 'kernel'\]"):
        LearnerConfig(kin_guide_shape="cubic").validate()
    with pytest.raises(ValueError, match=r"--kin-eps=0\.0 is not allowed"):
        LearnerConfig(kin_eps=0.0).validate()
    with pytest.raises(ValueError, match="--kin-guide=1.0 is not allowed: 0 with --action-mode torque"):
        preset_config("cpu", kin_guide=1.0, action_mode="torque", backend="mjx").validate()
    assert dataclasses.replace(LearnerConfig(), kin_guide=2.0, kin_value=1.0).validate().kin_value == 1.0
