"""Learning, end to end: a short kinematic-backend run beats the zero-action policy by >= 30%.

The assertion is real and the seed fixed: the run uses the real pipeline (``run``), the real
evaluator and the shipped UR5e, with starts and goals drawn from the central quarter of each
joint's range (``sample_fraction=0.25``) so that a CPU-sized run (8 envs, 32,000 transitions,
7,800 updates, about a minute) learns measurably: it reached final_err 0.28 m against the
zero-action policy's 0.87 m (24,000 transitions gave 0.48 m, 48,000 0.28 m).
"""

import jax
import jax.numpy as jnp
import pytest

from ddpg_jax.envs.reach import ReachEnv
from ddpg_jax.evaluation import make_jax_evaluator, summarize
from ddpg_jax.run import run
from ddpg_jax.train import Trainer, eval_env_config, preset_config

CONFIG = dict(
    backend="kinematic", num_envs=8, total_steps=32_000, batch_size=256, updates_per_step=2,
    warmup_steps=800, chunk_steps=100, sample_fraction=0.25, hidden=(128, 128), eval_episodes=64,
    checkpoint_every=0, seed=0,
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return run(preset_config("default", **CONFIG), tmp_path_factory.mktemp("learn") / "run", progress=False)


def test_short_run_beats_zero_action_policy(trained):
    cfg = trained["config"]
    trainer = Trainer(cfg)
    env = ReachEnv(trainer.env.robot, eval_env_config(trainer.env_config), backend="kinematic", autoreset=False)
    zero = make_jax_evaluator(env, lambda params, obs: jnp.zeros(obs.shape[:-1] + (6,)), cfg.eval_episodes, cfg.eval_seed)
    baseline = summarize(jax.device_get(zero(None)))["final_err"]
    learned = trained["eval"]["final_err"]
    assert trained["eval"]["episodes"] == 64
    assert learned <= 0.7 * baseline, f"final_err {learned:.3f} vs zero-action {baseline:.3f}"
    assert trained["eval"]["avg_err"] < summarize(jax.device_get(zero(None)))["avg_err"]


def test_run_ends_with_a_frozen_policy_replay(trained):
    """run() replays the final policy on C MuJoCo and writes the diagnostics report."""
    import json

    report = json.loads((trained["run_dir"] / "replay" / "report.json").read_text())
    assert len(report["episodes"]) == 8
    assert trained["replay"] == report["overall"]["verdict"]
    assert (trained["run_dir"] / "replay" / "report.md").exists()


def test_training_logged_updates_and_episodes(trained):
    rows = trained["rows"]
    assert rows[-1]["updates"] > 5000 and rows[-1]["transitions"] == CONFIG["total_steps"]
    assert sum(r["episodes"] for r in rows) >= 8 * 10  # auto-resets happened
    assert rows[-1]["utd"] == pytest.approx(rows[-1]["updates"] * 256 / CONFIG["total_steps"])
