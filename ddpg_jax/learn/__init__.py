"""Learning: Flax networks, DDPG / TD3 updates, the replay buffer and n-step returns, the training config,
devices (parallel) and the jitted trainer chunk."""
