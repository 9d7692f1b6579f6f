"""Generate the MuJoCo model of an arm from its D-H table.

    python scripts/make_robot.py ur5e         # robots/ur5e/ur5e.xml (shipped)
    python scripts/make_robot.py my_arm.toml  # my_arm.xml beside the table

An existing model that differs is kept unless --overwrite. --check (on by default) compares the D-H
forward kinematics with the generated model. More: docs/robots.md.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import tyro

from ddpg_jax.cli import exits, helptext
from ddpg_jax.core.utils import folder_problem
from ddpg_jax.model.mjcf import generate_mjcf, load_model
from ddpg_jax.model.robot import RobotTableError, load_robot


@dataclasses.dataclass(frozen=True)
class Args:
    table: tyro.conf.Positional[str]
    """A shipped arm's name (see `robots/`) or the path of a D-H table (.toml)."""
    out: Path | None = None
    """Where to write the MJCF (default: the table's path with .xml)."""
    check: bool = True
    """Compare the jnp forward kinematics with MuJoCo on 100 random configurations."""
    overwrite: bool = False
    """Replace an existing model that differs from the one generated."""


def main(args: Args) -> int:
    try:
        robot = load_robot(args.table)
    except RobotTableError as err:
        print(f"error: {err}", file=sys.stderr)
        return exits.BAD_INPUT
    out = args.out if args.out is not None else robot.path.with_suffix(".xml")
    text = generate_mjcf(robot)
    problem = f"{out} is a folder" if out.is_dir() else folder_problem(out.parent)
    if problem:
        print(f"error: cannot write {out}: {problem}; choose another --out", file=sys.stderr)
        return exits.BAD_INPUT
    old = out.read_text() if out.is_file() else None
    if old is not None and old != text and not args.overwrite:
        print(f"error: {out} exists and differs from the model of {args.table}; pass --overwrite to replace it", file=sys.stderr)
        return exits.BAD_INPUT
    if old == text:
        print(f"{out} is up to date ({robot.title}: {robot.num_joints} joints)")
    else:
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(out)
        print(f"wrote {out} ({robot.title}: {robot.num_joints} joints)")
    print(f"  D-H convention of the source table: {robot.published_convention}")
    if args.check:
        # here, not at the top: JAX and MuJoCo (seconds to load) only for the check
        import jax
        import mujoco

        from ddpg_jax.model import kinematics

        model = load_model(robot)
        data = mujoco.MjData(model)
        qs = np.random.default_rng(0).uniform(robot.q_min, robot.q_max, size=(100, robot.num_joints))
        with jax.enable_x64(True):
            pos, _ = kinematics.tcp_pose(robot.dh, qs)
        worst = 0.0
        for q, p in zip(qs, np.asarray(pos)):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            worst = max(worst, float(np.linalg.norm(data.site("tcp").xpos - p)))
        print(f"  FK check: D-H flange vs MuJoCo tcp site, largest of 100 configurations {worst:.1e} m")
    return 0


def cli(argv: list[str] | None = None) -> int:
    """The command: parse the arguments, run, return the exit code."""
    args = helptext.parse(Args, argv, summary=__doc__ or "")
    try:
        return main(args)
    except KeyboardInterrupt:  # the model is written whole (a temporary file moved into place)
        return exits.interrupted("the model file is left as it was, or written whole")


if __name__ == "__main__":
    sys.exit(cli())
