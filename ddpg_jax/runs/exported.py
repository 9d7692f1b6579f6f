"""An exported actor's files (``actor.pt`` / ``actor.pt2``, written by ``scripts/export.py``): their
format, the metadata inside them, and loading them as torch modules or numpy policies.

Imports no JAX (the real-time runner reads actors through here); torch, an optional dependency
(``pip install ".[export]"``), is imported by the functions that load a module, on first use.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

FORMAT = "ddpg_jax.actor"
"""The ``format`` of an exported actor's metadata."""
FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
"""Name of the metadata inside the ``.pt`` (``_extra_files``) and ``.pt2`` (``extra_files``) archives."""

_TORCHSCRIPT_DEPRECATION = r"`torch\.jit\.\w+` is deprecated"


class ActorFileError(ValueError):
    """An exported actor's file cannot be read as one; the message says why."""


def read_actor_metadata(path: str | os.PathLike) -> dict:
    """The metadata inside an exported ``actor.pt`` (its ``extra/metadata.json``), read without torch;
    :class:`ActorFileError` where it has none or it cannot be read."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith("/extra/metadata.json")]
            if not names:
                raise ActorFileError(f"{path} holds no metadata.json: it is not an actor exported by scripts/export.py; re-export it")
            return json.loads(archive.read(names[0]).decode())
    except zipfile.BadZipFile as err:
        raise ActorFileError(f"{path} is not a TorchScript archive ({err}); pass the actor.pt written by scripts/export.py") from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ActorFileError(f"{path}: its metadata cannot be read ({type(err).__name__}: {err}); re-export the actor") from err


@contextlib.contextmanager
def torchscript_deprecation_silenced():
    """Silence PyTorch's "`torch.jit.*` is deprecated" warnings inside this block only."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_TORCHSCRIPT_DEPRECATION, category=DeprecationWarning)
        yield


def load_torchscript(path: str | os.PathLike) -> tuple[Any, dict]:
    """(module, metadata) of a ``.pt`` file."""
    import torch  # optional (the export extra): only reading an exported actor needs it

    extra = {METADATA_FILE: ""}
    with torchscript_deprecation_silenced():
        module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    return module.eval(), json.loads(extra[METADATA_FILE])


def load_program(path: str | os.PathLike) -> tuple[Any, dict]:
    """(callable module, metadata) of a ``.pt2`` file."""
    import torch  # optional (the export extra): only reading an exported actor needs it

    extra = {METADATA_FILE: ""}
    program = torch.export.load(str(path), extra_files=extra)
    return program.module(), json.loads(extra[METADATA_FILE])


def torchscript_policy(path: str | os.PathLike) -> Callable[[np.ndarray], np.ndarray]:
    """Deterministic numpy ``obs (N, 24) -> action (N, 6)`` of an exported ``actor.pt``, run by torch."""
    import torch  # optional (the export extra): only reading an exported actor needs it

    module, _ = load_torchscript(path)

    def policy(obs: np.ndarray) -> np.ndarray:
        # One intra-op thread per call, restored after: for a batch this small torch's thread-pool
        # wake-ups cost far more than the arithmetic.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                return module(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).numpy()
        finally:
            torch.set_num_threads(threads)

    return policy


__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "METADATA_FILE",
    "ActorFileError",
    "load_program",
    "load_torchscript",
    "read_actor_metadata",
    "torchscript_deprecation_silenced",
    "torchscript_policy",
]
