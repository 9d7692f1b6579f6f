"""benchmarks/physics_speed.py end to end on the CPU at a tiny size: 8 envs, 2 control steps per call, the joint
check over 4 control steps; the full and no_limits MJX models, the rigid twin, and a Warp option recorded as
skipped where warp-lang is absent. The GPU run is the same command at 1,024 and 8,192 envs."""

import json
import math

import pytest

from ddpg_jax.envs import reach


@pytest.fixture(scope="module")
def result(request, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(request.config.rootpath))
    from benchmarks import physics_speed

    out = tmp_path_factory.mktemp("physics")
    args = ["--num-envs", "8", "--steps", "2", "--check-steps", "4", "--check-lanes", "1", "--repeats", "1", "--out-dir", str(out)]
    yield physics_speed.main([*args, "--options", "mjx:full", "mjx:no_limits", "rigid", "warp:full"])
    mp.undo()


def test_every_option_is_timed_or_says_why(result):
    record = json.loads(open(result["path"]).read())
    assert record["benchmark"] == "physics_speed" and record["device"]["backend"] == "cpu"
    rows = {r["option"]: r for r in record["rows"]}
    assert set(rows) == {"mjx:full", "mjx:no_limits", "rigid", "warp:full"}
    for option in ("mjx:full", "mjx:no_limits", "rigid"):
        r = rows[option]
        assert r["status"] == "ok" and r["num_envs"] == 8, r
        assert math.isfinite(r["ms_per_control_step"]) and r["ms_per_control_step"] > 0 and r["compile_s"] > 0
        assert r["speedup_over_mjx_full"] > 0
    assert rows["mjx:full"]["speedup_over_mjx_full"] == 1.0
    if not reach.warp_available():
        assert rows["warp:full"]["status"] == "skipped" and "warp-lang" in rows["warp:full"]["reason"]


def test_joint_check_against_c_mujoco(result):
    check = result["check"]
    assert check["steps"] == 4 and check["lanes_per_stream"] == 1
    assert set(check["limit_row_share"]) == {"within", "saturating", "limits", "push"}
    assert check["limit_row_share"]["within"] == 0.0
    errors = check["errors"]
    assert set(errors) == {"mjx:full", "mjx:no_limits", "rigid"}
    assert errors["mjx:full"]["within"]["vs_mjx_full"] == 0.0
    assert errors["mjx:full"]["within"]["vs_c_mujoco"] < 1e-5
    assert errors["mjx:no_limits"]["within"]["vs_mjx_full"] == 0.0  # no limit reached: the same physics to the bit
    assert errors["rigid"]["within"]["vs_c_mujoco"] < 1e-5
