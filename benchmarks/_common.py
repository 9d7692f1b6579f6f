"""Shared helpers for the benchmark scripts: device description, timing, results files, tables.

Nothing here touches JAX at import; every function imports what it needs when called, so a script
can still set ``XLA_FLAGS`` / ``JAX_PLATFORMS`` before JAX starts.

    from benchmarks._common import device_info, time_fn, save_results, markdown_table

Timing follows the workplace method: warm up first (compilation and the first run stay out of the
numbers), ``jax.block_until_ready`` every output before reading the clock, repeat, report the median.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import re
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

DEFAULT_OUT_DIR = "benchmarks/results"
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
"""XLA_FLAGS of the CPU latency benchmarks run as scripts: one thread, as a real-time consumer uses."""
_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "numpy")
REPO = Path(__file__).resolve().parent.parent


def shown_path(path: str | Path) -> str:
    """``path`` relative to the repository when it lies inside it (tables that go into the README), else as given."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def device_info() -> dict[str, Any]:
    """What the numbers were measured on: JAX backend, device kind and count, library versions.

    The device kind is JAX's (e.g. ``"NVIDIA H100 80GB HBM3"``) on accelerators and the CPU model
    on the CPU backend. No host name or other identifying detail is recorded.
    """
    import jax

    devices = jax.devices()
    backend = jax.default_backend()
    kind = devices[0].device_kind
    if backend == "cpu":
        kind = cpu_model()
    info: dict[str, Any] = {
        "backend": backend,
        "device_kind": kind,
        "device_count": len(devices),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "versions": {p: _version(p) for p in _PACKAGES},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
        "x64": bool(jax.config.jax_enable_x64),
    }
    try:  # accelerators report their memory; the CPU client returns None or raises
        stats = devices[0].memory_stats() or {}
        if "bytes_limit" in stats:
            info["device_memory_gib"] = round(stats["bytes_limit"] / 2**30, 1)
    except Exception:  # noqa: BLE001 - optional detail
        pass
    return info


def slugify(text: str) -> str:
    """Lower-case ``text`` with every run of other characters than letters and digits as one dash."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def device_slug(info: dict[str, Any] | None = None) -> str:
    """A file-name-safe device name: ``"nvidia-h100-80gb-hbm3"``, ``"cpu-amd-epyc"``."""
    info = info or device_info()
    kind = slugify(str(info["device_kind"]))
    if info["backend"] == "cpu" and not kind.startswith("cpu"):
        kind = f"cpu-{kind}"
    return kind or slugify(str(info["backend"]))


def _jsonable(x: Any) -> Any:
    """Plain-JSON copy of ``x``: NumPy/JAX scalars to numbers, non-finite floats to ``None``."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "item") and getattr(x, "size", 1) == 1:  # numpy / jax scalar
        return _jsonable(x.item())
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    return str(x)


def save_results(name: str, payload: dict[str, Any], out_dir: str | Path = DEFAULT_OUT_DIR, info: dict[str, Any] | None = None) -> Path:
    """Write ``payload`` with the device info and the UTC date to ``<out_dir>/<name>-<device>.json``.

    One file per benchmark and device, so H100 and H200 results sit side by side; a rerun on
    the same device replaces its file. Returns the path written.
    """
    info = info or device_info()
    record = {"benchmark": name, "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "device": info, **payload}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}-{device_slug(info)}.json"
    path.write_text(json.dumps(_jsonable(record), indent=2) + "\n")
    return path


def time_fn(fn: Callable, *args, repeats: int = 5, warmup: int = 1, **kwargs) -> dict[str, Any]:
    """Time ``fn(*args, **kwargs)``: ``warmup`` calls excluded, then ``repeats`` timed calls.

    Every call's output goes through ``jax.block_until_ready`` before the clock is read.
    Returns ``times_s`` (one per repeat), ``median_s``, ``min_s``, ``warmup_s`` (the warm-up
    calls' times; the first includes compilation unless ``fn`` was compiled ahead of time)
    and ``output`` (the last call's result, for checks; drop it before saving).
    """
    import jax

    if repeats < 1:
        raise ValueError(f"repeats={repeats}; it must be >= 1")
    out = None
    warm = []
    for _ in range(warmup):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        warm.append(time.perf_counter() - t0)
    times = []
    for _ in range(repeats):
        del out  # let the previous result's buffers go before the next call allocates its own
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        times.append(time.perf_counter() - t0)
    return {"times_s": times, "median_s": statistics.median(times), "min_s": min(times), "warmup_s": warm, "output": out}


def json_object(text: str) -> dict:
    """argparse ``type`` of a JSON object of config fields, e.g. ``'{"batch_size": 1024}'``."""
    import argparse

    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not JSON ({err}); pass an object such as '{{\"batch_size\": 1024}}'") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object of field: value pairs")
    return value


def config_fields(overrides: dict) -> dict:
    """JSON ``TrainConfig`` overrides as field values by their own names (``ddpg_jax.learn.config.field_names``):
    lists (widths such as ``hidden`` and ``critic_hidden``) become tuples, as the frozen, hashable
    configs hold them. A name that is no field raises ValueError naming it (no JAX device is touched)."""
    from ddpg_jax.learn.config import field_names

    names = set(field_names())
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"{', '.join(map(repr, unknown))}: not TrainConfig fields; allowed: {', '.join(sorted(names))}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


def timed_config(num_envs: int, chunk_steps: int, chunks: int, seeds: int, overrides: dict):
    """The default preset's ``TrainConfig`` that the speed benchmarks time: no warm-up, ``chunks``
    chunks long (the noise schedule's length), ``seeds`` runs per program, and a batch the first chunk
    can fill (tiny smoke sizes), so updates run from the second chunk on."""
    import dataclasses

    from ddpg_jax.learn.config import preset_config

    cfg = preset_config(
        "default",
        num_envs=num_envs,
        chunk_steps=chunk_steps,
        warmup_steps=0,
        total_steps=num_envs * chunk_steps * chunks,
        seeds=seeds,
        **overrides,
    )
    return dataclasses.replace(cfg, batch_size=min(cfg.batch_size, num_envs * chunk_steps))


def config_from_args(parser, cls, args):
    """The frozen config ``cls`` built from the same-named ``args`` fields and validated; a
    ``ValueError`` from its ``validate()`` becomes the parser's usage error (exit 2)."""
    import dataclasses

    config = cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})
    try:
        config.validate()
    except ValueError as err:
        parser.error(str(err))
    return config


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:,.0f}"
    return str(v).replace("|", "\\|")


def markdown_table(rows: Iterable[dict[str, Any]], columns: Sequence[str | tuple[str, str]]) -> str:
    """A GitHub Markdown table of ``rows`` (dicts).

    ``columns`` names the keys in order; an entry may be ``(header, key)`` to print another header.
    Missing values print as ``-``, floats with 3 significant digits (large ones in full).
    """
    cols = [(c, c) if isinstance(c, str) else (c[0], c[1]) for c in columns]
    lines = ["| " + " | ".join(h for h, _ in cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(k)) for _, k in cols) + " |")
    return "\n".join(lines)
