"""ASiCo swarm: robots that evolve their own controllers while they work (see README.md and docs/algorithm.md)."""

__version__ = "0.1.0"
