"""The old name of scripts/rollout.py (frozen-policy rollout and diagnostics): the same command and arguments."""

import runpy
import sys
from pathlib import Path

if __name__ == "__main__":
    sys.argv[0] = str(Path(__file__).with_name("rollout.py"))
    runpy.run_path(sys.argv[0], run_name="__main__")
