"""The one validation helper (ddpg_jax.core.checks) every config's validate() calls, and the one success radius."""

from __future__ import annotations

import dataclasses

import pytest

from ddpg_jax.core import checks
from ddpg_jax.core.utils import FieldError
from ddpg_jax.deploy.realtime import GoalConfig, RealtimeConfig, RealtimeError
from ddpg_jax.envs import task
from ddpg_jax.evaluate.diagnostics import DiagnosticsConfig
from ddpg_jax.evaluate.rollout import RolloutConfig, RolloutError
from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.learn.learner import LearnerConfig


def test_type_tests():
    assert checks.is_int(3) and not checks.is_int(True) and not checks.is_int(3.0)
    assert checks.is_number(0.5) and checks.is_number(2) and not checks.is_number(False) and not checks.is_number(float("nan"))
    assert checks.is_vector([1, 2, 3], 3) and not checks.is_vector([1, 2], 3) and not checks.is_vector(["a", 1, 2], 3)


def test_check_stops_at_the_first_failure_and_keeps_each_configs_wording():
    @dataclasses.dataclass
    class Config:
        num_envs: int = 0
        gamma: float = 2.0

    calls = []
    with pytest.raises(FieldError) as err:
        checks.check(Config(), [("num_envs", False, "a positive integer"), ("gamma", lambda: calls.append(1) or False, "in (0, 1)")])
    assert str(err.value) == "--num-envs=0 is not allowed: a positive integer" and calls == []
    assert (err.value.field, err.value.value, err.value.allowed) == ("num_envs", 0, "a positive integer")
    with pytest.raises(FieldError, match=r"^Config.gamma=2.0 is not allowed: in \(0, 1\)$"):
        checks.check(Config(num_envs=1), [("gamma", False, "in (0, 1)")], checks.ATTRIBUTE)


@pytest.mark.parametrize(
    "make, error, message",
    [
        (lambda: TrainConfig(num_envs=True), ValueError, "--num-envs=True is not allowed: a positive integer"),
        (lambda: TrainConfig().replace(horizon=0), ValueError, "--horizon=0 is not allowed: an integer >= 1"),
        (lambda: LearnerConfig(policy_delay=0), ValueError, "--policy-delay=0 is not allowed: a positive integer"),
        (lambda: DiagnosticsConfig(jump_window=0), ValueError, "DiagnosticsConfig.jump_window=0; allowed: an integer >= 1"),
        (lambda: RolloutConfig(episodes=0), RolloutError, "episodes=0; allowed: an integer >= 1"),
        (lambda: RealtimeConfig(spin_s=1.0), RealtimeError, "RealtimeConfig.spin_s=1.0 is not allowed: in [0, 0.01] s"),
        (lambda: GoalConfig(seed=True), RealtimeError, "GoalConfig.seed=True is not allowed: an integer"),
    ],
)
def test_every_config_validates_through_the_helper(make, error, message):
    with pytest.raises(error) as err:
        make().validate()
    assert str(err.value) == message and isinstance(err.value, FieldError)


def test_the_success_radius_is_declared_once():
    """The task declares it (task.SUCCESS_RADIUS, ReachConfig's default); the diagnostics take the task's."""
    assert task.ReachConfig().success_radius == task.SUCCESS_RADIUS == 0.02
    assert DiagnosticsConfig().success_radius is None
    assert DiagnosticsConfig().for_task().success_radius == task.SUCCESS_RADIUS
    wide = task.ReachConfig(success_radius=0.05)
    assert DiagnosticsConfig().for_task(wide).success_radius == 0.05
    assert DiagnosticsConfig(success_radius=0.01).for_task(wide).success_radius == 0.01
