"""The circular replay buffer: insert order, wrap-around, sampling only written rows, O(num_envs) insert."""

import chex
import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.learn import buffer


def _row(step, num_envs):
    """Transitions of env step ``step``: every field encodes (step, env)."""
    tag = step * 100.0 + jnp.arange(num_envs, dtype=jnp.float32)
    return dict(
        obs=jnp.repeat(tag[:, None], 3, axis=1),
        action=jnp.repeat(tag[:, None], 2, axis=1),
        reward=tag,
        next_obs=jnp.repeat(tag[:, None] + 0.5, 3, axis=1),
        terminated=jnp.zeros(num_envs),
    )


def test_capacity_rounds_to_whole_env_steps():
    buf = buffer.init(capacity=10, num_envs=4, obs_size=3, action_size=2)
    assert buf.slots == 2 and buf.capacity == 8
    chex.assert_shape(buf.obs, (2, 4, 3))
    chex.assert_shape(buf.reward, (2, 4))


def test_insert_order_and_wrap_around():
    buf = buffer.init(capacity=12, num_envs=4, obs_size=3, action_size=2)  # 3 slots
    insert = jax.jit(buffer.insert)
    for step in range(5):
        buf = insert(buf, **_row(step, 4))
        assert int(buf.filled) == min(step + 1, 3)
        assert int(buf.cursor) == (step + 1) % 3
    # Steps 0,1,2 filled slots 0,1,2; steps 3,4 overwrote slots 0,1 (oldest first).
    np.testing.assert_array_equal(np.asarray(buf.reward[:, 0]), [300.0, 400.0, 200.0])
    np.testing.assert_array_equal(np.asarray(buf.reward[1]), 400.0 + np.arange(4))
    np.testing.assert_array_equal(np.asarray(buf.next_obs[2, 3]), [203.5] * 3)
    assert int(buf.size()) == 12


def test_samples_only_written_rows():
    buf = buffer.init(capacity=1000, num_envs=4, obs_size=3, action_size=2)  # 250 slots
    buf = buffer.insert(buf, **_row(1, 4))
    buf = buffer.insert(buf, **_row(2, 4))
    batch = jax.jit(buffer.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 4096)
    written = {100.0 + e for e in range(4)} | {200.0 + e for e in range(4)}
    assert set(np.asarray(batch["reward"]).tolist()) == written  # all 8 seen, nothing unwritten
    # Fields of one sampled transition belong together.
    np.testing.assert_array_equal(np.asarray(batch["obs"][:, 0]), np.asarray(batch["reward"]))
    np.testing.assert_array_equal(np.asarray(batch["next_obs"][:, 0]), np.asarray(batch["reward"]) + 0.5)


def test_sampling_is_uniform_with_replacement():
    buf = buffer.init(capacity=8, num_envs=2, obs_size=3, action_size=2)
    for step in range(4):
        buf = buffer.insert(buf, **_row(step, 2))
    batch = buffer.sample(buf, jax.random.PRNGKey(1), 80_000)
    _, counts = np.unique(np.asarray(batch["reward"]), return_counts=True)
    assert len(counts) == 8
    np.testing.assert_allclose(counts / counts.sum(), 1 / 8, atol=0.01)


def test_insert_touches_one_slot_row():
    """The compiled insert is a dynamic_update_slice of num_envs rows, not a roll of the buffer."""
    buf = buffer.init(capacity=4096, num_envs=4, obs_size=3, action_size=2)
    hlo = jax.jit(buffer.insert).lower(buf, **_row(0, 4)).as_text()
    assert "dynamic_update_slice" in hlo or "dynamic-update-slice" in hlo
    assert "rotate" not in hlo and "concatenate" not in hlo


def _ring(num_envs=2, steps=7, capacity_slots=5, gamma=0.5):
    """A buffer written for ``steps`` env steps; reward of (step, env) = step + 10 env; env 0's
    episode ends at step 2 by truncation and env 1's at step 3 by termination."""
    buf = buffer.init(capacity=capacity_slots * num_envs, num_envs=num_envs, obs_size=3, action_size=2)
    for step in range(steps):
        row = _row(step, num_envs)
        row["reward"] = step + 10.0 * jnp.arange(num_envs, dtype=jnp.float32)
        row["terminated"] = jnp.array([0.0, 1.0 if step == 3 else 0.0])
        row["truncated"] = jnp.array([1.0 if step == 2 else 0.0, 0.0])
        buf = buffer.insert(buf, **row)
    return buf


def _expected_n_step(step, env, n, gamma, steps_written):
    """Hand-computed n-step return of the window starting at (step, env) in _ring's data."""
    total, m = 0.0, 0
    for i in range(n):
        s = step + i
        total += gamma**i * (s + 10.0 * env)
        m += 1
        ended = (env == 0 and s == 2) or (env == 1 and s == 3)
        if ended:
            break
    last = step + m - 1
    terminated = 1.0 if (env == 1 and last == 3) else 0.0
    return total, gamma**m * (1.0 - terminated), last


def test_n_step_windows_sum_stop_at_episode_ends_and_stay_behind_the_cursor():
    gamma, n = 0.5, 3
    buf = _ring(gamma=gamma)  # 5 slots, steps 0..6 written: steps 2..6 remain, oldest at the cursor
    batch = jax.jit(buffer.sample_n_step, static_argnums=(2, 3, 4))(buf, jax.random.PRNGKey(0), 4000, n, gamma)
    starts = np.asarray(batch["obs"][:, 0])  # obs tag = 100 step + env
    step, env = (starts // 100).astype(int), (starts % 100).astype(int)
    # Windows start on the kept rows (steps 2..6) and end by the newest one (step 6): starts 2..4.
    assert set(step.tolist()) == {2, 3, 4}
    for k in range(0, 4000, 97):
        want_r, want_disc, last = _expected_n_step(step[k], env[k], n, gamma, 7)
        assert float(batch["reward"][k]) == want_r
        assert float(batch["discount"][k]) == want_disc
        np.testing.assert_array_equal(np.asarray(batch["next_obs"][k]), [100.0 * last + env[k] + 0.5] * 3)
    np.testing.assert_array_equal(np.asarray(batch["action"][:, 0]), starts)
    # next_obs1 (the smoothness term's successor) is the first step's next observation, not the last's.
    np.testing.assert_array_equal(np.asarray(batch["next_obs1"][:, 0]), starts + 0.5)


def test_one_step_windows_equal_plain_transitions():
    buf = _ring()
    batch = buffer.sample_n_step(buf, jax.random.PRNGKey(3), 512, 1, 0.9)
    tag = np.asarray(batch["obs"][:, 0])
    step, env = tag // 100, tag % 100
    np.testing.assert_array_equal(np.asarray(batch["reward"]), step + 10.0 * env)
    np.testing.assert_allclose(np.asarray(batch["discount"]), 0.9 * (1.0 - np.asarray(batch["terminated"])))
    np.testing.assert_array_equal(np.asarray(batch["next_obs"][:, 0]), tag + 0.5)
    np.testing.assert_array_equal(np.asarray(batch["next_obs1"]), np.asarray(batch["next_obs"]))
    plain = buffer.sample(buf, jax.random.PRNGKey(3), 512)
    assert set(plain) == set(batch) - {"discount"}
    np.testing.assert_array_equal(np.asarray(plain["next_obs1"]), np.asarray(plain["next_obs"]))


# ------------------------------------------------------------------ hindsight goals
_W_DIST, _BONUS, _RADIUS, _SETTLE = 3.0, 100.0, 0.02, 0.05


def _goal_terms_np(dist, speed):
    success = (dist < _RADIUS) & (speed < _SETTLE)
    return -_W_DIST * dist + _BONUS * success, success


def _hindsight_ring():
    """One env, 12 steps in two episodes (steps 0-5 truncated at 5; steps 6-11, still running).

    The TCP moves along x: after step t it is at achieved[t] = (0.015 t, 0, 0); episode 1's goal is
    (1, 0, 0), episode 2's (2, 0, 0). Rewards follow the task's rule (distance, bonus) plus a
    goal-independent -0.1 (the action-change term); one step (1.5 cm) is inside the success radius, two are not; the TCP is slow (below the settle speed) at
    steps 3, 4 and 9 only. obs[3] tags the step.
    """
    buf = buffer.init(capacity=12, num_envs=1, obs_size=4, action_size=1)
    for t in range(12):
        goal = np.array([1.0, 0, 0]) if t <= 5 else np.array([2.0, 0, 0])
        before = np.array([0.015 * (t - 1), 0, 0]) if t not in (0, 6) else np.array([0.015 * t - 0.005, 0, 0])
        after = np.array([0.015 * t, 0, 0])
        speed = 0.01 if t in (3, 4, 9) else 1.0
        terms, _ = _goal_terms_np(np.linalg.norm(after - goal), speed)
        buf = buffer.insert(
            buf,
            obs=jnp.asarray([[*(before - goal), t]], jnp.float32),
            action=jnp.zeros((1, 1)),
            reward=jnp.asarray([terms - 0.1], jnp.float32),
            next_obs=jnp.asarray([[*(after - goal), t + 0.5]], jnp.float32),
            terminated=jnp.zeros(1),
            truncated=jnp.asarray([1.0 if t == 5 else 0.0]),
            achieved=jnp.asarray([after], jnp.float32),
            tcp_speed=jnp.asarray([speed], jnp.float32),
        )
    return buf


def _goal_terms_jnp(dist, speed):
    success = (dist < _RADIUS) & (speed < _SETTLE)
    return -_W_DIST * dist + _BONUS * success.astype(jnp.float32), success


def test_hindsight_goals_come_from_the_same_episode_and_relabel_obs_reward_and_termination():
    gamma, n, horizon = 0.9, 3, 4
    buf = _hindsight_ring()
    sample = jax.jit(lambda b, key: buffer.sample_hindsight(b, key, 3000, n, gamma, 1.0, horizon, slice(0, 3), _goal_terms_jnp))
    batch = jax.device_get(sample(buf, jax.random.PRNGKey(0)))
    achieved = np.asarray(buf.achieved[:, 0])
    seen_terminal = seen_truncated_cut = 0
    for k in range(3000):
        s = int(batch["obs"][k, 3])
        episode_last = 5 if s <= 5 else 11
        before = achieved[s - 1] if s not in (0, 6) else np.array([0.015 * s - 0.005, 0, 0])
        new_goal = before - batch["obs"][k, :3]
        # The goal is where the TCP was after a step s .. s + horizon - 1 of the same episode.
        j = int(round(new_goal[0] / 0.015))
        np.testing.assert_allclose(new_goal, achieved[j], atol=1e-6)
        assert s <= j <= min(s + horizon - 1, episode_last, 11)
        # The n-step return for that goal, computed by hand.
        total, m, terminal = 0.0, 0, False
        for i in range(n):
            t = s + i
            terms, success = _goal_terms_np(np.linalg.norm(achieved[t] - new_goal), 0.01 if t in (3, 4, 9) else 1.0)
            total += gamma**i * (terms - 0.1)
            m += 1
            if success:
                terminal = True
                break
            if t == episode_last:
                break
        assert abs(float(batch["reward"][k]) - total) < 1e-3, (s, j)
        assert float(batch["terminated"][k]) == float(terminal)
        assert abs(float(batch["discount"][k]) - gamma**m * (1.0 - terminal)) < 1e-6
        np.testing.assert_allclose(batch["next_obs"][k, :3], achieved[s + m - 1] - new_goal, atol=1e-6)
        assert float(batch["next_obs"][k, 3]) == s + m - 1 + 0.5
        seen_terminal += terminal
        seen_truncated_cut += (not terminal) and s + m - 1 == 5 and m < n
    assert seen_terminal > 100 and seen_truncated_cut > 10  # both endings occur in the sample


def test_hindsight_fraction_zero_is_the_plain_n_step_sample():
    buf = _hindsight_ring()
    batch = buffer.sample_hindsight(buf, jax.random.PRNGKey(1), 512, 3, 0.9, 0.0, 4, slice(0, 3), _goal_terms_jnp)
    starts = np.asarray(batch["obs"][:, 3]).astype(int)
    for k in range(0, 512, 7):
        s = starts[k]
        m = min(3, (5 if s <= 5 else 11) - s + 1)
        want = sum(0.9**i * float(buf.reward[s + i, 0]) for i in range(m))
        assert abs(float(batch["reward"][k]) - want) < 1e-4
        np.testing.assert_allclose(np.asarray(batch["obs"][k]), np.asarray(buf.obs[s, 0]))
    np.testing.assert_array_equal(np.asarray(batch["terminated"]), 0.0)


def test_hindsight_leaves_a_non_finite_reset_terminal_with_its_zero_reward():
    """Step 1 is the env's non-finite reset (terminal, reward 0, no success); step 2 starts anew."""
    buf = buffer.init(capacity=3, num_envs=1, obs_size=4, action_size=1)
    goal = np.array([1.0, 0, 0])
    for t, (reward, term) in enumerate([(None, 0.0), (0.0, 1.0), (None, 0.0)]):
        after = np.array([0.1 * t, 0, 0])
        terms, _ = _goal_terms_np(np.linalg.norm(after - goal), 1.0)
        buf = buffer.insert(
            buf,
            obs=jnp.asarray([[*(after - [0.1, 0, 0] - goal), t]], jnp.float32),
            action=jnp.zeros((1, 1)),
            reward=jnp.asarray([terms if reward is None else reward], jnp.float32),
            next_obs=jnp.asarray([[*(after - goal), t + 0.5]], jnp.float32),
            terminated=jnp.asarray([term]),
            truncated=jnp.zeros(1),
            achieved=jnp.asarray([after], jnp.float32),
            tcp_speed=jnp.ones(1),
        )
    batch = jax.device_get(buffer.sample_hindsight(buf, jax.random.PRNGKey(0), 256, 2, 0.9, 1.0, 2, slice(0, 3), _goal_terms_jnp))
    starts = batch["obs"][:, 3].astype(int)
    assert set(starts.tolist()) == {0, 1}
    for k in range(256):
        new_goal = np.array([0.1 * starts[k] - 0.1, 0, 0]) - batch["obs"][k, :3]
        if starts[k] == 0:  # relabelled step 0, then the broken step as it was: terminal, reward 0
            want = -_W_DIST * np.linalg.norm(np.zeros(3) - new_goal)
        else:  # the broken step alone
            want = 0.0
        assert abs(float(batch["reward"][k]) - want) < 1e-5
        assert float(batch["terminated"][k]) == 1.0 and float(batch["discount"][k]) == 0.0


def _turn_batch(num=4096, seed=0):
    """A batch whose joint angles fill the ranges: joints 0-4 +-2 pi (two copies of each pose),
    joint 5 +-pi (one copy); obs = q / pi as in the reach task, then 18 other entries."""
    q_min = jnp.array([-2 * np.pi] * 5 + [-np.pi], jnp.float32)
    q_max = -q_min
    k_q, k_rest, k_step = jax.random.split(jax.random.PRNGKey(seed), 3)
    q = jax.random.uniform(k_q, (num, 6), jnp.float32, q_min, q_max)
    obs = jnp.concatenate([q / np.pi, jax.random.normal(k_rest, (num, 18))], axis=1)
    step = 0.05 * jax.random.normal(k_step, obs.shape)
    batch = {
        "obs": obs,
        "next_obs": obs + step,
        "next_obs1": obs + 0.5 * step,
        "action": jnp.ones((num, 6)),
        "reward": jnp.arange(num, dtype=jnp.float32),
    }
    return batch, q_min, q_max


def test_turn_shift_moves_joint_angles_a_whole_turn_inside_the_range():
    batch, q_min, q_max = _turn_batch()
    out = buffer.shift_turns(batch, jax.random.PRNGKey(3), 0.5, slice(0, 6), 1 / np.pi, q_min, q_max)
    q_in, q_out = np.asarray(batch["obs"][:, :6]) * np.pi, np.asarray(out["obs"][:, :6]) * np.pi
    delta = q_out - q_in
    turned = np.abs(delta) > 1e-3
    np.testing.assert_allclose(np.abs(delta[turned]), 2 * np.pi, atol=1e-5)  # a whole turn or nothing
    np.testing.assert_allclose(delta[~turned], 0.0, atol=1e-6)
    assert np.all(q_out >= np.asarray(q_min) - 1e-5) and np.all(q_out <= np.asarray(q_max) + 1e-5)
    assert not turned[:, 5].any()  # a +-pi joint has no second copy of its angle
    assert abs(turned[:, :5].mean() - 0.5) < 0.02  # each joint with a second copy turns with probability 0.5
    # The same turn in both observations: the window's motion and everything else are kept.
    for name in ("next_obs", "next_obs1"):
        np.testing.assert_allclose(np.asarray(out[name] - out["obs"]), np.asarray(batch[name] - batch["obs"]), atol=2e-6)
    np.testing.assert_array_equal(np.asarray(out["obs"][:, 6:]), np.asarray(batch["obs"][:, 6:]))
    for name in ("action", "reward"):
        np.testing.assert_array_equal(np.asarray(out[name]), np.asarray(batch[name]))


def test_turn_shift_probability_zero_keeps_and_one_turns_every_joint_that_can():
    batch, q_min, q_max = _turn_batch(512, seed=1)
    kept = buffer.shift_turns(batch, jax.random.PRNGKey(0), 0.0, slice(0, 6), 1 / np.pi, q_min, q_max)
    for name in batch:
        np.testing.assert_array_equal(np.asarray(kept[name]), np.asarray(batch[name]))
    turned = buffer.shift_turns(batch, jax.random.PRNGKey(0), 1.0, slice(0, 6), 1 / np.pi, q_min, q_max)
    delta = np.asarray(turned["obs"][:, :6] - batch["obs"][:, :6]) * np.pi
    np.testing.assert_allclose(np.abs(delta[:, :5]), 2 * np.pi, atol=1e-5)
    np.testing.assert_array_equal(delta[:, 5], 0.0)
    # Towards the middle: an angle below zero goes up a turn, one above goes down.
    q = np.asarray(batch["obs"][:, :5]) * np.pi
    assert np.all(np.sign(delta[:, :5]) == -np.sign(q))
    # Starts and goals from the central quarter (--sample-fraction 0.25, +-90 deg): no copy lies inside.
    central = {**batch, "obs": batch["obs"].at[:, :6].multiply(0.25), "next_obs": batch["next_obs"].at[:, :6].multiply(0.25)}
    quarter = buffer.shift_turns(central, jax.random.PRNGKey(0), 1.0, slice(0, 6), 1 / np.pi, 0.25 * q_min, 0.25 * q_max)
    np.testing.assert_array_equal(np.asarray(quarter["obs"]), np.asarray(central["obs"]))


def test_n_step_return_is_the_same_in_numpy_and_jax():
    """The shared n-step sum (device replay and the online learner's host replay): exact values, both namespaces."""
    from ddpg_jax.learn.returns import n_step_return

    rewards = np.array([[1.0, 2.0, 4.0], [1.0, 2.0, 4.0], [1.0, 2.0, 4.0]], np.float32)
    terminated = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    cut = np.array([[0, 0], [0, 1], [1, 0]], np.float32)  # row 1 ends after its terminal step 1, row 2 after step 0
    gamma = 0.5
    for xp in (np, jnp):
        reward, last, last_term, discount = (
            np.asarray(v) for v in n_step_return(xp.asarray(rewards), xp.asarray(terminated), xp.asarray(cut), gamma, xp)
        )
        np.testing.assert_array_equal(reward, [1 + 1 + 1, 1 + 1, 1])
        np.testing.assert_array_equal(last[:, 0], [2, 1, 0])
        np.testing.assert_array_equal(last_term, [0, 1, 0])
        np.testing.assert_array_equal(discount, [gamma**3, 0.0, gamma])
        assert reward.dtype == discount.dtype == np.float32
