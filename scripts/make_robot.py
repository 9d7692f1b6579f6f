"""Generate (and check) the MJCF of a D-H table: the ``ddpg-jax-make-robot`` command (ddpg_jax/cli/make_robot.py); ``--help`` lists its options."""

import sys

from ddpg_jax.cli.make_robot import cli

if __name__ == "__main__":
    sys.exit(cli())
