"""The diagnostics' thresholds (:class:`DiagnosticsConfig`), their verdicts and the document's remedy texts."""

from __future__ import annotations

import dataclasses
from typing import Any

from ddpg_jax.core import checks
from ddpg_jax.envs import task

VERDICT_OK = "ok"
VERDICT_NOT_CONVERGED = "did not converge"
VERDICT_POOR = "converged to a poor policy"
VERDICT_FLAWED = "reaches, with flaws"  # within the radius at the end, but a quality check failed
VERDICTS = (VERDICT_OK, VERDICT_FLAWED, VERDICT_NOT_CONVERGED, VERDICT_POOR)

# The document's remedies (section 5 and the reward's 0.05 action-change term, 2.3 / 5.3), keyed by
# the failure or warning they answer, each naming the scripts/train.py flags that apply it
# (tests/test_diagnostics.py checks that every --flag here is one of the trainer's).
REMEDIES: dict[str, str] = {
    "jitter": (
        "High-frequency action jitter: raise the action-change weight (the document's 0.05 * "
        "|a - a_prev| reward term; e.g. --w-action-change 0.25) so abrupt action changes cost more, "
        "and let the exploration noise end below 0.05 late in training (--noise-end, --noise-decay-fraction)."
    ),
    "jump_singular": (
        "TCP jumps near singular configurations (where the arm loses a direction of motion and small "
        "TCP moves need large joint moves): raise the action-change weight (--w-action-change, the "
        "document's 0.05; e.g. 0.25) so the policy crosses them smoothly; the document's joint-range "
        "penalty (5.3; --w-joint-range 1) helps where the singularity lies at a joint's limit."
    ),
    "jump": (
        "TCP jumps away from singular configurations: raise the action-change weight (the "
        "document's 0.05; e.g. --w-action-change 0.25) and check the per-joint maximum step of the "
        "action (the task's max_step in the run's config.json)."
    ),
    "oscillation": (
        "Back-and-forth crossing around the goal: raise the action-change weight (e.g. "
        "--w-action-change 0.25) to damp the corrections, or make speed near the goal cost "
        "(--w-settle 1; watch that the arm does not stop short), and let the exploration noise end "
        "below 0.05 late in training (--noise-end)."
    ),
    "detour": (
        "Detour (path much longer than the straight line): check the reward scale - normalise the "
        "terms before weighting (--normalize-terms) or raise the distance weight (the document's "
        "3.0 * dist: --w-distance above 3) so a roundabout path costs more."
    ),
    "sprint": (
        "Last-moment sprint (final_err fine, avg_err large): the per-step distance term (the "
        "document's 3.0 * dist) is weak against the success bonus (--success-bonus), so dawdling far "
        "from the goal is cheap; raise the distance weight (--w-distance above 3) or normalise the "
        "terms (--normalize-terms)."
    ),
    "not_held": (
        "Got close to the goal but finished outside the success radius: pay the arm for staying "
        "there (--hold-bonus 3 --success-bonus 0 --no-terminate-on-success), raise the action-change "
        "weight (--w-action-change) to steady the final approach, and let the exploration noise end "
        "below 0.05 (--noise-end)."
    ),
    "did_not_converge": (
        "Never got close to the goal: check the reward scale (normalise each term before weighting "
        "with --normalize-terms, or --reward-scale; if the critic loss falls while the return stays "
        "flat the scale is too small), the exploration noise (std 0.1-0.3, --noise-start, decaying "
        "below 0.05 only late: --noise-end, --noise-decay-fraction) and train longer (--total-steps)."
    ),
    "joint_limits": (
        "Joints run close to their limits: add the joint-range penalty (document 5.3; e.g. "
        "--w-joint-range 1) and check that the environment's clip is not doing the policy's work."
    ),
    "near_singular": (
        "The trajectory passes near singular configurations (a warning: the arm loses a direction of "
        "motion there, e.g. the wrist's axes aligned). Harmless where the motion stays smooth; where "
        "jumps or jitter come with it, raise the action-change weight (--w-action-change, e.g. 0.25), "
        "or train on goals away from the workspace's edge (--sample-fraction)."
    ),
}

REMEDY_FLAGS_NOTE = "The remedies' flags are scripts/train.py's: train again with them (a new --out, or --overwrite)."
"""Printed above the remedies (report.md, scripts/rollout.py)."""

CURVE_HINTS: dict[str, str] = {
    "reward_scale_too_small": (
        "Critic loss falls while the cumulative reward stays flat: the reward scale is too small - "
        "scale the reward up (--reward-scale above 1) or normalise each term before weighting "
        "(--normalize-terms) so the critic has a signal."
    ),
    "q_overestimation": (
        "Actor loss falls while the critic loss rises: Q over-estimation - lower both learning "
        "rates (e.g. --actor-lr 1e-4 --critic-lr 5e-4), lower tau (e.g. --tau 0.005; smaller is "
        "steadier) and consider TD3's clipped double critic (--algo td3)."
    ),
    "late_collapse": (
        "The reward collapsed late after it had stabilised: exploration noise decayed too fast - "
        "keep the noise std at 0.1-0.3 for longer (e.g. --noise-decay-fraction 0.9) and let it fall "
        "below 0.05 only late in training (--noise-end)."
    ),
}


@dataclasses.dataclass(frozen=True)
class DiagnosticsConfig:
    """Thresholds of every check. Distances in metres, actions in the policy's [-1, 1] units.

    Per-step thresholds assume the project's 60 Hz control rate (``ReachConfig``: 1/240 s physics,
    decimation 4); scale the absolute floors if the rate differs.
    """

    # --- action jitter ----------------------------------------------------------------------
    jitter_factor: float = 5.0
    """The document's rule: a step whose action change ``sum_j |a_t,j - a_t-1,j|`` exceeds this
    many times the episode's typical step is jitter."""
    typical_action_floor: float = 0.02
    """Typical step = the median over the episode of the per-step action-change sums, floored at
    this so a perfectly still policy does not flag numerical noise. (A median over "active" steps
    only was tried and rejected: in an episode of constant commands the only active steps are the
    defects themselves, which then set their own threshold.)"""
    jitter_min_change: float = 0.1
    """Absolute floor of the flag threshold: a step must change the actions by at least this much
    (summed over joints) to count. 0.1 is ~1 % of the largest possible change (12) and, with the
    shipped arms' 3 deg/step maximum step, a jump of ~1000 deg/s^2 in commanded joint speed."""
    jitter_min_steps: int = 2
    """The check fails the episode at this many jitter steps (one spike out and back is already
    two). Only *spikes* count as jitter, i.e. high-frequency changes: a step above the threshold
    whose responsible joint's change is undone (opposite sign, at least half the size) by the
    previous or next step. Above-threshold changes that are not undone (a lasting step in the
    action, or a fast monotone desaturation as a policy arrives) are reported as ``abrupt_steps``
    but do not fail the episode."""
    chatter_min_change: float = 0.02
    """Per-joint action change that counts towards chatter (sign reversals of the change)."""
    chatter_rate: float = 0.2
    """Persistent chatter: a joint whose action change reverses sign (both changes above
    ``chatter_min_change``) on more than this fraction of the steps is jitter even when the
    whole episode jitters, so the median (the "typical step") is itself jittery and the relative
    rule cannot see it. A smooth reach reverses once or twice per joint."""

    # --- TCP jumps and singular configurations ----------------------------------------------
    jump_factor: float = 5.0
    """A TCP step displacement above this many times the typical displacement is a jump. Typical:
    the median of the *moving* displacements within ``jump_window`` steps either side, leaving
    out the step itself and ``jump_exclude`` neighbours each side (so a burst of up to three
    steps cannot hide itself). A local median, not the episode's: after a quick reach most of
    an episode is a still hold, whose median would make every reaching step look like a jump."""
    jump_window: int = 10
    """Half-width of the local window of the typical displacement [steps]."""
    jump_exclude: int = 1
    """Neighbours each side of a step left out of its local window."""
    tcp_still_tol: float = 1e-4
    """Displacements under this [m] (6 mm/s at 60 Hz) are "still" and left out of the medians; a
    step with no moving neighbour is judged against ``jump_min`` alone."""
    jump_min: float = 0.01
    """Absolute floor of the jump threshold [m per control step]: 1 cm per step is 0.6 m/s at
    60 Hz, faster than a deliberate reach of the shipped arms' 0.85 m reach usually goes."""
    singular_manipulability: float = 2e-3
    """Near singular when Yoshikawa's manipulability of the 6x6 geometric Jacobian is below this.
    On the UR5e a well-conditioned pose has ~0.05-0.08; 2e-3 is reached ~1 deg from the wrist
    singularity (q[4] = 0) and ~2 deg from the stretched-elbow one (q[2] = 0)."""
    singular_cond: float = 100.0
    """... or when the Jacobian's condition number is above this. Well-conditioned UR5e poses give
    ~10; 100 is reached 3-5 deg from the wrist singularity (pose-dependent) and ~7 deg from the
    stretched-elbow one."""
    singular_window: int = 1
    """A jump at step t is "near singular" when a step in [t - 1 - window, t + window] is."""

    # --- oscillation around the goal ----------------------------------------------------------
    oscillation_radius: float = 0.05
    """Only samples within this distance of the goal [m] are examined."""
    oscillation_deadband: float = 5e-3
    """Hysteresis [m]: a side change (or a turn of the distance) counts only once the motion has
    gone this far past the goal (or swung this much), so settling noise inside the success
    radius does not count."""
    oscillation_min_crossings: int = 3
    """Flag at this many back-and-forth crossings: the larger of the sign changes of the
    goal-relative displacement along its principal direction (passes through the goal) and half
    the sign changes of the radial velocity (in-out cycles that need not pass through it). One or
    two overshoots of an under-damped settle are normal."""

    # --- joint limits -------------------------------------------------------------------------
    joint_limit_margin: float = 0.05
    """A joint is "near its limit" within this fraction of its full range (q_max - q_min) of
    either limit; 0.05 of the range is ReachConfig's default joint_range_margin (0.1 of the half
    range), where the environment's joint-range penalty starts."""

    # --- convergence, detour and sprint -------------------------------------------------------
    success_radius: float | None = None
    """Success radius of the verdicts [m] (default: the task's, ReachConfig.success_radius)."""
    converge_radius: float = 0.05
    """"Did not converge" when the TCP never comes within this distance of the goal [m]."""
    detour_ratio: float = 1.6
    """Detour when path length / straight-line distance (start to the first step within the
    success radius, or to the last step) exceeds this. A pure 180 deg base rotation, the longest
    single-joint move to the far side, traces a half circle, ratio pi/2 = 1.57, so 1.6 leaves
    ordinary joint-space arcs alone."""
    min_judged_distance: float = 0.05
    """The detour ratio is not judged when the straight-line distance is under this [m], nor the
    sprint rule when the episode starts closer than this to the goal (ratios of tiny distances)."""
    sprint_avg_fraction: float = 0.6
    """Sprint: final_err < success_radius but avg_err above this fraction of the initial distance.
    A minimum-jerk reach that takes the whole horizon averages 0.5 of it, a quick one much less;
    staying far and rushing in at the end averages close to 1."""
    sprint_avg_err_abs: float | None = None
    """... or avg_err above this absolute level [m]; ``None`` (default) disables it, since the
    acceptable level depends on the evaluation's goal distances (e.g. 0.1 m for goals ~0.3 m
    away)."""

    # --- training curves ----------------------------------------------------------------------
    curve_min_points: int = 6
    """Fewer finite points than this in a series leaves its patterns undecided."""
    curve_late_fraction: float = 0.5
    """The over-estimation pattern is read over this last fraction of the run."""
    curve_change: float = 0.3
    """A loss "falls" / "rises" when the median of the window's last third differs from the median
    of its first third by this fraction of the larger of the two (in magnitude) ..."""
    curve_flat: float = 0.1
    """... and the return is "flat" when it changes by less than this fraction, or by less than
    its noise (see ``curve_sigmas``)."""
    curve_sigmas: float = 3.0
    """A change counts only when it exceeds this many standard errors of the difference of the two
    medians (noise estimated from the median absolute step-to-step difference)."""
    curve_success_gain: float = 0.1
    """"Flat" also needs the success rate not to have risen by this much (when it is logged)."""
    collapse_fraction: float = 0.5
    """Late collapse: the mean return over the last ``collapse_window`` fraction of the run is below
    the best smoothed return by more than this fraction of the gain (best minus the start) ..."""
    collapse_window: float = 0.15
    """... (the late window, at least 3 points) ..."""
    plateau_band: float = 0.1
    """... after the smoothed return had stayed within this fraction of the gain from its best ..."""
    plateau_min_fraction: float = 0.1
    """... for at least this fraction of the run (at least 3 points) before the late window."""

    # --- overall ---------------------------------------------------------------------------------
    overall_ok_fraction: float = 0.9
    """The overall verdict is "ok" when at least this fraction of the episodes is."""

    def for_task(self, env_config: task.ReachConfig | None = None) -> "DiagnosticsConfig":
        """These thresholds with the success radius set: the given one, else the task's
        (``env_config.success_radius``; without a task, :data:`ddpg_jax.envs.task.SUCCESS_RADIUS`)."""
        if self.success_radius is not None:
            return self
        radius = env_config.success_radius if env_config is not None else task.SUCCESS_RADIUS
        return dataclasses.replace(self, success_radius=radius)

    def validate(self) -> "DiagnosticsConfig":
        """Raise ``ValueError`` (a ``FieldError``) naming the bad threshold and what is allowed; return self."""
        num, integer = checks.is_number, checks.is_int
        rules: dict[str, tuple[Any, str]] = {
            "jitter_factor": (lambda x: num(x) and x > 0, "> 0"),
            "typical_action_floor": (lambda x: num(x) and x >= 0, ">= 0"),
            "jitter_min_change": (lambda x: num(x) and x >= 0, ">= 0"),
            "jitter_min_steps": (lambda x: integer(x) and x >= 1, "an integer >= 1"),
            "chatter_min_change": (lambda x: num(x) and x >= 0, ">= 0"),
            "chatter_rate": (lambda x: num(x) and 0 <= x <= 1, "in [0, 1]"),
            "jump_factor": (lambda x: num(x) and x > 0, "> 0"),
            "jump_window": (lambda x: integer(x) and x >= 1, "an integer >= 1"),
            "jump_exclude": (lambda x: integer(x) and x >= 0, "an integer >= 0"),
            "tcp_still_tol": (lambda x: num(x) and x >= 0, ">= 0 [m]"),
            "jump_min": (lambda x: num(x) and x >= 0, ">= 0 [m]"),
            "singular_manipulability": (lambda x: num(x) and x >= 0, ">= 0"),
            "singular_cond": (lambda x: num(x) and x >= 1, ">= 1 (a condition number is at least 1)"),
            "singular_window": (lambda x: integer(x) and x >= 0, "an integer >= 0"),
            "oscillation_radius": (lambda x: num(x) and x > 0, "> 0 [m]"),
            "oscillation_deadband": (lambda x: num(x) and x >= 0, ">= 0 [m]"),
            "oscillation_min_crossings": (lambda x: integer(x) and x >= 1, "an integer >= 1"),
            "joint_limit_margin": (lambda x: num(x) and 0 <= x < 0.5, "in [0, 0.5) (a fraction of the joint range)"),
            "success_radius": (lambda x: x is None or (num(x) and x > 0), "None (the task's) or > 0 [m]"),
            "converge_radius": (lambda x: num(x) and x > 0, "> 0 [m]"),
            "detour_ratio": (lambda x: num(x) and x >= 1, ">= 1 (a path is never shorter than the straight line)"),
            "min_judged_distance": (lambda x: num(x) and x >= 0, ">= 0 [m]"),
            "sprint_avg_fraction": (lambda x: num(x) and x > 0, "> 0"),
            "sprint_avg_err_abs": (lambda x: x is None or (num(x) and x > 0), "None (off) or > 0 [m]"),
            "curve_min_points": (lambda x: integer(x) and x >= 3, "an integer >= 3"),
            "curve_late_fraction": (lambda x: num(x) and 0 < x <= 1, "in (0, 1]"),
            "curve_change": (lambda x: num(x) and x > 0, "> 0"),
            "curve_flat": (lambda x: num(x) and x >= 0, ">= 0"),
            "curve_sigmas": (lambda x: num(x) and x >= 0, ">= 0"),
            "curve_success_gain": (lambda x: num(x) and x >= 0, ">= 0"),
            "collapse_fraction": (lambda x: num(x) and x > 0, "> 0"),
            "collapse_window": (lambda x: num(x) and 0 < x < 1, "in (0, 1)"),
            "plateau_band": (lambda x: num(x) and x >= 0, ">= 0"),
            "plateau_min_fraction": (lambda x: num(x) and 0 <= x < 1, "in [0, 1)"),
            "overall_ok_fraction": (lambda x: num(x) and 0 <= x <= 1, "in [0, 1]"),
        }
        return checks.check(
            self,
            [(f.name, rules[f.name][0](getattr(self, f.name)), rules[f.name][1]) for f in dataclasses.fields(self)],
            "DiagnosticsConfig.{field}={value!r}; allowed: {allowed}",
        )
