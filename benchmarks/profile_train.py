"""Where a training program's time goes: per env step, each part of the jitted chunk, against a roofline.

    python benchmarks/profile_train.py --num-envs 1024 --seeds 1 8             # one GPU: K = 1 and K = 8
    python benchmarks/profile_train.py --num-envs 1024 --seeds 1 8 --trace DIR --trace-only   # the trace alone
    python benchmarks/profile_train.py --num-envs 8 --seeds 1 2 --backend kinematic --chunk-steps 5   # CPU smoke

For each K (runs per program, vmapped as ``--seeds K`` trains them), the default preset's program at
``--num-envs`` per run is compiled, filled for two chunks, then measured three ways:

1. **the chunk**: ``Trainer.train_chunk`` per env step (device time, median over ``--chunks``), and with
   the training loop's host work (the chunk's metrics fetched every chunk, as ``train.train`` does);
2. **its parts**, each its own jitted program on the same state: the bare physics (``decimation``
   physics steps, e.g. ``mjx.step``), the env step (physics, task transition, auto-reset), acting
   (actor forward and noise), the replay insert, one minibatch draw (the gathers), one whole update,
   and the update's pieces (critic target, critic gradient and Adam step, actor gradient and Adam
   step, target soft updates); per env step the estimate is act + env + insert + updates x (draw +
   update); the rest of the chunk is what XLA fuses or overlaps differently inside one program;
3. **a roofline**: XLA's FLOP count of one update (``cost_analysis``) and the fewest bytes it must
   move (learner state read and written once, the minibatch read once) per env step, against this
   device's measured peaks (a large float32 matmul at the default and the highest precision; a
   large elementwise op for memory bandwidth).

With ``--trace DIR`` the chunk's own executable (the one timed above) runs ``--trace-chunks`` more chunks under
``jax.profiler`` into ``DIR/k<K>/`` (view it with TensorBoard or Perfetto), and the trace's ops are summed by the
named scopes the env, trainer and learner put on their parts (``physics``, ``transition``, ``reset``, ``noise``,
``act``, ``buffer_insert``, ``sample``, ``critic_target``, ``critic_grad``, ``critic_opt``, ``actor_grad``,
``actor_opt``, ``targets``, ``kin_value``, ``kin_guide``), read from that executable's HLO metadata (an op XLA
made without metadata takes its operands' scope): per scope and per part (:data:`GROUPS`: physics, task,
acting, buffer, sampling, critic, actor, targets, other) the ms per env step and the share of the ops' summed
time, and how much of the traced calls' wall time the device was busy (the rest is the host, kernel launches
and waits). On a GPU the ops are the device's ("XLA Ops", else its streams' kernels), on a CPU the XLA threads'
thunks; a traced run turns XLA's GPU command buffers off (:data:`NO_COMMAND_BUFFERS`: with them a CUDA graph of
many kernels is one traced event, ``command_buffer_<n>``, whose scopes cannot be read).
``--trace-only`` skips 2. and 3. (one compile per K instead of about ten). Saves
``profile_train-<device>.json`` and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import statistics
import sys
import time
from pathlib import Path

from benchmarks._common import config_fields, json_object, timed_config  # noqa: E402

SCOPES = (
    "kin_value",
    "kin_guide",
    "physics",
    "transition",
    "reset",
    "noise",
    "act",
    "buffer_insert",
    "sample",
    "critic_target",
    "critic_grad",
    "critic_opt",
    "actor_grad",
    "actor_opt",
    "targets",
)
"""The named scopes of the chunk's parts, innermost first where they nest (the env's inside no other)."""


CONTAINERS = ("while", "cond", "conditional", "call")
"""HLO ops whose events hold other ops' events (on a CPU): not counted themselves."""


def _median_ms(fn, *args, repeats: int = 7) -> float:
    """Median wall time of ``fn(*args)`` [ms] with every output ready, after one warm-up call."""
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _chained_ms(fn, x, repeats: int = 7) -> float:
    """Median wall time [ms] of ``x = fn(x)`` with ``x`` donated (an in-place update, as in the chunk)."""
    import jax

    x = jax.block_until_ready(fn(x))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x = jax.block_until_ready(fn(x))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of ``tree``."""
    import jax

    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def _cost(fn, *args) -> dict:
    """XLA's FLOP and byte counts of the compiled ``fn(*args)`` (zeros where the backend gives none)."""
    return _analysis(fn.lower(*args).compile())


def _analysis(compiled) -> dict:
    """XLA's FLOP and byte counts of a compiled program (zeros where the backend gives none)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0] if analysis else {}
    analysis = analysis or {}
    return {"flops": float(analysis.get("flops", 0.0)), "bytes": float(analysis.get("bytes accessed", 0.0))}


def device_peaks(matmul_n: int, copy_mib: int) -> dict:
    """This device's measured ceilings: float32 matmul FLOP/s at the default and the highest precision,
    and memory bandwidth (bytes read + written per second by a large elementwise op)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (matmul_n, matmul_n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (matmul_n, matmul_n), jnp.float32)
    out = {}
    for name, precision in (("default", None), ("highest", jax.lax.Precision.HIGHEST)):
        mm = jax.jit(lambda x, y, p=precision: jnp.dot(x, y, precision=p))
        out[f"matmul_{name}_tflops"] = 2 * matmul_n**3 / (_median_ms(mm, a, b) * 1e-3) / 1e12
    n = copy_mib * 2**20 // 4
    x = jax.random.normal(jax.random.PRNGKey(2), (n,), jnp.float32)
    copy = jax.jit(lambda v: v * 1.0001 + 1.0)
    out["bandwidth_gb_s"] = 2 * 4 * n / (_median_ms(copy, x) * 1e-3) / 1e9
    out["matmul_n"], out["copy_mib"] = matmul_n, copy_mib
    return out


def _unwrap(part: str) -> str:
    """``vmap(vmap(name))`` -> ``name``: a scope traced under ``jax.vmap`` carries the transform's name."""
    while part.startswith("vmap(") and part.endswith(")"):
        part = part[5:-1]
    return part


def _scope_of(op_name: str) -> str | None:
    parts = [_unwrap(p) for p in op_name.split("/")]
    for scope in SCOPES:  # the innermost labelled part of the op's path
        if scope in parts:
            return scope
    return None


def hlo_scopes(hlo_text: str) -> dict[str, str]:
    """Instruction name -> named scope, from a compiled program's HLO text: its own ``op_name``
    metadata; for a fusion without one, the scope most of its fused instructions carry; for an
    instruction XLA made without metadata (a gradient's transposed matmul, a layout copy), the scope
    most of its operands carry (repeated until nothing changes)."""
    table: dict[str, str] = {}
    inside: dict[str, list[str]] = {}  # computation -> scopes of its instructions
    calls: dict[str, str] = {}  # instruction -> the computation it calls
    operands: dict[str, list[str]] = {}
    computation = None
    head = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
    instr = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=")
    called_by = re.compile(r"(?:calls|body|condition|to_apply|branch_computations|true_computation|false_computation)=\{?%?[\w.\-, %]+\}?")
    for line in hlo_text.splitlines():
        m = instr.match(line)
        if m is None:
            h = head.match(line)
            if h:
                computation = h.group(1)
            continue
        name = m.group(1)
        op = re.search(r'op_name="([^"]+)"', line)
        scope = _scope_of(op.group(1)) if op else None
        if scope:
            table[name] = scope
            if computation:
                inside.setdefault(computation, []).append(scope)
        called = re.search(r"calls=%?([\w.\-]+)", line)
        if called:
            calls[name] = called.group(1)
        rest = called_by.sub("", line[m.end() :].split(", metadata=")[0])
        operands[name] = [x for x in re.findall(r"%([\w.\-]+)", rest) if x != name]
    for name, computation in calls.items():
        if name not in table and inside.get(computation):
            found = inside[computation]
            table[name] = max(set(found), key=found.count)
    for _ in range(64):  # operands' scopes flow to the instructions made without metadata
        changed = False
        for name, ops in operands.items():
            if name in table:
                continue
            found = [table[o] for o in ops if o in table]
            if found:
                table[name] = max(set(found), key=found.count)
                changed = True
        if not changed:
            break
    return table


GROUPS = {
    "physics": ("physics",),
    "task": ("transition", "reset"),
    "acting": ("noise", "act"),
    "buffer": ("buffer_insert",),
    "sampling": ("sample",),
    "critic": ("critic_target", "critic_grad", "critic_opt"),
    "actor": ("actor_grad", "actor_opt", "kin_guide", "kin_value"),
    "targets": ("targets",),
    "other": ("unlabelled",),
}
"""The parts of a chunk the trace's shares are summed into (named scopes; ``other``: ops under none of them)."""

DEVICE_SKIP_LINES = ("XLA Modules", "Steps", "Launch Stats", "TraceMe", "Framework", "Source", "Host")
"""Lines of a device plane that summarise or annotate the ops (counting them would count an op twice)."""


def _op_lines(plane) -> list:
    """The lines of a trace plane whose events are the program's ops: on a device, "XLA Ops" where the
    trace has it, else its streams' kernels; on the host (a CPU program), the XLA client's threads."""
    lines = list(plane.lines)
    if plane.name.startswith("/device:"):
        ops = [line for line in lines if line.name == "XLA Ops"]
        return ops or [line for line in lines if not any(skip in line.name for skip in DEVICE_SKIP_LINES)]
    return [line for line in lines if "XLA" in line.name]


def _union_ms(intervals: list[tuple[float, float]]) -> float:
    """Total length of the union of ``(start, end)`` intervals [ns], in ms."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total / 1e6


def trace_by_scope(trace_dir: Path, scopes: dict[str, str], module_hint: str = "chunk") -> dict:
    """Device (or, on a CPU, XLA thunk) time of the traced ops of the program whose module name contains
    ``module_hint``, summed by named scope [ms] (``scopes``: :func:`hlo_scopes` of that program; an event's own
    ``tf_op`` path wins where the trace records one), with each scope's and each of :data:`GROUPS`' share of
    the ops' summed time; ``busy_ms``: the union of the ops' intervals (ops on parallel streams or threads
    overlap, so their sum may exceed it); ``module_ms``: the program's own events where the trace has them.
    Device planes are read where they hold the program's ops, the host's XLA threads otherwise (a CPU)."""
    from jax.profiler import ProfileData

    files = sorted(glob.glob(str(trace_dir / "**" / "*.xplane.pb"), recursive=True))
    if not files:
        return {"error": f"no .xplane.pb under {trace_dir}"}
    data = ProfileData.from_file(files[-1])
    loose = {name.replace(".", "_"): scope for name, scope in scopes.items()}  # kernels named after their fusions

    unlabelled: dict[str, float] = {}  # op -> ms, the largest reported (what no scope names)

    def read(planes, device: bool):
        unlabelled.clear()
        totals: dict[str, float] = {}
        spans, modules, events = [], 0.0, 0
        for plane in planes:
            for line in plane.lines:
                if line.name == "XLA Modules":
                    modules += sum(e.duration_ns for e in line.events if module_hint in e.name) / 1e6
            for line in _op_lines(plane):
                for event in line.events:
                    stats = dict(event.stats)
                    op, module = str(stats.get("hlo_op", event.name)), str(stats.get("hlo_module", ""))
                    if (module or not device) and module_hint not in module or op.split(".")[0] in CONTAINERS:
                        continue  # another program's (a device kernel without the annotation is the traced chunk's), or a loop or branch holding ops counted inside it
                    path = str(stats.get("tf_op", ""))
                    name = (_scope_of(path) if "/" in path else None) or scopes.get(op) or loose.get(op.replace(".", "_"), "unlabelled")
                    totals[name] = totals.get(name, 0.0) + event.duration_ns / 1e6
                    if name == "unlabelled":
                        unlabelled[op] = unlabelled.get(op, 0.0) + event.duration_ns / 1e6
                    spans.append((event.start_ns, event.start_ns + event.duration_ns))
                    events += 1
        return totals, spans, modules, events

    device = [plane for plane in data.planes if plane.name.startswith("/device:")]
    totals, spans, modules, events = read(device, True)
    where = "device"
    if not events:  # a CPU program: its thunks run on the host's XLA threads
        totals, spans, modules, events = read([plane for plane in data.planes if not plane.name.startswith("/device:")], False)
        where = "host XLA threads"
    summed = sum(totals.values())
    share = {k: v / summed for k, v in totals.items()} if summed else {}
    groups = {g: sum(totals.get(name, 0.0) for name in names) for g, names in GROUPS.items()}
    out = {
        "file": files[-1],
        "read_from": where,
        "events": events,
        "ms": dict(sorted(totals.items(), key=lambda kv: -kv[1])),
        "share": dict(sorted(share.items(), key=lambda kv: -kv[1])),
        "groups_ms": groups,
        "groups_share": {g: v / summed if summed else 0.0 for g, v in groups.items()},
        "summed_ms": summed,
        "busy_ms": _union_ms(spans),
    }
    if modules:
        out["module_ms"] = modules
    out["top_unlabelled_ms"] = dict(sorted(unlabelled.items(), key=lambda kv: -kv[1])[:12])
    return out


def trace_chunk(chunk, state, trace_dir: Path, chunks: int, chunk_steps: int):
    """``chunks`` calls of the compiled ``chunk`` under ``jax.profiler`` into ``trace_dir``, summed by named
    scope (:func:`trace_by_scope` over :func:`hlo_scopes` of the same executable); per env step, and the
    traced calls' wall time, of which the device was busy ``busy_ms`` (the rest: the host, launches, waits)."""
    import jax

    scopes = hlo_scopes(chunk.as_text())
    jax.block_until_ready(state)
    jax.profiler.start_trace(str(trace_dir))
    t0 = time.perf_counter()
    for _ in range(chunks):
        state, metrics = chunk(state)
    jax.block_until_ready((state, metrics))
    wall_ms = (time.perf_counter() - t0) * 1e3
    jax.profiler.stop_trace()
    traced = trace_by_scope(trace_dir, scopes)
    if "ms" in traced:
        steps = chunks * chunk_steps
        traced.update(chunks=chunks, wall_ms=wall_ms, wall_ms_per_env_step=wall_ms / steps)
        traced["ms_per_env_step"] = {k: v / steps for k, v in traced["ms"].items()}
        traced["groups_ms_per_env_step"] = {k: v / steps for k, v in traced["groups_ms"].items()}
        traced["busy_share_of_wall"] = traced["busy_ms"] / wall_ms
    return state, traced


def profile(
    num_envs: int,
    seeds: int,
    chunks: int,
    chunk_steps: int,
    overrides: dict,
    trace_dir: Path | None,
    trace_only: bool = False,
    trace_chunks: int = 2,
) -> dict:
    import jax
    import jax.numpy as jnp
    import optax

    from ddpg_jax.learn import buffer
    from ddpg_jax.learn.learner import soft_update
    from ddpg_jax.learn.trainer import Trainer

    trainer = Trainer(timed_config(num_envs, chunk_steps, chunks + 4 + trace_chunks, seeds, overrides))
    tc, env, learner = trainer.config, trainer.env, trainer.learner
    many = trainer.runs is not None
    per_run = (lambda f: jax.vmap(f)) if many else (lambda f: f)  # noqa: E731
    state = trainer.init()
    t0 = time.perf_counter()
    chunk = trainer.train_chunk.lower(state).compile()  # one executable: timed, traced, and its HLO read
    state, metrics = chunk(state)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    state, metrics = chunk(state)
    jax.block_until_ready(metrics)

    # 1. the chunk, device time and with the loop's host work
    device, host = [], []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, metrics = chunk(state)
        jax.block_until_ready(metrics)
        device.append(time.perf_counter() - t0)
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, metrics = chunk(state)
        jax.device_get(metrics)
        host.append(time.perf_counter() - t0)
    chunk_ms = statistics.median(device) * 1e3 / chunk_steps
    host_ms = statistics.median(host) * 1e3 / chunk_steps
    out = {
        "num_envs": num_envs,
        "seeds": seeds,
        "batch_size": tc.batch_size,
        "updates_per_env_step": tc.updates_per_event / tc.update_every,
        "chunk_steps": chunk_steps,
        "compile_plus_first_chunk_s": compile_s,
        "chunk_ms_per_env_step": chunk_ms,
        "chunk_with_host_ms_per_env_step": host_ms,
        "host_ms_per_env_step": host_ms - chunk_ms,
        "transitions_per_s": seeds * num_envs / (chunk_ms * 1e-3),
    }
    if trace_dir is not None:
        state, out["trace"] = trace_chunk(chunk, state, trace_dir / f"k{seeds}", trace_chunks, chunk_steps)
    if trace_only:
        return out

    # 2. the parts, each jitted on its own
    ups = tc.updates_per_event / tc.update_every
    actions = jnp.zeros(state.env.obs.shape[:-1] + (env.action_size,), jnp.float32)

    def bare_physics(env_state):
        def one(s):
            q, _ = env.physics.joints(s.physics)
            return env.physics.step(s.physics, q, s.task.payload_mass)

        return jax.vmap(one)(env_state)

    def env_step(env_state, hp, a):
        weights = trainer.task_weights(hp)
        return jax.vmap(lambda s, x: env.step(s, x, weights))(env_state, a)

    def act(ls, env_state, hp, key):
        noise = trainer.noise_std(jnp.zeros((), jnp.int32), hp) * jax.random.normal(key, env_state.obs.shape[:-1] + (env.action_size,))
        return jnp.clip(learner.policy(ls.actor, env_state.obs, trainer.learner_hp(hp)) + noise, -1.0, 1.0)

    def insert(buf, env_state, a):
        return buffer.insert(
            buf,
            env_state.obs,
            a,
            env_state.reward,
            env_state.info["final_obs"],
            env_state.terminated,
            env_state.truncated,
            env_state.info["achieved"],
            env_state.metrics["tcp_speed"],
        )

    def draw(buf, hp, key):
        return trainer.sample(buf, key, hp)

    def update(ls, batch, hp, key):
        return learner.update(ls, batch, key, hp=trainer.learner_hp(hp))

    def critic_step(ls, batch, hp, key):
        lhp = trainer.learner_hp(hp)
        target = learner.td_target(ls, batch, key, lhp)
        (_, _), grads = jax.value_and_grad(learner.critic_loss, has_aux=True)(ls.critic, target, batch, lhp)
        upd, opt = learner.critic_tx.update(grads, ls.critic_opt, ls.critic)
        return optax.apply_updates(ls.critic, upd), opt

    def actor_step(ls, batch, hp):
        lhp = trainer.learner_hp(hp)
        next_obs1 = batch.get("next_obs1") if tc.learner.smoothness_penalty else None
        grads = jax.grad(learner.actor_loss)(ls.actor, ls.critic, batch["obs"], next_obs1, lhp)
        upd, opt = learner.actor_tx.update(grads, ls.actor_opt, ls.actor)
        return optax.apply_updates(ls.actor, upd), opt

    def targets(ls, hp):
        tau = hp["tau"]
        return soft_update(ls.target_actor, ls.actor, tau), soft_update(ls.target_critic, ls.critic, tau)

    keys = jax.random.split(jax.random.PRNGKey(0), seeds) if many else jax.random.PRNGKey(0)
    j = {name: jax.jit(per_run(fn)) for name, fn in [("bare_physics", bare_physics), ("critic_step", critic_step)]}
    j.update(
        env_step=jax.jit(per_run(env_step)),
        act=jax.jit(per_run(act)),
        insert=jax.jit(per_run(insert), donate_argnums=0),
        draw=jax.jit(per_run(draw)),
        update=jax.jit(per_run(update)),
        actor_step=jax.jit(per_run(actor_step)),
        targets=jax.jit(per_run(targets)),
    )
    ls, hp, env_state = state.learner, state.hparams, state.env
    buf = jax.tree.map(jnp.copy, state.buffer)  # the insert below donates its copy
    batch = j["draw"](buf, hp, keys)
    stepped = j["env_step"](env_state, hp, actions)
    parts = {
        "bare_physics": _median_ms(j["bare_physics"], env_state),
        "env_step": _median_ms(j["env_step"], env_state, hp, actions),
        "act": _median_ms(j["act"], ls, env_state, hp, keys),
        "draw": _median_ms(j["draw"], buf, hp, keys),
        "insert": _chained_ms(lambda b: j["insert"](b, stepped, actions), buf),
        "update": _median_ms(j["update"], ls, batch, hp, keys),
        "critic_step": _median_ms(j["critic_step"], ls, batch, hp, keys),
        "actor_step": _median_ms(j["actor_step"], ls, batch, hp),
        "targets": _median_ms(j["targets"], ls, hp),
    }
    estimate = parts["act"] + parts["env_step"] + parts["insert"] + ups * (parts["draw"] + parts["update"])

    # 3. XLA's counts of one update and of the chunk
    update_cost = _cost(j["update"], ls, batch, hp, keys)
    # the fewest bytes an update must move: its inputs read once (learner state, minibatch), its outputs written once
    update_cost["min_bytes"] = float(2 * tree_bytes(ls) + tree_bytes(batch))
    chunk_cost = _analysis(chunk)
    out.update({
        "parts_ms": parts,
        "parts_estimate_ms_per_env_step": estimate,
        "update_ms_per_env_step": ups * (parts["draw"] + parts["update"]),
        "env_ms_per_env_step": parts["env_step"],
        "physics_share_of_env_step": parts["bare_physics"] / max(parts["env_step"], 1e-9),
        "update_cost": update_cost,
        "chunk_cost_per_env_step": {k: v / chunk_steps for k, v in chunk_cost.items()},
        "update_flops_per_env_step": ups * update_cost["flops"],
        "update_bytes_per_env_step": ups * update_cost["min_bytes"],
        "update_xla_bytes_per_env_step": ups * update_cost["bytes"],
    })  # fmt: skip
    return out


def roofline(row: dict, peaks: dict) -> dict:
    """The update's floor per env step from its FLOPs and bytes at this device's peaks, against its
    measured time (the larger of the two floors bounds it)."""
    flop_floor = row["update_flops_per_env_step"] / (peaks["matmul_highest_tflops"] * 1e12) * 1e3
    flop_floor_fast = row["update_flops_per_env_step"] / (peaks["matmul_default_tflops"] * 1e12) * 1e3
    byte_floor = row["update_bytes_per_env_step"] / (peaks["bandwidth_gb_s"] * 1e9) * 1e3
    floor = max(flop_floor, byte_floor)
    return {
        "update_flop_floor_ms": flop_floor,
        "update_flop_floor_default_precision_ms": flop_floor_fast,
        "update_byte_floor_ms": byte_floor,
        "update_bound": "flops" if flop_floor >= byte_floor else "bytes",
        "update_measured_over_floor": row["update_ms_per_env_step"] / max(floor, 1e-12),
    }


NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="
"""The XLA flag a traced profile runs under: no GPU command buffers, so every kernel is its own traced op."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8], help="runs per program to profile (default 1 8)")
    p.add_argument("--chunks", type=int, default=3, help="timed chunks per measurement")
    p.add_argument("--chunk-steps", type=int, default=50)
    p.add_argument("--backend", default="mjx", choices=["mjx", "rigid", "kinematic"])
    p.add_argument("--overrides", type=json_object, default={}, help="JSON object of TrainConfig fields")
    p.add_argument("--trace", type=Path, default=None, help="also trace --trace-chunks chunks per K into this folder")
    p.add_argument("--trace-chunks", type=int, default=2, help="chunks traced per K (default 2)")
    p.add_argument("--trace-only", action="store_true", help="with --trace: the chunk's timing and its trace, not the parts timed alone")
    p.add_argument("--matmul-n", type=int, default=0, help="size of the peak-FLOP/s matmul (0: 8192 on a GPU, 1024 on a CPU)")
    p.add_argument("--copy-mib", type=int, default=0, help="size of the bandwidth test (0: 1024 MiB on a GPU, 64 on a CPU)")
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    if args.trace_only and args.trace is None:
        p.error("--trace-only needs --trace DIR")
    for name in ("num_envs", "chunks", "chunk_steps", "trace_chunks"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)} is not allowed: a positive integer")
    if any(k < 1 for k in args.seeds):
        p.error(f"--seeds {args.seeds} is not allowed: positive integers")
    try:
        overrides = config_fields({"backend": args.backend, **args.overrides})
    except ValueError as err:
        p.error(str(err))
    if args.trace is not None:
        # XLA's GPU command buffers (CUDA graphs) run many kernels as one traced event (`command_buffer_<n>`),
        # which no scope can be read from: a traced profile turns them off, before JAX starts (the JSON's
        # device record keeps the flags; the timing then is that of the program without them).
        from ddpg_jax.core import utils

        os.environ["XLA_FLAGS"] = utils.with_xla_flag(os.environ.get("XLA_FLAGS", ""), NO_COMMAND_BUFFERS)

    import jax

    from benchmarks._common import device_info, save_results

    gpu = jax.default_backend() != "cpu"
    peaks = None if args.trace_only else device_peaks(args.matmul_n or (8192 if gpu else 1024), args.copy_mib or (1024 if gpu else 64))
    rows = []
    for k in args.seeds:
        row = profile(args.num_envs, k, args.chunks, args.chunk_steps, overrides, args.trace, args.trace_only, args.trace_chunks)
        if peaks is not None:
            row["roofline"] = roofline(row, peaks)
        rows.append(row)
        print(f"K = {k}: {row['chunk_ms_per_env_step']:.3f} ms per env step, {row['transitions_per_s']:,.0f} transitions/s", flush=True)
    payload = {"backend": args.backend, "overrides": args.overrides, "peaks": peaks, "rows": rows}
    path = save_results("profile_train", payload, args.out_dir, info=device_info())
    print(render(rows, peaks))
    print(f"saved {path}")
    return 0


def render(rows: list[dict], peaks: dict | None) -> str:
    """The parts timed alone (where measured) and the trace's shares by part (where traced), as Markdown."""
    headers = ["part [ms per call]", *(f"K = {r['seeds']}" for r in rows)]
    lines = []
    if all("parts_ms" in r for r in rows):
        names = list(rows[0]["parts_ms"])
        table = [[name, *(f"{r['parts_ms'][name]:.3f}" for r in rows)] for name in names]
        table += [
            ["estimate per env step", *(f"{r['parts_estimate_ms_per_env_step']:.3f}" for r in rows)],
            ["chunk per env step (device)", *(f"{r['chunk_ms_per_env_step']:.3f}" for r in rows)],
            ["chunk per env step (with host)", *(f"{r['chunk_with_host_ms_per_env_step']:.3f}" for r in rows)],
            ["update GFLOP per env step", *(f"{r['update_flops_per_env_step'] / 1e9:.2f}" for r in rows)],
            [
                "update floor [ms] (bound)",
                *(
                    f"{max(r['roofline']['update_flop_floor_ms'], r['roofline']['update_byte_floor_ms']):.3f} ({r['roofline']['update_bound']})"
                    for r in rows
                ),
            ],
            ["update measured / floor", *(f"{r['roofline']['update_measured_over_floor']:.1f}" for r in rows)],
        ]
        lines += ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
        lines += ["| " + " | ".join(line) + " |" for line in table]
        lines.append(
            f"peaks: matmul {peaks['matmul_default_tflops']:.1f} TFLOP/s (default precision), {peaks['matmul_highest_tflops']:.1f} (highest); memory {peaks['bandwidth_gb_s']:.0f} GB/s"
        )
    traced = [r for r in rows if "groups_share" in r.get("trace", {})]
    if traced:
        head = ["share of the chunk's traced op time", *(f"K = {r['seeds']}" for r in traced)]
        lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for group in GROUPS:
            cells = [f"{r['trace']['groups_share'][group]:.1%} ({r['trace']['groups_ms_per_env_step'][group]:.3f} ms)" for r in traced]
            lines.append("| " + " | ".join([group, *cells]) + " |")
        lines.append(
            "| "
            + " | ".join(
                [
                    "ops' time per env step [ms]",
                    *(f"{r['trace']['summed_ms'] / (r['trace']['chunks'] * r['chunk_steps']):.3f}" for r in traced),
                ]
            )
            + " |"
        )
        lines.append("| " + " | ".join(["wall per env step [ms]", *(f"{r['trace']['wall_ms_per_env_step']:.3f}" for r in traced)]) + " |")
        lines.append("| " + " | ".join(["device busy / wall", *(f"{r['trace']['busy_share_of_wall']:.1%}" for r in traced)]) + " |")
        for r in traced:
            t = r["trace"]
            lines.append(f"trace K = {r['seeds']}: {t['events']} events read from the {t['read_from']}, {t['file']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
