"""Does one seed repeat bit for bit, and what does XLA's deterministic mode cost?

    python benchmarks/determinism.py                          # GPU: 1,024 envs, MJX, both modes, 2 runs each
    python benchmarks/determinism.py --backend kinematic --num-envs 8 --chunks 3 --chunk-steps 20   # CPU smoke

Each run is its own process (``XLA_FLAGS`` is read once per process): the default preset, the same
seed, ``chunks`` training chunks (updates and auto-resets included), then a SHA-256 over every leaf
of the final ``TrainingState`` (parameters, optimiser states, replay buffer, env state, keys,
counters) and the per-chunk metrics. Two runs per mode are compared: ``identical`` says whether the
whole state matched bit for bit, ``first_differing_chunk`` where the metrics parted, and
``max_param_diff`` the largest absolute difference between the two runs' actor parameters. Modes:
``default`` (XLA as it comes) and ``deterministic`` (``--xla_gpu_deterministic_ops``, what
``scripts/train.py --deterministic`` asks for). Timing: transitions/s over the chunks after the
first (compile apart). By default the later runs of a mode load the first run's compiled programs
from a persistent cache; ``--separate-compiles`` compiles each run afresh, as two cold starts do.
Saves JSON under benchmarks/results/ and prints a table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time

from benchmarks._common import config_fields, json_object  # noqa: E402

MODES = ("default", "deterministic")


def child(args) -> int:
    """One run: train, hash the final state, save the actor's parameters, print one JSON line."""
    from ddpg_jax.core import utils

    if args.deterministic:
        utils.request_deterministic_ops()
    utils.enable_compilation_cache(args.cache_dir)
    import jax
    import numpy as np

    from ddpg_jax.learn.config import preset_config
    from ddpg_jax.learn.trainer import Trainer

    cfg = preset_config(
        "default",
        num_envs=args.num_envs,
        chunk_steps=args.chunk_steps,
        backend=args.backend,
        seed=args.seed,
        total_steps=args.num_envs * args.chunk_steps * args.chunks,
        **config_fields(args.overrides),
    )
    trainer = Trainer(cfg)
    state = trainer.init()
    rows, seconds = [], []
    for _ in range(args.chunks):
        t0 = time.perf_counter()
        state, m = trainer.train_chunk(state)
        jax.block_until_ready((state, m))
        seconds.append(time.perf_counter() - t0)
        rows.append({k: float(np.asarray(v).mean()) for k, v in m.items()})
    digest = hashlib.sha256()
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    for path, leaf in leaves:
        x = jax.random.key_data(leaf) if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else leaf
        x = np.ascontiguousarray(np.asarray(x))
        digest.update(jax.tree_util.keystr(path).encode() + str(x.dtype).encode() + str(x.shape).encode() + x.tobytes())
    actor = {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(state.learner.actor)[0]}
    np.savez(args.params_out, **actor)
    timed = seconds[1:] or seconds
    print(
        json.dumps(
            {
                "sha256": digest.hexdigest(),
                "metrics": rows,
                "first_chunk_s": seconds[0],
                "transitions_per_s": args.num_envs * args.chunk_steps * len(timed) / sum(timed),
                "updates": rows[-1].get("updates"),
                "device": str(jax.devices()[0].device_kind),
            }
        )
    )
    return 0


def same_value(x: float, y: float) -> bool:
    """Equal, bit for bit as JSON carries floats, with NaN (a chunk where no episode ended) equal to NaN."""
    return x == y or (math.isnan(x) and math.isnan(y))


def first_difference(a: list[dict], b: list[dict]) -> int | None:
    """The first chunk whose metrics differ between two runs, or None."""
    for i, (ra, rb) in enumerate(zip(a, b)):
        if ra.keys() != rb.keys() or not all(same_value(ra[k], rb[k]) for k in ra):
            return i
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--chunks", type=int, default=6)
    p.add_argument("--chunk-steps", type=int, default=50)
    p.add_argument("--backend", default="mjx", choices=["mjx", "rigid", "kinematic"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--repeats", type=int, default=2, help="runs per mode (at least 2 to compare)")
    p.add_argument(
        "--separate-compiles",
        action="store_true",
        help="each run compiles its programs itself (an empty cache per run, as separate cold starts do) instead of "
        "the later runs loading the first run's programs from the persistent cache",
    )
    p.add_argument("--overrides", type=json_object, default={}, help="JSON object of TrainConfig fields over the default preset")
    p.add_argument("--out-dir", default="benchmarks/results")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--deterministic", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
    p.add_argument("--params-out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    try:
        config_fields(args.overrides)  # an unknown field is refused here, before any process starts
    except ValueError as err:
        p.error(f"--overrides: {err}")
    if args.child:
        return child(args)
    if args.repeats < 2:
        p.error(f"--repeats {args.repeats}: at least 2 runs per mode are needed to compare them")
    for name in ("num_envs", "chunks", "chunk_steps"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be positive")
    import numpy as np

    from benchmarks._common import device_info, markdown_table, save_results

    info = device_info()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            runs = []
            for i in range(args.repeats):
                params = f"{tmp}/{mode}-{i}.npz"
                # One cache per mode: the first run compiles, the others load the same programs, so a difference
                # between runs is the kernels' own; --separate-compiles adds a compilation's own choices (autotuning).
                cache = f"{tmp}/cache-{mode}-{i}" if args.separate_compiles else f"{tmp}/cache-{mode}"
                cmd = [
                    sys.executable,
                    __file__,
                    "--child",
                    "--num-envs",
                    str(args.num_envs),
                    "--chunks",
                    str(args.chunks),
                    "--chunk-steps",
                    str(args.chunk_steps),
                    "--backend",
                    args.backend,
                    "--seed",
                    str(args.seed),
                    "--overrides",
                    json.dumps(args.overrides),
                    "--cache-dir",
                    cache,
                    "--params-out",
                    params,
                ]
                if mode == "deterministic":
                    cmd.append("--deterministic")
                out = subprocess.run(cmd, capture_output=True, text=True)
                if out.returncode != 0:
                    print(out.stderr[-3000:], file=sys.stderr)
                    raise SystemExit(f"the {mode} run {i} failed (exit {out.returncode})")
                run = json.loads(out.stdout.strip().splitlines()[-1])
                run["params"] = dict(np.load(params))
                runs.append(run)
                print(f"{mode} run {i}: sha256 {run['sha256'][:16]}..., {run['transitions_per_s']:,.0f} transitions/s", flush=True)
            base = runs[0]
            diffs = [max(float(np.max(np.abs(base["params"][k] - r["params"][k]))) for k in base["params"]) for r in runs[1:]]
            firsts = [first_difference(base["metrics"], r["metrics"]) for r in runs[1:]]
            rows.append(
                {
                    "mode": mode,
                    "identical": all(r["sha256"] == base["sha256"] for r in runs[1:]),
                    "first_differing_chunk": min((f for f in firsts if f is not None), default=None),
                    "max_param_diff": max(diffs),
                    "transitions_per_s": float(np.median([r["transitions_per_s"] for r in runs])),
                    "first_chunk_s": [r["first_chunk_s"] for r in runs],
                    "updates": base["updates"],
                    "sha256": [r["sha256"] for r in runs],
                    "final_metrics": [r["metrics"][-1] for r in runs],
                }
            )
    settings = {
        "backend": args.backend,
        "num_envs": args.num_envs,
        "chunks": args.chunks,
        "chunk_steps": args.chunk_steps,
        "seed": args.seed,
        "repeats": args.repeats,
        "separate_compiles": args.separate_compiles,
        "overrides": args.overrides,
    }
    path = save_results("determinism", {**settings, "rows": rows}, args.out_dir, info=info)
    print(
        f"\nrun-to-run determinism on {info['device_kind']} ({args.backend}, {args.num_envs} envs, "
        f"{args.chunks} chunks of {args.chunk_steps} env steps, seed {args.seed})\n"
    )
    print(
        markdown_table(
            rows,
            [
                ("mode", "mode"),
                ("identical", "identical"),
                ("first differing chunk", "first_differing_chunk"),
                ("max actor param diff", "max_param_diff"),
                ("transitions/s", "transitions_per_s"),
            ],
        )
    )
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
