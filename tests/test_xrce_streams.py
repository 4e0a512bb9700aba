"""XRCE streams: serial-number arithmetic, best effort, reliable history, ACKNACK/HEARTBEAT,
in-order delivery and fragmentation.

Behaviour checked against eProsima/Micro-XRCE-DDS-Client ``src/c/core/session/stream/``
(``seq_num.c``, ``output_reliable_stream.c``: sequence numbers start at 0 after SEQ_NUM_MAX,
acknack releases everything before first_unacked; ``input_reliable_stream.c``: window check,
nack bitmap bit i = first_unacked + i missing, FRAGMENT chains until the 0x02 flag).
"""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.xrce.messages import (
    FLAG_LAST_FRAGMENT,
    Heartbeat,
    ObjectId,
    Status,
    encode_submessage,
    iter_raw_submessages,
)
from firmware_ref.xrce.streams import (
    BestEffortInputStream,
    BestEffortOutputStream,
    ReliableInputStream,
    ReliableOutputStream,
    StreamFullError,
    discarded_chains,
    seq_add,
    seq_cmp,
    seq_sub,
)

pytestmark = pytest.mark.req("NET-UROS")


def _sub(i: int) -> bytes:
    return encode_submessage(Status(i & 0xFFFF, ObjectId(1, 1)))


def test_serial_number_comparison_wraps() -> None:
    assert seq_cmp(0xFFFF, 0) == -1
    assert seq_cmp(0, 0xFFFF) == 1
    assert seq_cmp(5, 5) == 0
    assert seq_cmp(100, 200) == -1
    assert seq_add(0xFFFF, 1) == 0
    assert seq_sub(0, 1) == 0xFFFF


@settings(deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(1, 0x7FFF))
def test_serial_number_order_is_consistent(a: int, d: int) -> None:
    b = seq_add(a, d)
    assert seq_cmp(a, b) == -1 and seq_cmp(b, a) == 1
    assert seq_sub(b, a) == d


def test_best_effort_streams() -> None:
    out = BestEffortOutputStream(0x01)
    assert [out.next_seq() for _ in range(3)] == [0, 1, 2]
    inp = BestEffortInputStream(0x01)
    assert inp.accept(0) and inp.accept(2)
    assert not inp.accept(1) and not inp.accept(2)
    assert inp.accept(3)
    assert inp.dropped == 2


def test_reliable_output_history_and_acknack() -> None:
    out = ReliableOutputStream(0x80, history=4, capacity=20)
    for i in range(4):
        out.write(_sub(i))  # sent before the next write, so one message (slot) each
        out.take_new(0)
    with pytest.raises(StreamFullError):
        out.write(_sub(9))
    assert out.free_slots == 0
    out.on_acknack(first_unacked=2, nack_bitmap=0)
    assert out.free_slots == 2 and out.last_acknown == 1
    out.write(_sub(10))
    assert [seq for seq, _ in out.take_new(0)] == [4]


def test_submessages_pack_into_one_message_until_sent() -> None:
    out = ReliableOutputStream(0x80, history=4, capacity=40)
    out.write(_sub(1))
    out.write(_sub(2))
    sent = out.take_new(0)
    assert len(sent) == 1
    _, body = sent[0]
    assert [r.submessage_id for r in iter_raw_submessages(b"\0\0\0\0" + body, 4)] == [5, 5]
    out.write(_sub(3))
    assert [seq for seq, _ in out.take_new(0)] == [1]


def test_nack_bitmap_retransmits_exactly_the_missing() -> None:
    out = ReliableOutputStream(0x80, history=8, capacity=12)
    for i in range(5):
        out.write(_sub(i))
    out.take_new(0)
    out.on_acknack(first_unacked=1, nack_bitmap=0b0101)  # 1 and 3 missing
    resent = out.take_retransmissions()
    assert [seq for seq, _ in resent] == [1, 3]
    assert out.retransmissions == 2
    assert out.take_retransmissions() == []


def test_stale_or_impossible_acknack_is_ignored() -> None:
    out = ReliableOutputStream(0x80, history=4, capacity=12)
    out.write(_sub(0))
    out.take_new(0)
    out.on_acknack(first_unacked=5, nack_bitmap=0)  # acknowledges never-sent 1..4
    assert out.last_acknown == 0xFFFF
    out.on_acknack(first_unacked=1, nack_bitmap=0)
    out.on_acknack(first_unacked=0, nack_bitmap=0xFFFF)  # older than what we know
    assert out.last_acknown == 0 and out.take_retransmissions() == []


def test_heartbeat_only_while_unacknowledged_and_periodic() -> None:
    out = ReliableOutputStream(0x80, history=4, capacity=12, heartbeat_period_us=100_000)
    assert out.heartbeat(0) is None
    out.write(_sub(0))
    out.write(_sub(1))
    out.take_new(1_000)
    assert out.heartbeat(50_000) is None
    assert out.heartbeat(101_000) == Heartbeat(0, 1, 0x80)
    assert out.heartbeat(150_000) is None
    assert out.heartbeat(201_000) == Heartbeat(0, 1, 0x80)
    out.on_acknack(2, 0)
    assert out.heartbeat(400_000) is None
    assert out.heartbeats_sent == 2


def test_reliable_input_in_order_with_gaps_and_duplicates() -> None:
    inp = ReliableInputStream(0x80, window=16)
    assert inp.receive(1, b"B", 0) == []
    assert inp.acknack().first_unacked_seq_num == 0
    assert inp.acknack().nack_bitmap == 0b01  # 0 missing, 1 held
    got = inp.receive(0, b"A", 0)
    assert [d.data for d in got] == [b"A", b"B"]
    assert inp.receive(0, b"A", 0) == [] and inp.duplicates == 1
    assert inp.receive(2 + 16, b"far", 0) == [] and inp.out_of_window == 1


def test_heartbeat_reveals_losses_at_the_tail() -> None:
    inp = ReliableInputStream(0x80)
    inp.receive(0, b"A", 0)
    inp.on_heartbeat(0, 3)  # writer has sent up to 3; we lost 1, 2, 3
    ack = inp.acknack()
    assert (ack.first_unacked_seq_num, ack.nack_bitmap) == (1, 0b111)
    assert not inp.up_to_date


@settings(deadline=None)
@given(st.permutations(list(range(12))), st.integers(0, 0xFFFF), st.randoms())
def test_any_arrival_order_delivers_each_once_in_order(
    order: list[int], base: int, rnd: random.Random
) -> None:
    inp = ReliableInputStream(
        0x80, window=16, last_handled=seq_sub(base, 1), last_announced=seq_sub(base, 1)
    )
    delivered: list[bytes] = []
    arrivals = order + [rnd.choice(order) for _ in range(5)]  # with duplicates
    for i in arrivals:
        delivered.extend(d.data for d in inp.receive(seq_add(base, i), bytes([i]), 0))
    assert delivered == [bytes([i]) for i in range(12)]


def test_fragmentation_round_trip_through_the_window() -> None:
    big = encode_submessage(Status(7, ObjectId(2, 1))) + bytes(range(256)) * 4
    out = ReliableOutputStream(0x80, history=16, capacity=100)
    assert not out.can_write(out.max_fragmented_size() + 1)
    out.write(big)
    msgs = out.take_new(0)
    assert len(msgs) == -(-len(big) // 96)
    flags = [body[1] for _, body in msgs]
    assert all(f & FLAG_LAST_FRAGMENT == 0 for f in flags[:-1]) and flags[-1] & FLAG_LAST_FRAGMENT
    inp = ReliableInputStream(0x80)
    delivered = []
    for seq, body in reversed(msgs):  # worst case: arrives backwards
        delivered.extend(inp.receive(seq, b"\x81\x80\x00\x00" + body, 4))
    assert len(delivered) == 1 and delivered[0].reassembled
    assert delivered[0].data == big


def test_fragment_chain_with_a_lost_piece_waits_then_completes() -> None:
    out = ReliableOutputStream(0x80, history=8, capacity=40)
    out.write(bytes(100))
    msgs = out.take_new(0)
    inp = ReliableInputStream(0x80)
    assert inp.receive(msgs[0][0], msgs[0][1], 0) == []
    assert inp.receive(msgs[2][0], msgs[2][1], 0) == []
    ack = inp.acknack()
    assert ack.first_unacked_seq_num == 1 and ack.nack_bitmap & 1
    done = inp.receive(msgs[1][0], msgs[1][1], 0)
    assert [d.data for d in done] == [bytes(100)]


def test_broken_fragment_chain_is_dropped_not_stuck() -> None:
    inp = ReliableInputStream(0x80)
    first = bytes([13, 0x01, 2, 0]) + b"ab"  # not last
    inp.receive(0, first, 0)
    inp.receive(1, first, 0)
    got = inp.receive(2, _sub(1), 0)  # a plain message where the chain should continue
    assert inp.reassembly_errors == 1
    assert [d.data for d in got] == [_sub(1)]
    # Reassembly starts afresh after the break: a one-piece chain is whole.
    got = inp.receive(3, bytes([13, 0x03, 2, 0]) + b"yz", 0)
    assert [(d.data, d.reassembled) for d in got] == [(b"yz", True)]


def _pump(
    out: ReliableOutputStream, inp: ReliableInputStream, rounds: int, lose: set[int] | None = None
) -> list[bytes]:
    """Both streams' protocol for ``rounds`` heartbeat periods; ``lose`` drops first sends."""
    delivered: list[bytes] = []
    lost = set(lose or ())
    for now in range(rounds):
        msgs = out.take_retransmissions() + out.take_new(now * 100_000)
        for seq, body in msgs:
            if seq in lost:
                lost.discard(seq)
                continue
            got = inp.receive(seq, b"\x81\x80\x00\x00" + body, 4)
            delivered.extend(d.data[d.start :] for d in got)
        hb = out.heartbeat(now * 100_000 + 100_000)
        if hb is not None:
            inp.on_heartbeat(hb.first_unacked_seq_nr, hb.last_unacked_seq_nr)
        ack = inp.acknack()
        out.on_acknack(ack.first_unacked_seq_num, ack.nack_bitmap)
    return delivered


@pytest.mark.parametrize("pieces", [5, 6, 9, 16])
@pytest.mark.parametrize("lose", [set(), {1, 4}])
def test_a_chain_longer_than_the_window_is_dropped_acknowledged_and_counted(
    pieces: int, lose: set[int]
) -> None:
    # A client's 4-slot input history and a writer whose history is deeper (any DDS writer
    # through eProsima's agent): the 5th piece can never be stored. It used to be NACKed for
    # ever, with every later message queued behind it.
    out = ReliableOutputStream(0x80, history=16, capacity=40)
    inp = ReliableInputStream(0x80, window=4)
    out.write(bytes(range(36)) * pieces)  # exactly ``pieces`` fragments of 36 bytes
    assert len(out._slots) == pieces
    assert _pump(out, inp, 3 * pieces, lose) == []
    assert inp.discarded_chains == 1 and discarded_chains([inp]) == 1
    assert out.up_to_date and inp.up_to_date  # every piece acknowledged
    # the stream goes on: what comes next is delivered, and a chain that fits still does
    out.write(_sub(1))
    out.write(bytes(70))  # two fragments
    assert _pump(out, inp, 6) == [_sub(1), bytes(70)]
    assert inp.discarded_chains == 1 and inp.reassembly_errors == 0


def test_a_chain_that_fills_the_window_exactly_is_still_delivered() -> None:
    out = ReliableOutputStream(0x80, history=16, capacity=40)
    inp = ReliableInputStream(0x80, window=4)
    out.write(bytes(36 * 4))
    assert _pump(out, inp, 4) == [bytes(36 * 4)]
    assert inp.discarded_chains == 0


@settings(deadline=None)
@given(
    st.lists(st.binary(min_size=1, max_size=150), min_size=1, max_size=30),
    st.randoms(use_true_random=False),
    st.floats(0.0, 0.5),
)
def test_reliable_pair_delivers_everything_in_order_over_random_loss(
    payloads: list[bytes], rnd: random.Random, loss: float
) -> None:
    out = ReliableOutputStream(0x80, history=4, capacity=64, heartbeat_period_us=10)
    inp = ReliableInputStream(0x80, window=16)
    subs = [bytes([13 + 1, 1, len(p) & 0xFF, len(p) >> 8]) + p for p in payloads]  # id 14
    pending = list(subs)
    delivered: list[bytes] = []
    now = 0
    for _ in range(5_000):
        now += 10
        while pending and out.can_write(len(pending[0])):
            out.write(pending.pop(0))
        for seq, body in out.take_retransmissions() + out.take_new(now):
            if rnd.random() >= loss:
                for d in inp.receive(seq, body, 0):
                    delivered.extend(
                        d.data[r.payload_offset - 4 : r.payload_offset + len(r.payload)]
                        for r in iter_raw_submessages(d.data, d.start)
                    )
        hb = out.heartbeat(now)
        if hb is not None and rnd.random() >= loss:
            inp.on_heartbeat(hb.first_unacked_seq_nr, hb.last_unacked_seq_nr)
        ack = inp.acknack()
        if rnd.random() >= loss:
            out.on_acknack(ack.first_unacked_seq_num, ack.nack_bitmap)
        if not pending and out.up_to_date and len(delivered) == len(subs):
            break
    assert delivered == subs
