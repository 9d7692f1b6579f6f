"""Circular replay buffer held in device arrays.

Layout: every field is ``(slots, num_envs, ...)``; one vectorised env step writes one slot row
of ``num_envs`` transitions at the modular index ``cursor`` (a ``dynamic_update_slice``: O(num_envs),
never O(capacity)). The env axis is axis 1, so the buffer shards along it like the env state.
Sampling is uniform with replacement over the written rows only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


@struct.dataclass
class ReplayBuffer:
    obs: jax.Array  # (slots, num_envs, obs_size) float32
    action: jax.Array  # (slots, num_envs, action_size) float32
    reward: jax.Array  # (slots, num_envs) float32
    next_obs: jax.Array  # (slots, num_envs, obs_size) float32: the pre-reset observation
    terminated: jax.Array  # (slots, num_envs) float32: 1 = do not bootstrap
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
        cursor=jnp.zeros((), jnp.int32),
        filled=jnp.zeros((), jnp.int32),
    )


def insert(buf: ReplayBuffer, obs, action, reward, next_obs, terminated) -> ReplayBuffer:
    """Write one env step's ``num_envs`` transitions at the cursor and advance it modulo ``slots``."""
    row = {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "terminated": terminated}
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
