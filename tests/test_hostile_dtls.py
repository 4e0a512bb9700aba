"""Hostile peers on the DTLS control channel, sans-I/O on a stepped clock: keyless peers that
pass the cookie exchange and never finish cannot keep keyed clients out, and a refused
RECOVERY_REQUEST cannot seize authority."""

from __future__ import annotations

import contextlib
import os

import pytest
from mbedtls.exceptions import TLSError
from net_fakes import OPERATOR_ID, OTHER_ID, ROBOT_ID, FakeTarget, MemoryClient, make_store

from firmware_ref.hal import US_PER_MS, US_PER_S, SteppedClock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityConfig, AuthorityManager
from firmware_ref.net.dispatch import ControlDispatcher
from firmware_ref.net.dtls_server import DtlsServer, DtlsServerConfig


class Server:
    def __init__(self, **authority: object) -> None:
        self.clock = SteppedClock()
        self.store = make_store()
        self.target = FakeTarget()
        self.authority = AuthorityManager(self.clock, AuthorityConfig(**authority))  # type: ignore[arg-type]
        self.dtls = DtlsServer(
            self.store, self.clock, ControlDispatcher(self.target, self.authority),
            DtlsServerConfig(max_sessions=4, max_handshakes=2),
        )
        self.port = 30000

    def keyed(self, identity: str = ROBOT_ID, host: str = "127.0.0.1") -> MemoryClient:
        self.port += 1
        return MemoryClient(self.dtls, identity, self.store[identity], (host, self.port))

    def keyless(self, host: str, port: int) -> MemoryClient:
        # knows no key: it can answer the cookie, never the Finished
        return MemoryClient(self.dtls, "intruder", os.urandom(16), (host, port))


def _half_open(server: Server, peer: MemoryClient) -> None:
    """ClientHello, HelloVerifyRequest, ClientHello with the cookie: a handshake slot taken
    (or, if the server refuses it one, nothing back: the flood goes on regardless)."""
    with contextlib.suppress(TLSError):
        peer.handshake_rounds(2)


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize("flood_host", ["127.0.0.1", "127.0.0.66"])
def test_keyless_cookie_completing_flood_cannot_starve_keyed_clients(flood_host: str) -> None:
    """The campaign's attack: from 2 ports every 50 ms a keyless peer completes the cookie
    exchange and stalls. A keyed client connecting meanwhile gets in every time, even when
    the flood hits between its cookie hello and its Finished."""
    server = Server()
    ports = [50001, 50002]
    generation = 0
    connected = 0
    for attempt in range(12):
        # the flood: a fresh keyless half-open handshake from each of 2 ports, every 50 ms
        for _ in range(4):
            generation += 1
            for port in ports:
                _half_open(server, server.keyless(flood_host, port + 2 * generation))
            server.clock.advance_us(50 * US_PER_MS)
            server.dtls.poll()
        assert server.dtls.handshake_count == 2  # the flood keeps both slots full
        client = server.keyed(OPERATOR_ID if attempt % 2 else ROBOT_ID)
        client.handshake_rounds(2)  # cookie hello answered: our handshake is half-open
        # one more flood datagram lands before our Finished does
        generation += 1
        _half_open(server, server.keyless(flood_host, ports[0] + 2 * generation))
        client.handshake()
        assert client.velocity(0.1).result in (cp.ResultCode.ACCEPTED, cp.ResultCode.NOT_AUTHORITY)
        connected += 1
        server.dtls.close()  # free the session slots for the next round (4 max)
    assert connected == 12
    c = server.dtls.counters
    assert c.handshakes_completed == 12
    assert c.refused_no_slot == 0
    assert c.handshakes_evicted > 0
    assert server.dtls.handshake_count <= 2


@pytest.mark.req("NET-DTLS")
def test_one_host_cannot_keep_both_slots_from_another_host() -> None:
    """Under contention the host holding the most half-open handshakes loses its oldest."""
    server = Server()
    for port in (40001, 40002):
        _half_open(server, server.keyless("127.0.0.66", port))
        server.clock.advance_us(1)
    other = server.keyless("127.0.0.77", 40003)
    _half_open(server, other)
    hosts = sorted(s.address[0] for s in server.dtls.sessions())
    assert hosts == ["127.0.0.66", "127.0.0.77"]
    # and the next one from the flooding host evicts its own, not the other host's
    server.clock.advance_us(1)
    _half_open(server, server.keyless("127.0.0.66", 40004))
    assert ("127.0.0.77", 40003) in {s.address for s in server.dtls.sessions()}


@pytest.mark.req("NET-DTLS")
def test_established_sessions_are_never_evicted() -> None:
    server = Server()
    clients = [server.keyed(i) for i in (ROBOT_ID, OPERATOR_ID, OTHER_ID, ROBOT_ID)]
    for c in clients:
        c.handshake()
    with pytest.raises(TLSError, match="nothing back"):
        server.keyless("127.0.0.66", 40001).handshake_rounds(2)
    assert server.dtls.session_count == 4
    assert server.dtls.counters.refused_no_slot == 1
    assert server.dtls.counters.handshakes_evicted == 0


@pytest.mark.req("NET-DTLS")
def test_half_open_handshakes_expire_on_the_injected_clock() -> None:
    server = Server()
    _half_open(server, server.keyless("127.0.0.66", 40001))
    server.clock.advance_us(5 * US_PER_S - 1)
    server.dtls.poll()
    assert server.dtls.handshake_count == 1
    server.clock.advance_us(1)
    server.dtls.poll()
    assert server.dtls.handshake_count == 0
    assert server.dtls.counters.handshakes_timed_out == 1


# -- RECOVERY_REQUEST is not authority-bearing -------------------------------------------------

@pytest.mark.req("NET-AUTH")
def test_a_refused_recovery_request_does_not_claim_authority() -> None:
    server = Server()
    bob = server.keyed(OTHER_ID)
    alice = server.keyed(OPERATOR_ID)
    bob.handshake()
    alice.handshake()
    # nothing is pending: NOT_PENDING, and bob must not become the holder by asking
    reply = bob.request(cp.RecoveryRequest(bob.next_seq()))
    assert reply.result is cp.ResultCode.NOT_PENDING
    assert not reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert server.authority.holder is None
    assert server.authority.counters.claims == 0
    # so alice can still take authority with a command
    assert alice.velocity(0.1).result is cp.ResultCode.ACCEPTED
    assert server.authority.holder_identity() == OPERATOR_ID


@pytest.mark.req("NET-AUTH")
def test_an_accepted_recovery_request_does_not_claim_either_and_a_holder_keeps_the_rule() -> None:
    server = Server()
    alice, bob = server.keyed(OPERATOR_ID), server.keyed(OTHER_ID)
    alice.handshake()
    bob.handshake()
    server.target.state = cp.WireSafetyState.SAFETY_ESTOPPED
    # free authority: the request passes to the firmware but claims nothing
    reply = bob.request(cp.RecoveryRequest(bob.next_seq()))
    assert reply.result is cp.ResultCode.ACCEPTED
    assert server.authority.holder is None and not reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    # with a holder, only the holder may ask
    server.target.state = cp.WireSafetyState.SAFETY_NORMAL
    assert alice.velocity(0.1).result is cp.ResultCode.ACCEPTED
    server.target.state = cp.WireSafetyState.SAFETY_ESTOPPED
    assert bob.request(cp.RecoveryRequest(bob.next_seq())).result is cp.ResultCode.NOT_AUTHORITY
    held = alice.request(cp.RecoveryRequest(alice.next_seq()))
    assert held.result is cp.ResultCode.ACCEPTED and held.flags & cp.ReplyFlag.HOLDS_AUTHORITY


@pytest.mark.req("NET-ALLOWLIST")
def test_a_recovery_request_from_outside_the_allow_list_is_not_operator() -> None:
    server = Server(allowlist=frozenset({OPERATOR_ID}))
    bob = server.keyed(OTHER_ID)
    bob.handshake()
    server.target.state = cp.WireSafetyState.SAFETY_ESTOPPED
    assert bob.request(cp.RecoveryRequest(bob.next_seq())).result is cp.ResultCode.NOT_OPERATOR
    assert server.target.state is cp.WireSafetyState.SAFETY_ESTOPPED
