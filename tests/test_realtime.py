"""The real-time loop: an exported actor drives the C MuJoCo arm paced to the wall clock,
optionally fine-tuned online by a learner thread; offscreen rendering of the recorded run.

One small kinematic training run (tests/_small_run.py's SMALL, one chunk, compiled programs shared
through the persistent cache) is exported in a module fixture, as tests/test_export.py does. The
paced run's report is checked against independent recomputations from its recorded trace: the
deadline count from the cycle times, the tracking error from D-H forward kinematics
(ddpg_jax.model.kinematics) of the recorded joint angles, the reached goals from the recorded distances
and speeds, and the physics by replaying the recorded actions through CpuReachEnv.step.
"""

from __future__ import annotations

import gc
import json
import math
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("torch")

from _small_run import SMALL, load_script  # noqa: E402

from ddpg_jax.deploy import online  # noqa: E402
from ddpg_jax.deploy import realtime as rt
from ddpg_jax.envs import task
from ddpg_jax.envs.cpu import CpuReachEnv  # noqa: E402

PACED_S = 2.0
LEARN_S = 3.0
MAX_CYCLE_WITH_LEARNING_S = 1.0 / 60.0
"""One control period (16.7 ms at 60 Hz). With the learner thread running, nine cycles in ten must
take less (p90; 4.2 ms on a 2-core machine while a compile ran beside the suite). The worst cycle
is the machine's other load preempting the loop (17.2 ms there once), a timing figure that
``benchmarks/realtime_loop.py`` measures in its learning cases and reports as missed deadlines, not a
unit test's."""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.training.loop import train

    out = tmp_path_factory.mktemp("realtime_run") / "run"
    train(TrainConfig.from_fields(**SMALL), out=out, progress=False, max_chunks=1)  # one chunk: learnt weights, a checkpoint
    return out


@pytest.fixture(scope="module")
def actor_path(run_dir, tmp_path_factory):
    from ddpg_jax.deploy.export import export_run

    out = tmp_path_factory.mktemp("realtime_actor") / "actor.pt"
    export_run(run_dir, out)
    return out


@pytest.fixture(scope="module")
def paced(actor_path, tmp_path_factory):
    """A 2-second paced run over a sequence of random goals, and its saved report."""
    switch, gc_enabled = sys.getswitchinterval(), gc.isenabled()
    actor = rt.load_actor(actor_path)
    result = rt.run(actor, rt.RealtimeConfig(duration_s=PACED_S), rt.GoalConfig(mode="random", hold_s=0.1, timeout_s=0.4, seed=3))
    out = tmp_path_factory.mktemp("realtime_report")
    paths = rt.save_report(result, out)
    assert sys.getswitchinterval() == switch and gc.isenabled() == gc_enabled  # process settings restored
    return result, paths


# ------------------------------------------------------------------------------------------------
# The paced run and its report
# ------------------------------------------------------------------------------------------------


def test_paced_run_report(paced):
    result, paths = paced
    report = json.loads(paths["report"].read_text())
    trace = np.load(paths["trace"])
    period = 1.0 / 60.0
    assert report["control_rate_hz"] == pytest.approx(60.0) and float(trace["period"]) == pytest.approx(period)
    n = report["cycles"]
    assert n == round(PACED_S / period) == trace["start"].size
    for key in ("cycle_ms", "inference_ms"):
        s = report[key]
        assert 0 < s["p50"] <= s["p99"] <= s["max"], (key, s)
    cycle = trace["end"] - trace["start"]
    np.testing.assert_allclose([report["cycle_ms"][k] for k in ("p50", "p99")], np.percentile(cycle, [50, 99]) * 1e3, rtol=1e-9)
    assert report["cycle_ms"]["max"] == pytest.approx(cycle.max() * 1e3, rel=1e-9)
    assert np.all(trace["infer"] < cycle)
    # Paced: deadlines one period apart, no cycle starts early, and the run took wall-clock time.
    if report["reanchors"] == 0:
        np.testing.assert_allclose(np.diff(trace["scheduled"]), period, rtol=0, atol=1e-9)
    assert np.all(trace["start"] >= trace["scheduled"])
    assert trace["end"][-1] >= (n - 1) * period
    # Missed deadlines, recomputed: wake-up lateness + the cycle's work beyond one period.
    late = trace["start"] - trace["scheduled"]
    assert report["missed_deadlines"] == int(np.sum(late + cycle > period))
    assert report["missed_fraction"] == pytest.approx(report["missed_deadlines"] / n)
    # The report in memory is the one on disk.
    assert (
        report["cycle_ms"] == pytest.approx(result.report["cycle_ms"]) and report["missed_deadlines"] == result.report["missed_deadlines"]
    )
    assert paths["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and paths["plot"].stat().st_size > 20_000


def test_tracking_error_matches_forward_kinematics(paced):
    import jax

    from ddpg_jax.model import kinematics

    result, paths = paced
    report = json.loads(paths["report"].read_text())
    trace = np.load(paths["trace"])
    dh = result.arm.robot.dh
    tcp, _ = jax.jit(lambda q: kinematics.tcp_pose(dh, q))(trace["qpos"].astype(np.float32))
    dist = np.linalg.norm(np.asarray(tcp, np.float64) - trace["goal_pos"], axis=1)
    np.testing.assert_allclose(trace["dist"], dist, rtol=0, atol=2e-5)  # float32 FK against MuJoCo's site
    te = report["tracking_error_m"]
    assert te["mean"] == pytest.approx(dist.mean(), abs=2e-5) and te["max"] == pytest.approx(dist.max(), abs=2e-5)
    assert te["p50"] == pytest.approx(np.percentile(dist, 50), abs=2e-5) and te["final"] == pytest.approx(dist[-1], abs=2e-5)
    assert te["within_success_radius"] == pytest.approx(np.mean(dist < 0.02), abs=1.5 / dist.size)
    # Goals: a new one at least every 0.4 s (time-out); reached ones recomputed from distance and speed.
    goals = report["goals"]
    assert goals["goals_total"] == len(np.unique(trace["segment"])) >= 4
    cfg = result.arm.env_config
    for ev in goals["per_goal"]:
        in_seg = trace["segment"] == ev["segment"]
        reached = bool(np.any((trace["dist"][in_seg] < cfg.success_radius) & (trace["tcp_speed"][in_seg] < cfg.settle_speed)))
        assert ev["reached"] == reached, ev
        assert ev["min_dist_m"] == pytest.approx(trace["dist"][in_seg].min())
        np.testing.assert_allclose(trace["goal_pos"][in_seg], np.tile(ev["goal"], (int(in_seg.sum()), 1)))
    assert report["goals_reached"] == sum(ev["reached"] for ev in goals["per_goal"])
    assert float(np.max(np.abs(trace["qpos"][-1] - trace["qpos"][0]))) > 0.02  # the arm moved


def test_loop_physics_is_cpu_env_step(paced):
    """Replaying the recorded actions through CpuReachEnv.step gives the recorded joint angles."""
    result, _ = paced
    env = CpuReachEnv(result.arm.robot, result.arm.env.config)
    start = np.asarray(result.report["goals"]["start_q"])
    env.reset_to(start, start)
    qs = []
    for action in result.trace["action"]:
        env.step(action)
        qs.append(env.q)
    np.testing.assert_allclose(np.asarray(qs), result.trace["qpos"], rtol=0, atol=1e-9)


def test_arm_applies_the_metadatas_action_exponent(actor_path):
    """An actor exported with ``action_exponent`` 3: the metadata states the rule and its exponent,
    and RealtimeArm.act lands where CpuReachEnv.step does (the cubic rule, not the linear one);
    metadata whose exponent disagrees with its env_config is refused."""
    import copy

    from ddpg_jax.deploy.export import action_rule

    meta = copy.deepcopy(rt.load_actor(actor_path).metadata)
    assert meta["action"]["exponent"] == 1.0
    meta["env_config"]["action_exponent"] = 3.0
    meta["action"].update(action_rule(task.ReachConfig(**meta["env_config"])))
    assert meta["action"]["exponent"] == 3.0 and "|a|**exponent" in meta["action"]["formula"]
    arm = rt.RealtimeArm(meta)
    env = CpuReachEnv(arm.robot, arm.env.config)
    assert env.config.action_exponent == 3.0
    rng = np.random.default_rng(1)
    q = rng.uniform(arm.q_min, arm.q_max) * 0.5
    env.reset_to(q, q)
    arm.set_state(q, np.zeros(6))
    for _ in range(5):
        action = rng.uniform(-1, 1, 6)
        env.step(action)
        arm.act(action)
        np.testing.assert_allclose(arm.data.qpos, env.q, rtol=0, atol=1e-8)  # the same rule, rounded in another order
    linear = rt.RealtimeArm(rt.load_actor(actor_path).metadata)
    linear.set_state(q, np.zeros(6))
    linear.act(np.full(6, 0.5))
    arm.set_state(q, np.zeros(6))
    arm.act(np.full(6, 0.5))
    assert np.max(np.abs(linear.data.qpos - arm.data.qpos)) > 1e-3  # the two rules differ
    meta["action"]["exponent"] = 2.0
    with pytest.raises(rt.RealtimeError, match="action exponent 2.0 disagrees"):
        rt.RealtimeArm(meta)


def test_observation_equals_cpu_env(actor_path):
    """The observation built from the metadata equals CpuReachEnv's (task.observe) for the same state."""
    import mujoco

    def rotation(axis, angle):
        quat, mat = np.zeros(4), np.zeros(9)
        mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
        mujoco.mju_quat2Mat(mat, quat)
        return mat.reshape(3, 3)

    actor = rt.load_actor(actor_path)
    arm = rt.RealtimeArm(actor.metadata)
    env = CpuReachEnv(arm.robot, arm.env.config)
    rng = np.random.default_rng(0)
    angles = []
    for i in range(400):
        q = rng.uniform(arm.q_min, arm.q_max)
        qdot = rng.uniform(-1, 1, 6) * env.vel_max
        prev = rng.uniform(-1, 1, 6).astype(np.float32)
        env.reset_to(q, rng.uniform(arm.q_min, arm.q_max))
        if i % 4 == 0:  # rotation errors of given angles, down to 0 and up to pi
            angle = [0.0, 1e-9, 1e-4, 0.5, 2.0, 3.1, math.pi - 1e-7][i // 4 % 7]
            env.set_goal(env.goal_pos, rotation(rng.standard_normal(3), angle) @ env.tcp_pose(q)[1])
        want = env.set_state(q, qdot, prev_action=prev)
        arm.set_state(q, qdot)
        got = arm.observe(env.goal_pos, env.goal_rot, prev)
        assert got.dtype == np.float32 and got.shape == (24,)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, err_msg=f"state {i}")
        angles.append(np.linalg.norm(want[15:18]))
    assert max(angles) > 3.0 and min(angles) < 1e-6


def test_a_goal_is_reached_by_the_tasks_success_test(actor_path):
    """GoalPlan counts a goal reached with task.is_success: within the radius and settled, and for a
    pose task also within its orientation tolerance (the angle from RealtimeArm.rot_error, the
    env's rot_err)."""
    import dataclasses

    arm = rt.RealtimeArm(rt.load_actor(actor_path).metadata)
    radius, tol = arm.env_config.success_radius, math.radians(arm.env_config.orientation_tolerance_deg)
    reach = rt.GoalPlan(arm, rt.GoalConfig("fixed", seed=0))
    assert not reach.update(0, 0.1, 2 * radius, 0.0) and not reach.events[-1]["reached"]
    assert not reach.update(1, 0.2, 0.5 * radius, 10.0) and not reach.events[-1]["reached"]  # not settled
    reach.update(2, 0.3, 0.5 * radius, 0.0, rot_err=3.0)  # a reach task ignores the orientation
    assert reach.events[-1]["reached"] and reach.events[-1]["t_reached"] == 0.3
    arm.env_config = dataclasses.replace(arm.env_config, pose_task=True)
    pose = rt.GoalPlan(arm, rt.GoalConfig("fixed", seed=0))
    pose.update(0, 0.1, 0.5 * radius, 0.0, rot_err=2 * tol)
    assert not pose.events[-1]["reached"]
    pose.update(1, 0.2, 0.5 * radius, 0.0, rot_err=0.5 * tol)
    assert pose.events[-1]["reached"] and pose.events[-1]["t_reached"] == 0.2
    env = CpuReachEnv(arm.robot, arm.env.config)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, goal = rng.uniform(arm.q_min, arm.q_max), rng.uniform(arm.q_min, arm.q_max)
        env.reset_to(goal, goal)
        goal_rot = env.tcp_rot.copy()
        env.reset_to(q, goal)
        env.set_goal(env.goal_pos, goal_rot)
        _, _, _, _, info = env.step(np.zeros(6))
        arm.set_state(env.q, env.qdot)
        assert arm.rot_error(goal_rot) == pytest.approx(info["rot_err"], abs=1e-6)


# ------------------------------------------------------------------------------------------------
# Online learning
# ------------------------------------------------------------------------------------------------


def test_learning_thread_consumes_swaps_and_saves(run_dir, actor_path, tmp_path):
    from ddpg_jax.deploy.export import export_run, float32_bound, outside_bound
    from ddpg_jax.runs.rundir import load_policy, read_run_config

    actor = rt.load_actor(actor_path)
    initial = [w.detach().numpy().copy() for w, _ in actor.linears]
    config = online.OnlineConfig(batch_size=32, updates_per_call=2, updates_per_transition=1.0)
    learner = online.OnlineLearner(run_dir, config, out_dir=tmp_path / "finetuned").prepare()
    np.testing.assert_array_equal(learner.published.layers[0][0], initial[0])  # version 0 = the checkpoint = the export
    result = rt.run(actor, rt.RealtimeConfig(duration_s=LEARN_S), rt.GoalConfig(mode="random", hold_s=0.1, timeout_s=0.5), learner=learner)
    report = result.report
    st = report["learning"]
    n = report["cycles"]
    # Every queued entry was consumed and ended a stored transition, except the first one and one per goal change.
    assert st["transitions_received"] == n and st["queue_left"] == 0
    assert st["transitions_stored"] + st["entries_dropped"] + 1 == n
    assert st["entries_dropped"] >= len(np.unique(result.trace["segment"])) - 1
    assert st["error"] is None, st["error"]  # the learning thread's own failure, if any, named
    assert st["updates"] >= 4 * config.updates_per_call and st["updates"] <= n * config.updates_per_transition
    assert st["weight_swaps"] >= 1 and int(result.trace["swap"].sum()) == st["weight_swaps"] and st["error"] is None
    assert any(not np.array_equal(w.detach().numpy(), w0) for (w, _), w0 in zip(actor.linears, initial))  # new weights in use
    # The control loop does not wait for the learner: nine cycles in ten fit one control period.
    assert report["cycle_ms"]["p90"] < MAX_CYCLE_WITH_LEARNING_S * 1e3, report["cycle_ms"]
    assert report["applied"].get("reniced_threads", 0) >= 1
    # The fine-tuned run: a new run directory that load_policy and export_run read.
    saved = learner.save()
    meta = read_run_config(saved)
    assert meta["run_id"] != read_run_config(run_dir)["run_id"] and meta["finetune"]["online_updates"] == st["updates"]
    obs = np.random.default_rng(1).standard_normal((64, 24)).astype(np.float32)
    layers = learner.published.layers
    exact, bound = float32_bound([(w.T, b) for w, b in layers], obs)  # the published weights' actions, to float32 rounding
    assert outside_bound(np.asarray(load_policy(saved)(obs)), exact, bound)[0] <= 1.0
    exported = export_run(saved, tmp_path / "finetuned.pt")
    assert exported.metadata["run"]["run_id"] == meta["run_id"]
    np.testing.assert_array_equal(rt.load_actor(exported.paths.torchscript).linears[0][0].detach().numpy(), layers[0][0])


def test_transition_labels_follow_the_task_rules():
    """Reward, termination and episode bookkeeping of the learner's labeller, with known numbers."""
    from ddpg_jax.envs.task import ReachConfig

    cfg = ReachConfig(horizon=3, timeout_penalty=0.0)
    lab = online.TransitionLabeler(cfg, -np.pi * np.ones(6), np.pi * np.ones(6), reach=1.0, reward_scale=2.0)

    def obs(err, prev):
        o = np.zeros(24, np.float32)
        o[12:15] = [err, 0, 0]
        o[18:24] = prev
        return o

    a = np.full(6, 0.5, np.float32)
    assert lab.feed(obs(0.3, 0), a, 0.0, 0) is None  # the first entry ends nothing
    o0, a0, r, o1, term = lab.feed(obs(0.1, a), a, 0.0, 0)
    assert term == 0.0 and r == pytest.approx(2.0 * (-3.0 * 0.1 - 0.05 * np.linalg.norm(a - 0)))
    _, _, r, _, term = lab.feed(obs(0.01, a), a, 0.01, 0)  # within 2 cm and slow: success, terminal
    assert term == 1.0 and r == pytest.approx(2.0 * (-3.0 * 0.01 + 100.0))
    assert lab.feed(obs(0.01, a), a, 0.0, 0) is None  # the episode is over for this goal
    assert lab.feed(obs(0.5, a), a, 0.0, 1) is None  # a new goal: no transition across the change
    for _ in range(2):
        assert lab.feed(obs(0.5, a), a, 0.0, 1)[4] == 0.0
    assert lab.feed(obs(0.5, a), a, 0.0, 1)[4] == 0.0 and lab.truncated == 1  # t = horizon: truncation (bootstrap)
    assert (lab.successes, lab.terminal, lab.dropped) == (1, 1, 2)


# ------------------------------------------------------------------------------------------------
# Rendering, the script, bad input
# ------------------------------------------------------------------------------------------------


def test_render_video_draws_the_goal(paced, tmp_path):
    from ddpg_jax.evaluate import render

    problem = render.gl_status()
    if problem:
        pytest.skip(problem)
    import imageio_ffmpeg

    result, _ = paced
    q = result.trace["qpos"][::20][:6]
    # A goal outside the arm's reach on the camera's side (azimuth 135 deg): in view, and never
    # hidden behind a link, whatever pose the (barely trained) actor drove the arm into.
    dh = result.arm.robot.dh
    reach = float(np.abs(dh.a).sum() + np.abs(dh.d).sum())
    goal = np.tile([0.78 * reach, -0.78 * reach, 0.3 * reach], (len(q), 1))
    out = render.render_video(result.arm.robot, q, goal, tmp_path / "clip.mp4", fps=10, width=160, height=120, goal_radius=0.08)
    # Decode with the same ffmpeg (close_fds=False: posix_spawn, not a fork of this multithreaded process).
    raw = subprocess.run(
        [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(out), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"],
        capture_output=True,
        check=True,
        close_fds=False,
    ).stdout
    assert len(raw) == len(q) * 120 * 160 * 3  # every frame, at 160 x 120
    frames = np.frombuffer(raw, np.uint8).reshape(len(q), 120, 160, 3)
    green = (frames[..., 1].astype(int) > frames[..., 0] + 60) & (frames[..., 1].astype(int) > frames[..., 2] + 60)
    assert green.sum(axis=(1, 2)).min() > 20  # the goal sphere in every frame
    assert np.abs(frames[0].astype(int) - frames[-1]).sum() > 0  # the arm moved
    with pytest.raises(ValueError, match="qpos has shape"):
        render.render_video(result.arm.robot, q[:, :5], goal, tmp_path / "bad.mp4", fps=10)
    assert not (tmp_path / "bad.mp4").exists()


def test_script_runs_and_refuses_bad_input(actor_path, tmp_path, capsys):
    script = load_script("realtime")
    out = tmp_path / "report"
    rc = script.main(script.Args(actor=actor_path, duration=0.5, mode="circle", radius=0.05, out=out, quiet=True))
    captured = capsys.readouterr()
    text = captured.out
    assert rc == 0 and "missed deadlines" in text and "laps" in text and "tracking error: RMS" in text
    # A reach actor on a moving goal: warned once on stderr, and the report says so.
    assert captured.err.count("warning: the actor was trained for the reach task (fixed goals) and runs mode 'circle'") == 1
    report = json.loads((out / "realtime.json").read_text())
    assert report["goals"]["mode"] == "circle" and report["cycles"] == 30
    assert report["task"]["trained"]["name"] == "reach" and "trained for the reach task" in report["task"]["warning"]
    trace = np.load(out / "realtime_trace.npz")
    dist = trace["dist"]
    te = report["tracking_error_m"]
    assert te["rms"] == pytest.approx(math.sqrt(np.mean(dist**2)), rel=1e-9) and te["p95"] == pytest.approx(
        np.percentile(dist, 95), rel=1e-9
    )
    settled = np.arange(1, 31) * float(trace["period"]) >= te["settling_s"]  # the second half of the 0.5 s run
    assert settled.sum() == 16
    assert te["rms_after_settling"] == pytest.approx(math.sqrt(np.mean(dist[settled] ** 2)), rel=1e-9)
    for args, expect in (
        (dict(actor=tmp_path / "missing.pt"), "no such file"),
        (dict(actor=actor_path, mode="circle", radius=3.0), "no reachable circle"),
        (dict(actor=actor_path, mode="fixed", goal=(5.0, 0.0, 0.0)), "out of reach"),
        (dict(actor=actor_path, duration=-1.0), "--duration -1.0 is not allowed"),
        (dict(actor=actor_path, record=tmp_path / "video.avi"), "must end in .mp4 or .gif"),
        (dict(actor=actor_path, learn=tmp_path), "no config.json"),
    ):
        rc = script.main(script.Args(**{"out": tmp_path / "bad", "quiet": True, **args}))
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith("error:") and expect in err, (args, err)
    assert not (tmp_path / "bad").exists()


def test_task_warnings_follow_the_trained_task(actor_path):
    """A reach actor on moving goals, a track actor on fixed goals or at far another speed: warned; matching tasks: not."""
    from ddpg_jax.deploy.export import task_metadata
    from ddpg_jax.envs import make_config

    reach = rt.load_actor(actor_path).metadata
    assert reach["task"] == task_metadata(make_config("reach"), "reach") and rt.trained_task(reach)["name"] == "reach"
    assert rt.task_warning(reach, rt.GoalConfig(mode="random")) is None and rt.task_warning(reach, rt.GoalConfig(mode="fixed")) is None
    assert "trained for the reach task (fixed goals) and runs mode 'figure8'" in rt.task_warning(reach, rt.GoalConfig(mode="figure8"))
    track = dict(reach, task=task_metadata(make_config("track"), "track"))
    assert rt.trained_task(track)["goal_speed_m_s"] == 0.1
    assert "trained for the track task (goals moving at 0.1 m/s) and runs mode 'random'" in rt.task_warning(
        track, rt.GoalConfig(mode="random")
    )
    for mode in ("circle", "figure8"):
        assert rt.task_warning(track, rt.GoalConfig(mode=mode, speed=0.15)) is None
    assert "runs a circle at 0.5 m/s, outside 0.5 to 2 times" in rt.task_warning(track, rt.GoalConfig(mode="circle", speed=0.5))
    # Exports without the task field: derived from env_config.
    old = {k: v for k, v in track.items() if k != "task"}
    old["env_config"] = dict(reach["env_config"], goal_mode="moving", goal_speed=0.2)
    assert rt.trained_task(old)["name"] == "track" and rt.task_warning(old, rt.GoalConfig(mode="circle", speed=0.2)) is None
    assert rt.trained_task({k: v for k, v in reach.items() if k != "task"})["name"] == "reach"
    with pytest.warns(rt.TaskMismatchWarning, match="runs mode 'circle'"):
        result = rt.run(
            rt.load_actor(actor_path), rt.RealtimeConfig(duration_s=0.1, paced=False), rt.GoalConfig(mode="circle", radius=0.05)
        )
    assert any(n.startswith("task: the actor was trained for the reach task") for n in result.report["notes"])


def test_config_errors_name_the_field():
    with pytest.raises(rt.RealtimeError, match="gc_mode='sometimes' is not allowed: one of .*between-goals") as info:
        rt.RealtimeConfig(gc_mode="sometimes").validate()
    assert info.value.field == "gc_mode"
    with pytest.raises(rt.RealtimeError, match="mode='spiral' is not allowed: one of .*circle"):
        rt.GoalConfig(mode="spiral").validate()
    with pytest.raises(rt.RealtimeError, match="is for mode 'fixed'"):
        rt.GoalConfig(mode="random", goal=(0.3, 0.2, 0.4)).validate()
    with pytest.raises(online.OnlineError, match="batch_size=0 is not allowed: a positive integer"):
        online.OnlineConfig(batch_size=0).validate()


def test_online_replay_sums_n_steps_along_one_chain_only():
    """Chains 0-1-2 (2 terminal) and 3-4; 5 starts after a goal change (its obs is not 4's next_obs)."""
    rep = online.HostReplay(8, obs_size=1, action_size=1)
    o = lambda v: np.array([v], np.float32)  # noqa: E731
    steps = [(0, 1, 0), (1, 2, 0), (2, 3, 1), (10, 11, 0), (11, 12, 0), (20, 21, 0)]  # (obs, next_obs, terminated)
    for k, (a, b, term) in enumerate(steps):
        rep.add(o(a), o(k), float(k + 1), o(b), float(term))
    np.testing.assert_array_equal(rep.continues[:6], [False, True, True, False, True, False])
    gamma = 0.5
    batch = rep.sample(np.random.default_rng(0), 4, 256, n=3, gamma=gamma)
    # Expected per start k: rewards k+1, ... along the chain, cut at the terminal step or the chain's end.
    chain_end = {0: 2, 1: 2, 2: 2, 3: 4, 4: 4, 5: 5}
    for k_obs, k_act, r, d, nxt in zip(*(batch[f].reshape(-1) for f in ("obs", "action", "reward", "discount", "next_obs"))):
        k = int(k_act)
        last = min(k + 2, chain_end[k])
        m = last - k + 1
        assert r == pytest.approx(sum(gamma**i * (k + 1 + i) for i in range(m)))
        assert d == pytest.approx(gamma**m * (1.0 - steps[last][2]))
        assert nxt == steps[last][1] and k_obs == steps[k][0]
    # What the online learner compiles its update for is exactly what sample() returns.
    spec = rep.batch_spec(4, 256)
    assert set(spec) == set(batch)
    assert all((batch[k].shape, batch[k].dtype) == (spec[k].shape, spec[k].dtype) for k in spec)
    one = rep.sample(np.random.default_rng(1), 1, 64, n=1, gamma=gamma)
    np.testing.assert_allclose(one["reward"], one["action"][..., 0] + 1)
    np.testing.assert_allclose(one["discount"], gamma * (1 - one["terminated"]))


# ------------------------------------------------------------------------------------------------
# Why a goal was not reached; the live status line; the training range
# ------------------------------------------------------------------------------------------------


def test_why_a_goal_was_not_reached_names_distance_speed_and_sign_flips():
    """The issue's case: 5 mm from the goal, the TCP at 0.08-0.12 m/s (above the 0.05 m/s settle
    limit) while one joint's action flips sign every cycle; and a reach that parks short."""
    period, n = 1 / 60, 300
    cfg = task.ReachConfig()
    action = np.full((n, 6), 0.2)
    action[:, 4] = 0.3 * (-1.0) ** np.arange(n)
    speed = np.where(np.arange(n) % 2, 0.12, 0.08)
    buzz = rt.why_not_reached(np.full(n, 0.005), speed, action, period, cfg)
    assert buzz["final_dist_m"] == 0.005 and buzz["tcp_speed_m_s"] == pytest.approx(0.10) and buzz["within_radius_fraction"] == 1.0
    assert buzz["sign_flip_fraction"] == [0.0, 0.0, 0.0, 0.0, 1.0, 0.0] and buzz["window_s"] == pytest.approx(1.0)
    assert buzz["why"] == (
        "at the goal (5 mm) but not settled: TCP 0.10 m/s, above the 0.05 m/s settle limit, joint 4's action flipping sign on 100% of cycles"
    )
    parked = rt.why_not_reached(np.linspace(0.2, 0.1, n), np.full(n, 0.01), np.full((n, 6), 0.1), period, cfg)
    assert parked["why"] == "never within 20 mm: closest 100 mm, 100 mm at the end, parked"
    left = rt.why_not_reached(np.r_[np.full(100, 0.01), np.full(200, 0.04)], np.full(n, 0.2), action, period, cfg)
    assert left["why"].startswith("came within 10 mm but left: 40 mm at the end, TCP 0.20 m/s, joint 4's")


def test_live_status_line_fits_its_width_dropping_the_least_needed_figures():
    from ddpg_jax.cli.realtime import status_line

    s = dict(t=1234.5, cycle_p50_ms=0.333, cycle_p99_ms=12.345, cycle_max_ms=123.456, missed=12345, dist_m=1.234,
             goals_reached=12, segment=40, infer_p50_ms=0.271, learn_updates=123456, learn_version=789)  # fmt: skip
    full = status_line(s, 200)
    assert full == (
        "t 1234.5 s | p99 12.345 ms | missed 12345 | dist 1234 mm | goals 12/41 | learn 123456 upd v789 "
        "| p50 0.333 | max 123.456 | infer 0.271 ms"
    )
    for width in (79, 60, 40):
        assert len(status_line(s, width)) <= width
    assert status_line(s, 79).startswith("t 1234.5 s | p99 12.345 ms | missed 12345 | dist 1234 mm | goals 12/41")


def test_goals_outside_the_training_range_are_warned_in_one_line(actor_path):
    import dataclasses

    arm = rt.RealtimeArm(rt.load_actor(actor_path).metadata)
    assert arm.env_config.sample_fraction == 1.0 and rt.GoalPlan(arm, rt.GoalConfig("random", seed=0)).warnings == []
    arm.env_config = dataclasses.replace(arm.env_config, sample_fraction=0.02)  # the central 2%: +-7.2 deg on the UR5e
    lo, hi = task.sample_range(arm.q_min, arm.q_max, arm.env_config)
    plan = rt.GoalPlan(arm, rt.GoalConfig("random", seed=0))
    assert plan.warnings == [] and task.outside_range(plan.q0, arm.q_min, arm.q_max, arm.env_config) == []
    assert np.all((plan.q0 >= lo) & (plan.q0 <= hi))
    far = (1.5, -1.0, 1.0, 0.5, 0.5, 0.5)
    start = rt.GoalPlan(arm, rt.GoalConfig("random", start=far, seed=0)).warnings
    assert start == [
        "--start lies outside the training range (the central 2% of each joint's range): joints [0, 1, 2, 3, 4, 5]; the actor never started there"
    ]
    goal = tuple(float(x) for x in arm.tcp_pose(np.asarray(far))[0])
    warned = rt.GoalPlan(arm, rt.GoalConfig("fixed", goal=goal, seed=0)).warnings
    assert len(warned) == 1 and warned[0].startswith(f"--goal {list(goal)} lies outside the training range (the central 2%")
    near = tuple(float(x) for x in arm.tcp_pose(np.zeros(6))[0])
    assert rt.GoalPlan(arm, rt.GoalConfig("fixed", goal=near, seed=0)).warnings == []
    assert rt.GoalPlan(arm, rt.GoalConfig("random", seed=0)).details["training_range"]["q_high"] == pytest.approx(hi.tolist())


def test_script_says_why_each_goal_timed_out(actor_path, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    script = load_script("realtime")
    out = tmp_path / "report"
    assert script.main(script.Args(actor=actor_path, duration=1.0, mode="random", timeout=0.25, out=out, quiet=True)) == 0
    captured = capsys.readouterr()
    assert "trained on each joint's whole range; random starts and goals are drawn from it" in " ".join(captured.err.split())
    report = json.loads((out / "realtime.json").read_text())
    goals = report["goals"]["per_goal"]
    missed = [g for g in goals if not g["reached"]]
    assert missed and all(g["not_reached"]["why"] for g in missed)
    trace = np.load(out / "realtime_trace.npz")
    first = missed[0]
    mine = trace["segment"] == first["segment"]
    assert first["not_reached"]["final_dist_m"] == pytest.approx(float(trace["dist"][mine][-1]))
    said = " ".join(captured.out.split())
    how = f"timed out after {first['t_end'] - first['t_start']:.1f} s" if first["timed_out"] else "not reached when the run ended"
    assert f"goal {first['segment']} {how}: {first['not_reached']['why']}" in said
    assert all(len(line) <= 80 or "/" in line for line in captured.out.splitlines())
