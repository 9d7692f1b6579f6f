"""Frozen-policy rollout: record a trained actor on fixed start/goal pairs and diagnose it (document 5.3).

    python scripts/rollout.py runs/ur5e                   # a training run directory
    python scripts/rollout.py runs/ur5e/actor.pt          # or its exported TorchScript actor

    from ddpg_jax.evaluate import rollout
    outcome = rollout.rollout_and_report("runs/ur5e")          # -> runs/ur5e/rollout/
    outcome = rollout.diagnose_run(run_dir, params=actor)     # end-of-training call

The policy is frozen (deterministic, no exploration) and rolled out on the C MuJoCo twin
(:class:`~ddpg_jax.envs.cpu.CpuReachEnv`) with the evaluation semantics of
:func:`ddpg_jax.envs.task.episode_metrics`: ``terminate_on_success`` off, the full horizon, no
early stop. The start/goal pairs are :func:`ddpg_jax.evaluate.evaluation.eval_set`'s for the seed (default:
the run's ``eval_seed``), so a run directory and its exported ``actor.pt`` roll out the same pairs,
and ``--episodes N --seed S`` rolls out the pairs ``scripts/evaluate.py --episodes N --seed S
--backend cpu`` evaluates. Every step is recorded (:data:`NPZ_KEYS`), each episode is checked by
:func:`ddpg_jax.evaluate.diagnostics.analyze_episode` (with the robot's D-H manipulability, condition number
and joint limits), a run directory's ``metrics.jsonl`` by
:func:`~ddpg_jax.evaluate.diagnostics.analyze_curves`, and the output folder receives::

    OUT/rollout.npz        every step of every episode (keys: NPZ_KEYS; arrays (episodes, T, ...))
    OUT/report.md         verdict overall and per episode, the document's remedy per failure
    OUT/report.json       the same, plain JSON (every check's numbers)
    OUT/plots/*.png       per plotted episode: TCP path 3-D, distance, actions, manipulability;
                          training_curves.png (run directories)
    --video out.mp4       the rollout rendered offscreen (ddpg_jax.evaluate.render)

Row ``t`` of every (episodes, T, ...) array is control step ``t + 1``: ``obs[t]`` is what the
policy saw, ``action[t]`` what it answered (clipped to [-1, 1], as applied), and the state
arrays (``q``, ``tcp_pos``, ``dist``, ...) are the state after that action's ``decimation``
physics steps. ``dist[:, -1]`` is the evaluation's ``final_err`` and ``dist.mean(1)`` its
``avg_err``. Step indices in the report index these rows.

Nothing is written before everything was checked (source, checkpoint step, output folder, video
path and offscreen GL) and nothing existing is replaced without ``overwrite``. torch is imported
only on the ``actor.pt`` path (:func:`ddpg_jax.runs.policy.torchscript_policy`, the loader every consumer shares).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np

from ddpg_jax.core import checks
from ddpg_jax.core.utils import FieldError, folder_problem, one_line
from ddpg_jax.envs import task
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.evaluate import diagnostics, evaluation, plots, render
from ddpg_jax.evaluate.diagnostics import DiagnosticsConfig
from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.model.robot import Robot, robot_from_table
from ddpg_jax.runs import checkpoint, policy
from ddpg_jax.runs.rundir import CONFIG_FILE, METRICS_FILE, RunDirError, flat_train, load_actor_params, read_run_config, several_runs_error

NPZ_FILE = "rollout.npz"
REPORT_MD = "report.md"
REPORT_JSON = "report.json"
PLOTS_DIR = "plots"
RUN_ROLLOUT_DIR = "rollout"
"""Default output folder inside a run directory (``RUN_DIR/rollout``)."""
CURVES_PNG = "training_curves.png"
EPISODE_PLOTS = ("path", "distance", "actions", "manipulability")
"""Per-episode PNGs: ``plots/episode_<i>_<name>.png``."""
ACTOR_FORMAT = policy.FORMAT

NPZ_KEYS: dict[str, str] = {
    "obs": "(E, T, 24) float32: the observation the policy saw at step t (task.OBS_LAYOUT)",
    "action": "(E, T, 6): the policy's action at step t, clipped to [-1, 1] (as applied)",
    "q": "(E, T, 6): joint angles [rad] after step t (MuJoCo qpos)",
    "qdot": "(E, T, 6): joint velocities [rad/s] after step t",
    "tcp_pos": "(E, T, 3): TCP (site 'tcp', the D-H flange) position [m] after step t, base frame",
    "tcp_rot": "(E, T, 3, 3): TCP rotation matrix after step t",
    "goal_pos": "(E, T, 3): goal position [m] at step t (constant unless goal_mode='moving')",
    "goal_rot": "(E, T, 3, 3): goal rotation at step t",
    "dist": "(E, T): |tcp_pos - goal_pos| [m]",
    "rot_err": "(E, T): orientation error, the angle of R_goal R_tcp^T [rad]",
    "tcp_speed": "(E, T): TCP linear speed [m/s]",
    "reward": "(E, T): the task reward of step t",
    "is_success": "(E, T) bool: within the success radius and settled at step t",
    "nonfinite": "(E, T) bool: the physics went non-finite at step t (the env kept the last finite state)",
    "manipulability": "(E, T): Yoshikawa manipulability of the geometric Jacobian at q[t] (ddpg_jax.kinematics)",
    "cond": "(E, T): condition number of that Jacobian (inf when singular)",
    "start_q": "(E, 6): joint angles at the start (at rest) [rad]",
    "goal_q": "(E, 6): the configuration whose TCP pose is the goal [rad]",
    "start_tcp_pos": "(E, 3): TCP position at the start [m]",
    "meta": "0-d str: JSON with the source, robot, seed, task config and these key descriptions",
}


class RolloutError(FieldError):
    """The rollout cannot be done as asked; the message says what is wrong and how to fix it."""


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """What to roll out and what to write (the diagnostics thresholds are a :class:`DiagnosticsConfig`)."""

    episodes: int = 8
    """Start/goal pairs to roll out (each runs the task's full horizon)."""
    seed: int | None = None
    """Seed of the start/goal pairs (evaluation.eval_set); None: the run's eval_seed."""
    step: int | None = None
    """Checkpoint of a run directory to roll out (None: the latest); not for an actor.pt."""
    plot_episodes: int | Literal["all"] = 4
    """Episodes that get PNG plots: the worst N (failed verdicts first, then by final_err), 0 for
    none, or "all"."""
    video: Path | None = None
    """Render the rollout offscreen to this .mp4 (needs working offscreen OpenGL)."""
    video_episodes: int | Literal["all"] = "all"
    """Episodes in the video, in the plots' order (worst first): N or "all"."""
    video_fps: float | None = None
    """Video frame rate; None: the control rate (real time)."""
    plot_curves: bool = True
    """Plot a run directory's training curves into OUT/plots; False links the run's own
    plots/training_curves.png instead (when it exists; ddpg_jax.training.loop writes it at the end)."""
    overwrite: bool = False
    """Replace an existing report / npz / video in the output folder."""

    def validate(self) -> "RolloutConfig":
        """Raise :class:`RolloutError` naming the bad field and what is allowed; return self."""

        def count(x, allow_all: bool, minimum: int) -> bool:
            return (allow_all and x == "all") or (checks.is_int(x) and x >= minimum)

        checks.check(
            self,
            [
                ("episodes", count(self.episodes, False, 1), "an integer >= 1"),
                ("seed", self.seed is None or (checks.is_int(self.seed) and self.seed >= 0), "None or an integer >= 0"),
                ("step", self.step is None or (checks.is_int(self.step) and self.step >= 0), "None or a saved checkpoint step"),
                ("plot_episodes", count(self.plot_episodes, True, 0), "an integer >= 0 or 'all'"),
                ("video_episodes", count(self.video_episodes, True, 1), "an integer >= 1 or 'all'"),
                ("video_fps", self.video_fps is None or (checks.is_number(self.video_fps) and self.video_fps > 0), "None or > 0"),
            ],
            "{field}={value!r}; allowed: {allowed}",
            RolloutError,
        )
        if self.video is not None and Path(self.video).suffix.lower() != ".mp4":
            raise RolloutError(f"video={self.video}: the video must be an .mp4 file, e.g. --video rollout.mp4")
        return self


# ------------------------------------------------------------------------------------------------
# Policy sources: a run directory or an exported actor.pt
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """A checked policy source, nothing loaded yet (cheap: reads JSON only)."""

    kind: Literal["run", "torchscript"]
    path: Path
    robot: Robot
    env_config: task.ReachConfig
    """The task as trained (the rollout switches terminate_on_success off)."""
    eval_seed: int
    hidden: tuple[int, ...]
    info: dict
    """run_id, checkpoint step (run: as asked or the latest), algo, ... for the report."""
    metrics_path: Path | None
    """The run's metrics.jsonl (run directories only, when present)."""


@dataclasses.dataclass(frozen=True)
class PolicySource:
    """A loaded frozen policy with the robot and task it was trained on."""

    spec: SourceSpec
    policy: Callable[[np.ndarray], np.ndarray]
    """Deterministic ``obs (N, 24) float32 -> action (N, 6)``."""

    @property
    def robot(self) -> Robot:
        return self.spec.robot

    @property
    def env_config(self) -> task.ReachConfig:
        return self.spec.env_config


def _default_eval_seed() -> int:
    return int(TrainConfig.eval_seed)


def _env_config(values: Any, where: str) -> task.ReachConfig:
    if not isinstance(values, dict) or not values:
        raise RolloutError(f"{where} has no task config ('env'); roll it out with the ddpg_jax version that trained it")
    known = {f.name for f in dataclasses.fields(task.ReachConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise RolloutError(f"{where}: unknown task config fields {unknown}; roll it out with the ddpg_jax version that trained it")
    try:
        return task.ReachConfig(**values).validate()
    except (TypeError, ValueError) as err:
        raise RolloutError(f"{where}: invalid task config: {err}") from err


def _robot(table: Any, where: str) -> Robot:
    try:
        return robot_from_table(dict(table))
    except (KeyError, TypeError, ValueError) as err:
        raise RolloutError(f"{where} has no usable robot table ({type(err).__name__}: {err})") from err


def _run_spec(run_dir: Path, step: int | None) -> SourceSpec:
    if not (run_dir / CONFIG_FILE).is_file():
        raise RolloutError(
            f"{run_dir} is not a training run directory: no {CONFIG_FILE}; "
            "pass a training run directory (the --out of scripts/train.py) or an exported actor.pt"
        )
    try:
        saved = read_run_config(run_dir)
    except RunDirError as err:
        raise RolloutError(str(err)) from err
    where = str(run_dir / CONFIG_FILE)
    try:
        train = flat_train(saved) if saved.get("train") else {}
    except (KeyError, TypeError, ValueError) as err:
        raise RolloutError(
            f"{where}: its training config cannot be read ({err}); roll it out with the ddpg_jax version that trained it"
        ) from err
    if saved.get("runs"):
        raise RolloutError(str(several_runs_error(run_dir, "roll out")))
    steps = checkpoint.saved_steps(run_dir)
    latest = checkpoint.latest_step(run_dir) if steps else None
    if latest is None:
        raise RolloutError(
            f"{run_dir} has no checkpoint in {checkpoint.CHECKPOINT_DIR}/: the run stopped before its first save; "
            "resume it (scripts/train.py --resume) until it saves, or rollout another run"
        )
    if step is not None and step not in steps:
        raise RolloutError(f"{run_dir} has no checkpoint {step}; saved steps: {steps} (omit --step for the latest)")
    try:
        checkpoint.verify(run_dir, latest if step is None else step, "actor")  # every byte read back, before any work
    except checkpoint.CheckpointError as err:
        raise RolloutError(str(err)) from err
    metrics = run_dir / METRICS_FILE
    return SourceSpec(
        kind="run",
        path=run_dir,
        robot=_robot(saved.get("robot"), where),
        env_config=_env_config(saved.get("env"), where),
        eval_seed=int(train.get("eval_seed", _default_eval_seed())),
        hidden=tuple(int(h) for h in train.get("hidden", (256, 256))),
        info={
            "run_id": saved.get("run_id"),
            "checkpoint_step": int(latest if step is None else step),
            "algo": train.get("algo"),
            "task": train.get("task"),
            "trained_backend": train.get("backend"),
        },
        metrics_path=metrics if metrics.is_file() else None,
    )


def read_actor_metadata(path: Path) -> dict:
    """The metadata inside an exported ``actor.pt`` (:func:`ddpg_jax.runs.policy.read_actor_metadata`), read
    without torch; :class:`RolloutError` where it cannot be."""
    try:
        return policy.read_actor_metadata(path)
    except policy.ActorFileError as err:
        raise RolloutError(str(err)) from err


def _actor_spec(path: Path, step: int | None) -> SourceSpec:
    if step is not None:
        raise RolloutError(f"step={step}: an exported actor holds one checkpoint; --step is for run directories (drop it)")
    meta = read_actor_metadata(path)
    if meta.get("format") != ACTOR_FORMAT:
        raise RolloutError(f"{path}: metadata format {meta.get('format')!r}, expected {ACTOR_FORMAT!r}; re-export with scripts/export.py")
    layout = [(r.get("name"), r.get("size"), r.get("scale")) for r in (meta.get("observation") or {}).get("layout", [])]
    expected = [(name, size, scale) for name, size, scale, _ in task.OBS_LAYOUT]
    if len(layout) != len(expected) or any(
        a[:2] != b[:2] or not math.isclose(a[2] or 0.0, b[2], rel_tol=1e-12) for a, b in zip(layout, expected)
    ):
        raise RolloutError(
            f"{path}: its observation layout {layout} differs from this version's {expected}; roll it out with the version that exported it"
        )
    run = meta.get("run") or {}
    train = run.get("train_config") or {}
    where = f"{path} (metadata)"
    return SourceSpec(
        kind="torchscript",
        path=path,
        robot=_robot((meta.get("robot") or {}).get("table"), where),
        env_config=_env_config(meta.get("env_config"), where),
        eval_seed=int(train.get("eval_seed", _default_eval_seed())),
        hidden=tuple(int(h) for h in (meta.get("network") or {}).get("hidden", ())),
        info={
            "run_id": run.get("run_id"),
            "checkpoint_step": run.get("checkpoint_step"),
            "algo": run.get("algo"),
            "task": run.get("task"),
            "trained_backend": run.get("backend"),
            "exported_utc": meta.get("exported_utc"),
        },
        metrics_path=None,
    )


def inspect_source(source: str | Path, step: int | None = None) -> SourceSpec:
    """Check a run directory or an exported ``actor.pt`` without loading the policy.

    Raises :class:`RolloutError` (not there, not a run / actor, no checkpoint, unknown step,
    unusable robot or task config) with a message saying what to pass instead.
    """
    path = Path(source)
    if not path.exists():
        raise RolloutError(
            f"{path} does not exist: pass a training run directory (the --out of scripts/train.py) or an exported actor.pt (scripts/export.py)"
        )
    if path.is_dir():
        return _run_spec(path, step)
    if path.suffix == ".pt2":
        raise RolloutError(
            f"{path}: the rollout reads the TorchScript actor; pass {path.with_suffix('.pt')} (written beside it by scripts/export.py)"
        )
    if path.suffix != ".pt":
        raise RolloutError(f"{path} is neither a run directory nor an exported actor (*.pt)")
    return _actor_spec(path, step)


def load_source(source: str | Path | SourceSpec, step: int | None = None, params=None) -> PolicySource:
    """Load the frozen policy of a run directory (its checkpoint, or ``params`` when given) or an actor.pt."""
    spec = source if isinstance(source, SourceSpec) else inspect_source(source, step)
    if spec.kind == "torchscript":
        try:
            return PolicySource(spec, policy.torchscript_policy(spec.path))
        except ImportError as err:
            raise RolloutError(
                f'rolling out {spec.path} needs PyTorch ({err}): pip install ".[export]" in a clone, or pip install "ddpg_jax[export]"'
            ) from err
        except Exception as err:  # noqa: BLE001 (torch raises many types for a damaged archive)
            raise RolloutError(
                f"{spec.path} could not be loaded ({one_line(f'{type(err).__name__}: {err}', 200)}); re-export it with scripts/export.py"
            ) from err
    if params is None:
        try:
            params, _, loaded = load_actor_params(spec.path, spec.info["checkpoint_step"])
        except checkpoint.CheckpointError as err:
            raise RolloutError(f"{err}; re-train or resume the run, or rollout another checkpoint (--step)") from err
        spec = dataclasses.replace(spec, info={**spec.info, "checkpoint_step": int(loaded)})
    else:
        spec = dataclasses.replace(spec, info={**spec.info, "checkpoint_step": "in memory"})
    return PolicySource(spec, policy.batch_policy(params, spec.hidden))


# ------------------------------------------------------------------------------------------------
# The rollout
# ------------------------------------------------------------------------------------------------


rollout_env_config = task.eval_env_config
"""The evaluation semantics: the same task with a fixed horizon and no early stop."""


def start_goal_pairs(robot: Robot, env_config: task.ReachConfig, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(start_q, goal_q), each (episodes, 6) float64: :func:`ddpg_jax.evaluate.evaluation.eval_set`'s pairs.

    Drawn by the kinematic twin's sampling rule, which is the run's evaluation's (:func:`ddpg_jax.evaluate.evaluation.make_evaluator`).
    """
    _, q0, goal_q = evaluation.eval_set(evaluation.pair_probe(robot, env_config), episodes, seed)
    return np.asarray(q0, np.float64), np.asarray(goal_q, np.float64)


def rollout(
    robot: Robot,
    env_config: task.ReachConfig,
    policy: Callable[[np.ndarray], np.ndarray],
    start_q,
    goal_q,
    seed: int = 0,
    on_step: Callable[[int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Rollout ``policy`` from each (start_q[i], goal_q[i]) on C MuJoCo; returns the :data:`NPZ_KEYS` arrays.

    ``policy(obs (E, 24) float32) -> actions (E, 6)`` is called once per control step for all
    episodes (lockstep, as ``evaluation.evaluate_cpu``); actions are clipped to [-1, 1]. Env
    ``i`` draws anything random (a moving goal's path, a payload) from ``default_rng((seed, i))``.
    ``on_step(t, T)`` is called after every control step. Everything but ``meta``.
    """
    cfg = rollout_env_config(env_config)
    start_q = np.asarray(start_q, np.float64)
    goal_q = np.asarray(goal_q, np.float64)
    n, horizon = len(start_q), cfg.horizon
    envs = [CpuReachEnv(robot, cfg, seed=np.random.default_rng((seed, i))) for i in range(n)]
    obs = np.stack([env.reset_to(q, g) for env, q, g in zip(envs, start_q, goal_q)])
    rec = {
        "obs": np.zeros((n, horizon, task.OBS_SIZE), np.float32),
        "action": np.zeros((n, horizon, task.ACTION_SIZE)),
        "q": np.zeros((n, horizon, 6)),
        "qdot": np.zeros((n, horizon, 6)),
        "tcp_pos": np.zeros((n, horizon, 3)),
        "tcp_rot": np.zeros((n, horizon, 3, 3)),
        "goal_pos": np.zeros((n, horizon, 3)),
        "goal_rot": np.zeros((n, horizon, 3, 3)),
        "dist": np.zeros((n, horizon)),
        "rot_err": np.zeros((n, horizon)),
        "tcp_speed": np.zeros((n, horizon)),
        "reward": np.zeros((n, horizon)),
        "is_success": np.zeros((n, horizon), bool),
        "nonfinite": np.zeros((n, horizon), bool),
        "start_q": start_q.copy(),
        "goal_q": goal_q.copy(),
        "start_tcp_pos": np.stack([env.tcp_pos for env in envs]),
    }
    for t in range(horizon):
        rec["obs"][:, t] = obs
        actions = np.asarray(policy(obs.astype(np.float32)), np.float64)
        if actions.shape != (n, task.ACTION_SIZE):
            raise RolloutError(
                f"the policy returned actions of shape {actions.shape} for {n} observations; expected ({n}, {task.ACTION_SIZE})"
            )
        if not np.all(np.isfinite(actions)):
            bad = sorted(set(np.flatnonzero(~np.all(np.isfinite(actions), axis=1)).tolist()))
            raise RolloutError(
                f"the policy returned non-finite actions at step {t} (episodes {bad}): the checkpoint holds a diverged actor"
            )
        actions = np.clip(actions, -1.0, 1.0)
        rec["action"][:, t] = actions
        for i, env in enumerate(envs):
            obs[i], reward, _, _, info = env.step(actions[i])
            rec["q"][i, t], rec["qdot"][i, t] = env.q, env.qdot
            rec["tcp_pos"][i, t], rec["tcp_rot"][i, t] = env.tcp_pos, env.tcp_rot
            rec["goal_pos"][i, t], rec["goal_rot"][i, t] = env.goal_pos, env.goal_rot
            rec["dist"][i, t], rec["rot_err"][i, t], rec["tcp_speed"][i, t] = (info["dist"], info["rot_err"], info["tcp_speed"])
            rec["reward"][i, t], rec["is_success"][i, t], rec["nonfinite"][i, t] = (reward, info["is_success"], info["nonfinite"])
        if on_step is not None:
            on_step(t + 1, horizon)
    quality = diagnostics.kinematic_quality(robot.dh, rec["q"].reshape(-1, 6))
    rec["manipulability"] = quality.manipulability.reshape(n, horizon)
    rec["cond"] = quality.cond.reshape(n, horizon)
    return rec


def evaluation_metrics(record: dict, success_radius: float) -> dict[str, np.ndarray]:
    """Per-episode evaluation metrics (task.episode_metrics) of a record, each (E,)."""
    metrics = task.episode_metrics(record["dist"], record["rot_err"], success_radius, np)
    metrics["jitter"] = np.abs(np.diff(record["action"], axis=1)).sum(axis=-1).mean(axis=-1)  # evaluation's definition
    return metrics


# ------------------------------------------------------------------------------------------------
# Analysis
# ------------------------------------------------------------------------------------------------

_SEVERITY = {diagnostics.VERDICT_NOT_CONVERGED: 3, diagnostics.VERDICT_POOR: 2, diagnostics.VERDICT_FLAWED: 1, diagnostics.VERDICT_OK: 0}


def read_metrics(path: Path) -> list[dict]:
    """The rows of a run's metrics.jsonl (unreadable lines skipped)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def analyze_rollout(record: dict, robot: Robot, config: DiagnosticsConfig) -> list[dict]:
    """:func:`diagnostics.analyze_episode` of every episode, each with its name, evaluation metrics,
    start configuration and goal (a None success radius: :meth:`DiagnosticsConfig.for_task`'s default)."""
    config = config.for_task()
    per = evaluation_metrics(record, config.success_radius)
    out = []
    for i in range(len(record["dist"])):
        ep = diagnostics.analyze_episode(
            record["action"][i], record["tcp_pos"][i], record["goal_pos"][i], record["q"][i], robot.q_min, robot.q_max,
            manipulability=record["manipulability"][i], cond=record["cond"][i], config=config,
        )  # fmt: skip
        ep["name"] = f"episode {i}"
        ep["index"] = i
        ep["evaluation"] = {k: float(v[i]) for k, v in per.items()}
        ep["start_q"] = record["start_q"][i]
        ep["goal_pos"] = record["goal_pos"][i, 0]
        out.append(ep)
    return out


def worst_first(episodes: Sequence[dict]) -> list[int]:
    """Episode indices, worst first: "did not converge", then poor, then ok; more failures and a
    larger final_err first within each."""
    return sorted(
        range(len(episodes)),
        key=lambda i: (-_SEVERITY[episodes[i]["verdict"]], -len(episodes[i]["failures"]), -episodes[i]["metrics"]["final_err"], i),
    )


def _pick(episodes: Sequence[dict], count: int | str) -> list[int]:
    order = worst_first(episodes)
    return order if count == "all" else order[: int(count)]


def plot_episode(record: dict, i: int, ep: dict, folder: Path, config: DiagnosticsConfig) -> list[Path]:
    """The four PNGs of episode ``i``: TCP path (3-D), distance, actions, manipulability."""
    config = config.for_task()
    c = ep["checks"]
    jitter = sorted(set(c["jitter"]["steps"]) | set(c["jitter"]["abrupt_steps"]))
    jumps = c["jump"]["steps"]
    label = f"episode {i}: {ep['verdict']}"
    stem = folder / f"episode_{i:03d}"
    return [
        plots.plot_tcp_path_3d(record["tcp_pos"][i], record["goal_pos"][i], sorted(set(jumps) | set(c["jitter"]["steps"])),
                               f"{stem}_path.png", title=f"TCP path ({label})"),
        plots.plot_distance(record["dist"][i], config.success_radius, f"{stem}_distance.png",
                            flagged_idx=sorted(set(jumps) | set(c["oscillation"]["crossing_steps"])), title=f"Distance to the goal ({label})"),
        plots.plot_actions(record["action"][i], f"{stem}_actions.png", jitter, threshold=c["jitter"]["threshold"], title=f"Actions ({label})"),
        plots.plot_manipulability(record["manipulability"][i], f"{stem}_manipulability.png", cond=record["cond"][i],
                                  threshold=config.singular_manipulability, flagged_idx=jumps, title=f"Manipulability ({label})"),
    ]  # fmt: skip


# ------------------------------------------------------------------------------------------------
# Outputs
# ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RolloutOutcome:
    """What a rollout wrote and found."""

    out_dir: Path
    report: dict
    """The plain report (report.json's contents)."""
    paths: dict[str, Any]
    """markdown, json, npz (Paths), plots (list of Paths), video (Path or None)."""

    @property
    def verdict(self) -> str:
        return self.report["overall"]["verdict"]


def default_out(spec: SourceSpec) -> Path:
    """``RUN_DIR/rollout`` for a run directory; for an actor.pt in a run directory
    ``RUN_DIR/rollout/<actor>/`` (one rollout folder per run), elsewhere ``<actor>_rollout/`` beside it."""
    if spec.kind == "run":
        return spec.path / RUN_ROLLOUT_DIR
    if (spec.path.parent / CONFIG_FILE).is_file():
        return spec.path.parent / RUN_ROLLOUT_DIR / spec.path.stem
    return spec.path.with_name(f"{spec.path.stem}_rollout")


def check_outputs(out: Path, config: RolloutConfig, default: bool = False) -> None:
    """Refuse (:class:`RolloutError`) an output folder or video that cannot be written, or that
    would replace an existing report / npz / video without ``overwrite``. ``default``: ``out`` is
    :func:`default_out`'s, whose parents are made where missing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RolloutError(f"--out {out} exists and is not a folder; choose another --out")
    if not out.exists() and not out.parent.is_dir() and not default:
        raise RolloutError(f"--out {out}: its parent folder {out.parent} does not exist; create it or choose another --out")
    problem = folder_problem(out)
    if problem:
        raise RolloutError(f"--out {out}: {problem}; choose a writable --out")
    if not config.overwrite:
        existing = [p for p in (out / REPORT_MD, out / REPORT_JSON, out / NPZ_FILE) if p.exists()]
        if existing:
            raise RolloutError(
                f"{out} already holds a rollout ({', '.join(p.name for p in existing)}): pass --overwrite to replace it, "
                "or choose another --out"
            )
    if config.video is not None:
        video = Path(config.video)
        if video.is_dir():
            raise RolloutError(f"--video {video} is a folder; pass a file name ending in .mp4")
        if not video.parent.is_dir():
            raise RolloutError(f"--video {video}: folder {video.parent} does not exist; create it or choose another path")
        problem = folder_problem(video.parent)
        if problem:
            raise RolloutError(f"--video {video}: {problem}; choose a writable path")
        if video.exists() and not config.overwrite:
            raise RolloutError(f"--video {video} exists: pass --overwrite to replace it, or choose another path")


def check_video_backend() -> None:
    """Raise :class:`RolloutError` unless offscreen rendering works (:func:`ddpg_jax.evaluate.render.gl_status`)."""
    reason = render.gl_status()
    if reason is not None:
        raise RolloutError(
            f"--video: offscreen rendering is not available here ({reason}); drop --video, or run where an OpenGL "
            "backend works (e.g. MUJOCO_GL=egl with a GPU driver, or MUJOCO_GL=osmesa with OSMesa installed)"
        )


def render_rollout(robot: Robot, record: dict, episodes: Sequence[int], path: Path, fps: float) -> Path:
    """Render the given episodes back to back (each from its start at rest) with :mod:`ddpg_jax.evaluate.render`."""
    qpos = np.concatenate([np.concatenate([record["start_q"][i][None], record["q"][i]]) for i in episodes])
    goal = np.concatenate([np.concatenate([record["goal_pos"][i][:1], record["goal_pos"][i]]) for i in episodes])
    try:
        return Path(render.render_video(robot, qpos, goal, path, fps))
    except Exception as err:  # the renderer's failures (GL, encoder, disk) become one clear message
        raise RolloutError(f"--video {path}: rendering failed ({type(err).__name__}: {err}); nothing else was written") from err


def _clear_old_plots(folder: Path) -> None:
    if folder.is_dir():
        for p in list(folder.glob("episode_*.png")) + [folder / CURVES_PNG]:
            if p.is_file():
                p.unlink()


def _meta(spec: SourceSpec, config: RolloutConfig, diag: DiagnosticsConfig, seed: int) -> dict:
    env_cfg = rollout_env_config(spec.env_config)
    return {
        "source": str(spec.path),
        "source_kind": spec.kind,
        **{k: v for k, v in spec.info.items() if v is not None},
        "robot": spec.robot.name,
        "physics": "C MuJoCo (ddpg_jax.envs.cpu.CpuReachEnv)",
        "episodes": config.episodes,
        "seed": seed,
        "pairs": f"ddpg_jax.evaluation.eval_set(kinematic twin, {config.episodes}, {seed})",
        "horizon": env_cfg.horizon,
        "control_dt": env_cfg.control_dt,
        "success_radius": diag.success_radius,
        "goal_mode": env_cfg.goal_mode,
        "training_range": task.training_range(spec.robot.q_min, spec.robot.q_max, env_cfg),
    }


def rollout_and_report(
    source: str | Path,
    out: str | Path | None = None,
    config: RolloutConfig = RolloutConfig(),
    diagnostics_config: DiagnosticsConfig | None = None,
    *,
    params=None,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> RolloutOutcome:
    """Rollout, analyse and write the npz, report, plots (and video) of a run directory or actor.pt.

    Everything is checked first (source, step, thresholds, output folder, video and GL) and
    :class:`RolloutError` raised before any work. ``out`` defaults to :func:`default_out`. The
    verdicts' success radius is ``diagnostics_config.success_radius`` or, when None (the default),
    the task's (:meth:`DiagnosticsConfig.for_task`), so the report's success is the evaluation's.
    ``params``: the actor's parameters of a run directory, to roll out them instead of its
    checkpoint. ``on_progress(phase, done, total)`` reports the phases "rollout" (control steps),
    "video" (frames; before and after rendering) and "plots" (episodes).
    """
    config.validate()
    diag = diagnostics_config or DiagnosticsConfig()
    try:
        diag.validate()
    except ValueError as err:
        raise RolloutError(str(err)) from err
    spec = inspect_source(source, config.step)
    if params is not None and spec.kind != "run":
        raise RolloutError("params: in-memory actor parameters go with a run directory, not an actor.pt")
    diag = diag.for_task(spec.env_config)
    check_outputs(Path(out) if out is not None else default_out(spec), config, default=out is None)
    out = Path(out) if out is not None else default_out(spec)
    if config.video is not None:
        check_video_backend()
    seed = spec.eval_seed if config.seed is None else config.seed

    source_ = load_source(spec, params=params)
    start_q, goal_q = start_goal_pairs(source_.robot, source_.env_config, config.episodes, seed)
    step_cb = None if on_progress is None else (lambda t, total: on_progress("rollout", t, total))
    record = rollout(source_.robot, source_.env_config, source_.policy, start_q, goal_q, seed=seed, on_step=step_cb)
    episodes = analyze_rollout(record, source_.robot, diag)
    curve_rows = read_metrics(spec.metrics_path) if spec.metrics_path is not None else None
    curves = diagnostics.analyze_curves(curve_rows, diag) if curve_rows is not None else None
    meta = _meta(source_.spec, config, diag, seed)

    # Writing starts here, with the video: the step most likely to fail leaves the folder untouched.
    video = None
    if config.video is not None:
        fps = config.video_fps or 1.0 / rollout_env_config(source_.env_config).control_dt
        in_video = _pick(episodes, config.video_episodes)
        frames = len(in_video) * (record["q"].shape[1] + 1)
        if on_progress is not None:
            on_progress("video", 0, frames)
        video = render_rollout(source_.robot, record, in_video, Path(config.video), fps)
        meta["video"] = str(video)
        meta["video_episodes"] = in_video
        if on_progress is not None:
            on_progress("video", frames, frames)
    out.mkdir(parents=True, exist_ok=True)
    plots_dir = out / PLOTS_DIR
    if config.overwrite:
        _clear_old_plots(plots_dir)
    meta_json = json.dumps(
        diagnostics.to_plain({**meta, "keys": NPZ_KEYS, "env_config": dataclasses.asdict(rollout_env_config(source_.env_config))})
    )
    np.savez_compressed(out / NPZ_FILE, **record, meta=np.array(meta_json))
    plotted = _pick(episodes, config.plot_episodes)
    all_plots: list[Path] = []
    for k, i in enumerate(plotted):
        episodes[i]["plots"] = plot_episode(record, i, episodes[i], plots_dir, diag)
        all_plots += episodes[i]["plots"]
        if on_progress is not None:
            on_progress("plots", k + 1, len(plotted))
    top_plots = []
    if curve_rows and config.plot_curves:
        top_plots.append(plots.plot_training_curves(curve_rows, plots_dir / CURVES_PNG, title=f"Training curves ({spec.path.name})"))
    elif curve_rows and (spec.path / PLOTS_DIR / CURVES_PNG).is_file():
        top_plots.append(spec.path / PLOTS_DIR / CURVES_PNG)
    result = {
        "rollout": meta,
        "evaluation": evaluation.summarize(evaluation_metrics(record, diag.success_radius)),
        "episodes": episodes,
        "curves": curves,
        "overall": diagnostics.summarize(episodes, curves, diag),
        "plots": top_plots,
        "diagnostics_config": dataclasses.asdict(diag),
        "npz": str(out / NPZ_FILE),
        "npz_keys": NPZ_KEYS,
    }
    paths = diagnostics.write_report(result, out)
    report = json.loads(paths["json"].read_text())
    return RolloutOutcome(
        out_dir=out, report=report, paths={**paths, "npz": out / NPZ_FILE, "plots": all_plots + top_plots, "video": video}
    )


def diagnose_run(
    run_dir: str | Path,
    *,
    params=None,
    episodes: int = 8,
    plot_episodes: int | Literal["all"] = 4,
    diagnostics_config: DiagnosticsConfig | None = None,
) -> RolloutOutcome:
    """End-of-training rollout of a run into ``RUN_DIR/rollout/`` (replacing an older rollout there).

    For ``ddpg_jax.training.loop.train`` after the final evaluation: ``params`` (the in-memory plain actor,
    ``trainer.plain_actor(state)``, one run's) skips reading the checkpoint back; the pairs are the run's
    ``eval_seed``'s. The report links the run's own ``plots/training_curves.png`` instead of
    drawing it again. Raises :class:`RolloutError` on a run directory that cannot be rolled out.
    """
    config = RolloutConfig(episodes=episodes, plot_episodes=plot_episodes, plot_curves=False, overwrite=True)
    return rollout_and_report(run_dir, None, config, diagnostics_config, params=params)


def load_npz(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of a rollout.npz."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "meta"}
        meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
    return arrays, meta


__all__ = [
    "NPZ_KEYS",
    "DiagnosticsConfig",
    "PolicySource",
    "RolloutConfig",
    "RolloutError",
    "RolloutOutcome",
    "SourceSpec",
    "analyze_rollout",
    "diagnose_run",
    "inspect_source",
    "load_npz",
    "load_source",
    "rollout",
    "rollout_and_report",
    "start_goal_pairs",
]
