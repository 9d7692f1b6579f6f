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
    _, run, _ = first_run
    assert checkpoint.saved_steps(run) == [CHUNKS - 1, CHUNKS]  # --keep-checkpoints 2
    assert checkpoint.has_buffer(run, CHUNKS - 1) and not checkpoint.has_buffer(run, CHUNKS)  # only the last drops it
    sizes = {
        s: sum(f.stat().st_size for f in (run / "checkpoints" / str(s) / "state").rglob("*") if f.is_file()) for s in (CHUNKS - 1, CHUNKS)
    }
    assert sizes[CHUNKS] < sizes[CHUNKS - 1]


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
    full, _ = checkpoint.restore(run, "state", abstract, step=CHUNKS - 1)
    assert int(full.buffer.filled) > 0 and int(full.env_steps) == (CHUNKS - 1) * SMALL["chunk_steps"]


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
    monkeypatch.setenv("COLUMNS", "100")
    assert evaluate.main(evaluate.Args(run_dir=run, episodes=4)) == 0  # no --backend on a CPU-only machine: C MuJoCo
    text = capsys.readouterr().out
    assert "scored on C MuJoCo (--backend cpu: the default on a CPU-only machine)" in " ".join(text.split())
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


def test_resume_of_a_truncated_state_is_one_line_before_any_work(first_run, tmp_path, monkeypatch, capsys):
    bad = copy_run(first_run[1], tmp_path / "run")
    shutil.rmtree(bad / "checkpoints" / str(CHUNKS))  # the latest is now a checkpoint with its buffer
    for p in (bad / "checkpoints" / str(CHUNKS - 1) / "state").rglob("d/*"):
        if p.is_file():
            p.write_bytes(b"")
    monkeypatch.setattr("ddpg_jax.training.loop.Trainer", _fail)
    before = snapshot(bad)
    assert load_script("train").main(["--out", str(bad), "--resume", "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr())
    assert line.startswith(f"error: --resume: checkpoint {CHUNKS - 1} of {bad} could not be read") and "is truncated" in line
    assert snapshot(bad) == before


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


# ---------------------------------------------------------------------------------------- --help, banner, .gitignore
SPHINX = re.compile(r"``|:(func|data|class|mod|meth|attr|obj|ref):")


def test_train_help_is_short_plain_and_readable(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit) as done:
        load_script("train").main(["--help"])
    assert done.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    assert 60 < len(lines) <= 160, f"--help is {len(lines)} lines at 80 columns"  # 302 before; 153 measured
    assert all(len(line) <= 80 for line in lines[1:]), [line for line in lines[1:] if len(line) > 80]  # [0]: usage: <argv[0]>
    assert [line for line in lines if SPHINX.search(line)] == []
    assert [line for line in lines if re.search(r"\d\.\d{7,}", line)] == []  # no 0.004166666666666667
    text = "\n".join(lines)
    assert "(default: 1/240)" in text and "(default: 1_000_000)" in text
    for flag in ("--keep-checkpoints", "--no-save-buffer", "--hold-bonus", "--gamma"):
        assert flag in text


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
    assert "cpu preset" in text and "25% of each joint's range" in text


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
