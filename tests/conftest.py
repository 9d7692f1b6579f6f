"""Shared test set-up: CPU only, persistent compilation cache, shared robots and models.

MJX programs compile slowly on a CPU, so everything compiled is shared through session fixtures
and JAX's persistent compilation cache (``DDPG_JAX_CACHE_DIR``, default ``~/.cache/ddpg_jax``).
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402

from ddpg_jax import utils  # noqa: E402

utils.enable_compilation_cache()


@pytest.fixture(scope="session")
def ur5e():
    from ddpg_jax.robot import load_robot

    return load_robot("ur5e")


@pytest.fixture(scope="session")
def aubo_i5():
    from ddpg_jax.robot import load_robot

    return load_robot("aubo_i5")


@pytest.fixture(scope="session", params=["ur5e", "aubo_i5"])
def shipped_robot(request):
    from ddpg_jax.robot import load_robot

    return load_robot(request.param)
