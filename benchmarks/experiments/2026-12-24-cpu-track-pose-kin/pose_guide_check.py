"""The guide alone on the pose task: an actor fitted to the kinematic guide with the critic held flat (as
tests/test_kinematic_model.py does for reach), on states 1.5 cm and 3 / 11 / 34 degrees from their goals;
prints the median distance and angle after one predicted step, before and after the fit.

    python benchmarks/experiments/2026-12-24-cpu-track-pose-kin/pose_guide_check.py
"""

from __future__ import annotations

import sys
from pathlib import Path


def main() -> None:
    repo = Path(__file__).resolve().parents[3]
    sys.path[:0] = [str(repo / "tests"), str(repo)]
    import jax  # noqa: PLC0415 (after the path: the test module's twin and fit)
    import jax.numpy as jnp  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    import test_kinematic_model as twins  # noqa: PLC0415

    from ddpg_jax.envs import task  # noqa: PLC0415

    _, model, states, _, _, weights, _ = twins._twin("pose")
    n = twins.N
    pos, _ = task.obs_slice("tcp_pos_error")
    rot, rot_scale = task.obs_slice("tcp_rot_error")
    k_pos, k_axis = jax.random.split(jax.random.PRNGKey(7))
    axis = jax.random.normal(k_axis, (n, 3))
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    w = {k: v for k, v in weights.items() if k != "reward_scale"}
    for angle in (0.05, 0.2, 0.6):
        obs = states.obs.at[:, pos].set(0.01 * jax.random.normal(k_pos, (n, 3)))
        obs = obs.at[:, rot].set(angle * axis * rot_scale)
        learner, _, params = twins.fit_to_the_guide(model, obs, w)
        before = model.step(obs, jnp.zeros((n, 6)), obs, w)
        after = model.step(obs, learner.policy(params, obs), obs, w)
        print(
            f"angle {angle} rad: zero action {1e3 * np.median(before['dist']):.1f} mm, "
            f"{np.degrees(np.median(before['rot_err'])):.1f} deg -> fitted {1e3 * np.median(after['dist']):.2f} mm, "
            f"{np.degrees(np.median(after['rot_err'])):.2f} deg"
        )


if __name__ == "__main__":
    main()
