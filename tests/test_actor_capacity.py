"""The actor-capacity check (benchmarks/actor_capacity.py): its reference controller, its data, its fit and its CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # benchmarks/ is imported from the repository root
    sys.path.insert(0, str(REPO))

from benchmarks import actor_capacity as cap  # noqa: E402

TINY = ["--sample-fraction=0.25", "--hidden", "16,16", "64,64", "--steps=60", "--evals=2", "--rollout-envs=8",
        "--rollout-steps=40", "--rollouts=1", "--eval-episodes=8", "--batch-size=64"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("capacity")
    return cap.main(TINY + ["--label=test", f"--out-dir={out}"]), out


def test_reference_step_reduces_the_tcp_error(ur5e):
    """One resolved-rate step from random configurations moves the TCP towards the goal by ~gain x the error."""
    import jax
    import jax.numpy as jnp

    from ddpg_jax import kinematics
    from ddpg_jax.envs import make_config, task

    cfg = make_config("reach")
    dh = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32), ur5e.dh)
    max_step = jnp.asarray(ur5e.vel_max) * cfg.control_dt
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.uniform(-1.5, 1.5, (64, 6)), jnp.float32)
    tcp, rot = kinematics.tcp_pose(dh, q)
    goal = tcp + jnp.asarray(rng.normal(0, 0.004, (64, 3)), jnp.float32)  # small errors: no clipping
    obs = task.observe(q, jnp.zeros_like(q), tcp, rot, goal, rot, jnp.zeros_like(q), jnp)
    a = cap.reference_action(obs, dh, max_step, gain=0.5, damping=0.01)
    tcp_next, _ = kinematics.tcp_pose(dh, q + a * max_step)
    before = np.linalg.norm(np.asarray(tcp - goal), axis=-1)
    after = np.linalg.norm(np.asarray(tcp_next - goal), axis=-1)
    # away from singular configurations the step is unclipped and linear
    well = (np.asarray(kinematics.manipulability(kinematics.geometric_jacobian(dh, q))) > 0.01) & (np.abs(np.asarray(a)).max(-1) < 1.0)
    assert well.sum() > 32
    assert np.all(after <= before + 1e-6)  # every step, clipped or not, gets closer
    np.testing.assert_allclose(after[well] / before[well], 0.5, atol=0.1)


def test_run_fits_each_size_and_saves(tiny):
    result, out = tiny
    assert result["reference"]["success_rate"] >= 0.75  # central quarter, 8 pairs: the greedy reference reaches them
    assert result["states"] == 8 * 40
    assert [f["hidden"] for f in result["fits"]] == [[16, 16], [64, 64]]
    for f in result["fits"]:
        assert [p["step"] for p in f["curve"]] == [30, 60]
        assert f["loss"] == f["curve"][-1]["loss"] and np.isfinite(f["loss"])
        assert 0.0 <= f["success_rate"] <= 1.0 and f["final_err"] > 0.0
    assert result["fits"][0]["parameters"] == (24 * 16 + 16) + (16 * 16 + 16) + (16 * 6 + 6)
    saved = json.loads(Path(result["path"]).read_text())
    assert Path(result["path"]).parent == out and Path(result["path"]).name.startswith("actor_capacity-test-")
    assert saved["config"]["hidden"] == [[16, 16], [64, 64]] and saved["reference"] == result["reference"]


def test_fit_lowers_the_loss(tiny):
    """60 Adam steps on the reference's labels lower the regression loss of the wider actor below its start."""
    result, _ = tiny
    wide = result["fits"][1]["curve"]
    assert wide[-1]["loss"] < 0.5  # labels in [-1, 1]: an untrained tanh actor's MSE is their mean square (~0.5 here)


def test_joint_features_widen_the_input():
    import jax.numpy as jnp

    obs = jnp.arange(24, dtype=jnp.float32)[None] / 24
    assert cap.joint_feature_fn(False)(obs).shape == (1, 24)
    feats = cap.joint_feature_fn(True)(obs)
    assert feats.shape == (1, 36)
    np.testing.assert_allclose(np.asarray(feats[0, 24:30]), np.sin(np.asarray(obs[0, :6]) * np.pi), rtol=1e-6)


@pytest.mark.parametrize("flags, names", [
    (["--steps=0"], "--steps=0"),
    (["--evals=5", "--steps=4"], "--evals=5"),
    (["--sample-fraction=1.5"], "--sample-fraction=1.5"),
    (["--hidden", "256,0"], "--hidden"),
    (["--hidden", "256,x"], "256,x"),
])
def test_bad_input_exits_2_naming_the_value(flags, names, capsys):
    with pytest.raises(SystemExit) as err:
        cap.parse_args(flags)
    assert err.value.code == 2
    assert names in capsys.readouterr().err
