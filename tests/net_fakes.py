"""Test doubles for the network channels: a ControlTarget that records every call, and an
in-memory python-mbedtls client that talks to a DtlsServer without sockets."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

from mbedtls import tls
from mbedtls.exceptions import TLSError

from firmware_ref.net import control_proto as cp
from firmware_ref.net.control_interface import TargetStatus
from firmware_ref.net.dtls_server import DTLS_CIPHERS, Address, DtlsServer

ROBOT_ID = "robot-AABBCCDDEEFF"
OPERATOR_ID = "operator-alice"
OTHER_ID = "operator-bob"


def make_store() -> dict[str, bytes]:
    return {ROBOT_ID: os.urandom(16), OPERATOR_ID: os.urandom(32), OTHER_ID: os.urandom(16)}


@dataclass
class FakeTarget:
    """Implements the clamp like the firmware does (scale the twist so |v| <= limit)."""

    speed_limit_mps: float = 1.0
    state: cp.WireSafetyState = cp.WireSafetyState.SAFETY_NORMAL
    calls: list[tuple[object, ...]] = field(default_factory=list)

    def cmd_vel(self, source: str, vx_mps: float, vy_mps: float, wz_radps: float) -> cp.ResultCode:
        self.calls.append(("cmd_vel", source, vx_mps, vy_mps, wz_radps))
        if not all(math.isfinite(v) for v in (vx_mps, vy_mps, wz_radps)):
            return cp.ResultCode.INVALID_VALUE
        if self.state is cp.WireSafetyState.SAFETY_ESTOPPED:
            return cp.ResultCode.ESTOPPED
        if self.state is not cp.WireSafetyState.SAFETY_NORMAL:
            return cp.ResultCode.NOT_NORMAL
        if math.hypot(vx_mps, vy_mps) > self.speed_limit_mps:
            return cp.ResultCode.CLAMPED
        return cp.ResultCode.ACCEPTED

    def request_reset(self, source: str) -> cp.ResultCode:
        self.calls.append(("request_reset", source))
        if self.state is not cp.WireSafetyState.SAFETY_ESTOPPED:
            return cp.ResultCode.NOT_PENDING
        self.state = cp.WireSafetyState.SAFETY_RECOVERY_PENDING
        return cp.ResultCode.ACCEPTED

    def confirm_reset(self, source: str) -> cp.ResultCode:
        self.calls.append(("confirm_reset", source))
        if self.state is not cp.WireSafetyState.SAFETY_RECOVERY_PENDING:
            return cp.ResultCode.NOT_PENDING
        self.state = cp.WireSafetyState.SAFETY_NORMAL
        return cp.ResultCode.ACCEPTED

    def set_speed_limit(self, source: str, speed_limit_mps: float) -> cp.ResultCode:
        self.calls.append(("set_speed_limit", source, speed_limit_mps))
        if not math.isfinite(speed_limit_mps) or speed_limit_mps <= 0:
            return cp.ResultCode.INVALID_VALUE
        if speed_limit_mps > 1.2:
            return cp.ResultCode.REFUSED_ABOVE_CAP
        self.speed_limit_mps = speed_limit_mps
        return cp.ResultCode.ACCEPTED

    def soft_stop(self, source: str) -> cp.ResultCode:
        self.calls.append(("soft_stop", source))
        return cp.ResultCode.ACCEPTED

    def status(self) -> TargetStatus:
        return TargetStatus(
            uptime_us=1234,
            state=self.state,
            reason="test",
            estop_active=self.state is cp.WireSafetyState.SAFETY_ESTOPPED,
            speed_limit_mps=self.speed_limit_mps,
            cmds_accepted=sum(1 for c in self.calls if c[0] == "cmd_vel"),
        )

    def names(self) -> list[object]:
        return [c[0] for c in self.calls]


def _drain(buffer: tls.TLSWrappedBuffer) -> bytes:
    data = buffer.peek_outgoing(65536)
    buffer.consume_outgoing(len(data))
    return bytes(data)


class MemoryClient:
    """A python-mbedtls DTLS client wired straight to a DtlsServer (no sockets, no time)."""

    def __init__(
        self,
        server: DtlsServer,
        identity: str,
        key: bytes,
        addr: Address = ("127.0.0.1", 40000),
        ciphers: tuple[str, ...] = DTLS_CIPHERS,
    ) -> None:
        self.server = server
        self.addr = addr
        self.identity = identity
        conf = tls.DTLSConfiguration(
            ciphers=ciphers,
            pre_shared_key=(identity, key),
            validate_certificates=False,
            lowest_supported_version=tls.DTLSVersion.DTLSv1_2,
            highest_supported_version=tls.DTLSVersion.DTLSv1_2,
        )
        self.buffer = tls.ClientContext(conf).wrap_buffers(None)
        self.inbox: list[bytes] = []  # app payloads received
        self.sent: list[bytes] = []  # raw datagrams sent (for replay tests)
        self.seq = 0

    def _send_pending(self) -> list[bytes]:
        data = _drain(self.buffer)
        if not data:
            return []
        self.sent.append(data)
        out = self.server.datagram_received(self.addr, data)
        assert all(d for _, d in out), "the server must never send a zero-length datagram"
        return [d for a, d in out if a == self.addr]

    def deliver(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.buffer.receive_from_network(d)
        self._read_app()

    def _read_app(self) -> None:
        if not self.done:
            return
        while True:
            try:
                payload = self.buffer.read(4096)
            except (tls.WantReadError, tls.WantWriteError):
                return
            if not payload:
                return
            self.inbox.append(bytes(payload))

    def handshake(self, max_rounds: int = 20) -> None:
        """Run the handshake to completion; raises TLSError if the server refuses."""
        if not self.handshake_rounds(max_rounds):
            raise TLSError(msg="handshake did not finish")

    def handshake_rounds(self, rounds: int) -> bool:
        """Up to ``rounds`` client flights with the server's answers; True once finished."""
        for _ in range(rounds):
            replies: list[bytes] = []
            while True:
                try:
                    self.buffer.do_handshake()
                except tls.WantWriteError:
                    replies += self._send_pending()
                    continue
                except tls.WantReadError:
                    replies += self._send_pending()
                    break
                if self.done:
                    replies += self._send_pending()
                    for d in replies:
                        self.buffer.receive_from_network(d)
                    self._read_app()
                    return True
            if not replies:
                raise TLSError(msg="server sent nothing back")
            for d in replies:
                self.buffer.receive_from_network(d)
        return self.done

    @property
    def done(self) -> bool:
        state: object = self.buffer._handshake_state
        return state is tls.HandshakeStep.HANDSHAKE_OVER

    def send_payload(self, payload: bytes) -> None:
        self.buffer.write(payload)
        self.deliver(self._send_pending())

    def request(self, message: cp.Request) -> cp.Reply:
        self.inbox.clear()
        self.send_payload(cp.encode(message))
        replies = [m for m in map(cp.decode, self.inbox) if isinstance(m, cp.Reply)]
        assert len(replies) == 1, f"expected one reply, got {self.inbox!r}"
        return replies[0]

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def velocity(self, vx: float, vy: float = 0.0, wz: float = 0.0) -> cp.Reply:
        return self.request(cp.Velocity(self.next_seq(), vx, vy, wz))

    def cipher(self) -> str:
        return str(self.buffer.cipher())
