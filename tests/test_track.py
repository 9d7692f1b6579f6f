"""The track task on every backend: the goal moves at ``goal_speed`` along reachable paths, the
evaluators score the same episodes, and a short kinematic run learns to follow it.

The goal's speed is measured as the distance it covers per control step over 8 episodes of 300
steps (twice the training horizon: the goal keeps moving) with zero actions; the goal does not
depend on the arm, so one MJX program (8 envs, ``lax.scan``) covers the MJX backend.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.envs import make_config, task
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.envs.reach import ReachEnv
from ddpg_jax.evaluate import evaluation
from ddpg_jax.model import kinematics

N, T = 8, 300
SPEED_TOL, MAX_SPEED_TOL = 0.2, 0.5
"""The tolerances the track task promises: every episode's mean goal speed within 20% of goal_speed, its fastest step within 50%."""


def _jax_goals(robot, backend: str, seed: int = 0):
    """Goal positions (N, T + 1, 3) and loop angles (N, T + 1) of N episodes, and the first state's task."""
    env = ReachEnv(robot, make_config("track"), backend=backend, autoreset=False)

    @jax.jit
    def run(keys):
        s0 = jax.vmap(env.reset)(keys)

        def body(s, _):
            s = jax.vmap(env.step)(s, jnp.zeros((N, 6)))
            return s, (s.task.goal_pos, s.task.path_angle)

        _, (goals, angles) = jax.lax.scan(body, s0, None, length=T)
        return s0.task, goals, angles

    ts, goals, angles = jax.device_get(run(jax.random.split(jax.random.PRNGKey(seed), N)))
    goals = np.concatenate([ts.goal_pos[:, None], np.swapaxes(goals, 0, 1)], axis=1)
    angles = np.concatenate([ts.path_angle[:, None], np.swapaxes(angles, 0, 1)], axis=1)
    return {"env": env, "task": ts, "goals": goals, "angles": angles}


def _cpu_goals(robot, goal_speed: float):
    goals = []
    for i in range(N):
        env = CpuReachEnv(robot, make_config("track", goal_speed=goal_speed), seed=i)
        env.reset()
        run = [env.goal_pos]
        for _ in range(T):
            run.append(env.step(np.zeros(6))[4]["goal_pos"])
        goals.append(run)
    return {"env": env, "goals": np.array(goals)}


@pytest.fixture(scope="module")
def goal_runs(ur5e):
    return {"kinematic": _jax_goals(ur5e, "kinematic"), "mjx": _jax_goals(ur5e, "mjx"), "cpu": _cpu_goals(ur5e, 0.1)}


def _speeds(goals, control_dt):
    return np.linalg.norm(np.diff(goals, axis=1), axis=-1) / control_dt  # (N, T)


@pytest.mark.parametrize("backend", ["mjx", "kinematic", "cpu"])
def test_goal_moves_at_goal_speed_on_every_backend(goal_runs, backend):
    env, goals = goal_runs[backend]["env"], goal_runs[backend]["goals"]
    speed = _speeds(goals, env.config.control_dt)
    v = env.config.goal_speed
    assert v == 0.1 and speed.shape == (N, T)
    for steps in (150, 300):  # one training episode, one evaluation episode
        mean = speed[:, :steps].mean(axis=1)
        np.testing.assert_allclose(mean, v, rtol=SPEED_TOL)
        np.testing.assert_allclose(mean, v, rtol=0.02)  # measured: within 1.2% (chords shorter than the arc at sharp turns)
    assert speed.max() <= v * (1 + MAX_SPEED_TOL) and speed.max() < v * 1.01  # measured: 0.1000
    # Chords per step shorter than the arc only where the path turns sharply (a near-cusp of the TCP path).
    assert np.mean(speed < 0.9 * v) < 0.01


def test_goal_paths_agree_across_jax_backends(goal_runs):
    """The goal does not depend on the physics: MJX and the kinematic twin draw and move the same goals."""
    np.testing.assert_allclose(goal_runs["mjx"]["goals"], goal_runs["kinematic"]["goals"], atol=1e-6)


@pytest.mark.parametrize("goal_speed", evaluation.TRACK_GOAL_SPEEDS)
def test_cpu_goal_speed_at_the_evaluation_speeds(ur5e, goal_speed):
    run = _cpu_goals(ur5e, goal_speed)
    env, goals = run["env"], run["goals"]
    speed = _speeds(goals, env.config.control_dt)
    np.testing.assert_allclose(speed[:, :150].mean(axis=1), goal_speed, rtol=0.02)
    np.testing.assert_allclose(speed.mean(axis=1), goal_speed, rtol=0.02)
    assert speed.max() < goal_speed * 1.01


def test_goal_paths_are_reachable(goal_runs, ur5e):
    """Every goal is the pose of an in-range configuration on its loop, and position IK from random starts reaches it."""
    run = goal_runs["kinematic"]
    env, ts, goals, angles = run["env"], run["task"], run["goals"], run["angles"]
    q, _ = task.goal_loop(ts.path_start[:, None], ts.path_end[:, None], ts.path_side[:, None], angles, np)
    lo, hi = task.sample_range(ur5e.q_min, ur5e.q_max, env.config)
    assert np.all(q >= lo - 1e-5) and np.all(q <= hi + 1e-5)
    pos, _ = kinematics.tcp_pose(env.dh, jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(np.asarray(pos), goals, atol=1e-5)
    targets = jnp.asarray(goals[:, ::20], jnp.float32)  # 16 points along each path
    ik = kinematics.solve_ik_restarts(jax.random.PRNGKey(0), env.dh, env.q_min, env.q_max, targets, num_restarts=8)
    assert float(jnp.max(ik.pos_err)) < 1e-3


def test_cpu_and_kinematic_evaluators_score_the_same_track_episodes(ur5e):
    """eval_goal_paths gives evaluate_cpu the JAX evaluator's loops: the same goals, the same figures (zero actions)."""
    from ddpg_jax.learn.config import eval_env_config

    env_cfg = eval_env_config(make_config("track"))
    env = ReachEnv(ur5e, env_cfg, backend="kinematic", autoreset=False)
    zero = lambda params, obs: jnp.zeros(obs.shape[:-1] + (6,)) * params  # noqa: E731
    jax_m = jax.device_get(evaluation.make_jax_evaluator(env, zero, N, 12345)(jnp.float32(1.0)))
    keys, q0, goal_q = evaluation.eval_set(env, N, 12345)
    paths = jax.device_get(evaluation.eval_goal_paths(env, keys, goal_q))
    cpu_m = evaluation.evaluate_cpu(ur5e, env_cfg, lambda obs: np.zeros((len(obs), 6)), np.asarray(q0), np.asarray(goal_q), paths=paths)
    assert jax_m["track_rms"].shape == cpu_m["track_rms"].shape == (N,)
    np.testing.assert_allclose(cpu_m["track_rms"], jax_m["track_rms"], atol=1e-3)  # the held arm sags < 1 mm under gravity
    np.testing.assert_allclose(cpu_m["track_p95"], jax_m["track_p95"], atol=1e-3)
    assert np.all(jax_m["track_rms"] > 0.1)  # far: zero actions do not track
    # evaluate_policy (scripts/evaluate.py's track speeds) is these two evaluations, summarised.
    for backend, per_episode in (("kinematic", jax_m), ("cpu", cpu_m)):
        s = evaluation.evaluate_policy(ur5e, env_cfg, zero, jnp.float32(1.0), N, 12345, backend)
        assert s["backend"] == backend and s["track_rms"] == pytest.approx(evaluation.summarize(per_episode)["track_rms"], abs=1e-6)


# The AUBO i5 (joints +-175 deg) in the central quarter of its joint ranges: a CPU-sized run
# learns to follow the goal measurably. Seeds 0 / 1 / 2 measured 0.089 / 0.100 / 0.150 m RMS
# against the zero-action policy's 0.469 m (16 episodes, 16,000 transitions).
TRAIN = dict(
    task="track",
    robot="aubo_i5",
    backend="kinematic",
    num_envs=8,
    total_steps=16_000,
    batch_size=128,
    updates_per_step=2,
    warmup_steps=800,
    chunk_steps=100,
    sample_fraction=0.25,
    hidden=(128, 128),
    checkpoint_every=0,
    rollout_episodes=0,
    seed=0,
)


def test_short_kinematic_track_run_beats_zero_action():
    """The learned (averaged) policy's tracking RMS is at most 70% of the zero-action policy's on the same
    16 evaluation episodes (300 steps, the last 100 scored); the zero-action policy is the actor with zero weights."""
    from ddpg_jax.learn.config import TrainConfig, eval_env_config
    from ddpg_jax.learn.trainer import Trainer

    trainer = Trainer(TrainConfig.from_fields(**TRAIN))
    state = trainer.init()
    for _ in range(trainer.config.num_chunks):
        state, _ = trainer.train_chunk(state)
    env = ReachEnv(trainer.env.robot, eval_env_config(trainer.env_config), backend="kinematic", autoreset=False)
    evaluate = evaluation.make_jax_evaluator(env, trainer.learner.plain_policy, 16, 12345)
    params = trainer.learner.plain_actor_params(trainer.policy_actor(state))
    zero = jax.tree.map(jnp.zeros_like, params)
    learned, still = (evaluation.summarize(jax.device_get(evaluate(p))) for p in (params, zero))
    assert learned["episodes"] == still["episodes"] == 16 and int(state.env_steps) * 8 == TRAIN["total_steps"]
    assert still["track_rms"] == pytest.approx(0.469, abs=0.01)  # the arm stays at its start
    assert learned["track_rms"] <= 0.7 * still["track_rms"], f"track_rms {learned['track_rms']:.3f} vs zero-action {still['track_rms']:.3f}"
    assert learned["track_p95"] < still["track_p95"]


def test_export_parity_of_a_track_run(tmp_path, capsys):
    """``benchmarks/export_parity.py`` on a track run, both sides on C MuJoCo: the consumer's goal
    follows the JAX evaluation's loops step for step, so the two tracking RMS agree to the export's
    float32 rounding and the check (median RMS within 10%) passes."""
    pytest.importorskip("torch")
    from _small_run import SMALL

    from benchmarks import export_parity
    from ddpg_jax.deploy.export import export_run
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.training.loop import train

    run = tmp_path / "track"
    train(TrainConfig.from_fields(**{**SMALL, "task": "track", "eval_episodes": 4}), out=run, progress=False, max_chunks=1)
    export_run(run, run / "actor.pt")
    result = export_parity.main([str(run), "--episodes", "4", "--backend", "cpu", "--out-dir", str(tmp_path / "out")])
    assert result["config"]["horizon"] == evaluation.TRACK_EVAL_HORIZON
    assert result["jax_track_rms_median"] > 0.01  # the arm barely follows after one chunk: a real distance
    assert abs(result["track_rms_relative_diff"]) < 1e-3 and result["within_tolerance"]
    assert "tracking RMS, median" in capsys.readouterr().out
