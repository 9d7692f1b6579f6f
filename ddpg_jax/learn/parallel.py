"""Data-parallel training over several devices (and hosts) with JAX's own sharding.

With ``--devices D`` (D > 1) the trainer runs on a 1-D mesh of D devices (axis :data:`AXIS`).
The per-device program is the trainer's pure chunk program for one device's share
(``Trainer.chunk_fn(axis_name=AXIS, batch_size=batch_size / D)``) inside ``jax.shard_map``:

- sharded along the env axis: the env state (axis 0), the replay buffer (axis 1 of every
  ``(slots, num_envs, ...)`` field), the exploration noise and the per-env noise factors. Each
  device steps ``num_envs / D`` environments and keeps their transitions;
- replicated: the learner (parameters, targets, optimiser states), the PRNG key, the counters;
- each device samples ``batch_size / D`` transitions from its own shard (the PRNG keys of a step
  are folded with the device index; the carried key stays replicated), and
  ``Learner.update(..., axis_name=AXIS)`` averages the critic and actor gradients (and the logged
  losses) with ``lax.pmean``, so every device applies the same update to the same parameters: the
  global batch is ``batch_size``, as on one device;
- the per-device metrics are combined with ``psum`` / ``pmean`` as the trainer declares each
  (``ddpg_jax.learn.trainer.STEP_REDUCTIONS``).

``shard_map`` runs with ``check_vma=False`` (the classic ``pmap`` semantics: the gradient with
respect to a replicated parameter is the device's own, averaged explicitly by the learner); that
the parameters stay identical on every device is checked at run time by tests/test_multidevice.py.

Several hosts: every process calls :func:`initialize_distributed` (``scripts/train.py
--distributed``) before JAX starts; ``jax.devices()`` is then every device of every host and the
same program runs on all of them (multi-controller JAX). Only process 0 writes logs, plots and the
evaluation; checkpoints are written by orbax from every process (a folder all hosts share).

With one device nothing here is used: the trainer's program is the original one, bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "devices"
"""The mesh axis name (a 1-D mesh: data parallelism over environments)."""


# ------------------------------------------------------------------------------- device count
def resolve_devices(devices: int | str) -> int:
    """The device count that ``--devices`` asks for: ``"all"``, or a count (an int or its digits).

    Raises ValueError (naming the value and what is allowed) for anything else, and for more
    devices than JAX sees; with several processes the run must use every device of every host.
    """

    def bad(allowed):
        raise ValueError(f"--devices={devices!r} is not allowed: {allowed}")

    available = jax.device_count()
    if isinstance(devices, str):
        if devices.strip().lower() == "all":
            return available
        if not devices.strip().isdigit():
            bad("'all' or a positive device count")
        count = int(devices)
    elif isinstance(devices, bool) or not isinstance(devices, (int, np.integer)):
        bad("'all' or a positive device count")
    else:
        count = int(devices)
    if count < 1:
        bad("'all' or a positive device count")
    if count > available:
        hint = (
            " (on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX starts makes N virtual devices)"
            if jax.default_backend() == "cpu"
            else ""
        )
        bad(f"at most the {available} device(s) JAX sees here ({jax.devices()[0].platform}){hint}")
    if jax.process_count() > 1 and count != available:
        bad(f"'all' ({available} devices over {jax.process_count()} processes): a multi-host run uses every device")
    return count


def make_mesh(count: int) -> Mesh | None:
    """The 1-D mesh over the first ``count`` devices, or None for one device (no sharding at all)."""
    if count <= 1:
        return None
    return Mesh(np.asarray(jax.devices()[:count]), (AXIS,))


# ------------------------------------------------------------------------------- shardings
def state_specs(abstract_state: Any, num_envs: int) -> Any:
    """A ``TrainingState`` of ``PartitionSpec``s: env-axis leaves sharded, the rest replicated.

    ``abstract_state`` is the state's ``jax.eval_shape``. A field this function does not know is
    refused (a new field must say how it shards), as is a leaf without the env axis where it is due.
    """

    def env_axis(axis):
        def spec(path, leaf):
            if len(leaf.shape) <= axis or leaf.shape[axis] != num_envs:
                raise ValueError(
                    f"state field {jax.tree_util.keystr(path)} has shape {leaf.shape}: "
                    f"expected the env axis ({num_envs}) at position {axis}"
                )
            return P(*([None] * axis), AXIS)

        return spec

    def buffer_spec(path, leaf):  # (slots, num_envs, ...) fields; scalar cursor / counters replicated
        return P() if len(leaf.shape) == 0 else env_axis(1)(path, leaf)

    rules = {
        "learner": lambda path, leaf: P(),
        "key": lambda path, leaf: P(),
        "env_steps": lambda path, leaf: P(),
        "env": env_axis(0),
        "noise": env_axis(0),
        "noise_scale": env_axis(0),
        "buffer": buffer_spec,
        "policy": lambda path, leaf: P(),  # the averaged actor (parameters: replicated)
        "hparams": lambda path, leaf: P(),  # the run's scalar hyper-parameters
    }
    specs = {}
    for field in dataclasses.fields(abstract_state):
        if field.name not in rules:
            raise NotImplementedError(f"ddpg_jax.parallel.state_specs: TrainingState.{field.name} has no sharding rule; add one")
        specs[field.name] = jax.tree_util.tree_map_with_path(rules[field.name], getattr(abstract_state, field.name))
    return abstract_state.replace(**specs)


def named_shardings(mesh: Mesh, specs: Any) -> Any:
    """``specs`` (a pytree of PartitionSpecs) as NamedShardings on ``mesh``."""
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, P))


# ------------------------------------------------------------------------------- per-device program
def device_keys(keys, axis_name: str | None):
    """Each key folded with this device's index along ``axis_name`` (unchanged when None)."""
    if axis_name is None:
        return keys
    index = jax.lax.axis_index(axis_name)
    return tuple(jax.random.fold_in(k, index) for k in keys)


REDUCTIONS = {"sum": lambda x, axis: jax.lax.psum(x, axis), "mean": lambda x, axis: jax.lax.pmean(x, axis), "same": lambda x, axis: x}


def reduce_over_devices(metrics: dict, reductions: dict[str, str], axis_name: str) -> dict:
    """Per-device metrics combined over ``axis_name`` as ``reductions`` declares each
    (``"sum"``: psum, ``"mean"``: pmean, ``"same"``: equal on every device already)."""
    missing = sorted(set(metrics) - set(reductions))
    if missing:
        raise NotImplementedError(
            f"ddpg_jax.parallel: metrics {missing} declare no reduction over devices; add them where they are defined"
        )
    return {name: REDUCTIONS[reductions[name]](value, axis_name) for name, value in metrics.items()}


def state_shardings(trainer) -> Any:
    """The ``NamedSharding`` of every leaf of ``trainer``'s state on ``trainer.mesh``."""
    abstract = jax.eval_shape(trainer.init_one, jax.random.PRNGKey(0))
    return named_shardings(trainer.mesh, state_specs(abstract, trainer.config.num_envs))


def sharded_chunk(trainer):
    """The jitted, donated ``train_chunk`` of a trainer on ``trainer.mesh``: the trainer's pure chunk
    program for one device's share (``Trainer.chunk_fn`` with this mesh's axis and the per-device
    batch) inside ``shard_map`` (state in and out with ``trainer.state_shardings``)."""
    specs = jax.tree.map(lambda s: s.spec, trainer.state_shardings)
    program = trainer.chunk_fn(axis_name=AXIS, batch_size=per_device(trainer.config.batch_size, trainer.devices))
    chunk = jax.shard_map(program, mesh=trainer.mesh, in_specs=(specs,), out_specs=(specs, P()), check_vma=False)
    return jax.jit(chunk, donate_argnums=0)


def sharded_init(trainer, init_one_device):
    """``init(key)`` on several devices: the one-device init program (``init_one_device``, the
    jitted ``Trainer.init_one``), then its state split over the mesh. The initial state is thus the
    one-device run's, bit for bit, whatever the device count, and no partitioned init program is
    compiled. It is built whole on one device, then copied through the host (each process builds
    the same one): the state of one run (buffer included) must fit one device once, at the start."""

    def init(key):
        return place(trainer, jax.device_get(init_one_device(key)))

    return init


def abstract_state(trainer) -> Any:
    """Shapes and dtypes of ``trainer``'s state and, on several devices, their shardings (the
    restore target of a checkpoint)."""
    if trainer.runs is not None:  # several runs in one program (one device): a leading run axis
        return jax.eval_shape(trainer.init_runs, trainer.run_keys())
    abstract = jax.eval_shape(trainer.init_one, jax.random.PRNGKey(0))
    if trainer.mesh is None:
        return abstract
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, trainer.state_shardings)


def place(trainer, state):
    """``state`` (host or device arrays, the same in every process) laid out with the trainer's
    shardings; each device receives only its shard (unchanged on one device)."""
    if trainer.mesh is None:
        return state

    def put(x, sharding):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, state, trainer.state_shardings)


def device_copies(x) -> list[np.ndarray]:
    """Every addressable device's copy of a replicated array (to check that they are identical)."""
    return [np.asarray(shard.data) for shard in x.addressable_shards]


# ------------------------------------------------------------------------------- processes
def is_main_process() -> bool:
    """True in process 0 (the only one that writes logs, plots and evaluations)."""
    return jax.process_index() == 0


def sync(name: str) -> None:
    """A barrier over all processes (nothing with one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None, process_id: int | None = None) -> None:
    """``jax.distributed.initialize``: call it in every process before JAX starts a backend.

    Without arguments JAX detects SLURM, Open MPI and Kubernetes jobs; otherwise give all three
    (``JAX_COORDINATOR_ADDRESS`` is read when the address is None).
    """
    given = [v is not None for v in (num_processes, process_id)]
    if any(given) and not all(given):
        raise ValueError(f"--num-processes={num_processes!r} and --process-id={process_id!r}: give both (or neither, on SLURM / Open MPI)")
    if num_processes is not None and (num_processes < 1 or not 0 <= process_id < num_processes):
        raise ValueError(f"--process-id={process_id!r} is not allowed: in [0, --num-processes ({num_processes}))")
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id)


def per_device(total: int, count: int) -> int:
    """``total / count`` for a count that divides it (the validated per-device share)."""
    if total % count:
        raise ValueError(f"{total} does not split over {count} devices")
    return total // count


__all__ = [
    "AXIS",
    "resolve_devices",
    "make_mesh",
    "state_specs",
    "state_shardings",
    "sharded_chunk",
    "sharded_init",
    "abstract_state",
    "place",
    "device_copies",
    "initialize_distributed",
    "is_main_process",
    "sync",
]
