"""Train a policy: the ``ddpg-jax-train`` command (ddpg_jax/cli/train.py); ``--help`` lists its options."""

import sys

from ddpg_jax.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
