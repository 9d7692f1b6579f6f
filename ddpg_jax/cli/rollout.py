"""Roll out a frozen policy and diagnose it: python scripts/rollout.py SOURCE

The actor (a run's checkpoint or an exported actor.pt) runs without exploration on C MuJoCo from the
evaluation's start/goal pairs, drawn from the joint range it was trained on, over the full horizon.
Each episode is checked for the source document's failure signs (section 5.3: jitter, TCP jumps,
oscillation, joint limits, detours, the last-moment sprint) and gets a verdict and remedies; a run's
training curves are read too. Writes report.md/.json, rollout.npz (every step) and plots to
RUN_DIR/rollout/ (for RUN_DIR/actor.pt: RUN_DIR/rollout/actor/; elsewhere <actor>_rollout/).
Exit codes: 0 done, 2 bad input (before any work), 130 Ctrl-C. More: docs/deploy.md#rollout.
"""

from __future__ import annotations

import dataclasses
import sys
import textwrap
import time
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ddpg_jax.cli import exits, helptext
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
    """Output folder (default: RUN_DIR/rollout, RUN_DIR/rollout/actor for its actor.pt)."""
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


def summary_lines(outcome) -> list[str]:
    """What a rollout printed, each line within 80 columns but a long path: the source, the range of
    its pairs, a line per episode (its failures and warnings below it), the overall verdict and the
    remedies. Rich markup colours the verdicts."""
    report = outcome.report
    meta, overall, ev = report["rollout"], report["overall"], report["evaluation"]

    def mm(x) -> str:
        return "-" if x is None else f"{x * 1e3:.1f}"

    step = meta.get("checkpoint_step")
    kind = {"run": "run directory", "torchscript": "exported actor"}.get(meta["source_kind"], meta["source_kind"])
    lines = _fill(
        f"{meta['source']} ({kind}{f', checkpoint {step}' if step is not None else ''}): {meta['episodes']} pairs, seed {meta['seed']}"
    )
    if meta.get("training_range"):
        lines += _fill(f"pairs drawn from {meta['training_range']['text']}, as trained")
    lines.append(escape(f"{'ep':>3}  {'verdict':<27}{'final [mm]':>11}{'avg [mm]':>10}{'first reach [step]':>20}"))
    for ep in report["episodes"]:
        m, verdict = ep["metrics"], ep["verdict"]
        colour = VERDICT_COLOURS.get(verdict, "white")
        reach = "-" if m["first_reach_step"] is None or m["first_reach_step"] < 0 else str(m["first_reach_step"])
        lines.append(f"{ep['index']:>3}  [{colour}]{escape(verdict):<27}[/]{mm(m['final_err']):>11}{mm(m['avg_err']):>10}{reach:>20}")
        flaws = "; ".join(x for x in (", ".join(ep["failures"]) and f"failures: {', '.join(ep['failures'])}",
                                      ", ".join(ep["warnings"]) and f"warnings: {', '.join(ep['warnings'])}") if x)  # fmt: skip
        if flaws:
            lines += _fill(flaws, indent="     ")
    lines.append(f"[bold]overall: {escape(overall['verdict'])}[/]")
    lines += _fill(
        f"success {ev['success_rate']:.0%}, final error {mm(ev['final_err'])} mm, error over the episode "
        f"{mm(ev['avg_err'])} mm, hold {ev['hold_fraction']:.2f}",
        indent="  ",
    )
    curves = report.get("curves")
    if curves:
        found = ", ".join(curves["detected"]) or "none of the document's patterns"
        lines += _fill(f"training curves ({curves['points']} points): {curves['verdict']} ({found})")
    if overall["remedies"]:
        lines += _fill(REMEDY_FLAGS_NOTE)
    for name, text in overall["remedies"].items():
        lines += _fill(f"{name}: {text}", indent="    ", first="  ")
    return lines


VERDICT_COLOURS = {"ok": "green", "reaches, with flaws": "cyan", "did not converge": "red", "converged to a poor policy": "yellow"}


def _fill(text: str, indent: str = "", first: str | None = None) -> list[str]:
    """``text`` (escaped for rich) wrapped at spaces to 80 columns; words longer than a line stay whole."""
    lead = indent if first is None else first
    return [escape(line) for line in textwrap.wrap(text, 80, initial_indent=lead, subsequent_indent=indent,
                                                   break_long_words=False, break_on_hyphens=False)]  # fmt: skip


def file_lines(outcome, seconds: float) -> list[str]:
    """The files a rollout wrote, named inside its folder."""
    p, out = outcome.paths, outcome.out_dir
    lines = [f"rolled out in {seconds:.1f} s into {out}/:", "  report.md, report.json  verdicts and remedies",
             "  rollout.npz             every step (keys: docs/deploy.md#rollout)"]  # fmt: skip
    if p["plots"]:
        lines.append(f"  plots/                  {len(p['plots'])} PNG plots")
    if p["video"] is not None:
        lines.append(f"  video: {p['video']}")
    return lines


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
        return exits.BAD_INPUT
    finally:
        if progress is not None:
            progress.stop()
    for line in summary_lines(outcome):
        console.print(line, soft_wrap=True)  # each line fits 80 columns already; rich never breaks one
    for line in file_lines(outcome, time.perf_counter() - t0):
        print(line)
    return exits.DONE


SHOWN = ("out", "episodes", "seed", "step", "plot-episodes", "video", "video-episodes", "video-fps", "overwrite", "progress")
"""The flags ``--help`` describes; the thresholds it names (docs/deploy.md#rollout)."""


def cli(argv: list[str] | None = None) -> int:
    """The command: parse the arguments, run, return the exit code."""
    args = helptext.parse(
        Args,
        argv,
        summary=__doc__ or "",
        shown=SHOWN,
        groups={"thresholds": "thresholds of the checks"},
        more="more flags (--help-all describes each; the checks: docs/deploy.md#rollout):",
    )
    try:
        return main(args)
    except KeyboardInterrupt:  # the report is written last
        return exits.interrupted("no report was written (an earlier one in the folder is as it was)")


if __name__ == "__main__":
    sys.exit(cli())
