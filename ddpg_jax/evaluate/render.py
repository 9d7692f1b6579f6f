"""Offscreen rendering of a recorded arm trajectory with the goal drawn, to MP4 (or GIF).

    from ddpg_jax.evaluate import render
    problem = render.gl_status()          # None when render_video can work here, else what is missing
    render.render_video(robot, qpos, goal_pos, "out.mp4", fps=60)   # qpos (T, 6), goal_pos (T, 3)

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported, and the
package imports mujoco long before anyone asks for a video; a headless machine also needs a
software backend (Mesa's EGL with llvmpipe, or OSMesa) rather than the default GLFW window. So the
frames are rendered in a child process (``python -m ddpg_jax.evaluate.render JOB``) started with the
backend that :func:`gl_status` found working: the caller's process settings are left alone, and
a GL driver that crashes takes only the child down. :func:`gl_status` probes ``MUJOCO_GL`` when it
is set, else ``egl`` then ``osmesa`` (and ``glfw`` where a display exists), each in a short child
process, once per process.

The goal is drawn as a translucent green sphere of the success radius; a goal that moves also gets
its path drawn as a thin green line. MP4 needs ``imageio-ffmpeg`` (it ships its own ffmpeg binary:
``pip install 'ddpg_jax[render]'``); GIF needs only Pillow (a matplotlib dependency). The file
is written to a temporary name beside ``out_path`` and moved into place when complete.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ddpg_jax.core import checks
from ddpg_jax.model import mjcf
from ddpg_jax.model.robot import Robot, robot_from_table

BACKENDS = ("egl", "osmesa")
"""Software/headless OpenGL backends tried, in order, when ``MUJOCO_GL`` is not set."""
FORMATS = (".mp4", ".gif")
MAX_WIDTH, MAX_HEIGHT = 1280, 720
"""The generated MJCF's offscreen buffer (``<visual><global offwidth offheight>``)."""
GOAL_RGBA = (0.1, 0.85, 0.2, 0.55)
PATH_RGBA = (0.1, 0.85, 0.2, 1.0)
DEFAULT_GOAL_RADIUS = 0.02

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 1"/><geom size="0.1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 32, 32)
r.update_scene(d)
img = r.render()
assert img.shape == (32, 32, 3) and img.max() > 0, "blank frame"
r.close()
print("ok")
"""


class RenderError(RuntimeError):
    """Rendering failed or cannot work here; the message says what is missing and how to get it."""


def _child_env(backend: str) -> dict:
    env = dict(os.environ)
    env["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    else:
        env.pop("PYOPENGL_PLATFORM", None)
    return env


@functools.lru_cache(maxsize=None)
def _working_backend() -> tuple[str | None, tuple[str, ...]]:
    """(the first backend whose probe renders a frame, or None; what each tried backend said)."""
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested:
        candidates = [requested]
    else:
        candidates = list(BACKENDS)
        if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            candidates.append("glfw")
    tried = []
    for backend in candidates:
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _PROBE], env=_child_env(backend), capture_output=True, text=True, timeout=60, close_fds=False
            )
        except subprocess.TimeoutExpired:
            tried.append(f"MUJOCO_GL={backend}: timed out")
            continue
        if proc.returncode == 0 and "ok" in proc.stdout:
            return backend, tuple(tried)
        last = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
        tried.append(f"MUJOCO_GL={backend}: {last[:200]}")
    return None, tuple(tried)


def _mp4_writer_problem() -> str | None:
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        return (
            "writing MP4 needs imageio-ffmpeg (it ships an ffmpeg binary): pip install 'ddpg_jax[render]' "
            "(or pip install imageio-ffmpeg); a .gif needs only Pillow"
        )
    return None


def gl_status(video_format: str = "mp4") -> str | None:
    """None when :func:`render_video` can write a ``video_format`` ("mp4" or "gif") file here; else a
    message saying what is missing and how to get it. The GL probe runs once per process."""
    fmt = video_format.lower().lstrip(".")
    if f".{fmt}" not in FORMATS:
        raise ValueError(f"video_format={video_format!r}; allowed: {[f[1:] for f in FORMATS]}")
    backend, tried = _working_backend()
    if backend is None:
        return (
            "offscreen rendering needs an OpenGL backend MuJoCo can use, and none worked here ("
            + "; ".join(tried)
            + "). On a headless Debian/Ubuntu machine install Mesa's EGL (apt-get install libegl1 libgl1-mesa-dri) "
            "or OSMesa (apt-get install libosmesa6); set MUJOCO_GL=egl or MUJOCO_GL=osmesa to choose one"
        )
    if fmt == "mp4":
        return _mp4_writer_problem()
    return None


def gl_backend() -> str | None:
    """The ``MUJOCO_GL`` value the frames are rendered with here (None when none works)."""
    return _working_backend()[0]


def _array(name: str, value, cols: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} is not a numeric array of shape (T, {cols})") from err
    if arr.ndim != 2 or arr.shape[1] != cols or arr.shape[0] < 1:
        raise ValueError(f"{name} has shape {arr.shape}; expected (T, {cols}) with T >= 1")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite values (first at row {int(np.argwhere(~np.isfinite(arr))[0][0])})")
    return arr


def render_video(
    robot,
    qpos,
    goal_pos,
    out_path,
    fps,
    width: int = 640,
    height: int = 480,
    *,
    goal_radius: float = DEFAULT_GOAL_RADIUS,
    timeout_s: float | None = None,
) -> Path:
    """Render joint trajectory ``qpos`` (T, 6) [rad] of ``robot`` (a :class:`ddpg_jax.model.robot.Robot`)
    with the goal at ``goal_pos`` (T, 3) [m] drawn in each frame, at ``fps`` frames per second, to
    ``out_path`` (``.mp4`` or ``.gif``). Returns the path written.

    Raises ``ValueError`` on bad input (before anything is rendered) and :class:`RenderError` when
    rendering cannot work here (the :func:`gl_status` message) or fails; an existing file at
    ``out_path`` is replaced only by a complete video.
    """

    if not isinstance(robot, Robot):
        raise ValueError(f"robot must be a ddpg_jax.robot.Robot (load_robot(name) or robot_from_table(table)), got {type(robot).__name__}")
    qpos = _array("qpos", qpos, robot.num_joints)
    goal_pos = _array("goal_pos", goal_pos, 3)
    if qpos.shape[0] != goal_pos.shape[0]:
        raise ValueError(f"qpos has {qpos.shape[0]} frames and goal_pos {goal_pos.shape[0]}; they must match")
    if not checks.is_number(fps) or not fps > 0:
        raise ValueError(f"fps={fps!r}; it must be a positive number of frames per second")
    for name, v, hi in (("width", width, MAX_WIDTH), ("height", height, MAX_HEIGHT)):
        if not checks.is_int(v) or not 16 <= v <= hi or v % 2:
            raise ValueError(f"{name}={v!r}; it must be an even number of pixels in [16, {hi}]")
    if not (isinstance(goal_radius, (int, float)) and math.isfinite(goal_radius) and goal_radius > 0):
        raise ValueError(f"goal_radius={goal_radius!r}; it must be a positive distance [m]")
    out = Path(out_path)
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"{out}: the video must end in {' or '.join(FORMATS)}")
    if not out.parent.is_dir():
        raise ValueError(f"{out}: folder {out.parent} does not exist")
    if out.is_dir():
        raise ValueError(f"{out} is a folder; choose a file name")
    problem = gl_status(out.suffix[1:])
    if problem:
        raise RenderError(problem)
    backend = gl_backend()
    with tempfile.TemporaryDirectory() as tmp:
        fd, partial = tempfile.mkstemp(dir=out.parent, prefix=f".{out.stem}.", suffix=out.suffix)
        os.close(fd)
        try:
            np.savez(Path(tmp) / "frames.npz", qpos=qpos, goal_pos=goal_pos)
            job = {
                "table": robot.to_table(),
                "npz": str(Path(tmp) / "frames.npz"),
                "out": partial,
                "fps": float(fps),
                "width": width,
                "height": height,
                "goal_radius": float(goal_radius),
            }
            (Path(tmp) / "job.json").write_text(json.dumps(job))
            limit = timeout_s if timeout_s is not None else 120.0 + 0.2 * qpos.shape[0]
            try:
                proc = subprocess.run(
                    [sys.executable, "-m", "ddpg_jax.evaluate.render", str(Path(tmp) / "job.json")],
                    env=_child_env(backend),
                    capture_output=True,
                    text=True,
                    timeout=limit,
                    close_fds=False,
                )
            except subprocess.TimeoutExpired as err:
                raise RenderError(
                    f"rendering {qpos.shape[0]} frames took longer than {limit:.0f} s; render fewer or smaller frames"
                ) from err
            if proc.returncode != 0:
                tail = "\n".join(proc.stderr.strip().splitlines()[-6:])
                raise RenderError(f"rendering failed (MUJOCO_GL={backend}, exit code {proc.returncode}):\n{tail}")
            os.replace(partial, out)
        finally:
            if os.path.exists(partial):
                os.unlink(partial)
    return out


# ------------------------------------------------------------------------------------------------
# The child process
# ------------------------------------------------------------------------------------------------


def _camera(mujoco, robot, goal_pos):
    """A free camera looking between the arm's base and the goals, far enough to see the reach."""
    reach = float(np.abs(robot.dh.a).sum() + np.abs(robot.dh.d).sum())
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = 0.5 * (np.array([0.0, 0.0, 0.3 * reach]) + np.mean(goal_pos, axis=0))
    cam.distance = 1.6 * reach
    cam.azimuth = 135.0
    cam.elevation = -22.0
    return cam


def _add_geom(mujoco, scene, kind, size, pos, rgba, mat=None) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(
        scene.geoms[scene.ngeom],
        kind,
        np.asarray(size, np.float64),
        np.asarray(pos, np.float64),
        np.eye(3).ravel() if mat is None else mat,
        np.asarray(rgba, np.float32),
    )
    scene.ngeom += 1


def _render_job(job: dict) -> None:
    import mujoco  # in the child process, after MUJOCO_GL is set: MuJoCo picks its GL backend at import

    robot = robot_from_table(job["table"])
    arrays = np.load(job["npz"])
    qpos, goal_pos = arrays["qpos"], arrays["goal_pos"]
    width, height, fps = int(job["width"]), int(job["height"]), float(job["fps"])
    model = mjcf.load_model(robot)
    data = mujoco.MjData(model)
    model.vis.headlight.ambient[:] = (0.35, 0.35, 0.35)
    model.vis.headlight.diffuse[:] = (0.6, 0.6, 0.6)
    renderer = mujoco.Renderer(model, height, width)
    cam = _camera(mujoco, robot, goal_pos)
    steps = np.linalg.norm(np.diff(goal_pos, axis=0), axis=1) if len(goal_pos) > 1 else np.zeros(1)
    # A path is drawn for a goal that moves continuously (not for a sequence of jumps between goals).
    moving = float(np.max(np.ptp(goal_pos, axis=0))) > 1e-3 and float(np.max(steps)) < 0.02
    path = goal_pos[np.linspace(0, len(goal_pos) - 1, min(len(goal_pos), 120)).astype(int)] if moving else None
    out = job["out"]
    writer = None
    gif_frames = []
    if out.lower().endswith(".mp4"):
        import imageio_ffmpeg  # optional (the render extra): MP4 only

        writer = imageio_ffmpeg.write_frames(out, (width, height), fps=fps, macro_block_size=2, output_params=["-f", "mp4"])
        writer.send(None)
    try:
        for q, g in zip(qpos, goal_pos):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            renderer.update_scene(data, camera=cam)
            scene = renderer.scene
            if path is not None:
                for a, b in zip(path[:-1], path[1:]):
                    if scene.ngeom >= scene.maxgeom:
                        break
                    mujoco.mjv_connector(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_LINE, 2.0, a, b)
                    scene.geoms[scene.ngeom].rgba[:] = PATH_RGBA
                    scene.ngeom += 1
            _add_geom(mujoco, scene, mujoco.mjtGeom.mjGEOM_SPHERE, [job["goal_radius"], 0, 0], g, GOAL_RGBA)
            frame = renderer.render()
            if writer is not None:
                writer.send(np.ascontiguousarray(frame))
            else:
                gif_frames.append(frame.copy())
    finally:
        if writer is not None:
            writer.close()
        renderer.close()
    if writer is None:
        from PIL import Image  # GIF only (matplotlib's dependency)

        images = [Image.fromarray(f) for f in gif_frames]
        images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m ddpg_jax.render JOB.json (written by ddpg_jax.render.render_video)", file=sys.stderr)
        return 2
    _render_job(json.loads(Path(argv[0]).read_text()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
