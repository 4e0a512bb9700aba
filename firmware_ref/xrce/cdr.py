"""XCDR1 (classic CDR) serializer and deserializer, little or big endian, as Micro-CDR does it.

Knows only CDR primitives and their alignment; nothing of XRCE submessages or ROS types.
Alignment is relative to an origin (the message start for XRCE structs, offset 0 of a blob or
of a user sample), so the same value encodes identically wherever its origin lies.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Sequence
from typing import TypeVar

T = TypeVar("T")

# Guard against a hostile length field asking for a giant allocation: no XRCE message on a
# serial link (MTU 512, reassembled fragments at most 64 KiB) holds more elements than this.
MAX_SEQUENCE_ELEMENTS = 65536


class CdrError(ValueError):
    """The bytes are not a valid CDR encoding of the expected type (short or malformed)."""


_FORMATS = {
    "u8": ("B", 1),
    "i8": ("b", 1),
    "u16": ("H", 2),
    "i16": ("h", 2),
    "u32": ("I", 4),
    "i32": ("i", 4),
    "u64": ("Q", 8),
    "i64": ("q", 8),
    "f32": ("f", 4),
    "f64": ("d", 8),
}


class CdrWriter:
    """Appends CDR-encoded values; ``origin_offset`` is where the first byte lies relative to
    the alignment origin (e.g. 8 for a submessage payload after a 4-byte message header)."""

    def __init__(self, little_endian: bool = True, origin_offset: int = 0) -> None:
        self.little_endian = little_endian
        self._prefix = "<" if little_endian else ">"
        self._origin_offset = origin_offset
        self._buf = bytearray()

    @property
    def position(self) -> int:
        """Offset from the alignment origin of the next byte to be written."""
        return self._origin_offset + len(self._buf)

    def __len__(self) -> int:
        return len(self._buf)

    def getvalue(self) -> bytes:
        return bytes(self._buf)

    def align(self, size: int) -> None:
        pad = (-self.position) % size
        if pad:
            self._buf.extend(b"\x00" * pad)

    def _put(self, kind: str, value: float) -> None:
        fmt, size = _FORMATS[kind]
        self.align(size)
        try:
            self._buf.extend(struct.pack(self._prefix + fmt, value))
        except struct.error as exc:
            raise CdrError(f"value {value!r} does not fit a CDR {kind}") from exc

    def write_u8(self, value: int) -> None:
        self._put("u8", value)

    def write_i8(self, value: int) -> None:
        self._put("i8", value)

    def write_bool(self, value: bool) -> None:
        self._buf.append(1 if value else 0)

    def write_char(self, value: str) -> None:
        encoded = value.encode("latin-1")
        if len(encoded) != 1:
            raise CdrError(f"a CDR char is one byte, got {value!r}")
        self._buf.extend(encoded)

    def write_u16(self, value: int) -> None:
        self._put("u16", value)

    def write_i16(self, value: int) -> None:
        self._put("i16", value)

    def write_u32(self, value: int) -> None:
        self._put("u32", value)

    def write_i32(self, value: int) -> None:
        self._put("i32", value)

    def write_u64(self, value: int) -> None:
        self._put("u64", value)

    def write_i64(self, value: int) -> None:
        self._put("i64", value)

    def write_f32(self, value: float) -> None:
        self._put("f32", value)

    def write_f64(self, value: float) -> None:
        self._put("f64", value)

    def write_raw(self, data: bytes) -> None:
        """Bytes with no length and no alignment (octet arrays such as ObjectId)."""
        self._buf.extend(data)

    def write_string(self, value: str) -> None:
        """u32 length counting the terminating NUL, the UTF-8 bytes, then NUL."""
        encoded = value.encode("utf-8")
        if b"\x00" in encoded:
            raise CdrError("a CDR string cannot contain a NUL character")
        self.write_u32(len(encoded) + 1)
        self._buf.extend(encoded)
        self._buf.append(0)

    def write_octets(self, data: bytes) -> None:
        """sequence<octet>: u32 count then the bytes."""
        self.write_u32(len(data))
        self._buf.extend(data)

    def write_sequence(self, items: Sequence[T], write_item: Callable[[T], None]) -> None:
        self.write_u32(len(items))
        for item in items:
            write_item(item)

    def write_array(self, items: Iterable[T], write_item: Callable[[T], None]) -> None:
        """Fixed-size array: the elements only, no count."""
        for item in items:
            write_item(item)


class CdrReader:
    """Reads CDR values from ``data[start:end]``, aligning relative to index ``origin``."""

    def __init__(
        self,
        data: bytes,
        little_endian: bool = True,
        start: int = 0,
        end: int | None = None,
        origin: int = 0,
    ) -> None:
        self._data = data
        self._pos = start
        self._end = len(data) if end is None else end
        if not 0 <= start <= self._end <= len(data):
            raise CdrError(f"reader window {start}..{self._end} outside {len(data)} bytes")
        self._origin = origin
        self.little_endian = little_endian
        self._prefix = "<" if little_endian else ">"

    @property
    def offset(self) -> int:
        """Index into ``data`` of the next byte to read."""
        return self._pos

    @property
    def remaining(self) -> int:
        return self._end - self._pos

    def at_end(self) -> bool:
        return self._pos >= self._end

    def _need(self, count: int, what: str) -> None:
        if count > self._end - self._pos:
            raise CdrError(
                f"input ends {self._end - self._pos} bytes into a {what} needing {count}"
            )

    def align(self, size: int) -> None:
        pad = (-(self._pos - self._origin)) % size
        # Trailing alignment into nothing is not an error until something is read after it.
        self._pos = min(self._pos + pad, self._end) if pad else self._pos

    def _get(self, kind: str) -> float:
        fmt, size = _FORMATS[kind]
        pad = (-(self._pos - self._origin)) % size
        self._need(pad + size, kind)
        self._pos += pad
        (value,) = struct.unpack_from(self._prefix + fmt, self._data, self._pos)
        self._pos += size
        return float(value) if kind[0] == "f" else int(value)

    def read_u8(self) -> int:
        self._need(1, "u8")
        value = self._data[self._pos]
        self._pos += 1
        return value

    def read_i8(self) -> int:
        return int(self._get("i8"))

    def read_bool(self) -> bool:
        value = self.read_u8()
        if value > 1:
            raise CdrError(f"boolean byte is {value}, expected 0 or 1")
        return value == 1

    def read_char(self) -> str:
        return chr(self.read_u8())

    def read_u16(self) -> int:
        return int(self._get("u16"))

    def read_i16(self) -> int:
        return int(self._get("i16"))

    def read_u32(self) -> int:
        return int(self._get("u32"))

    def read_i32(self) -> int:
        return int(self._get("i32"))

    def read_u64(self) -> int:
        return int(self._get("u64"))

    def read_i64(self) -> int:
        return int(self._get("i64"))

    def read_f32(self) -> float:
        return self._get("f32")

    def read_f64(self) -> float:
        return self._get("f64")

    def read_raw(self, count: int) -> bytes:
        self._need(count, f"{count}-byte array")
        value = self._data[self._pos : self._pos + count]
        self._pos += count
        return bytes(value)

    def read_rest(self) -> bytes:
        return self.read_raw(self.remaining)

    def read_string(self, max_length: int | None = None) -> str:
        length = self.read_u32()
        if length == 0:
            # Fast-CDR writes an empty string as length 0 with no NUL; accept it.
            return ""
        if max_length is not None and length - 1 > max_length:
            raise CdrError(f"string of {length - 1} bytes exceeds its bound of {max_length}")
        raw = self.read_raw(length)
        if raw[-1] != 0:
            raise CdrError("string is not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CdrError(f"string is not valid UTF-8 ({exc.reason})") from exc

    def read_octets(self, max_length: int | None = None) -> bytes:
        length = self.read_u32()
        if max_length is not None and length > max_length:
            raise CdrError(f"octet sequence of {length} exceeds its bound of {max_length}")
        return self.read_raw(length)

    def read_sequence(
        self, read_item: Callable[[], T], max_length: int | None = None, min_item_size: int = 1
    ) -> list[T]:
        count = self.read_u32()
        bound = MAX_SEQUENCE_ELEMENTS if max_length is None else max_length
        if count > bound:
            raise CdrError(f"sequence of {count} elements exceeds its bound of {bound}")
        if count * min_item_size > self.remaining:
            raise CdrError(f"sequence of {count} elements cannot fit in {self.remaining} bytes")
        return [read_item() for _ in range(count)]

    def read_array(self, count: int, read_item: Callable[[], T]) -> list[T]:
        return [read_item() for _ in range(count)]
