"""The trainer: jitted DDPG / TD3 over thousands of vectorised arms, one ``TrainingState`` carry.

Units used everywhere: one *env step* is one vectorised step of all ``num_envs`` environments,
i.e. ``num_envs`` transitions; ``total_steps`` counts transitions; ``updates_per_step`` is
critic updates per env step; the update-to-data ratio is updates * batch_size / transitions.

``make_trainer(config)`` builds the pieces; ``Trainer.init(seed)`` gives the initial state and
``Trainer.train_chunk(state)`` runs ``chunk_steps`` env steps with their updates as one jitted
``lax.scan`` (the state is donated). The Python loop in :func:`run` only logs, evaluates and
checkpoints.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from ddpg_jax import parallel, replay
from ddpg_jax.envs import make_config, make_env, task
from ddpg_jax.learner import ALGOS, Learner, LearnerConfig, LearnerState, soft_update, with_learning_rate
from ddpg_jax.learner import RUN_PARAMS as UPDATE_PARAMS

PRESETS = ("default", "document", "cpu")
# The auto length on a GPU in env steps (8 M transitions at 1,024 envs); more envs bring more data
# to the same number of updates.
AUTO_ENV_STEPS_GPU = 7_813
AUTO_TOTAL_STEPS_CPU = 4_096
AUTO_BATCH_GPU = 8192
AUTO_BATCH_CPU = 256
AUTO_UPDATES_GPU = 8
AUTO_UPDATES_CPU_MAX = 4


def on_gpu() -> bool:
    """Whether JAX's default backend is an accelerator (the auto sizes and lengths follow it)."""
    return jax.default_backend() != "cpu"


def auto_batch_size(num_envs: int, gpu: bool) -> int:
    """The batch when ``--batch-size 0``: 8,192 on a GPU from 1,024 envs (a power of two of 8
    transitions per env below that, at least 256); 256 on a CPU, where an update's cost grows with it."""
    if not gpu:
        return AUTO_BATCH_CPU
    return int(min(AUTO_BATCH_GPU, max(AUTO_BATCH_CPU, 2 ** math.ceil(math.log2(8 * num_envs)))))


def auto_updates_per_step(num_envs: int, batch_size: int, gpu: bool) -> float:
    """Updates per env step when ``--updates-per-step 0``: 8 on a GPU; on a CPU about 16 sampled per
    collected transition, from 1 to 4 updates per env step (the updates are most of a CPU run's time)."""
    if gpu:
        return float(AUTO_UPDATES_GPU)
    return float(min(AUTO_UPDATES_CPU_MAX, max(1, round(16 * num_envs / batch_size))))
NOISE_TYPES = ("gaussian", "ou")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; ``--help`` shows every field. Counts are integers."""

    robot: str = "ur5e"
    """Shipped robot name (see robots/) or the path of your own D-H table (.toml)."""
    task: str = "reach"
    """Task: reach (fixed goal), track (moving goal) or pose (position and orientation)."""
    backend: str = "mjx"
    """Physics: mjx (the product) or kinematic (ideal servo, fast on a CPU)."""
    sample_fraction: float = 1.0
    """The task's start/goal sampling range as a fraction of each joint's range (1 = all of it)."""
    timeout_penalty: float = 0.0
    """The task's time-out penalty. The document's 50 makes the time-out a terminal outcome the
    observation cannot predict (time is not observed), which swamps the critic's loss; 0 makes
    it a truncation that bootstraps (the default preset). --preset document uses 50."""
    w_precision: float = 2.0
    """The task's precision term, reward -= w_precision * log(1 + dist / 1 cm) (the task's
    ``w_precision``; 0 = the document's reward). The document's -3 dist changes by 0.03 per step
    between 1 and 2 cm, far less than the critic's error, so the arm parked a few centimetres
    short; with weight 2 this term's slope there is 67-100 per metre against 3 (README, training
    notes). --preset document: 0."""
    w_distance: float = 3.0
    """The task's distance term, reward -= w_distance * dist (the document's 3)."""
    w_joint_range: float = 0.0
    """The task's joint-range penalty near each joint's limits (the document's section 5.3; 0 = off)."""
    normalize_terms: bool = False
    """The task normalises its terms before weighting (distance / arm reach, action change, orientation / pi)."""
    w_settle: float = 0.0
    """The task's settle term, reward -= w_settle * tcp_speed * exp(-dist / 5 cm) (the task's
    ``w_settle``; 0 = off): speed costs near the goal, aimed at the GPU policies circling it. It
    lost on the CPU proxy (weights 1 and 4: the arm stopped short) and on the GPU (weight 1), so
    it is off (README, training notes)."""
    w_action_change: float = 0.05
    """The task's action-change weight, reward -= w_action_change * |a - a_prev| (the document's
    0.05): larger values buy smoother actions (lower evaluation jitter). With the distributional
    critic (--critic-atoms 101), 0.25 cut the jitter from 1.57 to 0.61 at the same success on the
    CPU proxy (three seeds), but on an H100 only from 1.59 to 1.13, at 43.0% success against 65.2%
    after 6.66 M transitions, so the default keeps the document's 0.05 (README, training notes)."""
    terminate_on_success: bool = True
    """Training episodes end on success (reached and settled), as the document's. False: they run
    the whole horizon, the bonus still paid once, so the arm also learns to stay at the goal,
    which the evaluation scores at its last step (the task's ``terminate_on_success``; alone it
    learnt slower on the CPU proxy; with --hold-bonus 3 --success-bonus 0 it kept up with the
    default and ended more precise, see --hold-bonus)."""
    success_bonus: float = 100.0
    """The task's success bonus, paid once on the step that first reaches and settles (the
    document's 100)."""
    hold_bonus: float = 0.0
    """The task's hold bonus, paid on every step that is reached and settled (0 = off). With
    --no-terminate-on-success it pays the arm for staying at the goal, which the evaluation scores
    at its last step; hold_bonus / (1 - gamma) is the value of staying for good, so 3 at gamma
    0.97 is worth the 100 of the success bonus. On the CPU proxy, 1.15 M transitions, with
    --success-bonus 0 --no-terminate-on-success: 91.0 / 95.3 / 90.6% success against the
    default's 88.3 / 86.7 / 82.0% (three seeds), median final error 6-8 mm against 9.5-10 mm; at
    the usual 576 k 74.1% against 62.6% (three seeds); not measured on a GPU yet, so off (README,
    training notes)."""
    algo: str = "ddpg"
    """ddpg, or td3 (clipped double critic, target policy smoothing, delayed actor)."""
    preset: str = "default"
    """default (tuned for thousands of envs) or document (the source document's table)."""
    seed: int = 0
    """Seed of everything random in the run."""
    seeds: int = 1
    """Independent runs of this config, seeds --seed, --seed + 1, ..., trained at once in one program
    (vmapped over a run axis); their results go to RUN_DIR/seed_<seed>/."""
    num_envs: int = 8
    """Parallel environments; one env step = num_envs transitions. Use 1024+ on a GPU."""
    total_steps: int = 0
    """Training length in transitions (env steps x num_envs); it also sets the noise schedule's
    length. 0 = auto: on a GPU 7,813 env steps, 8 M transitions at 1,024 envs (there, on an H100,
    65.7% success in 106 s from a cold start; the earlier 30 M and 50 M schedules had 14-23% at 8.2 M); on
    a CPU-only machine 4,096 transitions (a smoke-sized run of the whole pipeline, which also takes
    batch 256 when --batch-size is left at its default)."""
    batch_size: int = 0
    """Minibatch size of each update; 0 = auto: 8,192 on a GPU (fewer below 1,024 envs), 256 on a CPU."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (rounded down to whole env steps)."""
    gamma: float = 0.97
    """Discount factor, in (0, 1)."""
    tau: float = 0.01
    """Soft target update rate, in (0, 1]."""
    policy_ema: float = 0.005
    """The policy that leaves training (evaluation, checkpoints' actor, export, load_policy) is an
    exponential moving average of the actor, updated every env step with this weight on the newest
    actor (a plain running mean over the first 1/policy_ema env steps of learning); exploration
    still uses the actor itself. It evens out the swings of the last actor from one evaluation to
    the next: on the CPU proxy the average ended at 67.6% success against the actor's 62.5%, in a
    2-minute H100 run at 54.6% against 42.7% (README, training notes). 0 = the actor itself.
    --preset document: 0."""
    actor_lr: float = 3e-4
    """Actor Adam learning rate."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip (0 = off)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before they enter the replay buffer (the env's reward and
    every logged return stay in the task's units); the document warns that large returns
    destabilise the critic."""
    n_step: int = 5
    """Returns summed over this many env steps before bootstrapping (1 = one-step TD); windows
    stop at episode ends and never cross the replay buffer's write cursor."""
    updates_per_step: float = 0.0
    """Critic updates per env step: an integer >= 1, or a fraction 1/k (one update every k env steps);
    0 = auto: 8 on a GPU, 1 to 4 on a CPU (following --num-envs and the batch)."""
    policy_delay: int = 1
    """Critic updates per actor (and target) update."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of actor and critic (the document's 256 x 2)."""
    preactivation_penalty: float = 1.0
    """Actor-loss weight of mean(relu(|pre-tanh| - 2)^2): keeps the policy out of saturated tanh."""
    smoothness_penalty: float = 0.0
    """Weight of the actor's temporal smoothness term, mean |mu(s) - mu(s')|^2 over consecutive
    states (CAPS): it penalises a policy that flips its action from step to step, as one that
    oscillates about the goal instead of settling does. 0 = off (the default: 1 helped on the CPU
    proxy but learnt slower on the GPU; README, training notes)."""
    critic_layer_norm: bool = True
    """LayerNorm before each critic ReLU (the actor, which is exported, keeps the document's layout)."""
    critic_hidden: tuple[int, ...] = ()
    """Hidden widths of the critic alone (empty = --hidden). The critic is never exported, so it
    may be wider than the document's actor."""
    critic_atoms: int = 0
    """0 (the default, the document's critic): each critic outputs Q. N >= 2: a distributional
    critic (C51): the logits of the return's distribution over N atoms evenly spaced on
    [--critic-v-min, --critic-v-max], trained by cross-entropy to the projected n-step target; Q is
    its mean (the actor climbs it as before). In 2-minute H100 runs 101 atoms on [-300, 100] led on
    the UR5e (65.2-74.8% success against the scalar critic's 54.6-61.5%, three runs against two)
    but lost on the AUBO i5 (25.8% against 55.3%) and gave a far less smooth policy (jitter
    1.6-2 against 0.3), so the default keeps one Q: the same defaults must serve any arm (README,
    training notes). --preset document: 0."""
    critic_v_min: float = -300.0
    """Lowest atom of --critic-atoms, in replay-buffer reward units (times --reward-scale). The
    default task's worst step costs about 15 (3 x 1.5 m of distance plus the precision term), so
    returns reach about 15 / (1 - gamma) = -500 at gamma 0.97 at the very worst; the runs that
    reach the goal stay far above, and -300 learnt faster than -500 on the CPU proxy. Returns
    beyond the atoms are clipped to them."""
    critic_v_max: float = 100.0
    """Highest atom of --critic-atoms: the default task's success bonus (100) is its largest return."""
    pos_error_gain: float = 4.0
    """Both networks see the observation's TCP position error (metres) times this: a few
    centimetres weigh this much more in their first layer, and Adam moves those input weights this
    much faster. The observation, and the exported actor's input, stay the document's: the export
    folds the gain into the first layer (exactly, for powers of two). 4 against 1 on the CPU proxy:
    README, training notes. --preset document: 1."""
    critic_joint_features: bool = True
    """The critic also sees sin and cos of the joint angles (it is never exported). A joint's effect
    is periodic in its angle and the UR5e's +-360 deg ranges hold every period twice: with them the
    critic learnt faster in every A/B run (README, training notes). --preset document: off."""
    hindsight_fraction: float = 0.0
    """Fraction of each minibatch relabelled with a goal the arm reached later in the same episode
    (hindsight experience replay, "future" goals; reach task with fixed goals only). 0 = off."""
    hindsight_window: int = 50
    """Hindsight goals come from at most this many env steps after the sampled one."""
    turn_augmentation: float = 0.5
    """Probability with which each joint angle of each sampled transition moves to its other copy a
    whole turn (2 pi) away inside the range starts and goals are drawn from, in obs and next_obs
    alike (ddpg_jax.replay.shift_turns): the task is periodic in every angle, and the UR5e's
    +-360 deg joints reach each pose at two angles per joint. 0.5 mixes the copies evenly; joints
    (or a --sample-fraction) spanning less than a turn are left alone; 0 = off. --preset document: 0
    (README, training notes)."""
    noise_type: str = "gaussian"
    """Exploration noise: gaussian or ou (Ornstein-Uhlenbeck)."""
    noise_start: float = 0.3
    """Exploration noise std at the start (actions are in [-1, 1])."""
    noise_end: float = 0.04
    """Exploration noise std at the end of the decay (the document: below 0.05 late in training)."""
    noise_decay_fraction: float = 0.7
    """Fraction of total_steps over which the std decays linearly from start to end."""
    per_env_noise: bool = True
    """Scale each env's noise by its own factor, uniform in [per_env_noise_min, 1], redrawn per episode."""
    per_env_noise_min: float = 0.1
    """Smallest per-env noise factor."""
    ou_theta: float = 0.15
    """OU mean reversion per step (noise_type=ou); the std schedule sets its sigma."""
    target_noise: float = 0.2
    """TD3 target policy smoothing noise std."""
    target_noise_clip: float = 0.5
    """TD3 target policy smoothing noise clip."""
    warmup_steps: int = 2048
    """Transitions of uniform random actions before learning starts."""
    chunk_steps: int = 50
    """Env steps per jitted chunk (one progress/log row per chunk)."""
    eval_episodes: int = 1000
    """Start/goal pairs of the final evaluation (exploration off, fixed horizon)."""
    eval_seed: int = 12345
    """Seed of the evaluation set (the same pairs for every run)."""
    replay_episodes: int = 8
    """Episodes of the frozen-policy replay and diagnostics written to RUN_DIR/replay/ at the end
    (C MuJoCo, the evaluation's first pairs; 0 = none). ``scripts/replay.py`` does more."""
    eval_every: int = 0
    """Evaluate every this many chunks during training (0 = only at the end)."""
    checkpoint_every: int = 20
    """Save a checkpoint every this many chunks (and at the end and on Ctrl-C)."""
    devices: int | str = 1
    """Devices to train on, data parallel (ddpg_jax/parallel.py): a count or "all". The envs and
    their replay shards split over the devices (--num-envs and --batch-size must be multiples of
    the count), parameters stay replicated; 1 = the one-device program. Not part of the run: a
    resume may use another count."""

    # ------------------------------------------------------------------ derived
    def resolved(self) -> "TrainConfig":
        """A copy with the auto values (0) of ``total_steps``, ``batch_size`` and ``updates_per_step``
        replaced by this machine's (:func:`auto_batch_size`, :func:`auto_updates_per_step`; the length:
        7,813 env steps on a GPU, a 4,096-transition smoke run on a CPU, 640,000 transitions with the
        cpu preset); given values are kept."""
        gpu = on_gpu()
        changes = {}
        if self.total_steps == 0:
            changes["total_steps"] = (AUTO_TOTAL_STEPS_CPU_PRESET if self.preset == "cpu" else
                                      AUTO_ENV_STEPS_GPU * self.num_envs if gpu else AUTO_TOTAL_STEPS_CPU)
        batch = self.batch_size or auto_batch_size(self.num_envs, gpu)
        if self.batch_size == 0:
            changes["batch_size"] = batch
        if self.updates_per_step == 0:
            changes["updates_per_step"] = auto_updates_per_step(self.num_envs, batch, gpu)
        return dataclasses.replace(self, **changes) if changes else self

    def auto_choices(self) -> str | None:
        """One line naming the values ``resolved`` chose for the auto fields of this config, or None."""
        done = self.resolved()
        chosen = [f"{name.replace('_', ' ')} {getattr(done, name):g}" for name in ("batch_size", "updates_per_step", "total_steps")
                  if getattr(self, name) == 0]
        if not chosen:
            return None
        return f"auto ({'GPU' if on_gpu() else 'CPU'}, {self.num_envs} envs): " + ", ".join(chosen)

    @property
    def env_steps(self) -> int:
        return max(1, math.ceil(self.total_steps / self.num_envs))

    @property
    def warmup_env_steps(self) -> int:
        """Env steps of uniform random actions: those before ``warmup_steps`` transitions are taken."""
        return -(-self.warmup_steps // self.num_envs)

    @property
    def num_chunks(self) -> int:
        return max(1, math.ceil(self.env_steps / self.chunk_steps))

    @property
    def update_every(self) -> int:
        return 1 if self.updates_per_step >= 1 else int(round(1.0 / self.updates_per_step))

    @property
    def updates_per_event(self) -> int:
        return int(round(self.updates_per_step)) if self.updates_per_step >= 1 else 1

    def learner_config(self) -> LearnerConfig:
        return LearnerConfig(
            algo=self.algo, gamma=self.gamma, tau=self.tau, actor_lr=self.actor_lr, critic_lr=self.critic_lr,
            max_grad_norm=self.max_grad_norm, policy_delay=self.policy_delay,
            target_noise=self.target_noise, target_noise_clip=self.target_noise_clip,
            preactivation_penalty=self.preactivation_penalty, smoothness_penalty=self.smoothness_penalty,
            critic_atoms=self.critic_atoms, v_min=self.critic_v_min, v_max=self.critic_v_max,
        )

    def validate(self) -> "TrainConfig":
        """Refuse bad input before anything is compiled; the message says what is allowed."""
        from ddpg_jax.envs import BACKENDS, TASKS

        def bad(field, allowed):
            raise ValueError(f"--{field.replace('_', '-')}={getattr(self, field)!r} is not allowed: {allowed}")

        if self.algo not in ALGOS:
            bad("algo", f"one of {list(ALGOS)}")
        if self.preset not in PRESETS:
            bad("preset", f"one of {list(PRESETS)}")
        if self.task not in TASKS:
            bad("task", f"one of {sorted(TASKS)}")
        if self.backend not in BACKENDS or self.backend == "cpu":
            bad("backend", "mjx or kinematic (the C MuJoCo backend is for evaluation and real time)")
        if self.noise_type not in NOISE_TYPES:
            bad("noise_type", f"one of {list(NOISE_TYPES)}")
        if isinstance(self.total_steps, bool) or not isinstance(self.total_steps, int) or self.total_steps < 0:
            bad("total_steps", "a positive integer (or 0 for the machine's default length)")
        for field in ("num_envs", "buffer_size", "chunk_steps", "eval_episodes", "policy_delay", "n_step", "seeds"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                bad(field, "a positive integer")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 0:
            bad("batch_size", "a positive integer (or 0 for this machine's default)")
        for field in ("warmup_steps", "eval_every", "checkpoint_every", "replay_episodes"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                bad(field, "an integer >= 0")
        if self.buffer_size < self.num_envs:
            bad("buffer_size", f"at least --num-envs ({self.num_envs}): one env step must fit")
        capacity = replay.slots_for(self.buffer_size, self.num_envs) * self.num_envs
        if self.seeds > 1 and str(self.devices).strip() != "1":
            bad("seeds", f"1 with --devices {self.devices} (several runs train in one program on one device; run one process per device instead)")
        devices = parallel.resolve_devices(self.devices)  # refuses a bad --devices itself
        if self.num_envs % devices:
            bad("num_envs", f"a multiple of --devices ({devices}): every device steps num_envs / devices envs")
        if self.batch_size % devices:
            bad("batch_size", f"a multiple of --devices ({devices}): every device samples batch_size / devices per update")
        if self.n_step > capacity // self.num_envs:
            bad("n_step", f"at most the replay buffer's {capacity // self.num_envs} env steps per env (--buffer-size / --num-envs)")
        if self.batch_size > capacity:
            bad("batch_size", f"at most the replay capacity ({capacity} transitions: --buffer-size rounded down to whole env steps)")
        if not 0 < self.sample_fraction <= 1:
            bad("sample_fraction", "in (0, 1]")
        if not self.timeout_penalty >= 0:
            bad("timeout_penalty", "a number >= 0")
        if not self.w_precision >= 0:
            bad("w_precision", "a number >= 0 (0 = the document's reward)")
        if not self.w_settle >= 0:
            bad("w_settle", "a number >= 0 (0 = off)")
        if not self.w_distance >= 0:
            bad("w_distance", "a number >= 0 (the document's is 3)")
        if not self.w_joint_range >= 0:
            bad("w_joint_range", "a number >= 0 (0 = off)")
        for field in ("success_bonus", "hold_bonus"):
            if not getattr(self, field) >= 0:
                bad(field, "a number >= 0 (a bonus is added; 0 = none)")
        if not self.w_action_change >= 0:
            bad("w_action_change", "a number >= 0 (the document's is 0.05)")
        if not 0.0 < self.gamma < 1.0:
            bad("gamma", "a number in (0, 1)")
        if not 0.0 < self.tau <= 1.0:
            bad("tau", "a number in (0, 1]")
        if not 0.0 <= self.policy_ema <= 1.0:
            bad("policy_ema", "a number in [0, 1] (0 = deploy the actor itself, 1 = the same)")
        for field in ("actor_lr", "critic_lr", "reward_scale", "pos_error_gain"):
            if not getattr(self, field) > 0:
                bad(field, "a positive number")
        if self.max_grad_norm < 0:
            bad("max_grad_norm", "a number >= 0 (0 = no clipping)")
        if not self.smoothness_penalty >= 0:
            bad("smoothness_penalty", "a number >= 0 (0 = off)")
        if self.critic_atoms != 0 and not (isinstance(self.critic_atoms, int) and self.critic_atoms >= 2):
            bad("critic_atoms", "0 (a scalar critic) or an integer >= 2")
        if not (math.isfinite(self.critic_v_min) and math.isfinite(self.critic_v_max) and self.critic_v_min < self.critic_v_max):
            bad("critic_v_min", f"a finite number below --critic-v-max={self.critic_v_max!r}")
        ups = self.updates_per_step
        if ups != 0 and (not ups > 0 or (ups >= 1 and ups != int(ups)) or (ups < 1 and abs(1 / ups - round(1 / ups)) > 1e-6)):
            bad("updates_per_step", "an integer >= 1 or a fraction 1/k such as 0.5 or 0.25 (or 0 for this machine's default)")
        if not (0 <= self.noise_end <= self.noise_start):
            bad("noise_end", f"in [0, --noise-start ({self.noise_start})]")
        if not 0 < self.noise_decay_fraction <= 1:
            bad("noise_decay_fraction", "in (0, 1]")
        if not 0 <= self.per_env_noise_min <= 1:
            bad("per_env_noise_min", "in [0, 1]")
        if not self.hidden or any((not isinstance(h, int)) or h <= 0 for h in self.hidden):
            bad("hidden", "one or more positive layer widths")
        if any((not isinstance(h, int)) or h <= 0 for h in self.critic_hidden):
            bad("critic_hidden", "positive layer widths (or none: the same as --hidden)")
        if not 0 <= self.hindsight_fraction <= 1:
            bad("hindsight_fraction", "in [0, 1]")
        if not 0 <= self.turn_augmentation <= 1:
            bad("turn_augmentation", "a probability in [0, 1] (0 = off)")
        if isinstance(self.hindsight_window, bool) or not isinstance(self.hindsight_window, int) or self.hindsight_window <= 0:
            bad("hindsight_window", "a positive integer")
        if self.hindsight_fraction > 0:
            why = task.relabel_unsupported(self.env_config())
            if why:
                bad("hindsight_fraction", f"0 for this task: hindsight goals do not support {why}")
        return self

    def env_config(self):
        """The training task's ReachConfig (auto-reset episodes, by default ending on success)."""
        return make_config(
            self.task, timeout_penalty=self.timeout_penalty, sample_fraction=self.sample_fraction, w_precision=self.w_precision,
            w_action_change=self.w_action_change, w_settle=self.w_settle, terminate_on_success=self.terminate_on_success,
            success_bonus=self.success_bonus, hold_bonus=self.hold_bonus, w_distance=self.w_distance,
            w_joint_range=self.w_joint_range, normalize_terms=self.normalize_terms,
        )


CPU_PRESET = dict(backend="kinematic", num_envs=64, hidden=(128, 128), sample_fraction=0.25)
AUTO_TOTAL_STEPS_CPU_PRESET = 640_000
"""The ``cpu`` preset over the default one: a run that learns on a laptop's cores in minutes (the
kinematic twin, the central quarter of each joint's range, smaller networks); also the CPU proxy
of the training notes."""


def default_preset() -> str:
    """The preset a command that names none uses: ``default`` on a GPU, ``cpu`` on a CPU-only machine."""
    return "default" if on_gpu() else "cpu"


def preset_config(preset: str = "default", **overrides) -> TrainConfig:
    """The preset's config with overrides (``--preset document`` is the document's table, ``cpu`` a
    run that learns on a CPU in minutes)."""
    if preset not in PRESETS:
        raise ValueError(f"--preset={preset!r} is not allowed: one of {list(PRESETS)}")
    base = TrainConfig(preset=preset)
    if preset == "cpu":
        base = dataclasses.replace(base, **CPU_PRESET)
    if preset == "document":
        base = dataclasses.replace(
            base,
            actor_lr=1e-4, critic_lr=1e-3, gamma=0.99, tau=0.005, batch_size=256, buffer_size=1_000_000,
            noise_start=0.3, noise_end=0.04, per_env_noise=False, updates_per_step=0.5, policy_delay=2,
            max_grad_norm=0.0, warmup_steps=1000, timeout_penalty=50.0, preactivation_penalty=0.0,
            critic_layer_norm=False, n_step=1, critic_joint_features=False, pos_error_gain=1.0,
            w_precision=0.0, w_settle=0.0, turn_augmentation=0.0, policy_ema=0.0, critic_atoms=0,
        )
    return dataclasses.replace(base, **overrides)


@struct.dataclass
class TrainingState:
    """The whole training run as one pytree: the carry of the jitted loop and what a checkpoint holds.

    Several runs trained in one program (``--seeds``, sweeps) stack their states: every leaf gains
    a leading run axis."""

    learner: LearnerState
    buffer: replay.ReplayBuffer
    env: Any  # batched EnvState
    noise: jax.Array  # (num_envs, action_size) OU noise state
    noise_scale: jax.Array  # (num_envs,) per-env noise factors
    key: jax.Array  # uint32[2] PRNG key
    env_steps: jax.Array  # () int32 env steps taken
    hparams: dict  # RUN_PARAMS -> () float32: this run's values of the fields runs of one program may vary
    policy: Any = None  # the averaged actor (learner layout) with --policy-ema > 0; None = the actor itself


CHUNK_METRICS = (
    "reward", "dist", "episodes", "episode_return", "success_rate", "nonfinite", "critic_loss", "actor_loss",
    "q_mean", "noise_std", "updates",
)

TASK_PARAMS = ("w_distance", "w_precision", "w_action_change", "w_settle", "w_joint_range", "success_bonus", "hold_bonus",
               "terminate_on_success")
LEARNER_PARAMS = ("gamma", "tau", "target_noise", "target_noise_clip", "preactivation_penalty", "smoothness_penalty",
                  "actor_lr", "critic_lr", "pos_error_gain")
LOOP_PARAMS = ("noise_start", "noise_end", "noise_decay_fraction", "per_env_noise_min", "reward_scale", "policy_ema")
RUN_PARAMS = TASK_PARAMS + LEARNER_PARAMS + LOOP_PARAMS
"""TrainConfig fields that change no shape: the runs of one program may each have their own value
(carried in ``TrainingState.hparams``); every other field must be the same for all of them."""
SWITCHES = {"hold_bonus": 0.0, "w_precision": 0.0, "w_settle": 0.0, "w_joint_range": 0.0, "preactivation_penalty": 0.0,
            "smoothness_penalty": 0.0, "policy_ema": 0.0, "pos_error_gain": 1.0}
"""Run parameters whose value here leaves their part out of the program; runs of one program share
the part (it is in where any run needs it, and a run with the value here computes it as a no-op)."""
RUN_FIELDS = ("seed", "seeds") + RUN_PARAMS
"""The fields in which the runs of one program may differ."""


def hparams_of(config: TrainConfig) -> dict[str, jax.Array]:
    """A run's ``TrainingState.hparams``: its RUN_PARAMS values as float32 scalars."""
    return {name: jnp.asarray(float(getattr(config, name)), jnp.float32) for name in RUN_PARAMS}


def group_config(runs: Sequence[TrainConfig]) -> TrainConfig:
    """The one config a program of several runs is built from: the first run's, with each switch
    (:data:`SWITCHES`) on where any run has it on. Raises ValueError if two runs differ in a field
    that is not a run parameter (those need programs of their own)."""
    first = runs[0]
    for i, other in enumerate(runs[1:], 1):
        for f in dataclasses.fields(TrainConfig):
            if f.name not in RUN_FIELDS and getattr(other, f.name) != getattr(first, f.name):
                raise ValueError(
                    f"runs 0 and {i} differ in {f.name} ({getattr(first, f.name)!r} / {getattr(other, f.name)!r}): "
                    f"runs of one program may differ only in {', '.join(RUN_FIELDS)}")
    switched = {}
    for name, off in SWITCHES.items():
        on = [getattr(r, name) for r in runs if getattr(r, name) != off]
        if on:
            switched[name] = on[0]
    return dataclasses.replace(first, seeds=len(runs), **switched)


def run_configs(config: TrainConfig) -> list[TrainConfig]:
    """The runs of ``config``: ``seeds`` copies with seeds ``seed``, ``seed + 1``, ..."""
    return [dataclasses.replace(config, seed=config.seed + i, seeds=1) for i in range(config.seeds)]


class Trainer:
    """The compiled pieces of a run: env, learner, ``init`` and the jitted ``train_chunk``.

    ``runs`` (or ``config.seeds`` > 1): several runs trained in one program, ``jax.vmap``-ed over a
    leading run axis of the whole ``TrainingState``; they may differ in :data:`RUN_PARAMS` and share
    the schedule (env steps, warm-up, update cadence), so "update or not" stays one real branch.
    """

    def __init__(self, config: TrainConfig, runs: Sequence[TrainConfig] | None = None):
        if runs is None and config.seeds > 1:
            runs = run_configs(config.resolved())
        self.runs = None if runs is None else [r.resolved().validate() for r in runs]
        if self.runs is not None:
            config = group_config(self.runs)
        self.config = config = config.resolved().validate()
        self.num_runs = None if self.runs is None else len(self.runs)
        self.env_config = config.env_config()
        self.env = make_env_for(config, self.env_config)
        q_slice, q_scale = task.obs_slice("q")
        self.learner = Learner(
            config.learner_config(), self.env.observation_size, self.env.action_size, config.hidden, config.critic_layer_norm,
            critic_hidden=config.critic_hidden or None,
            critic_joint_angles=(q_slice.start, q_slice.stop, 1.0 / q_scale) if config.critic_joint_features else None,
            input_scale=network_input_scale(config.pos_error_gain),
        )
        self.train_chunk = jax.jit(self._train_chunk, donate_argnums=0)
        self._init_jit = jax.jit(self._init_runs if self.runs is not None else self._init)
        # Several devices: the same chunk, shard_mapped over a 1-D mesh (ddpg_jax/parallel.py).
        self.devices = parallel.resolve_devices(config.devices)
        self.axis_name = None  # the mesh axis inside the per-device program (parallel.per_device_trainer)
        self.mesh = parallel.make_mesh(self.devices)
        self.state_shardings = None  # one device: wherever jit puts the state
        if self.mesh is not None:
            self.state_shardings = parallel.state_shardings(self)
            self.train_chunk = parallel.sharded_chunk(self)
            self._init_jit = parallel.sharded_init(self, self._init_jit)

    # ------------------------------------------------------------------ runs
    def _per_run(self, fn, in_axes=0):
        """``fn`` over the run axis (vmapped) when several runs train at once; ``fn`` itself otherwise."""
        return fn if self.runs is None else jax.vmap(fn, in_axes=in_axes)

    def _shared(self, x):
        """A schedule value all runs share (equal along the run axis): run 0's."""
        return x if self.runs is None else x[0]

    def run_keys(self, seed: int | None = None):
        """The PRNG key of each run: ``PRNGKey(seed)`` (stacked over the runs' own seeds)."""
        if self.runs is None:
            return jax.random.PRNGKey(self.config.seed if seed is None else seed)
        return jnp.stack([jax.random.PRNGKey(r.seed) for r in self.runs])

    # ------------------------------------------------------------------ init
    def init(self, seed: int | None = None) -> TrainingState:
        """The initial state (one jitted program, so the persistent compilation cache serves it)."""
        return self._init_jit(self.run_keys(seed))

    def _init_runs(self, keys) -> TrainingState:
        hparams = jax.tree.map(lambda *x: jnp.stack(x), *[hparams_of(r) for r in self.runs])
        return jax.vmap(self._init)(keys, hparams)

    def _init(self, key, hparams=None) -> TrainingState:
        cfg = self.config
        hp = hparams_of(cfg) if hparams is None else hparams
        key, k_learner, k_env, k_scale = jax.random.split(key, 4)
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, cfg.num_envs))
        learner = self.learner.init(k_learner)
        learner = learner.replace(actor_opt=with_learning_rate(learner.actor_opt, hp["actor_lr"]),
                                  critic_opt=with_learning_rate(learner.critic_opt, hp["critic_lr"]))
        state = TrainingState(
            learner=learner,
            buffer=replay.init(cfg.buffer_size, cfg.num_envs, self.env.observation_size, self.env.action_size),
            env=env_state,
            noise=jnp.zeros((cfg.num_envs, self.env.action_size), jnp.float32),
            noise_scale=self._draw_scales(k_scale, hp),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            hparams=hp,
        )
        if cfg.policy_ema > 0:
            state = state.replace(policy=jax.tree.map(jnp.copy, state.learner.actor))
        # Targets start equal to the online params; the jitted init returns every leaf in its own
        # buffer, as donating the state to train_chunk requires.
        return state

    def _draw_scales(self, key, hp=None, num_envs: int | None = None):
        """(num_envs,) per-env noise factors (default: all the run's envs; a device draws its own)."""
        cfg = self.config
        hp = hparams_of(cfg) if hp is None else hp
        num_envs = cfg.num_envs if num_envs is None else num_envs
        if not cfg.per_env_noise:
            return jnp.ones((num_envs,), jnp.float32)
        return jax.random.uniform(key, (num_envs,), jnp.float32, hp["per_env_noise_min"], 1.0)

    # ------------------------------------------------------------------ schedule
    def noise_std(self, env_steps, hp=None):
        """Exploration std after ``env_steps``: linear from noise_start to noise_end, then flat."""
        hp = hparams_of(self.config) if hp is None else hp
        decay_steps = jnp.maximum(1.0, hp["noise_decay_fraction"] * self.config.env_steps)
        frac = jnp.clip(env_steps.astype(jnp.float32) / decay_steps, 0.0, 1.0)
        return hp["noise_start"] + (hp["noise_end"] - hp["noise_start"]) * frac

    def policy_weight(self, env_steps, hp=None):
        """The newest actor's weight in the deployed policy after env step ``env_steps`` (1-based):
        1 during the warm-up (the actor does not change), then ``max(policy_ema, 1 / k)`` at the
        k-th env step of learning: a running mean of the actors until it reaches ``policy_ema``."""
        hp = hparams_of(self.config) if hp is None else hp
        k = (env_steps - self.config.warmup_env_steps).astype(jnp.float32)
        # policy_ema 0 (a run of a program whose other runs average): the actor itself, weight 1.
        return jnp.where((k >= 1) & (hp["policy_ema"] > 0), jnp.maximum(hp["policy_ema"], 1.0 / jnp.maximum(k, 1.0)), 1.0)

    def policy_actor(self, ts: TrainingState):
        """The actor params (learner layout) of the policy that leaves training: the average with
        ``policy_ema > 0``, else the actor itself (stacked over the runs when several train)."""
        return ts.learner.actor if ts.policy is None else ts.policy

    def plain_actor(self, ts: TrainingState):
        """The plain document-layout params of the policy that leaves training (:meth:`policy_actor`,
        each run's input scale folded in): what checkpoints save as ``actor`` and the export writes."""
        return self._per_run(lambda actor, hp: self.learner.plain_actor_params(actor, self._learner_hp(hp)))(
            self.policy_actor(ts), ts.hparams)

    def _task_weights(self, hp):
        """The reward fields of a run's hparams, as ``ReachEnv.step`` takes them (switched-on terms only)."""
        return {name: (hp[name] > 0 if name == "terminate_on_success" else hp[name]) for name in TASK_PARAMS
                if name not in SWITCHES or task.enabled(getattr(self.env_config, name))}

    def _learner_hp(self, hp):
        """The update's values of a run's hparams (``Learner.update``'s ``hp``)."""
        out = {name: hp[name] for name in LEARNER_PARAMS if name in UPDATE_PARAMS}
        if self.learner.input_scale is not None:
            out["input_scale"] = input_scale_array(hp["pos_error_gain"])
        return out

    # ------------------------------------------------------------------ one env step
    def _env_step(self, ts: TrainingState, _):
        ts, step_metrics, k_update = self._per_run(self._collect)(ts)
        # Learning starts after the warm-up (minibatches are drawn with replacement, so a batch may
        # exceed the rows written so far) once an n-step window fits in the buffer. All runs share
        # the schedule, so this is one branch for all of them, not a select of both.
        cfg = self.config
        env_steps = self._shared(ts.env_steps)
        learn = ((env_steps > cfg.warmup_env_steps) & (env_steps % cfg.update_every == 0)
                 & (self._shared(ts.buffer.filled) >= cfg.n_step))
        learner, lmetrics = jax.lax.cond(learn, self._per_run(self._updates), self._per_run(self._no_updates),
                                         ts.learner, ts.buffer, k_update, ts.hparams)
        ts = ts.replace(learner=learner)
        if ts.policy is not None:
            average = lambda policy, actor, steps, hp: soft_update(policy, actor, self.policy_weight(steps, hp))  # noqa: E731
            ts = ts.replace(policy=self._per_run(average)(ts.policy, learner.actor, ts.env_steps, ts.hparams))
        learned = learn.astype(jnp.float32)
        step_metrics = {**step_metrics, "learned": learned if self.runs is None else jnp.full((self.num_runs,), learned), **lmetrics}
        if self.axis_name is not None:  # per-device sums and means -> those of all envs
            step_metrics = parallel.global_step_metrics(step_metrics, self.axis_name)
        return ts, step_metrics

    def _collect(self, ts: TrainingState):
        """One run's env step: act with exploration noise, step the envs, store the transitions."""
        cfg, hp = self.config, ts.hparams
        key, k_noise, k_warm, k_scale, k_update = jax.random.split(ts.key, 5)
        # On several devices each draws its own noise and minibatches; the carried key stays replicated.
        k_noise, k_warm, k_scale, k_update = parallel.device_keys((k_noise, k_warm, k_scale, k_update), self.axis_name)
        obs = ts.env.obs
        std = self.noise_std(ts.env_steps, hp)
        eps = jax.random.normal(k_noise, ts.noise.shape)
        if cfg.noise_type == "ou":
            noise = ts.noise - cfg.ou_theta * ts.noise + std * eps
        else:
            noise = std * eps
        action = self.learner.policy(ts.learner.actor, obs, self._learner_hp(hp)) + noise * ts.noise_scale[:, None]
        warm = ts.env_steps < cfg.warmup_env_steps
        random_action = jax.random.uniform(k_warm, action.shape, jnp.float32, -1.0, 1.0)
        action = jnp.clip(jnp.where(warm, random_action, action), -1.0, 1.0)

        weights = self._task_weights(hp)
        env_state = jax.vmap(lambda s, a: self.env.step(s, a, weights))(ts.env, action)
        done = (env_state.terminated + env_state.truncated) > 0
        buffer = replay.insert(
            ts.buffer, obs, action, hp["reward_scale"] * env_state.reward, env_state.info["final_obs"], env_state.terminated,
            env_state.truncated, env_state.info["achieved"], env_state.metrics["tcp_speed"],
        )
        noise = jnp.where(done[:, None], 0.0, noise)
        noise_scale = jnp.where(done, self._draw_scales(k_scale, hp, ts.noise_scale.shape[0]), ts.noise_scale)
        ts = ts.replace(env=env_state, buffer=buffer, noise=noise, noise_scale=noise_scale, key=key, env_steps=ts.env_steps + 1)

        m = env_state.metrics
        step_metrics = {
            "reward": jnp.mean(env_state.reward),
            "dist": jnp.mean(m["dist"]),
            "episodes": jnp.sum(m["episode_done"]),
            "episode_return_sum": jnp.sum(m["episode_return"]),
            "episode_success_sum": jnp.sum(m["episode_success"]),
            "nonfinite": jnp.sum(m["nonfinite"]),
            "noise_std": std,
        }
        return ts, step_metrics, k_update

    def _updates(self, learner: LearnerState, buffer, key, hp):
        lhp = self._learner_hp(hp)

        def one(carry, k):
            k_batch, k_target = jax.random.split(k)
            return self.learner.update(carry, self.sample(buffer, k_batch, hp), k_target, hp=lhp)

        learner, metrics = jax.lax.scan(one, learner, jax.random.split(key, self.config.updates_per_event))
        return learner, {
            "critic_loss": jnp.mean(metrics["critic_loss"]),
            "actor_loss": jnp.nanmean(metrics["actor_loss"]),
            "q_mean": jnp.mean(metrics["q_mean"]),
        }

    def sample(self, buffer, key, hp=None):
        """One minibatch: 1-step, n-step, or n-step with hindsight goals; then, with
        ``turn_augmentation``, joint angles re-expressed a whole turn away (:func:`replay.shift_turns`)."""
        hp = hparams_of(self.config) if hp is None else hp
        if self.config.turn_augmentation > 0:
            key, k_turns = jax.random.split(key)
            q_slice, q_scale = task.obs_slice("q")
            low, high = task.sample_range(self.env.q_min, self.env.q_max, self.env_config)
            return replay.shift_turns(self._sample(buffer, key, hp), k_turns, self.config.turn_augmentation, q_slice, q_scale, low, high)
        return self._sample(buffer, key, hp)

    def _sample(self, buffer, key, hp=None):
        cfg = self.config
        hp = hparams_of(cfg) if hp is None else hp
        if cfg.hindsight_fraction > 0:
            pos_slice, pos_scale = task.obs_slice("tcp_pos_error")
            reach = self.env.reach
            env_cfg = dataclasses.replace(self.env_config, **self._task_weights(hp))

            def goal_terms(dist, speed):
                terms, success = task.goal_terms(dist, speed, reach, env_cfg, jnp)
                return hp["reward_scale"] * terms, success

            return replay.sample_hindsight(
                buffer, key, cfg.batch_size, cfg.n_step, hp["gamma"], cfg.hindsight_fraction, cfg.hindsight_window,
                pos_slice, goal_terms, pos_scale,
            )
        if cfg.n_step == 1:
            return replay.sample(buffer, key, cfg.batch_size)
        return replay.sample_n_step(buffer, key, cfg.batch_size, cfg.n_step, hp["gamma"])

    def _no_updates(self, learner, buffer, key, hp):
        nan = jnp.full((), jnp.nan, jnp.float32)
        return learner, {"critic_loss": nan, "actor_loss": nan, "q_mean": nan}

    def _train_chunk(self, ts: TrainingState):
        ts, per_step = jax.lax.scan(self._env_step, ts, None, length=self.config.chunk_steps)
        # One run's chunk metrics from its (chunk_steps,) per-step values; several runs: each its own.
        return ts, self._per_run(chunk_metrics, in_axes=(1, 0))(per_step, ts.learner.updates)


def chunk_metrics(per_step: dict, updates) -> dict:
    """A chunk's logged figures (:data:`CHUNK_METRICS`) from one run's per-step metrics."""
    episodes = jnp.sum(per_step["episodes"])
    safe = jnp.maximum(episodes, 1.0)
    learned = per_step["learned"] > 0

    def masked_mean(x):
        return jnp.sum(jnp.where(learned & jnp.isfinite(x), x, 0.0)) / jnp.maximum(jnp.sum(learned & jnp.isfinite(x)), 1)

    return {
        "reward": jnp.mean(per_step["reward"]),
        "dist": jnp.mean(per_step["dist"]),
        "episodes": episodes,
        "episode_return": jnp.where(episodes > 0, jnp.sum(per_step["episode_return_sum"]) / safe, jnp.nan),
        "success_rate": jnp.where(episodes > 0, jnp.sum(per_step["episode_success_sum"]) / safe, jnp.nan),
        "nonfinite": jnp.sum(per_step["nonfinite"]),
        "critic_loss": jnp.where(jnp.any(learned), masked_mean(per_step["critic_loss"]), jnp.nan),
        "actor_loss": jnp.where(jnp.any(learned), masked_mean(per_step["actor_loss"]), jnp.nan),
        "q_mean": jnp.where(jnp.any(learned), masked_mean(per_step["q_mean"]), jnp.nan),
        "noise_std": per_step["noise_std"][-1],
        "updates": updates,
    }


def make_env_for(config: TrainConfig, env_config=None):
    """The training env of a config (auto-reset on)."""
    env_config = env_config if env_config is not None else make_config(config.task)
    from pathlib import Path

    if Path(config.robot).suffix == ".toml":
        return make_env(config.robot, backend=config.backend, task=config.task, config=env_config)
    return make_env(f"{config.robot}-{config.task}", backend=config.backend, config=env_config)


def network_input_scale(pos_error_gain: float) -> tuple[float, ...] | None:
    """Per-feature factors of the networks' input: ``pos_error_gain`` on the TCP position error,
    1 elsewhere (None when the gain is 1)."""
    if pos_error_gain == 1.0:
        return None
    scale = [1.0] * task.OBS_SIZE
    pos = task.obs_slice("tcp_pos_error")[0]
    scale[pos] = [float(pos_error_gain)] * (pos.stop - pos.start)
    return tuple(scale)


def input_scale_array(pos_error_gain):
    """:func:`network_input_scale` of a (traced) gain, as a float32 array."""
    pos = task.obs_slice("tcp_pos_error")[0]
    mask = jnp.zeros((task.OBS_SIZE,), bool).at[pos].set(True)
    return jnp.where(mask, jnp.asarray(pos_error_gain, jnp.float32), jnp.float32(1.0))


def eval_env_config(env_config):
    """Evaluation semantics: the same task, fixed horizon, no early stop."""
    return dataclasses.replace(env_config, terminate_on_success=False)


def update_to_data_ratio(updates: int, batch_size: int, transitions: int) -> float:
    return updates * batch_size / max(transitions, 1)


__all__ = ["TrainConfig", "TrainingState", "Trainer", "preset_config"]
