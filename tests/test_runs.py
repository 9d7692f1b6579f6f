"""Several runs in one program (``--seeds K``, sweeps): vmapped over a run axis of the whole state.

Each run must be the run its seed and config give alone. Before the first update that holds bit
for bit; after it, XLA's CPU reductions (the bias gradients, the losses' means) sum in an order that
depends on the batched shape, so each run then stays within float32 rounding of its solo twin
(docs/testing.md), far closer than any two seeds or configs come. The resume of a directory of
several runs, one program throughout, is bit-exact.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _small_run import SMALL, WARMUP_ENV_STEPS, assert_trees_equal, to_numpy  # noqa: E402  (tests/ is on sys.path)

from ddpg_jax.learn.config import RUN_PARAMS, SWITCHES, TrainConfig, group_config
from ddpg_jax.learn.trainer import Trainer, hparams_of
from ddpg_jax.runs.rundir import RunDirError, load_policy, seed_dirs
from ddpg_jax.training.loop import train

REPO = Path(__file__).resolve().parents[1]
CONFIG = TrainConfig.from_fields(**SMALL)
CHUNKS = 2
# Every run parameter moved off SMALL's value (switches on where SMALL has them off).
VARIED = dict(
    w_distance=2.5,
    w_precision=1.0,
    w_action_change=0.1,
    w_settle=0.5,
    w_joint_range=0.3,
    w_kernel=1.0,
    w_action=0.05,
    w_orientation=0.5,
    success_bonus=50.0,
    hold_bonus=2.0,
    terminate_on_success=True,
    action_exponent=2.0,
    gamma=0.9,
    tau=0.02,
    target_noise=0.1,
    target_noise_clip=0.3,
    preactivation_penalty=0.5,
    smoothness_penalty=0.2,
    kin_guide=0.5,
    kin_guide_kernel=2.0,
    kin_value=0.3,
    actor_lr=1e-4,
    critic_lr=5e-4,
    pos_error_gain=2.0,
    noise_start=0.5,
    noise_end=0.1,
    noise_decay_fraction=0.8,
    per_env_noise_min=0.3,
    reward_scale=0.5,
    policy_ema=0.01,
)


def train_chunks(trainer: Trainer, chunks: int = CHUNKS):
    """Host copies of the state after init and after each of ``chunks`` chunks."""
    state = trainer.init()
    states = [to_numpy(state)]
    for _ in range(chunks):
        state, _ = trainer.train_chunk(state)
        states.append(to_numpy(state))
    return states


def run_of(states, i: int):
    return [jax.tree.map(lambda x: x[i], s) for s in states]


def common_metrics(state, other):
    """``state`` with only the env metrics ``other`` has (a program's union of reward terms may hold more)."""
    metrics = {k: v for k, v in state.env.metrics.items() if k in other.env.metrics}
    return state.replace(env=state.env.replace(metrics=metrics))


def max_relative_difference(a, b) -> float:
    """The largest max|a - b| / max|b| over the arrays of the learner's parameters (actor, critic, targets)."""

    def leaves(s):
        return jax.tree.leaves((s.learner.actor, s.learner.critic, s.learner.target_actor, s.learner.target_critic))

    return max(float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-6)) for x, y in zip(leaves(a), leaves(b)))


@pytest.fixture(scope="module")
def seeds3():
    """Three seeds trained at once (four chunks: the whole run, which the resume test below repeats),
    and each alone (two chunks)."""
    together = train_chunks(Trainer(dataclasses.replace(CONFIG, seeds=3)), chunks=4)
    alone = [train_chunks(Trainer(dataclasses.replace(CONFIG, seed=s))) for s in range(3)]
    return together[: CHUNKS + 1], alone, together[-1]


def test_runs_are_their_seeds_alone_bit_for_bit_until_learning_starts(seeds3):
    together, alone, _ = seeds3
    for i in range(3):
        mine = run_of(together, i)
        assert_trees_equal(mine[0], alone[i][0], f"seed {i}'s initial state")
        # The warm-up's transitions (random actions, before any update) are written bit for bit.
        rows = slice(0, WARMUP_ENV_STEPS)
        for field in ("obs", "action", "reward", "next_obs", "terminated", "achieved"):
            np.testing.assert_array_equal(
                getattr(mine[1].buffer, field)[rows], getattr(alone[i][1].buffer, field)[rows], err_msg=f"seed {i}'s warm-up {field}"
            )
        np.testing.assert_array_equal(mine[-1].env_steps, alone[i][-1].env_steps)
        np.testing.assert_array_equal(mine[-1].learner.updates, alone[i][-1].learner.updates)
        np.testing.assert_array_equal(mine[-1].key, alone[i][-1].key)


def test_runs_stay_within_rounding_of_their_seeds_alone(seeds3):
    together, alone, _ = seeds3
    final = [run_of(together, i)[-1] for i in range(3)]
    for i in range(3):
        assert int(final[i].learner.updates) > 100  # learning ran
        assert max_relative_difference(final[i], alone[i][-1]) < 1e-3, f"seed {i} drifted from its solo run"
    # ... while two seeds are far apart: the tolerance above separates a run from any other.
    assert max_relative_difference(final[0], alone[1][-1]) > 0.1


def test_a_run_parameter_varied_along_the_run_axis_is_that_config_alone():
    """Two runs of one seed in one program, the second with every run parameter changed: each is
    its own config trained alone (and the two are far apart, so each really used its own values).
    The first (SMALL) has the hold, settle, action, orientation, joint-range, smoothness and kinematic
    terms and the action exponent off, which the program switches on for the second: in the first run they compute nothing."""
    a, b = CONFIG, CONFIG.replace(**VARIED)
    assert set(VARIED) == set(RUN_PARAMS)
    assert [name for name, off in SWITCHES.items() if a.get(name) == off] == [
        "hold_bonus",
        "w_settle",
        "w_action",
        "action_exponent",
        "w_orientation",
        "w_joint_range",
        "smoothness_penalty",
        "kin_guide",
        "kin_guide_kernel",
        "kin_value",
    ]
    together = train_chunks(Trainer(a, runs=[a, b]))
    alone_a, alone_b = train_chunks(Trainer(a)), train_chunks(Trainer(b))
    mine_a, mine_b = run_of(together, 0), run_of(together, 1)
    for mine, alone, name in ((mine_a, alone_a, "SMALL"), (mine_b, alone_b, "the varied config")):
        assert_trees_equal(common_metrics(mine[0], alone[0]), alone[0], f"{name}'s initial state")
        assert max_relative_difference(mine[-1], alone[-1]) < 1e-3, f"{name} in the program drifted from {name} alone"
        np.testing.assert_array_equal(mine[1].buffer.terminated[:WARMUP_ENV_STEPS], alone[1].buffer.terminated[:WARMUP_ENV_STEPS])
        # Per-run weights are batched values in the program, scalars alone: XLA may fuse their
        # products and sums otherwise, so the warm-up's rewards agree to float32 rounding.
        np.testing.assert_allclose(mine[1].buffer.reward[:WARMUP_ENV_STEPS], alone[1].buffer.reward[:WARMUP_ENV_STEPS], rtol=1e-6)
    assert max_relative_difference(mine_b[-1], alone_a[-1]) > 0.1


def test_a_run_without_an_averaged_policy_deploys_its_actor_in_a_program_that_averages():
    """policy_ema 0 in a program whose other runs average: that run's policy weight is 1 at every
    step, so its "average" is its actor (as alone, where it keeps no average)."""
    trainer = Trainer(CONFIG)
    steps = jnp.arange(0, 1000, dtype=jnp.int32)
    off = {**hparams_of(CONFIG), "policy_ema": jnp.float32(0.0)}
    np.testing.assert_array_equal(np.asarray(trainer.policy_weight(steps, off)), 1.0)
    on = np.asarray(trainer.policy_weight(steps, hparams_of(CONFIG)))
    assert on.min() == pytest.approx(CONFIG.policy_ema) and on[0] == 1.0


def test_group_config_switches_on_what_any_run_needs_and_refuses_shape_changes():
    a, b = CONFIG, CONFIG.replace(hold_bonus=3.0, w_precision=0.0, policy_ema=0.0, seed=7)
    group = group_config([a, b])
    assert group.seeds == 2 and group.get("hold_bonus") == 3.0 and group.get("w_precision") == CONFIG.get("w_precision")
    for name, off in SWITCHES.items():
        assert name in RUN_PARAMS and isinstance(off, float)
    with pytest.raises(
        ValueError, match=r"runs 0 and 1 differ in batch_size \(64 / 128\): runs of one program may differ only in seed, seeds"
    ):
        group_config([a, dataclasses.replace(CONFIG, batch_size=128)])


def test_seeds_with_several_devices_is_refused_before_anything_compiles():
    with pytest.raises(ValueError, match=r"--seeds=2 is not allowed: 1 with --devices 2"):
        dataclasses.replace(CONFIG, seeds=2, devices=2).validate()
    with pytest.raises(ValueError, match=r"--seeds=0 is not allowed: a positive integer"):
        dataclasses.replace(CONFIG, seeds=0).validate()


@pytest.fixture(scope="module")
def seed_runs(tmp_path_factory, seeds3):
    """A three-seed run directory stopped after two chunks and resumed to its end, and the state of
    the same three seeds trained in one go (``seeds3``)."""
    root = tmp_path_factory.mktemp("seeds")
    config = dataclasses.replace(CONFIG, seeds=3, checkpoint_every=0)
    train(config, root / "split", max_chunks=2, progress=False)
    resumed = train(config, root / "split", resume=True, progress=False)
    return resumed, seeds3[2]


def test_a_run_of_several_seeds_writes_a_run_directory_per_seed(seed_runs):
    whole, _ = seed_runs  # the resumed directory: a whole run's layout
    out = whole["run_dir"]
    dirs = seed_dirs(out)
    assert [d.name for d in dirs] == ["seed_0", "seed_1", "seed_2"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seeds"] == [0, 1, 2]
    for i, d in enumerate(dirs):
        meta = json.loads((d / "config.json").read_text())
        assert meta["train"]["seed"] == i and meta["train"]["seeds"] == 1 and meta["group"]["run_id"] in meta["run_id"]
        ev = json.loads((d / "eval.json").read_text())
        assert summary["per_seed"][i]["success_rate"] == ev["success_rate"]
        rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
        assert [r["chunk"] for r in rows] == [1, 2, 3, 4]
        assert (d / "plots" / "training_curves.png").is_file()
        # A seed's directory is a run directory: its policy loads alone.
        obs = np.zeros((2, 24), np.float32)
        assert np.asarray(load_policy(d)(obs)).shape == (2, 6)
    values = [s["final_err"] for s in summary["per_seed"]]
    assert summary["mean"]["final_err"] == pytest.approx(np.mean(values)) and summary["min"]["final_err"] == min(values)
    assert len(set(values)) == 3  # three different policies
    with pytest.raises(RunDirError, match=r"holds 3 runs trained at once; load one of them: .*seed_0"):
        load_policy(out)


def test_resume_of_several_seeds_is_bit_exact(seed_runs):
    resumed, straight = seed_runs
    assert_trees_equal(to_numpy(resumed["state"]), straight, "resumed state")
    for run in resumed["runs"]:
        rows = [json.loads(x) for x in (run["run_dir"] / "metrics.jsonl").read_text().splitlines()]
        assert [r["chunk"] for r in rows] == [1, 2, 3, 4]  # the rows before the stop kept, the rest appended


def test_evaluate_script_reports_every_seed_and_their_spread(seed_runs):
    whole, _ = seed_runs
    out = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "evaluate.py"), str(whole["run_dir"]), "--episodes", "4", "--backend", "kinematic"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    for name in ("seed_0", "seed_1", "seed_2", "mean", "min", "max"):
        assert name in out.stdout
    for d in seed_dirs(whole["run_dir"]):
        assert (d / "eval_kinematic.json").is_file()


def test_export_script_exports_every_seed_into_its_own_folder(seed_runs):
    whole, _ = seed_runs
    script = [sys.executable, str(REPO / "scripts" / "export.py"), str(whole["run_dir"])]
    refused = subprocess.run([*script, "--out", str(whole["run_dir"] / "a.pt")], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert refused.returncode == 2 and "holds 3 seeds, each exported into its own folder" in refused.stderr
    out = subprocess.run(script, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert out.returncode == 0, out.stderr
    for d in seed_dirs(whole["run_dir"]):
        meta = json.loads((d / "actor.json").read_text())
        assert meta["run"]["run_id"] == json.loads((d / "config.json").read_text())["run_id"]
    again = subprocess.run(script, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert again.returncode == 2 and "pass --overwrite" in again.stderr


def test_rollout_and_fine_tuning_name_the_seed_directories_of_several_runs(seed_runs):
    from ddpg_jax.deploy import online
    from ddpg_jax.evaluate import rollout

    whole, _ = seed_runs
    with pytest.raises(rollout.RolloutError, match="holds 3 runs trained at once; roll out one of them: .*seed_0"):
        rollout.inspect_source(whole["run_dir"])
    for run_dir in (whole["run_dir"], seed_dirs(whole["run_dir"])[0]):
        with pytest.raises(online.OnlineError, match="a run trained with --seeds keeps one stacked learner state"):
            online.OnlineLearner(run_dir, online.OnlineConfig(), out_dir=run_dir.parent / "finetuned")


def test_a_sweep_groups_its_runs_into_programs_by_the_fields_that_change_shapes():
    from benchmarks.sweep import expand, programs

    small = {k: list(v) if isinstance(v, tuple) else v for k, v in SMALL.items() if k != "seed"}
    entries = [
        {"label": "base", **small},
        {"label": "hold", **small, "hold_bonus": 2.0, "gamma": 0.9},
        {"label": "wide", **small, "hidden": [48, 48]},
    ]
    runs = expand(entries, 2, {})
    assert [(label, c.seed) for label, c in runs] == [("base", 0), ("base", 1), ("hold", 0), ("hold", 1), ("wide", 0), ("wide", 1)]
    groups = programs(runs)
    assert [[label for label, _ in g] for g in groups] == [["base", "base", "hold", "hold"], ["wide", "wide"]]
    assert runs[2][1].env.hold_bonus == 2.0 and runs[2][1].learner.gamma == 0.9 and runs[4][1].hidden == (48, 48)
    with pytest.raises(ValueError, match="'no_such_field'"):
        expand([{"no_such_field": 1}], 1, {})


def test_the_sweep_script_trains_every_seed_in_one_program_and_saves_their_spread(tmp_path):
    from benchmarks import sweep

    small = {k: list(v) if isinstance(v, tuple) else v for k, v in SMALL.items() if k != "seed"}
    path = tmp_path / "sweep-small.json"
    path.write_text(json.dumps([{"label": "small", **small}]))
    params = tmp_path / "out" / "small-params.npz"
    args = [str(path), "--seeds", "3", "--eval-every", "2", "--eval-episodes", "8", "--out-dir", str(tmp_path / "out")]
    assert sweep.main([*args, "--save-params", str(params)]) == 0
    (result,) = (tmp_path / "out").glob("small-sweep-*.json")  # the sweep file's stem without its prefix
    assert result.with_suffix(".png").is_file()
    record = json.loads(result.read_text())
    (program,) = record["programs"]
    assert program["num_runs"] == 3 and program["transitions_per_run"] == CONFIG.total_steps and not program["stopped_by_budget"]
    assert [len(run["curve"]) for run in program["runs"]] == [2, 2, 2] and [run["seed"] for run in program["runs"]] == [0, 1, 2]
    (row,) = record["summary"]
    for key in ("success_rate", "final_err_median", "final_err_p90", "jitter"):
        spread = row[key]
        assert len(spread["per_seed"]) == 3 and spread["min"] <= spread["mean"] <= spread["max"]
        assert spread["mean"] == pytest.approx(np.mean(spread["per_seed"]))
        assert spread["per_seed"] == [run["curve"][-1][key] for run in program["runs"]]
    assert len({run["curve"][-1]["final_err"] for run in program["runs"]}) == 3  # three seeds, three policies
    # The saved networks: each run's own, read back into the learner's layout by the precision probe.
    from benchmarks import precision_probe

    saved = precision_probe.load_npz_runs(params)
    assert [(r["label"], r["seed"], r["robot"]) for r in saved] == [("small", s, "ur5e") for s in range(3)]
    assert saved[2]["train_config"]["seed"] == 2 and saved[0]["leaves"]["hparams/['gamma']"] == pytest.approx(CONFIG.get("gamma"))
    trainer = Trainer(CONFIG)
    abstract = jax.eval_shape(trainer.learner.init, jax.random.PRNGKey(0))
    policies = [precision_probe._fill(abstract.actor, r["leaves"], "policy") for r in saved]
    assert not np.allclose(policies[0]["Dense_0"]["kernel"], policies[1]["Dense_0"]["kernel"])
    assert precision_probe.main([str(params), "--runs", "1", "--episodes", "4", "--out-dir", str(tmp_path / "probe")]) == 0
    (probe,) = (tmp_path / "probe").glob("precision-small-params-*.json")
    (run,) = json.loads(probe.read_text())["runs"]
    assert run["label"].startswith("1: ur5e small seed 1") and run["end_modes"]["all"]["episodes"] == 4
    assert set(run["counterfactuals"]) == {"actor", "scaled", "cubed", "ramped", "ik_inside"}
    assert probe.with_name(probe.stem + "-0.png").is_file()
