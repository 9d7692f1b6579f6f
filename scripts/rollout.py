"""Roll out a frozen policy on C MuJoCo and diagnose it: the ``ddpg-jax-rollout`` command (ddpg_jax/cli/rollout.py); ``--help`` lists its options."""

import sys

from ddpg_jax.cli.rollout import cli

if __name__ == "__main__":
    sys.exit(cli())
