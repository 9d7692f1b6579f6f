"""Six-axis arms described by D-H tables.

A robot is one TOML file (format in docs/robots.md): a row per joint with its D-H
parameters, limits, link mass and servo gains. :func:`load_robot` reads and validates it and
returns a :class:`Robot` whose arrays are in SI units (metres, radians, rad/s, N m, kg).

Joint-angle convention, stated once for the whole project: the D-H joint angle of row i is
``theta_i = q_i + theta_offset_i`` where ``q_i`` is the robot's joint coordinate (MuJoCo's
``qpos[i]``, what the servo commands and what observations carry). So ``qpos = theta - offset``.

The arms shipped with the package live in the top-level ``robots/`` folder of the repository,
installed as the package data ``ddpg_jax._robots`` (see ``pyproject.toml``); that is the one
place they are looked up, editable install or not.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ddpg_jax.core import checks

NUM_JOINTS = 6
CONVENTIONS = ("standard", "modified")

# Fields of a joint row: (name, unit conversion to SI, required).
_DEG = math.pi / 180.0
_ROW_FIELDS: dict[str, tuple[float, bool]] = {
    "d": (1.0, True),
    "a": (1.0, True),
    "alpha_deg": (_DEG, True),
    "theta_offset_deg": (_DEG, True),
    "q_min_deg": (_DEG, True),
    "q_max_deg": (_DEG, True),
    "vel_max_deg_s": (_DEG, True),
    "effort_max": (1.0, True),
    "mass": (1.0, True),
    "kp": (1.0, True),
    "kd": (1.0, True),
    "armature": (1.0, False),
    "link_radius": (1.0, False),
}
_ROW_DEFAULTS = {"armature": 0.1, "link_radius": 0.04}
_POSITIVE = ("vel_max_deg_s", "effort_max", "mass", "kp", "kd", "link_radius")
_NON_NEGATIVE = ("armature",)


class RobotTableError(ValueError):
    """A D-H table that cannot describe an arm; the message names the row and field."""


class DHParams(NamedTuple):
    """Standard D-H parameters of an n-joint chain, each an array of shape (n,).

    Row i is ``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` with
    ``theta_i = q_i + theta_offset_i``.
    """

    d: np.ndarray
    a: np.ndarray
    alpha: np.ndarray
    theta_offset: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A validated six-axis arm in SI units; every array has shape (6,)."""

    name: str
    """Short identifier, used in task names (``"<name>-reach"``)."""
    title: str
    """Human-readable name."""
    joint_names: tuple[str, ...]
    """Joint names, base to flange; also the MJCF joint and actuator names."""
    dh: DHParams
    """Standard D-H parameters (converted from the modified convention where the file uses it)."""
    q_min: np.ndarray
    """Lower joint limits [rad]."""
    q_max: np.ndarray
    """Upper joint limits [rad]."""
    vel_max: np.ndarray
    """Joint speed limits [rad/s]."""
    effort_max: np.ndarray
    """Joint torque limits [N m]."""
    mass: np.ndarray
    """Link masses [kg]."""
    kp: np.ndarray
    """Position-servo stiffness [N m/rad]."""
    kd: np.ndarray
    """Position-servo damping [N m s/rad]."""
    armature: np.ndarray
    """Rotor inertia reflected at each joint [kg m^2]."""
    link_radius: np.ndarray
    """Capsule radius of each link's geometry [m]."""
    published_convention: str
    """D-H convention the source table was written in: ``"standard"`` or ``"modified"``."""
    source: str = ""
    """Where the numbers come from."""
    path: Path | None = None
    """The table file this robot was read from, if any."""

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def to_table(self) -> dict:
        """The robot as a table in the standard convention (JSON-friendly, table units)."""
        rows = []
        for i, name in enumerate(self.joint_names):
            rows.append(
                {
                    "name": name,
                    "d": float(self.dh.d[i]),
                    "a": float(self.dh.a[i]),
                    "alpha_deg": math.degrees(self.dh.alpha[i]),
                    "theta_offset_deg": math.degrees(self.dh.theta_offset[i]),
                    "q_min_deg": math.degrees(self.q_min[i]),
                    "q_max_deg": math.degrees(self.q_max[i]),
                    "vel_max_deg_s": math.degrees(self.vel_max[i]),
                    "effort_max": float(self.effort_max[i]),
                    "mass": float(self.mass[i]),
                    "kp": float(self.kp[i]),
                    "kd": float(self.kd[i]),
                    "armature": float(self.armature[i]),
                    "link_radius": float(self.link_radius[i]),
                }
            )
        return {"name": self.name, "title": self.title, "convention": "standard", "joints": rows}


def robots_dir() -> Path:
    """Folder holding the shipped arms.

    The repository's top-level ``robots/`` is installed as the package data ``ddpg_jax._robots``
    (``pyproject.toml``), which is where an installed package (editable or not) finds it; when the
    package is imported straight from a source checkout without installing, the ``robots/``
    folder beside ``ddpg_jax/`` is used.
    """
    try:
        return Path(str(importlib.resources.files("ddpg_jax._robots")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "robots"  # <repo>/ddpg_jax/model/robot.py -> <repo>/robots


def list_robots() -> list[str]:
    """Names of the shipped arms, sorted."""
    return sorted(p.parent.name for p in robots_dir().glob("*/*.toml") if p.stem == p.parent.name)


def robot_table_path(name: str) -> Path:
    """Path of a shipped arm's table; raises with the known names if there is none."""
    path = robots_dir() / name / f"{name}.toml"
    if not path.is_file():
        raise RobotTableError(f"unknown robot {name!r}: shipped robots are {list_robots()}; or pass the path of your own D-H table (.toml)")
    return path


def load_robot(name_or_path: str | Path) -> Robot:
    """Load a shipped arm by name (``"ur5e"``) or any D-H table file by path."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.is_file():
        if not candidate.is_file():
            raise RobotTableError(f"robot table {str(candidate)!r} does not exist")
        path = candidate
    else:
        path = robot_table_path(str(name_or_path))
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise RobotTableError(f"{path}: not valid TOML: {err}") from err
    return robot_from_table(table, path=path)


def robot_from_table(table: dict, path: Path | None = None) -> Robot:
    """Validate a parsed table (the TOML structure) and build a :class:`Robot`."""
    where = str(path) if path is not None else "robot table"

    def fail(msg: str) -> RobotTableError:
        return RobotTableError(f"{where}: {msg}")

    name = table.get("name")
    if not isinstance(name, str) or not name or any(c.isspace() for c in name):
        raise fail(f"field 'name' must be a non-empty string without spaces, got {name!r}")
    convention = table.get("convention", "standard")
    if convention not in CONVENTIONS:
        raise fail(f"field 'convention' is {convention!r}; allowed: {list(CONVENTIONS)}")
    rows = table.get("joints")
    if not isinstance(rows, list):
        raise fail("missing the [[joints]] rows (one per axis, base to flange)")
    if len(rows) != NUM_JOINTS:
        raise fail(f"has {len(rows)} [[joints]] rows; a six-axis arm needs exactly {NUM_JOINTS}")

    values: dict[str, list[float]] = {k: [] for k in _ROW_FIELDS}
    names: list[str] = []
    for i, row in enumerate(rows, start=1):
        if not isinstance(row, dict):
            raise fail(f"joint row {i} is not a table")
        unknown = set(row) - set(_ROW_FIELDS) - {"name"}
        if unknown:
            raise fail(f"joint row {i}: unknown field(s) {sorted(unknown)}; allowed: {sorted(_ROW_FIELDS)}")
        names.append(str(row.get("name", f"joint{i}")))
        for field, (_, required) in _ROW_FIELDS.items():
            if field not in row:
                if required:
                    raise fail(f"joint row {i}: missing field '{field}'")
                value = _ROW_DEFAULTS[field] / _ROW_FIELDS[field][0]
            else:
                value = row[field]
            if not (checks.is_int(value) or isinstance(value, float)):
                raise fail(f"joint row {i}: field '{field}' must be a number, got {value!r}")
            if not math.isfinite(value):
                raise fail(f"joint row {i}: field '{field}' is {value}; it must be finite")
            if field in _POSITIVE and value <= 0:
                raise fail(f"joint row {i}: field '{field}' is {value}; it must be > 0")
            if field in _NON_NEGATIVE and value < 0:
                raise fail(f"joint row {i}: field '{field}' is {value}; it must be >= 0")
            values[field].append(float(value))
        if values["q_min_deg"][-1] >= values["q_max_deg"][-1]:
            raise fail(f"joint row {i}: q_min_deg ({values['q_min_deg'][-1]}) must be below q_max_deg ({values['q_max_deg'][-1]})")
    if len(set(names)) != len(names):
        raise fail(f"joint names must be unique, got {names}")

    si = {k: np.asarray(v, dtype=np.float64) * _ROW_FIELDS[k][0] for k, v in values.items()}
    d, a, alpha, offset = si["d"], si["a"], si["alpha_deg"], si["theta_offset_deg"]
    if convention == "modified":
        if a[0] != 0.0 or alpha[0] != 0.0:
            raise fail(
                "joint row 1: a modified-convention table must have a = 0 and alpha_deg = 0 in "
                "row 1 (a base offset is not supported); move it into the base mounting"
            )
        a, alpha = modified_to_standard(a, alpha)
    return Robot(
        name=name,
        title=str(table.get("title", name)),
        joint_names=tuple(names),
        dh=DHParams(d=d, a=a, alpha=alpha, theta_offset=offset),
        q_min=si["q_min_deg"],
        q_max=si["q_max_deg"],
        vel_max=si["vel_max_deg_s"],
        effort_max=si["effort_max"],
        mass=si["mass"],
        kp=si["kp"],
        kd=si["kd"],
        armature=si["armature"],
        link_radius=si["link_radius"],
        published_convention=convention,
        source=str(table.get("source", "")).strip(),
        path=path,
    )


def modified_to_standard(a_prev: np.ndarray, alpha_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convert the (a_{i-1}, alpha_{i-1}) columns of a modified D-H table to standard (a_i, alpha_i).

    With a_0 = alpha_0 = 0 the modified chain prod_i Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)
    regroups exactly into prod_i Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i), with a_n = alpha_n = 0;
    d and theta columns are unchanged, and the flange frame is the same.
    """
    a = np.append(np.asarray(a_prev)[1:], 0.0)
    alpha = np.append(np.asarray(alpha_prev)[1:], 0.0)
    return a, alpha
