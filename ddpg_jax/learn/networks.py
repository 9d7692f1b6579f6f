"""Actor and critic networks (Flax linen), the document's architecture by default.

Actor: Linear(obs, 256)-ReLU-Linear(256, 256)-ReLU-Linear(256, 6)-Tanh, times ``max_action``.
Critic: concat(obs, action) -> 256 -> 256 -> 1 with ReLU; ``num_critics`` independent copies
(2 for TD3's clipped double Q) evaluated in one vmapped call; optionally LayerNorm before each
ReLU, sin/cos features of the joint angles next to the observation, and N logits of a
distributional (C51) head instead of the one output (the critic only: it is never exported,
while the exported actor keeps the document's layout).

Parameter layout (the export reads it): actor params ``{"Dense_0": {"kernel": (in, out),
"bias": (out,)}, "Dense_1": ..., "Dense_<depth>": ...}``; ``max_action`` is a constructor
argument, not a parameter.

Input scale: the learner may multiply the observation by a per-feature ``input_scale`` before
both networks (the trainer's ``pos_error_gain``: the TCP position error, in metres in the
observation, is a few centimetres where precision matters). For the actor the scale is folded into
the first layer's kernel by :func:`fold_input_scale`, which gives the plain document-layout actor
on the unscaled observation; with power-of-two scales the fold is exact.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

FINAL_INIT_SCALE = 3e-3
"""The DDPG paper's initialisation of both output layers, U(-3e-3, 3e-3): the actor starts near
zero instead of with saturated tanh units (whose gradient vanishes), the critic near Q = 0."""


def _final_init(scale: float):
    return nn.initializers.uniform(2 * scale) if scale > 0 else nn.initializers.lecun_normal()


def _centered(init, scale):
    def f(key, shape, dtype=jnp.float32):
        return init(key, shape, dtype) - scale

    return f if scale > 0 else init


def fold_input_scale(actor_params, input_scale):
    """The params of the plain :class:`Actor` (no ``input_scale``) computing the same function:
    ``Dense_0``'s kernel rows multiplied by the scale. ``input_scale`` None returns the params as they are."""
    if input_scale is None:
        return actor_params
    first = actor_params["Dense_0"]
    scale = jnp.asarray(input_scale, first["kernel"].dtype)[:, None]
    return {**actor_params, "Dense_0": {**first, "kernel": first["kernel"] * scale}}


class Actor(nn.Module):
    """Deterministic policy obs -> action in [-max_action, max_action]."""

    action_size: int = 6
    hidden: Sequence[int] = (256, 256)
    max_action: float = 1.0
    final_init_scale: float = FINAL_INIT_SCALE

    @nn.compact
    def __call__(self, obs, with_preactivation: bool = False):
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        init = _centered(_final_init(self.final_init_scale), self.final_init_scale)
        pre = nn.Dense(self.action_size, kernel_init=init, bias_init=init)(x)
        action = jnp.tanh(pre) * self.max_action
        return (action, pre) if with_preactivation else action


class Critic(nn.Module):
    """Q(obs, action) of ``num_critics`` independent critics, output shape (num_critics, ...)."""

    hidden: Sequence[int] = (256, 256)
    num_critics: int = 1
    layer_norm: bool = False
    joint_angles: tuple[int, int, float] | None = None
    """``(start, stop, scale)``: obs[..., start:stop] * scale are joint angles [rad] whose sin and
    cos are appended to the critic's input (a revolute joint's effect on the arm is periodic in
    its angle; the UR5e's +-360 deg ranges cover every period twice). None: the obs as it is."""
    num_atoms: int = 0
    """0: one Q-value per critic, output (num_critics, ...). N > 0: a distributional critic (C51),
    the logits of N atoms of the return's distribution, output (num_critics, ..., N)."""

    @nn.compact
    def __call__(self, obs, action):
        features = []
        if self.joint_angles is not None:
            start, stop, scale = self.joint_angles
            q = obs[..., start:stop] * scale
            features = [jnp.sin(q), jnp.cos(q)]
        obs = jnp.concatenate([obs, *features], axis=-1)
        q_net = nn.vmap(
            _QNetwork, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None, out_axes=0, axis_size=self.num_critics
        )
        return q_net(hidden=tuple(self.hidden), layer_norm=self.layer_norm, num_atoms=self.num_atoms)(obs, action)


class _QNetwork(nn.Module):
    hidden: Sequence[int]
    layer_norm: bool = False
    num_atoms: int = 0

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        init = _centered(_final_init(FINAL_INIT_SCALE), FINAL_INIT_SCALE)
        if self.num_atoms:  # near-zero logits: a near-uniform first distribution
            return nn.Dense(self.num_atoms, kernel_init=init, bias_init=init)(x)
        return nn.Dense(1, kernel_init=init, bias_init=init)(x)[..., 0]
