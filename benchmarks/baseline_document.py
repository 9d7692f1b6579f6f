"""Reference baseline: the source document's own DDPG design, re-implemented faithfully.

    python benchmarks/baseline_document.py --budget-s 600            # train 10 minutes, save the curve
    python benchmarks/baseline_document.py --total-steps 300000 --tag long --eval-every 20000
    python benchmarks/baseline_document.py --total-steps 2000 --eval-every 1000 --eval-episodes 8 --final-eval-episodes 8

What the document (section 3, its hyper-parameter table and section 4's loop) describes, and what
this file therefore does, against which ``ddpg_jax`` is measured:

* one environment, stepped on the CPU: :class:`ddpg_jax.envs.cpu.CpuReachEnv` (C MuJoCo), the same
  task as the JAX env (24-value state, position increments under the PD servo, the document's
  reward ``-3 dist - 0.05 |a - a_prev|``, ``+100`` on success, ``-50`` on time-out);
* eager PyTorch networks ``Actor``: Linear(24, 256)-ReLU-Linear(256, 256)-ReLU-Linear(256, 6)-Tanh and
  ``Critic``: concat(state, action) -> 256 -> 256 -> 1 with ReLU, PyTorch's default initialisation;
* a Python ``collections.deque(maxlen=1e6)`` of ``(s, a, r, s2, float(done))`` tuples, sampled with
  ``random.sample`` and converted with ``map(np.array, zip(*batch))`` -> ``torch.FloatTensor``;
* actor lr 1e-4, critic lr 1e-3 (Adam), gamma 0.99, tau 0.005, batch 256; Gaussian exploration noise
  with std decaying linearly from 0.3 to 0.04 (the document: 0.1-0.3, below 0.05 late in training)
  over ``noise_decay_fraction`` of ``total_steps``; a critic update every 2 env steps and an actor
  update (with the soft update of both targets, as in the document's ``update``) every 4;
* the networks on the GPU when torch sees one (``--device auto``), actions read back with
  ``.cpu().numpy()`` as in the document's ``select_action``.

The only addition to the document's loop is the ``warmup_steps`` of uniform random actions that
``--preset document`` also uses (1,000 transitions), so both start learning alike. Time-outs are
terminal here (the -50 penalty makes them so, as in ``--preset document``).

It measures env transitions/s of its training loop (evaluation excluded, with a breakdown of where
the time goes) and evaluates the deterministic actor every ``--eval-every`` transitions on a small
fixed set of start/goal pairs, then at the end on ``--final-eval-episodes`` pairs: the same pairs
(:func:`ddpg_jax.evaluate.evaluation.eval_set`, seed 12345), the same C MuJoCo evaluator and metrics
(``success_rate``, ``final_err``, ``avg_err``, ``jitter``, ...) as ``ddpg_jax``'s CPU evaluation.
It stops at ``--total-steps`` transitions, after ``--budget-s`` seconds of training, or (with
``--stop-at-target``) when the evaluation reaches ``--target`` success, and saves the curve of success
against transitions and wall-clock as ``<out-dir>/baseline_document[_<tag>]-<device>.json``.

This module lives under ``benchmarks/`` as a reference; the ``ddpg_jax`` package never imports it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable

T_PROCESS = time.perf_counter()
_REPO = Path(__file__).resolve().parent.parent

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from benchmarks import _common  # noqa: E402
from benchmarks.baseline_ik import eval_pairs  # noqa: E402  (the evaluation pairs, shared with the IK baseline)

OBS_SIZE = 24
ACTION_SIZE = 6
NAME = "baseline_document"


# ------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The document baseline's settings; the defaults are the document's (and ``--preset document``'s)."""

    robot: str = "ur5e"
    """Shipped robot name or a D-H table path (.toml)."""
    task: str = "reach"
    """reach, track or pose (the registry's tasks)."""
    sample_fraction: float = 1.0
    """Start/goal sampling range as a fraction of each joint's range (ddpg_jax's default: 1)."""
    timeout_penalty: float = 50.0
    """The document's -50 at time-out without success (terminal)."""
    total_steps: int = 1_000_000
    """Training length in transitions (one env, so = env steps); also sets the noise decay."""
    budget_s: float = 0.0
    """Stop after this much training wall-clock [s], evaluation excluded (0 = no limit)."""
    target: float = 0.95
    """Success rate whose first crossing is recorded as 'reached'."""
    stop_at_target: bool = False
    """Stop when an evaluation reaches ``target``."""
    batch_size: int = 256
    """Minibatch of each update (the document: 256)."""
    buffer_size: int = 1_000_000
    """deque maxlen (the document: 1e6)."""
    gamma: float = 0.99
    """Discount (the document: 0.99)."""
    tau: float = 0.005
    """Soft target update rate (the document: 0.005)."""
    actor_lr: float = 1e-4
    """Actor Adam learning rate (the document: 1e-4)."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate (the document: 1e-3)."""
    hidden: int = 256
    """Hidden width of both networks (the document: 256, two layers)."""
    critic_every: int = 2
    """A critic update every this many env steps (the document: every 2-4 simulation steps)."""
    actor_every: int = 4
    """An actor update and the soft update of both targets every this many env steps (less often)."""
    noise_start: float = 0.3
    """Gaussian exploration std at the start (the document: 0.1-0.3)."""
    noise_end: float = 0.04
    """Std at the end of the decay (the document: below 0.05 late in training)."""
    noise_decay_fraction: float = 0.7
    """Fraction of ``total_steps`` over which the std decays linearly (as ddpg_jax's schedule)."""
    warmup_steps: int = 1000
    """Transitions of uniform random actions first (``--preset document``'s 1,000)."""
    eval_every: int = 25_000
    """Evaluate every this many transitions on ``eval_episodes`` pairs (0 = only at the end)."""
    eval_episodes: int = 50
    """Start/goal pairs of the periodic evaluation (a fixed small set)."""
    final_eval_episodes: int = 1000
    """Pairs of the final evaluation (0 = none); ddpg_jax evaluates on 1,000."""
    eval_seed: int = 12345
    """Seed of the evaluation pairs (ddpg_jax's ``eval_seed``)."""
    seed: int = 0
    """Seed of the env, torch, numpy and the replay sampling."""
    device: str = "auto"
    """torch device: auto (cuda when available, else cpu), cpu or cuda[:N]."""
    torch_threads: int = 0
    """torch intra-op threads (0 = torch's default)."""
    fixed_mmap_threshold: bool = True
    """On a CPU device, pin glibc's mmap threshold (see :func:`fix_malloc_mmap_threshold`): without
    it the process grew ~100 KB per transition (out of memory long before 1e6 transitions); with it
    each large torch temporary is its own mapping, which costs some update time."""

    def validate(self) -> "BaselineConfig":
        """Raise ``ValueError`` naming the bad field and what is allowed; return self."""
        from ddpg_jax.core import checks
        from ddpg_jax.envs import TASKS

        def bad(field, allowed):  # the flag's name and what is allowed (ddpg_jax.core.checks.FLAG)
            checks.fail(self, field, allowed)

        if self.task not in TASKS:
            bad("task", f"one of {sorted(TASKS)}")
        for field in ("total_steps", "batch_size", "buffer_size", "hidden", "critic_every", "actor_every", "eval_episodes"):
            v = getattr(self, field)
            if not checks.is_int(v) or v < 1:
                bad(field, "a positive integer")
        for field in ("warmup_steps", "eval_every", "final_eval_episodes", "torch_threads"):
            v = getattr(self, field)
            if not checks.is_int(v) or v < 0:
                bad(field, "an integer >= 0")
        if self.batch_size > self.buffer_size:
            bad("batch_size", f"at most --buffer-size ({self.buffer_size})")
        if not 0 < self.sample_fraction <= 1:
            bad("sample_fraction", "in (0, 1]")
        if not self.timeout_penalty >= 0:
            bad("timeout_penalty", "a number >= 0")
        if not (self.budget_s >= 0 and math.isfinite(self.budget_s)):
            bad("budget_s", "a number of seconds >= 0 (0 = no limit)")
        if not 0 < self.target <= 1:
            bad("target", "a success rate in (0, 1]")
        if not 0 < self.gamma < 1:
            bad("gamma", "in (0, 1)")
        if not 0 < self.tau <= 1:
            bad("tau", "in (0, 1]")
        for field in ("actor_lr", "critic_lr"):
            if not getattr(self, field) > 0:
                bad(field, "a positive number")
        if not 0 <= self.noise_end <= self.noise_start:
            bad("noise_end", f"in [0, --noise-start ({self.noise_start})]")
        if not 0 < self.noise_decay_fraction <= 1:
            bad("noise_decay_fraction", "in (0, 1]")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            bad("device", "auto, cpu or cuda[:N]")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            bad("device", "auto or cpu: torch sees no CUDA device here")
        return self

    def env_config(self):
        """The training task: the registry's ``task`` with the document's reward and this sampling range."""
        from ddpg_jax.envs import make_config

        return make_config(self.task, timeout_penalty=self.timeout_penalty, sample_fraction=self.sample_fraction)

    def noise_std(self, transitions: int) -> float:
        """Exploration std after ``transitions``: linear from noise_start to noise_end, then flat."""
        frac = min(1.0, transitions / max(1.0, self.noise_decay_fraction * self.total_steps))
        return self.noise_start + (self.noise_end - self.noise_start) * frac


# ------------------------------------------------------------------------------------ the document's code
class Actor(nn.Module):
    """Policy network: state -> deterministic action (the document's section 3.1)."""

    def __init__(self, state_dim: int, action_dim: int, max_action: float, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, action_dim), nn.Tanh(),
        )  # fmt: skip
        self.max_action = max_action

    def forward(self, state):
        return self.net(state) * self.max_action


class Critic(nn.Module):
    """Value network: concat(state, action) -> Q (the document's section 3.1)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int = 256):
        super().__init__()
        self.fc1 = nn.Linear(state_dim + action_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc3 = nn.Linear(hidden, 1)

    def forward(self, state, action):
        x = torch.cat([state, action], dim=1)
        x = torch.relu(self.fc1(x))
        x = torch.relu(self.fc2(x))
        return self.fc3(x)


class ReplayBuffer:
    """The document's section 3.2: a deque of (s, a, r, s2, float(done)), ``random.sample`` batches."""

    def __init__(self, capacity: int = 1_000_000, seed: int | None = None, device: str | torch.device = "cpu"):
        self.buffer: collections.deque = collections.deque(maxlen=capacity)
        self.random = random.Random(seed)  # random.sample, on its own seeded generator
        self.device = torch.device(device)

    def __len__(self) -> int:
        return len(self.buffer)

    def push(self, s, a, r, s2, done):
        self.buffer.append((s, a, r, s2, float(done)))

    def sample(self, batch_size: int):
        """(s (B, 24), a (B, 6), r (B, 1), s2 (B, 24), d (B, 1)) float32 tensors on the device."""
        batch = self.random.sample(self.buffer, batch_size)
        s, a, r, s2, d = map(np.array, zip(*batch))
        return (
            torch.FloatTensor(s).to(self.device),
            torch.FloatTensor(a).to(self.device),
            torch.FloatTensor(r).unsqueeze(1).to(self.device),
            torch.FloatTensor(s2).to(self.device),
            torch.FloatTensor(d).unsqueeze(1).to(self.device),
        )


class DDPGAgent:
    """The document's section 3.3 agent; its ``update`` split into the critic and the actor part so
    they can run at the document's two frequencies. Counts its updates."""

    def __init__(self, state_dim: int, action_dim: int, max_action: float, config: BaselineConfig, device: torch.device, seed: int = 0):
        self.device = device
        self.actor = Actor(state_dim, action_dim, max_action, config.hidden).to(device)
        self.critic = Critic(state_dim, action_dim, config.hidden).to(device)
        self.target_actor = Actor(state_dim, action_dim, max_action, config.hidden).to(device)
        self.target_critic = Critic(state_dim, action_dim, config.hidden).to(device)
        self.target_actor.load_state_dict(self.actor.state_dict())
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.gamma = config.gamma
        self.tau = config.tau
        self.rng = np.random.default_rng(seed)  # exploration noise
        self.critic_updates = 0
        self.actor_updates = 0
        self.last_critic_loss = float("nan")
        self.last_actor_loss = float("nan")

    def select_action(self, state, noise: float = 0.1) -> np.ndarray:
        """Actor output plus Gaussian noise, clipped to [-1, 1] (the document's ``select_action``)."""
        state = torch.FloatTensor(state.reshape(1, -1)).to(self.device)
        action = self.actor(state).detach().cpu().numpy().flatten()
        return np.clip(action + self.rng.normal(0, noise, size=len(action)), -1, 1)

    @torch.no_grad()
    def act_batch(self, states: np.ndarray) -> np.ndarray:
        """Deterministic actions (N, 6) for states (N, 24): evaluation, exploration off."""
        return self.actor(torch.as_tensor(np.asarray(states, np.float32), device=self.device)).cpu().numpy()

    def update_critic(self, batch):
        """The critic half of the document's ``update``: MSE to r + gamma (1 - d) Q'(s2, mu'(s2))."""
        s, a, r, s2, d = batch
        with torch.no_grad():
            next_a = self.target_actor(s2)
            target_q = r + self.gamma * (1 - d) * self.target_critic(s2, next_a)
        current_q = self.critic(s, a)
        critic_loss = nn.MSELoss()(current_q, target_q)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.critic_updates += 1
        self.last_critic_loss = float(critic_loss.detach())

    def update_actor(self, batch):
        """The actor half: maximise Q(s, mu(s)); then the soft update of both targets."""
        s = batch[0]
        actor_loss = -self.critic(s, self.actor(s)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.actor.parameters(), self.target_actor.parameters()):
                tp.data.mul_(1 - self.tau).add_(self.tau * p.data)
            for p, tp in zip(self.critic.parameters(), self.target_critic.parameters()):
                tp.data.mul_(1 - self.tau).add_(self.tau * p.data)
        self.actor_updates += 1
        self.last_actor_loss = float(actor_loss.detach())


# ------------------------------------------------------------------------------------ helpers
def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when torch sees a GPU (the document: train on the GPU), else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def torch_device_info(device: torch.device) -> dict[str, Any]:
    """What the baseline ran on: torch's device (not JAX's), the CPU, library versions."""
    cpu = _common.cpu_model()
    kind = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu
    import importlib.metadata
    import platform

    versions = {}
    for p in ("torch", "mujoco", "numpy", "jax"):
        try:
            versions[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            versions[p] = None
    return {
        "backend": "cuda" if device.type == "cuda" else "cpu",
        "device_kind": kind,
        "device_count": torch.cuda.device_count() if device.type == "cuda" else 1,
        "torch_device": str(device),
        "cpu_model": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "versions": versions,
    }


def evaluate_policy(robot, env_config, policy_batch: Callable[[np.ndarray], np.ndarray], q0, goal_q) -> dict:
    """Summary of ddpg_jax's C MuJoCo evaluator on the pairs (q0, goal_q) for ``policy_batch``."""
    from ddpg_jax.envs.task import eval_env_config
    from ddpg_jax.evaluate import evaluation

    per_episode = evaluation.evaluate_cpu(robot, eval_env_config(env_config), policy_batch, q0, goal_q)
    summary = evaluation.summarize(per_episode)
    summary["backend"] = "cpu"
    return summary


MMAP_THRESHOLD_BYTES = 128 * 1024


def fix_malloc_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Pin glibc's mmap threshold at ``nbytes`` (its documented default); True where it took effect.

    Without it the resident memory of this loop grew ~100 KB per transition on the CPU (4.9 GB
    after 48k transitions, flat at ~370 MB with it): glibc raises the threshold after the first
    freed large block, so torch's per-update temporaries (256 x 256 floats) come from the heap,
    where the replay buffer's small long-lived arrays, allocated in between, pin the holes they
    leave. A fixed threshold keeps those temporaries in their own mappings. glibc only; process-wide.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, int(nbytes)))  # M_MMAP_THRESHOLD = -3
    except (OSError, AttributeError):
        return False


def _reached(curve: list[dict], target: float) -> dict | None:
    return next((p for p in curve if p["success_rate"] >= target), None)


# ------------------------------------------------------------------------------------ training
def train(
    config: BaselineConfig,
    *,
    t_origin: float | None = None,
    log: Callable[[str], None] | None = print,
    final_pairs: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Train the document's agent; returns the result record (config, rates, curve, final evaluation).

    ``t_origin``: the clock the curve's ``wall_s`` counts from (default: now). ``final_pairs``: the
    final evaluation's (q0, goal_q) (default: ``final_eval_episodes`` pairs of ``eval_seed``).
    The returned record holds the trained ``agent`` under ``"agent"`` (drop it before saving).
    """
    from ddpg_jax.envs.cpu import CpuReachEnv
    from ddpg_jax.model.robot import load_robot

    config = config.validate()
    t_origin = time.perf_counter() if t_origin is None else t_origin
    log = log or (lambda _msg: None)
    device = resolve_device(config.device)
    malloc_fixed = fix_malloc_mmap_threshold() if config.fixed_mmap_threshold and device.type == "cpu" else False
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    robot = load_robot(config.robot)
    env_cfg = config.env_config()
    env = CpuReachEnv(robot, env_cfg, seed=config.seed)
    agent = DDPGAgent(OBS_SIZE, ACTION_SIZE, 1.0, config, device, seed=config.seed)
    replay = ReplayBuffer(config.buffer_size, seed=config.seed, device=device)
    warm_rng = np.random.default_rng(config.seed + 1)
    small_pairs = eval_pairs(robot, env_cfg, config.eval_episodes, config.eval_seed) if config.eval_every else None

    times = dict.fromkeys(("env", "act", "push", "sample", "critic", "actor", "reset"), 0.0)
    clock = time.perf_counter
    curve: list[dict] = []
    eval_s = 0.0
    train_s = 0.0
    episodes = successes = 0
    returns: collections.deque = collections.deque(maxlen=100)
    recent_success: collections.deque = collections.deque(maxlen=100)
    ep_return = 0.0
    stop_reason = "total_steps"
    last_log = clock()

    def evaluate_now(step: int) -> dict:
        nonlocal eval_s
        t0 = clock()
        ev = evaluate_policy(robot, env_cfg, agent.act_batch, *small_pairs)
        eval_s += clock() - t0
        point = {
            "transitions": step,
            "train_s": train_s,
            "wall_s": clock() - t_origin,
            "eval_s": eval_s,
            "critic_updates": agent.critic_updates,
            "actor_updates": agent.actor_updates,
            "episodes": episodes,
            "train_success_rate": float(np.mean(recent_success)) if recent_success else None,
            "noise_std": config.noise_std(step),
            "critic_loss": agent.last_critic_loss,
            "actor_loss": agent.last_actor_loss,
            **{k: ev[k] for k in ("success_rate", "final_err", "avg_err", "jitter", "first_reach_step", "hold_fraction")},
        }
        curve.append(point)
        log(
            f"eval @ {step:,} transitions ({train_s:.0f} s training, {step / max(train_s, 1e-9):,.0f} transitions/s): "
            f"success {point['success_rate']:.1%}, final_err {point['final_err']:.3f} m, avg_err {point['avg_err']:.3f} m, "
            f"jitter {point['jitter']:.3f}"
        )
        return point

    t_seg = clock()
    state = env.reset()
    times["reset"] += clock() - t_seg
    train_s += times["reset"]  # the first reset is training time too (the split counts it)
    step = 0
    while step < config.total_steps:
        t0 = clock()
        if step < config.warmup_steps:
            action = warm_rng.uniform(-1.0, 1.0, ACTION_SIZE)
        else:
            action = agent.select_action(state, noise=config.noise_std(step))
        t1 = clock()
        next_state, reward, terminated, truncated, _ = env.step(action)
        t2 = clock()
        done = terminated or truncated
        replay.push(state, action, reward, next_state, terminated)  # done = terminal (time-outs are, with -50)
        t3 = clock()
        step += 1
        ep_return += reward
        state = next_state
        if done:
            episodes += 1
            successes += int(env.reached)
            recent_success.append(float(env.reached))
            returns.append(ep_return)
            ep_return = 0.0
            state = env.reset()
        t4 = clock()
        times["act"] += t1 - t0
        times["env"] += t2 - t1
        times["push"] += t3 - t2
        times["reset"] += t4 - t3
        if step > config.warmup_steps and len(replay) >= config.batch_size:
            critic_due = step % config.critic_every == 0
            actor_due = step % config.actor_every == 0
            if critic_due or actor_due:
                t5 = clock()
                batch = replay.sample(config.batch_size)
                t6 = clock()
                times["sample"] += t6 - t5
                if critic_due:
                    agent.update_critic(batch)
                t7 = clock()
                times["critic"] += t7 - t6
                if actor_due:
                    agent.update_actor(batch)
                times["actor"] += clock() - t7
        train_s += clock() - t0
        if config.eval_every and step % config.eval_every == 0:
            point = evaluate_now(step)
            if config.stop_at_target and point["success_rate"] >= config.target:
                stop_reason = "target"
                break
        if clock() - last_log > 10.0:
            last_log = clock()
            log(
                f"{step:,} transitions, {step / max(train_s, 1e-9):,.0f}/s, {episodes} episodes, train success "
                f"{np.mean(recent_success) if recent_success else float('nan'):.1%}, return {np.mean(returns) if returns else float('nan'):.1f}, "
                f"critic loss {agent.last_critic_loss:.3g}, noise {config.noise_std(step):.3f}"
            )
        if config.budget_s and train_s >= config.budget_s:
            stop_reason = "budget"
            break
    if config.eval_every and (not curve or curve[-1]["transitions"] != step):
        evaluate_now(step)

    final = None
    if final_pairs is None and config.final_eval_episodes:
        final_pairs = eval_pairs(robot, env_cfg, config.final_eval_episodes, config.eval_seed)
    if final_pairs is not None:
        t0 = clock()
        final = evaluate_policy(robot, env_cfg, agent.act_batch, *final_pairs)
        final["seconds"] = clock() - t0
        final["seed"] = config.eval_seed
    reached = _reached(curve, config.target)
    rate = step / max(train_s, 1e-12)
    return {
        "config": dataclasses.asdict(config),
        "env_config": dataclasses.asdict(env_cfg),
        "torch_device": str(device),
        "torch_threads": torch.get_num_threads(),
        "malloc_mmap_threshold_fixed": malloc_fixed,
        "stop_reason": stop_reason,
        "transitions": step,
        "train_s": train_s,
        "eval_s": eval_s,
        "wall_s": clock() - t_origin,
        "transitions_per_s": rate,
        "seconds_per_transition": {k: v / max(step, 1) for k, v in times.items()},
        "critic_updates": agent.critic_updates,
        "actor_updates": agent.actor_updates,
        "episodes": episodes,
        "train_success_rate": successes / max(episodes, 1),
        "target": config.target,
        "reached": reached,
        "best_success": max((p["success_rate"] for p in curve), default=None),
        "curve": curve,
        "final_eval": final,
        "agent": agent,
    }


# ------------------------------------------------------------------------------------ command line
def parse_args(argv: list[str] | None = None) -> tuple[BaselineConfig, argparse.Namespace]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    defaults = BaselineConfig()
    for field in dataclasses.fields(BaselineConfig):
        flag = "--" + field.name.replace("_", "-")
        value = getattr(defaults, field.name)
        if isinstance(value, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=value)
        else:
            p.add_argument(flag, type=type(value), default=value)
    p.add_argument("--tag", default="", help="saved as baseline_document_<tag>-<device>.json (e.g. 'long' for a long CPU run)")
    p.add_argument("--note", default="", help="free text stored in the JSON (where and how it ran)")
    p.add_argument("--out-dir", default=_common.DEFAULT_OUT_DIR)
    args = p.parse_args(argv)
    if args.tag and _common.slugify(args.tag).replace("-", "_") != args.tag:
        p.error(f"--tag={args.tag!r}: use lower-case letters, digits and '_' only")
    return _common.config_from_args(p, BaselineConfig, args), args


def result_name(tag: str = "") -> str:
    return f"{NAME}_{tag}" if tag else NAME


def save(result: dict, out_dir, tag: str = "", note: str = "") -> Path:
    """Write the record (without the agent) to ``<out_dir>/baseline_document[_<tag>]-<device>.json``."""
    payload = {k: v for k, v in result.items() if k != "agent"}
    if note:
        payload["note"] = note
    info = torch_device_info(torch.device(result["torch_device"]))
    payload["notes"] = [
        "transitions_per_s: env transitions per second of the training loop (one CpuReachEnv, eager torch, "
        "deque replay), periodic evaluation excluded; seconds_per_transition splits that time.",
        "curve: evaluation every config.eval_every transitions on config.eval_episodes fixed pairs (eval_seed); "
        "train_s is training time only, wall_s the process clock including evaluations.",
        "final_eval: ddpg_jax's C MuJoCo evaluator on config.final_eval_episodes pairs of eval_seed "
        "(the same pairs ddpg_jax evaluates on).",
    ]
    return _common.save_results(result_name(tag), payload, out_dir, info=info)


def render(result: dict) -> str:
    rows = [{**p, "train_min": p["train_s"] / 60} for p in result["curve"]]
    table = _common.markdown_table(
        rows,
        [
            ("transitions", "transitions"),
            ("train [min]", "train_min"),
            ("success", "success_rate"),
            ("final_err [m]", "final_err"),
            ("avg_err [m]", "avg_err"),
            ("jitter", "jitter"),
            ("train success", "train_success_rate"),
            ("critic loss", "critic_loss"),
        ],
    )
    lines = [table, ""]
    lines.append(
        f"{result['transitions']:,} transitions in {result['train_s']:.1f} s of training: "
        f"{result['transitions_per_s']:,.0f} transitions/s on {result['torch_device']} ({result['torch_threads']} threads); "
        f"{result['critic_updates']:,} critic / {result['actor_updates']:,} actor updates; stop: {result['stop_reason']}"
    )
    reached = result["reached"]
    lines.append(
        f"{result['target']:.0%} success: "
        + (
            f"reached at {reached['transitions']:,} transitions ({reached['train_s']:.0f} s)"
            if reached
            else f"not reached (best {result['best_success'] or 0:.1%})"
        )
    )
    if result["final_eval"]:
        f = result["final_eval"]
        lines.append(
            f"final evaluation ({f['episodes']} pairs): success {f['success_rate']:.1%}, final_err {f['final_err']:.3f} m, "
            f"avg_err {f['avg_err']:.3f} m, jitter {f['jitter']:.3f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    config, args = parse_args(argv)
    result = train(config, t_origin=T_PROCESS)
    path = save(result, args.out_dir, args.tag, args.note)
    print()
    print(render(result))
    print(f"saved {path}")
    return {**{k: v for k, v in result.items() if k != "agent"}, "path": str(path)}


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")  # JAX only draws the evaluation pairs: keep it off the GPU
    main()
    sys.exit(0)
