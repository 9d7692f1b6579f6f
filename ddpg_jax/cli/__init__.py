"""The command-line programs: ``scripts/<name>.py`` and the ``ddpg-jax-<name>`` commands run these."""
