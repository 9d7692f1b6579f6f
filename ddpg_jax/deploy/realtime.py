"""An exported actor drives the C MuJoCo arm in real time, paced to the wall clock.

    from ddpg_jax import realtime
    actor = realtime.load_actor("actor.pt")                       # TorchScript + its metadata
    result = realtime.run(actor, realtime.RealtimeConfig(duration_s=10), realtime.GoalConfig("circle"))
    paths = realtime.save_report(result, "runs/x/realtime")       # realtime.json, realtime.png, realtime_trace.npz

Everything the loop needs comes from the actor's metadata (``ddpg_jax.export.build_metadata``): the
robot's D-H table and the MJCF generated from it (checked against this version's generator), the
physics step and decimation (so the control rate: 60 Hz for the default training setting), the
observation layout and scalings, and the action rule with its per-joint ``max_step`` and limits.
The arm is :class:`ddpg_jax.envs.cpu.CpuReachEnv`'s model and data; each cycle

1. builds the observation from the metadata's layout out of MuJoCo's state (joint angles and
   speeds, the TCP site's pose against the goal pose, the previous action),
2. runs the TorchScript actor under ``torch.inference_mode`` (one thread),
3. applies the metadata's action rule (``ctrl = clip(q + clip(a, -1, 1) * max_step, q_min, q_max)``
   for position servos) and runs ``decimation`` ``mj_step`` calls, as ``CpuReachEnv.step`` does
   (``tests/test_realtime.py`` replays the recorded actions through it: same joint angles),
4. moves the goal (fixed, a sequence of random reachable goals, a circle or a figure-eight).

``CpuReachEnv.step`` itself is not called: its reward bookkeeping (a numpy rotation-vector in
float64) is not needed to control the arm; the observation here takes the rotation error
through MuJoCo's ``mju_mat2Quat`` and equals the env's to float32 precision (tested).

Pacing: cycle k is due at ``t0 + k * period``. The loop sleeps until ``spin_s`` before the
deadline and spins the rest (``time.sleep`` overshoots with Linux's default 50 us
timer slack, which the loop sets to 1 ns). A cycle misses its deadline when its work ends after
the next cycle is due; when the loop falls more than ``max_lag_cycles`` periods behind it re-anchors
the schedule instead of running a burst of catch-up cycles (the report counts the skipped periods).

Interference: the garbage collector is frozen (``gc.freeze``: everything allocated before the loop
is never scanned) and disabled during the loop, and collects only between goals, in a cycle's slack
(``gc_mode``); ``sys.setswitchinterval`` is lowered (``switch_interval_s``, 0.25 ms instead of 5 ms)
so a thread holding the GIL (the online learner, a status printer) hands it back quickly; while
learning, every other thread of the process but the learner's Python thread (which takes the GIL:
a GIL holder kept off the CPU would stall the control thread) runs at ``learn_nice`` (nice 10),
so the OS prefers the control thread to the learner's XLA compute threads; ``rt_priority`` > 0 puts the control thread under ``SCHED_FIFO`` (Linux, needs
root or CAP_SYS_NICE) for the duration of the loop. ``benchmarks/realtime_loop.py`` measures each.

Live status and the interactive viewer are served in a cycle's slack (only when at least
``SLACK_FOR_HOUSEKEEPING_S`` remains before the next deadline), never inside the timed work.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import gc
import json
import math
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from ddpg_jax.core import utils
from ddpg_jax.envs import task
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import Robot, RobotTableError, robot_from_table

GOAL_MODES = ("fixed", "random", "circle", "figure8")
PATH_MODES = ("circle", "figure8")
GC_MODES = ("between-goals", "never", "normal")
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
OBS_PARTS = {"q": 6, "qdot": 6, "tcp_pos_error": 3, "tcp_rot_error": 3, "prev_action": 6}
"""Observation parts this runner can build from MuJoCo's state, with their sizes."""
SLACK_FOR_HOUSEKEEPING_S = 2e-3
"""Status lines, viewer syncs and between-goal collections run only with this much slack left."""
PATH_SAMPLES = 256
"""Points per lap at which a circle / figure-eight is solved by inverse kinematics (reachability,
joint speeds, and the goal orientation along the path)."""
IK_TOLERANCE = 1e-3
"""A path point is reachable when position-only IK gets the TCP within this distance [m]."""
PATH_SPEED_MARGIN = 0.8
"""A path may need at most this fraction of each joint's speed limit (the policy needs headroom)."""
FLOOR_CLEARANCE = 0.05
"""Default paths (no --center) keep the goal this far above the floor plane z = 0 [m]."""
TRACE_FILE = "realtime_trace.npz"
REPORT_FILE = "realtime.json"
PLOT_FILE = "realtime.png"
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


class RealtimeError(utils.FieldError):
    """The real-time run cannot be done as asked; the message says what is wrong and how to fix it.

    Errors of a config field carry ``field`` (its name), ``value`` and ``allowed``, so a script can
    name its own flag for it."""


# ------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RealtimeConfig:
    """How the control loop runs (the rate itself comes from the actor's metadata)."""

    duration_s: float = 10.0
    """Wall-clock length of the run [s] (cycles = duration x control rate)."""
    paced: bool = True
    """Pace cycles to the wall clock; False runs them back to back (the unpaced cycle cost)."""
    spin_s: float = 2e-4
    """Sleep until this long before each deadline, then spin on the clock [s]."""
    max_lag_cycles: int = 3
    """When the loop is this many periods behind, re-anchor the schedule instead of catching up."""
    gc_mode: str = "between-goals"
    """``between-goals``: gc frozen and disabled, one collection after each goal change, in slack
    (moving goals: at each training-horizon boundary);
    ``never``: frozen and disabled for the whole loop; ``normal``: Python's default (for comparison)."""
    switch_interval_s: float = 2.5e-4
    """``sys.setswitchinterval`` during the loop [s] (Python's default is 5 ms); 0 leaves it."""
    timer_slack_ns: int = 1
    """Linux timer slack of the control thread during the loop [ns] (0 leaves it; default 50 us)."""
    rt_priority: int = 0
    """``SCHED_FIFO`` priority of the control thread during the loop (1-99; 0 = normal scheduling)."""
    learn_nice: int = 10
    """While learning, the other threads (but the learner's Python thread) get this nice value (0 = leave them)."""
    torch_threads: int = 1
    """torch intra-op threads for inference (batch 1: more threads only add overhead)."""
    status_every_s: float = 0.5
    """Interval of live status callbacks [s] (0 = none)."""
    viewer_fps: float = 30.0
    """Largest rate of interactive-viewer updates [Hz]."""

    def validate(self) -> "RealtimeConfig":
        """Raise :class:`RealtimeError` naming the bad field and what is allowed; return self."""
        checks = [
            ("duration_s", _finite(self.duration_s) and self.duration_s > 0, "a positive number of seconds"),
            ("spin_s", _finite(self.spin_s) and 0 <= self.spin_s <= 0.01, "in [0, 0.01] s"),
            ("max_lag_cycles", _int(self.max_lag_cycles) and self.max_lag_cycles >= 1, "an integer >= 1"),
            ("gc_mode", self.gc_mode in GC_MODES, f"one of {list(GC_MODES)}"),
            (
                "switch_interval_s",
                _finite(self.switch_interval_s) and 0 <= self.switch_interval_s <= 0.1,
                "in [0, 0.1] s (0 = leave Python's)",
            ),
            ("timer_slack_ns", _int(self.timer_slack_ns) and self.timer_slack_ns >= 0, "an integer >= 0 (0 = leave it)"),
            ("rt_priority", _int(self.rt_priority) and 0 <= self.rt_priority <= 99, "an integer in [0, 99] (0 = off)"),
            ("learn_nice", _int(self.learn_nice) and 0 <= self.learn_nice <= 19, "an integer in [0, 19]"),
            ("torch_threads", _int(self.torch_threads) and self.torch_threads >= 1, "an integer >= 1"),
            ("status_every_s", _finite(self.status_every_s) and self.status_every_s >= 0, ">= 0 s (0 = no status)"),
            ("viewer_fps", _finite(self.viewer_fps) and self.viewer_fps > 0, "> 0 Hz"),
        ]
        _raise_first(checks, self)
        return self


@dataclasses.dataclass(frozen=True)
class GoalConfig:
    """Where the goal is: fixed, a sequence of random reachable goals, or moving along a path."""

    mode: str = "random"
    """``fixed`` (one goal), ``random`` (a sequence of random reachable goals), ``circle`` or
    ``figure8`` (a moving goal, the case for which the document prefers learning to re-solving IK)."""
    goal: tuple[float, float, float] | None = None
    """Fixed mode: goal position [m] in the base frame (default: the TCP of a random configuration)."""
    start: tuple[float, float, float, float, float, float] | None = None
    """Start joint configuration [rad] (default: random, or the path centre's configuration)."""
    center: tuple[float, float, float] | None = None
    """Path modes: centre of the path [m] (default: the TCP of a random configuration whose path is reachable)."""
    radius: float = 0.1
    """Path modes: circle radius / half-width of the figure-eight [m]."""
    speed: float = 0.1
    """Path modes: mean goal speed along the path [m/s]."""
    plane: str = "xy"
    """Path modes: plane of the path (``xy`` horizontal, ``xz``, ``yz``)."""
    hold_s: float = 0.5
    """Random mode: a reached goal is held this long before the next one [s]."""
    timeout_s: float = 5.0
    """Random mode: a goal not reached within this time is given up [s]."""
    seed: int = 0
    """Seed of the start configuration and the goals."""

    def validate(self) -> "GoalConfig":
        """Raise :class:`RealtimeError` naming the bad field and what is allowed; return self."""
        checks = [
            ("mode", self.mode in GOAL_MODES, f"one of {list(GOAL_MODES)}"),
            ("goal", self.goal is None or _vec_ok(self.goal, 3), "three finite numbers x y z [m]"),
            ("start", self.start is None or _vec_ok(self.start, 6), "six finite joint angles [rad]"),
            ("center", self.center is None or _vec_ok(self.center, 3), "three finite numbers x y z [m]"),
            ("radius", _finite(self.radius) and self.radius > 0, "a positive distance [m]"),
            ("speed", _finite(self.speed) and self.speed > 0, "a positive speed [m/s]"),
            ("plane", self.plane in PLANES, f"one of {list(PLANES)}"),
            ("hold_s", _finite(self.hold_s) and self.hold_s >= 0, ">= 0 s"),
            ("timeout_s", _finite(self.timeout_s) and self.timeout_s > 0, "> 0 s"),
            ("seed", _int(self.seed), "an integer"),
        ]
        _raise_first(checks, self)
        if self.goal is not None and self.mode != "fixed":
            raise RealtimeError(
                f"a goal position {list(self.goal)} is for mode 'fixed' (this is mode {self.mode!r})",
                "goal",
                self.goal,
                "only with mode fixed",
            )
        if self.center is not None and self.mode not in PATH_MODES:
            raise RealtimeError(
                f"a path centre {list(self.center)} is for modes 'circle' and 'figure8' (this is mode {self.mode!r})",
                "center",
                self.center,
                "only with mode circle or figure8",
            )
        return self


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _vec_ok(v, n: int) -> bool:
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return arr.shape == (n,) and bool(np.all(np.isfinite(arr)))


def _raise_first(checks, obj):
    for name, ok, allowed in checks:
        if not ok:
            value = getattr(obj, name)
            raise RealtimeError(f"{type(obj).__name__}.{name}={value!r} is not allowed: {allowed}", name, value, allowed)


# ------------------------------------------------------------------------------------------------
# The exported actor
# ------------------------------------------------------------------------------------------------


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
    from ddpg_jax.deploy.export import FORMAT, FORMAT_VERSION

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
        from ddpg_jax.deploy import export as export_lib  # imports torch
    except ImportError as err:
        raise RealtimeError(
            f'running an exported actor needs PyTorch ({err}): pip install ".[export]" in a clone, or pip install "ddpg_jax[export]"'
        ) from err
    loader = export_lib.load_torchscript if path.suffix == ".pt" else export_lib.load_program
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
    from ddpg_jax.envs import TASK_DESCRIPTIONS, task_of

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


# ------------------------------------------------------------------------------------------------
# The arm: C MuJoCo state -> observation (from the metadata), action rule, physics
# ------------------------------------------------------------------------------------------------


class RealtimeArm:
    """The metadata's arm on :class:`CpuReachEnv`'s model, with the observation and action rule read
    from the metadata. ``observe`` / ``act`` touch preallocated buffers only.

    Attributes: ``env`` (the CpuReachEnv), ``model`` / ``data``, ``robot``, ``env_config`` (the
    trained task's), ``control_dt``, ``decimation``, ``max_step``, ``q_min`` / ``q_max`` (6,).
    """

    def __init__(self, meta: dict, seed: int = 0):
        check_metadata(meta)
        try:
            robot = robot_from_table(dict(meta["robot"]["table"]))
        except (RobotTableError, KeyError, TypeError, ValueError) as err:
            raise RealtimeError(f"the actor's robot table is unusable ({err}); re-export the run") from err
        try:
            env_config = task.ReachConfig(**meta["env_config"]).validate()
        except (TypeError, ValueError) as err:
            raise RealtimeError(f"the actor's env_config is not a task config of this version ({err}); re-export the run") from err
        if abs(meta["physics_dt"] - env_config.physics_dt) > 1e-15 or meta["decimation"] != env_config.decimation:
            raise RealtimeError(
                "the actor's physics_dt / decimation disagree with its env_config: the metadata is corrupt; re-export the run"
            )
        expected = mjcf.generate_mjcf(robot, timestep=env_config.physics_dt, actuator=env_config.action_mode)
        if expected != meta["mjcf"]:
            raise RealtimeError(
                "the MJCF in the actor's metadata differs from the one this version generates from the same D-H table "
                "(the generator or the table changed since the export): re-export the run with this version"
            )
        self.robot: Robot = robot
        self.env_config = env_config
        # The runner sets goals itself and carries no payload; the physics is the trained one.
        self.env = CpuReachEnv(
            robot, dataclasses.replace(env_config, goal_mode="fixed", payload_mass_max=0.0, terminate_on_success=False), seed=seed
        )
        self.model, self.data = self.env.model, self.env.data
        self.site = self.model.site(meta["tcp_site"]).id
        self.control_dt = float(meta["control_dt"])
        self.decimation = int(meta["decimation"])
        self.mode = meta["action"]["mode"]
        if self.mode not in task.ACTION_MODES:
            raise RealtimeError(f"the actor's action mode {self.mode!r} is unknown; allowed: {list(task.ACTION_MODES)}")
        self.max_step = self._joint_vector(meta["action"]["max_step"], "action.max_step")
        self.exponent = float(meta["action"].get("exponent", 1.0))  # exports before the exponent: the linear rule
        if self.exponent != env_config.action_exponent:
            raise RealtimeError(
                f"the actor's action exponent {self.exponent!r} disagrees with its env_config's "
                f"{env_config.action_exponent!r}: the metadata is corrupt; re-export the run"
            )
        self.q_min = self._joint_vector(meta["joint_limits"]["q_min"], "joint_limits.q_min")
        self.q_max = self._joint_vector(meta["joint_limits"]["q_max"], "joint_limits.q_max")
        self.effort_max = self._joint_vector(meta["joint_limits"]["effort_max"], "joint_limits.effort_max")
        if not np.allclose(self.max_step, task.max_step(self.env.vel_max, env_config), rtol=1e-9, atol=0):
            raise RealtimeError("the actor's max_step disagrees with its robot's speed limits x control period: re-export the run")
        if meta["orientation_error_convention"] != task.ORIENTATION_ERROR_CONVENTION:
            raise RealtimeError(
                f"the actor's orientation error is {meta['orientation_error_convention']!r}; this runner builds "
                f"{task.ORIENTATION_ERROR_CONVENTION!r}: re-export the run"
            )
        self.layout = self._read_layout(meta["observation"])
        self.obs_size = int(meta["observation"]["size"])
        self._obs64 = np.zeros(self.obs_size)
        self.obs = np.zeros(self.obs_size, np.float32)
        """The observation buffer ``observe`` fills (its torch view is what the actor reads)."""
        self._rerr = np.zeros((3, 3))
        self._quat = np.zeros(4)
        self._rot_part = np.zeros(3)
        self._ctrl = np.zeros(6)
        self._jacp = np.zeros((3, self.model.nv))
        self._ik_data = mujoco.MjData(self.model)
        self.tcp_speed = 0.0

    @staticmethod
    def _joint_vector(values, name) -> np.ndarray:
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            raise RealtimeError(f"the actor's metadata {name} is {values!r}; expected six finite numbers")
        return arr

    @staticmethod
    def _read_layout(observation: dict) -> list[tuple[str, slice, float]]:
        rows, stop = [], 0
        for row in observation["layout"]:
            name, size, scale = row.get("name"), row.get("size"), row.get("scale")
            if name not in OBS_PARTS:
                raise RealtimeError(f"the actor's observation has a part {name!r} this runner cannot build; known: {sorted(OBS_PARTS)}")
            if size != OBS_PARTS[name] or not _finite(scale) or row.get("start") != stop:
                raise RealtimeError(f"the actor's observation part {row!r} is inconsistent (size {OBS_PARTS[name]} expected, contiguous)")
            rows.append((name, slice(stop, stop + size), float(scale)))
            stop += size
        if stop != observation["size"]:
            raise RealtimeError(f"the actor's observation layout covers {stop} values; its size is {observation['size']}")
        return rows

    # ---------------------------------------------------------------- state
    def reset(self, q0) -> None:
        """The arm at rest at joint angles ``q0`` (6,), servo target ``q0`` (``CpuReachEnv.reset_to``)."""
        q0 = np.asarray(q0, np.float64)
        self.env.reset_to(q0, q0)
        self._update_kinematics()

    def set_state(self, q, qdot) -> None:
        """Joint angles and speeds (for tests and tools); site poses and TCP speed follow."""
        self.data.qpos[:] = q
        self.data.qvel[:] = qdot
        self._update_kinematics()

    @property
    def tcp_pos(self) -> np.ndarray:
        """TCP position (3,) of the current state (a view: copy it to keep it)."""
        return self.data.site_xpos[self.site]

    def tcp_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation of joint configuration ``q`` (MuJoCo, not the live state)."""
        return self.env.tcp_pose(q)

    def _update_kinematics(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, None, self.site)
        v = self._jacp @ d.qvel
        self.tcp_speed = math.sqrt(float(v @ v))

    # ---------------------------------------------------------------- observation
    def observe(self, goal_pos: np.ndarray, goal_rot: np.ndarray, prev_action: np.ndarray) -> np.ndarray:
        """Fill and return :attr:`obs` (float32) for the current state, in the metadata's layout."""
        d = self.data
        tcp_pos = d.site_xpos[self.site]
        mujoco.mju_mulMatMatT(self._rerr, goal_rot, d.site_xmat[self.site].reshape(3, 3))
        mujoco.mju_mat2Quat(self._quat, self._rerr.reshape(9))
        w, x, y, z = self._quat
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        sin_half = math.sqrt(x * x + y * y + z * z)
        # rotvec = axis * angle, angle = 2 atan2(sin_half, w); its limit at 0 is 2 v / w (as task.observe).
        scale = 2.0 * math.atan2(sin_half, w) / sin_half if sin_half > 1e-7 else 2.0 / max(w, 1e-12)
        rot = self._rot_part
        rot[0], rot[1], rot[2] = x * scale, y * scale, z * scale
        out = self._obs64
        for name, sl, s in self.layout:
            if name == "q":
                np.multiply(d.qpos, s, out=out[sl])
            elif name == "qdot":
                np.multiply(d.qvel, s, out=out[sl])
            elif name == "tcp_pos_error":
                np.subtract(tcp_pos, goal_pos, out=out[sl])
                if s != 1.0:
                    out[sl] *= s
            elif name == "tcp_rot_error":
                np.multiply(rot, s, out=out[sl])
            else:  # prev_action
                np.multiply(prev_action, s, out=out[sl])
        self.obs[:] = out
        return self.obs

    # ---------------------------------------------------------------- action
    def act(self, action: np.ndarray) -> None:
        """The metadata's action rule for ``action`` (6,) (clipped to [-1, 1] here), then
        ``decimation`` physics steps; site poses and TCP speed of the new state follow."""
        m, d = self.model, self.data
        a = np.clip(action, -1.0, 1.0)
        if self.mode == "position":
            if self.exponent != 1.0:
                a = np.sign(a) * np.abs(a) ** self.exponent
            np.multiply(a, self.max_step, out=self._ctrl)
            self._ctrl += d.qpos
            np.clip(self._ctrl, self.q_min, self.q_max, out=self._ctrl)
        else:
            np.multiply(a, self.effort_max, out=self._ctrl)
        d.ctrl[:] = self._ctrl
        for _ in range(self.decimation):
            mujoco.mj_step(m, d)
        self._update_kinematics()

    # ---------------------------------------------------------------- inverse kinematics (set-up only)
    def position_ik(self, target, q_init, iters: int = 200, damping: float = 0.02) -> tuple[np.ndarray, float]:
        """Joint angles (6,) within the limits whose TCP is nearest ``target`` (3,) by damped least
        squares from ``q_init``, and the remaining distance [m]. For set-up, not the loop."""
        m, d = self.model, self._ik_data
        q = np.clip(np.asarray(q_init, np.float64).copy(), self.q_min, self.q_max)
        target = np.asarray(target, np.float64)
        jac = np.zeros((3, m.nv))
        err_norm = math.inf
        for _ in range(iters):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err = target - d.site_xpos[self.site]
            err_norm = float(np.linalg.norm(err))
            if err_norm < 1e-5:
                break
            mujoco.mj_jacSite(m, d, jac, None, self.site)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(3), err)
            biggest = float(np.max(np.abs(dq)))
            if biggest > 0.2:
                dq *= 0.2 / biggest
            q = np.clip(q + dq, self.q_min, self.q_max)
        return q, err_norm


# ------------------------------------------------------------------------------------------------
# Goals
# ------------------------------------------------------------------------------------------------


class GoalPlan:
    """The goal over the run. ``goal_pos`` / ``goal_rot`` are arrays updated in place by
    :meth:`update` (called once per cycle with the sim time at the end of the cycle).

    Fixed and random goals are the TCP poses of joint configurations (as in training), so they are
    reachable by construction; a given fixed position and every point of a path are solved by
    position-only IK at set-up, and a path also has to stay within ``PATH_SPEED_MARGIN`` of the joint
    speed limits; its goal orientation is the IK solution's along the path.
    """

    def __init__(self, arm: RealtimeArm, config: GoalConfig):
        self.config = config = config.validate()
        self.arm = arm
        self.rng = np.random.default_rng(config.seed)
        self.mode = config.mode
        self.segment = 0
        """Goal number (a new one when the goal changes; path modes: a new one every training horizon)."""
        self.goal_pos = np.zeros(3)
        self.goal_rot = np.eye(3)
        self.events: list[dict] = []
        """Per goal: {"segment", "t_start", "goal", "reached", "t_reached", "time_to_reach_s", ...}."""
        self.changed = False
        lo, hi = task.sample_range(arm.q_min, arm.q_max, arm.env_config)
        self._lo, self._hi = lo, hi
        if config.start is not None:
            q0 = np.asarray(config.start, np.float64)
            if np.any(q0 < arm.q_min) or np.any(q0 > arm.q_max):
                raise RealtimeError(f"--start {q0.tolist()} is outside the joint limits {arm.q_min.tolist()} .. {arm.q_max.tolist()}")
        else:
            q0 = None
        self.details: dict[str, Any] = {"mode": self.mode}
        if self.mode in PATH_MODES:
            self._plan_path(q0)
        else:
            self.q0 = q0 if q0 is not None else self.rng.uniform(lo, hi)
            if self.mode == "fixed" and config.goal is not None:
                q_goal, err = arm.position_ik(config.goal, self.q0)
                if err > IK_TOLERANCE:
                    q_goal, err = self._ik_restarts(config.goal, err)
                if err > IK_TOLERANCE:
                    raise RealtimeError(
                        f"--goal {list(config.goal)} is out of reach: the nearest TCP position is {err:.3f} m away; choose a goal inside the workspace"
                    )
                pos, rot = arm.tcp_pose(q_goal)
                self._set_goal(np.asarray(config.goal, np.float64), rot)
            else:
                self._set_goal(*self._random_goal(arm.tcp_pose(self.q0)[0]))
            self._new_event(0.0)
        self.details["start_q"] = self.q0.tolist()

    # ---------------------------------------------------------------- fixed / random
    def _random_goal(self, from_pos) -> tuple[np.ndarray, np.ndarray]:
        """The TCP pose of a random configuration at least min_goal_distance from ``from_pos`` (training's rule)."""
        cfg = self.arm.env_config
        cands = self.rng.uniform(self._lo, self._hi, (cfg.goal_candidates, 6))
        poses = [self.arm.tcp_pose(c) for c in cands]
        gaps = np.array([np.linalg.norm(p - from_pos) for p, _ in poses])
        ok = gaps >= cfg.min_goal_distance
        pick = int(np.argmax(ok)) if np.any(ok) else int(np.argmax(gaps))
        return poses[pick]

    def _ik_restarts(self, target, best_err, tries: int = 20) -> tuple[np.ndarray, float]:
        best_q = None
        for _ in range(tries):
            q, err = self.arm.position_ik(target, self.rng.uniform(self.arm.q_min, self.arm.q_max))
            if err < best_err:
                best_q, best_err = q, err
            if err <= IK_TOLERANCE:
                break
        return best_q, best_err

    def _set_goal(self, pos, rot) -> None:
        self.goal_pos[:] = pos
        self.goal_rot[:] = rot

    def _new_event(self, t: float) -> None:
        self.events.append(
            {
                "segment": self.segment,
                "t_start": t,
                "goal": self.goal_pos.tolist(),
                "reached": False,
                "t_reached": None,
                "time_to_reach_s": None,
                "min_dist_m": math.inf,
            }
        )

    # ---------------------------------------------------------------- paths
    def _path_points(self, center, n: int) -> tuple[np.ndarray, float]:
        """(n, 3) points of one lap from phase 0, and the lap time [s] at the configured mean speed."""
        cfg = self.config
        i, j = PLANES[cfg.plane]
        theta = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        pts = np.tile(np.asarray(center, np.float64), (n, 1))
        if self.mode == "circle":
            pts[:, i] += cfg.radius * np.cos(theta)
            pts[:, j] += cfg.radius * np.sin(theta)
            length = 2 * np.pi * cfg.radius
        else:  # figure-eight (lemniscate of Gerono): x = r sin t, y = r sin t cos t
            pts[:, i] += cfg.radius * np.sin(theta)
            pts[:, j] += cfg.radius * np.sin(theta) * np.cos(theta)
            fine = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
            length = float(np.mean(np.hypot(np.cos(fine), np.cos(2 * fine)))) * 2 * np.pi * cfg.radius
        return pts, length / cfg.speed

    def path_point(self, t: float) -> np.ndarray:
        """Goal position (3,) at sim time ``t`` [s] along the planned path."""
        cfg = self.config
        i, j = PLANES[cfg.plane]
        theta = self._omega * t
        p = self._center.copy()
        if self.mode == "circle":
            p[i] += cfg.radius * math.cos(theta)
            p[j] += cfg.radius * math.sin(theta)
        else:
            p[i] += cfg.radius * math.sin(theta)
            p[j] += cfg.radius * math.sin(theta) * math.cos(theta)
        return p

    def _solve_path(self, center, q_center) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """IK of every path point, warm-started along the path; (qs, rots, "") or (None, None, why)."""
        arm = self.arm
        pts, lap_s = self._path_points(center, PATH_SAMPLES)
        qs, rots = np.zeros((PATH_SAMPLES, 6)), np.zeros((PATH_SAMPLES, 3, 3))
        q = q_center
        for k, p in enumerate(pts):
            q, err = arm.position_ik(p, q)
            if err > IK_TOLERANCE:
                return None, None, f"point {np.round(p, 3).tolist()} is out of reach (nearest TCP {err:.3f} m away)"
            qs[k], rots[k] = q, arm.tcp_pose(q)[1]
        closing = np.abs(qs[0] - qs[-1])  # the lap must close without a jump of the IK branch
        dq = np.abs(np.diff(np.vstack([qs, qs[:1]]), axis=0)) / (lap_s / PATH_SAMPLES)
        ratio = float(np.max(dq / arm.env.vel_max))
        if ratio > PATH_SPEED_MARGIN or float(np.max(closing)) > 0.5:
            return (
                None,
                None,
                (
                    f"the path needs joint speeds up to {ratio:.0%} of the limits (at most {PATH_SPEED_MARGIN:.0%}): "
                    "lower --speed or --radius, or move --center"
                ),
            )
        return qs, rots, ""

    def _plan_path(self, q0) -> None:
        cfg, arm = self.config, self.arm
        if cfg.center is not None:
            center = np.asarray(cfg.center, np.float64)
            q_seed = q0 if q0 is not None else self.rng.uniform(self._lo, self._hi)
            q_center, err = arm.position_ik(center, q_seed)
            if err > IK_TOLERANCE:
                q_center, err = self._ik_restarts(center, err)
            if err > IK_TOLERANCE:
                raise RealtimeError(f"--center {list(cfg.center)} is out of reach (nearest TCP {err:.3f} m away)")
            qs, rots, why = self._solve_path(center, q_center)
            if qs is None:
                raise RealtimeError(
                    f"the {cfg.mode} of radius {cfg.radius} m around {list(cfg.center)} in the {cfg.plane} plane cannot be followed: {why}"
                )
        else:
            why = ""
            for _ in range(100):
                q_center = self.rng.uniform(self._lo, self._hi)
                center = arm.tcp_pose(q_center)[0]
                if center[2] - cfg.radius < FLOOR_CLEARANCE:
                    why = f"the path around {np.round(center, 3).tolist()} would dip below z = {FLOOR_CLEARANCE} m"
                    continue
                qs, rots, why = self._solve_path(center, q_center)
                if qs is not None:
                    break
            else:
                raise RealtimeError(
                    f"no reachable {cfg.mode} of radius {cfg.radius} m at {cfg.speed} m/s was found around 100 random "
                    f"configurations (last: {why}); lower --radius or --speed, or give --center"
                )
        self._center = center
        _, lap_s = self._path_points(center, 8)
        self.lap_s = lap_s
        self._omega = 2 * np.pi / lap_s
        self._rots = rots
        self.q0 = q0 if q0 is not None else q_center
        self._set_goal(self.path_point(0.0), rots[0])
        self.details.update(
            center=center.tolist(),
            radius=cfg.radius,
            speed=cfg.speed,
            plane=cfg.plane,
            lap_s=lap_s,
            max_joint_speed_fraction=float(np.max(np.abs(np.diff(qs, axis=0)) / (lap_s / PATH_SAMPLES) / arm.env.vel_max)),
        )
        self._horizon_steps = arm.env_config.horizon
        self._new_event(0.0)

    # ---------------------------------------------------------------- per cycle
    def move_to(self, t: float) -> None:
        """Path modes: the goal pose at sim time ``t`` (position on the path, the IK solution's orientation)."""
        self.goal_pos[:] = self.path_point(t)
        theta = (self._omega * t) % (2 * np.pi)
        self.goal_rot[:] = self._rots[int(theta / (2 * np.pi) * PATH_SAMPLES) % PATH_SAMPLES]

    def update(self, k: int, t: float, dist: float, tcp_speed: float) -> bool:
        """Advance to sim time ``t`` after cycle ``k`` whose end state is ``dist`` [m] from the goal
        valid at ``t`` and moves at ``tcp_speed``. Returns True when the next cycle gets a new goal
        (``goal_pos`` / ``goal_rot`` / ``segment`` already changed)."""
        ev = self.events[-1]
        if dist < ev["min_dist_m"]:
            ev["min_dist_m"] = dist
        cfg = self.arm.env_config
        success = dist < cfg.success_radius and tcp_speed < cfg.settle_speed
        if self.mode in PATH_MODES:
            if (k + 1) % self._horizon_steps == 0:  # training's episode length, for online learning
                self.segment += 1
                return True
            return False
        if success and not ev["reached"]:
            ev.update(reached=True, t_reached=t, time_to_reach_s=t - ev["t_start"])
        if self.mode == "random":
            held = ev["reached"] and t - ev["t_reached"] >= self.config.hold_s
            if held or (not ev["reached"] and t - ev["t_start"] >= self.config.timeout_s):
                ev["t_end"] = t
                self.segment += 1
                self._set_goal(*self._random_goal(self.goal_pos))
                self._new_event(t)
                return True
        return False

    def summary(self, t_end: float) -> dict:
        """Goals reached / total and per-goal times (fixed and random modes); laps (path modes)."""
        out = dict(self.details)
        if self.mode in PATH_MODES:
            out.update(laps=t_end / self.lap_s, goals_reached=None, goals_total=None)
            return out
        # A goal chosen by the very last cycle was never driven to: it is not part of the run.
        events = [dict(e, min_dist_m=float(e["min_dist_m"])) for e in self.events if e["t_start"] < t_end or e is self.events[0]]
        out.update(goals_reached=sum(e["reached"] for e in events), goals_total=len(events), per_goal=events)
        return out


# ------------------------------------------------------------------------------------------------
# Process settings around the loop
# ------------------------------------------------------------------------------------------------


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


@contextlib.contextmanager
def loop_settings(config: RealtimeConfig, learning: bool, notes: list[str], keep_threads: tuple[int, ...] = ()):
    """GC, switch interval, timer slack, thread niceness and scheduling for the loop; all restored after.

    While learning, every thread but the calling (control) thread and ``keep_threads`` gets nice
    ``config.learn_nice``: the learner's XLA compute threads then yield the CPU to the control
    thread. The learner's Python thread is kept at its priority: it holds the GIL now and then, and
    a GIL holder that other processes keep off the CPU would keep the control thread waiting.
    Appends what was applied (or why not) to ``notes``; yields a dict of the applied settings.
    """
    applied: dict[str, Any] = {"gc_mode": config.gc_mode}
    gc_was_enabled = gc.isenabled()
    old_switch = sys.getswitchinterval()
    libc = _libc() if sys.platform.startswith("linux") else None
    old_slack = None
    reniced: list[tuple[int, int]] = []
    old_sched = None
    try:
        if config.gc_mode != "normal":
            gc.collect()
            gc.freeze()
            gc.disable()
        if config.switch_interval_s > 0:
            sys.setswitchinterval(config.switch_interval_s)
        applied["switch_interval_s"] = sys.getswitchinterval()
        if config.timer_slack_ns and libc is not None:
            old_slack = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
            libc.prctl(_PR_SET_TIMERSLACK, int(config.timer_slack_ns), 0, 0, 0)
            applied["timer_slack_ns"] = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
        if learning and config.learn_nice and sys.platform.startswith("linux"):
            me = threading.get_native_id()
            for tid in _thread_ids():
                if tid == me or tid in keep_threads:
                    continue
                try:
                    old = os.getpriority(os.PRIO_PROCESS, tid)
                    if old < config.learn_nice:
                        os.setpriority(os.PRIO_PROCESS, tid, config.learn_nice)
                        reniced.append((tid, old))
                except OSError:
                    pass
            applied["reniced_threads"] = len(reniced)
        if config.rt_priority:
            if not hasattr(os, "sched_setscheduler"):
                notes.append("rt_priority: SCHED_FIFO is not available on this platform; normal scheduling")
            else:
                try:
                    old_sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.rt_priority))
                    applied["sched"] = f"SCHED_FIFO {config.rt_priority}"
                except OSError as err:
                    old_sched = None
                    notes.append(
                        f"rt_priority {config.rt_priority}: SCHED_FIFO refused ({err.strerror}); normal scheduling "
                        "(run as root or grant CAP_SYS_NICE)"
                    )
        applied.setdefault("sched", "normal")
        yield applied
    finally:
        if old_sched is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old_sched[0], old_sched[1])
        for tid, old in reniced:
            with contextlib.suppress(OSError):  # lowering nice again needs CAP_SYS_NICE
                os.setpriority(os.PRIO_PROCESS, tid, old)
        if old_slack is not None and libc is not None:
            libc.prctl(_PR_SET_TIMERSLACK, int(old_slack), 0, 0, 0)
        sys.setswitchinterval(old_switch)
        if config.gc_mode != "normal":
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


# ------------------------------------------------------------------------------------------------
# Interactive viewer (optional)
# ------------------------------------------------------------------------------------------------


def viewer_problem() -> str | None:
    """None when MuJoCo's interactive viewer can open here, else what is missing."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and sys.platform.startswith("linux"):
        return (
            "--viewer needs a display, and this session has none (DISPLAY and WAYLAND_DISPLAY are unset); run it in a "
            "desktop session, or use --record out.mp4 for an offscreen video"
        )
    gl = os.environ.get("MUJOCO_GL", "").lower()
    if gl in ("egl", "osmesa"):
        return f"--viewer needs an on-screen OpenGL context, but MUJOCO_GL={gl}: unset MUJOCO_GL (or set it to glfw)"
    return None


class PassiveViewer:
    """MuJoCo's passive viewer on the arm, the goal drawn as a green sphere; synced in slack only."""

    def __init__(self, arm: RealtimeArm):
        problem = viewer_problem()
        if problem:
            raise RealtimeError(problem)
        import mujoco.viewer

        try:
            self.handle = mujoco.viewer.launch_passive(arm.model, arm.data, show_left_ui=False, show_right_ui=False)
        except Exception as err:  # GLFW raises its own types
            raise RealtimeError(f"--viewer: MuJoCo's viewer could not open ({type(err).__name__}: {err})") from err
        self.radius = arm.env_config.success_radius

    def running(self) -> bool:
        return self.handle.is_running()

    def sync(self, goal_pos: np.ndarray) -> None:
        with self.handle.lock():
            scn = self.handle.user_scn
            scn.ngeom = 1
            mujoco.mjv_initGeom(
                scn.geoms[0],
                mujoco.mjtGeom.mjGEOM_SPHERE,
                np.array([self.radius, 0, 0]),
                np.asarray(goal_pos, np.float64),
                np.eye(3).ravel(),
                np.array([0.1, 0.9, 0.2, 0.6], np.float32),
            )
        self.handle.sync()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.handle.close()


# ------------------------------------------------------------------------------------------------
# The loop
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class RealtimeResult:
    """What a run recorded: per-cycle trace arrays (seconds relative to the first deadline) and the report."""

    trace: dict[str, np.ndarray]
    """``scheduled``, ``start``, ``end``, ``infer`` (s) (n,); ``qpos`` (n, 6) and ``goal_pos`` (n, 3) at the end of
    each cycle; ``dist`` (n,) their distance [m]; ``action`` (n, 6); ``tcp_speed`` (n,); ``segment`` (n,);
    ``swap`` (n,) 1 where new actor weights were swapped in at the cycle's start."""
    report: dict
    arm: RealtimeArm
    goals: GoalPlan


def _percentiles(x: np.ndarray, scale: float = 1e3) -> dict[str, float | None]:
    if x.size == 0:
        return {k: None for k in ("p50", "p90", "p99", "p99_9", "max", "mean")}
    v = np.asarray(x, np.float64) * scale
    p50, p90, p99, p999 = np.percentile(v, [50, 90, 99, 99.9])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "p99_9": float(p999), "max": float(v.max()), "mean": float(v.mean())}


def missed_deadlines(scheduled: np.ndarray, end: np.ndarray, period: float) -> np.ndarray:
    """Per cycle: True when its work ended after the next cycle was due (``end > scheduled + period``)."""
    return np.asarray(end) > np.asarray(scheduled) + period


def run(
    actor: ExportedActor,
    config: RealtimeConfig = RealtimeConfig(),
    goals: GoalConfig = GoalConfig(),
    *,
    learner=None,
    status: Callable[[dict], None] | None = None,
    viewer: PassiveViewer | None = None,
    plan: GoalPlan | None = None,
) -> RealtimeResult:
    """Drive the arm with ``actor`` for ``config.duration_s`` seconds; returns the trace and the report.

    ``learner``: an :class:`ddpg_jax.online.OnlineLearner` already prepared (compiled); it is started
    here, fed one transition per cycle and stopped at the end (its weights are swapped in at the
    start of the first cycle after each publication). ``status`` is called with live figures every
    ``config.status_every_s`` seconds, in slack. ``plan``: a :class:`GoalPlan` built beforehand (it
    solves and checks paths; ``goals`` is then ignored), else one is built here. Bad settings raise
    :class:`RealtimeError` before the loop starts.
    """
    import torch

    config = config.validate()
    if plan is None:
        goals_config = goals.validate()
        plan = GoalPlan(RealtimeArm(actor.metadata, seed=goals_config.seed), goals_config)
    goals_config = plan.config
    arm = plan.arm
    if learner is not None:
        learner.check_compatible(actor, arm)
    period = arm.control_dt
    n = max(1, int(round(config.duration_s / period)))
    trace = {
        "scheduled": np.zeros(n),
        "start": np.zeros(n),
        "end": np.zeros(n),
        "infer": np.zeros(n),
        "qpos": np.zeros((n, 6)),
        "goal_pos": np.zeros((n, 3)),
        "dist": np.zeros(n),
        "action": np.zeros((n, 6), np.float32),
        "tcp_speed": np.zeros(n),
        "segment": np.zeros(n, np.int32),
        "swap": np.zeros(n, np.int8),
    }
    notes: list[str] = []
    mismatch = task_warning(actor.metadata, goals_config)
    if mismatch:
        notes.append(f"task: {mismatch}")
        warnings.warn(mismatch, TaskMismatchWarning, stacklevel=2)
    arm.reset(plan.q0)
    prev_action = np.zeros(6, np.float32)
    obs_t = torch.from_numpy(arm.obs.reshape(1, -1))  # shares the observation buffer
    module, linears = actor.module, actor.linears
    noise_std = learner.noise_std if learner is not None else 0.0
    noise_rng = np.random.default_rng(goals_config.seed + 1)
    gc_times: list[float] = []
    swap_version = -1
    swaps = 0
    reanchors = 0
    skipped = 0
    clock = time.perf_counter
    sleep = time.sleep
    spin = config.spin_s
    threads_before = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    if learner is not None:
        pub = learner.published
        if pub is not None:  # the learner's starting weights (the run's checkpoint)
            _swap_in(linears, pub.layers)
            swap_version = pub.version
    with torch.inference_mode():  # warm-up outside the timed loop (first calls allocate)
        for _ in range(20):
            module(obs_t)
    status_next = config.status_every_s if config.status_every_s else math.inf
    viewer_dt = 1.0 / config.viewer_fps
    viewer_next = 0.0
    k = 0
    moving = plan.mode in PATH_MODES
    gc_due = False  # a goal changed: collect in the next slack long enough
    stopped_early = None
    if learner is not None:
        learner.start()
    try:
        keep = (learner.thread_id,) if learner is not None and learner.thread_id else ()
        with utils.StopFlag() as stop, loop_settings(config, learner is not None, notes, keep) as applied, torch.inference_mode():
            t0 = clock() + 0.002
            base = t0  # deadlines: base + (k - k_base) * period
            k_base = 0
            while k < n:
                deadline = base + (k - k_base) * period
                if config.paced:
                    remaining = deadline - clock()
                    if remaining > spin:
                        sleep(remaining - spin)
                    while clock() < deadline:
                        pass
                start = clock()
                # ---- the cycle
                if learner is not None:
                    pub = learner.published
                    if pub is not None and pub.version != swap_version:
                        _swap_in(linears, pub.layers)
                        swap_version = pub.version
                        swaps += 1
                        trace["swap"][k] = 1
                obs = arm.observe(plan.goal_pos, plan.goal_rot, prev_action)
                t_i = clock()
                action = module(obs_t)[0].numpy()
                t_i1 = clock()
                if noise_std:
                    action = action + noise_std * noise_rng.standard_normal(6).astype(np.float32)
                action = np.clip(action, -1.0, 1.0)
                if learner is not None:
                    learner.put(obs.copy(), action, arm.tcp_speed, plan.segment)
                arm.act(action)
                t_next = (k + 1) * period
                if moving:  # the goal at the end of the cycle: the path's at t_next (as CpuReachEnv.step)
                    plan.move_to(t_next)
                tcp, goal_pos = arm.tcp_pos, plan.goal_pos
                dx, dy, dz = tcp[0] - goal_pos[0], tcp[1] - goal_pos[1], tcp[2] - goal_pos[2]
                dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                trace["goal_pos"][k] = goal_pos
                trace["qpos"][k] = arm.data.qpos
                trace["dist"][k] = dist
                trace["action"][k] = action
                trace["tcp_speed"][k] = arm.tcp_speed
                trace["segment"][k] = plan.segment
                if plan.update(k, t_next, dist, arm.tcp_speed):
                    gc_due = True
                prev_action = action
                end = clock()
                # ---- bookkeeping (in slack)
                trace["scheduled"][k] = deadline - t0
                trace["start"][k] = start - t0
                trace["end"][k] = end - t0
                trace["infer"][k] = t_i1 - t_i
                k += 1
                if stop.stop:
                    stopped_early = "interrupted (Ctrl-C)"
                    break
                next_deadline = base + (k - k_base) * period
                if config.paced and end - next_deadline > config.max_lag_cycles * period:
                    lag = int((end - next_deadline) // period)
                    skipped += lag
                    reanchors += 1
                    base, k_base = end, k
                    next_deadline = end
                slack = next_deadline - clock()
                if not config.paced or slack < SLACK_FOR_HOUSEKEEPING_S:
                    continue
                if gc_due and config.gc_mode == "between-goals":
                    gc_due = False
                    g0 = clock()
                    gc.collect()
                    gc_times.append(clock() - g0)
                elif viewer is not None and end - t0 >= viewer_next:
                    viewer_next = end - t0 + viewer_dt
                    viewer.sync(plan.goal_pos)
                    if not viewer.running():
                        stopped_early = "viewer closed"
                        break
                elif status is not None and end - t0 >= status_next:
                    status_next = end - t0 + config.status_every_s
                    status(_live(trace, k, period, plan, learner, swaps))
    finally:
        if learner is not None:
            learner.stop()
        torch.set_num_threads(threads_before)
    for key in trace:
        trace[key] = trace[key][:k]
    garbage = gc.collect() if config.gc_mode != "normal" else None
    report = _report(
        actor, arm, plan, config, applied, trace, period, notes, gc_times, garbage, swaps, reanchors, skipped, stopped_early, learner
    )
    report["task"] = {"trained": trained_task(actor.metadata), "goal_mode": plan.mode, "warning": mismatch}
    return RealtimeResult(trace, report, arm, plan)


def _swap_in(linears, layers) -> None:
    """Copy published (weight (out, in), bias) numpy layers into the module's parameters."""
    import torch

    with torch.no_grad():
        for (w, b), (nw, nb) in zip(linears, layers):
            w.copy_(torch.from_numpy(nw))
            b.copy_(torch.from_numpy(nb))


def _live(trace, k, period, plan, learner, swaps) -> dict:
    lo = max(0, k - int(round(1.0 / period)))
    cyc = (trace["end"][lo:k] - trace["start"][lo:k]) * 1e3
    missed = int(np.sum(missed_deadlines(trace["scheduled"][:k], trace["end"][:k], period)))
    out = {
        "t": float(trace["end"][k - 1]),
        "cycles": k,
        "cycle_p50_ms": float(np.percentile(cyc, 50)),
        "cycle_p99_ms": float(np.percentile(cyc, 99)),
        "cycle_max_ms": float(cyc.max()),
        "missed": missed,
        "dist_m": float(trace["dist"][k - 1]),
        "segment": int(plan.segment),
        "goals_reached": sum(e["reached"] for e in plan.events) if plan.mode not in PATH_MODES else None,
        "infer_p50_ms": float(np.percentile(trace["infer"][lo:k], 50) * 1e3),
        "swaps": swaps,
    }
    if learner is not None:
        out.update(learner.live())
    return out


def tracking_figures(dist: np.ndarray) -> dict[str, float | None]:
    """RMS and 95th percentile [m] of per-cycle distances to the goal (None for no cycles)."""
    dist = np.asarray(dist, np.float64)
    if dist.size == 0:
        return {"rms": None, "p95": None}
    return {"rms": float(np.sqrt(np.mean(dist**2))), "p95": float(np.percentile(dist, 95))}


def _report(
    actor, arm, plan, config, applied, trace, period, notes, gc_times, garbage, swaps, reanchors, skipped, stopped_early, learner
) -> dict:
    meta = actor.metadata
    cycles = trace["end"] - trace["start"]
    n = int(cycles.size)
    missed = missed_deadlines(trace["scheduled"], trace["end"], period)
    dist = trace["dist"]
    t_sim = np.arange(1, n + 1) * period
    radius = arm.env_config.success_radius
    settled = t_sim >= min(1.0, 0.5 * t_sim[-1]) if n else np.zeros(0, bool)
    report = {
        "actor": str(actor.path),
        "run_id": meta.get("run", {}).get("run_id"),
        "robot": meta["robot"].get("name"),
        "control_rate_hz": 1.0 / period,
        "period_ms": period * 1e3,
        "physics_dt": float(meta["physics_dt"]),
        "decimation": int(meta["decimation"]),
        "config": dataclasses.asdict(config),
        "applied": applied,
        "paced": config.paced,
        "cycles": n,
        "cycles_planned": int(round(config.duration_s / period)),
        "stopped_early": stopped_early,
        "wall_s": float(trace["end"][-1]) if n else 0.0,
        "sim_s": n * period,
        "cycle_ms": _percentiles(cycles),
        "wakeup_latency_ms": _percentiles(trace["start"] - trace["scheduled"]) if config.paced else None,
        "inference_ms": _percentiles(trace["infer"]),
        "missed_deadlines": int(missed.sum()) if config.paced else None,
        "missed_fraction": float(missed.mean()) if config.paced and n else None,
        "reanchors": reanchors,
        "skipped_periods": skipped,
        "tracking_error_m": {
            **{k: v for k, v in _percentiles(dist, 1.0).items() if k in ("p50", "p90", "p99", "max", "mean")},
            **tracking_figures(dist),
            "final": float(dist[-1]) if n else None,
            "within_success_radius": float(np.mean(dist < radius)) if n else None,
            "mean_after_settling": float(np.mean(dist[settled])) if n and settled.any() else None,
            **{f"{k}_after_settling": v for k, v in tracking_figures(dist[settled]).items()},
            "settling_s": float(min(1.0, 0.5 * t_sim[-1])) if n else None,
            "success_radius_m": radius,
            "definition": "distance from the TCP (MuJoCo site, = D-H FK of qpos) at the end of each cycle to the goal valid then",
        },
        "goals": plan.summary(n * period),
        "gc": {
            "mode": config.gc_mode,
            "collections_in_loop": len(gc_times),
            "collect_ms": _percentiles(np.asarray(gc_times)),
            "garbage_after_loop": garbage,
        },
        "notes": notes,
    }
    if plan.mode in ("fixed", "random"):
        report["goals_reached"] = report["goals"]["goals_reached"]
        report["goals_total"] = report["goals"]["goals_total"]
    if learner is not None:
        report["learning"] = {**learner.stats(), "weight_swaps": swaps}
    return report


# ------------------------------------------------------------------------------------------------
# Report files
# ------------------------------------------------------------------------------------------------


def default_out_dir(actor_path: str | os.PathLike) -> Path:
    """Where a run's report goes by default: ``realtime/`` beside the actor (``runs/x/realtime/`` for ``runs/x/actor.pt``)."""
    return Path(actor_path).parent / "realtime"


def check_out_dir(out: str | os.PathLike, overwrite: bool = True) -> Path:
    """The report folder: created if missing (its parent must exist), writable, and, without
    ``overwrite``, holding no earlier report; raises :class:`RealtimeError`."""
    from ddpg_jax.core.utils import folder_problem

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RealtimeError(f"--out {out} exists and is not a folder; choose another --out")
    if not out.exists() and not out.parent.is_dir():
        raise RealtimeError(f"--out {out}: its parent folder {out.parent} does not exist")
    problem = folder_problem(out)
    if problem:
        raise RealtimeError(f"--out {out}: {problem}; choose a writable --out")
    earlier = [name for name in (REPORT_FILE, PLOT_FILE, TRACE_FILE) if (out / name).exists()]
    if earlier and not overwrite:
        raise RealtimeError(
            f"--out {out} already holds a real-time report ({', '.join(earlier)}): pass --overwrite to replace it, or choose another --out"
        )
    return out


def save_report(result: RealtimeResult, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``realtime.json`` (the report), ``realtime.png`` (plots) and ``realtime_trace.npz``
    (every per-cycle array) into ``out_dir``; returns their paths."""
    out = check_out_dir(out_dir)
    out.mkdir(exist_ok=True)
    paths = {"report": out / REPORT_FILE, "plot": out / PLOT_FILE, "trace": out / TRACE_FILE}
    np.savez(paths["trace"], period=result.arm.control_dt, **result.trace)
    report = dict(result.report, files={k: p.name for k, p in paths.items()})
    paths["report"].write_text(json.dumps(utils.json_safe(report), indent=2) + "\n")
    plot_report(result, paths["plot"])
    return paths


def plot_report(result: RealtimeResult, path: str | os.PathLike) -> Path:
    """PNG: cycle time and wake-up latency over time (deadline misses marked), their histogram,
    and the tracking error over time (goal changes and reaches marked)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tr, rep = result.trace, result.report
    period_ms = rep["period_ms"]
    t = tr["end"]
    cyc = (tr["end"] - tr["start"]) * 1e3
    fig = Figure(figsize=(10, 8.5), dpi=110)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 3)
    ax = fig.add_subplot(grid[0, :2])
    ax.plot(t, cyc, lw=0.6, color="tab:blue", label="cycle work")
    if rep["paced"]:
        late = np.maximum((tr["start"] - tr["scheduled"]) * 1e3, 1e-3)  # floored at 1 us for the log axis
        ax.plot(t, late, lw=0.6, color="tab:orange", alpha=0.8, label="wake-up latency (>= 1 us)")
        missed = missed_deadlines(tr["scheduled"], tr["end"], period_ms / 1e3)
        if missed.any():
            ax.scatter(t[missed], cyc[missed], color="red", s=14, zorder=3, label=f"missed ({int(missed.sum())})")
        ax.axhline(period_ms, color="black", lw=0.8, ls="--", label=f"period {period_ms:.2f} ms")
    swaps = tr["swap"] > 0
    if swaps.any():
        ax.scatter(t[swaps], cyc[swaps], color="tab:purple", s=8, marker="^", zorder=3, label=f"weight swaps ({int(swaps.sum())})")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("ms")
    c = rep["cycle_ms"]
    ax.set_title(
        f"{rep['control_rate_hz']:.0f} Hz, {rep['cycles']} cycles: cycle p50 {c['p50']:.3f} / p99 {c['p99']:.3f} / max {c['max']:.3f} ms"
        + (f", missed {rep['missed_deadlines']}" if rep["paced"] else " (unpaced)"),
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="upper right")
    ax = fig.add_subplot(grid[0, 2])
    ax.hist(cyc, bins=60, color="tab:blue", alpha=0.8, label="cycle")
    ax.hist(tr["infer"] * 1e3, bins=60, color="tab:green", alpha=0.6, label="inference")
    ax.set_yscale("log")
    ax.set_xlabel("ms")
    ax.legend(fontsize=7)
    ax.set_title("distribution", fontsize=9)
    ax = fig.add_subplot(grid[1:, :])
    t_sim = (np.arange(t.size) + 1) * period_ms / 1e3
    ax.plot(t_sim, tr["dist"], color="tab:blue", lw=1.0, label="distance to goal")
    radius = rep["tracking_error_m"]["success_radius_m"]
    ax.axhline(radius, color="tab:green", ls="--", lw=0.8, label=f"success radius {radius * 100:.0f} cm")
    seg = tr["segment"]
    changes = np.nonzero(np.diff(seg))[0] + 1
    if result.goals.mode not in PATH_MODES:
        for i in changes:
            ax.axvline(t_sim[i - 1], color="grey", lw=0.6, alpha=0.6)
        reached = [e["t_reached"] for e in result.goals.events if e["reached"]]
        if reached:
            ax.scatter(reached, [radius] * len(reached), marker="v", color="tab:green", zorder=3, label=f"reached ({len(reached)})")
    ax.set_yscale("log")
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("m")
    tr_err = rep["tracking_error_m"]
    goals = rep["goals"]
    what = (
        f"goals reached {goals['goals_reached']}/{goals['goals_total']}"
        if goals.get("goals_total") is not None
        else f"{goals['mode']}, r {goals['radius']} m at {goals['speed']} m/s, {goals['laps']:.2f} laps"
    )
    settled = (
        ""
        if tr_err.get("rms_after_settling") is None
        else f" (after {tr_err['settling_s']:g} s: RMS {tr_err['rms_after_settling']:.3f}, p95 {tr_err['p95_after_settling']:.3f})"
    )
    ax.set_title(
        f"tracking error: RMS {tr_err['rms']:.3f} m, p95 {tr_err['p95']:.3f} m{settled}, mean {tr_err['mean']:.3f} m, "
        f"within radius {tr_err['within_success_radius']:.0%}\n({what})",
        fontsize=9,
    )
    if result.goals.mode in PATH_MODES:
        ax.axhline(tr_err["rms"], color="tab:red", ls=":", lw=0.8, label=f"RMS {tr_err['rms']:.3f} m")
        ax.axhline(tr_err["p95"], color="tab:purple", ls=":", lw=0.8, label=f"p95 {tr_err['p95']:.3f} m")
    ax.legend(fontsize=7)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


__all__ = [
    "GOAL_MODES",
    "GC_MODES",
    "ExportedActor",
    "GoalConfig",
    "GoalPlan",
    "PassiveViewer",
    "RealtimeArm",
    "RealtimeConfig",
    "RealtimeError",
    "RealtimeResult",
    "TaskMismatchWarning",
    "check_metadata",
    "check_out_dir",
    "default_out_dir",
    "load_actor",
    "missed_deadlines",
    "plot_report",
    "run",
    "save_report",
    "task_warning",
    "tracking_figures",
    "trained_task",
    "viewer_problem",
]
