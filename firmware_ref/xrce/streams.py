"""XRCE streams: best-effort and reliable, input and output, with HEARTBEAT / ACKNACK,
retransmission and fragmentation of oversize submessages.

Message bodies in, message bodies out; time is passed in as ``now_us``. It knows nothing of
sessions, framing or the serial port.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from firmware_ref.xrce.messages import (
    FLAG_ENDIANNESS,
    FLAG_LAST_FRAGMENT,
    SUBHEADER_SIZE,
    SUBMESSAGE_ID_FRAGMENT,
    AckNack,
    Heartbeat,
)

SEQ_NUM_MAX = 0xFFFF
_HALF = 1 << 15
MAX_REASSEMBLED_BYTES = 0xFFFF


def seq_add(a: int, b: int) -> int:
    return (a + b) & 0xFFFF


def seq_sub(a: int, b: int) -> int:
    return (a - b) & 0xFFFF


def seq_cmp(a: int, b: int) -> int:
    """Serial-number comparison (RFC 1982, 16 bits): -1 if a is before b, 0, or 1."""
    if a == b:
        return 0
    if (a < b and b - a < _HALF) or (a > b and a - b > _HALF):
        return -1
    return 1


def is_reliable_stream(stream_id: int) -> bool:
    return stream_id >= 0x80


def is_best_effort_stream(stream_id: int) -> bool:
    return 0x01 <= stream_id <= 0x7F


@dataclass
class BestEffortOutputStream:
    stream_id: int
    last_sent: int = SEQ_NUM_MAX

    def next_seq(self) -> int:
        self.last_sent = seq_add(self.last_sent, 1)
        return self.last_sent

    def reset(self) -> None:
        self.last_sent = SEQ_NUM_MAX


@dataclass
class BestEffortInputStream:
    """Drops anything not newer than the last message handled."""

    stream_id: int
    last_handled: int = SEQ_NUM_MAX
    dropped: int = 0

    def accept(self, seq: int) -> bool:
        if seq_cmp(seq, self.last_handled) > 0:
            self.last_handled = seq
            return True
        self.dropped += 1
        return False

    def reset(self) -> None:
        self.last_handled = SEQ_NUM_MAX


class StreamFullError(RuntimeError):
    """The reliable history has no room for this submessage until the peer acknowledges."""


def _fragment_submessage(chunk: bytes, last: bool) -> bytes:
    flags = FLAG_ENDIANNESS | (FLAG_LAST_FRAGMENT if last else 0)
    n = len(chunk)
    return bytes([SUBMESSAGE_ID_FRAGMENT, flags, n & 0xFF, n >> 8]) + chunk


@dataclass
class ReliableOutputStream:
    """Reliable output: a history of ``history`` messages of at most ``capacity`` body bytes.

    Submessages (already encoded, 4-aligned) are packed into the newest unsent message; one
    larger than ``capacity`` is split into FRAGMENT submessages, one per message. A message
    stays in the history until an ACKNACK acknowledges it.
    """

    stream_id: int
    history: int = 4
    capacity: int = 508
    heartbeat_period_us: int = 100_000
    retransmissions: int = 0
    heartbeats_sent: int = 0
    _slots: dict[int, bytearray] = field(default_factory=dict, repr=False)
    last_written: int = SEQ_NUM_MAX
    last_sent: int = SEQ_NUM_MAX
    last_acknown: int = SEQ_NUM_MAX
    _resend: list[int] = field(default_factory=list, repr=False)
    _next_heartbeat_us: int | None = field(default=None, repr=False)

    def reset(self) -> None:
        self._slots.clear()
        self._resend.clear()
        self.last_written = self.last_sent = self.last_acknown = SEQ_NUM_MAX
        self._next_heartbeat_us = None

    @property
    def free_slots(self) -> int:
        return self.history - seq_sub(self.last_written, self.last_acknown)

    @property
    def up_to_date(self) -> bool:
        return self.last_acknown == self.last_written

    def max_fragmented_size(self) -> int:
        return self.history * (self.capacity - SUBHEADER_SIZE)

    def _open_slot(self) -> bytearray | None:
        if seq_cmp(self.last_written, self.last_sent) > 0:
            return self._slots[self.last_written]
        return None

    def can_write(self, size: int) -> bool:
        slot = self._open_slot()
        if slot is not None and len(slot) + (-len(slot)) % 4 + size <= self.capacity:
            return True
        if size <= self.capacity:
            return self.free_slots >= 1
        chunk = self.capacity - SUBHEADER_SIZE
        return self.free_slots >= -(-size // chunk)

    def write(self, submessage: bytes) -> None:
        """Queue one encoded submessage; raises :class:`StreamFullError` if it cannot fit."""
        if len(submessage) > self.max_fragmented_size():
            raise StreamFullError(
                f"submessage of {len(submessage)} bytes exceeds what stream"
                f" {self.stream_id:#04x} can fragment ({self.max_fragmented_size()} bytes)"
            )
        if not self.can_write(len(submessage)):
            raise StreamFullError(
                f"stream {self.stream_id:#04x} history full ({self.history} unacknowledged)"
            )
        slot = self._open_slot()
        if slot is not None and len(slot) + (-len(slot)) % 4 + len(submessage) <= self.capacity:
            slot.extend(bytes((-len(slot)) % 4))
            slot.extend(submessage)
            return
        if len(submessage) <= self.capacity:
            self.last_written = seq_add(self.last_written, 1)
            self._slots[self.last_written] = bytearray(submessage)
            return
        chunk = self.capacity - SUBHEADER_SIZE
        pieces = [submessage[i : i + chunk] for i in range(0, len(submessage), chunk)]
        for index, piece in enumerate(pieces):
            self.last_written = seq_add(self.last_written, 1)
            self._slots[self.last_written] = bytearray(
                _fragment_submessage(piece, index == len(pieces) - 1)
            )

    def take_new(self, now_us: int) -> list[tuple[int, bytes]]:
        """Messages written since the last call, to send now (first transmission)."""
        out: list[tuple[int, bytes]] = []
        while seq_cmp(self.last_sent, self.last_written) < 0:
            self.last_sent = seq_add(self.last_sent, 1)
            out.append((self.last_sent, bytes(self._slots[self.last_sent])))
        if out and self._next_heartbeat_us is None:
            self._next_heartbeat_us = now_us + self.heartbeat_period_us
        return out

    def take_retransmissions(self) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = []
        for seq in self._resend:
            slot = self._slots.get(seq)
            if slot is not None:
                out.append((seq, bytes(slot)))
        self.retransmissions += len(out)
        self._resend.clear()
        return out

    def heartbeat(self, now_us: int) -> Heartbeat | None:
        """A HEARTBEAT when one is due (something unacknowledged for a period)."""
        if seq_cmp(self.last_acknown, self.last_sent) >= 0:
            self._next_heartbeat_us = None
            return None
        if self._next_heartbeat_us is None:
            self._next_heartbeat_us = now_us + self.heartbeat_period_us
            return None
        if now_us < self._next_heartbeat_us:
            return None
        self._next_heartbeat_us = now_us + self.heartbeat_period_us
        self.heartbeats_sent += 1
        return Heartbeat(seq_add(self.last_acknown, 1), self.last_sent, self.stream_id)

    def next_deadline_us(self) -> int | None:
        return self._next_heartbeat_us

    def on_acknack(self, first_unacked: int, nack_bitmap: int) -> None:
        last_acked = seq_sub(first_unacked, 1)
        # Ignore an ACKNACK from the past or acknowledging what was never sent.
        if seq_cmp(last_acked, self.last_acknown) < 0 or seq_cmp(last_acked, self.last_sent) > 0:
            return
        while self.last_acknown != last_acked:
            self.last_acknown = seq_add(self.last_acknown, 1)
            self._slots.pop(self.last_acknown, None)
        self._resend = [
            seq_add(first_unacked, i)
            for i in range(16)
            if nack_bitmap & (1 << i) and seq_cmp(seq_add(first_unacked, i), self.last_sent) <= 0
        ]
        if seq_cmp(self.last_acknown, self.last_sent) >= 0:
            self._next_heartbeat_us = None


@dataclass(frozen=True)
class Delivery:
    """In-order input for the session: submessages of ``data`` from ``start`` (alignment origin
    ``data[0]``): a whole message, or a reassembled submessage with ``start`` 0."""

    data: bytes
    start: int
    reassembled: bool = False


def _first_submessage(data: bytes, start: int) -> tuple[int, int, int] | None:
    if len(data) - start < SUBHEADER_SIZE:
        return None
    length = data[start + 2] | (data[start + 3] << 8)
    return data[start], data[start + 1], length


@dataclass
class ReliableInputStream:
    """Reliable input with a window: stores out-of-order messages, delivers in order, answers
    HEARTBEATs with ACKNACKs, reassembles FRAGMENT chains.

    A chain longer than the window can never be reassembled (its first ``window`` pieces
    fill every slot and the next is out of window for ever: the peer resends it, this side
    NACKs it, and nothing behind it is ever delivered). Once the window is all fragments of
    one unfinished chain, the chain is dropped and counted (``discarded_chains``): the
    stored pieces and every further piece up to the one marked last are handled without
    delivery, so they are acknowledged and the stream goes on after them.
    """

    stream_id: int
    window: int = 16
    last_handled: int = SEQ_NUM_MAX
    last_announced: int = SEQ_NUM_MAX
    duplicates: int = 0
    out_of_window: int = 0
    reassembly_errors: int = 0
    discarded_chains: int = 0
    _stored: dict[int, tuple[bytes, int]] = field(default_factory=dict, repr=False)
    _discarding: bool = field(default=False, repr=False)

    def reset(self) -> None:
        self._stored.clear()
        self._discarding = False
        self.last_handled = self.last_announced = SEQ_NUM_MAX

    def _fragment_info(self, seq: int) -> tuple[bytes, bool] | None:
        data, start = self._stored[seq]
        head = _first_submessage(data, start)
        if head is None or head[0] != SUBMESSAGE_ID_FRAGMENT:
            return None
        payload = data[start + SUBHEADER_SIZE : start + SUBHEADER_SIZE + head[2]]
        return payload, bool(head[1] & FLAG_LAST_FRAGMENT)

    def receive(self, seq: int, data: bytes, start: int) -> list[Delivery]:
        if seq_cmp(self.last_announced, seq) < 0:
            self.last_announced = seq
        if seq_cmp(seq, self.last_handled) <= 0 or seq in self._stored:
            self.duplicates += 1
            return []
        if seq_cmp(seq, seq_add(self.last_handled, self.window)) > 0:
            self.out_of_window += 1
            return []
        self._stored[seq] = (data, start)
        return self._drain()

    def _drain(self) -> list[Delivery]:
        out: list[Delivery] = []
        while True:
            nxt = seq_add(self.last_handled, 1)
            if nxt not in self._stored:
                return out
            info = self._fragment_info(nxt)
            if info is not None and self._discarding:
                # the rest of a chain too long for the window: handled (acknowledged), dropped
                self._stored.pop(nxt)
                self.last_handled = nxt
                self._discarding = not info[1]
                continue
            self._discarding = False
            if info is None:
                data, start = self._stored.pop(nxt)
                self.last_handled = nxt
                out.append(Delivery(data, start))
                continue
            parts: list[bytes] = []
            seq = nxt
            complete = False
            while seq in self._stored:
                frag = self._fragment_info(seq)
                if frag is None:
                    break
                parts.append(frag[0])
                if frag[1]:
                    complete = True
                    break
                seq = seq_add(seq, 1)
            if not complete:
                if seq in self._stored:
                    # A plain message where the chain should go on: it can never complete.
                    # Drop the whole partial chain, then deliver from that message on.
                    self.reassembly_errors += 1
                    for s in range(seq_sub(seq, nxt)):
                        self._stored.pop(seq_add(nxt, s), None)
                    self.last_handled = seq_sub(seq, 1)
                    continue
                if seq_sub(seq, nxt) >= self.window:
                    # every slot holds this chain and its end is still to come: it cannot fit
                    self.discarded_chains += 1
                    for s in range(seq_sub(seq, nxt)):
                        self._stored.pop(seq_add(nxt, s), None)
                    self.last_handled = seq_sub(seq, 1)
                    self._discarding = True
                    continue
                return out
            for s in range(seq_sub(seq, nxt) + 1):
                self._stored.pop(seq_add(nxt, s), None)
            self.last_handled = seq
            inner = b"".join(parts)
            if len(inner) > MAX_REASSEMBLED_BYTES:
                self.reassembly_errors += 1
                continue
            out.append(Delivery(inner, 0, reassembled=True))

    def on_heartbeat(self, first_unacked: int, last_unacked: int) -> None:
        # The writer's first_unacked is ignored as in eProsima's client: messages this side
        # already stored (fragments of an incomplete chain) are acknowledged past it.
        del first_unacked
        if seq_cmp(self.last_announced, last_unacked) < 0:
            self.last_announced = last_unacked

    def first_unacked(self) -> int:
        for i in range(1, self.window + 1):
            seq = seq_add(self.last_handled, i)
            if seq not in self._stored:
                return seq
        return seq_add(self.last_handled, self.window + 1)

    def acknack(self) -> AckNack:
        first = self.first_unacked()
        bitmap = 0
        span = seq_sub(self.last_announced, seq_sub(first, 1))
        if span < _HALF:
            for i in range(min(span, 16)):
                if seq_add(first, i) not in self._stored:
                    bitmap |= 1 << i
        return AckNack(first, bitmap, self.stream_id)

    @property
    def up_to_date(self) -> bool:
        return self.last_announced == self.last_handled


def discarded_chains(streams: Iterable[ReliableInputStream]) -> int:
    """FRAGMENT chains too long for their stream's window, dropped (see ReliableInputStream)."""
    return sum(stream.discarded_chains for stream in streams)
