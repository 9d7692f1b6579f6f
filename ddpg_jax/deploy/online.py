"""Online fine-tuning beside the real-time loop: a learner thread fed through a queue.

The document's design (its section 4): learning must not stall the control loop, so it runs in
another thread fed through a thread-safe queue. Here

* the control thread calls :meth:`OnlineLearner.put` once per cycle with (observation, executed
  action, TCP speed, goal number): a ``queue.SimpleQueue.put``, which never blocks; it reads
  :attr:`OnlineLearner.published` (one attribute read) at the start of each cycle and swaps the
  new weights in when the version changed. Nothing in the control thread ever waits for the learner.
* the learner thread drains the queue, pairs consecutive entries into transitions labelled with
  the trained task's reward, termination and truncation rules (:class:`TransitionLabeler`, the
  rules of :mod:`ddpg_jax.envs.task`, as ``CpuReachEnv.step`` applies them), stores them in a host
  replay ring, and runs ``updates_per_call`` DDPG/TD3 updates of :class:`ddpg_jax.learn.learner.Learner`
  per jitted call (one ``lax.scan``; XLA runs without the GIL), at most ``updates_per_transition``
  updates per received transition. After each call it publishes the new actor weights as a new
  immutable :class:`PublishedWeights` object: the assignment of one attribute, so the control
  thread sees either the old or the new weights, never a mix.
* :meth:`OnlineLearner.save` writes the fine-tuned run as a new run directory (``config.json`` with
  a new run id and where it came from, a checkpoint of the whole ``TrainingState`` with the
  fine-tuned learner state, ``online.json``), which ``ddpg_jax.runs.rundir.load_policy``,
  ``ddpg_jax.deploy.export.export_run`` and ``scripts/train.py --resume`` read like any run.

The learner starts from the run directory's checkpoint (actor, critic, targets, optimiser states:
a training run, not only an exported actor, since learning needs the critic and the optimiser).
Online transitions go to a fresh replay ring (the run's own buffer is kept unchanged in the saved
state). Everything is checked, and the update compiled, in :meth:`OnlineLearner.prepare`, before
the paced loop starts.

Episodes: a goal of the real-time sequence is one episode, as in training. A transition into a
successful state is terminal and the rest of that goal's transitions are dropped (training would
have ended the episode there); every ``horizon`` transitions of one goal are a time-limit
truncation (bootstrapped with the default time-out penalty 0); a transition across a goal change
has no next observation of its own goal and is dropped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import threading
import time
import uuid
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ddpg_jax.core import checks, utils
from ddpg_jax.core.utils import folder_problem
from ddpg_jax.envs import task
from ddpg_jax.learn.returns import n_step_return
from ddpg_jax.learn.trainer import Trainer
from ddpg_jax.model.robot import robot_from_table
from ddpg_jax.runs import checkpoint
from ddpg_jax.runs.rundir import CONFIG_FILE, RunDirError, read_run_config, train_config

ONLINE_FILE = "online.json"


class OnlineError(utils.FieldError):
    """Online learning cannot be done as asked; the message says what is wrong and how to fix it.

    Errors of an :class:`OnlineConfig` field carry ``field``, ``value`` and ``allowed``."""


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Online fine-tuning settings (the networks, optimisers, gamma and tau are the run's)."""

    batch_size: int = 256
    """Minibatch of each update (smaller than a GPU run's: an update's cost on a CPU grows with the batch)."""
    updates_per_call: int = 4
    """Updates per jitted call (one ``lax.scan``); weights are published after each call."""
    updates_per_transition: float = 1.0
    """At most this many updates per received transition (caps the learner's CPU use)."""
    start_after: int = 0
    """Transitions stored before the first update (0 = ``batch_size``)."""
    buffer_size: int = 100_000
    """Capacity of the online replay ring [transitions]."""
    noise_std: float | None = None
    """Std of the Gaussian exploration noise the control thread adds to actions (None = the run's
    ``noise_end``; 0 = none)."""
    seed: int = 0
    """Seed of the replay sampling and the update's randomness."""

    def validate(self) -> "OnlineConfig":
        counts = [
            (name, checks.is_int(getattr(self, name)) and getattr(self, name) > 0, "a positive integer")
            for name in ("batch_size", "updates_per_call", "buffer_size")
        ]
        return checks.check(
            self,
            [
                *counts,
                ("start_after", checks.is_int(self.start_after) and self.start_after >= 0, "an integer >= 0 (0 = batch size)"),
                (
                    "updates_per_transition",
                    isinstance(self.updates_per_transition, (int, float))
                    and math.isfinite(self.updates_per_transition)
                    and self.updates_per_transition > 0,
                    "a positive number",
                ),
                (
                    "noise_std",
                    lambda: self.noise_std is None or (math.isfinite(self.noise_std) and 0 <= self.noise_std <= 1),
                    "in [0, 1] (actions are in [-1, 1])",
                ),
                ("batch_size", lambda: self.batch_size <= self.buffer_size, f"at most the online buffer size ({self.buffer_size})"),
                ("seed", checks.is_int(self.seed), "an integer"),
            ],
            checks.ATTRIBUTE,
            OnlineError,
        )


@dataclasses.dataclass(frozen=True)
class PublishedWeights:
    """One immutable publication of the actor: ``layers`` are (weight (out, in), bias (out,)) float32."""

    version: int
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    updates: int
    transitions: int
    wall_s: float


def actor_layers_numpy(params) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Flax actor params ``{"Dense_i": {"kernel" (in, out), "bias"}}`` as torch-layout numpy layers
    (weight (out, in) C-contiguous float32, bias float32), input to output."""
    names = sorted(params, key=lambda k: int(k.split("_")[-1]))
    return tuple(
        (np.ascontiguousarray(np.asarray(params[n]["kernel"], np.float32).T), np.array(params[n]["bias"], np.float32, copy=True))
        for n in names
    )


# ------------------------------------------------------------------------------------------------
# Transitions
# ------------------------------------------------------------------------------------------------


class TransitionLabeler:
    """Pairs the control thread's per-cycle entries into labelled transitions with the task's rules.

    ``feed(obs_k, action_k, tcp_speed_k, segment_k)`` returns the transition ending at this entry,
    ``(obs_{k-1}, action_{k-1}, reward, obs_k, terminated)``, or None (first entry, a goal change,
    or after the episode's terminal transition). The reward is :func:`task.reward_terms` of the
    state reached (distance and rotation error read from ``obs_k``, joint angles from its ``q`` part),
    the action and the previous action (``obs_{k-1}``'s ``prev_action``), times ``reward_scale``.
    """

    def __init__(self, env_config: task.ReachConfig, q_min, q_max, reach: float, reward_scale: float = 1.0):
        self.config = env_config
        self.q_min, self.q_max = np.asarray(q_min, np.float64), np.asarray(q_max, np.float64)
        self.reach = float(reach)
        self.reward_scale = float(reward_scale)
        self._q, self._q_scale = task.obs_slice("q")
        self._pos, self._pos_scale = task.obs_slice("tcp_pos_error")
        self._rot, self._rot_scale = task.obs_slice("tcp_rot_error")
        self._pa, self._pa_scale = task.obs_slice("prev_action")
        self._prev = None
        self._t = 0
        self._reached = False
        self._over = False
        self.dropped = 0
        """Entries that ended no transition (goal changes, after a terminal step)."""
        self.successes = 0
        self.terminal = 0
        self.truncated = 0

    def feed(self, obs: np.ndarray, action: np.ndarray, tcp_speed: float, segment: int):
        out = None
        prev = self._prev
        if prev is not None:
            if prev[3] == segment and not self._over:
                out = self._label(prev[0], prev[1], obs, tcp_speed)
            else:
                self.dropped += 1
            if prev[3] != segment:
                self._t, self._reached, self._over = 0, False, False
        self._prev = (obs, action, tcp_speed, segment)
        return out

    def _label(self, obs0, action0, obs1, tcp_speed1):
        cfg = self.config
        t = self._t + 1
        dist = float(np.linalg.norm(obs1[self._pos].astype(np.float64) / self._pos_scale))
        rot_err = float(np.linalg.norm(obs1[self._rot].astype(np.float64) / self._rot_scale))
        q1 = obs1[self._q].astype(np.float64) / self._q_scale
        prev_action = obs0[self._pa] / np.float32(self._pa_scale)
        success = bool(task.is_success(dist, rot_err, tcp_speed1, cfg, np))
        first = success and not self._reached
        terminated, truncated, timeout_fail = task.outcome(np.bool_(success or self._reached), t, cfg, np)
        terms = task.reward_terms(
            dist,
            rot_err,
            action0,
            prev_action,
            q1,
            self.q_min,
            self.q_max,
            self.reach,
            float(first),
            float(timeout_fail),
            tcp_speed1,
            cfg,
            np,
        )
        reward = float(sum(float(v) for v in terms.values())) * self.reward_scale
        self._reached = self._reached or success
        self._t = t
        self.successes += int(first)
        if terminated:
            self._over = True
            self.terminal += 1
        elif truncated:  # a new episode starts at this state
            self._t, self._reached = 0, False
            self.truncated += 1
        return obs0, action0, reward, obs1, float(bool(terminated))


class HostReplay:
    """A circular replay of single transitions in numpy (host) arrays, sampled as n-step windows.

    A stored transition *continues* the one before it when its observation is that one's next
    observation and that one was not terminal (goal changes and episode ends break the chain);
    :meth:`sample` sums rewards over up to ``n`` consecutive transitions of one chain, as the
    training run's replay does (``ddpg_jax.learn.returns.n_step_return``, shared with ``ddpg_jax.learn.buffer.sample_n_step``), and
    never crosses the cursor.
    """

    def __init__(self, capacity: int, obs_size: int = task.OBS_SIZE, action_size: int = task.ACTION_SIZE):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_size), np.float32)
        self.action = np.zeros((capacity, action_size), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_size), np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.continues = np.zeros(capacity, bool)
        self.cursor = 0
        self.size = 0

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        i = self.cursor
        prev = (i - 1) % self.capacity
        self.continues[i] = self.size > 0 and not self.terminated[prev] and np.array_equal(self.next_obs[prev], obs)
        self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.terminated[i] = (obs, action, reward, next_obs, terminated)
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, calls: int, batch: int, n: int = 1, gamma: float = 0.99) -> dict[str, np.ndarray]:
        """(calls, batch, ...) n-step transitions, starts uniform with replacement; ``discount`` =
        gamma^m (1 - terminated) of the m rewards summed (the learner's TD target uses it)."""
        oldest = (self.cursor - self.size) % self.capacity
        start = (oldest + rng.integers(0, self.size, (calls, batch))) % self.capacity
        offsets = np.arange(n)
        idx = (start[..., None] + offsets) % self.capacity  # (calls, batch, n)
        # Step j > 0 counts while every step up to it continues its predecessor and is stored.
        stored = ((start - oldest) % self.capacity)[..., None] + offsets < self.size
        cut = ~(self.continues[idx[..., 1:]] & stored[..., 1:])
        reward, last_col, terminated, discount = n_step_return(self.reward[idx], self.terminated[idx], cut, gamma, np)
        last = np.take_along_axis(idx, last_col, axis=-1)[..., 0]
        return {
            "obs": self.obs[start],
            "action": self.action[start],
            "reward": reward,
            "next_obs": self.next_obs[last],
            "next_obs1": self.next_obs[start],
            "terminated": terminated,
            "discount": discount,
        }

    def batch_spec(self, calls: int, batch: int) -> dict:
        """Shapes and dtypes of :meth:`sample`'s output, for compiling an update ahead of time."""

        rows = {
            "obs": self.obs,
            "action": self.action,
            "reward": self.reward,
            "next_obs": self.next_obs,
            "next_obs1": self.next_obs,
            "terminated": self.terminated,
            "discount": self.reward,
        }
        return {name: jax.ShapeDtypeStruct((calls, batch, *a.shape[1:]), a.dtype) for name, a in rows.items()}


# ------------------------------------------------------------------------------------------------
# The learner
# ------------------------------------------------------------------------------------------------


def check_learn_out(out: str | os.PathLike) -> Path:
    """The fine-tuned run's folder must be new (or empty) in a writable parent; raises :class:`OnlineError`."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise OnlineError(f"--learn-out {out} exists and is not a folder; choose a new folder for the fine-tuned run")
        if any(out.iterdir()):
            raise OnlineError(f"--learn-out {out} is not empty; choose a new folder for the fine-tuned run (nothing is overwritten)")
    elif not out.parent.is_dir():
        raise OnlineError(f"--learn-out {out}: its parent folder {out.parent} does not exist")

    problem = folder_problem(out)
    if problem:
        raise OnlineError(f"--learn-out {out}: {problem}; choose a writable folder")
    return out


class OnlineLearner:
    """DDPG/TD3 fine-tuning of a run directory's checkpoint in a background thread.

    ``OnlineLearner(run_dir, config, out_dir)`` checks the run and the output folder (nothing is
    loaded yet); :meth:`prepare` restores the checkpoint, compiles the update and publishes the
    starting weights (version 0); :meth:`start` / :meth:`stop` run the thread (the real-time loop
    calls both); :meth:`save` writes the fine-tuned run.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        config: OnlineConfig = OnlineConfig(),
        out_dir: str | os.PathLike | None = None,
        step: int | None = None,
    ):
        self.config = config.validate()
        self.run_dir = Path(run_dir)
        if not self.run_dir.is_dir():
            raise OnlineError(f"--learn {self.run_dir}: not a folder; pass a training run directory (the --out of scripts/train.py)")
        try:
            self.run_config = read_run_config(self.run_dir)
            self.train_config = train_config(self.run_config).resolved().validate()
            self.env_config = task.ReachConfig(**self.run_config["env"]).validate()
        except RunDirError as err:
            raise OnlineError(f"--learn {self.run_dir}: {err}") from err
        except (KeyError, TypeError, ValueError) as err:
            raise OnlineError(f"--learn {self.run_dir}/{CONFIG_FILE} cannot be used ({type(err).__name__}: {err})") from err
        if self.train_config.seeds > 1 or "group" in self.run_config:
            raise OnlineError(
                f"--learn {self.run_dir}: a run trained with --seeds keeps one stacked learner state, not one per seed; "
                "fine-tuning needs a run of one seed (scripts/train.py without --seeds)"
            )
        latest = checkpoint.latest_step(self.run_dir)
        if latest is None:
            raise OnlineError(f"--learn {self.run_dir} has no checkpoint: resume the run (scripts/train.py --resume) until it saves one")
        self.step = latest if step is None else int(step)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.out_dir = check_learn_out(out_dir if out_dir is not None else self.run_dir.parent / f"{self.run_dir.name}-online-{stamp}")
        self.noise_std = float(self.train_config.noise_end if config.noise_std is None else config.noise_std)
        self.published: PublishedWeights | None = None
        """The latest actor weights; replaced (never mutated) by the learner thread."""
        self.error: BaseException | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self.thread_id: int | None = None
        """OS thread id of the learner's Python thread (the one that takes the GIL), once started."""
        self._prepared = False
        self.received = 0
        self.stored = 0
        self.updates = 0
        self.calls = 0
        self.metrics_history: list[dict] = []
        self._call_s: list[float] = []
        self._busy_s = 0.0
        self._t_start = None
        self._t_stop = None

    # ---------------------------------------------------------------- set-up (before the loop)
    def prepare(self) -> "OnlineLearner":
        """Restore the checkpoint, compile the update (ahead of time) and publish version 0."""

        t0 = time.perf_counter()
        trainer = Trainer(self.train_config)
        self.learner = trainer.learner
        abstract = jax.eval_shape(trainer.init)
        try:
            state, step = checkpoint.restore(self.run_dir, "state", abstract, self.step, require_buffer=False)  # its own replay
        except checkpoint.CheckpointError as err:
            raise OnlineError(f"--learn {self.run_dir}: {err}") from err
        self._train_state, self.step = state, int(step)
        # Fine-tuning starts from the policy the run deployed (and exported): its averaged actor
        # where it kept one (--policy-ema), so version 0 is the exported actor.
        self.state = state.learner if state.policy is None else state.learner.replace(actor=state.policy)
        self.start_updates = int(jax.device_get(self.state.updates))
        robot = robot_from_table(dict(self.run_config["robot"]))
        self.labeler = TransitionLabeler(
            self.env_config, robot.q_min, robot.q_max, float(abs(robot.dh.a).sum() + abs(robot.dh.d).sum()), self.train_config.reward_scale
        )
        self.replay = HostReplay(self.config.buffer_size)
        self._rng = np.random.default_rng(self.config.seed)
        self.restore_s = time.perf_counter() - t0

        cfg = self.config
        k, b = cfg.updates_per_call, cfg.batch_size
        base_key = jax.random.PRNGKey(cfg.seed)
        learner = self.learner

        def updates(learner_state, batches, call):
            keys = jax.random.split(jax.random.fold_in(base_key, call), k)

            def body(s, xs):
                batch, key = xs
                return learner.update(s, batch, key)

            new, metrics = jax.lax.scan(body, learner_state, (batches, keys))
            return new, {name: jnp.nanmean(v) for name, v in metrics.items()}

        spec = self.replay.batch_spec(k, b)
        t1 = time.perf_counter()
        self._update = jax.jit(updates).lower(self.state, spec, np.int32(0)).compile()
        # The first execution allocates and initialises more than later ones: do it now (result discarded).
        zeros = {name: np.zeros(s.shape, np.float32) for name, s in spec.items()}
        jax.block_until_ready(self._update(self.state, zeros, np.int32(0)))
        self.compile_s = time.perf_counter() - t1
        self._publish()
        self._prepared = True
        return self

    def check_compatible(self, actor, arm) -> None:
        """The exported actor must come from this run and its observation be the task's."""
        if not self._prepared:
            raise OnlineError("OnlineLearner.prepare() must run before the loop (it compiles the update)")
        meta = actor.metadata
        run_id = meta.get("run", {}).get("run_id")
        if run_id != self.run_config.get("run_id"):
            raise OnlineError(
                f"the actor {actor.path} was exported from run {run_id!r}, but --learn {self.run_dir} is run "
                f"{self.run_config.get('run_id')!r}: pass the run the actor came from (or export this run)"
            )
        layout = [(r["name"], r["size"], r["scale"]) for r in meta["observation"]["layout"]]
        if layout != [(n, s, sc) for n, s, sc, _ in task.OBS_LAYOUT]:
            raise OnlineError("the actor's observation layout is not this version's task layout: re-export the run")
        if dict(meta["env_config"]) != dataclasses.asdict(self.env_config):
            raise OnlineError("the actor's env_config differs from the run's config.json 'env': re-export the run")
        shapes = [tuple(w.shape) for w, _ in actor.linears]
        mine = [tuple(w.shape) for w, _ in self.published.layers]
        if shapes != mine:
            raise OnlineError(f"the actor's layers {shapes} differ from the run's networks {mine}: re-export the run")

    def _publish(self) -> None:
        layers = actor_layers_numpy(jax.device_get(self.learner.plain_actor_params(self.state.actor)))
        version = 0 if self.published is None else self.published.version + 1
        wall = 0.0 if self._t_start is None else time.perf_counter() - self._t_start
        self.published = PublishedWeights(version, layers, self.updates, self.stored, wall)

    # ---------------------------------------------------------------- the control thread's side
    def put(self, obs: np.ndarray, action: np.ndarray, tcp_speed: float, segment: int) -> None:
        """Queue one cycle's entry (never blocks). ``obs`` must not be reused by the caller."""
        self._queue.put((obs, action, tcp_speed, segment))

    def live(self) -> dict:
        """A few figures for a live status line (cheap, lock-free reads)."""
        pub = self.published
        return {"learn_transitions": self.stored, "learn_updates": self.updates, "learn_version": pub.version if pub else None}

    # ---------------------------------------------------------------- the thread
    def start(self) -> None:
        if not self._prepared:
            raise OnlineError("OnlineLearner.prepare() must run before start()")
        if self._thread is not None:
            raise OnlineError("the online learner was already started")
        self._t_start = time.perf_counter()
        self._thread = threading.Thread(target=self._loop, name="ddpg_jax-online-learner", daemon=True)
        self._thread.start()
        self._started.wait(10.0)

    def stop(self, timeout: float = 60.0) -> None:
        """Stop the thread after its current call and process what is still queued (no more updates)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise OnlineError(f"the learner thread did not stop within {timeout} s")
        self._drain(block=False)
        self._t_stop = time.perf_counter()

    def _drain(self, block: bool) -> int:
        got = 0
        try:
            item = self._queue.get(timeout=0.02) if block else self._queue.get_nowait()
            while True:
                got += 1
                self.received += 1
                tr = self.labeler.feed(*item)
                if tr is not None:
                    self.replay.add(*tr)
                    self.stored += 1
                item = self._queue.get_nowait()
        except queue.Empty:
            pass
        return got

    def _loop(self) -> None:
        cfg = self.config
        start_after = cfg.start_after or cfg.batch_size
        self.thread_id = threading.get_native_id()
        self._started.set()
        try:
            while not self._stop.is_set():
                self._drain(block=True)
                allowed = int(self.received * cfg.updates_per_transition) - self.updates
                if self.replay.size < start_after or allowed < cfg.updates_per_call:
                    continue
                t0 = time.perf_counter()
                batches = self.replay.sample(
                    self._rng, cfg.updates_per_call, cfg.batch_size, self.train_config.n_step, self.train_config.learner.gamma
                )
                self.state, metrics = self._update(self.state, batches, np.int32(self.calls))
                self.updates += cfg.updates_per_call
                self.calls += 1
                self._publish()  # device_get waits for the call: the weights are the new ones
                dt = time.perf_counter() - t0
                self._busy_s += dt
                self._call_s.append(dt)
                if self.calls % 10 == 1:
                    row = {k: float(v) for k, v in jax.device_get(metrics).items()}
                    row.update(updates=self.updates, transitions=self.stored, wall_s=time.perf_counter() - self._t_start)
                    self.metrics_history.append(row)
        except BaseException as err:  # noqa: BLE001 - reported by stats() and the runner; the control loop goes on
            self.error = err

    # ---------------------------------------------------------------- results
    def stats(self) -> dict:
        wall = ((self._t_stop or time.perf_counter()) - self._t_start) if self._t_start else 0.0
        call_ms = np.asarray(self._call_s) * 1e3
        lab = getattr(self, "labeler", None)
        return {
            "run_dir": str(self.run_dir),
            "run_id": self.run_config.get("run_id"),
            "checkpoint_step": self.step,
            "config": dataclasses.asdict(self.config),
            "noise_std": self.noise_std,
            "restore_s": getattr(self, "restore_s", None),
            "compile_s": getattr(self, "compile_s", None),
            "transitions_received": self.received,
            "transitions_stored": self.stored,
            "entries_dropped": lab.dropped if lab else 0,
            "successes": lab.successes if lab else 0,
            "terminal": lab.terminal if lab else 0,
            "truncated": lab.truncated if lab else 0,
            "queue_left": self._queue.qsize(),
            "updates": self.updates,
            "calls": self.calls,
            "published_version": self.published.version if self.published else None,
            "update_call_ms_p50": float(np.percentile(call_ms, 50)) if call_ms.size else None,
            "update_call_ms_max": float(call_ms.max()) if call_ms.size else None,
            "learner_busy_fraction": self._busy_s / wall if wall else None,
            "last_metrics": self.metrics_history[-1] if self.metrics_history else None,
            "error": f"{type(self.error).__name__}: {self.error}" if self.error else None,
        }

    def save(self) -> Path:
        """Write the fine-tuned run to :attr:`out_dir` (checkpoint first, then config.json and online.json)."""

        if self._thread is not None and self._thread.is_alive():
            raise OnlineError("stop() the learner before save()")
        out = check_learn_out(self.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        state = self._train_state.replace(learner=self.state)
        if state.policy is not None:  # the fine-tuned run deploys the fine-tuned actor
            state = state.replace(policy=self.state.actor)
        checkpoint.save(out, self.step, state, self.learner.plain_actor_params(state.learner.actor))
        stats = self.stats()
        meta = dict(self.run_config)
        meta.update(
            run_id=uuid.uuid4().hex[:12],
            created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            finetune={
                "from_run_dir": str(self.run_dir),
                "from_run_id": self.run_config.get("run_id"),
                "from_step": self.step,
                "online_transitions": self.stored,
                "online_updates": self.updates,
                "learner_updates_total": int(jax.device_get(self.state.updates)),
                "config": dataclasses.asdict(self.config),
                "noise_std": self.noise_std,
                "published_version": stats["published_version"],
                "note": "checkpoint step = the source run's (training chunks); online updates are counted here",
            },
        )
        (out / CONFIG_FILE).write_text(json.dumps(utils.json_safe(meta), indent=2))
        (out / ONLINE_FILE).write_text(json.dumps(utils.json_safe({**stats, "metrics": self.metrics_history}), indent=2))
        return out


__all__ = [
    "HostReplay",
    "OnlineConfig",
    "OnlineError",
    "OnlineLearner",
    "PublishedWeights",
    "TransitionLabeler",
    "actor_layers_numpy",
    "check_learn_out",
]
