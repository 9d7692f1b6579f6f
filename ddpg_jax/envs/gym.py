"""Gymnasium interface to the C MuJoCo reach env, and registration of every named env.

    import gymnasium, ddpg_jax                    # importing ddpg_jax registers the ids
    env = gymnasium.make("ddpg_jax/ur5e-reach-v0")  # or ddpg_jax/<robot>-{reach,track,pose}-v0
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

The env truncates itself at the task's horizon (no ``max_episode_steps`` wrapper). Keyword
arguments of ``gymnasium.make`` are :class:`~ddpg_jax.envs.task.ReachConfig` overrides
(``horizon=300``), plus ``render_mode="rgb_array"`` and ``width`` / ``height``.
Rendering uses ``mujoco.Renderer``; without a display set ``MUJOCO_GL=egl`` before importing
mujoco. Importing this module is cheap: it imports neither jax nor mujoco (building the env does).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from ddpg_jax import envs
from ddpg_jax.envs.task import ACTION_SIZE, OBS_SIZE, ReachConfig
from ddpg_jax.model.robot import load_robot

NAMESPACE = "ddpg_jax"
VERSION = 0
ENTRY_POINT = f"{__name__}:ReachGymEnv"
RESET_OPTIONS = ("q0", "goal_q", "path_end", "path_side", "payload_mass")


def env_id(name: str) -> str:
    """Gymnasium id of a registered env name: ``"ur5e-reach"`` -> ``"ddpg_jax/ur5e-reach-v0"``."""
    return f"{NAMESPACE}/{name}-v{VERSION}"


def register_envs() -> list[str]:
    """Register ``ddpg_jax/<name>-v0`` for every name in :func:`ddpg_jax.envs.registered_names`.

    Idempotent (ids already registered with this entry point are left alone); returns the ids.
    """
    ids = []
    for name in envs.registered_names():
        gid = env_id(name)
        spec = gymnasium.envs.registry.get(gid)
        if spec is None or spec.entry_point != ENTRY_POINT:
            gymnasium.register(id=gid, entry_point=ENTRY_POINT, kwargs={"name": name}, max_episode_steps=None)
        ids.append(gid)
    return ids


def rendering_available() -> bool:
    """Whether ``mujoco.Renderer`` can get an OpenGL context in this process: the backend MuJoCo
    chose at import (``MUJOCO_GL``) is headless (EGL, OSMesa) or has a display to open."""
    import mujoco  # on first use: the Gymnasium ids are registered at import ddpg_jax, which imports no MuJoCo

    ctx = getattr(mujoco, "GLContext", None)
    if ctx is None:
        return False
    backend = ctx.__module__.rpartition(".")[2]
    if backend in ("egl", "osmesa", "cgl"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class ReachGymEnv(gymnasium.Env):
    """``gymnasium.Env`` over :class:`~ddpg_jax.envs.cpu.CpuReachEnv` (one arm, C MuJoCo).

    Observation: Box(-inf, inf, (24,), float32) in ``task.OBS_LAYOUT`` order; action: Box(-1, 1,
    (6,), float32). ``reset(options=...)`` takes ``q0`` and ``goal_q`` (both or neither) and
    optionally ``path_end``, ``path_side``, ``payload_mass`` (see ``CpuReachEnv.reset_to``).
    ``info`` carries the step's ``metrics``, ``dist``, ``rot_err``, ``tcp_pos``, ``goal_pos``,
    ``is_success``. The underlying env is ``self.env``. ``render_mode="rgb_array"`` needs an
    OpenGL context (:func:`rendering_available`): headless, run with ``MUJOCO_GL=egl``; the
    instance's ``metadata["render_modes"]`` lists it only where it works.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 60}

    def __init__(
        self,
        name: str = "ur5e-reach",
        config: ReachConfig | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 360,
        **config_overrides: Any,
    ):
        robot_name, task_name = envs.parse_name(name)
        if config is not None and config_overrides:
            raise ValueError(f"pass either config= or ReachConfig overrides, not both (got {sorted(config_overrides)})")
        if config is None:
            config = envs.make_config(task_name, **config_overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; allowed: {self.metadata['render_modes'] + [None]}")
        can_render = rendering_available()
        if render_mode is not None and not can_render:
            raise ValueError(
                f"render_mode={render_mode!r} needs an OpenGL context, which MuJoCo cannot create here: "
                "without a display set MUJOCO_GL=egl (or osmesa) before importing mujoco"
            )
        from ddpg_jax.envs.cpu import CpuReachEnv  # on first use, as above: import ddpg_jax imports no MuJoCo

        self.name = name
        self.env = CpuReachEnv(load_robot(robot_name), config)
        self.observation_space = spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_SIZE,), np.float32)
        self.render_mode = render_mode
        self.metadata = {
            "render_modes": list(self.metadata["render_modes"]) if can_render else [],
            "render_fps": round(1.0 / config.control_dt),
        }
        self.width, self.height = int(width), int(height)
        self._renderer = None
        self._camera = None

    @property
    def config(self) -> ReachConfig:
        return self.env.config

    def _info(self) -> dict:
        return {
            "tcp_pos": self.env.tcp_pos,
            "goal_pos": self.env.goal_pos,
            "dist": float(np.linalg.norm(self.env.tcp_pos - self.env.goal_pos)),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: {list(RESET_OPTIONS)}")
        if options:
            if "q0" not in options or "goal_q" not in options:
                raise ValueError(f"reset options need both 'q0' and 'goal_q', got {sorted(options)}")
            self.env.rng = self.np_random
            obs = self.env.reset_to(**options)
        else:
            obs = self.env.reset(self.np_random)
        return obs, self._info()

    def step(self, action):
        return self.env.step(action)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import mujoco  # on first use, as above

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.env.model, self.height, self.width)
            self._camera = mujoco.MjvCamera()
            self._camera.lookat[:] = (0.0, 0.0, 0.25)
            self._camera.distance, self._camera.azimuth, self._camera.elevation = 2.0 * self.env.reach, 135.0, -25.0
        self._renderer.update_scene(self.env.data, camera=self._camera)
        scene = self._renderer.scene
        if scene.ngeom < scene.maxgeom:  # the goal, as a green sphere
            mujoco.mjv_initGeom(
                scene.geoms[scene.ngeom],
                mujoco.mjtGeom.mjGEOM_SPHERE,
                np.array([0.025, 0.0, 0.0]),
                self.env.goal_pos,
                np.eye(3).ravel(),
                np.array([0.1, 0.9, 0.2, 0.8], np.float32),
            )
            scene.ngeom += 1
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
