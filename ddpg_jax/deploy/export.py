"""Export a trained actor to PyTorch: TorchScript (``.pt``), ``torch.export`` (``.pt2``), JSON sidecar.

    python scripts/export.py RUN_DIR --out actor.pt      # writes actor.pt, actor.pt2, actor.json

    from ddpg_jax.deploy.export import export_run
    result = export_run("runs/ur5e", "actor.pt")           # ExportResult(paths, metadata, max_abs_diff)

The exported module is the document's actor, whatever the widths and depth of the trained one::

    class Actor(nn.Module):
        net = nn.Sequential(Linear(24, 256), ReLU(), Linear(256, 256), ReLU(), Linear(256, 6), Tanh())
        max_action: registered buffer (1.0, as trained)
        forward(state) = net(state) * max_action

so its ``state_dict`` is ``net.0.weight`` (256, 24), ``net.0.bias`` (256,), ``net.2.*``, ``net.4.*``
and ``max_action``; the weights are the Flax ``Dense_i`` kernels transposed ((in, out) to
(out, in)), float32.

Files (all three carry the same metadata, see :func:`build_metadata`):

* ``actor.pt``: TorchScript (``torch.jit.load``); metadata as the archive's extra file
  ``metadata.json`` (``torch.jit.load(path, _extra_files={"metadata.json": ""})``). TorchScript
  is deprecated upstream (PyTorch 2.11+): its DeprecationWarnings are silenced only around our
  own ``torch.jit`` calls, and the ``.pt2`` below is the file to move to.
* ``actor.pt2``: a ``torch.export`` program with a dynamic batch dimension (input (batch, 24),
  batch >= 1), loaded by ``torch.export.load(path, extra_files={"metadata.json": ""}).module()``.
  Its weights are stored as raw tensors (no pickled objects).
* ``actor.json``: the metadata alone, for tools that do not load torch.

Neither model file needs ``ddpg_jax`` or JAX to load and run; both run on the CPU under
``torch.no_grad()`` / ``torch.inference_mode()``. Files are written to temporary files in the
output folder and moved into place with ``os.replace`` only once everything succeeded, so a
failed export leaves existing files untouched. Everything is checked (output folder, run
directory, checkpoint) before any work is done.

Latency at batch 1 on one CPU thread: ``benchmarks/inference_latency.py`` (figures in docs/deploy.md);
``torch.export.load(...).module()`` is the slower form, because the unlifted module flattens its
input pytree and checks shape guards in Python on every call.

This module imports torch at its top (the export's optional dependency, ``pip install ".[export]"``);
the loaders of its files are :mod:`ddpg_jax.runs.policy`'s (also names of this module).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import importlib
import io
import json
import os
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

import ddpg_jax
from ddpg_jax.core import utils
from ddpg_jax.core.utils import read_json_object
from ddpg_jax.envs import TASK_DESCRIPTIONS, TASKS, task, task_of
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import Robot, robot_from_table
from ddpg_jax.runs import checkpoint, policy
from ddpg_jax.runs.policy import FORMAT, FORMAT_VERSION, METADATA_FILE, load_program, load_torchscript, torchscript_deprecation_silenced  # noqa: F401  (the loaders and format names, also as export's own)
from ddpg_jax.runs.rundir import EVAL_FILE, RunDirError, flat_train, load_actor_params, load_trainer_config, read_run_config

EXAMPLE_BATCH = 2
"""Example batch for ``torch.export``: a dynamic batch dimension needs an example of size >= 2."""
CHECK_INPUTS = 512
"""Random observations of the export's self-check (see :func:`float32_bound`)."""
UNIT_ROUNDOFF = 2.0**-24
"""float32's unit roundoff u: a correctly rounded operation errs by at most u relative."""
CHECK_ATTEMPTS = 3
"""Evaluations of a form on the check inputs before an export is refused: a correct module (tensors
bit-exact) that computed actions outside float32 rounding once and inside it on the next call hit a
faulty CPU kernel call, not a faulty file (seen on one CI machine; docs/deploy.md#export)."""
TANH_ABS_ERR = 1e-6
"""Allowance for a float32 ``tanh`` implementation's own error, absolute (outputs lie in [-1, 1]):
above what XLA's and torch's CPU ``tanh`` were seen to differ from float64 by (docs/deploy.md#export)."""


class ExportError(ValueError):
    """The export cannot be done as asked; the message says what is wrong and what to do."""


@dataclasses.dataclass(frozen=True)
class ExportPaths:
    """The three files of an export: TorchScript, torch.export program, JSON sidecar."""

    torchscript: Path
    program: Path
    sidecar: Path

    @classmethod
    def from_out(cls, out: str | os.PathLike) -> "ExportPaths":
        """``actor.pt`` -> ``actor.pt``, ``actor.pt2``, ``actor.json`` (in the same folder)."""
        out = Path(out)
        return cls(out, out.with_suffix(".pt2"), out.with_suffix(".json"))

    def as_list(self) -> list[Path]:
        return [self.torchscript, self.program, self.sidecar]


@dataclasses.dataclass(frozen=True)
class ExportResult:
    paths: ExportPaths
    metadata: dict
    max_abs_diff: float
    """Largest |torch - JAX| action difference over the check inputs, across the eager module and both
    archives (each of them and the JAX policy is within :func:`float32_bound` of the exact actions)."""
    retried: Mapping[str, int] = dataclasses.field(default_factory=dict)
    """Forms whose first evaluations fell outside the bound before one within it (see
    :data:`CHECK_ATTEMPTS`): form -> failed evaluations; empty when every first call was within it."""


# ------------------------------------------------------------------------------------------------
# The module
# ------------------------------------------------------------------------------------------------


class TorchActor(nn.Module):
    """The document's actor: ``net(state) * max_action`` with ``net`` = Linear-ReLU-...-Linear-Tanh."""

    # TorchScript and torch.export record the class by its qualified name (``__torch__.ddpg_jax.export.TorchActor``
    # in every actor.pt): it keeps the module path of its first exports, so the archives stay byte for byte.
    __module__ = "ddpg_jax.export"

    def __init__(
        self,
        obs_size: int = task.OBS_SIZE,
        action_size: int = task.ACTION_SIZE,
        hidden: Sequence[int] = (256, 256),
        max_action: float = 1.0,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        width = int(obs_size)
        for h in hidden:
            layers += [nn.Linear(width, int(h)), nn.ReLU()]
            width = int(h)
        layers += [nn.Linear(width, int(action_size)), nn.Tanh()]
        self.net = nn.Sequential(*layers)
        self.register_buffer("max_action", torch.tensor(float(max_action), dtype=torch.float32))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state) * self.max_action


def actor_layers(params: Mapping[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The Flax actor's ``(kernel (in, out), bias (out,))`` per layer, as float32 numpy, in order.

    Raises :class:`ExportError` unless ``params`` is ``{"Dense_0": ..., ..., "Dense_k": ...}`` with
    chained shapes from :data:`task.OBS_SIZE` inputs to :data:`task.ACTION_SIZE` outputs.
    """
    names = sorted(params, key=lambda k: (len(k), k))
    expected = [f"Dense_{i}" for i in range(len(names))]
    if names != expected or len(names) < 1:
        raise ExportError(f"actor parameters have layers {sorted(params)}; expected Dense_0..Dense_k (ddpg_jax.networks.Actor)")
    layers = []
    width = task.OBS_SIZE
    for name in expected:
        kernel = np.array(params[name]["kernel"], dtype=np.float32)  # copies: jax arrays are read-only
        bias = np.array(params[name]["bias"], dtype=np.float32)
        if kernel.ndim != 2 or kernel.shape[0] != width or bias.shape != (kernel.shape[1],):
            raise ExportError(f"actor layer {name}: kernel {kernel.shape}, bias {bias.shape}; expected kernel ({width}, n) and bias (n,)")
        if not (np.all(np.isfinite(kernel)) and np.all(np.isfinite(bias))):
            raise ExportError(f"actor layer {name} has non-finite weights: the checkpoint holds a diverged policy")
        layers.append((kernel, bias))
        width = kernel.shape[1]
    if width != task.ACTION_SIZE:
        raise ExportError(f"the actor's last layer has {width} outputs; the task has {task.ACTION_SIZE} actions")
    return layers


def torch_actor(params: Mapping[str, Any], max_action: float = 1.0) -> TorchActor:
    """A :class:`TorchActor` (eval mode, no grad) holding the Flax actor's weights (kernels transposed)."""
    layers = actor_layers(params)
    hidden = [k.shape[1] for k, _ in layers[:-1]]
    module = TorchActor(task.OBS_SIZE, task.ACTION_SIZE, hidden, max_action)
    linears = [m for m in module.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for linear, (kernel, bias) in zip(linears, layers):
            linear.weight.copy_(torch.from_numpy(np.ascontiguousarray(kernel.T)))
            linear.bias.copy_(torch.from_numpy(bias))
    return module.eval().requires_grad_(False)


def architecture(module: TorchActor) -> str:
    """``Sequential(Linear(24, 256), ReLU, ..., Tanh) * max_action``."""
    parts = []
    for m in module.net:
        parts.append(f"Linear({m.in_features}, {m.out_features})" if isinstance(m, nn.Linear) else type(m).__name__)
    return f"Sequential({', '.join(parts)}) * max_action"


def torchscript_bytes(module: TorchActor, metadata_json: str) -> bytes:
    """The TorchScript archive of ``module`` with ``metadata.json`` as an extra file."""
    buf = io.BytesIO()
    with torchscript_deprecation_silenced():
        scripted = torch.jit.script(module)
        torch.jit.save(scripted, buf, _extra_files={METADATA_FILE: metadata_json})
    return buf.getvalue()


def export_program(module: TorchActor, example_batch: int = EXAMPLE_BATCH) -> "torch.export.ExportedProgram":
    """``torch.export`` of ``module`` with a dynamic batch dimension (any batch >= 1)."""
    if example_batch < 2:
        raise ValueError(f"example_batch={example_batch}: torch.export needs an example batch >= 2 for a dynamic batch")
    example = torch.zeros(example_batch, module.net[0].in_features)
    batch = torch.export.Dim("batch", min=1)
    return torch.export.export(module, (example,), dynamic_shapes={"state": {0: batch}})


def program_bytes(module: TorchActor, metadata_json: str) -> bytes:
    """The ``.pt2`` archive of ``module``'s exported program with ``metadata.json`` as an extra file."""
    buf = io.BytesIO()
    torch.export.save(export_program(module), buf, extra_files={METADATA_FILE: metadata_json})
    return buf.getvalue()


# ------------------------------------------------------------------------------------------------
# Metadata
# ------------------------------------------------------------------------------------------------


def _floats(x) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=np.float64).ravel()]


def observation_layout() -> list[dict]:
    """:data:`task.OBS_LAYOUT` with each part's slice: name, size, scale, description, start, stop."""
    rows, start = [], 0
    for name, size, scale, description in task.OBS_LAYOUT:
        rows.append({"name": name, "size": size, "scale": scale, "description": description, "start": start, "stop": start + size})
        start += size
    return rows


def action_rule(env_config: task.ReachConfig) -> dict[str, str]:
    """The action rule of ``env_config.action_mode`` as text and formula."""
    if env_config.action_mode == "torque":
        return {
            "rule": "The joint torques are the clipped action times the effort limits, held for `decimation` physics steps.",
            "formula": "ctrl = clip(a, -1, 1) * effort_max",
        }
    p = float(env_config.action_exponent)
    if p == 1.0:
        return {
            "rule": (
                "The position-servo target (MuJoCo ctrl) is the current joint angles plus the clipped action times "
                "max_step, clipped to the joint limits; it is held for `decimation` physics steps (mj_step). The next "
                "observation's prev_action is clip(a, -1, 1)."
            ),
            "formula": "ctrl = clip(q + clip(a, -1, 1) * max_step, q_min, q_max); max_step = vel_max * physics_dt * decimation",
            "exponent": 1.0,
        }
    return {
        "rule": (
            "The position-servo target (MuJoCo ctrl) is the current joint angles plus sign(a) |a|^exponent of the "
            "clipped action times max_step, clipped to the joint limits; it is held for `decimation` physics steps "
            "(mj_step). The next observation's prev_action is clip(a, -1, 1)."
        ),
        "formula": (
            "a = clip(a, -1, 1); ctrl = clip(q + sign(a) * |a|**exponent * max_step, q_min, q_max); "
            "max_step = vel_max * physics_dt * decimation"
        ),
        "exponent": p,
    }


def build_metadata(
    run_config: Mapping[str, Any],
    *,
    step: int,
    module: TorchActor,
    evaluation: Mapping[str, Any] | None = None,
    files: ExportPaths | None = None,
    check: Mapping[str, Any] | None = None,
) -> dict:
    """Everything a consumer needs next to the network, from a run's ``config.json`` contents.

    Robot (name, D-H table, generated MJCF), the task it was trained for, observation order and
    scalings, action rule and max_step per joint, joint limits, the joint range starts and goals
    were drawn from (``training_range``), physics step and decimation, control rate, horizon,
    success radius, orientation-error convention, run id, final evaluation, checkpoint step, format version. Raises :class:`ExportError` when the run's robot or task cannot be rebuilt.
    """
    try:
        robot: Robot = robot_from_table(dict(run_config["robot"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ExportError(
            f"the run's config.json has no usable robot table ({type(err).__name__}: {err}); re-train with this version"
        ) from err
    env_fields = {f.name for f in dataclasses.fields(task.ReachConfig)}
    env_values = dict(run_config.get("env") or {})
    unknown = sorted(set(env_values) - env_fields)
    if unknown or not env_values:
        raise ExportError(
            f"the run's config.json 'env' section {'has unknown fields ' + str(unknown) if unknown else 'is missing'}; "
            "export it with the ddpg_jax version that trained it"
        )
    try:
        env_config = task.ReachConfig(**env_values).validate()
    except (TypeError, ValueError) as err:
        raise ExportError(f"the run's task config is invalid: {err}") from err
    train = flat_train(run_config) if run_config.get("train") else {}
    xml = mjcf.generate_mjcf(robot, timestep=env_config.physics_dt, actuator=env_config.action_mode)
    max_step = task.max_step(np.asarray(robot.vel_max, np.float64), env_config)
    control_dt = env_config.control_dt
    versions = {
        "ddpg_jax": _package_version(),
        "torch": torch.__version__,
        "mujoco": _module_version("mujoco"),
        "jax": _module_version("jax"),
    }
    linears = [m for m in module.net if isinstance(m, nn.Linear)]
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "exported_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "versions": versions,
        "run": {
            "run_id": run_config.get("run_id"),
            "created": run_config.get("created"),
            "checkpoint_step": int(step),
            "checkpoint_step_unit": "training chunks",
            "transitions": int(step) * int(train.get("chunk_steps", 0)) * int(train.get("num_envs", 0)) or None,
            "algo": train.get("algo"),
            "task": train.get("task"),
            "backend": train.get("backend"),
            "seed": train.get("seed"),
            "train_config": train,
        },
        "evaluation": dict(evaluation) if evaluation is not None else None,
        "task": task_metadata(env_config, train.get("task")),
        "network": {
            "architecture": architecture(module),
            "input": f"state: float32 (batch, {task.OBS_SIZE}) (the .pt also takes ({task.OBS_SIZE},))",
            "output": f"float32 (batch, {task.ACTION_SIZE}) in [-max_action, max_action]",
            "hidden": [m.out_features for m in linears[:-1]],
            "max_action": float(module.max_action),
            "dtype": "float32",
            "state_dict": {k: list(v.shape) for k, v in module.state_dict().items()},
        },
        "robot": {
            "name": robot.name,
            "title": robot.title,
            "joint_names": list(robot.joint_names),
            "dh_convention": "standard: T_i = Rz(q_i + theta_offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)",
            "table": robot.to_table(),
        },
        "mjcf": xml,
        "mjcf_options": {"timestep": env_config.physics_dt, "actuator": env_config.action_mode, "payload_body": False},
        "tcp_site": mjcf.TCP_SITE,
        "observation": {
            "size": task.OBS_SIZE,
            "dtype": "float32",
            "layout": observation_layout(),
            "formula": "obs = concat([part * scale for part in layout]) as float32, parts in this order",
            "sources": {
                "q": "MuJoCo data.qpos[0:6] (joint coordinates; D-H theta = q + theta_offset)",
                "qdot": "MuJoCo data.qvel[0:6]",
                "tcp_pos_error": f"data.site_xpos[site '{mjcf.TCP_SITE}'] - goal_pos",
                "tcp_rot_error": f"rotvec(goal_rot @ R_tcp.T), R_tcp = data.site_xmat[site '{mjcf.TCP_SITE}'].reshape(3, 3)",
                "prev_action": "the previous step's clip(a, -1, 1); zeros at an episode start",
                "note": "run mujoco.mj_kinematics (or mj_forward) before reading site poses: after mj_step they are those of the state before the step",
            },
            "goal": "goal_pos [m] and goal_rot (3x3) are the goal TCP pose in the base frame (training drew them as the TCP pose of a random joint configuration)",
        },
        "orientation_error_convention": task.ORIENTATION_ERROR_CONVENTION,
        "action": {
            "size": task.ACTION_SIZE,
            "mode": env_config.action_mode,
            **action_rule(env_config),
            "max_step": _floats(max_step),
            "max_step_unit": "rad per control step",
            "effort_max": _floats(robot.effort_max),
            "reset": "an episode starts at rest with ctrl = q0 (position mode) or 0 (torque mode) and prev_action = 0",
        },
        "joint_limits": {
            "names": list(robot.joint_names),
            "q_min": _floats(robot.q_min),
            "q_max": _floats(robot.q_max),
            "vel_max": _floats(robot.vel_max),
            "effort_max": _floats(robot.effort_max),
            "units": {"q_min": "rad", "q_max": "rad", "vel_max": "rad/s", "effort_max": "N m"},
        },
        "physics_dt": env_config.physics_dt,
        "decimation": env_config.decimation,
        "control_dt": control_dt,
        "control_rate_hz": 1.0 / control_dt,
        "horizon": env_config.horizon,
        "episode_s": env_config.horizon * control_dt,
        "success_radius": env_config.success_radius,
        "success": {
            "radius_m": env_config.success_radius,
            "settle_speed_m_s": env_config.settle_speed,
            "pose_task": env_config.pose_task,
            "orientation_tolerance_deg": env_config.orientation_tolerance_deg if env_config.pose_task else None,
        },
        "env_config": dataclasses.asdict(env_config),
        "training_range": {
            **task.training_range(robot.q_min, robot.q_max, env_config),
            "meaning": "starts and goals were drawn from [q_low, q_high] [rad] of each joint (env_config.sample_fraction)",
        },
    }
    transitions = meta["run"]["transitions"]
    if evaluation is not None and isinstance(evaluation.get("transitions"), int) and transitions:
        # eval.json is the run's final evaluation; an earlier --step is not the checkpoint it measured
        meta["run"]["evaluation_is_of_this_checkpoint"] = evaluation["transitions"] == transitions
    if files is not None:
        meta["files"] = {"torchscript": files.torchscript.name, "torch_export": files.program.name, "sidecar": files.sidecar.name}
    if check is not None:
        meta["export_check"] = dict(check)
    return utils.json_safe(meta)


def task_metadata(env_config: task.ReachConfig, trained_task: str | None = None) -> dict:
    """The task a policy was trained for: its name (the run's, else :func:`ddpg_jax.envs.task_of`),
    what it asks, the goal mode and speed, and the success test."""
    name = trained_task if trained_task in TASKS else task_of(env_config)
    moving = env_config.goal_mode == "moving"
    return {
        "name": name,
        "description": TASK_DESCRIPTIONS[name],
        "goal_mode": env_config.goal_mode,
        "goal_speed_m_s": env_config.goal_speed if moving else None,
        "pose_task": env_config.pose_task,
        "horizon": env_config.horizon,
    }


def _package_version() -> str:
    return ddpg_jax.__version__


def _module_version(name: str) -> str | None:
    mod = sys.modules.get(name)
    if mod is None:
        try:
            mod = importlib.import_module(name)
        except ImportError:
            return None
    return getattr(mod, "__version__", None)


def metadata_json(metadata: Mapping[str, Any]) -> str:
    return json.dumps(metadata, indent=2, allow_nan=False) + "\n"


# ------------------------------------------------------------------------------------------------
# Validation and writing
# ------------------------------------------------------------------------------------------------


def check_output(out: str | os.PathLike) -> ExportPaths:
    """Check that the three files can be written next to ``out`` (``*.pt``); raises :class:`ExportError`."""
    out = Path(out)
    if out.suffix != ".pt":
        raise ExportError(
            f"--out {out}: the TorchScript file must end in .pt (actor.pt2 and actor.json are written beside it); e.g. --out actor.pt"
        )
    paths = ExportPaths.from_out(out)
    folder = out.parent
    if not folder.exists():
        raise ExportError(f"--out {out}: folder {folder} does not exist; create it (mkdir -p {folder}) or choose another --out")
    if not folder.is_dir():
        raise ExportError(f"--out {out}: {folder} is not a folder; choose another --out")
    for p in paths.as_list():
        if p.is_dir():
            raise ExportError(f"--out {out}: {p} is a folder and would be replaced by a file; choose another --out")
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=f".{out.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise ExportError(f"--out {out}: cannot write in {folder} ({err.strerror or err}); choose a writable --out") from err
    return paths


def write_files(contents: Mapping[Path, bytes]) -> None:
    """Write each file to a temporary file in its folder, then move them all into place.

    If anything fails before the moves, the temporaries are removed and existing files keep
    their contents.
    """
    umask = os.umask(0)
    os.umask(umask)
    temps: list[tuple[str, Path]] = []
    try:
        for path, data in contents.items():
            fd, tmp = tempfile.mkstemp(dir=Path(path).parent, prefix=f".{Path(path).name}.", suffix=".tmp")
            temps.append((tmp, Path(path)))
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o666 & ~umask)
        while temps:
            tmp, path = temps[0]
            os.replace(tmp, path)
            temps.pop(0)
    finally:
        for tmp, _ in temps:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _jax_actions(params, hidden: Sequence[int], obs: np.ndarray) -> np.ndarray:
    return np.asarray(policy.actor_network(hidden).apply({"params": params}, obs))


def _torch_actions(module, obs: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return module(torch.from_numpy(obs)).numpy()


def float32_bound(
    layers: Sequence[tuple[np.ndarray, np.ndarray]], obs: np.ndarray, max_action: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The actor's exact actions on ``obs`` (float64, from the float32 weights) and a bound, per
    input and action, on how far *any* float32 evaluation of it can lie from them.

    ``layers`` are :func:`actor_layers`' ``(kernel, bias)``. Each dense layer sums ``n + 1`` products
    (fan-in n plus the bias); in any order, with or without fused multiply-adds, float32 errs by at
    most ``gamma = (n + 1) u / (1 - (n + 1) u)`` times the sum of the terms' magnitudes (Higham,
    *Accuracy and Stability of Numerical Algorithms*, 3.1), so with ``e`` the bound on the layer's
    inputs::

        e_out = e |W| + gamma (|h| |W| + e |W| + |b|)        (ReLU passes errors on unchanged)

    and the output ``tanh`` (slope ``1 - tanh^2``, at most ``1 - tanh(|z| - e)^2`` within ``e`` of
    ``z``) adds :data:`TANH_ABS_ERR` for its implementation, the ``* max_action`` one more rounding.
    Matrix-multiply kernels (MKL, oneDNN, Eigen, XLA) split and reorder the sums by shape, thread
    count and instruction set, so two correct float32 evaluations of one network can differ by far
    more than their typical 1e-7 where large terms cancel; the bound admits exactly those
    differences, and an error beyond it is a wrong module (a weight, a layer, an activation or a
    precision that is not float32), never rounding.
    """
    u = UNIT_ROUNDOFF
    h = np.asarray(obs, dtype=np.float64)
    e = np.zeros_like(h)
    z = h
    for i, (kernel, bias) in enumerate(layers):
        k, b = np.asarray(kernel, np.float64), np.asarray(bias, np.float64)
        n = k.shape[0] + 1
        gamma = n * u / (1.0 - n * u)
        z = h @ k + b
        e_k = e @ np.abs(k)
        e = e_k + gamma * (np.abs(h) @ np.abs(k) + e_k + np.abs(b))
        if i < len(layers) - 1:
            h = np.maximum(z, 0.0)
    t = np.tanh(z)
    slope = 1.0 - np.tanh(np.maximum(np.abs(z) - e, 0.0)) ** 2
    m = abs(float(max_action))
    bound = (slope * e + TANH_ABS_ERR) * m + u * np.abs(t) * m
    return t * float(max_action), bound


def outside_bound(out: np.ndarray, reference: np.ndarray, bound: np.ndarray) -> tuple[float, float, float]:
    """(largest |out - reference| / bound ratio, that error, that bound), with ``reference`` and
    ``bound`` from :func:`float32_bound`: a ratio above 1 is not float32 rounding."""
    err = np.abs(np.asarray(out, np.float64) - reference)
    ratio = err / bound
    i = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    return float(ratio[i]), float(err[i]), float(bound[i])


def _weights_mismatch(module: nn.Module, layers: Sequence[tuple[np.ndarray, np.ndarray]], max_action: float) -> str | None:
    """Which tensor of ``module`` (eager or read back) is not bit for bit the Flax one, else None."""
    state = {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}
    expected = {"max_action": np.float32(max_action)}
    for i, (kernel, bias) in enumerate(layers):
        expected[f"net.{2 * i}.weight"] = kernel.T
        expected[f"net.{2 * i}.bias"] = bias
    if sorted(state) != sorted(expected):
        return f"its tensors are {sorted(state)}, expected {sorted(expected)}"
    for name, want in expected.items():
        got = state[name]
        if got.dtype != np.float32 or got.shape != np.shape(want) or not np.array_equal(got, want):
            return f"{name} ({got.dtype}, {tuple(got.shape)}) is not the trained float32 tensor bit for bit"
    return None


def check_inputs(n: int = CHECK_INPUTS, seed: int = 0) -> np.ndarray:
    """Observations for the export's self-check: zeros plus standard-normal vectors, float32."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, task.OBS_SIZE)).astype(np.float32)
    obs[0] = 0.0
    return obs


def export_params(
    params: Mapping[str, Any],
    out: str | os.PathLike,
    *,
    run_config: Mapping[str, Any],
    step: int,
    evaluation: Mapping[str, Any] | None = None,
    max_action: float = 1.0,
) -> ExportResult:
    """Export Flax actor ``params`` with the metadata of ``run_config`` (a run's config.json) to ``out``.

    Checks the output and builds the torch module; then, on :func:`check_inputs`, checks the JAX
    policy, the eager module and the TorchScript and ``.pt2`` archives read back from memory: every
    action within :func:`float32_bound` of the exact (float64) actions, and every tensor of the
    three modules the trained one bit for bit. A form outside the bound is evaluated again, up to
    :data:`CHECK_ATTEMPTS` calls in all; one that recovers is named in ``ExportResult.retried`` and a
    ``RuntimeWarning``. Only then writes the three files. Raises :class:`ExportError` (nothing
    written) on any failure.
    """
    paths = check_output(out)
    layers = actor_layers(params)
    module = torch_actor(params, max_action)
    hidden = [k.shape[1] for k, _ in layers[:-1]]
    obs = check_inputs()
    exact, bound = float32_bound(layers, obs, max_action)
    retried: dict[str, int] = {}

    def checked(name: str, evaluate) -> np.ndarray:
        """``evaluate()``'s actions, once within the float32 bound (up to CHECK_ATTEMPTS calls)."""
        for attempt in range(CHECK_ATTEMPTS):
            actions = evaluate()
            ratio, err, limit = outside_bound(actions, exact, bound)
            if ratio <= 1.0:
                if attempt:
                    retried[name] = attempt
                return actions
        raise ExportError(
            f"the {name} computes other actions than the trained actor: |error| {err:.3g} against the float64 actions "
            f"where float32 rounding allows at most {limit:.3g} (over {obs.shape[0]} inputs, {CHECK_ATTEMPTS} evaluations); "
            "nothing was written"
        )

    def weights_checked(name: str, mod: nn.Module) -> None:
        wrong = _weights_mismatch(mod, layers, max_action)
        if wrong is not None:
            raise ExportError(f"the {name} does not hold the trained weights: {wrong}; nothing was written")

    weights_checked("eager torch module", module)
    jax_actions = checked("JAX policy", lambda: _jax_actions(params, hidden, obs) * np.float32(max_action))
    eager = checked("eager torch module", lambda: _torch_actions(module, obs))
    check = {
        "inputs": int(obs.shape[0]),
        "max_abs_diff_vs_jax": float(np.max(np.abs(eager - jax_actions))),
        "max_abs_err_vs_float64": {"jax": float(np.max(np.abs(jax_actions - exact))), "torch": float(np.max(np.abs(eager - exact)))},
        "float32_bound": {"max": float(np.max(bound)), "median": float(np.median(bound))},
        "criterion": "every action within float32_bound of the float64 actions; every tensor bit-exact",
        "evaluations_outside_bound": dict(retried),  # the JAX policy's and eager module's; the archives,
    }  # which embed this metadata, are checked after it is written (their retries: ExportResult.retried)
    meta = build_metadata(run_config, step=step, module=module, evaluation=evaluation, files=paths, check=check)
    text = metadata_json(meta)
    ts_bytes = torchscript_bytes(module, text)
    pt2_bytes = program_bytes(module, text)
    outputs = {"eager torch module": eager}
    with tempfile.TemporaryDirectory() as tmp:  # read both archives back before anything is written
        for name, data, loader in (("actor.pt", ts_bytes, load_torchscript), ("actor.pt2", pt2_bytes, load_program)):
            p = Path(tmp) / name
            p.write_bytes(data)
            loaded, loaded_meta = loader(p)
            if loaded_meta != meta:
                raise ExportError(f"the metadata read back from the {p.suffix} archive differs from what was written (a torch bug?)")
            weights_checked(f"{name} read back", loaded)
            outputs[f"{name} read back"] = checked(f"{name} read back", lambda m=loaded: _torch_actions(m, obs))
    if retried:
        warnings.warn(
            "the export's check computed actions outside float32 rounding with the "
            + ", ".join(f"{n} ({k} of {k + 1} calls)" for n, k in retried.items())
            + " and within it on the next call, the trained tensors bit for bit: a fault of this machine's CPU "
            "kernels on that call, not of the exported files",
            RuntimeWarning,
            stacklevel=2,
        )
    max_diff = max(float(np.max(np.abs(a - jax_actions))) for a in outputs.values())
    write_files({paths.torchscript: ts_bytes, paths.program: pt2_bytes, paths.sidecar: text.encode()})
    return ExportResult(paths, meta, max_diff, retried)


def export_run(run_dir: str | os.PathLike, out: str | os.PathLike, step: int | None = None) -> ExportResult:
    """Export the actor of a run directory's latest (or given) checkpoint to ``out`` (``*.pt``).

    The input first (the folder, config.json, eval.json, the checkpoint: every byte of its actor
    read back), then the output (:func:`check_output`). Raises ``ddpg_jax.runs.rundir.RunDirError``
    (not a run directory, config.json or eval.json unreadable), ``ddpg_jax.runs.checkpoint.CheckpointError``
    (no checkpoint, or it cannot be read) or :class:`ExportError` (bad output path, unusable run),
    each before anything is written; existing files are left untouched.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is not a folder: pass a training run directory (the --out of scripts/train.py)")
    run_config = read_run_config(run_dir)
    load_trainer_config(run_dir)  # a config.json this version reads
    latest = checkpoint.latest_step(run_dir)
    if latest is None:
        raise checkpoint.CheckpointError(
            f"{run_dir} has no checkpoint in {checkpoint.CHECKPOINT_DIR}/: the run stopped before its first save; "
            "resume it (scripts/train.py --resume) until it saves, or export another run"
        )
    if step is not None:
        saved = checkpoint.saved_steps(run_dir)
        if step not in saved:
            raise checkpoint.CheckpointError(f"{run_dir} has no checkpoint {step}; saved steps: {saved} (omit --step for the latest)")
    checkpoint.verify(run_dir, latest if step is None else step, "actor")
    eval_path = run_dir / EVAL_FILE
    evaluation = None
    if eval_path.is_file():
        try:
            evaluation = read_json_object(eval_path)
        except ValueError as err:
            raise RunDirError(f"{err}; delete or repair it, then export again") from err
    check_output(out)
    try:
        params, _, step = load_actor_params(run_dir, step)
    except checkpoint.CheckpointError as err:
        raise checkpoint.CheckpointError(f"{err}; or export another checkpoint (--step)") from err
    except (KeyError, TypeError, ValueError) as err:
        raise RunDirError(f"{run_dir}/config.json cannot be used ({type(err).__name__}: {err})") from err
    return export_params(params, out, run_config=run_config, step=int(step), evaluation=evaluation)


__all__ = [
    "CHECK_ATTEMPTS",
    "CHECK_INPUTS",
    "EXAMPLE_BATCH",
    "FORMAT",
    "FORMAT_VERSION",
    "METADATA_FILE",
    "TANH_ABS_ERR",
    "UNIT_ROUNDOFF",
    "ExportError",
    "ExportPaths",
    "ExportResult",
    "TorchActor",
    "actor_layers",
    "build_metadata",
    "check_inputs",
    "check_output",
    "export_params",
    "export_program",
    "export_run",
    "float32_bound",
    "load_program",
    "load_torchscript",
    "outside_bound",
    "torch_actor",
    "torchscript_deprecation_silenced",
    "write_files",
]
