"""Data-parallel training throughput against the device count: weak and strong scaling.

    python benchmarks/multidevice.py                                   # every visible GPU, default preset
    python benchmarks/multidevice.py --virtual-cpu-devices 4 --backend kinematic \\
        --envs-per-device 16 --batch-per-device 64 --hidden 32 32 --chunk-steps 20   # CPU smoke

For each device count D (``TrainConfig.devices``, ddpg_jax/learn/parallel.py) the full training chunk
(env steps, replay, updates) is compiled and run once (compile time reported apart), run once more,
then timed over ``--chunks`` chunks (median chunk time):

- weak scaling: envs and batch per device fixed (``num_envs = D x --envs-per-device``,
  ``batch_size = D x --batch-per-device``): ideal transitions/s grow D-fold;
- strong scaling: global sizes fixed (``--global-envs``, ``--global-batch``; default the weak
  sizes at the largest D): ideal chunk time shrinks D-fold.

Speed-up is throughput(D) / throughput(1); efficiency is speed-up / D (1.0 = perfect scaling) in
both modes. Updates/s counts global updates (each of the global batch); samples/s is updates/s x
batch. ``--virtual-cpu-devices N`` splits the CPU into N virtual devices: they share the machine's
cores, so those figures show the overhead of sharding and collectives, not a speed-up. Saves JSON
under benchmarks/results/ and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def measure(devices: int, num_envs: int, batch_size: int, chunks: int, chunk_steps: int, overrides: dict) -> dict:
    """Throughput of the training chunk on ``devices`` devices (compile excluded)."""
    import jax

    from ddpg_jax.learn.config import preset_config
    from ddpg_jax.learn.trainer import Trainer

    # total_steps only sets the noise schedule's length: fixed, so --chunks does not change the program.
    cfg = preset_config(
        "default",
        devices=devices,
        num_envs=num_envs,
        batch_size=batch_size,
        chunk_steps=chunk_steps,
        warmup_steps=0,
        total_steps=num_envs * chunk_steps * 1000,
        **overrides,
    )
    trainer = Trainer(cfg)  # validates first: an indivisible size is refused here
    state = trainer.init()
    t0 = time.perf_counter()
    state, m = trainer.train_chunk(state)  # compile + first chunk (fills the first batch_size rows)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    state, m = trainer.train_chunk(state)  # updates run from here on
    jax.block_until_ready(m)
    updates0 = int(m["updates"])
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, m = trainer.train_chunk(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    updates_per_chunk = (int(m["updates"]) - updates0) / chunks
    chunk_s = statistics.median(times)
    return {
        "devices": devices,
        "num_envs": num_envs,
        "envs_per_device": num_envs // devices,
        "batch_size": batch_size,
        "batch_per_device": batch_size // devices,
        "updates_per_step": cfg.updates_per_step,
        "compile_plus_first_chunk_s": compile_s,
        "chunk_s": chunk_s,
        "chunk_times_s": times,
        "env_steps_per_s": chunk_steps / chunk_s,
        "transitions_per_s": chunk_steps * num_envs / chunk_s,
        "updates_per_s": updates_per_chunk / chunk_s,
        "samples_per_s": updates_per_chunk * batch_size / chunk_s,
    }


def add_efficiency(rows: list[dict]) -> None:
    """Speed-up and efficiency of each row against the 1-device row of its mode (in place)."""
    base = {r["mode"]: r for r in rows if r.get("devices") == 1 and "error" not in r}
    for r in rows:
        b = base.get(r["mode"])
        if b is None or "error" in r:
            continue
        r["speedup"] = r["transitions_per_s"] / b["transitions_per_s"]
        r["efficiency"] = r["speedup"] / r["devices"]


def default_devices(available: int) -> list[int]:
    """1, 2, 4, ... up to the devices JAX sees, and that count itself."""
    counts, d = [], 1
    while d <= available:
        counts.append(d)
        d *= 2
    return counts if counts[-1] == available else counts + [available]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--devices", type=int, nargs="+", default=None, help="device counts (default: 1, 2, 4, ... up to all)")
    p.add_argument("--envs-per-device", type=int, default=1024, help="weak scaling: envs per device")
    p.add_argument("--batch-per-device", type=int, default=2048, help="weak scaling: minibatch per device")
    p.add_argument("--global-envs", type=int, default=None, help="strong scaling: envs in all (default: weak size at the largest count)")
    p.add_argument("--global-batch", type=int, default=None, help="strong scaling: batch in all (default: weak size at the largest count)")
    p.add_argument("--modes", nargs="+", default=["weak", "strong"], choices=["weak", "strong"])
    p.add_argument("--chunks", type=int, default=3, help="timed chunks per point (median reported)")
    p.add_argument("--chunk-steps", type=int, default=50)
    p.add_argument("--updates-per-step", type=float, default=None, help="default: the preset's")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="network widths (default: the preset's)")
    p.add_argument("--backend", default="mjx", choices=["mjx", "rigid", "kinematic"])
    p.add_argument(
        "--virtual-cpu-devices", type=int, default=0, help="run on the CPU split into this many virtual devices (set before JAX starts)"
    )
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    for name in ("envs_per_device", "batch_per_device", "chunks", "chunk_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)} is not allowed: a positive integer")
    from ddpg_jax.core import utils  # imports no JAX: XLA_FLAGS set below still applies

    if args.virtual_cpu_devices:
        if "jax" in sys.modules:
            p.error("--virtual-cpu-devices must be set before JAX starts (run this script directly)")
        os.environ["JAX_PLATFORMS"] = "cpu"
        count = f"--xla_force_host_platform_device_count={args.virtual_cpu_devices}"
        os.environ["XLA_FLAGS"] = utils.with_xla_flag(os.environ.get("XLA_FLAGS", ""), count)

    utils.enable_compilation_cache()
    import jax

    from benchmarks._common import device_info, markdown_table, save_results

    info = device_info()
    available = jax.device_count()
    counts = args.devices or default_devices(available)
    bad = [d for d in counts if not 1 <= d <= available]
    if bad:
        p.error(f"--devices {bad} is not allowed: counts in [1, {available}] (the devices JAX sees)")
    if 1 not in counts:
        counts = [1, *counts]  # the baseline of speed-up and efficiency
    counts = sorted(set(counts))
    global_envs = args.global_envs or args.envs_per_device * counts[-1]
    global_batch = args.global_batch or args.batch_per_device * counts[-1]
    overrides = {"backend": args.backend}
    if args.updates_per_step is not None:
        overrides["updates_per_step"] = args.updates_per_step
    if args.hidden:
        overrides["hidden"] = tuple(args.hidden)
    virtual = info["backend"] == "cpu" and available > 1
    note = (
        f"{available} virtual CPU devices share this machine's {os.cpu_count()} cores (XLA runs each device's program "
        "on its own thread): they measure the overhead of sharding and collectives; up to the core count the CPU's "
        "otherwise idle cores add throughput, beyond it nothing does. Not a GPU speed-up"
        if virtual
        else None
    )

    rows = []
    for mode in args.modes:
        for d in counts:
            envs, batch = (d * args.envs_per_device, d * args.batch_per_device) if mode == "weak" else (global_envs, global_batch)
            try:
                row = {"mode": mode, **measure(d, envs, batch, args.chunks, args.chunk_steps, overrides)}
            except Exception as err:  # an indivisible size or out of memory: record and go on
                row = {
                    "mode": mode,
                    "devices": d,
                    "num_envs": envs,
                    "batch_size": batch,
                    "error": f"{type(err).__name__}: {str(err)[:300]}",
                }
            rows.append(row)
            print({k: v for k, v in row.items() if k != "chunk_times_s"}, flush=True)
    add_efficiency(rows)
    payload = {
        "backend": args.backend,
        "chunk_steps": args.chunk_steps,
        "chunks": args.chunks,
        "overrides": overrides,
        "virtual_cpu_devices": virtual,
        "note": note,
        "load_average_1_5_15min": os.getloadavg(),
        "rows": rows,
    }
    path = save_results("multidevice", payload, args.out_dir, info=info)
    changed = ", ".join(f"{k} {v}" for k, v in overrides.items() if k != "backend")
    print(
        f"\ndata-parallel training on {info['device_kind']} x{available} ({args.backend}, default preset"
        f"{'; ' + changed if changed else ''}; chunks of {args.chunk_steps} env steps)\n"
    )
    rounded = [{k: round(v) if k.endswith("_per_s") else v for k, v in r.items()} for r in rows]  # whole numbers read better
    print(
        markdown_table(
            rounded,
            [
                ("mode", "mode"),
                ("devices", "devices"),
                ("envs", "num_envs"),
                ("envs/dev", "envs_per_device"),
                ("batch", "batch_size"),
                ("transitions/s", "transitions_per_s"),
                ("updates/s", "updates_per_s"),
                ("samples/s", "samples_per_s"),
                ("speed-up", "speedup"),
                ("efficiency", "efficiency"),
                ("compile + 1st chunk [s]", "compile_plus_first_chunk_s"),
                ("error", "error"),
            ],
        )
    )
    if note:
        print(f"\nnote: {note}.")
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
