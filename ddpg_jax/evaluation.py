"""Evaluation with the project's semantics: deterministic policy, fixed seed, fixed horizon.

Every evaluator uses :func:`ddpg_jax.envs.task.episode_metrics` on the per-step distances, over the
same start/goal pairs (:func:`eval_set`), on MJX / the kinematic twin (jitted, batched) or on the
C MuJoCo twin (CPU, numpy).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.envs import task

SUMMARY_KEYS = ("success_rate", "final_err", "avg_err", "final_rot_err", "first_reach_step", "hold_fraction", "jitter",
                "reached_rate", "left_rate", "near_miss_rate", "final_err_median", "final_err_p90")
"""The figures of :func:`summarize` that tables print (``scripts/evaluate.py``, the quickstart notebook)."""


def eval_set(env, num_episodes: int, seed: int):
    """(keys, q0, goal_q): ``num_episodes`` start/goal pairs drawn with the env's sampling rule."""
    keys = jax.random.split(jax.random.PRNGKey(seed), num_episodes)
    q0, goal_q = jax.jit(jax.vmap(env.sample_start_goal))(keys)
    return keys, q0, goal_q


NEAR_MISS_RADIUS = 0.05
"""A miss that ends within this distance of the goal [m] counts as a near miss in :func:`summarize`."""


def summarize(per_episode: dict) -> dict:
    """Means over episodes of the per-episode metrics (``success`` becomes ``success_rate``), and
    where the misses lie: ``reached_rate`` (ever within the success radius), ``left_rate`` (reached
    it, outside at the end), ``near_miss_rate`` (a miss that ends within ``NEAR_MISS_RADIUS``) and
    the median and 90th percentile of ``final_err``."""
    out = {k: float(np.mean(np.asarray(v))) for k, v in per_episode.items() if k != "success"}
    success = np.asarray(per_episode["success"]) > 0
    out["success_rate"] = float(np.mean(success))
    out["episodes"] = int(success.shape[0])
    if "hold_fraction" in per_episode:  # the first step inside counts as held, so > 0 <=> reached
        reached = np.asarray(per_episode["hold_fraction"]) > 0
        out["reached_rate"] = float(np.mean(reached))
        out["left_rate"] = float(np.mean(reached & ~success))
    if "final_err" in per_episode:
        final = np.asarray(per_episode["final_err"], np.float64)
        out["near_miss_rate"] = float(np.mean(~success & (final < NEAR_MISS_RADIUS)))
        out["final_err_median"] = float(np.median(final))
        out["final_err_p90"] = float(np.percentile(final, 90))
    return out


def _jitter(actions, xp):
    """Mean over steps of the sum over joints of |a_t - a_{t-1}|; actions (..., T, 6)."""
    return xp.mean(xp.sum(xp.abs(xp.diff(actions, axis=-2)), axis=-1), axis=-1)


def make_jax_evaluator(env, policy: Callable, num_episodes: int, seed: int):
    """A jitted ``evaluate(params) -> per-episode metrics`` on a JAX env (MJX or kinematic).

    ``env`` must use the evaluation semantics (``terminate_on_success=False``, no auto-reset);
    ``policy(params, obs) -> action`` is the deterministic actor.
    """
    if env.config.terminate_on_success or env.autoreset:
        raise ValueError("evaluation needs an env with terminate_on_success=False and autoreset=False")
    keys, q0, goal_q = eval_set(env, num_episodes, seed)
    horizon = env.config.horizon

    @jax.jit
    def evaluate(params):
        state = jax.vmap(env.reset_to)(keys, q0, goal_q)

        def body(s, _):
            action = jnp.clip(policy(params, s.obs), -1.0, 1.0)
            s = jax.vmap(env.step)(s, action)
            return s, (s.metrics["dist"], s.metrics["rot_err"], action)

        _, (dist, rot_err, actions) = jax.lax.scan(body, state, None, length=horizon)
        metrics = task.episode_metrics(dist.T, rot_err.T, env.config.success_radius, jnp)
        metrics["jitter"] = _jitter(jnp.swapaxes(actions, 0, 1), jnp)
        return metrics

    return evaluate


def evaluate_cpu(robot, env_config, policy_batch: Callable[[np.ndarray], np.ndarray], q0, goal_q) -> dict:
    """The same evaluation on the C MuJoCo twin: one ``CpuReachEnv`` per episode, stepped in lockstep.

    ``policy_batch(obs (N, 24)) -> actions (N, 6)`` is called once per control step for all episodes.
    """
    from ddpg_jax.envs.cpu import CpuReachEnv

    cfg = dataclasses.replace(env_config, terminate_on_success=False)
    q0, goal_q = np.asarray(q0, np.float64), np.asarray(goal_q, np.float64)
    envs = [CpuReachEnv(robot, cfg) for _ in range(len(q0))]
    obs = np.stack([e.reset_to(q, g) for e, q, g in zip(envs, q0, goal_q)])
    dist = np.zeros((len(envs), cfg.horizon))
    rot = np.zeros_like(dist)
    actions = np.zeros((len(envs), cfg.horizon, task.ACTION_SIZE))
    for t in range(cfg.horizon):
        act = np.clip(np.asarray(policy_batch(obs.astype(np.float32)), np.float64), -1.0, 1.0)
        actions[:, t] = act
        for i, env in enumerate(envs):
            obs[i], _, _, _, info = env.step(act[i])
            dist[i, t], rot[i, t] = info["dist"], info["rot_err"]
    metrics = task.episode_metrics(dist, rot, cfg.success_radius, np)
    metrics["jitter"] = _jitter(actions, np)
    return metrics
