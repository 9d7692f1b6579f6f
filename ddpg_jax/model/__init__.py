"""The arm: D-H tables (robot), the generated MJCF (mjcf), kinematics in jnp (kinematics), rotation helpers (rotations)."""
