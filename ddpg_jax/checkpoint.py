"""Orbax checkpoints of the whole ``TrainingState`` (replay buffer included) and of the actor alone.

Each checkpoint step holds two items: ``state`` (everything, for a bit-exact resume) and
``actor`` (the policy parameters, small, for evaluation and export). Saves are waited for before
returning, because the training loop donates the state's buffers to the next chunk. Restores
always pass an abstract target placed on this process's devices, so a run saved on a GPU loads
on a CPU-only machine.

Several devices (ddpg_jax/parallel.py): orbax saves the global arrays (each shard written by the
process that holds it), and a restore into an abstract state that carries the trainer's
shardings (``parallel.abstract_state(trainer)``) lays them out for the mesh of this run, so a
run saved on N devices resumes on M (the env axis is re-sharded; ``num_envs`` stays the same).
Without shardings everything lands on one local device: export and evaluation work anywhere.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jax

CHECKPOINT_DIR = "checkpoints"


class CheckpointError(RuntimeError):
    """No usable checkpoint; the message says where we looked and what was found."""


def _manager(run_dir: Path, create: bool, max_to_keep: int = 3):
    import orbax.checkpoint as ocp

    directory = (Path(run_dir) / CHECKPOINT_DIR).absolute()
    if not create and not directory.is_dir():
        raise CheckpointError(f"{run_dir} has no {CHECKPOINT_DIR}/ folder: it is not a training run directory (or it never saved)")
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory, options=options, item_names=("state", "actor"))


def _pack(tree: Any) -> dict:
    """Leaves of ``tree`` by flat index, zero-size ones left out (orbax cannot save them; MJX's
    ``Data.act`` is one when a model has no activations). :func:`_unpack` restores the structure."""
    leaves = jax.tree.leaves(tree)
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves) if math.prod(leaf.shape) > 0}


def _unpack(abstract: Any, packed: dict) -> Any:
    import jax.numpy as jnp
    import numpy as np

    leaves, treedef = jax.tree.flatten(abstract)

    def empty(leaf):
        sharding = getattr(leaf, "sharding", None)
        if isinstance(sharding, jax.sharding.NamedSharding):  # a multi-device state: laid out like the rest
            return jax.make_array_from_callback(leaf.shape, sharding, lambda index: np.zeros(leaf.shape, leaf.dtype)[index])
        return jnp.zeros(leaf.shape, leaf.dtype)

    out = [packed[f"{i:05d}"] if math.prod(leaf.shape) > 0 else empty(leaf) for i, leaf in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


def save(run_dir: Path, step: int, state: Any, actor_params: Any, max_to_keep: int = 3) -> Path:
    """Save ``state`` and ``actor_params`` as checkpoint ``step`` (synchronously); returns its folder."""
    import orbax.checkpoint as ocp

    mngr = _manager(run_dir, create=True, max_to_keep=max_to_keep)
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_pack(state)), actor=ocp.args.StandardSave(_pack(actor_params))), force=True)
    mngr.wait_until_finished()
    mngr.close()
    return Path(run_dir) / CHECKPOINT_DIR / str(step)


def latest_step(run_dir: Path) -> int | None:
    """Newest checkpoint step of a run, or None."""
    try:
        mngr = _manager(run_dir, create=False)
    except CheckpointError:
        return None
    step = mngr.latest_step()
    mngr.close()
    return step


def _on_local_devices(abstract: Any) -> Any:
    """The abstract tree with a placement on this process's devices: a leaf's mesh sharding is
    kept (a multi-device trainer's state), anything else goes to the first local device."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def place(x):
        sharding = getattr(x, "sharding", None)
        keep = isinstance(sharding, jax.sharding.NamedSharding)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding if keep else device)

    return jax.tree.map(place, abstract)


def restore(run_dir: Path, item: str, abstract: Any, step: int | None = None) -> tuple[Any, int]:
    """Restore ``item`` ("state" or "actor") into the structure of ``abstract`` (from ``jax.eval_shape``).

    Returns (restored tree, step). Raises :class:`CheckpointError` with a clear message when the
    run has no checkpoint or it cannot be read (corrupt, or another architecture).
    """
    import orbax.checkpoint as ocp

    mngr = _manager(run_dir, create=False)
    step = mngr.latest_step() if step is None else step
    if step is None:
        mngr.close()
        raise CheckpointError(f"{run_dir} has no checkpoint in {CHECKPOINT_DIR}/ (was the run stopped before its first save?)")
    try:
        placed = _on_local_devices(abstract)
        restored = mngr.restore(step, args=ocp.args.Composite(**{item: ocp.args.StandardRestore(_pack(placed))}))
    except Exception as err:  # orbax raises many types for unreadable data
        raise CheckpointError(f"checkpoint {step} of {run_dir} could not be read ({type(err).__name__}: {err})") from err
    finally:
        mngr.close()
    return _unpack(placed, restored[item]), step
