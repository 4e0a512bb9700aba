"""The rig's one plaintext control client: request datagrams to port 8888 (NET-UDP).

Same messages as over DTLS, no security; a robot answers them only when built with
``CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y`` and drops them otherwise, so "no reply" is an
ordinary outcome here. ``rig send --plaintext``, the net bench and the suites all use this
class. It owns its socket and the wall clock; it knows nothing of the firmware.
"""

from __future__ import annotations

import socket
import time

from rig.errors import UserError
from rig.links import control_codec as cp

RECV_BYTES = 65536


class PlaintextLinkError(UserError):
    """The plaintext link to the robot failed."""


class PlaintextTimeout(PlaintextLinkError):
    """No reply to a request within the timeout (the port drops everything by default)."""


class PlaintextLink:
    """Requests over the plaintext port, one at a time; the reply is matched by its seq."""

    def __init__(self, host: str, port: int, timeout_s: float = 1.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.connect((host, port))
        self._seq = 0

    def request_or_none(self, message: cp.Request) -> cp.Reply | None:
        """Send one request; its reply, or None when the robot answered nothing in time
        (datagrams that are not that reply are skipped)."""
        self._sock.send(cp.encode(message))
        deadline = time.monotonic() + self.timeout_s
        while (left := deadline - time.monotonic()) > 0:
            self._sock.settimeout(left)
            try:
                data = self._sock.recv(RECV_BYTES)
            except (TimeoutError, ConnectionRefusedError):
                return None
            try:
                reply = cp.decode(data)
            except cp.ControlProtocolError:
                continue
            if isinstance(reply, cp.Reply) and reply.seq == message.seq:
                return reply
        return None

    def request(self, message: cp.Request) -> cp.Reply:
        """Send one request and return its reply; :class:`PlaintextTimeout` if none came."""
        reply = self.request_or_none(message)
        if reply is None:
            raise PlaintextTimeout(
                f"no reply to request {message.seq} on the plaintext port "
                f"{self.host}:{self.port}; it drops everything unless "
                "CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y"
            )
        return reply

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def velocity(self, vx: float, vy: float = 0.0, wz: float = 0.0) -> cp.Reply | None:
        return self.request_or_none(cp.Velocity(self.next_seq(), vx, vy, wz))

    def soft_stop(self) -> cp.Reply | None:
        return self.request_or_none(cp.SoftStop(self.next_seq()))

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> PlaintextLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
