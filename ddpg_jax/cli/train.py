"""Train a policy: python scripts/train.py --num-envs 1024

Units: one env step is one vectorised step of all --num-envs environments (= num_envs
transitions); --total-steps counts transitions; --updates-per-step is critic updates per env step;
the logged update-to-data ratio (utd) is updates x batch size / transitions.

On a GPU the default preset trains the MJX arm for 7,813 env steps (8 M transitions at
--num-envs 1024). On a CPU-only machine a command that names no preset takes --preset cpu: the
kinematic twin on the central quarter of the joint ranges, small enough to learn in minutes.
Left at 0, --batch-size, --updates-per-step and --total-steps follow the machine and --num-envs
(the log says what was chosen). --preset document reproduces the source document's table.
--seeds K trains K seeds at once in one program (RUN_DIR/seed_<seed>/ each).
Ctrl-C saves a checkpoint and exits; --resume continues.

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
    """The preset the command names, else the machine's (a multi-host command: the GPU preset,
    without starting JAX before ``jax.distributed.initialize``)."""
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1]
    if any(a.split("=")[0] in ("--distributed", "--coordinator-address", "--num-processes", "--process-id") for a in argv):
        return "default"
    from ddpg_jax.config import default_preset

    return default_preset()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from ddpg_jax import utils

    if "--deterministic" in argv:  # before anything starts JAX's backends (choosing the preset may)
        utils.request_deterministic_ops()
    utils.enable_compilation_cache()
    from ddpg_jax.checkpoint import CheckpointError
    from ddpg_jax.config import TrainConfig, preset_config
    from ddpg_jax.rundir import RunDirError
    from ddpg_jax.train import train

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
        """GPU: XLA's deterministic kernels (--xla_gpu_deterministic_ops, slower); see docs/benchmarks.md#determinism."""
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
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    args = tyro.cli(TrainArgs, args=argv, default=TrainArgs(**{name: getattr(defaults, name) for name in fields}), description=__doc__)
    config = TrainConfig(**{name: getattr(args, name) for name in fields})
    out = args.out or Path("runs") / f"{Path(config.robot).stem}-{config.task}-{config.learner.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        if args.distributed or any(a is not None for a in (args.coordinator_address, args.num_processes, args.process_id)):
            from ddpg_jax import parallel

            parallel.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
            if args.out is None:
                raise ValueError("--out is required with --distributed: one run folder that every host sees")
        config.validate()
        resolved = config.resolved().validate()  # refuse what the machine's auto values make invalid, before anything runs
        if jax_process_index() == 0 and not args.resume:
            print(describe(resolved), flush=True)
            choices = config.auto_choices()
            if choices:
                print(choices, flush=True)
        result = train(config, out, resume=args.resume, overwrite=args.overwrite, progress=args.progress)
    except (ValueError, RunDirError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if jax_process_index() == 0:
        print_summary(result)
    return 0


def jax_process_index() -> int:
    import jax

    return jax.process_index()


def describe(config) -> str:
    """One line: what this command trains, and on a CPU preset what the real thing is."""
    what = (
        f"training {Path(config.robot).stem} {config.task}, {config.learner.algo}, {config.preset} preset: "
        f"{config.backend} backend, {config.num_envs} envs, {config.total_steps:,} transitions"
        f"{f', {config.seeds} seeds at once' if config.seeds > 1 else ''}"
    )
    if config.preset == "cpu":
        what += " (the kinematic twin on a quarter of the joint ranges, sized for a CPU; the product is --num-envs 1024 on a GPU)"
    return what


def print_summary(result: dict) -> None:
    """The run's figures with their units, one row per seed for several, and the next commands."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    rows = result["rows"]
    last = rows[-1] if rows else {}
    cfg = result["config"]
    runs = result.get("runs") or [{"seed": cfg.seed, "run_dir": result["run_dir"], "eval": result.get("eval")}]
    table = Table(title=f"run {result['run_dir']}")
    table.add_column("metric")
    for r in runs:
        table.add_column(f"seed {r['seed']}" if len(runs) > 1 else "value", justify="right")

    def row(name, *values):
        table.add_row(escape(name), *values)

    row("robot / task / algo", *[f"{Path(cfg.robot).stem} / {cfg.task} / {cfg.learner.algo}" for _ in runs])
    row("preset / backend", *[f"{cfg.preset} / {cfg.backend}" for _ in runs])
    row("transitions", *[f"{last.get('transitions', 0):,}" for _ in runs])
    row("updates [critic] (update-to-data ratio)", *[f"{int(last.get('updates', 0)):,} ({last.get('utd', 0):.2f})" for _ in runs])
    walls = [(r.get("eval") or {}).get("train_wall_s", last.get("wall_s", 0)) for r in runs]  # eval.json's train_wall_s
    row("training loop wall clock [s] (compile included)", *[f"{w:.1f}" for w in walls])
    tps = last.get("transitions_per_s", 0) * len(runs)
    row("transitions/s, last chunk (all runs)", *[f"{tps:,.0f}" for _ in runs])
    evals = [r.get("eval") for r in runs]
    if all(evals):
        ev0 = evals[0]
        row(
            f"eval success at {cfg.env.success_radius * 100:g} cm [%] ({ev0['episodes']} pairs)",
            *[f"{ev['success_rate']:.1%}" for ev in evals],
        )
        if all("success_1cm_rate" in ev for ev in evals):
            row("eval success at 1 cm [%]", *[f"{ev['success_1cm_rate']:.1%}" for ev in evals])
        row(
            "eval final error, median / p90 [mm]",
            *[f"{ev['final_err_median'] * 1e3:.1f} / {ev['final_err_p90'] * 1e3:.1f}" for ev in evals],
        )
        row("eval final / mean error [m]", *[f"{ev['final_err']:.4f} / {ev['avg_err']:.4f}" for ev in evals])
        row("eval hold fraction [-] / jitter [action units/step]", *[f"{ev['hold_fraction']:.2f} / {ev['jitter']:.3f}" for ev in evals])
    elif result["stopped"]:
        row("status", *["stopped early: checkpoint saved, continue with --resume" for _ in runs])
    console = Console()
    console.print(table)
    summary = result.get("summary")
    if summary:
        s = summary
        console.print(
            f"success over {len(runs)} seeds: mean {s['mean']['success_rate']:.1%}, min {s['min']['success_rate']:.1%}, "
            f"max {s['max']['success_rate']:.1%} ({result['run_dir']}/summary.json)"
        )
    if not result["stopped"]:
        one = Path(runs[0]["run_dir"])
        console.print("next:", style="bold")
        for line in (
            f"python scripts/evaluate.py {result['run_dir']}",
            f'pip install ".[export]" && python scripts/export.py {one}',
            f"python scripts/rollout.py {one / 'actor.pt'}",
            f"python scripts/realtime.py {one / 'actor.pt'}",
        ):
            console.print(f"  {escape(line)}", highlight=False)


if __name__ == "__main__":
    sys.exit(main())
