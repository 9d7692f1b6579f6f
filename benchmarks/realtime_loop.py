"""The real-time loop on this machine: cycle cost unpaced, deadline misses paced at 60 Hz
and 240 Hz, with and without online learning, under normal scheduling and SCHED_FIFO.

Cases (each a ``ddpg_jax.deploy.realtime.run`` in this process, random reachable goals):

* ``unpaced``: cycles back to back at the 60 Hz actor (decimation 4): the cost of one cycle
  (observation, TorchScript inference, action rule, 4 physics steps, bookkeeping). Target p99 < 1 ms.
* ``paced`` at 60 Hz (decimation 4) and 240 Hz (decimation 1: the policy runs every physics step),
  without and with ``--learn`` (the learner thread doing DDPG updates of batch 256, up to one update
  per transition). Targets: < 0.1% missed at 240 Hz without learning; < 1% at 60 Hz with learning.
* ablations at 240 Hz with learning (under SCHED_FIFO where available, which takes the other jobs'
  CPU contention out): Python's default 5 ms switch interval instead of 0.25 ms; the garbage
  collector left on (``gc_mode="normal"``) instead of frozen and disabled; the learner's compute
  threads not reniced; all of these and the default timer slack together.

The actors are **untrained**: freshly initialised default-architecture actors (24-256-256-6)
exported with the metadata of a UR5e reach task at decimation 4 and 1 (timing does not depend on
the weights), each from a run directory holding the freshly initialised ``TrainingState`` as its
checkpoint, which is what ``--learn`` fine-tunes. Run as a script, XLA gets single-threaded CPU
flags, as ``scripts/realtime.py --learn`` sets them.

    python benchmarks/realtime_loop.py                 # ~8 min: 30 s per paced case
    python benchmarks/realtime_loop.py --seconds 10    # shorter
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

try:  # imported as benchmarks.realtime_loop (tests) or run as a script from benchmarks/
    from benchmarks import _common
except ImportError:  # pragma: no cover - script mode
    import _common

TARGET_UNPACED_P99_MS = 1.0
TARGET_MISSED_240_NO_LEARN = 0.001
TARGET_MISSED_60_LEARN = 0.01


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="wall-clock length of each paced case (default 30)")
    p.add_argument("--ablation-seconds", type=float, default=15.0, help="length of each ablation case (default 15)")
    p.add_argument("--unpaced-cycles", type=int, default=6000, help="cycles of the unpaced case (default 6000)")
    p.add_argument(
        "--sched",
        choices=["normal", "fifo", "both"],
        default="both",
        help="scheduling of the control thread: normal, SCHED_FIFO 10, or both (default)",
    )
    p.add_argument("--no-ablations", action="store_true", help="skip the switch-interval and gc ablations")
    p.add_argument("--learn-batch", type=int, default=256, help="online minibatch (default 256)")
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR, help="where the JSON goes (default benchmarks/results)")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.ablation_seconds <= 0 or args.unpaced_cycles < 100 or args.learn_batch < 1:
        p.error("need --seconds > 0, --ablation-seconds > 0, --unpaced-cycles >= 100, --learn-batch >= 1")
    return args


def make_run(run_dir: Path, decimation: int) -> Path:
    """A run directory whose checkpoint is a freshly initialised TrainingState (UR5e reach, kinematic
    backend, default networks) with the task at ``decimation``; returns its exported ``actor.pt``."""
    import json

    from ddpg_jax.deploy import export as export_lib
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.model.robot import load_robot
    from ddpg_jax.runs import checkpoint
    from ddpg_jax.runs.rundir import FORMAT_VERSION, config_json

    config = TrainConfig(backend="kinematic", buffer_size=20_000, total_steps=80_000).resolved().validate()
    trainer = Trainer(config)
    state = trainer.init()
    env = dataclasses.replace(config.env_config(), decimation=decimation)
    run_config = {
        "run_id": f"bench-dec{decimation}",
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "train": config_json(config),
        "format_version": FORMAT_VERSION,
        "env": dataclasses.asdict(env),
        "robot": load_robot(config.robot).to_table(),
    }
    run_dir.mkdir(parents=True)
    actor = trainer.learner.plain_actor_params(trainer.policy_actor(state))
    checkpoint.save(run_dir, 0, state, actor)
    (run_dir / "config.json").write_text(json.dumps(run_config, indent=2))
    result = export_lib.export_params(actor, run_dir / "actor.pt", run_config=run_config, step=0)
    return result.paths.torchscript


def run_case(
    name: str,
    actor_path: Path,
    run_dir: Path,
    *,
    seconds: float,
    paced: bool = True,
    learn: bool = False,
    rt_priority: int = 0,
    learn_batch: int = 256,
    **overrides,
) -> dict[str, Any]:
    from ddpg_jax.deploy import online
    from ddpg_jax.deploy import realtime as rt

    actor = rt.load_actor(actor_path)
    learner = None
    if learn:
        with tempfile.TemporaryDirectory() as tmp:
            learner = online.OnlineLearner(run_dir, online.OnlineConfig(batch_size=learn_batch), out_dir=Path(tmp) / "ft").prepare()
    config = rt.RealtimeConfig(duration_s=seconds, paced=paced, rt_priority=rt_priority, status_every_s=0.0, **overrides)
    load_before = os.getloadavg()[0]
    result = rt.run(actor, config, rt.GoalConfig(mode="random", hold_s=0.5, timeout_s=3.0, seed=0), learner=learner)
    rep = result.report
    row = {
        "case": name,
        "rate_hz": round(rep["control_rate_hz"]),
        "paced": paced,
        "learning": learn,
        "sched": rep["applied"]["sched"],
        "switch_interval_ms": rep["applied"]["switch_interval_s"] * 1e3,
        "gc_mode": rep["gc"]["mode"],
        "cycles": rep["cycles"],
        "cycle_p50_ms": rep["cycle_ms"]["p50"],
        "cycle_p99_ms": rep["cycle_ms"]["p99"],
        "cycle_p99_9_ms": rep["cycle_ms"]["p99_9"],
        "cycle_max_ms": rep["cycle_ms"]["max"],
        "inference_p50_ms": rep["inference_ms"]["p50"],
        "wakeup_p99_ms": rep["wakeup_latency_ms"]["p99"] if paced else None,
        "wakeup_max_ms": rep["wakeup_latency_ms"]["max"] if paced else None,
        "missed": rep["missed_deadlines"],
        "missed_pct": 100 * rep["missed_fraction"] if paced else None,
        "reanchors": rep["reanchors"],
        "gc_collections": rep["gc"]["collections_in_loop"],
        "loadavg_1min_before": load_before,
        "loadavg_1min_after": os.getloadavg()[0],
        "notes": rep["notes"],
    }
    if learn:
        st = rep["learning"]
        row.update(
            learn_updates=st["updates"],
            learn_transitions=st["transitions_stored"],
            weight_swaps=st["weight_swaps"],
            update_call_p50_ms=st["update_call_ms_p50"],
            learner_busy_pct=100 * (st["learner_busy_fraction"] or 0),
            learn_error=st["error"],
        )
    return row


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    from ddpg_jax.core import utils

    utils.enable_compilation_cache()
    info = _common.device_info()
    scheds = {"normal": [0], "fifo": [10], "both": [0, 10]}[args.sched]
    rows = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        actors = {dec: (make_run(Path(tmp) / f"run{dec}", dec), Path(tmp) / f"run{dec}") for dec in (4, 1)}

        def case(name, dec, **kw):
            print(f"  {name} ...", file=sys.stderr, flush=True)
            rows.append(run_case(name, *actors[dec], learn_batch=args.learn_batch, **kw))

        for prio in scheds:
            case("unpaced", 4, seconds=args.unpaced_cycles / 60.0, paced=False, rt_priority=prio)
            for dec in (4, 1):
                rate = 240 // dec
                case(f"{rate} Hz", dec, seconds=args.seconds, rt_priority=prio)
                case(f"{rate} Hz + learn", dec, seconds=args.seconds, learn=True, rt_priority=prio)
        if not args.no_ablations:
            # Under SCHED_FIFO where available: it takes the other jobs' CPU contention out, leaving the in-process effects.
            prio = max(scheds)
            kw = dict(seconds=args.ablation_seconds, learn=True, rt_priority=prio)
            case("240 Hz + learn, switch 5 ms", 1, switch_interval_s=5e-3, **kw)
            case("240 Hz + learn, gc normal", 1, gc_mode="normal", **kw)
            case("240 Hz + learn, no renice", 1, learn_nice=0, **kw)
            case("240 Hz + learn, all off", 1, gc_mode="normal", switch_interval_s=5e-3, timer_slack_ns=0, learn_nice=0, **kw)

    def pick(case_name, sched):
        return next((r for r in rows if r["case"] == case_name and r["sched"].startswith(sched)), None)

    targets = []
    for sched in ("normal", "SCHED_FIFO"):
        unpaced, r240, r60 = pick("unpaced", sched), pick("240 Hz", sched), pick("60 Hz + learn", sched)
        if unpaced:
            targets.append(
                {
                    "target": f"unpaced cycle p99 < {TARGET_UNPACED_P99_MS:g} ms, {sched}",
                    "measured": f"{unpaced['cycle_p99_ms']:.3f} ms",
                    "met": unpaced["cycle_p99_ms"] < TARGET_UNPACED_P99_MS,
                }
            )
        if r240:
            targets.append(
                {
                    "target": f"240 Hz without learning, {sched}: < {100 * TARGET_MISSED_240_NO_LEARN:g}% missed",
                    "measured": f"{r240['missed_pct']:.3f}% ({r240['missed']}/{r240['cycles']})",
                    "met": r240["missed_pct"] < 100 * TARGET_MISSED_240_NO_LEARN,
                }
            )
        if r60:
            targets.append(
                {
                    "target": f"60 Hz with learning, {sched}: < {100 * TARGET_MISSED_60_LEARN:g}% missed",
                    "measured": f"{r60['missed_pct']:.3f}% ({r60['missed']}/{r60['cycles']})",
                    "met": r60["missed_pct"] < 100 * TARGET_MISSED_60_LEARN,
                }
            )
    payload = {
        "config": {
            **vars(args),
            "actor": "untrained 24-256-256-6 (fresh initialisation; timing only)",
            "robot": "ur5e",
            "goals": "random reachable goals, hold 0.5 s, time-out 3 s",
            "torch_threads": 1,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "wall_s": time.perf_counter() - t_start,
        },
        "results": rows,
        "targets": targets,
        "notes": [
            "Untrained actors: freshly initialised default-architecture actors exported with 60 Hz (decimation 4) and 240 Hz "
            "(decimation 1) UR5e reach metadata; the cycle cost does not depend on the weights.",
            "Cycle = observation + TorchScript inference + action rule + decimation mj_step + bookkeeping, timed in the control thread; "
            "missed = the cycle's work ended after the next cycle was due (wake-up lateness included).",
            "Learning: the online learner thread (batch --learn-batch, 4 updates per jitted call, at most 1 update per transition, "
            "weights published after each call and swapped in by the control thread).",
            "This 2-core machine is shared with other jobs running at the same time (loadavg recorded per case): "
            "tails under normal scheduling include preemption by those jobs.",
            "Unpaced under SCHED_FIFO the loop never sleeps, so the kernel's RT throttling (sched_rt_runtime_us of each "
            "sched_rt_period_us) stops it once for ~50 ms: that is the unpaced SCHED_FIFO max, not the loop's cost.",
        ],
    }
    path = _common.save_results("realtime_loop", payload, args.out_dir, info=info)
    cols = [
        ("case", "case"),
        ("sched", "sched"),
        ("cycles", "cycles"),
        ("cycle p50 ms", "cycle_p50_ms"),
        ("cycle p99 ms", "cycle_p99_ms"),
        ("cycle max ms", "cycle_max_ms"),
        ("wake p99 ms", "wakeup_p99_ms"),
        ("missed", "missed"),
        ("missed %", "missed_pct"),
        ("updates", "learn_updates"),
        ("load", "loadavg_1min_before"),
    ]
    print(f"device: {info['cpu_model']} ({info['cpu_count']} cores), shared; actors untrained (timing only)")
    print()
    print(_common.markdown_table(rows, cols))
    print()
    print(_common.markdown_table(targets, ["target", "measured", "met"]))
    print(f"\nsaved {path}")
    return {**payload, "path": str(path)}


if __name__ == "__main__":
    os.environ.setdefault("XLA_FLAGS", _common.SINGLE_THREAD_XLA)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main()
    sys.exit(0)
