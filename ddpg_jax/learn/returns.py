"""n-step returns of sampled windows, over an array namespace ``xp`` (``numpy`` or ``jax.numpy``).

One definition for the training run's device replay (:func:`ddpg_jax.learn.buffer.sample_n_step`, windows
of one env's consecutive slots) and the online learner's host replay
(:class:`ddpg_jax.deploy.online.HostReplay`, chains of single transitions): each finds its windows in its
own layout and hands the windows' rewards and flags here.
"""

from __future__ import annotations

from typing import Any


def n_step_return(rewards, terminated, cut, gamma: float, xp) -> tuple[Any, Any, Any, Any]:
    """Sum a window's rewards up to and including the first step that ends it.

    ``rewards``, ``terminated``: ``(..., n)`` per step of each window; ``cut``: ``(..., n - 1)``,
    nonzero where the window stops after step ``i`` (its episode ended there, or the next stored
    step does not continue it). Returns ``(reward, last, last_terminated, discount)``:
    ``reward = sum_i gamma^i r_i`` over the ``m`` steps that count, ``last`` the index of the last
    of them (``(..., 1)``, for ``take_along_axis``), its terminal flag, and ``discount = gamma^m
    (1 - terminated of that step)``: the TD target is ``reward + discount * Q'(next_obs of last)``.
    """
    lead = rewards.shape[:-1]
    # Step i counts while no earlier step of the window cut it off.
    alive = xp.cumprod(xp.concatenate([xp.ones(lead + (1,), xp.float32), 1.0 - cut.astype(xp.float32)], axis=-1), axis=-1)
    powers = gamma ** xp.arange(rewards.shape[-1], dtype=xp.float32)
    m = xp.sum(alive, axis=-1).astype(xp.int32)  # rewards summed, in [1, n]
    last = (m - 1)[..., None]
    last_terminated = xp.take_along_axis(terminated, last, axis=-1)[..., 0]
    reward = xp.sum(alive * powers * rewards, axis=-1)
    discount = gamma ** m.astype(xp.float32) * (1.0 - last_terminated)
    return reward, last, last_terminated, discount
