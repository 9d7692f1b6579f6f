"""The circular replay buffer: insert order, wrap-around, sampling only written rows, O(num_envs) insert."""

import chex
import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax import replay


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
    buf = replay.init(capacity=10, num_envs=4, obs_size=3, action_size=2)
    assert buf.slots == 2 and buf.capacity == 8
    chex.assert_shape(buf.obs, (2, 4, 3))
    chex.assert_shape(buf.reward, (2, 4))


def test_insert_order_and_wrap_around():
    buf = replay.init(capacity=12, num_envs=4, obs_size=3, action_size=2)  # 3 slots
    insert = jax.jit(replay.insert)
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
    buf = replay.init(capacity=1000, num_envs=4, obs_size=3, action_size=2)  # 250 slots
    buf = replay.insert(buf, **_row(1, 4))
    buf = replay.insert(buf, **_row(2, 4))
    batch = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 4096)
    written = {100.0 + e for e in range(4)} | {200.0 + e for e in range(4)}
    assert set(np.asarray(batch["reward"]).tolist()) == written  # all 8 seen, nothing unwritten
    # Fields of one sampled transition belong together.
    np.testing.assert_array_equal(np.asarray(batch["obs"][:, 0]), np.asarray(batch["reward"]))
    np.testing.assert_array_equal(np.asarray(batch["next_obs"][:, 0]), np.asarray(batch["reward"]) + 0.5)


def test_sampling_is_uniform_with_replacement():
    buf = replay.init(capacity=8, num_envs=2, obs_size=3, action_size=2)
    for step in range(4):
        buf = replay.insert(buf, **_row(step, 2))
    batch = replay.sample(buf, jax.random.PRNGKey(1), 80_000)
    _, counts = np.unique(np.asarray(batch["reward"]), return_counts=True)
    assert len(counts) == 8
    np.testing.assert_allclose(counts / counts.sum(), 1 / 8, atol=0.01)


def test_insert_touches_one_slot_row():
    """The compiled insert is a dynamic_update_slice of num_envs rows, not a roll of the buffer."""
    buf = replay.init(capacity=4096, num_envs=4, obs_size=3, action_size=2)
    hlo = jax.jit(replay.insert).lower(buf, **_row(0, 4)).as_text()
    assert "dynamic_update_slice" in hlo or "dynamic-update-slice" in hlo
    assert "rotate" not in hlo and "concatenate" not in hlo


def _ring(num_envs=2, steps=7, capacity_slots=5, gamma=0.5):
    """A buffer written for ``steps`` env steps; reward of (step, env) = step + 10 env; env 0's
    episode ends at step 2 by truncation and env 1's at step 3 by termination."""
    buf = replay.init(capacity=capacity_slots * num_envs, num_envs=num_envs, obs_size=3, action_size=2)
    for step in range(steps):
        row = _row(step, num_envs)
        row["reward"] = step + 10.0 * jnp.arange(num_envs, dtype=jnp.float32)
        row["terminated"] = jnp.array([0.0, 1.0 if step == 3 else 0.0])
        row["truncated"] = jnp.array([1.0 if step == 2 else 0.0, 0.0])
        buf = replay.insert(buf, **row)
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
    batch = jax.jit(replay.sample_n_step, static_argnums=(2, 3, 4))(buf, jax.random.PRNGKey(0), 4000, n, gamma)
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


def test_one_step_windows_equal_plain_transitions():
    buf = _ring()
    batch = replay.sample_n_step(buf, jax.random.PRNGKey(3), 512, 1, 0.9)
    tag = np.asarray(batch["obs"][:, 0])
    step, env = tag // 100, tag % 100
    np.testing.assert_array_equal(np.asarray(batch["reward"]), step + 10.0 * env)
    np.testing.assert_allclose(np.asarray(batch["discount"]), 0.9 * (1.0 - np.asarray(batch["terminated"])))
    np.testing.assert_array_equal(np.asarray(batch["next_obs"][:, 0]), tag + 0.5)
