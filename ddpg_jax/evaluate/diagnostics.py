"""Frozen-policy rollout diagnostics and training-curve reading (the source document's section 5).

The rollout records, for one episode from a fixed start and goal, every control step's action,
TCP position, goal position and joint coordinates. :func:`analyze_episode` checks that record
for the three failure signs the document names:

1. **high-frequency action jitter**: per step the sum over joints of ``|a_t - a_{t-1}|``, flagged
   above ``jitter_factor`` (5) times the episode's typical step;
2. **TCP trajectory jumps**, often near singular configurations (manipulability / condition number
   of the geometric Jacobian at the jump, see :func:`kinematic_quality`);
3. **repeated crossing back and forth around the goal**;

plus joint-limit proximity, the detour ratio (path length over straight-line distance) and the
"last-moment sprint" (``final_err`` fine but ``avg_err`` large), and gives the episode a verdict:
``"ok"``, ``"did not converge"`` (never gets close) or ``"converged to a poor policy"`` (gets
there, but jitters, jumps, oscillates, detours, sprints or does not hold the goal), with the
document's remedy for each failure.

:func:`analyze_curves` reads the training log for the document's three curve shapes (critic loss
falling while the return is flat; actor loss falling while the critic loss rises; a late collapse
of the return after it had stabilised). :func:`write_report` writes both as ``report.md`` and
``report.json``.

Index conventions (every reported step index is an index into the recorded arrays):

* an action-change step ``t`` (jitter) is the change from ``actions[t - 1]`` to ``actions[t]``;
* a TCP-jump step ``t`` is the displacement from ``tcp_pos[t - 1]`` to ``tcp_pos[t]``;
* a crossing step ``t`` is the first sample on the new side of the goal (or the turning sample).

Everything here is NumPy on recorded arrays except :func:`kinematic_quality`, which calls the
project's JAX kinematics.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

VERDICT_OK = "ok"
VERDICT_NOT_CONVERGED = "did not converge"
VERDICT_POOR = "converged to a poor policy"
VERDICTS = (VERDICT_OK, VERDICT_NOT_CONVERGED, VERDICT_POOR)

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
        "TCP jumps near singular configurations: add the joint-range penalty (document 5.3; e.g. "
        "--w-joint-range 1) so the policy keeps its joints away from their limits, and raise the "
        "action-change weight (--w-action-change, the document's 0.05)."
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
        "The trajectory passes near singular configurations: add the joint-range penalty "
        "(document 5.3; e.g. --w-joint-range 1) so the policy keeps its joints away from their limits."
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
    success_radius: float = 0.02
    """Success: final_err below this [m] (the document's 0.02 m)."""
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

    def validate(self) -> "DiagnosticsConfig":
        """Raise ``ValueError`` naming the bad threshold and what is allowed; return self."""

        def num(x) -> bool:
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        def integer(x) -> bool:
            return isinstance(x, int) and not isinstance(x, bool)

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
            "success_radius": (lambda x: num(x) and x > 0, "> 0 [m]"),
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
        for f in dataclasses.fields(self):
            ok, allowed = rules[f.name]
            value = getattr(self, f.name)
            if not ok(value):
                raise ValueError(f"DiagnosticsConfig.{f.name}={value!r}; allowed: {allowed}")
        return self


class KinematicQuality(NamedTuple):
    """Per-step quality of a joint trajectory, each (T,) float64."""

    manipulability: np.ndarray
    """Yoshikawa's manipulability ``sqrt(det(J J^T))`` of the geometric Jacobian (0 = singular)."""
    cond: np.ndarray
    """Condition number of the geometric Jacobian (inf = singular)."""


@functools.cache
def _quality_fn():
    """The jitted (dh, q (N, n)) -> (manipulability (N,), cond (N,)), built on first use."""
    import jax

    from ddpg_jax.model import kinematics

    def quality(dh, q):
        jac = kinematics.geometric_jacobian(dh, q)
        return kinematics.manipulability(jac), kinematics.condition_number(jac)

    return jax.jit(quality)


def kinematic_quality(dh, q) -> KinematicQuality:
    """Manipulability and condition number along a joint trajectory ``q`` of shape (T, n).

    Uses :func:`ddpg_jax.kinematics.geometric_jacobian`, :func:`~ddpg_jax.kinematics.manipulability`
    and :func:`~ddpg_jax.kinematics.condition_number`, in float64 so values near a singularity
    keep their digits. Jitted, with the rows padded to a power of two (at least 256) so that
    trajectories of different lengths share a few compiled programs (cheaper than running the
    same maths op by op for every new length).
    """
    import jax
    import jax.numpy as jnp

    q = np.asarray(q, dtype=np.float64)
    n = len(q)
    rows = max(256, 1 << max(n - 1, 0).bit_length())
    padded = np.zeros((rows,) + q.shape[1:])
    padded[:n] = q
    with jax.enable_x64(True):
        dh64 = type(dh)(*(jnp.asarray(x, jnp.float64) for x in dh))
        m, c = _quality_fn()(dh64, jnp.asarray(padded, jnp.float64))
        m = np.asarray(m, dtype=np.float64)[:n]
        c = np.asarray(c, dtype=np.float64)[:n]
    c = np.where(np.isfinite(c), c, np.inf)
    return KinematicQuality(manipulability=m, cond=c)


# ------------------------------------------------------------------------------------------------
# Episode checks
# ------------------------------------------------------------------------------------------------


def _ints(idx) -> list[int]:
    return [int(i) for i in np.asarray(idx).ravel()]


def check_jitter(actions: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    """Action-jitter check: the document's 5x-typical rule plus persistent chatter."""
    a = np.asarray(actions, dtype=np.float64)
    t_len, n_joints = a.shape
    diff = np.diff(a, axis=0)  # row k is the change into step k + 1
    change = np.abs(diff).sum(axis=1)
    median = float(np.median(change)) if change.size else 0.0
    typical = max(median, config.typical_action_floor)
    threshold = max(config.jitter_factor * typical, config.jitter_min_change)
    events = []
    for k in np.flatnonzero(change > threshold):
        t = int(k) + 1
        per_joint = np.abs(diff[k])
        joints = np.flatnonzero(per_joint > threshold / n_joints)
        # "spike": a responsible joint's change is undone by a neighbouring step (out and back);
        # "step": an abrupt change that is not reversed.
        spike = False
        for j in joints:
            for kk in (k - 1, k + 1):
                if 0 <= kk < len(diff) and diff[kk, j] * diff[k, j] < 0 and abs(diff[kk, j]) >= 0.5 * per_joint[j]:
                    spike = True
        events.append(
            {
                "step": t,
                "change": float(change[k]),
                "joints": _ints(joints),
                "joint_changes": [float(diff[k, j]) for j in joints],
                "kind": "spike" if spike else "step",
            }
        )
    # Persistent chatter: sign reversals of each joint's action change.
    big = np.abs(diff) > config.chatter_min_change
    reversals = (diff[1:] * diff[:-1] < 0) & big[1:] & big[:-1]
    rate = reversals.sum(axis=0) / max(t_len - 2, 1)
    chatter_joints = np.flatnonzero(rate > config.chatter_rate)
    spikes = [e["step"] for e in events if e["kind"] == "spike"]
    flagged = len(spikes) >= config.jitter_min_steps or chatter_joints.size > 0
    return {
        "flagged": bool(flagged),
        "typical_change": typical,
        "median_change": median,
        "threshold": threshold,
        "max_change": float(change.max()) if change.size else 0.0,
        "steps": spikes,
        "abrupt_steps": [e["step"] for e in events if e["kind"] == "step"],
        "events": events,
        "n_flagged": len(spikes),
        "chatter_joints": _ints(chatter_joints),
        "reversal_rate": [float(r) for r in rate],
    }


def _near_singular_mask(manip, cond, config: DiagnosticsConfig) -> np.ndarray | None:
    if manip is None and cond is None:
        return None
    mask = None
    if manip is not None:
        mask = np.asarray(manip, dtype=np.float64) < config.singular_manipulability
    if cond is not None:
        c = np.asarray(cond, dtype=np.float64)
        cm = ~(c <= config.singular_cond)  # NaN and inf count as singular
        mask = cm if mask is None else (mask | cm)
    return mask


def check_jumps(tcp_pos, manip, cond, config: DiagnosticsConfig) -> dict[str, Any]:
    """TCP-jump check; each jump carries the manipulability / condition number around it."""
    p = np.asarray(tcp_pos, dtype=np.float64)
    t_len = len(p)
    disp = np.linalg.norm(np.diff(p, axis=0), axis=1)  # disp[k]: step k -> k + 1
    is_moving = disp > config.tcp_still_tol
    moving = disp[is_moving]
    typical = float(np.median(moving)) if moving.size else 0.0
    n = len(disp)
    local = np.zeros(n)
    for k in range(n):
        lo, hi = max(k - config.jump_window, 0), min(k + config.jump_window + 1, n)
        idx = np.arange(lo, hi)
        idx = idx[(np.abs(idx - k) > config.jump_exclude) & is_moving[lo:hi]]
        local[k] = float(np.median(disp[idx])) if idx.size else 0.0
    thresholds = np.maximum(config.jump_factor * local, config.jump_min)
    near = _near_singular_mask(manip, cond, config)
    m = None if manip is None else np.asarray(manip, dtype=np.float64)
    c = None if cond is None else np.asarray(cond, dtype=np.float64)
    events = []
    for k in np.flatnonzero(disp > thresholds):
        t = int(k) + 1
        lo, hi = max(t - 1 - config.singular_window, 0), min(t + config.singular_window, t_len - 1)
        ev: dict[str, Any] = {
            "step": t,
            "displacement": float(disp[k]),
            "local_typical": float(local[k]),
            "threshold": float(thresholds[k]),
        }
        ev["manipulability"] = None if m is None else float(np.min(m[lo : hi + 1]))
        ev["cond"] = None if c is None else float(np.max(c[lo : hi + 1]))
        ev["near_singular"] = None if near is None else bool(np.any(near[lo : hi + 1]))
        events.append(ev)
    return {
        "flagged": bool(events),
        "typical_displacement": typical,
        "min_threshold": float(thresholds.min()) if n else config.jump_min,
        "max_ratio": float(np.max(disp / thresholds)) if n else 0.0,
        "max_displacement": float(disp.max()) if disp.size else 0.0,
        "steps": [e["step"] for e in events],
        "events": events,
        "near_singular_steps": [e["step"] for e in events if e["near_singular"]],
    }


def check_singularity(manip, cond, config: DiagnosticsConfig) -> dict[str, Any]:
    """Where the trajectory is near a singular configuration (a warning, not a failure)."""
    near = _near_singular_mask(manip, cond, config)
    if near is None:
        return {"flagged": False, "available": False}
    steps = np.flatnonzero(near)
    out: dict[str, Any] = {"flagged": bool(steps.size), "available": True, "steps": _ints(steps)}
    out["fraction"] = float(near.mean()) if near.size else 0.0
    out["min_manipulability"] = None if manip is None else float(np.min(manip))
    out["max_cond"] = None if cond is None else float(np.max(cond))
    return out


def _schmitt_flips(s: np.ndarray, band: float) -> list[int]:
    """Indices where a hysteresis comparator on ``s`` (thresholds +-band) changes state."""
    state, flips = 0, []
    for i, v in enumerate(s):
        new = 1 if v > band else (-1 if v < -band else state)
        if state != 0 and new != state:
            flips.append(i)
        state = new
    return flips


def _turning_points(x: np.ndarray, band: float) -> list[int]:
    """Turning points of ``x`` with hysteresis ``band`` (a classic zig-zag filter).

    A maximum (minimum) is confirmed once the series has fallen (risen) ``band`` below (above)
    it after having risen (fallen) into it; the start of the series is not a turning point.
    """
    n = len(x)
    if n < 3:
        return []
    turns: list[int] = []
    trend = 0  # +1 rising, -1 falling, 0 unknown
    hi_i = lo_i = 0
    for i in range(1, n):
        if x[i] > x[hi_i]:
            hi_i = i
        if x[i] < x[lo_i]:
            lo_i = i
        if trend >= 0 and x[hi_i] - x[i] >= band:
            if trend == 1:
                turns.append(hi_i)
            trend, lo_i = -1, i
        elif trend <= 0 and x[i] - x[lo_i] >= band:
            if trend == -1:
                turns.append(lo_i)
            trend, hi_i = 1, i
    return turns


def check_oscillation(tcp_pos, goal_pos, config: DiagnosticsConfig) -> dict[str, Any]:
    """Back-and-forth crossings around the goal within ``oscillation_radius``."""
    e = np.asarray(tcp_pos, dtype=np.float64) - np.asarray(goal_pos, dtype=np.float64)
    dist = np.linalg.norm(e, axis=1)
    inside = np.flatnonzero(dist < config.oscillation_radius)
    out: dict[str, Any] = {"steps_in_radius": int(inside.size)}
    if inside.size < 3:
        out.update(
            flagged=False, crossings=0, axis_crossings=0, radial_reversals=0, crossing_steps=[], turn_steps=[], principal_direction=None
        )
        return out
    ei = e[inside]
    # Principal direction of the goal-relative displacement (uncentred: the goal is the origin).
    _, _, vt = np.linalg.svd(ei, full_matrices=False)
    u = vt[0]
    s = ei @ u
    flips = _schmitt_flips(s, config.oscillation_deadband)
    turns = _turning_points(dist[inside], config.oscillation_deadband)
    crossings = max(len(flips), len(turns) // 2)
    out.update(
        flagged=bool(crossings >= config.oscillation_min_crossings),
        crossings=int(crossings),
        axis_crossings=len(flips),
        radial_reversals=len(turns),
        crossing_steps=_ints(inside[flips]) if flips else [],
        turn_steps=_ints(inside[turns]) if turns else [],
        principal_direction=[float(x) for x in u],
    )
    return out


def check_joint_limits(q, q_min, q_max, config: DiagnosticsConfig) -> dict[str, Any]:
    """Steps and joints within ``joint_limit_margin`` of the range of a limit."""
    q = np.asarray(q, dtype=np.float64)
    q_min = np.asarray(q_min, dtype=np.float64)
    q_max = np.asarray(q_max, dtype=np.float64)
    span = q_max - q_min
    margin = config.joint_limit_margin * span
    low = q - q_min < margin
    high = q_max - q < margin
    near = low | high
    hits = []
    for j in range(q.shape[1]):
        for side, mask in (("lower", low[:, j]), ("upper", high[:, j])):
            steps = np.flatnonzero(mask)
            if steps.size:
                hits.append({"joint": j, "side": side, "steps": _ints(steps)})
    clearance = np.minimum(q - q_min, q_max - q) / span
    return {
        "flagged": bool(near.any()),
        "steps": _ints(np.flatnonzero(near.any(axis=1))),
        "joints": _ints(np.flatnonzero(near.any(axis=0))),
        "hits": hits,
        "min_clearance_fraction": [float(x) for x in clearance.min(axis=0)],
    }


def _episode_metrics(dist: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    inside = dist < config.success_radius
    first = int(np.argmax(inside)) if inside.any() else int(len(dist))
    return {
        "final_err": float(dist[-1]),
        "avg_err": float(dist.mean()),
        "min_err": float(dist.min()),
        "initial_err": float(dist[0]),
        "success": bool(dist[-1] < config.success_radius),
        "first_reach_step": first,
        "steps": int(len(dist)),
    }


def check_detour(tcp_pos, metrics: dict, config: DiagnosticsConfig) -> dict[str, Any]:
    """Path length over straight-line distance, start to first reach (or the last step)."""
    p = np.asarray(tcp_pos, dtype=np.float64)
    end = min(metrics["first_reach_step"], len(p) - 1)
    path = float(np.linalg.norm(np.diff(p[: end + 1], axis=0), axis=1).sum())
    straight = float(np.linalg.norm(p[end] - p[0]))
    judged = straight >= config.min_judged_distance
    ratio = path / straight if straight > 0 else None
    return {
        "flagged": bool(judged and ratio is not None and ratio > config.detour_ratio),
        "ratio": ratio,
        "judged": bool(judged),
        "path_length": path,
        "straight_line": straight,
        "end_step": int(end),
        "threshold": config.detour_ratio,
    }


def check_sprint(metrics: dict, config: DiagnosticsConfig) -> dict[str, Any]:
    """final_err within the success radius but avg_err large (a last-moment sprint or detour)."""
    reasons = []
    judged = metrics["initial_err"] >= config.min_judged_distance
    if judged and metrics["final_err"] < config.success_radius:
        if metrics["avg_err"] > config.sprint_avg_fraction * metrics["initial_err"]:
            reasons.append(f"avg_err > {config.sprint_avg_fraction:g} * initial distance")
        if config.sprint_avg_err_abs is not None and metrics["avg_err"] > config.sprint_avg_err_abs:
            reasons.append(f"avg_err > {config.sprint_avg_err_abs:g} m")
    ratio = metrics["avg_err"] / metrics["initial_err"] if metrics["initial_err"] > 0 else None
    return {
        "flagged": bool(reasons),
        "judged": bool(judged),
        "reasons": reasons,
        "avg_over_initial": ratio,
        "first_reach_fraction": metrics["first_reach_step"] / max(metrics["steps"], 1),
    }


def analyze_episode(
    actions, tcp_pos, goal_pos, q, q_min, q_max, manipulability=None, cond=None, config: DiagnosticsConfig | None = None
) -> dict[str, Any]:
    """Check one recorded episode; returns every check's verdict and details plus the verdict.

    Args:
        actions: (T, n) policy actions in [-1, 1].
        tcp_pos: (T, 3) TCP positions [m].
        goal_pos: (T, 3) goal positions (moving goal) or (3,) [m].
        q: (T, n) joint coordinates [rad]; q_min, q_max: (n,) joint limits.
        manipulability, cond: (T,) from :func:`kinematic_quality`, or None to skip the
            singularity classification.
        config: thresholds (default :class:`DiagnosticsConfig`).

    Returns a dict with ``metrics`` (final_err, avg_err, min_err, initial_err, success,
    first_reach_step), ``checks`` (jitter, jump, oscillation, joint_limits, singularity, detour,
    sprint, each with ``flagged``), ``failures`` and ``warnings`` (check names), ``verdict`` (one
    of :data:`VERDICTS`) and ``remedies`` (failure/warning name -> the document's remedy).
    """
    config = config or DiagnosticsConfig()
    actions = np.asarray(actions, dtype=np.float64)
    tcp = np.asarray(tcp_pos, dtype=np.float64)
    t_len = len(tcp)
    goal = np.broadcast_to(np.asarray(goal_pos, dtype=np.float64), tcp.shape)
    q = np.asarray(q, dtype=np.float64)
    if actions.ndim != 2 or tcp.shape != (t_len, 3) or q.shape[0] != t_len or len(actions) != t_len:
        raise ValueError(
            f"analyze_episode: expected actions (T, n), tcp_pos (T, 3), q (T, n) with one T; got {actions.shape}, {tcp.shape}, {q.shape}"
        )
    for name, arr in (("manipulability", manipulability), ("cond", cond)):
        if arr is not None and np.shape(arr) != (t_len,):
            raise ValueError(f"analyze_episode: {name} must have shape ({t_len},), got {np.shape(arr)}")
    if t_len < 2:
        raise ValueError("analyze_episode: need at least 2 steps")

    dist = np.linalg.norm(tcp - goal, axis=1)
    metrics = _episode_metrics(dist, config)
    checks = {
        "jitter": check_jitter(actions, config),
        "jump": check_jumps(tcp, manipulability, cond, config),
        "oscillation": check_oscillation(tcp, goal, config),
        "joint_limits": check_joint_limits(q, q_min, q_max, config),
        "singularity": check_singularity(manipulability, cond, config),
        "detour": check_detour(tcp, metrics, config),
        "sprint": check_sprint(metrics, config),
    }

    failures, warnings, remedies = [], [], {}
    if metrics["min_err"] >= config.converge_radius:
        verdict = VERDICT_NOT_CONVERGED
        failures.append("did_not_converge")
        remedies["did_not_converge"] = REMEDIES["did_not_converge"]
    for name in ("jitter", "oscillation", "detour", "sprint"):
        if checks[name]["flagged"]:
            failures.append(name)
            remedies[name] = REMEDIES[name]
    if checks["jump"]["flagged"]:
        failures.append("jump")
        if checks["jump"]["near_singular_steps"]:
            remedies["jump"] = REMEDIES["jump_singular"]
        else:
            remedies["jump"] = REMEDIES["jump"]
    if metrics["min_err"] < config.converge_radius and not metrics["success"]:
        failures.append("not_held")
        remedies["not_held"] = REMEDIES["not_held"]
    if checks["joint_limits"]["flagged"]:
        warnings.append("joint_limits")
        remedies["joint_limits"] = REMEDIES["joint_limits"]
    if checks["singularity"]["flagged"]:
        warnings.append("near_singular")
        remedies["near_singular"] = REMEDIES["near_singular"]
    if "did_not_converge" not in failures:
        verdict = VERDICT_POOR if failures else VERDICT_OK
    return {"verdict": verdict, "failures": failures, "warnings": warnings, "remedies": remedies, "metrics": metrics, "checks": checks}


# ------------------------------------------------------------------------------------------------
# Training curves
# ------------------------------------------------------------------------------------------------


def _series(records: Sequence[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Finite (x, y) of one logged key, sorted by transitions (row index where missing)."""
    xs, ys = [], []
    for i, row in enumerate(records):
        try:
            y = float(row.get(key))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
        if not math.isfinite(y):
            continue
        try:
            x = float(row.get("transitions", i))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            x = float(i)
        xs.append(x if math.isfinite(x) else float(i))
        ys.append(y)
    x, y = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    return x[order], y[order]


def _noise_sigma(y: np.ndarray) -> float:
    """Robust noise std from step-to-step differences (insensitive to a slow trend)."""
    if len(y) < 2:
        return 0.0
    return float(np.median(np.abs(np.diff(y))) / (0.6745 * math.sqrt(2.0)))


def _change(y: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    """Median of the last third minus median of the first third of ``y``, scaled and tested."""
    m = max(len(y) // 3, 1)
    a, b = float(np.median(y[:m])), float(np.median(y[-m:]))
    delta = b - a
    scale = max(abs(a), abs(b), 1e-12)
    # Std of a median of m iid samples ~ 1.2533 sigma / sqrt(m); of the difference, sqrt 2 of that.
    se = 1.2533 * math.sqrt(2.0) * _noise_sigma(y) / math.sqrt(m)
    return {
        "first": a,
        "last": b,
        "delta": delta,
        "relative": delta / scale,
        "std_error": se,
        "significant": bool(abs(delta) > config.curve_sigmas * se),
        "points": int(len(y)),
    }


def _falls(ch: dict, config: DiagnosticsConfig) -> bool:
    return ch["significant"] and ch["relative"] <= -config.curve_change


def _rises(ch: dict, config: DiagnosticsConfig) -> bool:
    return ch["significant"] and ch["relative"] >= config.curve_change


def _improves(ch: dict, config: DiagnosticsConfig) -> bool:
    return ch["significant"] and ch["relative"] >= config.curve_flat and ch["delta"] > 0


def _flat(ch: dict, config: DiagnosticsConfig) -> bool:
    return (not ch["significant"]) or abs(ch["relative"]) < config.curve_flat


def _late(y: np.ndarray, config: DiagnosticsConfig) -> np.ndarray:
    n = len(y)
    k = max(int(round(n * config.curve_late_fraction)), min(n, config.curve_min_points))
    return y[n - k :]


def _collapse(x: np.ndarray, y: np.ndarray, config: DiagnosticsConfig) -> dict[str, Any]:
    n = len(y)
    w = max(3, n // 10)
    if n < max(config.curve_min_points, w + 3):
        return {"decided": False}
    smooth = np.convolve(y, np.ones(w) / w, mode="valid")  # smooth[i] covers y[i : i + w]
    centre = np.arange(len(smooth)) + (w - 1) / 2.0
    late_n = max(3, int(round(config.collapse_window * n)))
    late_start = n - late_n
    before = centre + (w - 1) / 2.0 < late_start  # windows entirely before the late window
    if not before.any():
        return {"decided": False}
    best_i = int(np.argmax(np.where(before, smooth, -np.inf)))
    best = float(smooth[best_i])
    start = float(smooth[0])
    gain = best - start
    late_mean = float(np.mean(y[late_start:]))
    noise = _noise_sigma(y)
    band = config.plateau_band * gain
    plateau_pts = int(np.sum(before & (smooth >= best - band)))
    plateau_need = max(3, int(math.ceil(config.plateau_min_fraction * n)))
    drop = best - late_mean
    detected = (
        gain > config.curve_sigmas * noise  # a real gain, not a noise excursion
        and plateau_pts >= plateau_need
        and drop > config.collapse_fraction * gain
    )
    return {
        "decided": True,
        "detected": bool(detected),
        "best_smoothed": best,
        "best_at_transitions": float(x[int(round(centre[best_i]))]),
        "start_smoothed": start,
        "gain": gain,
        "late_mean": late_mean,
        "drop_fraction_of_gain": drop / gain if gain > 0 else None,
        "plateau_points": plateau_pts,
        "plateau_points_needed": plateau_need,
        "late_from_transitions": float(x[late_start]),
    }


def analyze_curves(records: Sequence[dict], config: DiagnosticsConfig | None = None) -> dict[str, Any]:
    """Read the training log for the document's three curve shapes.

    ``records``: one dict per logging interval with (at least) ``transitions``, ``episode_return``,
    ``critic_loss``, ``actor_loss``, ``success_rate``; missing keys and NaN values are skipped.

    * ``reward_scale_too_small``: over the whole run the critic loss falls (>= ``curve_change``,
      significantly) while the return is flat (and the success rate did not rise);
    * ``q_overestimation``: over the last ``curve_late_fraction`` of the run the actor loss falls
      while the critic loss rises, and the return does not improve meanwhile (a rising critic
      loss with a falling actor loss -Q also accompanies genuine improvement; over-estimation is
      Q rising without the return);
    * ``late_collapse``: the late-window mean return is far below its best smoothed value after
      the smoothed return had plateaued (the success rate is used when no return is logged).

    Returns ``patterns`` (name -> {detected, decided, hint, evidence}), ``detected`` (names) and
    ``verdict`` (``"healthy"`` or ``"problems"``; ``"undecided"`` when nothing could be read).
    """
    config = config or DiagnosticsConfig()
    records = list(records or [])
    series = {k: _series(records, k) for k in ("episode_return", "critic_loss", "actor_loss", "success_rate")}
    enough = {k: len(v[1]) >= config.curve_min_points for k, v in series.items()}
    patterns: dict[str, dict[str, Any]] = {}

    # 1. Critic loss falls while the reward stays flat (whole run).
    ev: dict[str, Any] = {}
    decided = enough["episode_return"] and enough["critic_loss"]
    detected = False
    if decided:
        ev["critic_loss"] = _change(series["critic_loss"][1], config)
        ev["episode_return"] = _change(series["episode_return"][1], config)
        detected = _falls(ev["critic_loss"], config) and _flat(ev["episode_return"], config)
        if enough["success_rate"]:
            ev["success_rate"] = _change(series["success_rate"][1], config)
            s = ev["success_rate"]
            detected = detected and not (s["significant"] and s["delta"] >= config.curve_success_gain)
    patterns["reward_scale_too_small"] = {"detected": bool(detected), "decided": bool(decided), "evidence": ev}

    # 2. Actor loss falls while critic loss rises (late part of the run).
    ev = {}
    decided = enough["critic_loss"] and enough["actor_loss"]
    detected = False
    if decided:
        ev["critic_loss"] = _change(_late(series["critic_loss"][1], config), config)
        ev["actor_loss"] = _change(_late(series["actor_loss"][1], config), config)
        detected = _rises(ev["critic_loss"], config) and _falls(ev["actor_loss"], config)
        if enough["episode_return"]:
            ev["episode_return"] = _change(_late(series["episode_return"][1], config), config)
            detected = detected and not _improves(ev["episode_return"], config)
    patterns["q_overestimation"] = {"detected": bool(detected), "decided": bool(decided), "evidence": ev}

    # 3. Late collapse of the reward after it had stabilised.
    key = "episode_return" if enough["episode_return"] else "success_rate"
    col = _collapse(*series[key], config) if enough[key] else {"decided": False}
    decided = col.pop("decided")
    detected = bool(col.pop("detected", False))
    ev = {"series": key, **col} if decided else {}
    if decided and key == "episode_return" and enough["success_rate"]:
        sc = _collapse(*series["success_rate"], config)
        if sc.get("decided"):
            ev["success_rate_collapse"] = bool(sc["detected"])
    patterns["late_collapse"] = {"detected": detected, "decided": bool(decided), "evidence": ev}

    for name, p in patterns.items():
        p["hint"] = CURVE_HINTS[name]
    found = [name for name, p in patterns.items() if p["detected"]]
    if found:
        verdict = "problems"
    elif any(p["decided"] for p in patterns.values()):
        verdict = "healthy"
    else:
        verdict = "undecided"
    return {"patterns": patterns, "detected": found, "verdict": verdict, "points": len(records)}


# ------------------------------------------------------------------------------------------------
# Summary and report
# ------------------------------------------------------------------------------------------------


def summarize(episodes: Sequence[dict], curves: dict | None = None, config: DiagnosticsConfig | None = None) -> dict[str, Any]:
    """Overall verdict of a set of analysed episodes (and optionally the curves).

    ``"ok"`` when at least ``overall_ok_fraction`` of the episodes are ok and no curve pattern is
    detected; otherwise the more frequent of the two failure verdicts (ties: "did not converge").
    """
    config = config or DiagnosticsConfig()
    counts = {v: 0 for v in VERDICTS}
    failure_counts: dict[str, int] = {}
    remedies: dict[str, str] = {}
    for ep in episodes:
        counts[ep["verdict"]] += 1
        for name in list(ep.get("failures", [])) + list(ep.get("warnings", [])):
            failure_counts[name] = failure_counts.get(name, 0) + 1
        remedies.update(ep.get("remedies", {}))
    n = len(episodes)
    curve_problems = list(curves["detected"]) if curves else []
    if n and counts[VERDICT_OK] >= config.overall_ok_fraction * n and not curve_problems:
        verdict = VERDICT_OK
    elif n and counts[VERDICT_OK] >= config.overall_ok_fraction * n:
        verdict = "ok (training curves show problems)"
    elif not n:
        verdict = "problems in the training curves" if curve_problems else "no episodes"
    elif counts[VERDICT_NOT_CONVERGED] >= counts[VERDICT_POOR]:
        verdict = VERDICT_NOT_CONVERGED
    else:
        verdict = VERDICT_POOR
    for name in curve_problems:
        remedies[name] = CURVE_HINTS[name]
    return {
        "verdict": verdict,
        "episodes": n,
        "verdict_counts": counts,
        "failure_counts": dict(sorted(failure_counts.items(), key=lambda kv: -kv[1])),
        "curve_patterns": curve_problems,
        "remedies": remedies,
        "success_rate": float(np.mean([ep["metrics"]["success"] for ep in episodes])) if n else None,
    }


def to_plain(obj: Any) -> Any:
    """Recursively convert numpy scalars/arrays and tuples to JSON-plain Python; NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_plain(dataclasses.asdict(obj))
    if hasattr(obj, "item"):  # 0-d jax / numpy-like arrays
        return to_plain(obj.item())
    return str(obj)


def _normalise_result(result: Any) -> dict[str, Any]:
    if isinstance(result, dict) and "verdict" in result and "checks" in result:
        result = {"episodes": [result]}
    elif isinstance(result, (list, tuple)):
        result = {"episodes": list(result)}
    elif not isinstance(result, dict):
        raise TypeError("write_report: pass an analyze_episode dict, a list of them, or {'episodes': [...], 'curves': ...}")
    out = dict(result)
    out.setdefault("episodes", [])
    if "overall" not in out:
        out["overall"] = summarize(out["episodes"], out.get("curves"))
    return out


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _steps(steps: Sequence[int], limit: int = 20) -> str:
    steps = list(steps)
    if not steps:
        return "-"
    text = ", ".join(str(s) for s in steps[:limit])
    return text + (f", ... ({len(steps)} in all)" if len(steps) > limit else "")


def _episode_markdown(i: int, ep: dict, out_dir: Path) -> list[str]:
    m, c = ep["metrics"], ep["checks"]
    name = ep.get("name", f"episode {i}")
    lines = [f"### {name}: {ep['verdict']}", ""]
    lines.append(
        f"final_err {_fmt(m['final_err'])} m, avg_err {_fmt(m['avg_err'])} m, min_err {_fmt(m['min_err'])} m, "
        f"initial {_fmt(m['initial_err'])} m, first within the success radius at step {m['first_reach_step']} "
        f"of {m['steps']}, success {m['success']}."
    )
    lines += ["", "| check | flagged | details |", "|---|---|---|"]
    j = c["jitter"]
    jd = f"threshold {_fmt(j['threshold'])} (typical {_fmt(j['typical_change'])}), max {_fmt(j['max_change'])}"
    if j["events"]:
        spikes = [f"{e['step']} (joints {e['joints']}, spike)" for e in j["events"] if e["kind"] == "spike"]
        if spikes:
            jd += "; jitter at steps " + _steps(spikes, 10)
    if j["abrupt_steps"]:
        jd += "; abrupt (not undone, not failing) at steps " + _steps(j["abrupt_steps"], 10)
    if j["chatter_joints"]:
        jd += f"; persistent chatter on joints {j['chatter_joints']}"
    lines.append(f"| action jitter | {j['flagged']} | {jd} |")
    jp = c["jump"]
    jpd = f"typical {_fmt(jp['typical_displacement'])} m/step, max {_fmt(jp['max_displacement'])} m"
    if jp["events"]:
        jpd += "; " + _steps(
            [
                f"step {e['step']} ({_fmt(e['displacement'])} m, manip {_fmt(e['manipulability'])}, "
                f"cond {_fmt(e['cond'])}, near singular {e['near_singular']})"
                for e in jp["events"]
            ],
            10,
        )
    lines.append(f"| TCP jumps | {jp['flagged']} | {jpd} |")
    o = c["oscillation"]
    lines.append(
        f"| oscillation at the goal | {o['flagged']} | {o['crossings']} crossings ({o['axis_crossings']} through the "
        f"goal, {o['radial_reversals']} radial reversals) in {o['steps_in_radius']} steps within the radius; "
        f"crossing steps {_steps(o['crossing_steps'])} |"
    )
    jl = c["joint_limits"]
    jld = ", ".join(f"joint {h['joint']} {h['side']} at steps {_steps(h['steps'], 8)}" for h in jl["hits"]) or "-"
    lines.append(f"| joint limits (warning) | {jl['flagged']} | {jld} |")
    s = c["singularity"]
    sd = (
        f"{len(s['steps'])} steps near singular, min manip {_fmt(s['min_manipulability'])}, max cond {_fmt(s['max_cond'])}"
        if s.get("available")
        else "no manipulability recorded"
    )
    lines.append(f"| near singular (warning) | {s['flagged']} | {sd} |")
    d = c["detour"]
    lines.append(
        f"| detour | {d['flagged']} | ratio {_fmt(d['ratio'])} (path {_fmt(d['path_length'])} m / straight "
        f"{_fmt(d['straight_line'])} m, to step {d['end_step']}; threshold {_fmt(d['threshold'])}) |"
    )
    sp = c["sprint"]
    lines.append(
        f"| last-moment sprint | {sp['flagged']} | avg_err / initial {_fmt(sp['avg_over_initial'])}"
        f"{'; ' + '; '.join(sp['reasons']) if sp['reasons'] else ''} |"
    )
    if ep["remedies"]:
        lines += ["", "Remedies:", ""]
        lines += [f"- **{k}**: {v}" for k, v in ep["remedies"].items()]
    if ep.get("plots"):
        lines += [""] + [_image(p, out_dir) for p in ep["plots"]]
    lines.append("")
    return lines


def _image(path: Any, out_dir: Path) -> str:
    """A Markdown image link to ``path``, relative to ``out_dir`` when it lies inside it."""
    rel = Path(path)
    try:
        rel = rel.resolve().relative_to(out_dir.resolve())
    except ValueError:
        pass
    return f"![{rel.name}]({rel.as_posix()})"


def _summary_table(episodes: Sequence[dict]) -> list[str]:
    lines = ["| episode | verdict | final_err [m] | avg_err [m] | first reach | failures | warnings |", "|---|---|---|---|---|---|---|"]
    for i, ep in enumerate(episodes):
        m = ep["metrics"]
        lines.append(
            f"| {ep.get('name', f'episode {i}')} | {ep['verdict']} | {_fmt(m['final_err'])} | {_fmt(m['avg_err'])} | "
            f"{m['first_reach_step']} | {', '.join(ep['failures']) or '-'} | {', '.join(ep['warnings']) or '-'} |"
        )
    return lines + [""]


def _key_values(title: str, values: dict) -> list[str]:
    lines = [f"## {title}", "", "| | |", "|---|---|"]
    for k, v in values.items():
        if isinstance(v, (dict, list)):
            v = json.dumps(v)
        lines.append(f"| {k} | {_fmt(v)} |")
    return lines + [""]


def write_report(result: Any, out_dir: str | Path) -> dict[str, Path]:
    """Write ``report.md`` and ``report.json`` into ``out_dir``; returns their paths.

    ``result`` is an :func:`analyze_episode` dict, a list of them, or a dict with ``episodes``
    (list), optionally ``curves`` (:func:`analyze_curves`), ``overall`` (:func:`summarize`, computed
    when absent), ``plots`` (list of PNG paths, linked from the Markdown), ``rollout`` and
    ``evaluation`` (flat dicts shown as key/value tables) and any plain metadata. Episodes may
    carry a ``name`` and ``plots`` (PNG paths shown under the episode). The Markdown opens with the
    overall verdict and a one-row-per-episode summary table. The JSON is plain (numpy types
    converted, NaN/inf -> null).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = _normalise_result(result)
    plain = to_plain(res)
    json_path = out_dir / "report.json"
    json_path.write_text(json.dumps(plain, indent=2, allow_nan=False) + "\n")

    ov = plain["overall"]
    lines = ["# Frozen-policy rollout report", "", f"**Overall verdict: {ov['verdict']}**", ""]
    counts = ", ".join(f"{v}: {n}" for v, n in ov["verdict_counts"].items())
    lines.append(f"{ov['episodes']} episodes ({counts}); success rate {_fmt(ov['success_rate'])}.")
    if ov["failure_counts"]:
        lines.append("Failures and warnings: " + ", ".join(f"{k} x{n}" for k, n in ov["failure_counts"].items()) + ".")
    lines.append("")
    if plain["episodes"]:
        lines += _summary_table(plain["episodes"])
    if isinstance(plain.get("rollout"), dict):
        lines += _key_values("Rollout", plain["rollout"])
    if isinstance(plain.get("evaluation"), dict):
        lines += _key_values("Evaluation (means over the episodes)", plain["evaluation"])
    if ov["remedies"]:
        lines += ["## Remedies", "", REMEDY_FLAGS_NOTE, ""] + [f"- **{k}**: {v}" for k, v in ov["remedies"].items()] + [""]
    curves = plain.get("curves")
    if curves:
        lines += ["## Training curves", "", f"Verdict: {curves['verdict']}.", "", "| pattern | detected | hint |", "|---|---|---|"]
        for name, p in curves["patterns"].items():
            det = p["detected"] if p["decided"] else "undecided"
            lines.append(f"| {name} | {det} | {p['hint'] if p['detected'] else '-'} |")
        lines.append("")
    if plain["episodes"]:
        lines += ["## Episodes", ""]
        for i, ep in enumerate(plain["episodes"]):
            lines += _episode_markdown(i, ep, out_dir)
    plots = plain.get("plots")
    if plots:
        lines += ["## Plots", ""] + [_image(p, out_dir) for p in plots] + [""]
    md_path = out_dir / "report.md"
    md_path.write_text("\n".join(lines))
    return {"markdown": md_path, "json": json_path}
