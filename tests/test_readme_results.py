"""The README's key results are the recorded results: each figure it states for the main job equals
the result file of the experiment folder the same row links (no rerun: the files are the record)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def key_result_rows() -> dict[str, str]:
    """The rows of the README's "Key results" table, by their first cell."""
    text = (REPO / "README.md").read_text()
    section = text.split("## Key results", 1)[1].split("\n## ", 1)[0]
    rows = [
        line for line in section.splitlines() if line.startswith("| ") and not line.startswith("| what") and not line.startswith("|---")
    ]
    return {row.split(" | ")[0].lstrip("| "): row for row in rows}


def row_starting(prefix: str) -> str:
    rows = [row for first, row in key_result_rows().items() if first.startswith(prefix)]
    assert len(rows) == 1, f"the README's key results need one row starting {prefix!r}; found {len(rows)}"
    return rows[0]


def linked_folder(row: str) -> Path:
    links = re.findall(r"\]\((benchmarks/experiments/[^)/]+)/\)", row)
    assert links, f"the row links no experiment folder: {row}"
    return REPO / links[0]


def figure(row: str, pattern: str) -> float:
    found = re.search(pattern, row)
    assert found, f"{pattern!r} not in the README row: {row}"
    return float(found.group(1).replace(",", ""))


CPU_ROW, CPU_RESULT = "the main job on a CPU", "main-job-seed0-eval.json"
"""The README's CPU main-job row and the result file (in the folder it links) its figures are."""


@pytest.mark.parametrize(
    ("prefix", "result_file"), [(CPU_ROW, CPU_RESULT), ("the main job (`train.py --num-envs 1024`", "main-job-1-eval.json")]
)
def test_the_readme_states_the_main_jobs_recorded_figures(prefix, result_file):
    row = row_starting(prefix)
    recorded = json.loads((linked_folder(row) / result_file).read_text())
    assert figure(row, r"\*\*(\d+\.\d)%\*\*") == round(100 * recorded["success_rate"], 1)
    assert figure(row, r"median final error (\d+\.\d) mm") == round(1000 * recorded["final_err_median"], 1)
    if prefix == CPU_ROW:  # the CPU row also states the training loop's and the whole run's seconds
        assert figure(row, r"(\d+\.\d) s training loop") == round(recorded["phases_s"]["train_loop"], 1)
        assert figure(row, r"(\d+\.\d) s the whole run") == round(recorded["phases_s"]["total_since_import"], 1)


def test_the_cpu_row_meets_the_first_runs_targets():
    """The CPU default's promise (issue "A first run a person trusts"): >= 90% at 2 cm scored on C MuJoCo
    on its range in <= 5 minutes of training on the 2-core machine."""
    recorded = json.loads((linked_folder(row_starting(CPU_ROW)) / CPU_RESULT).read_text())
    assert recorded["backend"] == "cpu", "the CPU row must be scored on C MuJoCo"
    assert recorded["success_rate"] >= 0.90 and recorded["phases_s"]["train_loop"] <= 300.0
