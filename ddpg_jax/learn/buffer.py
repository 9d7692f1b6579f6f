"""Circular replay buffer held in device arrays.

Layout: every field is ``(slots, num_envs, ...)``; one vectorised env step writes one slot row
of ``num_envs`` transitions at the modular index ``cursor`` (a ``dynamic_update_slice``: O(num_envs),
never O(capacity)). The env axis is axis 1, so the buffer shards along it like the env state.
Sampling is uniform with replacement over the written rows only; :func:`sample_n_step` draws
n-step windows of consecutive env steps of one env instead (the window never crosses the write
cursor, so it never mixes the newest and the oldest rows). :func:`sample_hindsight` draws the same
windows and relabels a fraction of them with a goal the arm reached later in the same episode
(hindsight experience replay, Andrychowicz et al. 2017), from the stored TCP position and speed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ddpg_jax.learn.returns import n_step_return

FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
OBS_KEYS = ("obs", "next_obs", "next_obs1")
"""A batch's observations: a shift of the state (a relabelled goal, a turned joint) moves all of them."""


@struct.dataclass
class ReplayBuffer:
    obs: jax.Array  # (slots, num_envs, obs_size) float32
    action: jax.Array  # (slots, num_envs, action_size) float32
    reward: jax.Array  # (slots, num_envs) float32
    next_obs: jax.Array  # (slots, num_envs, obs_size) float32: the pre-reset observation
    terminated: jax.Array  # (slots, num_envs) float32: 1 = do not bootstrap
    truncated: jax.Array  # (slots, num_envs) float32: 1 = the episode ended here without terminating
    achieved: jax.Array  # (slots, num_envs, 3) float32: TCP position of next_obs [m] (hindsight goals)
    tcp_speed: jax.Array  # (slots, num_envs) float32: TCP speed of next_obs [m/s] (hindsight success)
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
        achieved=z(3),
        tcp_speed=z(),
        cursor=jnp.zeros((), jnp.int32),
        filled=jnp.zeros((), jnp.int32),
    )


def insert(buf: ReplayBuffer, obs, action, reward, next_obs, terminated, truncated=None, achieved=None, tcp_speed=None) -> ReplayBuffer:
    """Write one env step's ``num_envs`` transitions at the cursor and advance it modulo ``slots``.

    ``next_obs`` is the observation before any auto-reset (the kept final observation);
    ``truncated`` (default: none) marks episodes that ended without terminating, which an n-step
    window must not run past; ``achieved`` and ``tcp_speed`` (default: zeros) are the TCP position
    and speed of ``next_obs``, which :func:`sample_hindsight` needs.
    """
    truncated = jnp.zeros_like(buf.reward[0]) if truncated is None else truncated
    achieved = jnp.zeros_like(buf.achieved[0]) if achieved is None else achieved
    tcp_speed = jnp.zeros_like(buf.reward[0]) if tcp_speed is None else tcp_speed
    row = {
        "obs": obs,
        "action": action,
        "reward": reward,
        "next_obs": next_obs,
        "terminated": terminated,
        "truncated": truncated,
        "achieved": achieved,
        "tcp_speed": tcp_speed,
    }
    updates = {
        name: jax.lax.dynamic_update_index_in_dim(getattr(buf, name), jnp.asarray(value, jnp.float32), buf.cursor, 0)
        for name, value in row.items()
    }
    return buf.replace(**updates, cursor=(buf.cursor + 1) % buf.slots, filled=jnp.minimum(buf.filled + 1, buf.slots))


def sample(buf: ReplayBuffer, key, batch_size: int) -> dict[str, jax.Array]:
    """``batch_size`` transitions drawn uniformly with replacement from the written rows."""
    k_slot, k_env = jax.random.split(key)
    slot = jax.random.randint(k_slot, (batch_size,), 0, jnp.maximum(buf.filled, 1))
    env = jax.random.randint(k_env, (batch_size,), 0, buf.num_envs)
    batch = {name: getattr(buf, name)[slot, env] for name in FIELDS}
    batch["next_obs1"] = batch["next_obs"]  # the state after the first step (here the only one)
    return batch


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
    start, env = _window_starts(buf, key, batch_size, n)
    idx = (start[:, None] + jnp.arange(n)[None, :]) % buf.slots  # (batch, n)
    rows = lambda field: getattr(buf, field)[idx, env[:, None]]  # noqa: E731
    terminated = rows("terminated")
    return _n_step_batch(buf, start, env, idx, rows("reward"), terminated, jnp.maximum(terminated, rows("truncated")), gamma)


def _window_starts(buf: ReplayBuffer, key, batch_size: int, n: int):
    """Uniform (start slot, env) pairs of n-step windows that do not cross the write cursor."""
    k_slot, k_env = jax.random.split(key)
    windows = jnp.maximum(buf.filled - (n - 1), 1)
    oldest = (buf.cursor - buf.filled) % buf.slots
    start = (oldest + jax.random.randint(k_slot, (batch_size,), 0, windows)) % buf.slots
    env = jax.random.randint(k_env, (batch_size,), 0, buf.num_envs)
    return start, env


def _n_step_batch(buf, start, env, idx, rewards, terminated, ended, gamma, next_obs_shift=None):
    """The n-step batch of windows ``idx`` (batch, n) given each step's reward, terminal flag and
    episode-end flag; ``next_obs_shift`` is added to both observations (relabelled goals)."""
    reward, last_col, last_terminated, discount = n_step_return(rewards, terminated, ended[:, :-1], gamma, jnp)
    last = jnp.take_along_axis(idx, last_col, axis=1)[:, 0]
    observations = {
        "obs": buf.obs[start, env],
        "next_obs": buf.next_obs[last, env],
        "next_obs1": buf.next_obs[start, env],  # the observation after the window's first step (the smoothness term)
    }
    if next_obs_shift is not None:
        observations = {name: observations[name] + next_obs_shift for name in OBS_KEYS}
    return {**observations, "action": buf.action[start, env], "reward": reward, "terminated": last_terminated, "discount": discount}


def sample_hindsight(
    buf: ReplayBuffer,
    key,
    batch_size: int,
    n: int,
    gamma: float,
    fraction: float,
    horizon: int,
    pos_slice: slice,
    goal_terms,
    pos_scale: float = 1.0,
) -> dict[str, jax.Array]:
    """:func:`sample_n_step`'s windows, a ``fraction`` of them relabelled with a hindsight goal.

    A relabelled window's new goal is the TCP position ``achieved`` after a step ``k`` steps
    after the window's start, ``k`` uniform in [0, horizon) and cut to the step that ended the
    episode (the episode's final position) and to the newest row (the "future" strategy). In
    every step of the window the observations' goal offsets ``pos_slice`` (TCP minus goal [m],
    times ``pos_scale``) move to the new goal, and the reward becomes
    ``r - goal_terms(d_old, v) + goal_terms(d_new, v)`` with ``v`` the stored TCP speed, where
    ``goal_terms(dist, speed) -> (goal-dependent reward, success)`` is in the buffer's reward
    units (``ddpg_jax.envs.task.goal_terms`` times the reward scale). Success for the new goal
    terminates the window; the original episode's end still stops it (as a truncation unless the
    new goal was reached there), and a terminal step that was no success (the env's non-finite
    reset) keeps its reward and stays terminal. The other windows are :func:`sample_n_step`'s.
    """
    k_window, k_her, k_future = jax.random.split(key, 3)
    start, env = _window_starts(buf, k_window, batch_size, n)
    slots = buf.slots
    # The new goal: the achieved position of a later step of the same episode.
    future = (start[:, None] + jnp.arange(horizon)[None, :]) % slots  # (batch, horizon)
    f_ended = jnp.maximum(buf.terminated[future, env[:, None]], buf.truncated[future, env[:, None]]) > 0
    episode_end = jnp.where(jnp.any(f_ended, axis=1), jnp.argmax(f_ended, axis=1), horizon - 1)
    newest = (buf.cursor - 1 - start) % slots
    k = jnp.minimum(jax.random.randint(k_future, (batch_size,), 0, horizon), jnp.minimum(episode_end, newest))
    new_goal = buf.achieved[(start + k) % slots, env]  # (batch, 3)
    relabel = jax.random.uniform(k_her, (batch_size,)) < fraction

    idx = (start[:, None] + jnp.arange(n)[None, :]) % slots
    rows = lambda field: getattr(buf, field)[idx, env[:, None]]  # noqa: E731
    achieved, speed = rows("achieved"), rows("tcp_speed")  # (batch, n, 3), (batch, n)
    old_offset = rows("next_obs")[..., pos_slice] / pos_scale  # achieved - old goal [m]
    d_old = jnp.linalg.norm(old_offset, axis=-1)
    d_new = jnp.linalg.norm(achieved - new_goal[:, None], axis=-1)
    old_terms, old_success = goal_terms(d_old, speed)
    new_terms, new_success = goal_terms(d_new, speed)
    terminated, truncated = rows("terminated"), rows("truncated")
    # A terminal step that was no success is the env's non-finite reset (reward 0, terminal):
    # it stays as it was under any goal.
    broken = (terminated > 0) & ~old_success
    rel = relabel[:, None] & ~broken
    rewards = jnp.where(rel, rows("reward") - old_terms + new_terms, rows("reward"))
    new_terminated = jnp.where(rel, new_success.astype(jnp.float32), terminated)
    ended = jnp.maximum(new_terminated, jnp.maximum(terminated, truncated))
    # The old goal (constant over a fixed-goal episode) -> the new one, in every observation's offset.
    old_goal = achieved[:, 0] - old_offset[:, 0]
    shift = jnp.zeros((batch_size, buf.obs.shape[-1]), jnp.float32)
    shift = shift.at[:, pos_slice].set(jnp.where(relabel[:, None], (old_goal - new_goal) * pos_scale, 0.0))
    return _n_step_batch(buf, start, env, idx, rewards, new_terminated, ended, gamma, next_obs_shift=shift)


def shift_turns(batch: dict[str, jax.Array], key, probability: float, q_slice: slice, q_scale: float, low, high) -> dict[str, jax.Array]:
    """Re-express sampled states a whole turn away: joint angle ``q`` becomes ``q +- 2 pi``.

    A revolute joint whose range spans more than one turn (the UR5e's +-360 degrees) reaches every
    pose at two angles a turn apart, and nothing in the reach task tells them apart: the arm's
    kinematics and dynamics, the reward and every other part of the observation are periodic in
    each angle; only the servo's clip at the range's ends is not. Each joint of each sampled
    transition moves, with ``probability``, to the angle a turn away that lies in [low, high] (where
    there is one; otherwise it stays), in ``obs`` and ``next_obs`` (and ``next_obs1``) by the same amount, so a window's
    motion is unchanged. Actor and critic so learn one behaviour for both copies of each pose
    instead of learning each copy from its own data. [low, high] is the range the episodes' starts
    and goals come from (the joint's whole range unless ``--sample-fraction`` narrows it): a copy
    outside it would be a state the task never asks about. ``q_slice`` / ``q_scale`` locate the
    joint angles in the observation (observation = q * q_scale).
    """
    obs = batch["obs"]
    q = obs[..., q_slice] / q_scale
    turn = 2.0 * jnp.pi
    shift = jnp.where(q + turn <= high, turn, jnp.where(q - turn >= low, -turn, 0.0))
    flip = jax.random.uniform(key, q.shape) < probability
    delta = jnp.zeros_like(obs).at[..., q_slice].set(jnp.where(flip, shift * q_scale, 0.0))
    return {**batch, **{name: batch[name] + delta for name in OBS_KEYS if name in batch}}
