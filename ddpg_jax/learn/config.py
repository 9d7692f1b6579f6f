"""The training configuration: ``TrainConfig``, its presets, the machine's auto values, validation.

``TrainConfig`` holds the task's settings as ``env`` (a :class:`~ddpg_jax.envs.task.ReachConfig`) and
the update's as ``learner`` (a :class:`~ddpg_jax.learn.learner.LearnerConfig`), each defined once in its own
module; the command line shows every field under its own name (``--w-precision``, ``--gamma``). A
field's default is set once: in its dataclass, or, where the trainer's default preset differs
from the document's task or update, in :data:`TRAINING_TASK` / :data:`TRAINING_LEARNER`. The other
presets (``document``, ``cpu``) are overrides in :data:`PRESETS`.

Units: one *env step* is one vectorised step of all ``num_envs`` environments (``num_envs``
transitions); ``total_steps`` counts transitions; ``updates_per_step`` is critic updates per env step.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any, Sequence

import jax
import tyro

from ddpg_jax.core import checks
from ddpg_jax.envs import BACKENDS, TASKS, task
from ddpg_jax.envs.task import ReachConfig, eval_env_config  # noqa: F401  (eval_env_config: its old home; task owns it)
from ddpg_jax.learn import buffer, parallel
from ddpg_jax.learn.learner import KIN_TERMS, LearnerConfig

NOISE_TYPES = ("gaussian", "ou")
AUTO_ENV_STEPS_GPU = 7_813
"""The auto length on a GPU in env steps (more envs bring more data to the same number of updates)."""
AUTO_TOTAL_STEPS_CPU = 4_096
"""The auto length on a CPU-only machine in transitions: a smoke run of the whole pipeline."""
AUTO_TOTAL_STEPS_CPU_PRESET = 1_250_000
"""The auto length of ``--preset cpu`` in transitions."""
AUTO_BATCH_GPU = 8192
AUTO_BATCH_CPU = 256
AUTO_UPDATES_GPU = 8
AUTO_UPDATES_CPU_MAX = 4

TRAINING_TASK = ReachConfig(timeout_penalty=0.0, w_precision=2.0, w_kernel=2.0, terminate_on_success=False, success_bonus=0.0)
"""The default preset's task: the document's, with a time-out that bootstraps, the precision and kernel
terms, and episodes that run their whole horizon (no success bonus): the arm is paid for every step
near the goal, as the evaluation scores it (docs/training-notes.md)."""
TRAINING_LEARNER = LearnerConfig(gamma=0.97, tau=0.01, actor_lr=3e-4, max_grad_norm=10.0, preactivation_penalty=1.0, critic_v_min=-300.0)
"""The default preset's update: the document's, retuned for thousands of envs (docs/training-notes.md)."""


def on_gpu() -> bool:
    """Whether JAX's default backend is an accelerator (the auto sizes and lengths follow it)."""
    return jax.default_backend() != "cpu"


def auto_batch_size(num_envs: int, gpu: bool) -> int:
    """The batch of ``--batch-size 0``: on a GPU 8 transitions per env as a power of two, from 256
    to 8,192; on a CPU 256, where an update's cost grows with the batch."""
    if not gpu:
        return AUTO_BATCH_CPU
    return int(min(AUTO_BATCH_GPU, max(AUTO_BATCH_CPU, 2 ** math.ceil(math.log2(8 * num_envs)))))


def auto_updates_per_step(num_envs: int, batch_size: int, gpu: bool) -> float:
    """The updates per env step of ``--updates-per-step 0``: 8 on a GPU; on a CPU about 16 sampled
    per collected transition, from 1 to 4 updates per env step."""
    if gpu:
        return float(AUTO_UPDATES_GPU)
    return float(min(AUTO_UPDATES_CPU_MAX, max(1, round(16 * num_envs / batch_size))))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; ``--help`` shows every field. Counts are integers."""

    # --------------------------------------------------------------- what to train
    robot: str = "ur5e"
    """ur5e, aubo_i5 or a D-H table (.toml)."""
    task: str = "reach"
    """reach, track (moving goal) or pose."""
    backend: str = "mjx"
    """mjx, rigid or kinematic physics."""
    preset: str = "default"
    """default (GPU), document or cpu."""
    seed: int = 0
    """Seed of everything random in the run."""
    seeds: int = 1
    """Runs trained at once, seeds --seed + i."""
    env: Annotated[ReachConfig, tyro.conf.OmitArgPrefixes] = TRAINING_TASK
    """The task: reward terms, success test, goals (docs/task.md)."""
    learner: Annotated[LearnerConfig, tyro.conf.OmitArgPrefixes] = TRAINING_LEARNER
    """The update: algorithm, discount, learning rates, critic."""

    # --------------------------------------------------------------- sizes and length
    num_envs: int = 8
    """Parallel environments (1024+ on a GPU)."""
    total_steps: int = 0
    """Transitions to train (0 = auto)."""
    batch_size: int = 0
    """Minibatch size (0 = the machine's)."""
    updates_per_step: float = 0.0
    """Updates per env step (0 = auto)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions."""
    warmup_steps: int = 2048
    """Random-action transitions first."""
    chunk_steps: int = 50
    """Env steps per jitted chunk."""

    # --------------------------------------------------------------- data and networks
    n_step: int = 5
    """Steps summed before bootstrapping."""
    reward_scale: float = 1.0
    """Factor on the rewards replayed."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of actor and critic."""
    critic_hidden: tuple[int, ...] = ()
    """Critic widths (none = --hidden)."""
    critic_layer_norm: bool = True
    """LayerNorm before each critic ReLU."""
    critic_joint_features: bool = True
    """The critic sees sin, cos of joints."""
    pos_error_gain: float = 4.0
    """Gain on the TCP position error seen."""
    hindsight_fraction: float = 0.0
    """Share of a batch given later goals."""
    hindsight_window: int = 50
    """Later goals from up to N steps on."""
    turn_augmentation: float = 0.5
    """Chance a joint moves a whole turn."""
    policy_ema: float = 0.005
    """EMA rate of the deployed actor."""

    # --------------------------------------------------------------- exploration
    noise_type: str = "gaussian"
    """Noise: gaussian or ou."""
    noise_start: float = 0.3
    """Exploration noise std at the start."""
    noise_end: float = 0.04
    """Exploration noise std at the end."""
    noise_decay_fraction: float = 0.7
    """Share of the run the std decays over."""
    per_env_noise: bool = True
    """A noise factor per env and episode."""
    per_env_noise_min: float = 0.1
    """Smallest per-env noise factor."""
    ou_theta: float = 0.15
    """OU noise mean reversion per step."""

    # --------------------------------------------------------------- evaluation and bookkeeping
    eval_episodes: int = 1000
    """Pairs of the final evaluation."""
    eval_seed: int = 12345
    """Seed of the evaluation pairs."""
    eval_every: int = 0
    """Evaluate every N chunks (0 = end)."""
    rollout_episodes: int = 8
    """Episodes of the last rollout (0 = none)."""
    checkpoint_every: int = 20
    """Save a checkpoint every N chunks."""
    devices: int | str = 1
    """Devices, data parallel: a count or all."""

    # --------------------------------------------------------------- fields by name
    def flat(self) -> dict[str, Any]:
        """Every field by its own name (the task's and the update's next to the trainer's)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in NESTED}
        for part in NESTED:
            out.update(dataclasses.asdict(getattr(self, part)))
        return out

    def get(self, name: str) -> Any:
        """The value of field ``name``, wherever it lives."""
        part = owner(name)
        return getattr(self if part is None else getattr(self, part), name)

    def replace(self, **fields) -> "TrainConfig":
        """A copy with fields changed by their own names (``w_precision=1``, ``gamma=0.9``, ``seeds=3``)."""
        parts: dict[str, dict] = {part: {} for part in NESTED}
        own = {}
        for name, value in fields.items():
            part = owner(name)
            (own if part is None else parts[part])[name] = value
        changes = {part: dataclasses.replace(getattr(self, part), **values) for part, values in parts.items() if values}
        return dataclasses.replace(self, **own, **changes)

    @classmethod
    def from_fields(cls, **fields) -> "TrainConfig":
        """The default preset's config with fields given by their own names."""
        return cls().replace(**fields)

    # --------------------------------------------------------------- derived
    def resolved(self) -> "TrainConfig":
        """A copy with the auto values (0) of ``total_steps``, ``batch_size`` and ``updates_per_step``
        replaced by this machine's; given values are kept."""
        gpu = on_gpu()
        changes = {}
        if self.total_steps == 0:
            changes["total_steps"] = (
                AUTO_TOTAL_STEPS_CPU_PRESET if self.preset == "cpu" else AUTO_ENV_STEPS_GPU * self.num_envs if gpu else AUTO_TOTAL_STEPS_CPU
            )
        batch = self.batch_size or auto_batch_size(self.num_envs, gpu)
        if self.batch_size == 0:
            changes["batch_size"] = batch
        if self.updates_per_step == 0:
            changes["updates_per_step"] = auto_updates_per_step(self.num_envs, batch, gpu)
        return dataclasses.replace(self, **changes) if changes else self

    def auto_choices(self) -> str | None:
        """One line naming the values ``resolved`` chose for the auto fields of this config, or None."""
        done = self.resolved()
        chosen = [
            f"{name.replace('_', ' ')} {getattr(done, name):g}"
            for name in ("batch_size", "updates_per_step", "total_steps")
            if getattr(self, name) == 0
        ]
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

    def env_config(self) -> ReachConfig:
        """The training task: ``env`` with the task's own settings (``--task``) where ``env`` leaves them at their defaults."""
        base = ReachConfig()
        return dataclasses.replace(self.env, **{k: v for k, v in TASKS[self.task].items() if getattr(self.env, k) == getattr(base, k)})

    # --------------------------------------------------------------- validation
    def validate(self) -> "TrainConfig":
        """Refuse bad input before anything is compiled; the message names the flag and what is allowed."""

        def bad(field, allowed):  # the flag's name and what is allowed (ddpg_jax.core.checks.FLAG)
            checks.fail(self, field, allowed)

        if self.preset not in PRESETS:
            bad("preset", f"one of {list(PRESETS)}")
        if self.task not in TASKS:
            bad("task", f"one of {sorted(TASKS)}")
        for name in ("goal_mode", "pose_task"):  # what the task is, not a weight
            value = TASKS[self.task].get(name, getattr(ReachConfig(), name))
            if getattr(self.env, name) not in (value, getattr(ReachConfig(), name)):
                raise ValueError(
                    f"--{name.replace('_', '-')}={getattr(self.env, name)!r} is not allowed with --task {self.task}: "
                    f"the task sets it ({value!r}); choose the task instead"
                )
        self.env_config().validate()
        self.learner.validate()
        if self.backend not in BACKENDS or self.backend == "cpu":
            bad("backend", "mjx, rigid or kinematic (the C MuJoCo backend is for evaluation and real time)")
        if self.noise_type not in NOISE_TYPES:
            bad("noise_type", f"one of {list(NOISE_TYPES)}")
        if not checks.is_int(self.total_steps) or self.total_steps < 0:
            bad("total_steps", "a positive integer (or 0 for the machine's default length)")
        for field in ("num_envs", "buffer_size", "chunk_steps", "eval_episodes", "n_step", "seeds"):
            value = getattr(self, field)
            if not checks.is_int(value) or value <= 0:
                bad(field, "a positive integer")
        if not checks.is_int(self.batch_size) or self.batch_size < 0:
            bad("batch_size", "a positive integer (or 0 for this machine's default)")
        for field in ("warmup_steps", "eval_every", "checkpoint_every", "rollout_episodes"):
            value = getattr(self, field)
            if not checks.is_int(value) or value < 0:
                bad(field, "an integer >= 0")
        if self.buffer_size < self.num_envs:
            bad("buffer_size", f"at least --num-envs ({self.num_envs}): one env step must fit")
        capacity = buffer.slots_for(self.buffer_size, self.num_envs) * self.num_envs
        if self.seeds > 1 and str(self.devices).strip() != "1":
            bad(
                "seeds",
                f"1 with --devices {self.devices} (several runs train in one program on one device; run one process per device instead)",
            )
        devices = parallel.resolve_devices(self.devices)  # refuses a bad --devices itself
        if self.num_envs % devices:
            bad("num_envs", f"a multiple of --devices ({devices}): every device steps num_envs / devices envs")
        if self.batch_size % devices:
            bad("batch_size", f"a multiple of --devices ({devices}): every device samples batch_size / devices per update")
        if self.n_step > capacity // self.num_envs:
            bad("n_step", f"at most the replay buffer's {capacity // self.num_envs} env steps per env (--buffer-size / --num-envs)")
        if self.batch_size > capacity:
            bad("batch_size", f"at most the replay capacity ({capacity} transitions: --buffer-size rounded down to whole env steps)")
        if not 0.0 <= self.policy_ema <= 1.0:
            bad("policy_ema", "a number in [0, 1] (0 = deploy the actor itself, 1 = the same)")
        for field in ("reward_scale", "pos_error_gain"):
            if not getattr(self, field) > 0:
                bad(field, "a positive number")
        ups = self.updates_per_step
        if ups != 0 and (not ups > 0 or (ups >= 1 and ups != int(ups)) or (ups < 1 and abs(1 / ups - round(1 / ups)) > 1e-6)):
            bad("updates_per_step", "an integer >= 1 or a fraction 1/k such as 0.5 or 0.25 (or 0 for this machine's default)")
        if not (0 <= self.noise_end <= self.noise_start):
            bad("noise_end", f"in [0, --noise-start ({self.noise_start})]")
        if not 0 < self.noise_decay_fraction <= 1:
            bad("noise_decay_fraction", "in (0, 1]")
        if not 0 <= self.per_env_noise_min <= 1:
            bad("per_env_noise_min", "in [0, 1]")
        if not self.hidden or any(not checks.is_int(h) or h <= 0 for h in self.hidden):
            bad("hidden", "one or more positive layer widths")
        if any(not checks.is_int(h) or h <= 0 for h in self.critic_hidden):
            bad("critic_hidden", "positive layer widths (or none: the same as --hidden)")
        if not 0 <= self.hindsight_fraction <= 1:
            bad("hindsight_fraction", "in [0, 1]")
        if not 0 <= self.turn_augmentation <= 1:
            bad("turn_augmentation", "a probability in [0, 1] (0 = off)")
        if not checks.is_int(self.hindsight_window) or self.hindsight_window <= 0:
            bad("hindsight_window", "a positive integer")
        kin_on = [f for f in KIN_TERMS if getattr(self.learner, f)]
        if kin_on and self.env_config().action_mode != "position":
            field = kin_on[0]
            checks.fail(self.learner, field, "0 with --action-mode torque (the kinematic terms model the position servo's target)")
        if self.hindsight_fraction > 0:
            why = task.relabel_unsupported(self.env_config())
            if why:
                bad("hindsight_fraction", f"0 for this task: hindsight goals do not support {why}")
        return self


NESTED = ("env", "learner")
"""The parts of a TrainConfig that are configs of their own modules."""
_OWNERS = {f.name: part for part, cls in (("env", ReachConfig), ("learner", LearnerConfig)) for f in dataclasses.fields(cls)}


def owner(name: str) -> str | None:
    """Where field ``name`` lives: ``"env"``, ``"learner"``, or None (TrainConfig itself); unknown names raise."""
    if name in _OWNERS:
        return _OWNERS[name]
    if name in {f.name for f in dataclasses.fields(TrainConfig)} and name not in NESTED:
        return None
    raise ValueError(f"{name!r} is not a training config field; allowed: {', '.join(sorted(field_names()))}")


def field_names() -> list[str]:
    """Every field's own name (the command-line flags without the dashes)."""
    return [*(f.name for f in dataclasses.fields(TrainConfig) if f.name not in NESTED), *_OWNERS]


# ------------------------------------------------------------------------------- presets
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "document": dict(
        env=ReachConfig(),
        learner=LearnerConfig(policy_delay=2),
        batch_size=256,
        noise_start=0.3,
        noise_end=0.04,
        per_env_noise=False,
        updates_per_step=0.5,
        warmup_steps=1000,
        critic_layer_norm=False,
        n_step=1,
        critic_joint_features=False,
        pos_error_gain=1.0,
        turn_augmentation=0.0,
        policy_ema=0.0,
    ),
    "cpu": dict(
        backend="rigid",
        num_envs=64,
        hidden=(256, 256),
        critic_hidden=(128, 128),
        batch_size=128,
        env=dataclasses.replace(TRAINING_TASK, sample_fraction=0.3125),
        learner=dataclasses.replace(TRAINING_LEARNER, kin_guide=10.0),
    ),
}
"""Each preset's overrides of the default one: ``document`` is the source document's table (its task
and update as ``ReachConfig`` and ``LearnerConfig`` define them), ``cpu`` a run that learns on a
laptop's cores in minutes (the rigid-body twin, whose policy runs unchanged on C MuJoCo, on the
central 5/16 of each joint's range; the document's actor, a smaller critic; the kinematic guide)."""


def default_preset() -> str:
    """The preset a command that names none uses: ``default`` on a GPU, ``cpu`` on a CPU-only machine."""
    return "default" if on_gpu() else "cpu"


def preset_config(preset: str = "default", **fields) -> TrainConfig:
    """The preset's config with fields given by their own names."""
    if preset not in PRESETS:
        raise ValueError(f"--preset={preset!r} is not allowed: one of {list(PRESETS)}")
    return dataclasses.replace(TrainConfig(), preset=preset, **PRESETS[preset]).replace(**fields)


# ------------------------------------------------------------------------------- runs of one program
TASK_PARAMS = (
    "w_distance",
    "w_precision",
    "w_action_change",
    "w_action",
    "w_settle",
    "w_kernel",
    "w_orientation",
    "w_joint_range",
    "success_bonus",
    "hold_bonus",
    "terminate_on_success",
    "action_exponent",
)
LEARNER_PARAMS = (
    "gamma",
    "tau",
    "target_noise",
    "target_noise_clip",
    "preactivation_penalty",
    "smoothness_penalty",
    "kin_guide",
    "kin_guide_kernel",
    "kin_value",
    "actor_lr",
    "critic_lr",
    "pos_error_gain",
)
LOOP_PARAMS = ("noise_start", "noise_end", "noise_decay_fraction", "per_env_noise_min", "reward_scale", "policy_ema")
RUN_PARAMS = TASK_PARAMS + LEARNER_PARAMS + LOOP_PARAMS
"""Fields that change no shape: the runs of one program may each have their own value (carried in
``TrainingState.hparams``); every other field must be the same for all of them."""
SWITCHES = {
    "hold_bonus": 0.0,
    "w_precision": 0.0,
    "w_settle": 0.0,
    "w_kernel": 0.0,
    "w_action": 0.0,
    "action_exponent": 1.0,
    "w_orientation": 0.0,
    "w_joint_range": 0.0,
    "preactivation_penalty": 0.0,
    "smoothness_penalty": 0.0,
    "kin_guide": 0.0,
    "kin_guide_kernel": 0.0,
    "kin_value": 0.0,
    "policy_ema": 0.0,
    "pos_error_gain": 1.0,
}
"""Run parameters whose value here leaves their part out of the program; runs of one program share
the part (it is in where any run needs it, and a run with the value here computes it as a no-op)."""
RUN_FIELDS = ("seed", "seeds") + RUN_PARAMS
"""The fields in which the runs of one program may differ."""


def group_config(runs: Sequence[TrainConfig]) -> TrainConfig:
    """The one config a program of several runs is built from: the first run's, with each switch
    (:data:`SWITCHES`) on where any run has it on. Raises ValueError if two runs differ in a field
    that is not a run parameter (those need programs of their own)."""
    first = runs[0].flat()
    for i, run in enumerate(runs[1:], 1):
        other = run.flat()
        for name, value in first.items():
            if name not in RUN_FIELDS and other[name] != value:
                raise ValueError(
                    f"runs 0 and {i} differ in {name} ({value!r} / {other[name]!r}): "
                    f"runs of one program may differ only in {', '.join(RUN_FIELDS)}"
                )
    switched = {}
    for name, off in SWITCHES.items():
        on = [run.get(name) for run in runs if run.get(name) != off]
        if on:
            switched[name] = on[0]
    return runs[0].replace(seeds=len(runs), **switched)


def run_configs(config: TrainConfig) -> list[TrainConfig]:
    """The runs of ``config``: ``seeds`` copies with seeds ``seed``, ``seed + 1``, ..."""
    return [dataclasses.replace(config, seed=config.seed + i, seeds=1) for i in range(config.seeds)]


def task_weights(env_config: ReachConfig, hp: dict) -> dict:
    """The reward fields of a run's hparams as ``ReachEnv.step`` takes them: the task's run parameters
    whose terms ``env_config`` switches on (``terminate_on_success`` as a bool)."""
    return {
        name: (hp[name] > 0 if name == "terminate_on_success" else hp[name])
        for name in TASK_PARAMS
        if name not in SWITCHES or getattr(env_config, name) != SWITCHES[name]
    }


def update_to_data_ratio(updates: int, batch_size: int, transitions: int) -> float:
    """Sampled transitions per collected one: updates x batch size / transitions."""
    return updates * batch_size / max(transitions, 1)


__all__ = ["TrainConfig", "PRESETS", "preset_config", "default_preset", "RUN_PARAMS", "group_config", "run_configs"]
