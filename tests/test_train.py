"""The training run: run directory, bit-exact resume, checkpoints, artefacts, Ctrl-C, the scripts.

All runs use the kinematic backend, 8 envs and tiny networks, in one compiled shape (``SMALL``,
the same as tests/test_trainer.py's), so the chunk program is compiled once and then served by the
persistent compilation cache to every later ``train()`` (each builds its own Trainer) and to the
Ctrl-C subprocess. The expensive runs are module fixtures shared by the tests below.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from ddpg_jax.evaluate.evaluation import SUMMARY_KEYS
from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.learn.trainer import Trainer
from ddpg_jax.runs import checkpoint
from ddpg_jax.runs.rundir import RunDirError, load_actor_params, load_policy, load_trainer_config
from ddpg_jax.training.loop import train

REPO = Path(__file__).resolve().parents[1]

from _small_run import SMALL, assert_trees_equal, cli_args, load_script, to_numpy, updates_after  # noqa: E402  (tests/ is on sys.path)

CONFIG = TrainConfig.from_fields(**SMALL)
TRANSITIONS_PER_CHUNK = 80 * 8
TIMING_FIELDS = {"wall_s", "env_steps_per_s", "transitions_per_s"}
EVAL_VOLATILE = {"eval_s", "train_wall_s", "first_chunk_s", "run_id", "phases_s"}
EVAL_KEYS = SUMMARY_KEYS


def read_rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def without(row: dict, keys) -> dict:
    return {k: v for k, v in row.items() if k not in keys}


def snapshot(root: Path) -> dict:
    """Every path under ``root`` with, for files, its mtime and a hash of its bytes."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()) if p.is_file() else "dir"
    return out


def _no_trainer(*args, **kwargs):
    raise AssertionError("a Trainer was built (and would compile) for a run that must be refused")


# ---------------------------------------------------------------------------------------- shared runs
@dataclasses.dataclass
class Runs:
    split: Path  # train(max_chunks=2) then train(resume=True)
    straight: Path  # one train(), 4 chunks
    stopped: dict  # the first half of split
    stopped_state: object
    stopped_dir_had_eval: bool
    stopped_latest_step: int | None
    stopped_restored: object  # its checkpoint read back before the resume (which drops its buffer)
    stopped_buffer: bool
    resumed: dict
    straight_result: dict  # trained with save_buffer=True: a finished run that can be extended


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    base = tmp_path_factory.mktemp("runs")
    split, straight = base / "split", base / "straight"
    stopped = train(CONFIG, split, max_chunks=2, progress=False)
    stopped_state = to_numpy(stopped["state"])
    had_eval = (split / "eval.json").exists()
    latest = checkpoint.latest_step(split)
    restored = to_numpy(checkpoint.restore(split, "state", jax.eval_shape(Trainer(CONFIG).init), step=2)[0])
    buffered = checkpoint.has_buffer(split, 2)
    resumed = train(CONFIG, split, resume=True, progress=False)
    straight_result = train(CONFIG, straight, progress=False, save_buffer=True)
    return Runs(split, straight, stopped, stopped_state, had_eval, latest, restored, buffered, resumed, straight_result)


# ---------------------------------------------------------------------------------------- resume
def test_stop_after_two_chunks_has_updates_and_resets(runs):
    rows = runs.stopped["rows"]
    assert runs.stopped["stopped"] is True and "eval" not in runs.stopped
    assert [r["chunk"] for r in rows] == [1, 2]
    assert sum(r["episodes"] for r in rows) > 0, "the stop must come after episode auto-resets"
    assert rows[-1]["updates"] == updates_after(160) > 0
    assert int(runs.stopped_state.buffer.filled) == 128 and int(runs.stopped_state.buffer.cursor) == 32, "buffer wrapped"
    assert runs.stopped_latest_step == 2, "a max_chunks stop saves a checkpoint"
    assert not runs.stopped_dir_had_eval, "a stopped run is not evaluated"


def test_checkpoint_restores_the_stopped_state_exactly(runs):
    assert runs.stopped_buffer and runs.stopped["interrupted"] is False  # a stop keeps its replay buffer
    assert_trees_equal(runs.stopped_restored, runs.stopped_state, "restored state")


def test_a_finished_run_keeps_no_replay_buffer_unless_asked(runs):
    split, straight = runs.split, runs.straight
    assert checkpoint.saved_steps(split) == [2, 4] and checkpoint.saved_steps(straight) == [4]
    assert [checkpoint.buffer_layout(split, s) for s in (2, 4)] == ["none", "none"]  # the default: dropped at the end
    assert checkpoint.buffer_layout(straight, 4) == "item" and (straight / "checkpoints" / "4" / "buffer").is_dir()
    assert checkpoint.disk_note(split) == "2 checkpoints, the replay buffer in none"
    assert checkpoint.disk_note(straight) == "1 checkpoint, the replay buffer in checkpoint 4"
    abstract = jax.eval_shape(Trainer(CONFIG).init)
    with pytest.raises(checkpoint.NoBufferError, match="--save-buffer"):
        checkpoint.restore(split, "state", abstract)
    back, _ = checkpoint.restore(split, "state", abstract, require_buffer=False)  # online fine-tuning's way
    assert int(back.buffer.filled) == 0 and int(back.env_steps) == 4 * 80
    assert_trees_equal(to_numpy(back.learner), to_numpy(runs.resumed["state"].learner), "learner")
    full, _ = checkpoint.restore(straight, "state", abstract)
    assert_trees_equal(to_numpy(full), to_numpy(runs.straight_result["state"]), "state with its buffer")


def test_the_replay_buffer_stays_in_the_newest_checkpoint_only(tmp_path):
    """Each save drops the older checkpoints' buffers; a checkpoint of the layout before (the buffer
    inside the state) restores as it was saved."""
    import flax.struct
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    @flax.struct.dataclass
    class State:
        learner: dict
        buffer: dict

    def state(i):
        return State({"w": jnp.full(3, float(i))}, {"obs": jnp.arange(12.0).reshape(4, 3) + i, "filled": jnp.int32(i)})

    abstract = jax.eval_shape(lambda: state(0))
    actor = {"a": jnp.ones(2)}
    for i in (1, 2, 3):
        checkpoint.save(tmp_path, i, state(i), actor)
    assert [checkpoint.buffer_layout(tmp_path, s) for s in (1, 2, 3)] == ["none", "none", "item"]
    back, step = checkpoint.restore(tmp_path, "state", abstract)
    assert step == 3
    assert_trees_equal(to_numpy(back), to_numpy(state(3)))
    with pytest.raises(checkpoint.NoBufferError):
        checkpoint.restore(tmp_path, "state", abstract, step=2)
    empty, _ = checkpoint.restore(tmp_path, "state", abstract, step=2, require_buffer=False)
    assert float(empty.buffer["obs"].sum()) == 0.0 and float(empty.learner["w"][0]) == 2.0
    checkpoint.save(tmp_path, 4, state(4), actor, save_buffer=False)  # a finished run's last save
    assert not any(checkpoint.has_buffer(tmp_path, s) for s in checkpoint.saved_steps(tmp_path))
    # The layout before: one "state" item holding the buffer, no custom metadata.
    old = tmp_path / "old"
    mngr = ocp.CheckpointManager((old / "checkpoints").absolute(), item_names=("state", "actor"))
    mngr.save(5, args=ocp.args.Composite(state=ocp.args.StandardSave(checkpoint._pack(state(5))), actor=ocp.args.StandardSave(actor)))
    mngr.wait_until_finished()
    mngr.close()
    assert checkpoint.buffer_layout(old, 5) == "state"
    back, _ = checkpoint.restore(old, "state", abstract)
    assert_trees_equal(to_numpy(back), to_numpy(state(5)))


def test_resume_is_bit_exact(runs):
    a, b = runs.resumed["state"], runs.straight_result["state"]
    assert int(a.env_steps) == 4 * 80 and int(a.learner.updates) == updates_after(4 * 80)
    # The whole TrainingState: params, targets, optimiser states, replay buffer, env, keys, counters.
    for field in ("learner", "buffer", "env", "noise", "noise_scale", "key", "env_steps"):
        assert_trees_equal(to_numpy(getattr(a, field)), to_numpy(getattr(b, field)), f"state.{field}")
    assert_trees_equal(to_numpy(a), to_numpy(b), "state")

    rows_split, rows_straight = read_rows(runs.split), read_rows(runs.straight)
    assert [r["chunk"] for r in rows_split] == [r["chunk"] for r in rows_straight] == [1, 2, 3, 4]
    for ra, rb in zip(rows_split, rows_straight):
        assert without(ra, TIMING_FIELDS) == without(rb, TIMING_FIELDS), f"chunk {ra['chunk']}"
    assert [r["chunk"] for r in runs.resumed["rows"]] == [1, 2, 3, 4]
    assert runs.resumed["stopped"] is False

    ev_a, ev_b = (json.loads((d / "eval.json").read_text()) for d in (runs.split, runs.straight))
    assert without(ev_a, EVAL_VOLATILE) == without(ev_b, EVAL_VOLATILE)
    # The resumed run keeps its identity.
    assert json.loads((runs.split / "config.json").read_text())["run_id"] == ev_a["run_id"]


# ---------------------------------------------------------------------------------------- artefacts
def test_run_directory_contents(runs):
    d = runs.straight
    meta = json.loads((d / "config.json").read_text())
    assert {"train", "env", "robot", "run_id"} <= set(meta)
    assert meta["train"] == json.loads(json.dumps(dataclasses.asdict(CONFIG)))
    assert meta["env"]["horizon"] == 150 and isinstance(meta["robot"], dict) and meta["robot"]
    assert load_trainer_config(d) == CONFIG

    rows = read_rows(d)
    assert len(rows) == CONFIG.num_chunks == 4
    for i, r in enumerate(rows, start=1):
        assert {
            "transitions",
            "updates",
            "utd",
            "chunk",
            "env_steps",
            "critic_loss",
            "actor_loss",
            "episode_return",
            "success_rate",
            "noise_std",
            "wall_s",
            "transitions_per_s",
        } <= set(r)
        assert r["transitions"] == i * TRANSITIONS_PER_CHUNK and r["env_steps"] == i * 80
        assert r["updates"] == updates_after(i * 80)
        assert r["utd"] == pytest.approx(r["updates"] * CONFIG.batch_size / r["transitions"])
    assert rows == runs.straight_result["rows"]

    events = list((d / "tb").glob("events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events)
    assert checkpoint.latest_step(d) == 4 and (d / "checkpoints" / "4").is_dir()
    png = d / "plots" / "training_curves.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    ev = json.loads((d / "eval.json").read_text())
    for k in EVAL_KEYS:
        assert isinstance(ev[k], float) and np.isfinite(ev[k]), (k, ev[k])
    assert 0.0 <= ev["success_rate"] <= 1.0 and 0.0 <= ev["hold_fraction"] <= 1.0
    assert 0.0 <= ev["first_reach_step"] <= 150 and ev["final_err"] >= 0 and ev["avg_err"] >= 0 and ev["jitter"] >= 0
    assert ev["episodes"] == 8 and ev["backend"] == "cpu" and ev["seed"] == CONFIG.eval_seed  # a CPU-only machine: C MuJoCo
    assert ev["transitions"] == 4 * TRANSITIONS_PER_CHUNK and ev["updates"] == updates_after(320)
    assert ev["run_id"] == meta["run_id"]
    assert runs.straight_result["eval"]["success_rate"] == ev["success_rate"]
    phases = ev["phases_s"]  # where the call's seconds went
    assert {"checks", "build", "init", "first_chunk", "train_loop", "checkpoints", "final_evaluation", "total_since_import"} <= set(phases)
    assert phases["train_loop"] == ev["train_wall_s"] and phases["first_chunk"] == ev["first_chunk_s"]
    assert phases["total_since_import"] >= phases["since_import_at_call"] + phases["train_loop"] + phases["final_evaluation"]
    assert phases["process_over_train_loop"] == pytest.approx(phases["total_since_import"] / phases["train_loop"])


def test_load_policy_matches_the_learner(runs):
    state = runs.straight_result["state"]
    params, config, step = load_actor_params(runs.straight)
    assert step == 4 and config == CONFIG
    learner = Trainer(CONFIG).learner
    # The checkpoint holds the plain actor: the position-error gain folded into its first layer.
    assert learner.input_scale is not None
    assert_trees_equal(to_numpy(params), to_numpy(learner.plain_actor_params(state.policy)), "actor params")
    # ... of the policy that left training: the actors' average (--policy-ema), not the last actor.
    assert CONFIG.policy_ema > 0 and state.policy is not None
    assert not np.array_equal(jax.tree.leaves(state.policy)[0], jax.tree.leaves(state.learner.actor)[0])

    policy = load_policy(runs.straight)
    obs_env = np.asarray(state.env.obs)
    obs_wide = 3.0 * np.asarray(jax.random.normal(jax.random.PRNGKey(0), (32, 24)), np.float32)
    for obs in (obs_env, obs_wide):
        action = np.asarray(policy(obs))
        assert action.shape == (obs.shape[0], 6)
        assert np.all(action >= -1.0) and np.all(action <= 1.0)
        np.testing.assert_allclose(action, np.asarray(learner.policy(state.policy, obs)), rtol=1e-6, atol=1e-6)


def test_evaluate_script_writes_eval_cpu(runs, capsys):
    evaluate = load_script("evaluate")
    rc = evaluate.main(evaluate.Args(run_dir=runs.straight, episodes=8))
    assert rc == 0
    ev = json.loads((runs.straight / "eval_cpu.json").read_text())
    assert ev["checkpoint_step"] == 4 and ev["episodes"] == 8 and ev["backend"] == "cpu"  # C MuJoCo on a CPU-only machine
    train_ev = json.loads((runs.straight / "eval.json").read_text())
    for k in EVAL_KEYS:  # the same pairs, the same policy, the same physics: the same numbers
        assert ev[k] == pytest.approx(train_ev[k], rel=1e-6, abs=1e-7), k
    out = capsys.readouterr().out
    assert "eval_cpu.json" in out and "scored on C MuJoCo" in out


def test_precompiled_evaluator_gives_the_training_runs_numbers(runs):
    """Evaluators.precompile compiles on a thread from the actor's shapes (a GPU run overlaps it
    with training); its evaluation equals the run's own final evaluation, and each evaluator is
    built once; scripts/evaluate.py's evaluation (no trainer: evaluation.parts_of) is the same."""
    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.training.loop import final_evaluation, run_evaluators

    trainer = Trainer(CONFIG)
    params, _, _ = load_actor_params(runs.straight)
    evaluators = run_evaluators(trainer)
    evaluators.precompile("kinematic", CONFIG.eval_episodes, CONFIG.eval_seed)
    evaluators.precompile("cpu", CONFIG.eval_episodes, CONFIG.eval_seed)  # nothing to compile for the C MuJoCo twin
    assert list(evaluators._pending) == [("kinematic", CONFIG.eval_episodes, CONFIG.eval_seed)]
    ev = final_evaluation(trainer, params, CONFIG.eval_episodes, CONFIG.eval_seed, backend="kinematic", evaluators=evaluators)
    fresh = final_evaluation(trainer, params, CONFIG.eval_episodes, CONFIG.eval_seed, backend="kinematic")
    for k in EVAL_KEYS:
        assert ev[k] == fresh[k], k
    first = evaluators.get("kinematic", CONFIG.eval_episodes, CONFIG.eval_seed)
    assert not evaluators._pending and evaluators.get("kinematic", CONFIG.eval_episodes, CONFIG.eval_seed) is first
    robot, env_config, policy = evaluation.parts_of(trainer.config)
    alone = evaluation.evaluate_policy(robot, env_config, policy, params, CONFIG.eval_episodes, CONFIG.eval_seed, "kinematic")
    assert alone == fresh


def test_evaluate_script_refuses_bad_input(tmp_path, capsys):
    evaluate = load_script("evaluate")
    assert evaluate.main(evaluate.Args(run_dir=tmp_path, episodes=8, backend="kinematic")) == 2
    assert "error:" in capsys.readouterr().err
    assert evaluate.main(evaluate.Args(run_dir=tmp_path, episodes=0)) == 2
    assert "--episodes=0" in capsys.readouterr().err
    assert evaluate.main(evaluate.Args(run_dir=tmp_path, episodes=8, backend="gpu")) == 2
    assert "--backend='gpu'" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- refusals
def test_existing_run_refused_and_untouched(runs, monkeypatch, capsys):
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _no_trainer)
    d = runs.straight
    before = snapshot(d)
    with pytest.raises(RunDirError) as err:
        train(CONFIG, d, progress=False)
    message = str(err.value)
    assert str(d) in message and "--resume" in message and "--overwrite" in message
    # Through the script: exit status 2 and the message on stderr.
    script = load_script("train")
    rc = script.main([*cli_args(SMALL), "--out", str(d), "--no-progress"])
    assert rc == 2
    err_text = capsys.readouterr().err
    assert err_text.startswith("error: ") and "already holds a run" in err_text
    assert snapshot(d) == before, "a refused run must not modify the directory"


def test_resume_refused_without_a_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _no_trainer)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RunDirError, match="holds no run to resume"):
        train(CONFIG, empty, resume=True, progress=False)
    assert list(empty.iterdir()) == []
    missing = tmp_path / "missing"
    with pytest.raises(RunDirError, match="holds no run to resume"):
        train(CONFIG, missing, resume=True, progress=False)
    assert not missing.exists()

    script = load_script("train")
    assert script.main([*cli_args(SMALL), "--out", str(empty), "--resume", "--no-progress"]) == 2
    assert "error: --resume:" in capsys.readouterr().err
    assert list(empty.iterdir()) == []


def test_resume_refused_without_a_checkpoint(runs, tmp_path, monkeypatch):
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _no_trainer)
    d = tmp_path / "no_checkpoint"
    d.mkdir()
    shutil.copy(runs.straight / "config.json", d / "config.json")
    before = snapshot(d)
    with pytest.raises(RunDirError, match="no checkpoint yet"):
        train(CONFIG, d, resume=True, progress=False)
    assert snapshot(d) == before


def test_out_that_is_a_file_refused(tmp_path, monkeypatch):
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _no_trainer)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(RunDirError, match="is not a directory"):
        train(CONFIG, f, progress=False)
    assert f.read_text() == "x"


@pytest.mark.parametrize(
    "overrides,match",
    [
        ({"num_envs": 0}, r"--num-envs=0 is not allowed"),
        ({"updates_per_step": 1.5}, r"--updates-per-step=1.5"),
        ({"gamma": 1.0}, r"--gamma=1.0 is not allowed: a number in \(0, 1\)"),
        ({"algo": "sac"}, r"--algo='sac'"),
    ],
    ids=["num_envs", "updates_per_step", "gamma", "algo"],
)
def test_invalid_config_refused_before_the_run_dir(tmp_path, monkeypatch, overrides, match):
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _no_trainer)
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=match):
        train(CONFIG.replace(**overrides), out, progress=False)
    assert not out.exists()


def test_unknown_robot_refused_before_the_run_dir(tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=r"--robot 'nosuchbot' is not a shipped robot; shipped: aubo_i5, ur5e; .*\.toml"):
        train(dataclasses.replace(CONFIG, robot="nosuchbot"), out, progress=False)
    assert not out.exists()
    # The command: one line on stderr naming the shipped robots and how to pass a table, before any banner.
    assert load_script("train").main([*cli_args(SMALL), "--robot", "nosuchbot", "--out", str(out), "--no-progress"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and not out.exists()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and "shipped: aubo_i5, ur5e" in lines[0] and "D-H table" in lines[0] and "ur5e-reach" not in lines[0], lines


# ---------------------------------------------------------------------------------------- overwrite / crash
@pytest.fixture(scope="module")
def overwritten(runs, tmp_path_factory):
    """A copy of the finished 4-chunk run, overwritten by a new run that stops after 2 chunks."""
    d = tmp_path_factory.mktemp("overwrite") / "run"
    shutil.copytree(runs.straight, d)
    old_id = json.loads((d / "config.json").read_text())["run_id"]
    result = train(CONFIG, d, overwrite=True, max_chunks=2, progress=False)
    return d, old_id, result


def test_overwrite_starts_a_new_run(overwritten, runs):
    d, old_id, result = overwritten
    assert [r["chunk"] for r in read_rows(d)] == [1, 2]
    assert json.loads((d / "config.json").read_text())["run_id"] != old_id
    assert_trees_equal(to_numpy(result["state"]), runs.stopped_state, "overwritten run's state")
    assert (d / "checkpoints" / "2").is_dir()


def test_overwrite_removes_the_old_runs_artefacts(overwritten):
    d, _, _ = overwritten
    assert checkpoint.latest_step(d) == 2, "the old run's checkpoints survived --overwrite"
    assert not (d / "eval.json").exists(), "the old run's eval.json survived --overwrite"
    assert len(list((d / "tb").glob("events.out.tfevents.*"))) == 1, "the old run's TensorBoard events survived"


@pytest.fixture(scope="module")
def crashed(tmp_path_factory):
    """A run that crashes in chunk 3 (after logging it, with a checkpoint at chunk 2), then resumed."""
    d = tmp_path_factory.mktemp("crash") / "run"
    config = dataclasses.replace(CONFIG, checkpoint_every=2)  # not part of the compiled program

    def crash(row):
        if row["chunk"] == 3:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        train(config, d, on_chunk=crash, progress=False)
    latest = checkpoint.latest_step(d)
    resumed = train(config, d, resume=True, progress=False)
    return d, latest, resumed


def test_resume_after_a_crash_is_bit_exact(crashed, runs):
    d, latest, resumed = crashed
    assert latest == 2
    assert_trees_equal(to_numpy(resumed["state"]), to_numpy(runs.straight_result["state"]), "state")


def test_resume_after_a_crash_drops_rows_past_the_checkpoint(crashed, runs):
    d, _, resumed = crashed
    assert [r["chunk"] for r in read_rows(d)] == [1, 2, 3, 4]
    assert [without(r, TIMING_FIELDS) for r in read_rows(d)] == [without(r, TIMING_FIELDS) for r in read_rows(runs.straight)]


# ---------------------------------------------------------------------------------------- the CLI on resume
class _Captured(Exception):
    """Raised by the stand-in Trainer: train() got as far as building one, with this config."""


@pytest.fixture
def trainer_config_of_cli(monkeypatch, capsys):
    """Run scripts/train.py's main up to the Trainer and return the config train() would train with."""

    def capture(config):
        raise _Captured(config)

    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", capture)
    script = load_script("train")

    def config_of(argv):
        try:
            rc = script.main([*argv, "--no-progress"])
        except _Captured as got:
            return got.args[0]
        raise AssertionError(f"main returned {rc} before building a Trainer: {capsys.readouterr().err}")

    return config_of


def test_cli_resume_can_extend_total_steps(runs, trainer_config_of_cli, capsys):
    before = snapshot(runs.straight)
    config = trainer_config_of_cli(["--out", str(runs.straight), "--resume", "--total-steps", str(8 * TRANSITIONS_PER_CHUNK)])
    assert config == dataclasses.replace(CONFIG, total_steps=8 * TRANSITIONS_PER_CHUNK)
    assert snapshot(runs.straight) == before
    said = " ".join(capsys.readouterr().out.split())
    assert f"resuming from checkpoint 4 of {runs.straight}: 2,560 of 5,120 transitions done" in said


def test_a_finished_run_without_its_buffer_refuses_to_be_extended(runs, monkeypatch, capsys):
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _no_trainer)
    before = snapshot(runs.split)
    script = load_script("train")
    assert script.main(["--out", str(runs.split), "--resume", "--total-steps", str(8 * TRANSITIONS_PER_CHUNK), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: --resume: checkpoint 4 of {runs.split} was saved without its replay buffer")
    assert "--save-buffer" in err[0] and snapshot(runs.split) == before


def test_resume_without_a_length_keeps_the_saved_total(runs, monkeypatch):
    def capture(config):
        raise _Captured(config)

    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", capture)
    with pytest.raises(_Captured) as got:
        train(dataclasses.replace(CONFIG, total_steps=0), runs.straight, resume=True, progress=False)
    config = got.value.args[0]
    assert config == CONFIG, f"resuming changed total_steps from {CONFIG.total_steps} to {config.total_steps}"


def test_cli_plain_resume_keeps_the_saved_total(runs, trainer_config_of_cli):
    config = trainer_config_of_cli(["--out", str(runs.straight), "--resume"])
    assert config == CONFIG, f"a plain --resume changed total_steps from {CONFIG.total_steps} to {config.total_steps}"


def test_cli_default_total_steps_is_resolved(tmp_path, trainer_config_of_cli):
    args = {k: v for k, v in SMALL.items() if k != "total_steps"}
    config = trainer_config_of_cli([*cli_args(args), "--out", str(tmp_path / "run")])
    assert config.total_steps > 0 and config == dataclasses.replace(CONFIG, total_steps=config.total_steps)


# ---------------------------------------------------------------------------------------- Ctrl-C
# Many chunks of SMALL's shape. The noise schedule is the only part of the compiled program that
# depends on total_steps (decay over noise_decay_fraction * env_steps = 160 env steps in both), so
# 512x the steps with 1/512 the fraction (exact in binary) is the same program: the subprocess
# loads it from the persistent compilation cache instead of compiling for ~20 s.
CTRL_C = {**SMALL, "total_steps": SMALL["total_steps"] * 512, "noise_decay_fraction": SMALL["noise_decay_fraction"] / 512}


def test_ctrl_c_checkpoints_and_resume_continues(runs, tmp_path):  # `runs` first: the compiled program is cached
    out = tmp_path / "ctrl_c"
    stdout, stderr = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    cmd = [sys.executable, str(REPO / "scripts" / "train.py"), *cli_args(CTRL_C), "--out", str(out)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "COLUMNS": "200"}
    metrics = out / "metrics.jsonl"
    with stdout.open("w") as fo, stderr.open("w") as fe:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=fo, stderr=fe, env=env, start_new_session=True)
        try:
            deadline = time.monotonic() + 150  # imports, eager init and a cached compile: ~20 s
            while time.monotonic() < deadline and proc.poll() is None:
                if metrics.is_file() and metrics.read_text().count("\n") >= 1:
                    break
                time.sleep(0.1)
            assert proc.poll() is None, f"train.py exited early ({proc.returncode}): {stderr.read_text()[-2000:]}"
            assert metrics.is_file(), f"no chunk finished in time: {stderr.read_text()[-2000:]}"
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert rc == 130, stderr.read_text()[-3000:]  # a script can tell an interrupted run from a finished one
    assert "stopped early" in stdout.read_text()
    said = " ".join(stderr.read_text().split())
    assert (
        f"interrupted (Ctrl-C): checkpoint {checkpoint.latest_step(out)} saved; continue with: python scripts/train.py --out {out} --resume"
        in said
    )
    rows = read_rows(out)
    n = len(rows)
    assert 1 <= n < TrainConfig.from_fields(**CTRL_C).num_chunks
    assert [r["chunk"] for r in rows] == list(range(1, n + 1))
    assert checkpoint.latest_step(out) == n, "Ctrl-C saves a checkpoint of the last finished chunk"
    assert not (out / "eval.json").exists()

    # --resume continues from that checkpoint (one more chunk here).
    config = load_trainer_config(out)
    assert config == TrainConfig.from_fields(**CTRL_C)
    result = train(config, out, resume=True, max_chunks=1, progress=False)
    assert [r["chunk"] for r in result["rows"]] == list(range(1, n + 2))
    assert int(result["state"].env_steps) == (n + 1) * 80
    assert result["rows"][-1]["updates"] == updates_after((n + 1) * 80)
    assert checkpoint.latest_step(out) == n + 1


def test_checkpoint_roundtrip_keeps_zero_size_leaves(tmp_path):
    """MJX's Data has zero-size arrays (``act`` without activations); orbax cannot save those."""
    import jax.numpy as jnp

    state = {"act": jnp.zeros((8, 0)), "qpos": jnp.arange(48.0).reshape(8, 6), "n": jnp.int32(3)}
    actor = {"Dense_0": {"kernel": jnp.ones((2, 3)), "bias": jnp.zeros(3)}}
    checkpoint.save(tmp_path, 7, state, actor)
    abstract = jax.eval_shape(lambda: state)
    restored, step = checkpoint.restore(tmp_path, "state", abstract)
    assert step == 7
    assert restored["act"].shape == (8, 0)
    np.testing.assert_array_equal(restored["qpos"], state["qpos"])
    assert int(restored["n"]) == 3 and restored["n"].dtype == jnp.int32
    actor_back, _ = checkpoint.restore(tmp_path, "actor", jax.eval_shape(lambda: actor))
    np.testing.assert_array_equal(actor_back["Dense_0"]["kernel"], 1.0)


def flat_meta(config, drop=(), **extra) -> dict:
    """A config.json of format 1 (every field flat in ``train``, as runs before the nested config were saved)."""
    train = {k: list(v) if isinstance(v, tuple) else v for k, v in config.flat().items() if k not in drop}
    train = {("replay_episodes" if k == "rollout_episodes" else k): v for k, v in {**train, **extra}.items()}
    return {"train": train}


def test_runs_saved_before_the_critic_joint_features_keep_their_critic():
    from ddpg_jax.runs.rundir import train_config

    old = flat_meta(CONFIG, drop=("critic_joint_features",))
    assert train_config(old).critic_joint_features is False  # the critic such a run trained
    assert train_config(flat_meta(CONFIG, critic_joint_features=True)).critic_joint_features is True
    assert train_config(flat_meta(CONFIG, critic_hidden=[64, 32])).critic_hidden == (64, 32)


def test_runs_saved_before_the_position_error_gain_and_precision_term_keep_what_they_trained():
    from ddpg_jax.runs.rundir import train_config

    added = (
        "pos_error_gain",
        "w_precision",
        "w_action_change",
        "turn_augmentation",
        "smoothness_penalty",
        "w_settle",
        "policy_ema",
        "critic_atoms",
    )
    old = flat_meta(CONFIG, drop=added)
    assert train_config(old).pos_error_gain == 1.0
    assert train_config(old).env_config().w_precision == 0.0
    assert train_config(old).env_config().w_action_change == 0.05
    assert train_config(old).turn_augmentation == 0.0  # a resume goes on without turned minibatches
    assert train_config(old).learner.smoothness_penalty == 0.0  # ... and without the actor's smoothness term
    assert train_config(flat_meta(CONFIG, drop=added, smoothness_penalty=1.0)).learner.smoothness_penalty == 1.0
    assert train_config(old).env_config().w_settle == 0.0  # ... and the reward without the settle term
    assert train_config(old).policy_ema == 0.0  # ... and its actor as the policy: no averaged copy, the state's layout unchanged
    assert jax.eval_shape(Trainer(train_config(old)).init_one, jax.random.PRNGKey(0)).policy is None
    assert train_config(flat_meta(CONFIG, drop=added, w_settle=2.0)).env_config().w_settle == 2.0
    assert train_config(flat_meta(CONFIG, drop=added, policy_ema=0.01)).policy_ema == 0.01
    assert train_config(old).learner.critic_atoms == 0  # ... and its scalar critic
    new = train_config(flat_meta(CONFIG, drop=added, pos_error_gain=4.0, w_precision=1.0, w_action_change=0.5, turn_augmentation=0.5))
    assert new.pos_error_gain == 4.0 and new.env_config().w_precision == 1.0
    assert new.env_config().w_action_change == 0.5 and new.turn_augmentation == 0.5


def test_a_format_1_config_reads_as_it_trained_and_format_2_round_trips():
    """config.json of format 1 (flat, the task as trained in ``env``, ``replay_episodes``) reads into
    the same TrainConfig as the nested format 2 that runs write now."""
    from ddpg_jax.runs.rundir import FORMAT_VERSION, config_json, train_config

    config = CONFIG.replace(horizon=120, gamma=0.9, rollout_episodes=3, hold_bonus=1.5)
    old = {**flat_meta(config), "env": dataclasses.asdict(config.env_config())}
    assert train_config(old) == config
    written = json.loads(json.dumps({"train": config_json(config), "format_version": FORMAT_VERSION}))
    assert written["train"]["env"]["horizon"] == 120 and written["train"]["learner"]["gamma"] == 0.9
    assert train_config(written) == config


def test_restore_refuses_another_layout_naming_the_arrays(tmp_path):
    """A checkpoint whose arrays are laid out otherwise (an older TrainingState, another critic) is
    refused from its metadata with the counts and the differing arrays, and stays on disk."""
    import jax.numpy as jnp

    saved = {"buffer": {"achieved": jnp.zeros((8, 3)), "obs": jnp.zeros((8, 24))}, "critic": jnp.ones((30, 4)), "empty": jnp.zeros((0,))}
    checkpoint.save(tmp_path, 3, saved, {"w": jnp.ones(2)})
    back, step = checkpoint.restore(tmp_path, "state", jax.eval_shape(lambda: saved))
    assert step == 3 and float(back["critic"].sum()) == 120.0
    older = {"buffer": {"obs": jnp.zeros((8, 24))}, "critic": jnp.ones((42, 4)), "empty": jnp.zeros((0,))}
    with pytest.raises(checkpoint.CheckpointError) as err:
        checkpoint.restore(tmp_path, "state", jax.eval_shape(lambda: older))
    msg = str(err.value)
    assert "checkpoint 3 of" in msg and "3 arrays saved, 2 expected" in msg
    assert (
        "array 1 (['critic'] here): saved (8, 24), expected (42, 4)" in msg
        and "array 2 (['empty'] here): saved (30, 4), expected nothing" in msg
    )
    assert "evaluation, export and rollout read only the actor" in msg
    with pytest.raises(
        checkpoint.CheckpointError, match=r"actor laid out otherwise .*array 0 \(\['w'\] here\): saved \(2,\), expected \(3,\)"
    ):
        checkpoint.restore(tmp_path, "actor", jax.eval_shape(lambda: {"w": jnp.ones(3)}))
    assert checkpoint.latest_step(tmp_path) == 3  # nothing removed
