"""Training a run: the Python loop around the jitted trainer that logs, evaluates and checkpoints.

    from ddpg_jax.learn.config import preset_config
    from ddpg_jax.training.loop import train
    result = train(preset_config("default", num_envs=1024), "runs/ur5e")

The run directory's layout and loaders are :mod:`ddpg_jax.runs.rundir`; the jitted chunk is
:class:`ddpg_jax.learn.trainer.Trainer`; evaluation is :mod:`ddpg_jax.evaluate.evaluation`'s. The
loop itself, :func:`run_chunks`, is what the benchmarks' training loops run too.
"""

from __future__ import annotations

import dataclasses
import json
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

from ddpg_jax.core import checks, utils
from ddpg_jax.evaluate import evaluation, plots, rollout
from ddpg_jax.learn import parallel
from ddpg_jax.learn.config import TrainConfig, update_to_data_ratio
from ddpg_jax.learn.trainer import Trainer
from ddpg_jax.model.robot import list_robots, load_robot
from ddpg_jax.runs import checkpoint
from ddpg_jax.runs.rundir import (
    CONFIG_FILE,
    EVAL_FILE,
    FORMAT_VERSION,
    METRICS_FILE,
    SUMMARY_FILE,
    config_json,
    link_latest,
    prepare_run_dir,
    read_run_config,
    seed_dir,
)
from ddpg_jax.training.progress import Progress


class Logger:
    """metrics.jsonl + TensorBoard (+ the rows kept in memory for plots)."""

    def __init__(self, run_dir: Path, resume: bool, resume_chunk: int = 0, write: bool = True):
        self.path = Path(run_dir) / METRICS_FILE
        self.rows: list[dict] = []
        self.write, self.tb = write, None
        if not write:  # another process of a multi-host run writes the files
            return
        if resume and self.path.is_file():
            # Rows logged after the restored checkpoint (a crash between log and save) are dropped.
            rows = [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]
            self.rows = [r for r in rows if r.get("chunk", 0) <= resume_chunk]
            self.path.write_text("".join(json.dumps(r) + "\n" for r in self.rows))
        elif self.path.exists():
            self.path.unlink()
        try:
            from tensorboardX import SummaryWriter  # optional at run time (and ~2 s to import): the log's second copy

            self.tb = SummaryWriter(str(Path(run_dir) / "tb"))
        except Exception:  # TensorBoard is optional at run time
            self.tb = None

    def log(self, row: dict):
        row = utils.json_safe(row)
        self.rows.append(row)
        if not self.write:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            step = row["transitions"]
            for k, v in row.items():
                if isinstance(v, (int, float)) and v is not None and k != "transitions":
                    self.tb.add_scalar(k, v, step)

    def close(self):
        if self.tb is not None:
            self.tb.close()


def check_robot(robot: str) -> None:
    """ValueError in one line where ``robot`` (``--robot``) is neither a shipped arm nor a D-H table
    that loads: the shipped names and how to pass a table."""
    name = str(robot)
    if not (name.endswith(".toml") or Path(name).is_file()) and name not in list_robots():
        raise ValueError(
            f"--robot {name!r} is not a shipped robot; shipped: {', '.join(list_robots())}; "
            "or pass the path of your own D-H table (--robot my_arm.toml, docs/robots.md)"
        )
    load_robot(name)  # a table that does not load says why (file missing, row and field)


def evaluation_backend(trainer: Trainer, backend: str | None = None) -> str:
    """Where the run of ``trainer`` is evaluated (:func:`ddpg_jax.evaluate.evaluation.backend_for` of its backend)."""
    return evaluation.backend_for(trainer.config.backend, backend)


def run_evaluators(trainer: Trainer) -> evaluation.Evaluators:
    """The evaluators of a run's plain actor (``trainer.learner.plain_policy`` on its robot and task),
    with the actor's shapes for a background compile."""
    learner = trainer.learner
    return evaluation.Evaluators(
        trainer.env.robot,
        trainer.env_config,
        learner.plain_policy,
        param_shapes=lambda: jax.eval_shape(lambda k: learner.plain_actor_params(learner.init(k).actor), jax.random.PRNGKey(0)),
    )


def final_evaluation(
    trainer: Trainer,
    actor_params,
    num_episodes: int,
    seed: int,
    backend: str | None = None,
    evaluators: evaluation.Evaluators | None = None,
) -> dict:
    """Evaluate the plain actor (``trainer.learner.plain_actor_params``, what checkpoints save as
    ``actor``) on ``num_episodes`` fixed pairs: :func:`ddpg_jax.evaluate.evaluation.evaluate_policy` on
    the run's robot and task, MJX / kinematic as trained or the CPU twin (:func:`evaluation_backend`).
    ``evaluators`` (:func:`run_evaluators`) keeps the jitted evaluators of repeated calls."""
    return evaluation.evaluate_policy(
        trainer.env.robot,
        trainer.env_config,
        trainer.learner.plain_policy,
        actor_params,
        num_episodes,
        seed,
        evaluation_backend(trainer, backend),
        evaluators=evaluators,
    )


@dataclasses.dataclass(frozen=True)
class Chunk:
    """One trained chunk of :func:`run_chunks`."""

    index: int
    """Chunks done so far, this one included."""
    state: Any
    """The training state after it (the one before was donated)."""
    metrics: dict
    """Its metrics (on the host with ``fetch``, else the device arrays)."""
    seconds: float
    """Its wall time, fetching the metrics included (with ``fetch``: the chunk's own time)."""


def start_programs(trainer: Trainer) -> dict[str, Any]:
    """The init and chunk programs of a new run on one device, compiling on worker threads from their input
    shapes (:func:`ddpg_jax.core.utils.compile_in_background`): ``{"init": Future, "chunk": Future}``; on
    several devices ``{}`` (each program compiles at its first call)."""
    if trainer.mesh is not None:
        return {}
    keys = trainer.run_keys()
    shapes = jax.eval_shape(trainer.init_program, keys)
    return utils.compile_in_background({"init": (trainer.init_program, (keys,)), "chunk": (trainer.train_chunk, (shapes,))})


class _Awaited:
    """A program compiling in the background, called as the program itself: the first call waits for it."""

    def __init__(self, future):
        self._future, self._program = future, None

    def __call__(self, *args):
        if self._program is None:
            self._program = self._future.result()
        return self._program(*args)


def run_chunks(trainer: Trainer, state, start: int = 0, stop: int | None = None, train_chunk=None, fetch: bool = True) -> Iterator[Chunk]:
    """The loop every training shares (:func:`train`, the benchmarks' sweeps and curves): ``train_chunk``
    (default ``trainer.train_chunk``, or its compiled form) from chunk ``start`` until ``stop``
    (default ``config.num_chunks``), yielding each :class:`Chunk`; the caller logs, evaluates,
    checkpoints and stops (``break``) between them. ``fetch``: copy each chunk's metrics to the host
    (which waits for it)."""
    train_chunk = trainer.train_chunk if train_chunk is None else train_chunk
    stop = trainer.config.num_chunks if stop is None else stop
    chunk = start
    while chunk < stop:
        t0 = time.perf_counter()
        state, metrics = train_chunk(state)
        if fetch:
            metrics = jax.device_get(metrics)
        chunk += 1
        yield Chunk(chunk, state, metrics, time.perf_counter() - t0)


def train(
    config: TrainConfig,
    out: Path,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    on_chunk: Callable[[dict], None] | None = None,
    max_chunks: int | None = None,
    keep_checkpoints: int = checkpoint.KEEP,
    save_buffer: bool = checkpoint.FINAL_BUFFER,
    latest_link: bool = False,
) -> dict[str, Any]:
    """Train (or resume) a run in ``out``; returns {"config", "state", "eval", "rows", "stopped", "interrupted"}
    (with ``config.seeds`` > 1 also "runs": each seed's run directory, rows and evaluation, and
    "summary": their mean / min / max).

    ``max_chunks`` stops early after that many chunks of this call (with a checkpoint), which a
    resume then continues exactly; "interrupted" says whether Ctrl-C stopped it. ``keep_checkpoints``:
    the newest this many checkpoints stay on disk, the replay buffer in the newest only
    (:func:`ddpg_jax.runs.checkpoint.save`). ``save_buffer``: the checkpoint at the end of a finished
    run keeps the buffer too (without it, the default, the run evaluates and exports but cannot be
    extended with a resume; a stop's checkpoint always keeps it).
    ``latest_link``: point ``<out's parent>/latest`` at ``out`` (:func:`ddpg_jax.runs.rundir.link_latest`).
    """
    out = Path(out)
    phases = {"since_import_at_call": time.perf_counter() - utils.IMPORT_TIME}  # where the process's seconds go
    t_call = time.perf_counter()
    if not checks.is_int(keep_checkpoints) or keep_checkpoints < 1:
        raise ValueError(f"--keep-checkpoints={keep_checkpoints!r} is not allowed: a positive integer (the newest N stay on disk)")
    config.validate()
    check_robot(config.robot)
    config.resolved().validate()  # the machine's auto values too, before the run directory is touched
    config, resuming = prepare_run_dir(out, config, resume, overwrite)
    parallel.sync("ddpg_jax.train: run directory checked")  # several processes: all read it before process 0 writes
    main = parallel.is_main_process()  # process 0 writes logs, plots and the evaluation
    config = config.resolved().validate()
    t_build = time.perf_counter()
    trainer = Trainer(config)  # builds env and networks; nothing compiled yet
    phases["checks"], phases["build"] = t_build - t_call, time.perf_counter() - t_build
    multi = trainer.runs is not None
    runs = trainer.runs or [config]
    dirs = [seed_dir(out, r.seed) for r in runs] if multi else [out]

    def split(plain) -> list:
        return [jax.tree.map(lambda x: x[i], plain) for i in range(len(runs))] if multi else [plain]

    def actors_of(state) -> list:
        """Each run's actor that leaves training: the plain document-layout params (input scale folded)."""
        return split(trainer.plain_actor(state))

    phases["checkpoints"] = 0.0

    def save(state, step, final=False):
        t_save = time.perf_counter()
        plain = trainer.plain_actor(state)
        checkpoint.save(out, step, state, plain, max_to_keep=keep_checkpoints, save_buffer=save_buffer or not final)
        for d, actor in zip(dirs if multi else [], split(plain)):  # each seed's actor, for evaluate / export / load_policy
            checkpoint.save(d, step, None, actor, max_to_keep=keep_checkpoints)
        phases["checkpoints"] += time.perf_counter() - t_save

    out.mkdir(parents=True, exist_ok=True)
    if latest_link and main:
        link_latest(out)
    evaluators = run_evaluators(trainer)
    # A new run's init and chunk programs compile on worker threads first, so the evaluator built next and the
    # initial state's run are off the way to the first chunk (the same programs as their first calls compile).
    t_programs = time.perf_counter()
    programs = start_programs(trainer) if not resuming else {}
    phases["programs"] = time.perf_counter() - t_programs  # their tracing; the compiles go on meanwhile
    if main and jax.default_backend() != "cpu":  # on a CPU the compile would take cores from training
        evaluators.precompile(evaluation_backend(trainer), config.eval_episodes, config.eval_seed)
        if config.eval_every:
            evaluators.precompile(evaluation_backend(trainer), min(config.eval_episodes, 256), config.eval_seed)

    t_init = time.perf_counter()
    abstract = parallel.abstract_state(trainer)  # with the shardings of this run's devices
    if resuming:
        state, step = checkpoint.restore(out, "state", abstract)
        meta = read_run_config(out)
        chunk = int(step)
    else:
        state, chunk = (programs["init"].result()(trainer.run_keys()) if programs else trainer.init()), 0
        meta = {
            "run_id": uuid.uuid4().hex[:12],
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "env": dataclasses.asdict(trainer.env_config),
            "robot": trainer.env.robot.to_table(),
            "versions": {"jax": jax.__version__},
        }
    meta["train"] = config_json(config)
    meta["format_version"] = FORMAT_VERSION
    if multi:
        meta["runs"] = [{"seed": r.seed, "dir": d.name, "run_id": f"{meta['run_id']}-s{r.seed}"} for r, d in zip(runs, dirs)]
    if main:
        (out / CONFIG_FILE).write_text(json.dumps(utils.json_safe(meta), indent=2))
        for r, d, sub in zip(runs, dirs, meta.get("runs", [])):
            d.mkdir(exist_ok=True)
            own = {**meta, "run_id": sub["run_id"], "train": config_json(r), "group": {"run_id": meta["run_id"], "dir": ".."}}
            own.pop("runs")
            (d / CONFIG_FILE).write_text(json.dumps(utils.json_safe(own), indent=2))
    loggers = [Logger(d, resuming, chunk, write=main) for d in dirs]
    phases["init"] = time.perf_counter() - t_init  # the initial state (its program compiled) or the restored checkpoint

    transitions_per_chunk = config.chunk_steps * config.num_envs
    start_chunk, last_saved = chunk, chunk
    stopped = False
    t_start = time.perf_counter()
    first_chunk_s = None
    bar = Progress(config, enabled=progress and main, start=chunk)
    with utils.StopFlag() as flag, bar:
        for step in run_chunks(trainer, state, start=chunk, train_chunk=_Awaited(programs["chunk"]) if programs else None):
            state, metrics, dt, chunk = step.state, step.metrics, step.seconds, step.index
            if first_chunk_s is None:
                first_chunk_s = dt
            transitions = chunk * transitions_per_chunk
            common = dict(
                chunk=chunk,
                env_steps=chunk * config.chunk_steps,
                transitions=transitions,
                wall_s=time.perf_counter() - t_start,
                env_steps_per_s=config.chunk_steps / dt,
                transitions_per_s=transitions_per_chunk / dt,  # each run's own (several runs train at the same time)
            )
            evaluate_now = main and config.eval_every and chunk % config.eval_every == 0 and chunk < config.num_chunks
            actors = actors_of(state) if evaluate_now else None
            rows = []
            for i in range(len(runs)):
                row = {k: float(np.asarray(v)[i] if multi else v) for k, v in metrics.items()}
                row.update(common, utd=update_to_data_ratio(int(row["updates"]), config.batch_size, transitions))
                if evaluate_now:
                    ev = final_evaluation(
                        trainer, _host(actors[i]), min(config.eval_episodes, 256), config.eval_seed, evaluators=evaluators
                    )
                    row.update({f"eval/{k}": v for k, v in ev.items() if isinstance(v, float)})
                loggers[i].log(row)
                rows.append(row)
            shown = (
                rows[0]
                if not multi
                else {
                    **rows[0],
                    "success_rate": [r["success_rate"] for r in rows],
                    "transitions_per_s": len(rows) * common["transitions_per_s"],
                }
            )
            bar.update(shown)
            if on_chunk is not None:
                on_chunk(rows[0] if not multi else rows)
            done_here = max_chunks is not None and chunk - start_chunk >= max_chunks
            if flag.stop or done_here or (config.checkpoint_every and chunk % config.checkpoint_every == 0):
                save(state, chunk, final=chunk >= config.num_chunks and not (flag.stop or done_here))
                last_saved = chunk
            if flag.stop or done_here:
                stopped = True
                break
    train_wall_s = time.perf_counter() - t_start  # the training loop, its compiles included
    phases["first_chunk"], phases["train_loop"] = first_chunk_s, train_wall_s
    if last_saved != chunk:
        save(state, chunk, final=not stopped)
    for logger in loggers:
        logger.close()

    result: dict[str, Any] = {"config": config, "state": state, "rows": loggers[0].rows, "stopped": stopped, "run_dir": out}
    result["interrupted"] = flag.stop
    per_run = [{"seed": r.seed, "run_dir": d, "rows": lg.rows} for r, d, lg in zip(runs, dirs, loggers)]
    if main:
        for d, lg in zip(dirs, loggers):
            plot_curves(d, lg.rows)
    if not stopped and main:
        updates = np.asarray(jax.device_get(state.learner.updates)).reshape(-1)
        for i, (d, actor) in enumerate(zip(dirs, actors_of(state))):
            t_eval = time.perf_counter()
            ev = final_evaluation(trainer, _host(actor), config.eval_episodes, config.eval_seed, evaluators=evaluators)
            ev["eval_s"] = time.perf_counter() - t_eval
            ev.update(
                run_id=meta["runs"][i]["run_id"] if multi else meta["run_id"],
                transitions=chunk * transitions_per_chunk,
                updates=int(updates[i]),
                train_wall_s=train_wall_s,
                first_chunk_s=first_chunk_s,
            )
            phases["final_evaluation"] = phases.get("final_evaluation", 0.0) + ev["eval_s"]
            (d / EVAL_FILE).write_text(json.dumps(utils.json_safe(ev), indent=2))
            per_run[i]["eval"] = ev
            if config.rollout_episodes:
                t_roll = time.perf_counter()
                outcome = rollout.diagnose_run(d, params=_host(actor), episodes=config.rollout_episodes)
                per_run[i]["rollout"] = outcome.verdict
                phases["rollout"] = phases.get("rollout", 0.0) + time.perf_counter() - t_roll
        phases["total_since_import"] = time.perf_counter() - utils.IMPORT_TIME
        phases["process_over_train_loop"] = phases["total_since_import"] / max(train_wall_s, 1e-9)
        for p in per_run:  # eval.json gains the timeline of the whole call
            p["eval"]["phases_s"] = phases
            (Path(p["run_dir"]) / EVAL_FILE).write_text(json.dumps(utils.json_safe(p["eval"]), indent=2))
        result["eval"] = per_run[0]["eval"]
        if "rollout" in per_run[0]:
            result["rollout"] = per_run[0]["rollout"]
        if multi:
            result["summary"] = summarize_runs([p["eval"] for p in per_run], [p["seed"] for p in per_run])
            (out / SUMMARY_FILE).write_text(json.dumps(utils.json_safe(result["summary"]), indent=2))
    if multi:
        result["runs"] = per_run
    return result


SUMMARY_KEYS = ("success_rate", "success_1cm_rate", "final_err_median", "final_err_p90", "final_err", "jitter", "hold_fraction")
"""The evaluation figures :func:`summarize_runs` spreads over the runs of one directory."""


def summarize_runs(evals: list[dict], seeds: list[int]) -> dict:
    """Per-seed evaluation figures and their mean / min / max over the runs."""
    table = {k: [float(ev[k]) for ev in evals] for k in SUMMARY_KEYS}
    return {
        "seeds": list(seeds),
        "per_seed": [{"seed": s, **{k: table[k][i] for k in SUMMARY_KEYS}} for i, s in enumerate(seeds)],
        "mean": {k: float(np.mean(v)) for k, v in table.items()},
        "min": {k: float(np.min(v)) for k, v in table.items()},
        "max": {k: float(np.max(v)) for k, v in table.items()},
    }


def _host(params):
    """Host copies of (replicated) parameters: an evaluation runs on one device, whatever the mesh."""
    return jax.device_get(params)


def plot_curves(out: Path, rows: list[dict]) -> Path | None:
    if not rows:
        return None
    (out / "plots").mkdir(exist_ok=True)
    return plots.plot_training_curves(rows, out / "plots" / "training_curves.png")


__all__ = ["train", "run_chunks", "Chunk", "final_evaluation", "run_evaluators", "evaluation_backend", "summarize_runs", "check_robot"]
