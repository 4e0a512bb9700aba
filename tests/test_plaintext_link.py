"""rig.links.plaintext: the rig's one plaintext control client (rig send --plaintext, the net
bench and the suites use it), against a UDP socket the test plays the robot on."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from rig.errors import UserError
from rig.links import control_codec as cp
from rig.links.dtls_client import DtlsLinkError
from rig.links.plaintext import PlaintextLink, PlaintextTimeout


@pytest.fixture
def robot() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    yield sock
    sock.close()


def address(sock: socket.socket) -> tuple[str, int]:
    host, port = sock.getsockname()
    return str(host), int(port)


def reply(seq: int, result: cp.ResultCode = cp.ResultCode.ACCEPTED) -> bytes:
    return cp.encode(cp.Reply(seq, cp.MessageType.VELOCITY, result))


def test_the_reply_with_the_request_seq_is_returned_past_garbage_and_other_seqs(
    robot: socket.socket,
) -> None:
    with PlaintextLink(*address(robot), timeout_s=5.0) as link:
        me = link._sock.getsockname()
        # queued before the request goes: read in order, only the last one is the answer
        robot.sendto(b"not a control datagram", me)
        robot.sendto(reply(6, cp.ResultCode.CLAMPED), me)
        robot.sendto(reply(7, cp.ResultCode.CLAMPED), me)
        got = link.request(cp.Velocity(7, 0.5, 0.0, 0.0))
        assert got.seq == 7 and got.result is cp.ResultCode.CLAMPED
        request, _ = robot.recvfrom(512)
        assert cp.decode(request) == cp.Velocity(7, 0.5, 0.0, 0.0)


def test_silence_is_a_plaintext_timeout_not_a_dtls_error(robot: socket.socket) -> None:
    with PlaintextLink(*address(robot), timeout_s=0.2) as link:
        with pytest.raises(PlaintextTimeout, match="CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL") as info:
            link.request(cp.SoftStop(1))
        assert isinstance(info.value, UserError)
        assert not isinstance(info.value, DtlsLinkError)
        assert link.velocity(0.3) is None  # the suites' form: no reply is an ordinary outcome
