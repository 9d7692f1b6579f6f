"""Train a policy: python scripts/train.py --num-envs 1024

Units: one env step is one vectorised step of all --num-envs environments (= num_envs
transitions); --total-steps counts transitions; --updates-per-step is critic updates per env step;
the logged update-to-data ratio (utd) is updates x batch size / transitions.

The default on a CPU-only machine (8 envs, 4,096 transitions, batch 256) is a smoke run of the
whole pipeline that ends in a few minutes. On a GPU the default length is 7,813 env steps (8 M
transitions at --num-envs 1024, about 2 minutes on an H100); scale with --num-envs 1024 (or
more) and --total-steps. --preset document reproduces the
source document's hyper-parameter table. Ctrl-C saves a checkpoint and exits; --resume continues.

Several devices: --devices all (or a count) splits the envs and the replay buffer over the
devices, data parallel. Several hosts: start this script once per host with --distributed (SLURM,
Open MPI, Kubernetes detected) or --coordinator-address HOST:PORT --num-processes N --process-id I.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import tyro


def _preset_from_argv(argv: list[str]) -> str:
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1]
    return "default"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from ddpg_jax import utils

    utils.enable_compilation_cache()
    from ddpg_jax.checkpoint import CheckpointError
    from ddpg_jax.run import RunDirError, run
    from ddpg_jax.train import TrainConfig, preset_config

    @dataclasses.dataclass(frozen=True)
    class TrainArgs(TrainConfig):
        out: Path | None = None
        """Run directory (default: runs/<robot>-<task>-<algo>-<time>)."""
        resume: bool = False
        """Continue the run in --out from its latest checkpoint."""
        overwrite: bool = False
        """Replace a run already in --out."""
        progress: bool = True
        """Show the progress bar."""
        deterministic: bool = False
        """GPU: XLA's deterministic kernels (--xla_gpu_deterministic_ops; 19% slower on an H100). A rerun that
        loads the first run's programs from the compilation cache (on by default) repeats bit for bit without
        it, and a CPU run always does (README)."""
        distributed: bool = False
        """Multi-host: call jax.distributed.initialize first (every host runs this script; SLURM, Open
        MPI and Kubernetes jobs are detected, elsewhere give the three flags below)."""
        coordinator_address: str | None = None
        """Multi-host: HOST:PORT of process 0's coordinator (implies --distributed; or JAX_COORDINATOR_ADDRESS)."""
        num_processes: int | None = None
        """Multi-host: number of processes (implies --distributed)."""
        process_id: int | None = None
        """Multi-host: this process's index in [0, --num-processes)."""

    preset = _preset_from_argv(argv)
    try:
        defaults = preset_config(preset)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args = tyro.cli(TrainArgs, args=argv, default=TrainArgs(**dataclasses.asdict(defaults)), description=__doc__)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    config = TrainConfig(**{k: v for k, v in dataclasses.asdict(args).items() if k in names})
    if args.deterministic:
        utils.request_deterministic_ops()
    out = args.out or Path("runs") / f"{Path(config.robot).stem}-{config.task}-{config.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        if args.distributed or args.coordinator_address is not None or args.num_processes is not None:
            from ddpg_jax import parallel

            parallel.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
            if args.out is None:
                raise ValueError("--out is required with --distributed: one run folder that every host sees")
        config.validate()
        result = run(config, out, resume=args.resume, overwrite=args.overwrite, progress=args.progress)
    except (ValueError, RunDirError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import jax

    if jax.process_index() == 0:
        print_summary(result)
    return 0


def print_summary(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    rows = result["rows"]
    last = rows[-1] if rows else {}
    table = Table(title=f"run {result['run_dir']}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    cfg = result["config"]
    table.add_row("robot / task / algo", f"{cfg.robot} / {cfg.task} / {cfg.algo} ({cfg.preset} preset)")
    table.add_row("transitions", f"{last.get('transitions', 0):,}")
    table.add_row("updates (utd)", f"{int(last.get('updates', 0)):,} ({last.get('utd', 0):.2f})")
    table.add_row("wall clock [s]", f"{last.get('wall_s', 0):.1f}")
    table.add_row("transitions/s (last chunk)", f"{last.get('transitions_per_s', 0):,.0f}")
    ev = result.get("eval")
    if ev:
        table.add_row(f"eval success ({ev['episodes']} pairs)", f"{ev['success_rate']:.1%}")
        table.add_row("eval final_err / avg_err [m]", f"{ev['final_err']:.4f} / {ev['avg_err']:.4f}")
        table.add_row("eval hold fraction / jitter", f"{ev['hold_fraction']:.2f} / {ev['jitter']:.3f}")
    elif result["stopped"]:
        table.add_row("status", "stopped early: checkpoint saved, continue with --resume")
    Console().print(table)


if __name__ == "__main__":
    sys.exit(main())
