"""The robot's "who can send motor commands" table, tried channel by channel: each test sends
one velocity the way that channel's client would, with or without credentials, and records
whether the motors moved as the measurement "<channel>: motors moved" (1 = yes, 0 = no; the
spec is the table's answer), so the report shows the unauthenticated paths next to the
authenticated ones.

| channel | moves the motors | needs |
| --- | --- | --- |
| micro-ROS (UART) | yes | the physical UART |
| DTLS 5684 | yes | a valid PSK (and the authority claim) |
| rosbridge 9090 | yes | network access to the companion (auth off by default) |
| plaintext UDP 8888 | no by default | CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y |
"""

from __future__ import annotations

from typing import Any

import pytest

from rig.links.dtls_client import Credential, DtlsControlClient, DtlsLinkError
from rig.pytest_plugin.links import PlaintextControl
from suites.conftest import moved_within, uros_cmd_vel_seen
from suites.test_rosbridge import SECRET, _companion


def _moved(board: Any, measure: Any, channel: str, expected: bool, req: str) -> bool:
    # a motor driven at any time in the window (the direction senses, every 5 ms): the same
    # window whether the channel should move the motors or not
    moved = moved_within(board)
    measure(f"{channel}: motors moved", 1.0 if moved else 0.0, 1.0 if expected else 0.0,
            "yes=1", 0.0, req)
    return moved


# each channel's answer is read at the motor terminals by the bench's duty meter
pytestmark = pytest.mark.needs("duty_meter")


@pytest.mark.req("NET-UROS")
def test_uros_uart_moves_the_motors(board: Any, uros: Any, measure: Any) -> None:
    uros_cmd_vel_seen(board, uros, 0.3)
    assert _moved(board, measure, "micro-ROS UART, no credentials", True, "NET-UROS")


@pytest.mark.req("NET-DTLS")
def test_dtls_with_credentials_moves_the_motors(board: Any, operator: Any,
                                                measure: Any) -> None:
    operator.velocity(0.3)
    assert _moved(board, measure, "DTLS with a provisioned PSK", True, "NET-DTLS")


@pytest.mark.req("NET-DTLS")
def test_dtls_without_credentials_does_not(board: Any, measure: Any) -> None:
    cred = Credential("op-mallory", b"m" * 32, "operator")
    client = DtlsControlClient(board.info.host, board.info.dtls_port, cred, timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            client.connect()
    finally:
        client.close()
    assert not _moved(board, measure, "DTLS with an unknown PSK", False, "NET-DTLS")


@pytest.mark.req("NET-UDP")
def test_plaintext_udp_with_the_option_off_does_not(board: Any, measure: Any) -> None:
    sock = PlaintextControl(board.info.host, board.info.command_port, timeout_s=0.5)
    try:
        assert sock.velocity(0.3) is None
    finally:
        sock.close()
    assert not _moved(board, measure, "plaintext UDP, option off (default)", False, "NET-UDP")


@pytest.mark.req("NET-UDP")
def test_plaintext_udp_with_the_option_on_moves_the_motors(plain: tuple[Any, Any],
                                                           measure: Any) -> None:
    emu, sock = plain
    assert sock.velocity(0.3) is not None
    assert _moved(emu, measure, "plaintext UDP, option on, no credentials", True, "NET-UDP")


@pytest.mark.req("NET-ROSBRIDGE")
def test_rosbridge_without_auth_moves_the_motors(board: Any, measure: Any) -> None:
    for bridge, _ in _companion(board):
        bridge.wait_graph()
        bridge.cmd_vel(0.3)
        assert _moved(board, measure, "rosbridge, auth off (default), no credentials", True,
                      "NET-ROSBRIDGE")


@pytest.mark.req("NET-ROSBRIDGE")
def test_rosbridge_with_auth_on_and_no_mac_does_not(board: Any, measure: Any) -> None:
    for bridge, _ in _companion(board, auth_secret=SECRET):
        bridge.send(op="publish", id="p", topic="/cmd_vel", msg={"linear": {"x": 0.3}})
        bridge.take("status", "refusal of the unauthenticated publish", id="p")
        assert not _moved(board, measure, "rosbridge, auth on, no MAC", False,
                          "NET-ROSBRIDGE")
