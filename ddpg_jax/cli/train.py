"""Train a policy: python scripts/train.py [--num-envs 1024] [--out RUN_DIR]

Without --out the run goes to runs/<robot>-<task>-<algo>-<time> and runs/latest points at it. With
no --preset a CPU-only machine trains --preset cpu. 0 for --total-steps, --batch-size or
--updates-per-step: the machine's choice. Ctrl-C saves a checkpoint (exit 130); --resume continues.
A finished run keeps its checkpoints' actors and no replay buffer (--save-buffer keeps the last).
"""

from __future__ import annotations

import dataclasses
import sys
import textwrap
import time
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec

from ddpg_jax.cli import exits, helptext
from ddpg_jax.cli.helptext import readable_float, readable_int
from ddpg_jax.core import utils
from ddpg_jax.core.utils import one_line

WIDTH = 80
"""Columns the printed lines fit (the banner; the summary table is drawn by rich to the terminal)."""


def _wrap(text: str) -> str:
    """``text`` wrapped at word boundaries to :data:`WIDTH` columns (long words, such as paths, stay whole)."""
    return "\n".join(textwrap.wrap(text, WIDTH, break_long_words=False, break_on_hyphens=False))


def parse_float(text: str) -> float:
    """A float flag's value: a number, or a fraction a/b (so that the ``1/240`` help shows parses too)."""
    if "/" in text:
        num, _, den = text.partition("/")
        return float(num) / float(den)
    return float(text)


def _registry():
    """tyro's rules for float and int flags with readable defaults (1/240, 1_000_000); parsing is float's and int's own."""
    registry = ConstructorRegistry()

    @registry.primitive_rule
    def numbers(type_info):
        if type_info.type is float:
            return PrimitiveConstructorSpec(
                nargs=1,
                metavar="FLOAT",
                instance_from_str=lambda args: parse_float(args[0]),
                is_instance=lambda x: True if isinstance(x, float) else ("~" if isinstance(x, int) else False),
                str_from_instance=lambda x: [readable_float(x)],
            )
        if type_info.type is int:
            return PrimitiveConstructorSpec(
                nargs=1,
                metavar="INT",
                instance_from_str=lambda args: int(args[0]),
                is_instance=lambda x: True if isinstance(x, int) and not isinstance(x, bool) else ("~" if isinstance(x, bool) else False),
                str_from_instance=lambda x: [readable_int(x)],
            )
        return None

    return registry


SHOWN = (
    "robot", "task", "algo", "preset", "backend", "seed", "seeds", "num-envs", "total-steps", "batch-size",
    "updates-per-step", "buffer-size", "sample-fraction", "eval-episodes", "rollout-episodes", "devices",
    "out", "resume", "overwrite", "checkpoint-every", "keep-checkpoints", "save-buffer", "progress",
)  # fmt: skip
"""The flags ``--help`` describes; it names the others (``--help-all``, docs/task.md#flags: each)."""
MORE = "more flags (docs/task.md#flags explains them; --help-all: with defaults):"
GROUPS = {
    "env": "task and reward",
    "learner": "update",
    **{name: "run folder" for name in ("out", "resume", "overwrite", "keep_checkpoints", "save_buffer", "progress")},
    **{name: "several hosts" for name in ("distributed", "coordinator_address", "num_processes", "process_id")},
}
"""The headings of ``--help``'s flags: the task's and the update's fields, the run folder's, the hosts'."""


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
    from ddpg_jax.learn.config import default_preset  # JAX: only where the machine chooses the preset

    return default_preset()


def args_class() -> type:
    """The flags of this command: TrainConfig's fields and the run's own (the run folder, several hosts)."""
    from ddpg_jax.learn.config import TrainConfig  # JAX, as in main
    from ddpg_jax.runs.checkpoint import FINAL_BUFFER, KEEP

    @dataclasses.dataclass(frozen=True)
    class TrainArgs(TrainConfig):
        out: Path | None = None
        """Run folder (none: a new one in runs/)."""
        resume: bool = False
        """Continue the run in --out."""
        overwrite: bool = False
        """Replace a run already in --out."""
        keep_checkpoints: int = KEEP
        """Checkpoints kept, the newest."""
        save_buffer: bool = FINAL_BUFFER
        """A finished run keeps its replay buffer (to extend it with --resume)."""
        progress: bool = True
        """Show the progress bar."""
        deterministic: bool = False
        """GPU: deterministic XLA kernels."""
        distributed: bool = False
        """Multi-host: jax.distributed first."""
        coordinator_address: str | None = None
        """Multi-host: HOST:PORT of process 0."""
        num_processes: int | None = None
        """Multi-host: number of processes."""
        process_id: int | None = None
        """Multi-host: this process's index."""

    return TrainArgs


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--deterministic" in argv:  # before anything starts JAX's backends (choosing the preset may)
        utils.request_deterministic_ops()
    utils.enable_compilation_cache()
    # here, not at the top: JAX, MuJoCo and orbax load in seconds; --help and refused input answer at once
    from ddpg_jax.learn.config import TrainConfig, preset_config
    from ddpg_jax.runs.checkpoint import CheckpointError
    from ddpg_jax.runs.rundir import RunDirError
    from ddpg_jax.training.loop import train

    TrainArgs = args_class()
    preset = _preset_from_argv(argv)
    try:
        defaults = preset_config(preset)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    args = helptext.parse(
        TrainArgs,
        argv,
        summary=__doc__ or "",
        default=TrainArgs(**{name: getattr(defaults, name) for name in fields}),
        shown=SHOWN,
        more=MORE,
        groups=GROUPS,
        other="sizes, networks, noise",
        registry=_registry(),
    )
    config = TrainConfig(**{name: getattr(args, name) for name in fields})
    out = args.out or Path("runs") / f"{Path(config.robot).stem}-{config.task}-{config.learner.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
    from ddpg_jax.runs.rundir import check_run_dir, resume_line  # as above: after the flags are parsed
    from ddpg_jax.training.loop import check_robot

    try:
        if args.distributed or any(a is not None for a in (args.coordinator_address, args.num_processes, args.process_id)):
            from ddpg_jax.learn import parallel  # as above

            parallel.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
            if args.out is None:
                raise ValueError("--out is required with --distributed: one run folder that every host sees")
        if args.keep_checkpoints < 1:
            raise ValueError(f"--keep-checkpoints={args.keep_checkpoints} is not allowed: a positive integer (the newest N stay on disk)")
        config.validate()  # the inputs: the flags, the robot, a run to resume; then the output folder
        check_robot(config.robot)
        resolved = config.resolved().validate()  # refuse what the machine's auto values make invalid, before anything runs
        check_run_dir(out, args.resume, args.overwrite)
        if jax_process_index() == 0:
            if not args.resume:
                print(describe(resolved), flush=True)
                choices = config.auto_choices()
                if choices:
                    print(_wrap(choices), flush=True)
            print(f"run folder: {out}" + (" (runs/latest points at it)" if args.out is None else ""), flush=True)
            if args.resume:
                print(_wrap(resume_line(out, config)), flush=True)
        result = train(
            config,
            out,
            resume=args.resume,
            overwrite=args.overwrite,
            progress=args.progress,
            keep_checkpoints=args.keep_checkpoints,
            save_buffer=args.save_buffer,
            latest_link=args.out is None,
        )
    except (ValueError, RunDirError, CheckpointError) as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return exits.BAD_INPUT
    except KeyboardInterrupt:  # a second Ctrl-C, or one outside the training loop: no checkpoint of this moment
        saved = latest_step(out)
        return exits.interrupted(
            f"stopped at once; the newest checkpoint of {out} is {saved}" if saved is not None else "stopped before the first checkpoint"
        )
    if jax_process_index() == 0:
        print_summary(result)
    if result.get("interrupted"):
        step = latest_step(out)
        return exits.interrupted(f"checkpoint {step} saved; continue with: python scripts/train.py --out {out} --resume")
    return exits.DONE


def latest_step(out: Path) -> int | None:
    from ddpg_jax.runs.checkpoint import latest_step as newest  # as in main: JAX loads only for a run

    return newest(out)


def jax_process_index() -> int:
    import jax  # as in main: JAX loads only for a run

    return jax.process_index()


def describe(config) -> str:
    """What this command trains, and on a CPU preset what the real thing is, wrapped to 80 columns."""
    what = (
        f"training {Path(config.robot).stem} {config.task}, {config.learner.algo}, {config.preset} preset: "
        f"{config.backend} backend, {config.num_envs} envs, {config.total_steps:,} transitions"
        f"{f', {config.seeds} seeds at once' if config.seeds > 1 else ''}"
    )
    if config.preset == "cpu":
        what += f" (sized for a CPU: {config.env.sample_fraction:.0%} of each joint's range; the product is --num-envs 1024 on a GPU)"
    return _wrap(what)


def print_summary(result: dict) -> None:
    """The run's figures with their units, one row per seed for several, and the next commands."""
    from ddpg_jax.envs.task import range_text  # as in main: JAX loads only for a run
    from ddpg_jax.runs.checkpoint import disk_note
    from ddpg_jax.runs.rundir import disk_usage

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
    totals = [((r.get("eval") or {}).get("phases_s") or {}).get("total_since_import") for r in runs]
    if all(t is not None for t in totals):
        row("whole run [s] (start-up, evaluation, checkpoints)", *[f"{t:.1f}" for t in totals])
    tps = last.get("transitions_per_s", 0) * len(runs)
    row("transitions/s, last chunk (all runs)", *[f"{tps:,.0f}" for _ in runs])
    evals = [r.get("eval") for r in runs]
    if all(evals):
        ev0 = evals[0]
        from ddpg_jax.evaluate.evaluation import PHYSICS  # as in main

        physics = PHYSICS.get(ev0.get("backend"), ev0.get("backend"))
        row(
            f"eval success at {cfg.env.success_radius * 100:g} cm [%] ({ev0['episodes']} pairs, {physics})",
            *[f"{ev['success_rate']:.1%}" for ev in evals],
        )
        if all("success_1cm_rate" in ev for ev in evals):
            row("eval success at 1 cm [%]", *[f"{ev['success_1cm_rate']:.1%}" for ev in evals])
        row(
            "eval final error, median / p90 [mm]",
            *[f"{ev['final_err_median'] * 1e3:.1f} / {ev['final_err_p90'] * 1e3:.1f}" for ev in evals],
        )
        row("eval final / episode error, means [mm]", *[f"{ev['final_err'] * 1e3:.1f} / {ev['avg_err'] * 1e3:.1f}" for ev in evals])
        row("eval hold fraction [-] / jitter [action units/step]", *[f"{ev['hold_fraction']:.2f} / {ev['jitter']:.3f}" for ev in evals])
    elif result["stopped"]:
        row("status", *["stopped early: checkpoint saved, continue with --resume" for _ in runs])
    total, ckpt = disk_usage(Path(result["run_dir"]))
    row("run folder on disk [MB] (checkpoints)", *[f"{_mb(total)} ({_mb(ckpt)})" for _ in runs])
    console = Console()
    console.print(table)
    summary = result.get("summary")
    if summary:
        s = summary
        print(
            _wrap(
                f"success over {len(runs)} seeds: mean {s['mean']['success_rate']:.1%}, min {s['min']['success_rate']:.1%}, "
                f"max {s['max']['success_rate']:.1%} ({result['run_dir']}/summary.json)"
            )
        )
    print(
        _wrap(
            f"trained on {range_text(cfg.env)} (--sample-fraction {cfg.env.sample_fraction:g}): evaluate, rollout and realtime draw their goals from it"
        )
    )
    kept = disk_note(Path(result["run_dir"]))
    why = (
        "--resume continues from it"
        if result["stopped"]
        else "a finished run keeps none unless --save-buffer"
        if kept.endswith("in none")
        else "--resume --total-steps N extends the run"
    )
    print(_wrap(f"kept: {kept} ({why})"))
    if not result["stopped"]:
        one = Path(runs[0]["run_dir"])
        print("next:")
        for line in next_commands(Path(result["run_dir"]), one):
            print(f"  {line}")  # plain lines, never wrapped: each pastes as it is
    sys.stdout.flush()


def _mb(size: int) -> str:
    """Bytes as megabytes, one decimal below 10 MB."""
    return f"{size / 1e6:.1f}" if size < 10e6 else f"{size / 1e6:,.0f}"


def next_commands(run_dir: Path, one: Path) -> list[str]:
    """The commands that continue from a finished run (``one``: its first seed's folder)."""
    return [
        f"python scripts/evaluate.py {run_dir}",
        f'pip install ".[export]" && python scripts/export.py {one}',
        f"python scripts/rollout.py {one / 'actor.pt'}",
        f"python scripts/realtime.py {one / 'actor.pt'}",
    ]


if __name__ == "__main__":
    sys.exit(main())
