"""The reach task, defined once for every backend.

Everything here is written over an array namespace ``xp`` (``numpy`` or ``jax.numpy``) so the
MJX env, the kinematic twin and the C MuJoCo twin (and through the export metadata, any CPU
consumer) compute the same observation, action rule, reward and flags from the same state.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ddpg_jax.core import checks
from ddpg_jax.model import rotations

# --------------------------------------------------------------------------------------------
# Observation: order and scalings, the single definition reused by export and real-time runner.
# --------------------------------------------------------------------------------------------
OBS_LAYOUT: tuple[tuple[str, int, float, str], ...] = (
    ("q", 6, 1.0 / math.pi, "joint angles [rad] / pi"),
    ("qdot", 6, 1.0 / (2.0 * math.pi), "joint velocities [rad/s] / (2 pi)"),
    ("tcp_pos_error", 3, 1.0, "TCP position minus goal position [m], base frame"),
    ("tcp_rot_error", 3, 1.0, "rotation vector of R_goal R_tcp^T [rad], base frame"),
    ("prev_action", 6, 1.0, "previous normalised action in [-1, 1]"),
)
OBS_SIZE = sum(size for _, size, _, _ in OBS_LAYOUT)
ACTION_SIZE = 6
ORIENTATION_ERROR_CONVENTION = "rotvec(R_goal @ R_tcp.T): axis * angle, angle in [0, pi], base frame"


def obs_slice(name: str) -> tuple[slice, float]:
    """Where part ``name`` of the observation lies in :data:`OBS_LAYOUT`, and its scale."""
    start = 0
    for part, size, scale, _ in OBS_LAYOUT:
        if part == name:
            return slice(start, start + size), scale
        start += size
    raise KeyError(f"{name!r} is not part of the observation; parts: {[p for p, *_ in OBS_LAYOUT]}")


GRAVITY = 9.81
ACTION_MODES = ("position", "torque")
GOAL_MODES = ("fixed", "moving")
MJX_VARIANTS = ("full", "no_limits", "lean")
"""What the MJX backend's model computes (the flags: ``ddpg_jax.envs.reach.MJX_DISABLED``): ``full``, the generated
model as C MuJoCo steps it; ``no_limits``, without joint-limit constraint rows, so MJX skips its constraint solver
(the same trajectories while every joint stays within its range: the servo targets are clipped to it, but an
underdamped servo can carry a joint driven to its limit past it); ``lean``, ``no_limits`` without gravity and its
compensation (every link is compensated, so they cancel), springs and dampers (none in the model)."""
MJX_PHYSICS = MJX_VARIANTS + tuple(f"warp:{v}" for v in MJX_VARIANTS)
"""``ReachConfig.mjx_physics``: a variant on MJX's JAX implementation, or ``warp:<variant>`` on MuJoCo Warp (MJX's
``impl="warp"``: needs the ``warp-lang`` package and, for speed, an NVIDIA GPU). Other backends ignore it
(docs/benchmarks.md#physics-speed)."""


def mjx_parts(mjx: str) -> tuple[str, str]:
    """``ReachConfig.mjx_physics`` as (MJX implementation, model variant): ``"warp:lean"`` -> ``("warp", "lean")``, ``"full"`` -> ``("jax", "full")``."""
    impl, _, variant = mjx.rpartition(":")
    return impl or "jax", variant


SUCCESS_RADIUS = 0.02
"""The success radius [m] (the document's 0.02 m, section 2.3): ``ReachConfig``'s default, declared once;
everything else (evaluation, diagnostics, real time, export metadata) reads a task config's."""


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    """The reach task's settings. Defaults are the document's (sections 2.2-2.3 and 4.2)."""

    physics_dt: float = 1.0 / 240.0
    """Physics step [s]."""
    decimation: int = 4
    """Physics steps per control step."""
    horizon: int = 150
    """Control steps per episode."""
    action_mode: str = "position"
    """position or torque."""
    goal_mode: str = "fixed"
    """fixed or moving (a goal on a path)."""
    goal_speed: float = 0.1
    """Moving goal speed [m/s]."""
    min_goal_distance: float = 0.15
    """Least goal distance from start [m]."""
    sample_fraction: float = 1.0
    """Share of joint ranges sampled."""
    goal_candidates: int = 16
    """Tries per reset for a far goal."""
    success_radius: float = SUCCESS_RADIUS
    """Success: TCP this near the goal [m]."""
    settle_speed: float = 0.05
    """Success: TCP slower than this [m/s]."""
    pose_task: bool = False
    """Success needs the orientation too."""
    orientation_tolerance_deg: float = 10.0
    """Pose task tolerance [deg]."""
    terminate_on_success: bool = True
    """Training episodes end on success."""
    payload_mass_max: float = 0.0
    """Largest random flange payload [kg]."""
    w_distance: float = 3.0
    """Weight of the distance term."""
    w_action_change: float = 0.05
    """Weight of the action-change term."""
    w_action: float = 0.0
    """Weight of the action-magnitude term."""
    success_bonus: float = 100.0
    """Reward on the first success."""
    hold_bonus: float = 0.0
    """Reward per reached, settled step."""
    timeout_penalty: float = 50.0
    """Time-out penalty (>0: terminal)."""
    w_precision: float = 0.0
    """Weight of the precision term."""
    precision_scale: float = 0.01
    """Precision term: log beyond this [m]."""
    w_settle: float = 0.0
    """Weight of the settle term."""
    settle_scale: float = 0.05
    """Settle term fade distance [m]."""
    w_kernel: float = 0.0
    """Weight of the kernel term."""
    action_exponent: float = 1.0
    """Step rule exponent: sign(a) |a|^p."""
    w_orientation: float = 0.0
    """Weight of the orientation term."""
    w_joint_range: float = 0.0
    """Weight of the joint-range penalty."""
    joint_range_margin: float = 0.1
    """Share of range the penalty acts on."""
    normalize_terms: bool = False
    """Normalise terms before weighting."""
    mjx_physics: str = "full"
    """full, no_limits, lean; warp:NAME."""

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.decimation

    def validate(self) -> "ReachConfig":
        """Raise ``ValueError`` (a ``FieldError``) naming the bad field (as its command-line flag) and what is allowed; return self."""
        return checks.check(
            self,
            [
                ("physics_dt", self.physics_dt > 0 and math.isfinite(self.physics_dt), "> 0"),
                ("decimation", checks.is_int(self.decimation) and self.decimation >= 1, "an integer >= 1"),
                ("horizon", checks.is_int(self.horizon) and self.horizon >= 1, "an integer >= 1"),
                ("action_mode", self.action_mode in ACTION_MODES, f"one of {list(ACTION_MODES)}"),
                ("goal_mode", self.goal_mode in GOAL_MODES, f"one of {list(GOAL_MODES)}"),
                ("mjx_physics", self.mjx_physics in MJX_PHYSICS, f"one of {list(MJX_PHYSICS)}"),
                ("goal_speed", self.goal_speed >= 0 and math.isfinite(self.goal_speed), "a finite speed >= 0 [m/s]"),
                ("min_goal_distance", self.min_goal_distance >= 0, ">= 0"),
                ("sample_fraction", 0 < self.sample_fraction <= 1, "in (0, 1]"),
                ("goal_candidates", checks.is_int(self.goal_candidates) and self.goal_candidates >= 1, "an integer >= 1"),
                ("success_radius", self.success_radius > 0, "> 0"),
                ("settle_speed", self.settle_speed > 0, "> 0"),
                ("orientation_tolerance_deg", 0 < self.orientation_tolerance_deg <= 180, "in (0, 180]"),
                ("payload_mass_max", self.payload_mass_max >= 0, ">= 0"),
                ("joint_range_margin", 0 < self.joint_range_margin <= 1, "in (0, 1]"),
                ("timeout_penalty", self.timeout_penalty >= 0, "a number >= 0"),
                ("w_distance", self.w_distance >= 0, "a number >= 0 (the document's is 3)"),
                ("w_action_change", self.w_action_change >= 0, "a number >= 0 (the document's is 0.05)"),
                ("w_precision", self.w_precision >= 0, "a number >= 0 (0 = the document's reward)"),
                ("precision_scale", self.precision_scale > 0, "> 0"),
                ("w_settle", self.w_settle >= 0, "a number >= 0 (0 = off)"),
                ("w_kernel", self.w_kernel >= 0, "a number >= 0 (0 = off)"),
                ("w_action", self.w_action >= 0, "a number >= 0 (0 = off)"),
                ("action_exponent", 1 <= self.action_exponent <= 5, "a number in [1, 5] (1 = the document's linear rule)"),
                ("settle_scale", self.settle_scale > 0, "> 0"),
                ("w_orientation", self.w_orientation >= 0, "a number >= 0 (0 = off)"),
                ("w_joint_range", self.w_joint_range >= 0, "a number >= 0 (0 = off)"),
                ("success_bonus", self.success_bonus >= 0, "a number >= 0 (a bonus is added; 0 = none)"),
                ("hold_bonus", self.hold_bonus >= 0, "a number >= 0 (a bonus is added; 0 = none)"),
            ],
        )


# --------------------------------------------------------------------------------------------
# Pieces of the task, each over the array namespace xp.
# --------------------------------------------------------------------------------------------


def max_step(vel_max, config: ReachConfig):
    """Largest joint-target increment per control step [rad]: velocity limit * control period."""
    return vel_max * config.control_dt


def shaped_action(a, config: ReachConfig, xp):
    """sign(a) |a|^action_exponent of a clipped action (``a`` itself for the linear rule)."""
    p = config.action_exponent
    if isinstance(p, (int, float)) and p == 1:
        return a
    return xp.sign(a) * xp.abs(a) ** p


def servo_target(q, action, q_min, q_max, vel_max, config: ReachConfig, xp):
    """The action rule: clip(q + sign(a) |a|^p * max_step, joint limits), a = clip(action, -1, 1),
    p = ``action_exponent`` (the document's rule: p = 1)."""
    a = shaped_action(xp.clip(action, -1.0, 1.0), config, xp)
    return xp.clip(q + a * max_step(vel_max, config), q_min, q_max)


def control(q, action, q_min, q_max, vel_max, effort_max, config: ReachConfig, xp):
    """Actuator command for an action: a position target [rad] or joint torques [N m]."""
    if config.action_mode == "torque":
        return xp.clip(action, -1.0, 1.0) * effort_max
    return servo_target(q, action, q_min, q_max, vel_max, config, xp)


def observe(q, qdot, tcp_pos, tcp_rot, goal_pos, goal_rot, prev_action, xp):
    """The 24-value float32 observation, in :data:`OBS_LAYOUT` order."""
    parts = {
        "q": q,
        "qdot": qdot,
        "tcp_pos_error": tcp_pos - goal_pos,
        "tcp_rot_error": rotations.orientation_error(goal_rot, tcp_rot, xp),
        "prev_action": prev_action,
    }
    obs = xp.concatenate([parts[name] * scale for name, _, scale, _ in OBS_LAYOUT], axis=-1)
    return obs.astype(xp.float32)


def enabled(weight) -> bool:
    """Whether a weighted term is computed: its weight is a non-zero number, or a traced value
    (the vmapped runs of one training program may each carry their own weight)."""
    return not isinstance(weight, (int, float)) or weight != 0


def joint_range_penalty(q, q_min, q_max, margin, xp):
    """Zero inside the joint range less ``margin`` of the half range; quadratic to 1 at a limit."""
    mid, half = 0.5 * (q_min + q_max), 0.5 * (q_max - q_min)
    excess = xp.maximum(0.0, xp.abs(q - mid) / half - (1.0 - margin)) / margin
    return xp.sum(excess**2, axis=-1)


def reward_terms(dist, rot_err, action, prev_action, q, q_min, q_max, reach, success, timeout_fail, tcp_speed, config: ReachConfig, xp):
    """Named, weighted reward terms (each already multiplied by its weight); their sum is the reward."""
    change = xp.linalg.norm(action - prev_action, axis=-1)
    c, o = change, rot_err
    if config.normalize_terms:
        c, o = change / (2.0 * math.sqrt(ACTION_SIZE)), rot_err / math.pi
    terms = {
        "distance": distance_term(dist, reach, config),
        "action_change": -config.w_action_change * c,
        "success": config.success_bonus * success,
        "timeout": -config.timeout_penalty * timeout_fail,
    }
    if enabled(config.w_action):
        terms["action"] = -config.w_action * xp.sum(xp.clip(action, -1.0, 1.0) ** 2, axis=-1)
    if enabled(config.hold_bonus):
        terms["hold"] = xp.where(is_success(dist, rot_err, tcp_speed, config, xp), config.hold_bonus, 0.0)
    terms.update(shaping_terms(dist, tcp_speed, config, xp))
    if enabled(config.w_orientation):
        terms["orientation"] = -config.w_orientation * o
    if enabled(config.w_joint_range):
        terms["joint_range"] = -config.w_joint_range * joint_range_penalty(q, q_min, q_max, config.joint_range_margin, xp)
    return terms


def distance_term(dist, reach, config: ReachConfig):
    """The weighted distance term, -w_distance * dist (dist / reach with ``normalize_terms``)."""
    return -config.w_distance * (dist / reach if config.normalize_terms else dist)


def precision_term(dist, config: ReachConfig, xp):
    """The weighted precision term, -w_precision * log(1 + dist / precision_scale)."""
    return -config.w_precision * xp.log1p(dist / config.precision_scale)


def settle_term(dist, tcp_speed, config: ReachConfig, xp):
    """The weighted settle term, -w_settle * tcp_speed * exp(-dist / settle_scale)."""
    return -config.w_settle * tcp_speed * xp.exp(-dist / config.settle_scale)


KERNEL_SCALES = (50.0, 300.0, 5000.0)
"""Inverse length scales a_k of the kernel term [1/m] (Isaac Lab's UR10e reach)."""
KERNEL_OFFSET = 1e-4
"""The kernel term's b: each kernel is 1 / (2 + b) at the goal."""


def kernel_term(dist, config: ReachConfig, xp):
    """The weighted kernel term, w_kernel * sum_k 1 / (exp(a_k d) + b + exp(-a_k d)), written as
    exp(-a d) / (1 + b exp(-a d) + exp(-2 a d)) so that no exponential overflows far from the goal."""
    total = 0.0
    for a in KERNEL_SCALES:
        e = xp.exp(-a * dist)
        total = total + e / (1.0 + KERNEL_OFFSET * e + e * e)
    return config.w_kernel * total


def shaping_terms(dist, tcp_speed, config: ReachConfig, xp) -> dict[str, Any]:
    """The optional goal-dependent terms that are switched on (precision, settle, kernel), in reward order:
    one list for the reward (:func:`reward_terms`) and its relabelling (:func:`goal_terms`)."""
    terms = {}
    if enabled(config.w_precision):
        terms["precision"] = precision_term(dist, config, xp)
    if enabled(config.w_settle):
        terms["settle"] = settle_term(dist, tcp_speed, config, xp)
    if enabled(config.w_kernel):
        terms["kernel"] = kernel_term(dist, config, xp)
    return terms


def relabel_unsupported(config: ReachConfig) -> str | None:
    """Why transitions of this task cannot be relabelled with another goal position, or None.

    Relabelling (hindsight goals, ``goal_terms``) recomputes only the goal-dependent terms from a
    stored TCP position and speed: the goal must be a fixed position whose orientation no term or
    success test uses, and a time-out must not be terminal.
    """
    if config.goal_mode != "fixed":
        return "moving goals (the goal path is not stored)"
    if config.pose_task or config.w_orientation:
        return "orientation goals (pose task or an orientation term)"
    if config.timeout_penalty:
        return "a terminal time-out penalty (timeout_penalty > 0)"
    if not config.terminate_on_success:
        return "episodes that do not end on success"
    return None


def goal_terms(dist, tcp_speed, reach, config: ReachConfig, xp):
    """(goal-dependent part of the reward, success) of a step that ends ``dist`` from a position
    goal at ``tcp_speed``: the distance, precision and settle terms plus the success bonus. The reward of the
    same step for another goal is ``reward - goal_terms(old) + goal_terms(new)`` (see ``relabel_unsupported``)."""
    success = is_success(dist, xp.zeros_like(dist), tcp_speed, config, xp)  # position goals: no orientation test
    terms = distance_term(dist, reach, config) + (config.success_bonus + config.hold_bonus) * success.astype(xp.float32)
    for term in shaping_terms(dist, tcp_speed, config, xp).values():
        terms = terms + term
    return terms, success


def is_success(dist, rot_err, tcp_speed, config: ReachConfig, xp):
    """Reached and settled: within ``success_radius``, slower than ``settle_speed`` (and oriented)."""
    ok = (dist < config.success_radius) & (tcp_speed < config.settle_speed)
    if config.pose_task:
        ok = ok & (rot_err < math.radians(config.orientation_tolerance_deg))
    return ok


def eval_env_config(config: ReachConfig) -> ReachConfig:
    """Evaluation semantics: the same task, fixed horizon, no early stop (every evaluation and rollout)."""
    return dataclasses.replace(config, terminate_on_success=False)


def outcome(success, t, config: ReachConfig, xp):
    """(terminated, truncated, timeout_fail) after control step number ``t`` (1-based).

    Success terminates when ``terminate_on_success``. A time-out without success is terminal
    when ``timeout_penalty`` is non-zero, otherwise a truncation (the learner bootstraps).
    """
    timeout = t >= config.horizon
    ended_by_success = success & config.terminate_on_success
    timeout_fail = timeout & ~success
    if config.timeout_penalty > 0:
        terminated = ended_by_success | timeout_fail
    else:
        terminated = ended_by_success
    truncated = timeout & ~terminated
    return terminated, truncated, timeout_fail


def _norm(v, xp):
    """Euclidean norm of a vector (numpy: of a 3-vector as one float, the cheap way a real-time step needs)."""
    if xp.__name__ == "numpy":
        return math.sqrt(float(xp.dot(v, v)))
    return xp.linalg.norm(v)


def transition(q1, qd1, finite, tcp, goal, action, prev_action, t, reached, episode_return, arm, config: ReachConfig, xp) -> dict[str, Any]:
    """The task's part of a control step, once for every backend: from the state its physics reached
    (joints ``q1``, ``qd1``, ``finite`` False if it went non-finite and was reset to the last finite
    joints; ``tcp`` = (position, rotation, speed) of the TCP; ``goal`` = (position, rotation)) to the
    observation, reward, flags and metrics. ``arm``: the env (its ``q_min``, ``q_max`` and ``reach``).

    ``t``: the control step's number in its episode (1-based); ``reached``: success so far in the
    episode; ``episode_return``: the reward summed before this step. A non-finite step ends the
    episode as terminal with no reward. Returns ``obs``, ``reward``, ``terminated``, ``truncated``,
    ``done``, ``reached``, ``episode_return`` (with this step's reward), ``success`` (this step's
    test), ``dist``, ``rot_err`` and ``metrics`` (:func:`metric_names`): float32 arrays over ``jnp``,
    Python floats and bools over ``numpy``.
    """
    numpy = xp.__name__ == "numpy"
    (tcp_pos, tcp_rot, tcp_speed), (goal_pos, goal_rot) = tcp, goal
    obs = observe(q1, qd1, tcp_pos, tcp_rot, goal_pos, goal_rot, action, xp)
    rot_slice, rot_scale = obs_slice("tcp_rot_error")
    dist = _norm(tcp_pos - goal_pos, xp)
    rot_err = _norm(obs[rot_slice].astype(xp.float64 if numpy else xp.float32) / rot_scale, xp)
    success = is_success(dist, rot_err, tcp_speed, config, xp)
    if numpy:
        success = xp.bool_(success)
    first_success = success & ~reached
    terminated, truncated, timeout_fail = outcome(success | reached, t, config, xp)
    cast = float if numpy else (lambda x: xp.asarray(x, xp.float32))
    terms = reward_terms(
        dist,
        rot_err,
        action,
        prev_action,
        q1,
        arm.q_min,
        arm.q_max,
        arm.reach,
        cast(first_success),
        cast(timeout_fail),
        tcp_speed,
        config,
        xp,
    )
    if numpy:
        terms = {k: float(v) for k, v in terms.items()}  # float64 (a float32 term would make the sum float32)
    reward = sum(terms.values())
    reached = reached | success
    if numpy:
        terminated, reward = bool(terminated) or not finite, reward if finite else 0.0
        truncated = bool(truncated) and not terminated
    else:
        terminated, reward = xp.where(finite, terminated, True), xp.where(finite, reward, 0.0)
        truncated = truncated & ~terminated
    done = terminated | truncated
    episode_return = episode_return + reward
    metrics = {f"reward/{k}": cast(v) for k, v in terms.items()}
    metrics.update(
        dist=cast(dist),
        rot_err=cast(rot_err),
        tcp_speed=cast(tcp_speed),
        is_success=cast(success),
        nonfinite=cast(not finite if numpy else ~finite),
        episode_done=cast(done),
        episode_return=cast((episode_return if done else 0.0) if numpy else xp.where(done, episode_return, 0.0)),
        episode_success=cast(done & reached),
    )
    return {
        "obs": obs,
        "reward": cast(reward),
        "terminated": terminated,
        "truncated": truncated,
        "done": done,
        "reached": reached,
        "episode_return": episode_return,
        "success": success,
        "dist": dist,
        "rot_err": rot_err,
        "metrics": metrics,
    }


def episode_metrics(dist, rot_err, success_radius: float, xp) -> dict[str, Any]:
    """Evaluation semantics shared by every evaluator: a fixed horizon with no early stop.

    Args: per-step distance to the goal ``dist`` and orientation error ``rot_err``, (..., T).
    Returns per episode: ``final_err`` (distance at the last step), ``avg_err`` (mean distance),
    ``success`` (final_err < success_radius), ``final_rot_err``, ``first_reach_step`` (first step
    within the radius, T if never) and ``hold_fraction`` (fraction of steps within the radius
    from the first reach on; 0 if never reached).
    """
    horizon = dist.shape[-1]
    inside = dist < success_radius
    reached = xp.any(inside, axis=-1)
    first = xp.where(reached, xp.argmax(inside, axis=-1), horizon)
    steps = xp.arange(horizon)
    after = steps >= first[..., None]
    held = xp.sum(inside & after, axis=-1) / xp.maximum(horizon - first, 1)
    return {
        "final_err": dist[..., -1],
        "avg_err": xp.mean(dist, axis=-1),
        "success": (dist[..., -1] < success_radius).astype(xp.float32),
        "final_rot_err": rot_err[..., -1],
        "first_reach_step": first,
        "hold_fraction": xp.where(reached, held, 0.0),
    }


GOAL_MAX_ANGLE_STEP = 0.1
"""Largest advance of a moving goal's loop angle in one control step [rad]: it bounds the step
where the TCP barely moves with the angle (a loop that degenerates to a point)."""


def goal_loop(path_start, path_end, path_side, angle, xp):
    """(q, dq / d angle): the joint configuration at ``angle`` [rad] on a moving goal's closed loop
    q = mid + half cos(angle) + path_side sin(angle) through ``path_start`` (angle 0) and
    ``path_end`` (angle pi), mid and half their mean and half difference; ``angle`` (...,) gives (..., 6)."""
    mid, half = 0.5 * (path_start + path_end), 0.5 * (path_start - path_end)
    c, s = xp.cos(angle)[..., None], xp.sin(angle)[..., None]
    return mid + half * c + path_side * s, path_side * c - half * s


def goal_side_limit(path_start, path_end, low, high, xp):
    """Per joint, the largest |path_side| that keeps the loop through ``path_start`` and
    ``path_end`` inside [low, high] (each joint runs an ellipse of semi-axes |half| and |side|)."""
    mid, half = 0.5 * (path_start + path_end), 0.5 * (path_start - path_end)
    room = xp.maximum(xp.minimum(mid - low, high - mid), 0.0)
    return xp.sqrt(xp.maximum(room**2 - half**2, 0.0))


def goal_path_rate(jac_pos, dq, xp):
    """TCP speed per unit loop angle [m/rad], |J_pos dq|, from the (..., 3, 6) position Jacobian
    at a loop configuration and that configuration's dq / d angle (..., 6)."""
    return xp.linalg.norm(xp.einsum("...ij,...j->...i", jac_pos, dq), axis=-1)


def advance_goal(angle, rate, path_start, path_end, path_side, pose_rate, config: ReachConfig, xp):
    """One control step of a moving goal along its loop at ``goal_speed``: (angle, goal_pos,
    goal_rot, rate) after the step, from the loop ``angle`` and path ``rate`` [m/rad] before it.

    The angle advances by the trapezoid rule on the TCP arc length, 2 goal_speed control_dt /
    (rate + rate at the Euler-predicted angle), so the goal moves ``goal_speed`` along its TCP path
    on every step. ``pose_rate(q, dq) -> (tcp_pos, tcp_rot, goal_path_rate)`` is the backend's kinematics.
    """
    arc = config.goal_speed * config.control_dt
    ahead = xp.minimum(arc / xp.maximum(rate, 1e-6), GOAL_MAX_ANGLE_STEP)
    _, _, rate_ahead = pose_rate(*goal_loop(path_start, path_end, path_side, angle + ahead, xp))
    step = xp.minimum(2.0 * arc / xp.maximum(rate + rate_ahead, 1e-6), GOAL_MAX_ANGLE_STEP)
    angle = xp.mod(angle + step, 2.0 * math.pi)
    pos, rot, rate = pose_rate(*goal_loop(path_start, path_end, path_side, angle, xp))
    return angle, pos, rot, rate


def metric_names(config: ReachConfig) -> list[str]:
    """Names of the per-step metrics every backend reports (reward terms first)."""
    terms = [
        "distance",
        "action_change",
        "success",
        "timeout",
        *(["action"] if config.w_action else []),
        *(["hold"] if config.hold_bonus else []),
        *shaping_terms(0.0, 0.0, config, math),
    ]
    if config.w_orientation:
        terms.append("orientation")
    if config.w_joint_range:
        terms.append("joint_range")
    return [f"reward/{t}" for t in terms] + [
        "dist",
        "rot_err",
        "tcp_speed",
        "is_success",
        "nonfinite",
        "episode_done",
        "episode_return",
        "episode_success",
    ]


def payload_wrench(xfrc, flange_pos, link_com, body, mass, xp):
    """External wrench on the last link equal to a point mass's weight hanging at the flange.

    MuJoCo applies ``xfrc_applied`` at the body's centre of mass, so the weight's moment about it,
    (flange - com) x F, is added as torque. Returns the updated (nbody, 6) array (a new one for jnp).
    """
    force = xp.stack([xp.zeros_like(mass), xp.zeros_like(mass), -GRAVITY * mass])
    arm = flange_pos - link_com
    torque = xp.stack([arm[1] * force[2] - arm[2] * force[1], arm[2] * force[0] - arm[0] * force[2], arm[0] * force[1] - arm[1] * force[0]])
    wrench = xp.concatenate([force, torque])
    if hasattr(xfrc, "at"):
        return xfrc.at[body].set(wrench.astype(xfrc.dtype))
    xfrc[body] = wrench
    return xfrc


def sample_range(q_min, q_max, config: ReachConfig):
    """(low, high) of the joint range that starts and goals are drawn from."""
    mid, half = 0.5 * (q_min + q_max), 0.5 * (q_max - q_min) * config.sample_fraction
    return mid - half, mid + half


def range_text(config: ReachConfig) -> str:
    """The range starts and goals are drawn from, in words: "the central 25% of each joint's range"."""
    if config.sample_fraction >= 1:
        return "each joint's whole range"
    return f"the central {100 * config.sample_fraction:.4g}% of each joint's range"


def training_range(q_min, q_max, config: ReachConfig) -> dict[str, Any]:
    """The joint range a policy was trained on (:func:`sample_range`), for reports and metadata."""
    lo, hi = sample_range(np.asarray(q_min, np.float64), np.asarray(q_max, np.float64), config)
    return {"sample_fraction": float(config.sample_fraction), "q_low": lo.tolist(), "q_high": hi.tolist(), "text": range_text(config)}


def outside_range(q, q_min, q_max, config: ReachConfig) -> list[int]:
    """The joints of configuration ``q`` (6,) outside :func:`sample_range`, also a whole turn away
    (a joint of more than a turn reaches the same pose there; 1e-9 rad of slack)."""
    q = np.asarray(q, np.float64)
    lo, hi = sample_range(np.asarray(q_min, np.float64), np.asarray(q_max, np.float64), config)
    turns = np.stack([q, q - 2 * np.pi, q + 2 * np.pi])
    inside = np.any((turns >= lo - 1e-9) & (turns <= hi + 1e-9), axis=0)
    return [int(j) for j in np.flatnonzero(~inside)]
