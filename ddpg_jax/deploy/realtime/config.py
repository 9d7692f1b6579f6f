"""The real-time run's settings: how the loop runs (:class:`RealtimeConfig`) and where the goal is
(:class:`GoalConfig`), their checks, and :class:`RealtimeError`."""

from __future__ import annotations

import dataclasses

from ddpg_jax.core import checks
from ddpg_jax.core.utils import FieldError

GOAL_MODES = ("fixed", "random", "circle", "figure8")
PATH_MODES = ("circle", "figure8")
GC_MODES = ("between-goals", "never", "normal")
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


class RealtimeError(FieldError):
    """The real-time run cannot be done as asked; the message says what is wrong and how to fix it.

    Errors of a config field carry ``field`` (its name), ``value`` and ``allowed``, so a script can
    name its own flag for it."""


@dataclasses.dataclass(frozen=True)
class RealtimeConfig:
    """How the control loop runs (the rate itself comes from the actor's metadata)."""

    duration_s: float = 10.0
    """Wall-clock length of the run [s] (cycles = duration x control rate)."""
    paced: bool = True
    """Pace cycles to the wall clock; False runs them back to back (the unpaced cycle cost)."""
    spin_s: float = 2e-4
    """Sleep until this long before each deadline, then spin on the clock [s]."""
    max_lag_cycles: int = 3
    """When the loop is this many periods behind, re-anchor the schedule instead of catching up."""
    gc_mode: str = "between-goals"
    """``between-goals``: gc frozen and disabled, one collection after each goal change, in slack
    (moving goals: at each training-horizon boundary);
    ``never``: frozen and disabled for the whole loop; ``normal``: Python's default (for comparison)."""
    switch_interval_s: float = 2.5e-4
    """``sys.setswitchinterval`` during the loop [s] (Python's default is 5 ms); 0 leaves it."""
    timer_slack_ns: int = 1
    """Linux timer slack of the control thread during the loop [ns] (0 leaves it; default 50 us)."""
    rt_priority: int = 0
    """``SCHED_FIFO`` priority of the control thread during the loop (1-99; 0 = normal scheduling)."""
    learn_nice: int = 10
    """While learning, the other threads (but the learner's Python thread) get this nice value (0 = leave them)."""
    torch_threads: int = 1
    """torch intra-op threads for inference (batch 1: more threads only add overhead)."""
    status_every_s: float = 0.5
    """Interval of live status callbacks [s] (0 = none)."""
    viewer_fps: float = 30.0
    """Largest rate of interactive-viewer updates [Hz]."""

    def validate(self) -> "RealtimeConfig":
        """Raise :class:`RealtimeError` naming the bad field and what is allowed; return self."""
        rules = [
            ("duration_s", checks.is_number(self.duration_s) and self.duration_s > 0, "a positive number of seconds"),
            ("spin_s", checks.is_number(self.spin_s) and 0 <= self.spin_s <= 0.01, "in [0, 0.01] s"),
            ("max_lag_cycles", checks.is_int(self.max_lag_cycles) and self.max_lag_cycles >= 1, "an integer >= 1"),
            ("gc_mode", self.gc_mode in GC_MODES, f"one of {list(GC_MODES)}"),
            (
                "switch_interval_s",
                checks.is_number(self.switch_interval_s) and 0 <= self.switch_interval_s <= 0.1,
                "in [0, 0.1] s (0 = leave Python's)",
            ),
            ("timer_slack_ns", checks.is_int(self.timer_slack_ns) and self.timer_slack_ns >= 0, "an integer >= 0 (0 = leave it)"),
            ("rt_priority", checks.is_int(self.rt_priority) and 0 <= self.rt_priority <= 99, "an integer in [0, 99] (0 = off)"),
            ("learn_nice", checks.is_int(self.learn_nice) and 0 <= self.learn_nice <= 19, "an integer in [0, 19]"),
            ("torch_threads", checks.is_int(self.torch_threads) and self.torch_threads >= 1, "an integer >= 1"),
            ("status_every_s", checks.is_number(self.status_every_s) and self.status_every_s >= 0, ">= 0 s (0 = no status)"),
            ("viewer_fps", checks.is_number(self.viewer_fps) and self.viewer_fps > 0, "> 0 Hz"),
        ]
        checks.check(self, rules, checks.ATTRIBUTE, RealtimeError)
        return self


@dataclasses.dataclass(frozen=True)
class GoalConfig:
    """Where the goal is: fixed, a sequence of random reachable goals, or moving along a path."""

    mode: str = "random"
    """``fixed`` (one goal), ``random`` (a sequence of random reachable goals), ``circle`` or
    ``figure8`` (a moving goal, the case for which the document prefers learning to re-solving IK)."""
    goal: tuple[float, float, float] | None = None
    """Fixed mode: goal position [m] in the base frame (default: the TCP of a random configuration)."""
    start: tuple[float, float, float, float, float, float] | None = None
    """Start joint configuration [rad] (default: random, or the path centre's configuration)."""
    center: tuple[float, float, float] | None = None
    """Path modes: centre of the path [m] (default: the TCP of a random configuration whose path is reachable)."""
    radius: float = 0.1
    """Path modes: circle radius / half-width of the figure-eight [m]."""
    speed: float = 0.1
    """Path modes: mean goal speed along the path [m/s]."""
    plane: str = "xy"
    """Path modes: plane of the path (``xy`` horizontal, ``xz``, ``yz``)."""
    hold_s: float = 0.5
    """Random mode: a reached goal is held this long before the next one [s]."""
    timeout_s: float = 5.0
    """Random mode: a goal not reached within this time is given up [s]."""
    seed: int = 0
    """Seed of the start configuration and the goals."""

    def validate(self) -> "GoalConfig":
        """Raise :class:`RealtimeError` naming the bad field and what is allowed; return self."""
        rules = [
            ("mode", self.mode in GOAL_MODES, f"one of {list(GOAL_MODES)}"),
            ("goal", self.goal is None or checks.is_vector(self.goal, 3), "three finite numbers x y z [m]"),
            ("start", self.start is None or checks.is_vector(self.start, 6), "six finite joint angles [rad]"),
            ("center", self.center is None or checks.is_vector(self.center, 3), "three finite numbers x y z [m]"),
            ("radius", checks.is_number(self.radius) and self.radius > 0, "a positive distance [m]"),
            ("speed", checks.is_number(self.speed) and self.speed > 0, "a positive speed [m/s]"),
            ("plane", self.plane in PLANES, f"one of {list(PLANES)}"),
            ("hold_s", checks.is_number(self.hold_s) and self.hold_s >= 0, ">= 0 s"),
            ("timeout_s", checks.is_number(self.timeout_s) and self.timeout_s > 0, "> 0 s"),
            ("seed", checks.is_int(self.seed), "an integer"),
        ]
        checks.check(self, rules, checks.ATTRIBUTE, RealtimeError)
        if self.goal is not None and self.mode != "fixed":
            raise RealtimeError(
                f"a goal position {list(self.goal)} is for mode 'fixed' (this is mode {self.mode!r})",
                "goal",
                self.goal,
                "only with mode fixed",
            )
        if self.center is not None and self.mode not in PATH_MODES:
            raise RealtimeError(
                f"a path centre {list(self.center)} is for modes 'circle' and 'figure8' (this is mode {self.mode!r})",
                "center",
                self.center,
                "only with mode circle or figure8",
            )
        return self
