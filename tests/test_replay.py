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
