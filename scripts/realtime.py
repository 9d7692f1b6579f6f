"""Drive the C MuJoCo arm in real time with an exported actor: the ``ddpg-jax-realtime`` command (ddpg_jax/cli/realtime.py); ``--help`` lists its options."""

import sys

from ddpg_jax.cli.realtime import cli

if __name__ == "__main__":
    sys.exit(cli())
