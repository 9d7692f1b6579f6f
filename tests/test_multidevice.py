"""Data-parallel training over several devices, on 4 virtual CPU devices.

JAX fixes its device count when it starts, and this pytest process has one CPU device. So the
multi-device checks run in one subprocess (tests/_multidevice_checks.py, started with
``XLA_FLAGS=--xla_force_host_platform_device_count=4``) that prints its measurements as JSON and
leaves its run directories behind; the tests here assert on both. What a one-device machine does
with a run saved on 4 devices (resume it, load its policy, export it, refuse ``--devices 2``) runs
in this process. All on the kinematic backend with SMALL's shapes (8 envs: 2 per device).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from _small_run import SMALL, cli_args, load_script, updates_after  # noqa: E402  (tests/ is on sys.path)

from ddpg_jax.learn import parallel
from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.learn.trainer import Trainer
from ddpg_jax.runs.rundir import load_actor_params, load_policy
from ddpg_jax.training.loop import train

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    """(report, folder) of the 4-device subprocess: its JSON and its run directories."""
    out = tmp_path_factory.mktemp("multidevice")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    proc = subprocess.run(
        [sys.executable, str(REPO / "tests" / "_multidevice_checks.py"), str(out)], env=env, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, f"the 4-device checks failed:\n{proc.stderr[-6000:]}"
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["device_count"] == 4
    return report, out


# ---------------------------------------------------------------------------------------- the update
def test_four_device_update_equals_the_one_device_update(checks):
    """The same global batch: 4 devices with a quarter each, gradients pmean-ed, against 1 device."""
    for algo, r in checks[0]["update"].items():
        # every leaf: parameters and targets, Adam's first moments (the averaged gradient) and second
        # (its square, so twice the gradient's relative error: 1.0e-6 once with mu at 5.4e-7)
        assert max(r["params_rel_err"], r["mu_rel_err"], r["nu_rel_err"]) == r["state_rel_err"], (algo, r)
        assert r["params_rel_err"] < 1e-6 and r["mu_rel_err"] < 1e-6 and r["nu_rel_err"] < 2e-6, (algo, r)
        assert r["metrics_err"] < 1e-6, (algo, r)
        assert r["moved_rel"] > 1e-3, (algo, r)  # the update moved the parameters far beyond the tolerance
        assert r["replicas_identical"] and r["updates"] == 1, (algo, r)


# ---------------------------------------------------------------------------------------- training
def test_parameters_identical_on_every_device_after_many_updates(checks):
    four = checks[0]["runs"]["four"]
    rows = four["rows"]
    assert [r["updates"] for r in rows] == [updates_after(80), updates_after(160)]  # 300 updates
    assert four["learner_replicas_identical"], "the devices' learner states drifted apart"
    assert four["key_and_counters_replicated"]
    for r in rows:
        assert math.isfinite(r["critic_loss"]) and math.isfinite(r["actor_loss"]) and math.isfinite(r["reward"]), r


def test_envs_and_buffer_split_over_the_devices(checks):
    four = checks[0]["runs"]["four"]
    assert four["buffer_devices"] == 4
    assert four["buffer_shard_shape"] == [128, 2, 24], "each device holds its 2 envs' replay rows"
    assert four["env_obs_shard_shape"] == [2, 24]
    assert four["noise_shards_differ"], "the devices draw their own exploration noise"
    # Every env ends an episode in chunk 2 (150-step horizon): the count is summed over the
    # devices (one device alone sees at most its 2 envs).
    assert four["rows"][1]["episodes"] >= 8 and four["rows"][0]["episodes"] == 0


def test_resume_on_the_same_device_count_is_bit_exact(checks):
    r = checks[0]["runs"]["resume4"]
    assert r["bit_exact"], "save + restore + one chunk on 4 devices differs from one more chunk in memory"
    assert r["learner_replicas_identical"] and r["stopped"]
    assert [row["updates"] for row in r["rows"]] == [updates_after(80 * c) for c in (1, 2, 3)]


def test_zero_size_leaf_restores_with_the_mesh_sharding(checks):
    assert checks[0]["runs"]["zero_size_leaf"] == {"shape": [8, 0], "sharded": True, "other_equal": True}


@pytest.mark.parametrize("devices,shard_envs", [(2, 4), (1, 8)])
def test_checkpoint_of_four_devices_restores_on_other_counts(checks, devices, shard_envs):
    r = checks[0]["runs"][f"restore{devices}"]
    assert r["restored_step"] == 2
    assert r["restored_equals_saved"], "the restored state differs from the state saved on 4 devices"
    assert r["buffer_devices"] == devices and r["learner_devices"] == devices
    assert r["buffer_shard_shape"] == [128, shard_envs, 24]


# ---------------------------------------------------------------------------------------- one device
def _saved_actor(out: Path):
    with np.load(out / "four_actor.npz") as f:
        return [f[k] for k in sorted(f.files, key=lambda k: int(k.split("_")[1]))]


def test_run_saved_on_four_devices_resumes_on_one(checks, tmp_path):
    """This process has one device: the 4-device run continues here to its end and evaluates."""
    report, out = checks
    run_dir = tmp_path / "on_one"
    shutil.copytree(out / "four", run_dir)
    result = train(TrainConfig.from_fields(**SMALL), run_dir, resume=True, progress=False)
    assert not result["stopped"]
    state = result["state"]
    assert int(state.env_steps) == 320 and int(state.learner.updates) == updates_after(320)
    rows = result["rows"]
    assert [r["chunk"] for r in rows] == [1, 2, 3, 4]
    for kept, logged in zip(report["runs"]["four"]["rows"], rows[:2]):  # the 4-device rows are kept
        assert logged["updates"] == kept["updates"] and logged["critic_loss"] == pytest.approx(kept["critic_loss"])
    assert all(math.isfinite(r["critic_loss"]) for r in rows[2:])
    moved = jax.tree.leaves(Trainer(TrainConfig.from_fields(**SMALL)).learner.plain_actor_params(state.policy))
    assert not all(np.array_equal(a, b) for a, b in zip(moved, _saved_actor(out)))
    ev = json.loads((run_dir / "eval.json").read_text())
    assert ev["episodes"] == 8 and math.isfinite(ev["final_err"]) and ev["updates"] == updates_after(320)
    assert json.loads((run_dir / "config.json").read_text())["train"]["devices"] == 1


def test_policy_and_export_of_a_four_device_run_on_one_device(checks, tmp_path):
    _, out = checks
    params, config, step = load_actor_params(out / "four")
    # The run's config as a reader sees it: its own devices (here 1); config.json keeps the record.
    assert step == 2 and config.devices == 1
    assert json.loads((out / "four" / "config.json").read_text())["train"]["devices"] == 4
    # scripts/evaluate.py's trainer (1 env) builds from it on this one-device machine.
    assert Trainer(dataclasses.replace(config, num_envs=1, buffer_size=config.batch_size)).mesh is None
    for leaf, saved in zip(jax.tree.leaves(params), _saved_actor(out)):
        np.testing.assert_array_equal(np.asarray(leaf), saved)
        assert len(leaf.sharding.device_set) == 1
    obs = np.random.default_rng(0).normal(size=(5, 24)).astype(np.float32)
    trainer = Trainer(TrainConfig.from_fields(**SMALL))
    np.testing.assert_allclose(
        np.asarray(load_policy(out / "four")(obs)), np.asarray(jax.jit(trainer.learner.plain_policy)(params, obs)), rtol=1e-6, atol=1e-7
    )

    pytest.importorskip("torch")
    from ddpg_jax.deploy import export

    result = export.export_run(out / "four", tmp_path / "actor.pt")
    assert result.paths.torchscript.is_file() and result.max_abs_diff < 1e-5, result.max_abs_diff


# ---------------------------------------------------------------------------------------- bad input
def test_device_count_and_divisibility_refused(checks):
    v = checks[0]["validation"]
    assert v["num_envs_3"].startswith("--num-envs=8 is not allowed: a multiple of --devices (3)"), v
    assert v["batch_66"].startswith("--batch-size=66 is not allowed: a multiple of --devices (4)"), v
    assert v["devices_5"].startswith("--devices=5 is not allowed: at most the 4 device(s)"), v
    assert "xla_force_host_platform_device_count" in v["devices_5"], "the message says how to get virtual CPU devices"
    for key in ("devices_two", "devices_0"):
        assert "is not allowed: 'all' or a positive device count" in v[key], v
    assert (v["devices_all"], v["devices_str_2"]) == (4, 2)


@pytest.mark.parametrize(
    "devices,message",
    [
        (2, "--devices=2 is not allowed: at most the 1 device(s)"),
        (True, "--devices=True is not allowed: 'all' or a positive device count"),
        (-1, "--devices=-1 is not allowed: 'all' or a positive device count"),
        ("1.5", "--devices='1.5' is not allowed: 'all' or a positive device count"),
    ],
)
def test_more_devices_than_exist_refused(devices, message):
    with pytest.raises(ValueError) as err:
        TrainConfig.from_fields(**{**SMALL, "devices": devices}).validate()
    assert message in str(err.value)


def test_train_script_refuses_missing_devices(tmp_path, capsys, monkeypatch):
    def no_trainer(*a, **k):
        raise AssertionError("built a Trainer for a refused config")

    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", no_trainer)
    out = tmp_path / "run"
    rc = load_script("train").main([*cli_args(SMALL), "--devices", "2", "--out", str(out), "--no-progress"])
    assert rc == 2
    assert "error: --devices=2 is not allowed: at most the 1 device(s)" in capsys.readouterr().err
    assert not out.exists()


def test_all_devices_of_a_one_device_machine_is_the_one_device_program():
    trainer = Trainer(TrainConfig.from_fields(**{**SMALL, "devices": "all"}))
    assert trainer.devices == 1 and trainer.mesh is None and trainer.state_shardings is None
    assert parallel.resolve_devices("ALL") == parallel.resolve_devices(1) == 1
