"""The training progress display (ddpg_jax/training/progress.py): 80-column layout, the compiling phase with
its remembered first-chunk time, per-run success, and printed lines where no live bar works. No
training: rows are made by hand and the clock is a test clock."""

from __future__ import annotations

import io
import json

import pytest
from rich.console import Console

from ddpg_jax.learn.config import TrainConfig
from ddpg_jax.training import progress as P

CONFIG = TrainConfig(num_envs=8, total_steps=4_400, chunk_steps=50)  # 550 env steps: 11 chunks


def _row(chunk: int, success=0.5, **extra) -> dict:
    row = dict(chunk=chunk, env_steps=chunk * 50, transitions=chunk * 400, transitions_per_s=51.2, success_rate=success,
               episode_return=-85.3, critic_loss=0.41, actor_loss=-3.2, wall_s=70.0 * chunk)  # fmt: skip
    row.update(extra)
    return row


@pytest.fixture
def clock(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(P, "_now", lambda: now[0])
    return now


def _text(renderable, width: int = 80) -> list[str]:
    console = Console(width=width, record=True, file=io.StringIO(), color_system=None)
    console.print(renderable)
    return console.export_text().rstrip("\n").splitlines()


def _terminal(width: int = 80) -> Console:
    return Console(file=io.StringIO(), width=width, force_terminal=True, color_system=None)


def test_progress_fits_80_columns_with_steps_rate_success_and_eta(clock, tmp_path):
    bar = P.Progress(CONFIG, enabled=True, start=0, console=_terminal(), times_dir=tmp_path)
    with bar:
        assert bar.live is not None and not bar.lines  # a terminal: the live bar
        clock[0] += 70.0  # the first chunk compiles
        bar.update(_row(1, transitions_per_s=1_234_567.0))
        clock[0] += 6.0
        bar.update(_row(2, transitions_per_s=1_234_567.0, success=[0.62, 0.41, 1.0, 0.5]))
        clock[0] += 6.0
        bar.update(_row(3, transitions_per_s=1_234_567.0, success=[0.62, 0.41, 1.0, 0.5]))
        lines = _text(bar.renderable(80))
    assert bar.live is None
    assert len(lines) == 2 and all(len(line) <= 80 for line in lines), lines
    top, stats = lines
    # 2 chunks after the first took 12 s: 8 more take 48 s.
    assert top.startswith("train ") and "3/11 chunks" in top and "1:22 elapsed" in top and top.endswith("ETA 0:48")
    assert stats.startswith("env steps 150/550 | 1,234,567 trans/s | success 63% (min 41% of 4 runs)")
    wide = _text(bar.renderable(120), width=120)[1]  # wider: the return and the losses join them
    assert wide.endswith("| return -85.3 | critic 0.41 | actor -3.2")


def test_progress_shows_one_run_success_and_dashes_for_missing_values(clock, tmp_path):
    bar = P.Progress(CONFIG, enabled=True, start=0, console=_terminal(), times_dir=tmp_path)
    with bar:
        bar.update(_row(1, success=float("nan"), episode_return=None))
        assert _text(bar.renderable(80))[1] == "env steps 50/550 | 51 trans/s | success - | return - | critic 0.41 | actor -3.2"
        bar.update(_row(2, success=0.5))
        assert "| success 50% |" in _text(bar.renderable(80))[1]
        bar.update(_row(3, success=[0.25]))  # one run in a list: no min
        assert "| success 25% |" in _text(bar.renderable(80))[1]
        bar.update(_row(4, success=float("nan"), episode_return=float("nan")))  # no episode ended in this chunk
        assert _text(bar.renderable(80))[1] == "env steps 200/550 | 51 trans/s | success 25% | return -85.3 | critic 0.41"


def test_progress_compiling_phase_counts_seconds_and_remembers_the_first_chunk(clock, tmp_path):
    bar = P.Progress(CONFIG, enabled=True, start=0, console=_terminal(), times_dir=tmp_path)
    with bar:
        clock[0] += 12.4
        top, stats = _text(bar.renderable(80))
        assert "0/11 chunks" in top and "0:12 elapsed, ETA -" in top
        assert stats == "compiling 12 s (first run of this config shape on this device)"
        clock[0] += 57.6
        bar.update(_row(1))
    saved = json.loads((tmp_path / P.TIMES_FILE).read_text())
    assert list(saved.values()) == [[70.0]] and json.loads(next(iter(saved)))["num_envs"] == 8

    again = P.Progress(CONFIG, enabled=True, start=0, console=_terminal(), times_dir=tmp_path)
    with again:
        clock[0] += 5.0
        assert _text(again.renderable(80))[1] == "compiling 5 s (usually 70 s on this device)"
        assert again.lines is False and _text(again.renderable(80))[0].endswith("0:05 elapsed, ETA -")
        clock[0] += 40.0
        again.update(_row(1))
    assert list(json.loads((tmp_path / P.TIMES_FILE).read_text()).values()) == [[70.0, 45.0]]

    other = P.Progress(TrainConfig(num_envs=16, total_steps=8_800, chunk_steps=50), enabled=True, start=0,
                       console=_terminal(), times_dir=tmp_path)  # fmt: skip
    with other:  # another shape compiles another program: no time to go by
        assert "first run of this config shape" in other.compiling_text()


def test_progress_keeps_the_newest_times_and_shows_their_median_or_range(tmp_path):
    times = P.CompileTimes(tmp_path)
    for s in (100.0, 30.0, 40.0, 36.0, 35.0, 33.0):
        times.remember("k", s)
    assert times.earlier("k") == [30.0, 40.0, 36.0, 35.0, 33.0]  # the oldest dropped
    assert times.usual("k") == "35 s" and times.usual("other") is None
    times.remember("k", 5.0)  # a warm compilation cache: the range, not a median neither run took
    assert times.usual("k") == "5-40 s"
    (tmp_path / P.TIMES_FILE).write_text("{not json")
    assert times.usual("k") is None  # a damaged file is ignored, then replaced
    times.remember("k", 7.0)
    assert times.earlier("k") == [7.0] and times.usual("k") == "7 s"
    assert P.CompileTimes(tmp_path / "missing").usual("k") is None
    P.CompileTimes(tmp_path / "missing").remember("k", 1.0)  # no folder: nothing written, no error
    assert not (tmp_path / "missing").exists()


def test_progress_prints_lines_where_no_live_bar_can_be_drawn(clock, tmp_path, monkeypatch):
    monkeypatch.setattr(P, "LINE_INTERVAL_S", 0.01)
    log = Console(file=io.StringIO(), width=80)  # not a terminal (a log file)
    bar = P.Progress(CONFIG, enabled=True, start=0, console=log, times_dir=tmp_path)
    with bar:
        assert bar.lines and bar.live is None
        clock[0] += 30.0
        for _ in range(500):  # the timer thread prints the elapsed seconds while compiling
            if "compiling 30 s" in log.file.getvalue():
                break
            __import__("time").sleep(0.01)
        clock[0] += 40.0
        bar.update(_row(1))
        bar.update(_row(2))
    lines = log.file.getvalue().splitlines()
    assert lines[0] == "train 0/11 chunks | compiling 0 s (first run of this config shape on this device)"
    assert "train | compiling 30 s (first run of this config shape on this device)" in lines
    first, second = (i for i, line in enumerate(lines) if line.startswith("train 1/11") or line.startswith("train 2/11"))
    assert not any(line.startswith("train | compiling") for line in lines[first:])  # the timer stopped with the first chunk
    assert lines[first] == ("train 1/11 chunks | env steps 50/550 | 51 trans/s | success 50% | return -85.3 | critic 0.41 | "
                            "actor -3.2 | elapsed 1:10 | ETA - | first chunk 70 s (compiling included)")  # fmt: skip
    assert lines[second].startswith("train 2/11 chunks | env steps 100/550") and "first chunk" not in lines[second]


def test_progress_in_jupyter_prints_lines_without_ipywidgets(clock, tmp_path, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    jupyter = Console(file=io.StringIO(), force_jupyter=True)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ipywidgets" else find_spec(name, *a))
    with P.Progress(CONFIG, enabled=True, start=4, console=jupyter, times_dir=tmp_path) as bar:
        assert bar.lines and bar.live is None
        bar.update(_row(5))
    lines = jupyter.file.getvalue().splitlines()
    assert lines[0].startswith("train 4/11 chunks (resumed) | compiling 0 s")
    assert lines[1].startswith("train 5/11 chunks | env steps 250/550")


def test_disabled_progress_prints_and_remembers_nothing(clock, tmp_path):
    log = Console(file=io.StringIO(), width=80)
    with P.Progress(CONFIG, enabled=False, start=0, console=log, times_dir=tmp_path) as bar:
        bar.update(_row(1))
    assert log.file.getvalue() == "" and list(tmp_path.iterdir()) == []
