"""The precision probe (ddpg_jax/evaluate/precision.py): end modes of hand-made distance series, and the
whole probe on the kinematic twin with policies whose behaviour is known: a DLS oracle that
finishes every reach, and the same oracle that stops 15 mm short (it parks)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.envs import make_config, make_env, task
from ddpg_jax.evaluate.precision import PrecisionProbe, ProbeConfig, end_modes, run_probe, summarize_modes
from ddpg_jax.model import kinematics

DT = 1.0 / 60.0


def _series():
    """Four episodes of 60 steps: parked 18 mm out, a 3 mm limit cycle of period 6 about 10 mm,
    a steady approach ending inside, and one that reached 5 mm then left to 40 mm."""
    t = np.arange(60)
    parked = 0.018 + 1e-5 * np.sin(t)
    cycle = 0.010 + 0.003 * np.sin(2 * math.pi * t / 6.0)
    approach = np.linspace(0.1, 0.015, 60)
    left = np.concatenate([np.linspace(0.1, 0.005, 20), np.linspace(0.005, 0.04, 40)])
    dist = np.stack([parked, cycle, approach, left])
    pos = np.zeros(dist.shape + (3,))
    pos[..., 0] = dist  # the TCP on a line through the goal: its step is the distance's change
    return dist, pos, np.zeros(dist.shape + (6,))


def test_end_modes_of_known_series():
    dist, pos, q = _series()
    cfg = ProbeConfig(window=30)
    modes = end_modes(dist, pos, q, 0.02, DT, cfg)
    assert list(modes["mode"]) == ["parked", "cycling", "drifting", "drifting"]
    assert list(modes["history"]) == ["inside", "inside", "inside", "left"]
    assert modes["cycle_amplitude"][1] == pytest.approx(0.003, rel=0.15)
    assert modes["cycle_period"][1] == pytest.approx(6.0, rel=0.25)
    step = (0.1 - 0.015) / 59
    assert modes["tcp_step"][2] == pytest.approx(step, rel=1e-6) and modes["tcp_speed"][2] == pytest.approx(step / DT, rel=1e-6)
    summary = summarize_modes(modes, 0.02)
    assert summary["misses"]["episodes"] == 1 and summary["misses_drifting"]["episodes"] == 1
    assert summary["parked"]["final_err_median_mm"] == pytest.approx(dist[0, -1] * 1e3)
    assert summary["ends_5_to_40_mm"]["episodes"] == 3 and summary["ends_5_to_40_mm"]["parked_fraction"] == pytest.approx(1 / 3)


@pytest.fixture(scope="module")
def probe():
    cfg = dataclasses.replace(make_config("reach", horizon=80), terminate_on_success=False)
    env = make_env("ur5e-reach", backend="kinematic", config=cfg, autoreset=False)
    step = task.max_step(env.vel_max, cfg)
    q_slice, q_scale = task.obs_slice("q")
    e_slice, _ = task.obs_slice("tcp_pos_error")

    def oracle(nets, obs):
        """A DLS step towards the point ``nets["stop"]`` short of the goal (0: the goal itself)."""
        q, err = obs[q_slice] / q_scale, obs[e_slice]
        d = jnp.linalg.norm(err)
        jac = kinematics.geometric_jacobian(env.dh, q)[:3]
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + 1e-4 * jnp.eye(3), -err * jnp.clip((d - nets["stop"]) / jnp.maximum(d, 1e-9), 0, 1))
        a = dq / step
        return a / jnp.maximum(1.0, jnp.max(jnp.abs(a)))

    def actor(nets, obs):
        return oracle(nets, obs) if obs.ndim == 1 else jax.vmap(lambda o: oracle(nets, o))(obs)

    def q(nets, obs, action):
        """Minus the distance one ideal step of ``action`` leaves (the critic of a perfect model)."""

        def one(o, a):
            qj, err = o[q_slice] / q_scale, o[e_slice]
            tcp, _ = kinematics.tcp_pose(env.dh, qj)
            after, _ = kinematics.tcp_pose(env.dh, task.servo_target(qj, a, env.q_min, env.q_max, env.vel_max, cfg, jnp))
            return -jnp.linalg.norm(after - (tcp - err))

        return jax.vmap(one)(obs, action)

    config = ProbeConfig(episodes=8, samples=16, continue_steps=5, window=10)
    return PrecisionProbe(env, actor, q, config)


def _nets(stop):
    return {"stop": jnp.float32(stop), "exponent": jnp.float32(1.0)}


def test_probe_of_a_policy_that_finishes_every_reach(probe):
    result = run_probe(probe, _nets(0.0), log=lambda *a, **k: None)
    actor = result["counterfactuals"]["actor"]
    assert actor["success_rate"] == 1.0 and actor["final_err_median_mm"] < 0.01
    assert result["end_modes"]["history_inside"]["episodes"] == 8
    near = result["near"]
    assert near["states"] == 8 and near["continue"]["ik"]["within_1mm"] == 1.0 and near["continue"]["actor"]["within_1mm"] == 1.0
    # the critic's best sampled action is the actor's own or better, by that critic
    assert near["q_critic_best_minus_actor_median"] >= 0.0


def test_probe_of_a_policy_that_parks_short(probe):
    result = run_probe(probe, _nets(0.015), log=lambda *a, **k: None)
    cf = result["counterfactuals"]
    assert cf["actor"]["success_rate"] == 1.0 and cf["actor"]["success_rate_1cm"] == 0.0  # inside 2 cm, never inside 1 cm
    assert 14.9 < cf["actor"]["final_err_median_mm"] < 16.0
    assert cf["ik_inside"]["success_rate_1cm"] == 1.0 and cf["ik_inside"]["final_err_median_mm"] < 0.01  # IK inside finishes
    assert result["end_modes"]["parked"]["episodes"] >= 7 and result["end_modes"]["cycling"]["episodes"] == 0
    near = result["near"]
    assert near["one_step"]["actor"]["one_step_ratio_median"] == pytest.approx(1.0)  # it does not move
    assert near["one_step"]["ik"]["one_step_ratio_median"] < 0.2  # one damped IK step closes most of the error
    assert near["q_ik_above_actor_fraction"] == 1.0  # a perfect critic ranks IK's step above parking
    assert near["one_step"]["critic"]["one_step_ratio_median"] < 1.0  # and its best sample moves closer
    assert near["continue"]["critic"]["final_err_median_mm"] < near["continue"]["actor"]["final_err_median_mm"]
    assert near["q_by_error_scale"]["closer_preferred_fraction"] == 1.0


def test_probe_config_refuses_bad_values():
    with pytest.raises(ValueError, match="samples=2 is not allowed: at least 4"):
        ProbeConfig(samples=2).validate()
    with pytest.raises(ValueError, match="window=0 is not allowed"):
        ProbeConfig(window=0).validate()
