"""Small helpers shared by the subcommands: exit codes and one-line errors."""

from __future__ import annotations

import sys

EXIT_OK = 0
EXIT_FAILED = 1  # a bad input or a failed run
EXIT_USAGE = 2


def fail(message: str) -> int:
    """Print one line on stderr and return the failure exit code."""
    print(f"prowam: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_FAILED
