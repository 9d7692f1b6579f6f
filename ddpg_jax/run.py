"""The training run around the jitted trainer: run directory, logging, evaluation, checkpoints.

Run directory layout::

    RUN_DIR/config.json       TrainConfig, task config, robot table, run id, versions
    RUN_DIR/metrics.jsonl     one row per chunk (transitions, losses, return, success, rates)
    RUN_DIR/tb/               TensorBoard events of the same rows
    RUN_DIR/checkpoints/N/    orbax: the whole TrainingState ("state") and the actor ("actor")
    RUN_DIR/plots/*.png       training curves (reward, critic loss, actor loss, success rate)
    RUN_DIR/eval.json         the final evaluation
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

        for name in (CONFIG_FILE, METRICS_FILE, checkpoint.CHECKPOINT_DIR, "tb", "plots", "replay", *[p.name for p in run_dir.glob("eval*.json")]):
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


def run(
    config: TrainConfig,
    out: Path,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    on_chunk: Callable[[dict], None] | None = None,
    max_chunks: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run in ``out``; returns {"config", "state", "eval", "rows", "stopped"}.

    ``max_chunks`` stops early after that many chunks of this call (with a checkpoint), which a
    resume then continues exactly.
    """
    out = Path(out)
    config.validate()
    config, resuming = prepare_run_dir(out, config, resume, overwrite)
    parallel.sync("ddpg_jax.run: run directory checked")  # several processes: all read it before process 0 writes
    main = parallel.is_main_process()  # process 0 writes logs, plots and the evaluation
    config = config.resolved().validate()
    trainer = Trainer(config)  # builds env and networks; nothing compiled yet

    def actor_of(state):
        """The actor that leaves training: the plain document-layout params (input scale folded)."""
        return trainer.learner.plain_actor_params(trainer.policy_actor(state))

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
            "train": dataclasses.asdict(config),
            "env": dataclasses.asdict(trainer.env_config),
            "robot": trainer.env.robot.to_table(),
            "versions": {"jax": jax.__version__},
        }
    meta["train"] = dataclasses.asdict(config)
    if main:
        (out / CONFIG_FILE).write_text(json.dumps(utils.json_safe(meta), indent=2))
    logger = Logger(out, resuming, chunk, write=main)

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
            row = {k: float(v) for k, v in metrics.items()}
            row.update(
                chunk=chunk,
                env_steps=chunk * config.chunk_steps,
                transitions=transitions,
                wall_s=time.perf_counter() - t_start,
                env_steps_per_s=config.chunk_steps / dt,
                transitions_per_s=transitions_per_chunk / dt,
                utd=update_to_data_ratio(int(metrics["updates"]), config.batch_size, transitions),
            )
            if main and config.eval_every and chunk % config.eval_every == 0 and chunk < config.num_chunks:
                ev = final_evaluation(trainer, _host(actor_of(state)), min(config.eval_episodes, 256), config.eval_seed,
                                      evaluators=evaluators)
                row.update({f"eval/{k}": v for k, v in ev.items() if isinstance(v, float)})
            logger.log(row)
            bar.update(row)
            if on_chunk is not None:
                on_chunk(row)
            done_here = max_chunks is not None and chunk - start_chunk >= max_chunks
            if flag.stop or done_here or (config.checkpoint_every and chunk % config.checkpoint_every == 0):
                checkpoint.save(out, chunk, state, actor_of(state))
                last_saved = chunk
            if flag.stop or done_here:
                stopped = True
                break
    if last_saved != chunk:
        checkpoint.save(out, chunk, state, actor_of(state))
    logger.close()

    result: dict[str, Any] = {"config": config, "state": state, "rows": logger.rows, "stopped": stopped, "run_dir": out}
    if main:
        plot_curves(out, logger.rows)
    if not stopped and main:
        t_eval = time.perf_counter()
        ev = final_evaluation(trainer, _host(actor_of(state)), config.eval_episodes, config.eval_seed, evaluators=evaluators)
        ev["eval_s"] = time.perf_counter() - t_eval
        ev.update(
            run_id=meta["run_id"],
            transitions=chunk * transitions_per_chunk,
            updates=int(jax.device_get(state.learner.updates)),
            train_wall_s=time.perf_counter() - t_start,
            first_chunk_s=first_chunk_s,
        )
        (out / EVAL_FILE).write_text(json.dumps(utils.json_safe(ev), indent=2))
        result["eval"] = ev
        if config.replay_episodes:
            from ddpg_jax import frozen_replay

            outcome = frozen_replay.diagnose_run(out, params=_host(actor_of(state)), episodes=config.replay_episodes)
            result["replay"] = outcome.verdict
    return result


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
