"""The trainer: jitted DDPG / TD3 over thousands of vectorised arms, one ``TrainingState`` carry.

``Trainer(config)`` builds the env, the learner and the jitted programs; ``Trainer.init()`` gives the
initial state and ``Trainer.train_chunk(state)`` runs ``chunk_steps`` env steps with their updates as
one jitted ``lax.scan`` (the state is donated). Several runs (``--seeds``, sweeps) train in one
program, vmapped over a leading run axis. The loop around it is :func:`ddpg_jax.training.loop.train`.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from ddpg_jax.envs import make_env, task
from ddpg_jax.learn import buffer, parallel
from ddpg_jax.learn.buffer import ReplayBuffer
from ddpg_jax.learn.config import LEARNER_PARAMS, RUN_PARAMS, TASK_PARAMS, TrainConfig, group_config, run_configs, task_weights
from ddpg_jax.learn.kinematic import KinematicModel
from ddpg_jax.learn.learner import UPDATE_PARAMS, Learner, LearnerState, soft_update, with_learning_rate
from ddpg_jax.model.robot import load_robot


@struct.dataclass
class TrainingState:
    """The whole training run as one pytree: the carry of the jitted loop and what a checkpoint holds.

    Several runs trained in one program (``--seeds``, sweeps) stack their states: every leaf gains
    a leading run axis."""

    learner: LearnerState
    buffer: ReplayBuffer
    env: Any  # batched EnvState
    noise: jax.Array  # (num_envs, action_size) OU noise state
    noise_scale: jax.Array  # (num_envs,) per-env noise factors
    key: jax.Array  # uint32[2] PRNG key
    env_steps: jax.Array  # () int32 env steps taken
    hparams: dict  # RUN_PARAMS -> () float32: this run's values of the fields runs of one program may vary
    policy: Any = None  # the averaged actor (learner layout) with --policy-ema > 0; None = the actor itself


CHUNK_METRICS = (
    "reward",
    "dist",
    "episodes",
    "episode_return",
    "success_rate",
    "nonfinite",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "noise_std",
    "updates",
)


def hparams_of(config: TrainConfig) -> dict[str, jax.Array]:
    """A run's ``TrainingState.hparams``: its RUN_PARAMS values as float32 scalars (the task's as its
    training task has them: ``env_config``, where ``--task`` sets fields such as the pose task's
    orientation weight)."""
    env = config.env_config()
    return {name: jnp.asarray(float(getattr(env, name) if name in TASK_PARAMS else config.get(name)), jnp.float32) for name in RUN_PARAMS}


class Trainer:
    """The compiled pieces of a run: env, learner, ``init`` and the jitted ``train_chunk``.

    ``runs`` (or ``config.seeds`` > 1): several runs trained in one program, ``jax.vmap``-ed over a
    leading run axis of the whole ``TrainingState``; they may differ in :data:`RUN_PARAMS` and share
    the schedule (env steps, warm-up, update cadence), so "update or not" stays one real branch.
    """

    def __init__(self, config: TrainConfig, runs: Sequence[TrainConfig] | None = None):
        if runs is None and config.seeds > 1:
            runs = run_configs(config.resolved())
        self.runs = None if runs is None else [r.resolved().validate() for r in runs]
        if self.runs is not None:
            config = group_config(self.runs)
        self.config = config = config.resolved().validate()
        self.num_runs = None if self.runs is None else len(self.runs)
        self.env_config = config.env_config()
        self.env = make_env_for(config, self.env_config)
        self.learner = make_learner(config, self.env.robot)
        self.train_chunk = jax.jit(self.chunk_fn(), donate_argnums=0)
        self.init_program = jax.jit(self.init_runs if self.runs is not None else self.init_one)
        """The jitted initial state from :meth:`run_keys` (sharded over the mesh with several devices)."""
        # Several devices: the same chunk, shard_mapped over a 1-D mesh (ddpg_jax/learn/parallel.py).
        self.devices = parallel.resolve_devices(config.devices)
        self.mesh = parallel.make_mesh(self.devices)
        self.state_shardings = None  # one device: wherever jit puts the state
        if self.mesh is not None:
            self.state_shardings = parallel.state_shardings(self)
            self.train_chunk = parallel.sharded_chunk(self)
            self.init_program = parallel.sharded_init(self, self.init_program)

    # ------------------------------------------------------------------ runs
    def _per_run(self, fn, in_axes=0):
        """``fn`` over the run axis (vmapped) when several runs train at once; ``fn`` itself otherwise."""
        return fn if self.runs is None else jax.vmap(fn, in_axes=in_axes)

    def _shared(self, x):
        """A schedule value all runs share (equal along the run axis): run 0's."""
        return x if self.runs is None else x[0]

    def run_keys(self, seed: int | None = None):
        """The PRNG key of each run: ``PRNGKey(seed)`` (stacked over the runs' own seeds)."""
        if self.runs is None:
            return jax.random.PRNGKey(self.config.seed if seed is None else seed)
        return jnp.stack([jax.random.PRNGKey(r.seed) for r in self.runs])

    # ------------------------------------------------------------------ init
    def init(self, seed: int | None = None) -> TrainingState:
        """The initial state (one jitted program, so the persistent compilation cache serves it)."""
        return self.init_program(self.run_keys(seed))

    def init_runs(self, keys) -> TrainingState:
        """The stacked initial state of the runs: :meth:`init_one` vmapped over their keys and parameters."""
        hparams = jax.tree.map(lambda *x: jnp.stack(x), *[hparams_of(r) for r in self.runs])
        return jax.vmap(self.init_one)(keys, hparams)

    def init_one(self, key, hparams=None) -> TrainingState:
        """One run's initial state (pure): reset envs, fresh learner, empty replay buffer."""
        cfg = self.config
        hp = hparams_of(cfg) if hparams is None else hparams
        key, k_learner, k_env, k_scale = jax.random.split(key, 4)
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, cfg.num_envs))
        learner = self.learner.init(k_learner)
        learner = learner.replace(
            actor_opt=with_learning_rate(learner.actor_opt, hp["actor_lr"]),
            critic_opt=with_learning_rate(learner.critic_opt, hp["critic_lr"]),
        )
        state = TrainingState(
            learner=learner,
            buffer=buffer.init(cfg.buffer_size, cfg.num_envs, self.env.observation_size, self.env.action_size),
            env=env_state,
            noise=jnp.zeros((cfg.num_envs, self.env.action_size), jnp.float32),
            noise_scale=self._draw_scales(k_scale, hp),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            hparams=hp,
        )
        if cfg.policy_ema > 0:
            state = state.replace(policy=jax.tree.map(jnp.copy, state.learner.actor))
        # Targets start equal to the online params; the jitted init returns every leaf in its own
        # buffer, as donating the state to train_chunk requires.
        return state

    def _draw_scales(self, key, hp=None, num_envs: int | None = None):
        """(num_envs,) per-env noise factors (default: all the run's envs; a device draws its own)."""
        cfg = self.config
        hp = hparams_of(cfg) if hp is None else hp
        num_envs = cfg.num_envs if num_envs is None else num_envs
        if not cfg.per_env_noise:
            return jnp.ones((num_envs,), jnp.float32)
        return jax.random.uniform(key, (num_envs,), jnp.float32, hp["per_env_noise_min"], 1.0)

    # ------------------------------------------------------------------ schedule
    def noise_std(self, env_steps, hp=None):
        """Exploration std after ``env_steps``: linear from noise_start to noise_end, then flat."""
        hp = hparams_of(self.config) if hp is None else hp
        decay_steps = jnp.maximum(1.0, hp["noise_decay_fraction"] * self.config.env_steps)
        frac = jnp.clip(env_steps.astype(jnp.float32) / decay_steps, 0.0, 1.0)
        return hp["noise_start"] + (hp["noise_end"] - hp["noise_start"]) * frac

    def policy_weight(self, env_steps, hp=None):
        """The newest actor's weight in the deployed policy after env step ``env_steps`` (1-based):
        1 during the warm-up (the actor does not change), then ``max(policy_ema, 1 / k)`` at the
        k-th env step of learning: a running mean of the actors until it reaches ``policy_ema``."""
        hp = hparams_of(self.config) if hp is None else hp
        k = (env_steps - self.config.warmup_env_steps).astype(jnp.float32)
        # policy_ema 0 (a run of a program whose other runs average): the actor itself, weight 1.
        return jnp.where((k >= 1) & (hp["policy_ema"] > 0), jnp.maximum(hp["policy_ema"], 1.0 / jnp.maximum(k, 1.0)), 1.0)

    def policy_actor(self, ts: TrainingState):
        """The actor params (learner layout) of the policy that leaves training: the average with
        ``policy_ema > 0``, else the actor itself (stacked over the runs when several train)."""
        return ts.learner.actor if ts.policy is None else ts.policy

    def plain_actor(self, ts: TrainingState):
        """The plain document-layout params of the policy that leaves training (:meth:`policy_actor`,
        each run's input scale folded in): what checkpoints save as ``actor`` and the export writes."""
        return self._per_run(lambda actor, hp: self.learner.plain_actor_params(actor, self.learner_hp(hp)))(
            self.policy_actor(ts), ts.hparams
        )

    def task_weights(self, hp):
        """The reward fields of a run's hparams, as ``ReachEnv.step`` takes them (switched-on terms only)."""
        return task_weights(self.env_config, hp)

    def learner_hp(self, hp):
        """The update's values of a run's hparams (``Learner.update``'s ``hp``)."""
        return learner_hparams(self.learner, hp)

    # ------------------------------------------------------------------ the chunk program
    def chunk_fn(self, axis_name: str | None = None, batch_size: int | None = None):
        """The pure chunk program ``ts -> (ts, metrics)``: ``chunk_steps`` env steps with their updates.

        ``axis_name``: the mesh axis of a per-device program (``parallel.sharded_chunk``): each device
        steps its share of the envs, samples ``batch_size`` (its share of the batch) from its own
        replay rows, averages the gradients over the axis and combines the metrics by
        :data:`STEP_REDUCTIONS`. None: the one-device program."""
        batch_size = self.config.batch_size if batch_size is None else batch_size

        def step(ts, _):
            return self._env_step(ts, axis_name, batch_size)

        def chunk(ts):
            ts, per_step = jax.lax.scan(step, ts, None, length=self.config.chunk_steps)
            # One run's chunk metrics from its (chunk_steps,) per-step values; several runs: each its own.
            return ts, self._per_run(chunk_metrics, in_axes=(1, 0))(per_step, ts.learner.updates)

        return chunk

    def _env_step(self, ts: TrainingState, axis_name, batch_size):
        ts, step_metrics, k_update = self._per_run(functools.partial(self._collect, axis_name=axis_name))(ts)
        # Learning starts after the warm-up (minibatches are drawn with replacement, so a batch may
        # exceed the rows written so far) once an n-step window fits in the buffer. All runs share
        # the schedule, so this is one branch for all of them, not a select of both.
        cfg = self.config
        env_steps = self._shared(ts.env_steps)
        learn = (env_steps > cfg.warmup_env_steps) & (env_steps % cfg.update_every == 0) & (self._shared(ts.buffer.filled) >= cfg.n_step)
        updates = functools.partial(self._updates, axis_name=axis_name, batch_size=batch_size)
        learner, lmetrics = jax.lax.cond(
            learn, self._per_run(updates), self._per_run(self._no_updates), ts.learner, ts.buffer, k_update, ts.hparams
        )
        ts = ts.replace(learner=learner)
        if ts.policy is not None:
            average = lambda policy, actor, steps, hp: soft_update(policy, actor, self.policy_weight(steps, hp))  # noqa: E731
            ts = ts.replace(policy=self._per_run(average)(ts.policy, learner.actor, ts.env_steps, ts.hparams))
        learned = learn.astype(jnp.float32)
        step_metrics = {**step_metrics, "learned": learned if self.runs is None else jnp.full((self.num_runs,), learned), **lmetrics}
        if axis_name is not None:  # per-device sums and means -> those of all envs
            step_metrics = parallel.reduce_over_devices(step_metrics, STEP_REDUCTIONS, axis_name)
        return ts, step_metrics

    def _collect(self, ts: TrainingState, axis_name=None):
        """One run's env step: act with exploration noise, step the envs, store the transitions."""
        cfg, hp = self.config, ts.hparams
        key, k_noise, k_warm, k_scale, k_update = jax.random.split(ts.key, 5)
        # On several devices each draws its own noise and minibatches; the carried key stays replicated.
        k_noise, k_warm, k_scale, k_update = parallel.device_keys((k_noise, k_warm, k_scale, k_update), axis_name)
        obs = ts.env.obs
        with jax.named_scope("noise"):  # named scopes label the profile (benchmarks/profile_train.py), nothing else
            std = self.noise_std(ts.env_steps, hp)
            eps = jax.random.normal(k_noise, ts.noise.shape)
            if cfg.noise_type == "ou":
                noise = ts.noise - cfg.ou_theta * ts.noise + std * eps
            else:
                noise = std * eps
        with jax.named_scope("act"):
            action = self.learner.policy(ts.learner.actor, obs, self.learner_hp(hp)) + noise * ts.noise_scale[:, None]
            warm = ts.env_steps < cfg.warmup_env_steps
            random_action = jax.random.uniform(k_warm, action.shape, jnp.float32, -1.0, 1.0)
            action = jnp.clip(jnp.where(warm, random_action, action), -1.0, 1.0)

        weights = self.task_weights(hp)
        env_state = jax.vmap(lambda s, a: self.env.step(s, a, weights))(ts.env, action)
        done = (env_state.terminated + env_state.truncated) > 0
        with jax.named_scope("buffer_insert"):
            buf = buffer.insert(
                ts.buffer,
                obs,
                action,
                hp["reward_scale"] * env_state.reward,
                env_state.info["final_obs"],
                env_state.terminated,
                env_state.truncated,
                env_state.info["achieved"],
                env_state.metrics["tcp_speed"],
            )
        noise = jnp.where(done[:, None], 0.0, noise)
        noise_scale = jnp.where(done, self._draw_scales(k_scale, hp, ts.noise_scale.shape[0]), ts.noise_scale)
        ts = ts.replace(env=env_state, buffer=buf, noise=noise, noise_scale=noise_scale, key=key, env_steps=ts.env_steps + 1)

        m = env_state.metrics
        step_metrics = {
            "reward": jnp.mean(env_state.reward),
            "dist": jnp.mean(m["dist"]),
            "episodes": jnp.sum(m["episode_done"]),
            "episode_return_sum": jnp.sum(m["episode_return"]),
            "episode_success_sum": jnp.sum(m["episode_success"]),
            "nonfinite": jnp.sum(m["nonfinite"]),
            "noise_std": std,
        }
        return ts, step_metrics, k_update

    def _updates(self, learner: LearnerState, buf, key, hp, axis_name=None, batch_size=None):
        lhp = self.learner_hp(hp)

        def one(carry, k):
            k_batch, k_target = jax.random.split(k)
            with jax.named_scope("sample"):
                batch = self.sample(buf, k_batch, hp, batch_size)
            return self.learner.update(carry, batch, k_target, axis_name=axis_name, hp=lhp)

        learner, metrics = jax.lax.scan(one, learner, jax.random.split(key, self.config.updates_per_event))
        return learner, {
            "critic_loss": jnp.mean(metrics["critic_loss"]),
            "actor_loss": jnp.nanmean(metrics["actor_loss"]),
            "q_mean": jnp.mean(metrics["q_mean"]),
        }

    def sample(self, buf, key, hp=None, batch_size: int | None = None):
        """One minibatch: 1-step, n-step, or n-step with hindsight goals; then, with
        ``turn_augmentation``, joint angles re-expressed a whole turn away (:func:`buffer.shift_turns`)."""
        hp = hparams_of(self.config) if hp is None else hp
        if self.config.turn_augmentation > 0:
            key, k_turns = jax.random.split(key)
            q_slice, q_scale = task.obs_slice("q")
            low, high = task.sample_range(self.env.q_min, self.env.q_max, self.env_config)
            return buffer.shift_turns(
                self._sample(buf, key, hp, batch_size), k_turns, self.config.turn_augmentation, q_slice, q_scale, low, high
            )
        return self._sample(buf, key, hp, batch_size)

    def _sample(self, buf, key, hp=None, batch_size: int | None = None):
        cfg = self.config
        hp = hparams_of(cfg) if hp is None else hp
        batch_size = cfg.batch_size if batch_size is None else batch_size
        if cfg.hindsight_fraction > 0:
            pos_slice, pos_scale = task.obs_slice("tcp_pos_error")
            reach = self.env.reach
            env_cfg = dataclasses.replace(self.env_config, **self.task_weights(hp))

            def goal_terms(dist, speed):
                terms, success = task.goal_terms(dist, speed, reach, env_cfg, jnp)
                return hp["reward_scale"] * terms, success

            return buffer.sample_hindsight(
                buf,
                key,
                batch_size,
                cfg.n_step,
                hp["gamma"],
                cfg.hindsight_fraction,
                cfg.hindsight_window,
                pos_slice,
                goal_terms,
                pos_scale,
            )
        if cfg.n_step == 1:
            return buffer.sample(buf, key, batch_size)
        return buffer.sample_n_step(buf, key, batch_size, cfg.n_step, hp["gamma"])

    def _no_updates(self, learner, buf, key, hp):
        nan = jnp.full((), jnp.nan, jnp.float32)
        return learner, {"critic_loss": nan, "actor_loss": nan, "q_mean": nan}


STEP_REDUCTIONS = {
    "reward": "mean",
    "dist": "mean",  # means over equal-sized env shards: the mean of the means
    "episodes": "sum",
    "episode_return_sum": "sum",
    "episode_success_sum": "sum",
    "nonfinite": "sum",
    "noise_std": "same",
    "learned": "same",
    "critic_loss": "same",
    "actor_loss": "same",
    "q_mean": "same",  # equal on every device
}
"""How each per-step metric of a per-device program combines over the devices."""


def chunk_metrics(per_step: dict, updates) -> dict:
    """A chunk's logged figures (:data:`CHUNK_METRICS`) from one run's per-step metrics."""
    episodes = jnp.sum(per_step["episodes"])
    safe = jnp.maximum(episodes, 1.0)
    learned = per_step["learned"] > 0

    def masked_mean(x):
        return jnp.sum(jnp.where(learned & jnp.isfinite(x), x, 0.0)) / jnp.maximum(jnp.sum(learned & jnp.isfinite(x)), 1)

    return {
        "reward": jnp.mean(per_step["reward"]),
        "dist": jnp.mean(per_step["dist"]),
        "episodes": episodes,
        "episode_return": jnp.where(episodes > 0, jnp.sum(per_step["episode_return_sum"]) / safe, jnp.nan),
        "success_rate": jnp.where(episodes > 0, jnp.sum(per_step["episode_success_sum"]) / safe, jnp.nan),
        "nonfinite": jnp.sum(per_step["nonfinite"]),
        "critic_loss": jnp.where(jnp.any(learned), masked_mean(per_step["critic_loss"]), jnp.nan),
        "actor_loss": jnp.where(jnp.any(learned), masked_mean(per_step["actor_loss"]), jnp.nan),
        "q_mean": jnp.where(jnp.any(learned), masked_mean(per_step["q_mean"]), jnp.nan),
        "noise_std": per_step["noise_std"][-1],
        "updates": updates,
    }


def make_learner(config: TrainConfig, robot=None) -> Learner:
    """The learner (networks, optimisers, update) of a config; with a kinematic term on, its
    :class:`KinematicModel` of ``robot`` (None: the config's robot, loaded)."""
    q_slice, q_scale = task.obs_slice("q")
    model = None
    if Learner.uses_model(config.learner):
        robot = robot if robot is not None else load_robot(config.robot)
        model = KinematicModel(robot, config.env_config(), config.learner.kin_guide_shape, config.learner.kin_eps)
    return Learner(
        config.learner,
        task.OBS_SIZE,
        task.ACTION_SIZE,
        config.hidden,
        config.critic_layer_norm,
        critic_hidden=config.critic_hidden or None,
        critic_joint_angles=(q_slice.start, q_slice.stop, 1.0 / q_scale) if config.critic_joint_features else None,
        input_scale=network_input_scale(config.pos_error_gain),
        model=model,
    )


def learner_hparams(learner: Learner, hp: dict) -> dict:
    """The update's values (``Learner.update``'s ``hp``) of a run's ``TrainingState.hparams``."""
    out = {name: hp[name] for name in LEARNER_PARAMS if name in UPDATE_PARAMS}
    if learner.input_scale is not None:
        out["input_scale"] = input_scale_array(hp["pos_error_gain"])
    if learner.model is not None:  # the kinematic terms' task: the run's own weights and reward scale
        out["model"] = {**task_weights(learner.model.config, hp), "reward_scale": hp["reward_scale"]}
    return out


def make_env_for(config: TrainConfig, env_config=None):
    """The training env of a config (auto-reset on)."""

    env_config = env_config if env_config is not None else config.env_config()
    if Path(config.robot).suffix == ".toml":
        return make_env(config.robot, backend=config.backend, task=config.task, config=env_config)
    return make_env(f"{config.robot}-{config.task}", backend=config.backend, config=env_config)


def network_input_scale(pos_error_gain: float) -> tuple[float, ...] | None:
    """Per-feature factors of the networks' input: ``pos_error_gain`` on the TCP position error,
    1 elsewhere (None when the gain is 1)."""
    if pos_error_gain == 1.0:
        return None
    scale = [1.0] * task.OBS_SIZE
    pos = task.obs_slice("tcp_pos_error")[0]
    scale[pos] = [float(pos_error_gain)] * (pos.stop - pos.start)
    return tuple(scale)


def input_scale_array(pos_error_gain):
    """:func:`network_input_scale` of a (traced) gain, as a float32 array."""
    pos = task.obs_slice("tcp_pos_error")[0]
    mask = jnp.zeros((task.OBS_SIZE,), bool).at[pos].set(True)
    return jnp.where(mask, jnp.asarray(pos_error_gain, jnp.float32), jnp.float32(1.0))


__all__ = ["TrainingState", "Trainer", "hparams_of", "make_env_for", "make_learner", "learner_hparams", "network_input_scale"]
