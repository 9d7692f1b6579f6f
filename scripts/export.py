"""Export a trained actor to TorchScript and torch.export: the ``ddpg-jax-export`` command (ddpg_jax/cli/export.py); ``--help`` lists its options."""

import sys

from ddpg_jax.cli.export import cli

if __name__ == "__main__":
    sys.exit(cli())
