"""The byte hook between the micro-ROS node and whatever carries its UART (pty, real pins).

The node writes frames through a :class:`UartTx` and is fed received bytes by its owner; this
module knows bytes only: nothing of XRCE, the emulator or pyserial.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol


class UartTx(Protocol):
    """The transmit side of UART1 as the node sees it: must never block the firmware."""

    def write(self, data: bytes) -> None: ...

    def tx_pending(self) -> int | None:
        """Bytes written but not yet on the wire (uart_get_tx_buffer_free_size's complement),
        or None when the transport cannot tell."""
        ...


@dataclass
class CallbackUart:
    """A :class:`UartTx` over a plain callable (the emulator's ``uart_write``), with counters."""

    sink: Callable[[bytes], None]
    pending: Callable[[], int | None] | None = None
    bytes_written: int = 0
    writes: int = 0

    def write(self, data: bytes) -> None:
        if data:
            self.writes += 1
            self.bytes_written += len(data)
            self.sink(data)

    def tx_pending(self) -> int | None:
        return None if self.pending is None else self.pending()


@dataclass
class BufferUart:
    """A :class:`UartTx` that keeps what was written until :meth:`take` (in-process links)."""

    _buffer: bytearray = field(default_factory=bytearray)

    def write(self, data: bytes) -> None:
        self._buffer.extend(data)

    def tx_pending(self) -> int | None:
        return None  # an in-process link has no wire: the node's own model applies

    def take(self) -> bytes:
        out = bytes(self._buffer)
        self._buffer.clear()
        return out
