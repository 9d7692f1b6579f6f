"""An exported actor drives the C MuJoCo arm in real time, paced to the wall clock.

    from ddpg_jax.deploy import realtime
    actor = realtime.load_actor("actor.pt")                       # TorchScript + its metadata
    result = realtime.run(actor, realtime.RealtimeConfig(duration_s=10), realtime.GoalConfig("circle"))
    paths = realtime.save_report(result, "runs/x/realtime")       # realtime.json, realtime.png, realtime_trace.npz

Everything the loop needs comes from the actor's metadata (``ddpg_jax.deploy.export.build_metadata``): the
robot's D-H table and the MJCF generated from it (checked against this version's generator), the
physics step and decimation (so the control rate: 60 Hz for the default training setting), the
observation layout and scalings, and the action rule with its per-joint ``max_step`` and limits.
The arm is :class:`ddpg_jax.envs.cpu.CpuReachEnv`'s model and data; each cycle

1. builds the observation from the metadata's layout out of MuJoCo's state (joint angles and
   speeds, the TCP site's pose against the goal pose, the previous action),
2. runs the TorchScript actor under ``torch.inference_mode`` (one thread),
3. applies the metadata's action rule (``ctrl = clip(q + clip(a, -1, 1) * max_step, q_min, q_max)``
   for position servos) and runs ``decimation`` ``mj_step`` calls, as ``CpuReachEnv.step`` does
   (``tests/test_realtime.py`` replays the recorded actions through it: same joint angles),
4. moves the goal (fixed, a sequence of random reachable goals, a circle or a figure-eight).

``CpuReachEnv.step`` itself is not called: its reward bookkeeping (a numpy rotation-vector in
float64) is not needed to control the arm; the observation here takes the rotation error
through MuJoCo's ``mju_mat2Quat`` and equals the env's to float32 precision (tested).

Pacing: cycle k is due at ``t0 + k * period``. The loop sleeps until ``spin_s`` before the
deadline and spins the rest (``time.sleep`` overshoots with Linux's default 50 us
timer slack, which the loop sets to 1 ns). A cycle misses its deadline when its work ends after
the next cycle is due; when the loop falls more than ``max_lag_cycles`` periods behind it re-anchors
the schedule instead of running a burst of catch-up cycles (the report counts the skipped periods).

Interference: the garbage collector is frozen (``gc.freeze``: everything allocated before the loop
is never scanned) and disabled during the loop, and collects only between goals, in a cycle's slack
(``gc_mode``); ``sys.setswitchinterval`` is lowered (``switch_interval_s``, 0.25 ms instead of 5 ms)
so a thread holding the GIL (the online learner, a status printer) hands it back quickly; while
learning, every other thread of the process but the learner's Python thread (which takes the GIL:
a GIL holder kept off the CPU would stall the control thread) runs at ``learn_nice`` (nice 10),
so the OS prefers the control thread to the learner's XLA compute threads; ``rt_priority`` > 0 puts the control thread under ``SCHED_FIFO`` (Linux, needs
root or CAP_SYS_NICE) for the duration of the loop. ``benchmarks/realtime_loop.py`` measures each.

Live status and the interactive viewer are served in a cycle's slack (only when at least
``SLACK_FOR_HOUSEKEEPING_S`` remains before the next deadline), never inside the timed work.

The package's parts: the settings (``config``), the exported actor and its metadata (``actor``), the
arm (``arm``), the goal plans (``goals``), the process settings (``settings``), the viewer
(``viewer``), the loop (``loop``) and the report (``report``); this package holds all their names.
Online fine-tuning, which the loop feeds, is :mod:`ddpg_jax.deploy.online`.
"""

from ddpg_jax.deploy.realtime.actor import (
    TRACK_SPEED_RANGE,
    ExportedActor,
    TaskMismatchWarning,
    check_metadata,
    load_actor,
    task_warning,
    trained_task,
)
from ddpg_jax.deploy.realtime.arm import OBS_PARTS, RealtimeArm
from ddpg_jax.deploy.realtime.config import GC_MODES, GOAL_MODES, PATH_MODES, PLANES, GoalConfig, RealtimeConfig, RealtimeError
from ddpg_jax.deploy.realtime.goals import FLOOR_CLEARANCE, IK_TOLERANCE, PATH_SAMPLES, PATH_SPEED_MARGIN, GoalPlan
from ddpg_jax.deploy.realtime.loop import CTRL_C, SLACK_FOR_HOUSEKEEPING_S, run
from ddpg_jax.deploy.realtime.report import (
    PLOT_FILE,
    REPORT_FILE,
    TRACE_FILE,
    RealtimeResult,
    check_out_dir,
    default_out_dir,
    missed_deadlines,
    plot_report,
    save_report,
    tracking_figures,
    why_not_reached,
)
from ddpg_jax.deploy.realtime.settings import loop_settings
from ddpg_jax.deploy.realtime.viewer import PassiveViewer, viewer_problem

__all__ = [
    "CTRL_C",
    "FLOOR_CLEARANCE",
    "GC_MODES",
    "GOAL_MODES",
    "IK_TOLERANCE",
    "OBS_PARTS",
    "PATH_MODES",
    "PATH_SAMPLES",
    "PATH_SPEED_MARGIN",
    "PLANES",
    "PLOT_FILE",
    "REPORT_FILE",
    "SLACK_FOR_HOUSEKEEPING_S",
    "TRACE_FILE",
    "TRACK_SPEED_RANGE",
    "ExportedActor",
    "GoalConfig",
    "GoalPlan",
    "PassiveViewer",
    "RealtimeArm",
    "RealtimeConfig",
    "RealtimeError",
    "RealtimeResult",
    "TaskMismatchWarning",
    "check_metadata",
    "check_out_dir",
    "default_out_dir",
    "load_actor",
    "loop_settings",
    "missed_deadlines",
    "plot_report",
    "run",
    "save_report",
    "task_warning",
    "tracking_figures",
    "trained_task",
    "why_not_reached",
    "viewer_problem",
]
