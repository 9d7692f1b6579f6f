"""The process around the loop: garbage collector, switch interval, timer slack, thread niceness and
real-time scheduling (:func:`loop_settings`), each applied for the loop and restored after."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import sys
import threading
from typing import Any

from ddpg_jax.deploy.realtime.config import RealtimeConfig

_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


@contextlib.contextmanager
def loop_settings(config: RealtimeConfig, learning: bool, notes: list[str], keep_threads: tuple[int, ...] = ()):
    """GC, switch interval, timer slack, thread niceness and scheduling for the loop; all restored after.

    While learning, every thread but the calling (control) thread and ``keep_threads`` gets nice
    ``config.learn_nice``: the learner's XLA compute threads then yield the CPU to the control
    thread. The learner's Python thread is kept at its priority: it holds the GIL now and then, and
    a GIL holder that other processes keep off the CPU would keep the control thread waiting.
    Appends what was applied (or why not) to ``notes``; yields a dict of the applied settings.
    """
    applied: dict[str, Any] = {"gc_mode": config.gc_mode}
    gc_was_enabled = gc.isenabled()
    old_switch = sys.getswitchinterval()
    libc = _libc() if sys.platform.startswith("linux") else None
    old_slack = None
    reniced: list[tuple[int, int]] = []
    old_sched = None
    try:
        if config.gc_mode != "normal":
            gc.collect()
            gc.freeze()
            gc.disable()
        if config.switch_interval_s > 0:
            sys.setswitchinterval(config.switch_interval_s)
        applied["switch_interval_s"] = sys.getswitchinterval()
        if config.timer_slack_ns and libc is not None:
            old_slack = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
            libc.prctl(_PR_SET_TIMERSLACK, int(config.timer_slack_ns), 0, 0, 0)
            applied["timer_slack_ns"] = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
        if learning and config.learn_nice and sys.platform.startswith("linux"):
            me = threading.get_native_id()
            for tid in _thread_ids():
                if tid == me or tid in keep_threads:
                    continue
                try:
                    old = os.getpriority(os.PRIO_PROCESS, tid)
                    if old < config.learn_nice:
                        os.setpriority(os.PRIO_PROCESS, tid, config.learn_nice)
                        reniced.append((tid, old))
                except OSError:
                    pass
            applied["reniced_threads"] = len(reniced)
        if config.rt_priority:
            if not hasattr(os, "sched_setscheduler"):
                notes.append("rt_priority: SCHED_FIFO is not available on this platform; normal scheduling")
            else:
                try:
                    old_sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(config.rt_priority))
                    applied["sched"] = f"SCHED_FIFO {config.rt_priority}"
                except OSError as err:
                    old_sched = None
                    notes.append(
                        f"rt_priority {config.rt_priority}: SCHED_FIFO refused ({err.strerror}); normal scheduling "
                        "(run as root or grant CAP_SYS_NICE)"
                    )
        applied.setdefault("sched", "normal")
        yield applied
    finally:
        if old_sched is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old_sched[0], old_sched[1])
        for tid, old in reniced:
            with contextlib.suppress(OSError):  # lowering nice again needs CAP_SYS_NICE
                os.setpriority(os.PRIO_PROCESS, tid, old)
        if old_slack is not None and libc is not None:
            libc.prctl(_PR_SET_TIMERSLACK, int(old_slack), 0, 0, 0)
        sys.setswitchinterval(old_switch)
        if config.gc_mode != "normal":
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []
