"""ASiCo swarm: robots that evolve their own controllers while they work (see DESIGN.md)."""

__version__ = "0.1.0"
