"""MuJoCo's interactive viewer on the arm (optional: ``--viewer``), synced in a cycle's slack only."""

from __future__ import annotations

import contextlib
import os
import sys

import mujoco
import numpy as np

from ddpg_jax.deploy.realtime.arm import RealtimeArm
from ddpg_jax.deploy.realtime.config import RealtimeError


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
        import mujoco.viewer  # loads GLFW, which needs a display: only where --viewer asks for it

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
