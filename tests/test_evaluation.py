"""The track and pose figures of ddpg_jax.evaluate.evaluation on hand-made distances and states (no compile).

Track: RMS and 95th percentile of the distance over the last ``TRACK_SCORED_STEPS`` of a
``TRACK_EVAL_HORIZON``-step episode, tracked when the RMS is under 2 cm. Pose: success at the last
step only when the position is within 2 cm and the angle within 10 degrees (C MuJoCo evaluator on
goals made by turning the UR5e's last joint, which leaves the flange's position where it is).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.envs import make_config, task
from ddpg_jax.evaluate import evaluation


def _track_dist():
    """Two 300-step episodes: far for 200 steps then 1 cm; and 95 steps at 1 cm with 5 at 50 cm in the last 100."""
    dist = np.ones((2, 300))
    dist[0, 200:] = 0.01
    dist[1, 200:] = 0.01
    dist[1, [210, 230, 250, 270, 290]] = 0.5
    return dist


def test_track_metrics_score_the_last_100_steps():
    m = evaluation.track_metrics(_track_dist(), np)
    rms1 = math.sqrt((95 * 0.01**2 + 5 * 0.5**2) / 100)  # 0.1122 m
    np.testing.assert_allclose(m["track_rms"], [0.01, rms1], rtol=1e-12)
    np.testing.assert_allclose(m["track_p95"], [0.01, 0.01 + 0.05 * 0.49], rtol=1e-12)  # linear interpolation at rank 94.05
    np.testing.assert_array_equal(m["track_success"], [1.0, 0.0])
    # The same figures in jnp (the JAX evaluator), and over a shorter window / episode.
    mj = evaluation.track_metrics(jnp.asarray(_track_dist(), jnp.float32), jnp)
    for k in m:
        np.testing.assert_allclose(np.asarray(mj[k]), m[k], atol=1e-5)  # float32
    np.testing.assert_allclose(evaluation.track_metrics(_track_dist(), np, last=150)["track_rms"][0], math.sqrt((50 + 100 * 1e-4) / 150))
    np.testing.assert_allclose(evaluation.track_metrics(_track_dist()[:, 250:], np)["track_rms"][0], 0.01)  # 50 steps: all scored
    with pytest.raises(ValueError, match=r"last=0; allowed: an integer >= 1"):
        evaluation.track_metrics(_track_dist(), np, last=0)


def test_summaries_add_the_task_figures_and_keep_the_reach_ones():
    reach, track, pose = make_config("reach"), make_config("track"), make_config("pose")
    dist = _track_dist()
    rot = np.zeros_like(dist)
    plain = evaluation.summarize(evaluation.task_metrics(dist, rot, reach, np))
    assert plain == evaluation.summarize(task.episode_metrics(dist, rot, 0.02, np))  # reach: unchanged
    assert not any(k.startswith(("track", "pose")) for k in plain)
    s = evaluation.summarize(evaluation.task_metrics(dist, rot, track, np))
    assert {k: s[k] for k in plain} == plain
    assert s["track_success_rate"] == 0.5 and s["track_rms"] == pytest.approx((0.01 + math.sqrt(0.012595)) / 2, rel=1e-9)
    assert s["track_rms_median"] == pytest.approx(s["track_rms"]) and s["track_p95"] == pytest.approx((0.01 + 0.0345) / 2)
    position_only = tuple(k for k in evaluation.SUMMARY_KEYS if k != "final_rot_err")  # no orientation asked for
    assert len(position_only) == len(evaluation.SUMMARY_KEYS) - 1
    assert evaluation.summary_keys(reach) == position_only
    assert evaluation.summary_keys(track) == position_only + evaluation.TRACK_SUMMARY_KEYS
    assert evaluation.summary_keys(pose) == evaluation.SUMMARY_KEYS + ("pose_success_rate", "final_rot_err_median_deg")
    assert set(evaluation.summary_keys(track)) - {"jitter"} <= set(s)  # jitter comes from the evaluators
    assert (evaluation.eval_horizon(track), evaluation.eval_horizon(reach), track.horizon) == (300, 150, 150)
    assert evaluation.TRACK_GOAL_SPEEDS == (0.05, 0.1, 0.2)


def test_pose_metrics_need_both_tolerances():
    # Last-step (distance [m], angle [deg]): both in; angle out; distance out; both just in; both out.
    final = [(0.010, 5.0), (0.010, 12.0), (0.030, 5.0), (0.0199, 9.9), (0.05, 30.0)]
    dist = np.array([[0.5, d] for d, _ in final])
    rot = np.radians([[90.0, a] for _, a in final])
    m = evaluation.pose_metrics(dist, rot, 0.02, 10.0, np)
    np.testing.assert_array_equal(m["pose_success"], [1, 0, 0, 1, 0])
    np.testing.assert_allclose(m["final_rot_err_deg"], [a for _, a in final])
    s = evaluation.summarize(evaluation.task_metrics(dist, rot, make_config("pose"), np))
    assert s["pose_success_rate"] == pytest.approx(0.4) and s["success_rate"] == pytest.approx(0.6)  # position alone: 3 of 5
    assert s["final_err_median"] == pytest.approx(0.0199) and s["final_rot_err_median_deg"] == pytest.approx(9.9)


def test_cpu_evaluator_counts_a_pose_success_only_within_both_tolerances(ur5e):
    """Goals 5 and 15 degrees about the flange axis (same position), and one 10 cm away: zero actions."""
    cfg = make_config("pose", horizon=5)
    q0 = np.array([0.3, -1.2, 1.4, -0.6, 1.1, 0.3])
    goals = np.tile(q0, (3, 1))
    goals[0, 5] += math.radians(5.0)
    goals[1, 5] += math.radians(15.0)
    goals[2, 0] += 0.15
    m = evaluation.evaluate_cpu(ur5e, cfg, lambda obs: np.zeros((len(obs), 6)), np.tile(q0, (3, 1)), goals)
    np.testing.assert_allclose(m["final_rot_err_deg"][:2], [5.0, 15.0], atol=0.05)
    assert m["final_err"][0] < 1e-3 and m["final_err"][1] < 1e-3 and m["final_err"][2] > 0.05
    np.testing.assert_array_equal(m["success"], [1, 1, 0])  # the position test alone
    np.testing.assert_array_equal(m["pose_success"], [1, 0, 0])
    with pytest.raises(ValueError, match=r"horizon=0; allowed: an integer >= 1"):
        evaluation.evaluate_cpu(ur5e, cfg, lambda obs: np.zeros((len(obs), 6)), q0[None], q0[None], horizon=0)


def test_the_cpu_evaluation_of_a_torque_run_draws_its_pairs_and_runs(ur5e):
    """The kinematic twin that draws the pairs takes position actions only; the C MuJoCo arm runs torques."""
    zero = lambda params, obs: jnp.zeros(obs.shape[:-1] + (6,))  # noqa: E731
    torque = evaluation.evaluate_policy(ur5e, make_config("reach", horizon=3, action_mode="torque"), zero, None, 2, 0, "cpu")
    position = evaluation.evaluate_policy(ur5e, make_config("reach", horizon=3), zero, None, 2, 0, "cpu")
    assert torque["episodes"] == position["episodes"] == 2
    # the same pairs: three control steps from the same starts leave both arms about as far from the same goals
    assert abs(torque["final_err"] - position["final_err"]) < 0.05 and position["final_err"] > 0.05


def test_the_training_range_in_words_and_joints_outside_it():
    from ddpg_jax.model.robot import load_robot

    ur5e = load_robot("ur5e")
    quarter = task.ReachConfig(sample_fraction=0.25)
    assert task.range_text(quarter) == "the central 25% of each joint's range"
    assert task.range_text(task.ReachConfig()) == "each joint's whole range"
    rng = task.training_range(ur5e.q_min, ur5e.q_max, quarter)
    lo, hi = task.sample_range(np.asarray(ur5e.q_min), np.asarray(ur5e.q_max), quarter)
    assert rng["q_low"] == lo.tolist() and rng["q_high"] == hi.tolist() and rng["sample_fraction"] == 0.25
    assert rng["q_high"][0] == pytest.approx(0.25 * ur5e.q_max[0])  # the UR5e's joints are centred on 0
    q = np.zeros(6)
    assert task.outside_range(q, ur5e.q_min, ur5e.q_max, quarter) == []
    q[2] = 0.9 * hi[2] + 0.1 * ur5e.q_max[2]  # beyond the central quarter
    q[4] = hi[4] + 2 * np.pi - 0.01  # a whole turn from a joint angle inside it: the same pose
    assert task.outside_range(q, ur5e.q_min, ur5e.q_max, quarter) == [2]
