"""The DTLS 1.2 PSK control server (NET-DTLS): one UDP port, many sessions, no I/O of its own.

The caller owns the socket and the clock: it hands every datagram to
:meth:`DtlsServer.datagram_received`, calls :meth:`DtlsServer.poll` when
:meth:`DtlsServer.next_deadline_us` is reached, and sends the ``(address, bytes)`` pairs both
return. It knows nothing of the safety core beyond the ControlTarget protocol, and never logs,
stores in a repr or raises with key material.

Limits, as on an ESP32-S3 with a few hundred KiB of heap (each Mbed TLS context holds input
and output record buffers of up to 16 KiB each by default): at most ``max_sessions`` (4)
sessions, established and in handshake together, and at most ``max_handshakes`` (2) handshakes
in progress. When those slots are full a new cookie-verified hello is not refused: it evicts a
half-open handshake, the oldest one of the source address holding the most of them, so peers
that pass the cookie exchange but hold no key (and so never finish) cannot keep keyed clients
out; only established sessions are never evicted. A handshake not finished after
``handshake_timeout_us`` (5 s) is dropped; an
established session that has sent nothing for ``session_idle_timeout_us`` (60 s) is dropped
(clients ping to stay). Telemetry goes to every established session every
``telemetry_period_us`` (50 ms, 20 Hz).

Cookies first: a ClientHello from an address with no session gets a throw-away Mbed TLS
context, cookie bound to the address; if that context answers with a HelloVerifyRequest the
request is sent and the context dropped, so a flood of spoofed hellos leaves no state behind.
Only a ClientHello carrying a valid cookie may take a handshake slot.
"""

from __future__ import annotations

import contextlib
import enum
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

from mbedtls import tls
from mbedtls.exceptions import TLSError

from firmware_ref.hal import US_PER_MS, US_PER_S, Clock
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityManager
from firmware_ref.net.control_interface import build_telemetry
from firmware_ref.net.dispatch import ControlDispatcher, ReplayWindow

Address = tuple[str, int]
Datagram = tuple[Address, bytes]

DTLS_PORT = 5684
DTLS_CIPHERS: tuple[str, ...] = (
    "TLS-PSK-WITH-AES-128-GCM-SHA256",
    "TLS-PSK-WITH-AES-256-GCM-SHA384",
)
# Largest datagram read from the DTLS port; the biggest legitimate one (a ClientHello) is
# far smaller, and the ESP32's lwIP receive buffer is one Ethernet MTU.
MAX_DTLS_DATAGRAM = 1500
# Read whole records: a shorter read would hand the rest of an oversized record back as if
# it were a request of its own.
_MAX_RECORD_PLAINTEXT = 16384

_CONTENT_HANDSHAKE = 22
_HANDSHAKE_CLIENT_HELLO = 1
_RECORD_HEADER = 13
# Handshake states up to the point where Mbed TLS has checked the ClientHello's cookie.
_BEFORE_COOKIE_CHECK: frozenset[object] = frozenset(
    {
        tls.HandshakeStep.HELLO_REQUEST,
        tls.HandshakeStep.CLIENT_HELLO,
        tls.HandshakeStep.SERVER_HELLO,
        tls.HandshakeStep.SERVER_HELLO_VERIFY_REQUEST_SENT,
    }
)


class DtlsServerError(Exception):
    """The DTLS server was configured in a way it cannot run with."""


@dataclass(frozen=True)
class DtlsServerConfig:
    max_sessions: int = 4
    max_handshakes: int = 2
    handshake_timeout_us: int = 5 * US_PER_S
    session_idle_timeout_us: int = 60 * US_PER_S
    telemetry_period_us: int = 50 * US_PER_MS  # 20 Hz, CONFIG_ROBOT_TELEMETRY_RATE_HZ
    ciphers: tuple[str, ...] = DTLS_CIPHERS

    def __post_init__(self) -> None:
        if not 1 <= self.max_handshakes <= self.max_sessions:
            raise DtlsServerError(
                f"need 1 <= max_handshakes ({self.max_handshakes}) <= max_sessions "
                f"({self.max_sessions})"
            )
        unknown = [c for c in self.ciphers if c not in DTLS_CIPHERS]
        if unknown or not self.ciphers:
            raise DtlsServerError(
                f"cipher suites {unknown or 'none'} are not allowed; use a subset of "
                f"{', '.join(DTLS_CIPHERS)} (AEAD only, NET-DTLS)"
            )
        for name in ("handshake_timeout_us", "session_idle_timeout_us", "telemetry_period_us"):
            if getattr(self, name) <= 0:
                raise DtlsServerError(f"{name} must be positive")


@dataclass
class DtlsCounters:
    datagrams_in: int = 0
    datagrams_out: int = 0
    oversized: int = 0
    not_client_hello: int = 0  # unknown peer sent something that is not a ClientHello
    hello_verify_sent: int = 0
    handshakes_started: int = 0
    handshakes_completed: int = 0
    handshakes_failed: int = 0
    handshakes_timed_out: int = 0
    refused_no_slot: int = 0  # every slot held by an established session
    handshakes_evicted: int = 0  # half-open handshakes dropped to make room for a new one
    records_rejected: int = 0  # datagrams of a session that carried no valid record
    sessions_expired: int = 0
    sessions_closed_by_peer: int = 0
    sessions_replaced: int = 0
    telemetry_sent: int = 0

    @property
    def dropped(self) -> int:
        return (
            self.oversized
            + self.not_client_hello
            + self.handshakes_failed
            + self.refused_no_slot
            + self.records_rejected
        )


class _PskLookup(Mapping[str, bytes]):
    """The PSK store as Mbed TLS sees it; records which identity the current handshake asked
    for, because python-mbedtls exposes no accessor for the negotiated PSK identity."""

    def __init__(self, store: Mapping[str, bytes]) -> None:
        self._store = dict(store)
        self.asked: str | None = None

    def replace(self, store: Mapping[str, bytes]) -> None:
        self._store = dict(store)

    def take(self) -> str | None:
        """The identity asked for since the last call, and forget it."""
        asked, self.asked = self.asked, None
        return asked

    def __getitem__(self, identity: str) -> bytes:
        self.asked = identity
        return self._store[identity]

    def __iter__(self) -> Iterator[str]:
        return iter(self._store)

    def __len__(self) -> int:
        return len(self._store)

    def __repr__(self) -> str:
        return f"<PSK store: {len(self._store)} identities>"


class _Phase(enum.Enum):
    HANDSHAKE = "handshake"
    ESTABLISHED = "established"


@dataclass(eq=False)
class _Connection:
    addr: Address
    buffer: tls.TLSWrappedBuffer = field(repr=False)
    started_us: int
    last_rx_us: int
    number: int
    phase: _Phase = _Phase.HANDSHAKE
    established_us: int | None = None
    identity: str | None = None
    cipher: str = ""
    resumed: bool = False
    replay: ReplayWindow = field(default_factory=ReplayWindow)

    @property
    def session_key(self) -> str:
        return f"dtls#{self.number}"


@dataclass(frozen=True)
class SessionInfo:
    """A read-only view of one session for the console and tests."""

    address: Address
    identity: str | None
    cipher: str
    established: bool
    started_us: int  # the cookie-bearing ClientHello arrived
    established_us: int | None  # the server's Finished went out
    last_rx_us: int
    holds_authority: bool
    resumed: bool

    @property
    def handshake_us(self) -> int | None:
        """Server-side handshake time, cookie-bearing ClientHello to Finished (one round trip
        plus both sides' processing): the same yardstick for any client."""
        return None if self.established_us is None else self.established_us - self.started_us


def _looks_like_client_hello(data: bytes) -> bool:
    """Cheap pre-filter so garbage never reaches Mbed TLS: a plaintext (epoch 0) DTLS
    handshake record carrying a ClientHello."""
    return (
        len(data) > _RECORD_HEADER
        and data[0] == _CONTENT_HANDSHAKE
        and data[1] == 0xFE
        and data[3:5] == b"\x00\x00"
        and data[_RECORD_HEADER] == _HANDSHAKE_CLIENT_HELLO
    )


def _handshake_state(buffer: tls.TLSWrappedBuffer) -> object:
    # typed as object: the python-mbedtls stubs declare the HandshakeStep members as int
    state: object = buffer._handshake_state
    return state


def _handshake_over(buffer: tls.TLSWrappedBuffer) -> bool:
    return _handshake_state(buffer) is tls.HandshakeStep.HANDSHAKE_OVER


def _cookie_info(addr: Address) -> bytes:
    return f"{addr[0]}:{addr[1]}".encode()


class DtlsServer:
    """DTLS 1.2 PSK server for the control channel; one object serves the whole UDP port."""

    def __init__(
        self,
        psk_store: Mapping[str, bytes],
        clock: Clock,
        dispatcher: ControlDispatcher,
        config: DtlsServerConfig | None = None,
        *,
        telemetry_payload: Callable[[], bytes] | None = None,
    ) -> None:
        """``telemetry_payload`` builds the telemetry datagram (the NetStack shares one with
        UDP 9999); by default the server builds it from its own counters."""
        self.clock = clock
        self.config = config or DtlsServerConfig()
        self.dispatcher = dispatcher
        self.authority: AuthorityManager = dispatcher.authority
        self.counters = DtlsCounters()
        self._telemetry_payload = telemetry_payload or self.telemetry_payload
        self._psk = _PskLookup(psk_store)
        conf = tls.DTLSConfiguration(
            ciphers=self.config.ciphers,
            pre_shared_key_store=self._psk,
            validate_certificates=False,
            lowest_supported_version=tls.DTLSVersion.DTLSv1_2,
            highest_supported_version=tls.DTLSVersion.DTLSv1_2,
        )
        self._context = tls.ServerContext(conf)
        self._conns: dict[Address, _Connection] = {}
        self._numbers = 0
        self._telemetry_seq = 0
        self._next_telemetry_us = clock.now_us() + self.config.telemetry_period_us

    def __repr__(self) -> str:
        return (
            f"<DtlsServer sessions={self.session_count} handshakes={self.handshake_count} "
            f"psk={self._psk!r}>"
        )

    def set_psk_store(self, psk_store: Mapping[str, bytes]) -> None:
        """New keys for future handshakes (after provisioning); open sessions keep theirs."""
        self._psk.replace(psk_store)

    # -- views -------------------------------------------------------------------------

    @property
    def session_count(self) -> int:
        return sum(c.phase is _Phase.ESTABLISHED for c in self._conns.values())

    @property
    def handshake_count(self) -> int:
        return sum(c.phase is _Phase.HANDSHAKE for c in self._conns.values())

    @property
    def per_client_state_count(self) -> int:
        """Every per-client object the server holds (sessions and handshakes)."""
        return len(self._conns)

    def sessions(self) -> list[SessionInfo]:
        return [
            SessionInfo(
                address=c.addr,
                identity=c.identity,
                cipher=c.cipher,
                established=c.phase is _Phase.ESTABLISHED,
                started_us=c.started_us,
                established_us=c.established_us,
                last_rx_us=c.last_rx_us,
                holds_authority=self.authority.holds(c.session_key),
                resumed=c.resumed,
            )
            for c in self._conns.values()
        ]

    @property
    def datagrams_dropped(self) -> int:
        return self.counters.dropped + self.dispatcher.counters.dropped

    # -- input -------------------------------------------------------------------------

    def datagram_received(self, addr: Address, data: bytes) -> list[Datagram]:
        """Feed one datagram from ``addr``; returns the datagrams to send."""
        self.counters.datagrams_in += 1
        if len(data) > MAX_DTLS_DATAGRAM:
            self.counters.oversized += 1
            return []
        now = self.clock.now_us()
        conn = self._conns.get(addr)
        if conn is None or (conn.phase is _Phase.ESTABLISHED and _looks_like_client_hello(data)):
            # RFC 6347 4.2.8: a fresh ClientHello on a live address is a restarted client;
            # it still has to pass the cookie exchange before it can replace the session.
            return self._new_attempt(addr, data, now, replacing=conn)
        conn.last_rx_us = now
        if conn.phase is _Phase.HANDSHAKE:
            return self._continue_handshake(conn, data)
        return self._established_input(conn, data)

    def _new_attempt(
        self, addr: Address, data: bytes, now: int, replacing: _Connection | None
    ) -> list[Datagram]:
        if not _looks_like_client_hello(data):
            self.counters.not_client_hello += 1
            return []
        buffer = self._context.wrap_buffers()
        buffer.setcookieparam(_cookie_info(addr))
        self._numbers += 1
        conn = _Connection(addr, buffer, now, now, self._numbers)
        out: list[Datagram] = []
        try:
            buffer.receive_from_network(data)
            while True:
                try:
                    self._step(conn)
                except tls.WantWriteError:
                    out += self._flush(conn)
                    continue
                except tls.WantReadError:
                    break
                if _handshake_state(buffer) not in _BEFORE_COOKIE_CHECK:
                    break  # the ClientHello was parsed and its cookie accepted
        except tls.HelloVerifyRequest:
            out += self._flush(conn)
            self.counters.hello_verify_sent += 1
            return out  # the context is dropped: no per-client state before the cookie
        except TLSError:
            out += self._flush(conn)
            self.counters.handshakes_failed += 1
            return out
        handshakes = self.handshake_count
        in_use = len(self._conns) - (1 if replacing is not None else 0)
        if handshakes >= self.config.max_handshakes or in_use >= self.config.max_sessions:
            victim = self._eviction_victim()
            if victim is None:
                self.counters.refused_no_slot += 1
                return out
            self._drop(victim)
            self.counters.handshakes_evicted += 1
        if replacing is not None:
            self._drop(replacing)
            self.counters.sessions_replaced += 1
        self._conns[addr] = conn
        self.counters.handshakes_started += 1
        return out + self._advance(conn)

    def _eviction_victim(self) -> _Connection | None:
        """The half-open handshake to give up for a new one: from the source host holding the
        most half-open handshakes, its oldest (so one host cannot keep more than its share
        of the slots, and a stalled handshake is the first to go). None: all established."""
        half_open = [c for c in self._conns.values() if c.phase is _Phase.HANDSHAKE]
        if not half_open:
            return None
        per_host: dict[str, int] = {}
        for c in half_open:
            per_host[c.addr[0]] = per_host.get(c.addr[0], 0) + 1
        return min(half_open, key=lambda c: (-per_host[c.addr[0]], c.started_us, c.number))

    def _step(self, conn: _Connection) -> None:
        self._psk.take()
        try:
            conn.buffer.do_handshake()
        finally:
            asked = self._psk.take()
            if asked is not None:
                conn.identity = asked

    def _continue_handshake(self, conn: _Connection, data: bytes) -> list[Datagram]:
        before = _handshake_state(conn.buffer)
        try:
            conn.buffer.receive_from_network(data)
        except TLSError:
            self.counters.records_rejected += 1
            return []
        out = self._advance(conn)
        if not out and _handshake_state(conn.buffer) is before:
            self.counters.records_rejected += 1  # Mbed TLS discarded it: garbage or forged
        return out

    def _advance(self, conn: _Connection) -> list[Datagram]:
        """Run handshake steps until Mbed TLS needs the peer's next flight, or it is done."""
        out: list[Datagram] = []
        buffer = conn.buffer
        try:
            while not _handshake_over(buffer):
                try:
                    self._step(conn)
                except tls.WantWriteError:
                    out += self._flush(conn)
                except tls.WantReadError:
                    return out + self._flush(conn)
        except TLSError:
            # wrong key (Finished MAC), unknown identity, no common suite, ...: the alert
            # Mbed TLS queued goes out, the per-client state does not stay
            out += self._flush(conn)
            self.counters.handshakes_failed += 1
            self._conns.pop(conn.addr, None)
            return out
        out += self._flush(conn)
        self._established(conn)
        return out

    def _established(self, conn: _Connection) -> None:
        conn.phase = _Phase.ESTABLISHED
        conn.established_us = self.clock.now_us()
        conn.cipher = str(conn.buffer.cipher())
        self.counters.handshakes_completed += 1
        if conn.identity is None:  # pragma: no cover - a PSK handshake always asks for a key
            self._drop(conn)
            return
        # an older session of the same identity is superseded by this one (resume)
        conn.resumed = self.authority.session_opened(conn.session_key, conn.identity)

    def _established_input(self, conn: _Connection, data: bytes) -> list[Datagram]:
        out: list[Datagram] = []
        got_record = False
        try:
            conn.buffer.receive_from_network(data)
            while True:
                try:
                    payload = conn.buffer.read(_MAX_RECORD_PLAINTEXT)
                except tls.WantReadError:
                    break
                except tls.WantWriteError:
                    out += self._flush(conn)
                    continue
                if not payload:
                    break
                got_record = True
                out += self._request(conn, payload)
        except TLSError:
            # a fatal alert or close_notify from the peer ends the session
            out += self._flush(conn)
            self.counters.sessions_closed_by_peer += 1
            self._drop(conn)
            return out
        out += self._flush(conn)
        if not got_record and not out:
            self.counters.records_rejected += 1  # replayed, forged or garbage record
        return out

    def _request(self, conn: _Connection, payload: bytes) -> list[Datagram]:
        assert conn.identity is not None
        reply = self.dispatcher.handle_datagram(
            payload,
            session=conn.session_key,
            identity=conn.identity,
            replay=conn.replay,
            source=f"dtls:{conn.identity}",
            resumed=conn.resumed,
        )
        return self._write(conn, reply)

    def _write(self, conn: _Connection, payload: bytes) -> list[Datagram]:
        with contextlib.suppress(tls.WantWriteError):
            conn.buffer.write(payload)
        return self._flush(conn)

    def _flush(self, conn: _Connection) -> list[Datagram]:
        # never a zero-length datagram: openssl s_client abandons the handshake on one
        pending = conn.buffer.peek_outgoing(65536)
        if not pending:
            return []
        conn.buffer.consume_outgoing(len(pending))
        self.counters.datagrams_out += 1
        return [(conn.addr, bytes(pending))]

    def _drop(self, conn: _Connection) -> None:
        if self._conns.get(conn.addr) is conn:
            del self._conns[conn.addr]
        if conn.phase is _Phase.ESTABLISHED:
            self.authority.session_closed(conn.session_key)

    # -- time --------------------------------------------------------------------------

    def next_deadline_us(self) -> int | None:
        deadlines = [self._next_telemetry_us] if self.session_count else []
        for conn in self._conns.values():
            if conn.phase is _Phase.HANDSHAKE:
                deadlines.append(conn.started_us + self.config.handshake_timeout_us)
            else:
                deadlines.append(conn.last_rx_us + self.config.session_idle_timeout_us)
        authority = self.authority.next_deadline_us()
        if authority is not None:
            deadlines.append(authority)
        return min(deadlines) if deadlines else None

    def poll(self) -> list[Datagram]:
        """Expire handshakes and idle sessions, apply authority timeouts, send telemetry."""
        now = self.clock.now_us()
        for conn in list(self._conns.values()):
            if conn.phase is _Phase.HANDSHAKE:
                if now - conn.started_us >= self.config.handshake_timeout_us:
                    self.counters.handshakes_timed_out += 1
                    self._drop(conn)
            elif now - conn.last_rx_us >= self.config.session_idle_timeout_us:
                self.counters.sessions_expired += 1
                self._drop(conn)
        self.authority.poll()
        if now < self._next_telemetry_us:
            return []
        period = self.config.telemetry_period_us
        self._next_telemetry_us += period
        if self._next_telemetry_us <= now:  # fell behind (stalled caller): do not burst
            self._next_telemetry_us = now + period
        established = [c for c in self._conns.values() if c.phase is _Phase.ESTABLISHED]
        if not established:
            return []
        payload = self._telemetry_payload()
        out: list[Datagram] = []
        for conn in established:
            out += self._write(conn, payload)
            self.counters.telemetry_sent += 1
        return out

    def telemetry_payload(self) -> bytes:
        """Telemetry from this server's own view (used when no NetStack supplies one)."""
        self._telemetry_seq = (self._telemetry_seq + 1) & cp.MAX_SEQ
        message = build_telemetry(
            self.dispatcher.target.status(),
            self._telemetry_seq,
            authority_holder=self.authority.holder_identity(),
            sessions=self.session_count,
            datagrams_dropped=self.datagrams_dropped,
            plaintext_ctrl=False,
        )
        return cp.encode(message)

    def close(self) -> list[Datagram]:
        """Send close_notify to every session and forget them all (shutdown, reboot)."""
        out: list[Datagram] = []
        for conn in list(self._conns.values()):
            if conn.phase is _Phase.ESTABLISHED:
                with contextlib.suppress(TLSError):
                    conn.buffer.shutdown()
                out += self._flush(conn)
            self._drop(conn)
        return out
