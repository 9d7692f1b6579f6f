"""Run-to-run determinism: ``--deterministic``'s XLA flag, and one seed repeating across processes.

The in-process checks (same seed, same metrics; bit-exact resume) live in test_trainer.py and
test_train.py; here two separate processes train the same seed (``benchmarks/determinism.py``, the
kinematic backend, 8 envs) and must end with the same ``TrainingState`` bit for bit.
"""

import json
import os
import subprocess
import sys

import pytest

from ddpg_jax.core import utils

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_with_xla_flag_replaces_a_setting_of_the_same_name_only():
    assert utils.with_xla_flag("", "--xla_backend_optimization_level=0") == "--xla_backend_optimization_level=0"
    flags = "--xla_force_host_platform_device_count=2  --xla_backend_optimization_level=1"
    assert utils.with_xla_flag(flags, "--xla_backend_optimization_level=0") == (
        "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0"
    )
    # replace=False keeps a user's own setting (the suite's conftest does that for the level)
    assert utils.with_xla_flag(flags, "--xla_backend_optimization_level=3", replace=False) == (
        "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=1"
    )
    # a name that merely starts like another is another flag
    assert utils.with_xla_flag("--xla_gpu_autotune_level=0", "--xla_gpu_autotune=1") == "--xla_gpu_autotune_level=0 --xla_gpu_autotune=1"


def test_request_after_the_backends_started_is_refused(monkeypatch):
    import jax

    jax.devices()  # this process's backends are up
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=1")
    with pytest.raises(RuntimeError, match="after JAX started its backends.*XLA_FLAGS=--xla_gpu_deterministic_ops=true"):
        utils.request_deterministic_ops()
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=1"  # left as it was
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")  # already asked for: nothing to do
    assert utils.request_deterministic_ops() == "--xla_gpu_deterministic_ops=true"


def test_request_before_the_backends_start_sets_the_flag():
    code = (
        "from ddpg_jax import utils; utils.request_deterministic_ops(); import os, jax, jax.numpy as jnp; "
        "print(float(jax.jit(lambda x: x.sum())(jnp.arange(4.0)))); print(os.environ['XLA_FLAGS'])"
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_backend_optimization_level=1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, check=True)
    total, flags = out.stdout.strip().splitlines()[-2:]
    assert total == "6.0"  # the backend started with the flag and ran a program
    assert flags == "--xla_backend_optimization_level=1 --xla_gpu_deterministic_ops=true"


def test_train_script_asks_for_the_flag_before_anything_starts_jax():
    """In a fresh process, as a user runs it: no preset named, so choosing one asks JAX for its backend."""
    code = (
        "import os, sys\n"
        "from ddpg_jax.cli import train\n"
        "rc = train.main(['--deterministic', '--num-envs', '0'])\n"
        "print(rc, os.environ.get('XLA_FLAGS', ''), file=sys.stderr)\n"
    )
    env = {**os.environ, "XLA_FLAGS": "", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "--num-envs=0 is not allowed" in out.stderr  # refused by validation, after the request
    assert out.stderr.strip().splitlines()[-1] == "2 --xla_gpu_deterministic_ops=true"


def test_two_processes_train_the_same_state(tmp_path):
    overrides = {"batch_size": 64, "updates_per_step": 8, "warmup_steps": 16, "hidden": [32, 32], "buffer_size": 1024, "eval_episodes": 8}
    cmd = [
        sys.executable,
        "benchmarks/determinism.py",
        "--backend",
        "kinematic",
        "--num-envs",
        "8",
        "--chunks",
        "2",
        "--chunk-steps",
        "20",
        "--modes",
        "default",
        "--overrides",
        json.dumps(overrides),
        "--out-dir",
        str(tmp_path),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    (path,) = tmp_path.glob("determinism-*.json")
    (row,) = json.loads(path.read_text())["rows"]
    assert row["mode"] == "default" and row["updates"] >= 8 * 30  # updates ran: 8 per env step for most of the 40
    assert row["identical"] and row["first_differing_chunk"] is None and row["max_param_diff"] == 0.0
    assert len(set(row["sha256"])) == 1 and len(row["sha256"][0]) == 64
    assert row["final_metrics"][0] == row["final_metrics"][1]


def test_bad_arguments_are_refused_before_any_run(tmp_path):
    base = [sys.executable, "benchmarks/determinism.py", "--out-dir", str(tmp_path)]
    out = subprocess.run([*base, "--repeats", "1"], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 2 and "--repeats 1: at least 2 runs" in out.stderr
    out = subprocess.run([*base, "--chunks", "0"], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 2 and "--chunks 0: must be positive" in out.stderr
    out = subprocess.run([*base, "--overrides", '{"batch_sise": 64}'], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 2 and "--overrides: 'batch_sise': not TrainConfig fields; allowed: " in out.stderr
    assert "batch_size" in out.stderr
    assert not list(tmp_path.iterdir())


def test_first_difference_names_the_chunk_and_takes_nan_as_equal(monkeypatch, request):
    monkeypatch.syspath_prepend(str(request.config.rootpath))
    from benchmarks.determinism import first_difference

    nan = float("nan")
    a = [{"loss": 1.0, "success_rate": nan}, {"loss": 2.0, "success_rate": 0.5}]
    assert first_difference(a, [{"loss": 1.0, "success_rate": float("nan")}, {"loss": 2.0, "success_rate": 0.5}]) is None
    assert first_difference(a, [{"loss": 1.0, "success_rate": nan}, {"loss": 2.0000002, "success_rate": 0.5}]) == 1
    assert first_difference(a, [{"loss": 1.0, "success_rate": 0.0}, a[1]]) == 0
    assert first_difference(a, [{"loss": 1.0}, a[1]]) == 0  # a metric missing
