"""The captive DNS responder: every A query -> the portal address, others refused cleanly,
garbage never crashes it."""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.wifi.dns import (
    RCODE_FORMERR,
    RCODE_NOERROR,
    RCODE_NOTIMP,
    TYPE_A,
    DnsResponder,
    build_query,
    parse_a_answer,
)

PORTAL = "192.168.4.1"


def ask(name: str, qtype: int = TYPE_A) -> tuple[int, list[str]]:
    reply = DnsResponder(PORTAL).datagram_received(build_query(name, qtype))
    assert reply is not None
    return parse_a_answer(reply)


def test_probe_names_resolve_to_the_portal() -> None:
    for name in [
        "connectivitycheck.gstatic.com",
        "captive.apple.com",
        "www.msftconnecttest.com",
        "detectportal.firefox.com",
        "example.org",
        "a",
        "x.y.z.w.v",
    ]:
        assert ask(name) == (RCODE_NOERROR, [PORTAL])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.from_regex(r"[a-z0-9-]{1,20}", fullmatch=True), min_size=1, max_size=6))
def test_every_name_resolves_to_the_portal(labels: list[str]) -> None:
    assert ask(".".join(labels)) == (RCODE_NOERROR, [PORTAL])


def test_reply_echoes_id_and_question_and_is_authoritative() -> None:
    query = build_query("robot.local", ident=0xBEEF)
    reply = DnsResponder(PORTAL, ttl_s=30).datagram_received(query)
    assert reply is not None
    ident, flags, qd, an, _, _ = struct.unpack_from("!HHHHHH", reply)
    assert (ident, qd, an) == (0xBEEF, 1, 1)
    assert flags & 0x8000 and flags & 0x0400 and flags & 0x0100  # QR, AA, RD copied
    assert reply[12 : len(query)] == query[12:]
    assert struct.unpack_from("!I", reply, len(query) + 6)[0] == 30


def test_other_types_get_nodata_and_other_opcodes_notimp() -> None:
    assert ask("example.org", 28) == (RCODE_NOERROR, [])  # AAAA: NODATA, not NXDOMAIN
    assert ask("example.org", 255) == (RCODE_NOERROR, [PORTAL])  # ANY
    status = bytearray(build_query("example.org"))
    status[2] |= 0x10  # opcode 2 (STATUS)
    reply = DnsResponder(PORTAL).datagram_received(bytes(status))
    assert reply is not None and parse_a_answer(reply)[0] == RCODE_NOTIMP
    chaos = build_query("version.bind")[:-2] + struct.pack("!H", 3)
    reply = DnsResponder(PORTAL).datagram_received(chaos)
    assert reply is not None and parse_a_answer(reply)[0] == RCODE_NOTIMP


def test_malformed_queries_get_formerr_and_non_queries_are_dropped() -> None:
    dns = DnsResponder(PORTAL)
    truncated = build_query("example.org")[:-3]
    reply = dns.datagram_received(truncated)
    assert reply is not None and parse_a_answer(reply)[0] == RCODE_FORMERR
    pointer = build_query("a")[:12] + b"\xc0\x0c" + struct.pack("!HH", 1, 1)
    reply = dns.datagram_received(pointer)
    assert reply is not None and parse_a_answer(reply)[0] == RCODE_FORMERR
    two = bytearray(build_query("a"))
    two[5] = 2
    reply = dns.datagram_received(bytes(two))
    assert reply is not None and parse_a_answer(reply)[0] == RCODE_FORMERR
    assert dns.datagram_received(b"\x00" * 5) is None
    response = bytearray(build_query("a"))
    response[2] |= 0x80
    assert dns.datagram_received(bytes(response)) is None  # never answer an answer
    assert dns.datagram_received(b"\x00" * 600) is None
    assert dns.dropped == 3


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=600))
def test_garbage_never_raises(data: bytes) -> None:
    reply = DnsResponder(PORTAL).datagram_received(data)
    assert reply is None or len(reply) >= 12
