"""Embedded steps per second for 20, 100 and 1000 robots (same as `swarm bench`)."""

import sys

from swarm.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
