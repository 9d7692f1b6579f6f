"""A sweep on one device, many runs per program: every config with K seeds, evaluated alike.

    python benchmarks/sweep.py SWEEP.json --seeds 3 --budget-s 300 --robots ur5e aubo_i5
    python benchmarks/sweep.py SWEEP.json --seeds 2 --num-envs 8 --backend kinematic --total-steps 2000  # CPU smoke

SWEEP.json is a list of entries, each a label and TrainConfig overrides over the default preset
(``{"label": "hold bonus", "hold_bonus": 3.0, "terminate_on_success": false}``). Every entry runs
with ``--seeds`` seeds; entries (and seeds) that differ only in the fields that change no shape
(``ddpg_jax.learn.config.RUN_PARAMS``) train together in one jitted program, vmapped over a run axis; the
other groups run as programs of their own, one after another. Every run is evaluated on the same
fixed pairs (``--eval-episodes``, the evaluation seed of the config) every ``--eval-every`` chunks,
so all runs are compared at the same transition counts. Writes one JSON (every run's curve, and per
config the mean and min / max over its seeds of success, final_err median / p90 and jitter at the
last common point, and the programs' transitions/s and compile seconds) and one PNG (success
against transitions and against seconds, mean with the min-max band).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

T_PROCESS = time.perf_counter()
_REPO = Path(__file__).resolve().parent.parent

from benchmarks._common import config_fields  # noqa: E402

POINT_KEYS = ("success_rate", "success_1cm_rate", "final_err_median", "final_err_p90", "final_err", "jitter", "reached_rate", "left_rate")
"""The evaluation figures (``ddpg_jax.evaluate.evaluation.summarize``) kept at every point of a run's curve."""
SPREAD_KEYS = ("success_rate", "success_1cm_rate", "final_err_median", "final_err_p90", "jitter")
"""The figures whose mean / min / max over seeds the sweep's summary gives per config."""
TASK_KEYS = ("track_success_rate", "track_rms_median", "pose_success_rate", "final_rot_err_median_deg")
"""The track and pose tasks' figures, kept at every point and spread over seeds where the task has them."""


def expand(entries: list[dict], seeds: int, base: dict) -> list[tuple[str, object]]:
    """(label, TrainConfig) of every run: each entry's overrides over ``base`` with ``seeds`` seeds
    (``seed``, ``seed + 1``, ... from the entry's own ``seed``, default 0). Unknown fields raise."""
    from ddpg_jax.learn.config import preset_config

    runs = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise ValueError(f"sweep entry {i} is {entry!r}: each entry must be an object of TrainConfig fields and a label")
        entry = dict(entry)
        label = str(entry.pop("label", json.dumps(entry) if entry else "default"))
        fields = config_fields({**base, **entry})
        config = preset_config(fields.pop("preset", "default"), **fields).resolved().validate()
        runs += [(label, dataclasses.replace(config, seed=config.seed + s, seeds=1)) for s in range(seeds)]
    return runs


def programs(runs: list[tuple[str, object]]) -> list[list[tuple[str, object]]]:
    """The runs grouped into programs: runs that differ only in ``RUN_FIELDS`` share one."""
    from ddpg_jax.learn.config import RUN_FIELDS

    def key(config):
        return tuple((k, v) for k, v in config.flat().items() if k not in RUN_FIELDS)

    groups: dict[tuple, list] = {}
    for label, config in runs:
        groups.setdefault(key(config), []).append((label, config))
    return list(groups.values())


def run_program(
    runs: list[tuple[str, object]],
    budget_s: float,
    eval_every: int,
    eval_episodes: int,
    target: float | None = None,
    log=print,
    keep_params: bool = False,
) -> dict:
    """Train one program of runs (vmapped when there are several) until its schedule ends, ``budget_s``
    seconds pass (compiles included) or, with ``target``, every run's success reaches it; evaluate
    every run each ``eval_every`` chunks and at the end. Returns the program's record; with
    ``keep_params`` its ``"params"`` holds each run's final networks (:func:`run_params`)."""
    import jax
    import numpy as np

    from ddpg_jax.core import utils
    from ddpg_jax.evaluate.evaluation import make_evaluator, summarize
    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.training.loop import run_chunks

    t0 = time.perf_counter()
    configs = [c for _, c in runs]
    trainer = Trainer(configs[0], runs=configs if len(configs) > 1 else None)
    cfg = trainer.config
    k = len(configs)
    evaluate = make_evaluator(
        trainer.env.robot, trainer.env_config, trainer.learner.plain_policy, eval_episodes, cfg.eval_seed, cfg.backend
    )
    if k > 1 and trainer.env_config.action_exponent != 1.0:  # each run moves by its own action rule
        evaluate_all = jax.jit(jax.vmap(lambda params, p: evaluate(params, {"action_exponent": p})))
        eval_inputs = jax.jit(lambda s: (trainer.plain_actor(s), s.hparams["action_exponent"]))
    else:
        evaluate_all = jax.jit(jax.vmap(evaluate)) if k > 1 else evaluate
        eval_inputs = jax.jit(lambda s: (trainer.plain_actor(s),))
    keys = trainer.run_keys()
    shapes = jax.eval_shape(trainer.init_program, keys)
    compiled = utils.compile_concurrently(
        {
            "init": (trainer.init_program, (keys,)),
            "chunk": (trainer.train_chunk, (shapes,)),
            "eval": (evaluate_all, jax.eval_shape(eval_inputs, shapes)),
        }
    )
    compile_s = time.perf_counter() - t0
    state = compiled["init"](keys)
    train_chunk, evaluate_all = compiled["chunk"], compiled["eval"]
    curves: list[list[dict]] = [[] for _ in range(k)]
    chunk, train_s, transitions = 0, 0.0, 0
    for step in run_chunks(trainer, state, train_chunk=train_chunk):  # the training loop's own (metrics fetched: it waits)
        state, chunk = step.state, step.index
        train_s += step.seconds
        transitions = chunk * cfg.chunk_steps * cfg.num_envs
        over = time.perf_counter() - t0 >= budget_s
        if chunk % eval_every and chunk != cfg.num_chunks and not over:
            continue
        per_episode = jax.device_get(evaluate_all(*eval_inputs(state)))
        for i in range(k):
            ev = summarize(jax.tree.map(lambda x: x[i], per_episode) if k > 1 else per_episode)
            curves[i].append(
                {
                    "chunk": chunk,
                    "transitions": transitions,
                    "train_s": train_s,
                    "wall_s": time.perf_counter() - t0,
                    **{key: ev[key] for key in POINT_KEYS + TASK_KEYS if key in ev},
                }
            )
        success = [c[-1]["success_rate"] for c in curves]
        log(
            f"  {transitions:>12,} transitions  {train_s:7.1f} s  success mean {np.mean(success):.1%} "
            f"min {np.min(success):.1%} max {np.max(success):.1%}",
            flush=True,
        )
        if over or (target is not None and min(success) >= target):
            break
    extra = {"params": run_params(trainer, state)} if keep_params else {}
    return {
        **extra,
        "runs": [
            {"label": label, "seed": c.seed, "curve": curve, "train_config": utils.json_safe(c.flat())}
            for (label, c), curve in zip(runs, curves)
        ],
        "num_runs": k,
        "compile_s": compile_s,
        "train_s": train_s,
        "transitions_per_run": transitions,
        "transitions_per_s": k * transitions / max(train_s, 1e-9),
        "wall_s": time.perf_counter() - t0,
        "robot": cfg.robot,
        "num_envs": cfg.num_envs,
        "stopped_by_budget": chunk < cfg.num_chunks,
    }


def run_params(trainer, state) -> list[dict]:
    """Each run's final networks as numpy: ``policy`` (the actor that leaves training, learner layout),
    ``critic`` and ``hparams`` (what :mod:`benchmarks.precision_probe` needs)."""
    import jax
    import numpy as np

    parts = jax.device_get({"policy": trainer.policy_actor(state), "critic": state.learner.critic, "hparams": state.hparams})
    if trainer.num_runs is None:
        return [jax.tree.map(np.asarray, parts)]
    return [jax.tree.map(lambda x: np.asarray(x[i]), parts) for i in range(trainer.num_runs)]


def save_params(path: Path, records: list[dict]) -> Path:
    """One ``.npz`` of every run's :func:`run_params`, keyed ``<run>/<part>/<leaf path>``, with
    ``runs.json``: each run's label, seed, robot and train config (the run index is its position)."""
    import jax
    import numpy as np

    arrays, runs = {}, []
    for record in records:
        for run, params in zip(record["runs"], record.get("params", [])):
            i = len(runs)
            runs.append({"label": run["label"], "seed": run["seed"], "robot": record["robot"], "train_config": run["train_config"]})
            for part, tree in params.items():
                for key_path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
                    arrays[f"{i}/{part}/{jax.tree_util.keystr(key_path)}"] = leaf
    arrays["runs.json"] = np.frombuffer(json.dumps(runs).encode(), np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def summarize_configs(records: list[dict], target: float = 0.95) -> list[dict]:
    """Per (robot, label): the seeds' figures at their last common evaluation point and their spread,
    and each seed's first point at ``target`` success (transitions and training seconds; None if never)."""
    import numpy as np

    by_config: dict[tuple, list] = {}
    for record in records:
        for run in record["runs"]:
            by_config.setdefault((record["robot"], run["label"]), []).append((run, record))
    out = []
    for (robot, label), members in by_config.items():
        last = min(len(run["curve"]) for run, _ in members)
        if last == 0:
            continue
        points = [run["curve"][last - 1] for run, _ in members]
        row = {
            "robot": robot,
            "label": label,
            "seeds": [run["seed"] for run, _ in members],
            "transitions": points[0]["transitions"],
            "train_s": points[0]["train_s"],
            "program_transitions_per_s": members[0][1]["transitions_per_s"],
            "program_runs": members[0][1]["num_runs"],
        }
        for key in SPREAD_KEYS + tuple(k for k in TASK_KEYS if all(k in p for p in points)):
            values = [float(p[key]) for p in points]
            row[key] = {"mean": float(np.mean(values)), "min": float(np.min(values)), "max": float(np.max(values)), "per_seed": values}
        reached = [next((p for p in run["curve"] if p["success_rate"] >= target), None) for run, _ in members]
        row["target"] = target
        row["reached"] = [
            None if p is None else {"transitions": p["transitions"], "train_s": p["train_s"], "wall_s": p["wall_s"]} for p in reached
        ]
        out.append(row)
    return out


def plot(records: list[dict], summary: list[dict], path: Path) -> None:
    """Success against transitions and against training seconds: per config its seeds' mean, with the min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for row in summary:
        members = [run for record in records if record["robot"] == row["robot"] for run in record["runs"] if run["label"] == row["label"]]
        n = min(len(run["curve"]) for run in members)
        ys = np.array([[p["success_rate"] for p in run["curve"][:n]] for run in members])
        for ax, x_key in zip(axes, ("transitions", "train_s")):
            xs = np.array([p[x_key] for p in members[0]["curve"][:n]])
            (line,) = ax.plot(xs, ys.mean(0), marker="o", ms=3, label=f"{row['robot']}: {row['label']}"[:70])
            ax.fill_between(xs, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.15)
    axes[0].set_xlabel("transitions per run")
    axes[1].set_xlabel("training seconds of the program (compile excluded)")
    axes[0].set_ylabel("evaluation success (mean, min-max over seeds)")
    for ax in axes:
        ax.axhline(0.95, color="gray", ls="--", lw=1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", type=Path, help="JSON list of entries: a label and TrainConfig overrides each")
    p.add_argument("--seeds", type=int, default=3, help="seeds per entry (0, 1, ... from the entry's seed)")
    p.add_argument("--robots", nargs="+", default=None, help="cross every entry with each of these arms (default: each entry's own)")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--backend", default=None, choices=["mjx", "rigid", "kinematic"], help="default: the preset's (mjx)")
    p.add_argument("--total-steps", type=int, default=0, help="transitions per run (0 = the trainer's default length)")
    p.add_argument("--budget-s", type=float, default=600.0, help="wall-clock limit of each program, compiles included")
    p.add_argument("--eval-every", type=int, default=20, help="evaluate every run every this many chunks")
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument("--target", type=float, default=None, help="stop a program once every run reaches this success")
    p.add_argument("--cold", action="store_true", help="an empty compilation cache (honest compile times)")
    p.add_argument("--name", default=None, help="the results' name (default: the sweep file's stem without its sweep- prefix)")
    p.add_argument("--out-dir", default="benchmarks/results")
    p.add_argument(
        "--save-params", type=Path, default=None, help="also save every run's final networks to this .npz (for the precision probe)"
    )
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds={args.seeds} is not allowed: a positive integer")
    try:
        entries = json.loads(args.sweep.read_text())
    except (OSError, json.JSONDecodeError) as err:
        p.error(f"{args.sweep}: not a readable JSON sweep ({err})")
    if not isinstance(entries, list) or not entries:
        p.error(f"{args.sweep}: a sweep is a non-empty JSON list of entries")
    from ddpg_jax.core import utils

    utils.enable_compilation_cache(tempfile.mkdtemp() if args.cold else None)
    base = {"num_envs": args.num_envs, "total_steps": args.total_steps, **({"backend": args.backend} if args.backend else {})}
    robots = args.robots or [None]
    try:
        runs = [r for robot in robots for r in expand(entries, args.seeds, {**base, **({"robot": robot} if robot else {})})]
    except ValueError as err:
        p.error(str(err))
    from benchmarks._common import device_info, save_results

    groups = programs(runs)
    print(f"{len(runs)} runs in {len(groups)} programs", flush=True)
    records = []
    for i, group in enumerate(groups):
        labels = sorted({label for label, _ in group})
        print(f"program {i + 1}/{len(groups)}: {group[0][1].robot}, {len(group)} runs ({'; '.join(labels)[:120]})", flush=True)
        record = run_program(
            group, args.budget_s, args.eval_every, args.eval_episodes, args.target, keep_params=args.save_params is not None
        )
        print(
            f"  compile {record['compile_s']:.1f} s, {record['transitions_per_s']:,.0f} transitions/s over its {record['num_runs']} runs",
            flush=True,
        )
        records.append(record)
        if args.save_params is not None:
            print(f"  networks saved to {save_params(args.save_params, records)}", flush=True)
        name = args.name or args.sweep.stem.removeprefix("sweep-")  # results never match sweep-*.json, the sweep files' pattern
        summary = summarize_configs(records, args.target if args.target is not None else 0.95)
        payload = {
            "sweep": entries,
            "seeds": args.seeds,
            "robots": robots,
            "summary": summary,
            "programs": [{k: v for k, v in r.items() if k != "params"} for r in records],
            "cold_cache": args.cold,
            "complete": i == len(groups) - 1,
        }
        path = save_results(f"{name}-sweep", payload, args.out_dir, info=device_info())  # after every program: a cut run keeps its results
        plot(records, summary, path.with_suffix(".png"))
    for row in summary:
        s = row["success_rate"]
        print(
            f"{row['robot']:>8} | {row['label'][:48]:<48} | success {s['mean']:.1%} (min {s['min']:.1%}, max {s['max']:.1%}) | "
            f"at 1 cm {row['success_1cm_rate']['mean']:.1%} | median err {row['final_err_median']['mean'] * 1000:.1f} mm | "
            f"jitter {row['jitter']['mean']:.2f} | "
            f"{row['transitions']:,} transitions"
        )
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
