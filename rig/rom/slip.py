"""SLIP framing as the ESP ROM serial loader uses it: ``C0``-delimited frames, ``DB`` escapes.

Sans-I/O: bytes in, frames (or framing errors) out. Knows nothing about loader commands,
sockets or ptys.
"""

from __future__ import annotations

from dataclasses import dataclass

END = 0xC0
ESC = 0xDB
ESC_END = 0xDC
ESC_ESC = 0xDD

_END_B = b"\xc0"
_ESC_B = b"\xdb"

# Largest frame the loader accepts: a 0x4000-byte stub data block plus its 24 header bytes,
# with room to spare. Anything longer is noise or an attack and is dropped unread.
DEFAULT_MAX_FRAME = 0x8000


def encode(payload: bytes) -> bytes:
    """One SLIP frame: ``C0`` + escaped payload + ``C0`` (what esptool's reader expects)."""
    return _END_B + payload.replace(_ESC_B, b"\xdb\xdd").replace(_END_B, b"\xdb\xdc") + _END_B


@dataclass(frozen=True)
class Frame:
    """A complete, unescaped frame."""

    payload: bytes


@dataclass(frozen=True)
class FramingError:
    """A frame that had to be dropped; ``reason`` says why in one line."""

    reason: str


SlipEvent = Frame | FramingError


def _unescape(raw: bytes) -> bytes | None:
    """Undo the ``DB`` escapes; None if an escape is not ``DB DC`` or ``DB DD``."""
    if _ESC_B not in raw:
        return raw
    parts = raw.split(_ESC_B)
    out = bytearray(parts[0])
    for part in parts[1:]:
        if not part:
            return None  # DB at the end of the frame, or DB DB
        code = part[0]
        if code == ESC_END:
            out.append(END)
        elif code == ESC_ESC:
            out.append(ESC)
        else:
            return None
        out += part[1:]
    return bytes(out)


class SlipDecoder:
    """Splits a byte stream into frames.

    ``C0`` is treated as a delimiter and empty frames are skipped, so the decoder
    resynchronises by itself after noise or a lost byte: esptool's ``C0 .. C0 C0 .. C0``
    and a bare ``.. C0 .. C0`` both decode. Bytes before the first delimiter of a stream
    are line noise (a UART's power-up glitch) and are counted, not framed.
    """

    def __init__(self, max_frame: int = DEFAULT_MAX_FRAME) -> None:
        if max_frame <= 0:
            raise ValueError("max_frame must be positive")
        self.max_frame = max_frame
        self._buf = bytearray()
        self._synced = False
        self._overflow = False
        self.noise_bytes = 0

    def reset(self) -> None:
        """Forget any partial frame (a new client opened the port)."""
        self._buf.clear()
        self._synced = False
        self._overflow = False

    def feed(self, data: bytes) -> list[SlipEvent]:
        events: list[SlipEvent] = []
        start = 0
        n = len(data)
        while start < n:
            end = data.find(_END_B, start)
            chunk = data[start:] if end < 0 else data[start:end]
            if not self._synced:
                self.noise_bytes += len(chunk)
            elif not self._overflow:
                if len(self._buf) + len(chunk) > self.max_frame:
                    self._overflow = True
                    self._buf.clear()
                else:
                    self._buf += chunk
            if end < 0:
                break
            start = end + 1
            if self._synced:
                events.extend(self._close_frame())
            self._synced = True
        return events

    def _close_frame(self) -> list[SlipEvent]:
        if self._overflow:
            self._overflow = False
            return [FramingError(f"frame longer than {self.max_frame} bytes dropped")]
        if not self._buf:
            return []
        raw = bytes(self._buf)
        self._buf.clear()
        payload = _unescape(raw)
        if payload is None:
            return [FramingError("invalid SLIP escape (0xDB not followed by 0xDC or 0xDD)")]
        return [Frame(payload)]
