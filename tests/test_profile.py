"""benchmarks/profile_train.py's pieces on small programs: the named scopes read from compiled HLO
(vmapped and fused ops included), a real jax.profiler trace summed by scope, and the roofline's
arithmetic. The whole benchmark compiles a training program and is not run here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from benchmarks import profile_train


def _scoped(x):
    with jax.named_scope("critic_grad"):
        y = jnp.tanh(x @ x)
    with jax.named_scope("transition"):
        z = jax.vmap(lambda r: jnp.sin(r) * 2.0)(y)
    return z.sum()


def test_hlo_scopes_name_every_labelled_instruction():
    x = jnp.ones((64, 64))
    text = jax.jit(_scoped).lower(x).compile().as_text()
    scopes = profile_train.hlo_scopes(text)
    assert {"critic_grad", "transition"} <= set(scopes.values())
    assert profile_train._scope_of("jit(chunk)/while/body/vmap(vmap(transition))/dot_general") == "transition"
    assert profile_train._scope_of("jit(chunk)/while/body/critic_target/Actor/Dense_1/dot_general") == "critic_target"
    assert profile_train._scope_of("jit(chunk)/while/body/add") is None


def test_trace_is_summed_by_scope(tmp_path):
    x = jnp.ones((256, 256))
    fn = jax.jit(_scoped)
    jax.block_until_ready(fn(x))
    jax.profiler.start_trace(str(tmp_path))
    for _ in range(3):
        jax.block_until_ready(fn(x))
    jax.profiler.stop_trace()
    scopes = profile_train.hlo_scopes(fn.lower(x).compile().as_text())
    traced = profile_train.trace_by_scope(tmp_path, scopes, module_hint="_scoped")
    assert traced["events"] > 0 and traced["ms"].get("critic_grad", 0.0) > 0.0
    assert profile_train.trace_by_scope(tmp_path / "empty", scopes) == {"error": f"no .xplane.pb under {tmp_path / 'empty'}"}


def test_roofline_takes_the_larger_floor():
    peaks = {"matmul_highest_tflops": 50.0, "matmul_default_tflops": 400.0, "bandwidth_gb_s": 2000.0}
    row = {"update_flops_per_env_step": 1e12, "update_bytes_per_env_step": 1e9, "update_ms_per_env_step": 40.0}
    r = profile_train.roofline(row, peaks)
    assert r["update_flop_floor_ms"] == pytest.approx(20.0) and r["update_byte_floor_ms"] == pytest.approx(0.5)
    assert r["update_flop_floor_default_precision_ms"] == pytest.approx(2.5)
    assert r["update_bound"] == "flops" and r["update_measured_over_floor"] == pytest.approx(2.0)
    assert profile_train.tree_bytes({"a": jnp.zeros((3, 4)), "b": jnp.zeros(5, jnp.int8)}) == 3 * 4 * 4 + 5


def test_trace_lines_are_the_ops_once():
    """A device plane's ops come from its "XLA Ops" line where the trace has one (its streams hold the same
    kernels, its "XLA Modules" line the program), else from its streams; a host plane's from the XLA threads."""
    from types import SimpleNamespace as NS

    def plane(name, *lines):
        return NS(name=name, lines=[NS(name=n) for n in lines])

    pick = lambda p: [line.name for line in profile_train._op_lines(p)]  # noqa: E731
    assert pick(plane("/device:GPU:0", "XLA Modules", "XLA Ops", "Stream #13(Compute)", "Steps")) == ["XLA Ops"]
    assert pick(plane("/device:GPU:0", "XLA Modules", "Stream #13(Compute)", "Stream #14(MemcpyD2H)", "Launch Stats")) == [
        "Stream #13(Compute)",
        "Stream #14(MemcpyD2H)",
    ]
    assert pick(plane("/host:CPU", "python", "tf_XLAPjRtCpuClient/123", "tf_XLAEigen/4")) == ["tf_XLAPjRtCpuClient/123", "tf_XLAEigen/4"]
    assert profile_train._union_ms([(0, 2e6), (1e6, 3e6), (5e6, 6e6)]) == pytest.approx(4.0)


def test_instructions_without_metadata_take_their_operands_scope():
    text = """HloModule jit_chunk

ENTRY %main.1 (p: f32[4,4]) -> f32[4,4] {
  %p = f32[4,4]{1,0} parameter(0)
  %a = f32[4,4]{1,0} tanh(%p), metadata={op_name="jit(chunk)/while/body/critic_grad/tanh"}
  %b = f32[4,4]{1,0} dot(%a, %p), lhs_contracting_dims={0}, rhs_contracting_dims={0}, metadata={stack_frame_id=3}
  %c = f32[4,4]{1,0} copy(%b)
  ROOT %d = f32[4,4]{1,0} add(%c, %p), metadata={op_name="jit(chunk)/while/body/vmap(physics)/add"}
}
"""
    scopes = profile_train.hlo_scopes(text)
    assert scopes == {"a": "critic_grad", "b": "critic_grad", "c": "critic_grad", "d": "physics"}


def test_a_real_chunk_is_traced_into_shares(tmp_path):
    """benchmarks/profile_train.py --trace-only on a tiny kinematic program (8 envs, chunks of 3 env steps):
    the JSON holds the trace's shares by part, which sum to one, with the update's parts and the task in them."""
    import json

    assert profile_train.main(["--num-envs", "8", "--seeds", "1", "--backend", "kinematic", "--chunk-steps", "3", "--chunks", "1",
                               "--trace", str(tmp_path / "trace"), "--trace-only", "--out-dir", str(tmp_path)]) == 0  # fmt: skip
    (path,) = tmp_path.glob("profile_train-*.json")
    (row,) = json.loads(path.read_text())["rows"]
    trace = row["trace"]
    assert "parts_ms" not in row and trace["read_from"] == "host XLA threads" and trace["events"] > 0
    assert set(trace["groups_share"]) == set(profile_train.GROUPS)
    assert sum(trace["groups_share"].values()) == pytest.approx(1.0) and sum(trace["share"].values()) == pytest.approx(1.0)
    for group in ("task", "critic", "actor", "sampling"):
        assert trace["groups_share"][group] > 0.0, group
    assert trace["groups_share"]["other"] < 0.25
    assert 0.0 < trace["busy_share_of_wall"] <= 1.0 and trace["chunks"] == 2
