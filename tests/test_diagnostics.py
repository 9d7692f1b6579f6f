"""Frozen-policy replay diagnostics on hand-made trajectories and curves with known defects.

Every defect is planted at known steps / joints and the checks must fire exactly there and stay
quiet on the smooth cases (a minimum-jerk reach, a still hold, a healthy learning curve). NumPy
plus the jnp kinematics for the UR5e singular case; no MJX.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.evaluate import diagnostics as D
from ddpg_jax.evaluate import plots
from ddpg_jax.model import kinematics

T = 150
MAX_STEP = math.radians(3.0)  # shipped arms: 180 deg/s at 60 Hz
Q0 = np.array([0.2, -1.6, 1.4, -1.2, 1.2, 0.3])
DQ = np.array([0.8, -0.5, 0.7, 0.6, 0.3, -0.9])
GOAL = np.array([0.4, 0.1, 0.3])


def min_jerk(n):
    """Minimum-jerk profile s in [0, 1] sampled at n points, end points included."""
    tau = np.linspace(0.0, 1.0, n)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def min_jerk_time(level):
    """tau in (0, 1) where the minimum-jerk profile reaches ``level`` (root of the quintic)."""
    roots = np.roots([6.0, -15.0, 10.0, 0.0, 0.0, -level])
    real = [r.real for r in roots if abs(r.imag) < 1e-12 and 0 < r.real < 1]
    assert len(real) == 1
    return real[0]


def fk(robot, q):
    with jax.enable_x64(True):
        return np.asarray(kinematics.tcp_pose(robot.dh, jnp.asarray(q, jnp.float64))[0])


@pytest.fixture(scope="module")
def reach(ur5e):
    """A smooth UR5e reach: minimum-jerk joint motion over 100 steps, then a perfectly still hold.

    Actions are the joint increments over the 3 deg maximum step (position-increment actions).
    """
    s = np.concatenate([min_jerk(101), np.ones(T - 101)])
    q = Q0 + s[:, None] * DQ
    actions = np.diff(q, axis=0, append=q[-1:]) / MAX_STEP
    tcp = fk(ur5e, q)
    kq = D.kinematic_quality(ur5e.dh, q)
    return {
        "actions": actions,
        "tcp_pos": tcp,
        "goal_pos": tcp[-1],
        "q": q,
        "q_min": ur5e.q_min,
        "q_max": ur5e.q_max,
        "manipulability": kq.manipulability,
        "cond": kq.cond,
    }


def synthetic(tcp, goal=GOAL, actions=None):
    """Episode arguments for a TCP path drawn by hand (still joints, zero actions)."""
    tcp = np.asarray(tcp, dtype=float)
    return {
        "actions": np.zeros((len(tcp), 6)) if actions is None else actions,
        "tcp_pos": tcp,
        "goal_pos": goal,
        "q": np.zeros((len(tcp), 6)),
        "q_min": -np.pi * np.ones(6),
        "q_max": np.pi * np.ones(6),
    }


def flagged(result):
    return {name for name, c in result["checks"].items() if c["flagged"]}


# ------------------------------------------------------------------------------------------------
# Quiet on smooth episodes
# ------------------------------------------------------------------------------------------------


def test_smooth_minimum_jerk_reach_is_ok(reach):
    res = D.analyze_episode(**reach)
    assert res["verdict"] == D.VERDICT_OK
    assert res["failures"] == [] and res["warnings"] == [] and res["remedies"] == {}
    assert flagged(res) == set()
    m = res["metrics"]
    assert m["success"] and m["final_err"] == 0.0
    assert m["avg_err"] == pytest.approx(np.linalg.norm(reach["tcp_pos"] - reach["goal_pos"], axis=1).mean())
    j = res["checks"]["jitter"]
    # Largest smooth change (~0.042) sits well under the 5x-typical threshold (~0.16).
    assert j["max_change"] < 0.5 * j["threshold"] and j["threshold"] == pytest.approx(5 * j["typical_change"])
    assert res["checks"]["jump"]["steps"] == [] and res["checks"]["jump"]["max_ratio"] < 0.5
    assert 1.0 <= res["checks"]["detour"]["ratio"] < 1.1
    assert res["checks"]["oscillation"]["crossings"] == 0
    # Far from singular configurations: UR5e well-conditioned poses.
    assert reach["manipulability"].min() > 0.02 and reach["cond"].max() < 20


def test_perfectly_still_policy_does_not_flag_numerical_noise():
    rng = np.random.default_rng(0)
    tcp = GOAL + 1e-6 * rng.standard_normal((T, 3))
    actions = 1e-7 * rng.standard_normal((T, 6))
    res = D.analyze_episode(**synthetic(tcp, actions=actions))
    assert res["verdict"] == D.VERDICT_OK and flagged(res) == set()
    j = res["checks"]["jitter"]
    cfg = D.DiagnosticsConfig()
    assert j["typical_change"] == cfg.typical_action_floor and j["threshold"] == cfg.jitter_min_change
    assert res["checks"]["jump"]["min_threshold"] == cfg.jump_min


def test_single_overshoot_is_not_oscillation():
    u = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    s = np.concatenate([0.3 + (-0.015 - 0.3) * min_jerk(60), -0.015 + 0.015 * min_jerk(30)[1:], np.zeros(T - 89)])
    res = D.analyze_episode(**synthetic(GOAL + s[:, None] * u))
    osc = res["checks"]["oscillation"]
    assert osc["axis_crossings"] == 1 and osc["crossings"] == 1 and not osc["flagged"]
    assert res["verdict"] == D.VERDICT_OK


# ------------------------------------------------------------------------------------------------
# Planted defects
# ------------------------------------------------------------------------------------------------


def test_jitter_fires_at_the_planted_steps_and_joints(reach):
    a = reach["actions"].copy()
    a[40, 2] += 0.8  # out-and-back spike on joint 2: changes into steps 40 and 41
    a[70:, 4] += 0.5  # abrupt lasting step on joint 4: change into step 70, not undone
    a[110, 0] += 0.6  # simultaneous spike on joints 0 and 5
    a[110, 5] -= 0.6
    res = D.analyze_episode(**{**reach, "actions": a})
    j = res["checks"]["jitter"]
    assert j["flagged"] and j["steps"] == [40, 41, 110, 111] and j["abrupt_steps"] == [70]
    assert [e["step"] for e in j["events"]] == [40, 41, 70, 110, 111]
    assert [e["joints"] for e in j["events"]] == [[2], [2], [4], [0, 5], [0, 5]]
    assert [e["kind"] for e in j["events"]] == ["spike", "spike", "step", "spike", "spike"]
    smooth = reach["actions"]
    d = smooth[40] - smooth[39]
    assert j["events"][0]["change"] == pytest.approx(np.abs(d).sum() - abs(d[2]) + abs(0.8 + d[2]))
    assert j["events"][2]["joint_changes"] == [pytest.approx(0.5 + smooth[70, 4] - smooth[69, 4])]
    assert j["events"][3]["joint_changes"] == [
        pytest.approx(0.6 + smooth[110, 0] - smooth[109, 0]),
        pytest.approx(-0.6 + smooth[110, 5] - smooth[109, 5]),
    ]
    assert j["chatter_joints"] == []
    assert res["failures"] == ["jitter"] and res["verdict"] == D.VERDICT_FLAWED and res["metrics"]["success"]
    assert "0.05" in res["remedies"]["jitter"]


def test_lasting_action_step_is_abrupt_not_jitter(reach):
    a = reach["actions"].copy()
    a[90:, 1] -= 0.4  # one abrupt change that is not undone: no high-frequency content
    res = D.analyze_episode(**{**reach, "actions": a})
    j = res["checks"]["jitter"]
    assert j["abrupt_steps"] == [90] and j["events"][0]["joints"] == [1]
    assert j["steps"] == [] and not j["flagged"] and res["verdict"] == D.VERDICT_OK


def test_fast_saturated_approach_and_noisy_hold_is_ok(ur5e):
    """A trained policy's usual shape: saturated actions, a fast exponential arrival, then small
    noisy corrections for most of the episode. Its median step is hold-level noise, yet neither
    the desaturation nor the reaching speed counts as jitter or as a TCP jump."""
    rng = np.random.default_rng(4)
    q_goal = Q0 + DQ
    q, actions = [Q0], []
    for _ in range(T):
        a = np.clip(0.3 * (q_goal - q[-1]) / MAX_STEP, -1, 1) + 3e-3 * rng.standard_normal(6)
        actions.append(a)
        q.append(q[-1] + a * MAX_STEP)
    q, actions = np.array(q[:-1]), np.array(actions)
    tcp = fk(ur5e, q) + 1e-4 * rng.standard_normal((T, 3))
    kq = D.kinematic_quality(ur5e.dh, q)
    res = D.analyze_episode(actions, tcp, fk(ur5e, q_goal), q, ur5e.q_min, ur5e.q_max, kq.manipulability, kq.cond)
    assert res["verdict"] == D.VERDICT_OK and flagged(res) == set()
    j, jump = res["checks"]["jitter"], res["checks"]["jump"]
    assert j["abrupt_steps"] and min(j["abrupt_steps"]) < 30  # the desaturation is above 5x typical ...
    assert j["steps"] == []  # ... but never undone, so not jitter
    assert jump["typical_displacement"] < 2e-3 < 0.02 < jump["max_displacement"]  # hold-level median
    assert jump["steps"] == []


def test_spike_among_constant_commands(reach):
    """Constant commands: the median change is 0 (floored), so a modest spike still stands out."""
    a = np.full((T, 6), 0.2)
    a[60, 1] += 0.3
    res = D.analyze_episode(**{**reach, "actions": a})
    j = res["checks"]["jitter"]
    assert j["median_change"] == 0.0 and j["threshold"] == D.DiagnosticsConfig().jitter_min_change
    assert j["steps"] == [60, 61] and [e["joints"] for e in j["events"]] == [[1], [1]]
    assert [e["change"] for e in j["events"]] == [pytest.approx(0.3), pytest.approx(0.3)]
    assert res["failures"] == ["jitter"]


def test_persistent_chatter_is_jitter_even_when_the_median_is_jittery(reach):
    a = reach["actions"].copy()
    a[:, 3] += 0.3 * (-1.0) ** np.arange(T)  # bang-bang on joint 3 all episode long
    res = D.analyze_episode(**{**reach, "actions": a})
    j = res["checks"]["jitter"]
    assert j["n_flagged"] == 0  # the 5x-median rule is blind here: every step is "typical"
    assert j["chatter_joints"] == [3] and j["flagged"]
    assert j["reversal_rate"][3] == pytest.approx(1.0) and max(np.delete(j["reversal_rate"], 3)) < 0.05
    assert res["failures"] == ["jitter"]


def test_tcp_jump_near_the_ur5e_wrist_singularity(ur5e):
    t = np.arange(T)
    q = np.tile(np.array([0.2, -1.6, 1.4, -1.2, 0.0, 0.3]), (T, 1))
    q[:, 4] = 0.01 * (50 - t)  # wrist_2 passes through 0 (the wrist singularity) at step 50
    q[:, 0] += 0.002 * t
    q[50:, 3] += 0.6  # wrist_1 whips by 0.6 rad at the singular step
    q[120:, 0] += 0.3  # the base jumps by 0.3 rad far from any singularity (q[4] = -0.7)
    tcp = fk(ur5e, q)
    kq = D.kinematic_quality(ur5e.dh, q)
    assert kq.manipulability[50] < 1e-12 and kq.cond[50] > 1e8
    assert kq.cond[120] < 15

    res = D.analyze_episode(
        tcp_pos=tcp,
        goal_pos=tcp[-1],
        q=q,
        actions=np.zeros((T, 6)),
        q_min=ur5e.q_min,
        q_max=ur5e.q_max,
        manipulability=kq.manipulability,
        cond=kq.cond,
    )
    jump = res["checks"]["jump"]
    assert jump["steps"] == [50, 120]
    assert [e["near_singular"] for e in jump["events"]] == [True, False]
    assert jump["near_singular_steps"] == [50]
    ev50, ev120 = jump["events"]
    assert ev50["manipulability"] < 1e-12 and ev50["cond"] > 1e8
    assert ev120["manipulability"] > 0.02 and ev120["cond"] < 15
    # Displacements agree with the FK of the two configurations.
    assert ev50["displacement"] == pytest.approx(np.linalg.norm(tcp[50] - tcp[49]))
    assert ev50["displacement"] > 0.05 and ev120["displacement"] > 0.1
    assert "jump" in res["failures"]
    assert res["remedies"]["jump"] == D.REMEDIES["jump_singular"]
    # The near-singular warning: in this pose cond ~ 8 / |q[4]|, above 100 for |q[4]| <= 0.08 rad
    # (4.6 deg), i.e. steps 42-56 (manipulability is then under 6.2e-3, its own 2e-3 rule is tighter).
    sing = res["checks"]["singularity"]
    assert "near_singular" in res["warnings"]
    assert sing["steps"] == list(range(42, 57))
    assert kq.cond[41] < 100 < kq.cond[42] and kq.cond[57] < 100 < kq.cond[56]


def test_jump_away_from_singularities_gets_the_plain_remedy(reach):
    tcp = reach["tcp_pos"].copy()
    tcp[30:, 2] += 0.08  # the TCP leaps 8 cm in one step; the arm is well-conditioned
    res = D.analyze_episode(**{**reach, "tcp_pos": tcp, "goal_pos": tcp[-1]})
    assert res["checks"]["jump"]["steps"] == [30]
    assert res["checks"]["jump"]["events"][0]["near_singular"] is False
    assert res["remedies"]["jump"] == D.REMEDIES["jump"]


def test_oscillation_counts_each_crossing_through_the_goal():
    u = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    amp = 0.03
    s = np.zeros(T)
    s[:50] = 0.3 + (amp - 0.3) * min_jerk(50)  # approach along u, arriving at +amp at step 49
    k = np.arange(23)
    s[49:72] = amp * np.cos(2 * np.pi * k / 8)  # 8-step period, ends at 0 on step 71
    res = D.analyze_episode(**synthetic(GOAL + s[:, None] * u))
    osc = res["checks"]["oscillation"]
    # Side changes confirmed at the first sample past -5 mm / +5 mm: k = 3, 7, 11, 15, 19.
    assert osc["crossing_steps"] == [52, 56, 60, 64, 68] and osc["axis_crossings"] == 5
    # The distance turns at every k = 2, 4, ..., 20 (10 reversals, 5 in-out cycles).
    assert osc["turn_steps"] == list(range(51, 70, 2)) and osc["radial_reversals"] == 10
    assert osc["crossings"] == 5 and osc["flagged"]
    assert abs(abs(np.dot(osc["principal_direction"], u)) - 1.0) < 1e-9
    assert res["failures"] == ["oscillation"] and res["verdict"] == D.VERDICT_FLAWED
    assert res["metrics"]["success"]


def test_oscillation_in_and_out_without_passing_through_the_goal():
    u = np.array([0.0, 0.6, 0.8])
    s = np.zeros(T)
    s[:50] = 0.3 + (0.035 - 0.3) * min_jerk(50)  # approach along u, 3.5 cm short at step 49
    k = np.arange(41)
    s[49:90] = 0.0225 + 0.0125 * np.cos(2 * np.pi * k / 10)  # 1 cm <-> 3.5 cm, 10-step period
    s[89:110] = 0.035 * (1 - min_jerk(21))  # then settles on the goal
    res = D.analyze_episode(**synthetic(GOAL + s[:, None] * u))
    osc = res["checks"]["oscillation"]
    assert osc["axis_crossings"] == 0  # always on the same side of the goal
    assert osc["turn_steps"] == [54, 59, 64, 69, 74, 79, 84, 89] and osc["radial_reversals"] == 8
    assert osc["crossings"] == 4 and osc["flagged"]
    assert res["failures"] == ["oscillation"]


def test_joint_limit_proximity_exact_steps_and_joints(reach):
    span = 4.0
    q_min = reach["q"].min(axis=0) - 1.0
    q_max = q_min + span
    # Joint 1 (moves -1.6 -> -2.1) gets within 0.05 * 4 = 0.2 of a lower limit at -2.2 once
    # q1 < -2.0, i.e. s > 0.8; joint 4 (1.2 -> 1.5) nears an upper limit at 1.56 once s > 0.16 / 0.3.
    q_min[1], q_max[1] = -2.2, -2.2 + span
    q_max[4], q_min[4] = 1.56, 1.56 - span
    res = D.analyze_episode(**{**reach, "q_min": q_min, "q_max": q_max})
    first1 = math.floor(100 * min_jerk_time(0.8)) + 1
    first4 = math.floor(100 * min_jerk_time(0.16 / 0.3)) + 1
    assert (first1, first4) == (68, 52)
    jl = res["checks"]["joint_limits"]
    assert jl["flagged"] and jl["joints"] == [1, 4]
    assert jl["hits"] == [
        {"joint": 1, "side": "lower", "steps": list(range(first1, T))},
        {"joint": 4, "side": "upper", "steps": list(range(first4, T))},
    ]
    assert jl["steps"] == list(range(first4, T))
    assert jl["min_clearance_fraction"][1] == pytest.approx(0.1 / span)
    # A warning with the joint-range remedy; the episode itself still reaches cleanly.
    assert res["verdict"] == D.VERDICT_OK and res["warnings"] == ["joint_limits"]
    assert "--w-joint-range" in res["remedies"]["joint_limits"]


def test_detour_ratio_matches_the_geometry():
    p0 = GOAL - np.array([0.4, 0.0, 0.0])
    waypoint = p0 + np.array([0.2, 0.4, 0.0])
    s = min_jerk(51)
    leg1 = p0 + s[:, None] * (waypoint - p0)
    leg2 = waypoint + s[1:, None] * (GOAL - waypoint)
    tcp = np.concatenate([leg1, leg2, np.tile(GOAL, (T - 101, 1))])
    res = D.analyze_episode(**synthetic(tcp))
    det = res["checks"]["detour"]
    length = math.hypot(0.2, 0.4)  # both legs
    reach_step = 50 + math.floor(50 * min_jerk_time(1.0 - 0.02 / length)) + 1
    assert res["metrics"]["first_reach_step"] == det["end_step"] == reach_step
    d_r = np.linalg.norm(tcp[reach_step] - GOAL)
    p_r = GOAL + (waypoint - GOAL) / length * d_r
    expected = (2 * length - d_r) / np.linalg.norm(p_r - p0)
    assert det["ratio"] == pytest.approx(expected, rel=1e-9) and 2.1 < det["ratio"] < 2.3
    assert det["flagged"] and res["failures"] == ["detour"]  # avg_err / initial is 0.52: no sprint
    assert res["verdict"] == D.VERDICT_FLAWED and "--normalize-terms" in res["remedies"]["detour"]


def test_last_moment_sprint():
    p0 = GOAL + np.array([0.0, 0.3, 0.0])
    s = np.concatenate([np.zeros(130), min_jerk(16), np.ones(4)])
    tcp = p0 + s[:, None] * (GOAL - p0)
    res = D.analyze_episode(**synthetic(tcp))
    sp = res["checks"]["sprint"]
    # 130 samples at the start, the rush averages half the distance (symmetric profile): 138 / 150.
    assert sp["avg_over_initial"] == pytest.approx(138 / 150, rel=1e-12)
    assert sp["flagged"] and res["metrics"]["success"]
    assert res["checks"]["detour"]["ratio"] == pytest.approx(1.0)
    assert res["failures"] == ["sprint"] and res["verdict"] == D.VERDICT_FLAWED
    # The optional absolute rule.
    cfg = D.DiagnosticsConfig(sprint_avg_fraction=10.0, sprint_avg_err_abs=0.25)
    sp2 = D.analyze_episode(**synthetic(tcp), config=cfg)["checks"]["sprint"]
    assert sp2["flagged"] and sp2["reasons"] == ["avg_err > 0.25 m"]


def test_did_not_converge_and_not_held():
    p0 = GOAL + np.array([0.4, 0.0, 0.0])
    far = GOAL + np.array([0.12, 0.0, 0.0])
    tcp = np.concatenate([p0 + min_jerk(80)[:, None] * (far - p0), np.tile(far, (T - 80, 1))])
    res = D.analyze_episode(**synthetic(tcp))
    assert res["verdict"] == D.VERDICT_NOT_CONVERGED and res["failures"] == ["did_not_converge"]
    assert res["metrics"]["min_err"] == pytest.approx(0.12)
    assert "reward scale" in res["remedies"]["did_not_converge"]

    near = GOAL + np.array([0.01, 0.0, 0.0])
    drift = GOAL + np.array([0.04, 0.0, 0.0])
    tcp = np.concatenate([p0 + min_jerk(81)[:, None] * (near - p0), near + min_jerk(70)[1:, None] * (drift - near)])
    res = D.analyze_episode(**synthetic(tcp))
    assert res["verdict"] == D.VERDICT_POOR and res["failures"] == ["not_held"]
    assert res["metrics"]["final_err"] == pytest.approx(0.04) and not res["metrics"]["success"]


def test_moving_goal_and_input_validation(reach):
    goal = np.tile(reach["goal_pos"], (T, 1))
    res = D.analyze_episode(**{**reach, "goal_pos": goal})
    assert res["verdict"] == D.VERDICT_OK
    with pytest.raises(ValueError, match="one T"):
        D.analyze_episode(**{**reach, "q": reach["q"][:-1]})
    with pytest.raises(ValueError, match="cond"):
        D.analyze_episode(**{**reach, "cond": reach["cond"][:-1]})
    # Without manipulability the singularity classification is skipped, not guessed.
    res = D.analyze_episode(**{**reach, "manipulability": None, "cond": None})
    assert res["checks"]["singularity"] == {"flagged": False, "available": False}


def test_kinematic_quality_uses_the_project_kinematics(ur5e):
    q = np.random.default_rng(1).uniform(-np.pi, np.pi, (20, 6))
    q[0, 4] = 0.0
    kq = D.kinematic_quality(ur5e.dh, q)
    assert kq.manipulability.shape == (20,) and kq.cond.dtype == np.float64
    jac = kinematics.geometric_jacobian(ur5e.dh, jnp.asarray(q[1:], jnp.float32))
    np.testing.assert_allclose(kq.manipulability[1:], np.asarray(kinematics.manipulability(jac)), rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(kq.cond[1:], np.asarray(kinematics.condition_number(jac)), rtol=1e-2)
    assert kq.manipulability[0] < 1e-12 and kq.cond[0] > 1e8


# ------------------------------------------------------------------------------------------------
# Training curves
# ------------------------------------------------------------------------------------------------

N = 60


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def records(ret, critic, actor, success, step=100_000):
    return [
        {
            "transitions": (i + 1) * step,
            "episode_return": ret[i],
            "critic_loss": critic[i],
            "actor_loss": actor[i],
            "success_rate": success[i],
        }
        for i in range(len(ret))
    ]


def healthy_curves(seed=0, critic_rises=False):
    rng = np.random.default_rng(seed)
    i = np.arange(N)
    progress = sigmoid((i - 20) / 4.0)
    ret = -400 + 350 * progress + 10 * rng.standard_normal(N)
    if critic_rises:  # critic loss grows with the values while the return improves: still healthy
        critic = 2 + 8 * progress + 0.3 * rng.standard_normal(N)
    else:
        critic = 5 + 20 * np.exp(-(((i - 15) / 10.0) ** 2)) + 0.5 * rng.standard_normal(N)
    actor = 40 + 260 * (1 - progress) + 5 * rng.standard_normal(N)
    success = np.clip(0.95 * progress + 0.03 * rng.standard_normal(N), 0, 1)
    return records(ret, critic, actor, success)


@pytest.mark.parametrize("critic_rises", [False, True])
def test_healthy_learning_curve_is_quiet(critic_rises):
    res = D.analyze_curves(healthy_curves(critic_rises=critic_rises))
    assert res["verdict"] == "healthy" and res["detected"] == []
    assert all(p["decided"] for p in res["patterns"].values())
    if critic_rises:  # the over-estimation shape minus the flat return
        ev = res["patterns"]["q_overestimation"]["evidence"]
        assert ev["episode_return"]["delta"] > 0


def test_reward_scale_too_small():
    rng = np.random.default_rng(1)
    i = np.arange(N)
    ret = -300 + 15 * rng.standard_normal(N)
    critic = 1 + 50 * np.exp(-i / 15) + 0.3 * rng.standard_normal(N)
    actor = 30 + 2 * rng.standard_normal(N)
    success = np.clip(0.02 + 0.02 * rng.standard_normal(N), 0, 1)
    res = D.analyze_curves(records(ret, critic, actor, success))
    assert res["detected"] == ["reward_scale_too_small"]
    ev = res["patterns"]["reward_scale_too_small"]["evidence"]
    assert ev["critic_loss"]["relative"] < -0.8 and abs(ev["episode_return"]["relative"]) < 0.05
    assert "reward scale is too small" in res["patterns"]["reward_scale_too_small"]["hint"]


def test_q_overestimation():
    rng = np.random.default_rng(2)
    i = np.arange(N)
    ret = -250 + 40 * sigmoid((i - 8) / 3.0) + 8 * rng.standard_normal(N)  # early gain, then flat
    late = np.clip(i - 30, 0, None)
    critic = 2 + 0.5 * np.exp(late / 8.0) + 0.2 * rng.standard_normal(N)  # blows up late
    actor = 60 - 8 * late + 3 * rng.standard_normal(N)  # -Q keeps falling
    success = np.clip(0.1 + 0.03 * rng.standard_normal(N), 0, 1)
    res = D.analyze_curves(records(ret, critic, actor, success))
    assert res["detected"] == ["q_overestimation"]
    ev = res["patterns"]["q_overestimation"]["evidence"]
    assert ev["critic_loss"]["relative"] > 0.3 and ev["actor_loss"]["relative"] < -0.3
    assert "tau" in res["patterns"]["q_overestimation"]["hint"]


def test_late_collapse():
    rng = np.random.default_rng(3)
    i = np.arange(N)
    ret = -400 + 350 * sigmoid((i - 12) / 3.0) + 10 * rng.standard_normal(N)
    ret[51:] = -330 + 10 * rng.standard_normal(N - 51)  # the last 9 points collapse
    critic = 5 + 0.5 * rng.standard_normal(N)
    actor = 100 + 5 * rng.standard_normal(N)
    success = np.where(i < 51, np.clip(0.9 * sigmoid((i - 12) / 3.0), 0, 1), 0.05)
    res = D.analyze_curves(records(ret, critic, actor, success))
    assert res["detected"] == ["late_collapse"]
    ev = res["patterns"]["late_collapse"]["evidence"]
    assert ev["drop_fraction_of_gain"] > 0.7 and ev["success_rate_collapse"] is True
    assert ev["late_from_transitions"] == 52 * 100_000
    assert "noise decayed too fast" in res["patterns"]["late_collapse"]["hint"]
    # The same run before the collapse (cut at point 51) is healthy.
    assert D.analyze_curves(records(ret, critic, actor, success)[:51])["detected"] == []


def test_curves_tolerate_missing_and_nan_values():
    recs = healthy_curves()
    recs[3]["critic_loss"] = float("nan")
    recs[7].pop("actor_loss")
    recs[9]["episode_return"] = None
    recs[11]["success_rate"] = "n/a"
    recs = recs[::-1]  # out of order: sorted by transitions
    res = D.analyze_curves(recs)
    assert res["detected"] == [] and res["verdict"] == "healthy"
    assert res["patterns"]["reward_scale_too_small"]["evidence"]["critic_loss"]["points"] == N - 1
    few = D.analyze_curves(healthy_curves()[:4])
    assert few["verdict"] == "undecided" and not any(p["decided"] for p in few["patterns"].values())
    assert D.analyze_curves([])["verdict"] == "undecided"


# ------------------------------------------------------------------------------------------------
# Report and plots
# ------------------------------------------------------------------------------------------------


def test_write_report_markdown_and_plain_json(tmp_path, reach):
    a = reach["actions"].copy()
    a[40, 2] += 0.8
    a[41, 2] += 0.0
    a[80:, 0] += 0.5
    good = D.analyze_episode(**reach)
    bad = {**D.analyze_episode(**{**reach, "actions": a}), "name": "jittery"}
    assert bad["checks"]["jitter"]["flagged"]
    curves = D.analyze_curves(healthy_curves())
    result = {"episodes": [good, bad], "curves": curves, "seed": np.int64(7), "cond_max": np.float32(np.inf)}
    paths = D.write_report(result, tmp_path / "out")
    data = json.loads(paths["json"].read_text())  # strict JSON: NaN/inf written as null
    assert data["seed"] == 7 and data["cond_max"] is None
    assert [e["verdict"] for e in data["episodes"]] == [D.VERDICT_OK, D.VERDICT_FLAWED]
    ov = data["overall"]
    assert ov["verdict"] == D.VERDICT_FLAWED and ov["verdict_counts"][D.VERDICT_OK] == 1  # both end on the goal
    assert ov["failure_counts"] == {"jitter": 1} and ov["remedies"]["jitter"] == D.REMEDIES["jitter"]
    json.dumps(data, allow_nan=False)
    md = paths["markdown"].read_text()
    assert "**Overall verdict: reaches, with flaws**" in md
    assert "### jittery: reaches, with flaws" in md and "### episode 0: ok" in md
    assert D.REMEDIES["jitter"] in md and "40 (joints [2], spike)" in md
    assert f"## Remedies\n\n{D.REMEDY_FLAGS_NOTE}\n" in md  # where the remedies' flags go
    # A single analysed episode is accepted too.
    single = D.write_report(good, tmp_path / "single")
    assert json.loads(single["json"].read_text())["overall"]["verdict"] == D.VERDICT_OK


def test_plots_write_pngs(tmp_path, reach):
    a = reach["actions"].copy()
    a[40, 2] += 0.8
    res = D.analyze_episode(**{**reach, "actions": a})
    dist = np.linalg.norm(reach["tcp_pos"] - reach["goal_pos"], axis=1)
    out = [
        plots.plot_tcp_path_3d(reach["tcp_pos"], reach["goal_pos"], res["checks"]["jitter"]["steps"], tmp_path / "p" / "tcp.png"),
        plots.plot_distance(dist, 0.02, tmp_path / "dist.png"),
        plots.plot_actions(a, tmp_path / "actions.png", res["checks"]["jitter"]["steps"], threshold=res["checks"]["jitter"]["threshold"]),
        plots.plot_manipulability(reach["manipulability"], tmp_path / "manip.png", cond=reach["cond"], threshold=2e-3),
        plots.plot_training_curves(healthy_curves() + [{"transitions": 7e6}], tmp_path / "curves.png"),
        plots.plot_training_curves([], tmp_path / "empty.png"),
    ]
    for p in out:
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_the_goal_is_drawn_over_the_flagged_steps(reach):
    steps = list(range(len(reach["tcp_pos"])))  # every step flagged: crosses all along the path, the goal among them
    fig = plots.tcp_path_figure(reach["tcp_pos"], reach["goal_pos"], steps)
    ax = fig.axes[0]
    assert ax.computed_zorder is False  # matplotlib draws by zorder, not by depth
    by_label = {a.get_label(): a.get_zorder() for a in [*ax.collections, *ax.lines]}
    assert by_label["goal"] == max(by_label.values()) > by_label[f"flagged ({len(steps)})"]


def test_moving_averages_start_at_the_first_point():
    y = np.array([0.0, 3.0, 6.0, 9.0, 12.0, 0.0])
    np.testing.assert_allclose(plots.moving_average(y, 3), [0.0, 1.5, 3.0, 6.0, 9.0, 7.0])
    assert plots.moving_average(np.ones(50), 7).tolist() == [1.0] * 50  # no jump at the start of a flat curve


def test_the_near_singular_advice_is_about_singularities_not_joint_limits():
    text = D.REMEDIES["near_singular"]
    assert "limit" not in text and "singular" in text and "--w-action-change" in text
    assert "limit" in D.REMEDIES["joint_limits"]


def _train_cli():
    """(the dataclass scripts/train.py hands to tyro.cli, its default): the trainer's real CLI."""
    import tyro
    from _small_run import load_script

    seen = {}

    def capture(cls, *, args=None, default=None, **kwargs):
        seen.update(cls=cls, default=default)
        raise SystemExit(0)

    train = load_script("train")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tyro, "cli", capture)
        with pytest.raises(SystemExit):
            train.main([])
    return seen["cls"], seen["default"]


def test_every_remedy_names_flags_of_the_train_script():
    import dataclasses
    import re

    import tyro

    cls, default = _train_cli()
    # Every field's own name: the trainer's, and those of the task and the update it holds (tyro shows them unprefixed).
    values = {f.name: getattr(default, f.name) for f in dataclasses.fields(cls) if f.name not in ("env", "learner")}
    values.update(dataclasses.asdict(default.env), **dataclasses.asdict(default.learner))
    flags = {}  # tyro's names: --field-name, and --no-field-name for a bool
    for name, value in values.items():
        flags["--" + name.replace("_", "-")] = name
        if isinstance(value, bool):
            flags["--no-" + name.replace("_", "-")] = name
    texts = {**{f"REMEDIES[{k}]": v for k, v in D.REMEDIES.items()}, **{f"CURVE_HINTS[{k}]": v for k, v in D.CURVE_HINTS.items()}}
    texts["REMEDY_FLAGS_NOTE"] = D.REMEDY_FLAGS_NOTE
    used = set()
    for where, text in texts.items():
        named = re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text)
        unknown = [n for n in named if n not in flags]
        assert not unknown, f"{where} names {unknown}, which scripts/train.py does not have"
        assert "ReachConfig" not in text, f"{where} names a ReachConfig field instead of a train.py flag"
        if where != "REMEDY_FLAGS_NOTE":
            assert named, f"{where} names no train.py flag: a command-line user cannot act on it"
        used.update(named)
    assert {"--w-distance", "--w-joint-range", "--normalize-terms", "--w-action-change"} <= used
    # tyro itself accepts every flag named (each given its default's value, a bool alone).
    argv, expect = [], {}
    for flag in sorted(used):
        name = flags[flag]
        value = values[name]
        if isinstance(value, bool):
            argv.append(flag)
            expect[name] = not flag.startswith("--no-")
        elif value is None:  # --out: any path
            argv += [flag, "elsewhere"]
        else:
            argv += [flag, *(map(str, value) if isinstance(value, tuple) else [str(value)])]
            expect[name] = value
    parsed = tyro.cli(cls, args=argv, default=default)
    nested = {**dataclasses.asdict(parsed.env), **dataclasses.asdict(parsed.learner)}
    assert {name: nested[name] if name in nested else getattr(parsed, name) for name in expect} == expect


def test_the_overall_verdict_tells_flawed_reaches_from_poor_ones():
    """Episodes that end on the goal with a failed quality check count towards "reaches, with flaws",
    not "converged to a poor policy" (which ends off the goal); the ok fraction (0.9) decides."""

    def eps(ok, flawed, poor):
        return [
            {"verdict": v, "failures": [] if v == D.VERDICT_OK else ["jitter"], "metrics": {"success": v != D.VERDICT_POOR}}
            for v, k in ((D.VERDICT_OK, ok), (D.VERDICT_FLAWED, flawed), (D.VERDICT_POOR, poor))
            for _ in range(k)
        ]

    assert D.summarize(eps(9, 1, 0))["verdict"] == D.VERDICT_OK
    assert D.summarize(eps(5, 4, 1))["verdict"] == D.VERDICT_FLAWED
    assert D.summarize(eps(5, 3, 2))["verdict"] == D.VERDICT_POOR
    assert D.summarize(eps(0, 10, 0))["verdict_counts"][D.VERDICT_FLAWED] == 10 and D.summarize(eps(5, 3, 2))["success_rate"] == 0.8
