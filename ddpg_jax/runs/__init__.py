"""What a run leaves on disk and how it is read back: checkpoints, the run directory, policy loading."""
