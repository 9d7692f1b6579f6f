"""Small process-level helpers called from entry points (scripts, tests), never at import; and the
checks of files and folders every command shares."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

IMPORT_TIME = time.perf_counter()
"""``time.perf_counter()`` when ddpg_jax was first imported (the run's timeline counts from it)."""


def default_cache_dir() -> Path:
    """Persistent compilation-cache folder: ``$DDPG_JAX_CACHE_DIR`` or ``~/.cache/ddpg_jax/jax``."""
    return Path(os.environ.get("DDPG_JAX_CACHE_DIR", Path.home() / ".cache" / "ddpg_jax" / "jax"))


def enable_compilation_cache(path: str | Path | None = None) -> Path:
    """Turn on JAX's persistent compilation cache so a second process skips recompiling.

    MJX programs take 10-60 s to compile on a CPU; with the cache a repeat run loads them in
    seconds. Returns the cache folder.
    """
    import jax  # here, not at the top: ddpg_jax (this module) is imported before XLA_FLAGS may be set

    cache = Path(path) if path is not None else default_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


def with_xla_flag(flags: str, flag: str, *, replace: bool = True) -> str:
    """``flags`` (an ``XLA_FLAGS`` string) with ``flag`` (``--name=value``) set: any setting of the
    same name is replaced (or, with ``replace=False``, kept and ``flag`` not added), so a process
    never carries two competing values of one flag. XLA reads ``XLA_FLAGS`` when its first backend
    starts: set the result before anything asks JAX for a device."""
    name = flag.split("=", 1)[0]
    parts = flags.split()
    others = [f for f in parts if f.split("=", 1)[0] != name]
    if not replace and len(others) < len(parts):
        return " ".join(parts)
    return " ".join([*others, flag])


DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"
"""XLA:GPU's run-to-run determinism: no kernels built on atomic adds (scatter-adds, some
reductions), whose float sums may land in any order."""


def request_deterministic_ops() -> str:
    """Ask XLA for deterministic GPU kernels in this process (the CPU's are already).

    Slower on a GPU; what it buys is measured in docs/benchmarks.md#determinism.
    Appends :data:`DETERMINISTIC_FLAG` to ``XLA_FLAGS``; XLA reads it when the first backend
    starts, so call this before anything asks JAX for a device. Returns the resulting
    ``XLA_FLAGS``. The persistent compilation cache keys on the flags, so such programs never mix
    with the others.
    """
    from jax._src import xla_bridge  # here, not at the top: importing ddpg_jax never imports jax

    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_gpu_deterministic_ops" in flags:
        return flags
    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "request_deterministic_ops() came after JAX started its backends, where XLA_FLAGS no longer "
            "applies: call it first, or start the process with XLA_FLAGS=" + DETERMINISTIC_FLAG
        )
    os.environ["XLA_FLAGS"] = with_xla_flag(flags, DETERMINISTIC_FLAG)
    return os.environ["XLA_FLAGS"]


def compile_concurrently(jobs: dict[str, tuple[Any, tuple]]) -> dict[str, Any]:
    """Compile several jitted programs at once: ``{name: (jitted, args)} -> {name: Compiled}``.

    Each program is lowered (traced) on this thread, one after the other, and handed to a worker
    thread to compile while the next one lowers: XLA compiles outside the GIL, so a cold start pays
    roughly the longest compile instead of their sum where the machine has cores to spare. ``args``
    may be ``jax.ShapeDtypeStruct`` trees (``jax.eval_shape``), so a program can compile before
    its inputs exist. A ``Compiled`` takes exactly the shapes it was built for and keeps the jitted
    function's donation.
    """

    with ThreadPoolExecutor(max_workers=max(1, len(jobs))) as pool:
        futures = {name: pool.submit(fn.lower(*args).compile) for name, (fn, args) in jobs.items()}
        return {name: future.result() for name, future in futures.items()}


def compile_in_background(jobs: dict[str, tuple[Any, tuple]]) -> dict[str, Any]:
    """:func:`compile_concurrently` without waiting: ``{name: (jitted, args)} -> {name: Future of its Compiled}``.

    Each program is lowered (traced) here, one after the other, and compiled on its own worker thread;
    the caller goes on (building more, running a program already compiled) and takes each ``result()``
    when it needs it. A program compiled from ``jax.eval_shape`` shapes is the one its first call would
    compile, and on one device hits the same persistent-cache entry.
    """
    pool = ThreadPoolExecutor(max_workers=max(1, len(jobs)), thread_name_prefix="ddpg_jax-compile")
    try:
        return {name: pool.submit(fn.lower(*args).compile) for name, (fn, args) in jobs.items()}
    finally:
        pool.shutdown(wait=False)


def quiet_mjx_import():
    """Import ``mujoco.mjx`` without its "Failed to import warp" lines on stdout (harmless)."""

    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx  # noqa: F401
    return mjx


def json_safe(x: Any) -> Any:
    """JSON-safe copy: numpy scalars to numbers, non-finite floats to None (JSON has no NaN),
    tuples to lists, paths to strings, dict keys to strings."""

    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class StopFlag:
    """Ctrl-C as a request: the first sets ``stop`` (the loop finishes its cycle or chunk, saves
    and exits cleanly), a second raises ``KeyboardInterrupt`` at once. Installed only from the main
    thread (elsewhere ``stop`` just stays False); the previous handler is restored on exit."""

    def __init__(self):
        self.stop = False
        self._previous = None

    def __enter__(self) -> "StopFlag":
        def handler(signum, frame):
            if self.stop:
                raise KeyboardInterrupt
            self.stop = True

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


class FieldError(ValueError):
    """Bad input; errors of a config field carry ``field`` (its name), ``value`` and ``allowed``
    so a script can name its own flag for it."""

    def __init__(self, message: str, field: str | None = None, value: Any = None, allowed: str | None = None):
        super().__init__(message)
        self.field, self.value, self.allowed = field, value, allowed


# ------------------------------------------------------------------ checks every command shares
def folder_problem(folder: str | os.PathLike) -> str | None:
    """Why files cannot be written in ``folder`` (made with its parents where missing), or None.

    The nearest existing folder on the path is probed with a temporary file that is removed at
    once: nothing is left behind, and a folder that only looks writable (``/proc``, a read-only
    mount, a file in the path) is found before any work."""
    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        return f"{probe} exists and is not a folder" if probe == folder else f"{probe} is a file, not a folder"
    try:
        fd, path = tempfile.mkstemp(dir=probe, prefix=".ddpg_jax-", suffix=".probe")
        os.close(fd)
        os.unlink(path)
    except OSError as err:
        return f"cannot write in {probe} ({err.strerror or err})"
    return None


def read_json_object(path: str | os.PathLike) -> dict:
    """The JSON object in ``path``; ValueError naming the file where it is unreadable, not JSON
    (truncated, say) or not an object."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}; truncated or edited?)") from err
    except UnicodeDecodeError as err:
        raise ValueError(f"{path} is not valid JSON (not UTF-8 text: {err.reason})") from err
    except OSError as err:
        raise ValueError(f"{path} cannot be read ({err.strerror or err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path} holds a JSON {type(data).__name__}, not the object ddpg_jax writes there")
    return data


def one_line(message: object, limit: int = 600) -> str:
    """``message`` on one line (whitespace runs become one space), cut to ``limit`` characters."""
    text = " ".join(str(message).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
