"""Learning, end to end: a short kinematic-backend run beats the zero-action policy by >= 30%.

The assertion is real and the seed fixed: the run uses the real pipeline (``run``), the real
evaluator and the shipped UR5e, with starts and goals drawn from the central quarter of each
joint's range (``sample_fraction=0.25``) so that a CPU-sized run (8 envs, 24,000 transitions,
5,800 updates of 128, about a minute) learns measurably: its averaged policy (--policy-ema, what
the run evaluates) reached final_err 0.40 m with the default scalar critic (0.34 m with 101
atoms, --critic-atoms 101; 32,000 transitions: 0.32 / 0.47 m) against the zero-action policy's
0.87 m.
The zero-action policy is the run's own actor with every weight zero (tanh(0) = 0), so the
baseline goes through the same compiled evaluator as the run's final evaluation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddpg_jax.learn.config import preset_config
from ddpg_jax.learn.trainer import Trainer
from ddpg_jax.training.loop import final_evaluation, train

CONFIG = dict(
    backend="kinematic",
    num_envs=8,
    total_steps=24_000,
    batch_size=128,
    updates_per_step=2,
    warmup_steps=800,
    chunk_steps=100,
    sample_fraction=0.25,
    hidden=(128, 128),
    eval_episodes=64,
    checkpoint_every=0,
    seed=0,
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return train(preset_config("default", **CONFIG), tmp_path_factory.mktemp("learn") / "run", progress=False)


def test_short_run_beats_zero_action_policy(trained):
    cfg = trained["config"]
    trainer = Trainer(cfg)
    learner = trainer.learner
    zero_actor = jax.tree.map(jnp.zeros_like, learner.plain_actor_params(learner.init(jax.random.PRNGKey(0)).actor))
    obs = trained["state"].env.obs
    np.testing.assert_array_equal(np.asarray(learner.plain_policy(zero_actor, obs)), 0.0)  # it is the zero-action policy
    zero = final_evaluation(trainer, zero_actor, cfg.eval_episodes, cfg.eval_seed, backend="kinematic")
    learned = trained["eval"]
    assert learned["episodes"] == zero["episodes"] == 64 and learned["seed"] == zero["seed"]
    assert learned["final_err"] <= 0.7 * zero["final_err"], f"final_err {learned['final_err']:.3f} vs zero-action {zero['final_err']:.3f}"
    assert learned["avg_err"] < zero["avg_err"]


def test_run_ends_with_a_frozen_policy_replay(trained):
    """train() rolls out the final policy on C MuJoCo and writes the diagnostics report."""
    import json

    report = json.loads((trained["run_dir"] / "rollout" / "report.json").read_text())
    assert len(report["episodes"]) == 8
    assert trained["rollout"] == report["overall"]["verdict"]
    assert (trained["run_dir"] / "rollout" / "report.md").exists()


def test_training_logged_updates_and_episodes(trained):
    rows = trained["rows"]
    assert rows[-1]["updates"] > 5000 and rows[-1]["transitions"] == CONFIG["total_steps"]
    assert sum(r["episodes"] for r in rows) >= 8 * 10  # auto-resets happened
    assert rows[-1]["utd"] == pytest.approx(rows[-1]["updates"] * CONFIG["batch_size"] / CONFIG["total_steps"])
