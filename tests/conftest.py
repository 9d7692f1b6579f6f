"""Shared test set-up: CPU only, persistent compilation cache, shared robots and models.

MJX programs compile slowly on a CPU, so everything compiled is shared through session fixtures
and JAX's persistent compilation cache (``DDPG_JAX_CACHE_DIR``, default ``~/.cache/ddpg_jax``).
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# LLVM at optimisation level 1 instead of XLA's default 3: the MJX programs compile about a third
# faster on a CPU, and at 8 envs the tests spend far more time compiling than running. The level
# changes no arithmetic (no fast-math); subprocesses the tests start inherit it, and the
# persistent cache keys on XLA_FLAGS, so these programs never mix with a user's.
from ddpg_jax.core import utils  # noqa: E402  (imports no JAX)

os.environ["XLA_FLAGS"] = utils.with_xla_flag(os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=1", replace=False)

import pytest  # noqa: E402

utils.enable_compilation_cache()


@pytest.fixture(scope="session")
def ur5e():
    from ddpg_jax.model.robot import load_robot

    return load_robot("ur5e")


@pytest.fixture(scope="session")
def aubo_i5():
    from ddpg_jax.model.robot import load_robot

    return load_robot("aubo_i5")


@pytest.fixture(scope="session", params=["ur5e", "aubo_i5"])
def shipped_robot(request):
    from ddpg_jax.model.robot import load_robot

    return load_robot(request.param)


# The slowest files first (their cold-cache seconds on the 2-core CI machine, largest first), so the
# two xdist workers (``--dist loadfile``: whole files, handed out in collection order) do not end
# with one of them alone on a long file. The rest keep their order after these.
SLOW_FILES = (
    "test_runs.py", "test_learning.py", "test_train.py", "test_trainer.py", "test_benchmarks_env.py", "test_export.py",
    "test_multidevice.py", "test_notebooks.py", "test_track.py", "test_reach_env.py", "test_precision.py", "test_commands.py",
    "test_env_parity.py", "test_learner.py", "test_rollout.py", "test_determinism.py", "test_rigid.py",
    "test_benchmarks_physics.py", "test_mjx_variants.py",
)  # fmt: skip


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    order = {id(item): i for i, item in enumerate(items)}
    items.sort(key=lambda item: (rank.get(item.path.name, len(rank)), order[id(item)]))
