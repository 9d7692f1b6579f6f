"""The trainer: config validation, the noise schedule, determinism and the single trace of a chunk.

Everything runs on the kinematic backend with 8 envs and tiny networks. Compiling a chunk costs
10-20 s on a CPU, so the compiled trainers are module fixtures and only two chunk programs are
built here: ``SMALL`` (Gaussian noise) and ``SMALL`` with OU noise. ``SMALL`` is the same shape
as test_train.py's, so with the persistent compilation cache one file warms the other.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.envs.task import ReachConfig
from ddpg_jax.learn.config import TrainConfig, preset_config
from ddpg_jax.learn.learner import LearnerConfig
from ddpg_jax.learn.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]

from _small_run import SMALL, assert_trees_equal, cli_args, load_script, to_numpy, updates_after  # noqa: E402  (tests/ is on sys.path)

ENV_STEPS = 4 * 80  # config.env_steps
DECAY_STEPS = 0.5 * ENV_STEPS  # the noise decays over env steps [0, 160]


def small(**overrides) -> TrainConfig:
    return TrainConfig.from_fields(**{**SMALL, **overrides})


# ---------------------------------------------------------------------------------------- validation
# (overrides, the flag named in the message, the allowed values the message must state)
BAD_CONFIGS = [
    *[({f: v}, f, "a positive integer") for f in ("num_envs", "buffer_size", "chunk_steps") for v in (0, -3)],
    ({"batch_size": -3}, "batch_size", "a positive integer (or 0 for this machine's default)"),
    # total_steps=0 is being given the meaning "auto" (TrainConfig.resolved); negative is always refused.
    *[({"total_steps": v}, "total_steps", "a positive integer") for v in (-1, -2560)],
    ({"num_envs": 8.0}, "num_envs", "a positive integer"),
    ({"chunk_steps": 2.5}, "chunk_steps", "a positive integer"),
    ({"batch_size": True}, "batch_size", "a positive integer"),
    ({"batch_size": 5000, "buffer_size": 4096}, "batch_size", "at most the replay capacity (4096 transitions"),
    ({"buffer_size": 4, "batch_size": 4}, "buffer_size", "at least --num-envs (8)"),
    ({"algo": "sac"}, "algo", "one of ['ddpg', 'td3']"),
    ({"preset": "paper"}, "preset", "one of ['default', 'document', 'cpu']"),
    ({"task": "push"}, "task", "one of ['pose', 'reach', 'track']"),
    ({"backend": "gpu"}, "backend", "mjx, rigid or kinematic"),
    ({"backend": "cpu"}, "backend", "mjx, rigid or kinematic"),
    ({"noise_type": "pink"}, "noise_type", "one of ['gaussian', 'ou']"),
    *[({"tau": v}, "tau", "a number in (0, 1]") for v in (0.0, -0.1, 1.5)],
    *[({"policy_ema": v}, "policy_ema", "a number in [0, 1]") for v in (-0.1, 1.5)],
    *[({"gamma": v}, "gamma", "a number in (0, 1)") for v in (0.0, 1.0, -0.5, 1.2)],
    *[({"updates_per_step": v}, "updates_per_step", "an integer >= 1 or a fraction 1/k") for v in (1.5, 0.3, -1.0, 2.0001)],
    ({"warmup_steps": -1}, "warmup_steps", "an integer >= 0"),
    ({"policy_delay": 0}, "policy_delay", "a positive integer"),
    ({"n_step": 0}, "n_step", "a positive integer"),
    ({"n_step": 9, "buffer_size": 64, "batch_size": 64}, "n_step", "at most the replay buffer's 8 env steps per env"),
    ({"eval_episodes": 0}, "eval_episodes", "a positive integer"),
    ({"actor_lr": 0.0}, "actor_lr", "a positive number"),
    ({"reward_scale": -1.0}, "reward_scale", "a positive number"),
    ({"max_grad_norm": -1.0}, "max_grad_norm", "a number >= 0"),
    ({"smoothness_penalty": -1.0}, "smoothness_penalty", "a number >= 0"),
    *[({"critic_atoms": v}, "critic_atoms", "0 (a scalar critic) or an integer >= 2") for v in (1, -5)],
    ({"critic_v_min": 100.0}, "critic_v_min", "a finite number below --critic-v-max=100.0"),
    ({"critic_v_max": float("nan")}, "critic_v_min", "a finite number below --critic-v-max=nan"),
    ({"timeout_penalty": -5.0}, "timeout_penalty", "a number >= 0"),
    ({"w_action_change": -0.1}, "w_action_change", "a number >= 0"),
    ({"w_settle": -1.0}, "w_settle", "a number >= 0 (0 = off)"),
    ({"hold_bonus": -3.0}, "hold_bonus", "a number >= 0 (a bonus is added; 0 = none)"),
    ({"success_bonus": -1.0}, "success_bonus", "a number >= 0"),
    ({"noise_end": 0.5, "noise_start": 0.3}, "noise_end", "in [0, --noise-start (0.3)]"),
    ({"noise_decay_fraction": 0.0}, "noise_decay_fraction", "in (0, 1]"),
    ({"per_env_noise_min": 1.5}, "per_env_noise_min", "in [0, 1]"),
    ({"hidden": ()}, "hidden", "one or more positive layer widths"),
    ({"hidden": (32, 0)}, "hidden", "one or more positive layer widths"),
    ({"critic_hidden": (64, -1)}, "critic_hidden", "positive layer widths"),
    *[({"hindsight_fraction": v}, "hindsight_fraction", "in [0, 1]") for v in (-0.1, 1.5)],
    ({"hindsight_window": 0}, "hindsight_window", "a positive integer"),
    *[({"turn_augmentation": v}, "turn_augmentation", "a probability in [0, 1]") for v in (-0.1, 1.5)],
    ({"hindsight_fraction": 0.5, "task": "track"}, "hindsight_fraction", "0 for this task: hindsight goals do not support moving goals"),
    ({"hindsight_fraction": 0.5, "task": "pose"}, "hindsight_fraction", "do not support orientation goals"),
    ({"hindsight_fraction": 0.5, "timeout_penalty": 50.0}, "hindsight_fraction", "a terminal time-out penalty"),
    ({"hindsight_fraction": 0.5, "terminate_on_success": False}, "hindsight_fraction", "episodes that do not end on success"),
]


def _case_id(case):
    overrides = case[0]
    return "-".join(f"{k}={v!r}" for k, v in overrides.items())


@pytest.mark.parametrize("overrides,flag,allowed", BAD_CONFIGS, ids=[_case_id(c) for c in BAD_CONFIGS])
def test_bad_config_refused_before_compiling(monkeypatch, overrides, flag, allowed):
    config = small(**overrides)
    expected_name = f"--{flag.replace('_', '-')}={config.get(flag)!r}"
    with pytest.raises(ValueError) as err:
        config.validate()
    message = str(err.value)
    assert expected_name in message, message
    assert allowed in message, message

    # The Trainer refuses it too, before building an env or compiling anything.
    def no_compile(*a, **k):
        raise AssertionError("compiled a program for an invalid config")

    monkeypatch.setattr(jax, "jit", no_compile)
    monkeypatch.setattr("ddpg_jax.learn.trainer.make_env_for", no_compile)
    with pytest.raises(ValueError, match="is not allowed"):
        Trainer(config)


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"tau": 1.0},
        {"updates_per_step": 0.5},
        {"updates_per_step": 0.25},
        {"updates_per_step": 3.0},
        {"batch_size": 1024},
        {"warmup_steps": 0},
        {"noise_end": 0.3},
        {"per_env_noise_min": 0.0},
        {"algo": "td3"},
        {"task": "pose"},
        {"backend": "mjx"},
        {"max_grad_norm": 0.0},
        {"hindsight_fraction": 1.0, "critic_hidden": (8,), "terminate_on_success": True, "success_bonus": 100.0},
        {"critic_joint_features": True},
    ],
    ids=lambda o: "-".join(f"{k}={v!r}" for k, v in o.items()) or "small",
)
def test_good_config_accepted(overrides):
    config = small(**overrides)
    assert config.validate() is config


def test_settle_term_reaches_the_training_and_evaluation_task():
    from ddpg_jax.learn.config import eval_env_config

    assert small().env_config().w_settle == 0.0
    config = small(w_settle=2.0)
    assert config.env_config() == dataclasses.replace(small().env_config(), w_settle=2.0)
    assert eval_env_config(config.env_config()).w_settle == 2.0  # the evaluation's reward is the training one's


def test_bonuses_reach_the_training_task():
    # the default preset pays the kernel term on whole-horizon episodes, no success bonus; the document's pays +100
    assert (small().env_config().success_bonus, small().env_config().hold_bonus, small().env_config().w_kernel) == (0.0, 0.0, 2.0)
    assert (preset_config("document").env.success_bonus, preset_config("document").env.w_kernel) == (100.0, 0.0)
    config = small(hold_bonus=3.0, success_bonus=100.0, terminate_on_success=True)
    assert config.env_config() == dataclasses.replace(small().env_config(), hold_bonus=3.0, success_bonus=100.0, terminate_on_success=True)


def test_terminate_on_success_reaches_the_training_task_only():
    assert small().env_config().terminate_on_success is False  # the default preset's whole-horizon episodes
    assert preset_config("document").env.terminate_on_success is True  # the document's, and every run before 2026-12-21
    config = small(terminate_on_success=True)
    assert config.env_config().terminate_on_success is True
    assert config.env_config() == dataclasses.replace(small().env_config(), terminate_on_success=True)
    from ddpg_jax.learn.config import eval_env_config

    assert eval_env_config(config.env_config()) == eval_env_config(small().env_config())  # evaluation unchanged


def test_update_schedule_properties():
    assert (small(updates_per_step=2.0).update_every, small(updates_per_step=2.0).updates_per_event) == (1, 2)
    assert (small(updates_per_step=0.25).update_every, small(updates_per_step=0.25).updates_per_event) == (4, 1)
    assert small().env_steps == ENV_STEPS and small().num_chunks == 4
    assert small(total_steps=1).env_steps == 1 and small(total_steps=1).num_chunks == 1


def test_batch_above_rounded_capacity_refused():
    config = small(batch_size=1028, buffer_size=1028)  # 128 slots x 8 envs = 1024 transitions
    with pytest.raises(ValueError, match=r"--batch-size=1028 is not allowed"):
        config.validate()


def test_unknown_robot_lists_known_names(monkeypatch):
    def no_compile(*a, **k):
        raise AssertionError("compiled a program for an unknown robot")

    monkeypatch.setattr(jax, "jit", no_compile)
    with pytest.raises(ValueError) as err:
        Trainer(small(robot="nosuchbot"))
    message = str(err.value)
    assert "nosuchbot" in message and "ur5e-reach" in message and "aubo_i5-reach" in message, message
    with pytest.raises(ValueError, match="does not exist"):
        Trainer(small(robot="/no/such/arm.toml"))


def test_unknown_preset_refused():
    with pytest.raises(ValueError, match=r"--preset='paper' is not allowed: one of \['default', 'document', 'cpu'\]"):
        preset_config("paper")
    doc = preset_config("document", backend="kinematic", total_steps=40_000)
    assert (doc.preset, doc.updates_per_step, doc.learner.tau, doc.env.timeout_penalty) == ("document", 0.5, 0.005, 50.0)
    assert doc.turn_augmentation == 0.0 and preset_config("default").turn_augmentation == 0.5
    assert doc.learner.smoothness_penalty == 0.0 and preset_config("default").learner.smoothness_penalty == 0.0
    assert doc.env.w_settle == 0.0 and doc.env_config().w_settle == 0.0  # the document's reward
    # The document preset is the document's task and update as their own modules define them.
    assert doc.env == ReachConfig() and doc.learner == LearnerConfig(policy_delay=2)
    assert doc.validate() is doc


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"num_envs": 0}, "error: --num-envs=0 is not allowed: a positive integer"),
        ({"updates_per_step": 1.5}, "error: --updates-per-step=1.5 is not allowed: an integer >= 1 or a fraction 1/k"),
        ({"tau": 2.0}, "error: --tau=2.0 is not allowed: a number in (0, 1]"),
        (
            {"batch_size": 8192, "buffer_size": 4096},
            "error: --batch-size=8192 is not allowed: at most the replay capacity (4096 transitions",
        ),
        ({"robot": "nosuchbot"}, "error: --robot 'nosuchbot' is not a shipped robot; shipped: aubo_i5, ur5e"),
        ({"preset": "paper"}, "error: --preset='paper' is not allowed"),
        ({"backend": "cpu"}, "error: --backend='cpu' is not allowed: mjx, rigid or kinematic"),
    ],
    ids=["num-envs", "updates-per-step", "tau", "batch", "robot", "preset", "backend"],
)
def test_train_script_refuses_bad_input(tmp_path, capsys, monkeypatch, overrides, message):
    def no_trainer(*a, **k):
        raise AssertionError("built a Trainer for a refused config")

    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", no_trainer)
    out = tmp_path / "run"
    script = load_script("train")
    rc = script.main([*cli_args({**SMALL, **overrides}), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err, err
    assert not out.exists(), "a refused run must not create its run directory"


# ---------------------------------------------------------------------------------------- trainers
@pytest.fixture(scope="module")
def trainer():
    return Trainer(small())


def _chunks(trainer: Trainer, seed: int, n: int = 2):
    """States (host copies) after init and after each of ``n`` chunks, and each chunk's metrics."""
    state = trainer.init(seed)
    states, metrics = [to_numpy(state)], []
    for _ in range(n):
        state, m = trainer.train_chunk(state)
        states.append(to_numpy(state))
        metrics.append({k: np.asarray(v) for k, v in jax.device_get(m).items()})
    return states, metrics


@pytest.fixture(scope="module")
def seed0(trainer):
    return _chunks(trainer, 0)


# ---------------------------------------------------------------------------------------- noise
def test_noise_schedule_values(trainer):
    cfg = trainer.config
    std = lambda s: float(trainer.noise_std(jnp.asarray(s, jnp.int32)))  # noqa: E731
    assert std(0) == pytest.approx(cfg.noise_start)
    assert std(DECAY_STEPS / 4) == pytest.approx(0.3 - 0.26 * 0.25, abs=1e-6)
    assert std(DECAY_STEPS / 2) == pytest.approx(0.5 * (cfg.noise_start + cfg.noise_end), abs=1e-6)
    assert std(DECAY_STEPS) == pytest.approx(cfg.noise_end, abs=1e-6)
    for after in (DECAY_STEPS + 1, ENV_STEPS, 10 * ENV_STEPS):
        assert std(after) == pytest.approx(cfg.noise_end, abs=1e-6)
    curve = np.asarray(trainer.noise_std(jnp.arange(2 * ENV_STEPS, dtype=jnp.int32)))
    assert np.all(np.diff(curve) <= 1e-7), "the std never increases"
    assert curve.min() == pytest.approx(cfg.noise_end, abs=1e-6) and curve.max() == pytest.approx(cfg.noise_start)


def test_noise_schedule_follows_total_steps_and_fraction():
    # The document preset over 40,000 transitions of 8 envs: 5,000 env steps, decay over 70 %.
    t = Trainer(preset_config("document", backend="kinematic", num_envs=8, total_steps=40_000, noise_decay_fraction=0.7))
    std = lambda s: float(t.noise_std(jnp.asarray(s, jnp.int32)))  # noqa: E731
    assert std(0) == pytest.approx(0.3)
    assert std(1750) == pytest.approx(0.17, abs=1e-6)
    assert std(3500) == pytest.approx(0.04, abs=1e-6)
    assert std(5000) == pytest.approx(0.04, abs=1e-6)


def test_noise_std_metric_is_the_schedule(trainer, seed0):
    _, metrics = seed0
    for i, m in enumerate(metrics):
        last_step = 80 * (i + 1) - 1  # the std of the chunk's last env step
        assert float(m["noise_std"]) == pytest.approx(float(trainer.noise_std(jnp.int32(last_step))), abs=1e-6)


def test_per_env_noise_factors(trainer, seed0):
    lo = trainer.config.per_env_noise_min
    states, metrics = seed0
    for s in states:
        assert s.noise_scale.shape == (8,)
        assert np.all(s.noise_scale >= lo) and np.all(s.noise_scale <= 1.0), s.noise_scale
    assert len(np.unique(states[0].noise_scale)) == 8, "each env draws its own factor"
    # No episode ends in chunk 1 (horizon 150): the factors are kept; chunk 2 ends episodes: redrawn.
    assert float(metrics[0]["episodes"]) == 0 and float(metrics[1]["episodes"]) > 0
    np.testing.assert_array_equal(states[1].noise_scale, states[0].noise_scale)
    assert not np.array_equal(states[2].noise_scale, states[1].noise_scale)

    # Other bounds, and no per-env noise at all (eager draws; nothing compiled).
    t = Trainer(small(per_env_noise_min=0.6))
    for k in range(5):
        scales = np.asarray(t._draw_scales(jax.random.PRNGKey(k)))
        assert np.all(scales >= 0.6) and np.all(scales <= 1.0)
    t_off = Trainer(small(per_env_noise=False))
    np.testing.assert_array_equal(np.asarray(t_off.init(0).noise_scale), np.ones(8, np.float32))


@pytest.fixture(scope="module")
def ou_run():
    """The second compiled program: OU noise, with hindsight goals and a wider critic that also
    sees sin/cos of the joint angles, and minibatches turned a whole turn (one program covers the
    options that change the update)."""
    t = Trainer(
        small(
            noise_type="ou",
            hindsight_fraction=0.5,
            terminate_on_success=True,  # hindsight goals relabel episodes that end on success
            success_bonus=100.0,
            critic_joint_features=True,
            critic_hidden=(48, 40),
            turn_augmentation=0.5,
            critic_atoms=51,
            critic_v_min=-500.0,
        )
    )
    return t, _chunks(t, 0)


def test_hindsight_and_critic_options_run(ou_run):
    t, (states, metrics) = ou_run
    critic = states[2].learner.critic
    # obs (24) + sin, cos of 6 joint angles (12) + action (6) -> 48 -> 40 -> 51 atoms; the actor keeps --hidden.
    chex.assert_shape(critic["Vmap_QNetwork_0"]["Dense_0"]["kernel"], (1, 42, 48))
    chex.assert_shape(critic["Vmap_QNetwork_0"]["Dense_2"]["kernel"], (1, 40, 51))
    assert [x.shape for x in jax.tree.leaves(states[2].learner.actor) if x.ndim == 2] == [(24, 32), (32, 32), (32, 6)]
    assert all(np.isfinite(m["critic_loss"]) and np.isfinite(m["actor_loss"]) for m in metrics)
    # The distributional critic's Q (its mean) stays inside its atoms' range [-500, 100].
    assert all(-500 <= m["q_mean"] < 100 for m in metrics)
    # Hindsight goals are positions the arm reached soon after: half the minibatch is relabelled,
    # so its lower quartile of goal distances falls well below the stored episodes' (0.29 vs 0.47
    # m on 2026-12-21; the exact relabelling is tested in test_buffer.py).
    buf = states[2].buffer
    batch = jax.device_get(t.sample(jax.tree.map(jnp.asarray, buf), jax.random.PRNGKey(3)))
    stored = np.linalg.norm(buf.next_obs[: buf.filled, :, 12:15], axis=-1)
    sampled = np.linalg.norm(batch["obs"][:, 12:15], axis=-1)
    assert np.percentile(sampled, 25) < 0.7 * np.percentile(stored, 25)


def test_turn_augmentation_turns_half_the_sampled_joint_angles(ou_run):
    t, (states, _) = ou_run
    buf = jax.tree.map(jnp.asarray, states[2].buffer)
    key = jax.random.PRNGKey(5)
    batch = jax.device_get(t.sample(buf, key))
    plain = jax.device_get(t._sample(buf, jax.random.split(key)[0]))  # the same windows, not turned
    delta = (batch["obs"] - plain["obs"])[:, :6] * np.pi
    turned = np.abs(delta) > 1e-3
    np.testing.assert_allclose(np.abs(delta[turned]), 2 * np.pi, atol=1e-4)
    assert 0.4 < turned.mean() < 0.6  # every UR5e joint (+-360 deg) has a second copy of each angle
    q = batch["obs"][:, :6] * np.pi
    assert np.all(np.abs(q) <= 2 * np.pi + 1e-4)
    np.testing.assert_allclose(batch["next_obs"] - batch["obs"], plain["next_obs"] - plain["obs"], atol=1e-5)
    np.testing.assert_array_equal(batch["obs"][:, 6:], plain["obs"][:, 6:])
    np.testing.assert_array_equal(batch["reward"], plain["reward"])


def test_ou_noise_runs(ou_run, seed0):
    t, (states, metrics) = ou_run
    for i, m in enumerate(metrics):
        for k, v in m.items():
            assert np.isfinite(v) or k in ("episode_return", "success_rate"), (k, v)
        assert int(m["updates"]) == updates_after(80 * (i + 1))
        assert float(m["nonfinite"]) == 0
    # Chunk 1 never resets: the OU process has run 80 steps; its spread exceeds the white noise of
    # the same schedule (stationary std = sigma / sqrt(1 - (1 - theta)^2), about 1.9 sigma).
    ou, white = states[1].noise, seed0[0][1].noise
    assert np.all(np.isfinite(ou)) and np.any(ou != 0)
    assert np.std(ou) > 1.4 * np.std(white), (np.std(ou), np.std(white))
    # The exploration differs from the Gaussian run with the same seed.
    assert not np.array_equal(jax.tree.leaves(states[2].learner.actor)[0], jax.tree.leaves(seed0[0][2].learner.actor)[0])


# ---------------------------------------------------------------------------------------- the averaged policy
def test_policy_weight_is_one_in_the_warm_up_then_a_running_mean_then_policy_ema(trainer):
    assert trainer.config.policy_ema == 0.005 == TrainConfig.policy_ema  # the default, which SMALL keeps
    w = lambda steps: float(trainer.policy_weight(jnp.int32(steps)))  # noqa: E731
    first = 80 // 8  # warm-up env steps (SMALL: 80 transitions of 8 envs)
    assert [w(s) for s in (1, first)] == [1.0, 1.0]  # the actor does not change in the warm-up
    assert w(first + 1) == 1.0 and w(first + 2) == 0.5 and w(first + 4) == 0.25  # 1/k at the k-th env step of learning
    assert w(first + 100) == pytest.approx(0.01) and w(first + 200) == pytest.approx(0.005)
    assert w(first + 201) == pytest.approx(0.005) and w(first + 10_000) == pytest.approx(0.005)
    assert jax.eval_shape(Trainer(small(policy_ema=0.0)).init_one, jax.random.PRNGKey(0)).policy is None  # no copy kept
    assert preset_config("document").policy_ema == 0.0


def test_policy_is_the_running_mean_of_the_actors(trainer, seed0):
    """After chunk 1 (80 env steps, 70 of learning) the policy is the mean of the 70 actors; three
    more env steps make it the mean of 73: (70 p + a1 + a2 + a3) / 73."""
    states, _ = seed0
    assert_trees_equal(states[0].policy, states[0].learner.actor, "the initial policy is the initial actor")
    step = jax.jit(lambda ts: trainer._env_step(ts, None, trainer.config.batch_size))
    ts = jax.device_put(states[1])
    p0 = to_numpy(ts.policy)
    actors = []
    for _ in range(3):
        ts, _ = step(ts)
        actors.append(to_numpy(ts.learner.actor))
    assert int(ts.env_steps) == 83 and int(ts.learner.updates) == updates_after(83)
    expected = jax.tree.map(lambda p, a1, a2, a3: (70.0 * p.astype(np.float64) + a1 + a2 + a3) / 73.0, p0, *actors)
    for got, want in zip(jax.tree.leaves(to_numpy(ts.policy)), jax.tree.leaves(expected)):
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    assert not np.allclose(jax.tree.leaves(to_numpy(ts.policy))[0], jax.tree.leaves(actors[-1])[0], atol=1e-4)  # not the last actor


# ---------------------------------------------------------------------------------------- learning
def test_chunks_learn_and_reset(seed0):
    states, metrics = seed0
    for i, m in enumerate(metrics):
        assert int(m["updates"]) == updates_after(80 * (i + 1))
        assert int(states[i + 1].env_steps) == 80 * (i + 1)
        assert int(states[i + 1].learner.updates) == updates_after(80 * (i + 1))
        for k in ("critic_loss", "actor_loss", "q_mean", "reward", "dist"):
            assert np.isfinite(m[k]), (k, m[k])
        assert float(m["nonfinite"]) == 0
    assert float(metrics[1]["episodes"]) > 0 and np.isfinite(metrics[1]["episode_return"])
    assert 0.0 <= float(metrics[1]["success_rate"]) <= 1.0
    # The buffer wrapped (128 slots, 160 env steps) and the learner moved away from its init.
    assert int(states[2].buffer.filled) == 128 and int(states[2].buffer.cursor) == 160 % 128
    assert not np.array_equal(jax.tree.leaves(states[2].learner.actor)[0], jax.tree.leaves(states[0].learner.actor)[0])
    # The targets start equal to the online nets and then trail them.
    assert_trees_equal(states[0].learner.target_actor, states[0].learner.actor, "init target_actor")
    assert not np.array_equal(jax.tree.leaves(states[2].learner.target_critic)[0], jax.tree.leaves(states[2].learner.critic)[0])


def test_buffer_stores_the_tcp_position_and_speed_of_next_obs(trainer, seed0):
    from ddpg_jax.model import kinematics

    buf = seed0[0][2].buffer
    q = buf.next_obs[..., :6] * np.pi
    tcp, _ = kinematics.tcp_pose(trainer.env.dh, jnp.asarray(q))
    np.testing.assert_allclose(buf.achieved, np.asarray(tcp), atol=2e-5)
    qdot = buf.next_obs[..., 6:12] * 2 * np.pi
    jac = kinematics.geometric_jacobian(trainer.env.dh, jnp.asarray(q))[..., :3, :]
    speed = np.linalg.norm(np.einsum("...ij,...j->...i", np.asarray(jac), qdot), axis=-1)
    np.testing.assert_allclose(buf.tcp_speed, speed, rtol=1e-3, atol=1e-4)


# ---------------------------------------------------------------------------------------- determinism
def test_same_seed_same_state_two_inits(trainer, seed0):
    states, metrics = _chunks(trainer, 0)
    for i, (a, b) in enumerate(zip(states, seed0[0])):
        assert_trees_equal(a, b, f"state after {i} chunks")
    for a, b in zip(metrics, seed0[1]):
        assert_trees_equal(a, b, "metrics")


def test_same_seed_same_state_two_trainers(seed0):
    states, metrics = _chunks(Trainer(small()), 0)
    for i, (a, b) in enumerate(zip(states, seed0[0])):
        assert_trees_equal(a, b, f"state after {i} chunks")
    for a, b in zip(metrics, seed0[1]):
        assert_trees_equal(a, b, "metrics")


def test_config_seed_is_the_default_seed(trainer):
    assert_trees_equal(to_numpy(trainer.init()), to_numpy(trainer.init(trainer.config.seed)))


def test_different_seed_different_state(trainer, seed0):
    states, metrics = _chunks(trainer, 1, n=1)
    a, b = states[1], seed0[0][1]
    assert not np.array_equal(a.key, b.key)
    assert not np.array_equal(a.env.obs, b.env.obs)
    assert not np.array_equal(a.buffer.action, b.buffer.action)
    assert not np.array_equal(a.noise_scale, b.noise_scale)
    for x, y in zip(jax.tree.leaves(a.learner.actor), jax.tree.leaves(b.learner.actor)):
        assert not np.array_equal(x, y)
    assert float(metrics[0]["reward"]) != float(seed0[1][0]["reward"])


# ---------------------------------------------------------------------------------------- tracing
def test_train_chunk_traced_once(trainer):
    state = trainer.init(3)
    for _ in range(3):
        state, m = trainer.train_chunk(state)
    jax.block_until_ready(m)
    if not hasattr(trainer.train_chunk, "_cache_size"):
        pytest.skip("this jax has no jit _cache_size (test_train_chunk_assert_max_traces still counts traces)")
    assert trainer.train_chunk._cache_size() == 1, "train_chunk retraced: the carry's types changed between calls"


def test_train_chunk_assert_max_traces(trainer):
    chex.clear_trace_counter()
    chunk = jax.jit(chex.assert_max_traces(trainer.chunk_fn(), n=1), donate_argnums=0)
    state = trainer.init(4)
    for _ in range(3):  # a second trace raises AssertionError
        state, m = chunk(state)
    assert int(jax.device_get(m["updates"])) == updates_after(3 * 80)


def test_auto_values_follow_the_machine_and_the_env_count_and_given_values_stay(monkeypatch):
    """total_steps, batch_size and updates_per_step at 0: on a CPU a 4,096-transition smoke run with
    batch 256 and 1 to 4 updates per env step (about 16 sampled per collected transition); on a GPU
    7,813 env steps (8 M transitions at 1,024 envs, whole chunks of 50 env steps), batch 8,192 from
    1,024 envs (8 per env below, at least 256) and 8 updates. Given values are kept."""
    from ddpg_jax.learn.config import AUTO_ENV_STEPS_GPU, TrainConfig, default_preset, preset_config

    auto = TrainConfig().resolved()
    assert (auto.total_steps, auto.batch_size, auto.updates_per_step) == (4096, 256, 1.0)  # 8 envs
    assert TrainConfig(num_envs=64).resolved().updates_per_step == 4.0
    assert TrainConfig(num_envs=1024).resolved().updates_per_step == 4.0  # at most 4 on a CPU
    assert TrainConfig(num_envs=32, batch_size=64).resolved().updates_per_step == 4.0
    assert TrainConfig(batch_size=512, updates_per_step=2.0).resolved().batch_size == 512
    assert TrainConfig(batch_size=512, updates_per_step=2.0).resolved().updates_per_step == 2.0
    given = TrainConfig(total_steps=800, batch_size=64, updates_per_step=0.5)
    assert given.resolved() is given and given.auto_choices() is None
    assert TrainConfig(num_envs=64).auto_choices() == "auto (CPU, 64 envs): batch size 256, updates per step 4, total steps 4096"
    assert default_preset() == "cpu"
    cpu = preset_config("cpu").resolved()
    assert (cpu.backend, cpu.num_envs, cpu.hidden, cpu.critic_hidden, cpu.env.sample_fraction) == (
        "rigid",
        64,
        (256, 256),
        (128, 128),
        0.3125,
    )
    assert (cpu.batch_size, cpu.updates_per_step, cpu.total_steps) == (128, 4.0, 1_250_000)
    assert (cpu.learner.kin_guide, cpu.learner.kin_value) == (10.0, 0.0)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert default_preset() == "default"
    gpu = TrainConfig(num_envs=1024).resolved()
    assert (gpu.total_steps, gpu.batch_size, gpu.updates_per_step, gpu.env_steps) == (8_000_512, 8192, 8.0, AUTO_ENV_STEPS_GPU)
    assert gpu.num_chunks == 157
    assert TrainConfig(num_envs=4096).resolved().total_steps == 4 * gpu.total_steps
    assert TrainConfig(num_envs=8).resolved().total_steps == 8 * 7_813
    assert [TrainConfig(num_envs=n).resolved().batch_size for n in (8, 64, 100, 512, 4096)] == [256, 512, 1024, 4096, 8192]


def test_compile_concurrently_builds_each_program_from_its_shapes():
    """utils.compile_concurrently (benchmarks/time_to_success.py --overlap): every program compiles
    from shapes alone, gives the jitted function's numbers, and takes only the shapes it was built for."""
    from ddpg_jax.core import utils

    double = jax.jit(lambda x: 2.0 * x)
    matmul = jax.jit(lambda a, b: a @ b)
    x = jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3)
    compiled = utils.compile_concurrently({"double": (double, (jax.ShapeDtypeStruct((2, 3), jnp.float32),)), "matmul": (matmul, (x, x.T))})
    assert set(compiled) == {"double", "matmul"}
    np.testing.assert_array_equal(np.asarray(compiled["double"](x)), 2.0 * np.asarray(x))
    np.testing.assert_array_equal(np.asarray(compiled["matmul"](x, x.T)), np.asarray(x) @ np.asarray(x).T)
    with pytest.raises((TypeError, ValueError)):
        compiled["double"](jnp.ones((3, 3), jnp.float32))


def test_the_main_job_on_a_cpu_trains_what_the_readme_says():
    """``python scripts/train.py`` with no flags on a CPU-only machine: the cpu preset, which the
    README's set-up section describes (the rigid-body twin with the kinematic guide on the central 5/16
    of each joint's range, the document's actor) and whose auto sizes fit a CPU."""
    readme = " ".join((REPO / "README.md").read_text().split())
    assert "pip install . && python scripts/train.py " in readme
    assert (
        "the `cpu` preset: the rigid-body twin (the arm's dynamics in JAX, whose policy runs unchanged on C MuJoCo) with the kinematic guide, on the central 5/16 of each joint's range"
        in readme
    )
    script = load_script("train")
    assert script._preset_from_argv([]) == "cpu" and script._preset_from_argv(["--preset", "document"]) == "document"
    config = preset_config(script._preset_from_argv([])).resolved()
    assert (config.backend, config.env.sample_fraction, config.hidden) == ("rigid", 0.3125, (256, 256))
    assert (config.batch_size, config.updates_per_step, config.total_steps) == (128, 4.0, 1_250_000)
    assert config.validate() is config
