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
    """Save ``state`` (None: the actor alone) and ``actor_params`` as checkpoint ``step`` (synchronously); returns its folder."""
    import orbax.checkpoint as ocp

    mngr = _manager(run_dir, create=True, max_to_keep=max_to_keep)
    items = {"actor": ocp.args.StandardSave(_pack(actor_params))}
    if state is not None:  # None: the actor alone (a seed of a run of several, whose state the parent folder holds)
        items["state"] = ocp.args.StandardSave(_pack(state))
    mngr.save(step, args=ocp.args.Composite(**items), force=True)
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


def saved_shapes(run_dir: Path, step: int, item: str) -> dict[str, tuple[int, ...]] | None:
    """Shapes of the arrays of a saved item by packed key (orbax's metadata; nothing is read), or
    None where the metadata cannot be read (then the restore itself reports the problem)."""
    import logging

    import orbax.checkpoint as ocp

    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.ERROR)  # reading an item's metadata alone warns that the step's metadata file is elsewhere
    try:
        meta = ocp.StandardCheckpointer().metadata((Path(run_dir) / CHECKPOINT_DIR / str(step) / item).absolute())
        tree = getattr(getattr(meta, "item_metadata", meta), "tree", None)
        return {str(k): tuple(v.shape) for k, v in tree.items()}
    except Exception:  # noqa: BLE001 (any unreadable metadata: leave the verdict to the restore)
        return None
    finally:
        absl.setLevel(level)


def layout_difference(abstract: Any, saved: dict[str, tuple[int, ...]]) -> str | None:
    """None when ``saved`` (from :func:`saved_shapes`) has the packed layout of ``abstract``; else
    a sentence with the array counts and the first differing arrays, named by their tree path."""
    flat, _ = jax.tree_util.tree_flatten_with_path(abstract)
    expected = {key: tuple(leaf.shape) for key, leaf in _pack(abstract).items()}
    if expected == saved:
        return None

    def name(key: str) -> str:  # arrays are saved by position: name the position and what this version keeps there
        i = int(key)
        return f"array {i} ({jax.tree_util.keystr(flat[i][0])} here)" if i < len(flat) else f"array {i}"

    diffs = [
        f"{name(k)}: saved {saved.get(k, 'nothing')}, expected {expected.get(k, 'nothing')}"
        for k in sorted(set(expected) | set(saved))
        if expected.get(k) != saved.get(k)
    ]
    return f"{len(saved)} arrays saved, {len(expected)} expected; first differences: " + "; ".join(diffs[:3])


def restore(run_dir: Path, item: str, abstract: Any, step: int | None = None) -> tuple[Any, int]:
    """Restore ``item`` ("state" or "actor") into the structure of ``abstract`` (from ``jax.eval_shape``).

    Returns (restored tree, step). Raises :class:`CheckpointError` with a clear message when the
    run has no checkpoint, when the checkpoint's arrays are laid out otherwise than ``abstract``
    (another architecture, or a ``TrainingState`` of another ddpg_jax version: checked on the
    metadata before anything is read), or when it cannot be read (corrupt).
    """
    import orbax.checkpoint as ocp

    mngr = _manager(run_dir, create=False)
    step = mngr.latest_step() if step is None else step
    if step is None:
        mngr.close()
        raise CheckpointError(f"{run_dir} has no checkpoint in {CHECKPOINT_DIR}/ (was the run stopped before its first save?)")
    saved = saved_shapes(run_dir, step, item)
    difference = None if saved is None else layout_difference(abstract, saved)
    if difference is not None:
        mngr.close()
        what = "training state (networks, optimisers, replay buffer, envs)" if item == "state" else "actor"
        hint = (
            " Resuming and online fine-tuning need a run saved by this version with this config; evaluation, "
            "export and rollout read only the actor and may still work."
            if item == "state"
            else " The run's config.json does not describe the saved actor (edited, or another version)."
        )
        raise CheckpointError(
            f"checkpoint {step} of {run_dir} holds a {what} laid out otherwise than this version of "
            f"ddpg_jax builds from the run's config ({difference}).{hint}"
        )
    try:
        placed = _on_local_devices(abstract)
        restored = mngr.restore(step, args=ocp.args.Composite(**{item: ocp.args.StandardRestore(_pack(placed))}))
    except Exception as err:  # orbax raises many types for unreadable data
        raise CheckpointError(f"checkpoint {step} of {run_dir} could not be read ({type(err).__name__}: {err})") from err
    finally:
        mngr.close()
    return _unpack(placed, restored[item]), step
