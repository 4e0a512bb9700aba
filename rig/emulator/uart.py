"""The micro-ROS UART of the emulated board, as a pseudo-terminal paced at the wire's speed.

Bytes the firmware sends leave the pty no faster than the baud rate allows (8N1: 10 bits a
byte), so a frame costs its real wire time; the link can flip bits, drop bytes and pause, as
a marginal cable does. It knows bytes only, not the protocol on them.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import select
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

BITS_PER_BYTE_8N1 = 10
# Bytes handed to the pty per pacing step: small enough that pacing stays smooth at 921600.
_CHUNK = 64


@dataclass
class LinkFaults:
    """Impairments applied to both directions of the link."""

    bit_error_rate: float = 0.0  # probability that any one bit is flipped
    drop_rate: float = 0.0  # probability that any one byte is lost
    pause_until_s: float = 0.0  # monotonic time until which nothing moves


@dataclass
class LinkCounters:
    bytes_to_host: int = 0
    bytes_from_host: int = 0
    bits_flipped: int = 0
    bytes_dropped: int = 0
    bytes_discarded_no_reader: int = 0


class PtyUart:
    """One end is the emulated ESP32's UART; the pty's slave path is what a host opens."""

    def __init__(
        self,
        on_receive: Callable[[bytes], None],
        baud: int = 921600,
        pace: bool = True,
        seed: int = 0,
    ) -> None:
        if baud <= 0:
            raise ValueError(f"baud rate must be positive, got {baud}")
        self.baud = baud
        self.pace = pace
        self.faults = LinkFaults()
        self.counters = LinkCounters()
        self._on_receive = on_receive
        self._rng = random.Random(seed)
        self._master, self._slave = os.openpty()
        # Raw 8N1 with no echo, as a USB-UART bridge presents it.
        tty.setraw(self._slave, termios.TCSANOW)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._outbox: deque[bytes] = deque()
        self._out_cond = threading.Condition()
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._rx_loop, name="uart-rx", daemon=True),
            threading.Thread(target=self._tx_loop, name="uart-tx", daemon=True),
        ]

    @property
    def byte_time_s(self) -> float:
        return BITS_PER_BYTE_8N1 / self.baud

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        with self._out_cond:
            self._out_cond.notify_all()
        for t in self._threads:
            t.join(2)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def set_faults(
        self, bit_error_rate: float = 0.0, drop_rate: float = 0.0, pause_ms: float = 0.0
    ) -> None:
        for name, rate in (("bit_error_rate", bit_error_rate), ("drop_rate", drop_rate)):
            if not 0.0 <= rate <= 1.0:
                raise ValueError(f"{name} must be between 0 and 1, got {rate}")
        if pause_ms < 0:
            raise ValueError(f"pause_ms must not be negative, got {pause_ms}")
        self.faults.bit_error_rate = bit_error_rate
        self.faults.drop_rate = drop_rate
        self.faults.pause_until_s = time.monotonic() + pause_ms / 1000 if pause_ms else 0.0

    def write(self, data: bytes) -> None:
        """Queue bytes from the firmware toward the host (never blocks the board thread)."""
        if data:
            with self._out_cond:
                self._outbox.append(bytes(data))
                self._out_cond.notify()

    def _impair(self, data: bytes) -> bytes:
        faults = self.faults
        if not faults.bit_error_rate and not faults.drop_rate:
            return data
        out = bytearray()
        for byte in data:
            if faults.drop_rate and self._rng.random() < faults.drop_rate:
                self.counters.bytes_dropped += 1
                continue
            if faults.bit_error_rate:
                for bit in range(8):
                    if self._rng.random() < faults.bit_error_rate:
                        byte ^= 1 << bit
                        self.counters.bits_flipped += 1
            out.append(byte)
        return bytes(out)

    def _wait_pause(self) -> None:
        while not self._stop.is_set() and time.monotonic() < self.faults.pause_until_s:
            time.sleep(min(0.01, self.faults.pause_until_s - time.monotonic()))

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EIO):
                    continue
                raise
            if not data:
                continue
            self._wait_pause()
            self.counters.bytes_from_host += len(data)
            data = self._impair(data)
            if data:
                self._on_receive(data)

    def _tx_loop(self) -> None:
        pending = b""
        # When the wire is busy, the byte after this one leaves at ``wire_free``; a thread that
        # wakes late catches up (the UART kept shifting meanwhile) instead of losing that time.
        wire_free = time.monotonic()
        while not self._stop.is_set():
            if not pending:
                with self._out_cond:
                    while not self._outbox and not self._stop.is_set():
                        self._out_cond.wait(0.1)
                    if self._stop.is_set():
                        return
                    pending = b"".join(self._outbox)
                    self._outbox.clear()
                # an idle line does not bank wire time for later bursts
                wire_free = max(wire_free, time.monotonic())
            self._wait_pause()
            chunk, pending = pending[:_CHUNK], pending[_CHUNK:]
            chunk = self._impair(chunk)
            if self.pace:
                delay = wire_free - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                wire_free += len(chunk) * self.byte_time_s
            self._emit(chunk)

    def _emit(self, chunk: bytes) -> None:
        try:
            written = os.write(self._master, chunk) if chunk else 0
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EIO):
                raise
            written = 0
        # A UART has no back-pressure: what the host does not read in time is lost.
        self.counters.bytes_discarded_no_reader += len(chunk) - written
        self.counters.bytes_to_host += written
