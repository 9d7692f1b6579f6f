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
``"ok"``, ``"reaches, with flaws"`` (ends on the goal, but jitters, jumps, oscillates, detours or
sprints), ``"converged to a poor policy"`` (gets close but does not end on the goal) or ``"did not
converge"`` (never gets close), with the document's remedy for each failure.

:func:`analyze_curves` reads the training log for the document's three curve shapes (critic loss
falling while the return is flat; actor loss falling while the critic loss rises; a late collapse
of the return after it had stabilised). :func:`write_report` writes both as ``report.md`` and
``report.json``.

Index conventions (every reported step index is an index into the recorded arrays):

* an action-change step ``t`` (jitter) is the change from ``actions[t - 1]`` to ``actions[t]``;
* a TCP-jump step ``t`` is the displacement from ``tcp_pos[t - 1]`` to ``tcp_pos[t]``;
* a crossing step ``t`` is the first sample on the new side of the goal (or the turning sample).

Everything here is NumPy on recorded arrays except :func:`kinematic_quality`, which calls the
project's JAX kinematics. The parts: the thresholds, verdicts and remedies (``config``), the
per-episode checks (``checks``), the curve reading (``curves``) and the summary and report
(``report``); this package holds all their names.
"""

from ddpg_jax.evaluate.diagnostics.checks import (
    KinematicQuality,
    analyze_episode,
    check_detour,
    check_jitter,
    check_joint_limits,
    check_jumps,
    check_oscillation,
    check_singularity,
    check_sprint,
    kinematic_quality,
)
from ddpg_jax.evaluate.diagnostics.config import (
    CURVE_HINTS,
    REMEDIES,
    REMEDY_FLAGS_NOTE,
    VERDICT_FLAWED,
    VERDICT_NOT_CONVERGED,
    VERDICT_OK,
    VERDICT_POOR,
    VERDICTS,
    DiagnosticsConfig,
)
from ddpg_jax.evaluate.diagnostics.curves import analyze_curves
from ddpg_jax.evaluate.diagnostics.report import summarize, to_plain, write_report

__all__ = [
    "CURVE_HINTS",
    "REMEDIES",
    "REMEDY_FLAGS_NOTE",
    "VERDICTS",
    "VERDICT_FLAWED",
    "VERDICT_NOT_CONVERGED",
    "VERDICT_OK",
    "VERDICT_POOR",
    "DiagnosticsConfig",
    "KinematicQuality",
    "analyze_curves",
    "analyze_episode",
    "check_detour",
    "check_jitter",
    "check_joint_limits",
    "check_jumps",
    "check_oscillation",
    "check_singularity",
    "check_sprint",
    "kinematic_quality",
    "summarize",
    "to_plain",
    "write_report",
]
