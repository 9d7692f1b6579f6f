"""Evaluate a trained run (every seed of a run of several): the ``ddpg-jax-evaluate`` command (ddpg_jax/cli/evaluate.py); ``--help`` lists its options."""

import sys

from ddpg_jax.cli.evaluate import cli

if __name__ == "__main__":
    sys.exit(cli())
