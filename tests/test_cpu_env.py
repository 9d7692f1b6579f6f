"""The C MuJoCo reach env (``CpuReachEnv``) and its gymnasium wrapper: task rules with known numbers.

No MJX here: C MuJoCo steps in microseconds, so these tests are fast. The UR5e at q = 0 is
stretched out horizontally with its flange at (-0.8172, -0.2329, 0.0628) m and orientation
Rx(90 deg) (its D-H table: a2 + a3, -(d4 + d6), d1 - d5); turning joint 1 by 90 deg turns that
pose about z. Those hand-computed poses anchor the observation and reward checks.
"""

import dataclasses
import math
import os
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from ddpg_jax.envs import make_config, make_env, registered_names
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.envs.task import OBS_SIZE, ReachConfig

TCP_AT_ZERO = np.array([-0.8172, -0.2329, 0.0628])
ROT_AT_ZERO = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Rx(90 deg)
QUARTER_TURN = np.array([math.pi / 2, 0, 0, 0, 0, 0])  # joint 1 by +90 deg
TCP_AT_QUARTER = np.array([0.2329, -0.8172, 0.0628])  # Rz(90 deg) @ TCP_AT_ZERO
ZERO = np.zeros(6)


def cpu_env(robot, **overrides):
    return CpuReachEnv(robot, dataclasses.replace(ReachConfig(), **overrides), seed=0)


# ------------------------------------------------------------------------------ action rule
def test_servo_target_is_q_plus_action_times_max_step(ur5e):
    env = cpu_env(ur5e)
    q0 = np.array([0.3, -1.2, 1.0, -0.5, 0.7, 0.2])
    env.reset_to(q0, q0)
    action = np.array([0.5, -1.0, 0.25, 1.0, -0.3, 0.0])
    env.step(action)
    # max_step = 180 deg/s * (4 / 240 s) = 3 deg per control step
    np.testing.assert_allclose(env.data.ctrl, q0 + action.astype(np.float32) * math.radians(3.0), atol=1e-12)


def test_huge_actions_are_clipped_and_targets_stay_in_limits(aubo_i5):
    env = cpu_env(aubo_i5)
    q_near_max = aubo_i5.q_max - 0.01
    env.reset_to(q_near_max, ZERO)
    obs, *_ = env.step(np.full(6, 1e6))
    np.testing.assert_array_equal(env.data.ctrl, aubo_i5.q_max)  # clip(q + max_step) = the limit
    np.testing.assert_array_equal(obs[18:24], np.ones(6, np.float32))  # prev_action is the clipped action
    env.reset_to(aubo_i5.q_min + 0.01, ZERO)
    env.step(np.full(6, -1e6))
    np.testing.assert_array_equal(env.data.ctrl, aubo_i5.q_min)
    rng = np.random.default_rng(0)
    for _ in range(40):  # random pushes, bounded targets
        env.step(rng.normal(0, 50, 6))
        assert np.all(env.data.ctrl >= aubo_i5.q_min) and np.all(env.data.ctrl <= aubo_i5.q_max)


def test_torque_mode_applies_action_times_effort_limit(ur5e):
    env = cpu_env(ur5e, action_mode="torque")
    assert env.model.actuator_biastype[0] == 0  # motors, not servos
    env.reset_to(ZERO, ZERO)
    env.step(np.array([0.5, -2.0, 0.0, 1.0, 0.1, -0.1]))
    np.testing.assert_allclose(env.data.ctrl, [75.0, -150.0, 0.0, 28.0, 2.8, -2.8], rtol=1e-6)


# ------------------------------------------------------------------------------ observation
def test_observation_layout_and_scalings(ur5e):
    env = cpu_env(ur5e)
    obs = env.reset_to(ZERO, QUARTER_TURN)
    assert obs.shape == (OBS_SIZE,) and obs.dtype == np.float32
    np.testing.assert_allclose(env.goal_pos, TCP_AT_QUARTER, atol=1e-12)
    np.testing.assert_allclose(env.tcp_pos, TCP_AT_ZERO, atol=1e-12)
    np.testing.assert_allclose(env.tcp_rot, ROT_AT_ZERO, atol=1e-12)
    qdot = np.array([1.0, -2.0, 0.5, 0.0, 3.0, -1.0])
    prev = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    q = np.array([0.5, -0.25, 1.0, 0.0, -1.0, 2.0])
    obs = env.set_state(ZERO, qdot, prev_action=prev)
    np.testing.assert_allclose(obs[0:6], 0.0)  # q / pi
    np.testing.assert_allclose(obs[6:12], qdot / (2 * math.pi), rtol=1e-6)
    np.testing.assert_allclose(obs[12:15], TCP_AT_ZERO - TCP_AT_QUARTER, atol=1e-6)  # tcp - goal
    # R_goal R_tcp^T = Rz(90 deg): rotation vector (0, 0, pi/2)
    np.testing.assert_allclose(obs[15:18], [0.0, 0.0, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(obs[18:24], prev, atol=1e-7)
    obs = env.set_state(q, ZERO)
    np.testing.assert_allclose(obs[0:6], q / math.pi, rtol=1e-6)


def test_tcp_pose_equals_dh_forward_kinematics(shipped_robot):
    from ddpg_jax.model import kinematics

    env = cpu_env(shipped_robot)
    rng = np.random.default_rng(3)
    qs = rng.uniform(shipped_robot.q_min, shipped_robot.q_max, (8, 6))
    pos, rot = map(np.asarray, kinematics.tcp_pose(shipped_robot.dh, qs))
    for i, q in enumerate(qs):
        p, r = env.tcp_pose(q)
        np.testing.assert_allclose(p, pos[i], atol=2e-6)
        np.testing.assert_allclose(r, rot[i], atol=2e-6)


def test_tcp_speed_is_jacobian_times_qdot(ur5e):
    """At q = 0 only joint 1 moving at w: the flange circles the base axis at radius |(x, y)|."""
    env = cpu_env(ur5e, horizon=10)
    env.reset_to(ZERO, QUARTER_TURN)
    env.set_state(ZERO, [0.2, 0, 0, 0, 0, 0])
    assert env.tcp_speed == pytest.approx(0.2 * np.linalg.norm(TCP_AT_ZERO[:2]), rel=1e-9)


# ------------------------------------------------------------------------------ reward
def test_reward_terms_with_known_values(ur5e):
    env = cpu_env(ur5e)
    env.reset_to(ZERO, QUARTER_TURN)
    env.set_state(ZERO, ZERO, prev_action=[0.6, 0, 0, 0.8, 0, 0])
    _, reward, terminated, truncated, info = env.step(ZERO)  # held: the arm stays at q = 0
    dist = np.linalg.norm(TCP_AT_ZERO - TCP_AT_QUARTER)  # 1.2018 m
    m = info["metrics"]
    assert info["dist"] == pytest.approx(dist, abs=1e-5)
    assert m["reward/distance"] == pytest.approx(-3.0 * dist, abs=3e-5)
    assert m["reward/action_change"] == pytest.approx(-0.05 * 1.0, abs=1e-7)  # |a - a_prev| = 1
    assert m["reward/success"] == 0.0 and m["reward/timeout"] == 0.0
    assert reward == pytest.approx(sum(v for k, v in m.items() if k.startswith("reward/")), abs=1e-12)
    assert reward == pytest.approx(-3.0 * dist - 0.05, abs=3e-5)
    assert not terminated and not truncated
    assert info["rot_err"] == pytest.approx(math.pi / 2, abs=1e-5)


def test_optional_and_normalised_terms(ur5e):
    half = 0.5 * (ur5e.q_max - ur5e.q_min)
    q_edge = ur5e.q_max - 0.05 * half  # 0.95 of the half range: excess (0.95 - 0.9) / 0.1 = 0.5
    env = cpu_env(ur5e, w_orientation=2.0, w_joint_range=1.0, normalize_terms=True, w_precision=1.5, precision_scale=0.02)
    assert env.metric_names()[:7] == [
        "reward/distance",
        "reward/action_change",
        "reward/success",
        "reward/timeout",
        "reward/precision",
        "reward/orientation",
        "reward/joint_range",
    ]
    env.reset_to(q_edge, q_edge)
    _, _, _, _, info = env.step(ZERO)
    assert info["metrics"]["reward/joint_range"] == pytest.approx(-6 * 0.25, abs=1e-3)  # 6 joints * 0.5^2
    env.reset_to(ZERO, QUARTER_TURN)
    env.set_state(ZERO, ZERO, prev_action=[1, 1, 1, 1, 1, 1])
    _, _, _, _, info = env.step(ZERO)
    m, reach = info["metrics"], env.reach
    assert set(m) == set(env.metric_names())
    assert m["reward/orientation"] == pytest.approx(-2.0 * (math.pi / 2) / math.pi, abs=1e-5)
    assert m["reward/distance"] == pytest.approx(-3.0 * info["dist"] / reach, abs=1e-9)
    assert m["reward/precision"] == pytest.approx(-1.5 * math.log(1.0 + info["dist"] / 0.02), abs=1e-6)
    assert m["reward/action_change"] == pytest.approx(-0.05 * math.sqrt(6) / (2 * math.sqrt(6)), abs=1e-7)
    assert m["reward/joint_range"] == 0.0


def test_settle_term_charges_speed_near_the_goal_only(ur5e):
    """-w_settle * tcp_speed * exp(-dist / settle_scale): the same joint speed costs at the goal
    and next to nothing 1.2 m from it; at rest it costs nothing."""
    env = cpu_env(ur5e, w_settle=4.0, settle_scale=0.05)
    assert "reward/settle" in env.metric_names()
    env.reset_to(ZERO, ZERO)
    env.set_state(ZERO, [0.5, 0, 0, 0, 0, 0])  # at the goal, joint 1 at 0.5 rad/s: the TCP at ~0.4 m/s
    _, reward, _, _, info = env.step(ZERO)
    m = info["metrics"]
    assert info["tcp_speed"] > 0.05 and info["dist"] < 0.05
    assert m["reward/settle"] == pytest.approx(-4.0 * info["tcp_speed"] * math.exp(-info["dist"] / 0.05), rel=1e-6)
    assert m["reward/settle"] < -0.1
    assert reward == pytest.approx(sum(v for k, v in m.items() if k.startswith("reward/")), abs=1e-12)
    env.reset_to(ZERO, QUARTER_TURN)
    env.set_state(ZERO, [0.5, 0, 0, 0, 0, 0])  # the same motion 1.2 m from the goal
    _, _, _, _, info = env.step(ZERO)
    assert info["tcp_speed"] > 0.05 and -1e-9 < info["metrics"]["reward/settle"] <= 0.0
    env.reset_to(ZERO, ZERO)  # at rest at the goal
    _, _, _, _, info = env.step(ZERO)
    assert info["metrics"]["reward/settle"] == pytest.approx(0.0, abs=1e-3)
    with pytest.raises(ValueError, match="w-settle"):
        cpu_env(ur5e, w_settle=-1.0)


def test_goal_terms_are_the_goal_dependent_part_of_the_reward(ur5e):
    """Hindsight relabelling swaps ``task.goal_terms``: the step's reward less them is what does not
    depend on the goal (here the action-change term), precision term included."""
    from ddpg_jax.envs import task

    env = cpu_env(ur5e, w_precision=1.0, w_settle=2.0, hold_bonus=3.0)
    for goal, speed in ((QUARTER_TURN, ZERO), (ZERO, [0.5, 0, 0, 0, 0, 0])):  # far and still; at the goal, moving
        env.reset_to(ZERO, goal)
        env.set_state(ZERO, speed, prev_action=[0.5, 0, 0, 0, 0, 0])
        _, reward, _, _, info = env.step(ZERO)
        terms, success = task.goal_terms(np.asarray(info["dist"]), np.asarray(info["tcp_speed"]), env.reach, env.config, np)
        assert not success and info["metrics"]["reward/precision"] < -0.1
        assert reward - terms == pytest.approx(info["metrics"]["reward/action_change"], abs=1e-5)
    assert info["metrics"]["reward/settle"] < -0.1  # the moving step's settle term is in goal_terms
    env.reset_to(ZERO, ZERO)  # at the goal, at rest: the success and hold bonuses are goal terms too
    env.set_state(ZERO, ZERO, prev_action=[0.5, 0, 0, 0, 0, 0])
    _, reward, _, _, info = env.step(ZERO)
    terms, success = task.goal_terms(np.asarray(info["dist"]), np.asarray(info["tcp_speed"]), env.reach, env.config, np)
    assert success and info["metrics"]["reward/success"] == 100.0 and info["metrics"]["reward/hold"] == 3.0
    assert reward - terms == pytest.approx(info["metrics"]["reward/action_change"], abs=1e-5)


def test_metric_names_match_the_jax_env(ur5e):
    from ddpg_jax.envs.reach import ReachEnv

    for overrides in ({}, {"w_orientation": 1.0}, {"w_joint_range": 0.5, "w_orientation": 1.0, "w_precision": 1.0, "w_settle": 1.0}):
        cfg = dataclasses.replace(ReachConfig(), **overrides)
        env = CpuReachEnv(ur5e, cfg)
        env.reset_to(ZERO, QUARTER_TURN)
        _, _, _, _, info = env.step(ZERO)
        assert list(info["metrics"]) == ReachEnv(ur5e, cfg, backend="kinematic").metric_names()


# ------------------------------------------------------------------------------ success and time-out
def test_success_needs_radius_and_settle_speed(ur5e):
    # At the goal but moving fast (joint 1 at 0.5 rad/s, the TCP at ~0.4 m/s): within a wide
    # radius, not settled.
    env = cpu_env(ur5e, success_radius=0.1)
    env.reset_to(ZERO, ZERO)
    env.set_state(ZERO, [0.5, 0, 0, 0, 0, 0])
    _, reward, terminated, _, info = env.step(ZERO)
    assert info["dist"] < 0.1 and info["tcp_speed"] > 0.05
    assert not info["is_success"] and not terminated and info["metrics"]["reward/success"] == 0.0
    for _ in range(60):  # zero actions hold the measured q: the servo's damping brakes the arm;
        # success as soon as it is slow and still near
        _, reward, terminated, _, info = env.step(ZERO)
        if terminated:
            break
    assert terminated and info["is_success"] and info["tcp_speed"] < 0.05 and info["dist"] < 0.1
    assert info["metrics"]["reward/success"] == 100.0 and reward > 99.0
    # Settled but outside the radius: no success.
    env = cpu_env(ur5e)
    env.reset_to(ZERO, QUARTER_TURN)
    _, _, terminated, _, info = env.step(ZERO)
    assert info["tcp_speed"] < 1e-3 and info["dist"] > 1.0 and not info["is_success"] and not terminated


def test_pose_task_needs_orientation(ur5e):
    q_goal = np.array([0, 0, 0, 0, 0, 0.5])  # joint 6 turns the flange only: same position
    env = CpuReachEnv(ur5e, make_config("pose"))
    env.reset_to(ZERO, q_goal)
    _, _, terminated, _, info = env.step(ZERO)
    assert info["dist"] < 1e-6 and info["rot_err"] == pytest.approx(0.5, abs=1e-5)
    assert not info["is_success"] and not terminated
    env = CpuReachEnv(ur5e, make_config("reach"))
    env.reset_to(ZERO, q_goal)
    assert env.step(ZERO)[4]["is_success"]


def test_success_bonus_counts_once(ur5e):
    env = cpu_env(ur5e, terminate_on_success=False, horizon=12)
    env.reset_to(ZERO, ZERO)
    bonuses, flags = [], []
    for _ in range(12):
        _, _, terminated, truncated, info = env.step(ZERO)
        bonuses.append(info["metrics"]["reward/success"])
        flags.append((terminated, truncated))
        assert info["is_success"]
    assert bonuses == [100.0] + [0.0] * 11
    # Reached before the horizon: the time-out is a truncation, without penalty.
    assert flags == [(False, False)] * 11 + [(False, True)]
    assert info["metrics"]["reward/timeout"] == 0.0 and info["metrics"]["episode_success"] == 1.0


def test_a_success_counts_for_the_whole_episode(ur5e):
    """Reached, pushed away and back: no second bonus, and the time-out is not a failure."""
    env = cpu_env(ur5e, terminate_on_success=False, horizon=20)
    env.reset_to(ZERO, ZERO)
    push = np.array([1.0, 0, 0, 0, 0, 0])
    log = [env.step(a) for a in [ZERO] + [push] * 6]
    env.set_state(ZERO, np.zeros(6), t=env.t)  # put back at the goal, at rest, same episode
    log += [env.step(ZERO) for _ in range(13)]
    success = [info["is_success"] for *_, info in log]
    assert max(info["dist"] for *_, info in log) > 0.04
    assert success[0] and not any(success[1:7]) and success[-1]  # reached, left, back
    assert sum(info["metrics"]["reward/success"] for *_, info in log) == 100.0
    *_, terminated, truncated, info = log[-1]
    assert (terminated, truncated) == (False, True) and info["metrics"]["reward/timeout"] == 0.0
    assert info["metrics"]["episode_success"] == 1.0 and env.reached


def test_timeout_with_penalty_is_terminal(ur5e):
    env = cpu_env(ur5e, horizon=3)
    env.reset_to(ZERO, QUARTER_TURN)
    for t in (1, 2):
        _, _, terminated, truncated, info = env.step(ZERO)
        assert (terminated, truncated) == (False, False) and info["metrics"]["reward/timeout"] == 0.0
    _, reward, terminated, truncated, info = env.step(ZERO)
    assert (terminated, truncated) == (True, False)
    assert info["metrics"]["reward/timeout"] == -50.0
    assert reward == pytest.approx(-50.0 - 3.0 * info["dist"], abs=1e-6)
    assert info["metrics"]["episode_done"] == 1.0 and info["metrics"]["episode_success"] == 0.0
    assert info["metrics"]["episode_return"] == pytest.approx(env.episode_return) and env.episode_return < -50.0


def test_timeout_without_penalty_is_a_truncation(ur5e):
    env = cpu_env(ur5e, horizon=3, timeout_penalty=0.0)
    env.reset_to(ZERO, QUARTER_TURN)
    env.step(ZERO), env.step(ZERO)
    _, reward, terminated, truncated, info = env.step(ZERO)
    assert (terminated, truncated) == (False, True)
    assert info["metrics"]["reward/timeout"] == 0.0
    assert reward == pytest.approx(-3.0 * info["dist"], abs=1e-6)


def test_nonfinite_physics_ends_the_episode_without_reward(ur5e, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its "simulation is unstable" warning to ./MUJOCO_LOG.TXT
    env = cpu_env(ur5e)
    q0 = np.array([0.1, -1.0, 1.0, 0.0, 0.5, 0.0])
    env.reset_to(q0, QUARTER_TURN)
    env.data.qvel[:] = 1e300  # MuJoCo rejects this state (and resets its data)
    obs, reward, terminated, truncated, info = env.step(ZERO)
    assert terminated and not truncated and reward == 0.0
    assert info["nonfinite"] and info["metrics"]["nonfinite"] == 1.0
    assert np.all(np.isfinite(obs))
    np.testing.assert_allclose(obs[0:6], q0 / math.pi, rtol=1e-6)  # the last finite joint state, at rest
    np.testing.assert_array_equal(obs[6:12], 0.0)
    _, _, terminated, _, info = env.step(ZERO)  # and the next step is an ordinary one again
    assert not info["nonfinite"] and not terminated


# ------------------------------------------------------------------------------ goals
def _loop_run(robot, goal_speed, steps):
    """A moving goal's loop (fixed ends and side), ``steps`` zero-action steps: goals, rotations, angles."""
    from ddpg_jax.envs.task import goal_side_limit

    env = CpuReachEnv(robot, make_config("track", horizon=steps, goal_speed=goal_speed), seed=0)
    goal_q = np.array([0.2, -1.2, 1.4, -0.6, 1.1, 0.3])
    path_end = np.array([1.0, -0.8, 0.9, -1.2, 0.6, -0.4])
    side = 0.25 * goal_side_limit(goal_q, path_end, robot.q_min, robot.q_max, np) * np.array([1, -1, 1, -1, 1, -1])
    env.reset_to(ZERO, goal_q, path_end=path_end, path_side=side)
    goals, rots, angles = [env.goal_pos], [env.goal_rot], [env.path_angle]
    for _ in range(steps):
        _, _, _, _, info = env.step(ZERO)
        goals.append(info["goal_pos"])
        rots.append(env.goal_rot)
        angles.append(env.path_angle)
    return env, (goal_q, path_end, side), np.array(goals), np.array(rots), np.array(angles)


def test_moving_goal_moves_at_goal_speed_along_reachable_poses(ur5e):
    from ddpg_jax.envs.task import goal_loop
    from ddpg_jax.model import kinematics

    env, path, goals, rots, angles = _loop_run(ur5e, 0.1, 300)
    # Every goal is the pose of an in-limit configuration on the joint-space loop (jnp D-H kinematics).
    q, _ = goal_loop(*path, angles, np)
    pos, rot = map(np.asarray, kinematics.tcp_pose(ur5e.dh, q))
    np.testing.assert_allclose(goals, pos, atol=2e-6)
    np.testing.assert_allclose(rots, rot, atol=2e-6)
    assert np.all(q >= ur5e.q_min) and np.all(q <= ur5e.q_max)
    np.testing.assert_allclose(goals[0], env.tcp_pose(path[0])[0], atol=1e-12)  # it starts at goal_q's pose
    # Its speed: 0.1 m/s on every step from the first (measured: within 0.07%).
    step_len = np.linalg.norm(np.diff(goals, axis=0), axis=1)
    speed = step_len / env.config.control_dt
    assert np.mean(speed) == pytest.approx(0.1, rel=1e-3) and speed.min() > 0.099 and speed.max() < 0.1 * (1 + 1e-4)
    # Smooth: the direction of travel turns by at most 0.07 rad a step (measured 0.070).
    turn = np.linalg.norm(np.diff(np.diff(goals, axis=0), axis=0), axis=1) / step_len[:-1]
    assert turn.max() < 0.08


def test_moving_goal_laps_its_loop_in_arc_length_over_speed(ur5e):
    """At 1 m/s the goal closes its loop (the angle wraps) after the loop's TCP length / (speed x control period) steps."""
    from ddpg_jax.envs.task import goal_loop
    from ddpg_jax.model import kinematics

    env, path, goals, _, angles = _loop_run(ur5e, 1.0, 300)
    fine, _ = goal_loop(*path, np.linspace(0.0, 2.0 * math.pi, 20001), np)
    length = np.sum(np.linalg.norm(np.diff(np.asarray(kinematics.tcp_pose(ur5e.dh, fine)[0], np.float64), axis=0), axis=1))
    assert length == pytest.approx(4.675, abs=1e-3)
    lap = length / (1.0 * env.config.control_dt)  # 280.5 steps
    wraps = np.nonzero(np.diff(angles) < 0)[0] + 1
    assert len(wraps) == 1 and abs(wraps[0] - lap) < 2  # measured: step 282
    np.testing.assert_allclose(goals[wraps[0]], goals[0], atol=1.0 * env.config.control_dt)  # back where it started
    speed = np.linalg.norm(np.diff(goals, axis=0), axis=1) / env.config.control_dt
    assert np.mean(speed) == pytest.approx(1.0, rel=0.01) and speed.max() < 1.0 + 1e-4  # chords of 1.7 cm: measured mean 0.997


def test_fixed_goal_rejects_a_path(ur5e):
    env = cpu_env(ur5e)
    with pytest.raises(ValueError, match="path_end"):
        env.reset_to(ZERO, QUARTER_TURN, path_end=ZERO)
    with pytest.raises(ValueError, match="path_side"):
        env.reset_to(ZERO, QUARTER_TURN, path_side=ZERO)
    track = CpuReachEnv(ur5e, make_config("track"), seed=0)
    with pytest.raises(ValueError, match=r"path_side=\[7.0, .*outside the joint limits; allowed: \|path_side\| <= "):
        track.reset_to(ZERO, QUARTER_TURN, path_end=ZERO, path_side=[7.0, 0, 0, 0, 0, 0])


def test_set_goal_for_external_goal_sequences(ur5e):
    env = CpuReachEnv(ur5e, make_config("track"), seed=0)
    env.reset_to(ZERO, QUARTER_TURN)
    goal = TCP_AT_ZERO + np.array([0.0, 0.0, 0.05])
    obs = env.set_goal(goal, ROT_AT_ZERO)
    np.testing.assert_allclose(obs[12:15], [0.0, 0.0, -0.05], atol=1e-7)
    np.testing.assert_allclose(obs[15:18], 0.0, atol=1e-6)
    for _ in range(3):  # the set goal stays, even in the moving-goal task
        _, _, _, _, info = env.step(ZERO)
        np.testing.assert_array_equal(info["goal_pos"], goal)
        assert info["dist"] == pytest.approx(0.05, abs=1e-4)
    obs = env.set_goal(TCP_AT_ZERO)  # orientation kept
    np.testing.assert_allclose(env.goal_rot, ROT_AT_ZERO)
    with pytest.raises(ValueError, match="rotation"):
        env.set_goal(goal, np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="goal_pos"):
        env.set_goal([0.0, np.nan, 0.0])


class _ScriptedRng:
    """Stands in for a ``np.random.Generator``: the start, then the goal candidates, as given."""

    def __init__(self, q0, candidates):
        self.draws = [np.asarray(q0), np.asarray(candidates)]

    def uniform(self, low, high, size=None):
        out = self.draws.pop(0)
        assert out.shape == (np.broadcast_shapes(np.shape(low), np.shape(high)) if size is None else size)
        return out


def test_sample_start_goal_rule(ur5e):
    env = cpu_env(ur5e)
    for seed in range(5):
        q0, goal_q = env.sample_start_goal(np.random.default_rng(seed))
        assert np.all((q0 >= ur5e.q_min) & (q0 <= ur5e.q_max))
        assert np.linalg.norm(env.tcp_pose(goal_q)[0] - env.tcp_pose(q0)[0]) >= 0.15
    # Candidates whose TCPs are 0 m (joint 6 only), 0.25 m (joint 1 by 0.3 rad) and 1.20 m
    # (joint 1 by 90 deg) from the start's: the first far enough, else the farthest.
    cands = np.zeros((3, 6))
    cands[0, 5], cands[1, 0], cands[2, 0] = 1.0, 0.3, math.pi / 2
    for min_dist, pick in ((0.0, 0), (0.2, 1), (1.0, 2), (10.0, 2)):
        env = cpu_env(ur5e, min_goal_distance=min_dist, goal_candidates=3)
        q0, goal_q = env.sample_start_goal(_ScriptedRng(ZERO, cands))
        np.testing.assert_array_equal(q0, ZERO)
        np.testing.assert_array_equal(goal_q, cands[pick], err_msg=f"min_goal_distance={min_dist}")


def test_reset_seeding_is_reproducible(ur5e):
    env = cpu_env(ur5e)
    a = env.reset(seed=11)
    b = env.reset(seed=11)
    c = env.reset()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    env.reset(np.random.default_rng(11))
    np.testing.assert_array_equal(env.observation(), a)


# ------------------------------------------------------------------------------ payload
def test_payload_makes_a_held_arm_sag(ur5e):
    """Outstretched arm (q = 0), zero actions for 0.5 s: 3 kg at the flange pulls the TCP down."""
    z = {}
    for mass in (0.0, 3.0):
        env = cpu_env(ur5e, payload_mass_max=5.0)
        env.reset_to(ZERO, QUARTER_TURN, payload_mass=mass)
        assert env.payload_mass == mass
        for _ in range(30):
            env.step(ZERO)
        z[mass] = env.tcp_pos[2]
    assert abs(z[0.0] - TCP_AT_ZERO[2]) < 1e-5  # gravity-compensated: no drift without payload
    assert z[3.0] < TCP_AT_ZERO[2] - 0.005  # sags by more than 5 mm


def test_random_payload_is_drawn_within_the_configured_range(ur5e):
    env = cpu_env(ur5e, payload_mass_max=2.0)
    masses = []
    for _ in range(20):
        env.reset_to(ZERO, ZERO)
        masses.append(env.payload_mass)
    assert 0.0 <= min(masses) and max(masses) <= 2.0 and len(set(masses)) == 20
    assert cpu_env(ur5e).payload_mass == 0.0


# ------------------------------------------------------------------------------ bad inputs
def test_bad_inputs_raise_naming_the_value(ur5e):
    env = cpu_env(ur5e)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action has shape \(5,\)"):
        env.step(np.zeros(5))
    with pytest.raises(ValueError, match="action=.*nan"):
        env.step([0, 0, np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="action=.*not a numeric"):
        env.step("forward")
    with pytest.raises(ValueError, match="q0 has shape"):
        env.reset_to(np.zeros(7), ZERO)
    with pytest.raises(ValueError, match="goal_q=.*inf"):
        env.reset_to(ZERO, [0, 0, np.inf, 0, 0, 0])
    with pytest.raises(ValueError, match="payload_mass=-1.0"):
        env.reset_to(ZERO, ZERO, payload_mass=-1.0)
    with pytest.raises(ValueError, match="t=-2"):
        env.set_state(ZERO, ZERO, t=-2)
    with pytest.raises(ValueError, match="horizon"):
        cpu_env(ur5e, horizon=0)


def test_make_env_cpu_backend(ur5e):
    env = make_env("ur5e-track", backend="cpu", seed=3)
    assert isinstance(env, CpuReachEnv) and env.config.goal_mode == "moving"
    obs = env.reset()
    assert obs.shape == (24,) and np.all(np.isfinite(obs))


# ------------------------------------------------------------------------------ speed
def test_step_is_numpy_and_fast(ur5e):
    """The real-time runner steps at 240 Hz: a control step must fit well inside 4 ms."""
    env = cpu_env(ur5e, horizon=10_000, payload_mass_max=1.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 6))
    assert type(obs) is np.ndarray and obs.dtype == np.float32
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert all(type(v) is float for v in info["metrics"].values())
    times = []
    for _ in range(200):
        a = rng.uniform(-1, 1, 6)
        t0 = time.perf_counter()
        env.step(a)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 4e-3, f"median CpuReachEnv.step {np.median(times) * 1e3:.2f} ms"


# ------------------------------------------------------------------------------ gymnasium
def test_gymnasium_make_and_check_env():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    import ddpg_jax  # noqa: F401  (registers the ids)
    from ddpg_jax.envs.gym import ReachGymEnv, env_id

    ids = {env_id(n) for n in registered_names()}
    assert "ddpg_jax/ur5e-reach-v0" in ids and "ddpg_jax/aubo_i5-pose-v0" in ids
    assert ids <= set(gymnasium.envs.registry)
    env = gymnasium.make("ddpg_jax/ur5e-reach-v0")
    assert env.spec.max_episode_steps is None
    assert isinstance(env.unwrapped, ReachGymEnv)
    assert env.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (24,), np.float32)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (6,), np.float32)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # the observation is unbounded by design
        check_env(env.unwrapped)
    obs, info = env.reset(seed=5)
    assert obs.shape == (24,) and info["dist"] > 0.0
    obs2, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs, obs2)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and set(info) >= {"metrics", "dist", "rot_err", "tcp_pos", "goal_pos", "is_success"}
    env.close()


def test_gymnasium_env_truncates_itself_and_takes_options():
    import gymnasium

    import ddpg_jax  # noqa: F401

    env = gymnasium.make("ddpg_jax/ur5e-reach-v0", horizon=4, timeout_penalty=0.0)
    obs, info = env.reset(seed=0, options={"q0": ZERO, "goal_q": QUARTER_TURN})
    np.testing.assert_allclose(info["goal_pos"], TCP_AT_QUARTER, atol=1e-12)
    np.testing.assert_allclose(obs[0:6], 0.0)
    flags = [env.step(np.zeros(6, np.float32))[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"q0": ZERO, "goal": QUARTER_TURN})
    with pytest.raises(ValueError, match="both 'q0' and 'goal_q'"):
        env.reset(options={"q0": ZERO})
    track = gymnasium.make("ddpg_jax/aubo_i5-track-v0")
    assert track.unwrapped.config.goal_mode == "moving" and track.unwrapped.env.robot.name == "aubo_i5"


def test_registration_is_idempotent():
    import gymnasium

    from ddpg_jax.envs.gym import register_envs

    before = dict(gymnasium.envs.registry)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when it overrides an id
        ids = register_envs()
        assert register_envs() == ids
    assert len(ids) == len(registered_names())
    assert all(gymnasium.envs.registry[i] is before[i] for i in ids)


def _run_python(code: str, **env_vars) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **env_vars}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)


def test_import_ddpg_jax_stays_cheap():
    """``import ddpg_jax`` registers the gymnasium ids without importing jax, MJX or MuJoCo."""
    code = (
        "import sys, ddpg_jax, gymnasium\n"
        "print([m for m in ('jax', 'mujoco', 'mujoco.mjx', 'flax') if m in sys.modules])\n"
        "print('ddpg_jax/ur5e-reach-v0' in gymnasium.envs.registry)\n"
    )
    out = _run_python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["[]", "True"]


def test_rgb_array_rendering_headless():
    code = (
        "import mujoco\n"
        "try:\n"
        "    mujoco.GLContext(8, 8).make_current()\n"
        "except Exception:\n"
        "    print('no-gl'); raise SystemExit\n"
        "import ddpg_jax, gymnasium\n"
        "from ddpg_jax.envs.gym import rendering_available\n"
        "assert rendering_available()\n"
        "env = gymnasium.make('ddpg_jax/ur5e-reach-v0', render_mode='rgb_array', width=96, height=64)\n"
        "env.reset(seed=0); img = env.render()\n"
        "print(img.shape, img.dtype, float(img.std()) > 1.0)\n"
        "env.close()\n"
    )
    out = _run_python(code, MUJOCO_GL="egl")
    if out.stdout.strip() == "no-gl":
        pytest.skip(f"no headless OpenGL (EGL) here: {out.stderr[-300:]}")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(64, 96, 3) uint8 True"


def test_rgb_array_without_opengl_says_how_to_get_it():
    import gymnasium

    import ddpg_jax  # noqa: F401
    from ddpg_jax.envs.gym import rendering_available

    if rendering_available():
        pytest.skip("this process can render")
    env = gymnasium.make("ddpg_jax/ur5e-reach-v0")
    assert env.unwrapped.metadata["render_modes"] == []  # check_env then skips the render check
    with pytest.raises(ValueError, match="MUJOCO_GL=egl"):
        gymnasium.make("ddpg_jax/ur5e-reach-v0", render_mode="rgb_array")
