"""The rig's UDP telemetry listener: binds the telemetry port, decodes, measures the rate.

A synchronous link driver over one UDP socket; it knows the wire format (shared with DTLS
telemetry) and nothing of the firmware. Undecodable datagrams are counted, never raised.
"""

from __future__ import annotations

import itertools
import select
import socket
import statistics
import time
from dataclasses import dataclass
from types import TracebackType

from firmware_ref.net.udp_plain import TELEMETRY_PORT
from rig.errors import UserError
from rig.links import control_codec as cp


class TelemetryListenError(UserError):
    """The telemetry port could not be bound."""


@dataclass(frozen=True)
class TelemetryRate:
    """What a measurement window saw."""

    count: int
    duration_s: float
    rate_hz: float
    mean_interval_ms: float | None
    max_gap_ms: float | None
    seq_gaps: int  # telemetry seq numbers missing in the window (lost or skipped datagrams)
    undecodable: int

    def describe(self) -> str:
        gap = "n/a" if self.max_gap_ms is None else f"{self.max_gap_ms:.1f} ms"
        return (
            f"{self.count} telemetry datagrams in {self.duration_s:.2f} s = "
            f"{self.rate_hz:.1f} Hz (max gap {gap}, {self.seq_gaps} missing, "
            f"{self.undecodable} undecodable)"
        )


class TelemetryListener:
    """Receives telemetry datagrams sent to ``host:port`` (port 0 picks a free one)."""

    def __init__(self, host: str = "127.0.0.1", port: int = TELEMETRY_PORT) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise TelemetryListenError(
                f"cannot listen for telemetry on {host}:{port}: {exc.strerror or exc}; "
                f"is another listener running? use another port"
            ) from None
        self.undecodable = 0
        self.received = 0

    @property
    def address(self) -> tuple[str, int]:
        addr = self._sock.getsockname()
        return addr[0], addr[1]

    @property
    def port(self) -> int:
        return self.address[1]

    def receive(self, timeout_s: float = 1.0) -> cp.Telemetry | None:
        """The next decodable telemetry datagram, or None when none arrived in time."""
        deadline = time.perf_counter() + timeout_s
        while True:
            remaining = deadline - time.perf_counter()
            ready, _, _ = select.select([self._sock], [], [], max(0.0, remaining))
            if not ready:
                return None
            data = self._sock.recv(65536)
            try:
                message = cp.decode_telemetry(data)
            except cp.ControlProtocolError:
                self.undecodable += 1
                continue
            self.received += 1
            return message

    def drain(self) -> int:
        """Discard whatever is queued (a measurement should start fresh); returns how many."""
        n = 0
        while select.select([self._sock], [], [], 0)[0]:
            self._sock.recv(65536)
            n += 1
        return n

    def measure_rate(self, duration_s: float) -> TelemetryRate:
        """Listen for ``duration_s`` and report rate, jitter and sequence gaps."""
        self.drain()
        undecodable_before = self.undecodable
        arrivals: list[float] = []
        seqs: list[int] = []
        start = time.perf_counter()
        end = start + duration_s
        while True:
            remaining = end - time.perf_counter()
            if remaining <= 0:
                break
            message = self.receive(remaining)
            if message is None:
                break
            arrivals.append(time.perf_counter())
            seqs.append(message.seq)
        elapsed = time.perf_counter() - start
        intervals = [(b - a) * 1000.0 for a, b in itertools.pairwise(arrivals)]
        gaps = sum(max(0, ((b - a) & cp.MAX_SEQ) - 1) for a, b in itertools.pairwise(seqs))
        return TelemetryRate(
            count=len(arrivals),
            duration_s=elapsed,
            rate_hz=(len(intervals) / (arrivals[-1] - arrivals[0]))
            if len(arrivals) > 1 and arrivals[-1] > arrivals[0]
            else 0.0,
            mean_interval_ms=statistics.fmean(intervals) if intervals else None,
            max_gap_ms=max(intervals) if intervals else None,
            seq_gaps=gaps,
            undecodable=self.undecodable - undecodable_before,
        )

    @property
    def closed(self) -> bool:
        return self._sock.fileno() < 0

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> TelemetryListener:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
