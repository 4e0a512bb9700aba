"""The DTLS PSK server, sans-I/O: python-mbedtls clients wired straight to it, stepped clock.

Covers NET-DTLS (suites, refusals, cookies before state, limits, expiry, resume), NET-AUTH and
NET-ALLOWLIST over authenticated sessions, and bad input on the DTLS port.
"""

from __future__ import annotations

import contextlib
import os
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mbedtls import tls
from mbedtls.exceptions import TLSError
from net_fakes import OPERATOR_ID, OTHER_ID, ROBOT_ID, FakeTarget, MemoryClient, make_store

from firmware_ref.hal import US_PER_MS, US_PER_S, SteppedClock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityConfig, AuthorityManager
from firmware_ref.net.dispatch import ControlDispatcher
from firmware_ref.net.dtls_server import (
    DTLS_CIPHERS,
    MAX_DTLS_DATAGRAM,
    DtlsServer,
    DtlsServerConfig,
    DtlsServerError,
)


class Rig:
    def __init__(self, config: DtlsServerConfig | None = None, **authority: object) -> None:
        self.clock = SteppedClock()
        self.store = make_store()
        self.target = FakeTarget()
        self.authority = AuthorityManager(self.clock, AuthorityConfig(**authority))  # type: ignore[arg-type]
        self.server = DtlsServer(
            self.store, self.clock, ControlDispatcher(self.target, self.authority), config
        )
        self._port = 40000

    def client(
        self,
        identity: str = ROBOT_ID,
        key: bytes | None = None,
        ciphers: tuple[str, ...] = DTLS_CIPHERS,
        connect: bool = True,
    ) -> MemoryClient:
        self._port += 1
        c = MemoryClient(
            self.server,
            identity,
            self.store[identity] if key is None else key,
            ("127.0.0.1", self._port),
            ciphers,
        )
        if connect:
            c.handshake()
        return c


def client_hello() -> bytes:
    """A ClientHello without cookie, as a flooder would send it."""
    conf = tls.DTLSConfiguration(
        ciphers=DTLS_CIPHERS,
        pre_shared_key=("flood", os.urandom(16)),
        validate_certificates=False,
        lowest_supported_version=tls.DTLSVersion.DTLSv1_2,
        highest_supported_version=tls.DTLSVersion.DTLSv1_2,
    )
    buffer = tls.ClientContext(conf).wrap_buffers(None)
    for _ in range(3):
        with contextlib.suppress(tls.WantReadError, tls.WantWriteError):
            buffer.do_handshake()
    data = buffer.peek_outgoing(65536)
    assert data
    return bytes(data)


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize("cipher", DTLS_CIPHERS)
def test_handshake_with_each_allowed_cipher(cipher: str) -> None:
    rig = Rig()
    c = rig.client(ciphers=(cipher,))
    assert c.cipher() == cipher
    (info,) = rig.server.sessions()
    assert info.cipher == cipher
    assert info.identity == ROBOT_ID
    assert info.established
    assert c.velocity(0.2).result is cp.ResultCode.ACCEPTED


@pytest.mark.req("NET-DTLS")
@pytest.mark.parametrize(
    "cbc", ["TLS-PSK-WITH-AES-128-CBC-SHA256", "TLS-PSK-WITH-AES-256-CBC-SHA384"]
)
def test_cbc_suites_are_refused(cbc: str) -> None:
    rig = Rig()
    c = rig.client(ciphers=(cbc,), connect=False)
    with pytest.raises(TLSError):
        c.handshake()
    assert rig.server.per_client_state_count == 0
    assert rig.server.counters.handshakes_failed == 1


@pytest.mark.req("NET-DTLS")
def test_only_aead_suites_can_be_configured() -> None:
    with pytest.raises(DtlsServerError, match="not allowed"):
        DtlsServerConfig(ciphers=("TLS-PSK-WITH-AES-128-CBC-SHA256",))
    with pytest.raises(DtlsServerError, match="max_handshakes"):
        DtlsServerConfig(max_sessions=2, max_handshakes=3)


@pytest.mark.req("NET-DTLS")
def test_wrong_key_is_refused_and_leaves_no_state() -> None:
    rig = Rig()
    c = rig.client(OPERATOR_ID, key=os.urandom(32), connect=False)
    with pytest.raises(TLSError):
        c.handshake()
    assert rig.server.per_client_state_count == 0
    assert rig.server.counters.handshakes_failed == 1
    assert rig.target.calls == []


@pytest.mark.req("NET-DTLS")
def test_unknown_identity_is_refused_and_leaves_no_state() -> None:
    rig = Rig()
    c = MemoryClient(rig.server, "robot-000000000000", os.urandom(16), ("127.0.0.1", 41000))
    with pytest.raises(TLSError):
        c.handshake()
    assert rig.server.per_client_state_count == 0
    assert rig.server.counters.handshakes_failed == 1


@pytest.mark.req("NET-DTLS")
def test_cookie_exchange_before_any_state_under_a_spoofed_flood() -> None:
    rig = Rig()
    hello = client_hello()
    for port in range(20000, 22000):  # 2000 spoofed source ports that never answer
        out = rig.server.datagram_received(("10.0.0.66", port), hello)
        assert len(out) == 1 and out[0][0] == ("10.0.0.66", port)  # the HelloVerifyRequest
        assert rig.server.per_client_state_count == 0
    assert rig.server.counters.hello_verify_sent == 2000
    assert rig.server.counters.handshakes_started == 0
    c = rig.client()  # a legitimate client still connects
    assert c.velocity(0.1).result is cp.ResultCode.ACCEPTED


@pytest.mark.req("NET-DTLS")
def test_a_cookie_is_bound_to_the_client_address() -> None:
    rig = Rig()
    c = rig.client(connect=False)
    c.handshake_rounds(2)  # ClientHello, HelloVerifyRequest, ClientHello with cookie
    cookie_hello = c.sent[1]
    assert rig.server.handshake_count == 1
    out = rig.server.datagram_received(("127.0.0.9", 555), cookie_hello)
    assert len(out) == 1  # a fresh HelloVerifyRequest, not a ServerHello
    assert rig.server.handshake_count == 1
    assert rig.server.counters.hello_verify_sent == 2


@pytest.mark.req("NET-DTLS")
def test_handshake_slots_are_limited_and_expire() -> None:
    rig = Rig(DtlsServerConfig(max_sessions=4, max_handshakes=2))
    stalled = [rig.client(connect=False) for _ in range(3)]
    for c in stalled[:2]:
        c.handshake_rounds(2)
    assert rig.server.handshake_count == 2
    rig.clock.advance_us(1)
    # the slots are full: the third evicts the oldest half-open handshake, never is refused
    stalled[2].handshake_rounds(2)
    assert rig.server.counters.refused_no_slot == 0
    assert rig.server.counters.handshakes_evicted == 1
    assert rig.server.handshake_count == 2
    assert {s.address for s in rig.server.sessions()} == {stalled[1].addr, stalled[2].addr}
    rig.clock.advance_us(5 * US_PER_S)
    rig.server.poll()
    assert rig.server.handshake_count == 0
    assert rig.server.counters.handshakes_timed_out == 2
    rig.client()


@pytest.mark.req("NET-DTLS")
def test_session_limit_is_four_and_every_session_gets_telemetry() -> None:
    rig = Rig()
    clients = [rig.client(ident) for ident in (ROBOT_ID, OPERATOR_ID, OTHER_ID, ROBOT_ID)]
    assert rig.server.session_count == 4
    extra = rig.client(OPERATOR_ID, connect=False)
    with pytest.raises(TLSError):
        extra.handshake()
    assert rig.server.counters.refused_no_slot == 1
    assert rig.server.session_count == 4
    for step in range(1, 11):
        rig.clock.advance_us(50 * US_PER_MS)  # the 20 Hz period
        out = rig.server.poll()
        assert len(out) == 4, step
        for c in clients:
            c.deliver([d for a, d in out if a == c.addr])
    for c in clients:
        tele = [m for m in map(cp.decode, c.inbox) if isinstance(m, cp.Telemetry)]
        assert [t.seq for t in tele] == list(range(1, 11))
        assert tele[-1].sessions == 4


@pytest.mark.req("NET-DTLS")
def test_idle_sessions_expire_and_pings_keep_them() -> None:
    rig = Rig()
    idle = rig.client()
    busy = rig.client(OPERATOR_ID)
    for _ in range(12):
        rig.clock.advance_us(5 * US_PER_S)
        busy.request(cp.Ping(busy.next_seq(), 1))
        rig.server.poll()
    assert [s.identity for s in rig.server.sessions()] == [OPERATOR_ID]
    assert rig.server.counters.sessions_expired == 1
    del idle


@pytest.mark.req("NET-AUTH")
def test_authority_claim_and_refusal_for_the_second_session() -> None:
    rig = Rig()
    first, second = rig.client(), rig.client(OPERATOR_ID)
    r = first.velocity(0.4)
    assert r.result is cp.ResultCode.ACCEPTED and r.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    r = second.velocity(0.4)
    assert r.result is cp.ResultCode.NOT_AUTHORITY and not r.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert second.request(cp.RecoveryConfirm(second.next_seq())).result is (
        cp.ResultCode.NOT_AUTHORITY
    )
    assert second.request(cp.SetSpeedLimit(second.next_seq(), 0.5)).result is (
        cp.ResultCode.NOT_AUTHORITY
    )
    assert second.request(cp.Release(second.next_seq())).result is cp.ResultCode.NOT_AUTHORITY
    assert rig.target.names() == ["cmd_vel"]
    # stopping never needs authority
    assert second.request(cp.SoftStop(second.next_seq())).result is cp.ResultCode.ACCEPTED
    assert rig.target.calls[-1] == ("soft_stop", f"dtls:{OPERATOR_ID}")


@pytest.mark.req("NET-AUTH")
def test_idle_release_after_the_timeout_on_the_injected_clock() -> None:
    rig = Rig(idle_timeout_us=30 * US_PER_S)
    holder, other = rig.client(), rig.client(OPERATOR_ID)
    holder.velocity(0.1)
    rig.clock.advance_us(30 * US_PER_S - 1)
    assert other.velocity(0.1).result is cp.ResultCode.NOT_AUTHORITY
    rig.clock.advance_us(1)
    r = other.velocity(0.1)
    assert r.result is cp.ResultCode.ACCEPTED and r.flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert holder.velocity(0.1).result is cp.ResultCode.NOT_AUTHORITY


@pytest.mark.req("NET-AUTH")
def test_explicit_release_and_transfer() -> None:
    rig = Rig()
    a, b = rig.client(), rig.client(OPERATOR_ID)
    a.velocity(0.1)
    assert a.request(cp.Release(a.next_seq())).result is cp.ResultCode.ACCEPTED
    assert b.velocity(0.2).flags & cp.ReplyFlag.HOLDS_AUTHORITY
    assert a.velocity(0.1).result is cp.ResultCode.NOT_AUTHORITY


@pytest.mark.req("NET-ALLOWLIST")
def test_allowlist_enforced_over_dtls() -> None:
    rig = Rig(allowlist=frozenset({OPERATOR_ID}))
    robot, operator = rig.client(), rig.client(OPERATOR_ID)
    assert robot.velocity(0.1).result is cp.ResultCode.NOT_OPERATOR
    assert robot.request(cp.SetSpeedLimit(robot.next_seq(), 0.5)).result is (
        cp.ResultCode.NOT_OPERATOR
    )
    assert rig.target.calls == []
    assert operator.request(cp.SetSpeedLimit(operator.next_seq(), 0.5)).result is (
        cp.ResultCode.ACCEPTED
    )
    assert rig.target.calls == [("set_speed_limit", f"dtls:{OPERATOR_ID}", 0.5)]


@pytest.mark.req("SAFE-RECOVERY")
def test_recovery_confirm_only_from_the_holder() -> None:
    rig = Rig()
    holder, other = rig.client(), rig.client(OPERATOR_ID)
    holder.velocity(0.0)
    rig.target.state = cp.WireSafetyState.SAFETY_RECOVERY_PENDING
    assert other.request(cp.RecoveryConfirm(other.next_seq())).result is (
        cp.ResultCode.NOT_AUTHORITY
    )
    assert rig.target.state is cp.WireSafetyState.SAFETY_RECOVERY_PENDING
    r = holder.request(cp.RecoveryConfirm(holder.next_seq()))
    assert r.result is cp.ResultCode.ACCEPTED
    assert r.state is cp.WireSafetyState.SAFETY_NORMAL


@pytest.mark.req("SAFE-CLAMP")
def test_every_dtls_command_reaches_the_target_clamp() -> None:
    rig = Rig()
    c = rig.client()
    assert c.velocity(5.0, 5.0, 9.0).result is cp.ResultCode.CLAMPED
    assert c.velocity(float("nan")).result is cp.ResultCode.INVALID_VALUE
    rig.target.state = cp.WireSafetyState.SAFETY_ESTOPPED
    assert c.velocity(0.1).result is cp.ResultCode.ESTOPPED
    assert [call[0] for call in rig.target.calls] == ["cmd_vel"] * 3


@pytest.mark.req("NET-DTLS")
def test_reconnect_of_the_same_identity_resumes_authority() -> None:
    rig = Rig()
    first = rig.client()
    first.velocity(0.1)
    again = rig.client()  # a restarted client: new port, same identity
    r = again.velocity(0.1)
    assert r.result is cp.ResultCode.ACCEPTED
    assert r.flags & cp.ReplyFlag.HOLDS_AUTHORITY and r.flags & cp.ReplyFlag.RESUMED
    assert first.velocity(0.1).result is cp.ResultCode.NOT_AUTHORITY


@pytest.mark.req("NET-DTLS")
def test_resume_after_session_expiry_within_60_s() -> None:
    rig = Rig(
        DtlsServerConfig(session_idle_timeout_us=10 * US_PER_S), idle_timeout_us=120 * US_PER_S
    )
    first, other = rig.client(), rig.client(OPERATOR_ID)
    first.velocity(0.1)
    rig.clock.advance_us(10 * US_PER_S)
    other.request(cp.Ping(other.next_seq()))
    rig.server.poll()
    assert [s.identity for s in rig.server.sessions()] == [OPERATOR_ID]
    rig.clock.advance_us(50 * US_PER_S - 1)  # 60 s after the close, minus 1 us
    assert other.velocity(0.1).result is cp.ResultCode.NOT_AUTHORITY  # still reserved
    assert rig.client().velocity(0.1).flags & cp.ReplyFlag.RESUMED


@pytest.mark.req("NET-DTLS")
def test_client_hello_on_a_live_address_replaces_the_session_only_after_the_cookie() -> None:
    rig = Rig()
    c = rig.client()
    c.velocity(0.1)
    assert rig.server.datagram_received(c.addr, client_hello())  # HelloVerifyRequest only
    assert rig.server.session_count == 1
    assert c.velocity(0.1).result is cp.ResultCode.ACCEPTED  # the old session lives on
    fresh = MemoryClient(rig.server, ROBOT_ID, rig.store[ROBOT_ID], c.addr)
    fresh.handshake()
    assert rig.server.counters.sessions_replaced == 1
    assert rig.server.session_count == 1
    r = fresh.velocity(0.1)
    assert r.flags & cp.ReplyFlag.RESUMED and r.flags & cp.ReplyFlag.HOLDS_AUTHORITY


def test_replayed_record_is_dropped_by_the_record_layer() -> None:
    rig = Rig()
    c = rig.client()
    c.velocity(0.1)
    record = c.sent[-1]
    assert rig.server.datagram_received(c.addr, record) == []
    assert rig.server.counters.records_rejected == 1
    assert len(rig.target.calls) == 1


def test_replayed_request_id_inside_the_session_is_refused() -> None:
    rig = Rig()
    c = rig.client()
    assert c.request(cp.Velocity(7, 0.1, 0, 0)).result is cp.ResultCode.ACCEPTED
    assert c.request(cp.Velocity(7, 0.1, 0, 0)).result is cp.ResultCode.REPLAYED
    assert c.request(cp.Velocity(6, 0.1, 0, 0)).result is cp.ResultCode.REPLAYED
    assert len(rig.target.calls) == 1


@pytest.mark.parametrize(
    "payload",
    [b"", b"junk", cp.encode(cp.Velocity(1, 0, 0, 0))[:-2], bytes(300), b"RC\x07\x01" + bytes(16)],
)
def test_malformed_requests_inside_a_session_get_a_reply_and_no_call(payload: bytes) -> None:
    rig = Rig()
    c = rig.client()
    c.inbox.clear()
    c.send_payload(payload)
    replies = [m for m in map(cp.decode, c.inbox) if isinstance(m, cp.Reply)]
    if payload:
        assert len(replies) == 1
        assert replies[0].result in (cp.ResultCode.MALFORMED, cp.ResultCode.UNSUPPORTED_VERSION)
    else:  # an empty record carries no request at all: nothing to answer
        assert replies == []
    assert rig.target.calls == []


# Seeded, not os.urandom: pytest-xdist workers must collect identical parameters.
_GARBAGE = random.Random(0x5684)


@pytest.mark.parametrize(
    "datagram",
    [
        b"",
        b"\x00" * 5,
        _GARBAGE.randbytes(200),
        b"\x16\xfe\xfd\x00\x00" + _GARBAGE.randbytes(40),  # a handshake record, not a hello
        bytes(MAX_DTLS_DATAGRAM + 1),
    ],
    ids=["empty", "zeros", "random", "handshake-not-hello", "oversized"],
)
def test_garbage_on_the_dtls_port_is_dropped_and_counted(datagram: bytes) -> None:
    rig = Rig()
    c = rig.client()
    before = rig.server.datagrams_dropped
    assert rig.server.datagram_received(("127.0.0.1", 9), datagram) == []
    rig.server.datagram_received(c.addr, datagram)
    assert rig.server.datagrams_dropped >= before + 1
    assert rig.server.per_client_state_count == 1
    assert rig.target.calls == []
    assert c.velocity(0.1).result is cp.ResultCode.ACCEPTED


def test_garbage_during_a_handshake_is_counted_and_the_handshake_survives() -> None:
    rig = Rig()
    c = rig.client(connect=False)
    c.handshake_rounds(2)
    for _ in range(50):
        assert rig.server.datagram_received(c.addr, os.urandom(1400)) == []
    assert rig.server.counters.records_rejected == 50
    c.handshake()
    assert c.velocity(0.1).result is cp.ResultCode.ACCEPTED


def test_truncated_client_hellos_leave_no_state() -> None:
    rig = Rig()
    hello = client_hello()
    for cut in range(14, len(hello)):
        rig.server.datagram_received(("127.0.0.1", 7000 + cut), hello[:cut])
    assert rig.server.per_client_state_count == 0
    assert rig.server.counters.handshakes_started == 0


def test_no_key_material_in_reprs() -> None:
    rig = Rig()
    rig.client()
    text = repr(rig.server) + repr(rig.server.sessions()) + repr(rig.server.counters)
    for key in rig.store.values():
        assert key.hex() not in text
        assert repr(key) not in text


_FUZZ_RIG = Rig()
_FUZZ_HELLO = client_hello()


@given(
    st.lists(
        st.tuples(
            st.integers(1, 65535),
            st.one_of(
                st.binary(max_size=300),
                st.binary(max_size=200).map(lambda b: b"\x16\xfe\xfd\x00\x00" + b),
                st.integers(0, len(_FUZZ_HELLO) - 1).map(
                    lambda i: (
                        _FUZZ_HELLO[:i] + bytes([_FUZZ_HELLO[i] ^ 0x5A]) + _FUZZ_HELLO[i + 1 :]
                    )
                ),
            ),
        ),
        max_size=20,
    )
)
@settings(max_examples=200, deadline=None)
def test_fuzzed_datagrams_from_strangers_never_raise_or_keep_state(
    datagrams: list[tuple[int, bytes]],
) -> None:
    server = _FUZZ_RIG.server
    for port, data in datagrams:
        for addr, out in server.datagram_received(("192.0.2.1", port), data):
            assert out and addr == ("192.0.2.1", port)
    # without a valid cookie nothing may stay behind
    assert server.per_client_state_count == 0
    assert _FUZZ_RIG.target.calls == []


def test_an_oversized_record_is_one_malformed_request_not_two() -> None:
    rig = Rig()
    c = rig.client()
    tail = cp.encode(cp.Velocity(9, 0.5, 0, 0))
    c.inbox.clear()
    c.send_payload(bytes(1280) + tail)  # a valid request just past a 1280-byte read
    replies = [m for m in map(cp.decode, c.inbox) if isinstance(m, cp.Reply)]
    assert [r.result for r in replies] == [cp.ResultCode.MALFORMED]
    assert rig.target.calls == []


@pytest.mark.req("NET-DTLS")
def test_close_notify_ends_the_session_and_reserves_authority_for_a_resume() -> None:
    rig = Rig()
    c = rig.client()
    c.velocity(0.1)
    c.buffer.shutdown()
    c._send_pending()
    assert rig.server.session_count == 0
    assert rig.server.counters.sessions_closed_by_peer == 1
    holder = rig.authority.holder
    assert holder is not None and holder.session is None and holder.identity == ROBOT_ID
    other = rig.client(OPERATOR_ID)
    assert other.velocity(0.1).result is cp.ResultCode.NOT_AUTHORITY
    assert rig.client().velocity(0.1).flags & cp.ReplyFlag.RESUMED
