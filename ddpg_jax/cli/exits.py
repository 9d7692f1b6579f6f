"""The commands' exit codes, and the one line a Ctrl-C ends a command with.

0 done, 1 a failure during the work (its report still written where there is one), 2 bad input
(one line, before any work), 130 interrupted by Ctrl-C (128 + SIGINT, as a shell reports it).
"""

from __future__ import annotations

import sys
import textwrap

DONE = 0
FAILED = 1
BAD_INPUT = 2
INTERRUPTED = 130


def interrupted(what: str) -> int:
    """Print ``interrupted (Ctrl-C): <what>`` on stderr (80 columns, paths whole); returns :data:`INTERRUPTED`."""
    text = textwrap.fill(f"interrupted (Ctrl-C): {what}", 80, break_long_words=False, break_on_hyphens=False)
    print(text, file=sys.stderr, flush=True)
    return INTERRUPTED


__all__ = ["DONE", "FAILED", "BAD_INPUT", "INTERRUPTED", "interrupted"]
