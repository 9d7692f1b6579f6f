"""Reach environments: a registry by name over four backends that share one task definition.

    env = make_env("ur5e-reach")                       # MJX (the product)
    env = make_env("ur5e-reach", backend="rigid")      # the same arm's dynamics in jnp, fast on a CPU
    env = make_env("ur5e-reach", backend="kinematic")  # ideal-servo twin, fastest
    env = make_env("ur5e-reach", backend="cpu")        # C MuJoCo twin (numpy), for CPU consumers

Names are ``<robot>-reach`` (fixed goal), ``<robot>-track`` (moving goal) and ``<robot>-pose``
(success also needs the orientation) for every shipped robot; ``make_env`` also takes a path to
your own D-H table with ``task=`` one of those suffixes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ddpg_jax.envs.task import OBS_LAYOUT, OBS_SIZE, ReachConfig  # noqa: F401  (re-exported)
from ddpg_jax.model.robot import list_robots, load_robot

TASKS: dict[str, dict] = {"reach": {}, "track": {"goal_mode": "moving"}, "pose": {"pose_task": True, "w_orientation": 1.0}}
TASK_DESCRIPTIONS = {
    "reach": "reach a fixed goal position and stay there",
    "track": "follow a goal moving at goal_speed along a reachable path",
    "pose": "reach a fixed goal position and orientation and stay there",
}
"""What each task asks of the policy (export metadata, the real-time runner's warnings)."""
BACKENDS = ("mjx", "kinematic", "rigid", "cpu")


def task_of(config: ReachConfig) -> str:
    """The task a config is a variant of: track (moving goals), pose (orientation in the success test) or reach."""
    if config.goal_mode == "moving":
        return "track"
    return "pose" if config.pose_task else "reach"


def registered_names() -> list[str]:
    """Every known environment name."""
    return [f"{robot}-{t}" for robot in list_robots() for t in TASKS]


def parse_name(name: str) -> tuple[str, str]:
    """Split ``"<robot>-<task>"``; raises listing the known names."""
    robot, _, task_name = str(name).rpartition("-")
    if name not in registered_names():
        raise ValueError(f"unknown environment {name!r}; known: {registered_names()}")
    return robot, task_name


def make_config(task_name: str = "reach", **overrides) -> ReachConfig:
    """The task's default config with overrides applied (the defaults are never mutated)."""
    if task_name not in TASKS:
        raise ValueError(f"unknown task {task_name!r}; known: {sorted(TASKS)}")
    fields = {f.name for f in dataclasses.fields(ReachConfig)}
    bad = set(overrides) - fields
    if bad:
        raise ValueError(f"unknown ReachConfig field(s) {sorted(bad)}; allowed: {sorted(fields)}")
    return dataclasses.replace(ReachConfig(**TASKS[task_name]), **overrides).validate()


def make_env(name: str | Path, backend: str = "mjx", task: str | None = None, config: ReachConfig | None = None, **kwargs):
    """Build an environment by registered name, or from a D-H table path with ``task=``."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r}; allowed: {list(BACKENDS)}")
    path = Path(str(name))
    if path.suffix == ".toml":
        robot, task_name = load_robot(path), task or "reach"
    else:
        robot_name, task_name = parse_name(str(name))
        robot = load_robot(robot_name)
    if config is None:
        config = make_config(task_name)
    if backend == "cpu":
        from ddpg_jax.envs.cpu import CpuReachEnv  # MuJoCo: imported on first use, so import ddpg_jax stays cheap

        return CpuReachEnv(robot, config, **kwargs)
    from ddpg_jax.envs.reach import ReachEnv  # JAX: imported on first use, so import ddpg_jax stays cheap

    return ReachEnv(robot, config, backend=backend, **kwargs)
