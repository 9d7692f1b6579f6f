"""Circular replay buffer held in device arrays.

Layout: every field is ``(slots, num_envs, ...)``; one vectorised env step writes one slot row
of ``num_envs`` transitions at the modular index ``cursor`` (a ``dynamic_update_slice``: O(num_envs),
never O(capacity)). The env axis is axis 1, so the buffer shards along it like the env state.
Sampling is uniform with replacement over the written rows only; :func:`sample_n_step` draws
n-step windows of consecutive env steps of one env instead (the window never crosses the write
cursor, so it never mixes the newest and the oldest rows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
STORED = FIELDS + ("truncated",)


@struct.dataclass
class ReplayBuffer:
    obs: jax.Array  # (slots, num_envs, obs_size) float32
    action: jax.Array  # (slots, num_envs, action_size) float32
    reward: jax.Array  # (slots, num_envs) float32
    next_obs: jax.Array  # (slots, num_envs, obs_size) float32: the pre-reset observation
    terminated: jax.Array  # (slots, num_envs) float32: 1 = do not bootstrap
    truncated: jax.Array  # (slots, num_envs) float32: 1 = the episode ended here without terminating
    cursor: jax.Array  # () int32: next slot to write
    filled: jax.Array  # () int32: slots written so far, at most ``slots``

    @property
    def slots(self) -> int:
        return self.reward.shape[0]

    @property
    def num_envs(self) -> int:
        return self.reward.shape[1]

    @property
    def capacity(self) -> int:
        return self.slots * self.num_envs

    def size(self):
        """Transitions stored (traced)."""
        return self.filled * self.num_envs


def slots_for(capacity: int, num_envs: int) -> int:
    """Slot rows for a capacity in transitions (rounded down to whole env steps, at least 1)."""
    return max(1, capacity // num_envs)


def init(capacity: int, num_envs: int, obs_size: int, action_size: int) -> ReplayBuffer:
    """An empty buffer of ``slots_for(capacity, num_envs) * num_envs`` transitions."""
    slots = slots_for(capacity, num_envs)
    z = lambda *shape: jnp.zeros((slots, num_envs) + shape, jnp.float32)  # noqa: E731
    return ReplayBuffer(
        obs=z(obs_size),
        action=z(action_size),
        reward=z(),
        next_obs=z(obs_size),
        terminated=z(),
        truncated=z(),
        cursor=jnp.zeros((), jnp.int32),
        filled=jnp.zeros((), jnp.int32),
    )


def insert(buf: ReplayBuffer, obs, action, reward, next_obs, terminated, truncated=None) -> ReplayBuffer:
    """Write one env step's ``num_envs`` transitions at the cursor and advance it modulo ``slots``.

    ``next_obs`` is the observation before any auto-reset (the kept final observation);
    ``truncated`` (default: none) marks episodes that ended without terminating, which an n-step
    window must not run past.
    """
    truncated = jnp.zeros_like(buf.reward[0]) if truncated is None else truncated
    row = {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "terminated": terminated, "truncated": truncated}
    updates = {
        name: jax.lax.dynamic_update_index_in_dim(getattr(buf, name), jnp.asarray(value, jnp.float32), buf.cursor, 0)
        for name, value in row.items()
    }
    return buf.replace(
        **updates,
        cursor=(buf.cursor + 1) % buf.slots,
        filled=jnp.minimum(buf.filled + 1, buf.slots),
    )


def sample(buf: ReplayBuffer, key, batch_size: int) -> dict[str, jax.Array]:
    """``batch_size`` transitions drawn uniformly with replacement from the written rows."""
    k_slot, k_env = jax.random.split(key)
    slot = jax.random.randint(k_slot, (batch_size,), 0, jnp.maximum(buf.filled, 1))
    env = jax.random.randint(k_env, (batch_size,), 0, buf.num_envs)
    return {name: getattr(buf, name)[slot, env] for name in FIELDS}


def sample_n_step(buf: ReplayBuffer, key, batch_size: int, n: int, gamma: float) -> dict[str, jax.Array]:
    """``batch_size`` n-step transitions: windows of ``n`` consecutive env steps of one env.

    The window's start is uniform over the written rows that have ``n - 1`` newer rows after them
    (in ring order from the oldest row, so a window never crosses the write cursor). Returns
    ``obs`` and ``action`` of the first step, ``reward`` = sum_i gamma^i r_i over the steps up to
    and including the first that ends its episode (terminated or truncated), ``next_obs`` the
    observation after the last step summed, and ``discount`` = gamma^m (1 - terminated of that
    step) with m the number of rewards summed: the TD target is reward + discount * Q'(next_obs).
    With ``n == 1`` this is :func:`sample`'s transition with discount gamma (1 - terminated).
    """
    k_slot, k_env = jax.random.split(key)
    slots = buf.slots
    windows = jnp.maximum(buf.filled - (n - 1), 1)
    oldest = (buf.cursor - buf.filled) % slots
    start = (oldest + jax.random.randint(k_slot, (batch_size,), 0, windows)) % slots
    env = jax.random.randint(k_env, (batch_size,), 0, buf.num_envs)
    idx = (start[:, None] + jnp.arange(n)[None, :]) % slots  # (batch, n)
    rewards = buf.reward[idx, env[:, None]]
    ended = jnp.maximum(buf.terminated[idx, env[:, None]], buf.truncated[idx, env[:, None]])
    # Step i counts while no earlier step of the window ended its episode.
    alive = jnp.cumprod(jnp.concatenate([jnp.ones((batch_size, 1)), 1.0 - ended[:, :-1]], axis=1), axis=1)
    powers = gamma ** jnp.arange(n, dtype=jnp.float32)
    m = jnp.sum(alive, axis=1).astype(jnp.int32)  # rewards summed, in [1, n]
    last = jnp.take_along_axis(idx, (m - 1)[:, None], axis=1)[:, 0]
    return {
        "obs": buf.obs[start, env],
        "action": buf.action[start, env],
        "reward": jnp.sum(alive * powers * rewards, axis=1),
        "next_obs": buf.next_obs[last, env],
        "terminated": buf.terminated[last, env],
        "discount": gamma ** m.astype(jnp.float32) * (1.0 - buf.terminated[last, env]),
    }
