"""ddpg_jax: massively parallel DDPG/TD3 for six-axis arms in pure JAX and MJX."""

__version__ = "0.1.0"
from ddpg_jax.envs.gym import register_envs as _register_gym_envs; _register_gym_envs()  # ids ddpg_jax/<name>-v0; imports no jax
