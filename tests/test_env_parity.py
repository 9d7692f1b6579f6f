"""The three reach backends agree: kinematic ``ReachEnv`` (jnp), MJX ``ReachEnv`` and ``CpuReachEnv``.

One MJX program is compiled for the whole file: 8 vmapped UR5e envs, 20 control steps of
``lax.scan`` from start states set exactly (q0, qdot, goal, previous action, step count,
payload), shared by a module fixture. The 8 lanes are scenarios (``LANES``).

Tolerances found (MJX float32 vs C MuJoCo float64, 4 substeps of 1/240 s per control step):

* Same physics state -> same observation to 1e-5 (measured <= 4e-7), same reward and flags.
* Trajectories while no servo saturates: qpos within 1e-5 rad over 20 control steps (measured
  <= 2e-6), qvel within 1e-4 rad/s, observations within 1e-5, rewards within 1e-4.
* With a payload, qpos within 1e-4 rad (measured 3e-5): ``MJXPhysics.init`` does not run the
  kinematics, so the first substep of an episode sees ``site_xpos = xipos = 0`` and applies the
  payload's weight without its moment about the link's centre of mass; C MuJoCo starts from
  the real positions.
* Saturating servos (random actions, |force| at the effort limit within a control step) part by
  ~1e-2 rad over 20 steps, so only a 0.05 rad bound is asserted: C MuJoCo's implicitfast drops a
  force-clamped actuator's kv from the implicit damping (``mjd_actuator_vel``: "skip if force is
  clamped by forcerange"), MJX 3.17's ``deriv_smooth_vel`` keeps it, over-damping saturated joints.
"""

import math

import jax
import numpy as np
import pytest

from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.envs.reach import ReachEnv
from ddpg_jax.envs.task import ReachConfig

N, T = 8, 20
# Payload path compiled in (mass set per lane); the precision, settle, hold and action terms on, so
# that every backend's terms are compared. The kernel term is left out: its 0.2 mm kernel turns the
# backends' 1e-5 m trajectory differences into reward differences above REWARD_TOL near the goal (its
# formula is one function of the distance for every backend, tested in test_reach_env.py).
CONFIG = ReachConfig(payload_mass_max=2.0, w_precision=2.0, w_settle=1.0, hold_bonus=3.0, w_action=0.05)
LANES = {
    "smooth": 0,  # slow sinusoidal actions from rest: no servo saturates
    "smooth_payload": 1,  # the same kind with 1 kg at the flange
    "random": 2,  # random actions from a random velocity: servos saturate
    "random_payload": 3,  # random actions, 1.5 kg
    "at_goal": 4,  # at the goal, at rest, zero actions: success on step 1 (+100 once)
    "timeout": 5,  # far goal, at rest, last step of the horizon: terminal time-out (-50)
    "limit": 6,  # joint 1 just below its upper limit, pushed up: the target is clipped
    "reach": 7,  # a joint-space P controller (run on the CPU env) reaches and settles mid-run
}
UNSATURATED = ("smooth", "at_goal", "timeout", "limit", "reach")
Q_TOL, QD_TOL, OBS_TOL, REWARD_TOL = 1e-5, 1e-4, 1e-5, 1e-4
Q_TOL_PAYLOAD, Q_BOUND_SATURATED = 1e-4, 0.05


def _scenarios(robot, cpu: CpuReachEnv) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-math.pi, math.pi, (N, 6))
    goal_q = rng.uniform(-math.pi, math.pi, (N, 6))
    qdot = np.zeros((N, 6))
    prev = rng.uniform(-1, 1, (N, 6))
    t0 = np.zeros(N, np.int32)
    payload = np.zeros(N)
    actions = np.zeros((N, T, 6))
    phase = rng.uniform(0, 2 * math.pi, (N, 1, 6))
    smooth = 0.6 * np.sin(2 * math.pi * np.arange(T)[None, :, None] / T + phase)
    smooth[..., 3:] *= 0.3  # the wrists' 28 N m servos saturate first
    L = LANES
    actions[L["smooth"]] = smooth[L["smooth"]]
    actions[L["smooth_payload"]], payload[L["smooth_payload"]] = smooth[L["smooth_payload"]], 1.0
    actions[L["random"]], qdot[L["random"]] = rng.uniform(-1, 1, (T, 6)), rng.uniform(-1, 1, 6)
    actions[L["random_payload"]], payload[L["random_payload"]] = rng.uniform(-1, 1, (T, 6)), 1.5
    goal_q[L["at_goal"]] = q0[L["at_goal"]]
    t0[L["timeout"]] = CONFIG.horizon - 1
    q0[L["limit"], 0] = robot.q_max[0] - 0.01
    actions[L["limit"], :, 0] = 1.0
    i = L["reach"]
    goal_q[i] = q0[i] + np.array([0.08, -0.06, 0.05, 0.0, 0.0, 0.0])
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731  the JAX envs' precision
    cpu.reset_to(f32(q0[i]), f32(goal_q[i]), payload_mass=0.0)
    max_step = robot.vel_max * CONFIG.control_dt
    for k in range(T):  # closed loop on the CPU env, replayed open loop everywhere
        actions[i, k] = np.clip(0.8 * (f32(goal_q[i]) - cpu.q) / max_step, -0.5, 0.5)
        cpu.step(actions[i, k])
    return {
        "q0": f32(q0),
        "goal_q": f32(goal_q),
        "qdot": f32(qdot),
        "prev_action": f32(prev),
        "t0": t0,
        "payload": f32(payload),
        "actions": f32(actions),
    }


def _jax_rollout(env: ReachEnv, sc: dict):
    """Vmapped over lanes: reset_to, then set qdot / prev_action / t / payload exactly, then T steps."""

    def run(key, q0, goal_q, qdot, prev_action, t0, payload, actions):
        s0 = env.reset_to(key, q0, goal_q)
        phys = s0.physics.replace(qvel=qdot) if env.backend == "mjx" else s0.physics.replace(qdot=qdot)
        s = s0.replace(physics=phys, task=s0.task.replace(prev_action=prev_action, t=t0, payload_mass=payload))

        def body(s, a):
            s = env.step(s, a)
            q, qd = env.physics.joints(s.physics)
            return s, {
                "obs": s.obs,
                "reward": s.reward,
                "terminated": s.terminated,
                "truncated": s.truncated,
                "q": q,
                "qd": qd,
                "goal_pos": s.task.goal_pos,
                "metrics": s.metrics,
            }

        _, out = jax.lax.scan(body, s, actions)
        return s0.obs, out

    keys = jax.random.split(jax.random.key(0), N)
    args = [sc[k] for k in ("q0", "goal_q", "qdot", "prev_action", "t0", "payload", "actions")]
    obs0, out = jax.jit(jax.vmap(run))(keys, *args)
    return np.asarray(obs0), jax.tree.map(np.asarray, out)


def _cpu_rollout(cpu: CpuReachEnv, sc: dict, lane: int):
    obs0 = cpu.reset_to(sc["q0"][lane], sc["goal_q"][lane], payload_mass=float(sc["payload"][lane]))
    cpu.set_state(sc["q0"][lane], sc["qdot"][lane], prev_action=sc["prev_action"][lane], t=int(sc["t0"][lane]))
    out = {k: [] for k in ("obs", "reward", "terminated", "truncated", "q", "qd", "metrics")}
    for a in sc["actions"][lane]:
        obs, reward, terminated, truncated, info = cpu.step(a)
        for k, v in (
            ("obs", obs),
            ("reward", reward),
            ("terminated", terminated),
            ("truncated", truncated),
            ("q", cpu.q),
            ("qd", cpu.qdot),
            ("metrics", info["metrics"]),
        ):
            out[k].append(v)
    out = {k: (v if k == "metrics" else np.array(v)) for k, v in out.items()}
    out["metrics"] = {name: np.array([m[name] for m in out["metrics"]]) for name in out["metrics"][0]}
    return obs0, out


@pytest.fixture(scope="module")
def rollouts(ur5e):
    cpu = CpuReachEnv(ur5e, CONFIG)
    sc = _scenarios(ur5e, cpu)
    mjx = _jax_rollout(ReachEnv(ur5e, CONFIG, backend="mjx", autoreset=False), sc)
    kin = _jax_rollout(ReachEnv(ur5e, CONFIG, backend="kinematic", autoreset=False), sc)
    cpu_runs = [_cpu_rollout(cpu, sc, lane) for lane in range(N)]
    return {"scenarios": sc, "mjx": mjx, "kinematic": kin, "cpu": cpu_runs, "cpu_env": cpu}


def _lane(jax_run, lane):
    obs0, out = jax_run
    return obs0[lane], jax.tree.map(lambda x: x[lane], out)


def test_reset_observations_agree(rollouts):
    for lane in range(N):
        cpu_obs0 = rollouts["cpu"][lane][0]
        for backend in ("mjx", "kinematic"):
            np.testing.assert_allclose(cpu_obs0, _lane(rollouts[backend], lane)[0], atol=OBS_TOL, err_msg=f"{backend} lane {lane}")


def test_same_physics_state_gives_the_same_observation(rollouts):
    """Put the CPU env in each state the JAX envs reached (q, qdot, goal, previous action)."""
    sc, cpu = rollouts["scenarios"], rollouts["cpu_env"]
    checked = 0
    for backend in ("mjx", "kinematic"):
        for lane in range(N):
            _, out = _lane(rollouts[backend], lane)
            cpu.reset_to(sc["q0"][lane], sc["goal_q"][lane], payload_mass=0.0)
            for k in range(T):
                obs = cpu.set_state(out["q"][k], out["qd"][k], prev_action=sc["actions"][lane, k])
                np.testing.assert_allclose(obs, out["obs"][k], atol=OBS_TOL, err_msg=f"{backend} lane {lane} step {k}")
                checked += np.abs(out["obs"][k][6:12]).max() > 0.01  # states with real velocities
    assert checked > 100


@pytest.mark.parametrize("name", ["at_goal", "timeout"])
def test_reward_flags_and_metrics_agree_across_all_backends(rollouts, name):
    """At rest under zero actions the three physics hold the same state: same reward, flags, metrics."""
    lane = LANES[name]
    _, cpu_out = rollouts["cpu"][lane]
    for backend in ("mjx", "kinematic"):
        _, out = _lane(rollouts[backend], lane)
        np.testing.assert_allclose(cpu_out["reward"], out["reward"], atol=REWARD_TOL, err_msg=backend)
        np.testing.assert_array_equal(cpu_out["terminated"], out["terminated"] > 0, err_msg=backend)
        np.testing.assert_array_equal(cpu_out["truncated"], out["truncated"] > 0, err_msg=backend)
        assert set(cpu_out["metrics"]) == set(out["metrics"])
        for metric, values in out["metrics"].items():
            np.testing.assert_allclose(cpu_out["metrics"][metric], values, atol=REWARD_TOL, err_msg=f"{backend} {metric}")
    m = cpu_out["metrics"]
    if name == "at_goal":  # +100 on step 1 only; the episode is over from then on
        np.testing.assert_array_equal(m["reward/success"], [100.0] + [0.0] * (T - 1))
        np.testing.assert_array_equal(m["reward/hold"], 3.0)  # every step reached and settled
        assert cpu_out["terminated"].all() and cpu_out["reward"][0] > 99.0
    else:
        np.testing.assert_array_equal(m["reward/timeout"], -50.0)
        assert cpu_out["terminated"].all() and not cpu_out["truncated"].any()


@pytest.mark.parametrize("name", UNSATURATED)
def test_mjx_and_c_mujoco_trajectories_agree(rollouts, name):
    lane = LANES[name]
    _, cpu_out = rollouts["cpu"][lane]
    _, out = _lane(rollouts["mjx"], lane)
    np.testing.assert_allclose(cpu_out["q"], out["q"], atol=Q_TOL)
    np.testing.assert_allclose(cpu_out["qd"], out["qd"], atol=QD_TOL)
    np.testing.assert_allclose(cpu_out["obs"], out["obs"], atol=OBS_TOL)
    np.testing.assert_allclose(cpu_out["reward"], out["reward"], atol=REWARD_TOL)
    np.testing.assert_array_equal(cpu_out["terminated"], out["terminated"] > 0)
    np.testing.assert_array_equal(cpu_out["truncated"], out["truncated"] > 0)
    for metric in ("dist", "rot_err", "tcp_speed", "is_success", "episode_done", "episode_return"):
        np.testing.assert_allclose(cpu_out["metrics"][metric], out["metrics"][metric], atol=REWARD_TOL, err_msg=metric)
    moved = np.abs(cpu_out["q"] - rollouts["scenarios"]["q0"][lane]).max()
    if name in ("smooth", "limit", "reach"):
        assert moved > 0.005, "the scenario should move the arm"


def test_scenarios_do_what_they_say(rollouts, ur5e):
    sc = rollouts["scenarios"]
    _, limit = rollouts["cpu"][LANES["limit"]]
    # Pushed at the limit, held there: the target is clipped to the limit, and the lightly damped
    # servo arriving at full speed overshoots it by ~2 mrad before MuJoCo's soft limit stops it.
    assert limit["q"][:, 0].max() <= ur5e.q_max[0] + 5e-3
    assert abs(limit["q"][-1, 0] - ur5e.q_max[0]) < 1e-3
    _, reach = rollouts["cpu"][LANES["reach"]]
    first = int(np.argmax(reach["metrics"]["is_success"]))
    assert 2 < first < T - 1 and reach["terminated"][first] and not reach["terminated"][:first].any()
    assert reach["metrics"]["reward/success"].sum() == 100.0
    assert sc["payload"][LANES["smooth_payload"]] == 1.0


def test_payload_trajectories_agree(rollouts):
    lane = LANES["smooth_payload"]
    _, cpu_out = rollouts["cpu"][lane]
    _, out = _lane(rollouts["mjx"], lane)
    np.testing.assert_allclose(cpu_out["q"], out["q"], atol=Q_TOL_PAYLOAD)
    np.testing.assert_allclose(cpu_out["reward"], out["reward"], atol=REWARD_TOL)
    # ... and the payload matters far more than that tolerance: the no-payload MJX run differs.
    cpu = rollouts["cpu_env"]
    sc = dict(rollouts["scenarios"])
    sc["payload"] = np.zeros(N, np.float32)
    _, no_payload = _cpu_rollout(cpu, sc, lane)
    assert np.abs(no_payload["q"] - out["q"]).max() > 10 * Q_TOL_PAYLOAD


@pytest.mark.parametrize("name", ["random", "random_payload"])
def test_saturating_servos_stay_within_a_bound(rollouts, name):
    """Known MJX difference (module docstring): only a loose bound while servos saturate."""
    lane = LANES[name]
    _, cpu_out = rollouts["cpu"][lane]
    _, out = _lane(rollouts["mjx"], lane)
    np.testing.assert_allclose(cpu_out["q"], out["q"], atol=Q_BOUND_SATURATED)
    np.testing.assert_allclose(cpu_out["reward"], out["reward"], atol=0.1)


def test_moving_goal_paths_agree(ur5e):
    """Kinematic ``ReachEnv`` (no MJX compile) vs ``CpuReachEnv`` on the track task's goal loop."""
    cfg = ReachConfig(goal_mode="moving", goal_speed=1.0)  # 0.33 m in T steps
    env = ReachEnv(ur5e, cfg, backend="kinematic", autoreset=False)
    rng = np.random.default_rng(1)
    q0, goal_q = (rng.uniform(-math.pi, math.pi, 6).astype(np.float32) for _ in range(2))
    actions = rng.uniform(-1, 1, (T, 6)).astype(np.float32)

    @jax.jit
    def run(key):
        s0 = env.reset_to(key, q0, goal_q)

        def body(s, a):
            s = env.step(s, a)
            return s, (s.task.goal_pos, s.task.goal_rot, s.task.path_angle, s.obs, s.physics.q, s.physics.qdot)

        return (s0.task.path_end, s0.task.path_side, s0.task.path_rate), jax.lax.scan(body, s0, actions)[1]

    (path_end, side, rate), (goal_pos, goal_rot, angle, obs, q, qd) = jax.tree.map(np.asarray, run(jax.random.key(3)))
    cpu = CpuReachEnv(ur5e, cfg)
    cpu.reset_to(q0, goal_q, path_end=path_end, path_side=side)
    assert cpu.path_rate == pytest.approx(float(rate), rel=1e-5)  # the same path rate (MuJoCo's Jacobian vs D-H)
    for k in range(T):
        _, _, _, _, info = cpu.step(actions[k])
        np.testing.assert_allclose(info["goal_pos"], goal_pos[k], atol=1e-5)
        np.testing.assert_allclose(cpu.goal_rot, goal_rot[k], atol=1e-5)
        assert cpu.path_angle == pytest.approx(float(angle[k]), abs=1e-5)
        np.testing.assert_allclose(cpu.set_state(q[k], qd[k]), obs[k], atol=OBS_TOL)
    assert np.linalg.norm(goal_pos[-1] - goal_pos[0]) > 0.05  # it moved
