"""Rollout a frozen policy and diagnose it: python scripts/rollout.py RUN_DIR_or_actor.pt [--episodes 8]

The trained actor (a run directory's checkpoint, or an exported actor.pt) is rolled out without
exploration on C MuJoCo from a fixed set of start/goal pairs (the evaluation's pairs for --seed,
default the run's eval_seed), over the full horizon. Every step is recorded and checked for the
source document's failure signs (section 5.3): action jitter (a step changing the actions by more
than 5x the episode's typical step), TCP jumps (and whether they happen near singular
configurations), oscillation around the goal, joint-limit proximity, detours and the last-moment
sprint; a run directory's training curves are read for the document's three patterns. Every
threshold is an option below.

Writes (default RUN_DIR/rollout/, or <actor>_rollout/ beside an actor.pt):

  rollout.npz        every step (obs, action, q, qdot, tcp_pos, tcp_rot, goal_pos, dist, rot_err, ...),
                    arrays (episodes, T, ...); keys documented in ddpg_jax.evaluate.rollout.NPZ_KEYS
  report.md/.json   the verdict overall and per episode and the document's remedy for each failure
  plots/*.png       TCP path (3-D), distance, actions and manipulability of the worst episodes;
                    the training curves
  --video out.mp4   the rollout rendered offscreen

Exit codes: 0 done, 2 bad input (no run or actor, unknown checkpoint step, bad threshold, an
existing report without --overwrite, no offscreen GL for --video), reported before any work.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ddpg_jax.core import utils
from ddpg_jax.core.utils import one_line
from ddpg_jax.evaluate.diagnostics import REMEDY_FLAGS_NOTE, DiagnosticsConfig


@dataclasses.dataclass(frozen=True)
class Thresholds(DiagnosticsConfig):
    """Every threshold of the checks (ddpg_jax.evaluate.diagnostics.DiagnosticsConfig)."""


@dataclasses.dataclass(frozen=True)
class Args:
    source: tyro.conf.Positional[Path]
    """A training run directory (the --out of scripts/train.py) or an exported actor.pt."""
    out: Path | None = None
    """Output folder (default: RUN_DIR/rollout, or <actor>_rollout beside an actor.pt)."""
    episodes: int = 8
    """Start/goal pairs to roll out (each over the task's full horizon)."""
    seed: int | None = None
    """Seed of the start/goal pairs (default: the run's eval_seed, as its evaluation)."""
    step: int | None = None
    """Checkpoint of a run directory (default: the latest)."""
    plot_episodes: int | Literal["all"] = 4
    """Episodes with PNG plots: the worst N (failed verdicts first), 0 for none, or all."""
    video: Path | None = None
    """Render the rollout offscreen to this .mp4."""
    video_episodes: int | Literal["all"] = "all"
    """Episodes in the video (the worst N first), or all."""
    video_fps: float | None = None
    """Video frame rate (default: the control rate, i.e. real time)."""
    overwrite: bool = False
    """Replace an existing report, npz and video."""
    progress: bool = True
    """Show a progress bar."""
    thresholds: tyro.conf.OmitArgPrefixes[Thresholds] = Thresholds()
    """The checks' thresholds."""


def _diagnostics_config(thresholds: Thresholds) -> DiagnosticsConfig:
    """The thresholds as a DiagnosticsConfig (a None success radius: the task's)."""
    return DiagnosticsConfig(**{f.name: getattr(thresholds, f.name) for f in dataclasses.fields(DiagnosticsConfig)})


def _summary(outcome, console) -> None:
    report = outcome.report
    meta, overall = report["rollout"], report["overall"]

    def f(x, fmt=".4f"):
        return "-" if x is None else format(x, fmt)

    step = meta.get("checkpoint_step")
    title = f"{meta['source']} ({meta['source_kind']}{f', checkpoint {step}' if step is not None else ''}; {meta['episodes']} pairs, seed {meta['seed']})"
    table = Table(title=escape(title), caption="final, avg: final_err and avg_err in m; reach: first step within the success radius")
    for col, justify, width in (("ep", "right", None), ("verdict", "left", None), ("final", "right", None),
                                ("avg", "right", None), ("reach", "right", None), ("failures", "left", 16),
                                ("warnings", "left", 13)):  # fmt: skip
        table.add_column(col, justify=justify, min_width=width, max_width=10 if col == "verdict" else None)
    colours = {"ok": "green", "reaches, with flaws": "cyan", "did not converge": "red", "converged to a poor policy": "yellow"}
    for ep in report["episodes"]:
        m = ep["metrics"]
        table.add_row(
            str(ep["index"]), f"[{colours.get(ep['verdict'], 'white')}]{ep['verdict']}[/]", f(m["final_err"]), f(m["avg_err"]),
            str(m["first_reach_step"]), "\n".join(ep["failures"]) or "-", "\n".join(ep["warnings"]) or "-",
        )  # fmt: skip
    console.print(table)
    ev = report["evaluation"]
    console.print(
        f"[bold]overall: {overall['verdict']}[/] | success {f(ev['success_rate'], '.0%')} | final_err {f(ev['final_err'])} m | "
        f"avg_err {f(ev['avg_err'])} m | hold {f(ev['hold_fraction'], '.2f')}"
    )
    curves = report.get("curves")
    if curves:
        found = ", ".join(curves["detected"]) or "none of the document's patterns"
        console.print(f"training curves ({curves['points']} points): {curves['verdict']} ({found})")
    if overall["remedies"]:
        console.print(escape(REMEDY_FLAGS_NOTE))
    for name, text in overall["remedies"].items():
        console.print(f"  [bold]{escape(name)}[/]: {escape(text)}")


def main(args: Args) -> int:
    utils.enable_compilation_cache()
    from ddpg_jax.evaluate import rollout as fr  # here, not at the top: JAX, MuJoCo and orbax load in seconds

    console = Console()
    config = fr.RolloutConfig(
        episodes=args.episodes, seed=args.seed, step=args.step,
        plot_episodes=args.plot_episodes, video=args.video, video_episodes=args.video_episodes,
        video_fps=args.video_fps, overwrite=args.overwrite,
    )  # fmt: skip
    progress = None
    t0 = time.perf_counter()
    try:
        if args.progress:
            progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TextColumn("{task.fields[rate]}"), console=console)  # fmt: skip
            progress.start()
        tasks: dict[str, int] = {}
        started: dict[str, float] = {}

        def on_progress(phase: str, done: int, total: int) -> None:
            if progress is None:
                return
            if phase not in tasks:
                tasks[phase] = progress.add_task(phase, total=total, rate="")
                started[phase] = time.perf_counter()
            dt = max(time.perf_counter() - started[phase], 1e-9)
            if phase == "rollout":
                unit = f"{done * args.episodes / dt:,.0f} env steps/s"
            elif phase == "video":
                unit = "rendering offscreen (software GL is slow)" if done == 0 else f"{done / dt:.1f} frames/s"
            else:
                unit = f"{done / dt:.2f} episodes/s"
            progress.update(tasks[phase], completed=done, rate=unit)

        outcome = fr.rollout_and_report(args.source, args.out, config, _diagnostics_config(args.thresholds), on_progress=on_progress)
    except fr.RolloutError as err:
        if progress is not None:
            progress.stop()
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    finally:
        if progress is not None:
            progress.stop()
    _summary(outcome, console)
    p = outcome.paths
    print(f"rolled out in {time.perf_counter() - t0:.1f} s")
    print(f"  {p['markdown']}  report (Markdown)")
    print(f"  {p['json']}  report (JSON)")
    print(f"  {p['npz']}  every step (keys: ddpg_jax.rollout.NPZ_KEYS)")
    if p["plots"]:
        print(f"  {outcome.out_dir / 'plots'}/  {len(p['plots'])} PNG plots")
    if p["video"] is not None:
        print(f"  {p['video']}  video")
    return 0


def cli() -> int:
    """The command: parse the arguments, run, return the exit code."""
    return main(tyro.cli(Args, description=__doc__))


if __name__ == "__main__":
    sys.exit(cli())
