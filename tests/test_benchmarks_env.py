"""The env-throughput benchmark runs end to end on the CPU and writes a complete JSON record.

One in-process run at 8 envs x 3 control steps, 1 repeat: two MJX programs (env and bare), shared by
every test here through a module fixture and the persistent compilation cache of ``conftest``.
"""

import json
import math

import pytest


@pytest.fixture(scope="module")
def bench(request):
    """``benchmarks.env_throughput``, imported from the repository root (``benchmarks/`` is no package)."""
    mp = pytest.MonkeyPatch()
    mp.syspath_prepend(str(request.config.rootpath))
    from benchmarks import env_throughput

    yield env_throughput
    mp.undo()


@pytest.fixture(scope="module")
def result(bench, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("bench")
    return bench.main(["--num-envs", "8", "--steps", "3", "--repeats", "1", "--out-dir", str(out_dir)])


@pytest.fixture(scope="module")
def record(result):
    with open(result["path"]) as f:
        return json.load(f)


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_json_has_device_info(record, result):
    dev = record["device"]
    assert dev["backend"] == "cpu"
    assert dev["device_kind"] and dev["device_count"] >= 1
    assert dev["versions"]["jax"] and dev["versions"]["mujoco"]
    assert record["date_utc"].endswith("Z")
    assert result["path"].endswith(".json") and "cpu-" in result["path"]


def test_env_and_bare_throughput(record):
    (summary,) = record["summary"]
    assert summary["num_envs"] == 8
    for prog in ("env", "bare"):
        assert summary[f"{prog}_status"] == "ok"
        assert _positive(summary[f"{prog}_control_steps_per_s"])
        assert _positive(summary[f"{prog}_compile_s"])
        assert math.isclose(summary[f"{prog}_physics_steps_per_s"], 4 * summary[f"{prog}_control_steps_per_s"])
    assert _positive(summary["env_over_bare"])
    rows = {r["program"]: r for r in record["results"]}
    assert set(rows) == {"env", "bare"}
    for r in rows.values():
        assert len(r["times_s"]) == 1 and _positive(r["median_s"]) and r["nonfinite_envs"] == 0


def test_env_and_bare_run_the_same_physics(record):
    env = next(r for r in record["results"] if r["program"] == "env")
    assert env["episode_resets"] == 0
    assert env["max_dq_vs_bare"] < 1e-4


def test_parse_variant(bench):
    assert bench.parse_variant("iterations=4,ls_iterations=8") == {"iterations": 4, "ls_iterations": 8}
    assert bench.parse_variant("unroll=2,xla_flags=--a=1,--b=2") == {"unroll": 2, "xla_flags": "--a=1,--b=2"}
    with pytest.raises(ValueError, match="allowed keys"):
        bench.parse_variant("iters=3")
