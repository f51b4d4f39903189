"""The `swarm` command's entry point: a Ctrl-C while the command's modules and flags load (numpy's among them, a
fraction of a second) is one line and status 130, as it is once the command runs, not a traceback."""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from swarm.cli import main as run_command

        return run_command()  # which says what a command's own interrupt kept; this is before one runs
    except KeyboardInterrupt:
        print("swarm: interrupted", file=sys.stderr)
        return 130
