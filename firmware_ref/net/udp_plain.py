"""Plaintext UDP (NET-UDP): the command port 8888 handler and the telemetry stream to 9999.

Sans-I/O: the caller owns both sockets and the clock. Commands on 8888 are dropped and counted
unless CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL is on; then they go through the same dispatcher, the
same authority model and the same ControlTarget as DTLS commands. It knows nothing of DTLS.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from firmware_ref.hal import US_PER_MS, Clock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.dispatch import ControlDispatcher, ReplayWindow

Address = tuple[str, int]
Datagram = tuple[Address, bytes]

COMMAND_PORT = 8888
TELEMETRY_PORT = 9999
# 20 Hz, CONFIG_ROBOT_TELEMETRY_RATE_HZ's default; the same rate as DTLS telemetry
DEFAULT_TELEMETRY_PERIOD_US = 50 * US_PER_MS
# Peers whose replay window is remembered; an ESP32 cannot keep one per address forever.
MAX_PLAINTEXT_PEERS = 8


@dataclass
class PlaintextCounters:
    received: int = 0
    dropped_disabled: int = 0  # CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL is off (the default)
    handled: int = 0

    @property
    def dropped(self) -> int:
        return self.dropped_disabled


class PlaintextControl:
    """The port-8888 handler; plaintext peers are identified as ``udp:<host>:<port>``, which
    no allow-list can name, so with an allow-list plaintext commands are NOT_OPERATOR."""

    def __init__(self, dispatcher: ControlDispatcher, allow_plaintext_ctrl: bool = False) -> None:
        self.dispatcher = dispatcher
        self.allow_plaintext_ctrl = allow_plaintext_ctrl
        self.counters = PlaintextCounters()
        self._replay: OrderedDict[Address, ReplayWindow] = OrderedDict()

    @property
    def datagrams_dropped(self) -> int:
        return self.counters.dropped

    def datagram_received(self, addr: Address, data: bytes) -> list[Datagram]:
        """One datagram from ``addr``; returns the reply to send (none while disabled)."""
        self.counters.received += 1
        if not self.allow_plaintext_ctrl:
            self.counters.dropped_disabled += 1
            return []
        self.counters.handled += 1
        window = self._replay.pop(addr, None) or ReplayWindow()
        self._replay[addr] = window
        while len(self._replay) > MAX_PLAINTEXT_PEERS:
            self._replay.popitem(last=False)
        peer = f"udp:{addr[0]}:{addr[1]}"
        reply = self.dispatcher.handle_datagram(
            data, session=peer, identity=peer, replay=window, source=peer
        )
        return [(addr, reply)]


class TelemetryStream:
    """Produces the port-9999 telemetry datagram when it is due, at a fixed rate without drift.

    ``payload`` builds the encoded Telemetry (the DTLS server's ``telemetry_payload`` or any
    callable producing the same encoding)."""

    def __init__(
        self,
        clock: Clock,
        payload: Callable[[], bytes],
        period_us: int = DEFAULT_TELEMETRY_PERIOD_US,
    ) -> None:
        if period_us <= 0:
            raise ValueError(f"telemetry period must be positive, got {period_us} us")
        self.clock = clock
        self.payload = payload
        self.period_us = period_us
        self.sent = 0
        self._next_us = clock.now_us() + period_us

    def next_deadline_us(self) -> int:
        return self._next_us

    def poll(self) -> bytes | None:
        """The datagram to send now, or None if the next one is not due yet."""
        now = self.clock.now_us()
        if now < self._next_us:
            return None
        self._next_us += self.period_us
        if self._next_us <= now:  # the caller stalled: skip, never burst
            self._next_us = now + self.period_us
        self.sent += 1
        return self.payload()


def decode_telemetry(data: bytes) -> cp.Telemetry:
    """Decode a port-9999 datagram; anything but a telemetry message is malformed."""
    message = cp.decode(data)
    if not isinstance(message, cp.Telemetry):
        raise cp.MalformedMessage(f"expected TELEMETRY, got {message.TYPE.name}", message.seq)
    return message
