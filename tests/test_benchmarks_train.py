"""The time-to-success benchmark runs end to end on the CPU (kinematic backend, 8 envs) and records
its curve and the whole config each run trained, so a result still says what ran once the defaults move."""

import json

import pytest

from ddpg_jax.learn.config import preset_config


@pytest.fixture(scope="module")
def record(request, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(request.config.rootpath))
    from benchmarks import time_to_success

    tmp = tmp_path_factory.mktemp("tts")
    sweep = tmp / "sweep.json"
    sweep.write_text(
        json.dumps(
            [
                {
                    "label": "small",
                    "backend": "kinematic",
                    "hidden": [32, 32],
                    "batch_size": 64,
                    "warmup_steps": 80,
                    "chunk_steps": 20,
                    "buffer_size": 2048,
                    "eval_episodes": 8,
                }
            ]
        )
    )
    assert (
        time_to_success.main(
            [
                "--num-envs",
                "8",
                "--total-steps",
                "960",
                "--eval-episodes",
                "8",
                "--eval-every",
                "3",
                "--budget-s",
                "600",
                "--sweep",
                str(sweep),
                "--out-dir",
                str(tmp / "out"),
            ]
        )
        == 0
    )
    mp.undo()
    (path,) = (tmp / "out").glob("time_to_success-*.json")
    assert path.with_suffix(".png").stat().st_size > 0
    return json.loads(path.read_text())


def test_curve_points_every_eval_and_at_the_end(record):
    (res,) = record["results"]
    assert res["label"] == "small" and res["reached"] is None  # no success in 960 transitions
    assert [p["chunk"] for p in res["curve"]] == [3, 6] and [p["transitions"] for p in res["curve"]] == [480, 960]
    assert all(0.0 <= p["success_rate"] <= 1.0 and p["final_err"] > 0 and p["updates"] > 0 for p in res["curve"])
    assert set(res["phases"]) >= {"imported_s", "built_s", "compiled_s", "init_s", "first_chunk_s", "first_eval_s"}


def test_the_whole_config_is_recorded(record):
    (res,) = record["results"]
    cfg = res["train_config"]
    default = preset_config("default").flat()
    assert set(cfg) == set(default)
    # the overrides as given, and the preset's values for the rest (the critic among them)
    assert cfg["hidden"] == [32, 32] and cfg["batch_size"] == 64 and cfg["num_envs"] == 8 and cfg["total_steps"] == 960
    assert cfg["critic_atoms"] == default["critic_atoms"] and cfg["critic_v_min"] == default["critic_v_min"]
    assert cfg["policy_ema"] == res["policy_ema"] == default["policy_ema"]


def test_every_committed_sweep_builds_a_valid_config(request):
    """benchmarks/experiments/*/sweep-*.json (the recorded and the pending A/B runs) still name TrainConfig fields
    and values the trainer accepts, so a sweep does not fail on the device after its fields move."""
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(request.config.rootpath))
    from benchmarks.time_to_success import sweep_config

    mp.undo()
    files = sorted((request.config.rootpath / "benchmarks" / "experiments").glob("*/sweep-*.json"))
    assert len(files) >= 10
    for path in files:
        entries = json.loads(path.read_text())
        assert isinstance(entries, list) and entries, path.name
        for entry in entries:
            sweep_config({k: v for k, v in entry.items() if k != "label"}).validate()


def test_the_sweep_summary_spreads_the_tasks_own_figures_where_every_seed_has_them():
    from benchmarks.sweep import SPREAD_KEYS, summarize_configs

    def run(label, seed, **task_figures):
        point = {"transitions": 100, "train_s": 1.0, "wall_s": 2.0, **{key: 0.5 + seed / 10 for key in SPREAD_KEYS}, **task_figures}
        return {"label": label, "seed": seed, "curve": [point]}

    record = {
        "robot": "ur5e",
        "transitions_per_s": 10.0,
        "num_runs": 4,
        "runs": [run("pose", 0, pose_success_rate=0.8), run("pose", 1, pose_success_rate=0.9), run("reach", 0), run("reach", 1)],
    }
    pose, reach = summarize_configs([record])
    assert pose["pose_success_rate"] == {"mean": pytest.approx(0.85), "min": 0.8, "max": 0.9, "per_seed": [0.8, 0.9]}
    assert "pose_success_rate" not in reach and reach["success_rate"]["per_seed"] == [0.5, 0.6]
