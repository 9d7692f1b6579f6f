"""The training run around the jitted trainer: run directory, logging, evaluation, checkpoints.

Run directory layout::

    RUN_DIR/config.json       TrainConfig, task config, robot table, run id, versions
    RUN_DIR/metrics.jsonl     one row per chunk (transitions, losses, return, success, rates)
    RUN_DIR/tb/               TensorBoard events of the same rows
    RUN_DIR/checkpoints/N/    orbax: the whole TrainingState ("state") and the actor ("actor")
    RUN_DIR/plots/*.png       training curves (reward, critic loss, actor loss, success rate)
    RUN_DIR/eval.json         the final evaluation

Several seeds trained at once (``--seeds K``): RUN_DIR/config.json and RUN_DIR/checkpoints/ hold
the whole run (every state leaf with a leading run axis), RUN_DIR/summary.json each seed's final
figures with their mean / min / max, and each seed has a run directory of its own,
RUN_DIR/seed_<seed>/ (config.json, metrics.jsonl, tb/, plots/, eval.json and checkpoints/ with its
actor), which evaluation, export, replay and ``load_policy`` read like any run directory.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from ddpg_jax import checkpoint, evaluation, parallel, utils
from ddpg_jax.progress import Progress
from ddpg_jax.train import TrainConfig, Trainer, eval_env_config, update_to_data_ratio

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
EVAL_FILE = "eval.json"
SUMMARY_FILE = "summary.json"
SEED_DIR = "seed_{seed}"


class RunDirError(ValueError):
    """The run directory cannot be used as asked; the message says how to proceed."""


def config_from_json(data: dict) -> TrainConfig:
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    # How a run was spread over devices is not part of it: whoever reads it (a resume, evaluation,
    # export, the online learner) runs it on its own devices (--devices, default 1).
    values = {k: v for k, v in data.items() if k in fields and k != "devices"}
    # Runs saved before the critic's joint features existed had a critic without them.
    values.setdefault("critic_joint_features", False)
    # ... networks that saw the position error unscaled, and the document's reward.
    values.setdefault("pos_error_gain", 1.0)
    values.setdefault("w_precision", 0.0)
    values.setdefault("w_action_change", 0.05)  # the task's weight before it was a trainer field
    values.setdefault("turn_augmentation", 0.0)  # ... and minibatches without turned joint angles
    values.setdefault("smoothness_penalty", 0.0)  # ... and an actor loss without the smoothness term
    values.setdefault("w_settle", 0.0)  # ... and a reward without the settle term
    values.setdefault("policy_ema", 0.0)  # ... and the actor itself as the policy (no averaged copy in the state)
    values.setdefault("critic_atoms", 0)  # ... and a scalar critic
    for name in ("hidden", "critic_hidden"):
        if name in values:
            values[name] = tuple(values[name])
    return TrainConfig(**values)


def read_run_config(run_dir: Path) -> dict:
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise RunDirError(f"{run_dir} is not a training run directory: no {CONFIG_FILE}")
    return json.loads(path.read_text())


def prepare_run_dir(run_dir: Path, config: TrainConfig, resume: bool, overwrite: bool) -> tuple[TrainConfig, bool]:
    """Check the run directory before anything is compiled; returns (config to use, resuming)."""
    run_dir = Path(run_dir)
    has_run = (run_dir / CONFIG_FILE).is_file()
    if resume:
        if not has_run:
            raise RunDirError(f"--resume: {run_dir} holds no run to resume (no {CONFIG_FILE}); drop --resume to start one")
        saved = config_from_json(read_run_config(run_dir)["train"])
        if checkpoint.latest_step(run_dir) is None:
            raise RunDirError(f"--resume: {run_dir} has no checkpoint yet; start again with --overwrite")
        if config.total_steps > saved.total_steps:  # an explicit, longer --total-steps extends the run
            saved = dataclasses.replace(saved, total_steps=config.total_steps)
        # The device count is this call's, not the run's: a run saved on N devices resumes on M.
        saved = dataclasses.replace(saved, devices=config.devices)
        return saved, True
    if has_run and not overwrite:
        raise RunDirError(
            f"{run_dir} already holds a run ({CONFIG_FILE} exists): pass --resume to continue it, "
            "--overwrite to replace it, or choose another --out"
        )
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"--out {run_dir} exists and is not a directory")
    if has_run and overwrite and parallel.is_main_process():  # asked for: remove every artefact of the old run
        import shutil

        old_seeds = [p.name for p in seed_dirs(run_dir)]
        for name in (CONFIG_FILE, METRICS_FILE, SUMMARY_FILE, checkpoint.CHECKPOINT_DIR, "tb", "plots", "replay", *old_seeds,
                     *[p.name for p in run_dir.glob("eval*.json")]):
            path = run_dir / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    return config, False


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
            from tensorboardX import SummaryWriter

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


def evaluation_backend(trainer: Trainer, backend: str | None = None) -> str:
    """Where a run's evaluation runs: as trained (MJX / kinematic), except MJX on a CPU-only machine,
    which is slow for 1000 episodes: the C MuJoCo twin (``"cpu"``) there."""
    if backend is not None:
        return backend
    return "cpu" if trainer.config.backend == "mjx" and jax.default_backend() == "cpu" else trainer.config.backend


class Evaluators:
    """A run's jitted evaluators, one per (backend, episodes, seed), built and compiled once.

    ``precompile`` compiles one on a background thread from the actor's shapes, so the final
    evaluation's compile overlaps training instead of following it (a GPU run: the host thread
    only waits for the device while a chunk runs).
    """

    def __init__(self, trainer: Trainer):
        self.trainer = trainer
        self._built: dict[tuple, Any] = {}
        self._pending: dict[tuple, Any] = {}

    def get(self, backend: str, num_episodes: int, seed: int):
        key = (backend, num_episodes, seed)
        if key in self._pending:
            self._built[key] = self._pending.pop(key).result()  # a compile error surfaces here
        if key not in self._built:
            self._built[key] = self._build(*key)
        return self._built[key]

    def precompile(self, backend: str, num_episodes: int, seed: int) -> None:
        key = (backend, num_episodes, seed)
        if key in self._built or key in self._pending or backend == "cpu":
            return
        from concurrent.futures import ThreadPoolExecutor

        evaluate, shapes = self._build(*key), self._actor_shapes
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ddpg_jax-eval-compile")
        self._pending[key] = pool.submit(lambda: evaluate.lower(shapes).compile())
        pool.shutdown(wait=False)

    @functools.cached_property
    def _actor_shapes(self):
        """Shapes of the plain actor's params (traced once, whatever the number of evaluators)."""
        learner = self.trainer.learner
        return jax.eval_shape(lambda k: learner.plain_actor_params(learner.init(k).actor), jax.random.PRNGKey(0))

    def _build(self, backend: str, num_episodes: int, seed: int):
        from ddpg_jax.envs.reach import ReachEnv

        trainer = self.trainer
        env = ReachEnv(trainer.env.robot, eval_env_config(trainer.env_config), backend=backend, autoreset=False)
        return evaluation.make_jax_evaluator(env, trainer.learner.plain_policy, num_episodes, seed)


def final_evaluation(trainer: Trainer, actor_params, num_episodes: int, seed: int, backend: str | None = None,
                     evaluators: Evaluators | None = None) -> dict:
    """Evaluate the plain actor (``trainer.learner.plain_actor_params``, what checkpoints save as
    ``actor``) on ``num_episodes`` fixed pairs; MJX / kinematic as trained, or the CPU twin
    (:func:`evaluation_backend`). ``evaluators`` keeps the jitted evaluators of repeated calls."""
    backend = evaluation_backend(trainer, backend)
    env_cfg = eval_env_config(trainer.env_config)
    if backend == "cpu":
        from ddpg_jax.envs.reach import ReachEnv

        probe = ReachEnv(trainer.env.robot, env_cfg, backend="kinematic", autoreset=False)
        _, q0, goal_q = evaluation.eval_set(probe, num_episodes, seed)
        policy = jax.jit(trainer.learner.plain_policy)
        per_episode = evaluation.evaluate_cpu(trainer.env.robot, env_cfg, lambda o: np.asarray(policy(actor_params, o)), np.asarray(q0), np.asarray(goal_q))
    else:
        evaluate = (evaluators or Evaluators(trainer)).get(backend, num_episodes, seed)
        per_episode = jax.device_get(evaluate(actor_params))
    summary = evaluation.summarize(per_episode)
    summary["backend"] = backend
    summary["seed"] = seed
    return summary


def seed_dir(run_dir: Path, seed: int) -> Path:
    """The sub-run directory of seed ``seed`` in a run of several seeds."""
    return Path(run_dir) / SEED_DIR.format(seed=seed)


def seed_dirs(run_dir: Path) -> list[Path]:
    """The sub-run directories of a run directory that trained several seeds at once (empty for one run)."""
    runs = read_run_config(run_dir).get("runs") or []
    return [Path(run_dir) / r["dir"] for r in runs]


def _plural(run_dir: Path, what: str) -> RunDirError:
    dirs = seed_dirs(run_dir)
    return RunDirError(f"{run_dir} holds {len(dirs)} runs trained at once; {what} one of them: "
                       f"{', '.join(str(d) for d in dirs[:3])}{', ...' if len(dirs) > 3 else ''}")


def run(
    config: TrainConfig,
    out: Path,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    on_chunk: Callable[[dict], None] | None = None,
    max_chunks: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run in ``out``; returns {"config", "state", "eval", "rows", "stopped"}
    (with ``config.seeds`` > 1 also "runs": each seed's run directory, rows and evaluation, and
    "summary": their mean / min / max).

    ``max_chunks`` stops early after that many chunks of this call (with a checkpoint), which a
    resume then continues exactly.
    """
    out = Path(out)
    config.validate()
    config.resolved().validate()  # the machine's auto values too, before the run directory is touched
    config, resuming = prepare_run_dir(out, config, resume, overwrite)
    parallel.sync("ddpg_jax.run: run directory checked")  # several processes: all read it before process 0 writes
    main = parallel.is_main_process()  # process 0 writes logs, plots and the evaluation
    config = config.resolved().validate()
    trainer = Trainer(config)  # builds env and networks; nothing compiled yet
    multi = trainer.runs is not None
    runs = trainer.runs or [config]
    dirs = [seed_dir(out, r.seed) for r in runs] if multi else [out]

    def actors_of(state) -> list:
        """Each run's actor that leaves training: the plain document-layout params (input scale folded)."""
        plain = trainer.plain_actor(state)
        return [jax.tree.map(lambda x: x[i], plain) for i in range(len(runs))] if multi else [plain]

    def save(state, step):
        actors = actors_of(state)
        checkpoint.save(out, step, state, trainer.plain_actor(state))
        for d, actor in zip(dirs if multi else [], actors):  # each seed's actor, for evaluate / export / load_policy
            checkpoint.save(d, step, None, actor)

    out.mkdir(parents=True, exist_ok=True)
    evaluators = Evaluators(trainer)
    if main and jax.default_backend() != "cpu":  # on a CPU the compile would take cores from training
        evaluators.precompile(evaluation_backend(trainer), config.eval_episodes, config.eval_seed)
        if config.eval_every:
            evaluators.precompile(evaluation_backend(trainer), min(config.eval_episodes, 256), config.eval_seed)

    abstract = parallel.abstract_state(trainer)  # with the shardings of this run's devices
    if resuming:
        state, step = checkpoint.restore(out, "state", abstract)
        meta = read_run_config(out)
        chunk = int(step)
    else:
        state, chunk = trainer.init(), 0
        meta = {
            "run_id": uuid.uuid4().hex[:12],
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "env": dataclasses.asdict(trainer.env_config),
            "robot": trainer.env.robot.to_table(),
            "versions": {"jax": jax.__version__},
        }
    meta["train"] = dataclasses.asdict(config)
    if multi:
        meta["runs"] = [{"seed": r.seed, "dir": d.name, "run_id": f"{meta['run_id']}-s{r.seed}"} for r, d in zip(runs, dirs)]
    if main:
        (out / CONFIG_FILE).write_text(json.dumps(utils.json_safe(meta), indent=2))
        for r, d, sub in zip(runs, dirs, meta.get("runs", [])):
            d.mkdir(exist_ok=True)
            own = {**meta, "run_id": sub["run_id"], "train": dataclasses.asdict(r), "group": {"run_id": meta["run_id"], "dir": ".."}}
            own.pop("runs")
            (d / CONFIG_FILE).write_text(json.dumps(utils.json_safe(own), indent=2))
    loggers = [Logger(d, resuming, chunk, write=main) for d in dirs]

    transitions_per_chunk = config.chunk_steps * config.num_envs
    start_chunk, last_saved = chunk, chunk
    stopped = False
    t_start = time.perf_counter()
    first_chunk_s = None
    bar = Progress(config, enabled=progress and main, start=chunk)
    with utils.StopFlag() as flag, bar:
        while chunk < config.num_chunks:
            t0 = time.perf_counter()
            state, metrics = trainer.train_chunk(state)
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            if first_chunk_s is None:
                first_chunk_s = dt
            chunk += 1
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
                    ev = final_evaluation(trainer, _host(actors[i]), min(config.eval_episodes, 256), config.eval_seed,
                                          evaluators=evaluators)
                    row.update({f"eval/{k}": v for k, v in ev.items() if isinstance(v, float)})
                loggers[i].log(row)
                rows.append(row)
            shown = rows[0] if not multi else {**rows[0], "success_rate": [r["success_rate"] for r in rows],
                                                "transitions_per_s": len(rows) * common["transitions_per_s"]}
            bar.update(shown)
            if on_chunk is not None:
                on_chunk(rows[0] if not multi else rows)
            done_here = max_chunks is not None and chunk - start_chunk >= max_chunks
            if flag.stop or done_here or (config.checkpoint_every and chunk % config.checkpoint_every == 0):
                save(state, chunk)
                last_saved = chunk
            if flag.stop or done_here:
                stopped = True
                break
    train_wall_s = time.perf_counter() - t_start  # the training loop, its compiles included
    if last_saved != chunk:
        save(state, chunk)
    for logger in loggers:
        logger.close()

    result: dict[str, Any] = {"config": config, "state": state, "rows": loggers[0].rows, "stopped": stopped, "run_dir": out}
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
            (d / EVAL_FILE).write_text(json.dumps(utils.json_safe(ev), indent=2))
            per_run[i]["eval"] = ev
            if config.replay_episodes:
                from ddpg_jax import frozen_replay

                outcome = frozen_replay.diagnose_run(d, params=_host(actor), episodes=config.replay_episodes)
                per_run[i]["replay"] = outcome.verdict
        result["eval"] = per_run[0]["eval"]
        if "replay" in per_run[0]:
            result["replay"] = per_run[0]["replay"]
        if multi:
            result["summary"] = summarize_runs([p["eval"] for p in per_run], [p["seed"] for p in per_run])
            (out / SUMMARY_FILE).write_text(json.dumps(utils.json_safe(result["summary"]), indent=2))
    if multi:
        result["runs"] = per_run
    return result


SUMMARY_KEYS = ("success_rate", "final_err_median", "final_err_p90", "final_err", "jitter", "hold_fraction")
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
    from ddpg_jax import plots

    (out / "plots").mkdir(exist_ok=True)
    return plots.plot_training_curves(rows, out / "plots" / "training_curves.png")


def load_trainer_config(run_dir: Path) -> TrainConfig:
    """The TrainConfig a run directory was trained with."""
    return config_from_json(read_run_config(run_dir)["train"])


def load_actor_params(run_dir: Path, step: int | None = None):
    """(actor params, TrainConfig, step) of a run's latest (or given) checkpoint, on this machine's
    device. The params are the plain document-layout actor's (any position-error gain folded in)."""
    from ddpg_jax.learner import Learner, LearnerConfig
    from ddpg_jax.envs.task import ACTION_SIZE, OBS_SIZE

    config = load_trainer_config(run_dir)
    if config.seeds > 1:
        raise _plural(run_dir, "load")
    learner = Learner(LearnerConfig(algo=config.algo), OBS_SIZE, ACTION_SIZE, config.hidden)
    abstract = jax.eval_shape(lambda k: learner.init(k).actor, jax.random.PRNGKey(0))
    params, step = checkpoint.restore(Path(run_dir), "actor", abstract, step)
    return params, config, step


def load_policy(run_dir: Path, step: int | None = None) -> Callable:
    """A jitted ``obs (..., 24) -> action (..., 6)`` in [-1, 1] from a run's checkpoint."""
    from ddpg_jax.networks import Actor
    from ddpg_jax.envs.task import ACTION_SIZE

    params, config, _ = load_actor_params(run_dir, step)
    actor = Actor(action_size=ACTION_SIZE, hidden=tuple(config.hidden))
    return jax.jit(lambda obs: actor.apply({"params": params}, obs))
