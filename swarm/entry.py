"""The `swarm` command's entry point: a Ctrl-C while the command's modules and flags load (numpy's among them, a
fraction of a second) is one line and status 130, as it is once the command runs, not a traceback."""

from __future__ import annotations

from swarm.stop_signals import say_stopped


def main() -> int:
    try:
        from swarm.cli import main as run_command

        return run_command()  # which says what a command's own interrupt kept; this is before one runs
    except KeyboardInterrupt as exc:
        return say_stopped(exc)
    except RuntimeError as exc:
        # Python 3.11 turns an exception raised in a descriptor's __set_name__ into a RuntimeError: a Ctrl-C (or a
        # stop signal a command turned into one) while a class body of a module being imported ran (numba's, as a
        # sweep or sim loads it) came out as a traceback and status 1
        stop = exc.__cause__
        if not isinstance(stop, KeyboardInterrupt):
            raise
        return say_stopped(stop)
