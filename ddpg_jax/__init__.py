"""ddpg_jax: massively parallel DDPG/TD3 for six-axis arms in pure JAX and MJX.

The layers, bottom to top (each imports only those below it; docs/design.md):
``core`` < ``model`` < ``envs`` < ``learn`` < ``runs`` < ``evaluate`` | ``deploy`` < ``training`` < ``cli``.
"""

from ddpg_jax import _compat
from ddpg_jax.core import utils as _utils  # noqa: F401  (first: utils.IMPORT_TIME starts a run's timeline)
from ddpg_jax.envs.gym import register_envs as _register_gym_envs

__version__ = "0.1.0"

# The module paths before the layers became packages (ddpg_jax.export, ddpg_jax.train, ...) keep working.
_compat.install()
# Gymnasium ids ddpg_jax/<robot>-<task>-v0 exist once the package is imported (cheap: no jax, no mujoco).
_register_gym_envs()
