"""A robot serving a peer's genome query, over the in-memory transport: what it counts when the reply cannot
go out is its own serving, not one of its meetings."""

from swarm import wire
from swarm.brain import Body, Brains
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.transport import MemoryBus, MemoryTransport, Query
from worldsim.scenario import Scenario


class GoneAsker(Query):
    """A query whose asker gave up: every reply raises, as a Zenoh reply to a dropped query does."""

    def __init__(self, parameters: str = "") -> None:
        self.key, self.parameters, self.finished = wire.Keys("default").genome("r00"), parameters, False

    def reply(self, key: str, payload: bytes) -> None:
        raise RuntimeError("query dropped")

    def reply_err(self, payload: bytes) -> None:
        raise RuntimeError("query dropped")

    def finish(self) -> None:
        self.finished = True


def test_a_reply_that_cannot_go_out_counts_as_unserved_not_as_a_failed_meeting(clean: Scenario) -> None:
    brains = Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1)
    node = RobotNode(MemoryTransport(MemoryBus()), brains, RobotConfig(rid="r00"))
    genome, utility, name = node.brains.public(0)
    node.history[4] = (genome, utility, name)
    asked = GoneAsker("tick=4")
    node._serve_query(asked)
    assert asked.finished and node.counters["queries_unserved"] == 1
    assert node.counters["queries_failed"] == 0 and node.counters["queries_served"] == 0  # summed as meetings
