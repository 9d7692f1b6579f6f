"""The wall-clock-paced control loop (:func:`run`): observe, infer, act, step, move the goal, in a
cycle; status, viewer syncs and collections in its slack; an online learner fed beside it."""

from __future__ import annotations

import gc
import math
import time
import warnings
from typing import Callable

import numpy as np

from ddpg_jax.core import utils
from ddpg_jax.deploy.realtime.actor import ExportedActor, TaskMismatchWarning, task_warning, trained_task
from ddpg_jax.deploy.realtime.arm import RealtimeArm
from ddpg_jax.deploy.realtime.config import PATH_MODES, GoalConfig, RealtimeConfig
from ddpg_jax.deploy.realtime.goals import GoalPlan
from ddpg_jax.deploy.realtime.report import RealtimeResult, build_report, missed_deadlines
from ddpg_jax.deploy.realtime.settings import loop_settings
from ddpg_jax.deploy.realtime.viewer import PassiveViewer

CTRL_C = "interrupted (Ctrl-C)"
"""The report's ``stopped_early`` where Ctrl-C ended the loop (it finishes the cycle, then the report)."""
SLACK_FOR_HOUSEKEEPING_S = 2e-3
"""Status lines, viewer syncs and between-goal collections run only with this much slack left."""


def run(
    actor: ExportedActor,
    config: RealtimeConfig = RealtimeConfig(),
    goals: GoalConfig = GoalConfig(),
    *,
    learner=None,
    status: Callable[[dict], None] | None = None,
    viewer: PassiveViewer | None = None,
    plan: GoalPlan | None = None,
) -> RealtimeResult:
    """Drive the arm with ``actor`` for ``config.duration_s`` seconds; returns the trace and the report.

    ``learner``: an :class:`ddpg_jax.deploy.online.OnlineLearner` already prepared (compiled); it is started
    here, fed one transition per cycle and stopped at the end (its weights are swapped in at the
    start of the first cycle after each publication). ``status`` is called with live figures every
    ``config.status_every_s`` seconds, in slack. ``plan``: a :class:`GoalPlan` built beforehand (it
    solves and checks paths; ``goals`` is then ignored), else one is built here. Bad settings raise
    :class:`RealtimeError` before the loop starts.
    """
    import torch  # optional (the export extra): load_actor, which made ``actor``, said so where it is missing

    config = config.validate()
    if plan is None:
        goals_config = goals.validate()
        plan = GoalPlan(RealtimeArm(actor.metadata, seed=goals_config.seed), goals_config)
    goals_config = plan.config
    arm = plan.arm
    if learner is not None:
        learner.check_compatible(actor, arm)
    period = arm.control_dt
    n = max(1, int(round(config.duration_s / period)))
    trace = new_trace(n)
    notes: list[str] = []
    mismatch = task_warning(actor.metadata, goals_config)
    if mismatch:
        notes.append(f"task: {mismatch}")
        warnings.warn(mismatch, TaskMismatchWarning, stacklevel=2)
    notes += [f"training range: {w}" for w in plan.warnings]  # printed by the command before the loop
    arm.reset(plan.q0)
    prev_action = np.zeros(6, np.float32)
    obs_t = torch.from_numpy(arm.obs.reshape(1, -1))  # shares the observation buffer
    module, linears = actor.module, actor.linears
    noise_std = learner.noise_std if learner is not None else 0.0
    noise_rng = np.random.default_rng(goals_config.seed + 1)
    gc_times: list[float] = []
    swap_version = -1
    swaps = 0
    reanchors = 0
    skipped = 0
    clock = time.perf_counter
    sleep = time.sleep
    spin = config.spin_s
    threads_before = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    if learner is not None:
        pub = learner.published
        if pub is not None:  # the learner's starting weights (the run's checkpoint)
            _swap_in(linears, pub.layers)
            swap_version = pub.version
    with torch.inference_mode():  # warm-up outside the timed loop (first calls allocate)
        for _ in range(20):
            module(obs_t)
    status_next = config.status_every_s if config.status_every_s else math.inf
    viewer_dt = 1.0 / config.viewer_fps
    viewer_next = 0.0
    k = 0
    moving = plan.mode in PATH_MODES
    pose = arm.env_config.pose_task  # the success test then needs the orientation error too
    gc_due = False  # a goal changed: collect in the next slack long enough
    stopped_early = None
    if learner is not None:
        learner.start()
    try:
        keep = (learner.thread_id,) if learner is not None and learner.thread_id else ()
        with utils.StopFlag() as stop, loop_settings(config, learner is not None, notes, keep) as applied, torch.inference_mode():
            t0 = clock() + 0.002
            base = t0  # deadlines: base + (k - k_base) * period
            k_base = 0
            while k < n:
                deadline = base + (k - k_base) * period
                if config.paced:
                    remaining = deadline - clock()
                    if remaining > spin:
                        sleep(remaining - spin)
                    while clock() < deadline:
                        pass
                start = clock()
                # ---- the cycle
                if learner is not None:
                    pub = learner.published
                    if pub is not None and pub.version != swap_version:
                        _swap_in(linears, pub.layers)
                        swap_version = pub.version
                        swaps += 1
                        trace["swap"][k] = 1
                obs = arm.observe(plan.goal_pos, plan.goal_rot, prev_action)
                t_i = clock()
                action = module(obs_t)[0].numpy()
                t_i1 = clock()
                if noise_std:
                    action = action + noise_std * noise_rng.standard_normal(6).astype(np.float32)
                action = np.clip(action, -1.0, 1.0)
                if learner is not None:
                    learner.put(obs.copy(), action, arm.tcp_speed, plan.segment)
                arm.act(action)
                t_next = (k + 1) * period
                if moving:  # the goal at the end of the cycle: the path's at t_next (as CpuReachEnv.step)
                    plan.move_to(t_next)
                tcp, goal_pos = arm.tcp_pos, plan.goal_pos
                dx, dy, dz = tcp[0] - goal_pos[0], tcp[1] - goal_pos[1], tcp[2] - goal_pos[2]
                dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                trace["goal_pos"][k] = goal_pos
                trace["qpos"][k] = arm.data.qpos
                trace["dist"][k] = dist
                trace["action"][k] = action
                trace["tcp_speed"][k] = arm.tcp_speed
                trace["segment"][k] = plan.segment
                if plan.update(k, t_next, dist, arm.tcp_speed, arm.rot_error(plan.goal_rot) if pose else 0.0):
                    gc_due = True
                prev_action = action
                end = clock()
                # ---- bookkeeping (in slack)
                trace["scheduled"][k] = deadline - t0
                trace["start"][k] = start - t0
                trace["end"][k] = end - t0
                trace["infer"][k] = t_i1 - t_i
                k += 1
                if stop.stop:
                    stopped_early = CTRL_C
                    break
                next_deadline = base + (k - k_base) * period
                if config.paced and end - next_deadline > config.max_lag_cycles * period:
                    lag = int((end - next_deadline) // period)
                    skipped += lag
                    reanchors += 1
                    base, k_base = end, k
                    next_deadline = end
                slack = next_deadline - clock()
                if not config.paced or slack < SLACK_FOR_HOUSEKEEPING_S:
                    continue
                if gc_due and config.gc_mode == "between-goals":
                    gc_due = False
                    g0 = clock()
                    gc.collect()
                    gc_times.append(clock() - g0)
                elif viewer is not None and end - t0 >= viewer_next:
                    viewer_next = end - t0 + viewer_dt
                    viewer.sync(plan.goal_pos)
                    if not viewer.running():
                        stopped_early = "viewer closed"
                        break
                elif status is not None and end - t0 >= status_next:
                    status_next = end - t0 + config.status_every_s
                    status(_live(trace, k, period, plan, learner, swaps))
    finally:
        if learner is not None:
            learner.stop()
        torch.set_num_threads(threads_before)
    for key in trace:
        trace[key] = trace[key][:k]
    garbage = gc.collect() if config.gc_mode != "normal" else None
    report = build_report(
        actor, arm, plan, config, applied, trace, period, notes, gc_times, garbage, swaps, reanchors, skipped, stopped_early, learner
    )
    report["task"] = {"trained": trained_task(actor.metadata), "goal_mode": plan.mode, "warning": mismatch}
    return RealtimeResult(trace, report, arm, plan)


def new_trace(n: int) -> dict[str, np.ndarray]:
    """The per-cycle arrays of :attr:`RealtimeResult.trace` for ``n`` cycles, allocated before the loop."""
    return {
        "scheduled": np.zeros(n),
        "start": np.zeros(n),
        "end": np.zeros(n),
        "infer": np.zeros(n),
        "qpos": np.zeros((n, 6)),
        "goal_pos": np.zeros((n, 3)),
        "dist": np.zeros(n),
        "action": np.zeros((n, 6), np.float32),
        "tcp_speed": np.zeros(n),
        "segment": np.zeros(n, np.int32),
        "swap": np.zeros(n, np.int8),
    }


def _swap_in(linears, layers) -> None:
    """Copy published (weight (out, in), bias) numpy layers into the module's parameters."""
    import torch  # optional (the export extra), as in run

    with torch.no_grad():
        for (w, b), (nw, nb) in zip(linears, layers):
            w.copy_(torch.from_numpy(nw))
            b.copy_(torch.from_numpy(nb))


def _live(trace, k, period, plan, learner, swaps) -> dict:
    lo = max(0, k - int(round(1.0 / period)))
    cyc = (trace["end"][lo:k] - trace["start"][lo:k]) * 1e3
    missed = int(np.sum(missed_deadlines(trace["scheduled"][:k], trace["end"][:k], period)))
    out = {
        "t": float(trace["end"][k - 1]),
        "cycles": k,
        "cycle_p50_ms": float(np.percentile(cyc, 50)),
        "cycle_p99_ms": float(np.percentile(cyc, 99)),
        "cycle_max_ms": float(cyc.max()),
        "missed": missed,
        "dist_m": float(trace["dist"][k - 1]),
        "segment": int(plan.segment),
        "goals_reached": sum(e["reached"] for e in plan.events) if plan.mode not in PATH_MODES else None,
        "infer_p50_ms": float(np.percentile(trace["infer"][lo:k], 50) * 1e3),
        "swaps": swaps,
    }
    if learner is not None:
        out.update(learner.live())
    return out
