"""The one small kinematic-backend training config shared by test_trainer.py and test_train.py.

Both files use it so the chunk is compiled once (and loaded from the persistent cache after).
"""

import importlib.util
from pathlib import Path

import jax
import numpy as np

REPO = Path(__file__).resolve().parents[1]

# 4 chunks of 80 env steps (8 envs): learning starts at env step 11 (2 updates per env step), every
# episode ends (150-step horizon) in chunk 2, and the 128-slot buffer wraps in chunk 2, so a stop
# after 2 chunks has updates, auto-resets and a wrapped buffer.
SMALL = dict(
    backend="kinematic",
    num_envs=8,
    chunk_steps=80,
    batch_size=64,
    warmup_steps=80,
    buffer_size=1024,
    total_steps=4 * 80 * 8,
    hidden=(32, 32),
    eval_episodes=8,
    checkpoint_every=0,
    noise_decay_fraction=0.5,
    # Pinned (not left to the defaults) because the assertions depend on them.
    algo="ddpg",
    updates_per_step=2.0,
    noise_type="gaussian",
    noise_start=0.3,
    noise_end=0.04,
    per_env_noise=True,
    per_env_noise_min=0.1,
    ou_theta=0.15,
    seed=0,
    preset="default",  # the GPU preset's values under these (on a CPU a command naming no preset takes --preset cpu)
    rollout_episodes=0,  # the end-of-run rollout is tested in test_learning.py and test_rollout.py
)

WARMUP_ENV_STEPS = 80 // 8  # warmup_steps / num_envs


def updates_after(env_steps: int, updates_per_step: int = 2) -> int:
    """Critic updates after ``env_steps`` env steps of SMALL (learning starts after the warm-up)."""
    return updates_per_step * max(0, env_steps - WARMUP_ENV_STEPS)


def to_numpy(tree):
    """A host copy of every leaf (the trainer donates its state, so keep copies, not views)."""
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def assert_trees_equal(a, b, what="state"):
    """Same structure, and every leaf identical (dtype, shape and value, bit for bit)."""
    la, ta = jax.tree_util.tree_flatten_with_path(a)
    lb, tb = jax.tree_util.tree_flatten_with_path(b)
    assert ta == tb, f"{what}: different tree structure"
    for (path, x), (_, y) in zip(la, lb):
        name = f"{what}{jax.tree_util.keystr(path)}"
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, f"{name}: {x.dtype}{x.shape} != {y.dtype}{y.shape}"
        assert np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"), f"{name} differs"


def load_script(name: str):
    """The module of command ``name`` (ddpg_jax/cli/<name>.py: what scripts/<name>.py and ddpg-jax-<name> run)."""
    return importlib.import_module(f"ddpg_jax.cli.{name}")


def cli_args(values: dict) -> list[str]:
    """``--flag value`` pairs of a TrainConfig-like dict (tuples as several values)."""
    args = []
    for k, v in values.items():
        flag = k.replace("_", "-")
        if isinstance(v, bool):
            args.append(f"--{flag}" if v else f"--no-{flag}")
        else:
            args += [f"--{flag}", *map(str, v)] if isinstance(v, tuple) else [f"--{flag}", str(v)]
    return args
