"""Training progress: a two-line live bar that fits 80 columns, or one printed line per chunk.

While the first chunk compiles it shows the seconds elapsed and how long that took before here
(first-chunk times per device and config shape, kept in JAX's compilation-cache folder).
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

TIMES_FILE = "ddpg_jax_first_chunk_s.json"
"""First-chunk seconds of earlier runs, per device kind and config shape, in the compilation-cache folder."""
KEPT_TIMES = 5
"""Earlier first-chunk times kept per key; the display shows their median, or their range where it is wide."""
WIDE_RANGE = 1.5
"""Earlier times whose largest is over this many times their smallest (a cold and a warm compilation
cache, say) are shown as a range."""
SHAPE_FIELDS = (
    "robot", "task", "backend", "algo", "num_envs", "batch_size", "chunk_steps", "buffer_size", "updates_per_step",
    "n_step", "hidden", "critic_hidden", "critic_atoms", "devices", "noise_type", "seeds",
)  # fmt: skip
"""TrainConfig fields that change the compiled training chunk's size (the compile-time key)."""
LINE_INTERVAL_S = 15.0
"""Seconds between the printed "compiling" lines where no live bar can be drawn."""
SEPARATOR = " | "
CARRIED = ("success_rate", "episode_return")
"""Row values of finished episodes: where a chunk finished none (NaN), the display keeps the previous one."""


def _now() -> float:
    """The clock of the display (tests replace it)."""
    return time.perf_counter()


def compile_key(config: Any) -> str:
    """The key of a config's first-chunk time: device platform and kind, jax version, XLA_FLAGS and :data:`SHAPE_FIELDS`."""

    device = jax.devices()[0]
    values = config.flat() if hasattr(config, "flat") else vars(config)
    key = {name: values[name] for name in SHAPE_FIELDS if name in values}
    key.update(device=f"{device.platform}:{device.device_kind}", jax=jax.__version__, xla_flags=os.environ.get("XLA_FLAGS", ""))
    return json.dumps(key, sort_keys=True, default=str)


def default_times_dir() -> Path | None:
    """JAX's persistent compilation-cache folder, or None where the cache is off."""

    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) if folder else None


class CompileTimes:
    """First-chunk seconds of earlier runs, keyed by :func:`compile_key`, in ``folder / TIMES_FILE``."""

    def __init__(self, folder: Path | None):
        self.path = Path(folder) / TIMES_FILE if folder is not None else None

    def _read(self) -> dict[str, list[float]]:
        if self.path is None:
            return {}
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def earlier(self, key: str) -> list[float]:
        """The remembered first-chunk seconds of ``key``, oldest first."""
        return [float(t) for t in self._read().get(key, []) if isinstance(t, (int, float)) and math.isfinite(t)]

    def usual(self, key: str) -> str | None:
        """``70 s`` (the median of the earlier times), ``5-36 s`` (their range, where it is wide), or None."""
        times = self.earlier(key)
        if not times:
            return None
        low, high = min(times), max(times)
        return f"{low:.0f}-{high:.0f} s" if high > WIDE_RANGE * max(low, 1.0) else f"{statistics.median(times):.0f} s"

    def remember(self, key: str, seconds: float) -> None:
        """Add a first-chunk time (the newest :data:`KEPT_TIMES` are kept); never raises on an unwritable folder."""
        if self.path is None or not self.path.parent.is_dir():
            return
        data = self._read()
        data[key] = ([*data.get(key, []), round(float(seconds), 2)])[-KEPT_TIMES:]
        with contextlib.suppress(OSError):
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{TIMES_FILE}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "w") as f:
                    json.dump(data, f, indent=1)
                os.replace(tmp, self.path)
            finally:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)


def _values(v: Any) -> list[float]:
    """The finite floats of a scalar or of per-run values (None and NaN dropped)."""
    if v is None:
        return []
    try:
        arr = np.asarray(v, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return []
    return [float(x) for x in arr if math.isfinite(x)]


def _runs(v: Any) -> int:
    """How many runs a value holds: 1 for a scalar, the length of a per-run list."""
    return 1 if v is None or np.ndim(v) == 0 else int(np.size(v))


def _number(v: Any, fmt: str) -> str:
    """A scalar, or the mean of per-run values, formatted; "-" where there is none."""
    vals = _values(v)
    return format(sum(vals) / len(vals), fmt) if vals else "-"


def success_text(v: Any) -> str:
    """``success 62%``, or for per-run rates ``success 62% (min 41% of 4 runs)``."""
    vals = _values(v)
    if not vals:
        return "success -"
    mean = sum(vals) / len(vals)
    if _runs(v) == 1:
        return f"success {mean:.0%}"
    return f"success {mean:.0%} (min {min(vals):.0%} of {_runs(v)} runs)"


def clock(seconds: float | None) -> str:
    """``M:SS`` or ``H:MM:SS``; "-" for None."""
    if seconds is None or not math.isfinite(seconds):
        return "-"
    s = int(round(max(seconds, 0.0)))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """The progress of ``ddpg_jax.training.loop.train``: a live two-line bar in a terminal or Jupyter (with
    ipywidgets), else one printed line per chunk (and a "compiling" line every :data:`LINE_INTERVAL_S`)."""

    def __init__(self, config: Any, enabled: bool, start: int, *, console: Any = None, times_dir: Path | None = None):
        self.enabled = enabled
        self.total = config.num_chunks
        self.start = start
        self.chunk_steps = config.chunk_steps
        self.config = config
        self.console = console
        self._times_dir = times_dir  # None: JAX's compilation-cache folder (where the cache is off, nothing is remembered)
        self.live = None
        self.lines = False  # one printed line per chunk instead of the live bar
        self.row: dict | None = None
        self.t_enter: float | None = None
        self.t_first: float | None = None  # when the first chunk of this call ended
        self.chunk_first: int | None = None
        self.t_last: float | None = None
        self.first_chunk_s: float | None = None
        self.usual: str | None = None  # CompileTimes.usual of this config shape
        self._times: CompileTimes | None = None
        self._key: str | None = None
        self._stop = threading.Event()
        self._timer: threading.Thread | None = None
        self._lock = threading.Lock()  # the timer thread's "compiling" lines never follow the first chunk's

    # ----------------------------------------------------------------------------- life cycle
    def __enter__(self):
        if not self.enabled:
            return self

        self.t_enter = _now()
        try:
            self._times = CompileTimes(self._times_dir if self._times_dir is not None else default_times_dir())
            self._key = compile_key(self.config)
            self.usual = self._times.usual(self._key)
        except Exception:  # noqa: BLE001 - the estimate is a nicety; training goes on without it
            self._times = None
        console = self.console = self.console if self.console is not None else Console()
        if console.is_jupyter:
            self.lines = importlib.util.find_spec("ipywidgets") is None  # rich's live bar needs ipywidgets in Jupyter
        else:
            self.lines = not console.is_terminal or console.is_dumb_terminal  # a log file: printed lines
        if self.lines:
            self._print(f"train 0/{self.total} chunks | {self.compiling_text()}" if self.start == 0 else
                        f"train {self.start}/{self.total} chunks (resumed) | {self.compiling_text()}")  # fmt: skip
            self._timer = threading.Thread(target=self._tick, name="ddpg_jax-progress", daemon=True)
            self._timer.start()
            return self

        self.live = Live(get_renderable=self.renderable, console=console, refresh_per_second=4)
        self.live.__enter__()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._timer is not None:
            self._timer.join(timeout=1.0)
        if self.live is not None:
            self.live.__exit__(*exc)
            self.live = None

    def _tick(self) -> None:
        while not self._stop.wait(LINE_INTERVAL_S):
            with self._lock:
                if self.t_first is not None:
                    return
                self._print(f"train | {self.compiling_text()}")

    def _print(self, text: str) -> None:
        print(text, file=self.console.file, flush=True)

    # ----------------------------------------------------------------------------- updates
    def update(self, row: dict) -> None:
        """Show a chunk's row (chunk, env_steps, transitions_per_s, success_rate, episode_return, losses)."""
        if not self.enabled or self.t_enter is None:
            return
        now = _now()
        if self.t_first is None:
            with self._lock:
                self.t_first, self.chunk_first = now, int(row["chunk"])
            self.first_chunk_s = now - self.t_enter
            self._stop.set()
            if self._times is not None and self._key is not None:
                self._times.remember(self._key, self.first_chunk_s)
        row = dict(row)
        for key in CARRIED:  # a chunk in which no episode ended shows the latest known value
            if not _values(row.get(key)) and self.row is not None:
                row[key] = self.row.get(key)
        self.t_last, self.row = now, row
        if self.lines:
            line = f"train {row['chunk']}/{self.total} chunks{SEPARATOR}" + SEPARATOR.join(self.fields())
            line += f"{SEPARATOR}elapsed {clock(now - self.t_enter)}{SEPARATOR}ETA {clock(self.eta_s())}"
            if self.chunk_first == row["chunk"]:
                line += f"{SEPARATOR}first chunk {self.first_chunk_s:.0f} s (compiling included)"
            self._print(line)
        elif self.live is not None:
            self.live.refresh()

    def eta_s(self) -> float | None:
        """Seconds left, from the chunks after the first (which compiled); None before there are any."""
        if self.row is None or self.t_first is None or self.t_last is None:
            return None
        done = int(self.row["chunk"]) - self.chunk_first
        if done <= 0:
            return None
        return (self.t_last - self.t_first) / done * max(self.total - int(self.row["chunk"]), 0)

    # ----------------------------------------------------------------------------- text
    def compiling_text(self) -> str:
        """``compiling 12 s (usually 70 s on this device)`` while the first chunk compiles."""
        elapsed = 0.0 if self.t_enter is None else _now() - self.t_enter
        if self.usual is not None:
            hint = f"usually {self.usual} on this device"
        else:
            hint = "first run of this config shape on this device"
        return f"compiling {elapsed:.0f} s ({hint})"

    def fields(self) -> list[str]:
        """The stats of the latest row, most important first: env steps, transitions/s, success, return, losses."""
        row = self.row or {}
        return [
            f"env steps {int(row.get('env_steps', 0)):,}/{self.total * self.chunk_steps:,}",
            f"{_number(row.get('transitions_per_s'), ',.0f')} trans/s",
            success_text(row.get("success_rate")),
            f"return {_number(row.get('episode_return'), '.1f')}",
            f"critic {_number(row.get('critic_loss'), '.3g')}",
            f"actor {_number(row.get('actor_loss'), '.3g')}",
        ]

    def renderable(self, width: int | None = None):
        """The live display: the bar with chunks, elapsed and ETA; below it the stats (or "compiling"), fit to ``width``."""

        width = width or (self.console.width if self.console is not None else 80)
        now = _now()
        chunk = int(self.row["chunk"]) if self.row is not None else self.start
        counts = f"{chunk}/{self.total} chunks"
        times = f"{clock(now - self.t_enter if self.t_enter is not None else 0.0)} elapsed, ETA {clock(self.eta_s())}"
        label = "train"
        bar_width = max(5, min(40, width - len(label) - len(counts) - len(times) - 4))
        bar = ProgressBar(total=self.total, completed=chunk, width=bar_width, pulse=self.row is None)
        top = Table.grid(padding=(0, 1))
        top.add_row(Text(label, style="bold"), bar, Text(counts), Text(times))
        if self.row is None:
            bottom = Text(self.compiling_text()[:width], style="yellow")
        else:
            shown: list[str] = []
            for field in self.fields():
                if len(SEPARATOR.join([*shown, field])) > width:
                    break
                shown.append(field)
            bottom = Text(SEPARATOR.join(shown))
        return Group(top, bottom)
