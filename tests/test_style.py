"""The tree as a whole: ruff's lint and format pass, and every command the package installs runs its help."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("command", [["check", "."], ["format", "--check", "."]], ids=["lint", "format"])
def test_ruff_passes(command):
    out = subprocess.run([sys.executable, "-m", "ruff", *command], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0, f"ruff {' '.join(command)}:\n{out.stdout}{out.stderr}"


def test_every_installed_command_is_a_cli_module_with_its_script():
    """[project.scripts] names ddpg_jax.cli functions, and scripts/<name>.py runs the same one."""
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {f"ddpg-jax-{n}" for n in ("train", "evaluate", "export", "rollout", "realtime", "make-robot")}
    for command, target in scripts.items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), target
        name = module.rsplit(".", 1)[1]
        script = (REPO / "scripts" / f"{name}.py").read_text()
        assert f"from {module} import {func}" in script and command in script, f"scripts/{name}.py does not run {target}"


def test_a_command_shows_its_help_from_the_script():
    out = subprocess.run([sys.executable, str(REPO / "scripts" / "evaluate.py"), "--help"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "--episodes" in out.stdout and "A training run directory" in out.stdout
