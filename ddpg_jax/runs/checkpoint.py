"""Orbax checkpoints of the whole ``TrainingState`` (replay buffer included) and of the actor alone.

Each checkpoint step holds two items: ``state`` (everything, for a bit-exact resume) and
``actor`` (the policy parameters, small, for evaluation and export). Saves are waited for before
returning, because the training loop donates the state's buffers to the next chunk. Restores
always pass an abstract target placed on this process's devices, so a run saved on a GPU loads
on a CPU-only machine.

Several devices (ddpg_jax/learn/parallel.py): orbax saves the global arrays (each shard written by the
process that holds it), and a restore into an abstract state that carries the trainer's
shardings (``parallel.abstract_state(trainer)``) lays them out for the mesh of this run, so a
run saved on N devices resumes on M (the env axis is re-sharded; ``num_envs`` stays the same).
Without shardings everything lands on one local device: export and evaluation work anywhere.

The replay buffer, most of a checkpoint's bytes, is an item of its own (``buffer``), kept in the
newest checkpoint only: a save deletes the older checkpoints' buffers, and the end of a finished run
saves none (``save(..., save_buffer=False)``; ``train.py --save-buffer`` keeps it,
:data:`FINAL_BUFFER`). A checkpoint without its buffer evaluates and exports as ever and its state
restores with an empty buffer where a caller asks for that (online fine-tuning); a resume refuses it
(:class:`NoBufferError`), since training on from an empty buffer is not the run continued bit for
bit. Checkpoints saved before the split hold the buffer inside ``state``; they restore as saved.
Before orbax reads an item, :func:`verify` reads and decodes every array of it, so a truncated or
damaged data file is named in one line (orbax's own failure prints pages of asyncio tracebacks).
"""

from __future__ import annotations

import contextlib
import gc
import io
import json
import logging
import math
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Iterable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import tensorstore as ts

CHECKPOINT_DIR = "checkpoints"
KEEP = 3
"""Checkpoints a run keeps by default (``train.py --keep-checkpoints``): older ones are deleted at each save."""
BUFFER_METADATA = "replay_buffer"
"""Key of orbax's custom step metadata: :data:`BUFFER_ITEM` where the replay buffer is an item of its
own (present or deleted), False where an older version saved the state without it; absent: inside ``state``."""
BUFFER_ITEM = "buffer"
"""The item (folder of a checkpoint step) that holds the state's replay buffer."""
FINAL_BUFFER = False
"""Whether a finished run's last checkpoint keeps its replay buffer (``train.py --save-buffer``):
without it the run evaluates, exports and fine-tunes online, but cannot be extended with --resume."""


class CheckpointError(RuntimeError):
    """No usable checkpoint; the message says where we looked and what was found."""


class NoBufferError(CheckpointError):
    """The checkpoint's state was saved without its replay buffer, and the caller needs the buffer (a resume)."""


@contextlib.contextmanager
def _absl_quiet():
    """Hold back absl's ERROR lines (orbax logs a step's unreadable metadata as it opens a run, before
    :func:`verify` names the file in one line of its own)."""
    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        absl.setLevel(level)


def _manager(run_dir: Path, create: bool, max_to_keep: int = KEEP):
    directory = (Path(run_dir) / CHECKPOINT_DIR).absolute()
    if not create and not directory.is_dir():
        raise CheckpointError(f"{run_dir} has no {CHECKPOINT_DIR}/ folder: it is not a training run directory (or it never saved)")
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create, enable_async_checkpointing=False)
    with _absl_quiet():
        return ocp.CheckpointManager(directory, options=options, item_names=("state", "actor", BUFFER_ITEM))


def _pack(tree: Any, drop: Iterable[int] = ()) -> dict:
    """Leaves of ``tree`` by flat index, zero-size ones left out (orbax cannot save them; MJX's
    ``Data.act`` is one when a model has no activations), and those in ``drop`` (the replay
    buffer's, :func:`buffer_leaves`). :func:`_unpack` restores the structure."""
    leaves = jax.tree.leaves(tree)
    drop = set(drop)
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves) if math.prod(leaf.shape) > 0 and i not in drop}


def _pack_only(tree: Any, keep: Iterable[int]) -> dict:
    """The leaves of ``tree`` in ``keep`` by flat index (zero-size ones left out): the buffer item."""
    leaves = jax.tree.leaves(tree)
    return {f"{i:05d}": leaves[i] for i in sorted(keep) if math.prod(leaves[i].shape) > 0}


def buffer_leaves(tree: Any) -> set[int]:
    """Flat indices of the leaves of ``tree``'s ``buffer`` field (a ``TrainingState``'s replay buffer; none elsewhere)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {i for i, (path, _) in enumerate(flat) if path and getattr(path[0], "name", None) == "buffer"}


def _unpack(abstract: Any, packed: dict, drop: Iterable[int] = ()) -> Any:
    leaves, treedef = jax.tree.flatten(abstract)

    def empty(leaf):
        sharding = getattr(leaf, "sharding", None)
        if isinstance(sharding, jax.sharding.NamedSharding):  # a multi-device state: laid out like the rest
            return jax.make_array_from_callback(leaf.shape, sharding, lambda index: np.zeros(leaf.shape, leaf.dtype)[index])
        return jnp.zeros(leaf.shape, leaf.dtype)

    drop = set(drop)
    out = [packed[f"{i:05d}"] if math.prod(leaf.shape) > 0 and i not in drop else empty(leaf) for i, leaf in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


def save(run_dir: Path, step: int, state: Any, actor_params: Any, max_to_keep: int = KEEP, save_buffer: bool = True) -> Path:
    """Save ``state`` (None: the actor alone) and ``actor_params`` as checkpoint ``step`` (synchronously); returns its folder.

    The state's replay buffer goes to the item :data:`BUFFER_ITEM` (``save_buffer=False``: nowhere),
    and the older checkpoints' buffers are deleted: only the newest keeps one. ``max_to_keep``:
    older checkpoints beyond this many are deleted."""

    mngr = _manager(run_dir, create=True, max_to_keep=max_to_keep)
    items = {"actor": ocp.args.StandardSave(_pack(actor_params))}
    custom = None
    if state is not None:  # None: the actor alone (a seed of a run of several, whose state the parent folder holds)
        drop = buffer_leaves(state)
        items["state"] = ocp.args.StandardSave(_pack(state, drop))
        if drop:  # a TrainingState (other trees have no buffer and are saved whole)
            if save_buffer:
                items[BUFFER_ITEM] = ocp.args.StandardSave(_pack_only(state, drop))
            custom = {BUFFER_METADATA: BUFFER_ITEM}
    mngr.save(step, args=ocp.args.Composite(**items), force=True, custom_metadata=custom)
    mngr.wait_until_finished()
    mngr.close()
    if state is not None and jax.process_index() == 0:  # one process deletes (a shared file system)
        for older in saved_steps(run_dir):
            if older != step:
                drop_buffer(run_dir, older)
    return Path(run_dir) / CHECKPOINT_DIR / str(step)


def drop_buffer(run_dir: Path, step: int) -> bool:
    """Delete the replay buffer item of checkpoint ``step`` (renamed first, so a half-deleted one is
    never read); returns whether there was one. A buffer inside an older layout's state stays."""
    folder = Path(run_dir) / CHECKPOINT_DIR / str(step) / BUFFER_ITEM
    if not folder.is_dir():
        return False
    doomed = folder.with_name(f".{BUFFER_ITEM}-deleted")
    if doomed.exists():
        shutil.rmtree(doomed)
    folder.rename(doomed)
    shutil.rmtree(doomed)
    return True


def saved_steps(run_dir: Path) -> list[int]:
    """The steps of a run's checkpoint folders, oldest first (read from the folder names)."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


def buffer_layout(run_dir: Path, step: int) -> str:
    """Where checkpoint ``step`` keeps its replay buffer: "item" (:data:`BUFFER_ITEM`), "state" (inside
    the state, an older layout), or "none" (saved without, or deleted since)."""
    step_dir = Path(run_dir) / CHECKPOINT_DIR / str(step)
    try:
        custom = json.loads((step_dir / "_CHECKPOINT_METADATA").read_text()).get("custom_metadata") or {}
    except (OSError, ValueError, AttributeError):
        return "state"  # unreadable metadata: the restore reports it
    flag = custom.get(BUFFER_METADATA, True)
    if flag == BUFFER_ITEM:
        return "item" if (step_dir / BUFFER_ITEM).is_dir() else "none"
    return "none" if flag is False else "state"


def has_buffer(run_dir: Path, step: int) -> bool:
    """Whether checkpoint ``step`` holds its state's replay buffer (a resume needs it)."""
    return buffer_layout(run_dir, step) != "none"


def disk_note(run_dir: Path) -> str:
    """What a run's checkpoints keep, in a few words: "3 checkpoints, the replay buffer in none"."""
    steps = saved_steps(run_dir)
    with_buffer = [s for s in steps if has_buffer(run_dir, s)]
    where = "none" if not with_buffer else f"checkpoint {with_buffer[-1]}" if len(with_buffer) == 1 else f"{len(with_buffer)}"
    return f"{len(steps)} checkpoint{'s' if len(steps) != 1 else ''}, the replay buffer in {where}"


def no_buffer_message(run_dir: Path, step: int) -> str:
    """The one line for a resume of a checkpoint saved without its replay buffer."""
    return (
        f"checkpoint {step} of {run_dir} was saved without its replay buffer (a finished run keeps none unless trained "
        "with --save-buffer; older checkpoints drop theirs): it evaluates and exports, but training cannot continue "
        "from it bit for bit; start a new run (drop --resume, add --overwrite or another --out)"
    )


def _damage(err: Exception, folder: Path, array: str | None = None) -> str:
    """What a tensorstore error says is wrong, in a few words, naming the file (under ``folder``, as given) where it does."""
    text = " ".join(str(err).split())
    found = re.search(r'local file "([^"]+)"', text)
    file = found.group(1) if found else None
    if file is not None and file.startswith(str(folder.absolute())):
        file = str(folder) + file[len(str(folder.absolute())) :]
    if file is not None and "not valid for value of size" in text:
        return f"{file} is truncated"
    if "decompress" in text.lower() or "decod" in text.lower():
        what = f"array {array.rstrip('/')} in {folder}" if array else f"the index of {folder}"
        return f"{what} is damaged (its compressed data does not decode)"
    if file is not None:
        return f"{file} cannot be read ({text.split(':', 1)[0][:80]})"
    return text[:200]


def _damaged_hint(run_dir: Path, step: int, item: str = "actor") -> str:
    """What to do about a damaged checkpoint: fall back on an earlier one (for the state: one that
    holds its replay buffer), or train again."""
    earlier = [s for s in saved_steps(run_dir) if s < step and (item == "actor" or has_buffer(run_dir, s))]
    if earlier:
        return f"delete {Path(run_dir) / CHECKPOINT_DIR / str(step)} to fall back on checkpoint {earlier[-1]}, or train the run again"
    return "train the run again"


def verify(run_dir: Path, step: int, item: str) -> None:
    """Read and decode every array of item ``item`` of checkpoint ``step``; :class:`CheckpointError`
    naming the damaged file (truncated, missing, not JSON, not decoding) and what to do.

    Tensorstore reads synchronously here, so a damaged file is one error, not the asyncio
    tracebacks of orbax's concurrent reads. A folder of another layout than OCDBT (an older orbax)
    is left to the restore."""
    step_dir = Path(run_dir) / CHECKPOINT_DIR / str(step)
    folder = step_dir / item
    hint = _damaged_hint(run_dir, step, item)
    if item == "state" and buffer_layout(run_dir, step) == "item":
        verify(run_dir, step, BUFFER_ITEM)  # a resume reads both
    where = f"checkpoint {step} of {run_dir}"
    if not folder.is_dir():
        raise CheckpointError(f"{where} has no {item}/ folder ({folder}); {hint}")
    for name in ("_CHECKPOINT_METADATA", f"{item}/_METADATA"):
        path = step_dir / name
        if path.exists():
            try:
                json.loads(path.read_bytes())
            except (OSError, ValueError) as err:
                raise CheckpointError(f"{where} could not be read: {path} is not valid JSON ({type(err).__name__}); {hint}") from err
    if not (folder / "manifest.ocdbt").is_file():
        return
    files = sorted((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in folder.rglob("*") if f.is_file())
    key = (str(folder.absolute()), tuple(files))
    if key in _VERIFIED:  # read back already by this process, unchanged since (a resume checks, then restores)
        return

    base = {"driver": "ocdbt", "base": f"file://{folder.absolute()}/"}
    array = None
    try:
        keys = [k.decode() for k in ts.KvStore.open(base).result().list().result()]
        context = ts.Context()
        for array in sorted({k[: -len(".zarray")] for k in keys if k.endswith("/.zarray")}):
            ts.open({"driver": "zarr", "kvstore": {**base, "path": array}}, open=True, context=context).result().read().result()
    except Exception as err:  # noqa: BLE001 (tensorstore raises ValueError and others for unreadable data)
        raise CheckpointError(f"{where} could not be read: {_damage(err, folder, array)}; {hint}") from err
    _VERIFIED.add(key)


_VERIFIED: set = set()
"""Items :func:`verify` read back whole in this process: each folder with its files' sizes and times."""


@contextlib.contextmanager
def _stderr_held():
    """Hold back what orbax's reader threads print on sys.stderr (asyncio tracebacks of reads that
    fail after the first failure closed their loop): shown where the read succeeds, dropped where
    it fails (its error is reported in one line instead)."""
    held, real = io.StringIO(), sys.stderr
    sys.stderr = held
    try:
        yield
    except BaseException:
        time.sleep(0.2)  # the other reads' callbacks print as they finish
        gc.collect()  # and their failed coroutines as they are collected
        raise
    else:
        real.write(held.getvalue())
    finally:
        sys.stderr = real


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

    try:
        with _absl_quiet():  # reading an item's metadata alone warns that the step's metadata file is elsewhere
            meta = ocp.StandardCheckpointer().metadata((Path(run_dir) / CHECKPOINT_DIR / str(step) / item).absolute())
        tree = getattr(getattr(meta, "item_metadata", meta), "tree", None)
        return {str(k): tuple(v.shape) for k, v in tree.items()}
    except Exception:  # noqa: BLE001 (any unreadable metadata: leave the verdict to the restore)
        return None


def layout_difference(abstract: Any, saved: dict[str, tuple[int, ...]], drop: Iterable[int] = ()) -> str | None:
    """None when ``saved`` (from :func:`saved_shapes`) has the packed layout of ``abstract`` (less
    the leaves in ``drop``); else a sentence with the array counts and the first differing arrays,
    named by their tree path."""
    flat, _ = jax.tree_util.tree_flatten_with_path(abstract)
    expected = {key: tuple(leaf.shape) for key, leaf in _pack(abstract, drop).items()}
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


def restore(run_dir: Path, item: str, abstract: Any, step: int | None = None, require_buffer: bool = True) -> tuple[Any, int]:
    """Restore ``item`` ("state" or "actor") into the structure of ``abstract`` (from ``jax.eval_shape``).

    Returns (restored tree, step). Raises :class:`CheckpointError` with a clear message when the
    run has no checkpoint, when the checkpoint's arrays are laid out otherwise than ``abstract``
    (another architecture, or a ``TrainingState`` of another ddpg_jax version: checked on the
    metadata before anything is read), or when it cannot be read (damaged: :func:`verify`). A
    state saved without its replay buffer raises :class:`NoBufferError`, or with
    ``require_buffer=False`` restores with an empty buffer (zeros).
    """

    mngr = _manager(run_dir, create=False)
    step = mngr.latest_step() if step is None else step
    if step is None:
        mngr.close()
        raise CheckpointError(f"{run_dir} has no checkpoint in {CHECKPOINT_DIR}/ (was the run stopped before its first save?)")
    try:
        verify(run_dir, step, item)
    except CheckpointError:
        mngr.close()
        raise
    layout = buffer_layout(run_dir, step) if item == "state" else "state"
    leaves = buffer_leaves(abstract)
    drop: set[int] = set()
    if layout == "none" and leaves:
        if require_buffer:
            mngr.close()
            raise NoBufferError(no_buffer_message(run_dir, step))
        drop = leaves
    saved = saved_shapes(run_dir, step, item)
    if saved is not None and layout == "item":
        extra = saved_shapes(run_dir, step, BUFFER_ITEM)
        saved = None if extra is None else {**saved, **extra}
    difference = None if saved is None else layout_difference(abstract, saved, drop)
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
        if layout == "item":  # the state less its buffer, and the buffer: one tree again
            args = {
                item: ocp.args.StandardRestore(_pack(placed, leaves)),
                BUFFER_ITEM: ocp.args.StandardRestore(_pack_only(placed, leaves)),
            }
        elif layout == "none":
            args = {item: ocp.args.StandardRestore(_pack(placed, drop))}
        else:
            args = {item: ocp.args.StandardRestore(_pack(placed))}
        with _stderr_held(), _absl_quiet():
            restored = mngr.restore(step, args=ocp.args.Composite(**args))
    except Exception as err:  # orbax raises many types for unreadable data
        detail = " ".join(f"{type(err).__name__}: {err}".split()).split(" See full TensorStore details")[0][:300]
        raise CheckpointError(f"checkpoint {step} of {run_dir} could not be read ({detail}); {_damaged_hint(run_dir, step, item)}") from err
    finally:
        mngr.close()
    packed = {**restored[item], **(restored[BUFFER_ITEM] if layout == "item" else {})}
    return _unpack(placed, packed, drop), step
