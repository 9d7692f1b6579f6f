"""Throughput of the full training loop (env + replay + updates) against the number of envs.

    python benchmarks/train_throughput.py                       # 256 1024 4096 16384 on the GPU
    python benchmarks/train_throughput.py --num-envs 8 --chunks 2 --chunk-steps 5   # CPU smoke
    python benchmarks/train_throughput.py --overrides '{"critic_hidden": [512, 512]}'  # a variant
    python benchmarks/train_throughput.py --num-envs 1024 --seeds 1 2 4 8 16       # runs per program

For each size: the default preset's jitted chunk (``chunk_steps`` env steps with their updates) is
compiled and run once (compile time reported apart), then timed over ``chunks`` chunks after the
learning starts (warm-up of random actions excluded). Reports env steps/s, transitions/s and
updates/s; saves JSON under benchmarks/results/ and prints a Markdown table. With ``--seeds``,
each size also runs K seeds in one vmapped program: the aggregate transitions/s of the K runs, its
ratio to one run's (what several runs per program gain per device-minute) and the compile seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from benchmarks._common import config_fields, json_object, timed_config  # noqa: E402


def measure(num_envs: int, chunks: int, chunk_steps: int, overrides: dict, seeds: int = 1) -> dict:
    import jax

    from ddpg_jax.learn.trainer import Trainer

    cfg = timed_config(num_envs, chunk_steps, chunks + 2, seeds, overrides)
    trainer = Trainer(cfg)
    state = trainer.init()
    t0 = time.perf_counter()
    state, m = trainer.train_chunk(state)  # compile + first chunk (fills batch_size rows first)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    state, m = trainer.train_chunk(state)
    jax.block_until_ready(m)
    updates0 = int(jax.numpy.max(m["updates"]))
    t0 = time.perf_counter()
    for _ in range(chunks):
        state, m = trainer.train_chunk(state)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    updates = int(jax.numpy.max(m["updates"])) - updates0
    env_steps = chunks * chunk_steps
    return {
        "num_envs": num_envs,
        "seeds": seeds,
        "aggregate_transitions_per_s": seeds * env_steps * num_envs / dt,
        "batch_size": cfg.batch_size,
        "updates_per_step": cfg.updates_per_step,
        "compile_plus_first_chunk_s": compile_s,
        "seconds": dt,
        "env_steps_per_s": env_steps / dt,
        "transitions_per_s": env_steps * num_envs / dt,
        "updates_per_s": updates / dt,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024, 4096, 16384])
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--seeds", type=int, nargs="+", default=[1], help="runs per program (vmapped): one row per count and size")
    p.add_argument("--chunk-steps", type=int, default=50)
    p.add_argument("--backend", default="mjx", choices=["mjx", "rigid", "kinematic"])
    p.add_argument("--overrides", type=json_object, default={}, help="JSON object of TrainConfig fields over the default preset")
    p.add_argument(
        "--deterministic",
        action="store_true",
        help="XLA's run-to-run deterministic GPU kernels (utils.request_deterministic_ops), as scripts/train.py --deterministic",
    )
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    overrides = config_fields(args.overrides)
    from ddpg_jax.core import utils

    if args.deterministic:
        utils.request_deterministic_ops()
    utils.enable_compilation_cache()
    from benchmarks._common import device_info, markdown_table, save_results

    info = device_info()
    rows = []
    for n in args.num_envs:
        for k in args.seeds:
            try:
                row = measure(n, args.chunks, args.chunk_steps, {"backend": args.backend, **overrides}, seeds=k)
            except Exception as err:  # e.g. out of memory at the largest size: record and go on
                row = {"num_envs": n, "seeds": k, "error": f"{type(err).__name__}: {str(err)[:200]}"}
            one = next((r for r in rows if r["num_envs"] == n and r.get("seeds") == 1 and "error" not in r), None)
            if one is not None and "error" not in row:
                row["gain_over_one_run"] = row["aggregate_transitions_per_s"] / one["aggregate_transitions_per_s"]
            rows.append(row)
            print(row, flush=True)
    path = save_results("train_throughput", {"backend": args.backend, "overrides": args.overrides, "rows": rows}, args.out_dir, info=info)
    print(
        f"\ntrain throughput on {info['device_kind']} ({args.backend}, default preset{' + ' + json.dumps(args.overrides) if args.overrides else ''})\n"
    )
    print(
        markdown_table(
            rows,
            [
                ("envs", "num_envs"),
                ("runs", "seeds"),
                ("env steps/s", "env_steps_per_s"),
                ("transitions/s per run", "transitions_per_s"),
                ("transitions/s, all runs", "aggregate_transitions_per_s"),
                ("x one run", "gain_over_one_run"),
                ("updates/s per run", "updates_per_s"),
                ("compile + 1st chunk [s]", "compile_plus_first_chunk_s"),
            ],
        )
    )
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
