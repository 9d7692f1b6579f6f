"""Generate the MuJoCo model of an arm from its D-H table.

    python scripts/make_robot.py ur5e                 # regenerate a shipped arm's robots/<name>/<name>.xml
    python scripts/make_robot.py my_arm.toml          # writes my_arm.xml beside the table
    python scripts/make_robot.py my_arm.toml --out model.xml --check

`--check` also verifies the D-H forward kinematics against the generated model on random
configurations and prints the largest flange error.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import tyro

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


def main(args: Args) -> int:
    try:
        robot = load_robot(args.table)
    except RobotTableError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else robot.path.with_suffix(".xml")
    text = generate_mjcf(robot)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(out)
    print(f"wrote {out} ({robot.title}: {robot.num_joints} joints, D-H convention of the source: {robot.published_convention})")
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
        print(f"FK check: largest |D-H flange - MuJoCo tcp site| over 100 configurations = {worst:.2e} m")
    return 0


def cli() -> int:
    """The command: parse the arguments, run, return the exit code."""
    return main(tyro.cli(Args, description=__doc__))


if __name__ == "__main__":
    sys.exit(cli())
