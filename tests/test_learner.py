"""DDPG / TD3 maths: exact targets and losses, and probe environments with known Q-values."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.learn.learner import Learner, LearnerConfig, project_distribution, soft_update

OBS, ACT = 4, 2


def _batch(key, n=64, terminated=None):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return {
        "obs": jax.random.normal(k1, (n, OBS)),
        "action": jax.random.uniform(k2, (n, ACT), minval=-1, maxval=1),
        "reward": jax.random.normal(k3, (n,)),
        "next_obs": jax.random.normal(k4, (n, OBS)),
        "terminated": (jnp.arange(n) % 3 == 0).astype(jnp.float32) if terminated is None else terminated,
    }


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_td_target_and_losses_exact(algo):
    learner = Learner(LearnerConfig(algo=algo, gamma=0.9, target_noise=0.2, target_noise_clip=0.3), OBS, ACT, hidden=(16, 16))
    state = learner.init(jax.random.PRNGKey(0))
    # Targets differ from the online nets, so the test sees which one is used.
    state = state.replace(
        target_actor=jax.tree.map(lambda x: x * 0.5, state.actor), target_critic=jax.tree.map(lambda x: x * 1.5, state.critic)
    )
    batch = _batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    y = learner.td_target(state, batch, key)

    # Independent computation with the networks' own apply functions.
    next_a = learner.actor.apply({"params": state.target_actor}, batch["next_obs"])
    if algo == "td3":
        eps = jnp.clip(0.2 * jax.random.normal(key, next_a.shape), -0.3, 0.3)
        next_a = jnp.clip(next_a + eps, -1, 1)
    q_next = learner.critic.apply({"params": state.target_critic}, batch["next_obs"], next_a)
    assert q_next.shape == ((2 if algo == "td3" else 1), 64)
    expected = batch["reward"] + 0.9 * (1 - batch["terminated"]) * q_next.min(axis=0)
    np.testing.assert_allclose(y, expected, rtol=1e-6, atol=1e-6)
    # Terminal transitions do not bootstrap.
    term = np.asarray(batch["terminated"]) > 0
    np.testing.assert_allclose(np.asarray(y)[term], np.asarray(batch["reward"])[term], atol=1e-6)

    loss, _ = learner.critic_loss(state.critic, y, batch)
    q = learner.critic.apply({"params": state.critic}, batch["obs"], batch["action"])
    np.testing.assert_allclose(loss, np.mean(np.sum((np.asarray(q) - np.asarray(y)[None]) ** 2, axis=0)), rtol=1e-5)
    a_loss = learner.actor_loss(state.actor, state.critic, batch["obs"])
    pi = learner.actor.apply({"params": state.actor}, batch["obs"])
    np.testing.assert_allclose(a_loss, -np.mean(np.asarray(learner.critic.apply({"params": state.critic}, batch["obs"], pi))[0]), rtol=1e-5)


def test_smoothness_term_is_the_mean_squared_action_change_and_moves_the_actor():
    base = Learner(LearnerConfig(), OBS, ACT, hidden=(16, 16))
    smooth = Learner(LearnerConfig(smoothness_penalty=3.0), OBS, ACT, hidden=(16, 16))
    state = base.init(jax.random.PRNGKey(0))
    batch = _batch(jax.random.PRNGKey(1))
    next_obs1 = batch["obs"] + 0.5 * jax.random.normal(jax.random.PRNGKey(3), batch["obs"].shape)
    plain = base.actor_loss(state.actor, state.critic, batch["obs"])
    with_term = smooth.actor_loss(state.actor, state.critic, batch["obs"], next_obs1)
    a0 = np.asarray(base.actor.apply({"params": state.actor}, batch["obs"]), np.float64)
    a1 = np.asarray(base.actor.apply({"params": state.actor}, next_obs1), np.float64)
    change = np.mean(np.sum((a0 - a1) ** 2, axis=-1))
    assert change > 0
    np.testing.assert_allclose(float(with_term) - float(plain), 3.0 * change, rtol=1e-4)
    # The update reads the batch's next_obs1 and the term changes the actor's step; the critic's is the same.
    after_base, _ = jax.jit(base.update)(state, batch, jax.random.PRNGKey(4))
    after_smooth, _ = jax.jit(smooth.update)(state, {**batch, "next_obs1": next_obs1}, jax.random.PRNGKey(4))
    assert not np.allclose(np.asarray(after_base.actor["Dense_0"]["kernel"]), np.asarray(after_smooth.actor["Dense_0"]["kernel"]))
    np.testing.assert_array_equal(
        np.asarray(after_base.critic["Vmap_QNetwork_0"]["Dense_0"]["kernel"]),
        np.asarray(after_smooth.critic["Vmap_QNetwork_0"]["Dense_0"]["kernel"]),
    )


def test_n_step_batches_bring_their_own_discount():
    learner = Learner(LearnerConfig(gamma=0.9), OBS, ACT, hidden=(16, 16))
    state = learner.init(jax.random.PRNGKey(0))
    batch = _batch(jax.random.PRNGKey(1))
    discount = jnp.linspace(0.0, 0.9**3, 64)
    y = learner.td_target(state, {**batch, "discount": discount}, jax.random.PRNGKey(2))
    next_a = learner.actor.apply({"params": state.target_actor}, batch["next_obs"])
    q_next = learner.critic.apply({"params": state.target_critic}, batch["next_obs"], next_a)[0]
    np.testing.assert_allclose(y, batch["reward"] + discount * q_next, rtol=1e-6, atol=1e-6)


def test_projection_onto_the_atoms_by_hand():
    support = jnp.array([0.0, 1.0, 2.0, 3.0, 4.0])
    delta = jnp.eye(5)
    probs = jnp.stack([delta[2], delta[2], delta[3], delta[1], 0.5 * (delta[0] + delta[4])])
    reward = jnp.array([0.5, 10.0, 1.25, -3.0, 1.0])
    discount = jnp.array([1.0, 0.9, 0.0, 0.5, 0.5])
    m = np.asarray(project_distribution(probs, reward, discount, support))
    np.testing.assert_allclose(m[0], [0, 0, 0.5, 0.5, 0], atol=1e-6)  # 2 + 0.5 lies halfway between atoms 2 and 3
    np.testing.assert_allclose(m[1], [0, 0, 0, 0, 1], atol=1e-6)  # 11.8: clipped to the top atom
    np.testing.assert_allclose(m[2], [0, 0.75, 0.25, 0, 0], atol=1e-6)  # terminal: the reward 1.25 alone
    np.testing.assert_allclose(m[3], [1, 0, 0, 0, 0], atol=1e-6)  # -3 + 0.5: clipped to the bottom atom
    np.testing.assert_allclose(m[4], [0, 0.5, 0, 0.5, 0], atol=1e-6)  # 1 + 0.5 {0, 4} = {1, 3}, half each
    # Random rows keep their mass, and their mean wherever the moved returns stay inside the support.
    sup = jnp.linspace(-10.0, 10.0, 51)
    p = jax.nn.softmax(3 * jax.random.normal(jax.random.PRNGKey(0), (32, 51)), -1)
    r, d = jax.random.uniform(jax.random.PRNGKey(1), (32,), minval=-1, maxval=1), jnp.linspace(0.0, 0.85, 32)
    m = project_distribution(p, r, d, sup)
    np.testing.assert_allclose(m.sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(m @ sup, r + d * (p @ sup), atol=1e-4)


def _scatter_projection(probs, reward, discount, support):
    """The textbook C51 projection (floor/ceil indices, scatter-add), in float64."""
    probs, support = np.asarray(probs, np.float64), np.asarray(support, np.float64)
    n, delta = len(support), support[1] - support[0]
    out = np.zeros_like(probs)
    for b in range(probs.shape[0]):
        tz = np.clip(float(reward[b]) + float(discount[b]) * support, support[0], support[-1])
        pos = (tz - support[0]) / delta
        lo = np.floor(pos).astype(int)
        hi = np.minimum(lo + 1, n - 1)
        np.add.at(out[b], lo, probs[b] * (1 - (pos - lo)))
        np.add.at(out[b], hi, probs[b] * (pos - lo))
    return out


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_distributional_target_and_loss_exact(algo):
    """--critic-atoms: the target is the target critic's distribution at (s', mu'(s')) (TD3: the critic
    with the smaller mean, per sample) projected from r + discount z; the loss is the cross-entropy."""
    atoms = 21
    learner = Learner(LearnerConfig(algo=algo, gamma=0.9, critic_atoms=atoms, critic_v_min=-4.0, critic_v_max=4.0,
                                    target_noise=0.2, target_noise_clip=0.3), OBS, ACT, hidden=(16, 16))  # fmt: skip
    state = learner.init(jax.random.PRNGKey(0))
    state = state.replace(  # targets unlike the online nets, and logits far from uniform
        target_actor=jax.tree.map(lambda x: x * 0.5, state.actor),
        target_critic=jax.tree.map(lambda x: x * 300.0 if x.ndim > 1 and x.shape[-1] == atoms else x * 1.5, state.critic),
    )
    batch = _batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    target = learner.td_target(state, batch, key)
    assert target.shape == (64, atoms)

    support = np.linspace(-4.0, 4.0, atoms)
    next_a = learner.actor.apply({"params": state.target_actor}, batch["next_obs"])
    if algo == "td3":
        eps = jnp.clip(0.2 * jax.random.normal(key, next_a.shape), -0.3, 0.3)
        next_a = jnp.clip(next_a + eps, -1, 1)
    logits = np.asarray(learner.critic.apply({"params": state.target_critic}, batch["next_obs"], next_a), np.float64)
    assert logits.shape == ((2 if algo == "td3" else 1), 64, atoms)
    probs = np.exp(logits - logits.max(-1, keepdims=True))
    probs /= probs.sum(-1, keepdims=True)
    means = probs @ support
    if algo == "td3":
        assert np.any(means[0] < means[1]) and np.any(means[1] < means[0])  # the pick matters
    picked = probs[np.argmin(means, axis=0), np.arange(64)]
    discount = 0.9 * (1 - np.asarray(batch["terminated"]))
    np.testing.assert_allclose(target, _scatter_projection(picked, batch["reward"], discount, support), atol=2e-6)
    # The reported Q is the distribution's mean, for each critic.
    np.testing.assert_allclose(learner.q_values(state.target_critic, batch["next_obs"], next_a), means, rtol=1e-5, atol=1e-5)

    loss, q = learner.critic_loss(state.critic, target, batch)
    out = np.asarray(learner.critic.apply({"params": state.critic}, batch["obs"], batch["action"]), np.float64)
    log_p = out - out.max(-1, keepdims=True)
    log_p -= np.log(np.exp(log_p).sum(-1, keepdims=True))
    np.testing.assert_allclose(loss, -np.mean(np.sum(np.asarray(target)[None] * log_p, axis=(0, 2))), rtol=1e-5)
    np.testing.assert_allclose(q, np.exp(log_p[0]) @ support, rtol=1e-5, atol=1e-5)


def test_distributional_config_is_checked():
    with pytest.raises(ValueError, match="--critic-atoms=1 is not allowed: 0 .a scalar critic. or an integer >= 2"):
        Learner(LearnerConfig(critic_atoms=1), OBS, ACT)
    with pytest.raises(ValueError, match="--critic-v-min=1.0 is not allowed: a finite number below --critic-v-max=1.0"):
        Learner(LearnerConfig(critic_atoms=11, critic_v_min=1.0, critic_v_max=1.0), OBS, ACT)


def test_soft_update():
    target = {"w": jnp.ones(3)}
    online = {"w": jnp.full(3, 3.0)}
    np.testing.assert_allclose(soft_update(target, online, 0.25)["w"], 1.5)


def _train(learner, batch_fn, steps, seed=0):
    state = learner.init(jax.random.PRNGKey(seed))

    @jax.jit
    def run(state, key):
        def body(s, k):
            k1, k2 = jax.random.split(k)
            s, m = learner.update(s, batch_fn(k1), k2)
            return s, m["critic_loss"]

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    state, losses = run(state, jax.random.PRNGKey(seed + 1))
    return state, losses


@pytest.mark.parametrize("algo, atoms", [("ddpg", 0), ("td3", 0), ("ddpg", 41), ("td3", 41)])
def test_probe_two_step_chain_value(algo, atoms):
    """s0 -(r=0)-> s1 -(r=1, terminal)->: Q(s1, .) = 1 and Q(s0, .) = gamma, whatever the action
    (``atoms``: a distributional critic on [-2, 2], whose mean must come out the same)."""
    gamma = 0.8
    config = LearnerConfig(
        algo=algo, gamma=gamma, tau=0.05, critic_lr=3e-3, actor_lr=1e-3, critic_atoms=atoms, critic_v_min=-2.0, critic_v_max=2.0
    )
    learner = Learner(config, OBS, ACT, hidden=(32, 32))
    s0, s1 = jnp.eye(OBS)[0], jnp.eye(OBS)[1]

    def batch_fn(key):
        n = 64
        first = jnp.arange(n) < n // 2
        return {
            "obs": jnp.where(first[:, None], s0, s1),
            "action": jax.random.uniform(key, (n, ACT), minval=-1, maxval=1),
            "reward": jnp.where(first, 0.0, 1.0),
            "next_obs": jnp.where(first[:, None], s1, s1),
            "terminated": jnp.where(first, 0.0, 1.0),
        }

    state, _ = _train(learner, batch_fn, 3000)
    acts = jax.random.uniform(jax.random.PRNGKey(9), (16, ACT), minval=-1, maxval=1)
    q0 = learner.q_values(state.critic, jnp.tile(s0, (16, 1)), acts)
    q1 = learner.q_values(state.critic, jnp.tile(s1, (16, 1)), acts)
    np.testing.assert_allclose(q1, 1.0, atol=0.03)
    np.testing.assert_allclose(q0, gamma, atol=0.03)


@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_probe_bandit_policy_and_q(algo):
    """One-step bandit r = -|a - a*|^2: Q(s, a) equals the reward and the actor converges to a*."""
    best = jnp.array([0.5, -0.3])
    learner = Learner(LearnerConfig(algo=algo, gamma=0.99, tau=0.05, critic_lr=3e-3, actor_lr=1e-3), OBS, ACT, hidden=(32, 32))

    def batch_fn(key):
        obs = jnp.ones((128, OBS))
        a = jax.random.uniform(key, (128, ACT), minval=-1, maxval=1)
        return {"obs": obs, "action": a, "reward": -jnp.sum((a - best) ** 2, -1), "next_obs": obs, "terminated": jnp.ones(128)}

    state, losses = _train(learner, batch_fn, 10000)
    assert float(losses[-100:].mean()) < float(losses[:100].mean()) / 10
    obs = jnp.ones((32, OBS))
    pi = learner.policy(state.actor, obs)
    a = jax.random.uniform(jax.random.PRNGKey(6), (32, ACT), minval=-1, maxval=1)
    np.testing.assert_allclose(learner.q_values(state.critic, obs, a)[0], -jnp.sum((a - best) ** 2, -1), atol=0.05)
    # The actor climbs its own critic: no action of a fine grid is worth more to it.
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(-1, 1, 81), jnp.linspace(-1, 1, 81)), -1).reshape(-1, ACT)
    q_grid = learner.q_values(state.critic, jnp.ones((grid.shape[0], OBS)), grid)[0]
    assert float(learner.q_values(state.critic, obs[:1], pi[:1])[0][0]) >= float(q_grid.max()) - 2e-3
    # And its action is near-optimal: Q is flat at the optimum, so the critic's small errors move the
    # argmax by a few hundredths (0.053 on one CPU for TD3) while the reward there stays within 0.005 of the best.
    assert float(-jnp.sum((pi[0] - best) ** 2)) > -0.005, pi[0]
    np.testing.assert_allclose(pi, jnp.broadcast_to(pi[0], pi.shape), atol=1e-6)


def test_td3_delays_actor_and_targets():
    learner = Learner(LearnerConfig(algo="td3", policy_delay=2), OBS, ACT, hidden=(8,))
    state = learner.init(jax.random.PRNGKey(0))
    batch = _batch(jax.random.PRNGKey(1))
    s1, m1 = learner.update(state, batch, jax.random.PRNGKey(2))
    assert np.isnan(m1["actor_loss"])  # update 1: critic only
    chex_equal = jax.tree.map(lambda a, b: bool(jnp.all(a == b)), s1.actor, state.actor)
    assert all(jax.tree.leaves(chex_equal))
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), s1.target_critic, state.target_critic)))
    s2, m2 = learner.update(s1, batch, jax.random.PRNGKey(3))
    assert np.isfinite(m2["actor_loss"])  # update 2: actor and targets
    assert not all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), s2.actor, s1.actor)))


def test_unknown_algo_is_refused():
    with pytest.raises(ValueError, match=r"--algo='sac' is not allowed: one of \['ddpg', 'td3'\]"):
        Learner(dataclasses.replace(LearnerConfig(), algo="sac"), OBS, ACT)


def test_input_scale_scales_both_networks_and_folds_exactly_into_the_plain_actor():
    """The training actor and critic see obs * input_scale; the plain actor (what checkpoints and the
    export hold) computes the same actions bit for bit on the unscaled observation (power-of-two scale)."""
    from ddpg_jax.learn.networks import Actor, Critic

    scale = (1.0, 4.0, 4.0, 1.0)
    learner = Learner(LearnerConfig(), OBS, ACT, hidden=(16, 16), critic_layer_norm=True, input_scale=scale)
    state = learner.init(jax.random.PRNGKey(3))
    batch = _batch(jax.random.PRNGKey(4))
    obs, act = batch["obs"], batch["action"]
    scaled = obs * jnp.asarray(scale)
    raw_actor = Actor(action_size=ACT, hidden=(16, 16))
    np.testing.assert_array_equal(learner.policy(state.actor, obs), raw_actor.apply({"params": state.actor}, scaled))
    raw_critic = Critic(hidden=(16, 16), layer_norm=True)
    np.testing.assert_array_equal(learner.q_values(state.critic, obs, act), raw_critic.apply({"params": state.critic}, scaled, act))

    plain = learner.plain_actor_params(state.actor)
    assert jax.tree.map(jnp.shape, plain) == jax.tree.map(jnp.shape, state.actor)  # the document's layout
    np.testing.assert_array_equal(learner.plain_policy(plain, obs), learner.policy(state.actor, obs))
    np.testing.assert_array_equal(plain["Dense_0"]["kernel"][1], 4.0 * state.actor["Dense_0"]["kernel"][1])
    np.testing.assert_array_equal(plain["Dense_0"]["kernel"][0], state.actor["Dense_0"]["kernel"][0])
    # Without a scale the plain actor is the training actor.
    unscaled = Learner(LearnerConfig(), OBS, ACT, hidden=(16, 16))
    s0 = unscaled.init(jax.random.PRNGKey(3))
    assert unscaled.plain_actor_params(s0.actor) is s0.actor


def test_trainer_scales_only_the_position_error():
    from ddpg_jax.envs import task
    from ddpg_jax.learn.trainer import network_input_scale

    assert network_input_scale(1.0) is None
    scale = np.asarray(network_input_scale(4.0))
    pos = task.obs_slice("tcp_pos_error")[0]
    assert scale.shape == (task.OBS_SIZE,)
    np.testing.assert_array_equal(scale[pos], 4.0)
    np.testing.assert_array_equal(np.delete(scale, np.arange(pos.start, pos.stop)), 1.0)
