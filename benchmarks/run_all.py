"""Every benchmark in one command: each in its own subprocess with a time limit, then one table.

    python benchmarks/run_all.py                         # GPU defaults: fit one 10-minute call
    python benchmarks/run_all.py --only compare --extra compare="--budget-s 300"
    python benchmarks/run_all.py --collect-only          # aggregate the JSON already in --out-dir
    python benchmarks/run_all.py --tiny --only train_throughput compare     # CPU smoke sizes

Steps (in this order; ``--only`` / ``--skip`` choose, ``--extra NAME="flags"`` appends flags):

==================  =============================================================================
env_throughput      MJX env vs bare physics at 1024, 4096, 16384 envs (50 control steps, 3 repeats)
train_throughput    the full training loop at 1024 and 4096 envs (the targets' two sizes)
inference_latency   batch-1 CPU latency of the exported actor (TorchScript, torch.export, JAX)
compare             ddpg_jax at 1024 envs vs the document's baseline vs IK (120 s + 40 s budgets)
realtime_loop       ``benchmarks/realtime_loop.py`` (5 s per paced case, no ablations) when it exists,
                    reported missing otherwise
multidevice         data-parallel training throughput against the device count (every visible device)
==================  =============================================================================

A step runs as ``python benchmarks/<step>.py ... --out-dir OUT`` (``realtime_loop.py``, whose
interface another file owns, gets only the flags its ``--help`` lists) with its own timeout, cut to what is left of ``--time-limit-s``; its output goes to
``OUT/logs/<step>.log``; a failure, a timeout or a missing script is recorded and the next step
runs. Then the JSON each step wrote (``OUT/<name>-<device>.json``) is read back and summarised into
``OUT/<device>-<date>.json`` and a Markdown table ``OUT/<device>-<date>.md`` for the README, with
the issue's targets (training transitions/s at least 2,000x the document's baseline at 1024 envs and
10,000x at 4096; wall-clock to 95% success at least 100x shorter) checked against the numbers.
The document baseline's long CPU run (``baseline_document_long-*.json``) is found by ``compare``.

``--collect-only`` summarises results already saved (e.g. steps run in separate calls): for the
device-bound steps it takes ``<name>-<device>.json`` of ``--device`` (default: the newest compare's
device); for the CPU-side steps (inference_latency, realtime_loop) the newest file.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent.parent

from benchmarks import _common  # noqa: E402

BENCH_DIR = _REPO / "benchmarks"
TARGETS = {"tps_ratio_1024": 2_000.0, "tps_ratio_4096": 10_000.0, "wall_clock_ratio": 100.0}

# The tiny sizes keep every step on the kinematic backend where there is a choice (CPU smoke test).
_TINY_DDPG = {
    "chunk_steps": 20,
    "batch_size": 64,
    "warmup_steps": 80,
    "buffer_size": 1024,
    "total_steps": 480,
    "hidden": [32, 32],
    "checkpoint_every": 0,
}


@dataclasses.dataclass(frozen=True)
class Step:
    """One benchmark of the suite."""

    name: str
    """Step name (``--only`` / ``--skip`` / ``--extra`` use it)."""
    script: str
    """File under benchmarks/."""
    args: tuple[str, ...]
    """Flags at the default (GPU) size."""
    tiny_args: tuple[str, ...]
    """Flags of ``--tiny`` (CPU smoke sizes)."""
    timeout_s: float
    """Time limit of the step (cut to what is left of ``--time-limit-s``)."""
    results: tuple[str, ...]
    """Benchmark names whose ``<name>-<device>.json`` the step writes (a trailing * matches any)."""


STEPS: tuple[Step, ...] = (
    Step(
        "env_throughput",
        "env_throughput.py",
        ("--num-envs", "1024", "4096", "16384", "--steps", "50", "--repeats", "3", "--cache"),
        ("--quick",),
        150,
        ("env_throughput",),
    ),
    Step(
        "train_throughput",
        "train_throughput.py",
        ("--num-envs", "1024", "4096", "--chunks", "3"),
        ("--num-envs", "8", "--chunks", "1", "--chunk-steps", "5", "--backend", "kinematic"),
        150,
        ("train_throughput",),
    ),
    Step(
        "inference_latency", "inference_latency.py", (), ("--calls", "200", "--warmup", "20", "--rounds", "2"), 90, ("inference_latency",)
    ),
    Step(
        "compare",
        "compare.py",
        ("--num-envs", "1024", "--budget-s", "120", "--eval-every", "20", "--baseline-budget-s", "40", "--final-eval-episodes", "200"),
        (
            "--num-envs",
            "8",
            "--backend",
            "kinematic",
            "--budget-s",
            "30",
            "--eval-every",
            "2",
            "--eval-episodes",
            "8",
            "--ddpg-overrides",
            json.dumps(_TINY_DDPG),
            "--baseline-budget-s",
            "3",
            "--baseline-eval-every",
            "200",
            "--baseline-eval-episodes",
            "4",
            "--baseline-overrides",
            json.dumps({"batch_size": 64, "warmup_steps": 100, "total_steps": 400}),
            "--final-eval-episodes",
            "4",
            "--ik-restarts",
            "4",
        ),
        300,
        ("compare",),
    ),
    # Another file's interface: only the flags its --help lists are passed.
    Step(
        "realtime_loop",
        "realtime_loop.py",
        ("--seconds", "5", "--no-ablations", "--sched", "normal"),
        ("--seconds", "1", "--unpaced-cycles", "300", "--no-ablations", "--sched", "normal"),
        150,
        ("realtime*",),
    ),
    Step(
        "multidevice",
        "multidevice.py",
        ("--batch-per-device", "8192", "--chunks", "3"),
        (
            "--virtual-cpu-devices",
            "2",
            "--backend",
            "kinematic",
            "--envs-per-device",
            "8",
            "--batch-per-device",
            "64",
            "--hidden",
            "32",
            "32",
            "--chunk-steps",
            "10",
            "--chunks",
            "1",
        ),
        120,
        ("multidevice",),
    ),
)
STEP_NAMES = tuple(s.name for s in STEPS)


# ------------------------------------------------------------------------------------ arguments
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--only", nargs="+", default=None, metavar="STEP", help=f"run only these steps, of {list(STEP_NAMES)}")
    p.add_argument("--skip", nargs="+", default=[], metavar="STEP", help="run all but these steps")
    p.add_argument("--extra", action="append", default=[], metavar='STEP="FLAGS"', help="flags appended to a step's command (repeatable)")
    p.add_argument("--tiny", action="store_true", help="CPU smoke sizes (kinematic backend where there is a choice)")
    p.add_argument(
        "--time-limit-s", type=float, default=570.0, help="wall-clock for all steps together (default 570 s: one 10-minute call)"
    )
    p.add_argument("--collect-only", action="store_true", help="run nothing; summarise the results already in --out-dir")
    p.add_argument(
        "--device",
        default=None,
        metavar="SLUG",
        help="--collect-only: the device whose results to take (e.g. nvidia-h100-80gb-hbm3; default: the newest compare's)",
    )
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR)
    args = p.parse_args(argv)
    for name in (args.only or []) + args.skip:
        if name not in STEP_NAMES:
            p.error(f"unknown step {name!r}; steps: {list(STEP_NAMES)}")
    extras: dict[str, list[str]] = {}
    for item in args.extra:
        name, eq, flags = item.partition("=")
        if not eq or name not in STEP_NAMES:
            p.error(f'--extra {item!r}: give STEP="FLAGS" with STEP one of {list(STEP_NAMES)}')
        try:
            extras.setdefault(name, []).extend(shlex.split(flags))
        except ValueError as err:
            p.error(f"--extra {item!r}: {err}")
    args.extras = extras
    if not args.time_limit_s > 0:
        p.error(f"--time-limit-s={args.time_limit_s} is not allowed: a positive number of seconds")
    return args


def plan(args: argparse.Namespace) -> list[Step]:
    """The steps to run, in order."""
    chosen = args.only or list(STEP_NAMES)
    return [s for s in STEPS if s.name in chosen and s.name not in args.skip]


def supported_flags(script: Path, flags: list[str], timeout_s: float = 60.0) -> list[str]:
    """``flags`` less the options (and their values) that ``script --help`` does not list: for a
    script whose interface this file does not own. Everything is dropped when --help fails."""
    try:
        out = subprocess.run([sys.executable, str(script), "--help"], cwd=_REPO, capture_output=True, text=True, timeout=timeout_s)
        known = out.stdout if out.returncode == 0 else ""
    except (OSError, subprocess.TimeoutExpired):
        known = ""
    kept, keep = [], False
    for f in flags:
        if f.startswith("--"):
            keep = f in known.replace("[", " ").replace("]", " ").split()
        if keep:
            kept.append(f)
    return kept


def command(step: Step, args: argparse.Namespace) -> list[str]:
    """The step's command line: the script, its size flags, ``--out-dir``, the user's extras."""
    script = BENCH_DIR / step.script
    flags = list(step.tiny_args if args.tiny else step.args) + ["--out-dir", str(Path(args.out_dir).resolve())]
    if step.name == "realtime_loop" and script.is_file():
        flags = supported_flags(script, flags)
    return [sys.executable, str(script), *flags, *args.extras.get(step.name, [])]


# ------------------------------------------------------------------------------------ running
def run_step(name: str, cmd: list[str], timeout_s: float, log_path: Path, env: dict | None = None) -> dict[str, Any]:
    """Run ``cmd`` (output to ``log_path``) with a time limit; never raises for the command's failure.

    Returns ``{"name", "cmd", "status" ("ok" | "failed" | "timeout" | "missing"), "rc", "seconds",
    "log", "tail"}``; on timeout the whole process group is killed.
    """
    record: dict[str, Any] = {"name": name, "cmd": cmd, "log": str(log_path), "timeout_s": timeout_s}
    script = next((c for c in cmd[1:] if c.endswith(".py")), None)
    if script is not None and not Path(script).is_file():
        return {**record, "status": "missing", "rc": None, "seconds": 0.0, "tail": f"{script} does not exist"}
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=_REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env)
        try:
            rc = proc.wait(timeout=timeout_s)
            status = "ok" if rc == 0 else "failed"
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            rc = proc.wait()
            status = "timeout"
    seconds = time.perf_counter() - t0
    tail = log_path.read_text(errors="replace")[-2000:]
    return {**record, "status": status, "rc": rc, "seconds": seconds, "tail": tail}


CPU_SIDE = ("inference_latency", "realtime*")
"""Steps measured on the host CPU whatever the accelerator: their files carry the CPU's name."""


def find_results(out_dir: Path, names: tuple[str, ...], since: float | None = None, device: str | None = None) -> dict[str, Path]:
    """``{benchmark name: newest <name>-<device>.json}`` in ``out_dir``.

    ``since``: only files written after this time (``time.time()``); ``device``: only that device
    slug's files for the device-bound steps (the CPU-side ones are taken whatever their name).
    """
    found: dict[str, Path] = {}
    for pattern in names:
        glob = f"{pattern}-{device}.json" if device and pattern not in CPU_SIDE else f"{pattern}-*.json"
        for path in sorted(out_dir.glob(glob), key=os.path.getmtime):
            if since is not None and path.stat().st_mtime < since:
                continue
            try:
                record = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            name = record.get("benchmark") if isinstance(record, dict) else None
            if not name or name == "run_all" or (not pattern.endswith("*") and name != pattern):
                continue
            found[name] = path
    return found


def newest_device(out_dir: Path) -> str | None:
    """The device slug of the newest compare (else env/train throughput) result in ``out_dir``."""
    for name in ("compare", "env_throughput", "train_throughput"):
        paths = sorted(out_dir.glob(f"{name}-*.json"), key=os.path.getmtime)
        if paths:
            return paths[-1].stem[len(name) + 1 :]
    return None


# ------------------------------------------------------------------------------------ summary
def _get(d: Any, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def summarize(results: dict[str, dict]) -> dict[str, Any]:
    """Key numbers of every result and the issue's targets checked against them."""
    out: dict[str, Any] = {}
    cmp_summary = _get(results, "compare", "summary")
    base_tps = _get(cmp_summary, "transitions_per_s", "baseline")
    if base_tps is None:
        base_tps = _get(cmp_summary, "transitions_per_s", "baseline_long_run")
    out["baseline_transitions_per_s"] = base_tps
    tt_rows = {r["num_envs"]: r for r in _get(results, "train_throughput", "rows", default=[]) if "transitions_per_s" in r}
    ratios = {}
    for n in sorted(tt_rows):
        ratios[n] = tt_rows[n]["transitions_per_s"] / base_tps if base_tps else None
    out["train_throughput_over_baseline"] = ratios
    compare_ratio = _get(cmp_summary, "transitions_per_s", "ratio")
    wall = _get(cmp_summary, "to_target", "wall_clock_ratio")
    checks = [
        ("training transitions/s at 1024 envs vs the document's baseline (compare)", compare_ratio, TARGETS["tps_ratio_1024"]),
        ("training transitions/s at 1024 envs vs the baseline (train_throughput)", ratios.get(1024), TARGETS["tps_ratio_1024"]),
        ("training transitions/s at 4096 envs vs the baseline (train_throughput)", ratios.get(4096), TARGETS["tps_ratio_4096"]),
        ("wall-clock to 95% success, baseline / ddpg_jax", wall, TARGETS["wall_clock_ratio"]),
    ]
    out["targets"] = [{"what": what, "value": v, "target": t, "met": None if v is None else bool(v >= t)} for what, v, t in checks]
    out["wall_clock_note"] = _get(cmp_summary, "to_target", "note")
    return out


def _demote(markdown: str) -> str:
    return "\n".join("#" + line if line.startswith("#") else line for line in markdown.splitlines())


def render_markdown(device_kind: str, date: str, steps: list[dict], results: dict[str, dict], summary: dict) -> str:
    """The Markdown report: steps, one table per benchmark, the targets."""
    mt = _common.markdown_table
    parts = [f"## Benchmarks: {device_kind}, {date}", ""]
    parts.append(
        mt(
            [{**s, "result": ", ".join(s.get("results", [])) or "-"} for s in steps],
            [("step", "name"), ("status", "status"), ("seconds", "seconds"), ("result JSON", "result")],
        )
    )
    t = [{**x, "met": "unknown" if x["met"] is None else x["met"], "value": x["value"]} for x in summary["targets"]]
    parts += ["", "### Targets", "", mt(t, [("what", "what"), ("measured", "value"), ("target", "target"), ("met", "met")])]
    if summary.get("wall_clock_note"):
        parts.append(f"\nwall-clock: {summary['wall_clock_note']}")
    env = results.get("env_throughput")
    if env:
        parts += [
            "",
            "### Environment throughput (MJX env vs bare physics)",
            "",
            mt(
                env.get("summary", []),
                [
                    ("envs", "num_envs"),
                    ("env control steps/s", "env_control_steps_per_s"),
                    ("bare control steps/s", "bare_control_steps_per_s"),
                    ("bare physics steps/s", "bare_physics_steps_per_s"),
                    ("env / bare", "env_over_bare"),
                ],
            ),
        ]
    tt = results.get("train_throughput")
    if tt:
        ratios = summary["train_throughput_over_baseline"]
        rows = [{**r, "x_baseline": ratios.get(r.get("num_envs"))} for r in tt.get("rows", [])]
        parts += [
            "",
            "### Training throughput (default preset)",
            "",
            mt(
                rows,
                [
                    ("envs", "num_envs"),
                    ("env steps/s", "env_steps_per_s"),
                    ("transitions/s", "transitions_per_s"),
                    ("updates/s", "updates_per_s"),
                    ("x document baseline", "x_baseline"),
                    ("error", "error"),
                ],
            ),
        ]
    lat = results.get("inference_latency")
    if lat:
        parts += [
            "",
            "### Actor inference latency (CPU, batch 1)",
            "",
            mt(lat.get("results", []), [("variant", "variant"), ("p50 us", "p50_us"), ("p99 us", "p99_us"), ("max us", "max_us")]),
        ]
    for name, record in results.items():
        if name.startswith("realtime"):
            parts += ["", f"### Real-time loop ({name})", "", generic_table(record)]
    cmp = results.get("compare")
    if cmp and cmp.get("summary"):
        from benchmarks.compare import render as render_compare

        parts += ["", "### ddpg_jax vs the document's design vs IK (compare)", "", _demote(_demote(render_compare(cmp["summary"])))]
    return "\n".join(parts) + "\n"


def generic_table(record: dict) -> str:
    """A table of a record whose layout this file does not know: its ``results``/``rows`` list, or its scalars."""
    for key in ("results", "rows", "summary"):
        rows = record.get(key)
        if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            cols = [k for k in rows[0] if all(not isinstance(r.get(k), (dict, list)) for r in rows)]
            return _common.markdown_table(rows, cols[:10])
    flat = {
        k: v
        for k, v in (record.get("summary") if isinstance(record.get("summary"), dict) else record).items()
        if isinstance(v, (int, float, str, bool)) and k not in ("benchmark", "date_utc")
    }
    return _common.markdown_table([{"key": k, "value": v} for k, v in flat.items()], ["key", "value"])


def device_of(results: dict[str, dict]) -> dict:
    """The device the results were measured on (compare's or any result's ``device``); JAX's as a fallback."""
    for name in ("compare", "env_throughput", "train_throughput", *results):
        dev = _get(results, name, "device")
        if dev and name != "inference_latency":
            return dev
    return _common.device_info()


def collect(out_dir: Path, steps: list[dict], since: float | None, device: str | None = None) -> tuple[Path, Path, dict]:
    """Read the steps' JSON, write ``<device>-<date>.json`` and ``.md``; returns both paths and the record."""
    chosen = {s["name"] for s in steps}
    names = tuple(n for s in STEPS if s.name in chosen for n in s.results)
    paths = find_results(out_dir, names, since, device)
    results = {name: json.loads(path.read_text()) for name, path in paths.items()}
    for s in steps:
        step = next(x for x in STEPS if x.name == s["name"])
        s["results"] = [
            _common.shown_path(paths[n]) for n in paths if any(n == r or (r.endswith("*") and n.startswith(r[:-1])) for r in step.results)
        ]
    summary = summarize(results)
    info = device_of(results)
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    stem = f"{_common.device_slug(info)}-{date}"
    record = {
        "benchmark": "run_all",
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "device": info,
        "steps": steps,
        "summary": summary,
        "results": {name: str(p) for name, p in paths.items()},
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / f"{stem}.json"
    json_path.write_text(json.dumps(_common._jsonable(record), indent=2) + "\n")
    md_path = out_dir / f"{stem}.md"
    md_path.write_text(render_markdown(str(info.get("device_kind")), date, steps, results, summary))
    return json_path, md_path, record


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    out_dir = Path(args.out_dir).resolve()
    steps: list[dict] = []
    since = None
    if args.collect_only:
        steps = [{"name": s.name, "status": "collected", "seconds": None} for s in plan(args)]
    else:
        since = time.time() - 1.0
        deadline = time.perf_counter() + args.time_limit_s
        todo = plan(args)
        for k, step in enumerate(todo, 1):
            left = deadline - time.perf_counter()
            if left < 10:
                steps.append({"name": step.name, "status": "skipped (out of time)", "seconds": 0.0})
                print(f"[{k}/{len(todo)}] {step.name}: skipped, {left:.0f} s left of --time-limit-s", flush=True)
                continue
            timeout = min(step.timeout_s, left)
            cmd = command(step, args)
            print(f"[{k}/{len(todo)}] {step.name}: running (limit {timeout:.0f} s): {shlex.join(cmd[1:])}", flush=True)
            rec = run_step(step.name, cmd, timeout, out_dir / "logs" / f"{step.name}.log")
            steps.append(rec)
            print(
                f"[{k}/{len(todo)}] {step.name}: {rec['status']} in {rec['seconds']:.0f} s" + (f" (rc {rec['rc']})" if rec["rc"] else ""),
                flush=True,
            )
            if rec["status"] != "ok":
                print("    " + rec["tail"][-600:].replace("\n", "\n    "), flush=True)
    device = (args.device or newest_device(out_dir)) if args.collect_only else None
    json_path, md_path, record = collect(out_dir, steps, since, device)
    print()
    print(md_path.read_text())
    print(f"saved {json_path} and {md_path}")
    return {**record, "path": str(json_path), "markdown": str(md_path)}


if __name__ == "__main__":
    result = main()
    bad = [s for s in result["steps"] if s.get("status") not in ("ok", "collected", "missing")]
    sys.exit(1 if bad else 0)
