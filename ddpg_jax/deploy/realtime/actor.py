"""The exported actor the loop drives: loading it with its metadata (:func:`load_actor`), the
metadata's checks, and the warning when the goals are not the task it was trained for."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from ddpg_jax.deploy.realtime.config import PATH_MODES, GoalConfig, RealtimeError
from ddpg_jax.envs import TASK_DESCRIPTIONS, task, task_of
from ddpg_jax.runs import exported
from ddpg_jax.runs.exported import FORMAT, FORMAT_VERSION


@dataclasses.dataclass
class ExportedActor:
    """An exported actor: the torch module (eval mode), its metadata, its Linear parameters in order."""

    path: Path
    module: Any
    metadata: dict
    linears: list[tuple[Any, Any]]
    """(weight (out, in), bias (out,)) torch tensors of each Linear layer, input to output: the
    module's own parameters, so copying into them swaps the policy (online learning)."""


_REQUIRED_METADATA = (
    ("format",),
    ("format_version",),
    ("robot", "table"),
    ("mjcf",),
    ("tcp_site",),
    ("observation", "layout"),
    ("observation", "size"),
    ("orientation_error_convention",),
    ("action", "mode"),
    ("action", "max_step"),
    ("joint_limits", "q_min"),
    ("joint_limits", "q_max"),
    ("joint_limits", "effort_max"),
    ("physics_dt",),
    ("decimation",),
    ("control_dt",),
    ("env_config",),
)


def check_metadata(meta: Any, source: str = "the actor") -> dict:
    """Check that ``meta`` is an export of this format with every field the runner reads."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RealtimeError(f"{source} carries no {FORMAT} metadata: export it with scripts/export.py")
    if meta.get("format_version") != FORMAT_VERSION:
        raise RealtimeError(
            f"{source} has metadata format_version {meta.get('format_version')!r}; this runner reads version "
            f"{FORMAT_VERSION}: re-export the run with this version of scripts/export.py"
        )
    for keys in _REQUIRED_METADATA:
        node = meta
        for k in keys:
            if not isinstance(node, dict) or k not in node:
                raise RealtimeError(f"{source}'s metadata has no {'.'.join(keys)!r}: re-export the run with scripts/export.py")
            node = node[k]
    return meta


def load_actor(path: str | os.PathLike) -> ExportedActor:
    """Load an exported actor (``actor.pt`` TorchScript, or ``actor.pt2``) with its metadata.

    Raises :class:`RealtimeError` when the file is missing, not an export of this format, or torch
    is not installed.
    """
    path = Path(path)
    if path.suffix not in (".pt", ".pt2"):
        raise RealtimeError(f"{path}: expected the actor.pt (TorchScript) or actor.pt2 written by scripts/export.py")
    if not path.is_file():
        raise RealtimeError(f"{path}: no such file; export a run first: python scripts/export.py RUN_DIR --out {path.with_suffix('.pt')}")
    try:
        import torch  # noqa: F401  (optional, the export extra: here its absence is one clear message)
    except ImportError as err:
        raise RealtimeError(
            f'running an exported actor needs PyTorch ({err}): pip install ".[export]" in a clone, or pip install "ddpg_jax[export]"'
        ) from err
    loader = exported.load_torchscript if path.suffix == ".pt" else exported.load_program
    try:
        module, meta = loader(path)
    except Exception as err:  # torch raises many types for unreadable archives
        raise RealtimeError(f"{path} could not be loaded ({type(err).__name__}: {err}); re-export it with scripts/export.py") from err
    check_metadata(meta, str(path))
    params = dict(module.named_parameters())
    layers = sorted(int(k.split(".")[1]) for k in params if k.startswith("net.") and k.endswith(".weight") and k.split(".")[1].isdigit())
    linears = [(params[f"net.{i}.weight"], params[f"net.{i}.bias"]) for i in layers if f"net.{i}.bias" in params]
    if not linears or len(linears) != len(layers):
        raise RealtimeError(f"{path}: the module has no net.<i>.weight parameters (not a ddpg_jax.export actor)")
    return ExportedActor(path, module, meta, linears)


class TaskMismatchWarning(UserWarning):
    """An actor is driven with goals of a task it was not trained for (:func:`task_warning`)."""


TRACK_SPEED_RANGE = (0.5, 2.0)
"""A track actor's path speed may be this fraction of its training goal speed, low to high, without a warning."""


def trained_task(meta: dict) -> dict:
    """The task an exported actor was trained for: its metadata's ``task`` (``export.task_metadata``),
    derived from its ``env_config`` for exports that predate that field."""
    if isinstance(meta.get("task"), dict) and "name" in meta["task"]:
        return dict(meta["task"])
    cfg = task.ReachConfig(**meta["env_config"])
    name = task_of(cfg)
    return {
        "name": name,
        "description": TASK_DESCRIPTIONS[name],
        "goal_mode": cfg.goal_mode,
        "goal_speed_m_s": cfg.goal_speed if cfg.goal_mode == "moving" else None,
        "pose_task": cfg.pose_task,
    }


def task_warning(meta: dict, goals: GoalConfig) -> str | None:
    """Why driving this actor with ``goals`` is not the task it was trained for, or None: moving
    goals for a fixed-goal (reach, pose) actor, fixed or random goals for a track actor, or a path
    speed outside ``TRACK_SPEED_RANGE`` of a track actor's training goal speed."""
    trained = trained_task(meta)
    name, speed = trained["name"], trained.get("goal_speed_m_s")
    moving = goals.mode in PATH_MODES
    if moving and trained["goal_mode"] != "moving":
        return (
            f"the actor was trained for the {name} task (fixed goals) and runs mode {goals.mode!r}, a moving goal it was "
            "not trained on: expect it to lag behind the goal (a track actor is trained with --task track)"
        )
    if not moving and trained["goal_mode"] == "moving":
        return (
            f"the actor was trained for the track task (goals moving at {speed} m/s) and runs mode {goals.mode!r}, fixed goals "
            "it was not trained to reach and hold (use mode 'circle' or 'figure8', or a reach actor)"
        )
    if moving and speed and not TRACK_SPEED_RANGE[0] <= goals.speed / speed <= TRACK_SPEED_RANGE[1]:
        return (
            f"the actor was trained on goals moving at {speed} m/s and runs a {goals.mode} at {goals.speed} m/s, outside "
            f"{TRACK_SPEED_RANGE[0]:g} to {TRACK_SPEED_RANGE[1]:g} times its training speed"
        )
    return None
