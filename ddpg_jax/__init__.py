"""ddpg_jax: massively parallel DDPG/TD3 for six-axis arms in pure JAX and MJX."""

__version__ = "0.1.0"
