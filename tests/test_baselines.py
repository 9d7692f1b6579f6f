"""The benchmarks' baselines (the document's design, classical IK), compare.py and run_all.py, on the CPU.

Tiny sizes throughout: the document baseline trains 300 transitions, the IK plans 4 pairs, and
compare.py runs once end to end (ddpg_jax in tests/_small_run.py's SMALL shape on the kinematic
backend, so its chunk program is the one test_trainer.py / test_train.py compile) into a module tmp
dir; run_all.py is tested in pieces (its step runner on real subprocesses, its summary on the
compare run's JSON). No MJX program is compiled here.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

from _small_run import SMALL  # noqa: E402  (tests/ is on sys.path)

from benchmarks import baseline_document as bd  # noqa: E402
from benchmarks import baseline_ik as bik  # noqa: E402
from benchmarks import compare, run_all  # noqa: E402

N_PAIRS = 4  # every IK solve here has this batch shape (compiled once)
RESTARTS = 4
TINY_BASELINE = dict(total_steps=300, batch_size=64, warmup_steps=100, eval_every=150, eval_episodes=N_PAIRS, device="cpu", torch_threads=1)


@pytest.fixture(scope="module")
def robot():
    from ddpg_jax.model.robot import load_robot

    return load_robot("ur5e")


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


@pytest.fixture(scope="module")
def baseline_run(out_dir):
    """The document baseline's command line: 300 transitions, evaluations at 150 and 300, saved as a 'long' run."""
    args = [f"--{k.replace('_', '-')}={v}" for k, v in TINY_BASELINE.items()] + [
        f"--final-eval-episodes={N_PAIRS}",
        "--tag=long",
        "--note=test",
        f"--out-dir={out_dir}",
    ]
    t0 = time.perf_counter()
    result = bd.main(args)
    result["seconds"] = time.perf_counter() - t0
    return result


# ------------------------------------------------------------------------------------ the document baseline
def test_defaults_are_the_documents_table_and_preset():
    from ddpg_jax.learn.config import preset_config

    c, doc = bd.BaselineConfig(), preset_config("document")
    assert (c.actor_lr, c.critic_lr, c.gamma, c.tau, c.batch_size, c.buffer_size) == (1e-4, 1e-3, 0.99, 0.005, 256, 1_000_000)
    for f in (
        "actor_lr",
        "critic_lr",
        "gamma",
        "tau",
        "batch_size",
        "buffer_size",
        "noise_start",
        "noise_end",
        "noise_decay_fraction",
        "warmup_steps",
        "timeout_penalty",
        "sample_fraction",
        "eval_seed",
    ):
        assert getattr(c, f) == doc.get(f), f
    # --preset document: a critic update every 1 / updates_per_step env steps, the actor every policy_delay of those.
    assert c.critic_every == round(1 / doc.updates_per_step) == 2
    assert c.actor_every == c.critic_every * doc.learner.policy_delay == 4
    assert c.noise_end < 0.05 <= 0.1 <= c.noise_start <= 0.3
    env = c.env_config()  # the document's reward: -3 dist - 0.05 |a - a_prev|, +100 on success, -50 at time-out
    assert (env.w_distance, env.w_action_change, env.success_bonus, env.timeout_penalty) == (3.0, 0.05, 100.0, 50.0)
    assert (env.physics_dt, env.decimation, env.terminate_on_success) == (1 / 240, 4, True)


def test_networks_are_the_documents():
    actor, critic = bd.Actor(24, 6, 1.0), bd.Critic(24, 6)
    layers = [(type(m).__name__, getattr(m, "in_features", None), getattr(m, "out_features", None)) for m in actor.net]
    assert layers == [
        ("Linear", 24, 256),
        ("ReLU", None, None),
        ("Linear", 256, 256),
        ("ReLU", None, None),
        ("Linear", 256, 6),
        ("Tanh", None, None),
    ]
    assert [(m.in_features, m.out_features) for m in (critic.fc1, critic.fc2, critic.fc3)] == [(30, 256), (256, 256), (256, 1)]
    import torch

    with torch.no_grad():
        out = actor(torch.randn(5, 24) * 100)
    assert out.shape == (5, 6) and float(out.abs().max()) <= 1.0
    assert critic(torch.randn(5, 24), torch.randn(5, 6)).shape == (5, 1)


def test_replay_is_a_deque_sampled_without_replacement():
    rb = bd.ReplayBuffer(capacity=5, seed=0)
    assert isinstance(rb.buffer, collections.deque) and rb.buffer.maxlen == 5
    for i in range(8):
        rb.push(np.full(24, i, np.float32), np.full(6, -i, np.float64), float(i), np.full(24, i + 1, np.float32), i % 2 == 1)
    assert len(rb) == 5
    assert [int(x[0][0]) for x in rb.buffer] == [3, 4, 5, 6, 7]  # the oldest three went first
    assert [x[4] for x in rb.buffer] == [1.0, 0.0, 1.0, 0.0, 1.0] and all(type(x[4]) is float for x in rb.buffer)
    s, a, r, s2, d = rb.sample(5)
    assert [tuple(t.shape) for t in (s, a, r, s2, d)] == [(5, 24), (5, 6), (5, 1), (5, 24), (5, 1)]
    assert all(str(t.dtype) == "torch.float32" for t in (s, a, r, s2, d))
    rows = sorted(int(v) for v in r[:, 0])
    assert rows == [3, 4, 5, 6, 7]  # all five, each once
    assert np.array_equal(s2[:, 0].numpy(), s[:, 0].numpy() + 1) and np.array_equal(
        d[:, 0].numpy(), (s[:, 0].numpy() % 2 == 1).astype(np.float32)
    )
    with pytest.raises(ValueError):
        rb.sample(6)


def test_soft_update_with_the_actor_update():
    import torch

    torch.manual_seed(0)
    agent = bd.DDPGAgent(24, 6, 1.0, bd.BaselineConfig(), torch.device("cpu"))
    with torch.no_grad():  # targets apart from the online nets, so the blend is visible
        for p in list(agent.target_actor.parameters()) + list(agent.target_critic.parameters()):
            p.add_(1.0)
    old_t = [p.detach().clone() for p in agent.target_actor.parameters()]
    old_tc = [p.detach().clone() for p in agent.target_critic.parameters()]
    old_critic = [p.detach().clone() for p in agent.critic.parameters()]
    batch = (torch.randn(16, 24), torch.rand(16, 6) * 2 - 1, torch.randn(16, 1), torch.randn(16, 24), torch.zeros(16, 1))
    agent.update_critic(batch)
    assert [torch.equal(a, b) for a, b in zip(old_t, agent.target_actor.parameters())] == [True] * len(old_t)  # critic only: targets stay
    assert not all(torch.equal(a, b) for a, b in zip(old_critic, agent.critic.parameters()))
    agent.update_actor(batch)
    tau = agent.tau
    for t0, t1, p in zip(old_t, agent.target_actor.parameters(), agent.actor.parameters()):
        assert torch.allclose(t1, (1 - tau) * t0 + tau * p, atol=1e-6)
    for t0, t1, p in zip(old_tc, agent.target_critic.parameters(), agent.critic.parameters()):
        assert torch.allclose(t1, (1 - tau) * t0 + tau * p, atol=1e-6)
    assert (agent.critic_updates, agent.actor_updates) == (1, 1)


def test_trains_with_the_documents_schedule(baseline_run, out_dir):
    r = baseline_run
    assert r["transitions"] == 300 and r["stop_reason"] == "total_steps"
    # Updates from env step 101 on (warm-up 100, buffer >= 64): critic on even steps, actor on multiples of 4.
    assert r["critic_updates"] == sum(1 for t in range(101, 301) if t % 2 == 0) == 100
    assert r["actor_updates"] == sum(1 for t in range(101, 301) if t % 4 == 0) == 50
    assert [p["transitions"] for p in r["curve"]] == [150, 300]
    assert [(p["critic_updates"], p["actor_updates"]) for p in r["curve"]] == [(25, 12), (100, 50)]
    assert r["transitions_per_s"] > 0 and math.isclose(r["transitions_per_s"], 300 / r["train_s"])
    split = sum(r["seconds_per_transition"].values()) * 300
    assert 0.5 * r["train_s"] < split <= r["train_s"] * 1.0001
    assert r["episodes"] == 2 and r["config"]["total_steps"] == 300  # 150-step time-outs (terminal with -50)
    assert r["final_eval"]["episodes"] == N_PAIRS and all(p["eval_s"] > 0 for p in r["curve"])
    saved = json.loads(Path(r["path"]).read_text())
    assert saved["device"]["torch_device"] == "cpu" and saved["device"]["torch_threads"] == 1 and saved["note"] == "test"
    assert Path(r["path"]).name.startswith("baseline_document_long-cpu-") and saved["curve"] == json.loads(json.dumps(r["curve"]))


def test_bad_input_exits_2_naming_the_value(capsys):
    for args, word in (
        (["--batch-size", "0"], "--batch-size=0"),
        (["--task", "fly"], "--task='fly'"),
        (["--noise-end", "0.5"], "--noise-end=0.5"),
        (["--tag", "Bad Tag"], "--tag='Bad Tag'"),
    ):
        with pytest.raises(SystemExit) as e:
            bd.parse_args(args)
        assert e.value.code == 2
        assert word in capsys.readouterr().err


def _flax_actor_with_signal(seed=0):
    """A default-architecture Flax actor whose output layer is scaled so its actions are far from zero."""
    import jax
    import jax.numpy as jnp

    from ddpg_jax.learn.networks import Actor

    params = Actor().init(jax.random.PRNGKey(seed), jnp.zeros((1, 24)))["params"]
    return {**params, "Dense_2": {"kernel": params["Dense_2"]["kernel"] * 300.0, "bias": params["Dense_2"]["bias"]}}


def test_evaluation_matches_ddpg_jax_cpu_evaluator(robot):
    """The same policy (Flax weights copied into the baseline's torch Actor) scores the same on the same pairs."""
    import torch

    from ddpg_jax.learn.config import preset_config
    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.training.loop import final_evaluation

    trainer = Trainer(preset_config("document", backend="kinematic", num_envs=8, total_steps=8))
    params = _flax_actor_with_signal()
    cfg = bd.BaselineConfig()
    assert cfg.env_config() == trainer.env_config
    agent = bd.DDPGAgent(24, 6, 1.0, cfg, torch.device("cpu"))
    with torch.no_grad():
        linears = [m for m in agent.actor.net if isinstance(m, torch.nn.Linear)]
        for lin, name in zip(linears, ("Dense_0", "Dense_1", "Dense_2")):
            lin.weight.copy_(torch.from_numpy(np.asarray(params[name]["kernel"]).T.copy()))
            lin.bias.copy_(torch.from_numpy(np.array(params[name]["bias"])))
    ours = bd.evaluate_policy(robot, cfg.env_config(), agent.act_batch, *bik.eval_pairs(robot, cfg.env_config(), N_PAIRS, cfg.eval_seed))
    ref = final_evaluation(trainer, params, N_PAIRS, cfg.eval_seed, backend="cpu")
    assert ours["episodes"] == ref["episodes"] == N_PAIRS
    assert ours["jitter"] > 0.05  # the policy moves: the comparison is not between two idle arms
    # torch's and XLA's float32 matmuls differ by ~1e-7 and 150 closed-loop steps amplify that a little.
    for k in ("success_rate", "final_err", "avg_err", "jitter", "first_reach_step", "hold_fraction"):
        assert math.isclose(ours[k], ref[k], rel_tol=2e-3, abs_tol=1e-5), (k, ours[k], ref[k])


# ------------------------------------------------------------------------------------ IK baseline
def test_interpolation_stays_within_the_velocity_limits():
    q0 = np.array([[0.0, 0.5, -1.0, 0.0, 2.0, 0.0], [0.1] * 6])
    q1 = np.array([[1.0, -0.5, 0.0, 0.3, 2.0, -2.0], [0.1] * 6])
    step = np.full(6, 0.05)
    for profile, peak in (("linear", 1.0), ("cubic", 1.5)):
        w, k = bik.interpolate(q0, q1, step, profile, 0.5)
        assert np.allclose(w[:, 0], q0) and np.allclose(w[:, -1], q1)
        assert np.all(np.abs(np.diff(w, axis=1)) <= 0.5 * step + 1e-12)
        assert k[0] == math.ceil(2.0 / 0.025 * peak) and k[1] == 1  # the slowest joint (2 rad) sets the duration
    w, _ = bik.interpolate(q0, q1, step, "cubic", 1.0)
    wl, _ = bik.interpolate(q0, q1, step, "linear", 1.0)
    assert np.abs(w[0, 1] - w[0, 0]).max() < np.abs(wl[0, 1] - wl[0, 0]).max() / 10  # cubic starts at rest


def test_nearest_turn_keeps_the_pose_and_the_limits():
    q = np.array([5.0, -5.0, 0.5, 6.0])
    ref = np.array([-1.0, 1.0, 0.0, 0.0])
    lo, hi = np.full(4, -2 * math.pi), np.full(4, 2 * math.pi)
    out = bik.nearest_turn(q, ref, lo, hi, np)
    assert np.allclose(out, [5.0 - 2 * math.pi, -5.0 + 2 * math.pi, 0.5, 6.0 - 2 * math.pi])
    assert np.allclose(np.cos(out), np.cos(q)) and np.allclose(np.sin(out), np.sin(q))
    assert np.allclose(bik.nearest_turn(q, ref, np.full(4, -0.1), np.full(4, 0.1), np), q)  # no turn fits: unchanged


@pytest.fixture(scope="module")
def ik_reach(robot):
    from ddpg_jax.envs import make_config

    cfg = make_config("reach")
    q0, goal_q = bik.eval_pairs(robot, cfg, N_PAIRS, 12345)
    return cfg, q0, goal_q, bik.run(robot, cfg, q0, goal_q, bik.IKConfig(restarts=RESTARTS))


def test_ik_reaches_fixed_goals(robot, ik_reach):
    from ddpg_jax.envs.cpu import CpuReachEnv

    cfg, q0, goal_q, r = ik_reach
    pe = r["per_episode"]
    assert r["episodes"] == N_PAIRS and r["success_rate"] == 1.0 and np.all(pe["final_err"] < cfg.success_radius)
    env = CpuReachEnv(robot, cfg)
    for q_start, g, sol in zip(q0, goal_q, pe["ik_solution"]):  # the IK solution against MuJoCo's forward kinematics
        assert np.linalg.norm(env.tcp_pose(sol)[0] - env.tcp_pose(g)[0]) < 1e-3
        assert np.all(np.abs(sol - q_start) <= math.pi + 1e-5)  # the nearest turn of every joint
        assert np.all((sol >= robot.q_min) & (sol <= robot.q_max))
    assert r["ik_converged_fraction"] == 1.0 and r["ik_pos_err_mean_m"] < 1e-3


def test_ik_metrics_are_consistent(robot, ik_reach):
    cfg, q0, goal_q, r = ik_reach
    pe = r["per_episode"]
    first = pe["first_reach_step"]
    assert np.all(first < cfg.horizon) and r["reached_fraction"] == 1.0
    assert math.isclose(r["time_to_goal_s_mean"], float(np.mean((first + 1) * cfg.control_dt)), rel_tol=1e-9)
    # No path is shorter than the straight line from the start TCP to the goal (less the 2 cm radius).
    from ddpg_jax.envs.cpu import CpuReachEnv

    env = CpuReachEnv(robot, cfg)
    straight = np.array([np.linalg.norm(env.tcp_pose(a)[0] - env.tcp_pose(b)[0]) for a, b in zip(q0, goal_q)])
    assert np.all(pe["tcp_path_length"] >= straight - cfg.success_radius)
    assert np.all(pe["joint_path_length"] >= np.linalg.norm(pe["ik_solution"] - q0, axis=-1) - 0.05)
    # The interpolation's duration is a lower bound on reaching (the servo cannot lead its target by much).
    assert r["time_to_goal_s_mean"] >= 0.5 * r["planned_duration_s_mean"]
    assert np.all(pe["hold_fraction"] > 0.9) and r["jitter"] < 1.0
    assert r["plan_s"] > 0 and r["compile_s"] > 0 and math.isclose(r["plan_ms_per_arm"], r["plan_s"] * 1e3 / N_PAIRS)


def test_ik_moving_goals_resolve_every_step(robot):
    from ddpg_jax.envs import make_config
    from ddpg_jax.evaluate import evaluation

    cfg = make_config("track")
    q0, goal_q = bik.eval_pairs(robot, cfg, N_PAIRS, 12345)
    paths = bik.eval_paths(robot, cfg, N_PAIRS, 12345)
    r = bik.run(robot, cfg, q0, goal_q, bik.IKConfig(restarts=RESTARTS), paths=paths)
    assert r["goal_mode"] == "moving" and r["goal_speed"] == 0.1 and r["horizon"] == evaluation.TRACK_EVAL_HORIZON == 300
    batched, single = r["solve_per_step_batched"], r["solve_per_step_single_arm"]
    assert batched["calls"] == single["calls"] == r["horizon"] - 1  # every control step after the planning one
    assert 0 < single["median_ms"] <= single["p99_ms"] <= single["max_ms"]
    assert math.isclose(r["solve_per_step_per_arm_ms"], batched["median_ms"] / N_PAIRS)
    assert r["single_arm_fits_control_period"] == (single["p99_ms"] < 1e3 * cfg.control_dt)
    assert r["track_pos_err_mean_m"] < 0.05 and r["reached_fraction"] > 0  # the solves follow the goal
    # The track figures: over the last 100 of 300 steps the re-solving planner stays within a few mm of the goal.
    pe = r["per_episode"]
    assert pe["track_rms"].shape == (N_PAIRS,) and np.all(pe["track_p95"] >= 0)
    assert r["track_rms"] < 0.01 and r["track_success_rate"] == 1.0  # measured: 2.2 mm RMS at 0.1 m/s


def test_ik_pose_figures_need_both_tolerances(robot):
    from ddpg_jax.envs import make_config

    cfg = make_config("pose")
    q0, goal_q = bik.eval_pairs(robot, cfg, N_PAIRS, 12345)
    r = bik.run(robot, cfg, q0, goal_q, bik.IKConfig(restarts=RESTARTS))
    pe = r["per_episode"]
    expected = (pe["final_err"] < cfg.success_radius) & (pe["final_rot_err_deg"] < cfg.orientation_tolerance_deg)
    np.testing.assert_array_equal(pe["pose_success"] > 0, expected)
    assert r["pose_success_rate"] == 1.0 and r["final_rot_err_median_deg"] < 1.0 and r["final_err_median"] < 0.005


# ------------------------------------------------------------------------------------ compare.py
@pytest.fixture(scope="module")
def compared(out_dir, baseline_run):
    overrides = {k: (list(v) if isinstance(v, tuple) else v) for k, v in SMALL.items() if k not in ("num_envs", "backend")}
    args = [
        "--num-envs",
        "8",
        "--backend",
        "kinematic",
        "--budget-s",
        "120",
        "--eval-every",
        "2",
        "--eval-episodes",
        str(SMALL["eval_episodes"]),
        "--ddpg-overrides",
        json.dumps(overrides),
        "--baseline-budget-s",
        "60",
        "--baseline-eval-every",
        "100",
        "--baseline-eval-episodes",
        str(N_PAIRS),
        "--baseline-overrides",
        json.dumps({**{k: v for k, v in TINY_BASELINE.items() if k not in ("eval_every", "eval_episodes", "device")}, "total_steps": 200}),
        "--baseline-device",
        "cpu",
        "--baseline-curve",
        baseline_run["path"],
        "--final-eval-episodes",
        str(N_PAIRS),
        "--ik-restarts",
        str(RESTARTS),
        "--out-dir",
        str(out_dir),
    ]
    return compare.main(args)


def test_compare_runs_end_to_end(compared):
    s = compared["summary"]
    ddpg, base = compared["ddpg_jax"], compared["baseline"]
    assert ddpg["config"]["num_envs"] == 8 and ddpg["chunks"] == 4 and ddpg["transitions"] == 4 * 80 * 8
    assert [p["chunk"] for p in ddpg["curve"]] == [2, 4] and ddpg["rate_from_chunks"] == 3
    assert base["transitions"] == 200 and base["critic_updates"] == 50 and base["actor_updates"] == 25
    r = s["transitions_per_s"]
    assert r["ddpg_jax"] > 0 and r["baseline"] > 0 and math.isclose(r["ratio"], r["ddpg_jax"] / r["baseline"])
    assert set(s["final"]) == {
        "ddpg_jax",
        "document baseline (this run)",
        f"document baseline (long run, {N_PAIRS} pairs)",
        "IK + interpolation",
    }
    for name in ("ddpg_jax", "document baseline (this run)", "IK + interpolation"):
        assert s["final"][name]["episodes"] == N_PAIRS
    assert s["final"]["IK + interpolation"]["success_rate"] == 1.0
    assert Path(compared["path"]).is_file() and Path(compared["png"]).stat().st_size > 10_000


def test_compare_reports_not_reached_honestly(compared, baseline_run):
    t = compared["summary"]["to_target"]
    assert t["ddpg_jax"]["reached"] is False and t["wall_clock_ratio"] is None and "did not reach" in t["note"]
    long = t["baseline_long_run"]
    assert long["reached"] is False and long["transitions"] == 300 and "not reached within 300 transitions" in long["note"]
    rate_here = compared["summary"]["transitions_per_s"]["baseline"]
    assert math.isclose(long["derived_train_s"], 300 / rate_here) and "derived" in long["source"]
    assert long["train_s"] == baseline_run["train_s"]


def test_to_target_reads_a_reached_curve():
    curve = [
        {"transitions": n, "train_s": n / 100, "success_rate": s, "final_err": 0.1} for n, s in ((1000, 0.2), (2000, 0.96), (3000, 0.99))
    ]
    out = compare.to_target({"curve": curve, "transitions": 3000, "train_s": 30.0}, 0.95, rate_here=400.0, source="x")
    assert out["reached"] and out["transitions"] == 2000 and out["train_s"] == 20.0 and out["derived_train_s"] == 5.0
    ddpg = {"curve": [{"transitions": 10_000, "train_s": 0.05, "success_rate": 0.97, "final_err": 0.01}], "transitions_per_s": 2e5}
    base = {"curve": curve, "transitions": 3000, "train_s": 30.0, "transitions_per_s": 100.0}
    s = compare.summarize_comparison(ddpg, base, None, {}, None, 0.95)
    assert s["to_target"]["wall_clock_ratio"] == pytest.approx(20.0 / 0.05) and s["to_target"]["transitions_ratio"] == pytest.approx(0.2)
    assert s["transitions_per_s"]["ratio"] == pytest.approx(2000.0)


def test_compare_bad_input_exits_2(capsys):
    for args, word in (
        (["--num-envs", "0"], "--num-envs=0"),
        (["--ddpg-overrides", "[1]"], "JSON object"),
        (["--ddpg-overrides", '{"nope": 1}'], "nope"),
        (["--baseline-curve", "/no/such.json"], "no such file"),
    ):
        with pytest.raises(SystemExit) as e:
            compare.parse_args(args)
        assert e.value.code == 2 and word in capsys.readouterr().err


# ------------------------------------------------------------------------------------ run_all.py
def test_run_all_plan_and_commands(tmp_path):
    args = run_all.parse_args(
        ["--tiny", "--skip", "env_throughput", "--extra", "compare=--budget-s 5 --target 0.5", "--out-dir", str(tmp_path)]
    )
    names = [s.name for s in run_all.plan(args)]
    assert names == ["train_throughput", "inference_latency", "compare", "realtime_loop", "multidevice"]
    cmd = run_all.command(next(s for s in run_all.STEPS if s.name == "compare"), args)
    assert cmd[1].endswith("benchmarks/compare.py") and "--backend" in cmd and cmd[-4:] == ["--budget-s", "5", "--target", "0.5"]
    assert cmd[cmd.index("--out-dir") + 1] == str(tmp_path.resolve())
    for bad in (["--only", "nosuch"], ["--extra", "compare"], ["--time-limit-s", "0"]):
        with pytest.raises(SystemExit) as e:
            run_all.parse_args(bad)
        assert e.value.code == 2


def test_run_step_records_failure_timeout_and_missing(tmp_path):
    py = sys.executable
    fail = run_all.run_step("f", [py, "-c", "print('hello'); raise SystemExit(3)"], 30, tmp_path / "f.log")
    assert fail["status"] == "failed" and fail["rc"] == 3 and "hello" in fail["tail"]
    t0 = time.perf_counter()
    slow = run_all.run_step("s", [py, "-c", "import time; time.sleep(60)"], 1.0, tmp_path / "s.log")
    assert slow["status"] == "timeout" and time.perf_counter() - t0 < 10
    missing = run_all.run_step("m", [py, str(tmp_path / "realtime_loop.py")], 30, tmp_path / "m.log")
    assert missing["status"] == "missing" and "does not exist" in missing["tail"]
    ok = run_all.run_step("o", [py, "-c", "print(6 * 7)"], 30, tmp_path / "o.log")
    assert ok["status"] == "ok" and ok["rc"] == 0 and "42" in ok["tail"]


def test_run_all_collects_a_table(compared, out_dir):
    result = run_all.main(["--collect-only", "--out-dir", str(out_dir)])
    md = Path(result["markdown"]).read_text()
    record = json.loads(Path(result["path"]).read_text())
    assert Path(result["path"]).name.startswith("cpu-") and record["results"]["compare"] == compared["path"]
    s = compared["summary"]["transitions_per_s"]
    assert f"{s['ratio']:,.1f}x" in md and "ddpg_jax vs the document's design vs IK" in md
    targets = {t["what"]: t for t in record["summary"]["targets"]}
    tps = targets["training transitions/s at 1024 envs vs the document's baseline (compare)"]
    assert tps["value"] == pytest.approx(s["ratio"]) and tps["met"] == (s["ratio"] >= 2000)
    assert targets["training transitions/s at 4096 envs vs the baseline (train_throughput)"]["met"] is None  # no such result here
    assert "| compare | collected |" in md and "IK + interpolation" in md
