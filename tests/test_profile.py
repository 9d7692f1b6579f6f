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
