"""The notebooks run top to bottom on the CPU and are committed without outputs.

Both notebooks are executed once (module fixture) with nbclient, each in its own kernel of this
interpreter, concurrently (XLA compiles on one core: two kernels use both of a 2-core machine), in a
temporary working directory, with ``JAX_PLATFORMS=cpu`` and the suite's persistent compilation
cache (``DDPG_JAX_CACHE_DIR``). The quickstart trains ``tests/_small_run.py``'s SMALL config and
rolls out 3 episodes of it, as test_rollout.py does, so those compiled
programs come from the cache. The bring-your-own-arm
notebook compiles a new arm's programs (its D-H constants are baked into them); its kernel runs
with XLA's backend optimisation off, which halves those compiles on a CPU from a cold cache (the
programs are tiny: the run is smoke-sized either way). The tests then read the numbers the
notebooks printed and the files they wrote.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from _small_run import SMALL  # noqa: E402  (tests/ is on sys.path)

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
NAMES = ("quickstart", "bring_your_own_arm")
CELL_TIMEOUT_S = 300  # per cell; a cold compile of the training chunk on a loaded 2-core CPU takes ~90 s


def _notebook(name: str):
    return nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)


def _client(nb, cwd: Path):
    """A client whose kernel is this interpreter's ipykernel (never a user-level "python3" kernelspec)."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    km = AsyncKernelManager(kernel_name="python3", kernel_spec_manager=KernelSpecManager(kernel_dirs=[]))
    return nbclient.NotebookClient(
        nb, km=km, timeout=CELL_TIMEOUT_S, resources={"metadata": {"path": str(cwd)}}, allow_errors=False,
    )  # fmt: skip


def _kernel_env(name: str) -> dict[str, str]:
    from ddpg_jax.core import utils

    env = dict(os.environ, JAX_PLATFORMS="cpu", DDPG_JAX_CACHE_DIR=str(utils.default_cache_dir()))
    if name == "bring_your_own_arm":  # a new arm: nothing in the cache is its program (see the docstring)
        # conftest sets level 1 for the whole suite; this kernel replaces it (not a second, competing flag)
        env["XLA_FLAGS"] = utils.with_xla_flag(env.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0")
    return env


async def _execute_all(jobs):
    return await asyncio.gather(*(client.async_execute(env=env) for client, env in jobs), return_exceptions=True)


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """{name: (executed notebook, working directory, exception or None)}."""
    runs = {}
    jobs = []
    for name in NAMES:
        nb = _notebook(name)
        cwd = tmp_path_factory.mktemp(f"nb_{name}")
        runs[name] = [nb, cwd, None]
        jobs.append((_client(nb, cwd), _kernel_env(name)))
    for name, outcome in zip(NAMES, asyncio.run(_execute_all(jobs))):
        if isinstance(outcome, BaseException):
            runs[name][2] = outcome
    return {name: tuple(v) for name, v in runs.items()}


def _ran(executed, name):
    nb, cwd, error = executed[name]
    if error is not None:
        pytest.fail(f"notebooks/{name}.ipynb failed: {type(error).__name__}: {error}")
    return nb, cwd


def _printed(nb) -> str:
    """Everything the code cells printed (stdout) and returned as plain text."""
    parts = []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out.output_type == "stream" and out.name == "stdout":
                parts.append(out.text)
            elif out.output_type == "execute_result":
                parts.append(out.data.get("text/plain", ""))
    return "".join(parts)


def _images(nb) -> int:
    return sum("image/png" in out.get("data", {}) for cell in nb.cells for out in cell.get("outputs", []))


def _number(text: str, pattern: str) -> float:
    """The first group of ``pattern`` (a regex of a line the notebook prints) as a float."""
    match = re.search(pattern, text)
    assert match is not None, f"the notebook did not print a line matching {pattern!r}"
    return float(match.group(1).replace(",", ""))


# ------------------------------------------------------------------------------------------------
# The committed files
# ------------------------------------------------------------------------------------------------


def test_committed_notebooks_have_no_outputs_and_no_logic():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(NAMES), "every notebook is executed here"
    index = (NOTEBOOKS / "README.md").read_text()
    for name in NAMES:
        nb = _notebook(name)
        nbformat.validate(nb)
        assert "widgets" not in nb.metadata, f"{name}: saved widget state (clear the outputs before committing)"
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and any("ddpg_jax" in c.source for c in code)
        for i, cell in enumerate(code):
            assert cell.outputs == [], f"{name}: code cell {i} has outputs (clear them before committing)"
            assert cell.execution_count is None, f"{name}: code cell {i} has an execution count"
            # No logic in a notebook: it calls the package, it defines nothing.
            assert not re.search(r"^\s*(def|class)\s|\blambda\b", cell.source, re.M), f"{name}: code cell {i} defines a function"
        assert f"{name}.ipynb" in index, f"notebooks/README.md does not list {name}.ipynb"


# ------------------------------------------------------------------------------------------------
# quickstart.ipynb
# ------------------------------------------------------------------------------------------------


def test_quickstart_trains_the_small_config(executed):
    from ddpg_jax.learn.config import TrainConfig

    _, cwd = _ran(executed, "quickstart")
    run_dir = cwd / "runs" / "quickstart" / "run"
    saved = json.loads((run_dir / "config.json").read_text())["train"]
    expected = json.loads(json.dumps(dataclasses.asdict(TrainConfig.from_fields(**SMALL))))
    differ = {k: (saved.get(k), v) for k, v in expected.items() if saved.get(k) != v}
    assert differ == {}, f"the quickstart's config drifted from tests/_small_run.py SMALL (its compiled chunk is shared): {differ}"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["chunk"] for r in rows] == [1, 2, 3, 4]
    assert rows[-1]["transitions"] == SMALL["total_steps"]
    assert (run_dir / "plots" / "training_curves.png").stat().st_size > 10_000


def test_quickstart_shows_kinematics_evaluation_and_replay(executed):
    from ddpg_jax.model.robot import load_robot

    nb, cwd = _ran(executed, "quickstart")
    text = _printed(nb)
    ur5e = load_robot("ur5e")
    links = float(np.abs(ur5e.dh.a).sum() + np.abs(ur5e.dh.d).sum())
    farthest = _number(text, r"farthest TCP ([0-9.]+) m from the base")
    assert 0.8 * links < farthest <= links, (farthest, links)
    # The evaluation table: the kinematic column is run()'s eval.json, the C MuJoCo column a real evaluation.
    run_dir = cwd / "runs" / "quickstart" / "run"
    ev = json.loads((run_dir / "eval.json").read_text())
    row = re.search(r"^\s*final_err\s+(\S+)\s+(\S+)\s*$", text, re.M)
    assert row is not None, "the quickstart did not print the evaluation table's final_err row"
    kin, mj = map(float, row.groups())
    assert kin == pytest.approx(ev["final_err"], abs=1e-4)
    assert 0.0 < mj < 2.0
    report = json.loads((run_dir / "rollout" / "report.json").read_text())
    assert len(report["episodes"]) == 3
    episode_plots = sorted((run_dir / "rollout" / "plots").glob("episode_*.png"))
    assert len(episode_plots) == 4
    assert _images(nb) >= 1 + 1 + len(episode_plots)  # workspace, training curves, the worst episode's plots


def _assert_export_check(text: str) -> None:
    """The notebook printed the export's check: |torch - jax| within twice the float32 bound (each
    side within it of the exact actions), the bound small enough to mean something."""
    diff = _number(text, r"export check: max \|torch - jax\| = (\S+)")
    bound = _number(text, r"export check: .*float32 rounding allows up to (\S+); tensors bit-exact")
    assert 0 < bound < 1e-2 and diff <= 2 * bound, (diff, bound)


def test_quickstart_export_runs_with_torch_like_jax(executed):
    nb, cwd = _ran(executed, "quickstart")
    text = _printed(nb)
    work = cwd / "runs" / "quickstart"
    for suffix in (".pt", ".pt2", ".json"):
        assert (work / f"actor{suffix}").stat().st_size > 1_000
    assert json.loads((work / "actor.json").read_text())["robot"]["name"] == "ur5e"
    _assert_export_check(text)
    rolled_out = 3 * 150  # episodes x horizon: every observation of the rollout
    bound = _number(text, r"float32 rounding allows up to (\S+) on the rolled out observations")
    assert 0 < bound < 1e-2
    for form in ("torch.jit", "torch.export"):
        assert int(_number(text, rf"max \|{form} - jax\| over (\d+) rolled out")) == rolled_out
        # each side is within the bound of the exact actions (ddpg_jax.deploy.export.float32_bound)
        assert _number(text, rf"max \|{form} - jax\| over \d+ rolled out observations: (\S+)") <= 2 * bound


# ------------------------------------------------------------------------------------------------
# bring_your_own_arm.ipynb
# ------------------------------------------------------------------------------------------------


def test_bring_your_own_arm_table_model_and_fk(executed):
    from ddpg_jax.envs import make_config, task
    from ddpg_jax.model import mjcf
    from ddpg_jax.model.robot import load_robot

    nb, cwd = _ran(executed, "bring_your_own_arm")
    text = _printed(nb)
    work = cwd / "runs" / "my_arm"
    robot = load_robot(work / "my_arm.toml")
    assert robot.name == "my_arm" and robot.num_joints == 6
    assert not np.allclose(robot.dh.a, load_robot("ur5e").dh.a), "a new arm, not a copy of the UR5e"
    # The servo-gain rule of robots/ur5e/ur5e.toml, to the table's rounding.
    cfg = make_config("reach")
    step = task.max_step(robot.vel_max, cfg)
    np.testing.assert_allclose(robot.kp * step / robot.effort_max, 1.0, rtol=5e-3)
    np.testing.assert_allclose(robot.kd / (robot.kp * cfg.control_dt / 2), 1.0, rtol=5e-3)
    assert "a broken table is refused" in text and "joint row 3" in text and "q_min_deg" in text
    assert (work / "my_arm.xml").read_text() == mjcf.generate_mjcf(robot)
    assert _number(text, r"max \|D-H flange - MuJoCo tcp site\| over 100 configurations = (\S+) m") < 1e-9
    assert _number(text, r"max \|R_D-H - R_MuJoCo\| entry over 100 configurations = (\S+)") < 1e-9


def test_bring_your_own_arm_trains_and_exports(executed):
    nb, cwd = _ran(executed, "bring_your_own_arm")
    text = _printed(nb)
    work = cwd / "runs" / "my_arm"
    saved = json.loads((work / "run" / "config.json").read_text())
    assert saved["robot"]["name"] == "my_arm" and saved["train"]["backend"] == "kinematic"
    ev = json.loads((work / "run" / "eval.json").read_text())
    assert ev["episodes"] == 8 and 0.0 < ev["final_err"] < 2.0
    assert _images(nb) >= 1  # the training curves
    meta = json.loads((work / "actor.json").read_text())
    assert meta["robot"]["name"] == "my_arm"
    _assert_export_check(text)
    # The exported file alone (torch, C MuJoCo from its metadata) was rolled out.
    report = json.loads((work / "actor_rollout" / "report.json").read_text())
    assert report["rollout"]["source_kind"] == "torchscript" and report["rollout"]["robot"] == "my_arm"
    assert len(report["episodes"]) == 2
