"""ddpg_jax: massively parallel DDPG/TD3 for six-axis arms in pure JAX and MJX."""

from ddpg_jax import utils as _utils  # noqa: F401  (first: utils.IMPORT_TIME starts a run's timeline)
from ddpg_jax.envs.gym import register_envs as _register_gym_envs

__version__ = "0.1.0"

# Gymnasium ids ddpg_jax/<robot>-<task>-v0 exist once the package is imported (cheap: no jax, no mujoco).
_register_gym_envs()
