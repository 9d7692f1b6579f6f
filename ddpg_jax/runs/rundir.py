"""The run directory: its layout, reading it back, and the one migration of old configs.

Layout::

    RUN_DIR/config.json       the TrainConfig (``train``), the task as trained (``env``), the robot
                              table, the run id, versions and ``format_version``
    RUN_DIR/metrics.jsonl     one row per chunk (transitions, losses, return, success, rates)
    RUN_DIR/tb/               TensorBoard events of the same rows
    RUN_DIR/checkpoints/N/    orbax: the TrainingState less its replay buffer ("state"), the actor
                              ("actor"), the buffer ("buffer": the newest checkpoint only)
    RUN_DIR/plots/*.png       training curves (reward, critic loss, actor loss, success rate)
    RUN_DIR/eval.json         the final evaluation
    RUN_DIR/rollout/          the frozen-policy rollout and its diagnostics (ddpg_jax.evaluate.rollout)

Several seeds trained at once (``--seeds K``): RUN_DIR/config.json and RUN_DIR/checkpoints/ hold
the whole run (every state leaf with a leading run axis), RUN_DIR/summary.json each seed's final
figures with their mean / min / max, and each seed has a run directory of its own,
RUN_DIR/seed_<seed>/ (config.json, metrics.jsonl, tb/, plots/, eval.json and checkpoints/ with its
actor), which evaluation, export, rollout and :func:`load_policy` read like any run directory.

A run that ``scripts/train.py`` names itself (no ``--out``) also points ``runs/latest`` at its
folder (:func:`link_latest`).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path
from typing import Callable

import jax

from ddpg_jax.core.utils import folder_problem, read_json_object
from ddpg_jax.envs.task import ACTION_SIZE, OBS_SIZE, ReachConfig
from ddpg_jax.learn import parallel
from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.learn.learner import Learner, LearnerConfig
from ddpg_jax.runs import checkpoint, policy

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
EVAL_FILE = "eval.json"
SUMMARY_FILE = "summary.json"
SEED_DIR = "seed_{seed}"
FORMAT_VERSION = 2
"""The layout of config.json's ``train``: 1 flat (every field at the top), 2 with ``env`` and ``learner`` nested."""


class RunDirError(ValueError):
    """The run directory cannot be used as asked; the message says how to proceed."""


# Fields added after the first runs were saved, with the value those runs trained with.
_ADDED = {
    "critic_joint_features": False,
    "pos_error_gain": 1.0,
    "w_precision": 0.0,
    "w_action_change": 0.05,
    "turn_augmentation": 0.0,
    "smoothness_penalty": 0.0,
    "w_settle": 0.0,
    "policy_ema": 0.0,
    "critic_atoms": 0,
}
_RENAMED = {"replay_episodes": "rollout_episodes"}


def train_config(meta: dict) -> TrainConfig:
    """The TrainConfig of a run's config.json (``meta``), whatever ddpg_jax version wrote it.

    The one migration: format 1 (flat ``train``; the task as trained in ``env``) is read field by
    field, with the values runs of that time trained with for fields added since; how a run was
    spread over devices is not part of it (whoever reads it runs it on its own devices)."""
    data = dict(meta["train"])
    data.pop("devices", None)
    if meta.get("format_version", 1) == 1:
        fields = {_RENAMED.get(k, k): v for k, v in data.items()}
        fields = {**_ADDED, **fields}
        env = meta.get("env")
        if isinstance(env, dict):  # the task exactly as trained
            fields.update({k: v for k, v in env.items() if k in {f.name for f in dataclasses.fields(ReachConfig)}})
        known = set(TrainConfig().flat())
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items() if k in known}
        return TrainConfig.from_fields(**fields)
    parts = {"env": ReachConfig(**data.pop("env")), "learner": LearnerConfig(**data.pop("learner"))}
    data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return TrainConfig(**data, **parts)


def flat_train(meta: dict) -> dict:
    """A run's TrainConfig as every field by its own name (``TrainConfig.flat``), for reports and metadata."""
    return train_config(meta).flat()


def config_json(config: TrainConfig) -> dict:
    """``config`` as config.json's ``train`` (format :data:`FORMAT_VERSION`)."""
    return dataclasses.asdict(config)


def read_run_config(run_dir: Path) -> dict:
    """A run directory's config.json; RunDirError naming the folder or the file where there is none
    or it cannot be read (truncated, not JSON)."""
    path = Path(run_dir) / CONFIG_FILE
    if not Path(run_dir).exists():
        raise RunDirError(f"{run_dir} does not exist: pass a training run directory (the --out of scripts/train.py)")
    if not path.is_file():
        raise RunDirError(f"{run_dir} is not a training run directory: no {CONFIG_FILE}")
    try:
        return read_json_object(path)
    except ValueError as err:
        raise RunDirError(f"{err}; restore it from a copy, or train the run again") from err


def check_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """The checks of :func:`prepare_run_dir` that change nothing: the run to resume (its config.json
    and latest checkpoint readable, the replay buffer in it), or the folder to start one in (no run
    there without ``overwrite``; a folder that can be made and written). RunDirError otherwise."""
    run_dir = Path(run_dir)
    has_run = (run_dir / CONFIG_FILE).is_file()
    if resume:
        if not has_run:
            raise RunDirError(f"--resume: {run_dir} holds no run to resume (no {CONFIG_FILE}); drop --resume to start one")
        try:
            load_trainer_config(run_dir)
        except RunDirError as err:
            raise RunDirError(f"--resume: {err}") from err
        step = checkpoint.latest_step(run_dir)
        if step is None:
            raise RunDirError(f"--resume: {run_dir} has no checkpoint yet; start again with --overwrite")
        if not checkpoint.has_buffer(run_dir, step):
            raise RunDirError(f"--resume: {checkpoint.no_buffer_message(run_dir, step)}")
        try:
            checkpoint.verify(run_dir, step, "state")
        except checkpoint.CheckpointError as err:
            raise RunDirError(f"--resume: {err}") from err
    else:
        if has_run and not overwrite:
            raise RunDirError(
                f"{run_dir} already holds a run ({CONFIG_FILE} exists): pass --resume to continue it, "
                "--overwrite to replace it, or choose another --out"
            )
        if run_dir.exists() and not run_dir.is_dir():
            raise RunDirError(f"--out {run_dir} exists and is not a directory")
    problem = folder_problem(run_dir)
    if problem:
        raise RunDirError(f"--out {run_dir}: {problem}; choose another --out")


def prepare_run_dir(run_dir: Path, config: TrainConfig, resume: bool, overwrite: bool) -> tuple[TrainConfig, bool]:
    """Check the run directory before anything is compiled (:func:`check_run_dir`); returns (config to use, resuming)."""
    run_dir = Path(run_dir)
    check_run_dir(run_dir, resume, overwrite)
    has_run = (run_dir / CONFIG_FILE).is_file()
    if resume:
        return resumed_config(run_dir, config), True
    if has_run and overwrite and parallel.is_main_process():  # asked for: remove every artefact of the old run
        old_seeds = [p.name for p in seed_dirs(run_dir)]
        for name in (
            CONFIG_FILE,
            METRICS_FILE,
            SUMMARY_FILE,
            checkpoint.CHECKPOINT_DIR,
            "tb",
            "plots",
            "rollout",
            *old_seeds,
            *[p.name for p in run_dir.glob("eval*.json")],
        ):
            path = run_dir / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    return config, False


def resumed_config(run_dir: Path, config: TrainConfig) -> TrainConfig:
    """The config a resume of ``run_dir`` trains with: the saved one, extended to ``config``'s
    ``total_steps`` where that is longer, on ``config``'s devices (a run saved on N devices resumes on M)."""
    saved = load_trainer_config(run_dir)
    if config.total_steps > saved.total_steps:  # an explicit, longer --total-steps extends the run
        saved = dataclasses.replace(saved, total_steps=config.total_steps)
    return dataclasses.replace(saved, devices=config.devices)


def resume_line(run_dir: Path, config: TrainConfig) -> str:
    """Where a resume of ``run_dir`` restarts: its newest checkpoint, the transitions done and to do."""
    step = checkpoint.latest_step(run_dir)
    resumed = resumed_config(run_dir, config).resolved()
    done = (step or 0) * resumed.chunk_steps * resumed.num_envs
    total = resumed.num_chunks * resumed.chunk_steps * resumed.num_envs
    return f"resuming from checkpoint {step} of {run_dir}: {done:,} of {total:,} transitions done"


def seed_dir(run_dir: Path, seed: int) -> Path:
    """The sub-run directory of seed ``seed`` in a run of several seeds."""
    return Path(run_dir) / SEED_DIR.format(seed=seed)


def seed_dirs(run_dir: Path) -> list[Path]:
    """The sub-run directories of a run directory that trained several seeds at once (empty for one run)."""
    runs = read_run_config(run_dir).get("runs") or []
    return [Path(run_dir) / r["dir"] for r in runs]


def several_runs_error(run_dir: Path, what: str) -> RunDirError:
    """The error for a command given a directory of several runs: it names their directories."""
    dirs = seed_dirs(run_dir)
    return RunDirError(
        f"{run_dir} holds {len(dirs)} runs trained at once; {what} one of them: "
        f"{', '.join(str(d) for d in dirs[:3])}{', ...' if len(dirs) > 3 else ''}"
    )


def load_trainer_config(run_dir: Path) -> TrainConfig:
    """The TrainConfig a run directory was trained with; RunDirError naming config.json where it cannot be used."""
    meta = read_run_config(run_dir)
    try:
        return train_config(meta)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise RunDirError(
            f"{Path(run_dir) / CONFIG_FILE} does not describe a run this version can read ({type(err).__name__}: {err}); "
            "restore it from a copy, or use the ddpg_jax version that trained the run"
        ) from err


LATEST = "latest"
"""The link beside the runs ``scripts/train.py`` names itself, to the newest of them (``runs/latest``)."""


def link_latest(run_dir: Path) -> Path | None:
    """Point ``<parent>/latest`` at ``run_dir`` (a relative symbolic link, replaced atomically);
    returns the link, or None where a file or folder of that name is not a link (it is left)."""
    run_dir = Path(run_dir)
    link = run_dir.parent / LATEST
    if link.exists() and not link.is_symlink():
        return None
    tmp = run_dir.parent / f".{LATEST}.{os.getpid()}"
    try:
        if tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(run_dir.name, target_is_directory=True)
        os.replace(tmp, link)
    except OSError:  # a file system without links: the printed folder is the way back
        if tmp.is_symlink():
            tmp.unlink()
        return None
    return link


def disk_usage(folder: Path) -> tuple[int, int]:
    """(bytes of every file under ``folder``, bytes of those under its checkpoints/); links are not followed."""
    total = ckpt = 0
    folder = Path(folder)
    for path in folder.rglob("*"):
        if path.is_file() and not path.is_symlink():
            size = path.stat().st_size
            total += size
            if checkpoint.CHECKPOINT_DIR in path.relative_to(folder).parts:
                ckpt += size
    return total, ckpt


def load_actor_params(run_dir: Path, step: int | None = None):
    """(actor params, TrainConfig, step) of a run's latest (or given) checkpoint, on this machine's
    device. The params are the plain document-layout actor's (any position-error gain folded in)."""
    config = load_trainer_config(run_dir)
    if config.seeds > 1:
        raise several_runs_error(run_dir, "load")
    learner = Learner(LearnerConfig(algo=config.learner.algo), OBS_SIZE, ACTION_SIZE, config.hidden)
    abstract = jax.eval_shape(lambda k: learner.init(k).actor, jax.random.PRNGKey(0))
    params, step = checkpoint.restore(Path(run_dir), "actor", abstract, step)
    return params, config, step


def load_policy(run_dir: Path, step: int | None = None) -> Callable:
    """A jitted ``obs (..., 24) -> action (..., 6)`` in [-1, 1] from a run's checkpoint (:func:`ddpg_jax.runs.policy.jitted_policy`)."""
    params, config, _ = load_actor_params(run_dir, step)
    return policy.jitted_policy(params, config.hidden)


__all__ = [
    "CONFIG_FILE",
    "METRICS_FILE",
    "EVAL_FILE",
    "SUMMARY_FILE",
    "RunDirError",
    "train_config",
    "read_run_config",
    "check_run_dir",
    "prepare_run_dir",
    "resumed_config",
    "resume_line",
    "link_latest",
    "disk_usage",
    "seed_dir",
    "seed_dirs",
    "load_trainer_config",
    "load_actor_params",
    "load_policy",
]
