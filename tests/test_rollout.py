"""Frozen-policy rollout: scripts/rollout.py on a trained run directory and its actor.pt.

One SMALL kinematic run (tests/_small_run.py, the compiled chunk is shared with test_train.py) is
trained by scripts/train.py and exported by scripts/export.py in a module fixture; scripts/rollout.py
rolls out both on C MuJoCo. A hand-made reference-tracking policy, with and without injected
action spikes, checks that jitter is flagged exactly where it was injected.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tyro
from _small_run import SMALL, cli_args, load_script  # noqa: E402  (tests/ is on sys.path)

from ddpg_jax.envs import task
from ddpg_jax.evaluate import diagnostics as D
from ddpg_jax.evaluate import rollout as fr
from ddpg_jax.evaluate.diagnostics import report as D_report
from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.model import kinematics

EPISODES = 3
HORIZON = task.ReachConfig().horizon


def rollout_main(*argv) -> int:
    script = load_script("rollout")
    return script.main(tyro.cli(script.Args, args=[str(a) for a in argv]))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(run_dir, actor.pt) made by the real scripts."""
    pytest.importorskip("torch")
    base = tmp_path_factory.mktemp("rollout")
    run_dir, actor = base / "run", base / "export" / "actor.pt"
    assert load_script("train").main([*cli_args(SMALL), "--out", str(run_dir), "--no-progress"]) == 0
    actor.parent.mkdir()
    export = load_script("export")
    assert export.main(tyro.cli(export.Args, args=[str(run_dir), "--out", str(actor)])) == 0
    return run_dir, actor


@pytest.fixture(scope="module")
def rollouts(trained, tmp_path_factory):
    """The script's rollout of the run directory (one episode plotted) and of the actor (no plots)."""
    run_dir, actor = trained
    base = tmp_path_factory.mktemp("rollouts")
    outs = {"run": base / "run", "actor": base / "actor"}
    assert rollout_main(run_dir, "--out", outs["run"], "--episodes", EPISODES, "--plot-episodes", 1, "--no-progress") == 0
    assert rollout_main(actor, "--out", outs["actor"], "--episodes", EPISODES, "--plot-episodes", 0, "--no-progress") == 0
    loaded = {}
    for kind, out in outs.items():
        arrays, meta = fr.load_npz(out / fr.NPZ_FILE)
        loaded[kind] = {"out": out, "arrays": arrays, "meta": meta, "report": json.loads((out / fr.REPORT_JSON).read_text())}
    return loaded


def _verdicts(report):
    return [(e["verdict"], e["failures"], e["warnings"]) for e in report["episodes"]]


def test_run_dir_and_exported_actor_roll_out_the_same(rollouts):
    a, b = rollouts["run"]["arrays"], rollouts["actor"]["arrays"]
    assert set(a) == set(b) == set(fr.NPZ_KEYS) - {"meta"}
    for key in ("start_q", "goal_q", "start_tcp_pos", "goal_pos", "goal_rot"):  # the same pairs, exactly
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # torch and JAX actions differ by ~1e-7; the closed loop keeps that over 150 steps.
    for key, atol in (("action", 1e-5), ("obs", 1e-5), ("q", 1e-5), ("qdot", 1e-4), ("tcp_pos", 1e-5), ("tcp_rot", 1e-5), ("dist", 1e-5)):
        np.testing.assert_allclose(a[key], b[key], atol=atol, rtol=0, err_msg=key)
    ra, rb = rollouts["run"]["report"], rollouts["actor"]["report"]
    assert _verdicts(ra) == _verdicts(rb)
    assert ra["overall"]["verdict"] == rb["overall"]["verdict"]
    assert ra["rollout"]["seed"] == rb["rollout"]["seed"] == TrainConfig().eval_seed
    assert ra["rollout"]["run_id"] == rb["rollout"]["run_id"] and ra["rollout"]["source_kind"] == "run"
    assert rb["rollout"]["source_kind"] == "torchscript"


def test_npz_holds_what_it_says(rollouts, ur5e):
    a, meta = rollouts["run"]["arrays"], rollouts["run"]["meta"]
    e, t = EPISODES, HORIZON
    shapes = {
        "obs": (e, t, 24), "action": (e, t, 6), "q": (e, t, 6), "qdot": (e, t, 6), "tcp_pos": (e, t, 3),
        "tcp_rot": (e, t, 3, 3), "goal_pos": (e, t, 3), "goal_rot": (e, t, 3, 3), "dist": (e, t), "rot_err": (e, t),
        "tcp_speed": (e, t), "reward": (e, t), "is_success": (e, t), "nonfinite": (e, t), "manipulability": (e, t),
        "cond": (e, t), "start_q": (e, 6), "goal_q": (e, 6), "start_tcp_pos": (e, 3),
    }  # fmt: skip
    assert {k: v.shape for k, v in a.items()} == shapes
    assert meta["keys"] == fr.NPZ_KEYS and meta["robot"] == "ur5e" and meta["env_config"]["terminate_on_success"] is False
    np.testing.assert_allclose(a["dist"], np.linalg.norm(a["tcp_pos"] - a["goal_pos"], axis=-1), rtol=0, atol=1e-12)
    with jax.enable_x64(True):  # one jitted FK call for q, goal_q and start_q
        q_all = np.concatenate([a["q"].reshape(-1, 6), a["goal_q"], a["start_q"]])
        pos_all, rot_all = jax.jit(kinematics.tcp_pose)(ur5e.dh, jnp.asarray(q_all, jnp.float64))
        pos_all, rot_all = np.asarray(pos_all), np.asarray(rot_all)
    pos, rot = pos_all[: e * t].reshape(e, t, 3), rot_all[: e * t].reshape(e, t, 3, 3)
    goal_pos, goal_rot = pos_all[e * t : e * t + e], rot_all[e * t : e * t + e]
    start_pos = pos_all[e * t + e :]
    np.testing.assert_allclose(a["tcp_pos"], pos, atol=1e-9)
    np.testing.assert_allclose(a["tcp_rot"], rot, atol=1e-9)
    np.testing.assert_allclose(a["goal_pos"], np.broadcast_to(goal_pos[:, None], (e, t, 3)), atol=1e-9)
    np.testing.assert_allclose(a["goal_rot"][:, 0], goal_rot, atol=1e-9)
    np.testing.assert_allclose(a["start_tcp_pos"], start_pos, atol=1e-9)
    cos = (np.trace(np.einsum("etij,etkj->etik", a["goal_rot"], a["tcp_rot"]), axis1=-2, axis2=-1) - 1) / 2
    np.testing.assert_allclose(a["rot_err"], np.arccos(np.clip(cos, -1, 1)), atol=1e-6)
    # Row t: obs[t] is the state before action[t]; q[t] the state after it.
    assert np.all(np.abs(a["action"]) <= 1.0)
    np.testing.assert_allclose(a["obs"][:, 1:, :6], a["q"][:, :-1] / math.pi, atol=1e-6)
    np.testing.assert_allclose(a["obs"][:, 0, :6], a["start_q"] / math.pi, atol=1e-6)
    np.testing.assert_array_equal(a["obs"][:, 1:, 18:], a["action"][:, :-1].astype(np.float32))
    assert np.all(a["obs"][:, 0, 18:] == 0)


def test_report_matches_the_npz_and_the_evaluation(rollouts, trained, ur5e):
    a, report = rollouts["run"]["arrays"], rollouts["run"]["report"]
    dist = a["dist"]
    for i, ep in enumerate(report["episodes"]):
        assert ep["index"] == i and ep["name"] == f"episode {i}"
        assert ep["metrics"]["final_err"] == pytest.approx(dist[i, -1], abs=1e-12)
        assert ep["metrics"]["avg_err"] == pytest.approx(dist[i].mean(), abs=1e-12)
        assert ep["metrics"]["min_err"] == pytest.approx(dist[i].min(), abs=1e-12)
        assert ep["evaluation"]["final_rot_err"] == pytest.approx(a["rot_err"][i, -1], abs=1e-12)
        assert ep["metrics"]["success"] == bool(dist[i, -1] < 0.02)
        assert ep["checks"]["jitter"]["max_change"] == pytest.approx(np.abs(np.diff(a["action"][i], axis=0)).sum(1).max())
        assert ep["checks"]["singularity"]["min_manipulability"] == pytest.approx(a["manipulability"][i].min())
    assert report["evaluation"]["final_err"] == pytest.approx(dist[:, -1].mean(), abs=1e-12)
    assert report["evaluation"]["episodes"] == EPISODES

    # The rollout is the evaluation: same pairs as eval_set, same numbers as evaluate_cpu.
    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.runs.rundir import load_policy, read_run_config

    run_dir, _ = trained
    env_cfg = task.ReachConfig(**read_run_config(run_dir)["env"])
    policy = load_policy(run_dir)
    q0, goal_q = fr.start_goal_pairs(ur5e, env_cfg, EPISODES, report["rollout"]["seed"])
    np.testing.assert_array_equal(a["start_q"], q0)
    ev = evaluation.evaluate_cpu(ur5e, env_cfg, lambda o: np.asarray(policy(o)), q0, goal_q)
    np.testing.assert_allclose(dist[:, -1], ev["final_err"], atol=1e-9)
    np.testing.assert_allclose(dist.mean(1), ev["avg_err"], atol=1e-9)

    # Markdown: overall verdict, a row and a section per episode, the remedy of each failure, the plots.
    md = (rollouts["run"]["out"] / fr.REPORT_MD).read_text()
    assert f"**Overall verdict: {report['overall']['verdict']}**" in md
    for i, ep in enumerate(report["episodes"]):
        assert f"### episode {i}: {ep['verdict']}" in md
        assert f"| episode {i} | {ep['verdict']} | {D_report._fmt(ep['metrics']['final_err'])} |" in md
        for name in ep["failures"]:
            assert ep["remedies"][name] in md
    worst = fr.worst_first(report["episodes"])[0]
    plotted = [ep for ep in report["episodes"] if ep.get("plots")]
    assert [ep["index"] for ep in plotted] == [worst]
    pngs = sorted(p.name for p in (rollouts["run"]["out"] / "plots").glob("*.png"))
    assert pngs == sorted([f"episode_{worst:03d}_{n}.png" for n in fr.EPISODE_PLOTS] + [fr.CURVES_PNG])
    for name in pngs:
        assert f"](plots/{name})" in md
        assert (rollouts["run"]["out"] / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Training curves: read from metrics.jsonl (4 rows: too few to decide), none for an actor.pt.
    assert report["curves"]["points"] == 4 and report["curves"]["verdict"] == "undecided"
    assert rollouts["actor"]["report"]["curves"] is None


def test_end_of_training_call_rolls_out_the_run_into_its_folder(rollouts, trained):
    from ddpg_jax.runs.rundir import load_actor_params

    run_dir, _ = trained
    stale = run_dir / fr.RUN_ROLLOUT_DIR / fr.REPORT_MD
    stale.parent.mkdir(exist_ok=True)
    stale.write_text("an older rollout")
    params, _, _ = load_actor_params(run_dir)
    outcome = fr.diagnose_run(run_dir, params=params, episodes=EPISODES, plot_episodes=0)
    assert outcome.out_dir == run_dir / fr.RUN_ROLLOUT_DIR and stale.read_text() != "an older rollout"
    arrays, _ = fr.load_npz(outcome.paths["npz"])
    for key, value in rollouts["run"]["arrays"].items():
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)
    assert _verdicts(outcome.report) == _verdicts(rollouts["run"]["report"])
    assert outcome.report["rollout"]["checkpoint_step"] == "in memory"
    # The run's own training-curve plot is linked, not drawn again.
    assert outcome.report["plots"] == [str(run_dir / "plots" / fr.CURVES_PNG)] and not (outcome.out_dir / "plots").exists()


# ------------------------------------------------------------------------------------------------
# Injected jitter on a smooth policy
# ------------------------------------------------------------------------------------------------

GOAL_Q = np.array([[0.3, -1.2, 1.0, -1.4, -1.5, 0.2], [-0.6, -1.8, 1.6, -0.9, 1.2, -0.4]])
START_Q = GOAL_Q + np.array([[0.5, -0.4, 0.45, 0.3, -0.5, 0.6], [-0.4, 0.3, -0.5, 0.4, 0.3, -0.5]])
SPIKES = {40: (2, 0.4), 100: (0, 0.4)}  # call index -> (joint, added action)


def tracking_policy(robot, config, reach_steps=90, gain=0.1):
    """Follows a minimum-jerk joint path from START_Q to GOAL_Q: feed-forward plus weak feedback."""
    max_step = task.max_step(robot.vel_max, config)
    calls = [0]

    def profile(x):
        x = min(max(x, 0.0), 1.0)
        return 10 * x**3 - 15 * x**4 + 6 * x**5

    def policy(obs):
        q = obs[:, :6].astype(np.float64) * math.pi
        s0, s1 = profile(calls[0] / reach_steps), profile((calls[0] + 1) / reach_steps)
        calls[0] += 1
        reference = START_Q + s1 * (GOAL_Q - START_Q)
        return np.clip(((s1 - s0) * (GOAL_Q - START_Q) + gain * (reference - q)) / max_step, -1.0, 1.0)

    return policy


def with_spikes(policy, spikes):
    """``policy`` plus a one-step action spike at the given calls (out at t, back at t + 1)."""
    calls = [0]

    def jittery(obs):
        action = policy(obs)
        if calls[0] in spikes:
            joint, size = spikes[calls[0]]
            action[:, joint] += size
        calls[0] += 1
        return action

    return jittery


def test_injected_jitter_is_flagged_at_its_steps_and_the_smooth_policy_is_not(ur5e, tmp_path):
    config = task.ReachConfig()
    results = {}
    for name, policy in (("smooth", tracking_policy(ur5e, config)), ("jittery", with_spikes(tracking_policy(ur5e, config), SPIKES))):
        record = fr.rollout(ur5e, config, policy, START_Q, GOAL_Q)
        results[name] = (record, fr.analyze_rollout(record, ur5e, D.DiagnosticsConfig()))
    for ep in results["smooth"][1]:
        j = ep["checks"]["jitter"]
        assert ep["verdict"] == D.VERDICT_OK and ep["failures"] == [] and ep["metrics"]["success"]
        assert not j["flagged"] and j["steps"] == [] and j["abrupt_steps"] == []
        assert j["max_change"] < 0.5 * j["threshold"]
    for ep in results["jittery"][1]:
        j = ep["checks"]["jitter"]
        assert ep["verdict"] == D.VERDICT_FLAWED and ep["failures"] == ["jitter"]
        assert j["steps"] == [40, 41, 100, 101] and j["abrupt_steps"] == []
        assert [e["joints"] for e in j["events"]] == [[2], [2], [0], [0]]
        assert [e["kind"] for e in j["events"]] == ["spike"] * 4
        assert ep["remedies"] == {"jitter": D.REMEDIES["jitter"]}
    record = results["jittery"][0]
    np.testing.assert_allclose(np.diff(record["action"][:, 39:42, 2], axis=1), [[0.4, -0.4]] * 2, atol=0.03)
    paths = D.write_report({"episodes": results["jittery"][1]}, tmp_path)
    assert "jitter at steps 40 (joints [2], spike), 41 (joints [2], spike), 100 (joints [0], spike)" in paths["markdown"].read_text()


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------


def test_bad_input_exits_2_before_any_work_and_keeps_the_report(rollouts, trained, tmp_path, capsys):
    run_dir, actor = trained
    out = rollouts["run"]["out"]
    before = {p: p.read_bytes() for p in (out / fr.REPORT_MD, out / fr.REPORT_JSON, out / fr.NPZ_FILE)}
    fresh = tmp_path / "fresh"
    no_run = tmp_path / "not_a_run"
    no_run.mkdir()
    cases = [
        ([run_dir, "--out", out], "already holds a rollout"),
        ([actor, "--out", out, "--episodes", 1], "--overwrite"),
        ([tmp_path / "missing", "--out", fresh], "does not exist"),
        ([no_run, "--out", fresh], "not a training run directory"),
        ([actor.with_suffix(".pt2"), "--out", fresh], "TorchScript"),
        ([actor.with_suffix(".json"), "--out", fresh], "neither a run directory nor an exported actor"),
        ([run_dir, "--out", fresh, "--episodes", 0], "episodes=0"),
        ([run_dir, "--out", fresh, "--seed", -1], "seed=-1"),
        ([run_dir, "--out", fresh, "--step", 99], "no checkpoint 99; saved steps: [4]"),
        ([actor, "--out", fresh, "--step", 4], "--step is for run directories"),
        ([run_dir, "--out", fresh, "--jitter-factor", -1], "DiagnosticsConfig.jitter_factor=-1"),
        ([run_dir, "--out", fresh, "--video", tmp_path / "rollout.avi"], ".mp4"),
        ([run_dir, "--out", tmp_path / "no" / "such" / "folder"], "parent folder"),
    ]
    for argv, message in cases:
        assert rollout_main(*argv, "--no-progress") == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err, (argv, err)
    assert not fresh.exists()
    assert {p: p.read_bytes() for p in before} == before


def test_video_is_refused_without_gl_and_renders_the_rollout_through_render(rollouts, trained, tmp_path, monkeypatch, capsys):
    """--video calls ddpg_jax.evaluate.render exactly as documented. A real software-GL render of one episode
    took ~37 s on this machine, so render_video itself is stood in for here (render.py has its own
    tests); gl_status's answer decides, before any work, whether the rollout runs."""
    render = pytest.importorskip("ddpg_jax.evaluate.render")
    run_dir, _ = trained
    out, video = tmp_path / "out", tmp_path / "rollout.mp4"
    calls = []

    def render_video(robot, qpos, goal_pos, out_path, fps, width=640, height=480):
        calls.append((robot.name, np.array(qpos), np.array(goal_pos), Path(out_path), fps, width, height))
        Path(out_path).write_bytes(b"frames")
        return Path(out_path)

    monkeypatch.setattr(render, "render_video", render_video)
    monkeypatch.setattr(render, "gl_status", lambda: "no OpenGL backend worked (test)")
    argv = [run_dir, "--out", out, "--episodes", EPISODES, "--plot-episodes", 0, "--video", video, "--no-progress"]
    assert rollout_main(*argv, "--video-episodes", 1) == 2
    err = capsys.readouterr().err
    assert "--video: offscreen rendering is not available here (no OpenGL backend worked (test))" in err
    assert not out.exists() and not video.exists() and calls == []

    monkeypatch.setattr(render, "gl_status", lambda: None)
    assert rollout_main(*argv, "--video-episodes", 1) == 0
    worst = fr.worst_first(rollouts["run"]["report"]["episodes"])[0]
    a = rollouts["run"]["arrays"]
    [(name, qpos, goal_pos, path, fps, width, height)] = calls
    assert (name, path, width, height) == ("ur5e", video, 640, 480) and fps == pytest.approx(60.0)
    np.testing.assert_array_equal(qpos, np.concatenate([a["start_q"][worst][None], a["q"][worst]]))
    np.testing.assert_array_equal(goal_pos, np.concatenate([a["goal_pos"][worst][:1], a["goal_pos"][worst]]))
    report = json.loads((out / fr.REPORT_JSON).read_text())
    assert report["rollout"]["video"] == str(video) and report["rollout"]["video_episodes"] == [worst]
