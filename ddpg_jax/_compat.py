"""The module paths of ddpg_jax before its layers became packages (issue 40), as aliases.

``import ddpg_jax.export`` (or ``from ddpg_jax import rollout``, ``monkeypatch.setattr("ddpg_jax.train.X", ...)``)
still works: each old path in :data:`MOVED` is the *same module object* as its new home, so
attributes, private names and monkeypatching behave as before. Nothing is imported until an old
path is asked for. The README's "Changes" table lists the same moves; new code imports the new paths
(``tests/test_layers.py`` checks that the package never uses an old one).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys

MOVED: dict[str, str] = {
    "ddpg_jax.utils": "ddpg_jax.core.utils",
    "ddpg_jax.robot": "ddpg_jax.model.robot",
    "ddpg_jax.mjcf": "ddpg_jax.model.mjcf",
    "ddpg_jax.kinematics": "ddpg_jax.model.kinematics",
    "ddpg_jax.rotations": "ddpg_jax.model.rotations",
    "ddpg_jax.networks": "ddpg_jax.learn.networks",
    "ddpg_jax.learner": "ddpg_jax.learn.learner",
    "ddpg_jax.buffer": "ddpg_jax.learn.buffer",
    "ddpg_jax.returns": "ddpg_jax.learn.returns",
    "ddpg_jax.parallel": "ddpg_jax.learn.parallel",
    "ddpg_jax.config": "ddpg_jax.learn.config",
    "ddpg_jax.trainer": "ddpg_jax.learn.trainer",
    "ddpg_jax.checkpoint": "ddpg_jax.runs.checkpoint",
    "ddpg_jax.rundir": "ddpg_jax.runs.rundir",
    "ddpg_jax.evaluation": "ddpg_jax.evaluate.evaluation",
    "ddpg_jax.rollout": "ddpg_jax.evaluate.rollout",
    "ddpg_jax.diagnostics": "ddpg_jax.evaluate.diagnostics",
    "ddpg_jax.plots": "ddpg_jax.evaluate.plots",
    "ddpg_jax.render": "ddpg_jax.evaluate.render",
    "ddpg_jax.precision": "ddpg_jax.evaluate.precision",
    "ddpg_jax.export": "ddpg_jax.deploy.export",
    "ddpg_jax.realtime": "ddpg_jax.deploy.realtime",
    "ddpg_jax.online": "ddpg_jax.deploy.online",
    "ddpg_jax.train": "ddpg_jax.training.loop",
    "ddpg_jax.progress": "ddpg_jax.training.progress",
}
"""Old module path -> the module it now is."""


class _AliasLoader(importlib.abc.Loader):
    """Loads an old path as the module of its new path (imported on demand), unchanged."""

    def __init__(self, target: str):
        self.target = target
        self._spec = None

    def create_module(self, spec):
        module = importlib.import_module(self.target)
        self._spec = module.__spec__  # the import system sets the alias's spec on it next; put it back below
        return module

    def exec_module(self, module) -> None:
        module.__spec__ = self._spec


class _AliasFinder(importlib.abc.MetaPathFinder):
    """Finds the old paths of :data:`MOVED`, ahead of every other finder (an editable install of an older
    checkout, say, would otherwise serve its own flat module under the old name)."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(MOVED[fullname]))


def install() -> None:
    """Make the old paths importable (idempotent; ``ddpg_jax/__init__`` calls it)."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _AliasFinder())
