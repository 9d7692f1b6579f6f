"""CPU latency of the exported actor at batch 1 on one thread: TorchScript, torch.export, eager, JAX.

Each variant is called with one (1, 24) float32 observation, one call at a time, and every call is
timed on its own (``time.perf_counter_ns``); the report gives p50 / p90 / p99 / p99.9 / max in
microseconds over ``--calls`` calls after ``--warmup`` untimed calls. The calls are made in
``--rounds`` interleaved rounds (each variant in turn, ``calls / rounds`` calls a round) so a
noisy neighbour on a shared machine hits every variant alike.

Variants:

* ``torchscript``: the exported ``.pt`` loaded with ``torch.jit.load`` (no ddpg_jax code involved);
* ``torchscript+numpy``: the same, with the numpy -> torch -> numpy conversion a real-time loop does;
* ``torch.export``: the ``.pt2`` loaded with ``torch.export.load(...).module()`` (the documented
  call: it flattens the input pytree and checks shape guards on every call);
* ``torch.export graph``: the same program's ``graph_module`` called with its lifted parameters
  and buffers and the input (no pytree or guard checks: the same aten ops at less overhead);
* ``eager``: the ``TorchActor`` module the export is made from;
* ``jax``: the Flax actor, ``jax.jit(actor.apply)``, ``block_until_ready`` on every call.

torch runs under ``torch.inference_mode()`` with ``torch.set_num_threads(1)``; JAX (run as a
script) gets XLA's single-threaded CPU flags before it starts. The target is p99 < 100 us for the
default actor (24-256-256-6).

    python benchmarks/inference_latency.py                      # a fresh default-architecture actor
    python benchmarks/inference_latency.py --run-dir runs/ur5e   # export a trained run on the fly
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

try:  # imported as benchmarks.inference_latency (tests) or run as a script from benchmarks/
    from benchmarks import _common
except ImportError:  # pragma: no cover - script mode
    import _common

TARGET_P99_US = 100.0
PERCENTILES = (50, 90, 99, 99.9)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", type=Path, default=None, help="export this training run on the fly (default: a fresh default actor)")
    p.add_argument("--calls", type=int, default=20_000, help="timed calls per variant (default 20,000)")
    p.add_argument("--warmup", type=int, default=2_000, help="untimed calls per variant first (default 2,000)")
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds the timed calls are split into (default 10)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument(
        "--variants", nargs="+", default=None, help="subset of: torchscript torchscript+numpy torch.export 'torch.export graph' eager jax"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR, help="where the JSON goes (default benchmarks/results)")
    args = p.parse_args(argv)
    if args.calls < args.rounds or args.rounds < 1 or args.warmup < 0 or args.threads < 1:
        p.error("need --calls >= --rounds >= 1, --warmup >= 0, --threads >= 1")
    return args


def _fresh_export(out: Path, seed: int):
    """A fresh default-architecture Flax actor, exported with the shipped UR5e's default task metadata."""
    import jax
    import jax.numpy as jnp

    from ddpg_jax.deploy import export as export_lib
    from ddpg_jax.envs.task import OBS_SIZE, ReachConfig
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.learn.networks import Actor
    from ddpg_jax.model.robot import load_robot
    from ddpg_jax.runs.rundir import FORMAT_VERSION, config_json

    config = TrainConfig()
    params = Actor(hidden=config.hidden).init(jax.random.PRNGKey(seed), jnp.zeros((1, OBS_SIZE)))["params"]
    run_config = {
        "run_id": None,
        "train": config_json(config),
        "format_version": FORMAT_VERSION,
        "env": dataclasses.asdict(ReachConfig()),
        "robot": load_robot(config.robot).to_table(),
    }
    result = export_lib.export_params(params, out, run_config=run_config, step=0)
    return params, config.hidden, result


def _time_calls(fn: Callable[[], Any], n: int) -> list[int]:
    clock = time.perf_counter_ns
    out = [0] * n
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def summarize(ns: list[int]) -> dict[str, float]:
    import numpy as np

    us = np.asarray(ns, dtype=np.float64) / 1e3
    row = {f"p{str(q).replace('.', '_')}_us": float(np.percentile(us, q)) for q in PERCENTILES}
    row.update(mean_us=float(us.mean()), min_us=float(us.min()), max_us=float(us.max()), calls=int(us.size))
    row["meets_target"] = row["p99_us"] < TARGET_P99_US
    return row


def build_variants(args, workdir: Path) -> tuple[dict[str, Callable[[], Any]], dict[str, Any]]:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch

    from ddpg_jax.deploy import export as export_lib
    from ddpg_jax.envs.task import ACTION_SIZE, OBS_SIZE
    from ddpg_jax.learn.networks import Actor

    out = workdir / "actor.pt"
    if args.run_dir is not None:
        from ddpg_jax.runs.rundir import load_actor_params

        result = export_lib.export_run(args.run_dir, out)
        params, config, _ = load_actor_params(args.run_dir, result.metadata["run"]["checkpoint_step"])
        hidden = tuple(config.hidden)
    else:
        params, hidden, result = _fresh_export(out, args.seed)
    ts, _ = export_lib.load_torchscript(result.paths.torchscript)
    program, _ = export_lib.load_program(result.paths.program)
    ep = torch.export.load(str(result.paths.program))
    lifted = []
    for spec in ep.graph_signature.input_specs:
        if spec.kind == torch.export.graph_signature.InputKind.USER_INPUT:
            continue
        lifted.append(ep.state_dict[spec.target] if spec.target in ep.state_dict else ep.constants[spec.target])
    graph = ep.graph_module
    eager = export_lib.torch_actor(params)

    obs_np = np.random.default_rng(args.seed).standard_normal((1, OBS_SIZE)).astype(np.float32)
    obs_t = torch.from_numpy(obs_np.copy())
    actor = Actor(action_size=ACTION_SIZE, hidden=hidden)
    policy = jax.jit(lambda p, o: actor.apply({"params": p}, o))
    obs_j = jax.device_put(jnp.asarray(obs_np))

    def ts_numpy():
        return ts(torch.from_numpy(obs_np)).numpy()

    variants = {
        "torchscript": lambda: ts(obs_t),
        "torchscript+numpy": ts_numpy,
        "torch.export": lambda: program(obs_t),
        "torch.export graph": lambda: graph(*lifted, obs_t),
        "eager": lambda: eager(obs_t),
        "jax": lambda: policy(params, obs_j).block_until_ready(),
    }
    if args.variants:
        unknown = set(args.variants) - set(variants)
        if unknown:
            raise SystemExit(f"unknown --variants {sorted(unknown)}; allowed: {list(variants)}")
        variants = {k: v for k, v in variants.items() if k in args.variants}
    with torch.inference_mode():  # every variant gives the same action, to float32 rounding
        ref = np.asarray(policy(params, obs_j))
        actions = {
            "torchscript": ts(obs_t).numpy(),
            "torch.export": program(obs_t).numpy(),
            "torch.export graph": graph(*lifted, obs_t)[0].numpy(),
            "eager": eager(obs_t).numpy(),
        }
    diffs = {k: float(np.abs(a - ref).max()) for k, a in actions.items()}
    exact, bound = export_lib.float32_bound(export_lib.actor_layers(params), obs_np)
    over_bound = {k: export_lib.outside_bound(a, exact, bound)[0] for k, a in {**actions, "jax": ref}.items()}
    info = {
        "architecture": result.metadata["network"]["architecture"],
        "hidden": list(hidden),
        "run_dir": str(args.run_dir) if args.run_dir is not None else None,
        "run_id": result.metadata["run"]["run_id"],
        "max_abs_diff_vs_jax": diffs,
        "max_error_over_float32_bound": over_bound,
        "float32_bound_max": float(np.max(bound)),
    }
    return variants, info


def render(payload: dict) -> str:
    cols = [("variant", "variant"), ("p50 us", "p50_us"), ("p90 us", "p90_us"), ("p99 us", "p99_us"),
            ("p99.9 us", "p99_9_us"), ("max us", "max_us"), ("mean us", "mean_us"), ("calls", "calls"),
            (f"p99 < {TARGET_P99_US:g} us", "meets_target")]  # fmt: skip
    return _common.markdown_table(payload["results"], cols)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the saved payload with ``"path"`` (the JSON file) added."""
    args = parse_args(argv)
    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        info = _common.device_info()
        with tempfile.TemporaryDirectory() as tmp:
            variants, model_info = build_variants(args, Path(tmp))
            names = list(variants)
            per_round = args.calls // args.rounds
            times: dict[str, list[int]] = {k: [] for k in names}
            with torch.inference_mode():
                for name in names:
                    _time_calls(variants[name], args.warmup)
                for r in range(args.rounds):
                    n = per_round if r < args.rounds - 1 else args.calls - per_round * (args.rounds - 1)
                    for name in names[r % len(names) :] + names[: r % len(names)]:
                        times[name] += _time_calls(variants[name], n)
        rows = [{"variant": k, "batch": 1, **summarize(v)} for k, v in times.items()]
    finally:
        torch.set_num_threads(previous_threads)
    payload = {
        "config": {
            "batch": 1,
            "calls": args.calls,
            "warmup": args.warmup,
            "rounds": args.rounds,
            "torch_threads": args.threads,
            "torch": torch.__version__,
            "target_p99_us": TARGET_P99_US,
            **model_info,
        },
        "results": rows,
        "notes": [
            "One (1, 24) float32 observation per call, each call timed alone with time.perf_counter_ns; percentiles over all timed calls.",
            "torch under inference_mode with torch.set_num_threads(threads); jax: jitted flax apply + block_until_ready, input already on the device.",
            "torchscript+numpy adds torch.from_numpy(obs) and .numpy() on the output, as a real-time loop does.",
            f"XLA flags (single-threaded CPU when run as a script): {os.environ.get('XLA_FLAGS', '')!r}.",
            "Shared machines: other processes inflate the tail; calls are interleaved in rounds so every variant sees the same noise.",
        ],
    }
    path = _common.save_results("inference_latency", payload, args.out_dir, info=info)
    print(f"device: {info['cpu_model']} ({info['cpu_count']} cores), torch {torch.__version__}, threads {args.threads}")
    print(f"model: {model_info['architecture']} ({'run ' + str(model_info['run_dir']) if model_info['run_dir'] else 'fresh actor'})")
    print()
    print(render(payload))
    print(f"\nsaved {path}")
    return {**payload, "path": str(path)}


if __name__ == "__main__":
    os.environ.setdefault("XLA_FLAGS", _common.SINGLE_THREAD_XLA)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main()
    sys.exit(0)
