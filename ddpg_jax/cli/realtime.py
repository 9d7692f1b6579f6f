"""Drive the C MuJoCo arm in real time with an exported actor (its actor.pt).

The arm, control rate, observation and action rule come from the actor's metadata; cycles are
paced to the wall clock. Goals: fixed, random reachable ones (drawn from the joint range the actor
was trained on) or a moving goal on a circle or figure-eight. At the end a summary (cycle times,
deadlines, tracking error, goals reached and why the others were not) and realtime.json, .png and
_trace.npz in realtime/ beside the actor (an earlier report is kept unless --overwrite). Exit
codes: 0 done, 1 a failure during the run, 2 bad input, 130 Ctrl-C. More: docs/deploy.md#realtime.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import textwrap
import time
import warnings
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console
from rich.table import Table

from ddpg_jax.cli import exits, helptext
from ddpg_jax.core import utils
from ddpg_jax.core.utils import folder_problem, one_line
from ddpg_jax.deploy import realtime as rt
from ddpg_jax.evaluate import render


@dataclasses.dataclass(frozen=True)
class Args:
    actor: tyro.conf.Positional[Path]
    """An actor.pt or actor.pt2 written by scripts/export.py."""
    duration: float = 10.0
    """Length of the run [s of wall clock]."""
    mode: Literal["fixed", "random", "circle", "figure8"] = "random"
    """Goals: one fixed, a random sequence, or moving on a circle / figure-eight."""
    goal: tuple[float, float, float] | None = None
    """--mode fixed: the goal x y z [m] (default: a random reachable one)."""
    start: tuple[float, float, float, float, float, float] | None = None
    """Start joint angles [rad] (default: random, or the path centre's)."""
    center: tuple[float, float, float] | None = None
    """Path modes: its centre x y z [m] (default: a random reachable one)."""
    radius: float = 0.1
    """Path modes: radius / half-width [m]."""
    speed: float = 0.1
    """Path modes: mean goal speed [m/s]."""
    plane: Literal["xy", "xz", "yz"] = "xy"
    """Path modes: the plane of the path."""
    hold: float = 0.5
    """--mode random: hold a reached goal this long [s]."""
    timeout: float = 5.0
    """--mode random: give a goal up after this long [s]."""
    seed: int = 0
    """Seed of the start and the goals."""
    out: Path | None = None
    """Report folder (default: realtime/ beside the actor)."""
    overwrite: bool = False
    """Replace an earlier report (and --record video)."""
    viewer: bool = False
    """MuJoCo's viewer (needs a display); closing it ends the run."""
    record: Path | None = None
    """Render the run offscreen to this .mp4 or .gif afterwards."""
    record_fps: float = 30.0
    """Frames per second of --record (the trajectory is sampled at this rate)."""
    record_size: tuple[int, int] = (640, 480)
    """Width and height of --record [pixels]."""
    learn: Path | None = None
    """Fine-tune online the run the actor was exported from."""
    learn_out: Path | None = None
    """Where the fine-tuned run goes (default: RUN_DIR-online-<time> beside the run)."""
    learn_batch: int = 256
    """Online minibatch size."""
    learn_updates_per_call: int = 4
    """Updates per jitted learner call (weights are published after each)."""
    learn_updates_per_transition: float = 1.0
    """Most updates per received transition."""
    learn_noise: float | None = None
    """Exploration noise std added to actions while learning (default: the run's --noise-end)."""
    gc: Literal["between-goals", "never", "normal"] = "between-goals"
    """Garbage collector during the loop: frozen and disabled, collecting between goals / never; or normal."""
    switch_interval: float = 2.5e-4
    """sys.setswitchinterval during the loop [s] (Python's default: 5 ms)."""
    spin: float = 2e-4
    """Spin on the clock for this last part of each wait [s]."""
    rt_priority: int = 0
    """SCHED_FIFO priority of the loop (1-99, needs root; 0 = off)."""
    unpaced: bool = False
    """Cycles back to back (the cycle cost; not real time)."""
    quiet: bool = False
    """No live status line."""


class _Status:
    """The live status line (stderr): rewritten in place on a terminal, one line per 2 s otherwise."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.last = -math.inf
        self.width = min(shutil.get_terminal_size((80, 24)).columns, 80) - 1

    def __call__(self, s: dict) -> None:
        if not self.enabled or (not self.tty and s["t"] - self.last < 2.0):
            return
        self.last = s["t"]
        line = status_line(s, self.width)
        sys.stderr.write(("\r" + line + "\x1b[K") if self.tty else line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


def status_line(s: dict, width: int = 79) -> str:
    """The live figures in at most ``width`` columns: the most important first (time, cycle p99,
    missed deadlines, distance, goals, learning), the others (p50, max, inference) where they fit."""
    parts = [
        (0, f"t {s['t']:5.1f} s"),
        (0, f"p99 {s['cycle_p99_ms']:.3f} ms"),
        (0, f"missed {s['missed']}"),
        (0, f"dist {s['dist_m'] * 1e3:.0f} mm"),
    ]
    if s.get("goals_reached") is not None:
        parts.append((0, f"goals {s['goals_reached']}/{s['segment'] + 1}"))
    if "learn_updates" in s:
        parts.append((1, f"learn {s['learn_updates']} upd v{s['learn_version']}"))
    parts += [(2, f"p50 {s['cycle_p50_ms']:.3f}"), (2, f"max {s['cycle_max_ms']:.3f}"), (3, f"infer {s['infer_p50_ms']:.3f} ms")]
    for level in (3, 2, 1, 0):
        line = " | ".join(text for rank, text in parts if rank <= level)
        if len(line) <= width:
            return line
    return line[:width]


FLAGS = {
    # RealtimeConfig / GoalConfig / OnlineConfig field -> this script's flag
    "duration_s": "--duration",
    "spin_s": "--spin",
    "gc_mode": "--gc",
    "switch_interval_s": "--switch-interval",
    "rt_priority": "--rt-priority",
    "hold_s": "--hold",
    "timeout_s": "--timeout",
    "batch_size": "--learn-batch",
    "updates_per_call": "--learn-updates-per-call",
    "updates_per_transition": "--learn-updates-per-transition",
    "noise_std": "--learn-noise",
}


def _error(msg: str) -> int:
    print(f"error: {one_line(msg)}", file=sys.stderr)
    return exits.BAD_INPUT


def _flag_error(err: ValueError) -> str:
    """A config error in terms of this script's flags."""
    field = getattr(err, "field", None)
    if field is None or getattr(err, "allowed", None) is None:
        return str(err)
    flag = FLAGS.get(field, "--" + field.replace("_", "-"))
    value = err.value
    shown = " ".join(map(str, value)) if isinstance(value, tuple) else value
    return f"{flag} {shown} is not allowed: {err.allowed}"


def main(args: Args) -> int:
    if args.learn is not None:  # the learner's XLA runs single-threaded: the control thread keeps a core
        os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

    config = rt.RealtimeConfig(
        duration_s=args.duration,
        paced=not args.unpaced,
        spin_s=args.spin,
        gc_mode=args.gc,
        switch_interval_s=args.switch_interval,
        rt_priority=args.rt_priority,
        status_every_s=0.0 if args.quiet else 0.5,
    )
    goals = rt.GoalConfig(
        mode=args.mode,
        goal=args.goal,
        start=args.start,
        center=args.center,
        radius=args.radius,
        speed=args.speed,
        plane=args.plane,
        hold_s=args.hold,
        timeout_s=args.timeout,
        seed=args.seed,
    )
    learner = None
    try:
        config.validate()
        goals.validate()
        actor = rt.load_actor(args.actor)  # the inputs first: the actor and its metadata, a run to fine-tune
        if args.learn is not None:
            from ddpg_jax.deploy import online  # JAX, for --learn only (a run without it never imports JAX)

            oc = online.OnlineConfig(
                batch_size=args.learn_batch,
                updates_per_call=args.learn_updates_per_call,
                updates_per_transition=args.learn_updates_per_transition,
                noise_std=args.learn_noise,
                seed=args.seed,
            )
            learner = online.OnlineLearner(args.learn, oc, out_dir=args.learn_out)
        out = rt.check_out_dir(args.out if args.out is not None else rt.default_out_dir(args.actor), overwrite=args.overwrite)
        if args.record is not None:
            if args.record.suffix.lower() not in render.FORMATS:
                return _error(f"--record {args.record}: the video must end in {' or '.join(render.FORMATS)}")
            if not args.record.parent.is_dir():
                return _error(f"--record {args.record}: folder {args.record.parent} does not exist")
            if args.record.exists() and not args.overwrite:
                return _error(f"--record {args.record} exists: pass --overwrite to replace it, or choose another file")
            if folder_problem(args.record.parent):
                return _error(f"--record {args.record}: {folder_problem(args.record.parent)}; choose a writable folder")
            if not (math.isfinite(args.record_fps) and args.record_fps > 0):
                return _error(f"--record-fps {args.record_fps}: it must be a positive number")
            w, h = args.record_size
            if not (16 <= w <= render.MAX_WIDTH and 16 <= h <= render.MAX_HEIGHT and w % 2 == 0 and h % 2 == 0):
                return _error(f"--record-size {w} {h}: even sizes up to {render.MAX_WIDTH} x {render.MAX_HEIGHT}")
            problem = render.gl_status(args.record.suffix[1:])
            if problem:
                return _error(f"--record: {problem}")
        if args.viewer and rt.viewer_problem():
            return _error(rt.viewer_problem())
        arm = rt.RealtimeArm(actor.metadata, seed=args.seed)
        plan = rt.GoalPlan(arm, goals)
        if learner is not None:
            utils.enable_compilation_cache()
            print(f"learning: restoring {args.learn} (checkpoint {learner.step}) and compiling the update ...", file=sys.stderr)
            learner.prepare()
            learner.check_compatible(actor, arm)
        viewer = rt.PassiveViewer(arm) if args.viewer else None
    except ValueError as err:  # RealtimeError, OnlineError, GoalConfig / RealtimeConfig checks
        return _error(_flag_error(err))

    meta = actor.metadata
    header = (
        f"{actor.path}: {meta['robot']['name']} run {meta.get('run', {}).get('run_id')}, {meta['control_rate_hz']:.0f} Hz "
        f"(physics {1 / meta['physics_dt']:.0f} Hz x {meta['decimation']}), goal {args.mode}, {args.duration:g} s"
        + (f", learning from {args.learn}" if learner else "")
        + ("" if config.paced else " (unpaced)")
    )
    for line in [header, f"trained on {plan.range_text}; random starts and goals are drawn from it"]:
        print(fill(line), file=sys.stderr)
    mismatch = rt.task_warning(meta, plan.config)
    for warning in ([mismatch] if mismatch else []) + plan.warnings:
        print(f"warning: {one_line(warning)}", file=sys.stderr)  # one line each, as an error
    status = _Status(not args.quiet)
    try:
        with warnings.catch_warnings():  # printed above
            warnings.simplefilter("ignore", rt.TaskMismatchWarning)
            result = rt.run(actor, config, plan=plan, learner=learner, status=status, viewer=viewer)
    finally:
        status.close()
        if viewer is not None:
            viewer.close()
    paths = rt.save_report(result, out)
    rc = exits.DONE
    print_summary(result.report, paths)
    if learner is not None:
        if learner.error is not None:
            print(
                f"error: the learner thread failed: {learner.stats()['error']} (the control loop went on with the last weights)",
                file=sys.stderr,
            )
            rc = exits.FAILED
        else:
            saved = learner.save()
            print(f"fine-tuned run saved to {saved}: python scripts/export.py {saved} --out {saved}/actor.pt")
    if args.record is not None:
        stride = max(1, round(result.report["control_rate_hz"] / args.record_fps))
        fps = result.report["control_rate_hz"] / stride
        t0 = time.perf_counter()
        try:
            video = render.render_video(
                result.arm.robot,
                result.trace["qpos"][::stride],
                result.trace["goal_pos"][::stride],
                args.record,
                fps,
                width=args.record_size[0],
                height=args.record_size[1],
                goal_radius=result.arm.env_config.success_radius,
            )
            print(
                f"video: {video} ({len(result.trace['qpos'][::stride])} frames at {fps:.1f} fps, {time.perf_counter() - t0:.1f} s to render)"
            )
        except (render.RenderError, ValueError) as err:
            print(f"error: --record failed: {err}", file=sys.stderr)
            rc = exits.FAILED
    if result.report["stopped_early"] == rt.CTRL_C and rc == exits.DONE:
        return exits.interrupted(f"the report of the {result.report['cycles']} cycles run is in {out}")
    return rc


def fill(text: str, indent: str = "") -> str:
    """``text`` wrapped at spaces to 80 columns (paths stay whole), later lines indented."""
    return textwrap.fill(text, 80, subsequent_indent=indent, break_long_words=False, break_on_hyphens=False)


def print_summary(report: dict, paths: dict) -> None:
    def ms(d, key):
        return "-" if d is None or d.get(key) is None else f"{d[key]:.3f}"

    table = Table(
        title=f"real-time run: {report['robot']} at {report['control_rate_hz']:.0f} Hz, {report['cycles']} cycles"
        + (f" ({report['stopped_early']})" if report["stopped_early"] else "")
    )
    table.add_column("metric")
    table.add_column("p50", justify="right")
    table.add_column("p99", justify="right")
    table.add_column("max", justify="right")
    for name, key in (("cycle work (ms)", "cycle_ms"), ("wake-up latency (ms)", "wakeup_latency_ms"), ("inference (ms)", "inference_ms")):
        d = report[key]
        table.add_row(name, ms(d, "p50"), ms(d, "p99"), ms(d, "max"))
    te = report["tracking_error_m"]
    table.add_row("tracking error (m)", f"{te['p50']:.4f}", f"{te['p99']:.4f}", f"{te['max']:.4f}")
    console = Console()
    console.print(table)
    lines = []
    if report["paced"]:
        lines.append(
            f"missed deadlines: {report['missed_deadlines']} of {report['cycles']} ({100 * report['missed_fraction']:.2f}%), "
            f"schedule re-anchored {report['reanchors']} times"
        )
    lines.append(
        f"tracking error: RMS {te['rms']:.4f} m, p95 {te['p95']:.4f} m, mean {te['mean']:.4f} m, final {te['final']:.4f} m, "
        f"within {te['success_radius_m'] * 100:.0f} cm {100 * te['within_success_radius']:.1f}% of the time"
    )
    if te.get("rms_after_settling") is not None:
        lines.append(
            f"tracking error after the first {te['settling_s']:g} s: RMS {te['rms_after_settling']:.4f} m, "
            f"p95 {te['p95_after_settling']:.4f} m"
        )
    goals = report["goals"]
    if goals.get("goals_total") is not None:
        lines.append(f"goals reached: {goals['goals_reached']} of {goals['goals_total']}")
        for ev in goals.get("per_goal", []):
            if ev.get("not_reached"):
                how = f"timed out after {ev['t_end'] - ev['t_start']:.1f} s" if ev.get("timed_out") else "not reached when the run ended"
                lines.append(f"  goal {ev['segment']} {how}: {ev['not_reached']['why']}")
    else:
        lines.append(f"{goals['mode']} of radius {goals['radius']} m at {goals['speed']} m/s: {goals['laps']:.2f} laps")
    if "learning" in report:
        le = report["learning"]
        lines.append(
            f"learning: {le['transitions_stored']} transitions, {le['updates']} updates, {le['weight_swaps']} weight swaps "
            f"(update call p50 {le['update_call_ms_p50'] or 0:.1f} ms, learner busy {100 * (le['learner_busy_fraction'] or 0):.0f}%)"
        )
    gc_ = report["gc"]
    applied = ", ".join(f"{k} {v}" for k, v in report["applied"].items() if k != "gc_mode")
    lines.append(f"gc {gc_['mode']}: {gc_['collections_in_loop']} collections in the loop; {applied}")
    lines += [f"note: {n}" for n in report["notes"]]
    for line in lines:
        print(fill(line, indent="    " if line.startswith("  ") else "  "))  # at spaces: a path stays whole
    for name in ("report", "plot", "trace"):
        print(f"{name}: {paths[name]}")  # whole lines, each pastes as it is


SHOWN = ("duration", "mode", "goal", "start", "center", "radius", "speed", "plane", "hold", "timeout", "seed", "out",
         "overwrite", "viewer", "record", "learn", "rt-priority", "unpaced", "quiet")  # fmt: skip
"""The flags ``--help`` describes; it names the others (recording, learning, the loop's settings)."""
GROUPS = {
    **{name: "recording" for name in ("record_fps", "record_size")},
    **{name: "learning" for name in ("learn_out", "learn_batch", "learn_updates_per_call", "learn_updates_per_transition", "learn_noise")},
    **{name: "the loop" for name in ("gc", "switch_interval", "spin")},
}


def cli(argv: list[str] | None = None) -> int:
    """The command: parse the arguments, run, return the exit code."""
    args = helptext.parse(
        Args, argv, summary=__doc__ or "", shown=SHOWN, groups=GROUPS,
        more="more flags (--help-all describes each; docs/deploy.md#realtime):",
    )  # fmt: skip
    try:
        return main(args)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the loop: no report
        return exits.interrupted("no report was written")


if __name__ == "__main__":
    sys.exit(cli())
