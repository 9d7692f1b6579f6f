"""Evaluation with the project's semantics: deterministic policy, fixed seed, fixed horizon.

Every evaluator uses :func:`ddpg_jax.envs.task.episode_metrics` on the per-step distances, over the
same start/goal pairs (:func:`eval_set`), on MJX / the kinematic twin (jitted, batched) or on the
C MuJoCo twin (CPU, numpy). The track task adds its tracking figures (:func:`track_metrics`, over
the last ``TRACK_SCORED_STEPS`` of a ``TRACK_EVAL_HORIZON``-step episode), the pose task its
success at both tolerances (:func:`pose_metrics`).

The one builder of evaluations is :func:`make_evaluator` (a robot, a task config, a policy, the pairs'
count and seed, a backend: no trainer), over the evaluation env :func:`eval_env`; :class:`Evaluators`
keeps the jitted ones of a run (and compiles one on a background thread); :func:`evaluate_policy`
scores a policy's parameters with it. The training loop, ``scripts/evaluate.py``, the export's parity
benchmark, sweeps and the other benchmarks evaluate through these.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.core import checks
from ddpg_jax.envs import task
from ddpg_jax.envs.cpu import CpuReachEnv
from ddpg_jax.envs.reach import ReachEnv
from ddpg_jax.model.robot import Robot, load_robot
from ddpg_jax.runs import policy

SUMMARY_KEYS = (
    "success_rate",
    "final_err",
    "avg_err",
    "final_rot_err",
    "first_reach_step",
    "hold_fraction",
    "jitter",
    "reached_rate",
    "left_rate",
    "near_miss_rate",
    "final_err_median",
    "final_err_p90",
    "success_1cm_rate",
)
"""The figures of :func:`summarize` that tables print (``scripts/evaluate.py``, the quickstart notebook)."""
TRACK_SUMMARY_KEYS = ("track_rms", "track_p95", "track_success_rate", "track_rms_median")
"""The track task's figures of :func:`summarize`, printed after ``SUMMARY_KEYS`` (:func:`summary_keys`)."""
ORIENTATION_KEYS = ("final_rot_err",)
"""Figures of ``SUMMARY_KEYS`` a position-only task's table leaves out (its orientation is not asked for)."""
POSE_SUMMARY_KEYS = ("pose_success_rate", "final_err_median", "final_rot_err_median_deg")
"""The pose task's figures of :func:`summarize`, printed after ``SUMMARY_KEYS`` (:func:`summary_keys`)."""

PHYSICS = {"cpu": "C MuJoCo", "mjx": "MJX", "kinematic": "the kinematic twin (ideal servo)", "rigid": "the rigid-body twin"}
"""How tables name each backend's physics."""
TRACK_EVAL_HORIZON = 300
"""Control steps of a track evaluation episode (the training horizon stays the task's)."""
TRACK_SCORED_STEPS = 100
"""The track figures score the last this many control steps of an episode."""
TRACK_RADIUS = 0.02
"""A track episode counts as tracked when its RMS distance over the scored steps is under this [m]."""
TRACK_GOAL_SPEEDS = (0.05, 0.1, 0.2)
"""Goal speeds [m/s] at which the track figures are reported."""
RATES = {"success": "success_rate", "track_success": "track_success_rate", "pose_success": "pose_success_rate"}
"""Per-episode 0/1 figures and the name of their mean in :func:`summarize`."""


def summary_keys(env_config) -> tuple[str, ...]:
    """The figures a table prints for a task: ``SUMMARY_KEYS`` (the orientation error only for a pose
    task), then the track or pose figures."""
    extra = TRACK_SUMMARY_KEYS if env_config.goal_mode == "moving" else ()
    extra += tuple(k for k in POSE_SUMMARY_KEYS if env_config.pose_task and k not in SUMMARY_KEYS)
    return tuple(k for k in SUMMARY_KEYS if env_config.pose_task or k not in ORIENTATION_KEYS) + extra


def eval_horizon(env_config) -> int:
    """Control steps of an evaluation episode: ``TRACK_EVAL_HORIZON`` for moving goals, else the task's horizon."""
    return TRACK_EVAL_HORIZON if env_config.goal_mode == "moving" else env_config.horizon


def _horizon(horizon, env_config) -> int:
    if horizon is None:
        return eval_horizon(env_config)
    if not checks.is_int(horizon) or horizon < 1:
        raise ValueError(f"horizon={horizon!r}; allowed: an integer >= 1 (control steps per episode) or None (eval_horizon)")
    return horizon


def track_metrics(dist, xp, last: int = TRACK_SCORED_STEPS, radius: float = TRACK_RADIUS) -> dict:
    """Per-episode tracking figures of the distances ``dist`` (..., T) over their last ``last``
    steps (all of them when T < last): ``track_rms``, ``track_p95`` (95th percentile) and
    ``track_success`` (1 where the RMS is under ``radius``)."""
    if not checks.is_int(last) or last < 1:
        raise ValueError(f"last={last!r}; allowed: an integer >= 1 (scored control steps)")
    scored = dist[..., -last:]
    rms = xp.sqrt(xp.mean(scored**2, axis=-1))
    return {"track_rms": rms, "track_p95": xp.percentile(scored, 95.0, axis=-1), "track_success": (rms < radius).astype(xp.float32)}


def pose_metrics(dist, rot_err, success_radius: float, tolerance_deg: float, xp) -> dict:
    """Per-episode pose figures at the last step of ``dist`` [m] and ``rot_err`` [rad] (..., T):
    ``pose_success`` (1 only where the distance is under ``success_radius`` and the angle under
    ``tolerance_deg``) and ``final_rot_err_deg``."""
    final_deg = rot_err[..., -1] * (180.0 / math.pi)
    ok = (dist[..., -1] < success_radius) & (final_deg < tolerance_deg)
    return {"pose_success": ok.astype(xp.float32), "final_rot_err_deg": final_deg}


def task_metrics(dist, rot_err, env_config, xp) -> dict:
    """Every per-episode figure of a task: :func:`task.episode_metrics`, plus :func:`track_metrics`
    for moving goals and :func:`pose_metrics` for the pose task."""
    metrics = task.episode_metrics(dist, rot_err, env_config.success_radius, xp)
    if env_config.goal_mode == "moving":
        metrics.update(track_metrics(dist, xp))
    if env_config.pose_task:
        metrics.update(pose_metrics(dist, rot_err, env_config.success_radius, env_config.orientation_tolerance_deg, xp))
    return metrics


def eval_set(env, num_episodes: int, seed: int):
    """(keys, q0, goal_q): ``num_episodes`` start/goal pairs drawn with the env's sampling rule."""
    keys = jax.random.split(jax.random.PRNGKey(seed), num_episodes)
    q0, goal_q = jax.jit(jax.vmap(env.sample_start_goal))(keys)
    return keys, q0, goal_q


def eval_goal_paths(env, keys, goal_q):
    """(path_end, path_side) (N, 6): the moving goals' loops that ``env.reset_to(keys, q0, goal_q)``
    draws, for :func:`evaluate_cpu` to run the JAX evaluator's episodes."""
    return jax.jit(jax.vmap(env.goal_path))(keys, goal_q)


FINE_RADIUS = 0.01
"""``success_1cm_rate`` in :func:`summarize`: the fraction of episodes that end within this distance [m]."""
NEAR_MISS_RADIUS = 0.05
"""A miss that ends within this distance of the goal [m] counts as a near miss in :func:`summarize`."""


def summarize(per_episode: dict) -> dict:
    """Means over episodes of the per-episode metrics (``success``, ``track_success`` and
    ``pose_success`` become ``*_rate``, see ``RATES``), and where the misses lie: ``reached_rate``
    (ever within the success radius), ``left_rate`` (reached it, outside at the end),
    ``near_miss_rate`` (a miss that ends within ``NEAR_MISS_RADIUS``) and the median and 90th
    percentile of ``final_err``; with track figures the median ``track_rms``, with pose figures
    the median ``final_rot_err_deg``."""
    out = {k: float(np.mean(np.asarray(v))) for k, v in per_episode.items() if k not in RATES}
    for k, rate in RATES.items():
        if k in per_episode:
            out[rate] = float(np.mean(np.asarray(per_episode[k]) > 0))
    success = np.asarray(per_episode["success"]) > 0
    out["episodes"] = int(success.shape[0])
    if "hold_fraction" in per_episode:  # the first step inside counts as held, so > 0 <=> reached
        reached = np.asarray(per_episode["hold_fraction"]) > 0
        out["reached_rate"] = float(np.mean(reached))
        out["left_rate"] = float(np.mean(reached & ~success))
    if "final_err" in per_episode:
        final = np.asarray(per_episode["final_err"], np.float64)
        out["near_miss_rate"] = float(np.mean(~success & (final < NEAR_MISS_RADIUS)))
        out["final_err_median"] = float(np.median(final))
        out["final_err_p90"] = float(np.percentile(final, 90))
        out["success_1cm_rate"] = float(np.mean(final < FINE_RADIUS))
    if "track_rms" in per_episode:
        out["track_rms_median"] = float(np.median(np.asarray(per_episode["track_rms"], np.float64)))
    if "final_rot_err_deg" in per_episode:
        out["final_rot_err_median_deg"] = float(np.median(np.asarray(per_episode["final_rot_err_deg"], np.float64)))
    return out


def _jitter(actions, xp):
    """Mean over steps of the sum over joints of |a_t - a_{t-1}|; actions (..., T, 6)."""
    return xp.mean(xp.sum(xp.abs(xp.diff(actions, axis=-2)), axis=-1), axis=-1)


def make_jax_evaluator(env, policy: Callable, num_episodes: int, seed: int, horizon: int | None = None):
    """A jitted ``evaluate(params, weights=None) -> per-episode metrics`` (:func:`task_metrics`) on a
    JAX env (MJX or kinematic); ``weights``: task fields as ``ReachEnv.step`` takes them (a vmapped
    run's own ``action_exponent``).

    ``env`` must use the evaluation semantics (``terminate_on_success=False``, no auto-reset);
    ``policy(params, obs) -> action`` is the deterministic actor; ``horizon``: control steps per
    episode (default :func:`eval_horizon`; the env's goal keeps moving past its training horizon).
    """
    if env.config.terminate_on_success or env.autoreset:
        raise ValueError("evaluation needs an env with terminate_on_success=False and autoreset=False")
    keys, q0, goal_q = eval_set(env, num_episodes, seed)
    horizon = _horizon(horizon, env.config)

    @jax.jit
    def evaluate(params, weights=None):
        state = jax.vmap(env.reset_to)(keys, q0, goal_q)

        def body(s, _):
            action = jnp.clip(policy(params, s.obs), -1.0, 1.0)
            s = jax.vmap(lambda si, ai: env.step(si, ai, weights))(s, action)
            return s, (s.metrics["dist"], s.metrics["rot_err"], action)

        _, (dist, rot_err, actions) = jax.lax.scan(body, state, None, length=horizon)
        metrics = task_metrics(dist.T, rot_err.T, env.config, jnp)
        metrics["jitter"] = _jitter(jnp.swapaxes(actions, 0, 1), jnp)
        return metrics

    return evaluate


def evaluate_cpu(
    robot, env_config, policy_batch: Callable[[np.ndarray], np.ndarray], q0, goal_q, horizon: int | None = None, paths=None
) -> dict:
    """The same evaluation on the C MuJoCo twin: one ``CpuReachEnv`` per episode, stepped in lockstep.

    ``policy_batch(obs (N, 24)) -> actions (N, 6)`` is called once per control step for all episodes.
    ``horizon`` as :func:`make_jax_evaluator`'s; ``paths``: moving goals' (path_end, path_side)
    (N, 6) each (:func:`eval_goal_paths`), default drawn by episode i's env seeded with i.
    """
    cfg = task.eval_env_config(env_config)
    horizon = _horizon(horizon, cfg)
    q0, goal_q = np.asarray(q0, np.float64), np.asarray(goal_q, np.float64)
    envs = [CpuReachEnv(robot, cfg, seed=i) for i in range(len(q0))]
    if paths is None:
        obs = np.stack([e.reset_to(q, g) for e, q, g in zip(envs, q0, goal_q)])
    else:
        ends, sides = (np.asarray(x, np.float64) for x in paths)
        obs = np.stack([e.reset_to(q, g, path_end=pe, path_side=ps) for e, q, g, pe, ps in zip(envs, q0, goal_q, ends, sides)])
    dist = np.zeros((len(envs), horizon))
    rot = np.zeros_like(dist)
    actions = np.zeros((len(envs), horizon, task.ACTION_SIZE))
    for t in range(horizon):
        act = np.clip(np.asarray(policy_batch(obs.astype(np.float32)), np.float64), -1.0, 1.0)
        actions[:, t] = act
        for i, env in enumerate(envs):
            obs[i], _, _, _, info = env.step(act[i])
            dist[i, t], rot[i, t] = info["dist"], info["rot_err"]
    metrics = task_metrics(dist, rot, cfg, np)
    metrics["jitter"] = _jitter(actions, np)
    return metrics


JAX_BACKENDS = ("mjx", "kinematic", "rigid")
"""Backends whose evaluation is one jitted program (:func:`make_jax_evaluator`); ``cpu`` runs C MuJoCo."""


def eval_env(robot, env_config, backend: str) -> ReachEnv:
    """The evaluation env of a JAX backend: the task with the evaluation semantics
    (:func:`ddpg_jax.envs.task.eval_env_config`), no auto-reset."""
    return ReachEnv(robot, task.eval_env_config(env_config), backend=backend, autoreset=False)


def pair_probe(robot, env_config):
    """The kinematic twin that draws :func:`eval_set`'s pairs (and moving goals' loops) for any
    backend's evaluation: position actions, which it alone accepts and sampling ignores."""
    cfg = dataclasses.replace(env_config, terminate_on_success=False, action_mode="position")
    return ReachEnv(robot, cfg, backend="kinematic", autoreset=False)


def make_evaluator(robot, env_config, policy: Callable, num_episodes: int, seed: int, backend: str, horizon: int | None = None):
    """The evaluator of ``policy(params, obs) -> action`` (deterministic) on :func:`eval_set`'s pairs for
    ``seed``: ``evaluate(params) -> per-episode metrics`` (:func:`task_metrics` and ``jitter``).

    ``backend`` mjx / kinematic / rigid: :func:`make_jax_evaluator` on :func:`eval_env` (jitted: it
    has ``.lower``; it also takes ``weights``); ``cpu``: the C MuJoCo twin (:func:`evaluate_cpu`) on
    the JAX evaluator's episodes, moving goals' loops included (:func:`eval_goal_paths`), numpy
    results. The one place an evaluation env and evaluator are built."""
    if backend == "cpu":
        cfg = task.eval_env_config(env_config)
        probe = pair_probe(robot, cfg)
        keys, q0, goal_q = eval_set(probe, num_episodes, seed)
        paths = jax.device_get(eval_goal_paths(probe, keys, goal_q)) if cfg.goal_mode == "moving" else None
        act = jax.jit(policy)
        q0, goal_q = np.asarray(q0), np.asarray(goal_q)

        def evaluate(params) -> dict:
            return evaluate_cpu(robot, cfg, lambda obs: np.asarray(act(params, obs)), q0, goal_q, horizon=horizon, paths=paths)

        return evaluate
    if backend in JAX_BACKENDS:
        return make_jax_evaluator(eval_env(robot, env_config, backend), policy, num_episodes, seed, horizon)
    raise ValueError(f"backend={backend!r}; allowed: mjx, kinematic, rigid, cpu")


def parts_of(config) -> tuple[Robot, task.ReachConfig, Callable]:
    """What evaluating a run of ``config`` (a ``TrainConfig``) takes, without building its trainer: the
    robot (as the trainer loads it), the training task and the plain actor's ``apply(params, obs)``
    (:func:`ddpg_jax.runs.policy.actor_apply`, the program of ``Learner.plain_policy``)."""
    return load_robot(config.robot), config.env_config(), policy.actor_apply(config.hidden)


def backend_for(trained_backend: str, backend: str | None = None) -> str:
    """Where a run's evaluation runs: ``backend`` when given; else as trained on an accelerator, and on a
    CPU-only machine the C MuJoCo twin (``"cpu"``), the physics a CPU user then runs the policy on
    (``scripts/evaluate.py`` and real time), whatever the run trained on (MJX is slow there; the
    twins are not that physics)."""
    if backend is not None:
        return backend
    return "cpu" if jax.default_backend() == "cpu" else trained_backend


class Evaluators:
    """The evaluators of one policy (:func:`make_evaluator`), one per (backend, episodes, seed), each
    built and compiled once.

    ``precompile`` compiles a JAX one on a background thread from the parameters' shapes
    (``param_shapes``: a function that returns them, called once), so a run's final evaluation
    compiles while training runs instead of after it (a GPU run: the host thread only waits for
    the device while a chunk runs).
    """

    def __init__(self, robot, env_config, policy: Callable, param_shapes: Callable[[], Any] | None = None):
        self.robot, self.env_config, self.policy = robot, env_config, policy
        self._param_shapes = param_shapes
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
        evaluate, shapes = self._build(*key), self._shapes
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ddpg_jax-eval-compile")
        self._pending[key] = pool.submit(lambda: evaluate.lower(shapes).compile())
        pool.shutdown(wait=False)

    @functools.cached_property
    def _shapes(self):
        """The parameters' shapes (traced once, whatever the number of evaluators)."""
        if self._param_shapes is None:
            raise ValueError("Evaluators.precompile needs param_shapes")
        return self._param_shapes()

    def _build(self, backend: str, num_episodes: int, seed: int):
        return make_evaluator(self.robot, self.env_config, self.policy, num_episodes, seed, backend)


def evaluate_episodes(
    robot, env_config, policy: Callable, params, num_episodes: int, seed: int, backend: str, horizon: int | None = None
) -> dict:
    """Per-episode metrics of the deterministic ``policy(params, obs)`` on :func:`eval_set`'s pairs
    for ``seed`` (:func:`make_evaluator`), on the host."""
    return _on_host(make_evaluator(robot, env_config, policy, num_episodes, seed, backend, horizon)(params), backend)


def _on_host(per_episode: dict, backend: str) -> dict:
    """A JAX evaluator's metrics copied to the host (in the pytree's key order); C MuJoCo's are there already, in theirs."""
    return per_episode if backend == "cpu" else jax.device_get(per_episode)


def evaluate_policy(
    robot,
    env_config,
    policy: Callable,
    params,
    num_episodes: int,
    seed: int,
    backend: str,
    horizon: int | None = None,
    evaluators: Evaluators | None = None,
) -> dict:
    """:func:`summarize` of :func:`evaluate_episodes`, with the backend and seed; ``evaluators`` (of
    the same robot, task and policy) keeps the evaluators of repeated calls (``horizon`` None only)."""
    if evaluators is not None and horizon is None:
        per_episode = _on_host(evaluators.get(backend, num_episodes, seed)(params), backend)
    else:
        per_episode = evaluate_episodes(robot, env_config, policy, params, num_episodes, seed, backend, horizon)
    return {**summarize(per_episode), "backend": backend, "seed": seed}
