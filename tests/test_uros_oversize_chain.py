"""A /cmd_vel sample in more fragments than the node's 4-slot reliable input history, sent
through the rig's agent with its fragment limit lifted (as any DDS participant can through
eProsima's agent) to a running emulator: the node drops the chain, acknowledges it and
counts it, and the next Twist drives the motors. It used to block the stream for good (ACK
up to the 4th fragment, NACK the 5th for ever, every later Twist queued behind it)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from emulators import strongest_duty, uros_board

from firmware_ref.xrce.types import TWIST
from rig.emulator.api_ops import make_handlers
from rig.emulator.board import EmulatedBoard
from rig.emulator.uros_service import UrosService
from rig.uros.agent import SerialAgent, UrosError

pytestmark = pytest.mark.req("NET-UROS")

# a Twist followed by junk: 3000 bytes are 6 fragments at the node's 512-byte MTU
OVERSIZE = TWIST.encode({"linear": {"x": 0.9}}) + bytes(range(256)) * 11 + bytes(184)


@pytest.fixture(scope="module")
def board(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedBoard]:
    with uros_board(tmp_path_factory.mktemp("uros-oversize")) as b:
        yield b


def test_the_default_agent_refuses_a_sample_the_client_cannot_take(board: EmulatedBoard) -> None:
    with SerialAgent(board.ready()["uart"]) as agent:
        agent.wait_for_graph()
        with pytest.raises(UrosError, match="more than the client on /cmd_vel can take"):
            agent.publish_raw("/cmd_vel", OVERSIZE)


def test_an_oversize_chain_is_dropped_counted_and_the_next_twist_drives(
    board: EmulatedBoard,
) -> None:
    counters = make_handlers(board)["counters"]
    with SerialAgent(board.ready()["uart"], client_fragment_limit=16) as agent:
        agent.wait_for_graph()
        assert counters({})["uros"]["discarded_chains"] == 0
        assert agent.publish_raw("/cmd_vel", OVERSIZE) == 1
        # the node acknowledges every fragment: nothing is left to resend
        assert agent.run_until(agent.agent.output_acknowledged, 5.0)
        resent = agent.link_stats()["retransmissions"]
        assert resent < 20
        for _ in range(3):
            agent.publish("/cmd_vel", {"linear": {"x": 0.4}})
            agent.run_for(0.05)
        assert agent.run_until(lambda: strongest_duty(board) > 0.1, 2.0)
        uros = counters({})["uros"]
        assert uros["discarded_chains"] == 1 and uros["session"] == "established"
        node = next(s for s in board.services if isinstance(s, UrosService)).node
        assert node is not None
        assert node.session.counters()["discarded_chains"] == 1
        assert node.stats.cmd_vel_received >= 1 and node.stats.bad_samples == 0
        # a service request behind it is answered too
        assert agent.call("/safety/get_speed_limit", {})["hard_cap_mps"] == pytest.approx(1.2)
        stats = agent.link_stats()
        assert stats["oversize_samples_out"] == 1
        assert stats["retransmissions"] - resent < 20  # no resend storm afterwards
