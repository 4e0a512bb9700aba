"""The captive portal's DNS responder: every A query is answered with the portal's address.

Sans-I/O: one query datagram in, one reply datagram (or None: drop) out. It knows nothing of
sockets, the HTTP portal or the station; it never raises on any input.
"""

from __future__ import annotations

import ipaddress
import struct

_HEADER = struct.Struct("!HHHHHH")
HEADER_SIZE = _HEADER.size
MAX_QUERY_BYTES = 512  # RFC 1035 UDP limit; anything bigger is not a plain query

TYPE_A = 1
TYPE_ANY = 255
CLASS_IN = 1
OPCODE_QUERY = 0

RCODE_NOERROR = 0
RCODE_FORMERR = 1
RCODE_NOTIMP = 4

_FLAG_QR = 0x8000
_FLAG_AA = 0x0400
_FLAG_RD = 0x0100
_OPCODE_MASK = 0x7800


class DnsResponder:
    """Answers like a captive portal's resolver (ESP-IDF's captive_portal example does the same).

    - QUERY opcode, one question, class IN, type A (or ANY): the portal address, TTL
      ``ttl_s`` (short, so a phone forgets it soon after the robot leaves AP mode);
    - other types in class IN (AAAA, MX...): NOERROR with no answer (NODATA) — an NXDOMAIN
      would tell the phone the name has no A record either (RFC 8020);
    - other opcodes or classes: NOTIMP; a question that cannot be parsed: FORMERR;
    - shorter than a header, a response (QR set) or over 512 bytes: dropped (None).
    """

    def __init__(self, portal_address: str, ttl_s: int = 60) -> None:
        self.address = ipaddress.IPv4Address(portal_address)
        self.ttl_s = ttl_s
        self.answered = 0
        self.refused = 0
        self.dropped = 0

    def datagram_received(self, data: bytes) -> bytes | None:
        if len(data) < HEADER_SIZE or len(data) > MAX_QUERY_BYTES:
            self.dropped += 1
            return None
        ident, flags, qdcount, _an, _ns, _ar = _HEADER.unpack_from(data)
        if flags & _FLAG_QR:
            self.dropped += 1  # a response: never answer one (no reflection loops)
            return None
        opcode = (flags & _OPCODE_MASK) >> 11
        reply_flags = _FLAG_QR | _FLAG_AA | (flags & (_OPCODE_MASK | _FLAG_RD))
        if opcode != OPCODE_QUERY:
            self.refused += 1
            return _HEADER.pack(ident, reply_flags | RCODE_NOTIMP, 0, 0, 0, 0)
        parsed = _parse_question(data) if qdcount == 1 else None
        if parsed is None:
            self.refused += 1
            return _HEADER.pack(ident, reply_flags | RCODE_FORMERR, 0, 0, 0, 0)
        question, qtype, qclass = parsed
        if qclass != CLASS_IN:
            self.refused += 1
            return _HEADER.pack(ident, reply_flags | RCODE_NOTIMP, 1, 0, 0, 0) + question
        if qtype not in (TYPE_A, TYPE_ANY):
            self.answered += 1
            return _HEADER.pack(ident, reply_flags | RCODE_NOERROR, 1, 0, 0, 0) + question
        self.answered += 1
        answer = (
            b"\xc0\x0c"  # the name: a pointer to the question's name at offset 12
            + struct.pack("!HHIH", TYPE_A, CLASS_IN, self.ttl_s, 4)
            + self.address.packed
        )
        return _HEADER.pack(ident, reply_flags | RCODE_NOERROR, 1, 1, 0, 0) + question + answer


def _parse_question(data: bytes) -> tuple[bytes, int, int] | None:
    """The raw question section (name + type + class), its type and class; None if malformed."""
    pos = HEADER_SIZE
    name_len = 0
    while True:
        if pos >= len(data):
            return None
        length = data[pos]
        if length == 0:
            pos += 1
            break
        if length & 0xC0:
            return None  # a compression pointer or extended label in a question: refuse
        pos += 1 + length
        name_len += length + 1
        if pos > len(data) or name_len > 255:
            return None
    if pos + 4 > len(data):
        return None
    qtype, qclass = struct.unpack_from("!HH", data, pos)
    return data[HEADER_SIZE : pos + 4], qtype, qclass


def build_query(name: str, qtype: int = TYPE_A, ident: int = 0x1234) -> bytes:
    """A standard recursive query for ``name`` (tests and the bench use it)."""
    labels = b"".join(
        bytes([len(part)]) + part for part in (p.encode("idna") for p in name.split(".") if p)
    )
    return (
        _HEADER.pack(ident, _FLAG_RD, 1, 0, 0, 0)
        + labels
        + b"\x00"
        + struct.pack("!HH", qtype, CLASS_IN)
    )


def parse_a_answer(reply: bytes) -> tuple[int, list[str]]:
    """(rcode, A addresses) of a reply this responder built."""
    if len(reply) < HEADER_SIZE:
        raise ValueError("DNS reply shorter than its header")
    _ident, flags, qdcount, ancount, _ns, _ar = _HEADER.unpack_from(reply)
    pos = HEADER_SIZE
    for _ in range(qdcount):
        while reply[pos] != 0:
            pos += 1 + reply[pos]
        pos += 5
    addresses = []
    for _ in range(ancount):
        pos += 2  # name pointer
        rtype, _rclass, _ttl, rdlength = struct.unpack_from("!HHIH", reply, pos)
        pos += 10
        if rtype == TYPE_A and rdlength == 4:
            addresses.append(str(ipaddress.IPv4Address(reply[pos : pos + 4])))
        pos += rdlength
    return flags & 0x000F, addresses
