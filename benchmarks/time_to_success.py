"""Wall-clock and transitions to 95% success, from a cold start of the process.

    python benchmarks/time_to_success.py --num-envs 1024 --budget-s 120
    python benchmarks/time_to_success.py --sweep sweep.json --budget-s 60     # several configs
    python benchmarks/time_to_success.py --num-envs 1024 --seeds 3             # 3 seeds in one program

Trains with the default preset (or the overrides given) and evaluates the deterministic policy
on the fixed 1000-pair evaluation set (exploration off, fixed horizon) every ``--eval-every`` chunks;
the clock starts at process start, so compilation is included (pass --cold to use an empty
compilation cache). Stops at ``--target`` success or after ``--budget-s``. Saves the success-vs-
wall-clock curve as JSON and PNG, with the start-up's phases (seconds from the clock's start to:
imports done, programs built, the programs compiled (``--overlap``, the default), the initial
state, the first chunk; and the first evaluation's own seconds, its compile included with
``--no-overlap``). The curve is the policy that leaves training (with ``--policy-ema``, the
default, the averaged actor); ``--eval-actor`` also evaluates the actor itself at every point
(``actor`` in the JSON, a dashed line in the plot), to show what the averaging buys; its
evaluations run on the same clock, so leave it off for the time-to-success figure itself. With
``--seeds K`` each config trains K seeds at once in one vmapped program (``benchmarks/sweep.py``'s
runner): the JSON then holds every seed's curve, each seed's first point at the target, and the
seeds' mean / min / max.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

T_PROCESS = time.perf_counter()

from benchmarks._common import config_fields  # noqa: E402

CURVE_KEYS = (
    "success_rate",
    "final_err",
    "avg_err",
    "jitter",
    "reached_rate",
    "left_rate",
    "near_miss_rate",
    "final_err_median",
    "final_err_p90",
)
"""Evaluation figures kept at each point of the curve (``evaluation.summarize``): the success rate and where the misses lie."""


def sweep_config(overrides: dict):
    """The ``TrainConfig`` of one run's JSON overrides (a sweep entry without its label): the
    ``preset`` they name (default: ``default``) with the rest as fields; unknown names raise."""
    from ddpg_jax.learn.config import preset_config

    fields = config_fields(overrides)
    return preset_config(fields.pop("preset", "default"), **fields)


def run_to_target(
    overrides: dict,
    budget_s: float,
    target: float,
    eval_every: int,
    eval_episodes: int,
    t_origin: float,
    overlap: bool = False,
    eval_actor: bool = False,
) -> dict:
    import jax

    from ddpg_jax.core import utils
    from ddpg_jax.evaluate.evaluation import make_evaluator, summarize
    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.training.loop import run_chunks

    def clock():
        return time.perf_counter() - t_origin

    phases = {"imported_s": clock()}
    cfg = sweep_config(overrides)
    trainer = Trainer(cfg)
    cfg = trainer.config  # resolved: total_steps 0 = the machine's default length
    eval_actor = eval_actor and cfg.policy_ema > 0  # only an averaged policy has an actor of its own to compare
    # the training actor (learner layout) on the evaluation's pairs: the averaged policy or the actor itself below
    evaluate = make_evaluator(trainer.env.robot, trainer.env_config, trainer.learner.policy, eval_episodes, cfg.eval_seed, cfg.backend)
    train_chunk = trainer.train_chunk
    phases["built_s"] = clock()
    if overlap:  # the three programs compile at once, from their input shapes
        key = jax.random.PRNGKey(cfg.seed)
        shapes = jax.eval_shape(trainer.init_program, key)
        compiled = utils.compile_concurrently(
            {"init": (trainer.init_program, (key,)), "chunk": (trainer.train_chunk, (shapes,)), "eval": (evaluate, (shapes.learner.actor,))}
        )
        phases["compiled_s"] = clock()
        state = compiled["init"](key)
        train_chunk, evaluate = compiled["chunk"], compiled["eval"]
    else:
        state = trainer.init()
    jax.block_until_ready(state)
    phases["init_s"] = clock()
    curve, reached = [], None
    # The training loop's own chunks, unsynchronised, while the budget lasts (checked before each chunk).
    for step in run_chunks(trainer, state, train_chunk=train_chunk, fetch=False) if clock() < budget_s else ():
        state, m, chunk = step.state, step.metrics, step.index
        if chunk == 1:
            jax.block_until_ready(m)
            phases["first_chunk_s"] = clock()
        if chunk % eval_every == 0 or chunk == cfg.num_chunks:
            t_eval = clock()
            ev = summarize(jax.device_get(evaluate(trainer.policy_actor(state))))
            if "first_eval_s" not in phases:
                phases["first_eval_s"] = clock() - t_eval  # the evaluator's compile (unless overlapped) and one run
            point = {
                "wall_s": clock(),
                "chunk": chunk,
                "transitions": chunk * cfg.chunk_steps * cfg.num_envs,
                "updates": int(m["updates"]),
                "train_success_rate": float(m["success_rate"]),
                **{k: ev[k] for k in CURVE_KEYS},
            }
            if eval_actor:  # the averaged policy above; the actor itself too
                ev_actor = summarize(jax.device_get(evaluate(state.learner.actor)))
                point["actor"] = {k: ev_actor[k] for k in CURVE_KEYS}
            curve.append(point)
            print(json.dumps(point), flush=True)
            if ev["success_rate"] >= target and reached is None:
                reached = point
                break
        if clock() >= budget_s:
            break
    print("PHASES", json.dumps(phases), flush=True)
    out = {
        "config": {**overrides, "preset": cfg.preset, "total_steps": cfg.total_steps},
        "target": target,
        "reached": reached,
        "curve": curve,
        "best_success": max((p["success_rate"] for p in curve), default=0.0),
        "phases": phases,
        "overlap": overlap,
    }
    out["policy_ema"] = cfg.policy_ema
    out["train_config"] = utils.json_safe(cfg.flat())  # every field as it ran, by its own name: the defaults change over time
    if eval_actor:
        out["eval_actor"] = True
        out["best_actor_success"] = max((p["actor"]["success_rate"] for p in curve), default=0.0)
    return out


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        xs = [p["wall_s"] for p in r["curve"]]
        ys = [p["success_rate"] for p in r["curve"]]
        (line,) = ax.plot(xs, ys, marker="o", ms=3, label=r.get("label", json.dumps(r["config"]))[:60])
        if r.get("eval_actor"):
            ax.plot(
                xs,
                [p["actor"]["success_rate"] for p in r["curve"]],
                ls="--",
                color=line.get_color(),
                lw=1,
                label=f"  its actor itself (the solid line: its average, --policy-ema {r['policy_ema']:g})",
            )
    ax.axhline(r["target"], color="gray", ls="--", lw=1)
    ax.set_xlabel("wall clock from process start [s]")
    ax.set_ylabel("evaluation success rate")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--robot", default="ur5e")
    p.add_argument("--algo", default="ddpg")
    p.add_argument("--budget-s", type=float, default=180.0)
    p.add_argument("--target", type=float, default=0.95)
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument(
        "--total-steps",
        type=int,
        default=0,
        help="the run's length in transitions, which sets the noise schedule (0 = the trainer's default, as scripts/train.py)",
    )
    p.add_argument("--sweep", type=Path, default=None, help="JSON list of override dicts, run one after another")
    p.add_argument("--cold", action="store_true", help="use an empty compilation cache (the honest cold-start figure)")
    p.add_argument(
        "--overlap",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="compile the init, training-chunk and evaluation programs at once (utils.compile_concurrently; "
        "docs/benchmarks.md has what it saves); "
        "--no-overlap compiles each at its first call",
    )
    p.add_argument(
        "--eval-actor",
        action="store_true",
        help="with --policy-ema (the default) also evaluate the actor itself at every point (its evaluations count on the clock)",
    )
    p.add_argument(
        "--deterministic",
        action="store_true",
        help="XLA's run-to-run deterministic GPU kernels (utils.request_deterministic_ops), as scripts/train.py --deterministic",
    )
    p.add_argument("--seeds", type=int, default=1, help="seeds per config, trained at once in one program (1: the single-run path)")
    p.add_argument("--out-dir", default="benchmarks/results")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds={args.seeds} is not allowed: a positive integer")
    from ddpg_jax.core import utils

    if args.deterministic:
        utils.request_deterministic_ops()
    utils.enable_compilation_cache(tempfile.mkdtemp() if args.cold else None)
    from benchmarks._common import device_info, save_results

    base = {"num_envs": args.num_envs, "robot": args.robot, "algo": args.algo, "total_steps": args.total_steps}
    sweep = json.loads(args.sweep.read_text()) if args.sweep else [{}]
    if args.seeds > 1:
        from benchmarks.sweep import expand, programs, run_program, summarize_configs

        records = [
            run_program(group, args.budget_s, args.eval_every, args.eval_episodes, args.target)
            for group in programs(expand(sweep, args.seeds, base))
        ]
        summary = summarize_configs(records, args.target)
        path = save_results(
            "time_to_success",
            {"seeds": args.seeds, "target": args.target, "summary": summary, "programs": records, "cold_cache": args.cold},
            args.out_dir,
            info=device_info(),
        )
        for row in summary:
            print("RESULT", json.dumps({"label": row["label"], "success": row["success_rate"], "reached": row["reached"]}), flush=True)
        print(f"saved {path}")
        return 0
    results = []
    for i, extra in enumerate(sweep):
        t_origin = T_PROCESS if i == 0 else time.perf_counter()
        label = extra.pop("label", None) if isinstance(extra, dict) else None
        res = run_to_target(
            {**base, **extra}, args.budget_s, args.target, args.eval_every, args.eval_episodes, t_origin, args.overlap, args.eval_actor
        )
        res["label"] = label or (json.dumps(extra) if extra else "default")
        res["clock_includes_process_start"] = i == 0
        results.append(res)
        print("RESULT", json.dumps({"label": res["label"], "reached": res["reached"], "best": res["best_success"]}), flush=True)
    info = device_info()
    path = save_results("time_to_success", {"results": results, "cold_cache": args.cold}, args.out_dir, info=info)
    plot(results, path.with_suffix(".png"))
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
