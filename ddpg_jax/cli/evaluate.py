"""Evaluate a trained run: python scripts/evaluate.py RUN_DIR [--episodes 1000]

The deterministic policy on N fixed start/goal pairs, drawn as in training (the joint range it was
trained on), over the full horizon; prints success in % and errors in mm and saves the figures in
SI units to RUN_DIR/eval_<backend>.json (an earlier one is kept unless --overwrite;
--sample-fraction 1 scores the whole range into eval_<backend>_range1.json). It names the
physics it scored on: the run's own backend on a GPU, C MuJoCo on a CPU-only machine. Track runs
are also scored at each --goal-speeds; pose runs add the orientation. More: docs/task.md#evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import textwrap
from pathlib import Path

import tyro
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ddpg_jax.cli import exits, helptext
from ddpg_jax.core import utils
from ddpg_jax.core.utils import folder_problem, one_line
from ddpg_jax.envs import BACKENDS
from ddpg_jax.envs.task import range_text


@dataclasses.dataclass(frozen=True)
class Args:
    run_dir: tyro.conf.Positional[Path]
    """A training run directory (the --out of scripts/train.py); one of several seeds: each seed."""
    episodes: int = 1000
    """Start/goal pairs to evaluate."""
    seed: int | None = None
    """Evaluation-set seed (default: the run's eval_seed)."""
    backend: str | None = None
    """mjx, kinematic, rigid or cpu (default: the run's backend on a GPU, cpu otherwise)."""
    goal_speeds: tuple[float, ...] | None = None
    """Track runs: goal speeds [m/s] to score too (default: 0.05 0.1 0.2)."""
    sample_fraction: float | None = None
    """Draw the pairs from this share of each joint's range, 1 = all of it (default: the trained range)."""
    overwrite: bool = False
    """Replace an earlier eval_<backend>.json of the run."""


def figure(key: str, value: float, env_cfg) -> tuple[str, str]:
    """(label with its unit, value as printed) of an evaluation figure: rates in %, distances in mm."""
    radius = f"{env_cfg.success_radius * 100:g} cm"
    labels = {
        "success_rate": (f"success at {radius} [%]", "%"),
        "success_1cm_rate": ("success at 1 cm [%]", "%"),
        "reached_rate": (f"reached {radius} at some step [%]", "%"),
        "left_rate": ("reached, then left [%]", "%"),
        "near_miss_rate": ("missed, ending within 5 cm [%]", "%"),
        "hold_fraction": ("steps held after the first reach [%]", "%"),
        "final_err": ("final error, mean [mm]", "mm"),
        "final_err_median": ("final error, median [mm]", "mm"),
        "final_err_p90": ("final error, p90 [mm]", "mm"),
        "avg_err": ("error over the episode, mean [mm]", "mm"),
        "final_rot_err": ("final orientation error, mean [deg]", "deg"),
        "final_rot_err_median_deg": ("final orientation error, median [deg]", "deg_already"),
        "first_reach_step": ("first reach, mean [control steps]", "steps"),
        "jitter": ("jitter [action units/step]", "jitter"),
        "track_rms": ("tracking error RMS [mm]", "mm"),
        "track_p95": ("tracking error p95 [mm]", "mm"),
        "track_rms_median": ("tracking error RMS, median [mm]", "mm"),
        "track_success_rate": ("tracked within 2 cm RMS [%]", "%"),
        "pose_success_rate": ("pose success [%]", "%"),
    }
    label, unit = labels.get(key, (key, ""))
    if unit == "%":
        return label, f"{value * 100:.1f}"
    if unit == "mm":
        return label, f"{value * 1e3:.1f}"
    if unit == "deg":
        return label, f"{math.degrees(value):.1f}"
    if unit in ("deg_already", "steps"):
        return label, f"{value:.1f}"
    if unit == "jitter":
        return label, f"{value:.3f}"
    return label, f"{value:.4f}"


def main(args: Args) -> int:
    utils.enable_compilation_cache()
    # here, not at the top: JAX, MuJoCo, orbax (and torch) load in seconds; --help and refused input answer at once
    from ddpg_jax.evaluate import evaluation
    from ddpg_jax.runs.checkpoint import CheckpointError
    from ddpg_jax.runs.rundir import RunDirError, load_actor_params, seed_dirs

    if args.episodes <= 0:
        print(f"error: --episodes={args.episodes} must be a positive integer", file=sys.stderr)
        return 2
    if args.backend not in (None, *BACKENDS):
        print(f"error: --backend={args.backend!r}; allowed: {', '.join(BACKENDS)}", file=sys.stderr)
        return 2
    if args.sample_fraction is not None and not 0 < args.sample_fraction <= 1:
        print(f"error: --sample-fraction={args.sample_fraction!r}; allowed: a share of each joint's range in (0, 1]", file=sys.stderr)
        return 2
    if args.goal_speeds is not None and not (args.goal_speeds and all(v > 0 and v < float("inf") for v in args.goal_speeds)):
        print(f"error: --goal-speeds={list(args.goal_speeds)}; allowed: one or more positive speeds [m/s]", file=sys.stderr)
        return 2
    try:  # the input: the run (its config.json and checkpoint read and checked), before anything compiles
        dirs = seed_dirs(args.run_dir) if (Path(args.run_dir) / "config.json").is_file() else []
        loaded = [(d, *load_actor_params(d)) for d in (dirs or [args.run_dir])]
    except (RunDirError, CheckpointError) as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    config = loaded[0][2]
    if args.goal_speeds is not None and config.task != "track":
        print(f"error: --goal-speeds is for track runs; this run's task is {config.task!r}", file=sys.stderr)
        return 2
    backend = evaluation.backend_for(config.backend, args.backend)
    name = output_name(backend, args.sample_fraction)
    for run_dir, *_ in loaded:  # the output: eval_<backend>.json in each run folder
        out = Path(run_dir) / name
        problem = f"{out} is a folder" if out.is_dir() else folder_problem(run_dir)
        if problem:
            print(f"error: cannot save {out}: {problem}; make the run folder writable (or copy the run elsewhere)", file=sys.stderr)
            return 2
        if out.is_file() and not args.overwrite:
            print(f"error: {out} exists (an earlier evaluation); pass --overwrite to replace it", file=sys.stderr)
            return 2
    robot, env_cfg, policy = evaluation.parts_of(config)  # the run's arm, task and actor: no trainer
    trained_cfg = env_cfg
    if args.sample_fraction is not None:  # the pairs from another share of the joint ranges; the task as trained
        env_cfg = dataclasses.replace(env_cfg, sample_fraction=args.sample_fraction)
    seed = config.eval_seed if args.seed is None else args.seed
    keys = evaluation.summary_keys(env_cfg)
    evals = []
    evaluators = evaluation.Evaluators(robot, env_cfg, policy)  # one jitted evaluator for every seed
    for run_dir, params, _, step in loaded:
        ev = evaluation.evaluate_policy(robot, env_cfg, policy, params, args.episodes, seed, backend, evaluators=evaluators)
        ev["checkpoint_step"] = step
        if env_cfg.goal_mode == "moving":
            ev["by_goal_speed"] = {
                f"{speed:g}": evaluation.evaluate_policy(
                    robot, dataclasses.replace(env_cfg, goal_speed=speed), policy, params, args.episodes, seed, backend
                )
                for speed in args.goal_speeds or evaluation.TRACK_GOAL_SPEEDS
            }
        ev["pairs_range"] = range_text(env_cfg)
        out = Path(run_dir) / name
        out.write_text(json.dumps(ev, indent=2))
        evals.append(ev)
        print(f"saved {out}")
    step = loaded[0][3]
    why = (
        ""
        if args.backend is not None
        else ": the default on a CPU-only machine"
        if backend == "cpu" and config.backend != "cpu"
        else ": the run's own"
    )
    physics = evaluation.PHYSICS.get(backend, f"the {backend} backend")
    trained = "" if backend == config.backend else f"; it trained on {evaluation.PHYSICS.get(config.backend, config.backend)}"
    print(fill(f"scored on {physics} (--backend {backend}{why}){trained}"))
    print(fill(f"{args.run_dir}: checkpoint {step}, {args.episodes} pairs, seed {seed}"))  # not a title the table would wrap
    if env_cfg.sample_fraction == trained_cfg.sample_fraction:
        print(fill(f"pairs drawn from {range_text(env_cfg)}, as trained"))
    else:
        print(fill(f"pairs drawn from {range_text(env_cfg)}; it trained on {range_text(trained_cfg)}"))
    table = Table()
    table.add_column("metric")
    if len(loaded) == 1:
        table.add_column("value", justify="right")
        for key in keys:
            label, value = figure(key, evals[0][key], env_cfg)
            table.add_row(escape(label), value)
    else:  # several seeds: one column each, then mean / min / max
        names = [Path(d).name for d, *_ in loaded]
        for name in (*names, "mean", "min", "max"):
            table.add_column(name, justify="right")
        for key in keys:
            values = [ev[key] for ev in evals]
            shown = [figure(key, v, env_cfg)[1] for v in (*values, sum(values) / len(values), min(values), max(values))]
            table.add_row(escape(figure(key, values[0], env_cfg)[0]), *shown)
    Console().print(table)
    for (run_dir, *_), ev in zip(loaded, evals):
        if ev.get("by_goal_speed"):
            speeds = Table(
                title=f"{Path(run_dir).name}: track figures by goal speed "
                f"(last {evaluation.TRACK_SCORED_STEPS} of {evaluation.TRACK_EVAL_HORIZON} steps)"
            )
            for col in ("goal speed [m/s]", *(figure(k, 0.0, env_cfg)[0] for k in evaluation.TRACK_SUMMARY_KEYS)):
                speeds.add_column(escape(col), justify="right")
            for speed, r in ev["by_goal_speed"].items():
                speeds.add_row(speed, *(figure(k, r[k], env_cfg)[1] for k in evaluation.TRACK_SUMMARY_KEYS))
            Console().print(speeds)
    return 0


def output_name(backend: str, sample_fraction: float | None) -> str:
    """The evaluation's file in the run folder: ``eval_<backend>.json``, or with another range of pairs
    ``eval_<backend>_range<fraction>.json`` (``eval_cpu_range1.json`` for the whole range)."""
    return f"eval_{backend}.json" if sample_fraction is None else f"eval_{backend}_range{sample_fraction:g}.json"


def fill(text: str) -> str:
    """``text`` wrapped at spaces to 80 columns (a path stays whole)."""
    return textwrap.fill(text, 80, break_long_words=False, break_on_hyphens=False)


def cli(argv: list[str] | None = None) -> int:
    """The command: parse the arguments, run, return the exit code."""
    args = helptext.parse(Args, argv, summary=__doc__ or "")
    try:
        return main(args)
    except KeyboardInterrupt:
        return exits.interrupted("the eval_<backend>.json files printed as saved are kept; no other was written")


if __name__ == "__main__":
    sys.exit(cli())
