"""Where a training program's time goes: per env step, each part of the jitted chunk, against a roofline.

    python benchmarks/profile_train.py --num-envs 1024 --seeds 1 8             # one GPU: K = 1 and K = 8
    python benchmarks/profile_train.py --num-envs 1024 --seeds 1 --trace DIR    # also a jax.profiler trace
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

With ``--trace DIR`` one chunk runs under ``jax.profiler`` (view it with TensorBoard or Perfetto);
its device events are summed by the named scopes the trainer, learner and env put on their parts
(``physics``, ``transition``, ``reset``, ``noise``, ``act``, ``buffer_insert``, ``sample``,
``critic_target``, ``critic_grad``, ``critic_opt``, ``actor_grad``, ``actor_opt``, ``targets``) via the
compiled program's HLO metadata. Saves ``profile_train-<device>.json`` and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import glob
import re
import statistics
import sys
import time
from pathlib import Path

from benchmarks._common import config_fields, json_object, timed_config  # noqa: E402

SCOPES = (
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
    analysis = fn.lower(*args).compile().cost_analysis()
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
    metadata, or for a fusion without one, the scope most of its fused instructions carry."""
    table: dict[str, str] = {}
    inside: dict[str, list[str]] = {}  # computation -> scopes of its instructions
    calls: dict[str, str] = {}  # instruction -> the computation it calls
    computation = None
    head = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
    instr = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=")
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
    for name, computation in calls.items():
        if name not in table and inside.get(computation):
            found = inside[computation]
            table[name] = max(set(found), key=found.count)
    return table


def trace_by_scope(trace_dir: Path, scopes: dict[str, str], module_hint: str = "chunk") -> dict:
    """Device (or, on a CPU, XLA thunk) time of the traced events, summed by named scope [ms]."""
    from jax.profiler import ProfileData

    files = sorted(glob.glob(str(trace_dir / "**" / "*.xplane.pb"), recursive=True))
    if not files:
        return {"error": f"no .xplane.pb under {trace_dir}"}
    data = ProfileData.from_file(files[-1])
    totals: dict[str, float] = {}
    events = 0
    for plane in data.planes:
        device = plane.name.startswith("/device:")
        for line in plane.lines:
            if not device and "XLA" not in line.name:
                continue
            for event in line.events:
                stats = dict(event.stats)
                op, module = stats.get("hlo_op", event.name), str(stats.get("hlo_module", ""))
                if module_hint not in module or op.split(".")[0] in CONTAINERS:
                    continue  # another program's, or a loop or branch that holds the ops counted inside it
                name = scopes.get(op, "unlabelled")
                totals[name] = totals.get(name, 0.0) + event.duration_ns / 1e6
                events += 1
    return {"file": files[-1], "events": events, "ms": dict(sorted(totals.items(), key=lambda kv: -kv[1]))}


def profile(num_envs: int, seeds: int, chunks: int, chunk_steps: int, overrides: dict, trace_dir: Path | None) -> dict:
    import jax
    import jax.numpy as jnp
    import optax

    from ddpg_jax.learn import buffer
    from ddpg_jax.learn.learner import soft_update
    from ddpg_jax.learn.trainer import Trainer

    trainer = Trainer(timed_config(num_envs, chunk_steps, chunks + 4, seeds, overrides))
    tc, env, learner = trainer.config, trainer.env, trainer.learner
    many = trainer.runs is not None
    per_run = (lambda f: jax.vmap(f)) if many else (lambda f: f)  # noqa: E731
    state = trainer.init()
    t0 = time.perf_counter()
    state, metrics = trainer.train_chunk(state)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    state, metrics = trainer.train_chunk(state)
    jax.block_until_ready(metrics)

    # 1. the chunk, device time and with the loop's host work
    device, host = [], []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, metrics = trainer.train_chunk(state)
        jax.block_until_ready(metrics)
        device.append(time.perf_counter() - t0)
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, metrics = trainer.train_chunk(state)
        jax.device_get(metrics)
        host.append(time.perf_counter() - t0)
    chunk_ms = statistics.median(device) * 1e3 / chunk_steps
    host_ms = statistics.median(host) * 1e3 / chunk_steps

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
    chunk_cost = _cost(trainer.train_chunk, state)
    out = {
        "num_envs": num_envs,
        "seeds": seeds,
        "batch_size": tc.batch_size,
        "updates_per_env_step": ups,
        "chunk_steps": chunk_steps,
        "compile_plus_first_chunk_s": compile_s,
        "chunk_ms_per_env_step": chunk_ms,
        "chunk_with_host_ms_per_env_step": host_ms,
        "host_ms_per_env_step": host_ms - chunk_ms,
        "transitions_per_s": seeds * num_envs / (chunk_ms * 1e-3),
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
    }
    if trace_dir is not None:
        run_dir = trace_dir / f"k{seeds}"
        jax.profiler.start_trace(str(run_dir))
        state, metrics = trainer.train_chunk(state)
        jax.block_until_ready(metrics)
        jax.profiler.stop_trace()
        scopes = hlo_scopes(trainer.train_chunk.lower(state).compile().as_text())
        traced = trace_by_scope(run_dir, scopes)
        if "ms" in traced:
            traced["ms_per_env_step"] = {k: v / chunk_steps for k, v in traced["ms"].items()}
        out["trace"] = traced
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8], help="runs per program to profile (default 1 8)")
    p.add_argument("--chunks", type=int, default=3, help="timed chunks per measurement")
    p.add_argument("--chunk-steps", type=int, default=50)
    p.add_argument("--backend", default="mjx", choices=["mjx", "rigid", "kinematic"])
    p.add_argument("--overrides", type=json_object, default={}, help="JSON object of TrainConfig fields")
    p.add_argument("--trace", type=Path, default=None, help="also trace one chunk per K into this folder")
    p.add_argument("--matmul-n", type=int, default=0, help="size of the peak-FLOP/s matmul (0: 8192 on a GPU, 1024 on a CPU)")
    p.add_argument("--copy-mib", type=int, default=0, help="size of the bandwidth test (0: 1024 MiB on a GPU, 64 on a CPU)")
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    for name in ("num_envs", "chunks", "chunk_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)} is not allowed: a positive integer")
    if any(k < 1 for k in args.seeds):
        p.error(f"--seeds {args.seeds} is not allowed: positive integers")
    try:
        overrides = config_fields({"backend": args.backend, **args.overrides})
    except ValueError as err:
        p.error(str(err))

    import jax

    from benchmarks._common import device_info, save_results

    gpu = jax.default_backend() != "cpu"
    peaks = device_peaks(args.matmul_n or (8192 if gpu else 1024), args.copy_mib or (1024 if gpu else 64))
    rows = []
    for k in args.seeds:
        row = profile(args.num_envs, k, args.chunks, args.chunk_steps, overrides, args.trace)
        row["roofline"] = roofline(row, peaks)
        rows.append(row)
        print(f"K = {k}: {row['chunk_ms_per_env_step']:.3f} ms per env step, {row['transitions_per_s']:,.0f} transitions/s", flush=True)
    payload = {"backend": args.backend, "overrides": args.overrides, "peaks": peaks, "rows": rows}
    path = save_results("profile_train", payload, args.out_dir, info=device_info())
    headers = ["part [ms per call]", *(f"K = {r['seeds']}" for r in rows)]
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
    print("| " + " | ".join(headers) + " |\n|" + "---|" * len(headers))
    for line in table:
        print("| " + " | ".join(line) + " |")
    print(
        f"peaks: matmul {peaks['matmul_default_tflops']:.1f} TFLOP/s (default precision), {peaks['matmul_highest_tflops']:.1f} (highest); memory {peaks['bandwidth_gb_s']:.0f} GB/s"
    )
    for r in rows:
        if "trace" in r and "ms_per_env_step" in r["trace"]:
            top = ", ".join(f"{k} {v:.3f}" for k, v in list(r["trace"]["ms_per_env_step"].items())[:8])
            print(f"trace K = {r['seeds']} [ms per env step]: {top}")
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
