"""Export of the actor to TorchScript (.pt), torch.export (.pt2) and a JSON sidecar.

One tiny kinematic training run (module fixture, compiled once) is exported by the real script in
a subprocess. A second subprocess, which cannot import ddpg_jax or jax, loads both model files
with torch alone, computes actions for 10,000 random states plus states of JAX-policy rollouts of
the C MuJoCo twin, rebuilds observations from the metadata alone (MJCF, layout, scalings) and
drives the arm with the action rule and limits of the metadata; this process compares it all with
the JAX policy and ``CpuReachEnv``.
"""

from __future__ import annotations

import ast
import importlib.util
import io
import json
import os
import pickletools
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ddpg_jax.deploy import export as export_lib  # noqa: E402
from ddpg_jax.envs import task  # noqa: E402
from ddpg_jax.runs.checkpoint import CheckpointError  # noqa: E402
from ddpg_jax.runs.rundir import EVAL_FILE, RunDirError, read_run_config  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
ATOL = 1e-5  # observations and joint angles of the CPU env (float64 arithmetic, no float32 matmul)
RANDOM_STATES = 10_000
GOALS = 100  # random states are drawn around this many random goals
ENV_STATES = 1_000  # of which CpuReachEnv.set_state builds the observations of the first ones
ROLLOUT_EPISODES = 3  # JAX-policy rollouts of CpuReachEnv (parity states)
CONSUMER_EPISODES = 2  # closed-loop rollouts of the metadata-only consumer


def _env(**extra) -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from ddpg_jax.learn.config import preset_config
    from ddpg_jax.training.loop import train

    out = tmp_path_factory.mktemp("export_run") / "run"
    config = preset_config(
        "default", backend="kinematic", num_envs=8, total_steps=800, chunk_steps=10, batch_size=64,
        warmup_steps=80, eval_episodes=8, checkpoint_every=5,
        rollout_episodes=0,  # the end-of-run rollout is tested in test_learning.py and test_rollout.py
    )  # fmt: skip
    train(config, out=out, progress=False)
    return out


@pytest.fixture(scope="module")
def cli(run_dir, tmp_path_factory):
    """``python scripts/export.py RUN_DIR --out actor.pt`` in a subprocess."""
    out = tmp_path_factory.mktemp("export_out") / "actor.pt"
    proc = subprocess.run(
        [sys.executable, "scripts/export.py", str(run_dir), "--out", str(out)],
        cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    return proc, export_lib.ExportPaths.from_out(out)


@pytest.fixture(scope="module")
def paths(cli):
    proc, paths = cli
    assert proc.returncode == 0, proc.stderr
    return paths


@pytest.fixture(scope="module")
def flax_actor(run_dir):
    from ddpg_jax.runs.rundir import load_actor_params, load_policy

    params, config, step = load_actor_params(run_dir)
    policy = load_policy(run_dir)
    return params, config, step, lambda obs: np.asarray(policy(np.asarray(obs, np.float32)))


def _assert_float32_actions(params, obs, *actions_of: tuple[str, np.ndarray], clip: bool = False) -> dict:
    """Each ``(name, actions)`` is the actor's on ``obs`` to float32 rounding: within the export's
    :func:`float32_bound` of the float64 actions (the same criterion the export applies; see
    ``test_float32_bound_*`` for what it admits and what it refuses). Returns each one's largest error."""
    exact, bound = export_lib.float32_bound(export_lib.actor_layers(params), np.asarray(obs, np.float32))
    if clip:
        exact = np.clip(exact, -1.0, 1.0)
    errors = {}
    for name, actions in actions_of:
        ratio, err, limit = export_lib.outside_bound(actions, exact, bound)
        assert ratio <= 1.0, f"{name}: |error| {err:.3g} where float32 allows {limit:.3g}"
        errors[name] = float(np.max(np.abs(np.asarray(actions, np.float64) - exact)))
    assert float(np.max(bound)) < 1e-2  # the bound is tight enough to mean something (bf16 weights miss it; see below)
    return errors


def _robot_and_config(run_dir):
    from ddpg_jax.model.robot import load_robot

    saved = read_run_config(run_dir)
    return load_robot(saved["train"]["robot"]), task.ReachConfig(**saved["env"])


# ------------------------------------------------------------------------------------------------
# The CLI and the files
# ------------------------------------------------------------------------------------------------


def test_cli_writes_document_actor(cli, paths, flax_actor):
    proc, _ = cli
    assert "torch and JAX agree: max |difference| " in proc.stdout and "actor: 24 -> 256 -> 256 -> 6" in proc.stdout
    assert "DeprecationWarning" not in proc.stderr
    assert all(p.is_file() for p in paths.as_list())
    params, _, _, _ = flax_actor
    ts, _ = export_lib.load_torchscript(paths.torchscript)
    program, _ = export_lib.load_program(paths.program)
    sd = ts.state_dict()
    shapes = {k: tuple(v.shape) for k, v in sd.items()}
    assert shapes == {
        "net.0.weight": (256, 24), "net.0.bias": (256,), "net.2.weight": (256, 256), "net.2.bias": (256,),
        "net.4.weight": (6, 256), "net.4.bias": (6,), "max_action": (),
    }  # fmt: skip
    assert all(v.dtype == torch.float32 for v in sd.values())
    assert float(sd["max_action"]) == 1.0
    for i, layer in enumerate((0, 2, 4)):  # Flax kernels (in, out) transposed, bit for bit
        np.testing.assert_array_equal(sd[f"net.{layer}.weight"].numpy(), np.asarray(params[f"Dense_{i}"]["kernel"]).T)
        np.testing.assert_array_equal(sd[f"net.{layer}.bias"].numpy(), np.asarray(params[f"Dense_{i}"]["bias"]))
    assert [m.original_name for m in ts.net.children()] == ["Linear", "ReLU", "Linear", "ReLU", "Linear", "Tanh"]
    program_sd = {k: tuple(v.shape) for k, v in torch.export.load(str(paths.program)).state_dict.items()}
    assert program_sd == shapes
    with torch.inference_mode():  # the dynamic batch: 1 and 5 both run
        assert tuple(program(torch.zeros(1, 24)).shape) == (1, 6)
        assert tuple(program(torch.zeros(5, 24)).shape) == (5, 6)


def test_metadata(paths, run_dir, flax_actor):
    from ddpg_jax.model import mjcf

    robot, env_config = _robot_and_config(run_dir)
    _, _, step, _ = flax_actor
    meta = json.loads(paths.sidecar.read_text())
    assert export_lib.load_torchscript(paths.torchscript)[1] == meta
    assert export_lib.load_program(paths.program)[1] == meta
    assert meta["format"] == export_lib.FORMAT and meta["format_version"] == export_lib.FORMAT_VERSION
    assert meta["robot"]["name"] == "ur5e"
    table = meta["robot"]["table"]
    assert table["convention"] == "standard"
    for got, want in zip(table["joints"], robot.to_table()["joints"]):
        assert got["name"] == want["name"]
        np.testing.assert_allclose([got[k] for k in want if k != "name"], [want[k] for k in want if k != "name"], rtol=0, atol=1e-9)
    assert meta["mjcf"] == mjcf.generate_mjcf(robot, timestep=env_config.physics_dt, actuator=env_config.action_mode)
    layout = meta["observation"]["layout"]
    assert [(r["name"], r["size"], r["scale"], r["description"]) for r in layout] == list(task.OBS_LAYOUT)
    assert layout[-1]["stop"] == task.OBS_SIZE == meta["observation"]["size"] == 24
    np.testing.assert_allclose(meta["action"]["max_step"], task.max_step(robot.vel_max, env_config), rtol=1e-12)
    np.testing.assert_allclose(meta["action"]["max_step"], np.radians(180.0) / 60.0, rtol=1e-12)  # UR5e: 180 deg/s at 60 Hz
    assert "clip(q + clip(a, -1, 1) * max_step, q_min, q_max)" in meta["action"]["formula"] and meta["action"]["rule"]
    np.testing.assert_allclose(meta["joint_limits"]["q_min"], robot.q_min, atol=1e-12)
    np.testing.assert_allclose(meta["joint_limits"]["q_max"], robot.q_max, atol=1e-12)
    assert meta["physics_dt"] == pytest.approx(1 / 240) and meta["decimation"] == 4
    assert meta["control_rate_hz"] == pytest.approx(60.0) and meta["horizon"] == 150
    assert meta["success_radius"] == 0.02
    assert meta["orientation_error_convention"] == task.ORIENTATION_ERROR_CONVENTION
    saved = read_run_config(run_dir)
    assert meta["run"]["run_id"] == saved["run_id"] and len(saved["run_id"]) == 12
    assert meta["run"]["checkpoint_step"] == step == 10 and meta["run"]["evaluation_is_of_this_checkpoint"] is True
    assert meta["evaluation"] == json.loads((run_dir / EVAL_FILE).read_text())
    check = meta["export_check"]
    assert check["inputs"] == export_lib.CHECK_INPUTS and "bit-exact" in check["criterion"]
    assert 0 < check["float32_bound"]["median"] <= check["float32_bound"]["max"] < 1e-2
    assert max(check["max_abs_err_vs_float64"].values()) <= check["float32_bound"]["max"]
    assert check["max_abs_diff_vs_jax"] <= 2 * check["float32_bound"]["max"]
    assert meta["files"] == {"torchscript": "actor.pt", "torch_export": "actor.pt2", "sidecar": "actor.json"}
    from ddpg_jax.envs import TASK_DESCRIPTIONS

    assert meta["task"] == {
        "name": "reach",
        "description": TASK_DESCRIPTIONS["reach"],
        "goal_mode": "fixed",
        "goal_speed_m_s": None,
        "pose_task": False,
        "horizon": 150,
    }


def test_task_metadata_names_the_trained_task():
    from ddpg_jax.envs import make_config

    track = export_lib.task_metadata(make_config("track", goal_speed=0.2), "track")
    assert (track["name"], track["goal_mode"], track["goal_speed_m_s"]) == ("track", "moving", 0.2)
    assert "moving at goal_speed" in track["description"]
    pose = export_lib.task_metadata(make_config("pose"))  # no run task: derived from the config
    assert (pose["name"], pose["pose_task"], pose["goal_speed_m_s"]) == ("pose", True, None)
    assert export_lib.task_metadata(make_config("reach"), None)["name"] == "reach"


def test_archives_hold_no_pickled_objects(paths):
    """.pt2: raw tensor weights, no constants, example inputs load with weights_only=True;
    .pt: its pickle names only TorchScript / torch types (TorchScript's own loader reads it)."""
    with zipfile.ZipFile(paths.program) as z:
        names = z.namelist()
        (weights_cfg,) = [n for n in names if n.endswith("model_weights_config.json")]
        weights = json.loads(z.read(weights_cfg))["config"]
        assert set(weights) == {"net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias", "net.4.weight", "net.4.bias", "max_action"}
        assert not any(w["use_pickle"] for w in weights.values())
        (constants_cfg,) = [n for n in names if n.endswith("model_constants_config.json")]
        assert json.loads(z.read(constants_cfg))["config"] == {}
        for n in names:
            if n.endswith(".pt"):  # the example inputs
                torch.load(io.BytesIO(z.read(n)), weights_only=True)
    with zipfile.ZipFile(paths.torchscript) as z:
        for n in z.namelist():
            if n.endswith(".pkl") and not n.endswith(".debug_pkl"):
                ops = list(pickletools.genops(z.read(n)))
                globals_ = []
                for i, (op, arg, _) in enumerate(ops):
                    if op.name in ("GLOBAL", "INST"):  # arg: "module name"
                        globals_.append(arg.replace(" ", "."))
                    elif op.name == "STACK_GLOBAL":
                        module, name = ops[i - 2][1], ops[i - 1][1]
                        assert isinstance(module, str) and isinstance(name, str), f"{n}: cannot read a STACK_GLOBAL"
                        globals_.append(f"{module}.{name}")
                assert globals_ or not n.endswith("/data.pkl"), n
                for g in globals_:
                    assert g.startswith(("__torch__.", "torch.")) or g == "collections.OrderedDict", (n, g)


# ------------------------------------------------------------------------------------------------
# A consumer with torch and C MuJoCo only
# ------------------------------------------------------------------------------------------------

CONSUMER = r'''
"""Runs an exported actor from its files alone: torch, mujoco, numpy, json. No ddpg_jax, no jax."""
import importlib.abc
import json
import sys


class _Blocked(importlib.abc.MetaPathFinder):
    NAMES = ("ddpg_jax", "jax", "jaxlib", "flax", "orbax", "optax", "chex")

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.NAMES:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked in this consumer)", name=name)
        return None


sys.meta_path.insert(0, _Blocked())
args = json.loads(open(sys.argv[1]).read())
sys.path.extend(args["site_packages"])  # python -I -S: the standard library only until here

import warnings  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

report = {"torch": torch.__version__}
for name in ("ddpg_jax", "jax"):
    try:
        __import__(name)
        report[f"{name}_importable"] = True
    except ImportError:
        report[f"{name}_importable"] = False

# ---- load both files and the sidecar
extra = {"metadata.json": ""}
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=DeprecationWarning)
    ts = torch.jit.load(args["pt"], map_location="cpu", _extra_files=extra).eval()
meta = json.loads(extra["metadata.json"])
extra2 = {"metadata.json": ""}
program = torch.export.load(args["pt2"], extra_files=extra2).module()
with open(args["json"]) as f:
    sidecar = json.load(f)
report["metadata_equal"] = meta == json.loads(extra2["metadata.json"]) == sidecar

# ---- parity inputs: both files, inference_mode and no_grad, full batch and batch 1
inputs = np.load(args["inputs"])
obs = torch.from_numpy(inputs["parity_obs"])
out = {}
with torch.inference_mode():
    out["ts_inference"] = ts(obs).numpy()
    out["pt2_inference"] = program(obs).numpy()
with torch.no_grad():
    out["ts_no_grad"] = ts(obs).numpy()
    out["pt2_no_grad"] = program(obs).numpy()
    out["ts_batch1"] = np.stack([ts(obs[i : i + 1])[0].numpy() for i in range(64)])
    out["pt2_batch1"] = np.stack([program(obs[i : i + 1])[0].numpy() for i in range(64)])

# ---- the arm, from the metadata alone
model = mujoco.MjModel.from_xml_string(meta["mjcf"])
assert abs(model.opt.timestep - meta["physics_dt"]) < 1e-15
data = mujoco.MjData(model)
site = model.site(meta["tcp_site"]).id
layout = meta["observation"]["layout"]
q_min = np.array(meta["joint_limits"]["q_min"])
q_max = np.array(meta["joint_limits"]["q_max"])
max_step = np.array(meta["action"]["max_step"])
decimation = int(meta["decimation"])
assert meta["action"]["mode"] == "position"


def rotvec(rot):
    """Axis * angle (angle in [0, pi]) of a rotation matrix, through MuJoCo's quaternion."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).reshape(9))
    if quat[0] < 0:
        quat = -quat
    s = np.linalg.norm(quat[1:])
    if s < 1e-12:
        return quat[1:] * 2.0
    return quat[1:] / s * 2.0 * np.arctan2(s, quat[0])


def observe(goal_pos, goal_rot, prev_action):
    mujoco.mj_kinematics(model, data)  # site poses of the current qpos
    tcp_rot = data.site_xmat[site].reshape(3, 3)
    parts = {
        "q": data.qpos[:6],
        "qdot": data.qvel[:6],
        "tcp_pos_error": data.site_xpos[site] - goal_pos,
        "tcp_rot_error": rotvec(goal_rot @ tcp_rot.T),
        "prev_action": prev_action,
    }
    vec = np.concatenate([np.asarray(parts[p["name"]], np.float64)[: p["size"]] * p["scale"] for p in layout])
    assert vec.shape == (meta["observation"]["size"],)
    return vec.astype(np.float32)


# observations of given states
rebuilt = []
for q, qd, gp, gr, pa in zip(inputs["q"], inputs["qdot"], inputs["goal_pos"], inputs["goal_rot"], inputs["prev_action"]):
    data.qpos[:] = q
    data.qvel[:] = qd
    rebuilt.append(observe(gp, gr, pa))
out["rebuilt_obs"] = np.stack(rebuilt)

# closed loop: TorchScript policy, action rule, `decimation` physics steps per control step
roll_obs, roll_act, roll_q = [], [], []
for q0, gp, gr in zip(inputs["start_q"], inputs["start_goal_pos"], inputs["start_goal_rot"]):
    mujoco.mj_resetData(model, data)
    data.qpos[:] = q0
    data.ctrl[:] = q0
    mujoco.mj_forward(model, data)
    prev = np.zeros(6, np.float32)
    o = observe(gp, gr, prev)
    eo, ea, eq = [o], [], [data.qpos.copy()]
    for t in range(int(meta["horizon"])):
        with torch.inference_mode():
            a = ts(torch.from_numpy(o)[None])[0].numpy()
        a = np.clip(a, -1.0, 1.0)
        data.ctrl[:] = np.clip(data.qpos + a.astype(np.float64) * max_step, q_min, q_max)
        for _ in range(decimation):
            mujoco.mj_step(model, data)
        prev = a
        o = observe(gp, gr, prev)
        eo.append(o)
        ea.append(a)
        eq.append(data.qpos.copy())
    roll_obs.append(eo)
    roll_act.append(ea)
    roll_q.append(eq)
out["rollout_obs"] = np.asarray(roll_obs, np.float32)
out["rollout_actions"] = np.asarray(roll_act, np.float32)
out["rollout_q"] = np.asarray(roll_q)

report["modules_loaded"] = sorted(m for m in ("ddpg_jax", "jax", "jaxlib", "flax") if m in sys.modules)
np.savez(args["outputs"], **out)
with open(args["report"], "w") as f:
    json.dump(report, f)
'''


def _parity_states(robot, env_config, policy):
    """10,000 random states (random goals, in-limit q, qdot up to the speed limits, prev actions)
    with their observations by ``task.observe`` (batched), those of the first ``ENV_STATES`` by
    ``CpuReachEnv.set_state`` too, and the observations of JAX-policy rollouts of CpuReachEnv."""
    from ddpg_jax.envs.cpu import CpuReachEnv
    from ddpg_jax.learn.config import eval_env_config

    env = CpuReachEnv(robot, eval_env_config(env_config), seed=0)
    rng = np.random.default_rng(1)
    per_goal = RANDOM_STATES // GOALS
    goals = [env.tcp_pose(rng.uniform(env.q_min, env.q_max)) for _ in range(GOALS)]
    states = {
        "q": rng.uniform(env.q_min, env.q_max, (RANDOM_STATES, 6)),
        "qdot": rng.uniform(-env.vel_max, env.vel_max, (RANDOM_STATES, 6)),
        "goal_pos": np.repeat([g[0] for g in goals], per_goal, axis=0),
        "goal_rot": np.repeat([g[1] for g in goals], per_goal, axis=0),
        "prev_action": rng.uniform(-1.0, 1.0, (RANDOM_STATES, 6)).astype(np.float32),
    }
    tcp = [env.tcp_pose(q) for q in states["q"]]
    s = states
    obs = task.observe(s["q"], s["qdot"], np.asarray([t[0] for t in tcp]), np.asarray([t[1] for t in tcp]),
                       s["goal_pos"], s["goal_rot"], s["prev_action"], np)  # fmt: skip
    env_obs = []
    for i in range(ENV_STATES):
        if i % per_goal == 0:
            env.reset_to(np.zeros(6), np.zeros(6))
            env.set_goal(s["goal_pos"][i], s["goal_rot"][i])
        env_obs.append(env.set_state(s["q"][i], s["qdot"][i], prev_action=s["prev_action"][i]))
    rollout_obs = []
    for e in range(ROLLOUT_EPISODES):
        o = env.reset(seed=100 + e)
        for _ in range(env_config.horizon):
            rollout_obs.append(o)
            o, *_ = env.step(policy(o))
    starts = []
    for e in range(CONSUMER_EPISODES):
        q0, goal_q = env.sample_start_goal(np.random.default_rng(200 + e))
        env.reset_to(q0, goal_q)
        starts.append((q0, goal_q, env.goal_pos, env.goal_rot))
    return states, np.asarray(obs), np.asarray(env_obs), np.asarray(rollout_obs), starts


@pytest.fixture(scope="module")
def consumer(paths, run_dir, flax_actor, tmp_path_factory):
    import mujoco

    _, _, _, policy = flax_actor
    robot, env_config = _robot_and_config(run_dir)
    states, state_obs, env_obs, rollout_obs, starts = _parity_states(robot, env_config, policy)
    work = tmp_path_factory.mktemp("consumer")
    parity_obs = np.concatenate([state_obs, rollout_obs]).astype(np.float32)
    np.savez(
        work / "inputs.npz", parity_obs=parity_obs, **states,
        start_q=np.asarray([s[0] for s in starts]), start_goal_pos=np.asarray([s[2] for s in starts]),
        start_goal_rot=np.asarray([s[3] for s in starts]),
    )  # fmt: skip
    site_packages = sorted({str(Path(m.__file__).resolve().parent.parent) for m in (torch, mujoco, np)})
    args = {
        "pt": str(paths.torchscript), "pt2": str(paths.program), "json": str(paths.sidecar),
        "inputs": str(work / "inputs.npz"), "outputs": str(work / "outputs.npz"), "report": str(work / "report.json"),
        "site_packages": site_packages,
    }  # fmt: skip
    (work / "args.json").write_text(json.dumps(args))
    (work / "consumer.py").write_text(CONSUMER)
    clean_env = {k: os.environ[k] for k in ("PATH", "HOME", "LANG", "TMPDIR") if k in os.environ}
    proc = subprocess.run(
        [sys.executable, "-I", "-S", str(work / "consumer.py"), str(work / "args.json")],
        cwd=work, env=clean_env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    outputs = dict(np.load(work / "outputs.npz"))
    report = json.loads((work / "report.json").read_text())
    return {"report": report, "out": outputs, "parity_obs": parity_obs, "state_obs": state_obs, "env_obs": env_obs, "starts": starts,
            "robot": robot, "env_config": env_config, "stderr": proc.stderr}  # fmt: skip


def test_consumer_has_no_ddpg_jax_nor_jax(consumer):
    report = consumer["report"]
    assert report["ddpg_jax_importable"] is False and report["jax_importable"] is False
    assert report["modules_loaded"] == []
    assert report["metadata_equal"] is True
    assert "DeprecationWarning" not in consumer["stderr"]


def test_parity_torchscript_and_pt2_vs_jax(consumer, flax_actor):
    params, _, _, policy = flax_actor
    obs = consumer["parity_obs"]
    assert obs.shape == (RANDOM_STATES + ROLLOUT_EPISODES * 150, 24)
    reference = policy(obs)
    out = consumer["out"]
    full = [(k, out[k]) for k in ("ts_inference", "pt2_inference", "ts_no_grad", "pt2_no_grad")]
    errors = _assert_float32_actions(params, obs, ("jax", reference), *full)
    errors.update(_assert_float32_actions(params, obs[:64], *((k, out[k]) for k in ("ts_batch1", "pt2_batch1"))))
    print("parity max |action - float64 action|:", errors)
    assert np.std(reference) > 1e-3  # not a constant policy: the comparison means something


def test_consumer_observations_match_cpu_env(consumer):
    rebuilt = consumer["out"]["rebuilt_obs"]
    assert rebuilt.shape == (RANDOM_STATES, 24)
    np.testing.assert_allclose(rebuilt[:ENV_STATES], consumer["env_obs"], rtol=0, atol=ATOL)
    np.testing.assert_allclose(rebuilt, consumer["state_obs"], rtol=0, atol=ATOL)
    # the states span the observation: joint angles over +-2 pi, rotation errors up to ~pi
    assert np.abs(rebuilt[:, :6]).max() > 1.9 and np.linalg.norm(rebuilt[:, 15:18], axis=1).max() > 3.0


def test_consumer_drives_the_arm_like_cpu_env(consumer, flax_actor):
    """Replaying the consumer's actions in CpuReachEnv gives its observations and joint angles,
    and its TorchScript actions on its own observations are the JAX policy's."""
    from ddpg_jax.envs.cpu import CpuReachEnv
    from ddpg_jax.learn.config import eval_env_config

    params, _, _, policy = flax_actor
    out = consumer["out"]
    env = CpuReachEnv(consumer["robot"], eval_env_config(consumer["env_config"]))
    horizon = consumer["env_config"].horizon
    assert out["rollout_actions"].shape == (CONSUMER_EPISODES, horizon, 6)
    moved = 0.0
    for e, (q0, goal_q, _, _) in enumerate(consumer["starts"]):
        obs = [env.reset_to(q0, goal_q)]
        qs = [env.q]
        for a in out["rollout_actions"][e]:
            obs.append(env.step(a)[0])
            qs.append(env.q)
        np.testing.assert_allclose(out["rollout_obs"][e], np.asarray(obs), rtol=0, atol=ATOL)
        np.testing.assert_allclose(out["rollout_q"][e], np.asarray(qs), rtol=0, atol=1e-9)
        moved = max(moved, float(np.max(np.abs(np.asarray(qs[-1]) - qs[0]))))
        states = out["rollout_obs"][e][:-1]
        _assert_float32_actions(params, states, ("jax", np.clip(policy(states), -1, 1)), ("torch", out["rollout_actions"][e]), clip=True)
    assert moved > 0.05  # the arm really moved


# ------------------------------------------------------------------------------------------------
# Library: other architectures, warnings, bad input
# ------------------------------------------------------------------------------------------------


def test_other_widths_keep_the_layout(run_dir, tmp_path):
    import jax
    import jax.numpy as jnp

    from ddpg_jax.learn.networks import Actor

    hidden = (32, 16, 8)
    actor = Actor(hidden=hidden)
    params = actor.init(jax.random.PRNGKey(3), jnp.zeros((1, 24)))["params"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = export_lib.export_params(params, tmp_path / "small.pt", run_config=read_run_config(run_dir), step=0)
    assert not [w for w in caught if "torch.jit" in str(w.message)], [str(w.message) for w in caught]
    ts, meta = export_lib.load_torchscript(result.paths.torchscript)
    shapes = {k: tuple(v.shape) for k, v in ts.state_dict().items()}
    assert shapes == {
        "net.0.weight": (32, 24), "net.0.bias": (32,), "net.2.weight": (16, 32), "net.2.bias": (16,),
        "net.4.weight": (8, 16), "net.4.bias": (8,), "net.6.weight": (6, 8), "net.6.bias": (6,), "max_action": (),
    }  # fmt: skip
    assert meta["network"]["hidden"] == [32, 16, 8]
    obs = np.random.default_rng(0).standard_normal((257, 24)).astype(np.float32) * 3
    reference = np.asarray(actor.apply({"params": params}, obs))
    program, _ = export_lib.load_program(result.paths.program)
    with torch.inference_mode():
        forms = [(name, m(torch.from_numpy(obs)).numpy()) for name, m in (("ts", ts), ("pt2", program))]
    _assert_float32_actions(params, obs, ("jax", reference), *forms)
    assert result.max_abs_diff <= 2 * result.metadata["export_check"]["float32_bound"]["max"]
    # the silencing is local: TorchScript still warns outside the export
    with pytest.warns(DeprecationWarning, match="torch.jit"):
        torch.jit.script(export_lib.TorchActor(hidden=(4,)))


def test_float32_bound_admits_every_summation_order(flax_actor):
    """Kernels reorder float32 sums by shape, threads and instruction set; each order stays within
    the bound, however far it lies from the others."""
    params, _, _, _ = flax_actor
    layers = export_lib.actor_layers(params)
    obs = export_lib.check_inputs()
    exact, bound = export_lib.float32_bound(layers, obs)

    def forward32(order):  # float32 dot products summed in a given order of the fan-in
        h = obs
        for i, (k, b) in enumerate(layers):
            terms = h[:, :, None] * k[None, :, :]  # (batch, fan-in, out), float32 products
            idx = order(terms)
            z = np.take_along_axis(terms, idx, axis=1)
            acc = np.zeros(z[:, 0].shape, np.float32)
            for j in range(z.shape[1]):  # strictly sequential float32 accumulation
                acc = (acc + z[:, j]).astype(np.float32)
            h = (acc + b).astype(np.float32)
            if i < len(layers) - 1:
                h = np.maximum(h, 0)
        return np.tanh(h)

    forward = {
        "ascending": forward32(lambda t: np.broadcast_to(np.arange(t.shape[1])[None, :, None], t.shape)),
        "descending": forward32(lambda t: np.broadcast_to(np.arange(t.shape[1])[::-1][None, :, None], t.shape)),
        "largest first": forward32(lambda t: np.argsort(-np.abs(t), axis=1)),
    }
    with torch.inference_mode():
        threads = torch.get_num_threads()
        try:
            for n in (1, 2):
                torch.set_num_threads(n)
                forward[f"torch, {n} threads"] = export_lib.torch_actor(params)(torch.from_numpy(obs)).numpy()
        finally:
            torch.set_num_threads(threads)
    errors = _assert_float32_actions(params, obs, *forward.items())
    assert max(errors.values()) > 0  # the orders really differ from float64
    # the shipped default's magnitudes: sums of terms up to hundreds, where cancellation can cost 1e-4
    assert float(np.max(bound)) > 1e-4 and float(np.median(bound)) < float(np.max(bound))


def test_float32_bound_refuses_bfloat16_weights(flax_actor):
    import ml_dtypes

    params, _, _, _ = flax_actor
    layers = export_lib.actor_layers(params)
    obs = export_lib.check_inputs()
    exact, bound = export_lib.float32_bound(layers, obs)
    rounded = {f"Dense_{i}": {"kernel": k.astype(ml_dtypes.bfloat16).astype(np.float32), "bias": b} for i, (k, b) in enumerate(layers)}
    bf16, _ = export_lib.float32_bound(export_lib.actor_layers(rounded), obs)  # exact actions of the rounded weights
    outside = np.abs(bf16 - exact) > bound
    assert outside.mean() > 0.1, outside.mean()


@pytest.mark.parametrize("defect", ["one weight one ulp off", "LeakyReLU for ReLU"])
def test_export_refuses_a_wrong_module_and_writes_nothing(defect, flax_actor, run_dir, tmp_path, monkeypatch):
    """The export's own check: the trained tensors bit for bit in every form, and actions within
    float32 rounding; a module that fails either is refused before a file is written."""
    params, _, _, _ = flax_actor
    build = export_lib.torch_actor

    def broken(p, max_action=1.0):
        module = build(p, max_action)
        if defect == "LeakyReLU for ReLU":  # same tensors, other function
            module.net[1] = torch.nn.LeakyReLU(0.2)
        else:
            with torch.no_grad():
                w = module.net[2].weight
                w[3, 7] = float(np.nextafter(np.float32(w[3, 7]), np.float32(np.inf)))
        return module

    monkeypatch.setattr(export_lib, "torch_actor", broken)
    out = tmp_path / "actor.pt"
    with pytest.raises(export_lib.ExportError) as err:
        export_lib.export_params(params, out, run_config=read_run_config(run_dir), step=0)
    message = str(err.value)
    if defect == "LeakyReLU for ReLU":
        assert "eager torch module computes other actions" in message and "float32 rounding allows at most" in message
    else:
        assert "does not hold the trained weights: net.2.weight" in message
    assert "nothing was written" in message and list(tmp_path.iterdir()) == []


def test_export_evaluates_a_faulty_call_again(flax_actor, run_dir, tmp_path, monkeypatch):
    """The fault seen on this machine: a fresh process's first eager call put rows 0-255 of 512 up to
    9e-5 off (beyond float32 rounding), the process's later calls were right. The export evaluates
    that form again, writes the (correct) files, and says so; a fault on every call is refused (the
    LeakyReLU case above)."""
    params, _, _, _ = flax_actor
    evaluate = export_lib._torch_actions
    calls = []

    def first_call_faulty(module, obs):
        out = evaluate(module, obs)
        calls.append(type(module).__name__)
        if len(calls) == 1:
            out = out.copy()
            out[:256] += np.float32(5.4e-5) * np.sign(out[:256])
        return out

    monkeypatch.setattr(export_lib, "_torch_actions", first_call_faulty)
    with pytest.warns(RuntimeWarning, match=r"eager torch module \(1 of 2 calls\).*not of the exported files"):
        result = export_lib.export_params(params, tmp_path / "actor.pt", run_config=read_run_config(run_dir), step=0)
    assert calls[:2] == ["TorchActor", "TorchActor"] and len(calls) == 4  # eager twice, each archive once
    assert result.retried == {"eager torch module": 1}
    assert result.metadata["export_check"]["evaluations_outside_bound"] == {"eager torch module": 1}
    assert all(p.is_file() for p in result.paths.as_list())
    assert result.max_abs_diff <= 2 * result.metadata["export_check"]["float32_bound"]["max"]


TORCH_USERS = {
    "ddpg_jax/deploy/export.py": "the export itself: torch at its top",
    "ddpg_jax/runs/exported.py": "reads an exported actor (rollout, real time): torch inside its loaders",
    "ddpg_jax/deploy/realtime/actor.py": "runs an exported actor in the real-time loop: torch inside its functions",
    "ddpg_jax/deploy/realtime/loop.py": "as above",
}


def test_torch_is_imported_only_by_the_export_and_the_exported_actors_consumers():
    offenders = []
    for path in (REPO / "ddpg_jax").rglob("*.py"):
        name = str(path.relative_to(REPO))
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            if any(n.split(".")[0] == "torch" for n in names):
                lazy = node.col_offset > 0
                if name not in TORCH_USERS or (name != "ddpg_jax/deploy/export.py" and not lazy):
                    offenders.append(f"{name}:{node.lineno}")
    assert offenders == []


@pytest.fixture(scope="module")
def script():
    """The export command's module (what scripts/export.py and ddpg-jax-export run)."""
    return importlib.import_module("ddpg_jax.cli.export")


def _existing_outputs(folder: Path) -> dict[Path, bytes]:
    files = {p: f"old {p.suffix}".encode() for p in export_lib.ExportPaths.from_out(folder / "actor.pt").as_list()}
    for p, data in files.items():
        p.write_bytes(data)
    return files


def _copy_run(run_dir: Path, dest: Path) -> Path:
    shutil.copytree(run_dir, dest, ignore=shutil.ignore_patterns("tb", "plots"))
    return dest


def test_no_checkpoint_exits_2_and_leaves_files(run_dir, tmp_path):
    bad = _copy_run(run_dir, tmp_path / "bad")
    shutil.rmtree(bad / "checkpoints")
    files = _existing_outputs(tmp_path)
    proc = subprocess.run(
        [sys.executable, "scripts/export.py", str(bad), "--out", str(tmp_path / "actor.pt"), "--overwrite"],
        cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "error:" in proc.stderr and "no checkpoint" in proc.stderr and "resume" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert {p: p.read_bytes() for p in files} == files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor.json", "actor.pt", "actor.pt2", "bad"]  # no temporaries left


def test_corrupt_checkpoint_exits_2_and_leaves_files(script, run_dir, tmp_path, capsys):
    bad = _copy_run(run_dir, tmp_path / "bad")
    latest = max(int(p.name) for p in (bad / "checkpoints").iterdir() if p.name.isdigit())
    for f in (bad / "checkpoints" / str(latest) / "actor").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00garbage" * 3)
    files = _existing_outputs(tmp_path)
    rc = script.main(script.Args(run_dir=bad, out=tmp_path / "actor.pt", overwrite=True))
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error:") and "could not be read" in err and f"checkpoint {latest}" in err
    assert {p: p.read_bytes() for p in files} == files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor.json", "actor.pt", "actor.pt2", "bad"]


def test_not_a_run_directory_exits_2(script, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc = script.main(script.Args(run_dir=tmp_path / "empty", out=tmp_path / "actor.pt"))
    assert rc == 2 and "not a training run directory" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [tmp_path / "empty"]


@pytest.mark.parametrize("case", ["parent_is_file", "missing_folder", "wrong_suffix", "sidecar_is_folder", "read_only"])
def test_unwritable_output_exits_2_before_any_work(case, script, run_dir, tmp_path, capsys, monkeypatch):
    import ddpg_jax.runs.rundir as rundir

    def must_not_run(*a, **k):
        raise AssertionError("the checkpoint was read before the output path was checked")

    monkeypatch.setattr(rundir, "load_actor_params", must_not_run)
    expect = {"parent_is_file": "is not a folder", "missing_folder": "does not exist", "wrong_suffix": "must end in .pt",
              "sidecar_is_folder": "is a folder", "read_only": "cannot write"}[case]  # fmt: skip
    if case == "parent_is_file":
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "actor.pt"
    elif case == "missing_folder":
        out = tmp_path / "nope" / "actor.pt"
    elif case == "wrong_suffix":
        out = tmp_path / "actor.onnx"
    elif case == "sidecar_is_folder":
        (tmp_path / "actor.json").mkdir()
        out = tmp_path / "actor.pt"
    else:
        if os.geteuid() == 0:
            pytest.skip("root can write in a read-only folder")
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o500)
        out = tmp_path / "ro" / "actor.pt"
    rc = script.main(script.Args(run_dir=run_dir, out=out))
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error:") and expect in err and "--out" in err, err
    with pytest.raises(export_lib.ExportError):
        export_lib.export_run(run_dir, out)


# Runs the script with torch and jax unimportable: the refusal must come before either loads.
_NO_TORCH_NOR_JAX = """
import runpy, sys
class Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "jax"):
            raise ImportError(f"{name} is blocked by the test")
sys.meta_path.insert(0, Blocked())
sys.argv = ["scripts/export.py", *sys.argv[1:]]
runpy.run_path("scripts/export.py", run_name="__main__")
"""


@pytest.mark.parametrize("earlier", [("actor.pt", "actor.pt2", "actor.json"), ("actor.pt2",), ("actor.json",)])
def test_export_refuses_to_overwrite_without_the_flag(earlier, run_dir, tmp_path):
    for name in earlier:
        (tmp_path / name).write_bytes(b"old " + name.encode())
    proc = subprocess.run(
        [sys.executable, "-c", _NO_TORCH_NOR_JAX, str(run_dir), "--out", str(tmp_path / "actor.pt")],
        cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: --out {tmp_path / 'actor.pt'}: an earlier export is there"), proc.stderr
    assert f"({', '.join(earlier)})" in lines[0] and "--overwrite" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(earlier)
    assert all((tmp_path / name).read_bytes() == b"old " + name.encode() for name in earlier)


def test_export_overwrite_replaces_an_earlier_export(script, run_dir, tmp_path, capsys):
    files = _existing_outputs(tmp_path)
    assert script.main(script.Args(run_dir=run_dir, out=tmp_path / "actor.pt")) == 2
    assert "--overwrite" in capsys.readouterr().err and {p: p.read_bytes() for p in files} == files
    assert script.main(script.Args(run_dir=run_dir, out=tmp_path / "actor.pt", overwrite=True)) == 0
    assert all(p.read_bytes() != old for p, old in files.items())
    _, meta = export_lib.load_torchscript(tmp_path / "actor.pt")
    assert meta == json.loads((tmp_path / "actor.json").read_text())
    assert meta["run"]["run_id"] == read_run_config(run_dir)["run_id"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor.json", "actor.pt", "actor.pt2"]


def test_missing_torch_error_names_both_install_forms(script, run_dir, tmp_path, capsys, monkeypatch):
    import ddpg_jax.deploy

    monkeypatch.setitem(sys.modules, "torch", None)  # import torch now fails as where it is not installed
    monkeypatch.delitem(sys.modules, "ddpg_jax.deploy.export")
    monkeypatch.delitem(sys.modules, "ddpg_jax.export", raising=False)  # the old path, an alias of the same module
    monkeypatch.delattr(ddpg_jax.deploy, "export")
    monkeypatch.delattr(ddpg_jax, "export", raising=False)
    rc = script.main(script.Args(run_dir=run_dir, out=tmp_path / "actor.pt"))
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and err.startswith("error: the export needs PyTorch")
    assert 'pip install ".[export]"' in err and 'pip install "ddpg_jax[export]"' in err
    assert list(tmp_path.iterdir()) == []


def test_write_files_failure_leaves_existing_files(tmp_path, monkeypatch):
    files = _existing_outputs(tmp_path)
    new = {p: b"new" for p in files}

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export_lib.os, "replace", broken_replace)
    with pytest.raises(OSError):
        export_lib.write_files(new)
    assert {p: p.read_bytes() for p in files} == files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor.json", "actor.pt", "actor.pt2"]
    monkeypatch.undo()
    export_lib.write_files(new)
    assert all(p.read_bytes() == b"new" for p in files)


def test_errors_are_the_documented_types(run_dir, tmp_path):
    with pytest.raises(RunDirError):
        export_lib.export_run(tmp_path / "missing", tmp_path / "actor.pt")
    bad = _copy_run(run_dir, tmp_path / "bad")
    shutil.rmtree(bad / "checkpoints")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        export_lib.export_run(bad, tmp_path / "actor.pt")
    with pytest.raises(export_lib.ExportError, match="Dense_0"):
        export_lib.torch_actor({"layer": {}})


# ------------------------------------------------------------------------------------------------
# Benchmark
# ------------------------------------------------------------------------------------------------


def test_latency_benchmark_runs(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))
    from benchmarks import inference_latency

    threads = torch.get_num_threads()
    result = inference_latency.main(["--calls", "200", "--warmup", "20", "--rounds", "2", "--out-dir", str(tmp_path)])
    assert torch.get_num_threads() == threads
    record = json.loads(Path(result["path"]).read_text())
    rows = {r["variant"]: r for r in record["results"]}
    assert set(rows) == {"torchscript", "torchscript+numpy", "torch.export", "torch.export graph", "eager", "jax"}
    for r in rows.values():
        assert r["calls"] == 200 and 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]
    assert record["config"]["batch"] == 1 and record["config"]["torch_threads"] == 1
    config = record["config"]
    assert set(config["max_error_over_float32_bound"]) == {"torchscript", "torch.export", "torch.export graph", "eager", "jax"}
    assert max(config["max_error_over_float32_bound"].values()) <= 1.0  # export.float32_bound: rounding, not a wrong module
    assert max(config["max_abs_diff_vs_jax"].values()) <= 2 * config["float32_bound_max"] < 1e-2
    assert record["device"]["cpu_count"] >= 1


def test_export_parity_benchmark_on_cpu(run_dir, paths, tmp_path, monkeypatch, capsys):
    """``benchmarks/export_parity.py --backend cpu``: the exported actor.pt on ``realtime.RealtimeArm``
    (built from its metadata alone) and the JAX evaluation on the C MuJoCo twin run the same physics
    from the same pairs, so they agree on every episode's success, and their final errors differ only
    by float32 actions (the export's bound) fed back through 150 steps: 1e-4 m (a trained run's figure:
    docs/benchmarks.md#export-parity). A missing actor.pt is refused before the checkpoint is read."""
    import ddpg_jax.runs.rundir as rundir

    monkeypatch.syspath_prepend(str(REPO))
    from benchmarks import export_parity

    missing = tmp_path / "none" / "actor.pt"
    with monkeypatch.context() as m:
        m.setattr(rundir, "load_actor_params", lambda *a, **k: pytest.fail("the checkpoint was read before the actor was checked"))
        with pytest.raises(SystemExit) as refused:
            export_parity.main([str(run_dir), "--actor", str(missing), "--episodes", "8", "--out-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert refused.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: {missing}: no such file") and f"python scripts/export.py {run_dir}" in err

    args = [str(run_dir), "--actor", str(paths.torchscript), "--episodes", "8", "--backend", "cpu", "--out-dir", str(tmp_path)]
    result = export_parity.main(args)
    assert result["config"]["jax_backend"] == "cpu" and result["config"]["episodes"] == 8
    per = result["per_episode"]
    assert per["jax_final_err"].shape == per["consumer_final_err"].shape == (8,)
    assert result["jax_success_rate"] == result["consumer_success_rate"] and result["success_diff_points"] == 0.0
    np.testing.assert_array_equal(per["jax_success"], per["consumer_success"])
    np.testing.assert_allclose(per["consumer_final_err"], per["jax_final_err"], rtol=0, atol=1e-4)
    assert result["success_agreement"] == 1.0 and result["within_tolerance"]
    record = json.loads(Path(result["path"]).read_text())
    assert record["benchmark"] == "export_parity_cpu" and record["final_err_abs_diff_max"] <= 1e-4
    assert "| actor.pt on RealtimeArm" in capsys.readouterr().out
