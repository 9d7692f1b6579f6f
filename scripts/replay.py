"""The old name of scripts/rollout.py (frozen-policy rollout and diagnostics): the same command and arguments."""

import sys

from ddpg_jax.cli.rollout import cli

if __name__ == "__main__":
    sys.exit(cli())
