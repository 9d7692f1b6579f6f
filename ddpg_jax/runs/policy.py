"""The one loader of frozen policies: a run's plain actor as a function of its parameters, or an
exported actor (``actor.pt`` / ``actor.pt2``, :mod:`ddpg_jax.runs.exported`, whose names this module
also holds).

    apply = policy.actor_apply(config.hidden)          # apply(params, obs) -> action, jax
    act = policy.batch_policy(params, config.hidden)  # numpy obs (N, 24) -> actions (N, 6)
    act = policy.torchscript_policy("actor.pt")       # numpy, torch inside
    module, meta = policy.load_torchscript("actor.pt")

Every consumer turns parameters or files into a policy here: the evaluation (the training loop's,
``scripts/evaluate.py``), the rollout, the export's self-check, the real-time runner (through
:mod:`ddpg_jax.runs.exported`, without JAX). A run directory's parameters are
:func:`ddpg_jax.runs.rundir.load_actor_params`' (the checkpoint's plain actor).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import numpy as np

from ddpg_jax.envs.task import ACTION_SIZE
from ddpg_jax.learn.networks import Actor
from ddpg_jax.runs.exported import (  # noqa: F401  (an exported actor's side of the loader)
    FORMAT,
    FORMAT_VERSION,
    METADATA_FILE,
    ActorFileError,
    load_program,
    load_torchscript,
    read_actor_metadata,
    torchscript_deprecation_silenced,
    torchscript_policy,
)


def actor_network(hidden: Sequence[int]) -> Actor:
    """The plain actor of a run with hidden widths ``hidden`` (what checkpoints save as ``actor``)."""
    return Actor(action_size=ACTION_SIZE, hidden=tuple(hidden))


def actor_apply(hidden: Sequence[int]) -> Callable[[Any, Any], Any]:
    """``apply(params, obs) -> action`` of :func:`actor_network` (``Learner.plain_policy``, without a learner)."""
    actor = actor_network(hidden)
    return lambda params, obs: actor.apply({"params": params}, obs)


def jitted_policy(params, hidden: Sequence[int]) -> Callable:
    """A jitted ``obs (..., 24) -> action (..., 6)`` of the parameters ``params`` (held by the program)."""
    actor = actor_network(hidden)
    return jax.jit(lambda obs: actor.apply({"params": params}, obs))


def batch_policy(params, hidden: Sequence[int]) -> Callable[[np.ndarray], np.ndarray]:
    """Deterministic numpy ``obs (N, 24) -> action (N, 6)`` of ``params`` (jitted, ``params`` an argument)."""
    actor = actor_network(hidden)
    apply = jax.jit(lambda p, obs: actor.apply({"params": p}, obs))
    return lambda obs: np.asarray(apply(params, np.asarray(obs, np.float32)))


__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "METADATA_FILE",
    "ActorFileError",
    "actor_apply",
    "actor_network",
    "batch_policy",
    "jitted_policy",
    "load_program",
    "load_torchscript",
    "read_actor_metadata",
    "torchscript_deprecation_silenced",
    "torchscript_policy",
]
