"""DDPG and TD3 losses and updates, pure functions over explicit parameters.

DDPG: y = r + gamma (1 - terminated) Q'(s', mu'(s')); critic loss mean (Q(s, a) - y)^2;
actor loss -mean Q(s, mu(s)); soft target update after every update.
TD3: target policy smoothing (clipped Gaussian noise on mu'(s')), clipped double Q
(min of two target critics), the actor and targets updated every ``policy_delay`` critic updates.
Distributional critic (``critic_atoms`` N > 0, C51, Bellemare et al. 2017): each critic gives a
categorical distribution over N returns evenly spaced on [v_min, v_max]; Q is its mean; the target
is the target critic's distribution at (s', mu'(s')) (TD3: the critic with the smaller mean)
moved to r + discount z and projected back onto the atoms; the critic loss is the cross-entropy.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ddpg_jax.core import checks
from ddpg_jax.learn.networks import Actor, Critic, fold_input_scale

ALGOS = ("ddpg", "td3")
GUIDE_SHAPES = ("log", "kernel")
"""The kinematic guide's penalty shapes (:class:`ddpg_jax.learn.kinematic.KinematicModel`)."""
KIN_TERMS = ("kin_guide", "kin_guide_kernel", "kin_value")
"""The weights of the actor-loss terms through the arm's kinematics (any on: the learner needs the model)."""


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """The update's hyper-parameters; the defaults are the source document's table (``--preset document``
    also updates the actor every second critic update, as its section 3.3 does)."""

    algo: str = "ddpg"
    """ddpg or td3."""
    gamma: float = 0.99
    """Discount factor, in (0, 1)."""
    tau: float = 0.005
    """Soft target update rate, in (0, 1]."""
    actor_lr: float = 1e-4
    """Actor Adam learning rate."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate."""
    max_grad_norm: float = 0.0
    """Global gradient-norm clip (0 = off)."""
    policy_delay: int = 1
    """Critic updates per actor update."""
    target_noise: float = 0.2
    """TD3 target smoothing noise std."""
    target_noise_clip: float = 0.5
    """TD3 target smoothing noise clip."""
    preactivation_penalty: float = 0.0
    """Actor-loss weight on saturated tanh."""
    smoothness_penalty: float = 0.0
    """Actor-loss weight on smoothness."""
    critic_atoms: int = 0
    """Atoms of a C51 critic (0 = a scalar Q)."""
    critic_v_min: float = -500.0
    """Lowest atom of --critic-atoms."""
    critic_v_max: float = 100.0
    """Highest atom of --critic-atoms."""
    kin_guide: float = 0.0
    """Actor-loss weight on the kinematic guide."""
    kin_value: float = 0.0
    """Share of the one-step kinematic value."""
    kin_guide_shape: str = "log"
    """Kinematic guide's shape: log or kernel."""
    kin_guide_kernel: float = 0.0
    """Actor-loss weight on a kernel-shaped kinematic guide."""
    kin_eps: float = 1e-3
    """Kinematic guide: log(d + eps), eps [m]."""

    def validate(self) -> "LearnerConfig":
        """Raise ValueError naming the bad flag and what is allowed; return self."""

        def bad(field, allowed):  # the flag's name and what is allowed (ddpg_jax.core.checks.FLAG)
            checks.fail(self, field, allowed)

        if self.algo not in ALGOS:
            bad("algo", f"one of {list(ALGOS)}")
        if not 0.0 < self.gamma < 1.0:
            bad("gamma", "a number in (0, 1)")
        if not 0.0 < self.tau <= 1.0:
            bad("tau", "a number in (0, 1]")
        for field in ("actor_lr", "critic_lr"):
            if not getattr(self, field) > 0:
                bad(field, "a positive number")
        if not self.max_grad_norm >= 0:
            bad("max_grad_norm", "a number >= 0 (0 = no clipping)")
        if not checks.is_int(self.policy_delay) or self.policy_delay <= 0:
            bad("policy_delay", "a positive integer")
        for field in ("target_noise", "target_noise_clip", "preactivation_penalty"):
            if not getattr(self, field) >= 0:
                bad(field, "a number >= 0")
        if not self.smoothness_penalty >= 0:
            bad("smoothness_penalty", "a number >= 0 (0 = off)")
        if self.critic_atoms != 0 and not (checks.is_int(self.critic_atoms) and self.critic_atoms >= 2):
            bad("critic_atoms", "0 (a scalar critic) or an integer >= 2")
        if not (math.isfinite(self.kin_guide) and self.kin_guide >= 0):
            bad("kin_guide", "a number >= 0 (0 = off)")
        if not 0.0 <= self.kin_value <= 1.0:
            bad("kin_value", "a number in [0, 1] (0 = off, 1 = the one-step value alone)")
        if not (math.isfinite(self.kin_guide_kernel) and self.kin_guide_kernel >= 0):
            bad("kin_guide_kernel", "a number >= 0 (0 = off)")
        if self.kin_guide_shape not in GUIDE_SHAPES:
            bad("kin_guide_shape", f"one of {list(GUIDE_SHAPES)}")
        if not (math.isfinite(self.kin_eps) and self.kin_eps > 0):
            bad("kin_eps", "a positive length [m]")
        if not (math.isfinite(self.critic_v_min) and math.isfinite(self.critic_v_max) and self.critic_v_min < self.critic_v_max):
            bad("critic_v_min", f"a finite number below --critic-v-max={self.critic_v_max!r}")
        return self


@struct.dataclass
class LearnerState:
    actor: Any  # actor params
    critic: Any  # critic params (num_critics stacked)
    target_actor: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any
    updates: jax.Array  # () int32 critic updates done


UPDATE_PARAMS = (
    "gamma",
    "tau",
    "target_noise",
    "target_noise_clip",
    "preactivation_penalty",
    "smoothness_penalty",
    "kin_guide",
    "kin_guide_kernel",
    "kin_value",
    "input_scale",
)
"""The values an update may take per call (``hp``) instead of from the config: the runs of one
vmapped program may differ in them. The learning rates live in the optimiser states instead."""


def make_optimizer(lr: float, max_grad_norm: float) -> optax.GradientTransformation:
    """Adam (after a global-norm clip when ``max_grad_norm`` > 0) whose learning rate is part of
    its state (``opt_state.hyperparams["learning_rate"]``), so vmapped runs may differ in it."""

    def build(learning_rate):
        adam = optax.adam(learning_rate)
        return optax.chain(optax.clip_by_global_norm(max_grad_norm), adam) if max_grad_norm > 0 else adam

    return optax.inject_hyperparams(build)(learning_rate=lr)


def with_learning_rate(opt_state, lr):
    """``opt_state`` of :func:`make_optimizer` with its learning rate set to ``lr``."""
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": jnp.asarray(lr, jnp.float32)})


class Learner:
    """Networks, optimisers and the update of DDPG / TD3."""

    def __init__(
        self,
        config: LearnerConfig,
        obs_size: int,
        action_size: int,
        hidden=(256, 256),
        critic_layer_norm: bool = False,
        critic_hidden=None,
        critic_joint_angles: tuple[int, int, float] | None = None,
        input_scale: tuple[float, ...] | None = None,
        model=None,
    ):
        """``hidden``: the actor's widths (and the critic's unless ``critic_hidden`` is given);
        ``critic_joint_angles``: see :class:`ddpg_jax.learn.networks.Critic`; ``input_scale``: per-feature
        factors both networks apply to the observation (None: none); ``model``: the
        :class:`~ddpg_jax.learn.kinematic.KinematicModel` of the ``kin_guide`` / ``kin_value`` terms
        (needed when either is on, unused otherwise). The actor that leaves
        training (checkpoint item ``actor``, export) is :meth:`plain_actor_params`, on the plain observation."""
        self.config = config.validate()
        self.model = model if self.uses_model(config) else None
        if self.uses_model(config) and model is None:
            raise ValueError(
                "kin_guide / kin_guide_kernel / kin_value need the kinematic model of the arm (Learner(..., model=KinematicModel(robot, task)))"
            )
        self.obs_size, self.action_size = obs_size, action_size
        self.input_scale = None if input_scale is None else tuple(float(x) for x in input_scale)
        # Both networks see obs * input_scale (applied here, so a vmapped run may carry its own scale in ``hp``).
        self.actor = self.plain_actor = Actor(action_size=action_size, hidden=tuple(hidden))
        self.critic = Critic(
            hidden=tuple(critic_hidden or hidden),
            num_critics=2 if config.algo == "td3" else 1,
            layer_norm=critic_layer_norm,
            joint_angles=critic_joint_angles,
            num_atoms=config.critic_atoms,
        )
        self.support = (np.linspace(config.critic_v_min, config.critic_v_max, config.critic_atoms, dtype=np.float32)
                        if config.critic_atoms else None)  # fmt: skip
        self.actor_tx = make_optimizer(config.actor_lr, config.max_grad_norm)
        self.critic_tx = make_optimizer(config.critic_lr, config.max_grad_norm)

    @staticmethod
    def uses_model(config: LearnerConfig) -> bool:
        """Whether the actor's loss has a kinematic term (``kin_guide``, ``kin_guide_kernel`` or ``kin_value`` on)."""
        return any(getattr(config, term) for term in KIN_TERMS)

    def init(self, key) -> LearnerState:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size), jnp.float32)
        act = jnp.zeros((1, self.action_size), jnp.float32)
        actor = self.actor.init(k_actor, obs)["params"]
        critic = self.critic.init(k_critic, obs, act)["params"]
        return LearnerState(
            actor=actor,
            critic=critic,
            target_actor=actor,
            target_critic=critic,
            actor_opt=self.actor_tx.init(actor),
            critic_opt=self.critic_tx.init(critic),
            updates=jnp.zeros((), jnp.int32),
        )

    # ------------------------------------------------------------------ pieces
    def _hp(self, hp, name):
        """``hp[name]`` when the call carries it (a vmapped run's own value), else the config's."""
        if hp is not None and name in hp:
            return hp[name]
        return self.input_scale if name == "input_scale" else getattr(self.config, name)

    def _scaled(self, obs, hp=None):
        scale = self._hp(hp, "input_scale")
        return obs if scale is None else obs * jnp.asarray(scale, obs.dtype)

    def policy(self, actor_params, obs, hp=None):
        """The training actor (``LearnerState.actor`` params) on an observation."""
        return self.actor.apply({"params": actor_params}, self._scaled(obs, hp))

    def plain_actor_params(self, actor_params, hp=None):
        """``LearnerState.actor`` as params of the plain document-layout :class:`Actor` (input scale
        folded into the first layer): what checkpoints save as ``actor`` and the export writes."""
        return fold_input_scale(actor_params, self._hp(hp, "input_scale"))

    def plain_policy(self, plain_params, obs):
        """The plain actor (:meth:`plain_actor_params`) on an observation."""
        return self.plain_actor.apply({"params": plain_params}, obs)

    def q_values(self, critic_params, obs, action, hp=None):
        """(num_critics, batch) Q-values (a distributional critic's means)."""
        out = self.critic.apply({"params": critic_params}, self._scaled(obs, hp), action)
        return out if self.support is None else jax.nn.softmax(out, axis=-1) @ self.support

    def td_target(self, state: LearnerState, batch, key, hp=None):
        """Bootstrap target: y, shape (batch,); with ``critic_atoms`` the projected target
        distribution, shape (batch, atoms) (its mean is y)."""
        cfg = self.config
        next_action = self.policy(state.target_actor, batch["next_obs"], hp)
        if cfg.algo == "td3":
            clip = self._hp(hp, "target_noise_clip")
            noise = jnp.clip(self._hp(hp, "target_noise") * jax.random.normal(key, next_action.shape), -clip, clip)
            next_action = jnp.clip(next_action + noise, -1.0, 1.0)
        # n-step batches carry their own discount gamma^m (1 - terminated); 1-step ones do not.
        discount = batch["discount"] if "discount" in batch else self._hp(hp, "gamma") * (1.0 - batch["terminated"])
        if self.support is None:
            next_q = jnp.min(self.q_values(state.target_critic, batch["next_obs"], next_action, hp), axis=0)
            return batch["reward"] + discount * next_q
        probs = jax.nn.softmax(
            self.critic.apply({"params": state.target_critic}, self._scaled(batch["next_obs"], hp), next_action), axis=-1
        )
        pick = jnp.argmin(probs @ self.support, axis=0)  # (batch,) the critic with the smaller mean
        next_probs = jnp.take_along_axis(probs, pick[None, :, None], axis=0)[0]
        return project_distribution(next_probs, batch["reward"], discount, self.support)

    def critic_loss(self, critic_params, target, batch, hp=None):
        """Squared TD error summed over the critics (cross-entropy to the target distribution with
        ``critic_atoms``), mean over the batch; and critic 0's Q-values."""
        out = self.critic.apply({"params": critic_params}, self._scaled(batch["obs"], hp), batch["action"])
        if self.support is None:
            return jnp.mean(jnp.sum((out - target[None]) ** 2, axis=0)), out[0]
        log_probs = jax.nn.log_softmax(out, axis=-1)
        loss = -jnp.mean(jnp.sum(target[None] * log_probs, axis=(0, 2)))
        return loss, jnp.exp(log_probs[0]) @ self.support

    def actor_loss(self, actor_params, critic_params, obs, next_obs1=None, hp=None):
        """-mean Q(s, mu(s)), plus the optional terms: pre-activations beyond |2|; with
        ``smoothness_penalty`` the temporal smoothness term mean_b sum_j (mu(s) - mu(s1))^2 over
        each state s and its successor s1 (``next_obs1``, the same episode's next observation;
        CAPS, Mysore et al. 2021), which penalises a policy that flips its action from one step
        to the next, as one that oscillates about the goal does; and the kinematic terms
        (:mod:`ddpg_jax.learn.kinematic`): with ``kin_value`` = w the critic's value is mixed with
        the one-step value, -(1 - w) Q(s, mu(s)) - w (r(s, mu(s)) + gamma Q(s', mu(s'))), s' and r
        predicted through the kinematics; with ``kin_guide`` the guide's penalty of mu(s) is added
        at that weight (``kin_guide_kernel``: the same with the kernel's shape, which pulls within a few
        centimetres only). ``hp["model"]``: the run's task weights and reward scale for the model."""
        action, pre = self.actor.apply({"params": actor_params}, self._scaled(obs, hp), with_preactivation=True)
        q = self.q_values(critic_params, obs, action, hp)[0]
        model_hp = (hp or {}).get("model", {})
        weights = {k: v for k, v in model_hp.items() if k != "reward_scale"}
        if self.config.kin_value:
            w = self._hp(hp, "kin_value")
            with jax.named_scope("kin_value"):
                reward, next_obs = self.model.value_step(obs, action, next_obs1, weights, model_hp.get("reward_scale", 1.0))
                onward = self.q_values(critic_params, next_obs, self.policy(actor_params, next_obs, hp), hp)[0]
                q = (1.0 - w) * q + w * (reward + self._hp(hp, "gamma") * onward)
        loss = -jnp.mean(q)
        if self.config.preactivation_penalty:
            # Keeps the tanh out of deep saturation (|pre| > 2, tanh > 0.96) where its gradient vanishes.
            loss = loss + self._hp(hp, "preactivation_penalty") * jnp.mean(jax.nn.relu(jnp.abs(pre) - 2.0) ** 2)
        if self.config.smoothness_penalty:
            following = self.policy(actor_params, next_obs1, hp)
            loss = loss + self._hp(hp, "smoothness_penalty") * jnp.mean(jnp.sum((action - following) ** 2, axis=-1))
        if self.config.kin_guide or self.config.kin_guide_kernel:
            with jax.named_scope("kin_guide"):
                error = self.model.guide_error(obs, action, next_obs1, weights)
                if self.config.kin_guide:
                    loss = loss + self._hp(hp, "kin_guide") * jnp.mean(self.model.shape(error))
                if self.config.kin_guide_kernel:
                    loss = loss + self._hp(hp, "kin_guide_kernel") * jnp.mean(self.model.shape(error, "kernel"))
        return loss

    # ------------------------------------------------------------------ update
    def update(self, state: LearnerState, batch, key, axis_name: str | None = None, hp=None):
        """One critic update, and an actor + target update every ``policy_delay`` critic updates.

        ``hp``: per-call values of :data:`UPDATE_PARAMS` (a vmapped run's own; missing ones: the config's).

        ``axis_name``: data parallelism. Each device along that mapped axis holds its own part of
        the batch (equal sizes); the critic and actor gradients and the returned metrics are
        averaged over the axis (``lax.pmean``), so every device applies the update of the whole
        batch. For ``shard_map(check_vma=False)`` or ``pmap`` (with ``check_vma=True`` JAX already
        sums the gradient of a replicated parameter; see ddpg_jax/learn/parallel.py).
        """
        cfg = self.config
        mean = (lambda x: x) if axis_name is None else (lambda x: jax.lax.pmean(x, axis_name))
        with jax.named_scope("critic_target"):  # the profile's labels (benchmarks/profile_train.py)
            target = jax.lax.stop_gradient(self.td_target(state, batch, key, hp))
        with jax.named_scope("critic_grad"):
            (c_loss, q), c_grads = jax.value_and_grad(self.critic_loss, has_aux=True)(state.critic, target, batch, hp)
            c_grads = mean(c_grads)
        with jax.named_scope("critic_opt"):
            c_updates, critic_opt = self.critic_tx.update(c_grads, state.critic_opt, state.critic)
            critic = optax.apply_updates(state.critic, c_updates)
        updates = state.updates + 1

        def actor_step(_):
            next_obs1 = batch["next_obs1"] if cfg.smoothness_penalty or self.model is not None else None
            with jax.named_scope("actor_grad"):
                a_loss, a_grads = jax.value_and_grad(self.actor_loss)(state.actor, critic, batch["obs"], next_obs1, hp)
                a_loss, a_grads = mean((a_loss, a_grads))
            with jax.named_scope("actor_opt"):
                a_updates, actor_opt = self.actor_tx.update(a_grads, state.actor_opt, state.actor)
                actor = optax.apply_updates(state.actor, a_updates)
            tau = self._hp(hp, "tau")
            with jax.named_scope("targets"):
                targets = soft_update(state.target_actor, actor, tau), soft_update(state.target_critic, critic, tau)
            return (actor, actor_opt, a_loss, *targets)

        def skip(_):
            return state.actor, state.actor_opt, jnp.nan, state.target_actor, state.target_critic

        if cfg.policy_delay == 1:
            actor, actor_opt, a_loss, t_actor, t_critic = actor_step(None)
        else:
            actor, actor_opt, a_loss, t_actor, t_critic = jax.lax.cond(updates % cfg.policy_delay == 0, actor_step, skip, None)
        new = LearnerState(actor, critic, t_actor, t_critic, actor_opt, critic_opt, updates)
        target_q = target if self.support is None else target @ self.support
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": jnp.asarray(a_loss, jnp.float32),
            "q_mean": jnp.mean(q),
            "target_mean": jnp.mean(target_q),
        }
        return new, mean(metrics)


def project_distribution(probs, reward, discount, support):
    """C51's projection: the distribution putting ``probs[b, j]`` on ``reward[b] + discount[b] *
    support[j]`` (clipped to the support's ends), moved onto the evenly spaced ``support`` by
    linear interpolation between the two nearest atoms. (batch, N) -> (batch, N); each row keeps
    its sum and, inside the support, its mean. Written as the interpolation's hat function (no
    scatter), so it is deterministic on every device; it costs N^2 per row (cheap for ~100 atoms on
    a GPU, slow for many atoms on a CPU)."""
    v_min, v_max = support[0], support[-1]
    delta = (v_max - v_min) / (support.shape[0] - 1)
    moved = jnp.clip(reward[:, None] + discount[:, None] * support[None], v_min, v_max)  # (batch, N)
    position = (moved - v_min) / delta  # fractional atom index of each moved return
    weight = jax.nn.relu(1.0 - jnp.abs(position[:, None, :] - jnp.arange(support.shape[0])[None, :, None]))  # (batch, N_to, N_from)
    return jnp.sum(weight * probs[:, None, :], axis=-1)


def soft_update(target, online, tau: float):
    """theta' <- tau theta + (1 - tau) theta'."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
