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
from suites.conftest import drive, uros_cmd_vel
from suites.test_rosbridge import SECRET, _companion


def _moved(target: Any, measure: Any, channel: str, expected: bool, req: str) -> bool:
    target.wait(20)
    moved = drive(target) > 0
    measure(f"{channel}: motors moved", 1.0 if moved else 0.0, 1.0 if expected else 0.0,
            "yes=1", 0.0, req)
    return moved


@pytest.mark.req("NET-UROS")
def test_uros_uart_moves_the_motors(target: Any, uros: Any, measure: Any) -> None:
    uros_cmd_vel(target, uros, 0.3)
    assert _moved(target, measure, "micro-ROS UART, no credentials", True, "NET-UROS")


@pytest.mark.req("NET-DTLS")
def test_dtls_with_credentials_moves_the_motors(target: Any, operator: Any,
                                                measure: Any) -> None:
    operator.velocity(0.3)
    assert _moved(target, measure, "DTLS with a provisioned PSK", True, "NET-DTLS")


@pytest.mark.req("NET-DTLS")
def test_dtls_without_credentials_does_not(target: Any, measure: Any) -> None:
    cred = Credential("op-mallory", b"m" * 32, "operator")
    client = DtlsControlClient(target.info.host, target.info.dtls_port, cred, timeout_s=1.5)
    try:
        with pytest.raises(DtlsLinkError):
            client.connect()
    finally:
        client.close()
    assert not _moved(target, measure, "DTLS with an unknown PSK", False, "NET-DTLS")


@pytest.mark.req("NET-UDP")
def test_plaintext_udp_with_the_option_off_does_not(target: Any, measure: Any) -> None:
    sock = PlaintextControl(target.info.host, target.info.command_port, timeout_s=0.5)
    try:
        assert sock.velocity(0.3) is None
    finally:
        sock.close()
    assert not _moved(target, measure, "plaintext UDP, option off (default)", False, "NET-UDP")


@pytest.mark.req("NET-UDP")
def test_plaintext_udp_with_the_option_on_moves_the_motors(plain: tuple[Any, Any],
                                                           measure: Any) -> None:
    emu, sock = plain
    assert sock.velocity(0.3) is not None
    assert _moved(emu, measure, "plaintext UDP, option on, no credentials", True, "NET-UDP")


@pytest.mark.req("NET-ROSBRIDGE")
def test_rosbridge_without_auth_moves_the_motors(target: Any, measure: Any) -> None:
    for bridge, _ in _companion(target):
        bridge.wait_graph()
        bridge.cmd_vel(0.3)
        assert _moved(target, measure, "rosbridge, auth off (default), no credentials", True,
                      "NET-ROSBRIDGE")


@pytest.mark.req("NET-ROSBRIDGE")
def test_rosbridge_with_auth_on_and_no_mac_does_not(target: Any, measure: Any) -> None:
    for bridge, _ in _companion(target, auth_secret=SECRET):
        bridge.send(op="publish", id="p", topic="/cmd_vel", msg={"linear": {"x": 0.3}})
        bridge.take("status", "refusal of the unauthenticated publish", id="p")
        assert not _moved(target, measure, "rosbridge, auth on, no MAC", False,
                          "NET-ROSBRIDGE")
