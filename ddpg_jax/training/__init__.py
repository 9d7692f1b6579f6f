"""A training run: the loop around the jitted chunk (logging, evaluation, checkpoints) and its progress display."""
