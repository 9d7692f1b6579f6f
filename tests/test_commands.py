"""The commands as a first run meets them: what they print, and one line for every bad path or file.

One SMALL kinematic run (tests/_small_run.py, the chunk served by the persistent compilation cache)
is trained by scripts/train.py's main with no --out, in a scratch folder at 80 columns, keeping 2
checkpoints and the last one without its replay buffer; it is exported once. Every refusal below
runs a command in this process on a corrupt copy of that run (shutil.copytree) or with a folder
that cannot be written, and checks: exit code 2, one line on stderr naming the file or folder,
nothing written, and no work done (the function that would do it is replaced by one that fails).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import tyro
from _small_run import SMALL, cli_args, load_script  # noqa: E402  (tests/ is on sys.path)

from ddpg_jax.core.utils import folder_problem, one_line, read_json_object
from ddpg_jax.runs import checkpoint

REPO = Path(__file__).resolve().parents[1]
CHUNKS = SMALL["total_steps"] // (SMALL["num_envs"] * SMALL["chunk_steps"])  # 4: a checkpoint after each
ON_LINUX_PROC = Path("/proc/self").is_dir()
"""/proc: a folder that looks writable (even to root) and holds no new files."""


def snapshot(root: Path) -> dict:
    """Every path under ``root`` with, for files, a hash of its bytes."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir" for p in sorted(root.rglob("*"))}


def _fail(*args, **kwargs):
    raise AssertionError("work started before the inputs and outputs were checked")


def fits_80_columns(text: str) -> bool:
    """Every line within 80 columns, but one that holds a path longer than a line leaves (the
    scratch folders' paths are long; a path is never broken)."""
    long = [line for line in text.splitlines() if len(line) > 80 and not any("/" in word and len(word) > 30 for word in line.split())]
    assert long == [], long
    return True


def one_error_line(captured) -> str:
    """The single ``error:`` line of a refused command (nothing else on stderr, no traceback)."""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err + captured.out
    return lines[0]


# ---------------------------------------------------------------------------------------- the run
@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """(scratch folder, run folder, stdout of train.py): ``python scripts/train.py`` without --out,
    a checkpoint per chunk, the newest 2 kept, the last without its replay buffer."""
    base = tmp_path_factory.mktemp("first_run")
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.chdir(base)
        mp.setenv("COLUMNS", "80")
        argv = [*cli_args({**SMALL, "checkpoint_every": 1}), "--keep-checkpoints", "2", "--no-save-buffer", "--no-progress"]
        assert load_script("train").main(argv) == 0
    runs = [p for p in (base / "runs").iterdir() if not p.is_symlink()]
    assert len(runs) == 1
    return base, runs[0], out.getvalue()


@pytest.fixture(scope="module")
def actor(first_run, tmp_path_factory):
    """The run's actor exported to a folder of its own (actor.pt, .pt2, .json)."""
    pytest.importorskip("torch")
    from ddpg_jax.deploy.export import export_run

    path = tmp_path_factory.mktemp("actor") / "actor.pt"
    export_run(first_run[1], path)
    return path


def copy_run(run: Path, dest: Path) -> Path:
    shutil.copytree(run, dest, ignore=shutil.ignore_patterns("tb", "plots"))
    return dest


# ---------------------------------------------------------------------------------------- train.py's output
def test_train_names_its_run_links_latest_and_fits_80_columns(first_run):
    base, run, text = first_run
    lines = text.splitlines()
    rel = Path("runs") / run.name
    assert (base / "runs" / "latest").is_symlink() and (base / "runs" / "latest").resolve() == run.resolve()
    start = [line for line in lines if line.startswith("run folder: ")]
    assert start == [f"run folder: {rel} (runs/latest points at it)"] and lines.index(start[0]) < 3  # printed before training
    banner = lines[: lines.index(start[0])]
    assert banner and banner[0].startswith("training ur5e reach, ddpg") and all(len(line) <= 80 for line in banner)
    assert all(len(line) <= 80 for line in lines if not line.startswith("  python") and "pip install" not in line)


def test_train_prints_the_next_commands_as_plain_unwrapped_lines(first_run):
    base, run, text = first_run
    rel = Path("runs") / run.name
    lines = text.splitlines()
    following = lines[lines.index("next:") + 1 :]
    assert following == [
        f"  python scripts/evaluate.py {rel}",
        f'  pip install ".[export]" && python scripts/export.py {rel}',
        f"  python scripts/rollout.py {rel / 'actor.pt'}",
        f"  python scripts/realtime.py {rel / 'actor.pt'}",
    ]
    assert len(following[1]) > 80  # longer than the terminal, and still one line: it pastes as it is


def test_train_summary_gives_the_run_folders_size(first_run):
    _, run, text = first_run
    from ddpg_jax.runs.rundir import disk_usage

    total, ckpt = disk_usage(run)
    assert 0 < ckpt < total
    row = [line for line in text.splitlines() if "run folder on disk [MB] (checkpoints)" in line]
    assert len(row) == 1 and f"{total / 1e6:.1f} ({ckpt / 1e6:.1f})" in row[0], row


def test_keep_checkpoints_and_no_save_buffer(first_run):
    _, run, text = first_run
    assert checkpoint.saved_steps(run) == [CHUNKS - 1, CHUNKS]  # --keep-checkpoints 2
    assert not any(checkpoint.has_buffer(run, s) for s in (CHUNKS - 1, CHUNKS))  # a finished run keeps none
    assert not list((run / "checkpoints").rglob(checkpoint.BUFFER_ITEM))
    said = " ".join(text.split())
    assert "kept: 2 checkpoints, the replay buffer in none (a finished run keeps none unless --save-buffer)" in said
    assert "trained on each joint's whole range (--sample-fraction 1): evaluate, rollout and realtime draw their goals from it" in said


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """SMALL stopped after 2 of its 4 chunks, a checkpoint after each: an unfinished run."""
    from ddpg_jax.learn.config import TrainConfig
    from ddpg_jax.training.loop import train

    out = tmp_path_factory.mktemp("stopped") / "run"
    result = train(TrainConfig.from_fields(**{**SMALL, "checkpoint_every": 1}), out, max_chunks=2, progress=False)
    assert result["stopped"] and not result["interrupted"]
    return out


def test_an_unfinished_run_keeps_the_replay_buffer_in_its_newest_checkpoint_only(stopped_run):
    assert checkpoint.saved_steps(stopped_run) == [1, 2]
    assert [checkpoint.buffer_layout(stopped_run, s) for s in (1, 2)] == ["none", "item"]
    assert checkpoint.disk_note(stopped_run) == "2 checkpoints, the replay buffer in checkpoint 2"
    from ddpg_jax.runs.rundir import check_run_dir, resume_line

    check_run_dir(stopped_run, resume=True, overwrite=False)  # resumable
    from ddpg_jax.learn.config import TrainConfig

    assert (
        resume_line(stopped_run, TrainConfig.from_fields(**SMALL))
        == f"resuming from checkpoint 2 of {stopped_run}: 1,280 of 2,560 transitions done"
    )


def test_a_checkpoint_without_its_buffer_restores_with_an_empty_one_only_when_asked(first_run):
    import jax
    import numpy as np

    from ddpg_jax.learn.trainer import Trainer
    from ddpg_jax.runs.rundir import load_trainer_config

    _, run, _ = first_run
    abstract = jax.eval_shape(Trainer(load_trainer_config(run)).init)
    with pytest.raises(checkpoint.NoBufferError, match="saved without its replay buffer"):
        checkpoint.restore(run, "state", abstract)
    state, step = checkpoint.restore(run, "state", abstract, require_buffer=False)  # online fine-tuning's way
    assert step == CHUNKS and int(state.env_steps) == CHUNKS * SMALL["chunk_steps"]
    assert int(state.buffer.filled) == 0 and not np.any(np.asarray(state.buffer.obs))
    with pytest.raises(checkpoint.NoBufferError):  # the older one dropped its buffer at the next save
        checkpoint.restore(run, "state", abstract, step=CHUNKS - 1)


def test_resume_of_a_checkpoint_without_its_buffer_says_so_in_one_line(first_run, monkeypatch, capsys):
    base, run, _ = first_run
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _fail)
    before = snapshot(run)
    assert load_script("train").main(["--out", str(base / "runs" / "latest"), "--resume", "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr())
    assert "saved without its replay buffer" in line and "bit for bit" in line and "evaluates and exports" in line
    assert snapshot(run) == before


def test_evaluate_scores_in_percent_and_mm_and_names_the_physics(first_run, capsys, monkeypatch):
    _, run, _ = first_run
    evaluate = load_script("evaluate")
    monkeypatch.setenv("COLUMNS", "80")
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=4)) == 0  # no --backend on a CPU-only machine: C MuJoCo
    text = capsys.readouterr().out
    assert fits_80_columns(text)
    assert "scored on C MuJoCo (--backend cpu: the default on a CPU-only machine)" in " ".join(text.split())
    assert "pairs drawn from each joint's whole range, as trained" in " ".join(text.split())
    assert "orientation" not in text  # a position-only task
    ev = json.loads((run / "eval_cpu.json").read_text())
    assert ev["backend"] == "cpu" and ev["episodes"] == 4
    rows = {m.group(1).strip(): m.group(2) for m in re.finditer(r"│ (.+?) +│ +(\S+) │", text)}
    assert rows["success at 2 cm [%]"] == f"{ev['success_rate'] * 100:.1f}"
    assert rows["final error, median [mm]"] == f"{ev['final_err_median'] * 1e3:.1f}"
    assert rows["final error, mean [mm]"] == f"{ev['final_err'] * 1e3:.1f}"
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=4, backend="kinematic")) == 0
    assert "scored on the kinematic twin (ideal servo) (--backend kinematic)" in capsys.readouterr().out
    # A second evaluation keeps the first one's file unless --overwrite, and says so in one line first.
    before = (run / "eval_kinematic.json").read_bytes()
    monkeypatch.setattr("ddpg_jax.evaluate.evaluation.evaluate_policy", _fail)
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=8, backend="kinematic")) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {run / 'eval_kinematic.json'} exists (an earlier evaluation); pass --overwrite to replace it"
    assert (run / "eval_kinematic.json").read_bytes() == before
    monkeypatch.undo()
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=8, backend="kinematic", overwrite=True)) == 0
    assert json.loads((run / "eval_kinematic.json").read_text())["episodes"] == 8
    # Pairs from another share of the joint ranges go to a file of their own, and the output says both ranges.
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=4, backend="kinematic", sample_fraction=0.5)) == 0
    said = " ".join(capsys.readouterr().out.split())
    assert "pairs drawn from the central 50% of each joint's range; it trained on each joint's whole range" in said
    other = json.loads((run / "eval_kinematic_range0.5.json").read_text())
    assert other["pairs_range"] == "the central 50% of each joint's range" and other["episodes"] == 4
    assert json.loads((run / "eval_kinematic.json").read_text())["episodes"] == 8  # the run's own evaluation kept
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=4, sample_fraction=1.5)) == 2
    assert capsys.readouterr().err.strip() == "error: --sample-fraction=1.5; allowed: a share of each joint's range in (0, 1]"


# ---------------------------------------------------------------------------------------- unwritable folders
@pytest.mark.skipif(not ON_LINUX_PROC, reason="needs Linux's /proc")
def test_unwritable_or_impossible_folders_are_one_line_before_any_work(first_run, actor, tmp_path, monkeypatch, capsys):
    _, run, _ = first_run
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _fail)
    monkeypatch.setattr("ddpg_jax.evaluate.rollout.rollout", _fail)
    monkeypatch.setattr("ddpg_jax.deploy.realtime.run", _fail)
    (tmp_path / "README.md").write_text("a file")
    train, rollout, realtime = load_script("train"), load_script("rollout"), load_script("realtime")
    small = [*cli_args(SMALL), "--no-progress"]
    cases = [
        (lambda: train.main([*small, "--out", "/proc/nope"]), "--out /proc/nope: cannot write in /proc"),
        (lambda: train.main([*small, "--out", str(tmp_path / "README.md" / "run")]), f"{tmp_path / 'README.md'} is a file, not a folder"),
        (lambda: rollout.main(tyro.cli(rollout.Args, args=[str(actor), "--out", "/proc/ro", "--no-progress"])), "--out /proc/ro"),
        (lambda: rollout.main(tyro.cli(rollout.Args, args=[str(run), "--out", "/proc/ro", "--no-progress"])), "--out /proc/ro"),
        (lambda: realtime.main(realtime.Args(actor=actor, out=Path("/proc/rt"), quiet=True)), "--out /proc/rt"),
    ]
    for call, expect in cases:
        assert call() == 2, expect
        captured = capsys.readouterr()
        line = one_error_line(captured)
        assert expect in line and ("choose" in line), line
        assert captured.out == "", "no banner before the refusal"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md"]


def test_folder_problem_probes_without_leaving_anything(tmp_path):
    assert folder_problem(tmp_path / "new" / "deeper") is None and list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("x")
    assert folder_problem(tmp_path / "file") == f"{tmp_path / 'file'} exists and is not a folder"
    assert folder_problem(tmp_path / "file" / "run") == f"{tmp_path / 'file'} is a file, not a folder"
    if ON_LINUX_PROC:
        assert folder_problem("/proc/nope").startswith("cannot write in /proc")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_evaluate_checks_its_output_before_evaluating(first_run, tmp_path, monkeypatch, capsys):
    bad = copy_run(first_run[1], tmp_path / "run")
    (bad / "eval_kinematic.json").unlink(missing_ok=True)  # an earlier evaluation of the shared run
    (bad / "eval_kinematic.json").mkdir()
    monkeypatch.setattr("ddpg_jax.evaluate.evaluation.evaluate_policy", _fail)
    evaluate = load_script("evaluate")
    assert evaluate.main(evaluate.Args(run_dir=bad, episodes=4, backend="kinematic")) == 2
    line = one_error_line(capsys.readouterr())
    assert f"{bad / 'eval_kinematic.json'} is a folder" in line


# ---------------------------------------------------------------------------------------- corrupt run directories
@pytest.fixture
def commands(monkeypatch):
    """The run-directory commands, each (name, call(run_dir) -> exit code), with their work replaced by a failure."""
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _fail)
    monkeypatch.setattr("ddpg_jax.evaluate.evaluation.evaluate_policy", _fail)
    monkeypatch.setattr("ddpg_jax.evaluate.rollout.rollout", _fail)
    evaluate, train, rollout = load_script("evaluate"), load_script("train"), load_script("rollout")
    calls = {
        "evaluate": lambda d: evaluate.main(evaluate.Args(run_dir=d, episodes=4, backend="kinematic")),
        "train --resume": lambda d: train.main(["--out", str(d), "--resume", "--no-progress"]),
        "rollout": lambda d: rollout.main(tyro.cli(rollout.Args, args=[str(d), "--out", str(d / "ro"), "--no-progress"])),
    }
    if importlib_util_find("torch"):
        export = load_script("export")
        monkeypatch.setattr("ddpg_jax.deploy.export.export_params", _fail)
        calls["export"] = lambda d: export.main(export.Args(run_dir=d))
    return calls


def importlib_util_find(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


@pytest.mark.parametrize("damage", ["truncated", "not_json", "not_an_object"])
def test_corrupt_config_json_is_one_line_naming_it(damage, first_run, commands, tmp_path, capsys):
    bad = copy_run(first_run[1], tmp_path / "run")
    config = bad / "config.json"
    text = config.read_text()
    config.write_text({"truncated": text[: len(text) // 3], "not_json": "", "not_an_object": "[1, 2]"}[damage])
    before = snapshot(bad)
    for name, call in commands.items():
        assert call(bad) == 2, name
        line = one_error_line(capsys.readouterr())
        assert str(config) in line and ("restore it from a copy" in line or "train the run again" in line), (name, line)
    assert snapshot(bad) == before


def test_truncated_checkpoint_data_is_one_line_naming_the_file(first_run, commands, tmp_path, capfd):
    bad = copy_run(first_run[1], tmp_path / "run")
    data = sorted(p for p in (bad / "checkpoints" / str(CHUNKS) / "actor").rglob("d/*") if p.is_file())
    assert data
    for p in data:
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    before = snapshot(bad)
    for name, call in [(n, c) for n, c in commands.items() if n != "train --resume"]:
        assert call(bad) == 2, name
        captured = capfd.readouterr()  # the file descriptors: orbax's reader threads print there
        line = one_error_line(captured)
        assert f"checkpoint {CHUNKS} of {bad} could not be read" in line and "is truncated" in line, (name, line)
        assert str(bad / "checkpoints" / str(CHUNKS) / "actor") in line
        assert f"delete {bad / 'checkpoints' / str(CHUNKS)} to fall back on checkpoint {CHUNKS - 1}" in line
        assert "asyncio" not in captured.err and "Exception ignored" not in captured.err
    assert snapshot(bad) == before


def test_damaged_checkpoint_data_of_the_same_size_is_one_line(first_run, tmp_path, monkeypatch, capfd):
    """Bytes changed in place (no truncation): the compressed arrays no longer decode."""
    bad = copy_run(first_run[1], tmp_path / "run")
    for p in (bad / "checkpoints" / str(CHUNKS) / "actor").rglob("d/*"):
        if p.is_file():
            raw = bytearray(p.read_bytes())
            raw[len(raw) // 2 :] = bytes(b ^ 0x5A for b in raw[len(raw) // 2 :])
            p.write_bytes(bytes(raw))
    monkeypatch.setattr("ddpg_jax.evaluate.evaluation.evaluate_policy", _fail)
    evaluate = load_script("evaluate")
    assert evaluate.main(evaluate.Args(run_dir=bad, episodes=4, backend="kinematic")) == 2
    captured = capfd.readouterr()
    line = one_error_line(captured)
    assert f"checkpoint {CHUNKS} of {bad} could not be read" in line and "does not decode" in line
    assert "Exception ignored" not in captured.err


@pytest.mark.parametrize("item", ["state", checkpoint.BUFFER_ITEM])
def test_resume_of_a_truncated_state_is_one_line_before_any_work(item, stopped_run, tmp_path, monkeypatch, capsys):
    bad = copy_run(stopped_run, tmp_path / "run")
    for p in (bad / "checkpoints" / "2" / item).rglob("d/*"):
        if p.is_file():
            p.write_bytes(b"")
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _fail)
    before = snapshot(bad)
    assert load_script("train").main(["--out", str(bad), "--resume", "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr())
    assert line.startswith(f"error: --resume: checkpoint 2 of {bad} could not be read") and "is truncated" in line
    assert str(bad / "checkpoints" / "2" / item) in line and line.endswith("train the run again")  # checkpoint 1 cannot resume
    assert snapshot(bad) == before


def test_an_unreadable_step_metadata_is_one_line_without_absl_lines(first_run, tmp_path, monkeypatch, capfd):
    bad = copy_run(first_run[1], tmp_path / "run")
    (bad / "checkpoints" / str(CHUNKS) / "_CHECKPOINT_METADATA").write_text("{")
    monkeypatch.setattr("ddpg_jax.evaluate.evaluation.evaluate_policy", _fail)
    import logging

    absl = logging.getLogger("absl")
    handler = logging.StreamHandler(sys.stderr)  # as absl's own handler prints in a command's process
    absl.addHandler(handler)
    try:
        evaluate = load_script("evaluate")
        assert evaluate.main(evaluate.Args(run_dir=bad, episodes=4, backend="kinematic")) == 2
    finally:
        absl.removeHandler(handler)
    line = one_error_line(capfd.readouterr())
    assert f"{bad / 'checkpoints' / str(CHUNKS) / '_CHECKPOINT_METADATA'} is not valid JSON" in line


def test_export_checks_the_run_before_its_output(tmp_path, capsys):
    pytest.importorskip("torch")
    export = load_script("export")
    assert export.main(export.Args(run_dir=tmp_path / "nope")) == 2
    line = one_error_line(capsys.readouterr())
    assert f"{tmp_path / 'nope'} does not exist" in line and "--out" not in line.split("(")[0]
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------- exported actors
def _with_metadata(actor: Path, dest: Path, change) -> Path:
    """A copy of ``actor`` whose metadata.json inside is ``change(bytes)``."""
    with zipfile.ZipFile(actor) as src, zipfile.ZipFile(dest, "w") as out:
        for info in src.infolist():
            data = src.read(info.filename)
            out.writestr(info, change(data) if info.filename.endswith("extra/metadata.json") else data)
    return dest


def test_corrupt_export_metadata_is_one_line_naming_the_actor(actor, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("ddpg_jax.evaluate.rollout.rollout", _fail)
    monkeypatch.setattr("ddpg_jax.deploy.realtime.run", _fail)
    rollout, realtime = load_script("rollout"), load_script("realtime")
    bad = {
        "truncated": _with_metadata(actor, tmp_path / "truncated.pt", lambda b: b[: len(b) // 2]),
        "not an export": _with_metadata(actor, tmp_path / "other.pt", lambda b: b'{"format": "something else"}'),
    }
    shutil.copy(actor, tmp_path / "cut.pt")
    with open(tmp_path / "cut.pt", "r+b") as f:
        f.truncate(os.path.getsize(actor) // 2)
    bad["cut archive"] = tmp_path / "cut.pt"
    for kind, path in bad.items():
        for call in (
            lambda: rollout.main(tyro.cli(rollout.Args, args=[str(path), "--out", str(tmp_path / "ro"), "--no-progress"])),
            lambda: realtime.main(realtime.Args(actor=path, out=tmp_path / "rt", quiet=True)),
        ):
            assert call() == 2, kind
            line = one_error_line(capsys.readouterr())
            assert str(path) in line and ("export" in line), (kind, line)
    assert not (tmp_path / "ro").exists() and not (tmp_path / "rt").exists()


def test_realtime_writes_beside_the_actor_and_keeps_an_earlier_report(actor, tmp_path, capsys):
    here = tmp_path / "run"
    here.mkdir()
    for p in (actor, actor.with_suffix(".pt2"), actor.with_suffix(".json")):
        shutil.copy(p, here / p.name)
    realtime = load_script("realtime")
    args = dict(actor=here / "actor.pt", duration=0.2, quiet=True)
    assert realtime.main(realtime.Args(**args)) == 0
    out = here / "realtime"
    assert sorted(p.name for p in out.iterdir()) == ["realtime.json", "realtime.png", "realtime_trace.npz"]
    assert f"report: {out / 'realtime.json'}" in capsys.readouterr().out.splitlines()
    before = snapshot(out)
    assert realtime.main(realtime.Args(**args)) == 2
    line = one_error_line(capsys.readouterr())
    assert f"--out {out} already holds a real-time report" in line and "--overwrite" in line
    assert snapshot(out) == before
    assert realtime.main(realtime.Args(**args, overwrite=True)) == 0
    assert snapshot(out) != before


def test_export_says_what_it_measured_and_the_training_range_in_80_columns(first_run, actor, tmp_path, monkeypatch, capsys):
    import numpy as np

    from ddpg_jax.envs import task
    from ddpg_jax.model.robot import robot_from_table

    monkeypatch.setenv("COLUMNS", "80")
    export = load_script("export")
    assert export.main(export.Args(run_dir=first_run[1], out=tmp_path / "actor.pt")) == 0
    text = capsys.readouterr().out
    assert fits_80_columns(text) and "float32 rounding allows" not in text
    meta = json.loads((tmp_path / "actor.json").read_text())
    measured = float(re.search(r"max \|difference\| (\S+) over 512 states", text).group(1))
    assert measured <= meta["export_check"]["float32_bound"]["max"]
    assert "actor: 24 -> 32 -> 32 -> 6 (Linear layers, ReLU between, tanh out)" in text
    robot = robot_from_table(meta["robot"]["table"])
    expected = task.training_range(robot.q_min, robot.q_max, task.ReachConfig(**meta["env_config"]))
    assert {k: meta["training_range"][k] for k in expected} == expected
    np.testing.assert_allclose(meta["training_range"]["q_low"], robot.q_min)  # SMALL trains on the whole range
    assert "trained on each joint's whole range (in the metadata)" in text


def test_rollout_of_a_runs_actor_goes_to_the_runs_rollout_folder_in_80_columns(first_run, actor, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")
    run = copy_run(first_run[1], tmp_path / "run")
    for p in (actor, actor.with_suffix(".pt2"), actor.with_suffix(".json")):
        shutil.copy(p, run / p.name)
    rollout = load_script("rollout")
    assert (
        rollout.main(tyro.cli(rollout.Args, args=[str(run / "actor.pt"), "--episodes", "2", "--plot-episodes", "0", "--no-progress"])) == 0
    )
    text = capsys.readouterr().out
    assert fits_80_columns(text)
    assert (run / "rollout" / "actor" / "report.json").is_file() and not (run / "actor_rollout").exists()
    report = json.loads((run / "rollout" / "actor" / "report.json").read_text())
    assert report["rollout"]["training_range"]["sample_fraction"] == 1.0
    lines = text.splitlines()
    assert "pairs drawn from each joint's whole range, as trained" in lines
    assert [line.split() for line in lines if line.startswith(" ep ")] == [
        ["ep", "verdict", "final", "[mm]", "avg", "[mm]", "first", "reach", "[step]"]
    ]
    for ep in report["episodes"]:  # one row per episode, its figures in mm
        row = next(line for line in lines if line.startswith(f"{ep['index']:>3}  {ep['verdict']}"))
        assert row.split()[-3:-1] == [f"{ep['metrics']['final_err'] * 1e3:.1f}", f"{ep['metrics']['avg_err'] * 1e3:.1f}"]


def test_make_robot_keeps_a_model_that_differs_unless_overwrite(tmp_path, capsys):
    make_robot = load_script("make_robot")
    table = tmp_path / "my_arm.toml"
    shutil.copy(REPO / "robots" / "ur5e" / "ur5e.toml", table)
    xml = tmp_path / "my_arm.xml"
    assert make_robot.cli([str(table), "--no-check"]) == 0 and "wrote" in capsys.readouterr().out
    generated = xml.read_text()
    assert make_robot.cli([str(table), "--no-check"]) == 0 and "is up to date" in capsys.readouterr().out
    xml.write_text(generated.replace("ur5e", "edited"))
    assert make_robot.cli([str(table), "--no-check"]) == 2
    line = one_error_line(capsys.readouterr())
    assert f"{xml} exists and differs" in line and "--overwrite" in line and "edited" in xml.read_text()
    assert make_robot.cli([str(table), "--no-check", "--overwrite"]) == 0 and xml.read_text() == generated


# ---------------------------------------------------------------------------------------- --help, banner, .gitignore
SPHINX = re.compile(r"``|:(func|data|class|mod|meth|attr|obj|ref):")


COMMANDS = ("train", "evaluate", "export", "rollout", "realtime", "make_robot")


def _help(name: str, flag: str, monkeypatch, capsys) -> list[str]:
    """The lines ``--help`` (or ``--help-all``) of command ``name`` prints at 80 columns."""
    monkeypatch.setenv("COLUMNS", "80")
    monkeypatch.setattr("sys.argv", [f"scripts/{name}.py"])  # the program name the usage line shows
    script = load_script(name)
    with pytest.raises(SystemExit) as done:
        (script.main if name == "train" else script.cli)([flag])
    assert done.value.code == 0
    return capsys.readouterr().out.splitlines()


def _parser_flags(name: str) -> set[str]:
    """Every option string of the command's tyro parser (the parser itself, not the help)."""
    import warnings

    from tyro.extras import get_parser

    script = load_script(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parser = get_parser(script.args_class() if name == "train" else script.Args)
    return {option for action in parser._actions for option in action.option_strings}


@pytest.mark.parametrize("name", COMMANDS)
def test_every_commands_help_fits_80_columns_in_60_lines_and_names_only_real_flags(name, monkeypatch, capsys):
    from ddpg_jax.cli import helptext

    own = _parser_flags(name)
    flags = set().union(*(_parser_flags(c) for c in COMMANDS)) | {"--help-all"}  # a help may name another command's flag
    for flag, most in (("--help", helptext.MAX_LINES), ("--help-all", None)):
        lines = _help(name, flag, monkeypatch, capsys)
        assert most is None or len(lines) <= most, f"{name} {flag}: {len(lines)} lines"
        assert lines[0].startswith(f"usage: scripts/{name}.py ") and lines[0].endswith(" [flags]")
        assert [line for line in lines if len(line) > 80] == []
        text = "\n".join(lines)
        assert "(default: None)" not in text and "{None}" not in text and not SPHINX.search(text)
        # A flag cut by a wrap would leave a token that is no flag: every one named is the parser's.
        named = {m.replace("[no-]", "") for m in re.findall(r"--[a-z0-9\[\]-]+", text)}
        named |= {m.replace("[no-]", "no-") for m in re.findall(r"--\[no-\][a-z0-9-]+", text)}
        assert named - flags == set(), f"{name} {flag}: {sorted(named - flags)}"
        if flag == "--help-all":  # every flag described
            assert {f for f in own if not f.startswith("--no-")} - {"-h", "--help"} <= named


def test_train_help_gives_the_common_flags_and_help_all_every_default(monkeypatch, capsys):
    short = "\n".join(_help("train", "--help", monkeypatch, capsys))
    for flag in ("--keep-checkpoints", "--[no-]save-buffer", "--sample-fraction", "--num-envs", "docs/task.md#flags"):
        assert flag in short
    assert "--gamma" in short and "(default: 0.97)" not in short  # named, not described
    full = "\n".join(_help("train", "--help-all", monkeypatch, capsys))
    assert re.search(r"--gamma X +Discount factor, in \(0, 1\) \(default: 0.97\)", full)
    assert "(default: 1/240)" in full and "(default: 1_000_000)" in full and "--[no-]save-buffer" in full
    assert [line for line in full.splitlines() if re.search(r"\d\.\d{7,}", line)] == []  # no 0.004166666666666667


def test_readable_defaults_parse_back_to_the_same_numbers(tmp_path, monkeypatch):
    script = load_script("train")
    for x in (1 / 240, 1 / 60, 0.004, 3e-4, 0.1, 2.0, 1e-7):
        assert script.parse_float(script.readable_float(x)) == x, x
    assert script.readable_float(1 / 240) == "1/240" and script.readable_float(0.05) == "0.05"

    got = {}

    def capture(config, out, **kwargs):
        got["config"] = config
        raise SystemExit(0)

    monkeypatch.setattr("ddpg_jax.training.loop.train", capture)
    with pytest.raises(SystemExit):
        script.main([*cli_args(SMALL), "--physics-dt", "1/240", "--buffer-size", "1_024", "--out", str(tmp_path / "run"), "--no-progress"])
    from ddpg_jax.learn.config import TrainConfig

    assert got["config"] == TrainConfig.from_fields(**SMALL)  # the same config, bit for bit


def test_banner_fits_80_columns_at_word_boundaries():
    from ddpg_jax.learn.config import preset_config

    script = load_script("train")
    config = preset_config("cpu").resolved()
    text = script.describe(config)
    assert all(len(line) <= 80 for line in text.splitlines()) and len(text.splitlines()) >= 2
    assert " ".join(text.split()) == " ".join(text.replace("\n", " ").split())
    assert "cpu preset" in text and f"{config.env.sample_fraction:.0%} of each joint's range" in text


def test_gitignore_covers_what_the_commands_write_by_default():
    if not (REPO / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    written = ["runs/ur5e-reach-ddpg-20261222-101500/config.json", "runs/latest", "realtime/realtime.json",
               "runs/x/realtime/realtime.json", "actor_rollout/report.md", "actor.pt", "actor.pt2", "actor.json",
               "benchmarks/results/train_throughput-20261222.json"]  # fmt: skip
    for path in written:
        proc = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=REPO)
        assert proc.returncode == 0, f"{path} is not ignored"
    kept = subprocess.run(["git", "check-ignore", "-q", "--no-index", "benchmarks/results/README.md"], cwd=REPO)
    assert kept.returncode == 1, "benchmarks/results/README.md must stay tracked"


def test_shared_checks():
    assert one_line("a\n  b\tc\n") == "a b c" and len(one_line("x " * 1000, 100)) == 100


def test_read_json_object_names_the_file(tmp_path):
    path = tmp_path / "config.json"
    path.write_text('{"a": 1')
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))} is not valid JSON \(.*line 1.*truncated or edited\?\)"):
        read_json_object(path)
    path.write_text('{"a": 1}')
    assert read_json_object(path) == {"a": 1}


def test_link_latest_replaces_a_link_and_leaves_a_folder(tmp_path):
    from ddpg_jax.runs.rundir import link_latest

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    assert link_latest(a) == tmp_path / "latest" and (tmp_path / "latest").resolve() == a.resolve()
    assert link_latest(b) == tmp_path / "latest" and os.readlink(tmp_path / "latest") == "b"
    (tmp_path / "latest").unlink()
    (tmp_path / "latest").mkdir()
    assert link_latest(a) is None and (tmp_path / "latest").is_dir() and not (tmp_path / "latest").is_symlink()
